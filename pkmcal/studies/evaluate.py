"""Cross-validation of fitting schemes on measured deviation maps.

How well does a scheme predict a deviation *where it was not measured*? The
paper answers with a verification run on a grid of half the spacing; on data
alone (a recorded session, a firmware bed mesh) the same question is answered
by holding points out:

- :func:`kfold`: the usable points are split at random into ``k`` folds; each
  fold is predicted by the scheme fitted on the other ``k - 1``;
- :func:`held_out_grid`: the scheme is fitted on a coarse sub-grid of the
  measured lattice (every 2nd node for twice the spacing) and evaluated on the
  points in between, the paper's verification in miniature;
- :func:`leave_one_out`: each point is predicted from all the others (small
  maps: firmware meshes of 7 x 7 to 15 x 15 points).

Every function returns a tidy :class:`pandas.DataFrame`, one row per (scheme,
fold) with the columns of :data:`COLUMNS`: ``source, direction, scheme,
evaluation, fold, mean_abs, rms, max_abs, p95, fit_s, predict_s, n_train,
n_test, error, warning``. The errors [mm] are those of the predicted deviation against
the measured one at the held-out points; ``fold == "all"`` pools the residuals
of all folds (the figure to compare schemes by), the numbered folds show the
scatter. ``fit_s``/``predict_s`` are the wall times [s] of the fit and of the
prediction (per fold; summed over the folds on the ``"all"`` row). A scheme
that cannot be fitted on a fold (too few points, points off its lattice) gets
NaN errors and the reason in ``error``; the other schemes go on. Warnings
of a fit (e.g. a rank-deficient polynomial on a small fold) are recorded in
``warning`` instead of being emitted.

What a held-out point means for the grid interpolators (bilinear, bicubic):
the node is then *unmeasured* and filled by their local quadratic fit of the
16 nearest measured nodes, so k-fold and leave-one-out score that fill at
isolated holes; the coarse sub-grid scores their interpolation between nodes.
Maps on a nearly square lattice (firmware meshes round node positions to
0.01 mm) are snapped to the exact square lattice first (moves of ~0.01 mm),
so that the grid interpolators accept them.

x-y maps: the compensation fits x and y as functions of the *physical*
position (:func:`pkmcal.workflow.calibration.fit_xy`; grid schemes by inverse
resampling on the commanded lattice). Cross-validating one direction's map here
fits each scheme directly on (commanded x-y -> deviation), the same map the
grid schemes interpolate, so all schemes are compared on one footing; the
physical positions differ from the commanded ones by the deviation itself
(< 3 mm), which changes the fitted function by its gradient times that, far
below the errors compared here.
"""

from __future__ import annotations

import time
import warnings
from typing import Iterable, Sequence

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from pkmcal.errormap import ErrorMap
from pkmcal.fitting.registry import make as make_scheme
from pkmcal.fitting.registry import resolve as resolve_scheme
from pkmcal.fitting.registry import scheme_kwargs, schemes_of_kind

__all__ = ["COLUMNS", "METRICS", "EVALUATIONS", "error_metrics", "scheme_kwargs", "resolve_scheme",
           "make_scheme", "fit_timed", "kfold_splits", "map_lattice", "coarse_mask", "kfold", "held_out_grid",
           "leave_one_out", "evaluate_map", "pooled", "best_schemes"]

METRICS = ("mean_abs", "rms", "max_abs", "p95")
"""Error metrics [mm] of every row: mean absolute, root mean square, maximum absolute, 95th percentile
of the absolute error."""
COLUMNS = ["source", "direction", "scheme", "evaluation", "fold", *METRICS, "fit_s", "predict_s", "n_train",
           "n_test", "error", "warning"]
EVALUATIONS = ("kfold", "held-out", "loo")
MODEL_SCHEMES = schemes_of_kind("model")
"""Schemes that fit a kinematic model and need the nominal geometry, the direction and the plane z
(those of kind ``"model"`` in :mod:`pkmcal.fitting.registry`)."""


def error_metrics(residuals) -> dict:
    """Mean abs, RMS, max abs and 95th percentile of |residual| [mm] over the finite entries.

    Parameters
    ----------
    residuals : (N,) array_like
        Prediction minus measurement [mm]; NaN entries are ignored.

    Returns
    -------
    dict
        ``mean_abs``, ``rms``, ``max_abs``, ``p95`` [mm] (NaN if no finite entry).

    Examples
    --------
    >>> error_metrics([3.0, -4.0])["rms"]
    3.5355339059327378
    """
    r = np.asarray(residuals, dtype=float).ravel()
    r = r[np.isfinite(r)]
    if r.size == 0:
        return {m: float("nan") for m in METRICS}
    a = np.abs(r)
    return {"mean_abs": float(a.mean()), "rms": float(np.sqrt(np.mean(r * r))), "max_abs": float(a.max()),
            "p95": float(np.percentile(a, 95))}


def fit_timed(name: str, train_xy, train_values, test_xy, **kwargs) -> tuple[np.ndarray, float, float]:
    """Fit scheme ``name`` and predict; return (predictions (M,) [mm], fit [s], predict [s])."""
    f = make_scheme(name, **kwargs)
    t0 = time.perf_counter()
    f.fit(train_xy, train_values)
    t1 = time.perf_counter()
    pred = np.asarray(f.predict(test_xy), dtype=float)
    t2 = time.perf_counter()
    return pred, t1 - t0, t2 - t1


# --------------------------------------------------------------------------- splits

def kfold_splits(n: int, k: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """Random k-fold split of ``range(n)``: a list of (train indices, test indices).

    The folds are disjoint, cover every index once and differ in size by at most one.

    Raises
    ------
    ValueError
        ``k < 2`` or ``k > n``.
    """
    if isinstance(k, bool) or int(k) != k or k < 2:
        raise ValueError(f"k must be a whole number >= 2, got {k!r}")
    if k > n:
        raise ValueError(f"k = {k} folds need at least {k} usable points, the map has {n}")
    perm = rng.permutation(n)
    folds = np.array_split(perm, int(k))
    return [(np.sort(np.concatenate([f for j, f in enumerate(folds) if j != i])), np.sort(folds[i]))
            for i in range(int(k))]


def map_lattice(emap: ErrorMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The square-or-rectangular lattice an error map was measured on.

    Returns
    -------
    ij : (N, 2) ndarray of int
        Lattice index of each point.
    spacing : (2,) ndarray
        Lattice step along x and y [mm].
    origin : (2,) ndarray
        Position of index (0, 0) [mm]: the grid centre for a circular grid
        (``meta["grid"]``), else the lower-left corner of the points.

    Raises
    ------
    ValueError
        The points do not lie on a lattice (say which).
    """
    xy = np.asarray(emap.points, dtype=float)[:, :2]
    g = emap.meta.get("grid") if isinstance(emap.meta, dict) else None
    if isinstance(g, dict) and "spacing" in g:
        spacing = np.full(2, float(g["spacing"]))
        origin = np.asarray(g.get("center", (0.0, 0.0)), dtype=float)
    else:
        spacing = np.empty(2)
        for c in range(2):
            u = np.unique(np.round(xy[:, c], 6))
            d = np.diff(u)
            d = d[d > 1e-6]
            if d.size == 0:
                raise ValueError(f"the {emap.direction} map's points all have the same {'xy'[c]}: not a 2-D lattice")
            spacing[c] = d.min()
        origin = xy.min(axis=0)
    f = (xy - origin) / spacing
    ij = np.rint(f)
    bad = np.flatnonzero((np.abs(f - ij) > 1e-4).any(axis=1))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"the {emap.direction} map is not on a lattice of spacing {spacing.tolist()} mm: "
                         f"point {i} at ({xy[i, 0]:.4f}, {xy[i, 1]:.4f}) is between nodes; use kfold, which "
                         "needs no lattice")
    return ij.astype(np.int64), spacing, origin


def coarse_mask(emap: ErrorMap, coarse_spacing: float) -> np.ndarray:
    """(N,) bool: the points of the coarse sub-grid with ``coarse_spacing`` [mm].

    The coarse grid keeps every f-th lattice node along each axis, f =
    coarse_spacing / spacing (a whole number >= 2), counted from the lattice
    origin (the grid centre of a circular grid, so the coarse grid is the
    circular grid of that spacing).

    Raises
    ------
    ValueError
        ``coarse_spacing`` is not a whole multiple (>= 2) of the map's spacing.
    """
    ij, spacing, _ = map_lattice(emap)
    factor = float(coarse_spacing) / spacing
    f = np.rint(factor)
    # relative tolerance: firmware meshes store node positions rounded to 0.01 mm
    if not (np.all(np.abs(factor - f) < 1e-3 * f) and np.all(f >= 2)):
        raise ValueError(f"coarse spacing {coarse_spacing} mm must be a whole multiple (2 or more) of the map's "
                         f"spacing {spacing.tolist()} mm, e.g. {2 * spacing.max():g}")
    f = f.astype(np.int64)
    return np.all(ij % f == 0, axis=1)


# --------------------------------------------------------------------------- evaluation

def _source(emap: ErrorMap, source: str | None) -> str:
    if source is not None:
        return str(source)
    m = emap.meta if isinstance(emap.meta, dict) else {}
    return str(m.get("source") or m.get("name") or m.get("session") or "map")


def _check_schemes(schemes) -> list[str]:
    if isinstance(schemes, str):
        schemes = [s.strip() for s in schemes.split(",") if s.strip()]
    schemes = list(schemes)
    if not schemes:
        raise ValueError("no fitting scheme given; pass e.g. schemes=['cubic', 'bicubic']")
    for s in schemes:
        resolve_scheme(s)
    return schemes


def _run(emap: ErrorMap, schemes: Sequence[str], splits: list, evaluation: str, *, source: str | None,
         geometry, z: float | None, lattice, per_fold: bool, progress: bool, return_residuals: bool):
    schemes = _check_schemes(schemes)
    ok = np.flatnonzero(emap.usable)
    xy = _snapped_xy(emap)
    vals = np.asarray(emap.deviation, dtype=float)
    zp = float(np.nanmedian(emap.points[:, 2])) if z is None else float(z)
    src = _source(emap, source)
    rows = []
    residuals = {}
    bar = tqdm(total=len(schemes) * len(splits), disable=not progress, desc=f"{evaluation} {emap.direction}",
               unit="fit")
    for name in schemes:
        res = np.full(len(vals), np.nan)
        fit_total = pred_total = 0.0
        errors = []
        warned: list[str] = []
        for fold, (train, test) in enumerate(splits):
            tr, te = ok[train], ok[test]
            err = fold_warn = ""
            fit_s = predict_s = float("nan")
            try:
                kw = scheme_kwargs(name, geometry, emap.direction, zp, lattice=lattice)
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    pred, fit_s, predict_s = fit_timed(name, xy[tr], vals[tr], xy[te], **kw)
                fold_warn = "; ".join(dict.fromkeys(str(w.message) for w in caught))
                if fold_warn:
                    warned.append(fold_warn)
                r = pred - vals[te]
                res[te] = r
                fit_total += fit_s
                pred_total += predict_s
            except (ValueError, np.linalg.LinAlgError, RuntimeError) as exc:
                r = np.full(len(te), np.nan)
                err = f"{type(exc).__name__}: {exc}"
                errors.append(f"fold {fold}: {err}")
            if per_fold:
                rows.append({"source": src, "direction": emap.direction, "scheme": name, "evaluation": evaluation,
                             "fold": str(fold), **error_metrics(r), "fit_s": fit_s, "predict_s": predict_s,
                             "n_train": int(len(tr)), "n_test": int(len(te)), "error": err,
                             "warning": warned[-1] if warned and not err and fold_warn else ""})
            bar.update(1)
        tested = np.unique(np.concatenate([ok[t] for _, t in splits]))
        rows.append({"source": src, "direction": emap.direction, "scheme": name, "evaluation": evaluation,
                     "fold": "all", **error_metrics(res[tested]),
                     "fit_s": fit_total if len(errors) < len(splits) else float("nan"),
                     "predict_s": pred_total if len(errors) < len(splits) else float("nan"),
                     "n_train": int(max(len(t) for t, _ in splits)), "n_test": int(np.isfinite(res[tested]).sum()),
                     "error": "; ".join(errors[:3]) + (f" and {len(errors) - 3} more" if len(errors) > 3 else ""),
                     "warning": (f"{len(warned)} of {len(splits)} fit(s): " + "; ".join(dict.fromkeys(warned))[:300])
                     if warned else ""})
        residuals[name] = res
    bar.close()
    frame = pd.DataFrame(rows, columns=COLUMNS)
    return (frame, residuals) if return_residuals else frame


def _usable_count(emap: ErrorMap) -> int:
    n = int(emap.usable.sum())
    if n == 0:
        raise ValueError(f"the {emap.direction} map has no usable point to evaluate")
    return n


_SQUARE_TOL = 1e-3
"""Lattices whose x and y steps differ by less than this fraction are treated as square."""


def _square(spacing: np.ndarray) -> float | None:
    """The common step of a (nearly) square lattice [mm], else None."""
    if abs(spacing[0] - spacing[1]) <= _SQUARE_TOL * max(spacing):
        return float(np.mean(spacing))
    return None


def _snapped_xy(emap: ErrorMap) -> np.ndarray:
    """The map's x-y, snapped to its lattice when that is nearly square.

    Firmware meshes store node positions rounded to 0.01 mm, and some are
    0.01 mm wider in x than in y (a 23 x 23 Klipper mesh from -146.96 to
    146.97): the grid interpolators, which need one spacing for both axes,
    would refuse them. Moving each point to its node of the square lattice
    (by at most ~0.01 mm) makes every scheme see the same, exact lattice.
    """
    xy = np.asarray(emap.points, dtype=float)[:, :2]
    try:
        ij, spacing, origin = map_lattice(emap)
    except ValueError:
        return xy
    s = _square(spacing)
    if s is None or np.array_equal(spacing, np.array([s, s])):
        return xy
    return origin + ij * s


def _default_lattice(emap: ErrorMap, spacing_factor: float = 1.0):
    try:
        _, spacing, origin = map_lattice(emap)
    except ValueError:
        return None
    s = _square(spacing)
    if s is None:
        return None  # the grid interpolators have one spacing for both axes: let them infer and report
    return float(s * spacing_factor), (float(origin[0]), float(origin[1]))


def kfold(emap: ErrorMap, schemes, k: int = 5, seed: int | np.random.Generator = 0, *, source: str | None = None,
          geometry=None, z: float | None = None, progress: bool = False, return_residuals: bool = False):
    """k-fold cross-validation of each scheme on one direction's map.

    Parameters
    ----------
    emap : ErrorMap
        Its usable points are split; the others are ignored.
    schemes : sequence of str or comma-separated str
        Scheme names (:func:`resolve_scheme`).
    k : int
        Number of folds (>= 2).
    seed : int or numpy.random.Generator
        The split's randomness (the same seed gives the same folds for every scheme).
    source : str, optional
        Label of the map in the ``source`` column (default from ``emap.meta``).
    geometry : DeltaGeometry, optional
        Nominal geometry for ``"model"``/``"hybrid"``.
    z : float, optional
        Plane height [mm] for ``"model"``/``"hybrid"`` (default: the points' median z).
    return_residuals : bool
        Also return ``{scheme: (N,) residual [mm]}``, prediction minus measurement
        at every point when it was held out (NaN for unusable points).

    Returns
    -------
    DataFrame (columns :data:`COLUMNS`), or (DataFrame, dict) with ``return_residuals``.
    """
    n = _usable_count(emap)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    splits = kfold_splits(n, k, rng)
    return _run(emap, schemes, splits, "kfold", source=source, geometry=geometry, z=z,
                lattice=_default_lattice(emap), per_fold=True, progress=progress, return_residuals=return_residuals)


def held_out_grid(emap: ErrorMap, schemes, coarse_spacing: float | None = None, *, source: str | None = None,
                  geometry=None, z: float | None = None, progress: bool = False, return_residuals: bool = False):
    """Fit on a coarse sub-grid of the measured lattice, evaluate on the points in between.

    The paper's verification in miniature: with ``coarse_spacing`` twice the
    map's spacing a quarter of the points are fitted and the other three
    quarters, all between or beside the fitted nodes, are predicted. Points
    near the rim that lie outside the coarse grid's circle are predicted by
    extrapolation, as in a verification run on the whole workspace.

    Parameters
    ----------
    coarse_spacing : float, optional
        Spacing of the fitted sub-grid [mm], a whole multiple (>= 2) of the
        map's spacing; default twice the map's spacing.
    Other parameters as :func:`kfold`.

    Returns
    -------
    DataFrame with one row per scheme (fold ``"all"``), or (DataFrame, residuals).
    """
    _usable_count(emap)
    _, spacing, origin = map_lattice(emap)
    if coarse_spacing is None:
        coarse_spacing = 2.0 * (_square(spacing) or float(spacing.max()))
    coarse = coarse_mask(emap, coarse_spacing)
    ok = np.flatnonzero(emap.usable)
    train = np.flatnonzero(coarse[ok])
    test = np.flatnonzero(~coarse[ok])
    if train.size == 0 or test.size == 0:
        raise ValueError(f"the coarse sub-grid of {coarse_spacing} mm leaves {train.size} usable point(s) to fit "
                         f"and {test.size} to test on the {emap.direction} map; choose a smaller coarse spacing")
    lattice = None
    if _square(spacing) is not None:
        lattice = float(coarse_spacing), (float(origin[0]), float(origin[1]))
    return _run(emap, schemes, [(train, test)], "held-out", source=source, geometry=geometry, z=z, lattice=lattice,
                per_fold=False, progress=progress, return_residuals=return_residuals)


def leave_one_out(emap: ErrorMap, schemes, *, source: str | None = None, geometry=None, z: float | None = None,
                  max_points: int = 500, progress: bool = False, return_residuals: bool = False):
    """Leave-one-out cross-validation: every usable point predicted from all the others.

    For small maps (firmware bed meshes, 7 x 7 to 15 x 15 points): one fit per
    point. Only the pooled row (fold ``"all"``) is returned; ``fit_s`` and
    ``predict_s`` are summed over the fits.

    Parameters
    ----------
    max_points : int
        Refuse maps with more usable points (use :func:`kfold` for those).
    Other parameters as :func:`kfold`.
    """
    n = _usable_count(emap)
    if n > max_points:
        raise ValueError(f"leave-one-out on the {emap.direction} map would fit each scheme {n} times "
                         f"(more than max_points={max_points}); use kfold or held-out instead")
    if n < 3:
        raise ValueError(f"leave-one-out needs at least 3 usable points, the {emap.direction} map has {n}")
    idx = np.arange(n)
    splits = [(np.delete(idx, i), idx[i:i + 1]) for i in range(n)]
    return _run(emap, schemes, splits, "loo", source=source, geometry=geometry, z=z,
                lattice=_default_lattice(emap), per_fold=False, progress=progress, return_residuals=return_residuals)


def evaluate_map(emap: ErrorMap, schemes, evaluation: str = "kfold", *, k: int = 5, seed=0,
                 coarse_spacing: float | None = None, **kwargs):
    """Dispatch to :func:`kfold`, :func:`held_out_grid` or :func:`leave_one_out` by name.

    ``evaluation`` is ``"kfold"``, ``"held-out"`` or ``"loo"``; other keywords go to the function.
    """
    if evaluation == "kfold":
        return kfold(emap, schemes, k=k, seed=seed, **kwargs)
    if evaluation in ("held-out", "held_out"):
        return held_out_grid(emap, schemes, coarse_spacing, **kwargs)
    if evaluation == "loo":
        return leave_one_out(emap, schemes, **kwargs)
    raise ValueError(f"unknown evaluation {evaluation!r}; choose one of {', '.join(EVALUATIONS)}")


# --------------------------------------------------------------------------- summaries

def pooled(frame: pd.DataFrame) -> pd.DataFrame:
    """The pooled rows (fold ``"all"``) of an evaluation table, one per source, direction and scheme."""
    return frame[frame["fold"].astype(str) == "all"].reset_index(drop=True)


def best_schemes(frame: pd.DataFrame, metric: str = "mean_abs", *, by: Iterable[str] = ("source", "direction"),
                 exclude: Iterable[str] = ("oracle",)) -> pd.DataFrame:
    """The best scheme (smallest ``metric``) per group of a tidy table.

    Parameters
    ----------
    frame : DataFrame
        An evaluation table (its pooled rows are used if it has a ``fold`` column)
        or a learning-curve / study table.
    by : columns to group by.
    exclude : schemes not competing (the oracle).

    Returns
    -------
    DataFrame
        One row per group: the group columns, ``scheme``, ``metric`` value and
        the runner-up's name and value.
    """
    f = pooled(frame) if "fold" in frame.columns else frame
    f = f[~f["scheme"].isin(list(exclude)) & np.isfinite(f[metric].astype(float))]
    by = [c for c in by if c in f.columns]
    out = []
    for key, g in f.groupby(by, sort=False) if by else [((), f)]:
        g = g.sort_values(metric, kind="stable")
        key = key if isinstance(key, tuple) else (key,)
        row = dict(zip(by, key))
        row.update(scheme=g.iloc[0]["scheme"], **{metric: float(g.iloc[0][metric])})
        row["runner_up"] = g.iloc[1]["scheme"] if len(g) > 1 else ""
        row[f"runner_up_{metric}"] = float(g.iloc[1][metric]) if len(g) > 1 else float("nan")
        out.append(row)
    return pd.DataFrame(out)
