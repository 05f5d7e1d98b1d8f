"""Radial basis functions, with the smoothing chosen by generalised cross-validation.

The fitted function is

.. math:: f(\\mathbf x) = \\sum_j c_j\\, \\varphi(\\varepsilon \\lVert \\mathbf x - \\mathbf x_j \\rVert)
          + p(\\mathbf x),

with a low-degree polynomial p: the interpolant of
:class:`scipy.interpolate.RBFInterpolator` (same kernels, shape parameter and
polynomial), solved and evaluated here. With smoothing lambda the coefficients
solve (K + lambda I) c + P a = y, P^T c = 0: lambda = 0 interpolates, larger
values trade fidelity at the points for smoothness (the measured deviations
carry indicator and camera noise).

Choosing lambda (``smoothing="cv"``)
------------------------------------
Generalised cross-validation (Craven and Wahba) minimises
GCV(lambda) = N ||y - f_lambda(X)||^2 / tr(I - A_lambda)^2, a rotation-invariant
form of leave-one-out cross-validation. Both terms, and the fit itself, follow
from one decomposition: with Q = [Q1 Q2] from the QR factorisation P = Q1 R
(m Householder reflections applied to K from both sides, O(m N^2)) and
B = Q2^T K Q2 = Z T Z^T reduced to tridiagonal form (LAPACK ``dsytrd``,
4/3 N^3 flops once),

- the residual is y - f(X) = lambda c with ||c|| = ||(T + lambda I)^-1 Z^T Q2^T y||
  (a tridiagonal solve, O(N) per candidate);
- tr(I - A_lambda) = lambda * sum_j 1 / (t_j + lambda) over the eigenvalues t_j of T;
- the coefficients at the chosen lambda are c = Q2 Z (T + lambda I)^-1 Z^T Q2^T y
  and a = R^-1 Q1^T (y - K c), O(N^2).

Mirror symmetry
---------------
A measurement lattice clipped to a circle (:class:`pkmcal.workspace.CircularGrid`)
is symmetric under x -> -x and y -> -y about its centre. The kernel matrix then
commutes with both mirrors, and in a basis of even and odd combinations of
mirrored points (the four characters of the mirror group; every monomial of p
belongs to one of them) the whole system splits exactly into four independent
blocks of about N/4 points. Each block is reduced as above, which is 16 times
less work than one block of N; the GCV terms are sums over the blocks. The
symmetry is detected (points matching their mirror images to 1e-13 of the
extent) and used automatically; any other point set takes one block.

Cost (one core): for the paper's 5 mm grid (2053 points) about 0.09 s to fit
with the symmetry and 0.7 s without it (then LAPACK dsytrd is 0.6 s of it);
evaluating is a chunked kernel sum, about 0.07 s for 8161 points. The cost
grows as N^3 (memory N^2): for much larger grids use ``neighbors`` with a fixed
smoothing.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import RBFInterpolator
from scipy.linalg import blas, eigvalsh_tridiagonal, lapack, solve_banded, solve_triangular
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree

from pkmcal.fitting.base import (Fitter, check_scheme, json_float, points_fields, require_field, residual_stats,
                                 stored_points)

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

_CHUNK = 1 << 16
"""Elements of one kernel-evaluation buffer (0.5 MB, to stay in the cache)."""

_SYMMETRY_TOL = 1e-13
"""A point set is mirror-symmetric if every mirrored point is this close (relative to the extent) to a point."""

_RANK_TOL = 1e-10
"""The polynomial matrix counts as rank-deficient below this relative size of R's diagonal."""

_TINY = 1e-300

_SINGULAR = ("the RBF system is singular ({}); the points may be collinear or too few for the degree-{} "
             "polynomial, or smoothing=0 with a badly shaped kernel: use smoothing='cv' or a positive smoothing")


# -- kernels ------------------------------------------------------------------

def _phi(name: str, s: np.ndarray, tmp: np.ndarray) -> tuple[np.ndarray, float]:
    """SciPy's kernel of the squared scaled distances ``s``, up to a constant factor.

    ``s`` and ``tmp`` (same shape) are overwritten. Returns ``(values, factor)``:
    the kernel is ``factor * values``, and ``values`` is ``s`` or ``tmp``.
    """
    if name == "thin_plate_spline":
        # r^2 log r = s log(s) / 2, 0 at r = 0.
        np.maximum(s, _TINY, out=tmp)
        np.log(tmp, out=tmp)
        tmp *= s
        return tmp, 0.5
    if name == "cubic":
        np.sqrt(s, out=tmp)
        tmp *= s
        return tmp, 1.0
    if name == "quintic":
        np.sqrt(s, out=tmp)
        tmp *= s
        tmp *= s
        return tmp, -1.0
    if name == "multiquadric":
        s += 1.0
        np.sqrt(s, out=s)
        return s, -1.0
    np.negative(s, out=s)
    np.exp(s, out=s)
    return s, 1.0


def _sqdist(a: np.ndarray, bx: np.ndarray, by: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> None:
    """out[i, j] = |a_i - b_j|^2 for a (k, 2) and b given by its coordinate columns."""
    np.subtract(a[:, 0:1], bx, out=out)
    np.multiply(out, out, out=out)
    np.subtract(a[:, 1:2], by, out=tmp)
    np.multiply(tmp, tmp, out=tmp)
    out += tmp


def _kernel_rows(rows: np.ndarray, centres: np.ndarray, kernel: str) -> np.ndarray:
    """(len(rows), len(centres)) kernel matrix of already scaled points (C order)."""
    n = len(centres)
    out = np.empty((len(rows), n))
    bx, by = np.ascontiguousarray(centres[:, 0]), np.ascontiguousarray(centres[:, 1])
    ch = max(1, _CHUNK // max(n, 1))
    tmp = np.empty((min(ch, len(rows)), n))
    for i in range(0, len(rows), ch):
        j = min(i + ch, len(rows))
        s, t = out[i:j], tmp[:j - i]
        _sqdist(rows[i:j], bx, by, s, t)
        v, f = _phi(kernel, s, t)
        if v is s:
            if f != 1.0:
                s *= f
        else:
            np.multiply(v, f, out=s)
    return out


def _kernel_sum(x: np.ndarray, centres: np.ndarray, coef: np.ndarray, kernel: str) -> np.ndarray:
    """sum_j coef_j phi(|x_i - centre_j|) for already scaled points, (M,), in chunks."""
    n = len(centres)
    out = np.empty(len(x))
    bx, by = np.ascontiguousarray(centres[:, 0]), np.ascontiguousarray(centres[:, 1])
    ch = max(1, _CHUNK // max(n, 1))
    s_buf, t_buf = np.empty((min(ch, len(x)), n)), np.empty((min(ch, len(x)), n))
    factor = None
    for i in range(0, len(x), ch):
        j = min(i + ch, len(x))
        s, t = s_buf[:j - i], t_buf[:j - i]
        _sqdist(x[i:j], bx, by, s, t)
        v, factor = _phi(kernel, s, t)
        np.matmul(v, coef, out=out[i:j])
    if factor is not None and factor != 1.0:
        out *= factor
    return out


# -- polynomial -----------------------------------------------------------------

def _powers(degree: int) -> list[tuple[int, int]]:
    """Exponents (i, j) of the monomials u^i v^j of total degree <= degree, by total degree then i."""
    return [(i, k - i) for k in range(degree + 1) for i in range(k + 1)]


def _poly_frame(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-range of the points' bounding box (the polynomial's coordinates, as in SciPy)."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return (lo + hi) / 2, np.where(hi > lo, (hi - lo) / 2, 1.0)


def _monomials(pts: np.ndarray, degree: int, shift=None, scale=None) -> np.ndarray:
    """(N, m) monomials of total degree <= degree in centred, scaled coordinates."""
    if degree < 0:
        return np.zeros((len(pts), 0))
    if shift is None:
        shift, scale = _poly_frame(pts)
    u = (pts - shift) / scale
    return np.column_stack([u[:, 0] ** i * u[:, 1] ** j for i, j in _powers(degree)])


# -- symmetry -------------------------------------------------------------------

def _mirror_group(pts: np.ndarray) -> list[tuple[tuple[int, int], np.ndarray]]:
    """Mirror symmetries of the point set about its bounding-box centre.

    Returns the group's elements as ``(flips, image)``: ``flips`` (fx, fy) in
    {0, 1} says which coordinates are mirrored and ``image`` (N,) int maps point
    i to the point at its mirror position. The identity comes first.
    """
    n = len(pts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2
    tol = _SYMMETRY_TOL * float(np.max(hi - lo))
    group = [((0, 0), np.arange(n))]
    tree = None
    for axis in (0, 1):
        if not hi[axis] > lo[axis]:
            continue
        q = pts.copy()
        q[:, axis] = 2 * centre[axis] - q[:, axis]
        if tree is None:
            tree = cKDTree(pts)
        d, idx = tree.query(q, distance_upper_bound=2 * tol)
        if not (np.all(d <= tol) and np.array_equal(idx[idx], np.arange(n))):
            continue
        flip = (1, 0) if axis == 0 else (0, 1)
        group += [((f[0] ^ flip[0], f[1] ^ flip[1]), idx[img]) for f, img in group]
    return group


# -- the projected system ----------------------------------------------------------

class _Block:
    """One symmetry block of the RBF system, restricted to the polynomials' orthogonal complement."""

    def __init__(self, K, P, y, orbits, alpha, sign, columns, degree):
        """Reduce one block.

        ``K`` (n, n) symmetric, F-ordered, lower triangle used, overwritten;
        ``P`` (n, m) the block's polynomial terms; ``y`` (n,) its data. The
        block's basis vectors are ``alpha[o] * sum_g sign[g] e_(image_g(orbit o))``
        over the group elements g; ``columns`` are its monomials' indices.
        """
        n, m = P.shape
        self.orbits, self.alpha, self.sign, self.columns, self.m = orbits, alpha, sign, columns, m
        if m > n:
            raise ValueError(_SINGULAR.format("fewer independent points than polynomial terms", degree))
        if m:
            qr, tau, _, info = lapack.dgeqrf(P)
            if info != 0:
                raise np.linalg.LinAlgError(f"QR factorisation failed (LAPACK dgeqrf info {info})")
            r = np.triu(qr[:m])
            dr = np.abs(np.diag(r))
            if not dr.min() > _RANK_TOL * dr.max():
                raise ValueError(_SINGULAR.format("the polynomial terms are linearly dependent on these points",
                                                  degree))
            for j in range(m):
                t = tau[j]
                if t == 0:
                    continue
                v = np.zeros(n)
                v[j] = 1.0
                v[j + 1:] = qr[j + 1:, j]
                # H K H = K + w v^T + v w^T with w = -t K v + (t^2 v^T K v / 2) v.
                u = blas.dsymv(1.0, K, v, lower=1)
                w = -t * u + (0.5 * t * t * (v @ u)) * v
                K = blas.dsyr2(1.0, v, w, lower=1, a=K, overwrite_a=1)
            yq = _apply_q(qr, tau, y, trans="T")
            self.qr, self.tau, self.r = qr, tau, r
            self.b21 = np.array(K[m:, :m])
            self.z1 = yq[:m]
        else:
            yq = np.array(y, dtype=float)
        self.B = K[m:, m:]
        self.z2 = yq[m:]
        self.n2 = n - m
        self.trace = float(np.trace(self.B))
        self.tri = None

    def tridiagonalize(self) -> None:
        """B = Z T Z^T (LAPACK dsytrd, lower): the diagonals of T, its eigenvalues and Z^T z2."""
        n = self.n2
        if n == 0:
            self.d = self.e = self.w = self.t = np.zeros(0)
            return
        B = np.asfortranarray(self.B)
        if n == 1:
            self.d, self.e, self.w = B[0].copy(), np.zeros(0), self.z2.copy()
            self.t = self.d.copy()
            self.tri = (None, None)
            return
        lwork, info = lapack.dsytrd_lwork(n, lower=1)
        a, d, e, tau, info = lapack.dsytrd(B, lower=1, lwork=max(int(lwork), 1), overwrite_a=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"tridiagonal reduction failed (LAPACK dsytrd info {info})")
        # Z = H(1) ... H(n-1) is the Q of a QR factorisation stored in a[1:, :n-1] (as in LAPACK dormtr).
        zq = np.asfortranarray(a[1:, :n - 1])
        w = self.z2.copy()
        w[1:] = _apply_q(zq, tau, w[1:], trans="T")
        self.d, self.e, self.w = d, e, w
        self.t = eigvalsh_tridiagonal(d, e)
        self.tri = (zq, tau)
        self.B = None

    def finish(self, c2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Block coefficients (orbits) and polynomial coefficients from the reduced solution c2."""
        if not self.m:
            return c2, np.zeros(0)
        a = solve_triangular(self.r, self.z1 - self.b21.T @ c2, check_finite=False)
        c = _apply_q(self.qr, self.tau, np.concatenate([np.zeros(self.m), c2]), trans="N")
        return c, a

    def solve_direct(self, lam: float, degree: int) -> np.ndarray:
        """(B + lam I)^-1 z2 by a symmetric indefinite factorisation (LAPACK dsysv)."""
        n = self.n2
        if n == 0:
            return np.zeros(0)
        A = np.array(self.B, order="F")
        A.flat[::n + 1] += lam
        lwork = lapack.dsysv_lwork(n, lower=1)[0]
        _, _, x, info = lapack.dsysv(A, self.z2[:, None], lower=1, lwork=max(int(lwork), 1), overwrite_a=1)
        if info != 0 or not np.all(np.isfinite(x)):
            raise ValueError(_SINGULAR.format(f"LAPACK dsysv info {info}", degree))
        return x[:, 0]

    def solve_tridiagonal(self, c_t: np.ndarray) -> np.ndarray:
        """Z c_t: back from the tridiagonal basis."""
        zq, tau = self.tri
        if zq is None:
            return c_t
        c = c_t.copy()
        c[1:] = _apply_q(zq, tau, c[1:], trans="N")
        return c


def _apply_q(qr: np.ndarray, tau: np.ndarray, x: np.ndarray, trans: str) -> np.ndarray:
    """Q x (trans "N") or Q^T x ("T") for Q stored as Householder reflections (LAPACK dormqr)."""
    if len(tau) == 0:
        return np.array(x, dtype=float)
    cq, _, info = lapack.dormqr("L", trans, qr, tau, np.array(x, dtype=float)[:, None], 64, overwrite_c=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"applying Householder reflections failed (LAPACK dormqr info {info})")
    return cq[:, 0]


class _GCV:
    """The RBF system of one data set, split by symmetry, with GCV(lambda) from its tridiagonal form.

    Parameters
    ----------
    pts : (N, 2) ndarray
        Distinct points [mm].
    vals : (N,) ndarray
        Data [mm].
    kernel, epsilon, degree
        As for :class:`RBFFitter` (epsilon and degree resolved).
    symmetry : bool
        Use the mirror symmetries of the point set (exact; False: one block).
    tridiagonal : bool
        Reduce to tridiagonal form (needed for :meth:`score`); False keeps the
        reduced matrices for a direct solve at one smoothing.
    """

    def __init__(self, pts, vals, kernel, epsilon, degree, symmetry: bool = True, tridiagonal: bool = True):
        n = len(vals)
        self.n_data, self.degree = n, degree
        self.shift, self.pscale = _poly_frame(pts)
        P = _monomials(pts, degree, self.shift, self.pscale)
        powers = _powers(degree) if degree >= 0 else []
        group = _mirror_group(pts) if symmetry else [((0, 0), np.arange(n))]
        self.group_order = len(group)
        images = np.stack([img for _, img in group])
        reps = np.flatnonzero(images.min(axis=0) == np.arange(n))
        orb = images[:, reps]                                   # (G, n_orbits): the points of each orbit
        fixed = orb == reps                                      # which elements fix each orbit
        stab = fixed.sum(axis=0)
        flips = np.array([f for f, _ in group])                 # (G, 2)
        axes = [a for a in (0, 1) if flips[:, a].any()]
        xe = pts * epsilon
        rows = _kernel_rows(xe[reps], xe, kernel)              # (n_orbits, N)
        G = len(group)
        if G == 1:
            S = [rows]
        else:
            S = [rows[:, orb[k]] for k in range(G)]
        self.images, self.blocks = orb, []
        chars = [(0, 0)]
        for a in axes:
            chars = chars + [(c[0] | (a == 0), c[1] | (a == 1)) for c in chars]
        for ch in chars:
            sign = np.where((flips[:, 0] & ch[0]) ^ (flips[:, 1] & ch[1]), -1.0, 1.0)   # chi(g)
            include = np.all(~fixed | (sign[:, None] > 0), axis=0)
            idx = np.flatnonzero(include)
            cols = [k for k, (i, j) in enumerate(powers) if (i % 2 if 0 in axes else 0) == ch[0]
                    and (j % 2 if 1 in axes else 0) == ch[1]]
            if idx.size == 0:
                if cols:
                    raise ValueError(_SINGULAR.format("a polynomial term vanishes at every point", degree))
                continue
            # Basis vector of orbit o: alpha_o sum_g chi(g) e_(g p_o), alpha_o = 1 / sqrt(|G| |stabiliser|);
            # an orbit enters only if chi is 1 on its stabiliser. K commutes with the mirrors, so
            # K_chi[o, o'] = alpha_o alpha_o' |G| sum_k chi(k) K[p_o, k p_o']: the representatives' rows.
            alpha = 1.0 / np.sqrt(G * stab[idx])
            if G == 1:
                K = rows.T                                       # symmetric: the F-ordered view of itself
                Pb, yb = P[:, cols], vals
            else:
                M = S[0].copy()
                for k in range(1, G):
                    M += sign[k] * S[k]
                K = M[np.ix_(idx, idx)]
                K *= G * alpha[:, None] * alpha[None, :]
                K = K.T                                          # F order
                Pb = alpha[:, None] * np.einsum("g,gnm->nm", sign, P[orb[:, idx]][:, :, cols])
                yb = alpha * (sign @ vals[orb[:, idx]])
            self.blocks.append(_Block(K, np.asfortranarray(Pb), yb, idx, alpha, sign, cols, degree))
        total = sum(b.n2 for b in self.blocks)
        self.scale = float(sum(b.trace for b in self.blocks) / total) if total else 1.0
        self.d = None
        if tridiagonal:
            self._tridiagonalize()

    def _tridiagonalize(self) -> None:
        for b in self.blocks:
            b.tridiagonalize()
        # The blocks side by side are one tridiagonal matrix with zero couplings between them.
        parts = [b for b in self.blocks if b.n2]
        self.d = np.concatenate([b.d for b in parts]) if parts else np.zeros(0)
        self.w = np.concatenate([b.w for b in parts]) if parts else np.zeros(0)
        self.t = np.concatenate([b.t for b in parts]) if parts else np.zeros(0)
        e = []
        for k, b in enumerate(parts):
            e.append(b.e)
            if k < len(parts) - 1:
                e.append(np.zeros(1))
        self.e = np.concatenate(e) if e else np.zeros(0)

    def _tri_solve(self, lam: float) -> np.ndarray:
        n = len(self.d)
        ab = np.zeros((3, n))
        ab[0, 1:] = self.e
        ab[1] = self.d + lam
        ab[2, :-1] = self.e
        return solve_banded((1, 1), ab, self.w, check_finite=False)

    def score(self, lam: float) -> float:
        """GCV(lam) [mm^2]; inf where the shifted kernel matrix is not positive definite."""
        if len(self.d) == 0:
            return math.inf
        shifted = self.t + lam
        if np.min(np.abs(shifted)) <= 1e-300 or np.min(shifted) <= 0:
            return math.inf
        c = self._tri_solve(lam)
        tr = float(np.sum(1.0 / shifted))
        return float(self.n_data * (c @ c) / (tr * tr))

    def solve(self, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients (N,) of the kernels at the points and (m,) of the polynomial, at smoothing lam."""
        if self.d is not None:
            try:
                c_t = self._tri_solve(lam) if len(self.d) else np.zeros(0)
            except np.linalg.LinAlgError as exc:
                raise ValueError(_SINGULAR.format(exc, self.degree)) from None
            parts, k = [], 0
            for b in self.blocks:
                parts.append(b.solve_tridiagonal(c_t[k:k + b.n2]) if b.n2 else np.zeros(0))
                k += b.n2
        else:
            parts = [b.solve_direct(lam, self.degree) for b in self.blocks]
        coef = np.zeros(self.n_data)
        poly = np.zeros(len(_powers(self.degree)) if self.degree >= 0 else 0)
        for b, c2 in zip(self.blocks, parts):
            c, a = b.finish(c2)
            poly[b.columns] = a
            w = b.alpha * c
            for g in range(len(b.sign)):
                np.add.at(coef, self.images[g, b.orbits], b.sign[g] * w)
        if not (np.all(np.isfinite(coef)) and np.all(np.isfinite(poly))):
            raise ValueError(_SINGULAR.format("non-finite solution", self.degree))
        return coef, poly


# -- the fitter -------------------------------------------------------------------

class RBFFitter(Fitter):
    """Radial-basis-function interpolant or smoother of a deviation component.

    Fitting needs distinct points (average repeated measurements of a point
    first), at least one more than the polynomial has terms and at least 3.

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
    coefficients_ : ndarray or None
        (N,) kernel coefficients; None with ``neighbors``.
    polynomial_ : ndarray or None
        (m,) coefficients of the monomials u^i v^j (coordinates centred on and
        scaled by the points' bounding box), ordered by total degree then i.
    result_ : dict
        ``rms_residual``, ``max_residual`` at the data [mm], ``n_points``,
        ``smoothing``, ``epsilon``, ``symmetry_blocks`` (1, 2 or 4), and with
        "cv" ``cv_rms`` (the square root of the GCV score, an estimate of the
        prediction error at a left-out point [mm]) and ``cv_relative_smoothing``
        (smoothing / mean eigenvalue).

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
        self.coefficients_: np.ndarray | None = None
        self.polynomial_: np.ndarray | None = None
        self.result_: dict | None = None
        self._interp: RBFInterpolator | None = None
        self._frame = None

    @property
    def degree_(self) -> int:
        """Polynomial degree used."""
        return RBF_KERNELS[self.kernel][1] if self.degree is None else self.degree

    @property
    def is_fitted(self) -> bool:
        return self._interp is not None or self.coefficients_ is not None

    def _repr_args(self) -> str:
        return f"kernel={self.kernel!r}, smoothing={self.smoothing!r}"

    def _fitted_summary(self) -> str:
        return f"fitted, {len(self.points_)} points, smoothing {self.smoothing_:.3g}"

    def _fit_requirements(self) -> tuple[int, str]:
        d = self.degree_
        return max((d + 1) * (d + 2) // 2 + 1, 3), f"an RBF with a degree-{d} polynomial"

    def _fit(self, pts: np.ndarray, vals: np.ndarray) -> None:
        """Fit, choosing the smoothing by GCV if asked."""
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
        info, system, coef, poly = {}, None, None, None
        if self.smoothing == "cv":
            system = _GCV(pts, vals, self.kernel, eps, self.degree_)
            lam, info = self._choose_smoothing(system, eps)
        else:
            lam = self.smoothing
        if self.neighbors is None:
            if system is None:
                system = _GCV(pts, vals, self.kernel, eps, self.degree_, tridiagonal=False)
            coef, poly = system.solve(lam)
        self._build(pts, vals, lam, eps, coef, poly)
        if self.neighbors is None:
            # (K + lam I) c + P a = y: the fit at the points is y - lam c.
            resid = -lam * coef
        else:
            resid = self._interp(pts) - vals
        self.result_ = {**residual_stats(resid), "n_points": int(len(pts)),
                        "smoothing": float(lam), "epsilon": float(eps),
                        "symmetry_blocks": None if system is None else int(system.group_order), **info}

    def _choose_smoothing(self, gcv: _GCV, eps: float) -> tuple[float, dict]:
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

    def _build(self, pts, vals, lam, eps, coef=None, poly=None) -> None:
        """Set the fitted state; with ``neighbors`` build SciPy's local interpolant."""
        interp = None
        if self.neighbors is not None:
            try:
                interp = RBFInterpolator(pts, vals, neighbors=self.neighbors, smoothing=lam, kernel=self.kernel,
                                         epsilon=eps, degree=self.degree_)
            except np.linalg.LinAlgError as exc:
                raise ValueError(_SINGULAR.format(exc, self.degree_)) from None
            coef = poly = None
        self._interp = interp
        self.coefficients_, self.polynomial_ = coef, poly
        self.smoothing_ = float(lam)
        self.epsilon_ = float(eps)
        self.points_ = pts
        self.values_ = vals
        self._frame = _poly_frame(pts)
        self._centres = pts * eps

    def _evaluate(self, pts: np.ndarray) -> np.ndarray:
        if self._interp is not None:
            return self._interp(pts)
        out = _kernel_sum(pts * self.epsilon_, self._centres, self.coefficients_, self.kernel)
        if len(self.polynomial_):
            out += _monomials(pts, self.degree_, *self._frame) @ self.polynomial_
        return out

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "kernel": self.kernel, "smoothing": self.smoothing, "epsilon": self.epsilon,
             "degree": self.degree, "neighbors": self.neighbors,
             "candidates": None if self.candidates is None else [float(c) for c in self.candidates],
             "fitted_smoothing": None, "fitted_epsilon": None, "points": None, "values": None,
             "coefficients": None, "polynomial": None, "result": None}
        if self.is_fitted:
            d["fitted_smoothing"] = self.smoothing_
            d["fitted_epsilon"] = self.epsilon_
            d.update(points_fields(self.points_, self.values_))
            if self.coefficients_ is not None:
                d["coefficients"] = self.coefficients_.tolist()
                d["polynomial"] = self.polynomial_.tolist()
            d["result"] = {k: (json_float(v) if isinstance(v, float) else v) for k, v in self.result_.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RBFFitter":
        """Rebuild. A fitted one takes its stored coefficients (identical predictions); one saved without
        them (older files, or ``neighbors``) is refitted with its stored smoothing and epsilon."""
        where = check_scheme(d, cls.name, "RBF fitter")
        f = cls(kernel=d.get("kernel", "thin_plate_spline"), smoothing=d.get("smoothing", "cv"),
                epsilon=d.get("epsilon"), degree=d.get("degree"), neighbors=d.get("neighbors"),
                candidates=d.get("candidates"))
        if d.get("points") is None:
            return f
        pts, vals = stored_points(d, where)
        lam = require_field(d, "fitted_smoothing", where)
        eps = require_field(d, "fitted_epsilon", where)
        if not (isinstance(lam, (int, float)) and np.isfinite(lam) and lam >= 0):
            raise ValueError(f"{where}: field 'fitted_smoothing' must be a number >= 0, got {lam!r}")
        if not (isinstance(eps, (int, float)) and np.isfinite(eps) and eps > 0):
            raise ValueError(f"{where}: field 'fitted_epsilon' must be a positive number, got {eps!r}")
        coef, poly = d.get("coefficients"), d.get("polynomial")
        if f.neighbors is None and coef is not None:
            n_poly = len(_powers(f.degree_)) if f.degree_ >= 0 else 0
            try:
                coef = np.asarray(coef, dtype=float)
                poly = np.asarray(require_field(d, "polynomial", where), dtype=float)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{where}: fields 'coefficients' and 'polynomial' must be numeric arrays: "
                                 f"{exc}") from None
            if coef.shape != (len(pts),) or poly.shape != (n_poly,):
                raise ValueError(f"{where}: 'coefficients' must have one entry per point ({len(pts)}) and "
                                 f"'polynomial' {n_poly} for degree {f.degree_}, got {coef.shape} and {poly.shape}")
            if not (np.isfinite(coef).all() and np.isfinite(poly).all()):
                raise ValueError(f"{where}: 'coefficients' and 'polynomial' must be finite")
        elif f.neighbors is None:
            coef, poly = _GCV(pts, vals, f.kernel, float(eps), f.degree_, tridiagonal=False).solve(float(lam))
        f._build(pts, vals, float(lam), float(eps), coef, poly)
        f.result_ = dict(d.get("result") or {})
        return f
