"""Volumetric calibration studies: verification at many heights, by ground truth, on a simulated machine.

A single-plane calibration is exact at its plane only; a volumetric one should hold between and around
its planes. :func:`verify_heights` measures that: for each compensation and each verification height it
drives the simulated machine along the verification path at that height (its backlash, repeatability and
motion are real) and records the true deviation of the tool at every stop — the x-y path of the
camera-laser verification and the z path of the indicator verification, without instrument noise.

The x-y frame is fixed once, at the lowest verification height: a rigid fit of the true positions onto
the targets there (the board datum of the calibration plane), applied unchanged at every other height.
A datum per height would remove the *lean* (a uniform x-y shift that grows with height), which is
exactly the error a volumetric calibration must correct.

Everything here reads the simulator's truth and is for studies and benchmarks only (:mod:`pkmcal.studies.truth`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from pkmcal.common.atomic import atomic_write
from pkmcal.common.checks import positive, whole
from pkmcal.common.outputs import claim_output_folder
from pkmcal.compensation import Compensation, Region
from pkmcal.drivers import open_sim_rig
from pkmcal.export.plots import figure_error_vs_height, save_figure
from pkmcal.export.table2 import to_markdown, write_height_table
from pkmcal.errormap import TABLE2_COLUMNS, ErrorMap
from pkmcal.sim.oracle import OracleCompensation
from pkmcal.volumetric import PlaneMaps, plane_compensation
from pkmcal.volumetric.blend import fit_blend, fit_plane, plane_region
from pkmcal.volumetric.carriage import fit_carriage
from pkmcal.volumetric.hybrid import fit_hybrid3d
from pkmcal.workflow.planes import PlaneSetup, load_planes, measure_planes, plane_folder, plane_lean
from pkmcal.workflow.procedures import run_xy_scan
from pkmcal.studies.demo import PROTOCOLS, DemoResult, camera_intrinsics
from pkmcal.studies.truth import true_verification
from pkmcal.vision.datum import fit_rigid
from pkmcal.workspace import CircularGrid

__all__ = ["HEIGHT_COLUMNS", "VOLUMETRIC_SCHEMES", "verify_heights", "height_rows", "ratio_to_oracle",
           "single_plane_oracle", "plane_setups", "fit_volumetric", "verification_heights", "run_volumetric_demo"]

HEIGHT_COLUMNS = [*TABLE2_COLUMNS, "height"]
"""Columns of the per-height Table II: the tidy Table II's, plus the verification height [mm]."""

_SETUP = {"x": "camera_laser", "y": "camera_laser", "z": "indicator"}


def height_rows(maps: Mapping[str, ErrorMap], stage: str, scheme: str, height: float) -> list[dict]:
    """Per-height Table II rows (one per direction) from verification maps.

    Parameters
    ----------
    maps : mapping {direction: ErrorMap}
    stage : {"before", "after"}
    scheme : str
    height : float
        The verification height [mm].

    Returns
    -------
    list of dict with the keys of :data:`HEIGHT_COLUMNS`.
    """
    rows = []
    for d, m in maps.items():
        st = m.stats()
        rows.append({"setup": _SETUP[d], "direction": d, "stage": stage, "scheme": scheme,
                     "mean_abs": float(st["mean_abs"]), "max_abs": float(st["max_abs"]),
                     "points": int(m.usable.sum()), "height": float(height)})
    return rows


def _realign(maps: dict, T) -> dict:
    """x-y maps re-expressed with the fixed datum ``T`` (world -> calibration frame)."""
    out = dict(maps)
    if "x" not in maps and "y" not in maps:
        return out
    ref = maps.get("x") or maps.get("y")
    phys = T.machine_from_board(ref.physical[:, :2])
    target = ref.points[:, :2]
    for k, a in enumerate("xy"):
        if a in maps:
            m = maps[a]
            physical = np.column_stack([phys, m.points[:, 2]])
            out[a] = ErrorMap(a, m.points, target[:, k] - phys[:, k], m.spread, m.count, m.rejected, m.flags,
                              {**m.meta, "xy_datum": "fixed at the lowest height", "datum": T.to_dict()}, physical)
    return out


def verify_heights(rig, compensations: Mapping[str, object], radius: float, spacing: float,
                   heights: Sequence[float], *, cycles: int = 1, directions=("x", "y", "z"),
                   extrapolate: bool = False, before: bool = True, progress: bool = False,
                   tool: str | None = "laser", center=(0.0, 0.0), datum=(0.0, 0.0)) -> pd.DataFrame:
    """The true error of each compensation at each height: the per-height Table II. Ground truth.

    Parameters
    ----------
    rig : Rig
        A simulated rig (:func:`pkmcal.drivers.open_sim_rig`).
    compensations : mapping {name: compensation}
        What to verify: single-plane :class:`~pkmcal.compensation.Compensation`,
        :class:`~pkmcal.volumetric.VolumetricCompensation`, ``"oracle"`` (the exact inverse for each path,
        :func:`pkmcal.studies.truth.oracle_compensations`), or a mapping ``{"xy": ..., "z": ...}``.
    radius, spacing : float
        The verification grid at each height [mm].
    center : (2,) floats
        The grid's centre [mm]: (spacing / 2, spacing / 2) with a smaller radius puts every verification
        point between the points of a calibration grid of the same spacing.
    datum : (2,) floats
        x-y of the z datum touches [mm] on z = 0: the calibration's datum point (its grid centre).
    heights : sequence of float
        Verification heights [mm], the lowest first or not: the x-y datum is fixed at the lowest.
    cycles : int
        Passes over the grid per path.
    directions : iterable of {"x", "y", "z"}
    extrapolate : bool
        Passed to the compensations (heights outside their calibrated volume).
    before : bool
        Also verify the uncompensated machine (rows with stage "before", scheme "none").
    tool : {None, "laser", "work"}
        Whose x-y position is verified: the laser spot by default, the instrument the x-y maps were
        measured with (the paper's protocol); "work" for the working tool. z is the indicator's tip.

    Returns
    -------
    pandas.DataFrame
        Columns :data:`HEIGHT_COLUMNS`, one row per scheme, direction and height.
    """
    hs = sorted(float(h) for h in heights)
    if not hs:
        raise ValueError("verify_heights: give at least one verification height")
    runs = ({"none": None} if before else {}) | dict(compensations)
    rows: list[dict] = []
    for name, comp in runs.items():
        T = None
        for h in hs:
            grid = CircularGrid(radius, spacing, z=h, center=tuple(center))
            maps = true_verification(rig, comp, grid, cycles=cycles, directions=directions, xy_datum=None,
                                     extrapolate=extrapolate, progress=progress, tool=tool, datum=datum)
            if "x" in maps or "y" in maps:
                ref = maps.get("x") or maps.get("y")
                if T is None:
                    ok = np.isfinite(ref.physical[:, :2]).all(axis=1)
                    T = fit_rigid(ref.physical[ok, :2], ref.points[ok, :2])
                maps = _realign(maps, T)
            rows += height_rows(maps, "before" if comp is None else "after", name, h)
    return pd.DataFrame(rows, columns=HEIGHT_COLUMNS)


def ratio_to_oracle(table: pd.DataFrame, oracle: str = "oracle") -> pd.DataFrame:
    """``table`` with a ``ratio_to_oracle`` column: each "after" row's mean abs over the oracle's at the same
    direction and height (NaN where there is no oracle row)."""
    o = table[(table["stage"] == "after") & (table["scheme"] == oracle)].set_index(["direction", "height"])["mean_abs"]
    t = table.copy()
    t["ratio_to_oracle"] = [r.mean_abs / o[(r.direction, r.height)]
                            if r.stage == "after" and (r.direction, r.height) in o.index else np.nan
                            for r in t.itertuples()]
    return t


def single_plane_oracle(rig, radius: float, *, spacing: float = 2.5, height: float = 0.0,
                        scheme: str = "bicubic") -> Compensation:
    """The best that any single-plane calibration can do: the simulator's exact inverse on one plane,
    as a 2-D compensation applied at every height. Ground truth.

    The oracle's deviation (x-y path: mid-backlash carriages) is sampled on a fine lattice of the plane
    and fitted per direction in the form of eq. 11, so that at ``height`` it matches the oracle to the
    fit's accuracy (micrometres at 2.5 mm) and above or below it shows what one plane cannot hold.

    Parameters
    ----------
    rig : Rig
        A simulated rig.
    radius : float
        The calibrated circle [mm].
    spacing : float
        Sample spacing [mm].
    height : float
        The calibration plane [mm].
    scheme : str
        2-D fitting scheme of the samples.
    """
    world = getattr(rig, "world", None)
    if world is None:
        raise ValueError("single_plane_oracle needs a simulated rig (pkmcal.drivers.open_sim_rig)")
    oracle = OracleCompensation(world, directions=(0.0, 0.0, 0.0))
    comp = plane_compensation(oracle.command_from_physical, Region((0.0, 0.0), float(radius)), float(height),
                              scheme=scheme, spacing=spacing)
    comp.meta.update({"scheme": "single-plane oracle", "source": "truth"})
    return comp


VOLUMETRIC_SCHEMES = ("blend-linear", "blend-cubic", "carriage", "hybrid3d")
"""The volumetric schemes :func:`fit_volumetric` builds (the cubic blend needs three planes or more)."""


def plane_setups(heights: Sequence[float], *, thickness: float = 12.0, plate: str = "P1") -> list[PlaneSetup]:
    """The planes of a volumetric calibration: the bare table for height 0, the plate on gauge-block stacks
    of ``height - thickness`` for the others.

    Parameters
    ----------
    heights : sequence of float
        Plane heights above the table [mm]; 0 is the table, any other must be at least ``thickness``
        (the plate laid on the table).
    thickness : float
        The plate's measured thickness [mm].
    plate : str
        The plate's id.

    Raises
    ------
    ValueError
        A height between 0 and the plate's thickness (no stack can set it), or negative.
    """
    out = []
    for h in heights:
        h = float(h)
        if h == 0.0:
            out.append(PlaneSetup("table"))
        elif h >= thickness:
            out.append(PlaneSetup("plate", stack=round(h - thickness, 6), thickness=thickness, plate=plate))
        else:
            raise ValueError(f"plane height {h:g} mm: the plate alone is {thickness:g} mm thick, so a plane between "
                             f"0 and {thickness:g} mm cannot be set; use 0 (the table) or at least {thickness:g} mm")
    return out


def fit_volumetric(planes: Sequence[PlaneMaps], nominal, *, schemes: Sequence[str] = VOLUMETRIC_SCHEMES,
                   scheme_2d: str = "bicubic", single_plane: bool = True, z_range=None) -> dict:
    """The volumetric compensations of ``schemes`` fitted to the same planes, and the single-plane one.

    Parameters
    ----------
    planes : sequence of PlaneMaps
        Two or more planes with x, y and z maps.
    nominal : DeltaGeometry
        The controller's geometry (for the carriage and hybrid schemes).
    schemes : sequence of str
        Among :data:`VOLUMETRIC_SCHEMES`; "blend-cubic" is skipped with fewer than three planes.
        ``"carriage-cv"``: the carriage scheme with its smoothing chosen by leaving each plane out
        (``fit_carriage(smoothing="cv")``, three planes or more; skipped with fewer).
        ``"carriage-ml"``: the carriage scheme with the common z field's prior size estimated from the
        data (``fit_carriage(field_sigma_z="ml")``, three planes or more; skipped with fewer).
    scheme_2d : str
        The 2-D scheme of the per-plane fits and residuals.
    single_plane : bool
        Also the single-plane calibration of the lowest plane (eq. 11, the paper's method), as
        ``"single-plane"``: what a calibration of one plane gives at every height.
    z_range : (lo, hi), optional
        The machine's z range [mm] (planes outside it are refused).

    Returns
    -------
    dict {name: compensation}
    """
    planes = sorted(planes, key=lambda p: p.height)
    out = {}
    for name in schemes:
        if name == "blend-linear":
            out[name] = fit_blend(planes, scheme_2d, "linear", z_range=z_range)
        elif name == "blend-cubic":
            if len(planes) >= 3:
                out[name] = fit_blend(planes, scheme_2d, "cubic", z_range=z_range)
        elif name == "carriage":
            out[name] = fit_carriage(planes, nominal, residual=scheme_2d, z_range=z_range)
        elif name == "carriage-cv":
            if len(planes) >= 3:
                out[name] = fit_carriage(planes, nominal, residual=scheme_2d, z_range=z_range,
                                         smoothing="cv")
        elif name == "carriage-ml":
            if len(planes) >= 3:
                out[name] = fit_carriage(planes, nominal, residual=scheme_2d, z_range=z_range,
                                         field_sigma_z="ml")
        elif name == "hybrid3d":
            out[name] = fit_hybrid3d(planes, nominal, scheme_2d, z_range=z_range)
        else:
            raise ValueError(f"unknown volumetric scheme {name!r}; choose among {', '.join(VOLUMETRIC_SCHEMES)} "
                             "or 'carriage-cv', 'carriage-ml'")
    if single_plane:
        low = planes[0]
        out["single-plane"] = Compensation(**fit_plane(low, scheme_2d), region=plane_region(low),
                                           meta={"scheme": scheme_2d, "height": low.height,
                                                 "note": "single-plane calibration of the lowest plane"})
    return out


def verification_heights(planes: Sequence[float], step: float = 25.0, above: float = 20.0) -> list[float]:
    """Heights to verify a volumetric calibration at: every ``step`` mm from the lowest plane to the top one,
    the planes themselves and the half-way heights between them, and ``above`` mm over the top plane
    (which needs extrapolation)."""
    hs = sorted(float(h) for h in planes)
    lo, hi = hs[0], hs[-1]
    out = set(hs) | {round((a + b) / 2, 6) for a, b in zip(hs, hs[1:])}
    out |= {round(lo + k * step, 6) for k in range(int((hi - lo) // step) + 1)}
    if above:
        out.add(hi + float(above))
    return sorted(out)


def run_volumetric_demo(out, *, machine="paper_like", heights=(0.0, 100.0, 200.0), protocol: str = "default",
                        spacing: float | None = None, cycles: int | None = None, seed: int | None = None,
                        schemes: Sequence[str] = VOLUMETRIC_SCHEMES, resume: bool = False, progress: bool = True,
                        force: bool = False) -> DemoResult:
    """Calibrate a simulated machine in a volume: measure several planes, fit, verify at many heights.

    The operator's steps, on the twin: the camera's intrinsics; then for each plane (the table for 0, the
    plate on gauge-block stacks for the others, placed against the stops by the simulated operator) the
    z scan and the camera-laser x-y scan, each in its own session (``out/sessions``); the planes' maps
    with one x-y datum (so the lean is kept) and absolute z (:func:`pkmcal.workflow.planes.load_planes`);
    the volumetric schemes and the single-plane calibration of the lowest plane, each saved
    (``compensation_<scheme>.json``: version 2 for the volumetric ones); the verification by ground truth
    at the planes, half-way between them, every 25 mm and 20 mm above the top plane (extrapolated); and
    the camera-laser verification (images, the real procedure) of the best scheme on the plane half-way
    between the two lowest. Writes the per-height Table II (``table2_heights.*``), the figure of error
    against height (``figure_error_vs_height.pdf/.png``), the lean per plane (``lean.csv``) and
    ``summary.md``.

    Parameters
    ----------
    out : path
        Results folder (marked as a demo's; see :func:`pkmcal.studies.demo.run_demo`).
    machine : str or MachineSpec
    heights : sequence of float
        Plane heights [mm], at least two: 0 is the table, the others a 12 mm plate on stacks.
    protocol : {"quick", "default", "paper"}
        Grid spacing and cycles of each plane, as the single-plane demo's.
    spacing, cycles, seed, resume, progress, force : as :func:`pkmcal.studies.demo.run_demo`.
    schemes : sequence of str
        Volumetric schemes (:data:`VOLUMETRIC_SCHEMES`).

    Returns
    -------
    DemoResult
        ``table2`` is the per-height Table II.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    hs = sorted(float(h) for h in heights)
    if len(hs) < 2:
        raise ValueError(f"--heights: a volumetric calibration needs two or more planes, got {hs}; e.g. "
                         "--heights 0,100,200")
    twice = sorted({h for h in hs if hs.count(h) > 1})
    if twice:
        raise ValueError(f"--heights: {', '.join(f'{h:g}' for h in twice)} mm given more than once; each plane "
                         "must be at its own height (e.g. --heights 0,100,200)")
    three_only = [n for n in schemes if n in ("carriage-cv", "carriage-ml")]
    if three_only and len(hs) < 3:
        raise ValueError(f"--schemes: {', '.join(three_only)} {'needs' if len(three_only) == 1 else 'need'} three "
                         "planes or more (carriage-cv leaves each "
                         "plane out in turn; carriage-ml's prior would keep from the common field the pulley "
                         f"harmonics two planes see alike), and --heights gives {len(hs)}; add a plane (e.g. "
                         "--heights 0,100,200) or use carriage")
    p = dict(PROTOCOLS[protocol])
    if spacing is not None:
        p["spacing"] = positive(spacing, "--spacing", unit="mm", hint="of the calibration grid")
    if cycles is not None:
        p["cycles"] = whole(cycles, "--cycles", minimum=1)
    if seed is not None:
        seed = whole(seed, "--seed", minimum=0, hint="the seed of the simulated noise")
    setups = plane_setups(hs)
    out = Path(out)
    if (out / "sessions").exists() and not resume:
        raise FileExistsError(f"results folder '{out}' already holds a demo run; choose another --out, "
                              "or pass --resume to continue it")
    t0 = time.perf_counter()
    rig = open_sim_rig(machine, seed=seed)
    spec = rig.world.spec
    z_range = (spec.z_min, spec.z_max)
    for h in hs:
        if not spec.z_min <= h <= spec.z_max:
            raise ValueError(f"--heights: plane {h:g} mm is outside the machine's z range [{spec.z_min:g}, "
                             f"{spec.z_max:g}] mm")
    claim_output_folder(out, "demo", force=force, legacy=lambda folder: (folder / "sessions").is_dir())
    out.mkdir(parents=True, exist_ok=True)
    timings: dict = {}
    files: list[Path] = []
    intr = camera_intrinsics(rig, out, seed=spec.seed)
    files.append(out / "camera_intrinsics.json")
    square = float(rig.camera.board.square)
    R = spec.workspace_radius
    grid = CircularGrid(R, p["spacing"])
    sessions = out / "sessions"
    t = time.perf_counter()
    measure_planes(rig, sessions, setups, grid, cycles=p["cycles"], directions=p["directions"], resume=resume,
                   progress=progress, z_range=z_range)
    timings["wall_measure_s"] = time.perf_counter() - t
    t = time.perf_counter()
    planes = load_planes(sessions, square=square, intrinsics=intr, progress=progress, z_range=z_range)
    timings["wall_processing_s"] = time.perf_counter() - t
    lean = plane_lean(planes)
    atomic_write(out / "lean.csv", lean.to_csv(index=False, float_format="%.6f"))
    files.append(out / "lean.csv")
    t = time.perf_counter()
    comps = fit_volumetric(planes, spec.nominal, schemes=schemes, z_range=z_range)
    timings["wall_fit_s"] = time.perf_counter() - t
    for name, comp in comps.items():
        comp.save(out / f"compensation_{name}.json")
        files.append(out / f"compensation_{name}.json")
    comps_v = dict(comps)
    comps_v["oracle"] = "oracle"
    vheights = verification_heights(hs)
    v_spacing = p["spacing"]
    v_radius = round(R - v_spacing / np.sqrt(2) - 0.01, 2)
    t = time.perf_counter()
    table = verify_heights(rig, comps_v, v_radius, v_spacing, vheights, extrapolate=True, progress=False,
                           center=(v_spacing / 2, v_spacing / 2))
    timings["wall_verify_truth_s"] = time.perf_counter() - t
    table = ratio_to_oracle(table)
    inside = table[(table["height"] <= hs[-1]) & (table["stage"] == "after")
                   & table["scheme"].isin([s for s in comps if s != "single-plane"])]
    best = str(inside.groupby("scheme")["ratio_to_oracle"].max().idxmin()) if len(inside) else None
    # The camera-laser procedure (images) with the best scheme on the plane half-way between the lowest two.
    camera_rows = []
    if best is not None:
        h_mid = round((hs[0] + hs[1]) / 2, 6)
        mid = plane_setups([h_mid])[0]
        t = time.perf_counter()
        rig.operator.set_plane(mid.to_dict())
        vpath = sessions / f"verify_{plane_folder(mid, 'xy')}_{best}"
        run_xy_scan(rig, vpath, CircularGrid(R, p["spacing"], z=h_mid), cycles=1, directions=p["directions"],
                    compensation=comps[best], resume=resume, progress=progress, plane=mid.to_dict())
        low_xy = sessions / plane_folder(setups[0], "xy")
        ver = [q for q in load_planes([low_xy, vpath], square=square, intrinsics=intr, progress=progress,
                                      z_range=z_range) if q.height == h_mid][0]
        for d in ("x", "y"):
            st = getattr(ver, d).stats()
            camera_rows.append({"setup": "camera_laser", "direction": d, "stage": "after",
                                "scheme": f"{best} (camera-laser images)", "mean_abs": st["mean_abs"],
                                "max_abs": st["max_abs"], "points": int(getattr(ver, d).usable.sum()),
                                "height": h_mid, "ratio_to_oracle": np.nan})
        timings["wall_verify_camera_s"] = time.perf_counter() - t
    if camera_rows:
        table = pd.concat([table, pd.DataFrame(camera_rows)], ignore_index=True)
    files += write_height_table(table, out, title=f"Table II per height, {spec.name}, planes at "
                                + ", ".join(f"{h:g}" for h in hs) + " mm")
    fig = figure_error_vs_height(table[~table["scheme"].str.contains("images")], planes=hs)
    files += save_figure(fig, out / "figure_error_vs_height")
    timings["wall_total_s"] = time.perf_counter() - t0
    atomic_write(out / "summary.md", _volumetric_summary(spec, protocol, p, hs, table, lean, best, timings))
    files.append(out / "summary.md")
    rig.close()
    return DemoResult(out=out, table2=table, files=files, timings=timings)


def _volumetric_summary(spec, protocol, p, heights, table, lean, best, timings) -> str:
    after = table[table["stage"] == "after"]
    piv = after.pivot_table(index="height", columns=["direction", "scheme"], values="mean_abs")
    lines = [f"# pkmcal volumetric demo: {spec.name}\n",
             f"Planes at {', '.join(f'{h:g}' for h in heights)} mm (0: the table; the others: a 12 mm plate on "
             f"gauge-block stacks), {p['spacing']:g} mm grid, {p['cycles']} cycle(s), protocol {protocol!r}.\n",
             f"Best volumetric scheme (smallest worst ratio to the 3-D oracle inside the planes): **{best}**.\n",
             "Verification by ground truth (the laser spot in x-y, the indicator tip in z) at every height, on a "
             "lattice between the calibration points; above the top plane with extrapolation allowed. "
             "`single-plane` is the calibration of the lowest plane alone, applied at every height.\n",
             "## Mean abs. deviation after calibration [mm]\n"]
    for d in ("x", "y", "z"):
        if d in piv.columns.get_level_values(0):
            lines.append(f"\n### {d}\n\n" + to_markdown(piv[d].round(4).astype(str), index_title="height [mm]"))
    lines.append("\n## The lean (mean x-y shift of each plane against the lowest) [mm]\n\n"
                 + to_markdown(lean.round(4).astype(str).set_index("height"), index_title="height [mm]"))
    lines.append("\n## Wall times [s] (this run, this machine)\n\n"
                 + "\n".join(f"- {k}: {v:.1f}" for k, v in timings.items() if isinstance(v, float)) + "\n")
    return "\n".join(lines)
