"""``pkmcal engrave``: the engraving verification on a real machine (section 3.3).

``pkmcal engrave gcode`` writes the two jobs (uncompensated, and compensated with a saved
map) and a job file that records the grid; ``pkmcal engrave process`` reads a scanned
sheet and writes its deviations (Δx_v, Δy_v), Figure 8 or 9 and the Table II rows.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from pkmcal.common.atomic import atomic_write
from pkmcal.common.checks import finite, non_negative, positive, whole
from pkmcal.common.paths import check_output, writing
from pkmcal.compensation import Compensation
from pkmcal.errormap import table2_frame
from pkmcal.export.plots import figure_8, figure_9, save_figure
from pkmcal.workflow.engraving import (JOB_FILE, UNCOMPENSATED_JOB, engraving_fiducials, engraving_gcode, engraving_grid,
                                      engraving_job, process_scan)
from pkmcal.workspace import MAX_GRID_POINTS

__all__ = ["add_parser", "JOB_FILE"]

COMPENSATED_JOB = "engraving_compensated.gcode"


def _output_folder(out, files, inputs, what: str) -> Path:
    """The folder ``-o`` and its files, checked before anything is read or written.

    The folder must not be an existing file, and none of the files written into it may be
    one of the inputs (by any path: a symbolic or hard link included).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: -o names an existing file; give the folder for the {what}")
    for name in files:
        check_output(out / name, *inputs, what=f"{what} file {name}")
    return out


def _gcode(args) -> int:
    out = _output_folder(args.out, (UNCOMPENSATED_JOB, COMPENSATED_JOB, JOB_FILE), (args.map,), "engraving jobs")
    _check_grid_size(args.spacing, args.radius, args.sheet, args.margin, "--spacing")
    points = engraving_grid(args.spacing, args.radius, (args.sheet[0], args.sheet[1]), margin=args.margin)
    fid = engraving_fiducials(points, args.spacing)
    kw = dict(fiducials=fid, dialect=args.dialect, dwell_ms=args.dwell_ms, z=args.z, feed=args.feed,
              mark=args.mark)
    if args.power is not None:
        kw["power"] = args.power
    # Everything is computed before the first file is written.
    files = {out / UNCOMPENSATED_JOB: engraving_gcode(points, None, **kw)}
    if args.map:
        comp = Compensation.load(args.map)
        files[out / COMPENSATED_JOB] = engraving_gcode(points, comp, compensation_file=args.map,
                                                       extrapolate=args.extrapolate, **kw)
    job = engraving_job(args.spacing, args.radius, (args.sheet[0], args.sheet[1]), margin=args.margin, z=args.z,
                        compensation_file=args.map or None)
    files[out / JOB_FILE] = json.dumps(job, indent=2)
    written = []
    for path, text in files.items():
        with writing(path, "engraving job"):
            atomic_write(path, text)
        written.append(path)
    print(f"{len(points)} grid points and 3 orientation marks; wrote " + ", ".join(str(p) for p in written))
    return 0


def _check_grid_size(spacing: float, radius: float, sheet, margin: float, where: str) -> None:
    """Refuse a grid too large to build before it is built (a spacing typed in metres, a typo).

    The grid is the workspace circle trimmed to the sheet: at most the smaller of the two areas
    over spacing squared.
    """
    w, h = (float(v) for v in sheet)
    area = min(math.pi * radius * radius, max(w - 2 * margin, 0.0) * max(h - 2 * margin, 0.0))
    if spacing > 0 and area / (spacing * spacing) > MAX_GRID_POINTS:
        raise ValueError(f"{where}: a spacing of {spacing:g} mm gives about {area / spacing ** 2:.3g} engraved points "
                         f"on the sheet, more than the {MAX_GRID_POINTS:,} a grid may hold (the paper engraves 2707 "
                         "at 4 mm): choose a larger spacing")


def _load_job(path) -> dict:
    """The job file written by ``pkmcal engrave gcode``, every field checked (each error names the file
    and the field, and says to write the file again)."""
    p = Path(path)
    again = "write it again with 'pkmcal engrave gcode'"
    try:
        text = p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"engraving job file {p} not found: it is written by 'pkmcal engrave gcode' "
                                f"beside the G-code ({JOB_FILE})") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{p}: not an engraving job file (not UTF-8 text, byte {exc.start}); {again}") from None
    except OSError as exc:      # a folder, no permission
        raise ValueError(f"{p}: cannot read the engraving job file: {exc.strerror or exc}") from None
    try:
        job = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not a JSON engraving job file (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(job, dict):
        raise ValueError(f"{p}: an engraving job file is a JSON object (spacing, radius, sheet, margin, ...), got "
                         f"{type(job).__name__}; {again}")
    for key in ("spacing", "radius", "sheet", "margin"):
        if key not in job:
            raise ValueError(f"{p}: engraving job file is missing field {key!r}; {again}")

    def field(key: str) -> str:
        return f"field {key!r}"

    where = f"{p}"
    hint = f"{again}, or correct the field"
    job["spacing"] = positive(job["spacing"], field("spacing"), where, unit="mm", strict=True, hint=hint)
    job["radius"] = positive(job["radius"], field("radius"), where, unit="mm", strict=True,
                             hint="the workspace circle; " + hint)
    sheet = job["sheet"]
    if not (isinstance(sheet, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in sheet)
            and len(sheet) == 2 and all(math.isfinite(v) and v > 0 for v in sheet)):
        raise ValueError(f"{p}: field 'sheet' must be 2 positive numbers [mm] (x, y), got {sheet!r}; {again}")
    job["sheet"] = [float(v) for v in sheet]
    job["margin"] = non_negative(job["margin"], field("margin"), where, unit="mm", strict=True, hint=hint)
    if job.get("z") is not None:
        job["z"] = finite(job["z"], field("z"), where, unit="mm", strict=True, hint=hint)
    if job.get("points") is not None:
        job["points"] = whole(job["points"], field("points"), where, minimum=1, strict=True, hint=hint)
    if job.get("map") is not None and not isinstance(job["map"], str):
        raise ValueError(f"{p}: field 'map' must be the compensation file's path or null, got {job['map']!r}; "
                         f"{again}")
    _check_grid_size(job["spacing"], job["radius"], job["sheet"], job["margin"], f"{p}: field 'spacing'")
    return job


def _process(args) -> int:
    stem = "engraving_after" if args.compensated else "engraving_before"
    figure = "figure_9" if args.compensated else "figure_8"
    names = [f"{stem}_{d}.csv{ext}" for d in "xy" for ext in ("", ".json")] + [f"{stem}_table2.csv"]
    names += [f"{figure}.{ext}" for ext in ("pdf", "png")]
    out = _output_folder(args.out, names, (args.scan, args.job, args.scanner_calibration), "engraving results")
    job = _load_job(args.job)
    try:
        points = engraving_grid(job["spacing"], job["radius"], tuple(job["sheet"]), margin=job["margin"])
    except ValueError as exc:
        raise ValueError(f"{args.job}: {exc}; write it again with 'pkmcal engrave gcode'") from None
    if job.get("points") is not None and int(job["points"]) != len(points):
        raise ValueError(f"{args.job}: the job file says {job['points']} grid points, but its settings give "
                         f"{len(points)}; write it again with 'pkmcal engrave gcode'")

    # The library's messages name its keywords (rotate=, dpi=); pkmcal.cli.main names them as the options.
    res = process_scan(args.scan, args.dpi, points, scanner_calibration=args.scanner_calibration,
                       rotate=args.rotate, missing=args.missing, extra=args.extra, compensated=args.compensated,
                       z=float(job.get("z", 0.0)))
    stage = "after" if args.compensated else "before"
    rows = table2_frame(res.table2_rows(stage, args.scheme if args.compensated else "none"))
    fig = (figure_9 if args.compensated else figure_8)(
        res.nominal, {"x": res.error_x.deviation, "y": res.error_y.deviation})
    with writing(out, "engraving results"):
        out.mkdir(parents=True, exist_ok=True)
        res.error_x.save(out / f"{stem}_x.csv")
        res.error_y.save(out / f"{stem}_y.csv")
        atomic_write(out / f"{stem}_table2.csv", rows.to_csv(index=False, float_format="%.6f"))
        save_figure(fig, out / figure)
    r = res.registration
    s = res.stats()
    print(f"{r.n_points} points found ({r.n_missing} missing, {r.n_extra} extra); rotation {r.rotation_deg:.3f} deg, "
          f"scale x {r.sx:.5f}, y {r.sy:.5f}; mean |dx| {s['x']['mean_abs']:.4f} mm, |dy| {s['y']['mean_abs']:.4f} mm, "
          f"max {s['x']['max_abs']:.4f} / {s['y']['max_abs']:.4f} mm; wrote {out}/")
    return 0


def add_parser(sub) -> None:
    e = sub.add_parser("engrave", help="the engraving verification: write the jobs, process the scanned sheets")
    esub = e.add_subparsers(dest="engrave_command", required=True)

    g = esub.add_parser("gcode", help="write the engraving jobs (uncompensated, and compensated with --map)")
    g.add_argument("-o", "--out", required=True, metavar="DIR", help="folder for the G-code and the job file")
    g.add_argument("--map", metavar="FILE", help="compensation JSON: also write the compensated job")
    g.add_argument("--spacing", type=float, default=4.0, metavar="MM", help="grid spacing [mm] (default 4)")
    g.add_argument("--radius", type=float, default=127.49, metavar="MM",
                   help="workspace circle radius [mm] (default 127.49, the paper's)")
    g.add_argument("--sheet", type=float, nargs=2, default=(297.0, 210.0), metavar=("X_MM", "Y_MM"),
                   help="sheet size along x and y [mm] (default A4 landscape, 297 210)")
    g.add_argument("--margin", type=float, default=10.0, metavar="MM",
                   help="clear border on the sheet [mm] (default 10)")
    g.add_argument("--dialect", choices=("marlin", "reprap", "grbl"), default="marlin",
                   help="firmware whose laser commands to write (default marlin)")
    g.add_argument("--power", type=float, help="laser power value written in the laser-on command")
    g.add_argument("--dwell-ms", type=float, default=50.0, help="burn time of a dot [ms] (default 50)")
    g.add_argument("--z", type=float, default=0.0, metavar="MM", help="engraving height [mm] (default 0)")
    g.add_argument("--feed", type=float, default=3000.0, metavar="MM_PER_MIN", help="travel feed (default 3000)")
    g.add_argument("--mark", choices=("dot", "cross"), default="dot",
                   help="what is burnt at each grid point: a dot (default) or a small cross")
    g.add_argument("--extrapolate", action="store_true", help="allow grid points outside the calibrated region")
    g.set_defaults(func=_gcode)

    p = esub.add_parser("process", help="find the engraved points on a scan and write their deviations")
    p.add_argument("scan", help="the scanned sheet: greyscale PNG or TIFF, no auto-crop or deskew")
    p.add_argument("--dpi", type=float, required=True, help="resolution the sheet was scanned at (the paper: 1200)")
    p.add_argument("--job", required=True, metavar="FILE", help=f"the {JOB_FILE} written by 'pkmcal engrave gcode'")
    p.add_argument("--compensated", action="store_true", help="the sheet was engraved with the compensated job")
    p.add_argument("--scheme", default="compensated", help="scheme name for the Table II row of a compensated sheet")
    p.add_argument("--scanner-calibration", metavar="FILE", help="scanner calibration JSON (see docs/engraving.md)")
    p.add_argument("--rotate", type=int, choices=(0, 90, 180, 270), default=0,
                   help="accept a scan turned this much (the error message of a turned scan says which)")
    p.add_argument("--missing", choices=("error", "drop"), default="error",
                   help="grid points without a mark: refuse (default) or leave them out")
    p.add_argument("--extra", choices=("error", "ignore"), default="error",
                   help="marks without a grid point (dust): refuse (default) or ignore them")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="folder for the maps, the figure and the rows")
    p.set_defaults(func=_process)
