"""Piecewise-cubic C1 interpolation of scattered points (Clough-Tocher).

The points are triangulated (Delaunay) and each triangle carries a
Clough-Tocher cubic patch, with gradients estimated globally so that the
surface is C1 and as smooth as the data allow
(:class:`scipy.interpolate.CloughTocher2DInterpolator`). It interpolates the
data exactly, needs no lattice (so it takes the physical positions of an x-y
map directly), and is defined inside the points' convex hull only; outside,
the fitter returns the nearest point's value, NaN, or a constant.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CloughTocher2DInterpolator
from scipy.spatial import QhullError, cKDTree

from pkmcal.fitting.base import Fitter, check_scheme, points_fields, stored_points

__all__ = ["CloughTocherFitter"]


def _merge_duplicates(pts: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Average the values of coincident points (the triangulation needs distinct vertices)."""
    uniq, inv, counts = np.unique(pts, axis=0, return_inverse=True, return_counts=True)
    if len(uniq) == len(pts):
        return pts, vals
    sums = np.bincount(inv.ravel(), weights=vals, minlength=len(uniq))
    return uniq, sums / counts


class CloughTocherFitter(Fitter):
    """C1 piecewise-cubic interpolant on the Delaunay triangulation of the points.

    Fitting needs at least 3 distinct points not on one line; coincident points
    are averaged.

    Parameters
    ----------
    fill : "nearest", "nan" or float
        Value outside the convex hull of the points: the nearest point's value
        (default; a flat continuation), NaN, or a constant [mm].
    tol : float
        Tolerance of the global gradient estimation.
    maxiter : int
        Iteration limit of the gradient estimation.

    Attributes
    ----------
    points_ : (n, 2) ndarray
        Distinct fitted points [mm] (coincident points are averaged).
    values_ : (n,) ndarray
        Their values [mm].
    result_ : dict
        ``n_points`` (given), ``n_distinct``, ``n_triangles``.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> xy = rng.uniform(-50, 50, (300, 2))
    >>> f = CloughTocherFitter().fit(xy, 0.01 * xy[:, 0])
    >>> bool(np.allclose(f.predict(xy), 0.01 * xy[:, 0]))
    True
    """

    name = "clough_tocher"

    def __init__(self, fill="nearest", tol: float = 1e-6, maxiter: int = 400):
        if isinstance(fill, str):
            if fill not in ("nearest", "nan"):
                raise ValueError(f"fill must be 'nearest', 'nan' or a number [mm], got {fill!r}")
        else:
            try:
                fill = float(fill)
            except (TypeError, ValueError):
                raise ValueError(f"fill must be 'nearest', 'nan' or a number [mm], got {fill!r}") from None
            if not np.isfinite(fill):
                raise ValueError(f"fill must be a finite number (or 'nan' for NaN outside the hull), got {fill!r}")
        if not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a positive number, got {tol!r}")
        if isinstance(maxiter, bool) or int(maxiter) != maxiter or maxiter < 1:
            raise ValueError(f"maxiter must be a whole number >= 1, got {maxiter!r}")
        self.fill = fill
        self.tol = float(tol)
        self.maxiter = int(maxiter)
        self.points_: np.ndarray | None = None
        self.values_: np.ndarray | None = None
        self.result_: dict | None = None
        self._interp = None
        self._tree = None

    @property
    def is_fitted(self) -> bool:
        return self._interp is not None

    def _repr_args(self) -> str:
        return f"fill={self.fill!r}"

    def _fitted_summary(self) -> str:
        return f"fitted, {len(self.points_)} points"

    def _fit_requirements(self) -> tuple[int, str]:
        return 3, "Clough-Tocher interpolation (a triangle)"

    def _fit(self, pts: np.ndarray, vals: np.ndarray) -> None:
        """Triangulate and build the C1 interpolant."""
        n_given = len(pts)
        pts, vals = _merge_duplicates(pts, vals)
        if len(pts) < 3:
            raise ValueError(f"too few points: Clough-Tocher interpolation needs at least 3 distinct points, "
                             f"got {len(pts)} (of {n_given} given)")
        self._build(pts, vals)
        self.result_ = {"n_points": int(n_given), "n_distinct": int(len(pts)),
                        "n_triangles": int(len(self._interp.tri.simplices))}

    def _build(self, pts: np.ndarray, vals: np.ndarray) -> None:
        try:
            interp = CloughTocher2DInterpolator(pts, vals, fill_value=np.nan, tol=self.tol, maxiter=self.maxiter)
        except QhullError as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else "Qhull error"
            raise ValueError(f"cannot triangulate the {len(pts)} points: they lie on one line or coincide "
                             f"({first}); spread them over an area") from None
        self._interp = interp
        self._tree = cKDTree(pts)
        self.points_ = pts
        self.values_ = vals

    def _evaluate(self, pts: np.ndarray) -> np.ndarray:
        """The interpolant; outside the convex hull as set by ``fill``."""
        v = self._interp(pts)
        outside = np.isnan(v)
        if outside.any() and self.fill != "nan":
            if self.fill == "nearest":
                _, idx = self._tree.query(pts[outside])
                v[outside] = self.values_[idx]
            else:
                v[outside] = self.fill
        return v

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "fill": self.fill, "tol": self.tol, "maxiter": self.maxiter,
             "points": None, "values": None, "result": None}
        if self.is_fitted:
            d.update(points_fields(self.points_, self.values_), result=dict(self.result_))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CloughTocherFitter":
        where = check_scheme(d, cls.name, "Clough-Tocher fitter")
        f = cls(fill=d.get("fill", "nearest"), tol=d.get("tol", 1e-6), maxiter=d.get("maxiter", 400))
        if d.get("points") is None:
            return f
        pts, vals = stored_points(d, where)
        f._build(pts, vals)
        f.result_ = dict(d.get("result") or {})
        return f
