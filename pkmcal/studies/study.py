"""Learning curves and Monte Carlo studies of compensation schemes on simulated machines.

How many points must be measured for a given accuracy, which scheme gets
there first, and how does that change from machine to machine? Both questions
are answered by calibrating simulated machines and verifying them against the
simulator's truth (:mod:`pkmcal.studies.truth`), so this module is for simulated
machines only.

- :func:`calibrate_and_verify` is one unit of work: measure a machine at one
  grid spacing (z by the simulated indicator procedure; x-y by the image
  procedure or the direct measurement model), fit every scheme, verify each
  one and the oracle by :func:`pkmcal.studies.truth.true_verification`, and return
  tidy rows.
- :func:`learning_curve` runs it over a series of spacings: error after
  compensation against the number of measured points and the simulated time
  of the measurement session; :func:`session_needed` reads off the shortest
  session that reaches an accuracy.
- A *study file* (TOML, :func:`load_study`) describes a population of machines
  (a base machine and distributions of its error terms), the schemes, the
  spacings and the protocol; :func:`run_study` runs one task per (machine
  sample, spacing) on any :class:`concurrent.futures.Executor` and appends the
  rows of every finished task to ``results.csv``, so that an interrupted study
  continues with ``resume=True``.

Study file::

    name = "bumps"
    machine = "paper_like"          # preset name or machine TOML (relative to this file)
    machines = 8                    # number of machine samples
    seed = 1
    schemes = ["cubic", "bicubic", "bilinear"]
    spacings = [20.0, 10.0, 5.0]
    directions = ["x", "y", "z"]
    measurement = "direct"          # or "procedure" (x-y through rendered images: slow)
    cycles = 2
    verify_spacing = 5.0
    verify_cycles = 1

    [[vary]]                        # one entry per varied field of the machine description
    field = "errors.bumps[*].amplitude"   # dotted path in the machine TOML layout; [*] every entry, [2] one
    how = "scale"                   # set | scale | add (default set)
    dist = "uniform"                # uniform (low, high) | loguniform (low, high) | normal (mean, std)
    low = 0.5                       #   | choice (values = [...]) | constant (value)
    high = 2.0
    per = "field"                   # one draw for the field | "entry" per [*] entry | "element" per number

Machine sample ``k`` draws from ``numpy.random.default_rng([seed, k])``:
the same study file always gives the same machines.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import math
import re
import shutil
import tempfile
import time
import uuid
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import cv2
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from pkmcal.common.atomic import atomic_write
from pkmcal.common.outputs import claim_output_folder
from pkmcal.common.tomlfile import read_toml
from pkmcal.compensation import Compensation
from pkmcal.drivers.sim import open_sim_rig
from pkmcal.fitting import make_fitter
from pkmcal.fitting.registry import resolve as resolve_scheme
from pkmcal.sim.camera import render_calibration_views
from pkmcal.sim.spec import MachineSpec, MachineSpecError, load_machine_spec, machine_spec_from_dict, preset_names
from pkmcal.studies.evaluate import METRICS, error_metrics
from pkmcal.studies.truth import VISION_SIGMA, direct_xy_maps, true_verification
from pkmcal.vision.intrinsics import calibrate_camera
from pkmcal.workflow.calibration import fit_map, fit_xy, load_xy_maps, load_z_map, region_of, z_compensation
from pkmcal.workflow.procedures import ZScanSettings, run_xy_scan, run_z_scan
from pkmcal.workspace import CircularGrid

__all__ = ["DEFAULT_SPACINGS", "MEASUREMENTS", "Z_ONLY_SCHEMES", "RESULT_COLUMNS", "MAX_MACHINES", "MAX_CYCLES",
           "MAX_STUDY_POINTS", "StudyError", "Study", "load_study",
           "study_from_dict", "calibrate_and_verify", "run_task", "learning_curve", "session_needed", "run_study",
           "load_results", "build_compensation"]

DEFAULT_SPACINGS = (20.0, 15.0, 10.0, 7.5, 5.0, 3.5, 2.5)
MEASUREMENTS = ("procedure", "direct")
RESULT_COLUMNS = ["task_id", "machine", "sample", "spacing", "n_points", "cycles", "measurement", "direction",
                  "scheme", *METRICS, "ratio_to_oracle", "session_s", "z_session_s", "xy_session_s", "fit_s",
                  "verify_spacing", "verify_points", "seed", "error"]
Z_ONLY_SCHEMES = ("mesh_rrf", "mesh_klipper")
"""Firmware bed meshes correct z only: they get no x-y compensation and no x-y rows' errors."""
RESULTS_FILE = "results.csv"
STUDY_FILE = "study.json"

MAX_MACHINES = 1000
"""Most machine samples a study file may ask for: every sample is drawn and checked when the file is
loaded (a few ms each), and each runs one task per spacing (minutes each); a population of more
is a typo, or belongs in several studies with other seeds."""
MAX_CYCLES = 100
"""Most measurement (and verification) cycles of a study: the paper uses 6; every cycle scans the
whole grid again in simulation."""
MAX_STUDY_POINTS = 100_000
"""Most points of a study's calibration or verification grid: 12 times the paper's finest grid
(8161 points at 2.5 mm); every point is measured in simulation in every cycle of every task."""


class StudyError(ValueError):
    """A study file is malformed; the message names the file and the field."""


# =========================================================================== one unit of work

def build_compensation(maps: dict, scheme: str, geometry, *, z: float = 0.0, **kwargs):
    """Fit one scheme to the measured maps: (z-only Compensation, full Compensation).

    Parameters
    ----------
    maps : dict
        ``{"z": ErrorMap}`` and/or ``{"x": ErrorMap, "y": ErrorMap}`` (x-y maps
        with physical positions, as from :func:`pkmcal.workflow.calibration.load_xy_maps`).
    scheme : str
        Scheme name (:mod:`pkmcal.fitting.registry`); the schemes that model the
        machine (``"model"``/``"hybrid"``) get the nominal ``geometry``, the
        direction and the plane ``z`` (:func:`pkmcal.fitting.registry.scheme_kwargs`).
    geometry : DeltaGeometry
        The controller's nominal geometry.
    z : float
        Height of the measured plane [mm].
    **kwargs
        Keywords of the scheme, for every direction (e.g. ``ridge=0.1`` for ``"cubic"``).

    Firmware meshes (:data:`Z_ONLY_SCHEMES`) fit z only; their full
    compensation leaves x and y alone.

    Returns
    -------
    (Compensation or None, Compensation)
        The z-only compensation (the z verification runs with it, as in the
        paper) and the full one of eq. 11 (the x-y verification runs with it).
    """
    fz = fx = fy = None
    if "z" in maps:
        fz = fit_map(maps["z"], scheme, geometry=geometry, z=float(z), **kwargs)
    if "x" in maps and "y" in maps and scheme not in Z_ONLY_SCHEMES:
        fx, fy = fit_xy(maps["x"], maps["y"], scheme, geometry=geometry, z=float(z), **kwargs)
    ref = maps["x"] if "x" in maps else maps["z"]
    region = region_of(ref)
    meta = {"scheme": scheme}
    zonly = Compensation(z=fz, region=region, meta=meta) if fz is not None else None
    return zonly, Compensation(x=fx, y=fy, z=fz, region=region, meta=meta)


def _camera_intrinsics(rig, seed: int):
    views = render_calibration_views(rig.camera.spec, n_views=15, pattern_size=(9, 6), square=3.0,
                                     rng=np.random.default_rng(seed))
    return calibrate_camera(views, pattern_size=(9, 6), square=3.0, flags=cv2.CALIB_FIX_K3)


def _machine_name(machine) -> str:
    if isinstance(machine, dict):
        return str(machine.get("name", "custom"))
    return str(getattr(machine, "name", machine))


def _load_machine(machine):
    if isinstance(machine, MachineSpec):
        return machine
    if isinstance(machine, dict):
        return machine_spec_from_dict(machine, source=f"machine '{machine.get('name', 'custom')}'")
    return load_machine_spec(machine)


def _check_directions(directions) -> tuple[str, ...]:
    if isinstance(directions, str):
        directions = [c for c in directions if c not in ", "]
    d = tuple(directions)
    bad = [x for x in d if x not in ("x", "y", "z")]
    if bad or not d:
        raise ValueError(f"directions must be some of 'x', 'y', 'z', got {list(d)!r}")
    if ("x" in d) != ("y" in d):
        raise ValueError("x and y are measured together (one camera-laser scan): give both or neither")
    return tuple(a for a in ("x", "y", "z") if a in d)


def calibrate_and_verify(machine, spacing: float, schemes: Sequence[str], *, cycles: int = 6,
                         directions=("x", "y", "z"), measurement: str = "direct", verify_spacing: float = 2.5,
                         verify_cycles: int = 1, seed: int | None = None, xy_sigma: float | None = None,
                         sample: int = 0, task_id: str = "", work_dir=None, return_maps: bool = False,
                         progress: bool = False):
    """Measure one simulated machine at one spacing, fit every scheme, verify each against the truth.

    The protocol follows the paper: z first (indicator procedure on a circular
    grid of ``spacing``, ``cycles`` cycles, 3 forward + 3 reverse for 6), then x-y
    with the cubic z compensation active; every scheme is fitted to the same
    maps (:func:`build_compensation`) and verified with
    :func:`pkmcal.studies.truth.true_verification` on the ``verify_spacing`` grid (z
    with the z-only compensation, x-y with the full one), and so is the oracle,
    in the same run conditions.

    Parameters
    ----------
    machine : MachineSpec, dict (TOML layout), preset name or TOML path
    spacing : float
        Calibration grid spacing [mm].
    schemes : sequence of str
    cycles : int
        Measurement cycles of the z and the x-y scan.
    directions : subset of ("x", "y", "z")
        x and y together or not at all.
    measurement : {"direct", "procedure"}
        How x-y is measured: ``"procedure"`` renders and processes camera images
        (:func:`pkmcal.workflow.procedures.run_xy_scan`, ~40 ms of image work per stop);
        ``"direct"`` is the measurement model of :func:`pkmcal.studies.truth.direct_xy_maps`
        (the machine really moves; the spot's true position plus vision noise
        replaces the images). z always runs the indicator procedure.
    verify_spacing, verify_cycles : the verification grid [mm] and its cycles.
    seed : int, optional
        Noise seed of the simulated rig (default: the machine's).
    xy_sigma : float, optional
        Localisation noise of the direct model [mm] (default
        :data:`pkmcal.studies.truth.VISION_SIGMA`).
    sample, task_id : labels copied into the rows.
    work_dir : path, optional
        Where the sessions go (default: a temporary folder, deleted afterwards).
    return_maps : bool
        Also return the maps: ``{"measured": {direction: ErrorMap}, "after":
        {scheme: {direction: ErrorMap}}}`` (the true deviations after
        compensation, for residual maps).

    Returns
    -------
    list of dict
        One row per (direction, scheme), oracle included, with the columns of
        :data:`RESULT_COLUMNS`: errors after compensation [mm] at the
        verification points, ``ratio_to_oracle``, and the simulated session
        time [s] of the measurement (``session_s``: the scan that measured that
        direction; ``z_session_s``, ``xy_session_s``: both scans, all cycles).
    """
    if measurement not in MEASUREMENTS:
        raise ValueError(f"measurement must be one of {', '.join(MEASUREMENTS)}, got {measurement!r}")
    dirs = _check_directions(directions)
    schemes = [s for s in schemes]
    for s in schemes:
        resolve_scheme(s)
    spec = _load_machine(machine)
    rig = open_sim_rig(spec, seed=seed)
    geometry = spec.nominal
    grid = CircularGrid(spec.workspace_radius, float(spacing))
    fine = CircularGrid(spec.workspace_radius, float(verify_spacing))
    rng = np.random.default_rng(np.random.SeedSequence([int(rig.world.spec.seed), 7, int(round(spacing * 1000))]))
    maps: dict = {}
    times = {"z": float("nan"), "xy": float("nan")}
    tmp = tempfile.TemporaryDirectory(prefix="pkmcal-study-") if work_dir is None else None
    root = Path(tmp.name if tmp is not None else work_dir)
    try:
        if "z" in dirs:
            run_z_scan(rig, root / "z", grid, cycles=cycles, directions="blocks",
                       settings=ZScanSettings(datum_touches=10), progress=progress)
            maps["z"] = load_z_map(root / "z")
            times["z"] = float(maps["z"].meta.get("measurement_time_s") or 0.0)
        if "x" in dirs:
            zc = z_compensation(maps["z"], "cubic") if "z" in maps else None
            if measurement == "direct":
                ex, ey, _ = direct_xy_maps(rig, grid, cycles=cycles, directions="blocks", compensation=zc,
                                           sigma=VISION_SIGMA if xy_sigma is None else float(xy_sigma), rng=rng,
                                           progress=progress)
            else:
                intr = _camera_intrinsics(rig, int(rig.world.spec.seed))
                run_xy_scan(rig, root / "xy", grid, cycles=cycles, directions="blocks", z_compensation=zc,
                            progress=progress)
                ex, ey, _ = load_xy_maps(root / "xy", square=float(rig.camera.board.square), intrinsics=intr,
                                         reprocess=True, progress=progress)
                shutil.rmtree(root / "xy" / "images", ignore_errors=True)
            maps["x"], maps["y"] = ex, ey
            times["xy"] = float(ex.meta.get("measurement_time_s") or 0.0)
    finally:
        if tmp is not None:
            tmp.cleanup()
    base = {"task_id": task_id, "machine": spec.name, "sample": int(sample), "spacing": float(spacing),
            "n_points": int(grid.size), "cycles": int(cycles), "measurement": measurement,
            "z_session_s": times["z"], "xy_session_s": times["xy"], "verify_spacing": float(verify_spacing),
            "verify_points": int(fine.size), "seed": int(rig.world.spec.seed)}
    results: dict[str, dict] = {}
    after_maps: dict[str, dict] = {}
    for name in [*schemes, "oracle"]:
        err = ""
        fit_s = float("nan")
        try:
            if name == "oracle":
                comp = "oracle"
            else:
                t = time.perf_counter()
                zonly, full = build_compensation(maps, name, geometry, z=float(grid.z))
                fit_s = time.perf_counter() - t
                comp = {"xy": full, "z": zonly}
            run = [d for d in dirs if d == "z" or name not in Z_ONLY_SCHEMES]
            after = true_verification(rig, comp, fine, cycles=verify_cycles, directions=run) if run else {}
            after_maps[name] = after
            results[name] = {d: (error_metrics(after[d].deviation), fit_s, "") if d in after else
                             ({m: float("nan") for m in METRICS}, fit_s, "a firmware mesh corrects z only")
                             for d in dirs}
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
            err = f"{type(exc).__name__}: {exc}"
            results[name] = {d: ({m: float("nan") for m in METRICS}, fit_s, err) for d in dirs}
    rows = []
    for name, per_dir in results.items():
        for d, (metrics, fit_s, err) in per_dir.items():
            oracle = results["oracle"][d][0]["mean_abs"]
            rows.append({**base, "direction": d, "scheme": name, **metrics,
                         "ratio_to_oracle": metrics["mean_abs"] / oracle if oracle > 0 else float("nan"),
                         "session_s": times["z"] if d == "z" else times["xy"], "fit_s": fit_s, "error": err})
    rig.close()
    rows = [{c: r.get(c) for c in RESULT_COLUMNS} for r in rows]
    if return_maps:
        return rows, {"measured": maps, "after": after_maps}
    return rows


def run_task(task: dict) -> list[dict]:
    """Run one study task (a plain dict, see :meth:`Study.tasks`); a top-level function so that any
    executor (process pool, ``dask.distributed``) can ship it. Keys other than those of
    :meth:`Study.tasks` (``run_id``, which :func:`run_study` adds) are ignored."""
    return calibrate_and_verify(task["machine"], task["spacing"], task["schemes"], cycles=task["cycles"],
                                directions=task["directions"], measurement=task["measurement"],
                                verify_spacing=task["verify_spacing"], verify_cycles=task["verify_cycles"],
                                seed=task["seed"], xy_sigma=task.get("xy_sigma"), sample=task["sample"],
                                task_id=task["task_id"])


# =========================================================================== learning curve

def learning_curve(machine, schemes: Sequence[str], spacings: Iterable[float] = DEFAULT_SPACINGS, *,
                   cycles: int = 6, directions=("x", "y", "z"), measurement: str = "direct",
                   verify_spacing: float = 2.5, verify_cycles: int = 1, seed: int | None = None,
                   xy_sigma: float | None = None, executor: Executor | None = None,
                   progress: bool = False) -> pd.DataFrame:
    """Error after compensation against the number of measured points and the session time.

    One :func:`calibrate_and_verify` per spacing on the same machine (each with
    its own noise stream); the oracle's rows give the floor at each spacing.
    The session time is the simulated measurement time on the machine: the z
    scan's clock (:func:`pkmcal.workflow.procedures.run_z_scan`) and the x-y scan's
    (:func:`pkmcal.workflow.procedures.run_xy_scan`; the direct model runs the same
    motions and frame times, so its clock is the same). It leaves out the image
    processing (the paper's Table I: 23 min per 2053-point cycle; pkmcal: a few
    seconds) and the setup.

    Parameters
    ----------
    machine : MachineSpec, dict, preset name or TOML path
    schemes : sequence of str
    spacings : iterable of float
        Calibration grid spacings [mm]. A spacing equal to ``verify_spacing``
        verifies at the measured points themselves.
    cycles, directions, measurement, verify_spacing, verify_cycles, xy_sigma :
        see :func:`calibrate_and_verify`. ``measurement="direct"`` by default:
        the image procedure costs ~10 min of computing per 2053-point x-y scan.
    seed : int, optional
        Base noise seed; spacing i runs with seed + i (default: the machine's seed).
    executor : concurrent.futures.Executor, optional
        Run the spacings in parallel (default: one after the other here).

    Returns
    -------
    DataFrame
        Columns :data:`RESULT_COLUMNS`, one row per (spacing, direction, scheme).
    """
    spec = _load_machine(machine)
    base_seed = int(spec.seed if seed is None else seed)
    spacings = [float(s) for s in spacings]
    if not spacings or any(not (math.isfinite(s) and s > 0) for s in spacings):
        raise ValueError(f"spacings must be positive numbers of mm, got {spacings!r}")
    tasks = [{"machine": spec.to_dict(), "spacing": s, "schemes": list(schemes), "cycles": int(cycles),
              "directions": list(_check_directions(directions)), "measurement": measurement,
              "verify_spacing": float(verify_spacing), "verify_cycles": int(verify_cycles), "seed": base_seed + i,
              "xy_sigma": xy_sigma, "sample": 0, "task_id": f"s{s:g}"} for i, s in enumerate(spacings)]
    for s in schemes:
        resolve_scheme(s)
    rows: list[dict] = []
    bar = tqdm(total=len(tasks), disable=not progress, desc="learning curve", unit="spacing")
    if executor is None:
        for t in tasks:
            rows += run_task(t)
            bar.update(1)
    else:
        futures = [executor.submit(run_task, t) for t in tasks]
        for f in as_completed(futures):
            rows += f.result()
            bar.update(1)
    bar.close()
    frame = pd.DataFrame(rows, columns=RESULT_COLUMNS)
    order = {s: i for i, s in enumerate(spacings)}
    frame = frame.sort_values("spacing", key=lambda c: c.map(order), kind="stable").reset_index(drop=True)
    return frame


def session_needed(frame: pd.DataFrame, target: float, *, metric: str = "mean_abs",
                   schemes: Iterable[str] | None = None) -> pd.DataFrame:
    """The shortest measurement session that reaches ``target`` [mm], per direction.

    Parameters
    ----------
    frame : DataFrame
        A :func:`learning_curve` (or study) table.
    target : float
        Wanted error after compensation [mm] (``metric`` of the verification).
    schemes : optional subset of schemes to consider (default: all but the oracle).

    Returns
    -------
    DataFrame
        Per direction: the scheme and spacing with the smallest ``session_s``
        whose ``metric`` is at most ``target`` (``reached`` False and the best
        error found when no spacing reaches it), ``n_points``, ``session_s``,
        ``session_min``.
    """
    f = frame[frame["scheme"] != "oracle"]
    if schemes is not None:
        f = f[f["scheme"].isin(list(schemes))]
    if "sample" in f.columns and f["sample"].nunique() > 1:
        f = f.groupby(["direction", "scheme", "spacing"], as_index=False).agg(
            {metric: "median", "session_s": "median", "n_points": "first"})
    out = []
    for d, g in f.groupby("direction", sort=False):
        ok = g[g[metric] <= target]
        if len(ok):
            r = ok.sort_values(["session_s", metric], kind="stable").iloc[0]
            reached = True
        else:
            r = g.sort_values(metric, kind="stable").iloc[0]
            reached = False
        out.append({"direction": d, "target": float(target), "reached": reached, "scheme": r["scheme"],
                    "spacing": float(r["spacing"]), "n_points": int(r["n_points"]), metric: float(r[metric]),
                    "session_s": float(r["session_s"]), "session_min": float(r["session_s"]) / 60.0})
    return pd.DataFrame(out)


# =========================================================================== study files

_DISTS = {"uniform": ("low", "high"), "loguniform": ("low", "high"), "normal": ("mean", "std"),
          "choice": ("values",), "constant": ("value",)}
_HOWS = ("set", "scale", "add")
_PERS = ("field", "entry", "element")
_KEYS = {"name": "str", "description": "str", "machine": "str", "machines": "int", "seed": "int",
         "schemes": "strlist", "spacings": "numlist", "directions": "strlist", "measurement": "str",
         "cycles": "int", "verify_spacing": "num", "verify_cycles": "int", "xy_sigma": "num", "vary": "vary"}
_VARY_KEYS = {"field", "how", "dist", "per", "low", "high", "mean", "std", "values", "value"}
_PATH_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\*|\d+)\])?$")


@dataclass(frozen=True)
class Study:
    """A validated study: a population of simulated machines and the protocol to run on each.

    Attributes
    ----------
    name, description : str
    machine : str
        The base machine as given (preset name or TOML path).
    base : dict
        The base machine in the TOML layout (:meth:`MachineSpec.to_dict`).
    machines : int
        Number of machine samples.
    seed : int
    schemes, spacings, directions : tuples
    measurement : {"direct", "procedure"}
    cycles, verify_cycles : int
    verify_spacing : float [mm]
    xy_sigma : float or None [mm]
    vary : tuple of dict
        The validated ``[[vary]]`` entries.
    source : str
        The file (or "<dict>").
    """

    name: str
    machine: str
    base: dict
    machines: int
    seed: int
    schemes: tuple
    spacings: tuple
    directions: tuple
    measurement: str = "direct"
    cycles: int = 2
    verify_spacing: float = 5.0
    verify_cycles: int = 1
    xy_sigma: float | None = None
    vary: tuple = ()
    description: str = ""
    source: str = "<dict>"
    _specs: tuple = field(default=(), repr=False, compare=False)

    def machine_specs(self) -> list[dict]:
        """The sampled machines, in the TOML layout (plain data), one per sample."""
        return [copy.deepcopy(s) for s in self._specs]

    def tasks(self) -> list[dict]:
        """One plain-data task per (machine sample, spacing), in a fixed order; see :func:`run_task`."""
        out = []
        for k, spec in enumerate(self._specs):
            for s in self.spacings:
                out.append({"task_id": f"m{k:03d}-s{s:g}", "machine": copy.deepcopy(spec), "sample": k,
                            "spacing": float(s), "schemes": list(self.schemes), "cycles": int(self.cycles),
                            "directions": list(self.directions), "measurement": self.measurement,
                            "verify_spacing": float(self.verify_spacing), "verify_cycles": int(self.verify_cycles),
                            "seed": int(spec["seed"]), "xy_sigma": self.xy_sigma})
        return out

    def fingerprint(self) -> str:
        """sha256 of the task list: two studies with the same fingerprint give the same table."""
        text = json.dumps(self.tasks(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    def to_dict(self) -> dict:
        return {"name": self.name, "description": self.description, "machine": self.machine,
                "machines": self.machines, "seed": self.seed, "schemes": list(self.schemes),
                "spacings": list(self.spacings), "directions": list(self.directions),
                "measurement": self.measurement, "cycles": self.cycles, "verify_spacing": self.verify_spacing,
                "verify_cycles": self.verify_cycles, "xy_sigma": self.xy_sigma, "vary": [dict(v) for v in self.vary],
                "source": self.source}


def _fail(source: str, where: str, msg: str):
    raise StudyError(f"{source}: field '{where}': {msg}")


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _parse_path(path: str, source: str, where: str) -> list[tuple[str, str | None]]:
    if not isinstance(path, str) or not path:
        _fail(source, where, f"must be a dotted path into the machine description, e.g. "
                             f"'errors.bumps[*].amplitude', got {path!r}")
    parts = []
    for seg in path.split("."):
        m = _PATH_RE.match(seg)
        if not m:
            _fail(source, where, f"'{path}': segment '{seg}' is not a name, name[*] or name[index]")
        parts.append((m.group(1), m.group(2)))
    return parts


def _locate(data: dict, parts, source: str, where: str, path: str) -> list[tuple[Any, Any]]:
    """(container, key) pairs of every leaf the path names."""
    nodes = [data]
    for depth, (name, idx) in enumerate(parts):
        nxt = []
        for node in nodes:
            if not isinstance(node, dict) or name not in node:
                known = sorted(node) if isinstance(node, dict) else []
                close = difflib.get_close_matches(name, known, n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else (f"; known there: {', '.join(known)}"
                                                                      if known else "")
                at = ".".join(p[0] for p in parts[:depth]) or "the top level"
                _fail(source, where, f"'{path}': the machine description has no '{name}' at {at}{hint}")
            if idx is None:
                nxt.append((node, name))
                continue
            seq = node[name]
            if not isinstance(seq, list):
                _fail(source, where, f"'{path}': '{name}' is not a list, so [{idx}] does not apply")
            if idx == "*":
                if not seq:
                    _fail(source, where, f"'{path}': the base machine has no entries in '{name}'")
                nxt += [(seq, i) for i in range(len(seq))]
            else:
                if int(idx) >= len(seq):
                    _fail(source, where, f"'{path}': index {idx} is out of range, '{name}' has {len(seq)} entries")
                nxt.append((seq, int(idx)))
        if depth < len(parts) - 1:
            nodes = [c[k] for c, k in nxt]
        else:
            leaves = nxt
    for c, k in leaves:
        v = c[k]
        if not (_num(v) or (isinstance(v, list) and v and all(_num(x) for x in v))):
            _fail(source, where, f"'{path}' names {v!r}, not a number or a list of numbers")
    return leaves


def _check_vary(entries, base: dict, source: str) -> tuple:
    if not isinstance(entries, list):
        _fail(source, "vary", "must be an array of tables ([[vary]] in TOML)")
    out = []
    for i, e in enumerate(entries):
        w = f"vary[{i}]"
        if not isinstance(e, dict):
            _fail(source, w, "must be a table with field, dist and its parameters")
        for k in e:
            if k not in _VARY_KEYS:
                close = difflib.get_close_matches(k, sorted(_VARY_KEYS), n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else f"; known: {', '.join(sorted(_VARY_KEYS))}"
                raise StudyError(f"{source}: unknown field '{w}.{k}'{hint}")
        if "field" not in e:
            _fail(source, f"{w}.field", "missing: name the machine field to vary, e.g. 'noise.repeatability'")
        dist = e.get("dist")
        if not isinstance(dist, str) or dist not in _DISTS:
            close = difflib.get_close_matches(dist, list(_DISTS), n=1) if isinstance(dist, str) else []
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            _fail(source, f"{w}.dist", f"{dist!r} is not one of {', '.join(_DISTS)}{hint}")
        for p in _DISTS[dist]:
            if p not in e:
                _fail(source, f"{w}.{p}", f"missing: dist '{dist}' needs {' and '.join(_DISTS[dist])}")
        extra = [p for p in ("low", "high", "mean", "std", "values", "value") if p in e and p not in _DISTS[dist]]
        if extra:
            _fail(source, f"{w}.{extra[0]}", f"not a parameter of dist '{dist}' (it takes {', '.join(_DISTS[dist])})")
        if dist == "choice":
            if not (isinstance(e["values"], list) and e["values"] and all(_num(v) for v in e["values"])):
                _fail(source, f"{w}.values", f"must be a non-empty list of numbers, got {e['values']!r}")
        else:
            for p in _DISTS[dist]:
                if not _num(e[p]):
                    _fail(source, f"{w}.{p}", f"must be a number, got {e[p]!r}")
        if dist in ("uniform", "loguniform") and not e["low"] < e["high"]:
            _fail(source, f"{w}.high", f"must be above low ({e['low']}), got {e['high']}")
        if dist == "loguniform" and e["low"] <= 0:
            _fail(source, f"{w}.low", f"loguniform needs low > 0, got {e['low']}")
        if dist == "normal" and e["std"] < 0:
            _fail(source, f"{w}.std", f"must not be negative, got {e['std']}")
        how = e.get("how", "set")
        if not isinstance(how, str) or how not in _HOWS:
            _fail(source, f"{w}.how", f"{how!r} is not one of {', '.join(_HOWS)}")
        per = e.get("per", "field")
        if not isinstance(per, str) or per not in _PERS:
            _fail(source, f"{w}.per", f"{per!r} is not one of {', '.join(_PERS)}")
        parts = _parse_path(e["field"], source, f"{w}.field")
        if parts == [("seed", None)]:
            _fail(source, f"{w}.field", "'seed' is not varied: each machine sample's seed is drawn from the "
                                        "study's own 'seed' (sample k from [seed, k]); change that to get other "
                                        "machines")
        _locate(base, parts, source, f"{w}.field", e["field"])
        if per == "entry" and not any(idx == "*" for _, idx in parts):
            _fail(source, f"{w}.per", "'entry' draws once per [*] entry, but the field has no [*]")
        out.append({**e, "how": how, "per": per})
    return tuple(out)


def _draw(e: dict, rng: np.random.Generator, size=None):
    d = e["dist"]
    if d == "uniform":
        return rng.uniform(e["low"], e["high"], size)
    if d == "loguniform":
        return np.exp(rng.uniform(math.log(e["low"]), math.log(e["high"]), size))
    if d == "normal":
        return rng.normal(e["mean"], e["std"], size)
    if d == "choice":
        return rng.choice(np.asarray(e["values"], dtype=float), size)
    return np.full(size, float(e["value"])) if size is not None else float(e["value"])


def _apply(old, draw, how: str):
    if how == "set":
        return draw
    if how == "scale":
        return old * draw
    return old + draw


def _sample_machine(base: dict, vary: tuple, rng: np.random.Generator, source: str, name: str, seed: int) -> dict:
    d = copy.deepcopy(base)
    for i, e in enumerate(vary):
        parts = _parse_path(e["field"], source, f"vary[{i}].field")
        leaves = _locate(d, parts, source, f"vary[{i}].field", e["field"])
        field_draw = _draw(e, rng) if e["per"] == "field" else None
        for c, k in leaves:
            v = c[k]
            if e["per"] == "element":
                arr = np.asarray(v, dtype=float)
                new = _apply(arr, _draw(e, rng, arr.shape), e["how"])
            else:
                draw = field_draw if e["per"] == "field" else _draw(e, rng)
                arr = np.asarray(v, dtype=float)
                # One draw for a whole list: "set" gives every number of it that value.
                new = np.broadcast_to(_apply(arr, draw, e["how"]), arr.shape)
            c[k] = [float(x) for x in new] if isinstance(v, list) else float(new)
    d["name"] = name
    d["seed"] = int(seed)
    return d


def study_from_dict(data: dict, *, source: str = "<dict>", base_dir=None) -> Study:
    """Validate plain data in the study-file layout and sample the machines.

    Raises
    ------
    StudyError
        Naming ``source`` and the field (and, for a sampled machine that is
        not valid, the sample and the machine field).
    """
    if not isinstance(data, dict):
        raise StudyError(f"{source}: a study must be a table of fields, got {type(data).__name__}")
    for k, v in data.items():
        if k not in _KEYS:
            close = difflib.get_close_matches(k, list(_KEYS), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else f"; known fields: {', '.join(_KEYS)}"
            raise StudyError(f"{source}: unknown field '{k}'{hint}")
        kind = _KEYS[k]
        if kind == "str" and not isinstance(v, str):
            _fail(source, k, f"must be a string, got {v!r}")
        if kind == "int" and (isinstance(v, bool) or not isinstance(v, int)):
            _fail(source, k, f"must be a whole number, got {v!r}")
        if kind == "num" and not _num(v):
            _fail(source, k, f"must be a number, got {v!r}")
        if kind == "strlist" and not (isinstance(v, list) and v and all(isinstance(x, str) for x in v)):
            _fail(source, k, f"must be a non-empty list of strings, got {v!r}")
        if kind == "numlist" and not (isinstance(v, list) and v and all(_num(x) for x in v)):
            _fail(source, k, f"must be a non-empty list of numbers, got {v!r}")
    for k in ("machine", "schemes", "spacings"):
        if k not in data:
            _fail(source, k, "missing (a study needs machine, schemes and spacings)")
    machine = data["machine"]
    mpath = machine
    if machine not in preset_names():
        p = Path(machine)
        if not p.is_absolute() and base_dir is not None:
            p = Path(base_dir) / p
        mpath = str(p)
    try:
        base_spec = load_machine_spec(mpath)
    except MachineSpecError as exc:
        _fail(source, "machine", str(exc))
    base = base_spec.to_dict()
    n = data.get("machines", 1)
    if not 1 <= n <= MAX_MACHINES:
        _fail(source, "machines", f"must be a whole number from 1 to {MAX_MACHINES}, got {n} (every machine is "
                                  "sampled and checked on load, and runs one task per spacing; run a larger "
                                  "population as several studies with other seeds)")
    seed = data.get("seed", 0)
    if seed < 0:
        _fail(source, "seed", f"must be a whole number >= 0 (it seeds numpy's random generator), got {seed}")
    schemes = tuple(data["schemes"])
    for s in schemes:
        try:
            resolve_scheme(s)
        except ValueError as exc:
            _fail(source, "schemes", str(exc))
    if len(set(schemes)) != len(schemes):
        twice = next(x for x in schemes if schemes.count(x) > 1)
        _fail(source, "schemes", f"names {twice!r} twice; each scheme gets its own rows")
    spacings = tuple(float(s) for s in data["spacings"])
    if any(s <= 0 for s in spacings):
        _fail(source, "spacings", f"must be positive [mm], got {list(spacings)}")
    # Tasks are named by the spacing to 6 digits (task ids, results rows): two must differ there.
    labels = [f"{s:g}" for s in spacings]
    if len(set(labels)) != len(labels):
        twice = next(x for x in labels if labels.count(x) > 1)
        _fail(source, "spacings", f"gives {twice} mm twice (to 6 significant digits); each spacing runs once")
    try:
        directions = _check_directions(data.get("directions", ["x", "y", "z"]))
    except ValueError as exc:
        _fail(source, "directions", str(exc))
    measurement = data.get("measurement", "direct")
    if measurement not in MEASUREMENTS:
        _fail(source, "measurement", f"must be one of {', '.join(MEASUREMENTS)}, got {measurement!r}")
    for k in ("cycles", "verify_cycles"):
        if not 1 <= data.get(k, 1) <= MAX_CYCLES:
            _fail(source, k, f"must be a whole number from 1 to {MAX_CYCLES} (the paper measures 6 cycles; each "
                             f"scans the whole grid again), got {data[k]}")
    vs = float(data.get("verify_spacing", 5.0))
    if vs <= 0:
        _fail(source, "verify_spacing", f"must be positive [mm], got {vs}")
    xs = data.get("xy_sigma")
    if xs is not None and xs < 0:
        _fail(source, "xy_sigma", f"must not be negative [mm], got {xs}")
    sizes = {}
    for s in (*spacings, vs):
        what = "verify_spacing" if s == vs else "spacings"
        try:
            grid = CircularGrid(base_spec.workspace_radius, s)
        except ValueError as exc:
            _fail(source, what, str(exc))
        sizes[s] = grid.size
        if grid.size > MAX_STUDY_POINTS:
            _fail(source, what, f"{s:g} mm gives a grid of {grid.size} points on the machine's workspace (radius "
                                f"{base_spec.workspace_radius:g} mm), more than the {MAX_STUDY_POINTS:,} a study may "
                                "measure (the paper's finest grid has 8161): choose a larger spacing")
    finest = max(sizes[s] for s in spacings)
    for s in schemes:
        if not resolve_scheme(s)[1]:
            continue
        # A numbered scheme (poly<degree>) needs as many points as it has coefficients.
        need = int(getattr(make_fitter(s), "n_terms", 1))
        if need > finest:
            _fail(source, "schemes", f"{s!r} fits {need} coefficients, but the finest calibration grid of the study "
                                     f"holds {finest} points, so no task could fit it: choose a lower degree or "
                                     "smaller spacings")
    vary = _check_vary(data.get("vary", []), base, source)
    name = data.get("name", Path(source).stem if source != "<dict>" else "study")
    specs = []
    for k in range(int(n)):
        rng = np.random.default_rng([int(seed), k])
        mseed = int(rng.integers(0, 2 ** 31 - 1))
        d = _sample_machine(base, vary, rng, source, f"{base_spec.name}-{k:03d}", mseed)
        try:
            machine_spec_from_dict(d, source=f"machine sample {k}")
        except MachineSpecError as exc:
            raise StudyError(f"{source}: the [[vary]] entries give an invalid machine: {exc}. Narrow the "
                             "distributions (e.g. keep sigmas and amplitudes positive)") from None
        specs.append(d)
    return Study(name=name, machine=str(machine), base=base, machines=int(n), seed=int(seed), schemes=schemes,
                 spacings=spacings, directions=directions, measurement=measurement,
                 cycles=int(data.get("cycles", 2)), verify_spacing=vs, verify_cycles=int(data.get("verify_cycles", 1)),
                 xy_sigma=None if xs is None else float(xs), vary=vary, description=data.get("description", ""),
                 source=source, _specs=tuple(specs))


def load_study(path) -> Study:
    """Read and validate a study file (TOML); see the module docstring for its fields.

    Raises
    ------
    FileNotFoundError
        No such file.
    StudyError
        Not TOML (with line and column), or a field is wrong (named).
    """
    if isinstance(path, Study):
        return path
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"study file '{p}' not found")
    return study_from_dict(read_toml(p, StudyError), source=str(p), base_dir=p.parent)


# =========================================================================== running a study

def load_results(out_dir) -> pd.DataFrame:
    """The ``results.csv`` of a study folder (empty table if none yet)."""
    path = Path(out_dir) / RESULTS_FILE
    if not path.is_file():
        return pd.DataFrame(columns=RESULT_COLUMNS)
    return pd.read_csv(path, keep_default_na=False, na_values=["", "nan", "NaN"],
                       dtype={"task_id": str, "machine": str, "measurement": str, "direction": str, "scheme": str,
                              "error": str})


def _write_results(out: Path, rows_by_task: dict, order: dict) -> None:
    rows = [r for tid in sorted(rows_by_task, key=lambda t: order.get(t, len(order))) for r in rows_by_task[tid]]
    frame = pd.DataFrame(rows, columns=RESULT_COLUMNS)
    atomic_write(out / RESULTS_FILE, frame.to_csv(index=False, float_format="%.9g"))


def run_study(study, out_dir, executor: Executor | None = None, *, resume: bool = False,
              progress: bool = False, force: bool = False) -> pd.DataFrame:
    """Run every task of a study and collect the rows in ``out_dir/results.csv``.

    Each task (one machine sample at one spacing) is a plain-data dict run by
    the top-level function :func:`run_task`, so any
    :class:`concurrent.futures.Executor` can run it: the default is a local
    ``ProcessPoolExecutor(max_workers=2)``; a ``ThreadPoolExecutor`` works; and
    on a cluster, ``dask.distributed``::

        from dask.distributed import Client
        client = Client("scheduler-address:8786")     # or Client() for a local cluster
        run_study("study.toml", "out/", executor=client.get_executor())

    (the workers need pkmcal installed). An executor passed in is not shut down.

    ``results.csv`` is rewritten atomically after every finished task, rows
    ordered by task, with the task id in the ``task_id`` column: a crash leaves
    the table of the tasks finished so far, and ``resume=True`` runs only the
    tasks that are not in it. ``study.json`` records the study and its
    fingerprint; resuming with a different study is refused.

    Parameters
    ----------
    study : Study or path of a study file
    out_dir : path
        Results folder (created, and marked as the study's: a folder another command wrote, such
        as ``pkmcal demo``'s, is refused, see :func:`pkmcal.common.outputs.claim_output_folder`).
    executor : concurrent.futures.Executor, optional
    resume : bool
        Continue a study in ``out_dir``; without it a folder holding results is refused.
    progress : bool
        A progress bar over the tasks.
    force : bool
        Write into ``out_dir`` even if another command made it (``pkmcal study --force``).

    Returns
    -------
    DataFrame
        The whole table (columns :data:`RESULT_COLUMNS`).

    Raises
    ------
    FileExistsError
        ``out_dir`` holds results and ``resume`` is False.
    OutputFolderError
        ``out_dir`` holds another command's results, or files that no pkmcal study wrote.
    StudyError
        ``out_dir`` holds another study's results.
    RuntimeError
        Some tasks failed (listed); the others' rows are in the table and a
        resumed run retries only the failed ones.
    """
    st = load_study(study)
    out = claim_output_folder(out_dir, "study", force=force,
                              legacy=lambda folder: (folder / STUDY_FILE).exists())
    tasks = st.tasks()
    order = {t["task_id"]: i for i, t in enumerate(tasks)}
    fp = st.fingerprint()
    meta_path = out / STUDY_FILE
    results_path = out / RESULTS_FILE
    if results_path.exists() or meta_path.exists():
        if not resume:
            raise FileExistsError(f"'{out}' already holds a study (results.csv/study.json); choose another "
                                  "folder, or pass resume=True to continue it")
        if meta_path.exists():
            old = json.loads(meta_path.read_text(encoding="utf-8"))
            if old.get("fingerprint") != fp:
                raise StudyError(f"{meta_path}: this folder holds the results of another study "
                                 f"('{old.get('study', {}).get('source')}', other machines or protocol); "
                                 "run the new study in another folder")
    atomic_write(meta_path, json.dumps({"fingerprint": fp, "study": st.to_dict(), "tasks": list(order),
                                        "machines": st.machine_specs()}, indent=1, default=str))
    done = load_results(out)
    rows_by_task: dict[str, list] = {}
    for tid, g in done.groupby("task_id", sort=False):
        if tid in order:
            rows_by_task[tid] = g.to_dict("records")
    todo = [t for t in tasks if t["task_id"] not in rows_by_task]
    own = executor is None and len(todo) > 0
    if own:
        executor = ProcessPoolExecutor(max_workers=2)
    failed = {}
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), disable=not progress, desc=st.name, unit="task")
    # Each run's submissions are new work: an executor that names work by its content (dask.distributed
    # keys a task by a hash of the function and its arguments) would otherwise hand a resumed run the
    # failure that an earlier run left on the scheduler (a KilledWorker after a worker died), for as long
    # as anything (a traceback kept by a notebook) still refers to the earlier run's futures.
    run_id = uuid.uuid4().hex
    try:
        futures = {executor.submit(run_task, {**t, "run_id": run_id}): t["task_id"] for t in todo}
        for f in as_completed(futures):
            tid = futures[f]
            try:
                rows_by_task[tid] = f.result()
            except Exception as exc:  # noqa: BLE001 -- a failed task must not lose the others
                failed[tid] = f"{type(exc).__name__}: {exc}"
            else:
                _write_results(out, rows_by_task, order)
            bar.update(1)
    finally:
        bar.close()
        if own:
            executor.shutdown()
    if not results_path.exists():
        _write_results(out, rows_by_task, order)
    if failed:
        shown = "; ".join(f"{k}: {v}" for k, v in list(failed.items())[:3])
        raise RuntimeError(f"{len(failed)} of {len(tasks)} study task(s) failed ({shown}); the finished tasks are in "
                           f"{results_path}; fix the cause and run again with resume=True")
    return load_results(out)
