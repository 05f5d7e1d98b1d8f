"""Gaussian-process regression of a deviation component (kriging with a constant mean).

The deviation is modelled as f(x) = mu + g(x), with g a zero-mean Gaussian
process of covariance s^2 k(|x - x'| / l) (Matérn 5/2 or squared exponential),
observed with independent noise of variance sigma_n^2. The four
hyper-parameters (mean mu, signal variance s^2, length scale l, noise variance
sigma_n^2) maximise the log marginal likelihood; mu has the closed form of
generalised least squares, the other three are found by L-BFGS-B on their
logarithms with analytic gradients, from a few starting points. The prediction
is the posterior mean, and :meth:`GaussianProcessFitter.predict_std` gives the
posterior standard deviation, including the uncertainty of the estimated mean.

Cost: the likelihood is maximised on a space-filling subset of at most
``opt_points`` points (the hyper-parameters describe the field, not the grid,
so a subset estimates them well); the final Cholesky factorisation uses all
points (or ``max_points``), O(N^3): about 0.1 s for 2053 points. The mean at M
points costs O(M N), the standard deviation O(M N^2) (about 1 s for 8161
points from 2053).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import LinAlgError, cho_solve, cholesky, lapack, solve_triangular
from scipy.optimize import minimize
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from pkmcal.fitting.base import (Fitter, as_points, check_scheme, evaluate_finite, json_float, points_fields,
                                 require_field, residual_stats)

__all__ = ["GaussianProcessFitter", "GP_KERNELS", "farthest_point_subset"]

GP_KERNELS = ("matern52", "rbf")
_CHUNK = 2048
_SQRT5 = math.sqrt(5.0)
# Starting points of the likelihood maximisation: (length scale / extent of the
# points, noise variance / signal variance).
_STARTS = ((0.25, 1e-4), (0.08, 1e-2), (0.6, 1e-6), (0.04, 1e-3), (1.2, 1e-5))


def farthest_point_subset(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` points spread over the set by greedy farthest-point sampling.

    Deterministic: starts at the point nearest the centroid, then repeatedly
    takes the point farthest from those chosen.

    Parameters
    ----------
    points : (N, 2) ndarray [mm]
    k : int

    Returns
    -------
    indices : (min(k, N),) ndarray of int, sorted
    """
    n = len(points)
    if k >= n:
        return np.arange(n)
    first = int(np.argmin(((points - points.mean(axis=0)) ** 2).sum(axis=1)))
    chosen = [first]
    d2 = ((points - points[first]) ** 2).sum(axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d2))
        chosen.append(i)
        np.minimum(d2, ((points - points[i]) ** 2).sum(axis=1), out=d2)
    return np.sort(np.array(chosen))


def _correlation(kernel: str, r: np.ndarray, ell: float, with_grad: bool = False):
    """Correlation k(r / ell) and (optionally) its derivative with respect to log ell."""
    if kernel == "matern52":
        u = r * (_SQRT5 / ell)
        e = np.exp(-u)
        k = (1.0 + u + u * u / 3.0) * e
        if with_grad:
            return k, u * u * (1.0 + u) / 3.0 * e
        return k
    q = (r / ell) ** 2
    k = np.exp(-0.5 * q)
    if with_grad:
        return k, k * q
    return k


class GaussianProcessFitter(Fitter):
    """Gaussian-process regression (posterior mean and standard deviation).

    Parameters
    ----------
    kernel : {"matern52", "rbf"}
        Covariance: Matérn with nu = 5/2 (twice differentiable; the default) or
        the squared exponential ("rbf", infinitely smooth).
    length_scale : float or None
        Correlation length l [mm]; None: estimated (``optimize``) or one tenth
        of the extent of the points.
    noise : float or None
        Noise standard deviation sigma_n [mm]; None: estimated (``optimize``)
        or 1e-3 of the values' standard deviation.
    optimize : bool
        Maximise the marginal likelihood over the hyper-parameters not given.
        False: use the given or default ones, with s^2 = variance of the values.
    max_points : int or None
        Train on at most this many points (a farthest-point subset).
    opt_points : int
        Points used for the likelihood maximisation (farthest-point subset).
    restarts : int
        Starting points of the maximisation (1 to 5); the best optimum is kept.

    Attributes
    ----------
    length_scale_, signal_std_, noise_std_, mean_ : float
        Fitted hyper-parameters [mm].
    points_, values_ : ndarray
        Training data, (n, 2) [mm] and (n,) [mm].
    result_ : dict
        ``rms_residual``, ``max_residual`` of the mean at the data [mm],
        ``n_points`` (given), ``n_train``, ``log_marginal_likelihood`` (of the
        optimisation subset), ``jitter`` added to the diagonal.

    Examples
    --------
    >>> from pkmcal.workspace import CircularGrid
    >>> xy = CircularGrid(100.0, 10.0).points[:, :2]
    >>> values = np.exp(-(xy ** 2).sum(axis=1) / 5000.0)
    >>> f = GaussianProcessFitter(optimize=False).fit(xy, values)   # default hyper-parameters: fast
    >>> bool(f.predict_std([[0.0, 0.0]])[0] < f.predict_std([[300.0, 0.0]])[0])
    True
    """

    name = "gp"

    def __init__(self, kernel: str = "matern52", length_scale: float | None = None, noise: float | None = None,
                 optimize: bool = True, max_points: int | None = None, opt_points: int = 400, restarts: int = 3):
        if kernel not in GP_KERNELS:
            raise ValueError(f"unknown GP kernel {kernel!r}; known kernels: {', '.join(GP_KERNELS)}")
        if length_scale is not None and not (np.isfinite(length_scale) and length_scale > 0):
            raise ValueError(f"length_scale must be a positive number [mm] or None, got {length_scale!r}")
        if noise is not None and not (np.isfinite(noise) and noise > 0):
            raise ValueError(f"noise must be a positive standard deviation [mm] or None, got {noise!r}")
        for name, v, lo in (("max_points", max_points, 2), ("opt_points", opt_points, 10)):
            if v is not None and (isinstance(v, bool) or int(v) != v or v < lo):
                raise ValueError(f"{name} must be a whole number >= {lo}" + (" or None" if name == "max_points" else "")
                                 + f", got {v!r}")
        if isinstance(restarts, bool) or int(restarts) != restarts or not 1 <= restarts <= len(_STARTS):
            raise ValueError(f"restarts must be a whole number from 1 to {len(_STARTS)}, got {restarts!r}")
        self.kernel = kernel
        self.length_scale = None if length_scale is None else float(length_scale)
        self.noise = None if noise is None else float(noise)
        self.optimize = bool(optimize)
        self.max_points = None if max_points is None else int(max_points)
        self.opt_points = int(opt_points)
        self.restarts = int(restarts)
        self.length_scale_: float | None = None
        self.signal_std_: float | None = None
        self.noise_std_: float | None = None
        self.mean_: float | None = None
        self.points_: np.ndarray | None = None
        self.values_: np.ndarray | None = None
        self.result_: dict | None = None
        self._L = None

    @property
    def is_fitted(self) -> bool:
        return self._L is not None

    def _repr_args(self) -> str:
        return f"kernel={self.kernel!r}"

    def _fitted_summary(self) -> str:
        return (f"fitted, l={self.length_scale_:.4g} mm, s={self.signal_std_:.3g} mm, "
                f"noise={self.noise_std_:.3g} mm")

    # -- likelihood -----------------------------------------------------------

    def _nll(self, theta: np.ndarray, free: np.ndarray, fixed: np.ndarray, r: np.ndarray, y: np.ndarray,
             concentrated: bool):
        """Negative log marginal likelihood and its gradient in the free log-parameters.

        The mean is profiled out (generalised least squares). ``concentrated``:
        the parameters are (log l, log s^2, log g) with g = sigma_n^2 / s^2 and
        s^2 is profiled out too (its optimum is r^T C^-1 r / n for C = R + g I),
        which leaves a better-conditioned 2-parameter problem; otherwise
        (log l, log s^2, log sigma_n^2) with sigma_n^2 fixed by the caller.
        """
        full = fixed.copy()
        full[free] = theta
        ell = math.exp(full[0])
        k, dk = _correlation(self.kernel, r, ell, with_grad=True)
        n = len(y)
        if concentrated:
            g = math.exp(full[2])
            C = k.copy()
            C[np.diag_indices(n)] += g + 1e-10
        else:
            s2, n2 = math.exp(full[1]), math.exp(full[2])
            C = s2 * k
            C[np.diag_indices(n)] += n2 + 1e-10 * s2
        try:
            L = cholesky(C, lower=True, check_finite=False)
        except LinAlgError:
            return 1e25, np.zeros(len(theta))
        ones = np.ones(n)
        a1 = cho_solve((L, True), ones, check_finite=False)
        ay = cho_solve((L, True), y, check_finite=False)
        mu = (ones @ ay) / (ones @ a1)
        alpha = ay - mu * a1
        quad = float((y - mu) @ alpha)
        logdet = 2.0 * np.log(np.diag(L)).sum()
        Linv = lapack.dtrtri(L, lower=1)[0]
        Cinv = Linv.T @ Linv
        if concentrated:
            s2hat = max(quad / n, 1e-300)
            nll = 0.5 * n * math.log(s2hat) + 0.5 * logdet + 0.5 * n * (1 + math.log(2 * math.pi))
            W = Cinv - np.outer(alpha, alpha) / s2hat
            grads = np.array([0.5 * np.sum(W * dk), 0.0, 0.5 * g * np.trace(W)])
        else:
            nll = 0.5 * quad + 0.5 * logdet + 0.5 * n * math.log(2 * math.pi)
            W = Cinv - np.outer(alpha, alpha)
            grads = np.array([0.5 * s2 * np.sum(W * dk), 0.5 * s2 * np.sum(W * k), 0.0])
        return float(nll), grads[free]

    def _profiled_signal(self, r, y, ell, g) -> float:
        """s^2 at its optimum r^T C^-1 r / n for given l and g = sigma_n^2 / s^2."""
        n = len(y)
        C = _correlation(self.kernel, r, ell)
        C[np.diag_indices(n)] += g + 1e-10
        L = cholesky(C, lower=True, check_finite=False)
        ones = np.ones(n)
        a1 = cho_solve((L, True), ones, check_finite=False)
        ay = cho_solve((L, True), y, check_finite=False)
        mu = (ones @ ay) / (ones @ a1)
        return float((y - mu) @ (ay - mu * a1)) / n

    def _hyperparameters(self, pts: np.ndarray, vals: np.ndarray) -> tuple[float, float, float, float | None]:
        var = float(np.var(vals))
        var = var if var > 0 else 1e-12
        extent = float(np.max(np.ptp(pts, axis=0)))
        extent = extent if extent > 0 else 1.0
        d, _ = cKDTree(pts).query(pts, k=2)
        spacing = float(np.median(d[:, 1]))
        ell0 = self.length_scale if self.length_scale is not None else 0.1 * extent
        n0 = self.noise ** 2 if self.noise is not None else 1e-6 * var
        if not self.optimize:
            return ell0, var, n0, None
        sub = farthest_point_subset(pts, self.opt_points)
        r = cdist(pts[sub], pts[sub])
        y = vals[sub]
        concentrated = self.noise is None
        free = np.array([self.length_scale is None, not concentrated, concentrated])
        ell_b = (math.log(0.25 * spacing), math.log(20 * extent))
        # Third parameter: log g (noise / signal variance) when concentrated, else log sigma_n^2 (fixed).
        bounds_all = [ell_b, (math.log(1e-8 * var), math.log(1e4 * var)),
                      (math.log(1e-12), math.log(1.0)) if concentrated else (math.log(n0), math.log(n0))]
        bounds = [b for b, f in zip(bounds_all, free) if f]
        best = None
        for lf, nf in _STARTS[:self.restarts]:
            start = np.array([math.log(ell0 if self.length_scale is not None else lf * extent), math.log(var),
                              math.log(nf) if concentrated else math.log(n0)])
            start = np.clip(start, [b[0] for b in bounds_all], [b[1] for b in bounds_all])
            if not free.any():
                best = (float(self._nll(start[[1]], np.array([False, True, False]), start, r, y, False)[0]), start)
                break
            opt = minimize(self._nll, start[free], args=(free, start, r, y, concentrated), jac=True,
                           method="L-BFGS-B", bounds=bounds, options={"maxiter": 100})
            if np.isfinite(opt.fun) and opt.fun < 1e24 and (best is None or opt.fun < best[0]):
                full = start.copy()
                full[free] = opt.x
                best = (float(opt.fun), full)
        if best is None:
            raise ValueError("the Gaussian-process likelihood could not be evaluated at any starting point; "
                             "give length_scale= and noise=, or optimize=False")
        ell = math.exp(best[1][0])
        if concentrated:
            g = math.exp(best[1][2])
            s2 = self._profiled_signal(r, y, ell, g)
            n2 = g * s2
        else:
            s2, n2 = math.exp(best[1][1]), n0
        return float(ell), float(s2), float(n2), -best[0]

    # -- fit / predict --------------------------------------------------------

    def _fit_requirements(self) -> tuple[int, str]:
        return 3, "Gaussian-process regression"

    def _fit(self, pts: np.ndarray, vals: np.ndarray) -> None:
        """Estimate the hyper-parameters and condition the process on the data."""
        n_given = len(pts)
        if self.max_points is not None and len(pts) > self.max_points:
            keep = farthest_point_subset(pts, self.max_points)
            pts, vals = pts[keep], vals[keep]
        ell, s2, n2, lml = self._hyperparameters(pts, vals)
        self._condition(pts, vals, ell, s2, n2)
        self.result_ = {**residual_stats(self.predict(pts) - vals), "n_points": int(n_given),
                        "n_train": int(len(pts)), "log_marginal_likelihood": lml, "jitter": self._jitter}

    def _condition(self, pts: np.ndarray, vals: np.ndarray, ell: float, s2: float, n2: float,
                   jitters=(0.0, 1e-10, 1e-8, 1e-6, 1e-4)) -> None:
        n = len(pts)
        K = s2 * _correlation(self.kernel, cdist(pts, pts), ell)
        K[np.diag_indices(n)] += n2
        L = None
        for jitter in jitters:
            try:
                Kj = K.copy()
                Kj[np.diag_indices(n)] += jitter * s2
                L = cholesky(Kj, lower=True, check_finite=False)
                break
            except LinAlgError:
                continue
        if L is None:
            raise ValueError("the Gaussian-process covariance matrix is not positive definite even with jitter "
                             "1e-4 s^2 (coincident points with no noise?); give noise= a positive value")
        ones = np.ones(n)
        u = cho_solve((L, True), ones, check_finite=False)
        ay = cho_solve((L, True), vals, check_finite=False)
        mu = float(ones @ ay / (ones @ u))
        self._L = L
        self._alpha = ay - mu * u
        self._u = u
        self._one_kinv_one = float(ones @ u)
        self._jitter = float(jitter * s2)
        self._jitter_rel = float(jitter)
        self.length_scale_ = float(ell)
        self._s2 = float(s2)
        self._n2 = float(n2)
        self.signal_std_ = float(math.sqrt(s2))
        self.noise_std_ = float(math.sqrt(n2))
        self.mean_ = mu
        self.points_ = pts
        self.values_ = vals

    def _cross(self, p: np.ndarray) -> np.ndarray:
        return self._s2 * _correlation(self.kernel, cdist(p, self.points_), self.length_scale_)

    def _evaluate(self, pts: np.ndarray) -> np.ndarray:
        """Posterior mean [mm]."""
        out = np.empty(len(pts))
        for s in range(0, len(pts), _CHUNK):
            out[s:s + _CHUNK] = self.mean_ + self._cross(pts[s:s + _CHUNK]) @ self._alpha
        return out

    def predict_std(self, points, include_noise: bool = False) -> np.ndarray:
        """Posterior standard deviation of the deviation, (M,) [mm].

        Includes the uncertainty of the estimated mean (universal kriging);
        ``include_noise`` adds the measurement noise (the spread of a new reading).
        """
        self._check_fitted()
        return evaluate_finite(as_points(points), lambda p: self._std(p, include_noise))

    def _std(self, pts: np.ndarray, include_noise: bool) -> np.ndarray:
        """Posterior standard deviation [mm] at (K, 2) finite points [mm]."""
        out = np.empty(len(pts))
        s2 = self._s2
        for s in range(0, len(pts), _CHUNK):
            ks = self._cross(pts[s:s + _CHUNK])
            v = solve_triangular(self._L, ks.T, lower=True, check_finite=False)
            var = s2 - np.einsum("ij,ij->j", v, v)
            var += (1.0 - ks @ self._u) ** 2 / self._one_kinv_one
            if include_noise:
                var += self._n2
            out[s:s + _CHUNK] = np.sqrt(np.clip(var, 0.0, None))
        return out

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "kernel": self.kernel, "length_scale": self.length_scale, "noise": self.noise,
             "optimize": self.optimize, "max_points": self.max_points, "opt_points": self.opt_points,
             "restarts": self.restarts, "hyperparameters": None, "points": None, "values": None, "result": None}
        if self.is_fitted:
            d["hyperparameters"] = {"length_scale": self.length_scale_, "signal_std": self.signal_std_,
                                    "noise_std": self.noise_std_, "jitter": self._jitter,
                                    "signal_variance": self._s2, "noise_variance": self._n2,
                                    "jitter_relative": self._jitter_rel}
            d.update(points_fields(self.points_, self.values_))
            d["result"] = {k: (json_float(v) if isinstance(v, float) else v) for k, v in self.result_.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "GaussianProcessFitter":
        """Rebuild; a fitted one is conditioned again with its stored hyper-parameters."""
        where = check_scheme(d, cls.name, "Gaussian-process fitter")
        f = cls(kernel=d.get("kernel", "matern52"), length_scale=d.get("length_scale"), noise=d.get("noise"),
                optimize=d.get("optimize", True), max_points=d.get("max_points"),
                opt_points=d.get("opt_points", 400), restarts=d.get("restarts", 3))
        if d.get("points") is None:
            return f
        hp = require_field(d, "hyperparameters", where)
        try:
            pts = np.asarray(d["points"], dtype=float)
            vals = np.asarray(require_field(d, "values", where), dtype=float)
            ell, s, nz = (float(require_field(hp, k, f"{where}, field 'hyperparameters'"))
                          for k in ("length_scale", "signal_std", "noise_std"))
            jitter = float(hp.get("jitter", 0.0))
            s2 = float(hp.get("signal_variance", s * s))
            n2 = float(hp.get("noise_variance", nz * nz))
            jitter_rel = float(hp.get("jitter_relative", jitter / s2 if s2 else 0.0))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: stored data must be numbers: {exc}") from None
        if pts.ndim != 2 or pts.shape[1] != 2 or vals.shape != (len(pts),):
            raise ValueError(f"{where}: 'points' must be (n, 2) and 'values' (n,), got {pts.shape} and {vals.shape}")
        if not (ell > 0 and s > 0 and nz >= 0 and jitter >= 0 and all(map(math.isfinite, (ell, s, nz, jitter)))):
            raise ValueError(f"{where}: field 'hyperparameters' must hold positive finite numbers, got {hp!r}")
        # The same arithmetic as the fit, so the factorisation is identical.
        f._condition(pts, vals, ell, s2, n2, jitters=(jitter_rel,))
        f.result_ = dict(d.get("result") or {})
        return f
