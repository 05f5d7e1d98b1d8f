"""``pkmcal demo``: calibrate the simulated machine in z, x and y end to end and write a results folder."""

from __future__ import annotations

from pkmcal.studies.demo import run_demo
from pkmcal.studies.volumetric import VOLUMETRIC_SCHEMES, run_volumetric_demo

__all__ = ["add_parser"]


def _heights(text: str) -> list[float]:
    """``--heights 0,100,200`` -> [0.0, 100.0, 200.0], naming the option on a bad value."""
    out = []
    for part in str(text).split(","):
        try:
            out.append(float(part))
        except ValueError:
            raise ValueError(f"--heights: {part.strip()!r} is not a number; give the plane heights in mm separated "
                             "by commas, e.g. --heights 0,100,200") from None
    return out


_SCHEME_CHOICES = VOLUMETRIC_SCHEMES + ("carriage-cv", "carriage-ml")


def _schemes(text: str | None) -> tuple[str, ...]:
    """``--schemes carriage,carriage-cv`` -> the volumetric schemes, naming the option on an unknown one."""
    if text is None:
        return VOLUMETRIC_SCHEMES
    names = tuple(p.strip() for p in str(text).split(",") if p.strip())
    bad = [n for n in names if n not in _SCHEME_CHOICES]
    if bad or not names:
        raise ValueError(f"--schemes: {', '.join(bad) if bad else 'no scheme given'}; choose among "
                         f"{', '.join(_SCHEME_CHOICES)}, separated by commas, e.g. --schemes carriage,carriage-cv")
    return names


def _demo(args) -> int:
    protocol = "paper" if args.paper else "quick" if args.quick else "default"
    if args.schemes is not None and args.heights is None:
        raise ValueError("--schemes chooses the volumetric schemes: give --heights too (e.g. --heights 0,100,200), "
                         "or leave --schemes out for the paper's single plane")
    if args.heights is not None:
        result = run_volumetric_demo(args.out, machine=args.machine, heights=_heights(args.heights),
                                     protocol=protocol, spacing=args.spacing, cycles=args.cycles, seed=args.seed,
                                     schemes=_schemes(args.schemes),
                                     resume=args.resume, progress=not args.no_progress, force=args.force)
        print(f"results written to {result.out}/ (read summary.md first)")
        t = result.table2
        for _, r in t[t["stage"] == "after"].iterrows():
            print(f"  {r.direction}  z {r.height:6.1f} mm  {r.scheme:24s}  mean {r.mean_abs:.4f} mm  "
                  f"max {r.max_abs:.4f} mm")
        return 0
    result = run_demo(args.out, machine=args.machine, protocol=protocol, spacing=args.spacing,
                      cycles=args.cycles, seed=args.seed, xy=not args.no_xy, keep_images=args.keep_images,
                      resume=args.resume, progress=not args.no_progress, engrave=not args.no_engraving,
                      force=args.force, image_storage=args.image_storage, crop_px=args.crop_px)
    print(f"results written to {result.out}/ (read summary.md first)")
    t = result.table2
    for _, r in t.iterrows():
        print(f"  {r.setup:12s}  {r.direction}  {r.stage:6s}  {r.scheme:9s}  mean {r.mean_abs:.4f} mm  max {r.max_abs:.4f} mm"
              f"  ({r.points} points)")
    return 0


def add_parser(sub) -> None:
    """Register ``pkmcal demo`` on the subparsers of the main parser."""
    d = sub.add_parser("demo", help="calibrate the simulated machine in z, x and y end to end and write a results folder")
    d.add_argument("--out", default="pkmcal-demo", help="results folder (default: ./pkmcal-demo)")
    d.add_argument("--machine", default="paper_like", help="preset name or machine TOML file (default: paper_like)")
    g = d.add_mutually_exclusive_group()
    g.add_argument("--paper", action="store_true", help="the paper's protocol: 5 mm grid, 6 cycles, 2.5 mm verification")
    g.add_argument("--quick", action="store_true",
                   help="coarse grids (20 mm, one cycle, scans at 300 dpi): the shortest run, for a first look")
    d.add_argument("--spacing", type=float, help="calibration grid spacing [mm] (verification: half of it)")
    d.add_argument("--cycles", type=int, help="number of measurement cycles")
    d.add_argument("--seed", type=int, help="noise seed (default: the machine's)")
    d.add_argument("--no-xy", action="store_true", help="z calibration only (no camera-laser x-y step)")
    d.add_argument("--no-engraving", action="store_true",
                   help="skip the engraving verification (engraved and scanned sheets, Figures 8 and 9)")
    d.add_argument("--keep-images", action="store_true",
                   help="keep the verification runs' images (about 0.5 MB a point; the calibration scan's are kept)")
    d.add_argument("--image-storage", choices=["full", "crop", "none"], default="full",
                   help="how the x-y calibration scan stores its images: full (default; 567 KB a stop, measured on "
                        "the simulated camera), crop (a --crop-px square around the laser spot, the rest flat: 223 KB "
                        "a stop at 480 px) or none (deleted once processed)")
    d.add_argument("--crop-px", type=int, default=480, metavar="PX",
                   help="side of the square --image-storage crop keeps around the spot [px] (default 480)")
    d.add_argument("--resume", action="store_true", help="continue the sessions of an interrupted run in --out")
    d.add_argument("--force", action="store_true",
                   help="write into --out even if another command (compare, ...) made it, or it is not empty")
    d.add_argument("--no-progress", action="store_true", help="no progress bars")
    d.add_argument("--heights", metavar="H1,H2,...",
                   help="volumetric calibration instead of the paper's single plane: measure planes at these heights "
                        "[mm] (0: the table; others: a 12 mm plate on gauge-block stacks), fit the volumetric schemes "
                        "and verify them at and between the planes and 20 mm above the top one, e.g. --heights "
                        "0,100,200 (docs/volumetric.md). Without it the demo calibrates one plane, as the paper does")
    d.add_argument("--schemes", metavar="S1,S2,...",
                   help="with --heights: the volumetric schemes to fit, among " + ", ".join(_SCHEME_CHOICES)
                        + " (default: " + ",".join(VOLUMETRIC_SCHEMES) + "; carriage-cv chooses the carriage "
                        "scheme's smoothing by leaving each plane out: three planes or more, about 13 fits; carriage-ml "
                        "estimates the prior size of the common z field from the data: three planes or more)")
    d.set_defaults(func=_demo)
