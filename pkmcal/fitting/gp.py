"""Gaussian-process regression of a deviation component (universal kriging).

The deviation is modelled as f(x) = h(x)^T beta + g(x): a low-order polynomial
mean (constant, linear or quadratic in x-y; quadratic by default, since a
delta's z map is a bowl) plus a zero-mean Gaussian process g of covariance
s^2 k(|x - x'| / l) (Matérn 3/2, Matérn 5/2 or squared exponential), observed
with independent noise of variance sigma_n^2.

The hyper-parameters maximise the restricted (marginal) likelihood: the
likelihood of the data with the mean coefficients beta integrated out under a
flat prior (REML, Harville 1974). Plain maximum likelihood with beta profiled
out takes the residuals of the fitted mean for the process itself and so
underestimates its variance, by a factor (n - p) / n for p mean terms and more
for a small map; the restricted likelihood does not, and its beta is the
generalised least-squares estimate. The signal variance s^2 has a closed form
given the others (it is profiled out); the length scale l and the
noise-to-signal ratio sigma_n^2 / s^2 are found by a grid search (the likelihood
of a map often has two optima, a short length scale with little noise and a
long one with more) and then L-BFGS-B on their logarithms, bounded, with
analytic gradients, from the best grid point (``restarts``: the best few). With
``kernel="auto"`` (the default) every kernel family is fitted so and the one of
the highest restricted likelihood is kept (the families have the same number of
parameters, so the likelihoods compare directly).

The prediction is the posterior mean; :meth:`GaussianProcessFitter.predict_std`
gives the posterior standard deviation, including the uncertainty of the
estimated mean coefficients (the universal-kriging variance), and with
``include_noise=True`` the spread of a new reading.

Cost: the likelihood is maximised on a fixed random subset of at most
``opt_points`` points (all of a 10 mm grid's 509; the hyper-parameters describe
the field, not the grid, so a subset estimates them well), O(opt_points^3) per
evaluation; the final Cholesky factorisation uses all points (or
``max_points``), O(N^3). The mean at M points costs O(M N), the standard
deviation O(M N^2). benchmarks/bench_gp.py measures the fit of a 2053-point
map and the calibration of the standard deviation.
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

__all__ = ["GaussianProcessFitter", "GP_KERNELS", "GP_MEANS", "ROW_NOISE", "farthest_point_subset", "mean_basis",
           "probe_lines", "line_matrices"]

GP_KERNELS = ("matern32", "matern52", "rbf")
"""The covariance families; ``kernel="auto"`` chooses among them by the restricted likelihood."""
GP_MEANS = ("constant", "linear", "quadratic")
"""The polynomial means (degree 0, 1, 2 in x and y)."""
_MEAN_DEGREE = {"constant": 0, "linear": 1, "quadratic": 2}
_MEAN_TERMS = {0: 1, 1: 3, 2: 6}
_POINTS_PER_TERM = 4
"""A mean of p terms is fitted only to at least 4 p points (else the next lower degree): with fewer, the
restricted likelihood has too few degrees of freedom left to estimate the process (a 3 x 3 sub-grid
of a 5 x 5 firmware mesh would give a quadratic 6 of its 9)."""
_G_FLOOR = 1e-9
"""Least noise-to-signal variance ratio the likelihood maximisation tries."""
_CHUNK = 2048
_U_CAP = 580.0
"""Largest scaled distance the correlations evaluate (exp(-580) = 1e-252, a normal double)."""
_SQRT3 = math.sqrt(3.0)
_SQRT5 = math.sqrt(5.0)
# Starting points of the likelihood maximisation: (length scale / extent of the
# points, noise variance / signal variance).
_MAX_RESTARTS = 5
_GRID_ELL = 10
"""Length scales of the start search, log-spaced over the bounds."""
_GRID_G = (1e-8, 1e-6, 1e-4, 1e-3, 1e-2, 1e-1, 0.5)
"""Noise-to-signal variance ratios of the start search."""
_GRID_S2 = (0.1, 1.0, 10.0)
"""Signal variances of the start search (noise given), in units of the residual variance of the mean."""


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


def _likelihood_subset(n: int, k: int) -> np.ndarray:
    """Sorted indices of k of n points for the likelihood: a fixed pseudo-random choice, all when n <= k.

    Random, not farthest-point: a spread-out subset of a lattice has no pair at the lattice spacing, and
    the noise shows only at the shortest distances (on warped_frame's 5 mm z map a farthest-point subset
    gave a noise of 0.001 mm for a true 0.004 and 69 % of the errors within 2 sigma; a random one 0.0035 mm
    and 98 %).
    """
    if k >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(0).choice(n, size=k, replace=False))


def mean_basis(points: np.ndarray, degree: int, center, scale: float) -> np.ndarray:
    """The polynomial terms of the GP mean at the points: 1, u, v, u^2, u v, v^2 (up to ``degree``).

    Parameters
    ----------
    points : (M, 2) ndarray
        x-y positions [mm].
    degree : {0, 1, 2}
    center : (2,) array_like
        Centre of the coordinates u, v [mm].
    scale : float
        Their unit [mm]: u = (x - center_x) / scale, so the terms are of order 1 over the map.

    Returns
    -------
    (M, 1), (M, 3) or (M, 6) ndarray
        Dimensionless.

    Examples
    --------
    >>> mean_basis(np.array([[10.0, 20.0]]), 2, (0.0, 0.0), 10.0)
    array([[1., 1., 2., 1., 2., 4.]])
    """
    u = (points[:, 0] - center[0]) / scale
    v = (points[:, 1] - center[1]) / scale
    cols = [np.ones(len(points))]
    if degree >= 1:
        cols += [u, v]
    if degree >= 2:
        cols += [u * u, u * v, v * v]
    return np.column_stack(cols)


def _correlation(kernel: str, r: np.ndarray, ell: float, with_grad: bool = False):
    """Correlation k(r / ell) and (optionally) its derivative with respect to log ell.

    The scaled distance is capped where the correlation is below 1e-250: beyond, exp() gives subnormal
    numbers, which cost the floating-point unit a hundred times a normal one (the likelihood of a short
    length scale took 30 ms instead of 1 ms per 400 x 400 matrix).
    """
    if kernel == "matern52":
        u = np.minimum(r * (_SQRT5 / ell), _U_CAP)
        e = np.exp(-u)
        k = (1.0 + u + u * u / 3.0) * e
        if with_grad:
            return k, u * u * (1.0 + u) / 3.0 * e
        return k
    if kernel == "matern32":
        u = np.minimum(r * (_SQRT3 / ell), _U_CAP)
        e = np.exp(-u)
        k = (1.0 + u) * e
        if with_grad:
            return k, u * u * e
        return k
    q = np.minimum((r / ell) ** 2, 2.0 * _U_CAP)
    k = np.exp(-0.5 * q)
    if with_grad:
        return k, k * q
    return k


def _covariance(k: np.ndarray, full: np.ndarray, concentrated: bool, extra=()) -> np.ndarray:
    """C of :func:`_restricted_nll` from the correlation matrix k and the log-parameters (a new array).

    ``extra``: the (n, n) indicator matrices of the probe-line terms (:func:`line_matrices`); their
    log-parameters follow the first three in ``full`` (ratios to s^2 when ``concentrated``, else variances).
    """
    n = len(k)
    if concentrated:
        C = k.copy()
        C[np.diag_indices(n)] += math.exp(full[2])
    else:
        s2, n2 = math.exp(full[1]), math.exp(full[2])
        C = s2 * k
        C[np.diag_indices(n)] += n2 + 1e-10 * s2
    for i, B in enumerate(extra):
        C += math.exp(full[3 + i]) * B
    return C


def _nll_value(k: np.ndarray, full: np.ndarray, y: np.ndarray, H: np.ndarray, concentrated: bool,
               extra=()) -> float:
    """The value of :func:`_restricted_nll` from the correlation matrix k, by one Cholesky factorisation."""
    n, p = H.shape
    m = n - p
    try:
        L = cholesky(_covariance(k, full, concentrated, extra), lower=True, check_finite=False)
        Z = solve_triangular(L, np.column_stack([H, y]), lower=True, check_finite=False)
        LA = cholesky(Z[:, :p].T @ Z[:, :p], lower=True, check_finite=False)
    except LinAlgError:
        return 1e25
    c = solve_triangular(LA, Z[:, :p].T @ Z[:, p], lower=True, check_finite=False)
    quad = float(Z[:, p] @ Z[:, p] - c @ c)
    logdet = 2.0 * (np.log(np.diag(L)).sum() + np.log(np.diag(LA)).sum())
    if concentrated:
        nll = 0.5 * m * math.log(max(quad / m, 1e-300)) + 0.5 * logdet + 0.5 * m * (1 + math.log(2 * math.pi))
    else:
        nll = 0.5 * quad + 0.5 * logdet + 0.5 * m * math.log(2 * math.pi)
    return float(nll) if math.isfinite(nll) else 1e25


def _restricted_nll(theta: np.ndarray, free: np.ndarray, fixed: np.ndarray, kernel: str, r: np.ndarray,
                    y: np.ndarray, H: np.ndarray, concentrated: bool, with_grad: bool = True, extra=()):
    """Negative log restricted likelihood and its gradient in the free log-parameters.

    The mean coefficients are integrated out (flat prior): with C the
    covariance, P = C^-1 - C^-1 H (H^T C^-1 H)^-1 H^T C^-1 and m = n - p,
    -log L = (y^T P y + log|C| + log|H^T C^-1 H| + m log 2 pi) / 2 (without the
    constant log|H^T H| / 2). ``concentrated``: the parameters are
    (log l, log s^2, log g) with C = s^2 (R + g I), and s^2 is profiled out
    (its optimum is y^T P_R y / m for P of R + g I), which leaves a
    better-conditioned problem in (log l, log g); otherwise
    (log l, log s^2, log sigma_n^2) with C = s^2 R + sigma_n^2 I and sigma_n^2
    fixed by the caller. Returns 1e25 where C is not positive definite.
    ``with_grad=False``: the value alone, by one Cholesky factorisation (a
    quarter of the cost), for the search of starting points. ``extra``: the
    probe-line terms' matrices B_i, one more log-parameter each (after the
    three), C gaining t_i B_i (t_i a ratio to s^2 when ``concentrated``, else a
    variance [mm^2]).
    """
    full = fixed.copy()
    full[free] = theta
    ell = math.exp(full[0])
    if not with_grad:
        return _nll_value(_correlation(kernel, r, ell), full, y, H, concentrated, extra)
    k, dk = _correlation(kernel, r, ell, with_grad=True)
    n, p = H.shape
    m = n - p
    C = _covariance(k, full, concentrated, extra)
    if concentrated:
        g = math.exp(full[2])
    else:
        s2 = math.exp(full[1])
    try:
        L = cholesky(C, lower=True, check_finite=False)
        Cinv, info = lapack.dpotri(L, lower=1)
        if info != 0:
            raise LinAlgError(f"dpotri info {info}")
        # dpotri fills the lower triangle; the upper one is L's, zero.
        Cinv += Cinv.T
        Cinv[np.diag_indices(n)] *= 0.5
        CiH = Cinv @ H
        LA = cholesky(H.T @ CiH, lower=True, check_finite=False)
    except LinAlgError:
        return 1e25, np.zeros(len(theta))
    B = solve_triangular(LA, CiH.T, lower=True, check_finite=False)
    P = Cinv - B.T @ B
    alpha = P @ y
    quad = float(y @ alpha)
    logdet = 2.0 * (np.log(np.diag(L)).sum() + np.log(np.diag(LA)).sum())
    if concentrated:
        s2hat = max(quad / m, 1e-300)
        nll = 0.5 * m * math.log(s2hat) + 0.5 * logdet + 0.5 * m * (1 + math.log(2 * math.pi))
        W = P - np.outer(alpha, alpha) / s2hat
        grads = [0.5 * np.sum(W * dk), 0.0, 0.5 * g * np.trace(W)]
    else:
        nll = 0.5 * quad + 0.5 * logdet + 0.5 * m * math.log(2 * math.pi)
        W = P - np.outer(alpha, alpha)
        grads = [0.5 * s2 * np.sum(W * dk), 0.5 * s2 * np.sum(W * k), 0.0]
    grads = np.array(grads + [0.5 * math.exp(full[3 + i]) * np.sum(W * B) for i, B in enumerate(extra)])
    if not math.isfinite(nll):
        return 1e25, np.zeros(len(theta))
    return float(nll), grads[free]


def _profiled_signal(kernel: str, r: np.ndarray, y: np.ndarray, H: np.ndarray, ell: float, g: float,
                     extra=(), ratios=()) -> float:
    """s^2 at its optimum y^T P y / (n - p) for given l, g = sigma_n^2 / s^2 and line ratios (P of R + g I + t B)."""
    n, p = H.shape
    C = _correlation(kernel, r, ell)
    C[np.diag_indices(n)] += g
    for t, B in zip(ratios, extra):
        C += t * B
    L = cholesky(C, lower=True, check_finite=False)
    CiH = cho_solve((L, True), H, check_finite=False)
    Ciy = cho_solve((L, True), y, check_finite=False)
    beta = np.linalg.solve(H.T @ CiH, H.T @ Ciy)
    return float((y - H @ beta) @ (Ciy - CiH @ beta)) / (n - p)


ROW_NOISE = ("none", "rows", "rows+columns", "auto")
"""The noise models of :class:`GaussianProcessFitter` (``row_noise``): white only, plus a term per probe row
(a line of constant y), plus one per column (constant x) too; "auto" chooses among the first three."""
_LINE_TERMS = {"none": (), "rows": ("rows",), "rows+columns": ("rows", "columns")}
_LINE_AXIS = {"rows": 1, "columns": 0}
"""A row is a line of constant y (index along y), a column one of constant x."""
_LINE_TOL = 0.1
"""A point belongs to a probe line when it is within this fraction of the spacing of it."""
_LINE_START = (0.03, 0.3, 3.0)
"""Starting ratios of a line term's variance to the white noise's for its likelihood maximisation."""


def probe_lines(points: np.ndarray, lines=None) -> tuple[np.ndarray, dict]:
    """The probe row and column of each point of a lattice: its line indices, and the lines' layout.

    A firmware probes a bed mesh line by line (Klipper along x, one row of
    constant y after the other), so a reading shares what drifts
    between lines with the other readings of its row. This says which row and
    column each point is on.

    Parameters
    ----------
    points : (N, 2) ndarray
        x-y positions [mm]. Without ``lines``: on a lattice (node positions
        rounded to 0.01 mm, as firmware stores them, are tolerated).
    lines : dict, optional
        A layout from an earlier call (``{"step": (2,), "origin": (2,)}`` [mm]):
        the points are placed on it; a point farther than a tenth of the step
        from every line of an axis gets index -1 there (on no probed line).

    Returns
    -------
    indices : (N, 2) ndarray of int
        Column index (along x) and row index (along y) of each point.
    lines : dict
        ``step`` and ``origin`` [mm], (2,) each.

    Raises
    ------
    ValueError
        Without ``lines``: the points are not on a lattice (names the first point off it).

    Examples
    --------
    >>> ij, lines = probe_lines(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.01]]))
    >>> ij.tolist(), lines["step"].tolist()
    ([[0, 0], [1, 0], [0, 1]], [10.0, 10.01])
    """
    pts = np.asarray(points, dtype=float)
    if lines is None:
        step, origin = np.empty(2), pts.min(axis=0)
        for c in range(2):
            u = np.sort(pts[:, c])
            d = np.diff(u)
            # coordinates of one line differ by the firmware's rounding (0.01 mm), lines by the spacing
            big = d[d > 1e-3 * max(float(u[-1] - u[0]), 1e-300)]
            step[c] = float(big.min()) if big.size else 1.0
        f = (pts - origin) / step
        idx = np.rint(f)
        off = np.flatnonzero((np.abs(f - idx) > _LINE_TOL).any(axis=1))
        if off.size:
            i = int(off[0])
            raise ValueError(f"row_noise needs the points on a lattice (probed row by row), but point {i} at "
                             f"({pts[i, 0]:.4f}, {pts[i, 1]:.4f}) mm lies between the lines of spacing "
                             f"{step.tolist()} mm from ({origin[0]:.4f}, {origin[1]:.4f}); use row_noise='none'")
        return idx.astype(np.int64), {"step": step, "origin": origin}
    step = np.asarray(lines["step"], dtype=float)
    origin = np.asarray(lines["origin"], dtype=float)
    f = (pts - origin) / step
    idx = np.rint(f)
    idx[np.abs(f - idx) > _LINE_TOL] = -1
    idx[~np.isfinite(f)] = -1
    return idx.astype(np.int64), {"step": step, "origin": origin}


def line_matrices(indices: np.ndarray, terms, other: np.ndarray | None = None) -> list[np.ndarray]:
    """Indicator matrices of the probe-line terms: 1 where two points share the term's line, else 0.

    Parameters
    ----------
    indices : (N, 2) ndarray of int
        Line indices (:func:`probe_lines`; -1: on no line, sharing with nothing).
    terms : sequence of {"rows", "columns"}
    other : (M, 2) ndarray of int, optional
        A second set's indices: the (N, M) cross matrices instead of (N, N).

    Returns
    -------
    list of ndarray
        One float matrix per term.
    """
    other = indices if other is None else other
    out = []
    for t in terms:
        a, b = indices[:, _LINE_AXIS[t]], other[:, _LINE_AXIS[t]]
        out.append(((a[:, None] == b[None, :]) & (a[:, None] >= 0)).astype(float))
    return out


class GaussianProcessFitter(Fitter):
    """Gaussian-process regression with a polynomial mean (posterior mean and standard deviation).

    Parameters
    ----------
    kernel : {"auto", "matern32", "matern52", "rbf"}
        Covariance: Matérn with nu = 3/2 (once differentiable), nu = 5/2 (twice)
        or the squared exponential ("rbf", infinitely smooth). "auto" (the
        default) fits each and keeps the one of the highest restricted
        likelihood; without ``optimize`` it is "matern52".
    mean : {"quadratic", "linear", "constant"}
        Polynomial mean in x-y, its coefficients estimated with the process
        (generalised least squares). A degree is lowered while the points are
        fewer than 4 per term (``mean_degree_`` says which was used).
    length_scale : float or None
        Correlation length l [mm]; None: estimated (``optimize``) or one tenth
        of the extent of the points.
    noise : float or None
        Noise standard deviation sigma_n [mm]; None: estimated (``optimize``)
        or 1e-3 of the values' standard deviation.
    optimize : bool
        Maximise the restricted likelihood over the hyper-parameters not given.
        False: use the given or default ones, with s^2 = variance of the values.
    max_points : int or None
        Train on at most this many points (a farthest-point subset).
    opt_points : int
        Points used for the likelihood maximisation (a fixed random subset
        when there are more).
    restarts : int
        Local maximisations (1 to 5) per kernel, from the best points of the
        grid search; the best optimum is kept.
    row_noise : {"none", "rows", "rows+columns", "auto"}
        The noise model. "none" (the default): independent noise per reading.
        "rows": plus a term shared by the readings of one probe row (a line of
        constant y; a firmware probes a mesh row after row, so whatever drifts
        between rows offsets a whole row), of variance tau_r^2; "rows+columns":
        a term per column (constant x) too. Needs the points on a lattice
        (:func:`probe_lines`). The variances are estimated with the others by
        the restricted likelihood, each fitted row showing its own offset.
        "auto": "none", "rows" or "rows+columns", whichever has the highest
        restricted likelihood less one per extra variance (Akaike's criterion:
        the richer models contain the simpler ones, so their likelihood is never
        lower). The line terms are noise, not part of the fitted function:
        :meth:`predict` does not follow them, :meth:`predict_std` with
        ``include_noise`` adds them.

    Attributes
    ----------
    kernel_ : str
        The kernel used (the chosen one for "auto").
    length_scale_, signal_std_, noise_std_ : float
        Fitted hyper-parameters [mm].
    mean_ : float
        The mean at the centre of the points [mm] (the constant coefficient).
    mean_degree_ : int
        Degree of the polynomial mean used (0, 1 or 2).
    mean_coef_ : ndarray
        Its coefficients [mm], of :func:`mean_basis` at ``mean_center_`` and ``mean_scale_`` [mm].
    points_, values_ : ndarray
        Training data, (n, 2) [mm] and (n,) [mm].
    result_ : dict
        ``rms_residual``, ``max_residual`` of the posterior mean at the data
        [mm], ``n_points`` (given), ``n_train``, ``log_marginal_likelihood`` (the
        restricted one, of the optimisation subset, of the kernel kept),
        ``kernel_scores`` (that value for every kernel tried), ``jitter`` added
        to the diagonal [mm^2], ``row_noise`` (the noise model used) and
        ``row_noise_scores`` (restricted log likelihood of each model tried, of
        the kernel kept; "auto" compares them less one per line variance).
    row_noise_ : str
        The noise model used ("none", "rows" or "rows+columns").
    row_std_, column_std_ : float
        Standard deviation of the row and the column term [mm] (0 without it).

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

    def __init__(self, kernel: str = "auto", mean: str = "quadratic", length_scale: float | None = None,
                 noise: float | None = None, optimize: bool = True, max_points: int | None = None,
                 opt_points: int = 512, restarts: int = 1, row_noise: str = "none"):
        if kernel != "auto" and kernel not in GP_KERNELS:
            raise ValueError(f"unknown GP kernel {kernel!r}; known kernels: auto, {', '.join(GP_KERNELS)}")
        if mean not in GP_MEANS:
            raise ValueError(f"unknown GP mean {mean!r}; known means: {', '.join(GP_MEANS)}")
        if length_scale is not None and not (np.isfinite(length_scale) and length_scale > 0):
            raise ValueError(f"length_scale must be a positive number [mm] or None, got {length_scale!r}")
        if noise is not None and not (np.isfinite(noise) and noise > 0):
            raise ValueError(f"noise must be a positive standard deviation [mm] or None, got {noise!r}")
        for name, v, lo in (("max_points", max_points, 2), ("opt_points", opt_points, 10)):
            if v is not None and (isinstance(v, bool) or int(v) != v or v < lo):
                raise ValueError(f"{name} must be a whole number >= {lo}" + (" or None" if name == "max_points" else "")
                                 + f", got {v!r}")
        if isinstance(restarts, bool) or int(restarts) != restarts or not 1 <= restarts <= _MAX_RESTARTS:
            raise ValueError(f"restarts must be a whole number from 1 to {_MAX_RESTARTS}, got {restarts!r}")
        if row_noise not in ROW_NOISE:
            raise ValueError(f"unknown row_noise {row_noise!r}; choose one of {', '.join(ROW_NOISE)}")
        self.kernel = kernel
        self.mean = mean
        self.length_scale = None if length_scale is None else float(length_scale)
        self.noise = None if noise is None else float(noise)
        self.optimize = bool(optimize)
        self.max_points = None if max_points is None else int(max_points)
        self.opt_points = int(opt_points)
        self.restarts = int(restarts)
        self.row_noise = row_noise
        self.row_noise_: str | None = None
        self.row_std_: float | None = None
        self.column_std_: float | None = None
        self.kernel_: str | None = None
        self.length_scale_: float | None = None
        self.signal_std_: float | None = None
        self.noise_std_: float | None = None
        self.mean_: float | None = None
        self.mean_degree_: int | None = None
        self.mean_coef_: np.ndarray | None = None
        self.mean_center_: np.ndarray | None = None
        self.mean_scale_: float | None = None
        self.points_: np.ndarray | None = None
        self.values_: np.ndarray | None = None
        self.result_: dict | None = None
        self._L = None
        self._line_var: dict = {}
        self._lines = None
        self._lines_ij = None

    @property
    def is_fitted(self) -> bool:
        return self._L is not None

    def _repr_args(self) -> str:
        return f"kernel={self.kernel!r}, mean={self.mean!r}" + (
            f", row_noise={self.row_noise!r}" if self.row_noise != "none" else "")

    def _fitted_summary(self) -> str:
        lines = "".join(f", {t} {v:.3g} mm" for t, v in (("row", self.row_std_), ("column", self.column_std_)) if v)
        return (f"fitted, {self.kernel_}, mean degree {self.mean_degree_}, l={self.length_scale_:.4g} mm, "
                f"s={self.signal_std_:.3g} mm, noise={self.noise_std_:.3g} mm{lines}")

    # -- hyper-parameters -----------------------------------------------------

    def _degree(self, n: int) -> int:
        """The mean's degree for n points: the requested one, lowered while n < 4 terms."""
        d = _MEAN_DEGREE[self.mean]
        while d > 0 and n < _POINTS_PER_TERM * _MEAN_TERMS[d]:
            d -= 1
        return d

    def _search(self, kernel: str, r: np.ndarray, y: np.ndarray, H: np.ndarray, n0: float, var: float,
                extent: float, spacing: float):
        """Best (nll, full log-parameters) of one kernel, or None: a grid search, then L-BFGS-B from the best.

        The restricted likelihood of a map often has several optima (a short
        length scale with little noise against a long one with more), so a
        local search from one guess finds either; the grid's value-only
        evaluations (one Cholesky each) pick the basin, and L-BFGS-B, with
        gradients, runs from the ``restarts`` best grid points.
        """
        concentrated = self.noise is None
        free = np.array([self.length_scale is None, not concentrated, concentrated])
        bounds_all = self._bounds(var, n0, extent, spacing)
        bounds = [b for b, f in zip(bounds_all, free) if f]
        ell_grid = ([math.log(self.length_scale)] if self.length_scale is not None else
                    np.linspace(math.log(spacing), bounds_all[0][1], _GRID_ELL))
        second = [math.log(var * f) for f in _GRID_S2] if not concentrated else [math.log(var)]
        third = [math.log(g) for g in _GRID_G] if concentrated else [math.log(n0)]
        grid = []
        for a in ell_grid:
            k = _correlation(kernel, r, math.exp(a))      # once per length scale: the costly part
            for b in second:
                for c in third:
                    full = np.array([a, b, c])
                    grid.append((_nll_value(k, full, y, H, concentrated), full))
        grid.sort(key=lambda t: t[0])
        return self._refine(grid[:self.restarts], free, bounds, kernel, r, y, H, concentrated, ())

    def _bounds(self, var: float, n0: float, extent: float, spacing: float) -> list:
        """Bounds of the log-parameters (log l, log s^2, third) of :func:`_restricted_nll`."""
        concentrated = self.noise is None
        # The polynomial mean carries the trend across the map, so a correlation longer than twice its extent
        # means nothing more; and beyond it a smooth kernel's matrix is singular to working precision, where
        # the likelihood rewards a huge s^2 whose noise is the rounding (a 0.3 mm cubic fitted with s = 200 mm).
        ell_b = (math.log(0.25 * spacing), math.log(2.0 * extent))
        # Third parameter: log g (noise / signal variance) when concentrated, else log sigma_n^2 (fixed). Its
        # floor keeps R + g I factorable (condition number below n / G_FLOOR).
        return [ell_b, (math.log(1e-8 * var), math.log(1e4 * var)),
                (math.log(_G_FLOOR), math.log(1.0)) if concentrated else (math.log(n0), math.log(n0))]

    @staticmethod
    def _refine(starts, free, bounds, kernel, r, y, H, concentrated, extra):
        """L-BFGS-B from each (nll, full) start; the best (nll, full) found, or None."""
        best = None
        for value, start in starts:
            if value >= 1e24:
                break
            opt = minimize(_restricted_nll, start[free], args=(free, start, kernel, r, y, H, concentrated, True,
                                                               extra),
                           jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": 100})
            cand = (float(opt.fun), opt.x) if np.isfinite(opt.fun) and opt.fun <= value else (value, start[free])
            if cand[0] < 1e24 and (best is None or cand[0] < best[0]):
                full = start.copy()
                full[free] = cand[1]
                best = (cand[0], full)
        return best

    def _search_lines(self, kernel: str, white, r, y, H, extra, var: float, n0: float, extent: float,
                      spacing: float):
        """Best (nll, full) of one kernel with probe-line terms, from its white-noise optimum ``white``.

        Each line variance starts at a few ratios to the white noise's
        (:data:`_LINE_START`); the white optimum itself is a start too, with the
        line variances at their floor, so the richer model is never worse.
        """
        concentrated = self.noise is None
        k = len(extra)
        free = np.array([self.length_scale is None, not concentrated, concentrated] + [True] * k)
        base = self._bounds(var, n0, extent, spacing)
        bounds = [b for b, f in zip(base, free[:3]) if f]
        if concentrated:
            lo, hi, scale = math.log(_G_FLOOR), math.log(10.0), math.exp(white[1][2])
        else:
            lo, hi, scale = math.log(1e-8 * var), math.log(1e4 * var), n0
        bounds += [(lo, hi)] * k
        cor = _correlation(kernel, r, math.exp(white[1][0]))
        starts = []
        for f in (_G_FLOOR, *_LINE_START):
            t = min(max(math.log(max(f * scale, 1e-300)), lo), hi) if f != _G_FLOOR else lo
            full = np.concatenate([white[1], np.full(k, t)])
            starts.append((_nll_value(cor, full, y, H, concentrated, extra), full))
        starts.sort(key=lambda t: t[0])
        return self._refine(starts[:max(self.restarts, 2)], free, bounds, kernel, r, y, H, concentrated, extra)

    def _hyperparameters(self, pts: np.ndarray, vals: np.ndarray, degree: int, center, scale: float,
                         lines_ij: np.ndarray | None = None) -> dict:
        """The hyper-parameters: ``kernel``, ``ell`` [mm], ``s2``, ``n2`` [mm^2], ``lml`` (or None), ``scores``
        ({kernel: log likelihood}), ``row_noise`` (the model used), ``line_var`` ({term: variance [mm^2]}) and
        ``row_noise_scores`` ({model: log likelihood}, of the kernel kept)."""
        var = float(np.var(vals))
        var = var if var > 0 else 1e-12
        extent = float(np.max(np.ptp(pts, axis=0)))
        extent = extent if extent > 0 else 1.0
        d, _ = cKDTree(pts).query(pts, k=2)
        spacing = float(np.median(d[:, 1]))
        ell0 = self.length_scale if self.length_scale is not None else 0.1 * extent
        n0 = self.noise ** 2 if self.noise is not None else 1e-6 * var
        if not self.optimize:
            return {"kernel": (self.kernel if self.kernel != "auto" else "matern52"), "ell": ell0, "s2": var,
                    "n2": n0, "lml": None, "scores": {}, "row_noise": "none", "line_var": {},
                    "row_noise_scores": {}}
        sub = _likelihood_subset(len(pts), self.opt_points)
        r = cdist(pts[sub], pts[sub])
        y = vals[sub]
        H = mean_basis(pts[sub], degree, center, scale)
        # The subset's variance about its mean, not the values': a bowl would make the start s^2 far too large.
        resid = y - H @ np.linalg.lstsq(H, y, rcond=None)[0]
        var_r = max(float(np.mean(resid ** 2)), 1e-6 * var, 1e-300)
        kernels = GP_KERNELS if self.kernel == "auto" else (self.kernel,)
        models = (("none", "rows", "rows+columns") if self.row_noise == "auto" else
                  (self.row_noise,) if self.row_noise == "none" else ("none", self.row_noise))
        found = {}
        for kernel in kernels:
            best = self._search(kernel, r, y, H, n0, var_r, extent, spacing)
            if best is None:
                continue
            found[kernel] = {"none": best}
            for model in models[1:]:
                extra = line_matrices(lines_ij[sub], _LINE_TERMS[model])
                cand = self._search_lines(kernel, best, r, y, H, extra, var_r, n0, extent, spacing)
                if cand is not None:
                    found[kernel][model] = cand
        if not found:
            raise ValueError("the Gaussian-process likelihood could not be evaluated at any starting point; "
                             "give length_scale= and noise=, or optimize=False")

        def criterion(model, fit):
            # Akaike's penalty, one per line variance, where the models are compared ("auto"); a model asked for
            # by name is used as asked.
            return fit[0] + (len(_LINE_TERMS[model]) if self.row_noise == "auto" else 0.0)

        def choice(per_model):
            usable = {m: f for m, f in per_model.items() if m in models[-1:] or self.row_noise == "auto"}
            usable = usable or per_model
            return min(usable, key=lambda m: criterion(m, usable[m]))

        # the kernel family by the likelihood of each family's chosen noise model (same parameter count)
        kernel = min(found, key=lambda k: criterion(choice(found[k]), found[k][choice(found[k])]))
        model = choice(found[kernel])
        nll, theta = found[kernel][model]
        ell = math.exp(theta[0])
        extra = line_matrices(lines_ij[sub], _LINE_TERMS[model]) if model != "none" else []
        if self.noise is None:
            g = math.exp(theta[2])
            ratios = [math.exp(t) for t in theta[3:]]
            # Floored: data that the mean fits exactly (a flat map) leave no variance for the process.
            s2 = max(_profiled_signal(kernel, r, y, H, ell, g, extra, ratios), 1e-12 * var, 1e-20)
            n2 = g * s2
            line_var = {t: v * s2 for t, v in zip(_LINE_TERMS[model], ratios)}
        else:
            s2, n2 = math.exp(theta[1]), n0
            line_var = {t: math.exp(v) for t, v in zip(_LINE_TERMS[model], theta[3:])}
        return {"kernel": kernel, "ell": float(ell), "s2": float(s2), "n2": float(n2), "lml": -nll,
                "scores": {k: -v[choice(v)][0] for k, v in found.items()}, "row_noise": model,
                "line_var": {t: float(v) for t, v in line_var.items()},
                "row_noise_scores": {m: -f[0] for m, f in found[kernel].items()}}

    # -- fit / predict --------------------------------------------------------

    def _fit_requirements(self) -> tuple[int, str]:
        return 3, "Gaussian-process regression"

    def _fit(self, pts: np.ndarray, vals: np.ndarray) -> None:
        """Estimate the hyper-parameters and condition the process on the data."""
        n_given = len(pts)
        if self.max_points is not None and len(pts) > self.max_points:
            keep = farthest_point_subset(pts, self.max_points)
            pts, vals = pts[keep], vals[keep]
        degree = self._degree(len(pts))
        center = pts.mean(axis=0)
        scale = float(np.max(np.abs(pts - center))) or 1.0
        lines_ij, lines = probe_lines(pts) if self.row_noise != "none" else (None, None)
        hp = self._hyperparameters(pts, vals, degree, center, scale, lines_ij)
        self._condition(pts, vals, hp["kernel"], hp["ell"], hp["s2"], hp["n2"], degree, center, scale,
                        line_var=hp["line_var"], lines=lines)
        self.result_ = {**residual_stats(self.predict(pts) - vals), "n_points": int(n_given),
                        "n_train": int(len(pts)), "log_marginal_likelihood": hp["lml"], "kernel_scores": hp["scores"],
                        "jitter": self._jitter, "row_noise": hp["row_noise"],
                        "row_noise_scores": hp["row_noise_scores"]}

    def _condition(self, pts: np.ndarray, vals: np.ndarray, kernel: str, ell: float, s2: float, n2: float,
                   degree: int, center, scale: float, jitters=(0.0, 1e-10, 1e-8, 1e-6, 1e-4), line_var=None,
                   lines=None) -> None:
        n = len(pts)
        K = s2 * _correlation(kernel, cdist(pts, pts), ell)
        K[np.diag_indices(n)] += n2
        line_var = {t: v for t, v in (line_var or {}).items() if v > 0}
        if line_var:
            ij, lines = probe_lines(pts, lines)
            for v, B in zip(line_var.values(), line_matrices(ij, line_var)):
                K += v * B
            self._lines_ij = ij
        else:
            lines, self._lines_ij = None, None
        self._lines = lines
        self._line_var = line_var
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
        H = mean_basis(pts, degree, center, scale)
        KiH = cho_solve((L, True), H, check_finite=False)
        Kiy = cho_solve((L, True), vals, check_finite=False)
        try:
            LA = cholesky(H.T @ KiH, lower=True, check_finite=False)
        except LinAlgError:
            raise ValueError(f"the points do not determine a {('constant', 'linear', 'quadratic')[degree]} mean "
                             "(they lie on a line or a conic); choose mean='constant' or 'linear'") from None
        beta = cho_solve((LA, True), H.T @ Kiy, check_finite=False)
        self._L = L
        self._LA = LA
        self._KiH = KiH
        self._alpha = Kiy - KiH @ beta
        self._jitter = float(jitter * s2)
        self._jitter_rel = float(jitter)
        self.kernel_ = kernel
        self.length_scale_ = float(ell)
        self._s2 = float(s2)
        self._n2 = float(n2)
        self.signal_std_ = float(math.sqrt(s2))
        self.noise_std_ = float(math.sqrt(n2))
        self.row_noise_ = "+".join(line_var) or "none"
        self.row_std_ = float(math.sqrt(line_var.get("rows", 0.0)))
        self.column_std_ = float(math.sqrt(line_var.get("columns", 0.0)))
        self.mean_degree_ = int(degree)
        self.mean_coef_ = beta
        self.mean_center_ = np.asarray(center, dtype=float)
        self.mean_scale_ = float(scale)
        self.mean_ = float(beta[0])
        self.points_ = pts
        self.values_ = vals

    def _cross(self, p: np.ndarray) -> np.ndarray:
        return self._s2 * _correlation(self.kernel_, cdist(p, self.points_), self.length_scale_)

    def _basis(self, p: np.ndarray) -> np.ndarray:
        return mean_basis(p, self.mean_degree_, self.mean_center_, self.mean_scale_)

    def _evaluate(self, pts: np.ndarray) -> np.ndarray:
        """Posterior mean [mm]."""
        out = np.empty(len(pts))
        for s in range(0, len(pts), _CHUNK):
            p = pts[s:s + _CHUNK]
            out[s:s + _CHUNK] = self._basis(p) @ self.mean_coef_ + self._cross(p) @ self._alpha
        return out

    def predict_std(self, points, include_noise: bool = False, same_run: bool = True) -> np.ndarray:
        """Posterior standard deviation of the deviation, (M,) [mm].

        Includes the uncertainty of the estimated mean coefficients (universal
        kriging); ``include_noise`` adds the measurement noise (the spread of a
        new reading, to compare with a measured value rather than the true one).

        With a probe-line term (``row_noise_`` not "none"), a new reading also
        carries its row's (and column's) offset. ``same_run=True`` (the
        default): the reading is of the probing run the fit saw (a held-out
        node of the same mesh), so a point on a fitted row shares that row's
        offset with the fitted readings of the row, which the prediction partly
        carries too, and a point on a row the fit never saw has an offset of
        its own; ``same_run=False``: a reading of a new run, every offset its own.
        """
        self._check_fitted()
        return evaluate_finite(as_points(points), lambda p: self._std(p, include_noise, same_run))

    def _std(self, pts: np.ndarray, include_noise: bool, same_run: bool = True) -> np.ndarray:
        """Posterior standard deviation [mm] at (K, 2) finite points [mm]."""
        out = np.empty(len(pts))
        s2 = self._s2
        lines = include_noise and bool(self._line_var)
        for s in range(0, len(pts), _CHUNK):
            p = pts[s:s + _CHUNK]
            ks = self._cross(p)
            v = solve_triangular(self._L, ks.T, lower=True, check_finite=False)
            var = s2 - np.einsum("ij,ij->j", v, v)
            # The mean's share: (h - H^T K^-1 k)^T (H^T K^-1 H)^-1 (h - H^T K^-1 k).
            w = solve_triangular(self._LA, self._basis(p).T - self._KiH.T @ ks.T, lower=True, check_finite=False)
            var += np.einsum("ij,ij->j", w, w)
            if include_noise:
                var += self._n2
            if lines:
                var += sum(self._line_var.values())
                if same_run:
                    # The reading y* = f* + offsets + noise is scored against the prediction lambda^T y of f*;
                    # the offsets y* shares with fitted readings of its lines enter both: -2 lambda^T k_offsets,
                    # lambda^T k = k_f^T K^-1 k + w^T A^-1 H^T K^-1 k (the mean's weights).
                    ij, _ = probe_lines(p, self._lines)
                    ko = sum(v_ * B for v_, B in zip(self._line_var.values(),
                                                     line_matrices(ij, self._line_var, self._lines_ij)))
                    vo = solve_triangular(self._L, ko.T, lower=True, check_finite=False)
                    wo = solve_triangular(self._LA, self._KiH.T @ ko.T, lower=True, check_finite=False)
                    var -= 2.0 * (np.einsum("ij,ij->j", v, vo) + np.einsum("ij,ij->j", w, wo))
            out[s:s + _CHUNK] = np.sqrt(np.clip(var, 0.0, None))
        return out

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "kernel": self.kernel, "mean": self.mean, "length_scale": self.length_scale,
             "noise": self.noise, "optimize": self.optimize, "max_points": self.max_points,
             "opt_points": self.opt_points, "restarts": self.restarts, "row_noise": self.row_noise,
             "hyperparameters": None, "points": None,
             "values": None, "result": None}
        if self.is_fitted:
            d["hyperparameters"] = {"kernel": self.kernel_, "length_scale": self.length_scale_,
                                    "signal_std": self.signal_std_, "noise_std": self.noise_std_,
                                    "jitter": self._jitter, "signal_variance": self._s2,
                                    "noise_variance": self._n2, "jitter_relative": self._jitter_rel,
                                    "mean_degree": self.mean_degree_, "mean_center": self.mean_center_.tolist(),
                                    "mean_scale": self.mean_scale_, "line_variance": dict(self._line_var),
                                    "lines": ({k: v.tolist() for k, v in self._lines.items()}
                                              if self._lines is not None else None)}
            d.update(points_fields(self.points_, self.values_))
            d["result"] = {k: (json_float(v) if isinstance(v, float) else v) for k, v in self.result_.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "GaussianProcessFitter":
        """Rebuild; a fitted one is conditioned again with its stored hyper-parameters.

        A fitter stored before the polynomial mean and the kernel choice (no
        ``mean`` field) is rebuilt as it was: a constant mean and its kernel.
        """
        where = check_scheme(d, cls.name, "Gaussian-process fitter")
        legacy = "mean" not in d
        kernel = d.get("kernel", "matern52")
        try:
            f = cls(kernel=kernel, mean=d.get("mean", "constant"), length_scale=d.get("length_scale"),
                    noise=d.get("noise"), optimize=d.get("optimize", True), max_points=d.get("max_points"),
                    opt_points=d.get("opt_points", 400 if legacy else 512), restarts=d.get("restarts", 3 if legacy else 1),
                    row_noise=d.get("row_noise", "none"))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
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
            used = hp.get("kernel", kernel)
            degree = int(hp.get("mean_degree", 0))
            center = np.asarray(hp.get("mean_center", [0.0, 0.0]), dtype=float)
            scale = float(hp.get("mean_scale", 1.0))
            line_var = {str(k): float(v) for k, v in (hp.get("line_variance") or {}).items()}
            lines = hp.get("lines")
            lines = None if lines is None else {k: np.asarray(lines[k], dtype=float) for k in ("step", "origin")}
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(f"{where}: stored data must be numbers: {exc}") from None
        if pts.ndim != 2 or pts.shape[1] != 2 or vals.shape != (len(pts),):
            raise ValueError(f"{where}: 'points' must be (n, 2) and 'values' (n,), got {pts.shape} and {vals.shape}")
        if not (ell > 0 and s > 0 and nz >= 0 and jitter >= 0 and scale > 0 and center.shape == (2,)
                and all(map(math.isfinite, (ell, s, nz, jitter, scale, *center)))):
            raise ValueError(f"{where}: field 'hyperparameters' must hold positive finite numbers, got {hp!r}")
        if set(line_var) - set(_LINE_AXIS) or not all(math.isfinite(v) and v >= 0 for v in line_var.values()) or (
                line_var and (lines is None or lines["step"].shape != (2,) or lines["origin"].shape != (2,)
                              or not np.all(lines["step"] > 0))):
            raise ValueError(f"{where}: field 'hyperparameters' must give 'line_variance' as {{'rows'|'columns': "
                             f"variance >= 0 [mm^2]}} with 'lines' {{'step': [2 > 0], 'origin': [2]}} [mm], got "
                             f"{hp.get('line_variance')!r} and {hp.get('lines')!r}")
        if used not in GP_KERNELS or degree not in _MEAN_TERMS:
            raise ValueError(f"{where}: field 'hyperparameters' names kernel {used!r} and mean degree {degree!r}; "
                             f"known kernels: {', '.join(GP_KERNELS)}, degrees 0, 1, 2")
        # The same arithmetic as the fit, so the factorisation is identical.
        f._condition(pts, vals, used, ell, s2, n2, degree, center, scale, jitters=(jitter_rel,), line_var=line_var,
                     lines=lines)
        f.result_ = dict(d.get("result") or {})
        return f
