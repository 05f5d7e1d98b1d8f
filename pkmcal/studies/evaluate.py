"""Cross-validation of fitting schemes on measured deviation maps.

How well does a scheme predict a deviation *where it was not measured*? The
paper answers with a verification run on a grid of half the spacing; on data
alone (a recorded session, a firmware bed mesh) the same question is answered
by holding points out.

**The headline protocol** (:func:`held_out_grid`, evaluation ``"held-out"``;
the one of ``pkmcal compare``, the benchmarks and notebook 08): every scheme
is fitted on the same coarse sub-grid of the measured lattice (every 2nd node
for twice the spacing, counted from the lattice's centre node so that a square
mesh and a round one are split alike) and scored on the other *measured*
points that lie inside the convex hull of the fitted points: interpolation,
the paper's verification in miniature, on the same points for every scheme
(the ``test_points`` column holds a hash of the scored points; equal hashes,
equal points). The measured points outside that hull (the rim) are scored
separately, as extrapolation: rows with evaluation ``"rim"`` and fold
``"rim"``, never pooled into the headline (:func:`pooled` and
:func:`best_schemes` take fold ``"all"`` only).

Two more evaluations measure something else, the **fill of a missing node**:

- :func:`kfold`: the usable points are split at random into ``k`` folds; each
  fold is predicted by the scheme fitted on the other ``k - 1`` (isolated holes
  in an otherwise full map);
- :func:`leave_one_out`: each point is predicted from all the others (one
  missing node). A firmware mesh scheme fills a missing node by its own local
  fill, not by the interpolation it applies between nodes, so these penalise it.

Every function returns a tidy :class:`pandas.DataFrame`, one row per (scheme,
fold) with the columns of :data:`COLUMNS`: ``source, direction, scheme,
evaluation, fold, mean_abs, rms, max_abs, p95, fit_s, predict_s, n_train,
n_test, test_points, error, warning``. The errors [mm] are those of the predicted deviation against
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

import hashlib
import time
import warnings
from typing import Iterable, Sequence

import numpy as np
import pandas as pd
from scipy.spatial import ConvexHull, QhullError
from tqdm.auto import tqdm

from pkmcal.errormap import ErrorMap
from pkmcal.fitting.registry import make as make_scheme
from pkmcal.fitting.registry import resolve as resolve_scheme
from pkmcal.fitting.registry import scheme_kwargs, schemes_of_kind

__all__ = ["COLUMNS", "METRICS", "EVALUATIONS", "HEADLINE", "EVALUATION_MEANING", "error_metrics", "scheme_kwargs",
           "resolve_scheme", "make_scheme", "fit_timed", "kfold_splits", "map_lattice", "lattice_centre",
           "coarse_mask", "held_out_split", "points_hash", "kfold", "held_out_grid", "leave_one_out", "evaluate_map",
           "training_cv_choice", "pooled", "rim_rows", "best_schemes"]

METRICS = ("mean_abs", "rms", "max_abs", "p95")
"""Error metrics [mm] of every row: mean absolute, root mean square, maximum absolute, 95th percentile
of the absolute error."""
COLUMNS = ["source", "direction", "scheme", "evaluation", "fold", *METRICS, "fit_s", "predict_s", "n_train",
           "n_test", "test_points", "error", "warning"]
EVALUATIONS = ("held-out", "kfold", "loo")
"""The evaluations by name; the first is the headline protocol."""
HEADLINE = "held-out"
"""The headline protocol: fit on the centred coarse sub-grid, score the other measured points inside its hull."""
EVALUATION_MEANING = {
    "held-out": "interpolation: every scheme fitted on the same coarse sub-grid (every 2nd node from the centre) "
                "and scored on the same held-out measured points inside the fitted points' hull",
    "rim": "extrapolation: the measured points outside the fitted sub-grid's hull (reported apart from the "
           "headline)",
    "kfold": "fill of missing nodes: random folds of the points, each predicted from the others",
    "loo": "fill of a missing node: every point predicted from all the others",
}
"""What each evaluation measures, in the words of the summaries."""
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
    coarse_spacing / spacing (a whole number >= 2), counted from the lattice's
    centre node (:func:`lattice_centre`), so that a square mesh, a round one
    and a circular grid are all split the same way: the centre node is fitted.

    Raises
    ------
    ValueError
        ``coarse_spacing`` is not a whole multiple (>= 2) of the map's spacing.
    """
    ij, spacing, _ = map_lattice(emap)
    centre = lattice_centre(ij)
    factor = float(coarse_spacing) / spacing
    f = np.rint(factor)
    # relative tolerance: firmware meshes store node positions rounded to 0.01 mm
    if not (np.all(np.abs(factor - f) < 1e-3 * f) and np.all(f >= 2)):
        raise ValueError(f"coarse spacing {coarse_spacing} mm must be a whole multiple (2 or more) of the map's "
                         f"spacing {spacing.tolist()} mm, e.g. {2 * spacing.max():g}")
    f = f.astype(np.int64)
    return np.all((ij - centre) % f == 0, axis=1)


def lattice_centre(ij) -> np.ndarray:
    """(2,) int: the lattice index at the centre of the points' index range.

    The node in the middle of every row and column for an odd count (a firmware
    mesh, a circular grid); for an even count the one just below the middle.

    Parameters
    ----------
    ij : (N, 2) array of int
        Lattice indices (:func:`map_lattice`).
    """
    ij = np.asarray(ij, dtype=np.int64)
    return (ij.min(axis=0) + ij.max(axis=0)) // 2


def held_out_split(emap: ErrorMap, coarse_spacing: float | None = None) -> dict:
    """The headline protocol's points: fitted, scored (inside the hull) and rim (outside).

    Parameters
    ----------
    emap : ErrorMap
        On a lattice (:func:`map_lattice`); only its usable (measured, not padded
        or excluded) points take part.
    coarse_spacing : float, optional
        Spacing of the fitted sub-grid [mm] (:func:`coarse_mask`); default twice
        the map's spacing.

    Returns
    -------
    dict
        ``train``, ``test``, ``rim``: (n,) int arrays of point indices into the
        map (disjoint; together the usable points); ``coarse_spacing`` [mm].

    Raises
    ------
    ValueError
        Not a lattice, a bad spacing, or a sub-grid with too few points to span
        an area (fewer than 3, or all on one line), or no point to score.
    """
    _usable_count(emap)
    _, spacing, _ = map_lattice(emap)
    if coarse_spacing is None:
        coarse_spacing = 2.0 * (_square(spacing) or float(spacing.max()))
    coarse = coarse_mask(emap, coarse_spacing)
    use = np.asarray(emap.usable, bool)
    train = np.flatnonzero(coarse & use)
    rest = np.flatnonzero(~coarse & use)
    xy = _snapped_xy(emap)
    try:
        hull = ConvexHull(xy[train])
    except (QhullError, ValueError) as exc:
        raise ValueError(f"the coarse sub-grid of {coarse_spacing:g} mm leaves {train.size} usable point(s) of the "
                         f"{emap.direction} map to fit, which do not span an area ({type(exc).__name__}); choose a "
                         "smaller coarse spacing") from None
    # inside or on the hull, to a small fraction of the spacing (node positions are rounded to 0.01 mm)
    tol = 1e-6 * float(spacing.max()) + 1e-6
    a, b = hull.equations[:, :2], hull.equations[:, 2]
    inside = np.all(xy[rest] @ a.T + b <= tol, axis=1) if rest.size else np.zeros(0, bool)
    test, rim = rest[inside], rest[~inside]
    if test.size == 0:
        raise ValueError(f"the coarse sub-grid of {coarse_spacing:g} mm leaves no measured point of the "
                         f"{emap.direction} map inside its hull to score; choose a smaller coarse spacing")
    return {"train": train, "test": test, "rim": rim, "coarse_spacing": float(coarse_spacing)}


def points_hash(indices, n: int) -> str:
    """A short fingerprint of a set of point indices of an n-point map (the same set, the same text).

    Parameters
    ----------
    indices : array_like of int
        Point indices (order and repeats do not matter).
    n : int
        Number of points of the map.

    Examples
    --------
    >>> points_hash([3, 1, 2], 10) == points_hash([1, 2, 3, 3], 10)
    True
    """
    idx = np.unique(np.asarray(indices, dtype=np.int64))
    h = hashlib.sha1(np.int64(n).tobytes() + idx.tobytes()).hexdigest()
    return f"{idx.size}:{h[:12]}"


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
         geometry, z: float | None, lattice, per_fold: bool, progress: bool, return_residuals: bool,
         rim: np.ndarray | None = None):
    """Fit and score every scheme on every split (indices into the map's points).

    ``rim`` (single split only): further points predicted by the same fit and
    reported on their own row (evaluation and fold ``"rim"``), never in the
    split's own scores.
    """
    schemes = _check_schemes(schemes)
    xy = _snapped_xy(emap)
    vals = np.asarray(emap.deviation, dtype=float)
    n_pts = len(vals)
    zp = float(np.nanmedian(emap.points[:, 2])) if z is None else float(z)
    src = _source(emap, source)
    rim = np.zeros(0, np.int64) if rim is None else np.asarray(rim, np.int64)
    rows = []
    residuals = {}
    bar = tqdm(total=len(schemes) * len(splits), disable=not progress, desc=f"{evaluation} {emap.direction}",
               unit="fit")

    def row(name, ev, fold, r, idx, fit_s, predict_s, n_train, err, warn):
        done = idx[np.isfinite(r)] if len(idx) else idx
        return {"source": src, "direction": emap.direction, "scheme": name, "evaluation": ev, "fold": fold,
                **error_metrics(r), "fit_s": fit_s, "predict_s": predict_s, "n_train": int(n_train),
                "n_test": int(len(done)), "test_points": points_hash(done, n_pts), "error": err, "warning": warn}

    for name in schemes:
        res = np.full(n_pts, np.nan)
        res_rim = np.full(len(rim), np.nan)
        fit_total = pred_total = 0.0
        errors = []
        warned: list[str] = []
        for fold, (tr, te) in enumerate(splits):
            extra = rim if len(splits) == 1 else rim[:0]
            err = fold_warn = ""
            fit_s = predict_s = float("nan")
            try:
                kw = scheme_kwargs(name, geometry, emap.direction, zp, lattice=lattice)
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    pred, fit_s, predict_s = fit_timed(name, xy[tr], vals[tr], xy[np.concatenate([te, extra])],
                                                       **kw)
                fold_warn = "; ".join(dict.fromkeys(str(w.message) for w in caught))
                if fold_warn:
                    warned.append(fold_warn)
                r = pred[:len(te)] - vals[te]
                res[te] = r
                if len(extra):
                    res_rim = pred[len(te):] - vals[extra]
                fit_total += fit_s
                pred_total += predict_s
            except (ValueError, np.linalg.LinAlgError, RuntimeError) as exc:
                r = np.full(len(te), np.nan)
                err = f"{type(exc).__name__}: {exc}"
                errors.append(f"fold {fold}: {err}")
            if per_fold:
                rows.append(row(name, evaluation, str(fold), r, te, fit_s, predict_s, len(tr), err,
                                warned[-1] if warned and not err and fold_warn else ""))
            bar.update(1)
        tested = np.unique(np.concatenate([t for _, t in splits]))
        some = len(errors) < len(splits)
        err_text = "; ".join(errors[:3]) + (f" and {len(errors) - 3} more" if len(errors) > 3 else "")
        warn_text = ((f"{len(warned)} of {len(splits)} fit(s): " + "; ".join(dict.fromkeys(warned))[:300])
                     if warned else "")
        n_train = max(len(t) for t, _ in splits)
        rows.append(row(name, evaluation, "all", res[tested], tested, fit_total if some else float("nan"),
                        pred_total if some else float("nan"), n_train, err_text, warn_text))
        if len(rim):
            rows.append(row(name, "rim", "rim", res_rim, rim, float("nan"), float("nan"), n_train, err_text, ""))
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
    ok = np.flatnonzero(emap.usable)
    splits = [(ok[tr], ok[te]) for tr, te in kfold_splits(n, k, rng)]
    return _run(emap, schemes, splits, "kfold", source=source, geometry=geometry, z=z,
                lattice=_default_lattice(emap), per_fold=True, progress=progress, return_residuals=return_residuals)


def held_out_grid(emap: ErrorMap, schemes, coarse_spacing: float | None = None, *, source: str | None = None,
                  geometry=None, z: float | None = None, progress: bool = False, return_residuals: bool = False):
    """The headline protocol: fit on the centred coarse sub-grid, score the measured points inside its hull.

    The paper's verification in miniature: with ``coarse_spacing`` twice the
    map's spacing about a quarter of the points (every 2nd node from the centre
    node, :func:`coarse_mask`) are fitted, and every other measured point inside
    the convex hull of the fitted points is predicted and scored, the same
    points for every scheme (:func:`held_out_split`). The measured points outside
    that hull, at the rim, are extrapolated by the same fit and scored on rows
    of their own (evaluation and fold ``"rim"``), never in the headline row.

    Parameters
    ----------
    coarse_spacing : float, optional
        Spacing of the fitted sub-grid [mm], a whole multiple (>= 2) of the
        map's spacing; default twice the map's spacing.
    Other parameters as :func:`kfold`.

    Returns
    -------
    DataFrame
        Per scheme the headline row (evaluation ``"held-out"``, fold ``"all"``)
        and, if the map has rim points, a ``"rim"`` row; or (DataFrame,
        residuals) with ``return_residuals``: (N,) prediction minus measurement
        [mm] at the headline's scored points, NaN elsewhere.
    """
    split = held_out_split(emap, coarse_spacing)
    ij, spacing, origin = map_lattice(emap)
    lattice = None
    s = _square(spacing)
    if s is not None:
        # the coarse lattice through the centre node, where the sub-grid is counted from
        o = origin + lattice_centre(ij) * s
        lattice = split["coarse_spacing"], (float(o[0]), float(o[1]))
    return _run(emap, schemes, [(split["train"], split["test"])], "held-out", source=source, geometry=geometry, z=z,
                lattice=lattice, per_fold=False, progress=progress, return_residuals=return_residuals,
                rim=split["rim"])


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
    idx = np.flatnonzero(emap.usable)
    splits = [(np.delete(idx, i), idx[i:i + 1]) for i in range(n)]
    return _run(emap, schemes, splits, "loo", source=source, geometry=geometry, z=z,
                lattice=_default_lattice(emap), per_fold=False, progress=progress, return_residuals=return_residuals)


def evaluate_map(emap: ErrorMap, schemes, evaluation: str = HEADLINE, *, k: int = 5, seed=0,
                 coarse_spacing: float | None = None, **kwargs):
    """Dispatch to :func:`held_out_grid`, :func:`kfold` or :func:`leave_one_out` by name.

    ``evaluation`` is ``"held-out"`` (the headline protocol, default), ``"kfold"`` or ``"loo"`` (the fill of
    a missing node, :data:`EVALUATION_MEANING`); other keywords go to the function.
    """
    if evaluation == "kfold":
        return kfold(emap, schemes, k=k, seed=seed, **kwargs)
    if evaluation in ("held-out", "held_out"):
        return held_out_grid(emap, schemes, coarse_spacing, **kwargs)
    if evaluation == "loo":
        return leave_one_out(emap, schemes, **kwargs)
    raise ValueError(f"unknown evaluation {evaluation!r}; choose one of {', '.join(EVALUATIONS)}")


def training_cv_choice(emap: ErrorMap, schemes, *, k: int = 5, seed: int | np.random.Generator = 0,
                       coarse_spacing: float | None = None, metric: str = "mean_abs") -> dict:
    """The scheme a user would pick from the fitted points alone: k-fold on the headline's training points.

    Only the points the headline protocol fits (:func:`held_out_split`'s
    ``train``) take part; the held-out points are never seen, so the choice can
    be scored on them fairly beside every fixed scheme. The k-fold scores the
    fill of missing nodes among the training points (:data:`EVALUATION_MEANING`),
    which is the only question the fitted points can answer about themselves.

    Parameters
    ----------
    emap : ErrorMap
    schemes : sequence of str
        The candidates.
    k, seed :
        As :func:`kfold` (on the training points).
    coarse_spacing : float, optional
        As :func:`held_out_split`.
    metric : str
        One of :data:`METRICS`.

    Returns
    -------
    dict
        ``scheme`` (the choice; None if no candidate could be scored), ``scores``
        ({scheme: pooled k-fold metric [mm]}, NaN where it failed), ``n_train``.
    """
    split = held_out_split(emap, coarse_spacing)
    rest = np.setdiff1d(np.arange(len(emap.deviation)), split["train"])
    frame = pooled(kfold(emap.exclude(rest), schemes, k=k, seed=seed))
    scores = {r.scheme: float(getattr(r, metric)) for r in frame.itertuples()}
    finite = {s: v for s, v in scores.items() if np.isfinite(v)}
    return {"scheme": min(finite, key=finite.get) if finite else None, "scores": scores,
            "n_train": int(split["train"].size)}


# --------------------------------------------------------------------------- summaries

def pooled(frame: pd.DataFrame) -> pd.DataFrame:
    """The pooled rows (fold ``"all"``) of an evaluation table, one per source, direction and scheme.

    The rim rows (fold ``"rim"``, extrapolation) are not among them.
    """
    return frame[frame["fold"].astype(str) == "all"].reset_index(drop=True)


def rim_rows(frame: pd.DataFrame) -> pd.DataFrame:
    """The rim-extrapolation rows (fold ``"rim"``) of an evaluation table (:func:`held_out_grid`)."""
    return frame[frame["fold"].astype(str) == "rim"].reset_index(drop=True)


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
