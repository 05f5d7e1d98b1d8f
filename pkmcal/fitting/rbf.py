"""Radial basis functions, with the smoothing chosen by generalised cross-validation.

The fitted function is

.. math:: f(\\mathbf x) = \\sum_j c_j\\, \\varphi(\\varepsilon \\lVert \\mathbf x - \\mathbf x_j \\rVert)
          + p(\\mathbf x),

with a low-degree polynomial p, built by :class:`scipy.interpolate.RBFInterpolator`.
With smoothing lambda the coefficients solve (K + lambda I) c + P a = y,
P^T c = 0: lambda = 0 interpolates, larger values trade fidelity at the points
for smoothness (the measured deviations carry indicator and camera noise).

Choosing lambda (``smoothing="cv"``)
------------------------------------
Generalised cross-validation (Craven and Wahba) minimises
GCV(lambda) = N ||y - f_lambda(X)||^2 / tr(I - A_lambda)^2, a rotation-invariant
form of leave-one-out cross-validation. Both terms follow from one
decomposition: with Q2 an orthonormal basis of the vectors orthogonal to the
polynomials (m Householder reflections) and B = Q2^T K Q2 = Z T Z^T reduced to
tridiagonal form (LAPACK ``dsytrd``, 4/3 N^3 flops once),

- the residual is lambda c, with ||c|| = ||(T + lambda I)^-1 Z^T Q2^T y||
  (a tridiagonal solve, O(N) per candidate);
- tr(I - A_lambda) = lambda * sum_j 1 / (t_j + lambda) over the eigenvalues t_j of T.

So all candidates and a final refinement cost O(N) each once T is known: for
2053 points the decomposition takes about 0.7 s on one core, and fitting plus
predicting 8161 points about 1 s in all. The cost grows as N^3 (memory N^2):
for much larger grids use ``neighbors`` with a fixed smoothing.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import RBFInterpolator
from scipy.linalg import blas, eigvalsh_tridiagonal, lapack, solve_banded
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from .base import Fitter, as_points, check_fit_inputs, json_float, require_field

__all__ = ["RBFFitter", "RBF_KERNELS"]

RBF_KERNELS: dict[str, tuple[bool, int]] = {
    "thin_plate_spline": (True, 1),
    "cubic": (True, 1),
    "quintic": (True, 2),
    "multiquadric": (False, 0),
    "gaussian": (False, -1),
}
"""Kernel -> (scale invariant, smallest polynomial degree), as in SciPy."""

_DEFAULT_RELATIVE = np.logspace(-12, 0, 49)
"""Default smoothing candidates relative to the mean eigenvalue of the reduced kernel matrix."""

_SHAPE_FACTOR = 0.2
"""Default epsilon of the shape-dependent kernels: this over the median point spacing."""


def _kernel(name: str, r: np.ndarray) -> np.ndarray:
    """SciPy's kernel functions of the scaled distance r (in place: r is overwritten)."""
    if name == "thin_plate_spline":
        # r^2 log r = r^2 log(r^2) / 2 with log(0) terms set to 0.
        np.multiply(r, r, out=r)
        zero = r == 0
        r[zero] = 1.0
        out = np.log(r)
        out *= r
        out *= 0.5
        out[zero] = 0.0
        return out
    if name == "cubic":
        return r ** 3
    if name == "quintic":
        return -(r ** 5)
    if name == "multiquadric":
        np.multiply(r, r, out=r)
        r += 1.0
        np.sqrt(r, out=r)
        return np.negative(r, out=r)
    np.multiply(r, r, out=r)
    np.negative(r, out=r)
    return np.exp(r, out=r)


def _monomials(pts: np.ndarray, degree: int) -> np.ndarray:
    """(N, m) monomials of total degree <= degree in centred, scaled coordinates."""
    if degree < 0:
        return np.zeros((len(pts), 0))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    u = (pts - (lo + hi) / 2) / np.where(hi > lo, (hi - lo) / 2, 1.0)
    return np.column_stack([u[:, 0] ** i * u[:, 1] ** (k - i) for k in range(degree + 1) for i in range(k + 1)])


def _householder_reduce(K: np.ndarray, P: np.ndarray, y: np.ndarray):
    """Apply the reflections of the QR factorisation of P to K (both sides) and y.

    ``K`` (symmetric) is overwritten. Returns the trailing (N - m) block of
    Q^T K Q (lower triangle valid, Fortran order) and of Q^T y: the kernel
    matrix and data restricted to the vectors orthogonal to the polynomials.
    Each reflection H = I - tau v v^T is one symmetric matrix-vector product
    and one symmetric rank-2 update, O(N^2).
    """
    Kf = K.T  # Fortran-ordered view of the symmetric matrix, for BLAS in place
    y = y.copy()
    P = P.copy()
    n, m = P.shape
    for j in range(m):
        x = P[j:, j]
        alpha = -math.copysign(np.linalg.norm(x), x[0] if x[0] != 0 else 1.0)
        v = np.zeros(n)
        v[j:] = x
        v[j] -= alpha
        vn = v @ v
        if vn == 0:
            continue
        tau = 2.0 / vn
        P[j:, j:] -= tau * np.outer(v[j:], v[j:] @ P[j:, j:])
        y -= tau * v * (v @ y)
        # H K H = K + w v^T + v w^T with w = -tau K v + (tau^2 v^T K v / 2) v.
        u = blas.dsymv(1.0, Kf, v, lower=1)
        w = -tau * u + (0.5 * tau * tau * (v @ u)) * v
        Kf = blas.dsyr2(1.0, v, w, lower=1, a=Kf, overwrite_a=1)
    return Kf[m:, m:], y[m:]


def _tridiagonalize(B: np.ndarray, z: np.ndarray):
    """B = Z T Z^T (LAPACK dsytrd, lower); returns the diagonals of T and Z^T z."""
    n = B.shape[0]
    if n == 1:
        return B[0].copy(), np.zeros(0), z.copy()
    lwork, info = lapack.dsytrd_lwork(n, lower=1)
    a, d, e, tau, info = lapack.dsytrd(np.asfortranarray(B), lower=1, lwork=max(int(lwork), 1), overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"tridiagonal reduction failed (LAPACK dsytrd info {info})")
    w = z.copy()
    # Z = H(1) ... H(n-1) with H(i) = I - tau_i v_i v_i^T, v_i = (0..0, 1, a[i+2:, i]).
    for i in range(n - 1):
        t = tau[i]
        if t == 0:
            continue
        v = a[i + 1:, i].copy()
        v[0] = 1.0
        w[i + 1:] -= t * v * (v @ w[i + 1:])
    return d, e, w


class _GCV:
    """GCV(lambda) for one data set, from the tridiagonal form of the reduced kernel matrix."""

    def __init__(self, pts, vals, kernel, epsilon, degree):
        r = cdist(pts, pts)
        r *= epsilon
        K = _kernel(kernel, r)
        B, z = _householder_reduce(K, _monomials(pts, degree), vals)
        self.n_data = len(vals)
        self.d, self.e, self.w = _tridiagonalize(B, z)
        self.t = eigvalsh_tridiagonal(self.d, self.e) if len(self.d) > 1 else self.d.copy()
        self.scale = float(np.mean(self.d)) if len(self.d) else 1.0

    def score(self, lam: float) -> float:
        if len(self.d) == 0:
            return math.inf
        shifted = self.t + lam
        if np.min(np.abs(shifted)) <= 1e-300 or np.min(shifted) <= 0:
            return math.inf
        n = len(self.d)
        ab = np.zeros((3, n))
        ab[0, 1:] = self.e
        ab[1] = self.d + lam
        ab[2, :-1] = self.e
        c = solve_banded((1, 1), ab, self.w, check_finite=False)
        tr = float(np.sum(1.0 / shifted))
        return float(self.n_data * (c @ c) / (tr * tr))


class RBFFitter(Fitter):
    """Radial-basis-function interpolant or smoother of a deviation component.

    Parameters
    ----------
    kernel : str
        One of :data:`RBF_KERNELS`: "thin_plate_spline" (r^2 log r, default),
        "cubic", "quintic", "multiquadric", "gaussian".
    smoothing : "cv" or float
        "cv": chosen by generalised cross-validation over ``candidates`` and a
        refinement around the best (see the module notes). A number: the
        smoothing lambda added to the kernel matrix's diagonal (0 interpolates).
    epsilon : float or None
        Shape parameter [1/mm]. None: 1 for the scale-invariant kernels, and
        0.2 / (median distance to the nearest point) for multiquadric and gaussian
        (flat kernels are accurate on smooth data; the smoothing keeps the
        ill-conditioned system in hand).
    degree : int or None
        Degree of the added polynomial; None: the kernel's smallest (SciPy's default).
    neighbors : int or None
        Evaluate with only this many nearest points (SciPy's local RBF); the
        cross-validation is still made with the global interpolant.
    candidates : array_like or None
        Smoothing values to try with "cv", in SciPy's units (those of the kernel
        matrix). None: 49 values from 1e-12 to 1 times the mean eigenvalue of
        the kernel matrix reduced to the polynomials' orthogonal complement.

    Attributes
    ----------
    smoothing_ : float
        The smoothing used.
    epsilon_ : float
        The shape parameter used [1/mm].
    points_, values_ : ndarray
        The fitted data, (N, 2) [mm] and (N,) [mm].
    result_ : dict
        ``rms_residual``, ``max_residual`` at the data [mm], ``n_points``,
        ``smoothing``, ``epsilon``, and with "cv" ``cv_rms`` (the square root of
        the GCV score, an estimate of the prediction error at a left-out point
        [mm]) and ``cv_relative_smoothing`` (smoothing / mean eigenvalue).

    Examples
    --------
    >>> from pkmcal.workspace import CircularGrid
    >>> xy = CircularGrid(100.0, 10.0).points[:, :2]
    >>> f = RBFFitter().fit(xy, 1e-5 * xy[:, 0] ** 2)
    >>> bool(abs(f.predict([[15.0, -22.0]])[0] - 1e-5 * 15.0 ** 2) < 1e-4)
    True
    """

    name = "rbf"

    def __init__(self, kernel: str = "thin_plate_spline", smoothing="cv", epsilon: float | None = None,
                 degree: int | None = None, neighbors: int | None = None, candidates=None):
        if kernel not in RBF_KERNELS:
            raise ValueError(f"unknown RBF kernel {kernel!r}; known kernels: {', '.join(RBF_KERNELS)}")
        if isinstance(smoothing, str):
            if smoothing != "cv":
                raise ValueError(f"smoothing must be 'cv' or a number >= 0, got {smoothing!r}")
        elif isinstance(smoothing, bool) or not (np.isfinite(smoothing) and smoothing >= 0):
            raise ValueError(f"smoothing must be 'cv' or a finite number >= 0, got {smoothing!r}")
        if epsilon is not None and not (np.isfinite(epsilon) and epsilon > 0):
            raise ValueError(f"epsilon must be a positive number [1/mm] or None, got {epsilon!r}")
        if degree is not None and (isinstance(degree, bool) or int(degree) != degree or degree < -1):
            raise ValueError(f"degree must be a whole number >= -1 (-1: no polynomial) or None, got {degree!r}")
        if degree is not None and degree < RBF_KERNELS[kernel][1]:
            raise ValueError(f"kernel {kernel!r} needs a polynomial of degree >= {RBF_KERNELS[kernel][1]} "
                             f"for a well-posed fit, got degree={degree}")
        if neighbors is not None and (isinstance(neighbors, bool) or int(neighbors) != neighbors or neighbors < 1):
            raise ValueError(f"neighbors must be a whole number >= 1 or None, got {neighbors!r}")
        if candidates is not None:
            c = np.asarray(candidates, dtype=float).ravel()
            if c.size == 0 or not np.all(np.isfinite(c)) or np.any(c < 0):
                raise ValueError(f"candidates must be a non-empty list of finite smoothing values >= 0, "
                                 f"got {candidates!r}")
            candidates = c
        self.kernel = kernel
        self.smoothing = smoothing if isinstance(smoothing, str) else float(smoothing)
        self.epsilon = None if epsilon is None else float(epsilon)
        self.degree = None if degree is None else int(degree)
        self.neighbors = None if neighbors is None else int(neighbors)
        self.candidates = candidates
        self.smoothing_: float | None = None
        self.epsilon_: float | None = None
        self.points_: np.ndarray | None = None
        self.values_: np.ndarray | None = None
        self.result_: dict | None = None
        self._interp: RBFInterpolator | None = None

    @property
    def degree_(self) -> int:
        """Polynomial degree used."""
        return RBF_KERNELS[self.kernel][1] if self.degree is None else self.degree

    @property
    def is_fitted(self) -> bool:
        return self._interp is not None

    def __repr__(self) -> str:
        state = (f"fitted, {len(self.points_)} points, smoothing {self.smoothing_:.3g}" if self.is_fitted
                 else "not fitted")
        return f"RBFFitter(kernel={self.kernel!r}, smoothing={self.smoothing!r}) [{state}]"

    def _n_required(self) -> int:
        d = self.degree_
        return max((d + 1) * (d + 2) // 2 + 1, 3)

    def fit(self, points, values) -> "RBFFitter":
        """Fit, choosing the smoothing by GCV if asked.

        Parameters
        ----------
        points : (N, 2) array_like
            x-y positions [mm], distinct.
        values : (N,) array_like
            Deviation at each point [mm].

        Returns
        -------
        self
        """
        n_req = self._n_required()
        pts, vals = check_fit_inputs(points, values, n_req,
                                     f"an RBF with a degree-{self.degree_} polynomial")
        uniq = np.unique(pts, axis=0)
        if len(uniq) < len(pts):
            raise ValueError(f"points contain {len(pts) - len(uniq)} duplicate(s); average repeated measurements "
                             "of one point before fitting an RBF")
        if self.epsilon is not None:
            eps = self.epsilon
        elif RBF_KERNELS[self.kernel][0]:
            eps = 1.0
        else:
            d, _ = cKDTree(pts).query(pts, k=2)
            eps = _SHAPE_FACTOR / float(np.median(d[:, 1]))
        info = {}
        if self.smoothing == "cv":
            lam, info = self._choose_smoothing(pts, vals, eps)
        else:
            lam = self.smoothing
        self._build(pts, vals, lam, eps)
        resid = self._interp(pts) - vals
        self.result_ = {"rms_residual": float(np.sqrt(np.mean(resid ** 2))),
                        "max_residual": float(np.max(np.abs(resid))), "n_points": int(len(pts)),
                        "smoothing": float(lam), "epsilon": float(eps), **info}
        return self

    def _choose_smoothing(self, pts, vals, eps) -> tuple[float, dict]:
        gcv = _GCV(pts, vals, self.kernel, eps, self.degree_)
        cands = self.candidates if self.candidates is not None else _DEFAULT_RELATIVE * abs(gcv.scale)
        scores = np.array([gcv.score(c) for c in cands])
        if not np.isfinite(scores).any():
            raise ValueError(f"generalised cross-validation failed for every smoothing candidate (kernel "
                             f"{self.kernel!r}, epsilon {eps:.4g}): the kernel matrix is not positive definite "
                             "on these points; give smoothing= a number, or another kernel or epsilon")
        best = int(np.nanargmin(np.where(np.isfinite(scores), scores, np.nan)))
        lam = float(cands[best])
        order = np.sort(np.unique(cands[cands > 0]))
        if lam > 0 and len(order) > 2:
            k = int(np.searchsorted(order, lam))
            lo = order[max(k - 1, 0)]
            hi = order[min(k + 1, len(order) - 1)]
            if hi > lo:
                opt = minimize_scalar(lambda s: gcv.score(math.exp(s)), bounds=(math.log(lo), math.log(hi)),
                                      method="bounded", options={"xatol": 1e-3})
                if opt.success and opt.fun < scores[best]:
                    lam = float(math.exp(opt.x))
        score = gcv.score(lam)
        return lam, {"cv_rms": float(math.sqrt(score)) if math.isfinite(score) else None,
                     "cv_relative_smoothing": float(lam / gcv.scale) if gcv.scale else None}

    def _build(self, pts, vals, lam, eps) -> None:
        try:
            self._interp = RBFInterpolator(pts, vals, neighbors=self.neighbors, smoothing=lam, kernel=self.kernel,
                                           epsilon=eps, degree=self.degree_)
        except np.linalg.LinAlgError as exc:
            raise ValueError(f"the RBF system is singular ({exc}); the points may be collinear or too few for "
                             f"the degree-{self.degree_} polynomial, or smoothing=0 with a badly shaped kernel: "
                             "use smoothing='cv' or a positive smoothing") from None
        self.smoothing_ = float(lam)
        self.epsilon_ = float(eps)
        self.points_ = pts
        self.values_ = vals

    def predict(self, points) -> np.ndarray:
        """Evaluate the fitted RBF.

        Parameters
        ----------
        points : (M, 2) array_like
            x-y positions [mm].

        Returns
        -------
        values : (M,) ndarray
            Deviation [mm]; NaN for non-finite coordinates.
        """
        self._check_fitted()
        pts = as_points(points)
        out = np.full(len(pts), np.nan)
        ok = np.isfinite(pts).all(axis=1)
        if ok.any():
            out[ok] = self._interp(pts[ok])
        return out

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "kernel": self.kernel, "smoothing": self.smoothing, "epsilon": self.epsilon,
             "degree": self.degree, "neighbors": self.neighbors,
             "candidates": None if self.candidates is None else [float(c) for c in self.candidates],
             "fitted_smoothing": None, "fitted_epsilon": None, "points": None, "values": None, "result": None}
        if self.is_fitted:
            d["fitted_smoothing"] = self.smoothing_
            d["fitted_epsilon"] = self.epsilon_
            d["points"] = self.points_.tolist()
            d["values"] = self.values_.tolist()
            d["result"] = {k: (json_float(v) if isinstance(v, float) else v) for k, v in self.result_.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RBFFitter":
        """Rebuild; a fitted one is refitted with its stored smoothing and epsilon (deterministic)."""
        where = "RBF fitter"
        scheme = require_field(d, "scheme", where)
        if scheme != cls.name:
            raise ValueError(f"{where}: expected scheme {cls.name!r}, got {scheme!r}")
        f = cls(kernel=d.get("kernel", "thin_plate_spline"), smoothing=d.get("smoothing", "cv"),
                epsilon=d.get("epsilon"), degree=d.get("degree"), neighbors=d.get("neighbors"),
                candidates=d.get("candidates"))
        if d.get("points") is None:
            return f
        try:
            pts = np.asarray(d["points"], dtype=float)
            vals = np.asarray(require_field(d, "values", where), dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: fields 'points' and 'values' must be numeric arrays: {exc}") from None
        if pts.ndim != 2 or pts.shape[1] != 2 or vals.shape != (len(pts),):
            raise ValueError(f"{where}: 'points' must be (n, 2) and 'values' (n,), got {pts.shape} and {vals.shape}")
        if not (np.isfinite(pts).all() and np.isfinite(vals).all()):
            raise ValueError(f"{where}: 'points' and 'values' must be finite")
        lam = require_field(d, "fitted_smoothing", where)
        eps = require_field(d, "fitted_epsilon", where)
        if not (isinstance(lam, (int, float)) and np.isfinite(lam) and lam >= 0):
            raise ValueError(f"{where}: field 'fitted_smoothing' must be a number >= 0, got {lam!r}")
        if not (isinstance(eps, (int, float)) and np.isfinite(eps) and eps > 0):
            raise ValueError(f"{where}: field 'fitted_epsilon' must be a positive number, got {eps!r}")
        f._build(pts, vals, float(lam), float(eps))
        f.result_ = dict(d.get("result") or {})
        return f
