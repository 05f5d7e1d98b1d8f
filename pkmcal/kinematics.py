"""Linear-delta kinematics: the controller's h (inverse) and g (forward).

A linear delta has three vertical (possibly tilted) towers. Carriage ``k`` slides
along tower ``k``; a pair of parallel rods of length ``L_k`` joins it to the
effector. With the effector and carriage joint offsets folded into the tower
radius (the "delta radius" of Klipper and RepRapFirmware), the constraint is

.. math:: \\lVert C_k(q_k) - p \\rVert = L_k, \\qquad
          C_k(q_k) = B_k + (s_k q_k + o_k)\\,u_k,

with ``B_k`` the tower foot at radius ``R`` and angle ``theta_k`` in the z = 0
plane, ``u_k`` the unit tower direction (vertical, or tilted), ``s_k`` the
carriage scale (steps-per-mm error), ``o_k`` the endstop offset, and ``p`` the
effector reference point. The tool centre point (TCP) is ``p + tool_offset``.

The inverse ``h`` is a quadratic per tower; the forward ``g`` is the closed-form
intersection of three spheres (trilateration), exact for tilted towers too.
:func:`trilaterate` is that intersection on its own, from explicit joint positions
and rod lengths, so that a machine whose joints leave the ideal rails (the
simulator's straightness and axial rail errors, :mod:`pkmcal.sim.towers`) uses the
same solver; :func:`carriage_joints` gives the ideal joints ``C_k(q_k)``.

Frames: machine frame, z up, origin in the table plane at the workspace centre.
Units: mm and degrees.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from pkmcal.common.checks import finite_vector, positive

__all__ = [
    "DeltaGeometry",
    "UnreachableError",
    "carriage_joints",
    "carriages_from_position",
    "position_from_carriages",
    "GEOMETRY_PARAMETER_ORDER",
    "position_carriage_jacobian",
    "position_parameter_jacobian",
    "inverse_kinematics_jacobian",
    "position_jacobians",
    "sphere_intersection",
    "trilaterate",
]


class UnreachableError(ValueError):
    """A position (or carriage triple) has no solution for this geometry.

    Attributes
    ----------
    indices : ndarray of int
        Row indices of the offending input points.
    """

    def __init__(self, message: str, indices):
        super().__init__(message)
        self.indices = np.asarray(indices, dtype=int)


@dataclass(frozen=True)
class DeltaGeometry:
    """Geometry of a linear delta (nominal in the controller, or the true machine's).

    Parameters
    ----------
    tower_radius : float
        Delta radius R [mm]: horizontal distance from the centre to a tower foot,
        less the effector joint radius.
    rod_length : float or (3,) floats
        Diagonal rod length L_k per tower [mm].
    tower_angles : (3,) floats
        Angular position theta_k of each tower foot [deg], counter-clockwise from +x.
        Default (210, 330, 90): towers A, B, C as in Marlin and Klipper.
    endstop_offset : (3,) floats
        o_k [mm]: carriage height along the tower when the joint coordinate is 0.
    tower_tilt_radial, tower_tilt_tangential : (3,) floats
        Tilt of each tower from vertical [deg]: radial (top leaning outwards is
        positive) and tangential (top leaning counter-clockwise is positive).
    carriage_scale : (3,) floats
        s_k [-]: travel per unit joint coordinate (1 = nominal steps per mm).
    tool_offset : (3,) floats
        TCP relative to the effector reference point [mm].
    """

    tower_radius: float = 175.0
    rod_length: tuple[float, float, float] = (350.0, 350.0, 350.0)
    tower_angles: tuple[float, float, float] = (210.0, 330.0, 90.0)
    endstop_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tower_tilt_radial: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tower_tilt_tangential: tuple[float, float, float] = (0.0, 0.0, 0.0)
    carriage_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    tool_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self):
        tower_radius = positive(self.tower_radius, "DeltaGeometry.tower_radius", unit="mm")
        for f in fields(self):
            if f.name in ("tower_radius", "_cache"):
                continue
            object.__setattr__(self, f.name, finite_vector(getattr(self, f.name), f"DeltaGeometry.{f.name}", size=3,
                                                           broadcast=True, hint="towers A, B, C"))
        for tower, length, scale in zip("ABC", self.rod_length, self.carriage_scale):
            positive(length, f"DeltaGeometry.rod_length of tower {tower}", unit="mm")
            positive(scale, f"DeltaGeometry.carriage_scale of tower {tower}", hint="1 = nominal steps per mm")
        object.__setattr__(self, "tower_radius", tower_radius)

    # Derived arrays are cached: the simulator calls h and g once per move.
    def _arrays(self):
        c = self._cache
        if not c:
            th = np.radians(self.tower_angles)
            radial = np.stack([np.cos(th), np.sin(th), np.zeros(3)], axis=1)
            tangential = np.stack([-np.sin(th), np.cos(th), np.zeros(3)], axis=1)
            a = np.radians(self.tower_tilt_radial)
            b = np.radians(self.tower_tilt_tangential)
            u = (np.tan(a)[:, None] * radial + np.tan(b)[:, None] * tangential
                 + np.array([0.0, 0.0, 1.0]))
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            # The rail's own lateral frame: radial and tangential made square to the (tilted) rail.
            rho = radial - (radial * u).sum(axis=1, keepdims=True) * u
            rho /= np.linalg.norm(rho, axis=1, keepdims=True)
            c["rho"] = rho
            c["tau"] = np.cross(u, rho)
            c["feet"] = self.tower_radius * radial
            c["u"] = u
            c["L"] = np.array(self.rod_length)
            c["s"] = np.array(self.carriage_scale)
            c["o"] = np.array(self.endstop_offset)
            c["tool"] = np.array(self.tool_offset)
        return c

    @property
    def tower_feet(self) -> np.ndarray:
        """(3, 3) tower foot positions B_k [mm]."""
        return self._arrays()["feet"].copy()

    @property
    def tower_directions(self) -> np.ndarray:
        """(3, 3) unit tower directions u_k."""
        return self._arrays()["u"].copy()

    @property
    def tower_radials(self) -> np.ndarray:
        """(3, 3) unit radial directions rho_k of the rails: outwards from the centre, square to u_k."""
        return self._arrays()["rho"].copy()

    @property
    def tower_tangentials(self) -> np.ndarray:
        """(3, 3) unit tangential directions tau_k = u_k x rho_k of the rails (counter-clockwise seen
        from above): the axis of a carriage's rod-pair joints."""
        return self._arrays()["tau"].copy()

    def replace(self, **changes) -> "DeltaGeometry":
        """A copy with some fields changed (``dataclasses.replace``)."""
        return replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-data form (for JSON and TOML)."""
        out = {}
        for f in fields(self):
            if f.name == "_cache":
                continue
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    # h and g as methods too, so a geometry reads as the controller's model.
    def carriages_from_position(self, position) -> np.ndarray:
        return carriages_from_position(self, position)

    def position_from_carriages(self, carriages) -> np.ndarray:
        return position_from_carriages(self, carriages)


def _as_points(a, name: str) -> tuple[np.ndarray, bool]:
    arr = np.asarray(a, dtype=float)
    single = arr.ndim == 1
    arr = np.atleast_2d(arr)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3) or (3,), got {np.shape(a)}")
    return arr, single


def _describe(points: np.ndarray, bad: np.ndarray, limit: int = 5) -> str:
    idx = np.flatnonzero(bad)
    shown = ", ".join(f"#{i} ({points[i, 0]:.3f}, {points[i, 1]:.3f}, {points[i, 2]:.3f})"
                      for i in idx[:limit])
    more = f" and {idx.size - limit} more" if idx.size > limit else ""
    return f"{idx.size} point(s): {shown}{more}"


def carriages_from_position(geometry: DeltaGeometry, position) -> np.ndarray:
    """Inverse kinematics h: TCP position -> joint (carriage) coordinates.

    Parameters
    ----------
    geometry : DeltaGeometry
    position : (N, 3) or (3,) array_like
        TCP positions in the machine frame [mm].

    Returns
    -------
    carriages : (N, 3) or (3,) ndarray
        Joint coordinates q_k [mm] of towers A, B, C.

    Raises
    ------
    UnreachableError
        If a position is farther than a rod length from a tower, or not finite.

    Examples
    --------
    >>> g = DeltaGeometry(tower_radius=100.0, rod_length=200.0)
    >>> q = carriages_from_position(g, [0.0, 0.0, 0.0])
    >>> bool(np.allclose(q, np.sqrt(200.0**2 - 100.0**2)))
    True
    """
    r, single = _as_points(position, "position")
    c = geometry._arrays()
    p = r - c["tool"]
    feet, u = c["feet"], c["u"]
    # Component arithmetic on (N, 3) arrays: a third of the time of einsum forms.
    dx = p[:, 0:1] - feet[:, 0]
    dy = p[:, 1:2] - feet[:, 1]
    dz = p[:, 2:3] - feet[:, 2]
    ud = dx * u[:, 0] + dy * u[:, 1] + dz * u[:, 2]      # (N, 3 towers)
    disc = ud * ud - (dx * dx + dy * dy + dz * dz) + c["L"] ** 2
    bad = ~(disc >= 0).all(axis=1)
    if bad.any():
        raise UnreachableError(
            "position outside the reachable workspace (a rod is too short to reach it): "
            + _describe(r, bad), np.flatnonzero(bad))
    q = (ud + np.sqrt(disc) - c["o"]) / c["s"]
    return q[0] if single else q


def carriage_joints(geometry: DeltaGeometry, carriages) -> np.ndarray:
    """Carriage joints C_k(q_k) = B_k + (s_k q_k + o_k) u_k on ideal rails.

    Parameters
    ----------
    geometry : DeltaGeometry
    carriages : (N, 3) or (3,) array_like
        Joint coordinates q_k [mm].

    Returns
    -------
    joints : (N, 3 towers, 3) or (3 towers, 3) ndarray
        Joint positions in the machine frame [mm] (the folded joints of the delta-radius model).

    Examples
    --------
    >>> g = DeltaGeometry(tower_radius=100.0)
    >>> carriage_joints(g, [10.0, 20.0, 30.0])[2].round(9).tolist()
    [0.0, 100.0, 30.0]
    """
    q, single = _as_points(carriages, "carriages")
    c = geometry._arrays()
    a = c["s"] * q + c["o"]
    joints = c["feet"][None] + a[:, :, None] * c["u"][None]
    return joints[0] if single else joints


def sphere_intersection(P, L) -> tuple[np.ndarray, np.ndarray]:
    """Lower intersection of three spheres, on (N,) component arrays ``P[k][j]`` (tower k, axis j).

    Component arithmetic on (N,) arrays is about three times faster than einsum and
    cross-product forms at 10^6 points, which is why the joints come as components.

    Parameters
    ----------
    P : 3 x 3 nested sequence of (N,) arrays
        ``P[k][j]``: coordinate j of sphere centre k (a carriage joint) [mm].
    L : (3,) floats
        The spheres' radii (rod lengths) [mm].

    Returns
    -------
    p : (N, 3) ndarray
        The intersection below the centres [mm]; where the spheres do not meet, the point of
        closest approach in their plane (not a solution).
    bad : (N,) ndarray of bool
        Where the spheres do not meet.
    """

    def sub(A, B):
        return [A[0] - B[0], A[1] - B[1], A[2] - B[2]]

    def dot(A, B):
        return A[0] * B[0] + A[1] * B[1] + A[2] * B[2]

    e21 = sub(P[1], P[0])
    e31 = sub(P[2], P[0])
    d = np.sqrt(dot(e21, e21))
    ex = [v / d for v in e21]
    i = dot(ex, e31)
    t = [e31[j] - i * ex[j] for j in range(3)]
    jn = np.sqrt(dot(t, t))
    ey = [v / jn for v in t]
    ez = [ex[1] * ey[2] - ex[2] * ey[1], ex[2] * ey[0] - ex[0] * ey[2], ex[0] * ey[1] - ex[1] * ey[0]]
    x = (L[0] ** 2 - L[1] ** 2 + d * d) / (2 * d)
    y = (L[0] ** 2 - L[2] ** 2 + i * i + jn * jn) / (2 * jn) - (i / jn) * x
    z2 = L[0] ** 2 - x * x - y * y
    bad = ~(z2 >= 0)
    # Take the intersection below the carriages: flip ez where it points up.
    z = np.where(ez[2] > 0, -1.0, 1.0) * np.sqrt(np.maximum(z2, 0.0))
    p = np.empty((len(x), 3))
    for j in range(3):
        p[:, j] = P[0][j] + x * ex[j] + y * ey[j] + z * ez[j]
    return p, bad


def _trilaterate(P, L, label: np.ndarray) -> np.ndarray:
    """:func:`sphere_intersection`, raising where the spheres do not meet; ``label`` (N, 3) is what the
    error message shows."""
    p, bad = sphere_intersection(P, L)
    if bad.any():
        raise UnreachableError(
            "carriage positions have no effector solution (the rods cannot meet): "
            + _describe(label, bad), np.flatnonzero(bad))
    return p


def trilaterate(joints, rod_length) -> np.ndarray:
    """The effector point at rod length L_k from each of three carriage joints (closed form).

    The lower intersection (below the joints) of the three spheres of radius L_k about
    the joints C_k; the forward kinematics g without the rails, for joints anywhere.

    Parameters
    ----------
    joints : (N, 3 towers, 3) or (3 towers, 3) array_like
        Carriage joint positions C_k in the machine frame [mm] (folded joints of the
        delta-radius model, as :func:`carriage_joints` gives).
    rod_length : float or (3,) floats
        Rod length L_k per tower [mm].

    Returns
    -------
    effector : (N, 3) or (3,) ndarray
        Effector reference points [mm] (the TCP less the tool offset).

    Raises
    ------
    UnreachableError
        If the three spheres do not meet; the message shows each point's first joint.

    Examples
    --------
    >>> g = DeltaGeometry()
    >>> q = carriages_from_position(g, [10.0, -20.0, 5.0])
    >>> trilaterate(carriage_joints(g, q), g.rod_length).round(9).tolist()
    [10.0, -20.0, 5.0]
    """
    C = np.asarray(joints, dtype=float)
    single = C.ndim == 2
    if single:
        C = C[None]
    if C.ndim != 3 or C.shape[1:] != (3, 3):
        raise ValueError(f"joints must have shape (N, 3, 3) or (3, 3) (towers A, B, C; x, y, z), "
                         f"got {np.shape(joints)}")
    L = np.asarray(finite_vector(rod_length, "rod_length", size=3, broadcast=True, unit="mm",
                                 hint="towers A, B, C"))
    P = [[C[:, k, j] for j in range(3)] for k in range(3)]
    p = _trilaterate(P, L, C[:, 0, :])
    return p[0] if single else p


def position_from_carriages(geometry: DeltaGeometry, carriages) -> np.ndarray:
    """Forward kinematics g: joint coordinates -> TCP position (closed form).

    The effector point is the lower intersection of the three spheres of radius
    L_k about the carriage joints (:func:`trilaterate`), exact for tilted towers.

    Parameters
    ----------
    geometry : DeltaGeometry
    carriages : (N, 3) or (3,) array_like
        Joint coordinates q_k [mm].

    Returns
    -------
    position : (N, 3) or (3,) ndarray
        TCP positions [mm].

    Raises
    ------
    UnreachableError
        If the three spheres do not meet (carriage heights inconsistent with the rods).

    Examples
    --------
    >>> g = DeltaGeometry()
    >>> r = np.array([[10.0, -20.0, 5.0]])
    >>> bool(np.allclose(position_from_carriages(g, carriages_from_position(g, r)), r))
    True
    """
    q, single = _as_points(carriages, "carriages")
    c = geometry._arrays()
    a = c["s"] * q + c["o"]                              # (N, 3) travel along towers
    feet, u = c["feet"], c["u"]
    # Carriage joints as (N,) component arrays: no (N, 3, 3) array to build and stride through.
    P = [[feet[k, j] + a[:, k] * u[k, j] for j in range(3)] for k in range(3)]
    r = _trilaterate(P, c["L"], q) + c["tool"]
    return r[0] if single else r


GEOMETRY_PARAMETER_ORDER: tuple[str, ...] = (
    ("tower_radius",)
    + tuple(f"{n}_{t}" for n in ("endstop_offset", "tower_angles", "rod_length", "tower_tilt_radial",
                                  "tower_tilt_tangential", "carriage_scale") for t in "ABC"))
"""The 19 geometry parameters of :func:`position_parameter_jacobian`, in its column order: the tower
radius, then per tower (A, B, C) the endstop offsets, tower angles, rod lengths, radial tilts,
tangential tilts and carriage scales (mm, deg, -; the tool offset is not among them)."""


def _rig_terms(geometry: DeltaGeometry, q: np.ndarray):
    """Carriage joints C (N, 3 towers, 3), effector points p (N, 3) and the rod vectors w = C - p (N, 3, 3)
    at carriages ``q`` (N, 3); raises :class:`UnreachableError` like :func:`position_from_carriages`."""
    c = geometry._arrays()
    a = c["s"] * q + c["o"]
    P = [[c["feet"][k, j] + a[:, k] * c["u"][k, j] for j in range(3)] for k in range(3)]
    p = _trilaterate(P, c["L"], q)
    C = np.stack([np.stack(P[k], axis=1) for k in range(3)], axis=1)
    return C, p, C - p[:, None, :]


def _solve3(W: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with W x = b for (N, 3, 3) W and (N, 3, m) b, by the adjugate (cross products of W's rows, in
    components): several times faster than a batched ``np.linalg.solve`` on small systems."""
    (a0, a1, a2), (b0, b1, b2), (e0, e1, e2) = [[W[:, i, j] for j in range(3)] for i in range(3)]
    # W^-1 = [c0 c1 c2] / det: the columns are the cross products w1 x w2, w2 x w0, w0 x w1.
    c0 = (b1 * e2 - b2 * e1, b2 * e0 - b0 * e2, b0 * e1 - b1 * e0)
    c1 = (e1 * a2 - e2 * a1, e2 * a0 - e0 * a2, e0 * a1 - e1 * a0)
    c2 = (a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)
    inv_det = 1.0 / (a0 * c0[0] + a1 * c0[1] + a2 * c0[2])
    out = np.empty(b.shape)
    for j in range(3):
        out[:, j, :] = ((c0[j] * inv_det)[:, None] * b[:, 0, :] + (c1[j] * inv_det)[:, None] * b[:, 1, :]
                        + (c2[j] * inv_det)[:, None] * b[:, 2, :])
    return out


def inverse_kinematics_jacobian(geometry: DeltaGeometry, position) -> np.ndarray:
    """dh/dr of the inverse kinematics, analytic: (N, 3, 3) [mm/mm].

    ``J[n, i, k]`` is the change of joint coordinate i per mm of TCP motion along axis k. From the rod
    constraints: ``dq_i = w_i . dr / (s_i w_i . u_i)`` with ``w_i = C_i(q_i) - p`` (no solve); the
    inverse of :func:`position_carriage_jacobian`.

    Parameters
    ----------
    geometry : DeltaGeometry
    position : (N, 3) or (3,) array_like
        TCP positions [mm].

    Returns
    -------
    jacobian : (N, 3, 3) or (3, 3) ndarray

    Raises
    ------
    UnreachableError
        As :func:`carriages_from_position`.

    Examples
    --------
    >>> g = DeltaGeometry()
    >>> J = inverse_kinematics_jacobian(g, [0.0, 0.0, 0.0])
    >>> bool(np.allclose(J[:, 2], 1.0))  # the tool up by 1 mm: every carriage up by 1 mm
    True
    """
    r, single = _as_points(position, "position")
    q = carriages_from_position(geometry, r)
    c = geometry._arrays()
    a = c["s"] * q + c["o"]
    w = c["feet"][None] + a[:, :, None] * c["u"][None] - (r - c["tool"])[:, None, :]
    d = c["s"] * np.einsum("nkj,kj->nk", w, c["u"])
    J = w / d[:, :, None]
    return J[0] if single else J


def position_carriage_jacobian(geometry: DeltaGeometry, carriages) -> np.ndarray:
    """dg/dq of the forward kinematics, analytic: (N, 3, 3) [mm/mm].

    ``J[n, k, i]`` is how far the TCP moves along axis k per unit of joint coordinate i. From the rod
    constraints ``|C_i - p|^2 = L_i^2``: ``w_i . dp = s_i (w_i . u_i) dq_i`` with ``w_i = C_i - p``,
    so ``J = W^-1 diag(s_i w_i . u_i)`` (W the rows w_i). The inverse kinematics' derivative dh/dr is
    its inverse.

    Parameters
    ----------
    geometry : DeltaGeometry
    carriages : (N, 3) or (3,) array_like
        Joint coordinates q_k [mm].

    Returns
    -------
    jacobian : (N, 3, 3) or (3, 3) ndarray

    Raises
    ------
    UnreachableError
        As :func:`position_from_carriages`.

    Examples
    --------
    >>> g = DeltaGeometry()
    >>> J = position_carriage_jacobian(g, carriages_from_position(g, [0.0, 0.0, 0.0]))
    >>> bool(np.allclose(J.sum(axis=1), [0.0, 0.0, 1.0]))  # every carriage up by 1: the tool up by 1
    True
    """
    q, single = _as_points(carriages, "carriages")
    c = geometry._arrays()
    _, _, w = _rig_terms(geometry, q)
    d = c["s"] * np.einsum("nkj,kj->nk", w, c["u"])
    J = _solve3(w, d[:, :, None] * np.eye(3)[None])
    return J[0] if single else J


def position_parameter_jacobian(geometry: DeltaGeometry, carriages) -> np.ndarray:
    """Derivative of the forward kinematics g by the geometry, analytic: (N, 3, 19).

    ``J[n, k, m]`` is the derivative of TCP coordinate k [mm] at carriages ``q[n]`` (held fixed) by
    parameter m of :data:`GEOMETRY_PARAMETER_ORDER`, per mm, per degree or per unit of scale. From the
    rod constraints ``|C_i - p|^2 = L_i^2`` (implicit-function theorem):
    ``w_i . dp = w_i . dC_i - L_i dL_i`` with ``w_i = C_i - p``, where C_i = B_i + (s_i q_i + o_i) u_i
    moves with the tower radius and angle (the foot B_i), the tilts (the unit direction u_i), the
    endstop offset and the scale.

    Parameters
    ----------
    geometry : DeltaGeometry
    carriages : (N, 3) or (3,) array_like
        Joint coordinates q_k [mm].

    Returns
    -------
    jacobian : (N, 3, 19) or (3, 19) ndarray

    Raises
    ------
    UnreachableError
        As :func:`position_from_carriages`.

    Examples
    --------
    >>> g = DeltaGeometry()
    >>> J = position_parameter_jacobian(g, carriages_from_position(g, [0.0, 0.0, 0.0]))
    >>> bool(np.allclose(J[:, 1:4].sum(axis=1), [0.0, 0.0, 1.0]))  # all endstops up by 1 mm
    True
    """
    q, single = _as_points(carriages, "carriages")
    p, Jq, J = _forward_jacobians(geometry, q)
    return J[0] if single else J


def position_jacobians(geometry: DeltaGeometry, carriages) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The TCP positions and both derivatives of the forward kinematics, in one pass.

    :func:`position_from_carriages`, :func:`position_carriage_jacobian` and
    :func:`position_parameter_jacobian` together, sharing the trilateration and the rod vectors'
    3 x 3 systems (what an identification's Jacobian needs at each point).

    Parameters
    ----------
    geometry : DeltaGeometry
    carriages : (N, 3) array_like
        Joint coordinates q_k [mm].

    Returns
    -------
    position : (N, 3) ndarray
        TCP positions [mm].
    d_carriages : (N, 3, 3) ndarray
        dg/dq [mm/mm].
    d_parameters : (N, 3, 19) ndarray
        dg/dtheta in the order of :data:`GEOMETRY_PARAMETER_ORDER` (per mm, deg, unit of scale).

    Raises
    ------
    UnreachableError
        As :func:`position_from_carriages`.
    """
    q, _ = _as_points(carriages, "carriages")
    return _forward_jacobians(geometry, np.atleast_2d(q))


def _forward_jacobians(geometry: DeltaGeometry, q: np.ndarray):
    """(position (N, 3), dg/dq (N, 3, 3), dg/dtheta (N, 3, 19)) at (N, 3) carriages q."""
    c = geometry._arrays()
    _, p, w = _rig_terms(geometry, q)
    n = len(q)
    th = np.radians(geometry.tower_angles)
    radial = np.stack([np.cos(th), np.sin(th), np.zeros(3)], axis=1)
    tangential = np.stack([-np.sin(th), np.cos(th), np.zeros(3)], axis=1)
    ta = np.tan(np.radians(geometry.tower_tilt_radial))
    tb = np.tan(np.radians(geometry.tower_tilt_tangential))
    u = c["u"]
    vnorm = np.sqrt(1.0 + ta * ta + tb * tb)[:, None]

    def unit_change(dv):
        # d(v/|v|) = (I - u u^T) dv / |v|, per tower.
        return (dv - (dv * u).sum(axis=1, keepdims=True) * u) / vnorm

    deg = np.pi / 180.0
    du_th = unit_change(ta[:, None] * tangential - tb[:, None] * radial) * deg
    du_a = unit_change((1.0 + ta * ta)[:, None] * radial) * deg
    du_b = unit_change((1.0 + tb * tb)[:, None] * tangential) * deg
    a = c["s"] * q + c["o"]                                                  # (N, 3) travel along the towers
    wu = np.einsum("nkj,kj->nk", w, u)
    # b[n, i, m] = w_i . dC_i/dm - L_i dL_i/dm: tower i's constraint change by parameter m.
    # Columns 3..21: the parameters; columns 0..2: the carriages (w_i . dp = s_i (w_i . u_i) dq_i).
    b = np.zeros((n, 3, 22))
    towers = np.arange(3)
    b[:, towers, towers] = c["s"] * wu
    b[:, :, 3] = np.einsum("nkj,kj->nk", w, radial)
    b[:, towers, 4 + towers] = wu
    b[:, towers, 7 + towers] = (np.einsum("nkj,kj->nk", w, geometry.tower_radius * deg * tangential)
                                + a * np.einsum("nkj,kj->nk", w, du_th))
    b[:, towers, 10 + towers] = -c["L"]
    b[:, towers, 13 + towers] = a * np.einsum("nkj,kj->nk", w, du_a)
    b[:, towers, 16 + towers] = a * np.einsum("nkj,kj->nk", w, du_b)
    b[:, towers, 19 + towers] = q * wu
    J = _solve3(w, b)
    return p + c["tool"], J[:, :, :3], J[:, :, 3:]
