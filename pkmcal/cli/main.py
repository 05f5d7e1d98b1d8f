"""The ``pkmcal`` command line."""

from __future__ import annotations

import argparse
import sys

__all__ = ["main"]


def _demo(args) -> int:
    from pkmcal.studies.demo import run_demo

    protocol = "paper" if args.paper else "quick" if args.quick else "default"
    result = run_demo(args.out, machine=args.machine, protocol=protocol, spacing=args.spacing,
                      cycles=args.cycles, seed=args.seed, xy=not args.no_xy, keep_images=args.keep_images,
                      resume=args.resume, progress=not args.no_progress, engrave=not args.no_engraving)
    print(f"results written to {result.out}/ (read summary.md first)")
    t = result.table2
    for _, r in t.iterrows():
        print(f"  {r.setup:12s}  {r.direction}  {r.stage:6s}  {r.scheme:9s}  mean {r.mean_abs:.4f} mm  max {r.max_abs:.4f} mm"
              f"  ({r.points} points)")
    return 0


def _board(args) -> int:
    from pkmcal.board import scale_report, write_board_pdf

    if args.check:
        if args.ruler_x is None or args.ruler_y is None:
            raise ValueError("--check needs both --ruler-x and --ruler-y: the lengths [mm] measured with a "
                             "caliper from the 0 to the 100 tick of the printed x and y rulers")
        print(scale_report(args.ruler_x, args.ruler_y, square=args.square))
        return 0
    if args.ruler_x is not None or args.ruler_y is not None:
        raise ValueError("--ruler-x/--ruler-y go with --check")
    if args.square is None or args.output is None:
        raise ValueError("writing a board needs --square MM and -o FILE.pdf (or use --check)")
    lay = write_board_pdf(args.output, args.square, paper=args.paper, landscape=args.landscape,
                          margin=args.margin, title=not args.no_title)
    print(f"{args.output}: {lay.nx} x {lay.ny} squares of {lay.square:g} mm "
          f"(board {lay.width:g} x {lay.height:g} mm, {lay.inner_corners[0]} x {lay.inner_corners[1]} "
          f"inner corners) on {lay.paper_name}")
    print("print at 100 % (actual size, no fit-to-page), measure both 100 mm rulers with a caliper, then run:\n"
          f"  pkmcal board --check --square {lay.square:g} --ruler-x MEASURED_MM --ruler-y MEASURED_MM")
    return 0


def add_board_parser(sub) -> None:
    b = sub.add_parser(
        "board", help="write a printable chessboard PDF at true scale, or check a print's scale",
        description="Write a chessboard with two 100 mm check rulers as a true-scale vector PDF "
                    "(-o), or, with --check, turn the caliper readings of the printed rulers into the "
                    "per-axis print scale (printed / nominal; true square side = square * scale).")
    b.add_argument("--square", type=float, metavar="MM", help="square side [mm] (with --check: optional, "
                   "to print the true side per axis)")
    b.add_argument("--paper", type=str.upper, choices=["A4", "A3"], default="A4",
                   help="sheet size (default: A4)")
    b.add_argument("--landscape", action="store_true", help="landscape sheet (x along the long side)")
    b.add_argument("--margin", type=float, default=10.0, metavar="MM",
                   help="empty border on every side [mm] (default: 10)")
    b.add_argument("--no-title", action="store_true", help="leave out the caption")
    b.add_argument("-o", "--output", metavar="FILE", help="PDF to write, e.g. board.pdf")
    b.add_argument("--check", action="store_true",
                   help="compute the print scale from --ruler-x and --ruler-y instead of writing a board")
    b.add_argument("--ruler-x", type=float, metavar="MEASURED_MM", help="measured length of the x ruler [mm]")
    b.add_argument("--ruler-y", type=float, metavar="MEASURED_MM", help="measured length of the y ruler [mm]")
    b.set_defaults(func=_board)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="pkmcal", description="Modeless calibration of linear-delta machines.")
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="calibrate the simulated machine in z, x and y end to end and write a results folder")
    d.add_argument("--out", default="pkmcal-demo", help="results folder (default: ./pkmcal-demo)")
    d.add_argument("--machine", default="paper_like", help="preset name or machine TOML file (default: paper_like)")
    g = d.add_mutually_exclusive_group()
    g.add_argument("--paper", action="store_true", help="the paper's protocol: 5 mm grid, 6 cycles, 2.5 mm verification")
    g.add_argument("--quick", action="store_true", help="coarse grid, one cycle: well under a minute")
    d.add_argument("--spacing", type=float, help="calibration grid spacing [mm] (verification: half of it)")
    d.add_argument("--cycles", type=int, help="number of measurement cycles")
    d.add_argument("--seed", type=int, help="noise seed (default: the machine's)")
    d.add_argument("--no-xy", action="store_true", help="z calibration only (no camera-laser x-y step)")
    d.add_argument("--no-engraving", action="store_true",
                   help="skip the engraving verification (engraved and scanned sheets, Figures 8 and 9)")
    d.add_argument("--keep-images", action="store_true",
                   help="keep the verification runs' images (about 0.5 MB a point; the calibration scan's are kept)")
    d.add_argument("--resume", action="store_true", help="continue the sessions of an interrupted run in --out")
    d.add_argument("--no-progress", action="store_true", help="no progress bars")
    d.set_defaults(func=_demo)
    add_board_parser(sub)
    from pkmcal.cli import compare as cli_compare
    cli_compare.add_parser(sub)
    from pkmcal.cli import compensate as cli_compensate
    cli_compensate.add_parser(sub)
    from pkmcal.cli import engrave as cli_engrave
    cli_engrave.add_parser(sub)
    from pkmcal.cli import firmware as cli_firmware
    cli_firmware.add_parser(sub)
    return ap


def main(argv=None) -> int:
    from pkmcal.session import SessionError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("interrupted; the sessions on disk are consistent: run again with --resume", file=sys.stderr)
        return 130
    except (ValueError, FileExistsError, FileNotFoundError, RuntimeError, SessionError) as exc:
        print(f"pkmcal {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
