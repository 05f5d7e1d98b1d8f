"""``pkmcal compensate``: rewrite a G-code job through a saved compensation (one plane or volumetric)."""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np

from pkmcal.common.paths import check_output
from pkmcal.backlash import BacklashCompensation
from pkmcal.compensation import Compensation
from pkmcal.export.gcode import compensate_file
from pkmcal.fitting.backlash import Backlash
from pkmcal.volumetric import VolumetricCompensation, load_compensation

__all__ = ["add_parser"]


class _XYOnly:
    """The x and y of a volumetric compensation; z is commanded as asked (the firmware mesh adds its own).

    It keeps the volume, scheme and planes of the compensation it wraps, so the job is checked
    against the same volume and the header names it.
    """

    def __init__(self, comp: VolumetricCompensation):
        self.comp = comp
        self.volume = comp.volume
        self.region = comp.region
        self.kind = comp.kind
        self.heights = comp.heights

    def command_from_physical(self, targets, *, extrapolate: bool = False) -> np.ndarray:
        t = np.asarray(targets, dtype=float)
        c = np.array(self.comp.command_from_physical(t, extrapolate=extrapolate), dtype=float)
        c[..., 2] = t[..., 2]
        return c


def _load_map(path, xy_only: bool):
    """The compensation (version 1 or 2) and its header label (file name, sha256, and the directions used)."""

    path = Path(path)
    label = f"{path.name} (sha256 {hashlib.sha256(path.read_bytes()).hexdigest()})"
    comp = load_compensation(path)
    if xy_only:
        if isinstance(comp, VolumetricCompensation):
            label += (", x and y only (z left to the firmware mesh, which holds one plane: "
                      "pkmcal firmware export --height)")
            return _XYOnly(comp), label
        if comp.fitters["x"] is None and comp.fitters["y"] is None:
            raise ValueError(f"{path}: --xy-only, but the compensation has no x or y map; nothing to rewrite")
        comp = Compensation(x=comp.fitters["x"], y=comp.fitters["y"], z=None, region=comp.region, meta=comp.meta)
        label += ", x and y only (z left to the firmware mesh)"
    return comp, label


def _compensate(args) -> int:
    # Before anything is read: the output must be neither the job nor the map (by any path).
    check_output(args.output, args.input, args.map, *(p for p in (args.backlash,) if p), what="output")
    # A file that cannot be read (a folder, no permission) reaches main as an OSError, which names the
    # option that gave it; errors while writing come as ValueErrors naming the output (compensate_file).
    comp, label = _load_map(args.map, args.xy_only)
    take_up = BacklashCompensation(Backlash.load(args.backlash)) if args.backlash else None
    report = compensate_file(args.input, args.output, comp, map_label=label, tolerance=args.tolerance,
                             extrapolate=args.extrapolate, arcs=args.arcs, home_position=args.home,
                             bare_g92=args.bare_g92, dialect=args.dialect, backlash=take_up)
    print(report.summary())
    if report.moves == 0:
        print(f"warning: {args.input} has no moves (G0/G1/G2/G3), so there was nothing to compensate and "
              f"{args.output} is a copy with pkmcal's header; check that you gave the job itself, not its "
              "start script or an empty export", file=sys.stderr)
    if report.uncompensated:
        print(f"warning: {report.uncompensated} move(s) were written unchanged (not compensated) because the "
              f"position was not known yet, the first at line {report.first_uncompensated_line} of "
              f"{args.input}; they are marked '; pkmcal: not compensated'. Start the job with a move that gives "
              "X, Y and Z, or pass --home X Y Z (where G28 leaves the tool).", file=sys.stderr)
    return 0


def add_parser(sub) -> None:
    """Add the ``compensate`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "compensate", help="rewrite a G-code job so the tool follows the physical path it asks for",
        description="Rewrite every move of a G-code file through a saved compensation (JSON: a single-plane "
                    "version 1 file, or a volumetric version 2 file fitted from several planes): each move is "
                    "split into segments whose chords stay within the tolerance of the ideal compensated path. "
                    "With a volumetric compensation the correction changes with height, so moves along z "
                    "(layer changes, z-hops, vertical walls) are split too, and a job that leaves the "
                    "calibrated volume (above the top plane, below the lowest, outside the circle) is refused "
                    "unless --extrapolate. Non-move lines are copied unchanged; the input is never modified and "
                    "the output is written atomically (nothing is written on a refusal).")
    p.add_argument("input", help="G-code job to compensate (text, mm units)")
    p.add_argument("-o", "--output", required=True, metavar="FILE",
                   help="compensated G-code to write, e.g. job.compensated.gcode (not the input)")
    p.add_argument("--map", required=True, metavar="JSON",
                   help="compensation file, version 1 (one plane, e.g. compensation_cubic.json) or 2 (volumetric)")
    p.add_argument("--tolerance", type=float, default=0.005, metavar="MM",
                   help="largest chord deviation from the ideal compensated path [mm] (default: 0.005)")
    p.add_argument("--extrapolate", action="store_true",
                   help="allow moves outside the calibrated region, or for a volumetric compensation outside "
                        "its calibrated volume (above the top plane, below the lowest); the maps are "
                        "extrapolated there")
    p.add_argument("--arcs", choices=["segment", "refuse"], default="segment",
                   help="G2/G3 arcs: turn into compensated G1 segments (default) or refuse the file")
    p.add_argument("--home", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="machine position after G28 [mm] (e.g. 0 0 300 on a delta); default: unknown, so "
                        "moves are compensated from the first one that gives X, Y and Z")
    p.add_argument("--dialect", choices=["marlin", "grbl"], default=None,
                   help="firmware whose reading of a line with several commands to follow (T1 G1 X10, "
                        "G91 G1 X10): marlin runs only the first command word, grbl every word; default: refuse "
                        "the lines the two read differently")
    p.add_argument("--bare-g92", choices=["refuse", "zero", "ignore"], default="refuse",
                   help="meaning of a G92 without axes: refuse (default; firmwares disagree), zero all axes, "
                        "or ignore it (Marlin 2.x)")
    p.add_argument("--xy-only", action="store_true",
                   help="apply only the x and y corrections; use it when the z map is loaded into the firmware as "
                        "a height map (pkmcal firmware export; for a volumetric file, the plane named with "
                        "--height), which then adds z at the rewritten x-y (eq. 11)")
    p.add_argument("--backlash", metavar="JSON",
                   help="add each carriage's backlash take-up (the file of pkmcal backlash SESSION): the direction "
                        "of every carriage follows from the compensated path, a move along which one reverses is "
                        "split there, and the take-up is a move of that carriage alone. Leave the firmware's own "
                        "backlash compensation (M425) off")
    p.set_defaults(func=_compensate)
