"""A compiled evaluation of tensor-product cubic B-splines in two variables (numba).

scipy's ``NdBSpline`` and ``RectBivariateSpline.ev`` are general (any degree, any dimension) and
evaluate point by point through generic code; a volumetric compensation evaluates a bicubic lattice
spline per plane at every one of 10^6 targets, several times per fixed-point inverse. This kernel does
the one case those need: degree 3 in both variables, K coefficient arrays that share their knots
(:func:`pkmcal.fitting.grid.predict_stacked`), each point's knot spans by bisection and its 4 x 4 basis
products by the Cox-de Boor recursion (The NURBS Book, algorithm A2.2). Equal to scipy's to rounding
(tests/fitting/test_bspline_kernel.py); points outside the knots' range take the end intervals'
polynomials, as scipy's do. Non-finite coordinates give NaN.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numba import njit

__all__ = ["bicubic_eval", "bicubic_eval_pairs"]


@njit(cache=True, nogil=True, inline="always")
def _span(t, x):
    """Index s with t[s] <= x < t[s + 1] among the cubic spline's intervals (end intervals beyond)."""
    n = len(t) - 4                      # number of coefficients
    if x >= t[n]:
        return n - 1
    if x <= t[3]:
        return 3
    lo, hi = 3, n
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if x < t[mid]:
            hi = mid
        else:
            lo = mid
    return lo


@njit(cache=True, nogil=True, inline="always")
def _basis4(t, s, x):
    """The 4 cubic B-splines that are not zero at x in span s, as a tuple (Cox-de Boor, unrolled)."""
    l1 = x - t[s]
    l2 = x - t[s - 1]
    l3 = x - t[s - 2]
    r1 = t[s + 1] - x
    r2 = t[s + 2] - x
    r3 = t[s + 3] - x
    # degree 1
    tmp = 1.0 / (r1 + l1)
    n0 = r1 * tmp
    n1 = l1 * tmp
    # degree 2
    tmp = n0 / (r1 + l2)
    m0 = r1 * tmp
    saved = l2 * tmp
    tmp = n1 / (r2 + l1)
    m1 = saved + r2 * tmp
    m2 = l1 * tmp
    # degree 3
    tmp = m0 / (r1 + l3)
    b0 = r1 * tmp
    saved = l3 * tmp
    tmp = m1 / (r2 + l2)
    b1 = saved + r2 * tmp
    saved = l2 * tmp
    tmp = m2 / (r3 + l1)
    b2 = saved + r3 * tmp
    b3 = l1 * tmp
    return b0, b1, b2, b3


@njit(cache=True, nogil=True, inline="always")
def _axis(t, cell_span, cell_uniform, x):
    """Span of x and its 4 basis values; a lookup by the unit cell when the knots are whole numbers
    (``cell_span`` not empty, the uniform basis in closed form where the span's knots are equally
    spaced), bisection and the general recursion otherwise."""
    nc = len(cell_span)
    if nc:
        d = x - t[0]
        i = int(d) if d >= 0.0 else 0
        if i >= nc:
            i = nc - 1
        s = cell_span[i]
        if cell_uniform[i]:
            u = x - t[s]
            v = 1.0 - u
            u2 = u * u
            u3 = u2 * u
            return s, (v * v * v / 6.0, (3.0 * u3 - 6.0 * u2 + 4.0) / 6.0,
                       (-3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0) / 6.0, u3 / 6.0)
    else:
        s = _span(t, x)
    return s, _basis4(t, s, x)


@njit(cache=True, nogil=True, inline="always")
def _tensor(cc, i0, j0, bx0, bx1, bx2, bx3, by0, by1, by2, by3):
    """The 4 x 4 coefficients of ``cc`` (nx, ny) from (i0, j0) weighted by the basis products."""
    r0 = by0 * cc[i0, j0] + by1 * cc[i0, j0 + 1] + by2 * cc[i0, j0 + 2] + by3 * cc[i0, j0 + 3]
    r1 = by0 * cc[i0 + 1, j0] + by1 * cc[i0 + 1, j0 + 1] + by2 * cc[i0 + 1, j0 + 2] + by3 * cc[i0 + 1, j0 + 3]
    r2 = by0 * cc[i0 + 2, j0] + by1 * cc[i0 + 2, j0 + 1] + by2 * cc[i0 + 2, j0 + 2] + by3 * cc[i0 + 2, j0 + 3]
    r3 = by0 * cc[i0 + 3, j0] + by1 * cc[i0 + 3, j0 + 1] + by2 * cc[i0 + 3, j0 + 2] + by3 * cc[i0 + 3, j0 + 3]
    return bx0 * r0 + bx1 * r1 + bx2 * r2 + bx3 * r3


@njit(cache=True, nogil=True, inline="always")
def _point(tx, ty, cx, ux, cy, uy, xp, yp):
    """Whether (xp, yp) is finite, the first coefficient indices of its spans, and the 4 basis values per
    axis (zeros when not finite: inf - inf and nan - nan are nan)."""
    if not ((xp - xp) == 0.0 and (yp - yp) == 0.0):
        return False, 0, 0, (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)
    sx, bx = _axis(tx, cx, ux, xp)
    sy, by = _axis(ty, cy, uy, yp)
    return True, sx - 3, sy - 3, bx, by


@njit(cache=True, nogil=True)
def _eval(tx, ty, cx, ux, cy, uy, c, x, y):
    """c: (K, nx, ny) coefficients."""
    n = len(x)
    m = c.shape[0]
    out = np.empty((n, m))
    for p in range(n):
        ok, i0, j0, (bx0, bx1, bx2, bx3), (by0, by1, by2, by3) = _point(tx, ty, cx, ux, cy, uy, x[p], y[p])
        for k in range(m):
            out[p, k] = _tensor(c[k], i0, j0, bx0, bx1, bx2, bx3, by0, by1, by2, by3) if ok else np.nan
    return out


@njit(cache=True, nogil=True)
def _eval_pairs(tx, ty, cx, ux, cy, uy, c, x, y, k, t):
    """c: (P, D, nx, ny) coefficients; out[p, d] = (1 - t[p]) S[k[p], d] + t[p] S[k[p] + 1, d]."""
    n = len(x)
    m = c.shape[1]
    out = np.empty((n, m))
    for p in range(n):
        ok, i0, j0, (bx0, bx1, bx2, bx3), (by0, by1, by2, by3) = _point(tx, ty, cx, ux, cy, uy, x[p], y[p])
        kp = k[p]
        tp = t[p]
        for d in range(m):
            if not ok:
                out[p, d] = np.nan
                continue
            lo = _tensor(c[kp, d], i0, j0, bx0, bx1, bx2, bx3, by0, by1, by2, by3)
            hi = _tensor(c[kp + 1, d], i0, j0, bx0, bx1, bx2, bx3, by0, by1, by2, by3)
            out[p, d] = (1.0 - tp) * lo + tp * hi
    return out


def _cells(t: np.ndarray):
    """:func:`_cell_tables` of knots ``t``, cached by their bytes (one lattice's fitters share them)."""
    return _cached_cells(np.ascontiguousarray(t, dtype=float).tobytes())


@lru_cache(maxsize=64)
def _cached_cells(knots: bytes):
    span, uniform = _cell_tables(np.frombuffer(knots, dtype=float))
    span.setflags(write=False)
    uniform.setflags(write=False)
    return span, uniform


def _cell_tables(t: np.ndarray):
    """Per unit cell [t0 + i, t0 + i + 1) of whole-number knots: its span and whether the 8 knots about it
    are equally spaced by 1 (the uniform basis applies); empty arrays for other knots."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.bool_))
    n = len(t) - 4
    if n < 4 or t[-1] - t[0] > 1e6 or not np.all(t == np.round(t)) or t[0] != t[3]:
        return empty
    lo, hi = t[3], t[n]
    cells = int(hi - lo)
    if cells < 1:
        return empty
    span = np.clip(np.searchsorted(t, lo + np.arange(cells) + 0.5, side="right") - 1, 3, n - 1).astype(np.int64)
    gaps = np.diff(t)
    ones = np.concatenate([[0], np.cumsum(gaps == 1.0)])      # ones[j]: gaps of 1 among the first j
    uniform = (span - 3 >= 0) & (span + 4 < len(t)) & (ones[np.minimum(span + 4, len(t) - 1)] - ones[span - 3] == 7)
    return span, uniform


def bicubic_eval(tx, ty, coefficients, x, y) -> np.ndarray:
    """Values (N, K) of K bicubic B-splines with knots ``tx``, ``ty`` at the points (x, y).

    Parameters
    ----------
    tx, ty : 1-D arrays
        Knot vectors (non-decreasing; degree 3: 4 equal knots at each end for a clamped spline).
    coefficients : (len(tx) - 4, len(ty) - 4) or (len(tx) - 4, len(ty) - 4, K) array
    x, y : (N,) arrays

    Returns
    -------
    (N, K) ndarray, or (N,) for 2-D ``coefficients``.
    """
    c = np.asarray(coefficients, dtype=float)
    flat = c.ndim == 2
    if flat:
        c = c[:, :, None]
    tx = np.ascontiguousarray(tx, dtype=float)
    ty = np.ascontiguousarray(ty, dtype=float)
    if c.shape[0] != len(tx) - 4 or c.shape[1] != len(ty) - 4:
        raise ValueError(f"coefficients of shape {c.shape[:2]} do not fit knots of {len(tx)} and {len(ty)} "
                         "(a cubic spline has len(knots) - 4 coefficients per axis)")
    cx, ux = _cells(tx)
    cy, uy = _cells(ty)
    out = _eval(tx, ty, cx, ux, cy, uy, np.ascontiguousarray(np.moveaxis(c, 2, 0)), np.ascontiguousarray(x, dtype=float).ravel(),
                np.ascontiguousarray(y, dtype=float).ravel())
    return out[:, 0] if flat else out


def bicubic_eval_pairs(tx, ty, coefficients, x, y, k, t) -> np.ndarray:
    """Values (N, D) of a linear blend of neighbouring sets of bicubic B-splines with shared knots.

    For point p: ``(1 - t[p]) * S[k[p], d] + t[p] * S[k[p] + 1, d]``, S[j, d] the spline of coefficient set
    ``coefficients[..., d, j]`` at (x[p], y[p]). A linear blend of P planes weights two planes at each
    height; evaluating only those two costs 2 / P of evaluating every plane (:func:`bicubic_eval`).

    Parameters
    ----------
    tx, ty : 1-D arrays
        Knot vectors, as :func:`bicubic_eval`'s.
    coefficients : (len(tx) - 4, len(ty) - 4, D, P) array
        D quantities (directions) on P >= 2 sets (planes).
    x, y : (N,) arrays
    k : (N,) integer array
        The lower set of each point, 0 <= k <= P - 2.
    t : (N,) array
        The upper set's weight (any real: outside [0, 1] the blend extrapolates linearly).

    Returns
    -------
    (N, D) ndarray; NaN where x or y is not finite (or t is NaN).
    """
    c = np.asarray(coefficients, dtype=float)
    tx = np.ascontiguousarray(tx, dtype=float)
    ty = np.ascontiguousarray(ty, dtype=float)
    if c.ndim != 4 or c.shape[0] != len(tx) - 4 or c.shape[1] != len(ty) - 4 or c.shape[3] < 2:
        raise ValueError(f"coefficients of shape {c.shape} do not fit knots of {len(tx)} and {len(ty)} "
                         "as (len(tx) - 4, len(ty) - 4, D, P >= 2)")
    x = np.ascontiguousarray(x, dtype=float).ravel()
    y = np.ascontiguousarray(y, dtype=float).ravel()
    k = np.ascontiguousarray(k, dtype=np.int64).ravel()
    t = np.ascontiguousarray(t, dtype=float).ravel()
    if not (len(x) == len(y) == len(k) == len(t)):
        raise ValueError(f"x, y, k and t must have one value per point, got {len(x)}, {len(y)}, {len(k)}, {len(t)}")
    if len(k) and (k.min() < 0 or k.max() > c.shape[3] - 2):
        raise ValueError(f"k must lie in 0..{c.shape[3] - 2} (the lower of two neighbouring sets), "
                         f"got {k.min()}..{k.max()}")
    cx, ux = _cells(tx)
    cy, uy = _cells(ty)
    return _eval_pairs(tx, ty, cx, ux, cy, uy, np.ascontiguousarray(np.transpose(c, (3, 2, 0, 1))), x, y, k, t)
