"""Local interpolation over the measurement lattice (section 4 of the paper).

The measured points lie on a square lattice ``origin + (i, j) * spacing``
clipped to the circular workspace base. Both fitters build a rectangular node
array covering the measured indices plus one node on every side, fill the nodes
that were not measured by local quadratic extrapolation, and interpolate in the
node array: bilinearly over the 4 neighbouring nodes, or with an interpolating
bicubic spline.

Filling the unmeasured nodes (outside the circle, or missing points):

- a node within 2 nodes (bicubic: 3) of a measured node gets the value at that
  node of a degree-2 least-squares fit to its 16 nearest measured nodes, so the
  cells that straddle the edge of the circle interpolate smoothly (exactly, for
  data that are a quadratic function of x and y);
- a node farther out takes the inverse-distance mean of its 4 nearest measured
  or already-filled nodes. Quadratic extrapolation that far would amplify the
  measurement noise tens of times; those nodes only serve extrapolation.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np
from scipy.interpolate import RectBivariateSpline
from scipy.spatial import cKDTree

from pkmcal.fitting._bspline import bicubic_eval, bicubic_eval_pairs
from pkmcal.fitting.base import (NodeArrayFitter, NotFittedError, as_points, check_scheme, format_points,
                                 require_field, residual_stats)
from pkmcal.fitting.lattice import infer_spacing, lattice_indices

__all__ = ["GridFitter", "BilinearGridFitter", "BicubicGridFitter", "predict_stacked", "predict_pairs"]

_FILL_NEIGHBOURS = 16
_FAR_NEIGHBOURS = 4
_MIN_NODES = 6
"""Distinct measured nodes needed: the degree-2 fill has 6 coefficients."""


class GridFitter(NodeArrayFitter):
    """The lattice handling the grid fitters share: the node array, its fill, clamping, storage.

    Fitting needs the points on the lattice ``origin + (i, j) * spacing``
    (several points at one node are averaged) and at least 6 distinct nodes
    (for the degree-2 fill of the unmeasured ones, see the module docstring).
    Positions outside the node rectangle are clamped to its edge. Subclasses
    interpolate in the filled node array; parameters and attributes are those
    of :class:`BilinearGridFitter`. ``isinstance(f, GridFitter)`` tells a
    scheme whose data must lie on a lattice.
    """

    name = "grid"
    _min_axis_nodes = 2
    # Farthest distance [nodes] from the measured nodes filled by quadratic
    # extrapolation. Every corner of a lattice cell that meets a disc whose
    # lattice points were all measured is within 2 nodes of a measured node, so
    # 2 covers every cell straddling the edge of a circular grid.
    _fill_reach = 2.0

    def __init__(self, spacing: float | None = None, origin=(0.0, 0.0)):
        if spacing is not None and not (np.isfinite(spacing) and spacing > 0):
            raise ValueError(f"spacing must be a positive number [mm] or None (infer from the data), got {spacing!r}")
        o = np.asarray(origin, dtype=float)
        if o.shape != (2,) or not np.isfinite(o).all():
            raise ValueError(f"origin must be two finite numbers (x, y) [mm], got {origin!r}")
        self.spacing = None if spacing is None else float(spacing)
        self.origin = (float(o[0]), float(o[1]))
        self.spacing_: float | None = None
        self.index_origin_: tuple[int, int] | None = None
        self.nodes_: np.ndarray | None = None
        self.measured_: np.ndarray | None = None
        self.result_: dict | None = None

    def _repr_args(self) -> str:
        return f"spacing={self.spacing}, origin={self.origin}"

    def _fitted_summary(self) -> str:
        return f"fitted, {self.nodes_.shape[0]}x{self.nodes_.shape[1]} nodes at {self.spacing_} mm"

    def _node_coordinates(self, axis: int) -> np.ndarray:
        # nodes_[i, j]: the first axis is x.
        n = self.nodes_.shape[axis]
        return self.origin[axis] + (self.index_origin_[axis] + np.arange(n)) * self.spacing_

    def _lattice_indices(self, pts: np.ndarray, spacing: float, inferred: bool) -> np.ndarray:
        ij, on = lattice_indices(pts, spacing, self.origin)
        bad = np.flatnonzero(~on)
        if bad.size:
            how = "inferred as the smallest positive coordinate difference" if inferred else "given"
            raise ValueError(
                f"{bad.size} point(s) are not on the lattice origin + (i, j) * spacing with spacing "
                f"{spacing:.9g} mm ({how}) and origin {self.origin} mm: {format_points(bad, pts)}; "
                "pass spacing= and origin= matching the measurement grid")
        return ij

    def _fit_requirements(self) -> tuple[int, str]:
        return _MIN_NODES, f"{self.name} grid interpolation"

    def _fit(self, pts: np.ndarray, vals: np.ndarray) -> None:
        """Build and fill the node array."""
        inferred = self.spacing is None
        spacing = infer_spacing(pts) if inferred else self.spacing
        ij = self._lattice_indices(pts, spacing, inferred)

        lo = ij.min(axis=0) - 1
        shape = ij.max(axis=0) - lo + 2
        shape = np.maximum(shape, self._min_axis_nodes)
        ni, nj = (int(s) for s in shape)
        rel = ij - lo
        flat = rel[:, 0] * nj + rel[:, 1]
        counts = np.bincount(flat, minlength=ni * nj)
        sums = np.bincount(flat, weights=vals, minlength=ni * nj)
        measured = counts > 0
        n_measured = int(measured.sum())
        if n_measured < _MIN_NODES:
            what = self._fit_requirements()[1]
            raise ValueError(f"too few points: {what} needs at least {_MIN_NODES} distinct lattice nodes "
                             f"(for the degree-2 fill of unmeasured nodes), got {n_measured}")
        nodes = np.zeros(ni * nj)
        nodes[measured] = sums[measured] / counts[measured]
        nodes[~measured] = self._fill(measured, nodes, ni, nj)
        nodes = nodes.reshape(ni, nj)

        self.spacing_ = float(spacing)
        self.index_origin_ = (int(lo[0]), int(lo[1]))
        self.nodes_ = nodes
        self.measured_ = measured.reshape(ni, nj)
        self._build()
        self.result_ = {
            **residual_stats(self.predict(pts) - vals),
            "n_points": int(pts.shape[0]),
            "n_nodes": int(ni * nj),
            "n_measured_nodes": n_measured,
            "n_filled_nodes": int(ni * nj - n_measured),
            "spacing": float(spacing),
            "spacing_inferred": bool(inferred),
        }

    def _fill(self, measured: np.ndarray, nodes: np.ndarray, ni: int, nj: int) -> np.ndarray:
        """Values at the unmeasured nodes (flat order), see the class docstring."""
        op = _fill_operator(measured.tobytes(), ni, nj, float(self._fill_reach))
        out = np.empty(len(op.near))
        if len(op.near) == 0:
            return out
        known_vals = nodes[measured]
        out[op.near] = np.einsum("mk,mk->m", op.near_weights, known_vals[op.near_index])
        if not op.near.all():
            src_vals = np.concatenate([known_vals, out[op.near]])
            out[~op.near] = np.einsum("mk,mk->m", op.far_weights, src_vals[op.far_index]) / op.far_sum
        return out

    def _build(self) -> None:
        """Prepare evaluation after ``nodes_`` is set (fit or from_dict)."""

    def _evaluate(self, pts: np.ndarray) -> np.ndarray:
        return self._interp(*self._fractional_nodes(pts))

    def _fractional_nodes(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional node coordinates of (N, 2) points, clamped to the node rectangle (edge values are
        held); shared by the fitters of one node array (:func:`predict_stacked`, :func:`predict_pairs`)."""
        ni, nj = self.nodes_.shape
        fi = (pts[:, 0] - self.origin[0]) / self.spacing_ - self.index_origin_[0]
        fj = (pts[:, 1] - self.origin[1]) / self.spacing_ - self.index_origin_[1]
        return np.clip(fi, 0, ni - 1), np.clip(fj, 0, nj - 1)

    def _interp(self, fi: np.ndarray, fj: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "spacing": self.spacing, "origin": list(self.origin),
             "fitted_spacing": None, "index_origin": None, "nodes": None, "measured": None, "result": None}
        if self.is_fitted:
            d["fitted_spacing"] = self.spacing_
            d["index_origin"] = list(self.index_origin_)
            d["nodes"] = self.nodes_.tolist()
            d["measured"] = self.measured_.tolist()
            d["result"] = dict(self.result_)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "GridFitter":
        where = check_scheme(d, cls.name, f"{cls.name} grid fitter")
        f = cls(spacing=d.get("spacing"), origin=d.get("origin", (0.0, 0.0)))
        if d.get("nodes") is None:
            return f
        spacing = require_field(d, "fitted_spacing", where)
        io = require_field(d, "index_origin", where)
        try:
            nodes = np.asarray(d["nodes"], dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: field 'nodes' must be a rectangular array of numbers: {exc}") from None
        if nodes.ndim != 2 or min(nodes.shape) < cls._min_axis_nodes or not np.isfinite(nodes).all():
            raise ValueError(f"{where}: field 'nodes' must be a finite 2-D array with at least "
                             f"{cls._min_axis_nodes} nodes per axis, got shape {nodes.shape}")
        if not (np.isfinite(spacing) and spacing > 0):
            raise ValueError(f"{where}: field 'fitted_spacing' must be a positive number, got {spacing!r}")
        if len(io) != 2 or any(int(v) != v for v in io):
            raise ValueError(f"{where}: field 'index_origin' must be two integers, got {io!r}")
        measured = d.get("measured")
        measured = np.ones(nodes.shape, bool) if measured is None else np.asarray(measured, dtype=bool)
        if measured.shape != nodes.shape:
            raise ValueError(f"{where}: field 'measured' has shape {measured.shape} but 'nodes' has {nodes.shape}")
        f.spacing_ = float(spacing)
        f.index_origin_ = (int(io[0]), int(io[1]))
        f.nodes_ = nodes
        f.measured_ = measured
        f.result_ = dict(d.get("result") or {})
        f._build()
        return f


class BilinearGridFitter(GridFitter):
    """Bilinear interpolation over the 4 neighbouring lattice nodes.

    Reproduces any function a + b x + c y + d x y exactly, including in the
    cells that straddle the edge of the measured region (the quadratic fill
    extrapolates such functions exactly).

    Parameters
    ----------
    spacing : float or None
        Lattice spacing [mm]; None infers it as the smallest positive
        coordinate difference in the data.
    origin : (2,) floats
        A lattice node (x, y) [mm].

    Attributes
    ----------
    nodes_ : (ni, nj) ndarray
        Node values [mm]; ``nodes_[a, b]`` sits at ``(node_x[a], node_y[b])``.
    measured_ : (ni, nj) ndarray of bool
        Whether each node was measured (False: filled by extrapolation).
    spacing_ : float
        Spacing used by the fit [mm].
    index_origin_ : (int, int)
        Lattice index (i, j) of ``nodes_[0, 0]``.
    result_ : dict
        ``rms_residual``, ``max_residual`` [mm] at the data points (non-zero only
        where repeated points at one node disagree), node counts, spacing.
    """

    name = "bilinear"

    def _interp(self, fi: np.ndarray, fj: np.ndarray) -> np.ndarray:
        n = self.nodes_
        i = np.minimum(fi.astype(np.int64), n.shape[0] - 2)
        j = np.minimum(fj.astype(np.int64), n.shape[1] - 2)
        t = fi - i
        u = fj - j
        return ((1 - t) * ((1 - u) * n[i, j] + u * n[i, j + 1])
                + t * ((1 - u) * n[i + 1, j] + u * n[i + 1, j + 1]))


class BicubicGridFitter(GridFitter):
    """Interpolating bicubic spline through the lattice nodes.

    Uses :class:`scipy.interpolate.RectBivariateSpline` (kx = ky = 3, s = 0)
    on the filled node array. Parameters and attributes as
    :class:`BilinearGridFitter`; the node array has at least 4 nodes per axis.
    Exact at the measured nodes; between them it is smoother than bilinear
    interpolation but, being a global spline, not exact for bilinear functions.
    """

    name = "bicubic"
    _min_axis_nodes = 4
    # The spline is not local, so the slope break where the quadratic fill
    # ends leaks into the circle: for a 0.3 mm linear trend over a 127 mm
    # radius it cost ~1e-3 mm inside with the break 2 nodes out, ~1e-4 mm at 3.
    _fill_reach = 3.0

    def _build(self) -> None:
        ni, nj = self.nodes_.shape
        # The spline is built in node units so that it does not depend on origin
        # or spacing and matches the clamped fractional coordinates directly.
        self._spline = RectBivariateSpline(np.arange(ni, dtype=float), np.arange(nj, dtype=float),
                                           self.nodes_, kx=3, ky=3, s=0)
        tx, ty = self._spline.get_knots()
        self._knots = (tx, ty)
        self._coeffs = self._spline.get_coeffs().reshape(len(tx) - 4, len(ty) - 4)

    def _interp(self, fi: np.ndarray, fj: np.ndarray) -> np.ndarray:
        # The compiled evaluation (pkmcal.fitting._bspline): equal to the spline's own ``ev`` to rounding,
        # some 5x faster at 10^6 points (shared 2-core machine, load ~1, 2026-12-21: 0.08-0.12 s for three
        # fitters stacked against 0.50-0.68 s for three ``ev``).
        return bicubic_eval(self._knots[0], self._knots[1], self._coeffs, fi, fj)


class _FillOperator(NamedTuple):
    near: np.ndarray          # (Q,) bool: unmeasured nodes filled by the local quadratic
    near_index: np.ndarray    # (Qn, k) their neighbours among the measured nodes
    near_weights: np.ndarray  # (Qn, k) the quadratic's value at the node as weights of those neighbours
    far_index: np.ndarray     # (Qf, kf) the far nodes' neighbours among measured + near-filled nodes
    far_weights: np.ndarray   # (Qf, kf) inverse distances
    far_sum: np.ndarray       # (Qf,) their sums


@lru_cache(maxsize=64)
def _fill_operator(measured_bytes: bytes, ni: int, nj: int, reach: float) -> _FillOperator:
    """The fill of unmeasured nodes as weights of the measured ones (it is linear in their values).

    It depends only on which nodes are measured, so the fitters of one lattice (every plane and
    direction of a session, a volumetric compensation's tables) share it: cached by the mask. A
    degree-2 polynomial in local node coordinates (batched pseudo-inverse, so that a collinear
    neighbourhood degrades gracefully instead of raising) through the 16 nearest measured nodes where
    the nearest is within ``reach`` nodes; beyond, inverse-distance weights of the 4 nearest of the
    measured and near-filled nodes (a quadratic extrapolated further amplifies measurement noise by
    ~(distance / neighbourhood size)^2, and the bounding rectangle's corners of a circle lie ~0.4
    radius out; these nodes only matter for extrapolation, so they continue the nearby values).
    """
    measured = np.frombuffer(measured_bytes, dtype=bool)
    grid_i, grid_j = np.divmod(np.arange(ni * nj), nj)
    known = np.column_stack([grid_i[measured], grid_j[measured]]).astype(float)
    query = np.column_stack([grid_i[~measured], grid_j[~measured]]).astype(float)
    empty_i, empty_f = np.zeros((0, 1), np.int64), np.zeros((0, 1))
    if query.shape[0] == 0:
        return _FillOperator(np.zeros(0, bool), empty_i, empty_f, empty_i, empty_f, np.zeros(0))
    k = min(_FILL_NEIGHBOURS, known.shape[0])
    dist, nn = cKDTree(known).query(query, k=k)
    dist, nn = dist.reshape(len(query), k), nn.reshape(len(query), k)
    near = dist[:, 0] <= reach + 1e-9
    # Local coordinates in node units centred on the node being filled: the fitted constant term is
    # then the node value and the systems are well scaled.
    nn_near = nn[near]
    dx = known[nn_near, 0] - query[near, None, 0]
    dy = known[nn_near, 1] - query[near, None, 1]
    A = np.stack([np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy], axis=-1)
    near_weights = np.linalg.pinv(A)[:, 0, :] if len(nn_near) else np.zeros((0, k))
    far_index, far_weights, far_sum = empty_i, empty_f, np.zeros(0)
    if not near.all():
        src = np.concatenate([known, query[near]])
        kf = min(_FAR_NEIGHBOURS, src.shape[0])
        d, idx = cKDTree(src).query(query[~near], k=kf)
        far_index, d = idx.reshape(-1, kf), d.reshape(-1, kf)
        far_weights = 1.0 / d
        far_sum = far_weights.sum(axis=1)
    for a in (near, nn_near, near_weights, far_index, far_weights, far_sum):
        a.setflags(write=False)
    return _FillOperator(near, nn_near, near_weights, far_index, far_weights, far_sum)


def _same_node_array(fitters) -> bool:
    f0 = fitters[0]
    return all(type(f) is type(f0) and f.is_fitted and f.spacing_ == f0.spacing_ and f.origin == f0.origin
               and f.index_origin_ == f0.index_origin_ and f.nodes_.shape == f0.nodes_.shape for f in fitters)


def predict_stacked(fitters, points) -> np.ndarray:
    """Several fitters evaluated at the same points, in one pass where their node arrays allow.

    Grid fitters of one class on the same node array (spacing, origin, index origin and shape, as
    fitters of maps on one lattice have) share the interpolation weights of a point, so they are
    evaluated together: a volumetric compensation evaluates one fitter per plane and direction at
    every target. Any other mix is evaluated fitter by fitter.

    Parameters
    ----------
    fitters : sequence of Fitter
        Fitted fitters (any schemes).
    points : (M, 2) array_like
        x-y positions [mm]; rows with non-finite coordinates give NaN.

    Returns
    -------
    values : (M, K) ndarray
        Column k is ``fitters[k].predict(points)`` [mm] (equal to rounding).

    Examples
    --------
    >>> xy = np.array([[x, y] for x in range(0, 50, 10) for y in range(0, 50, 10)], dtype=float)
    >>> a = BicubicGridFitter().fit(xy, xy[:, 0] / 10)
    >>> b = BicubicGridFitter().fit(xy, xy[:, 1] ** 2 / 100)
    >>> np.round(predict_stacked([a, b], [[15.0, 25.0]]), 6)
    array([[1.5 , 6.25]])
    """
    fitters = list(fitters)
    pts = as_points(points)
    if not fitters:
        return np.zeros((len(pts), 0))
    for k, f in enumerate(fitters):
        if not f.is_fitted:
            raise NotFittedError(f"fitter {k} ({f.name!r}) is not fitted yet; call fit(points, values) first")
    if len(fitters) == 1 or not isinstance(fitters[0], (BilinearGridFitter, BicubicGridFitter)) \
            or not _same_node_array(fitters):
        return np.column_stack([f.predict(pts) for f in fitters])
    f0 = fitters[0]
    ni, nj = f0.nodes_.shape

    def evaluate(p: np.ndarray) -> np.ndarray:
        fi, fj = f0._fractional_nodes(p)
        if isinstance(f0, BicubicGridFitter):
            # The splines share their knots (same node array): one B-spline with K coefficient arrays,
            # evaluated by the compiled kernel (2-3x faster than scipy's NdBSpline at 10^6 points and a few
            # splines, the same at 22: tests/fitting/test_bspline_kernel.py checks the values).
            tx, ty = f0._knots
            return bicubic_eval(tx, ty, np.stack([f._coeffs for f in fitters], axis=-1), fi, fj)
        n = np.stack([f.nodes_ for f in fitters], axis=-1)
        i = np.minimum(fi.astype(np.int64), ni - 2)
        j = np.minimum(fj.astype(np.int64), nj - 2)
        t = (fi - i)[:, None]
        u = (fj - j)[:, None]
        return ((1 - t) * ((1 - u) * n[i, j] + u * n[i, j + 1]) + t * ((1 - u) * n[i + 1, j] + u * n[i + 1, j + 1]))

    # As evaluate_finite, for K columns: one sum tells the common case, every row finite.
    with np.errstate(invalid="ignore", over="ignore"):
        total = np.add.reduce(pts, axis=None)
    if len(pts) and np.isfinite(total):
        return evaluate(pts)
    ok = np.isfinite(pts).all(axis=1)
    out = np.full((len(pts), len(fitters)), np.nan)
    if ok.any():
        out[ok] = evaluate(pts[ok])
    return out


def predict_pairs(fitters, points, k, t) -> np.ndarray:
    """A linear blend of neighbouring sets of fitters: ``(1 - t) F[k] + t F[k + 1]`` at each point.

    The blend of plane fitters in z weights only the two planes about a target's height; where every
    fitter is a bicubic grid fitter on one node array, only those two are evaluated
    (:func:`pkmcal.fitting._bspline.bicubic_eval_pairs`), otherwise every fitter is
    (:func:`predict_stacked`) and the pairs are combined.

    Parameters
    ----------
    fitters : (P, D) nested sequence of Fitter
        ``fitters[j][d]``: quantity d of set (plane) j; P >= 2.
    points : (M, 2) array_like
        x-y positions [mm]; rows with non-finite coordinates give NaN.
    k : (M,) integer array_like
        The lower set of each point, 0 <= k <= P - 2.
    t : (M,) array_like
        The upper set's weight (outside [0, 1] the blend extrapolates linearly).

    Returns
    -------
    (M, D) ndarray [mm]

    Examples
    --------
    >>> xy = np.array([[x, y] for x in range(0, 50, 10) for y in range(0, 50, 10)], dtype=float)
    >>> lo, hi = BicubicGridFitter().fit(xy, 0 * xy[:, 0]), BicubicGridFitter().fit(xy, 1 + 0 * xy[:, 0])
    >>> np.round(predict_pairs([[lo], [hi]], [[15.0, 25.0], [20.0, 20.0]], [0, 0], [0.25, 1.5]), 6)
    array([[0.25],
           [1.5 ]])
    """
    grid = [list(row) for row in fitters]
    if len(grid) < 2 or len({len(row) for row in grid}) != 1 or not grid[0]:
        raise ValueError(f"fitters must be P >= 2 sets of the same D >= 1 fitters, got sets of "
                         f"{[len(row) for row in grid]}")
    pts = as_points(points)
    kk = np.asarray(k, dtype=np.int64).ravel()
    tt = np.asarray(t, dtype=float).ravel()
    n_sets, n_dirs = len(grid), len(grid[0])
    if not (len(kk) == len(tt) == len(pts)):
        raise ValueError(f"k and t must have one value per point ({len(pts)}), got {len(kk)} and {len(tt)}")
    if len(kk) and (kk.min() < 0 or kk.max() > n_sets - 2):
        raise ValueError(f"k must lie in 0..{n_sets - 2}, got {kk.min()}..{kk.max()}")
    flat = [f for row in grid for f in row]
    for i, f in enumerate(flat):
        if not f.is_fitted:
            raise NotFittedError(f"fitter {i // n_dirs},{i % n_dirs} ({f.name!r}) is not fitted yet; "
                                 "call fit(points, values) first")
    if not (isinstance(flat[0], BicubicGridFitter) and _same_node_array(flat)):
        v = predict_stacked(flat, pts).reshape(len(pts), n_sets, n_dirs)
        rows = np.arange(len(pts))
        return (1.0 - tt)[:, None] * v[rows, kk] + tt[:, None] * v[rows, kk + 1]
    f0 = flat[0]
    with np.errstate(invalid="ignore"):
        fi, fj = f0._fractional_nodes(pts)
    with np.errstate(invalid="ignore", over="ignore"):
        all_finite = np.isfinite(np.add.reduce(pts, axis=None))
    if not all_finite:
        fi[~np.isfinite(pts).all(axis=1)] = np.nan      # the clip would hold an infinite coordinate at the edge
    coeffs = np.stack([np.stack([f._coeffs for f in row], axis=-1) for row in grid], axis=-1)
    tx, ty = f0._knots
    return bicubic_eval_pairs(tx, ty, coeffs, fi, fj, kk, tt)
