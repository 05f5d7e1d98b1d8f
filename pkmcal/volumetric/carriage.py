"""The carriage-space volumetric scheme: each tower's errors as functions of its own carriage height.

On a linear delta the non-geometric errors live on the towers. Carriage k's joint, in the frame of
the controller's nominal geometry (foot :math:`B_k`, rail direction :math:`u_k`, the rail's radial
and tangential directions :math:`\\rho_k`, :math:`\\tau_k`), is

.. math:: C_k(q_k) = B_k + (s_k q_k + o_k + a_k(q_k))\\,u_k + r_k(q_k)\\,\\rho_k + t_k(q_k)\\,\\tau_k ,

with :math:`q = h(\\mathbf r^d)` the joint coordinates the controller sends for a command, ``a_k``
the axial error (belt scale, endstop, pulley eccentricity, rail profile), ``r_k``, ``t_k`` the rail's
position across (tower radius and angle, tilt, straightness), and rods of length
:math:`L_k + \\delta L_k`. The effector point is the lower intersection of the three spheres; the
two rods of a pair may differ by :math:`d_k`, which turns the effector by a small :math:`\\omega`
and moves a tool at offset ``o`` by :math:`\\omega \\times (o - c_e)`. A field common to all
heights, :math:`R(x, y)` (frame and table terms), is added at the TCP's x-y. Linearised,
:math:`N\\,\\delta p = \\varepsilon` with rows the unit rod directions :math:`n_k` and
:math:`\\varepsilon_k = n_k\\cdot\\delta C_k - \\delta L_k`: because :math:`n_k` changes across the x-y
plane at a fixed :math:`q_k`, the axial and the two lateral functions separate given maps on several
planes, and a plane covers some 170 mm of each carriage's height.

:func:`fit_carriage` fits it from :class:`~pkmcal.volumetric.base.PlaneMaps` (Gauss-Newton on the
exact kinematics, alternated with a 2-D fit of the residual); :class:`CarriageCompensation` is the
fitted physical-from-command map inverted directly: the common field taken off the target, each
tower's carriage solved from its own rod (:meth:`CarriageModel.carriages_for`), and the command the
controller's nominal forward kinematics of the carriages (:meth:`CarriageModel.command_for`).
docs/volumetric.md, "The carriage-space
scheme", gives the equations and the handling of each gauge freedom.

Frames: the machine frame (z up, z = 0 the datum plane). A map's physical position is its tool's
position less the tool's offset (the datum of each measurement takes the offset out), so a tool
offset acts only through the effector rotation.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
from numba import njit
from scipy.interpolate import BSpline
from scipy.sparse import csr_matrix

from pkmcal.common.checks import finite_vector, positive
from pkmcal.common.inversion import fixed_point_inverse
from pkmcal.compensation import CompensationFileError, Region
from pkmcal.fitting import fitter_from_dict, make_fitter
from pkmcal.fitting.registry import scheme as scheme_info
from pkmcal.kinematics import DeltaGeometry, UnreachableError, sphere_intersection
from pkmcal.volumetric.base import PlaneMaps, Volume, VolumetricCompensation, check_planes, register_volumetric

__all__ = ["CarriageModel", "CarriageCompensation", "CarriageFit", "fit_carriage", "tower_frames",
           "pulley_separation", "smoothing_scores", "SMOOTHING_CANDIDATES"]

_TOWERS = "ABC"
_DIRS = "xyz"
_Q_STEP = 0.2           # [mm] step of the joint-error lookup table (linear interpolation error ~1e-5 mm)
_Q_MARGIN = 150.0       # [mm] the table reaches this far beyond the fitted carriage range (extrapolation)
_R_STEP = 1.0           # [mm] step of the residual's lookup lattice (bilinear, error ~2e-4 mm on 22 mm bumps)
_R_MARGIN = 25.0        # [mm] the residual lattice reaches this far beyond the calibrated circle
_ITER_TOL = 1e-9        # [mm] step tolerance of the reference inverse by iteration (command_by_iteration)
_ITER_MAX = 50
_PAIR_PRIOR = 0.05      # [mm] prior size of a rod pair's length difference (matched rod sets: 0.01-0.05 mm)
_MIN_SEPARATION = 0.2   # pulley harmonics the planes separate less than this are not fitted
_CHUNK = 1 << 15        # points per block of the compensation (arrays that stay in cache)
SMOOTHING_CANDIDATES = (0.01, 0.03, 0.1, 0.3)
"""The ``smoothing`` values [mm] ``fit_carriage(smoothing="cv")`` chooses among by leaving each plane out."""
_PLANE_TERMS = ("z offset", "z slope x", "z slope y", "x shift", "y shift", "rotation")


def tower_frames(geometry: DeltaGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each tower's foot and rail frame in the nominal geometry.

    Parameters
    ----------
    geometry : DeltaGeometry

    Returns
    -------
    feet : (3, 3) ndarray
        Tower feet B_k [mm] (rows: towers A, B, C).
    u, rho, tau : (3, 3) ndarrays
        Unit rail direction, the rail's radial direction (outwards, square to u_k) and its tangential
        direction ``tau_k = u_k x rho_k`` (counter-clockwise seen from above).
    """
    th = np.radians(geometry.tower_angles)
    radial = np.stack([np.cos(th), np.sin(th), np.zeros(3)], axis=1)
    u = geometry.tower_directions
    rho = radial - (radial * u).sum(axis=1, keepdims=True) * u
    rho /= np.linalg.norm(rho, axis=1, keepdims=True)
    return geometry.tower_feet, u, rho, np.cross(u, rho)


def _knots(lo: float, hi: float, spacing: float) -> np.ndarray:
    """Clamped cubic knot vector on [lo, hi] with equal intervals no longer than ``spacing`` [mm]."""
    n = max(1, int(math.ceil((hi - lo) / spacing - 1e-9)))
    return np.concatenate([[lo] * 3, np.linspace(lo, hi, n + 1), [hi] * 3])


def _rotation(tau, n, b):
    """omega (N, 3) [rad] with ``omega . (tau_k x n_k) = b_k`` (n_k: (N, 3) unit rods, carriage to effector)."""
    a = [np.cross(tau[k], n[k]) for k in range(3)]
    c12, c20, c01 = np.cross(a[1], a[2]), np.cross(a[2], a[0]), np.cross(a[0], a[1])
    det = (a[0] * c12).sum(axis=1)
    return (b[0] * c12 + b[1] * c20 + b[2] * c01) / det[:, None], (c12, c20, c01, det)


def _bilinear(table, xy: np.ndarray) -> np.ndarray:
    """(N, m) values of a lattice table ``(x0, y0, nx, ny, nodes)`` (step ``_R_STEP``, ``nodes`` an
    (m, (nx + 1) * (ny + 1)) array of the node values, x-major) at (N, 2) points, bilinear; beyond the
    lattice the edge cells' values.

    A compiled loop (numba): 0.05 s of CPU for 10^6 points and 3 components against 0.16 s for the numpy
    version with one ``take`` per corner and component (same values to rounding; shared 2-core
    machine, 2026-12-21)."""
    x0, y0, nx, ny, nodes = table
    xy = np.ascontiguousarray(xy, dtype=float)
    return _bilinear_kernel(float(x0), float(y0), int(nx), int(ny), nodes, xy[:, 0].copy(), xy[:, 1].copy(),
                            1.0 / _R_STEP)


@njit(cache=True, nogil=True, inline="always")
def _cell(u, cells):
    """The cell of lattice coordinate u among ``cells`` and the fraction into it, clipped to [0, 1]:
    truncation toward zero within the lattice's range (an infinite coordinate: the edge cell on its side;
    NaN: cell 0, the value NaN)."""
    if u >= cells - 1:
        i = cells - 1
    elif u > 0.0:
        i = int(u)
    else:
        i = 0
    f = u - i
    return i, 0.0 if f < 0.0 else (1.0 if f > 1.0 else f)


@njit(cache=True, nogil=True)
def _bilinear_kernel(x0, y0, nx, ny, nodes, x, y, inv_step):
    n = len(x)
    m = nodes.shape[0]
    out = np.empty((n, m))
    row = ny + 1
    for p in range(n):
        i, fx = _cell((x[p] - x0) * inv_step, nx)
        j, fy = _cell((y[p] - y0) * inv_step, ny)
        idx = i * row + j
        for k in range(m):
            c00 = nodes[k, idx]
            c01 = nodes[k, idx + 1]
            c10 = nodes[k, idx + row]
            c11 = nodes[k, idx + row + 1]
            a = c00 + fy * (c01 - c00)
            b = c10 + fy * (c11 - c10)
            out[p, k] = a + fx * (b - a)
    return out


def _node_table(x0: float, y0: float, values: np.ndarray, components=(0, 1, 2)):
    """The lattice table of :func:`_bilinear` from (nx + 1, ny + 1, 3) node values [mm]."""
    nodes = np.ascontiguousarray(np.stack([values[:, :, k].ravel() for k in components]))
    return (float(x0), float(y0), values.shape[0] - 1, values.shape[1] - 1, nodes)


class CarriageModel:
    """The fitted physical-from-command map of the carriage-space scheme.

    Parameters
    ----------
    nominal : DeltaGeometry
        The controller's geometry (the commands' kinematics h).
    q_range : (3, 2) array_like
        Per tower, the carriage range (q_low, q_high) [mm] the spline covers; beyond it the
        spline parts continue as straight lines (value and slope at the end), the pulley terms
        as they are.
    knot_spacing : float
        Largest knot spacing of the cubic B-splines [mm].
    pulley_period : float
        The pulley's circumference [mm] (teeth x belt pitch: 40 for a 20-tooth GT2 pulley).
    harmonics : int
        Number of harmonics of the pulley period in the axial error (0: none).
    coefficients : (3, n) array_like
        Per tower: axial, radial and tangential spline coefficients [mm] (n_basis each), then the
        pulley terms ``(sin, cos)`` of each harmonic [mm].
    rod_length_error : (3,) floats
        delta L_k [mm].
    pair_difference : (3,) floats or None
        d_k [mm]: each pair's counter-clockwise rod less its clockwise one (None: no rotation).
    rod_spacing : (3,) floats
        w_k [mm], spacing of the rods of each pair.
    effector_center : (3,) floats
        The rotation's pivot relative to the reference TCP [mm].
    residual : dict
        ``{"x": Fitter or None, "y": ..., "z": ...}``: the field common to all heights [mm], a
        function of the reference TCP's x-y.
    region : Region
        Where the residual was fitted (its lookup lattice covers it with a margin).
    """

    def __init__(self, nominal: DeltaGeometry, q_range, knot_spacing: float, pulley_period: float, harmonics: int,
                 coefficients, rod_length_error=(0.0, 0.0, 0.0), pair_difference=None, rod_spacing=(50.0,) * 3,
                 effector_center=(0.0, 0.0, 0.0), residual: Mapping | None = None, region: Region | None = None):
        if not isinstance(nominal, DeltaGeometry):
            raise TypeError(f"nominal must be a DeltaGeometry, got {type(nominal).__name__}")
        self.nominal = nominal
        self.q_range = np.asarray(q_range, dtype=float).reshape(3, 2)
        if not (np.isfinite(self.q_range).all() and (self.q_range[:, 1] > self.q_range[:, 0]).all()):
            raise ValueError(f"q_range must be 3 rising pairs (q_low < q_high) [mm], got {self.q_range.tolist()}")
        self.knot_spacing = positive(knot_spacing, "knot_spacing", unit="mm")
        self.pulley_period = positive(pulley_period, "pulley_period", unit="mm")
        if isinstance(harmonics, bool) or int(harmonics) != harmonics or harmonics < 0:
            raise ValueError(f"harmonics must be a whole number >= 0, got {harmonics!r}")
        self.harmonics = int(harmonics)
        self.knots = [_knots(lo, hi, self.knot_spacing) for lo, hi in self.q_range]
        self.n_basis = [len(t) - 4 for t in self.knots]
        self.coefficients = [np.asarray(c, dtype=float).ravel() for c in coefficients]
        for k, c in enumerate(self.coefficients):
            if c.size != self.tower_size(k):
                raise ValueError(f"tower {_TOWERS[k]}: {c.size} coefficients, expected {self.tower_size(k)} "
                                 f"(3 x {self.n_basis[k]} spline coefficients and {2 * self.harmonics} pulley terms)")
        self.rod_length_error = finite_vector(rod_length_error, "rod_length_error", size=3, unit="mm")
        self.pair_difference = (None if pair_difference is None else
                                finite_vector(pair_difference, "pair_difference", size=3, unit="mm"))
        self.rod_spacing = finite_vector(rod_spacing, "rod_spacing", size=3, broadcast=True, unit="mm")
        for w in self.rod_spacing:
            positive(w, "rod_spacing", unit="mm")
        self.effector_center = np.asarray(finite_vector(effector_center, "effector_center", size=3, unit="mm"))
        self.residual = {d: (None if residual is None else residual.get(d)) for d in _DIRS}
        self.region = region
        self.feet, self.u, self.rho, self.tau = tower_frames(nominal)
        self._tables: dict = {}

    # ---------------------------------------------------------------- basis
    def tower_size(self, k: int) -> int:
        """Number of coefficients of tower k: 3 splines and the pulley terms."""
        return 3 * self.n_basis[k] + 2 * self.harmonics

    def spline_basis(self, k: int, q) -> np.ndarray:
        """(N, n_basis) cubic B-spline basis of tower k at carriages q [mm], continued beyond the fitted
        range as straight lines from its ends with the slope of the least-squares line through the
        function over the whole fitted range (its trend).

        Beyond the measured travel a tower's errors go on by their long-term trend (a belt's scale, a
        rail's tilt), not by the local slope of the last wiggle (a rail wave, the end of a bow): 20 mm
        above the top plane of the bench's three planes (0, 100, 200 mm; ground truth) the mean z error
        is 0.0043 mm with the trend against 0.0055 with the end slope on paper_like, 0.0071 against
        0.0092 on warped_frame and 0.0096 against 0.0094 on strong_bumps (oracle 0.0023-0.0025)."""
        t = self.knots[k]
        lo, hi = self.q_range[k]
        q = np.asarray(q, dtype=float)
        qc = np.clip(q, lo, hi)
        # The design matrix at the right end needs the end inside its last interval.
        qi = np.minimum(qc, np.nextafter(hi, lo))
        B = BSpline.design_matrix(qi, t, 3).toarray()
        out = q < lo
        over = q > hi
        if out.any() or over.any():
            slope = self._trend_slope(k)
            B[out] += (q[out] - lo)[:, None] * slope[None]
            B[over] += (q[over] - hi)[:, None] * slope[None]
        return B

    def _trend_slope(self, k: int) -> np.ndarray:
        """(n_basis,) the least-squares slope of each basis function over tower k's fitted range."""
        cache = self.__dict__.setdefault("_trend", {})
        if k not in cache:
            lo, hi = self.q_range[k]
            s = np.linspace(lo, np.nextafter(hi, lo), 400)
            Bs = BSpline.design_matrix(s, self.knots[k], 3).toarray()
            sc = s - s.mean()
            cache[k] = (sc[:, None] * (Bs - Bs.mean(axis=0))).sum(axis=0) / (sc ** 2).sum()
        return cache[k]

    def pulley_basis(self, q) -> np.ndarray:
        """(N, 2 harmonics) ``sin, cos`` of ``2 pi j q / P`` for j = 1..harmonics."""
        q = np.asarray(q, dtype=float)
        cols = []
        for j in range(1, self.harmonics + 1):
            w = 2 * np.pi * j * q / self.pulley_period
            cols += [np.sin(w), np.cos(w)]
        return np.column_stack(cols) if cols else np.zeros((len(q), 0))

    def tower_functions(self, k: int, q) -> dict:
        """Tower k's errors at carriages q [mm]: ``axial`` (spline part), ``pulley``, ``radial``,
        ``tangential``, each (N,) [mm]."""
        B = self.spline_basis(k, q)
        nb = self.n_basis[k]
        c = self.coefficients[k]
        return {"axial": B @ c[:nb], "radial": B @ c[nb:2 * nb], "tangential": B @ c[2 * nb:3 * nb],
                "pulley": self.pulley_basis(q) @ c[3 * nb:]}

    def joint_errors(self, carriages) -> np.ndarray:
        """delta C_k (N, 3 towers, 3) [mm] at (N, 3) joint coordinates [mm], exactly (no table)."""
        q = np.atleast_2d(np.asarray(carriages, dtype=float))
        out = np.empty((len(q), 3, 3))
        for k in range(3):
            f = self.tower_functions(k, q[:, k])
            out[:, k] = ((f["axial"] + f["pulley"])[:, None] * self.u[k] + f["radial"][:, None] * self.rho[k]
                         + f["tangential"][:, None] * self.tau[k])
        return out

    def eccentricity(self) -> list[dict]:
        """Per tower, the first pulley harmonic as ``amplitude`` [mm] and ``phase`` [deg] of
        ``amplitude sin(2 pi q / P + phase)``; empty without harmonics."""
        if not self.harmonics:
            return []
        out = []
        for k in range(3):
            s, c = self.coefficients[k][3 * self.n_basis[k]:3 * self.n_basis[k] + 2]
            out.append({"tower": _TOWERS[k], "amplitude": float(math.hypot(s, c)),
                        "phase": float(math.degrees(math.atan2(c, s)))})
        return out

    # -------------------------------------------------------------- forward
    def _tables_ready(self) -> dict:
        tb = self._tables
        if not tb:
            joint = []
            for k in range(3):
                lo, hi = self.q_range[k]
                q = np.arange(lo - _Q_MARGIN, hi + _Q_MARGIN + _Q_STEP, _Q_STEP)
                qq = np.zeros((len(q), 3))
                qq[:, k] = q
                v = self.joint_errors(qq)[:, k]
                # per cell the joint error (3) and its change across the cell (3), one contiguous row
                # each: ``take`` from them is faster than gathering (N, 6) rows at 10^6 points
                joint.append((float(q[0]), np.ascontiguousarray(np.hstack([v[:-1], np.diff(v, axis=0)]).T),
                              len(q) - 1))
            tb["joint"] = joint
            tb["residual"] = self._residual_table()
        return tb

    def _residual_table(self):
        if all(f is None for f in self.residual.values()) or self.region is None:
            return None
        (cx, cy), rad = self.region.center, self.region.radius + _R_MARGIN
        x = np.arange(cx - rad, cx + rad + _R_STEP, _R_STEP)
        y = np.arange(cy - rad, cy + rad + _R_STEP, _R_STEP)
        X, Y = np.meshgrid(x, y, indexing="ij")
        xy = np.column_stack([X.ravel(), Y.ravel()])
        v = np.zeros((len(xy), 3))
        for j, d in enumerate(_DIRS):
            if self.residual[d] is not None:
                v[:, j] = self.residual[d].predict(xy)
        return _node_table(x[0], y[0], v.reshape(len(x), len(y), 3))

    def residual_at(self, xy, *, exact: bool = False) -> np.ndarray:
        """The common field R (N, 3) [mm] at (N, 2) reference-TCP x-y [mm]: from the lookup lattice, or
        from the fitters themselves when ``exact``."""
        xy = np.asarray(xy, dtype=float)
        if exact:
            out = np.zeros((len(xy), 3))
            for j, d in enumerate(_DIRS):
                if self.residual[d] is not None:
                    out[:, j] = self.residual[d].predict(xy)
            return out
        table = self._tables_ready()["residual"]
        if table is None:
            return np.zeros((len(xy), 3))
        return _bilinear(table, xy)

    def _carriages(self, c: np.ndarray) -> np.ndarray:
        """The controller's h (N, 3) at (N, 3) commands [mm], per tower on (N,) arrays (faster than the
        (N, 3) form of :func:`pkmcal.kinematics.carriages_from_position` at 10^6 points)."""
        g = self.nominal
        s, o, L = np.asarray(g.carriage_scale), np.asarray(g.endstop_offset), np.asarray(g.rod_length)
        tool = np.asarray(g.tool_offset)
        x, y, z = c[:, 0] - tool[0], c[:, 1] - tool[1], c[:, 2] - tool[2]
        q = np.empty_like(c)
        for k in range(3):
            dx, dy, dz = x - self.feet[k, 0], y - self.feet[k, 1], z - self.feet[k, 2]
            ud = dx * self.u[k, 0] + dy * self.u[k, 1] + dz * self.u[k, 2]
            disc = ud * ud - (dx * dx + dy * dy + dz * dz) + L[k] ** 2
            if not (disc >= 0).all():
                bad = np.flatnonzero(~(disc >= 0))
                shown = ", ".join(f"#{i} {c[i].round(3).tolist()}" for i in bad[:5])
                raise UnreachableError(f"{bad.size} command(s) outside the reachable workspace: {shown}", bad)
            q[:, k] = (ud + np.sqrt(disc) - o[k]) / s[k]
        return q

    def _joints(self, q, exact: bool):
        """Carriage joints as component arrays ``P[k][j]`` (N,) [mm] at joint coordinates q (N, 3)."""
        s, o = np.asarray(self.nominal.carriage_scale), np.asarray(self.nominal.endstop_offset)
        if exact:
            err = self.joint_errors(q)
        P = []
        for k in range(3):
            travel = s[k] * q[:, k] + o[k]
            if exact:
                e = err[:, k].T
            else:
                q0, rows, n = self._tables_ready()["joint"][k]
                w = (q[:, k] - q0) * (1.0 / _Q_STEP)
                i = np.clip(w.astype(np.intp), 0, n - 1)
                f = w - i
                e = [rows[j].take(i) + f * rows[3 + j].take(i) for j in range(3)]
            P.append([self.feet[k, j] + travel * self.u[k, j] + e[j] for j in range(3)])
        return P

    def pose(self, commands, *, exact: bool = False):
        """Reference TCP, effector rotation and rod directions at (N, 3) commands [mm].

        Returns
        -------
        reference : (N, 3) ndarray
            The reference TCP [mm] (effector point plus the nominal tool offset), without the residual.
        omega : (N, 3) ndarray or None
            Effector rotation [rad], None without rod-pair differences.
        extra : dict
            ``joints`` (component arrays), ``q`` (N, 3) and ``effector`` (N, 3), for the fit's Jacobian.

        Raises
        ------
        UnreachableError
            Where the rods of the fitted machine cannot meet.
        """
        c = np.atleast_2d(np.asarray(commands, dtype=float))
        q = self._carriages(c)
        P = self._joints(q, exact)
        L = np.asarray(self.nominal.rod_length) + self.rod_length_error
        p, bad = sphere_intersection(P, L)
        if bad.any():
            idx = np.flatnonzero(bad)
            shown = ", ".join(f"#{i} {c[i].round(3).tolist()}" for i in idx[:5])
            raise UnreachableError(f"{idx.size} command(s) where the fitted machine's rods cannot meet: {shown}",
                                   idx)
        ref = p + np.asarray(self.nominal.tool_offset)
        omega = None
        if self.pair_difference is not None and np.any(self.pair_difference):
            n = [np.column_stack([p[:, j] - P[k][j] for j in range(3)]) / L[k] for k in range(3)]
            omega, _ = _rotation(self.tau, n, np.asarray(self.pair_difference) / np.asarray(self.rod_spacing))
        return ref, omega, {"joints": P, "q": q, "effector": p}

    def physical_from_command(self, commands, tool_offset=(0.0, 0.0, 0.0), *, exact: bool = False) -> np.ndarray:
        """Where a tool goes, less its offset: (N, 3) commands -> (N, 3) [mm].

        ``reference + omega x (offset - effector_center) + R(reference_xy)``. The joint errors and the
        residual come from lookup tables (errors below 1e-5 and 2e-4 mm) unless ``exact``.
        """
        ref, omega, _ = self.pose(commands, exact=exact)
        out = ref + self.residual_at(ref[:, :2], exact=exact)
        if omega is not None:
            out += np.cross(omega, np.asarray(tool_offset, dtype=float) - self.effector_center)
        return out

    # -------------------------------------------------------------- inverse
    def _field_inverse(self):
        """The common field at the fixed point of ``x + R(x) = s`` on the residual's lattice nodes s: the
        start of the inverse's field step (bilinear, as R's own table)."""
        tb = self._tables_ready()
        if "field_inverse" not in tb:
            table = tb["residual"]
            if table is None:
                tb["field_inverse"] = None
            else:
                x0, y0, nx, ny, _ = table
                x = x0 + np.arange(nx + 1) * _R_STEP
                y = y0 + np.arange(ny + 1) * _R_STEP
                X, Y = np.meshgrid(x, y, indexing="ij")
                s = np.column_stack([X.ravel(), Y.ravel()])
                r = self.residual_at(s)
                # a contraction by the field's gradient (a few 1e-2): 5 steps reach ~1e-7 mm
                for _ in range(5):
                    r = self.residual_at(s - r[:, :2])
                # x and y only: the inverse's field step uses the fixed point's x-y
                tb["field_inverse"] = _node_table(x0, y0, r.reshape(nx + 1, ny + 1, 3), components=(0, 1))
        return tb["field_inverse"]

    def _remove_field(self, t: np.ndarray) -> np.ndarray:
        """The reference TCP ``p`` with ``p + R(p_xy) = t`` at (N, 3) targets [mm]: the tabulated fixed
        point (bilinear, within ~2e-4 mm of it) and one step of the iteration, which leaves the field's
        gradient times that (~1e-5 mm)."""
        table = self._field_inverse()
        if table is None:
            return t.copy()
        r0 = _bilinear(table, t[:, :2])
        return t - self.residual_at(t[:, :2] - r0)

    def carriages_for(self, effector) -> np.ndarray:
        """The joint coordinates q (N, 3) [mm] that put the fitted machine's effector point at (N, 3)
        positions [mm]: per tower, ``|C_k(q_k) - p| = L_k + dL_k`` solved in q_k alone (a tower's errors
        depend on its own carriage): the closed form for the straight line through the tower's joint
        errors, then one Newton step with the joint-error table (within ~1e-5 mm).

        Raises
        ------
        UnreachableError
            Where a rod cannot reach the position.
        """
        p = np.atleast_2d(np.asarray(effector, dtype=float))
        s, o = np.asarray(self.nominal.carriage_scale), np.asarray(self.nominal.endstop_offset)
        L = np.asarray(self.nominal.rod_length) + self.rod_length_error
        tb = self._tables_ready()
        joint = tb["joint"]
        if "lines" not in tb:
            # per tower the straight line through the joint errors over the fitted range: C ~ B' + q v
            lines = []
            for k in range(3):
                lo, hi = self.q_range[k]
                qs = np.linspace(lo, hi, 50)
                qq = np.zeros((50, 3))
                qq[:, k] = qs
                e = self.joint_errors(qq)[:, k]
                A = np.column_stack([np.ones(50), qs])
                (e0, e1), *_ = np.linalg.lstsq(A, e, rcond=None)
                lines.append((self.feet[k] + o[k] * self.u[k] + e0, s[k] * self.u[k] + e1))
            tb["lines"] = lines
        lines = tb["lines"]
        q = np.empty_like(p)
        for k in range(3):
            B, u = self.feet[k], self.u[k]
            q0, rows, n = joint[k]
            # Start: the closed form with the joint error's straight line, C = B' + q v (a quadratic in
            # q); what is left is the errors' bends (hundredths of a mm), which two Newton steps take.
            Bl, v = lines[k]
            dx, dy, dz = p[:, 0] - Bl[0], p[:, 1] - Bl[1], p[:, 2] - Bl[2]
            vv = v @ v
            vd = (dx * v[0] + dy * v[1] + dz * v[2]) / vv
            disc = vd * vd - (dx * dx + dy * dy + dz * dz - L[k] ** 2) / vv
            if not (disc >= 0).all():
                bad = np.flatnonzero(~(disc >= 0))
                shown = ", ".join(f"#{i} {p[i].round(3).tolist()}" for i in bad[:5])
                raise UnreachableError(f"{bad.size} position(s) the fitted machine's rods cannot reach: {shown}", bad)
            qk = vd + np.sqrt(disc)
            # One Newton step on |C(q) - p|^2 = L^2 with the table's value and slope at the start. The
            # start is off by the bends (~0.05 mm), the step leaves that squared over the rod length
            # plus the bend times the change of the table's slope across it: ~1e-5 mm.
            w = (qk - q0) * (1.0 / _Q_STEP)
            i = np.clip(w.astype(np.intp), 0, n - 1)
            f = w - i
            travel = s[k] * qk + o[k]
            num = -L[k] ** 2
            den = 0.0
            for j in range(3):
                # D = C(q) - p and dC/dq (the rail's scale plus the table's slope in this cell)
                slope = rows[3 + j].take(i)
                D = B[j] + travel * u[j] + rows[j].take(i) + f * slope - p[:, j]
                num = num + D * D
                den = den + D * (s[k] * u[j] + slope * (1.0 / _Q_STEP))
            qk -= num / (2.0 * den)
            q[:, k] = qk
        return q

    def command_for(self, targets, tool_offset=(0.0, 0.0, 0.0)) -> np.ndarray:
        """The inverse of :meth:`physical_from_command` (tables, not ``exact``): (N, 3) targets of a tool
        (less its offset) -> (N, 3) commands [mm].

        The common field is taken off (:meth:`_remove_field`), the joint coordinates solved per tower
        (:meth:`carriages_for`), and the command is the controller's nominal forward kinematics of them
        (one trilateration). With an effector rotation the tool's lever turns with the pose: the
        rotation of the pose found is taken off the target and the pose solved once more (the
        rotation changes by ~3e-4 of itself per mm, which leaves ~1e-5 mm).
        """
        t = np.atleast_2d(np.asarray(targets, dtype=float))
        tool = np.asarray(self.nominal.tool_offset)
        rotate = self.pair_difference is not None and np.any(self.pair_difference)
        lever = np.asarray(tool_offset, dtype=float) - self.effector_center
        rounds = 2 if rotate and np.any(lever) else 1
        shift = np.zeros_like(t)
        L = np.asarray(self.nominal.rod_length) + self.rod_length_error
        for _ in range(rounds):
            p = self._remove_field(t - shift) - tool
            q = self.carriages_for(p)
            if rounds > 1:
                P = self._joints(q, False)
                n = [np.column_stack([p[:, j] - P[k][j] for j in range(3)]) / L[k] for k in range(3)]
                omega, _ = _rotation(self.tau, n, np.asarray(self.pair_difference) / np.asarray(self.rod_spacing))
                shift = np.cross(omega, lever)
        g = self.nominal
        s, o, Ln = np.asarray(g.carriage_scale), np.asarray(g.endstop_offset), np.asarray(g.rod_length)
        P = [[self.feet[k, j] + (s[k] * q[:, k] + o[k]) * self.u[k, j] for j in range(3)] for k in range(3)]
        c, bad = sphere_intersection(P, Ln)
        if bad.any():
            idx = np.flatnonzero(bad)
            shown = ", ".join(f"#{i} {t[i].round(3).tolist()}" for i in idx[:5])
            raise UnreachableError(f"{idx.size} target(s) whose carriages the controller's geometry cannot "
                                   f"reach: {shown}", idx)
        return c + tool

    # ---------------------------------------------------------- persistence
    def to_dict(self) -> dict:
        return {"nominal": self.nominal.to_dict(), "q_range": self.q_range.tolist(),
                "knot_spacing": self.knot_spacing, "pulley_period": self.pulley_period,
                "harmonics": self.harmonics,
                "towers": {t: c.tolist() for t, c in zip(_TOWERS, self.coefficients)},
                "rod_length_error": list(self.rod_length_error),
                "pair_difference": None if self.pair_difference is None else list(self.pair_difference),
                "rod_spacing": list(self.rod_spacing), "effector_center": self.effector_center.tolist(),
                "residual": {d: (None if f is None else f.to_dict()) for d, f in self.residual.items()}}

    @classmethod
    def from_dict(cls, d: dict, region: Region, source: str, where: str = "state.model") -> "CarriageModel":
        """Rebuild from :meth:`to_dict`; raise :class:`CompensationFileError` naming ``source`` and the field."""
        def err(msg, fld):
            return CompensationFileError(source, msg, f"{where}.{fld}")

        if not isinstance(d, dict):
            raise CompensationFileError(source, f"must be an object, got {type(d).__name__}", where)
        for key in ("nominal", "q_range", "knot_spacing", "pulley_period", "harmonics", "towers",
                    "rod_length_error", "rod_spacing", "effector_center", "residual"):
            if key not in d:
                raise err("missing field", key)
        try:
            nominal = DeltaGeometry(**d["nominal"])
        except (TypeError, ValueError) as exc:
            raise err(f"not a delta geometry: {exc}", "nominal") from None
        towers = d["towers"]
        if not isinstance(towers, dict) or set(towers) != set(_TOWERS):
            raise err("must be an object with the coefficients of towers 'A', 'B' and 'C'", "towers")
        residual = d["residual"]
        if not isinstance(residual, dict):
            raise err("must be an object with keys 'x', 'y', 'z'", "residual")
        fitters = {}
        for k in _DIRS:
            if residual.get(k) is None:
                fitters[k] = None
                continue
            try:
                fitters[k] = fitter_from_dict(residual[k])
            except (TypeError, ValueError, KeyError) as exc:
                raise err(str(exc), f"residual.{k}") from None
        try:
            coef = [np.asarray(towers[t], dtype=float) for t in _TOWERS]
        except (TypeError, ValueError):
            raise err("coefficients must be lists of numbers [mm]", "towers") from None
        for t, c in zip(_TOWERS, coef):
            if c.ndim != 1 or not np.isfinite(c).all():
                raise err("must be a list of finite numbers [mm]", f"towers.{t}")
        try:
            return cls(nominal, d["q_range"], d["knot_spacing"], d["pulley_period"], d["harmonics"], coef,
                       d["rod_length_error"], d.get("pair_difference"), d["rod_spacing"], d["effector_center"],
                       fitters, region)
        except (TypeError, ValueError) as exc:
            raise CompensationFileError(source, str(exc), where) from None


class CarriageFit:
    """What :func:`fit_carriage` found besides the model: residuals, parameters and their uncertainties.

    Attributes
    ----------
    rms : dict
        Per direction, the rms of observed minus fitted physical position over all planes [mm]
        (``rms_towers``: the same without the common residual field).
    per_plane : list of dict
        Per plane: height and the rms per direction [mm].
    iterations : int
        Gauss-Newton iterations made (over all alternations).
    rod_length_error, rod_length_error_std : (3,) lists
        delta L_k and its standard uncertainty [mm].
    pair_difference, pair_difference_std : (3,) lists or None
        d_k and its standard uncertainty [mm].
    eccentricity : list of dict
        Per tower the first pulley harmonic: amplitude and phase with their standard uncertainties
        (``amplitude_std`` [mm], ``phase_std`` [deg]).
    sigma : dict
        The noise level per direction the fit weighted by [mm].
    field_sigma_z, field_prior_z : float or None, str
        The prior size of the common z field at a grid point [mm] and where it came from: ``"free"``
        (None: the field takes all that is common to the planes), ``"given"`` or ``"ml"`` (estimated).
    plane_errors : list of dict
        Per plane above the lowest and term (``"z offset"`` [mm], ``"z slope x"``, ``"z slope y"`` [deg],
        ``"x shift"``, ``"y shift"`` [mm], ``"rotation"`` [deg]): the set-up error fitted (``value``, as
        the maps see it: observed minus machine) and its standard uncertainty (``std``); empty when not
        fitted.
    """

    def __init__(self, **fields):
        self.__dict__.update(fields)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@register_volumetric("carriage")
class CarriageCompensation(VolumetricCompensation):
    """The carriage-space volumetric compensation: the inverse of a fitted :class:`CarriageModel`.

    Parameters
    ----------
    model : CarriageModel
    volume : Volume
    planes : list of dict
        :meth:`PlaneMaps.describe` of the planes fitted.
    meta : dict, optional
    tools : mapping, optional
        Tool name -> offset from the reference TCP (3,) [mm] (the effector centre is the model's).
    tool : str or None
        The tool compensated: a name in ``tools``, or None for the reference TCP.
    fit : CarriageFit, optional
        The fit's figures (not stored in the file but as ``meta["fit"]``).

    Notes
    -----
    A command for a target t is :meth:`CarriageModel.command_for`: the reference TCP with
    ``p + R(p_xy) = t`` (a tabulated fixed point and one step), each carriage from its own rod
    (closed form for the straight line through the tower's joint errors, one Newton step), the
    command the nominal forward kinematics of the carriages; with a rotation, the pose is solved
    twice. It is within ~1e-5 mm of the fixed-point inverse of the fitted map
    (:meth:`command_by_iteration`).
    """

    def __init__(self, model: CarriageModel, volume: Volume, planes: Sequence[dict] = (), meta: dict | None = None,
                 *, tools: Mapping | None = None, tool: str | None = None, fit: CarriageFit | None = None):
        super().__init__(volume, planes, meta)
        if not isinstance(model, CarriageModel):
            raise TypeError(f"model must be a CarriageModel, got {type(model).__name__}")
        self.model = model
        self.tools = {str(k): tuple(finite_vector(v, f"tools.{k}", size=3, unit="mm")) for k, v in
                      (tools or {}).items()}
        if tool is not None and tool not in self.tools:
            raise ValueError(f"tool {tool!r} is not among the tools {sorted(self.tools) or '(none given)'}; "
                             "give one of them or None (the reference TCP)")
        self.tool = tool
        self.fit = fit

    @property
    def tool_offset(self) -> np.ndarray:
        """(3,) offset of the compensated tool from the reference TCP [mm]."""
        return np.asarray(self.tools[self.tool] if self.tool is not None else (0.0, 0.0, 0.0), dtype=float)

    def with_tool(self, tool: str | None) -> "CarriageCompensation":
        """The same fit, compensating another tool (a name in :attr:`tools`, or None: the reference TCP)."""
        return CarriageCompensation(self.model, self.volume, self.planes, self.meta, tools=self.tools, tool=tool,
                                    fit=self.fit)

    def physical_from_command(self, commands) -> np.ndarray:
        """The fitted map: (N, 3) commands -> (N, 3) physical positions of the tool (less its offset) [mm]."""
        c = np.atleast_2d(np.asarray(commands, dtype=float))
        out = np.empty_like(c)
        off = self.tool_offset
        for s in range(0, len(c), _CHUNK):
            out[s:s + _CHUNK] = self.model.physical_from_command(c[s:s + _CHUNK], off)
        return out

    # ---------------------------------------------------------- the inverse
    def deviation_inside(self, targets: np.ndarray) -> np.ndarray:
        t = np.asarray(targets, dtype=float)
        out = np.empty_like(t)
        off = self.tool_offset
        for s in range(0, len(t), _CHUNK):
            try:
                out[s:s + _CHUNK] = self.model.command_for(t[s:s + _CHUNK], off) - t[s:s + _CHUNK]
            except UnreachableError as exc:
                raise UnreachableError(str(exc).replace("#", "target #"), exc.indices + s) from None
        return out

    def command_by_iteration(self, targets) -> np.ndarray:
        """The same inverse by the fixed-point iteration ``c <- c + (t - F(c))`` on the fitted forward map
        (:func:`pkmcal.common.inversion.fixed_point_inverse`, steps to 1e-9 mm): a check of the direct
        inverse, some ten times slower. No volume check. (N, 3) targets -> (N, 3) commands [mm]."""
        t = np.atleast_2d(np.asarray(targets, dtype=float))
        off = self.tool_offset
        res = fixed_point_inverse(lambda c: self.model.physical_from_command(c, off), t, t,
                                  tol=_ITER_TOL, max_iter=_ITER_MAX)
        return res.x

    # ---------------------------------------------------------- persistence
    def state(self) -> dict:
        return {"model": self.model.to_dict(), "tools": {k: list(v) for k, v in self.tools.items()},
                "tool": self.tool}

    @classmethod
    def from_state(cls, state: dict, volume: Volume, planes: list, meta: dict, source: str) -> "CarriageCompensation":
        if "model" not in state:
            raise CompensationFileError(source, "missing field", "state.model")
        model = CarriageModel.from_dict(state["model"], volume.region, source)
        tools = state.get("tools") or {}
        if not isinstance(tools, dict):
            raise CompensationFileError(source, "must be an object: tool name -> offset [mm]", "state.tools")
        try:
            return cls(model, volume, planes, meta, tools=tools, tool=state.get("tool"))
        except (TypeError, ValueError) as exc:
            raise CompensationFileError(source, str(exc), "state.tools") from None


# =================================================================== the fit
def _unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(a, axis=0, return_inverse=True)`` for a float (N, m) array, by a lexicographic sort of
    its columns: the same rows in the same order, some ten times faster (``np.unique`` sorts the rows
    as opaque byte strings), which was a fifth of a fit."""
    order = np.lexsort(a.T[::-1])
    s = a[order]
    new = np.empty(len(a), dtype=bool)
    new[:1] = True
    new[1:] = (s[1:] != s[:-1]).any(axis=1)
    inverse = np.empty(len(a), dtype=np.intp)
    inverse[order] = np.cumsum(new) - 1
    return s[new], inverse


class _Data:
    """The observations of all planes: per row a command, a direction, an observed physical value."""

    def __init__(self, planes: list[PlaneMaps]):
        cmd, axis, obs, plane = [], [], [], []
        for i, p in enumerate(planes):
            for j, d in enumerate(_DIRS):
                m = getattr(p, d)
                if m is None:
                    continue
                ok = m.usable
                pts = np.asarray(m.points, dtype=float)[ok]
                cmd.append(pts)
                axis.append(np.full(len(pts), j))
                obs.append(pts[:, j] - np.asarray(m.deviation, dtype=float)[ok])
                plane.append(np.full(len(pts), i))
        self.commands = np.vstack(cmd)
        self.axis = np.concatenate(axis)
        self.observed = np.concatenate(obs)
        self.plane = np.concatenate(plane)
        # Unique commands (the x, y and z maps of a plane share their grid points).
        key = np.round(self.commands, 6)
        self.unique, self.index = _unique_rows(key)
        self.index = self.index.ravel()
        # Groups: one direction at one x-y grid point, over the planes. The common field is free at
        # each grid point, so only the differences within a group tell the towers anything.
        gkey = np.column_stack([self.axis, key[:, :2]])
        _, self.group = _unique_rows(gkey)
        self.group = self.group.ravel()
        ng = int(self.group.max()) + 1
        self.group_size = np.bincount(self.group, minlength=ng)
        n = len(self.observed)
        self.averaging = csr_matrix((1.0 / self.group_size[self.group], (self.group, np.arange(n))), shape=(ng, n))

    def project(self, a: np.ndarray) -> np.ndarray:
        """``a`` (n_obs,) or (n_obs, m) less its mean over each group: what no common field can hold."""
        return a - (self.averaging @ a)[self.group]

    @property
    def shared(self) -> float:
        """Fraction of the observations whose grid point is measured on two or more planes."""
        return float(np.mean(self.group_size[self.group] >= 2))


def _tools_of(tools, name, role):
    if name is None:
        return np.zeros(3)
    if tools is None or name not in tools:
        return np.zeros(3)
    return np.asarray(finite_vector(tools[name], f"tools.{name}", size=3, unit="mm", hint=f"{role} offset"))


def fit_carriage(planes: Sequence[PlaneMaps], nominal: DeltaGeometry, *, knot_spacing: float = 40.0,
                 pulley_period: float = 40.0, harmonics: int = 2, residual: str | None = "bicubic",
                 tools: Mapping | None = None, effector_center=None, rod_spacing=50.0, rotation: bool | None = None,
                 xy_tool: str = "laser", z_tool: str = "indicator", tool: str | None = None,
                 smoothing: float | str = 0.03, frame_scale: float = 2.0, alternations: int = 3, iterations: int = 1,
                 plane_errors: bool = True, plane_height_sigma: float = 0.003, plane_tilt_sigma: float = 0.002,
                 plane_shift_sigma: float = 0.005, plane_rotation_sigma: float = 0.003,
                 z_range: tuple[float, float] | None = None, meta: dict | None = None,
                 field_sigma_z: float | None = None) -> CarriageCompensation:
    """Fit the carriage-space compensation to error maps on two or more planes.

    Parameters
    ----------
    planes : sequence of PlaneMaps
        Two or more planes (:func:`~pkmcal.volumetric.base.check_planes`); each map's points are the
        commanded grid points, its deviations command minus physical (physical = commanded - deviation).
        Every direction must have a map on at least one plane; x-y maps are of the ``xy_tool``, z maps
        of the ``z_tool``.
    nominal : DeltaGeometry
        The controller's geometry (from the firmware's configuration).
    knot_spacing : float
        Largest knot spacing of each tower's cubic B-splines in q [mm]. The default, the pulley period,
        leaves the period to the pulley terms: a spline this coarse cannot follow it.
    pulley_period : float
        The pulley's circumference [mm]: teeth x belt pitch (40 = 20 teeth x 2 mm GT2).
    harmonics : int
        Harmonics of the pulley period in each axial error (2: the period and its half; 0: none).
    residual : str or None
        2-D scheme (:func:`pkmcal.fitting.make_fitter`) of the field common to all heights, fitted to
        the residual averaged over the planes; None: no such field.
    tools : mapping, optional
        Tool name -> offset from the reference TCP (3,) [mm], e.g. ``{"laser": ..., "indicator": ...,
        "work": ...}``, optionally with ``"effector_center"``. None: every tool at the reference TCP.
    effector_center : (3,) floats, optional
        The effector rotation's pivot relative to the reference TCP [mm] (default
        ``tools["effector_center"]``, else minus the nominal tool offset: the effector point).
    rod_spacing : float or (3,) floats
        Spacing of the two rods of each pair [mm] (for the rotation).
    rotation : bool, optional
        Fit the rod-pair differences d_k (the effector rotation). Default: when some map's tool is off
        the pivot (otherwise the rotation moves no measured point and cannot be seen).
    xy_tool, z_tool : str
        The tools the x-y and the z maps were measured with (names in ``tools``; absent: the
        reference TCP).
    tool : str or None
        The tool the compensation is for (a name in ``tools``; None: ``"work"`` if given, else the
        reference TCP). :meth:`CarriageCompensation.with_tool` changes it.
    smoothing : float
        Prior standard deviation of the splines' second differences of coefficients [mm]: how rough
        a tower's errors may be from one knot to the next where the data say little. The default is
        the size of the rail errors real towers have, at 40 mm knots: a 0.05 mm bow over a 500 mm rail
        gives 0.003 mm, a rail profile of 0.01 mm rms in waves of 150 mm and longer up to 0.03 mm.
        ``"cv"`` (three planes or more): chosen among :data:`SMOOTHING_CANDIDATES` by leaving each
        plane out in turn, fitting the others and scoring the plane left out (its residuals, less its
        own set-up terms, over the noise of each direction); the scores are in ``fit.smoothing_cv``.
        It costs a fit per plane and candidate (13 fits, some 2-4 s for three 513-point planes).
    frame_scale : float
        Prior size of the common field [mm]. What is the same on every plane at a grid point can be
        the towers' or the frame's; the towers take it where it costs their smoothness little (an
        endstop, a rod length, a radius), the common field the rest (bumps, waves, the table).
    alternations : int
        Tower fits alternated with fits of the common field.
    iterations : int
        Gauss-Newton iterations per tower fit (each fit starts where the last one stopped: more change
        the result less than the alternations do).
    plane_errors : bool
        Fit each plane's set-up errors beside the machine (every plane but the lowest, whose datum touch
        and board datum define z = 0 and the x-y frame): its height error and tilt (z maps), its
        re-placement shift and turn (x-y maps), each with the prior of the set-up's tolerance below. A
        plate's height is known to a few micrometres, which is as large as what the towers leave between
        planes; the towers cannot mimic an error of one plane alone (the planes' carriage bands overlap),
        so the data tell them apart (docs/volumetric.md, "The carriage-space scheme").
    plane_height_sigma : float
        Standard uncertainty of a plane's height at the grid centre [mm] (gauge blocks, temperature,
        micrometer: about 0.002-0.003 mm for a plate on grade-0 stacks).
    plane_tilt_sigma : float
        Standard uncertainty of a plane's tilt, per axis [deg] (the plate's wedge and the stacks'
        contacts: about 0.002 deg).
    plane_shift_sigma : float
        Re-placement repeatability of the board against the stops, per axis [mm].
    plane_rotation_sigma : float
        Re-placement repeatability of the board's turn [deg].
    z_range : (lo, hi), optional
        The machine's z range [mm]: planes outside it are refused.
    meta : dict, optional
    field_sigma_z : float, "ml" or None
        Prior size of the common z field at each grid point [mm]. None (the default): the field is
        free and alternated with the tower fits, so it takes everything that is the same on every
        plane at a grid point. That includes a rail wave whose period divides the plane spacing
        (paper_like's tower B has one of 100.2 mm: with planes 100 mm apart it looks the same on each),
        which is then wrong half-way between the planes. Given a size, the field is fitted with the
        towers as one least-squares problem with that prior, and what the planes cannot tell apart is
        shared between the field and the towers in proportion to their priors. ``"ml"``: the size
        estimated from the data (type-II maximum likelihood by EM, one update per Gauss-Newton step;
        the value in ``fit.field_sigma_z``). It helps where the z field is small beside the towers'
        errors (benchmarks/bench_volumetric.py, paper_like with three planes: the worst mean z over
        0-200 mm 0.0059 -> 0.0036 mm) and costs where the z field is large (strong_bumps, 0.03 mm
        bumps: 0.0078 -> 0.0080 mm; warped_frame: y at the top plane 0.013 -> 0.019 mm);
        with two planes it is worse (the pulley harmonics both planes see alike are the field's), so
        ``fit_volumetric``'s ``"carriage-ml"`` needs three planes or more. docs/volumetric.md,
        "The common z field's prior", gives the figures.

    Returns
    -------
    CarriageCompensation
        Its ``fit`` (a :class:`CarriageFit`) holds the residuals and the parameters' uncertainties.

    Raises
    ------
    ValueError
        Fewer than 2 planes, planes at one height or outside ``z_range``, a direction without any map,
        a tool name not in ``tools``, too few points for the unknowns.
    """
    planes = check_planes(planes, minimum=2, directions="", z_range=z_range)
    for d in _DIRS:
        if all(getattr(p, d) is None for p in planes):
            raise ValueError(f"no plane has a {d} map; the carriage-space scheme needs x, y and z maps "
                             f"(x-y from the camera-laser scan, z from the indicator) on at least one plane")
    if not isinstance(nominal, DeltaGeometry):
        raise TypeError(f"nominal must be a DeltaGeometry (the controller's geometry), got {type(nominal).__name__}")
    for name in ("alternations", "iterations"):
        v = locals()[name]
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} must be a whole number >= 1, got {v!r}")
    if isinstance(smoothing, str):
        if smoothing != "cv":
            raise ValueError(f"smoothing must be a positive number [mm] or 'cv', got {smoothing!r}")
        if len(planes) < 3:
            raise ValueError(f"smoothing='cv' leaves each plane out and fits the others, which needs three planes "
                             f"or more; {len(planes)} given: give smoothing as a number [mm] (default 0.03)")
        kw = dict(knot_spacing=knot_spacing, pulley_period=pulley_period, harmonics=harmonics, residual=residual,
                  tools=tools, effector_center=effector_center, rod_spacing=rod_spacing, rotation=rotation,
                  xy_tool=xy_tool, z_tool=z_tool, tool=tool, frame_scale=frame_scale, alternations=alternations,
                  iterations=iterations, plane_errors=plane_errors, plane_height_sigma=plane_height_sigma,
                  plane_tilt_sigma=plane_tilt_sigma, plane_shift_sigma=plane_shift_sigma,
                  plane_rotation_sigma=plane_rotation_sigma, z_range=z_range, field_sigma_z=field_sigma_z)
        cv = smoothing_scores(planes, nominal, SMOOTHING_CANDIDATES, **kw)
        best = min(cv, key=lambda r: r["score"])["smoothing"]
        comp = fit_carriage(planes, nominal, smoothing=best, meta=meta, **kw)
        comp.fit.smoothing_cv = cv
        comp.meta["fit"]["smoothing_cv"] = cv
        return comp
    smoothing = positive(smoothing, "smoothing", unit="mm")
    frame_scale = positive(frame_scale, "frame_scale", unit="mm")
    if field_sigma_z is not None and not (isinstance(field_sigma_z, str) and field_sigma_z == "ml"):
        if isinstance(field_sigma_z, str):
            raise ValueError(f"field_sigma_z={field_sigma_z!r}: give a prior size in mm (a number > 0), 'ml' (its "
                             "size estimated from the fit) or None (the common z field free)")
        field_sigma_z = positive(field_sigma_z, "field_sigma_z", unit="mm")
    plane_sigmas = None
    if plane_errors:
        plane_sigmas = (positive(plane_height_sigma, "plane_height_sigma", unit="mm"),
                        math.radians(positive(plane_tilt_sigma, "plane_tilt_sigma", unit="deg")),
                        positive(plane_shift_sigma, "plane_shift_sigma", unit="mm"),
                        math.radians(positive(plane_rotation_sigma, "plane_rotation_sigma", unit="deg")))
    tools = dict(tools or {})
    if tool is None and "work" in tools:
        tool = "work"
    for role, name in (("compensated tool", tool),):
        if name is not None and name not in tools:
            raise ValueError(f"the {role} {name!r} is not among the tools {sorted(tools) or '(none given)'}; "
                             "give its offset in tools= or use None (the reference TCP)")
    if effector_center is None:
        effector_center = tools.pop("effector_center", -np.asarray(nominal.tool_offset))
    else:
        tools.pop("effector_center", None)
    ce = np.asarray(finite_vector(effector_center, "effector_center", size=3, unit="mm"))
    o_xy = _tools_of(tools, xy_tool, "x-y map tool")
    o_z = _tools_of(tools, z_tool, "z map tool")
    lever = np.array([o_xy - ce, o_xy - ce, o_z - ce])      # per observed axis
    if rotation is None:
        rotation = bool(np.abs(lever).max() > 1e-9)
    residual_kind = None
    if residual is not None:
        residual_kind = scheme_info(residual).kind
        if residual_kind == "model":
            raise ValueError(f"residual scheme {residual!r} is a model scheme; give a modeless 2-D scheme "
                             "(e.g. 'bicubic', 'cubic', 'rbf')")

    data = _Data(planes)
    if data.shared < 0.5:
        raise ValueError(f"only {100 * data.shared:.0f}% of the points are measured on more than one plane; the "
                         "carriage-space scheme tells the towers from the frame by comparing the planes point "
                         "by point, so measure every plane on the same x-y grid (CircularGrid with the same "
                         "radius, spacing and centre at each height)")
    q_all = nominal.carriages_from_position(data.unique)
    q_range = np.column_stack([q_all.min(axis=0), q_all.max(axis=0)])
    model = CarriageModel(nominal, q_range, knot_spacing, pulley_period, harmonics,
                          [np.zeros(3 * (len(_knots(lo, hi, knot_spacing)) - 4) + 2 * int(harmonics))
                           for lo, hi in q_range],
                          rod_spacing=rod_spacing, pair_difference=(0.0, 0.0, 0.0) if rotation else None,
                          effector_center=ce)
    n_par = sum(model.tower_size(k) for k in range(3)) + 3 + (3 if rotation else 0)
    if len(data.observed) < 2 * n_par:
        raise ValueError(f"too few usable points: {len(data.observed)} observations for {n_par} unknowns "
                         f"(knot spacing {knot_spacing:g} mm over carriage ranges of "
                         f"{', '.join(f'{hi - lo:.0f}' for lo, hi in q_range)} mm); measure finer grids or "
                         "raise knot_spacing")
    region = _region_of(planes)
    fitter = _Fitter(model, data, lever, smoothing, rotation, residual, planes, frame_scale,
                     _plane_design(data, planes, region.center, plane_sigmas), field_sigma_z=field_sigma_z)
    fit = fitter.run(alternations, iterations)
    model.region = region
    model._tables = {}
    volume = Volume(region, planes[0].height, planes[-1].height)
    meta = dict(meta or {})
    meta["fit"] = fit.to_dict()
    return CarriageCompensation(model, volume, [p.describe() for p in planes], meta, tools=tools, tool=tool,
                                fit=fit)


def smoothing_scores(planes: Sequence[PlaneMaps], nominal: DeltaGeometry, candidates: Sequence[float] = SMOOTHING_CANDIDATES,
                     **kwargs) -> list[dict]:
    """Leave-one-plane-out scores of :func:`fit_carriage`'s ``smoothing``: chosen from the measured planes only.

    For each candidate and each plane, the other planes are fitted and the plane left out is predicted:
    its observed physical positions less the fitted map's, with the plane's own set-up terms (z offset
    and tilt, x-y shift and turn: what no other plane can know) taken out by least squares. The score is
    the mean over the planes and directions of that residual's mean square over the direction's noise
    squared (the full fit's between-plane noise estimate), so 1 is a prediction to the noise.

    What this can and cannot see: a tower error of a period that divides every plane spacing looks the
    same on the planes fitted and on the one left out, so no score sees it (docs/volumetric.md).

    Parameters
    ----------
    planes : sequence of PlaneMaps
        Three or more planes.
    nominal : DeltaGeometry
    candidates : sequence of float
        ``smoothing`` values [mm].
    **kwargs
        The other arguments of :func:`fit_carriage` (not ``smoothing``).

    Returns
    -------
    list of dict
        Per candidate: ``smoothing`` [mm], ``score`` (dimensionless) and ``per_plane`` (height, score).
    """
    planes = check_planes(planes, minimum=3, directions="", z_range=kwargs.get("z_range"))
    kwargs = {k: v for k, v in kwargs.items() if k != "meta"}
    full = fit_carriage(planes, nominal, smoothing=float(candidates[len(candidates) // 2]), **kwargs)
    sigma = np.array([full.fit.sigma[d] for d in _DIRS])
    lever_xy = full.model.effector_center * 0.0
    out = []
    for s in candidates:
        per = []
        for i, held in enumerate(planes):
            rest = [p for j, p in enumerate(planes) if j != i]
            comp = fit_carriage(rest, nominal, smoothing=float(s), **kwargs)
            tools = comp.tools
            xy_off = np.asarray(tools.get(kwargs.get("xy_tool", "laser"), lever_xy), dtype=float)
            z_off = np.asarray(tools.get(kwargs.get("z_tool", "indicator"), lever_xy), dtype=float)
            terms = []
            for j, d in enumerate(_DIRS):
                m = getattr(held, d)
                if m is None:
                    continue
                ok = m.usable
                pts = np.asarray(m.points, dtype=float)[ok]
                obs = pts[:, j] - np.asarray(m.deviation, dtype=float)[ok]
                pred = comp.model.physical_from_command(pts, z_off if d == "z" else xy_off, exact=True)[:, j]
                r = obs - pred
                # the plane's own set-up terms: a z offset and tilt, an x or y offset (and its share of a turn)
                if d == "z":
                    A = np.column_stack([np.ones(len(pts)), pts[:, 0], pts[:, 1]])
                else:
                    A = np.column_stack([np.ones(len(pts)), pts[:, 1] if d == "x" else pts[:, 0]])
                r = r - A @ np.linalg.lstsq(A, r, rcond=None)[0]
                terms.append(float(np.mean(r ** 2)) / sigma[j] ** 2)
            per.append({"height": held.height, "score": float(np.mean(terms))})
        out.append({"smoothing": float(s), "score": float(np.mean([p["score"] for p in per])), "per_plane": per})
    return out


def pulley_separation(heights: Sequence[float], period: float, harmonics: int) -> list[float]:
    """How well planes at these heights tell each pulley harmonic from a field common to all heights.

    At a given x-y a carriage's height differs between planes by the planes' height difference, so
    harmonic j has phase ``2 pi j h_i / P`` on plane i, and the common field can take its mean over
    the planes. What is left, ``1 - |mean_i exp(2 pi i j h_i / P)|^2``, is 0 when every plane sees the
    same phase (heights a multiple of P / j apart: the harmonic cannot be told from the frame) and 1
    at best.

    Parameters
    ----------
    heights : sequence of float
        Plane heights [mm].
    period : float
        Pulley period P [mm].
    harmonics : int

    Returns
    -------
    list of float
        Per harmonic j = 1..harmonics, the separation in [0, 1].

    Examples
    --------
    >>> [round(v, 3) for v in pulley_separation([0.0, 100.0, 200.0], 40.0, 2)]
    [0.889, 0.0]
    >>> [round(v, 3) for v in pulley_separation([0.0, 200.0], 40.0, 1)]
    [0.0]
    """
    h = np.asarray(heights, dtype=float)
    out = []
    for j in range(1, harmonics + 1):
        m = np.exp(2j * np.pi * j * h / period).mean()
        out.append(float(max(0.0, 1.0 - abs(m) ** 2)))
    return out


def _region_of(planes: list[PlaneMaps]) -> Region:
    """The calibrated circle: about the grid centre, out to the farthest usable commanded point."""
    pts = np.vstack([np.asarray(m.points, dtype=float)[m.usable, :2] for p in planes for m in p.maps.values()])
    grid = None
    for p in planes:
        for m in p.maps.values():
            g = (m.meta or {}).get("grid")
            if isinstance(g, dict) and "radius" in g:
                grid = g
                break
    if grid is not None:
        c = tuple(float(v) for v in grid.get("center", (0.0, 0.0)))
        return Region(c, float(grid["radius"]))
    c = (0.5 * (pts[:, 0].min() + pts[:, 0].max()), 0.5 * (pts[:, 1].min() + pts[:, 1].max()))
    return Region(c, float(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1]).max()))


def _plane_design(data: _Data, planes: list[PlaneMaps], center, sigmas):
    """The planes' set-up errors as linear terms of the observations: (n_obs, m) design, (m,) prior
    standard deviations, and their (plane index, term) labels; None without them.

    Per plane above the lowest: z offset [mm] and slopes in x and y [rad] about the grid centre on its
    z observations; shift in x and y [mm] and a turn [rad] about the grid centre on its x-y ones."""
    if sigmas is None or len(planes) < 2:
        return None
    s_h, s_t, s_s, s_r = sigmas
    dx = data.commands[:, 0] - center[0]
    dy = data.commands[:, 1] - center[1]
    cols, prior, labels = [], [], []
    n = len(data.observed)
    for i in range(1, len(planes)):
        on = data.plane == i
        zr, xr, yr = on & (data.axis == 2), on & (data.axis == 0), on & (data.axis == 1)
        terms = []
        if zr.any():
            terms += [(0, zr * 1.0, s_h), (1, zr * dx, s_t), (2, zr * dy, s_t)]
        if xr.any() or yr.any():
            terms += [(3, xr * 1.0, s_s), (4, yr * 1.0, s_s), (5, yr * dx - xr * dy, s_r)]
        for t, col, sd in terms:
            cols.append(col)
            prior.append(sd)
            labels.append((i, t))
    if not cols:
        return None
    return np.column_stack(cols).reshape(n, -1), np.asarray(prior), labels


class _Fitter:
    """Gauss-Newton on the tower parameters, alternated with the common field's 2-D fit."""

    def __init__(self, model: CarriageModel, data: _Data, lever, smoothing, rotation, residual, planes,
                 frame_scale, plane_design=None, field_sigma_z=None):
        self.frame_scale = frame_scale
        # The common z field as unknowns of the tower fit (one value per grid point, prior field_sigma_z):
        # a joint estimate instead of the alternation's, which gives it all that is common to the planes.
        self.field_sigma_ml = field_sigma_z == "ml"
        if not np.any(data.axis == 2):
            field_sigma_z = None                # no z map: no z field
        elif self.field_sigma_ml:
            field_sigma_z = 1.0                 # the first step: as good as free; then estimated
        self.field_sigma_z = field_sigma_z
        if field_sigma_z is not None:
            zsel = data.axis == 2
            groups, zinv = np.unique(data.group[zsel], return_inverse=True)
            self.z_rows = np.flatnonzero(zsel)
            self.z_node = zinv.ravel()
            self.cz = np.zeros(len(groups))
        self.G, self.G_prior, self.G_labels = plane_design if plane_design is not None else (None, None, [])
        self.nu = np.zeros(0 if self.G is None else self.G.shape[1])
        self.m, self.data, self.lever = model, data, lever
        self.smoothing, self.rotation, self.residual_scheme = smoothing, rotation, residual
        self.planes = planes
        self.sizes = [model.tower_size(k) for k in range(3)]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        self.n_tower = int(self.offsets[-1])
        self.n_machine = self.n_tower + 3 + (3 if rotation else 0)
        self.n = self.n_machine + len(self.nu)
        self.sigma = np.full(3, 0.005)
        self.field = np.zeros((len(data.unique), 3))     # the common field at each command (current R)
        self.iterations = 0
        self.separation = pulley_separation([p.height for p in planes], model.pulley_period, model.harmonics)
        self.aliased = [j + 1 for j, sep in enumerate(self.separation) if sep < _MIN_SEPARATION]

    # parameter vector <-> model
    def theta(self) -> np.ndarray:
        t = np.concatenate(self.m.coefficients + [self.m.rod_length_error])
        if self.rotation:
            t = np.concatenate([t, self.m.pair_difference])
        return np.concatenate([t, self.nu])

    def set_theta(self, t: np.ndarray) -> None:
        self.m.coefficients = [t[self.offsets[k]:self.offsets[k + 1]].copy() for k in range(3)]
        self.m.rod_length_error = tuple(t[self.n_tower:self.n_tower + 3])
        if self.rotation:
            self.m.pair_difference = tuple(t[self.n_tower + 3:self.n_tower + 6])
        self.nu = t[self.n_machine:].copy()
        self.m._tables = {}

    def penalty(self) -> np.ndarray:
        """Prior precision (n, n) [1/mm^2], beside the data's J^T W J (rows weighted by 1 / sigma)."""
        P = np.zeros((self.n, self.n))
        for k in range(3):
            nb = self.m.n_basis[k]
            if nb >= 3:
                D = np.diff(np.eye(nb), 2, axis=0)
                DtD = D.T @ D / self.smoothing ** 2
                for f in range(3):
                    o = self.offsets[k] + f * nb
                    P[o:o + nb, o:o + nb] += DtD
        # A weak prior on every parameter (10 mm) fixes combinations the data cannot see and costs
        # nothing where they can. The rod-pair differences get their parts' tolerance instead: with one
        # tool per direction the rotation is nearly the common field's, and a looser prior lets it
        # wander to tenths of a mm, which moves every other tool by as much.
        diag = np.full(self.n, 1.0 / 10.0 ** 2)
        if self.rotation:
            diag[self.n_tower + 3:self.n_tower + 6] = 1.0 / _PAIR_PRIOR ** 2
        # The planes' set-up errors: their tolerances (the gauge blocks, the wedge, the stops).
        if self.G is not None:
            diag[self.n_machine:] = 1.0 / self.G_prior ** 2
        # A pulley harmonic that has the same phase on every plane is, at each x-y, the same on every
        # plane: the common field holds it exactly, so it is held at zero and left to that field.
        for k in range(3):
            o = self.offsets[k] + 3 * self.m.n_basis[k]
            for j in self.aliased:
                diag[o + 2 * (j - 1):o + 2 * j] = 1e12
        P[np.diag_indices(self.n)] += diag
        return P

    def predict(self, with_field: bool = True):
        """Model physical values at each observation and the pose at the unique commands."""
        ref, omega, extra = self.m.pose(self.data.unique, exact=True)
        pos = ref[self.data.index, self.data.axis]
        if omega is not None:
            lev = self.lever[self.data.axis]
            om = omega[self.data.index]
            pos = pos + np.cross(om, lev)[np.arange(len(pos)), self.data.axis]
        if with_field:
            pos = pos + self.field[self.data.index, self.data.axis]
            if self.field_sigma_z is not None:
                pos[self.z_rows] += self.cz[self.z_node]      # the z field, an unknown of the fit
        if self.G is not None:
            # the planes' set-up errors are in the maps, not in the machine: always part of what is observed
            pos = pos + self.G @ self.nu
        return pos, ref, omega, extra

    def jacobian(self, ref, extra) -> np.ndarray:
        """d(observed value)/d(theta) (n_obs, n) at the current parameters."""
        m, data = self.m, self.data
        P, q, p = extra["joints"], extra["q"], extra["effector"]
        L = np.asarray(m.nominal.rod_length) + np.asarray(m.rod_length_error)
        nu = len(data.unique)
        # rows m_k: unit vectors from the effector to carriage k
        mk = np.stack([np.column_stack([P[k][j] - p[:, j] for j in range(3)]) / L[k] for k in range(3)], axis=1)
        Minv = np.linalg.inv(mk)                                  # (nu, 3, 3): dp = Minv @ eps
        Ju = np.zeros((nu, 3, self.n))
        for k in range(3):
            B = m.spline_basis(k, q[:, k])
            H = m.pulley_basis(q[:, k])
            nb = m.n_basis[k]
            o = self.offsets[k]
            col = Minv[:, :, k]                                   # (nu, 3)
            for f, direction in enumerate((m.u[k], m.rho[k], m.tau[k])):
                proj = mk[:, k] @ direction                       # (nu,)
                Ju[:, :, o + f * nb:o + (f + 1) * nb] = col[:, :, None] * (proj[:, None] * B)[:, None, :]
            if H.shape[1]:
                proj = mk[:, k] @ m.u[k]
                Ju[:, :, o + 3 * nb:o + 3 * nb + H.shape[1]] = col[:, :, None] * (proj[:, None] * H)[:, None, :]
            Ju[:, :, self.n_tower + k] = -col
        rows = np.arange(len(data.observed))
        J = Ju[data.index, data.axis]
        if self.rotation:
            # omega = A^-1 (d / w), A rows tau_k x n_k with n_k = -m_k (carriage to effector)
            n = [-mk[:, k] for k in range(3)]
            A = np.stack([np.cross(m.tau[k], n[k]) for k in range(3)], axis=1)
            Ainv = np.linalg.inv(A)                               # (nu, 3, 3)
            lev = self.lever[data.axis]                           # (n_obs, 3)
            for k in range(3):
                dw = Ainv[data.index, :, k] / m.rod_spacing[k]    # d omega / d d_k, (n_obs, 3)
                J[:, self.n_tower + 3 + k] = np.cross(dw, lev)[rows, data.axis]
        if self.G is not None:
            J[:, self.n_machine:] = self.G
        return J

    def split(self, a: np.ndarray) -> np.ndarray:
        """Rows of residuals or of the Jacobian, weighted: the part that differs between the planes by
        1 / sigma, the part common to the planes at a grid point by 1 / frame_scale (the common field
        holds that part too; the towers take it only where that costs their smoothness nothing)."""
        w = (1.0 / self.sigma[self.data.axis])
        if a.ndim == 2:
            w = w[:, None]
        if self.residual_scheme is None:
            return a * w
        d = self.data.project(a)
        if self.field_sigma_z is not None:
            d = d.copy()
            d[self.z_rows] = a[self.z_rows]     # the z field is explicit: plain weights
        return d * w + (a - d) * (1.0 / self.frame_scale)

    def gauss_newton(self, iterations: int) -> None:
        for _ in range(iterations):
            pos, ref, omega, extra = self.predict()
            r = self.split(self.data.observed - pos)
            J = self.split(self.jacobian(ref, extra))
            th = self.theta()
            P = self.penalty()
            A = J.T @ J + P
            g = J.T @ r - P @ th
            if self.field_sigma_z is None:
                step = np.linalg.solve(A, g)
            else:
                step, dc = self._joint_step(A, g, J, r)
                self.cz = self.cz + dc
                if self.field_sigma_ml:
                    # type-II maximum likelihood by EM: the prior's variance is the mean of the field's
                    # posterior second moment (the covariance's diagonal taken from the field's own block)
                    _, D, _ = self._z_blocks(J)
                    self.field_sigma_z = float(np.sqrt(np.mean(self.cz ** 2) + np.mean(1.0 / D)))
            self.set_theta(th + step)
            self.iterations += 1
            if np.abs(step).max() < 1e-7:
                break
        self.sigma = self.noise()

    def _z_blocks(self, J, r=None):
        w = 1.0 / self.sigma[2]
        nz = len(self.cz)
        Jc = csr_matrix((np.full(len(self.z_rows), w), (self.z_rows, self.z_node)), shape=(J.shape[0], nz))
        D = np.asarray(Jc.power(2).sum(axis=0)).ravel() + 1.0 / self.field_sigma_z ** 2
        B = np.asarray((Jc.T @ J).T)                             # (n, nz)
        gc = None if r is None else Jc.T @ r - self.cz / self.field_sigma_z ** 2
        return B, D, gc

    def _joint_step(self, A, g, J, r):
        B, D, gc = self._z_blocks(J, r)
        S = A - (B / D) @ B.T
        step = np.linalg.solve(S, g - B @ (gc / D))
        dc = (gc - B.T @ step) / D
        return step, dc

    def noise(self) -> np.ndarray:
        """(3,) noise per direction [mm] from the part of the residual that differs between the planes.

        The part common to the planes at a grid point is the common field's, which lags the towers by
        one alternation (before the first field fit it is the whole frame, tenths of a mm); the
        differences are what the towers must explain, and their rms, scaled by ``1 / sqrt(1 - 1 / n)``
        for a group of n planes, is the maps' noise plus what the model cannot hold."""
        pos, *_ = self.predict(with_field=False)
        res = self.data.project(self.data.observed - pos)
        n = self.data.group_size[self.data.group]
        shared = n >= 2
        out = np.full(3, 0.005)
        for j in range(3):
            sel = shared & (self.data.axis == j)
            if sel.any():
                var = np.sum(res[sel] ** 2) / np.sum(1.0 - 1.0 / n[sel])
                out[j] = max(float(np.sqrt(var)), 1e-4)
        return out

    def fit_field(self) -> None:
        """The common field: the tower fit's residual, moved to the lattice and averaged over the planes."""
        data = self.data
        pos, ref, omega, _ = self.predict(with_field=False)
        res = data.observed - pos
        xy_ref = ref[data.index, :2]
        xy_cmd = data.commands[:, :2]
        # The field acts at the TCP's x-y, which leaves the commanded lattice by the tower deviation:
        # move each value to its lattice point with the gradient of the field fitted so far.
        if self.m.residual["x"] is not None or self.m.residual["y"] is not None or self.m.residual["z"] is not None:
            h = 0.5
            for j, d in enumerate(_DIRS):
                f = self.m.residual[d]
                if f is None:
                    continue
                sel = data.axis == j
                a = xy_ref[sel]
                gx = (f.predict(a + [h, 0]) - f.predict(a - [h, 0])) / (2 * h)
                gy = (f.predict(a + [0, h]) - f.predict(a - [0, h])) / (2 * h)
                res[sel] += gx * (xy_cmd[sel, 0] - a[:, 0]) + gy * (xy_cmd[sel, 1] - a[:, 1])
        key = np.round(xy_cmd, 6)
        nodes, inv = _unique_rows(key)
        inv = inv.ravel()
        vals = np.zeros((len(nodes), 3))
        have = np.zeros((len(nodes), 3), dtype=bool)
        for j in range(3):
            sel = data.axis == j
            if not sel.any():
                continue
            cnt = np.bincount(inv[sel], minlength=len(nodes))
            tot = np.bincount(inv[sel], weights=res[sel], minlength=len(nodes))
            ok = cnt > 0
            vals[ok, j] = tot[ok] / cnt[ok]
            have[:, j] = ok
        kw = {}
        for j, d in enumerate(_DIRS):
            ok = have[:, j]
            if ok.sum() < 16:
                self.m.residual[d] = None
                continue
            if j == 2 and self.field_sigma_z is not None:
                zs = np.zeros(len(nodes))
                zi = inv[self.z_rows]
                zs[zi] = self.cz[self.z_node]
                self.m.residual[d] = make_fitter(self.residual_scheme, **kw).fit(nodes[ok], zs[ok])
                continue
            self.m.residual[d] = make_fitter(self.residual_scheme, **kw).fit(nodes[ok], vals[ok, j])
        self.m._tables = {}
        self._field_from_fitters()

    def _field_from_fitters(self) -> None:
        ref, _, _ = self.m.pose(self.data.unique, exact=True)
        self.field = self.m.residual_at(ref[:, :2], exact=True)
        if self.field_sigma_z is not None:
            self.field[:, 2] = 0.0           # held by cz

    def run(self, alternations: int, iterations: int) -> CarriageFit:
        for _ in range(alternations):
            self.gauss_newton(iterations)
            if self.residual_scheme is None:
                break
            self.fit_field()
        return self.summary()

    def summary(self) -> CarriageFit:
        data = self.data
        pos, ref, omega, extra = self.predict()
        res = data.observed - pos
        pos_t, *_ = self.predict(with_field=False)
        res_t = data.observed - pos_t
        J = self.split(self.jacobian(ref, extra))
        A = J.T @ J + self.penalty()
        if self.field_sigma_z is not None:
            B, D, _ = self._z_blocks(J)
            A = A - (B / D) @ B.T
        cov = np.linalg.inv(A)
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        rms = {d: float(np.sqrt(np.mean(res[data.axis == j] ** 2))) for j, d in enumerate(_DIRS)
               if np.any(data.axis == j)}
        rms_t = {d: float(np.sqrt(np.mean(res_t[data.axis == j] ** 2))) for j, d in enumerate(_DIRS)
                 if np.any(data.axis == j)}
        per_plane = []
        for i, p in enumerate(self.planes):
            sel = data.plane == i
            per_plane.append({"height": p.height, **{d: float(np.sqrt(np.mean(res[sel & (data.axis == j)] ** 2)))
                                                     for j, d in enumerate(_DIRS) if np.any(sel & (data.axis == j))}})
        ecc = []
        if self.m.harmonics:
            for k, e in enumerate(self.m.eccentricity()):
                o = self.offsets[k] + 3 * self.m.n_basis[k]
                s, c = self.m.coefficients[k][3 * self.m.n_basis[k]:3 * self.m.n_basis[k] + 2]
                C = cov[o:o + 2, o:o + 2]
                amp = max(e["amplitude"], 1e-12)
                ga = np.array([s, c]) / amp                           # d amplitude / d (s, c)
                gp = np.array([-c, s]) / amp ** 2                     # d phase / d (s, c) [rad]
                ecc.append({**e, "amplitude_std": float(np.sqrt(ga @ C @ ga)),
                            "phase_std": float(math.degrees(np.sqrt(gp @ C @ gp)))})
        i0 = self.n_tower
        plane_err = []
        for (i, term), v, sd in zip(self.G_labels, self.nu, std[self.n_machine:]):
            scale = math.degrees(1.0) if term in (1, 2, 5) else 1.0
            plane_err.append({"height": self.planes[i].height, "term": _PLANE_TERMS[term],
                              "unit": "deg" if scale != 1.0 else "mm", "value": float(v * scale),
                              "std": float(sd * scale)})
        return CarriageFit(
            plane_errors=plane_err,
            rms=rms, rms_towers=rms_t, per_plane=per_plane, iterations=self.iterations,
            rod_length_error=[float(v) for v in self.m.rod_length_error],
            rod_length_error_std=std[i0:i0 + 3].tolist(),
            pair_difference=None if not self.rotation else [float(v) for v in self.m.pair_difference],
            pair_difference_std=None if not self.rotation else std[i0 + 3:i0 + 6].tolist(),
            eccentricity=ecc, sigma={d: float(s) for d, s in zip(_DIRS, self.sigma)},
            pulley_separation=self.separation, pulley_aliased=self.aliased,
            observations=int(len(data.observed)), unknowns=int(self.n) + (0 if self.field_sigma_z is None
                                                                         else len(self.cz)),
            field_sigma_z=self.field_sigma_z,
            field_prior_z=("free" if self.field_sigma_z is None else "ml" if self.field_sigma_ml else "given"))
