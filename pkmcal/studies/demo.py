"""The demo: calibrate a simulated machine in z, x and y end to end and write a results folder.

``pkmcal demo --out DIR`` calls :func:`run_demo`. The folder holds:

- ``summary.md``: read this first (Table II beside the paper's, Table I's times, figures);
- ``table2.csv``: Table II as a tidy table (setup, direction, stage, scheme, mean_abs, max_abs,
  points, ratio_to_oracle); ``table2.md`` (the paper's layout beside the paper's numbers),
  ``table2.tex`` (LaTeX) and ``table2_paper_layout.csv``;
- ``figure_6`` to ``figure_9`` (PDF and PNG): before calibration with the fit residuals,
  after calibration, and the engraving verification before and after, as colour maps;
- ``figure_6_fitted`` (PDF and PNG): the paper's Figure 6 view, the measurement before
  calibration as 3-D surfaces above the fitted inverse error functions in gray;
- ``engraving_uncompensated.gcode``, ``engraving_compensated.gcode``: the engraving jobs;
- ``compensation_<scheme>.json``: the fitted compensations (eq. 11), usable with ``Compensation.load``;
- ``camera_intrinsics.json``: the camera calibration used for the x-y images;
- ``sessions/``: the raw sessions (calibration scans and one verification run per scheme);
- ``.pkmcal-output.json``: the mark of a demo's results folder (:mod:`pkmcal.common.outputs`):
  another command refuses to write into it, and the demo refuses another command's folder.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pkmcal.common.atomic import atomic_write
from pkmcal.common.checks import positive, whole
from pkmcal.common.outputs import claim_output_folder
from pkmcal.compensation import Compensation
from pkmcal.drivers.sim import open_sim_rig
from pkmcal.errormap import table2_frame
from pkmcal.export.plots import figure_6, figure_7, figure_8, figure_9, publication_style, save_figure
from pkmcal.export.table2 import PAPER_TABLE2_FULL, comparison_layout, paper_layout, to_markdown, write_table2
from pkmcal.sim.camera import render_calibration_views
from pkmcal.sim.oracle import OracleCompensation
from pkmcal.vision.intrinsics import calibrate_camera
from pkmcal.workflow.calibration import (fit_map, load_xy_maps, load_z_map, region_of, table2_rows, verify_xy, verify_z,
                                         xyz_compensation)
from pkmcal.workflow.engraving import verify_by_engraving
from pkmcal.workflow.procedures import XYScanSettings, ZScanSettings, discard_xy_images, run_xy_scan, run_z_scan
from pkmcal.workspace import CircularGrid
from pkmcal.workflow.xyprocess import process_xy_session

__all__ = ["PROTOCOLS", "DEFAULT_SCHEMES", "PAPER_TABLE2", "PAPER_TABLE1", "run_demo", "DemoResult", "camera_intrinsics",
           "XY_SCAN_Z_COMPENSATION"]

PROTOCOLS = {
    # coarse grids, one cycle: CI and a first look
    "quick": {"spacing": 20.0, "cycles": 1, "directions": "alternate", "verify_spacing": 10.0, "datum_touches": 5,
              "xy_spacing": 20.0, "xy_cycles": 1, "xy_verify_spacing": 15.0, "engrave_dpi": 300},
    # 10 mm grid, forward + reverse, verified on 5 mm (its run time not measured)
    "default": {"spacing": 10.0, "cycles": 2, "directions": "alternate", "verify_spacing": 5.0, "datum_touches": 10,
                "xy_spacing": 10.0, "xy_cycles": 2, "xy_verify_spacing": 5.0, "engrave_dpi": 600},
    # the paper's: 5 mm grid (2053 points), 3 forward + 3 reverse cycles, verified on 2.5 mm (8161 points)
    "paper": {"spacing": 5.0, "cycles": 6, "directions": "blocks", "verify_spacing": 2.5, "datum_touches": 10,
              "xy_spacing": 5.0, "xy_cycles": 6, "xy_verify_spacing": 2.5, "engrave_dpi": 1200},
}
DEFAULT_SCHEMES = ("cubic", "bicubic", "bilinear")
XY_SCAN_Z_COMPENSATION = "xy_scan_z_compensation.json"
"""The demo's file of the z compensation its x-y scan ran with (for ``pkmcal backlash --compensation``)."""

# The paper's Table II [mm]: (direction, stage) -> (mean abs, max abs) of the digital-indicator (z)
# and camera-laser (x, y) columns; all three columns, engraving included, are in
# pkmcal.export.table2.PAPER_TABLE2_FULL.
PAPER_TABLE2 = {(d, stage): v for (setup, d, stage), v in PAPER_TABLE2_FULL.items() if setup != "engraving"}
# The paper's Table I, for one cycle of 2053 points.
PAPER_TABLE1 = {"z_measurement_min": 61.0, "xy_measurement_min": 58.0, "image_processing_min": 23.0,
                "corner_detection_s_per_point": 0.531, "laser_localisation_s_per_point": 0.129}
PAPER_Z_CYCLE_MIN = PAPER_TABLE1["z_measurement_min"]
DATUM_NOTE = ("x, y: machine frame = board frame (u, v from its corner; square (i, j) white when i + j is even) "
              "aligned by a rigid least-squares fit over all points (datum)")


@dataclass
class DemoResult:
    """What :func:`run_demo` produced."""

    out: Path
    table2: pd.DataFrame
    files: list[Path] = field(default_factory=list)
    timings: dict = field(default_factory=dict)


def camera_intrinsics(rig, out: Path, seed: int):
    """Calibrate the simulated camera from views of a small chessboard, as an operator would; the
    intrinsics are saved as ``out/camera_intrinsics.json`` and returned."""

    views = render_calibration_views(rig.camera.spec, n_views=15, pattern_size=(9, 6), square=3.0,
                                     rng=np.random.default_rng(seed))
    # k3 fixed: the views do not reach the image corners, where a free k3 is unconstrained
    # (0.03 px RMS on the views, yet pixels off by 10 px in the corners).
    intr = calibrate_camera(views, pattern_size=(9, 6), square=3.0, flags=cv2.CALIB_FIX_K3)
    intr.save(out / "camera_intrinsics.json")
    return intr


def run_demo(out, *, machine="paper_like", protocol: str = "default", spacing: float | None = None,
             cycles: int | None = None, schemes=DEFAULT_SCHEMES, seed: int | None = None, xy: bool = True,
             keep_images: bool = False, resume: bool = False, progress: bool = True,
             engrave: bool = True, force: bool = False, image_storage: str = "full",
             crop_px: int = 480) -> DemoResult:
    """Calibrate a simulated machine (z, then x and y) and verify it; write the results folder.

    Parameters
    ----------
    out : path
        Results folder (created and marked as a demo's). A folder holding an
        earlier run is refused unless ``resume=True``, which continues its
        sessions; so is a folder that another command made, or one that is not
        empty and unmarked, unless ``force=True``.
    machine : str or MachineSpec
        Preset name or TOML file.
    protocol : {"quick", "default", "paper"}
    spacing, cycles : optional overrides of the protocol's calibration grid
        spacing [mm] and cycle count (z and x-y); verification grids are half the spacing.
    schemes : sequence of str
        Fitting schemes to compare (each is verified on its own run), plus the oracle.
    xy : bool
        Also run the camera-laser x-y calibration (needs a camera on the rig).
    keep_images : bool
        Keep the verification runs' images (the calibration scan's are kept as ``image_storage`` says).
    image_storage : {"full", "crop", "none"}
        How the x-y calibration scan stores its images
        (:data:`pkmcal.workflow.procedures.IMAGE_STORAGE`; ``"none"``: deleted once processed).
    crop_px : int
        Side of the square kept around the spot with ``image_storage="crop"`` [px].
    engrave : bool
        Also verify by engraving (needs ``xy``): a sheet engraved without and one with the best
        x-y compensation, scanned (simulated scanner at the protocol's resolution) and processed.
    seed : int, optional
        Noise seed (a whole number >= 0); default the machine's.
    force : bool
        Write into ``out`` even if another command made it (``--force``).

    Raises
    ------
    pkmcal.common.outputs.OutputFolderError
        ``out`` belongs to another command (see ``force``).
    pkmcal.session.SessionMismatchError
        On resume, a session of ``out`` was measured with another machine, seed or plan:
        the message names the field.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    p = dict(PROTOCOLS[protocol])
    if spacing is not None:
        p["spacing"] = p["xy_spacing"] = positive(spacing, "--spacing", unit="mm", hint="of the calibration grid")
        p["verify_spacing"] = p["xy_verify_spacing"] = p["spacing"] / 2
    if cycles is not None:
        p["cycles"] = p["xy_cycles"] = whole(cycles, "--cycles", minimum=1)
    if seed is not None:
        seed = whole(seed, "--seed", minimum=0, hint="the seed of the simulated noise")
    try:                                # checked before anything is measured
        xy_settings = XYScanSettings(image_storage=image_storage, crop_px=crop_px)
    except ValueError as exc:
        raise ValueError(f"--image-storage / --crop-px: {exc}") from None
    out = Path(out)
    if (out / "sessions").exists() and not resume:
        raise FileExistsError(f"results folder '{out}' already holds a demo run; choose another --out, "
                              "or pass --resume to continue it")
    t0 = time.perf_counter()
    rig = open_sim_rig(machine, seed=seed)
    # A results folder of an older pkmcal has no mark; its sessions/ tell it is a demo's.
    claim_output_folder(out, "demo", force=force, legacy=lambda folder: (folder / "sessions").is_dir())
    spec = rig.world.spec
    xy = xy and rig.camera is not None
    settings = ZScanSettings(datum_touches=p["datum_touches"])
    grid = CircularGrid(spec.workspace_radius, p["spacing"])
    fine = CircularGrid(spec.workspace_radius, p["verify_spacing"])
    sessions = out / "sessions"
    files: list[Path] = []
    timings: dict[str, float] = {}

    # ---- z: scan, fit, verify (section 2.1)
    run_z_scan(rig, sessions / "z", grid, cycles=p["cycles"], directions=p["directions"], settings=settings,
               resume=resume, progress=progress)
    emap = load_z_map(sessions / "z")
    rows = [table2_rows(emap, "before", "none")]
    zfit = {name: fit_map(emap, name) for name in schemes}
    zcomps: dict[str, object] = {name: Compensation(z=f, region=region_of(emap), meta={"z_scheme": name})
                                 for name, f in zfit.items()}
    zcomps["oracle"] = OracleCompensation(rig.world)
    t = time.perf_counter()
    timings["wall_z_scan_s"] = t - t0
    z_after = {}
    for name, comp in zcomps.items():
        z_after[name] = verify_z(rig, comp, fine, sessions / f"verify_z_{name}", settings=settings,
                                 resume=resume, progress=progress)
        rows.append(table2_rows(z_after[name], "after", name))
    timings["wall_z_verify_s"] = time.perf_counter() - t
    timings["sim_z_scan_s"] = float(emap.meta.get("measurement_time_s") or 0.0)

    # ---- x-y: camera intrinsics, scan with the z compensation on, process, fit, verify (section 2.2)
    maps_before = {"z": emap}
    fitted = {"z": zfit.get("cubic", next(iter(zfit.values()))).predict(emap.points[:, :2])}
    after_maps = {"z": z_after.get("cubic", next(iter(z_after.values())))}
    comps: dict[str, object] = dict(zcomps)
    if xy:
        t = time.perf_counter()
        out.mkdir(parents=True, exist_ok=True)
        intr = camera_intrinsics(rig, out, seed=spec.seed)
        files.append(out / "camera_intrinsics.json")
        square = float(rig.camera.board.square)  # the printed board's nominal square, known to the operator
        xgrid = CircularGrid(spec.workspace_radius, p["xy_spacing"])
        xfine = CircularGrid(spec.workspace_radius, p["xy_verify_spacing"])
        z_for_xy = zcomps[schemes[0]]
        run_xy_scan(rig, sessions / "xy", xgrid, cycles=p["xy_cycles"], directions=p["directions"],
                    z_compensation=z_for_xy, resume=resume, progress=progress,
                    settings=xy_settings)
        # The z compensation the x-y scan ran with: the session names it by its hash (metadata.json,
        # identity.compensation), and pkmcal backlash --compensation needs the file to know the commands.
        z_for_xy.save(out / XY_SCAN_Z_COMPENSATION)
        files.append(out / XY_SCAN_Z_COMPENSATION)
        timings["wall_xy_scan_s"] = time.perf_counter() - t
        t = time.perf_counter()
        reprocess = (sessions / "xy" / "images").is_dir()
        if image_storage == "none" and reprocess:
            # Processed (xy_results.csv), then the images deleted; the maps are then built from the
            # results table, as a resumed run (no images left) builds them: the same numbers to the
            # last digit, so that its verification sessions resume with the same compensation.
            process_xy_session(sessions / "xy", intrinsics=intr, square=square, progress=progress)
            discard_xy_images(sessions / "xy")
            reprocess = False
        ex, ey, datum = load_xy_maps(sessions / "xy", square=square, intrinsics=intr, reprocess=reprocess,
                                     progress=progress, positions_path=sessions / "xy" / "xy_positions.csv")
        timings["wall_xy_processing_s"] = time.perf_counter() - t
        timings["sim_xy_scan_s"] = float(ex.meta.get("measurement_time_s") or 0.0)
        rows += [table2_rows(ex, "before", "none"), table2_rows(ey, "before", "none")]
        maps_before.update(x=ex, y=ey)
        comps = {name: xyz_compensation(ex, ey, emap, name) for name in schemes}
        comps["oracle"] = OracleCompensation(rig.world, directions=(0.0, 0.0, 0.0))
        if xgrid.spacing == grid.spacing:
            for a, m in (("x", ex), ("y", ey)):
                fitted[a] = comps["cubic" if "cubic" in comps else schemes[0]].fitters[a].predict(
                    m.physical[:, :2]) if m.physical is not None else None
        t = time.perf_counter()
        xy_after = {}
        for name, comp in comps.items():
            xy_after[name] = verify_xy(rig, comp, xfine, sessions / f"verify_xy_{name}", square=square,
                                       intrinsics=intr, keep_images=keep_images, resume=resume, progress=progress)
            rows += [table2_rows(xy_after[name][0], "after", name), table2_rows(xy_after[name][1], "after", name)]
        timings["wall_xy_verify_s"] = time.perf_counter() - t
        shown = "cubic" if "cubic" in xy_after else schemes[0]
        after_maps.update(x=xy_after[shown][0], y=xy_after[shown][1])
        timings["datum_rotation_deg"] = datum.rotation
        timings["datum_scale"] = datum.scale
    engraved = {}
    if xy and engrave:
        # ---- verification by engraving (section 3.3): the same machine, a real job, a second instrument

        t = time.perf_counter()
        xy_rank = table2_frame([r for r in rows if r["stage"] == "after" and r["scheme"] != "oracle"
                                and r["direction"] in ("x", "y")])
        best_xy = str(xy_rank.groupby("scheme")["mean_abs"].mean().idxmin())
        for stage, comp, k in (("before", None, 7), ("after", comps[best_xy], 8)):
            res = verify_by_engraving(rig, comp, dpi=p["engrave_dpi"], seed=spec.seed + k)
            engraved[stage] = res
            rows += res.table2_rows(stage, "none" if comp is None else best_xy)
            name = out / f"engraving_{'uncompensated' if comp is None else 'compensated'}.gcode"
            out.mkdir(parents=True, exist_ok=True)
            atomic_write(name, res.gcode)
            files.append(name)
        timings["wall_engraving_s"] = time.perf_counter() - t
        timings["engraving_scheme"] = best_xy
        timings["engraving_points"] = int(len(engraved["after"].nominal))
        timings["engraving_registration"] = {st: engraved[st].registration for st in engraved}
    for name, comp in comps.items():
        if isinstance(comp, Compensation):
            comp.save(out / f"compensation_{name}.json")
            files.append(out / f"compensation_{name}.json")

    table = table2_frame(rows)
    order = {"z": 0, "x": 1, "y": 2}
    setups = {"indicator": 0, "camera_laser": 1, "engraving": 2}
    table = table.sort_values(["setup", "direction", "stage"], key=lambda s: s.map(setups) if s.name == "setup"
                              else s.map(order) if s.name == "direction" else s.map({"before": 0, "after": 1}),
                              kind="stable").reset_index(drop=True)
    oracle = table[(table["stage"] == "after") & (table["scheme"] == "oracle")].set_index(
        ["setup", "direction"])["mean_abs"]
    table["ratio_to_oracle"] = [r.mean_abs / oracle[(r.setup, r.direction)]
                                if r.stage == "after" and (r.setup, r.direction) in oracle.index else np.nan
                                for r in table.itertuples()]
    files += write_table2(table, out)

    t = time.perf_counter()
    figures = _figures(out, maps_before, fitted, after_maps, engraved)
    files += figures
    timings["wall_figures_s"] = time.perf_counter() - t
    timings["wall_total_s"] = time.perf_counter() - t0
    atomic_write(out / "summary.md", _summary(spec, protocol, p, grid, fine, table, timings, xy, figures, engraved))
    files.append(out / "summary.md")
    rig.close()
    return DemoResult(out=out, table2=table, files=files, timings=timings)


def _usable(m) -> np.ndarray:
    return np.where(m.usable, m.deviation, np.nan)


def _figures(out: Path, before: dict, fitted: dict, after: dict, engraved: dict) -> list[Path]:
    """Figures 6 to 9 as PDF and PNG: ``figure_6`` (before calibration and the fit residuals, maps),
    ``figure_6_fitted`` (the paper's view: measured surfaces above the fitted functions in gray)
    and ``figure_7`` (after), one panel per direction measured; ``figure_8`` and ``figure_9`` (the
    engraving verification before and after) when the sheets were engraved."""
    files = []
    dirs = [d for d in ("x", "y", "z") if d in before]
    notes = ["z: height above the table; zero at the grid centre, touched without compensation (datum)"]
    if "x" in before:
        notes.insert(0, DATUM_NOTE)
    note = "\n".join(notes)
    with publication_style():
        # Colour maps read better than the paper's 3-D surfaces once x and y are drawn
        # beside z; figure_6/figure_7(kind="surface") draw the paper's style.
        pts = {d: before[d].points[:, :2] for d in dirs}
        fit = {d: np.where(before[d].usable, fitted[d], np.nan) for d in dirs if fitted.get(d) is not None}
        measured = {d: _usable(before[d]) for d in dirs}
        files += save_figure(figure_6(pts, measured, fit, kind="map", note=note), out / "figure_6")
        if fit:  # the paper's Figure 6: the fitted functions in gray, below the measured surfaces
            files += save_figure(figure_6(pts, measured, fit, kind="surface", note=note,
                                          title="Measurement before calibration and fitted functions (gray)"),
                                 out / "figure_6_fitted")
        fig7 = figure_7({d: after[d].points[:, :2] for d in dirs}, {d: _usable(after[d]) for d in dirs}, kind="map",
                        note=note)
        files += save_figure(fig7, out / "figure_7")
        enote = ("engraved points found on the scanned sheet, registered to the nominal grid\n"
                 "by a rigid least-squares fit; deviation = nominal - found")
        for stage, fn, stem in (("before", figure_8, "figure_8"), ("after", figure_9, "figure_9")):
            if stage not in engraved:
                continue
            res = engraved[stage]
            fig = fn(res.nominal, {"x": _usable(res.error_x), "y": _usable(res.error_y)}, note=enote)
            files += save_figure(fig, out / stem)
    return files


def _md_table(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            cells.append("" if isinstance(v, float) and np.isnan(v) else
                         f"{v:.4f}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _best(table: pd.DataFrame, direction: str, setup: str | None = None) -> pd.Series:
    setup = setup or ("indicator" if direction == "z" else "camera_laser")
    a = table[(table["stage"] == "after") & (table["scheme"] != "oracle") & (table["direction"] == direction)
              & (table["setup"] == setup)]
    return a.sort_values("mean_abs").iloc[0]


def _summary(spec, protocol, p, grid, fine, table, timings, xy, figures, engraved) -> str:
    dirs = [d for d in ("z", "x", "y") if d in set(table["direction"])]
    lines = []
    for d in dirs:
        setup = "indicator" if d == "z" else "camera_laser"
        b = table[(table["direction"] == d) & (table["stage"] == "before") & (table["setup"] == setup)].iloc[0]
        best = _best(table, d)
        lines.append(f"- **{d}** ({setup.replace('_', '-')}): mean absolute deviation {b.mean_abs:.3f} mm before, "
                     f"{best.mean_abs:.4f} mm after with `{best.scheme}` ({best.ratio_to_oracle:.2f} x the oracle); "
                     f"the paper: {PAPER_TABLE2[(d, 'before')][0]:.3f} -> {PAPER_TABLE2[(d, 'after')][0]:.3f} mm.")
    eng_note = ""
    if engraved:
        for d in ("x", "y"):
            b = table[(table["setup"] == "engraving") & (table["direction"] == d) & (table["stage"] == "before")]
            a = table[(table["setup"] == "engraving") & (table["direction"] == d) & (table["stage"] == "after")]
            pb, pa = PAPER_TABLE2_FULL[("engraving", d, "before")], PAPER_TABLE2_FULL[("engraving", d, "after")]
            lines.append(f"- **{d}** (engraving, {timings['engraving_points']} points): {b.mean_abs.iloc[0]:.3f} mm "
                         f"before, {a.mean_abs.iloc[0]:.4f} mm after with `{timings['engraving_scheme']}`; the paper: "
                         f"{pb[0]:.3f} -> {pa[0]:.3f} mm.")
        regs = []
        for stage, res in engraved.items():
            r = res.registration
            regs.append(f"| {stage} | {r.rotation_deg:.3f} | {r.sx:.5f} | {r.sy:.5f} | {r.rms:.4f} |")
        eng_note = ("\n## Engraving verification\n\nTwo sheets engraved with a 4 mm grid of dots (uncompensated, "
                    f"then compensated with `{timings['engraving_scheme']}`), scanned at {p['engrave_dpi']} dpi "
                    "(simulated flatbed scanner, its own distortion removed with a scan of a reference grid), "
                    "every dot found by image processing and matched to its nominal point. The sets are registered "
                    "by a rigid least-squares fit (rotation and translation, as the paper); the scale of a similarity "
                    "fit is reported, not applied: a scale error of the calibration (a misprinted board) shows "
                    "there.\n\n| sheet | rotation [deg] | scale x | scale y | rms after rigid fit [mm] |\n"
                    "|---|---|---|---|---|\n" + "\n".join(regs) + "\n\nG-code: `engraving_uncompensated.gcode`, "
                    "`engraving_compensated.gcode`.\n")
    comp = comparison_layout(table)
    shown = ", ".join(f"{k.replace('_', '-')}: `{v}`" for k, v in comp.attrs["schemes"].items() if v)
    z_min = timings["sim_z_scan_s"] / p["cycles"] / 60.0
    scale_z = 2053 / grid.size
    times = [f"| z measurement, one cycle | {z_min:.1f} min ({grid.size} points; "
             f"{z_min * scale_z:.0f} min for 2053) | {PAPER_TABLE1['z_measurement_min']:.0f} min |"]
    if xy:
        n_xy = CircularGrid(spec.workspace_radius, p["xy_spacing"]).size
        xy_min = timings["sim_xy_scan_s"] / p["xy_cycles"] / 60.0
        per_pair = timings["wall_xy_processing_s"] / max(n_xy * p["xy_cycles"], 1)
        times += [f"| x-y measurement, one cycle | {xy_min:.1f} min ({n_xy} points; {xy_min * 2053 / n_xy:.0f} "
                  f"min for 2053) | {PAPER_TABLE1['xy_measurement_min']:.0f} min |",
                  f"| image processing, one cycle of 2053 points (all cores) | {per_pair * 2053:.0f} s | "
                  f"{PAPER_TABLE1['image_processing_min']:.0f} min |",
                  f"| image processing per grid point (corners + laser spot, all cores) | {per_pair * 1000:.1f} ms "
                  f"| {PAPER_TABLE1['corner_detection_s_per_point'] + PAPER_TABLE1['laser_localisation_s_per_point']:.3f}"
                  " s |"]
    if engraved:
        times.append(f"| engraving verification, two sheets (engrave, scan, find {timings['engraving_points']} "
                     f"dots each) | {timings['wall_engraving_s']:.0f} s | not given |")
    figs = [f"![{f.stem}]({f.name})" for f in figures if f.suffix == ".png"]
    xy_note = ""
    if xy:
        xy_note = (f"\nThe board frame was aligned to the machine frame by a rigid least-squares fit over all points "
                   f"(rotation {timings['datum_rotation_deg']:.3f} deg; the similarity scale of the same fit, "
                   f"{timings['datum_scale']:.5f}, is reported and not applied: a misprinted board shows there).\n")
    engr = (f"; engraving on a 4 mm grid, scanned at {p['engrave_dpi']} dpi" if engraved else "")
    return f"""# pkmcal demo: calibration of the simulated machine `{spec.name}`

{spec.description}

Protocol `{protocol}`: z on a {p['spacing']} mm grid ({grid.size} points, radius {grid.radius} mm),
{p['cycles']} cycle(s) ({p['directions']}), verified on {p['verify_spacing']} mm ({fine.size} points);
{"x-y on a " + str(p['xy_spacing']) + " mm grid, " + str(p['xy_cycles']) + " cycle(s), verified on "
 + str(p['xy_verify_spacing']) + " mm" if xy else "no x-y calibration (no camera)"}{engr}. One verification run per
scheme. The `oracle` inverts the simulator's true error exactly: its row is the noise floor.

## Result

{chr(10).join(lines)}
{xy_note}{eng_note}
## Table II [mm], in the paper's layout, beside the paper's

After-calibration cells show the best scheme of each setup ({shown}); the paper's are its cubic.
Its camera-laser after-values include the black-square bias of its laser spot locator (section 4),
and its engraving after-values a 3 % shrinkage of its printed board in y.

{to_markdown(comp)}
Also as `table2.md`, `table2.tex` (LaTeX, booktabs) and `table2_paper_layout.csv`.

Every scheme (`table2.csv`, tidy):

{_md_table(table)}

## Table I: times

| step | pkmcal (simulated machine time; computer time) | paper |
|---|---|---|
{chr(10).join(times)}

Wall time of this run: {timings['wall_total_s']:.0f} s.

## Figures

Figure 6: deviations before calibration and the residual of the fitted cubic; `figure_6_fitted`: the
paper's view of it, the deviations as surfaces above the fitted cubic in gray. Figure 7: after
calibration with the cubic (the paper's scheme).{" Figures 8 and 9: the engraving verification before and after calibration." if engraved else ""}

{chr(10).join(figs)}

Files: `table2.*`, the figures as PDF and PNG, `compensation_<scheme>.json`, raw sessions in `sessions/`.
"""
