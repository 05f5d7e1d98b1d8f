"""Real bed meshes of delta printers shipped with the repository (``data/heightmaps/``, CC0-1.0).

Klipper profiles measured by other people on FLSUN delta printers (see
``data/heightmaps/SOURCES.md`` for the attribution). They are real z error maps
of linear-delta machines: test data for the firmware readers and for comparing
fitting schemes on something that is not simulated. The files live in the
repository's data folder, not in the package, so an installed wheel has none.

Several of them are repeat maps of one machine (:data:`MACHINES`: the same
FLSun V400 at three commits of its owner's config, the same FLSun Super Racer
in three profiles). :func:`noise_floor` estimates the probe's repeatability
from such repeats: it differences two maps of one machine on their common
nodes, removes what a new session of a delta changes on purpose (the tilt and
height, a fitted plane, and the bowl of a changed delta radius, a fitted
``x^2 + y^2`` term) and takes what remains as noise, σ = rms / sqrt(2) per
map. Whatever else really changed between the sessions stays in that rest,
so each pair's σ is an upper bound on the probe's noise; the tightest pair of
a machine is its estimate. The floor of a scheme's held-out mean absolute error
is then σ sqrt(2 / π): the mean |noise| at the scored points, which no scheme
can predict (:func:`floor_table` puts each scheme's error beside it as a ratio).
The bundled set holds 8 maps; the issue's authors compared 47 to 59 maps that
are not in the repository.

That floor is a bare one: the held-out point's own noise. A prediction from
noisy training points carries their noise too, and Klipper probes a mesh
row by row along x in alternate directions (a zig-zag), so whatever the
probe reads differently when it travels the other way flips sign from one row
to the next. The headline protocol fits every second row, all probed in one
direction, and scores the rows between them, probed in the other: that part
of the readings is invisible to every fit and doubles on the scored rows.
Repeat maps do not see it either (it repeats from session to session and
cancels in their difference). :func:`direction_term` measures it on a whole map
and :func:`scheme_floor` gives each scheme's own floor: what it scores, on the
same split, on readings that are only the probe's noise and that direction
term (a bed it reproduces exactly).
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from pkmcal.errormap import ErrorMap
from pkmcal.export.firmware import load_firmware_map
from pkmcal.studies.evaluate import held_out_grid, map_lattice, pooled

__all__ = ["REAL_MAPS_DIR", "MACHINES", "FLOOR_REMOVED", "list_real_maps", "real_map_path", "load_real_map",
           "machine_of", "noise_floor", "floor_table", "DIRECTION_SURFACE_DEGREE", "direction_term", "scheme_floor",
           "scheme_floor_table", "scheme_floor_summary"]

REAL_MAPS_DIR = Path(__file__).resolve().parents[2] / "data" / "heightmaps"
"""Where the maps are: ``<repository>/data/heightmaps``."""

_SUFFIXES = (".cfg", ".csv")

MACHINES = {
    "flsun-v400_fzechert_default_613f830": "fzechert FLSun V400",
    "flsun-v400_fzechert_default_9ef6cb5": "fzechert FLSun V400",
    "flsun-v400_fzechert_default_7f90929": "fzechert FLSun V400",
    "flsun-v400_fzechert_working_default_613f830": "fzechert FLSun V400",
    "flsun-sr_cupsster_default_2505a43": "cupsster FLSun Super Racer",
    "flsun-sr_cupsster_bed_mesh_60_2505a43": "cupsster FLSun Super Racer",
    "flsun-sr_cupsster_bed_mesh_65_2505a43": "cupsster FLSun Super Racer",
    "flsun-sr_danorder_default_337b126": "danorder FLSun Super Racer",
}
"""The machine of each bundled map (data/heightmaps/SOURCES.md: one owner's repository, one printer)."""

FLOOR_REMOVED = "plane + bowl (a + b x + c y + d (x^2 + y^2))"
"""What :func:`noise_floor` removes from the difference of two sessions before calling the rest noise."""


def _folder() -> Path:
    if not REAL_MAPS_DIR.is_dir():
        raise FileNotFoundError(f"the real height maps folder {REAL_MAPS_DIR} does not exist; the maps ship with "
                                "the pkmcal repository (data/heightmaps/), not with an installed package: "
                                "work from a clone of the repository")
    return REAL_MAPS_DIR


def list_real_maps() -> list[str]:
    """Names of the real maps (file names without the suffix), sorted.

    Raises
    ------
    FileNotFoundError
        If the data folder is absent (e.g. an installed wheel); the message names it.
    """
    return sorted(p.stem for p in _folder().iterdir() if p.suffix in _SUFFIXES and p.is_file())


def real_map_path(name: str) -> Path:
    """The file of a real map.

    Raises
    ------
    FileNotFoundError
        If the folder or the map is missing (the message lists the maps).
    """
    folder = _folder()
    for suffix in _SUFFIXES:
        p = folder / f"{name}{suffix}"
        if p.is_file():
            return p
    raise FileNotFoundError(f"no real map {name!r} in {folder}; the maps are: {', '.join(list_real_maps())}")


def load_real_map(name: str) -> ErrorMap:
    """A real map as a z error map, the round-bed padding masked.

    Parameters
    ----------
    name : str
        One of :func:`list_real_maps`.

    Returns
    -------
    ErrorMap
        Direction "z", deviation = the firmware's mesh value (Δz^d) [mm] at the
        probed nodes; padded nodes are NaN with flag ``"padded"``;
        ``meta["source"]`` is the file and ``meta["real_map"]`` the name.
    """
    emap = load_firmware_map(real_map_path(name))
    emap.meta["real_map"] = name
    return emap


def machine_of(name: str, emap: ErrorMap | None = None) -> str:
    """The machine a map is of: a bundled map's from :data:`MACHINES`, else the folder of its file.

    Maps of one folder are taken as maps of one machine (a user's folder of
    repeat maps); say otherwise with ``groups=`` of :func:`noise_floor`.
    """
    if name in MACHINES:
        return MACHINES[name]
    src = (emap.meta.get("source") if emap is not None and isinstance(emap.meta, dict) else None) or name
    return f"folder {Path(str(src)).resolve().parent}"


_SAME_NODE_MM = 0.05
"""Nodes of two maps this close [mm] are one node (firmware meshes round node positions to 0.01 mm)."""


def _common(a: ErrorMap, b: ErrorMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x-y (M, 2) [mm] of the usable nodes two maps share, and both maps' deviations there (M,) [mm]."""
    ua, ub = np.flatnonzero(a.usable), np.flatnonzero(b.usable)
    if ua.size == 0 or ub.size == 0:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    pa, pb = a.points[ua, :2], b.points[ub, :2]
    d, j = cKDTree(pb).query(pa)
    m = d <= _SAME_NODE_MM
    return pa[m], a.deviation[ua[m]], b.deviation[ub[j[m]]]


def noise_floor(maps, groups=None, *, min_common: int = 10) -> dict:
    """The probe's repeatability from repeat maps of one machine, and the floor it sets.

    Parameters
    ----------
    maps : sequence of (name, ErrorMap)
        z maps (e.g. :func:`pkmcal.studies.compare.load_maps`).
    groups : dict, optional
        ``{name: machine}``; default :func:`machine_of` for every map.
    min_common : int
        Fewest common usable nodes for two maps to be compared (maps on other
        lattices, e.g. a 17 x 17 and a 23 x 23 mesh, share only a few).

    Returns
    -------
    dict
        ``removed`` (:data:`FLOOR_REMOVED`); ``pairs``: one dict per compared pair
        (``machine, a, b, n`` common nodes, ``sigma_mm`` after the plane and bowl,
        ``sigma_plane_mm`` after the plane alone); ``machines``: ``{machine:
        {"maps", "sigma_mm", "floor_mean_abs_mm", "pair"}}`` for every machine
        with a pair (σ of its tightest pair [mm]; the floor σ sqrt(2/π) [mm]);
        ``map_floor``: ``{name: floor [mm]}`` for every map of such a machine
        (its unpaired maps too: the same probe).
    """
    maps = [(n, m) for n, m in maps if m.direction == "z"]
    groups = dict(groups or {})
    label = {n: groups.get(n) or machine_of(n, m) for n, m in maps}
    pairs = []
    for (na, a), (nb, b) in itertools.combinations(maps, 2):
        if label[na] != label[nb]:
            continue
        xy, za, zb = _common(a, b)
        if len(xy) < min_common:
            continue
        diff = za - zb
        one = np.ones(len(xy))
        plane = np.column_stack([one, xy])
        bowl = np.column_stack([plane, (xy ** 2).sum(axis=1)])
        sig = {}
        for key, basis in (("sigma_plane_mm", plane), ("sigma_mm", bowl)):
            coef, *_ = np.linalg.lstsq(basis, diff, rcond=None)
            rest = diff - basis @ coef
            # the rest has n - p degrees of freedom; two maps' noise adds: / sqrt(2) for one map
            sig[key] = float(np.sqrt((rest ** 2).sum() / max(len(rest) - basis.shape[1], 1)) / math.sqrt(2))
        pairs.append({"machine": label[na], "a": na, "b": nb, "n": int(len(xy)), **sig})
    machines = {}
    for mach in dict.fromkeys(p["machine"] for p in pairs):
        ps = [p for p in pairs if p["machine"] == mach]
        best = min(ps, key=lambda p: p["sigma_mm"])
        machines[mach] = {"maps": [n for n in label if label[n] == mach], "sigma_mm": best["sigma_mm"],
                          "floor_mean_abs_mm": best["sigma_mm"] * math.sqrt(2 / math.pi),
                          "pair": [best["a"], best["b"]]}
    map_floor = {n: machines[label[n]]["floor_mean_abs_mm"] for n in label if label[n] in machines}
    return {"removed": FLOOR_REMOVED, "pairs": pairs, "machines": machines, "map_floor": map_floor}


def floor_table(frame: pd.DataFrame, floor: dict, metric: str = "mean_abs") -> pd.DataFrame:
    """Each scheme's held-out error beside the noise floor: the ratio, per map and its median.

    Parameters
    ----------
    frame : DataFrame
        An evaluation table (:mod:`pkmcal.studies.evaluate`); its pooled z rows are used.
    floor : dict
        :func:`noise_floor`'s result.

    Returns
    -------
    DataFrame
        One row per scheme, sorted by the median ratio: ``scheme``, ``maps`` (with a
        floor and a finite score), ``median_{metric}_mm`` and ``median_floor_mm``
        over those maps, ``median_ratio`` (median of error / floor over the maps).
    """
    f = pooled(frame)
    f = f[(f["direction"] == "z") & f["source"].isin(list(floor["map_floor"]))].copy()
    f = f[np.isfinite(f[metric].astype(float))]
    f["floor"] = f["source"].map(floor["map_floor"]).astype(float)
    f["ratio"] = f[metric].astype(float) / f["floor"]
    out = f.groupby("scheme", sort=False).agg(maps=("source", "nunique"), **{f"median_{metric}_mm": (metric, "median")},
                                              median_floor_mm=("floor", "median"), median_ratio=("ratio", "median"))
    return out.reset_index().sort_values("median_ratio", kind="stable").reset_index(drop=True)


DIRECTION_SURFACE_DEGREE = 4
"""Degree of the x-y polynomial that stands for the bed while :func:`direction_term` is estimated."""


def direction_term(emap: ErrorMap, degree: int = DIRECTION_SURFACE_DEGREE) -> dict:
    """The part of a mesh's readings that flips sign with the probing direction of its row.

    Klipper probes a mesh row by row (rows of constant y) in a zig-zag, each
    row along x in the direction opposite to the last (the bundled maps are all
    Klipper's; a firmware that probes otherwise needs its own d_j). A reading that
    depends on the travel direction (a probe that triggers late, an effector
    that tilts with the move) then differs by ``d_j (a + b x)`` between rows,
    ``d_j = +1, -1, +1, ...`` alternating with the row index j. It is fitted
    here by least squares on all usable nodes together with a polynomial of
    ``degree`` in x-y for the bed (which cannot alternate from row to row).

    Parameters
    ----------
    emap : ErrorMap
        A z map on a lattice (:func:`pkmcal.studies.evaluate.map_lattice`).
    degree : int
        Degree of the bed's polynomial.

    Returns
    -------
    dict
        ``offset_mm`` (a), ``slope_mm_per_m`` (b, per metre of x), their standard
        errors ``offset_se_mm`` and ``slope_se_mm_per_m``; ``direction`` (N,) int,
        d_j of every point (0 where not usable); ``term_mm`` (N,) d_j (a + b x) [mm]
        (0 where not usable); ``rms_mm`` its rms over the usable points;
        ``residual_rms_mm`` what the polynomial and the term leave.
    """
    ij, _, _ = map_lattice(emap)
    use = np.asarray(emap.usable, bool)
    xy = np.asarray(emap.points, dtype=float)[use, :2]
    z = np.asarray(emap.deviation, dtype=float)[use]
    j = ij[use, 1]
    d = np.where((j - j.min()) % 2 == 0, 1.0, -1.0)
    c = xy.mean(axis=0)
    sc = float(np.max(np.abs(xy - c))) or 1.0
    u, v = (xy[:, 0] - c[0]) / sc, (xy[:, 1] - c[1]) / sc
    cols = [u ** a * v ** b for a in range(degree + 1) for b in range(degree + 1 - a)]
    X = np.column_stack(cols + [d, d * xy[:, 0]])
    if len(z) <= X.shape[1] + 2:
        raise ValueError(f"the {emap.direction} map has {len(z)} usable points, too few for a degree-{degree} bed "
                         f"and the direction term ({X.shape[1]} coefficients); give a lower degree")
    coef, *_ = np.linalg.lstsq(X, z, rcond=None)
    rest = z - X @ coef
    s2 = float(rest @ rest) / (len(z) - X.shape[1])
    cov = s2 * np.linalg.pinv(X.T @ X)
    term = np.zeros(len(emap.deviation))
    term[use] = d * (coef[-2] + coef[-1] * xy[:, 0])
    direction = np.zeros(len(emap.deviation), dtype=np.int64)
    direction[use] = d.astype(np.int64)
    return {"offset_mm": float(coef[-2]), "slope_mm_per_m": float(coef[-1] * 1000.0),
            "offset_se_mm": float(np.sqrt(cov[-2, -2])), "slope_se_mm_per_m": float(np.sqrt(cov[-1, -1]) * 1000.0),
            "direction": direction, "term_mm": term, "rms_mm": float(np.sqrt(np.mean(term[use] ** 2))),
            "residual_rms_mm": float(np.sqrt(np.mean(rest ** 2)))}


def scheme_floor(emap: ErrorMap, schemes, sigma: float, *, term=None, draws: int = 8,
                 seed: int | np.random.Generator = 0, metric: str = "mean_abs", coarse_spacing: float | None = None,
                 geometry=None) -> pd.DataFrame:
    """Each scheme's own floor on the headline protocol: its score on readings of nothing but the probe.

    The map's usable nodes are given synthetic readings, the probe's noise
    N(0, sigma^2) (plus ``term``, e.g. :func:`direction_term`'s ``term_mm``), and
    every scheme is fitted and scored on them exactly as on the map
    (:func:`pkmcal.studies.evaluate.held_out_grid`: the same split, the same
    points). A bed that a scheme reproduces exactly adds nothing to this, so it
    is the floor that scheme can reach on this map: the held-out readings' own
    noise, the training readings' noise carried into the prediction, and the
    direction term where the scored rows were probed the other way.

    Parameters
    ----------
    emap : ErrorMap
        On a lattice; its readings are not used, only its points and which are usable.
    schemes : sequence of str
    sigma : float
        Probe noise [mm] (e.g. :func:`noise_floor`'s ``sigma_mm`` of the machine).
    term : (N,) array_like, optional
        A systematic part of the readings [mm] (0 where not usable).
    draws : int
        Noise draws averaged (seeded).
    seed : int or numpy.random.Generator
    coarse_spacing, geometry :
        Passed to :func:`pkmcal.studies.evaluate.held_out_grid` (the split and the
        model schemes' nominal geometry), as the map itself was scored.

    Returns
    -------
    DataFrame
        One row per scheme: ``scheme``, ``floor_{metric}_mm`` (mean over the
        draws of the pooled held-out metric) and ``floor_sd_mm`` (its spread
        over the draws).
    """
    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma must be a noise standard deviation >= 0 [mm], got {sigma!r}")
    if isinstance(draws, bool) or int(draws) != draws or draws < 1:
        raise ValueError(f"draws must be a whole number >= 1, got {draws!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    use = np.asarray(emap.usable, bool)
    base = np.zeros(len(emap.deviation)) if term is None else np.asarray(term, dtype=float)
    if base.shape != (len(emap.deviation),):
        raise ValueError(f"term must hold one value per point of the map, {len(emap.deviation)}, got {base.shape}")
    scores = []
    for _ in range(int(draws)):
        dev = np.where(use, base + rng.normal(0.0, sigma, len(base)), np.nan)
        synth = ErrorMap(emap.direction, emap.points, dev, emap.spread, emap.count, emap.rejected, emap.flags,
                         dict(emap.meta), emap.physical)
        scores.append(pooled(held_out_grid(synth, schemes, coarse_spacing, geometry=geometry))
                      .set_index("scheme")[metric].astype(float))
    table = pd.concat(scores, axis=1)
    return pd.DataFrame({"scheme": table.index, f"floor_{metric}_mm": table.mean(axis=1).to_numpy(),
                         "floor_sd_mm": table.std(axis=1, ddof=1).fillna(0.0).to_numpy()})


def scheme_floor_table(maps, frame: pd.DataFrame, floor: dict, *, schemes=None, draws: int = 8, seed: int = 0,
                       coarse_spacing: float | None = None, geometry=None) -> pd.DataFrame:
    """Each scheme's held-out score beside its own floor, per map of a machine with a measured floor.

    For every z map whose machine has a floor (:func:`noise_floor`), the map's
    probing-direction term (:func:`direction_term`) and the machine's sigma give
    each scheme's own floor (:func:`scheme_floor`: the held-out points' noise, the
    training noise the prediction carries, and the rows probed the other way), and
    the scheme's held-out score on the map (``frame``, the headline protocol) is
    put beside it.

    Parameters
    ----------
    maps : sequence of (name, ErrorMap)
    frame : DataFrame
        The headline evaluation of those maps (:func:`pkmcal.studies.evaluate.held_out_grid`
        rows, ``source`` = the map's name).
    floor : dict
        :func:`noise_floor`'s result.
    schemes : sequence of str, optional
        Default: the schemes of ``frame``.
    draws, seed : see :func:`scheme_floor`.
    coarse_spacing, geometry : as the maps were scored.

    Returns
    -------
    DataFrame
        One row per map and scheme: ``source, machine, scheme, sigma_mm,
        direction_slope_mm_per_m, direction_rms_mm, floor_mean_abs_mm, mean_abs_mm, ratio``
        (error / own floor). Empty without a machine that has a floor.
    """
    cols = ["source", "machine", "scheme", "sigma_mm", "direction_slope_mm_per_m", "direction_rms_mm",
            "floor_mean_abs_mm", "mean_abs_mm", "ratio"]
    head = pooled(frame)
    head = head[head["direction"] == "z"]
    score = head.pivot_table(index="source", columns="scheme", values="mean_abs", aggfunc="first")
    use = list(dict.fromkeys(head["scheme"])) if schemes is None else list(schemes)
    rows = []
    for name, emap in maps:
        if emap.direction != "z" or name not in floor.get("map_floor", {}) or name not in score.index:
            continue
        mach = next(m for m, v in floor["machines"].items() if name in v["maps"])
        sigma = float(floor["machines"][mach]["sigma_mm"])
        d = direction_term(emap)
        own = scheme_floor(emap, use, sigma, term=d["term_mm"], draws=draws, seed=seed,
                           coarse_spacing=coarse_spacing, geometry=geometry).set_index("scheme")
        for s in use:
            sc = float(score.loc[name, s]) if s in score.columns else float("nan")
            fl = float(own.loc[s, "floor_mean_abs_mm"]) if s in own.index else float("nan")
            rows.append({"source": name, "machine": mach, "scheme": s, "sigma_mm": sigma,
                         "direction_slope_mm_per_m": float(d["slope_mm_per_m"]), "direction_rms_mm": float(d["rms_mm"]),
                         "floor_mean_abs_mm": fl, "mean_abs_mm": sc, "ratio": sc / fl if fl > 0 else float("nan")})
    return pd.DataFrame(rows, columns=cols)


def scheme_floor_summary(table: pd.DataFrame) -> pd.DataFrame:
    """Median ratio to its own floor per scheme: per machine and over all maps (:func:`scheme_floor_table`).

    Returns
    -------
    DataFrame
        One row per scheme, sorted by the worst machine's median ratio: ``scheme``,
        ``maps``, ``median_ratio`` (all maps), ``worst_machine_median_ratio`` and one
        ``median_ratio <machine>`` column per machine.
    """
    t = table[np.isfinite(table["ratio"].astype(float))]
    if t.empty:
        return pd.DataFrame(columns=["scheme", "maps", "median_ratio", "worst_machine_median_ratio"])
    per = t.pivot_table(index="scheme", columns="machine", values="ratio", aggfunc="median")
    out = pd.DataFrame({"maps": t.groupby("scheme")["source"].nunique(),
                        "median_ratio": t.groupby("scheme")["ratio"].median(),
                        "worst_machine_median_ratio": per.max(axis=1)})
    for m in per.columns:
        out[f"median_ratio {m}"] = per[m]
    return out.sort_values("worst_machine_median_ratio", kind="stable").reset_index().rename(
        columns={"index": "scheme"})
