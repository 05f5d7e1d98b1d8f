"""``pkmcal firmware export|import``: z maps to and from RepRapFirmware and Klipper (of a volumetric
compensation, the plane the user names)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pkmcal.common.checks import whole
from pkmcal.common.paths import check_output, writing
from pkmcal.compensation import Compensation
from pkmcal.errormap import ErrorMap
from pkmcal.export.firmware import (MAX_AXIS_NODES, MAX_MESH_NODES, RRF_MAX_POINTS, plane_notes, read_firmware_mesh,
                                    volumetric_plane, write_klipper_mesh, write_marlin_m425, write_rrf_heightmap)
from pkmcal.fitting.backlash import Backlash
from pkmcal.volumetric import VolumetricCompensation, load_compensation

__all__ = ["add_parser"]


def _sidecar(path) -> Path:
    """The JSON sidecar of an error map CSV (ErrorMap.save writes ``<path>.json`` beside it)."""
    p = Path(path)
    return p.with_suffix(p.suffix + ".json")


def _heights(comp: VolumetricCompensation) -> str:
    planes = f", planes at z = {', '.join(f'{h:g}' for h in comp.heights)} mm" if comp.heights else ""
    return f"calibrated from z = {comp.volume.z_min:g} to {comp.volume.z_max:g} mm{planes}"


def _load_source(path: str, height: float | None = None, extrapolate: bool = False):
    """A Compensation (JSON version 1, or the plane ``height`` of a version 2 file) or a z error map
    (CSV with its .json sidecar)."""

    p = Path(path)
    if p.suffix.lower() == ".csv":
        if height is not None:
            raise ValueError(f"{p}: --height names a plane of a volumetric (version 2) compensation; this is "
                             "a z error map, measured on one plane: drop --height")
        return ErrorMap.load(p)
    comp = load_compensation(p)   # a folder or an unreadable file: an OSError, named with its option by main
    if isinstance(comp, VolumetricCompensation):
        if height is None:
            raise ValueError(f"{p}: a volumetric compensation ('{comp.kind}', {_heights(comp)}), but a firmware "
                             "mesh holds one plane: name it with --height H [mm] (e.g. the first layer's height, "
                             "or the work surface's), and rewrite the G-code with pkmcal compensate to correct "
                             "every height")
        try:
            plane = volumetric_plane(comp, height, extrapolate=extrapolate)
        except ValueError as exc:
            raise ValueError(f"{p}: --height: {exc}") from None
        cx, cy = plane.region.center
        if not np.isfinite(plane.command_from_physical([cx, cy, float(height)])).all():
            raise ValueError(f"{p}: the plane z = {height:g} mm gives no finite command at the centre of the "
                             f"calibrated circle (x={cx:g}, y={cy:g}) mm: the file holds NaN or infinite "
                             "coefficients (a damaged file or a failed fit); compute the compensation again")
        return plane
    if height is not None:
        raise ValueError(f"{p}: --height names a plane of a volumetric (version 2) compensation, but this file is "
                         "version 1: a single-plane compensation, which holds the correction of one plane only. "
                         "Drop --height to export it, or give a volumetric compensation")
    if comp.fitters["z"] is not None:
        cx, cy = comp.region.center
        if not np.isfinite(comp.command_from_physical([cx, cy, 0.0])).all():
            raise ValueError(f"{p}: the compensation gives no finite command at the centre of its region (x={cx:g}, "
                             f"y={cy:g}) mm: the file holds NaN or infinite coefficients (a damaged file or a failed "
                             "fit); compute the compensation again")
    return comp


def _export_m425(args) -> int:
    """``--format marlin-m425``: the backlash file's values as Marlin's M425 line."""
    if args.map is not None or args.height is not None:
        raise ValueError("--format marlin-m425 writes the backlash per carriage, not a z map: give --backlash "
                         "backlash.json (from pkmcal backlash SESSION), without --map and --height")
    if args.backlash is None:
        raise ValueError("--format marlin-m425 needs --backlash FILE, the lost motion per carriage written by "
                         "pkmcal backlash SESSION -o backlash.json")
    check_output(args.output, args.backlash, what="M425 file")
    lines = write_marlin_m425(args.output, Backlash.load(args.backlash), smoothing=args.smoothing,
                              correction=args.correction)
    print(f"{args.output}: {lines[-2]}")
    print("load it: send the file's lines to the printer once (M500 saves them), with BACKLASH_COMPENSATION and "
          "BACKLASH_GCODE enabled in Marlin's Configuration_adv.h")
    return 0


def _export(args) -> int:
    if args.format == "marlin-m425":
        return _export_m425(args)
    if args.backlash is not None:
        raise ValueError(f"--backlash is for --format marlin-m425; --format {args.format} writes a z mesh from --map")
    if args.map is None:
        raise ValueError(f"--format {args.format} needs --map FILE (a compensation JSON or a z error map CSV)")
    inputs = (args.map, _sidecar(args.map)) if Path(args.map).suffix.lower() == ".csv" else (args.map,)
    check_output(args.output, *inputs, what=f"{args.format} mesh")
    if args.max_points is not None:
        whole(args.max_points, "--max-points", minimum=4, maximum=MAX_MESH_NODES,
              hint="the most points the controller takes, 441 or 961")
    if args.count is not None:
        whole(args.count, "--count", minimum=3, maximum=MAX_AXIS_NODES, hint="nodes per axis")
    src = _load_source(args.map, args.height, args.extrapolate)
    if args.format == "rrf":
        if args.count is not None or args.profile is not None or args.algo is not None or args.pps is not None:
            raise ValueError("--count, --profile, --algo and --pps are Klipper options; for --format rrf give "
                             "the node spacing with --spacing MM")
        mesh = write_rrf_heightmap(args.output, src, spacing=args.spacing, radius=args.radius,
                                   extrapolate=args.extrapolate,
                                   max_points=RRF_MAX_POINTS if args.max_points is None else args.max_points)
        load = f'G29 S1 P"{Path(args.output).name}"  (copy the file to 0:/sys/ on the controller)'
    else:
        if args.spacing is not None or args.max_points is not None:
            raise ValueError("--spacing and --max-points are RepRapFirmware options; for --format klipper give "
                             "the number of nodes per axis with --count N")
        pps = (2, 2) if args.pps is None else args.pps
        mesh = write_klipper_mesh(args.output, src, profile=args.profile or "pkmcal", x_count=args.count,
                                  radius=args.radius, extrapolate=args.extrapolate, algo=args.algo, mesh_pps=pps)
        load = (f"paste {args.output} into printer.cfg (see the comment at its top), restart, then "
                f"BED_MESH_PROFILE LOAD={args.profile or 'pkmcal'}")
    ny, nx = mesh.shape
    stored = mesh.values[mesh.has_value]
    print(f"{args.output}: {args.format} mesh of {nx} x {ny} nodes, x {mesh.x[0]:g}..{mesh.x[-1]:g} mm, "
          f"y {mesh.y[0]:g}..{mesh.y[-1]:g} mm; {int(mesh.measured.sum())} from the map, "
          f"{int((~mesh.measured).sum())} padded/unprobed; z offsets {stored.min():+.3f}..{stored.max():+.3f} mm")
    print(f"load it: {load}")
    notes = plane_notes(src) if isinstance(src, Compensation) else []
    if notes:
        print(f"one plane: {notes[0]}")
        print(notes[1])
    print("only z: x-y corrections cannot go into a firmware mesh; apply them by rewriting the G-code"
          + (" (pkmcal compensate --xy-only with the same file)" if args.height is not None else ""))
    return 0


def _import(args) -> int:
    check_output(args.output, args.file, what="error map")
    check_output(_sidecar(args.output), args.file, what="error map's JSON sidecar")
    mesh = read_firmware_mesh(args.file, profile=args.profile, format=args.format)
    emap = mesh.to_error_map()
    if not emap.usable.any():
        ny, nx = mesh.shape
        raise ValueError(f"{args.file}: none of the {nx} x {ny} nodes of the map is a measurement (all are "
                         "unprobed or padded, e.g. RRF's bare 0): there is nothing to import; probe the bed "
                         "again, or check that the file is the map you meant")
    with writing(args.output, "error map"):
        emap.save(args.output)
    dev = emap.deviation[emap.usable]
    ny, nx = mesh.shape
    name = f" profile {mesh.profile!r}" if mesh.profile else ""
    print(f"{args.output}: z error map from {mesh.format}{name} of {args.file}: {nx} x {ny} nodes, "
          f"{int(emap.usable.sum())} measured, {int(np.sum(emap.flags == 'padded'))} padded, "
          f"{int(np.sum(emap.flags == 'unprobed'))} unprobed (masked); deviation {dev.min():+.3f}..{dev.max():+.3f} mm")
    print(f"metadata in {args.output}.json")
    return 0



def _pps(text: str) -> tuple[int, int]:
    try:
        parts = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--pps takes N or NX,NY (whole numbers), got {text!r}") from None
    if len(parts) not in (1, 2) or min(parts) < 0:
        raise argparse.ArgumentTypeError(f"--pps takes N or NX,NY (whole numbers >= 0), got {text!r}")
    return (parts[0], parts[-1])


def add_parser(sub) -> None:
    """Register ``pkmcal firmware`` on the subparsers of the main parser."""
    f = sub.add_parser("firmware", help="export the z map to RepRapFirmware/Klipper, or import a firmware mesh",
                       description="Firmware bed meshes hold z offsets only (one per x-y node); x-y corrections "
                                   "cannot be stored in them and go through G-code rewriting.")
    fs = f.add_subparsers(dest="firmware_command", required=True)

    e = fs.add_parser("export", help="write the z map of a saved compensation as a firmware mesh",
                      description="Sample the z correction (the value the firmware adds to z) on the firmware's "
                                  "mesh and write a RepRapFirmware heightmap.csv or a Klipper [bed_mesh] block. "
                                  "A mesh holds one plane: of a volumetric (version 2) compensation, name the "
                                  "plane with --height; the change of the correction with height is left out "
                                  "(the summary says by how much it changes over the calibrated heights).")
    e.add_argument("--map", metavar="FILE",
                   help="compensation JSON (version 1, one plane, or version 2, volumetric), or a z error map CSV "
                        "(rrf and klipper)")
    e.add_argument("--height", type=float, metavar="MM",
                   help="the plane [mm] of a volumetric (version 2) compensation to write, e.g. the first layer's "
                        "height or the work surface's: required for a version 2 file, refused for a version 1 "
                        "file or an error map")
    e.add_argument("--format", required=True, choices=["rrf", "klipper", "marlin-m425"],
                   help="target firmware: rrf or klipper (a z mesh from --map), or marlin-m425 (Marlin's backlash "
                        "compensation per stepper, towers A, B, C on a delta, from --backlash)")
    e.add_argument("--backlash", metavar="FILE",
                   help="marlin-m425: the backlash file written by pkmcal backlash SESSION -o backlash.json")
    e.add_argument("--smoothing", type=float, default=0.0, metavar="MM",
                   help="marlin-m425: M425 S, the distance over which Marlin spreads the take-up after a reversal "
                        "(default 0: all at once, the carriage where the calibration assumes it, best accuracy; "
                        "a few mm: a smoother print surface, the carriage lagging by the rest over that distance)")
    e.add_argument("--correction", type=float, default=1.0, metavar="F",
                   help="marlin-m425: M425 F, the share of the backlash applied, 0-1 (default 1: all of it)")
    e.add_argument("-o", "--output", required=True, metavar="FILE", help="file to write")
    e.add_argument("--spacing", type=float, metavar="MM",
                   help="rrf: node spacing [mm] (default: 21 nodes across, or the map's lattice)")
    e.add_argument("--max-points", type=int, default=None, metavar="N",
                   help=f"rrf: largest map the controller takes (default {RRF_MAX_POINTS}; 961 on some Duet 3)")
    e.add_argument("--radius", type=float, metavar="MM",
                   help="round bed: rrf writes nodes beyond the radius about the origin as unprobed; klipper "
                        "pads nodes beyond it from the mesh centre")
    e.add_argument("--count", type=int, metavar="N", help="klipper: nodes per axis (default 21)")
    e.add_argument("--profile", metavar="NAME", help="klipper: profile name (default pkmcal)")
    e.add_argument("--algo", choices=["lagrange", "bicubic"], help="klipper: interpolation (default: Klipper's "
                   "choice for the mesh size)")
    e.add_argument("--pps", type=_pps, metavar="N[,N]", help="klipper: mesh_pps (default 2,2)")
    e.add_argument("--extrapolate", action="store_true",
                   help="also write the fit outside the calibrated region (default: such nodes are unprobed "
                        "(rrf) or padded (klipper)), and allow a --height outside the calibrated heights")

    e.set_defaults(func=_export)

    i = fs.add_parser("import", help="read a heightmap.csv or a Klipper printer.cfg profile into a z error map",
                      description="Write the firmware's mesh as a pkmcal z error map CSV (and its .json sidecar); "
                                  "Klipper's round-bed padding and RRF's unprobed points are kept but masked.")
    i.add_argument("file", metavar="FILE", help="heightmap.csv, printer.cfg or a [bed_mesh NAME] block")
    i.add_argument("--profile", metavar="NAME", help="Klipper profile (default: the only one, else 'default')")
    i.add_argument("--format", choices=["rrf", "klipper"], help="skip the format recognition")
    i.add_argument("-o", "--output", required=True, metavar="map.csv", help="error map CSV to write")
    i.set_defaults(func=_import)
