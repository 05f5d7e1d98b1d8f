"""``pkmcal compare``: which fitting scheme predicts a machine's deviations best?

Two kinds of input:

- **measured maps** (:func:`compare_maps`): a firmware height map (RRF
  ``heightmap.csv`` / Klipper ``printer.cfg``), a folder of them or a glob
  (``"maps/*.cfg"``), a recorded session folder, an error-map CSV, or one of
  the bundled real bed meshes (:func:`pkmcal.studies.realmaps.list_real_maps`;
  ``"real"`` for all of them). The schemes are scored on held-out measured
  points (:mod:`pkmcal.studies.evaluate`; the headline protocol ``"held-out"``:
  fitted on the centred coarse sub-grid, scored on the same points inside its
  hull for every scheme, the rim apart; ``"kfold"`` and ``"loo"`` score the
  fill of a missing node instead): this needs no truth and works on any
  machine's data. Repeat maps of one machine give the probe's noise floor
  (:func:`pkmcal.studies.realmaps.noise_floor`), printed beside the table.
- **a simulated machine** (:func:`compare_machine`): the machine is calibrated
  at a series of grid spacings and every scheme is verified against the
  simulator's truth (:func:`pkmcal.studies.study.learning_curve`): error after
  compensation against measured points and session time, with the oracle as
  the floor.

:func:`run_compare` writes a results folder:

- ``results.csv``: the tidy table (evaluation rows for maps; learning-curve rows for a machine);
- ``per_map.csv`` (maps): one row per map: its padding, point counts, each scheme's headline error
  and the floor; ``maps/<name>.json``: each map's rows and residuals, written atomically as the map
  finishes, which ``resume=True`` reads back instead of computing the map again;
- ``evaluation.csv`` (machine only): cross-validation of the measured maps at the main spacing;
- ``summary.md``: read this first: the table, the best scheme per direction and why to trust it;
- ``learning_curve.pdf/.png`` (machine only), ``scheme_bars.pdf/.png`` and
  ``residuals_<source>_<direction>.pdf/.png``: one panel per scheme;
- ``.pkmcal-output.json``: the mark of a compare results folder (:mod:`pkmcal.common.outputs`):
  a folder that another command made (a demo's) is refused unless ``force=True``.
"""

from __future__ import annotations

import glob
import hashlib
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from pkmcal.common.atomic import atomic_write
from pkmcal.common.checks import whole
from pkmcal.common.outputs import claim_output_folder, output_command
from pkmcal.errormap import ErrorMap
from pkmcal.export.firmware import FirmwareMapError, load_firmware_map
from pkmcal.export.printer_config import PrinterConfig, read_printer_config
from pkmcal.export.plots import save_figure
from pkmcal.fitting.registry import resolve as resolve_scheme
from pkmcal.sim.spec import load_machine_spec
from pkmcal.studies.evaluate import (COLUMNS, EVALUATION_MEANING, EVALUATIONS, HEADLINE, best_schemes, evaluate_map,
                                     pooled, rim_rows)
from pkmcal.studies.geometry import geometry_markdown, geometry_table, identify_map_geometry
from pkmcal.studies.plots import figure_learning_curves, figure_residual_maps, plot_scheme_bars
from pkmcal.studies.realmaps import (FLOOR_REMOVED, floor_table, list_real_maps, load_real_map, machine_of, noise_floor,
                                     scheme_floor_summary, scheme_floor_table)
from pkmcal.studies.study import DEFAULT_SPACINGS, calibrate_and_verify, learning_curve, session_needed
from pkmcal.workflow.calibration import load_xy_maps, load_z_map

__all__ = ["MAP_SCHEMES", "MACHINE_SCHEMES", "QUICK", "MAP_SUFFIXES", "RESIDUAL_FIGURES", "CompareResult",
           "available_schemes", "map_sources", "load_maps", "compare_maps", "per_map_table", "compare_machine",
           "run_compare"]

MAP_SCHEMES = ("cubic", "poly5", "bilinear", "bicubic", "rbf", "clough_tocher", "gp", "mesh_rrf", "mesh_klipper")
"""Default schemes for measured maps (those registered in this installation)."""
MACHINE_SCHEMES = ("cubic", "bilinear", "bicubic", "rbf", "clough_tocher", "gp", "model", "hybrid")
"""Default schemes for a simulated machine."""
QUICK = {"spacings": (40.0, 20.0), "spacing": 20.0, "cycles": 1, "verify_spacing": 10.0,
         "schemes": ("cubic", "bilinear", "bicubic", "rbf"), "k": 3}
"""The ``--quick`` settings (seconds): coarse grids, one cycle."""
MAP_SUFFIXES = (".cfg", ".csv", ".txt")
"""Files of a ``--map`` folder that are read as maps (Klipper configs, RRF height maps, error-map CSVs)."""
RESIDUAL_FIGURES = 2
"""Residual figures are drawn for the first this many maps by default (the per-map table covers all): one
figure of nine panels took 60-120 s on the project's shared 2-core machine at load 12, the scoring of all
eight bundled maps 15 s."""


@dataclass
class CompareResult:
    """What :func:`run_compare` produced."""

    out: Path
    table: pd.DataFrame
    best: pd.DataFrame
    files: list[Path] = field(default_factory=list)
    evaluation: pd.DataFrame | None = None
    floor: dict | None = None
    """Maps: :func:`pkmcal.studies.realmaps.noise_floor`'s result (None without repeat maps or ``floor=False``)."""
    per_map: pd.DataFrame | None = None
    """Maps: :func:`per_map_table`."""
    skipped: list = field(default_factory=list)
    """Maps: (file, reason) of the files of a folder or glob that are not maps."""
    resumed: list = field(default_factory=list)
    """Maps: the names whose results an earlier run wrote and ``resume=True`` read back."""
    geometry: list | None = None
    """With ``config``: one :class:`pkmcal.studies.geometry.GeometryReport` per map."""
    scheme_floors: pd.DataFrame | None = None
    """Maps, headline protocol, with a floor: :func:`pkmcal.studies.realmaps.scheme_floor_table`."""


def available_schemes(names: Iterable[str]) -> list[str]:
    """The names whose scheme is registered in :mod:`pkmcal.fitting.registry` (``polyN`` always is)."""
    out = []
    for n in names:
        try:
            resolve_scheme(n)
        except ValueError:
            continue
        out.append(n)
    return out


def _parse_schemes(schemes) -> list[str]:
    if isinstance(schemes, str):
        schemes = [s.strip() for s in schemes.split(",") if s.strip()]
    schemes = list(schemes)
    if not schemes:
        raise ValueError("--schemes is empty; give a comma-separated list such as cubic,bicubic")
    for s in schemes:
        resolve_scheme(s)
    return schemes


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name)).strip("_") or "map"


def _is_glob(s: str) -> bool:
    return any(c in s for c in "*?[")


def map_sources(spec) -> list:
    """What one ``--map`` argument names: itself, the maps of a folder, or a glob's matches.

    Parameters
    ----------
    spec : str or path
        A glob (``"maps/*.cfg"``, sorted matches), a folder that is not a pkmcal
        session (no ``metadata.json``: its files ending in :data:`MAP_SUFFIXES`,
        sorted), or anything else (returned as it is).

    Returns
    -------
    list
        The specs to load one by one; ``[spec]`` for a single map.

    Raises
    ------
    FileNotFoundError
        A glob that matches nothing, or a folder without a map file (both named).
    """
    if isinstance(spec, ErrorMap):
        return [spec]
    s = str(spec)
    if _is_glob(s) and not Path(s).exists():
        found = sorted(glob.glob(s, recursive=True))
        if not found:
            raise FileNotFoundError(f"--map {s!r}: the pattern matches no file")
        return [Path(f) for f in found]
    path = Path(s)
    if path.is_dir() and not (path / "metadata.json").is_file():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in MAP_SUFFIXES)
        if not files:
            raise FileNotFoundError(f"--map {s!r}: the folder is not a pkmcal session (no metadata.json) and holds "
                                    f"no map file ({', '.join(MAP_SUFFIXES)})")
        return files
    return [spec]


def load_maps(spec, skipped: list | None = None) -> list[tuple[str, ErrorMap]]:
    """The maps named by a ``--map`` argument, as (source name, ErrorMap) pairs.

    Parameters
    ----------
    spec : str, path or ErrorMap
        ``"real"`` (every bundled real map), a bundled real map's name, a folder
        of firmware maps or a glob (:func:`map_sources`), a session folder (a z
        session -> its z map; a processed x-y session, with ``xy_results.csv`` ->
        its x and y maps), an error-map CSV written by :meth:`ErrorMap.save` (with
        its ``.json`` sidecar), or a firmware map file (RRF ``heightmap.csv``,
        Klipper ``printer.cfg``).
    skipped : list, optional
        For a folder or a glob: a file that is not a map (a printer.cfg without a
        ``[bed_mesh NAME]`` profile, a CSV that is neither a height map nor an
        error map) is appended here as (file, reason) and the others are read;
        without it such a file is an error.

    Raises
    ------
    FileNotFoundError
        Nothing of that name (the message lists the bundled maps when there are any).
    ValueError
        The file is not a map (the reader's message names the file and line).
    """
    if isinstance(spec, ErrorMap):
        return [(str(spec.meta.get("source", "map")), spec)]
    sources = map_sources(spec)
    if len(sources) == 1 and sources[0] is spec:
        return _load_one(spec)
    out = []
    for src in sources:
        try:
            out += _load_one(src)
        except (FirmwareMapError, ValueError) as exc:
            if skipped is None:
                raise
            skipped.append((str(src), str(exc)))
    return out


def _load_one(spec) -> list[tuple[str, ErrorMap]]:
    s = str(spec)
    try:
        real = list_real_maps()
    except FileNotFoundError:
        real = []
    if s == "real":
        if not real:
            raise FileNotFoundError("no bundled real maps: they ship with the repository (data/heightmaps/), "
                                    "work from a clone of it")
        return [(n, load_real_map(n)) for n in real]
    if s in real:
        return [(s, load_real_map(s))]
    path = Path(s)
    if path.is_dir():
        if (path / "xy_results.csv").is_file():
            ex, ey, _ = load_xy_maps(path, progress=False)
            return [(path.name, ex), (path.name, ey)]
        return [(path.name, load_z_map(path))]
    if path.is_file():
        sidecar = path.with_suffix(path.suffix + ".json")
        if path.suffix.lower() == ".csv" and sidecar.is_file():
            return [(path.stem, ErrorMap.load(path))]
        return [(path.stem, load_firmware_map(path))]
    hint = f"; bundled real maps: real (all), {', '.join(real)}" if real else ""
    raise FileNotFoundError(f"--map {s!r}: no such file, folder, session folder or bundled map{hint}")


def _unique_names(maps: list[tuple[str, ErrorMap]]) -> list[tuple[str, ErrorMap]]:
    """The same maps with unique names: a repeated name gets its file's folder, then a number, added."""
    taken: set[str] = set()
    out = []
    for name, emap in maps:
        key = name
        if key in taken:
            src = emap.meta.get("source") if isinstance(emap.meta, dict) else None
            if src:
                key = f"{Path(str(src)).parent.name}_{name}"
            k = 2
            while key in taken:
                key = f"{name}_{k}"
                k += 1
        taken.add(key)
        out.append((key, emap))
    return out


def compare_maps(maps, schemes=None, *, evaluation: str = HEADLINE, coarse_spacing: float | None = None, k: int = 5,
                 seed: int = 0, geometry=None, progress: bool = False, done: dict | None = None,
                 on_done: Callable | None = None):
    """Score every scheme on every map (the headline protocol by default).

    Parameters
    ----------
    maps : sequence of (name, ErrorMap)
        E.g. from :func:`load_maps`.
    schemes : sequence of str, optional
        Default: :data:`MAP_SCHEMES` that are registered (``model``/``hybrid``
        only with ``geometry``).
    evaluation : {"held-out", "kfold", "loo"}
        ``"held-out"`` (the headline: the same interpolated points for every
        scheme, the rim on rows of its own); ``"kfold"``/``"loo"`` score the fill
        of a missing node (:data:`pkmcal.studies.evaluate.EVALUATION_MEANING`).
    coarse_spacing : float, optional
        Held-out sub-grid spacing [mm] (default: twice each map's spacing).
    k, seed : k-fold settings.
    geometry : DeltaGeometry, optional
        Nominal geometry for the model-based schemes.
    progress : bool
        A progress bar over the maps (over the fits for a single map).
    done : dict, optional
        ``{(name, direction): (frame, (points (N, 2), {scheme: (N,)}))}`` of maps
        already scored (a resumed run): used as they are, not computed again.
    on_done : callable, optional
        ``on_done(name, emap, frame, residuals, wall_s)`` after each map is scored
        (not for those in ``done``), e.g. to write its results at once.

    Returns
    -------
    (DataFrame, dict)
        The tidy table (:data:`pkmcal.studies.evaluate.COLUMNS`) and the residuals
        ``{(source, direction): (points (N, 2), {scheme: (N,)})}``.
    """
    if evaluation not in EVALUATIONS:
        raise ValueError(f"--evaluation must be one of {', '.join(EVALUATIONS)}, got {evaluation!r}")
    schemes = _map_schemes(schemes, geometry)
    done = done or {}
    frames, residuals = [], {}
    maps = list(maps)
    bar = tqdm(total=len(maps), disable=not progress or len(maps) < 2, desc="maps", unit="map")
    for name, emap in maps:
        key = (name, emap.direction)
        if key in done:
            f, pair = done[key]
            frames.append(f)
            residuals[key] = pair
            bar.update(1)
            continue
        t0 = time.perf_counter()
        f, res = evaluate_map(emap, schemes, evaluation, k=k, seed=seed, coarse_spacing=coarse_spacing,
                              source=name, geometry=geometry, progress=progress and len(maps) == 1,
                              return_residuals=True)
        wall = time.perf_counter() - t0
        frames.append(f)
        residuals[key] = (emap.points[:, :2], res)
        if on_done is not None:
            on_done(name, emap, f, residuals[key], wall)
        bar.update(1)
    bar.close()
    return pd.concat(frames, ignore_index=True), residuals


def per_map_table(frame: pd.DataFrame, maps, floor: dict | None = None, walls: dict | None = None) -> pd.DataFrame:
    """One row per map and direction: how it was read, its points and each scheme's headline error.

    Parameters
    ----------
    frame : DataFrame
        :func:`compare_maps`'s table.
    maps : sequence of (name, ErrorMap)
    floor : dict, optional
        :func:`pkmcal.studies.realmaps.noise_floor`'s result.
    walls : dict, optional
        ``{name: wall time [s]}`` of scoring each map.

    Returns
    -------
    DataFrame
        Columns ``source, direction, machine, padding, n_measured, n_train, n_test, n_rim, wall_s,
        floor_mean_abs_mm, best_scheme, best_mean_abs_mm``, then ``mean_abs_<scheme>`` [mm] per scheme
        and, where the map has a floor, ``ratio_<scheme>`` (error / floor).
    """
    head = pooled(frame)
    rim = rim_rows(frame)
    schemes = list(dict.fromkeys(head["scheme"]))
    floor_of = (floor or {}).get("map_floor", {})
    rows = []
    for name, emap in maps:
        h = head[(head["source"] == name) & (head["direction"] == emap.direction)]
        if h.empty:
            continue
        r = rim[(rim["source"] == name) & (rim["direction"] == emap.direction)]
        meta = emap.meta if isinstance(emap.meta, dict) else {}
        ok = h[np.isfinite(h["mean_abs"].astype(float))].sort_values("mean_abs", kind="stable")
        fl = float(floor_of.get(name, float("nan"))) if emap.direction == "z" else float("nan")
        row = {"source": name, "direction": emap.direction, "machine": machine_of(name, emap),
               "padding": meta.get("padding", ""), "n_measured": int(emap.usable.sum()),
               "n_train": int(h["n_train"].max()), "n_test": int(h["n_test"].max()),
               "n_rim": int(r["n_test"].max()) if len(r) else 0,
               "wall_s": float((walls or {}).get(name, float("nan"))), "floor_mean_abs_mm": fl,
               "best_scheme": ok["scheme"].iloc[0] if len(ok) else "",
               "best_mean_abs_mm": float(ok["mean_abs"].iloc[0]) if len(ok) else float("nan")}
        by = h.set_index("scheme")["mean_abs"].astype(float)
        for sch in schemes:
            row[f"mean_abs_{sch}"] = float(by.get(sch, float("nan")))
        if np.isfinite(fl):
            for sch in schemes:
                row[f"ratio_{sch}"] = row[f"mean_abs_{sch}"] / fl
        rows.append(row)
    return pd.DataFrame(rows)


def compare_machine(machine, schemes=None, *, spacing: float | None = None, spacings: Sequence[float] | None = None,
                    cycles: int | None = None, measurement: str = "direct", verify_spacing: float | None = None,
                    quick: bool = False, seed: int | None = None, evaluation: str = HEADLINE, k: int | None = None,
                    progress: bool = False):
    """Learning curve of every scheme on a simulated machine, verified against its truth.

    Parameters
    ----------
    machine : preset name, machine TOML file or MachineSpec
    schemes : sequence of str, optional
        Default: the registered :data:`MACHINE_SCHEMES`.
    spacing : float, optional
        The main calibration spacing [mm] (residual maps and the cross-validation
        of the measured maps are drawn for it); default 10 (quick: 20).
    spacings : sequence of float, optional
        The learning curve's spacings; default those of
        :data:`pkmcal.studies.study.DEFAULT_SPACINGS` not finer than ``spacing``.
    cycles : int, optional
        Measurement cycles (default 2; quick 1).
    measurement : {"direct", "procedure"}
        x-y measurement (see :func:`pkmcal.studies.study.calibrate_and_verify`).
    verify_spacing : float, optional
        Verification grid [mm]; default half the finest spacing.
    evaluation, k : how the measured maps are scored (default the headline ``"held-out"``; k-fold: k
        folds, default 5, quick 3).

    Returns
    -------
    dict
        ``curve`` (learning-curve DataFrame), ``evaluation`` (cross-validation of
        the measured maps at ``spacing``), ``after`` ({scheme: {direction:
        ErrorMap}} at ``spacing``), ``settings``.
    """
    spec = load_machine_spec(machine)
    if schemes is None:
        schemes = available_schemes(QUICK["schemes"] if quick else MACHINE_SCHEMES)
    schemes = _parse_schemes(schemes)
    if spacing is None:
        spacing = QUICK["spacing"] if quick else 10.0
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"--spacing must be a positive number of mm, got {spacing}")
    if spacings is None:
        spacings = QUICK["spacings"] if quick else tuple(s for s in DEFAULT_SPACINGS if s >= spacing)
    spacings = sorted({float(s) for s in spacings} | {float(spacing)}, reverse=True)
    cycles = int(cycles if cycles is not None else (QUICK["cycles"] if quick else 2))
    if verify_spacing is None:
        verify_spacing = QUICK["verify_spacing"] if quick else min(spacings) / 2
    common = dict(cycles=cycles, measurement=measurement, verify_spacing=float(verify_spacing))
    base_seed = int(spec.seed if seed is None else seed)
    rows, maps = calibrate_and_verify(spec, spacing, schemes, seed=base_seed, task_id=f"s{spacing:g}",
                                      return_maps=True, progress=progress, **common)
    others = [s for s in spacings if s != spacing]
    curve = pd.DataFrame(rows)
    if others:
        rest = learning_curve(spec, schemes, others, seed=base_seed + 1, progress=progress, **common)
        curve = pd.concat([curve, rest], ignore_index=True)
    curve = curve.sort_values("spacing", ascending=False, kind="stable").reset_index(drop=True)
    evaluation_frames = []
    for emap in maps["measured"].values():
        evaluation_frames.append(evaluate_map(emap, [s for s in schemes], evaluation,
                                              k=k or (QUICK["k"] if quick else 5), seed=0, source=spec.name,
                                              geometry=spec.nominal))
    ev = pd.concat(evaluation_frames, ignore_index=True) if evaluation_frames else None
    return {"curve": curve, "evaluation": ev, "after": maps["after"], "measured": maps["measured"],
            "settings": {"spacing": float(spacing), "spacings": spacings, "verify_spacing": float(verify_spacing),
                         **common, "machine": spec.name, "description": spec.description,
                         "radius": spec.workspace_radius}}


# ------------------------------------------------------------------------------------------- output

def _md_table(df: pd.DataFrame, floatfmt: str = "{:.4f}") -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(str(c) for c in cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            if isinstance(v, (float, np.floating)):
                cells.append("" if not np.isfinite(v) else floatfmt.format(v))
            else:
                cells.append(str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _pivot(frame: pd.DataFrame, index: list[str], metric: str = "mean_abs") -> pd.DataFrame:
    p = frame.pivot_table(index=index, columns="direction", values=metric, aggfunc="median")
    p = p[[d for d in ("x", "y", "z") if d in p.columns]]
    p.columns = [f"{d} {metric} [mm]" for d in p.columns]
    return p.reset_index()


def _save(fig, stem: Path) -> list[Path]:
    return save_figure(fig, stem)


#: What ``run_compare`` writes at the top of its folder, by name pattern (per_map results: ``maps/``).
OUTPUT_PATTERNS = ("summary.md", "results.csv", "per_map.csv", "scheme_floors.csv", "geometry.csv",
                   "evaluation.csv", "scheme_bars.*", "learning_curve.*", "residuals_*.*")


def _remove_stale(out: Path, files) -> None:
    """Remove what an earlier compare wrote into ``out`` and this run did not (a residual figure of a
    map no longer compared, scheme_floors.csv of a run with the floor, geometry.csv of one with --config),
    so that the folder holds one run's results. Called after this run's files are written: a run that
    fails leaves the earlier results as they were."""
    keep = {Path(f).resolve() for f in files}
    for pattern in OUTPUT_PATTERNS:
        for f in out.glob(pattern):
            if f.is_file() and f.resolve() not in keep:
                f.unlink()


def _map_summary(frame: pd.DataFrame, best: pd.DataFrame, evaluation: str, schemes, files, wall: float, *,
                 floor: dict | None = None, per_map: pd.DataFrame | None = None, skipped=(), resumed=(),
                 figures: int = RESIDUAL_FIGURES, scheme_floors: pd.DataFrame | None = None) -> str:
    pool = pooled(frame)
    how = EVALUATION_MEANING[evaluation]
    table = pool[["source", "direction", "scheme", "mean_abs", "rms", "max_abs", "p95", "n_train", "n_test",
                  "test_points", "fit_s", "predict_s"]]
    errs = pool[pool["error"].astype(str) != ""][["source", "direction", "scheme", "error"]]
    n_maps = len(set(pool["source"]))
    lines = [f"# pkmcal compare: {n_maps} map(s), {len(schemes)} scheme(s)", "",
             f"Evaluation: **{evaluation}** ({how}). Errors [mm] are |predicted - measured| at the held-out "
             "points: how well each scheme would compensate where it was not measured. Times [s] are wall "
             "times of the fits and predictions (summed over folds). `test_points` names the scored points "
             "(count and hash): equal within a map, every scheme was scored on the same points.", ""]
    if evaluation != HEADLINE:
        lines += [f"This is not the headline protocol (`{HEADLINE}`): it scores how a scheme fills a missing node, "
                  "which a firmware mesh does by its own local fill, not by the interpolation it applies between "
                  "nodes.", ""]
    lines += ["## Best scheme per map and direction", "", _md_table(best), ""]
    if n_maps > 1:
        agg = pool.groupby("scheme").agg(median=("mean_abs", "median"), maps=("mean_abs", "count"))
        med = agg.sort_values("median").reset_index().rename(columns={"median": "median mean_abs [mm]",
                                                                     "maps": "maps scored"})
        lines += ["## Median over the maps", "", _md_table(med), ""]
    if floor is not None and floor.get("machines"):
        ft = floor_table(frame, floor)
        mach = pd.DataFrame([{"machine": m, "maps": len(v["maps"]), "sigma [mm]": v["sigma_mm"],
                              "floor mean_abs [mm]": v["floor_mean_abs_mm"], "tightest pair": " / ".join(v["pair"])}
                             for m, v in floor["machines"].items()])
        pairs = pd.DataFrame(floor["pairs"])[["machine", "a", "b", "n", "sigma_plane_mm", "sigma_mm"]]
        lines += ["## Noise floor of the maps", "",
                  "Repeat maps of one machine, differenced on their common nodes after removing a fitted "
                  f"{FLOOR_REMOVED} (a new session re-levels and may re-calibrate a delta: tilt, height and the "
                  "bowl of a changed delta radius); what remains is the probe's noise plus anything else that "
                  "changed, so each pair's sigma (rms / sqrt 2, per map) is an upper bound and the tightest pair "
                  "is taken. A scheme's held-out mean abs error cannot fall below sigma sqrt(2/pi), the mean "
                  "|noise| at the scored points.", "", _md_table(mach), "",
                  "Each scheme beside the floor (maps of a machine with a floor; ratio = error / floor, median "
                  "over the maps):", "", _md_table(ft), "", "Pairs:", "", _md_table(pairs), ""]
        if scheme_floors is not None and len(scheme_floors):
            lines += ["### Each scheme beside its own floor", "",
                      "The bare floor above is the scored points' own noise. A prediction from noisy fitted "
                      "points carries their noise too, and firmware probes a mesh row by row in alternating "
                      "directions: part of each reading flips with the direction (the probing-direction term, "
                      "fitted per map), and the fitted sub-grid's rows were all probed one way. A scheme's own "
                      "floor is its held-out score on synthetic readings of only that noise and that term, on "
                      "the same split (`scheme_floors.csv`, 8 draws); ratio = error / own floor, median per "
                      "machine:", "", _md_table(scheme_floor_summary(scheme_floors)), ""]
    elif floor is not None:
        lines += ["## Noise floor of the maps", "", "No two maps of one machine share enough nodes: no floor "
                  "(repeat maps of one printer on the same mesh give one).", ""]
    rim = rim_rows(frame)
    if len(rim):
        r = rim.groupby("scheme").agg(median=("mean_abs", "median"), maps=("mean_abs", "count"),
                                      points=("n_test", "sum")).sort_values("median").reset_index()
        lines += ["## Rim extrapolation (not in the headline)", "",
                  "The measured points outside the hull of the fitted sub-grid, predicted by the same fits:",
                  "", _md_table(r.rename(columns={"median": "median mean_abs [mm]", "maps": "maps scored",
                                                  "points": "points"})), ""]
    if per_map is not None and len(per_map) > 1:
        cols = [c for c in ("source", "direction", "machine", "padding", "n_measured", "n_train", "n_test", "n_rim",
                            "best_scheme", "best_mean_abs_mm", "floor_mean_abs_mm", "wall_s") if c in per_map]
        lines += ["## Per map (`per_map.csv` has every scheme)", "", _md_table(per_map[cols]), ""]
    lines += ["## All schemes", "", _md_table(table), ""]
    if len(errs):
        lines += ["## Schemes that could not be fitted", "", _md_table(errs), ""]
    if skipped:
        lines += ["## Files not read as maps", ""] + [f"- `{f}`: {why}" for f, why in skipped] + [""]
    if resumed:
        lines += [f"Resumed: {len(resumed)} map(s) read back from `maps/` (scored by an earlier run with the same "
                  "settings).", ""]
    figs = [f for f in files if f.suffix == ".png"]
    lines += ["## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figs]
    if n_maps > figures:
        lines += ["", f"Residual figures for the first {figures} of the {n_maps} maps (`--residual-figures N`)."]
    lines += ["", f"Files: `results.csv` (tidy, one row per scheme and fold; fold `all` is the headline, fold `rim` "
                  "the rim extrapolation), `per_map.csv`, `maps/` (each map's rows and residuals), the figures as "
                  f"PDF and PNG. Wall time {wall:.1f} s.", ""]
    return "\n".join(lines)


def _machine_summary(res: dict, best: pd.DataFrame, files, wall: float) -> str:
    st = res["settings"]
    curve = res["curve"]
    main = curve[curve["spacing"] == st["spacing"]]
    table = _pivot(main, ["scheme"])
    ratio = _pivot(main, ["scheme"], "ratio_to_oracle")
    table = table.merge(ratio, on="scheme")
    lc = _pivot(curve, ["spacing", "n_points", "scheme"])
    sess = curve.groupby("spacing", as_index=False).agg(n_points=("n_points", "first"),
                                                        z_session_min=("z_session_s", "first"),
                                                        xy_session_min=("xy_session_s", "first"))
    sess["z_session_min"] /= 60.0
    sess["xy_session_min"] /= 60.0
    oracle = curve[curve["scheme"] == "oracle"].groupby("direction")["mean_abs"].median()
    needs = []
    for d, floor in oracle.items():
        n = session_needed(curve[curve["direction"] == d], 1.2 * floor)
        needs.append(n)
    needs = pd.concat(needs, ignore_index=True) if needs else pd.DataFrame()
    lines = [f"# pkmcal compare: simulated machine `{st['machine']}`", "", st["description"], "",
             f"Calibrated at {', '.join(f'{s:g}' for s in st['spacings'])} mm ({st['cycles']} cycle(s), x-y measured "
             f"`{st['measurement']}`{' (measurement model: true spot + vision noise, not the image pipeline)' if st['measurement'] == 'direct' else ''}); "
             f"every scheme verified against the simulator's truth on the {st['verify_spacing']:g} mm grid "
             "(true deviation after compensation, the machine really moving: backlash and repeatability "
             "included; no camera or indicator noise). The oracle inverts the true error exactly: its row is "
             "the floor under the same run conditions.", "",
             f"## Best scheme per direction at {st['spacing']:g} mm", "", _md_table(best), "",
             f"## All schemes at {st['spacing']:g} mm: mean abs error after compensation and ratio to the oracle",
             "", _md_table(table), "",
             "## Learning curve", "", _md_table(lc), "",
             "Simulated measurement time of one session (all cycles; image processing not included):", "",
             _md_table(sess, "{:.1f}"), ""]
    if len(needs):
        lines += ["Shortest session within 20 % of the oracle's error:", "", _md_table(needs), ""]
    ev = res.get("evaluation")
    if ev is not None and len(ev):
        lines += [f"## Cross-validation of the measured maps at {st['spacing']:g} mm (no truth needed)", "",
                  "The ranking a user without a simulator gets from the data alone (`evaluation.csv`):", "",
                  _md_table(_pivot(pooled(ev), ["scheme"])), ""]
    figs = [f for f in files if f.suffix == ".png"]
    lines += ["## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figs]
    lines += ["", f"Files: `results.csv` (learning curve, tidy), `evaluation.csv`, the figures as PDF and PNG. "
                  f"Wall time {wall:.1f} s.", ""]
    return "\n".join(lines)


def _map_schemes(schemes, geometry) -> list[str]:
    """The schemes a map compare runs: the given ones, or the registered defaults (model/hybrid with geometry)."""
    if schemes is None:
        schemes = available_schemes(MAP_SCHEMES)
        if geometry is not None:
            schemes += available_schemes(("model", "hybrid"))
    return _parse_schemes(schemes)


def _map_fingerprint(emap: ErrorMap) -> str:
    h = hashlib.sha1()
    for a in (emap.points, emap.deviation, emap.usable):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()[:16]


def _map_file(out: Path, name: str, direction: str) -> Path:
    return out / "maps" / f"{_safe(name)}_{direction}.json"


def _plain(v):
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _write_map_result(out: Path, settings: dict, name: str, emap: ErrorMap, frame: pd.DataFrame, pair, wall: float):
    """One map's rows and residuals, written atomically as soon as the map is scored (what ``resume`` reads)."""
    xy, res = pair
    doc = {"settings": settings, "source": name, "direction": emap.direction, "fingerprint": _map_fingerprint(emap),
           "wall_s": float(wall), "rows": [{k: _plain(v) for k, v in r.items()} for r in frame.to_dict("records")],
           "points": np.asarray(xy, float).tolist(),
           "residuals": {s: [_plain(v) for v in np.asarray(r, float)] for s, r in res.items()}}
    atomic_write(_map_file(out, name, emap.direction), json.dumps(doc))


def _map_results(out: Path, settings: dict, maps, resume: bool) -> tuple[dict, dict, list]:
    """The maps an earlier run finished (``resume``), as ``compare_maps(done=...)`` takes them.

    Without ``resume`` the earlier per-map files are removed (this run writes its own).
    """
    folder = out / "maps"
    if not resume:
        if folder.is_dir():
            for f in folder.glob("*.json"):
                f.unlink()
        return {}, {}, []
    done, walls, resumed = {}, {}, []
    for name, emap in maps:
        f = _map_file(out, name, emap.direction)
        if not f.is_file():
            continue
        try:
            doc = json.loads(f.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"--resume: {f} cannot be read ({exc}); delete it to score {name} again") from None
        if doc.get("settings") != json.loads(json.dumps(settings)):
            theirs = doc.get("settings") or {}
            diff = ", ".join(f"{k} {theirs.get(k)!r} (now {v!r})" for k, v in settings.items() if theirs.get(k) != v)
            raise ValueError(f"--resume: the results in {out} were computed with other settings ({diff}); run "
                             "without --resume to start again, or choose another --out")
        if doc.get("fingerprint") != _map_fingerprint(emap):
            continue   # the map changed since: score it again
        frame = pd.DataFrame(doc["rows"], columns=COLUMNS)
        for c in ("error", "warning", "test_points"):
            frame[c] = frame[c].fillna("")
        xy = np.asarray(doc["points"], float)
        res = {s: np.array([np.nan if v is None else v for v in r], float) for s, r in doc["residuals"].items()}
        done[(name, emap.direction)] = (frame, (xy, res))
        walls[name] = float(doc.get("wall_s", float("nan")))
        resumed.append(name)
    return done, walls, resumed


def run_compare(out, *, maps=None, machine=None, schemes=None, spacing: float | None = None,
                evaluation: str = HEADLINE, quick: bool = False, measurement: str = "direct",
                cycles: int | None = None, k: int = 5, seed: int | None = None,
                progress: bool = False, force: bool = False, config=None, resume: bool = False,
                floor: bool = True, residual_figures: int = RESIDUAL_FIGURES) -> CompareResult:
    """Compare schemes on measured maps or on a simulated machine and write the results folder.

    Parameters
    ----------
    out : path
        Results folder (created and marked as a compare's; the files of an earlier
        compare in it are replaced). A folder that another command made, or one
        that is not empty and unmarked, is refused unless ``force=True``.
    maps : str, path, ErrorMap or list of them
        See :func:`load_maps` (a folder of maps or a glob too; its files that are
        not maps are listed in ``summary.md``). Exactly one of ``maps`` and ``machine``.
    machine : preset name, machine TOML file or MachineSpec
    schemes : comma-separated str or sequence, optional
    spacing : float, optional
        Maps: the coarse sub-grid of ``evaluation="held-out"`` [mm]. Machine: the
        main calibration spacing [mm].
    evaluation : {"held-out", "kfold", "loo"}
        ``"held-out"``, the headline protocol (default); ``"kfold"`` and ``"loo"``
        score the fill of a missing node.
    quick : bool
        Coarse settings that run in seconds (:data:`QUICK`).
    measurement, cycles : machine only (see :func:`compare_machine`).
    k, seed : k-fold settings (and the machine's noise seed); ``seed`` a whole number >= 0.
    force : bool
        Write into ``out`` even if another command made it (``--force``).
    resume : bool
        Maps: read back the maps an earlier run in ``out`` finished (``maps/``,
        written atomically as each map finishes) and score only the others. The
        earlier run's settings (schemes, evaluation, spacing, k, seed) must be the
        same (else ValueError); a map whose content changed is scored again.
    floor : bool
        Maps: estimate the noise floor from repeat maps of one machine
        (:func:`pkmcal.studies.realmaps.noise_floor`) and put each scheme beside it; on the
        headline protocol also beside its own floor (the probe's noise, the training noise its
        prediction carries and the probing-direction term, by simulation:
        :func:`pkmcal.studies.realmaps.scheme_floor_table`, ``scheme_floors.csv``).
    residual_figures : int
        Maps: draw the residual figure of the first this many maps (default :data:`RESIDUAL_FIGURES`).
    config : path, sequence of paths or PrinterConfig, optional
        Maps only: the printer's configuration (RRF ``config.g`` [+ ``config-override.g``], Klipper
        ``printer.cfg``; :func:`pkmcal.export.printer_config.read_printer_config`). Its nominal
        geometry lets ``model`` and ``hybrid`` run (added to the default schemes), and each map's
        geometry is identified (:func:`pkmcal.studies.geometry.identify_map_geometry`):
        ``geometry.csv`` and a section of ``summary.md`` say what the map determines.

    Returns
    -------
    CompareResult

    Raises
    ------
    pkmcal.common.outputs.OutputFolderError
        ``out`` belongs to another command (see ``force``); nothing is computed or written.
    """
    if (maps is None) == (machine is None):
        raise ValueError("give exactly one of --map and --machine")
    if config is not None and maps is None:
        raise ValueError("--config is the printer configuration of measured maps: give it with --map (a simulated "
                         "--machine has its own nominal geometry)")
    cfg = None
    if config is not None:
        cfg = config if isinstance(config, PrinterConfig) else read_printer_config(config)
    if evaluation not in EVALUATIONS:
        raise ValueError(f"--evaluation must be one of {', '.join(EVALUATIONS)}, got {evaluation!r}")
    if seed is not None:
        seed = whole(seed, "--seed", minimum=0, hint="the noise or k-fold seed")
    t0 = time.perf_counter()
    earlier = output_command(out) == "compare"   # an earlier compare's files may be here
    out = claim_output_folder(out, "compare", force=force)
    files: list[Path] = []
    if maps is not None:
        specs = maps if isinstance(maps, (list, tuple)) else [maps]
        skipped: list = []
        loaded = _unique_names([m for sp in specs for m in load_maps(sp, skipped)])
        if not loaded:
            raise ValueError("no map to compare" + (f"; not maps: {'; '.join(f'{f}: {w}' for f, w in skipped[:3])}"
                                                    if skipped else ""))
        geometry = None if cfg is None else cfg.geometry
        used_schemes = _map_schemes(schemes, geometry)
        kk, ss = (QUICK["k"] if quick else k), (0 if seed is None else seed)
        settings = {"schemes": used_schemes, "evaluation": evaluation, "coarse_spacing": spacing, "k": kk,
                    "seed": ss, "geometry": None if geometry is None else repr(geometry)}
        done, walls, resumed = _map_results(out, settings, loaded, resume)

        def write_map(name, emap, f, pair, wall):
            walls[name] = wall
            _write_map_result(out, settings, name, emap, f, pair, wall)

        frame, residuals = compare_maps(loaded, used_schemes, evaluation=evaluation, coarse_spacing=spacing,
                                        k=kk, seed=ss, geometry=geometry, progress=progress, done=done,
                                        on_done=write_map)
        reports = None if cfg is None else [identify_map_geometry(m, cfg, source=n) for n, m in loaded]
        nf = noise_floor(loaded) if floor else None
        own = None
        if nf is not None and nf.get("machines") and evaluation == HEADLINE:
            own = scheme_floor_table(loaded, frame, nf, coarse_spacing=spacing, geometry=geometry)
        per_map = per_map_table(frame, loaded, nf, walls)
        best = best_schemes(frame)
        atomic_write(out / "results.csv", frame.to_csv(index=False, float_format="%.6g"))
        atomic_write(out / "per_map.csv", per_map.to_csv(index=False, float_format="%.6g"))
        files += [out / "results.csv", out / "per_map.csv"]
        if own is not None:
            atomic_write(out / "scheme_floors.csv", own.to_csv(index=False, float_format="%.6g"))
            files.append(out / "scheme_floors.csv")
        residual_figures = whole(residual_figures, "--residual-figures", minimum=0)
        for (src, d), (xy, res) in list(residuals.items())[:residual_figures]:
            fig = figure_residual_maps(xy, res, direction=d, title=f"{src}: {evaluation} residual "
                                                                    rf"$\Delta {d}^d$ (predicted - measured)")
            files += _save(fig, out / f"residuals_{_safe(src)}_{d}")
        fig = plot_scheme_bars(frame, by="source" if frame["source"].nunique() > 1 else "direction")
        files += _save(fig, out / "scheme_bars")
        used = list(dict.fromkeys(frame["scheme"]))
        if reports:
            atomic_write(out / "geometry.csv", geometry_table(reports).to_csv(index=False, float_format="%.8g"))
            files.append(out / "geometry.csv")
        text = _map_summary(frame, best, evaluation, used, files, time.perf_counter() - t0, floor=nf,
                            per_map=per_map, skipped=skipped, resumed=resumed, figures=residual_figures,
                            scheme_floors=own)
        if reports:
            text += "\n" + geometry_markdown(reports)
        atomic_write(out / "summary.md", text)
        files.append(out / "summary.md")
        if earlier:
            _remove_stale(out, files)
        return CompareResult(out=out, table=frame, best=best, files=files, geometry=reports, floor=nf,
                             per_map=per_map, skipped=skipped, resumed=resumed, scheme_floors=own)

    res = compare_machine(machine, schemes, spacing=spacing, cycles=cycles, measurement=measurement, quick=quick,
                          seed=seed, evaluation=evaluation, k=QUICK["k"] if quick else k, progress=progress)
    curve = res["curve"]
    st = res["settings"]
    best = best_schemes(curve[curve["spacing"] == st["spacing"]], by=("direction",))
    oracle = curve[(curve["spacing"] == st["spacing"]) & (curve["scheme"] == "oracle")].set_index("direction")
    best["ratio_to_oracle"] = [r["mean_abs"] / oracle.loc[r["direction"], "mean_abs"] for _, r in best.iterrows()]
    atomic_write(out / "results.csv", curve.to_csv(index=False, float_format="%.6g"))
    files.append(out / "results.csv")
    if res["evaluation"] is not None:
        atomic_write(out / "evaluation.csv", res["evaluation"].to_csv(index=False, float_format="%.6g"))
        files.append(out / "evaluation.csv")
    files += _save(figure_learning_curves(curve), out / "learning_curve")
    files += _save(plot_scheme_bars(curve[curve["spacing"] == st["spacing"]]), out / "scheme_bars")
    after = res["after"]
    for d in ("x", "y", "z"):
        per = {s: m[d].deviation for s, m in after.items() if d in m}
        if not per:
            continue
        xy = next(iter(after.values()))[d].points[:, :2]
        fig = figure_residual_maps(xy, per, direction=d, radius=st["radius"],
                                   title=rf"{st['machine']}, {st['spacing']:g} mm: true $\Delta \hat {d}^d$ after "
                                         "compensation")
        files += _save(fig, out / f"residuals_{_safe(st['machine'])}_{d}")
    text = _machine_summary(res, best, files, time.perf_counter() - t0)
    atomic_write(out / "summary.md", text)
    files.append(out / "summary.md")
    if earlier:
        _remove_stale(out, files)
    return CompareResult(out=out, table=curve, best=best, files=files, evaluation=res["evaluation"])
