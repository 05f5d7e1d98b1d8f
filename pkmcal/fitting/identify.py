"""Model-based calibration: identify the delta's true geometry from error maps.

The modeless schemes of :mod:`pkmcal.fitting` interpolate the measured
deviations; this module explains them with the kinematic model instead. The
controller sends a command r^d; its nominal inverse kinematics h gives the
carriage positions q = h(r^d); the real machine, of geometry theta, puts the
tool at g_theta(q). In the frame of the measurement (the table for z, the
aligned board for x-y) the physical position is

.. math:: \\mathbf r^p = R(\\varphi)\\, g_\\theta(h(\\mathbf r^d)) + \\mathbf t ,

with a datum rotation phi about z and offset t = (x_offset, y_offset,
z_offset): the z map is referenced to the datum touch and the x-y maps to a
rigidly aligned board, so neither fixes the machine frame absolutely. The maps
hold the deviation Δ = r^d - r^p (the correction to add to a command, see
:mod:`pkmcal.errormap`), and :func:`identify_geometry` finds theta and the datum
by nonlinear least squares on all measured components.

Gauge freedoms and identifiability
----------------------------------
Some changes of theta have no effect the maps can see, or the same effect as a
datum change. The exact ones are removed from the parameter vector:

- a common rotation of the three tower angles rotates the whole machine, which
  the x-y datum rotation absorbs and a z map cannot see: the mean tower angle is
  held at its nominal value;
- a common endstop offset moves the tool as a whole (exactly vertically for
  vertical towers; with tilted towers together with small changes of the
  radius and angles), which the z datum absorbs and x-y maps cannot see: the
  mean endstop offset is held at its nominal value.

Others depend on the maps. From a z map alone the rod lengths, the carriage
scales and the tower radius change the map in the same way (one combination of
them is invisible), and many more combinations are poorly determined once the
non-geometric errors act as noise. Two tests find them, on the Jacobian of the
residuals with respect to the geometric parameters in their typical units
(:data:`FAMILIES`), with the datum parameters (always free) projected out:

- combinations with a relative singular value below ``null_tol`` have no
  visible effect at all;
- after a first fit, combinations whose standard deviation exceeds ``std_tol``
  typical sizes are not separable in practice.

Both are held at their start (nominal) values, listed in
:attr:`IdentificationResult.unidentifiable` with their largest components, and
the parameters that take a large part in them get an infinite standard
deviation. Each least-squares pass moves within a box of ten typical sizes
about its start, and the exploratory passes add a weak pull toward the start
(``regularization``), so that no combination runs away before it is
recognised; the final pass has no pull.

Only the maps are used: the simulator's true geometry is never read here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from pkmcal.common.inversion import fixed_point_inverse
from pkmcal.errormap import ErrorMap
from pkmcal.kinematics import (DeltaGeometry, UnreachableError, carriages_from_position, inverse_kinematics_jacobian,
                               position_carriage_jacobian, position_from_carriages, position_jacobians)

__all__ = ["FAMILIES", "DATUM_PARAMETERS", "PRESETS", "GEOMETRY_NAMES", "DeltaModel", "Degeneracy",
           "IdentificationResult", "Observation", "identify_geometry", "identify_observations",
           "observations_from_maps", "resolve_free", "geometry_vector", "geometry_from_vector", "geometry_from_dict",
           "parameter_basis", "datum_names", "map_height", "parameter_estimates", "in_gauge"]

TOWERS = ("A", "B", "C")

FAMILIES: dict[str, tuple[int, float, str]] = {
    "endstop_offset": (3, 1.0, "mm"),
    "tower_radius": (1, 1.0, "mm"),
    "tower_angles": (3, 0.3, "deg"),
    "rod_length": (3, 1.0, "mm"),
    "rod_length_common": (1, 1.0, "mm"),
    "tower_tilt_radial": (3, 0.3, "deg"),
    "tower_tilt_tangential": (3, 0.3, "deg"),
    "carriage_scale": (3, 0.003, "-"),
}
"""Parameter families: (number of parameters, typical size of an error, unit).

The typical sizes scale the least-squares variables (``x_scale``) and the
Jacobian whose singular values decide identifiability. ``rod_length_common`` is
one length change shared by the three rods (RepRapFirmware's diagonal).
"""

DATUM_PARAMETERS: dict[str, tuple[float, str]] = {
    "z_offset": (1.0, "mm"),
    "xy_rotation": (0.3, "deg"),
    "x_offset": (1.0, "mm"),
    "y_offset": (1.0, "mm"),
}
"""Datum parameters (typical size, unit): z_offset with a z map, xy_rotation
with an x or y map, x_offset with an x map, y_offset with a y map."""

PRESETS: dict[str, tuple[str, ...]] = {
    "rrf4": ("endstop_offset", "tower_radius"),
    "rrf6": ("endstop_offset", "tower_radius", "tower_angles"),
    "rrf7": ("endstop_offset", "tower_radius", "tower_angles", "rod_length_common"),
    "full": ("endstop_offset", "tower_radius", "tower_angles", "rod_length", "tower_tilt_radial",
             "tower_tilt_tangential", "carriage_scale"),
}
"""Named sets of free families: RepRapFirmware's 4-, 6- and 7-factor delta
calibrations (the bed tilt of its 8/9-factor forms is the z datum's job here),
and the full geometric model (every tower's rod, tilt and scale)."""

# Layout of the full geometric vector: tower_radius, then six per-tower triples.
_TRIPLES = ("endstop_offset", "tower_angles", "rod_length", "tower_tilt_radial", "tower_tilt_tangential",
            "carriage_scale")
_SLICE = {"tower_radius": slice(0, 1), **{n: slice(1 + 3 * k, 4 + 3 * k) for k, n in enumerate(_TRIPLES)}}
GEOMETRY_NAMES: tuple[str, ...] = ("tower_radius",) + tuple(f"{n}_{t}" for n in _TRIPLES for t in TOWERS)
_N_GEO = len(GEOMETRY_NAMES)
_UNITS = {"tower_radius": "mm", **{f"{n}_{t}": FAMILIES[n][2] for n in _TRIPLES for t in TOWERS},
          **{k: v[1] for k, v in DATUM_PARAMETERS.items()}}
_DATUM_COLUMN = {n: _N_GEO + i for i, n in enumerate(DATUM_PARAMETERS)}
_SCALES = np.array([FAMILIES["tower_radius"][1]] + [FAMILIES[n][1] for n in _TRIPLES for _ in TOWERS])

_SOLVE_TOL = 1e-12
"""Stopping rule of the model's fixed-point solves [mm]: the largest step of the last iteration."""
_SOLVE_ITER = 60
"""Most iterations of the model's fixed-point solves (they take tens at most)."""
_BOX = 10.0
"""Half-width of the box each least-squares pass may move in, in typical sizes."""
_LOADING_TOL = 0.1
"""A parameter whose weight in an unidentifiable combination exceeds this gets std = inf."""


def geometry_vector(geometry: DeltaGeometry) -> np.ndarray:
    """(19,) vector of a geometry in the order of ``GEOMETRY_NAMES`` (mm, deg, -)."""
    return np.array([geometry.tower_radius] + [v for n in _TRIPLES for v in getattr(geometry, n)], dtype=float)


def geometry_from_vector(base: DeltaGeometry, p) -> DeltaGeometry:
    """``base`` with the fields of the (19,) vector ``p`` (tool offset kept)."""
    p = np.asarray(p, dtype=float)
    return base.replace(tower_radius=float(p[0]), **{n: tuple(float(v) for v in p[_SLICE[n]]) for n in _TRIPLES})


def resolve_free(free) -> tuple[str, ...]:
    """The free families named by ``free``: a preset name or an iterable of family names.

    Raises
    ------
    ValueError
        Unknown preset or family (the message lists the known ones), or both
        ``rod_length`` and ``rod_length_common``.
    """
    if isinstance(free, str):
        if free in PRESETS:
            return PRESETS[free]
        if free in FAMILIES:
            return (free,)
        raise ValueError(f"unknown free-parameter preset or family {free!r}; presets: {', '.join(PRESETS)}; "
                         f"families: {', '.join(FAMILIES)}")
    try:
        names = tuple(free)
    except TypeError:
        raise ValueError(f"free must be a preset name or a list of parameter families, got {free!r}") from None
    out = []
    for n in names:
        if n in PRESETS:
            raise ValueError(f"free mixes the preset {n!r} with families; give either one preset or families "
                             f"({', '.join(FAMILIES)})")
        if n not in FAMILIES:
            raise ValueError(f"unknown parameter family {n!r} in free; known families: {', '.join(FAMILIES)}")
        if n not in out:
            out.append(n)
    if "rod_length" in out and "rod_length_common" in out:
        raise ValueError("free has both 'rod_length' (per tower) and 'rod_length_common' (shared); choose one")
    if not out:
        raise ValueError("free names no parameter family; nothing would be identified")
    return tuple(out)


def _zero_sum_basis() -> np.ndarray:
    return np.array([[1.0, -1.0, 0.0], [1.0, 1.0, -2.0]]).T / np.array([math.sqrt(2.0), math.sqrt(6.0)])


# --------------------------------------------------------------------- model

class DeltaModel:
    """A controller with nominal kinematics driving a machine of another geometry.

    Parameters
    ----------
    nominal : DeltaGeometry
        The controller's geometry (its inverse kinematics h).
    geometry : DeltaGeometry
        The machine's geometry (its forward kinematics g).
    datum : dict, optional
        ``z_offset``, ``x_offset``, ``y_offset`` [mm] and ``xy_rotation`` [deg]
        of the measurement frame; missing keys are 0.

    Notes
    -----
    ``physical_from_command(r) = R g(h(r)) + t``. The deviations it predicts
    follow the paper's eq. 7: Δ = f_m^-1(r) - r, the command minus the target
    that it reaches.
    """

    def __init__(self, nominal: DeltaGeometry, geometry: DeltaGeometry, datum: dict | None = None):
        if not isinstance(nominal, DeltaGeometry) or not isinstance(geometry, DeltaGeometry):
            raise TypeError("nominal and geometry must be pkmcal.kinematics.DeltaGeometry objects")
        self.nominal = nominal
        self.geometry = geometry
        d = dict(datum or {})
        unknown = set(d) - set(DATUM_PARAMETERS)
        if unknown:
            raise ValueError(f"unknown datum field(s) {sorted(unknown)}; known: {', '.join(DATUM_PARAMETERS)}")
        self.datum = {k: float(d.get(k, 0.0)) for k in DATUM_PARAMETERS}

    def __repr__(self) -> str:
        return f"DeltaModel(nominal={self.nominal!r}, geometry={self.geometry!r}, datum={self.datum!r})"

    def physical_from_carriages(self, carriages: np.ndarray) -> np.ndarray:
        """(N, 3) carriages -> (N, 3) physical positions in the measurement frame [mm]."""
        p = position_from_carriages(self.geometry, carriages)
        return _apply_datum(p, self.datum)

    def physical_from_command(self, commands) -> np.ndarray:
        """(N, 3) commands -> (N, 3) physical positions [mm] (the forward map f_m)."""
        c = np.atleast_2d(np.asarray(commands, dtype=float))
        return self.physical_from_carriages(carriages_from_position(self.nominal, c))

    def parameter_jacobian(self, carriages) -> np.ndarray:
        """Derivative of :meth:`physical_from_carriages` by the geometry and the datum: (N, 3, 23).

        Parameters
        ----------
        carriages : (N, 3) array_like
            Joint coordinates [mm], held fixed.

        Returns
        -------
        jacobian : (N, 3, 23) ndarray
            ``J[n, k, m]``: derivative of physical coordinate k [mm] by parameter m, the 19 of
            :data:`GEOMETRY_NAMES` (per mm, deg or unit of scale; analytic, by
            :func:`pkmcal.kinematics.position_parameter_jacobian`), then the 4 of
            :data:`DATUM_PARAMETERS` in their order (per mm or deg).

        Raises
        ------
        UnreachableError
            Carriages the geometry cannot reach.
        """
        q = np.atleast_2d(np.asarray(carriages, dtype=float))
        p, _, G = position_jacobians(self.geometry, q)
        return _model_jacobian(G, p, self.datum)

    def command_jacobian(self, commands, inverse: bool = False) -> np.ndarray:
        """Derivative of :meth:`physical_from_command` by the command: (N, 3, 3) [mm/mm], analytic.

        ``R (dg/dq) (dh_nominal/dr)`` at q = h(command): the true machine's forward derivative
        (:func:`pkmcal.kinematics.position_carriage_jacobian`) after the controller's inverse
        kinematics (:func:`pkmcal.kinematics.inverse_kinematics_jacobian`).

        Parameters
        ----------
        commands : (N, 3) array_like
            Commanded positions [mm].
        inverse : bool
            Return the inverse matrices instead (the command's change per mm of physical motion),
            as ``(dg_nominal/dq) (dh/dr) R^T`` without a solve.

        Raises
        ------
        UnreachableError
            Commands outside the nominal or the true workspace.
        """
        c = np.atleast_2d(np.asarray(commands, dtype=float))
        q = carriages_from_position(self.nominal, c)
        return _command_jacobian(self, c, q, position_from_carriages(self.geometry, q) if inverse else None)

    def command_from_physical(self, targets, start=None) -> np.ndarray:
        """(N, 3) physical targets -> (N, 3) commands that reach them [mm].

        Fixed-point iteration c <- c + (t - f_m(c))
        (:func:`pkmcal.common.inversion.fixed_point_inverse`, until a step below
        1e-12 mm, at most 60 iterations), which converges because the
        deviation's gradient is far below 1 (tens of iterations at most).
        ``start``: (N, 3) first guess (default: the targets).

        Raises
        ------
        UnreachableError
            A target's command leaves the nominal or the true workspace, or its
            solve does not converge (the last step still 1e-6 mm or more after
            60 iterations; smaller last steps are accepted).
        """
        t = np.atleast_2d(np.asarray(targets, dtype=float))
        res = fixed_point_inverse(self.physical_from_command, t, start, tol=_SOLVE_TOL, max_iter=_SOLVE_ITER)
        if not res.all_converged:
            _not_converged(t, res.residual)
        return res.x

    def deviation(self, targets) -> np.ndarray:
        """(N, 3) Δr^d = command - target at (N, 3) physical targets [mm] (eq. 7)."""
        t = np.atleast_2d(np.asarray(targets, dtype=float))
        return self.command_from_physical(t) - t

    def _at_height(self, xy: np.ndarray, z: np.ndarray, start_z=None) -> tuple[np.ndarray, np.ndarray]:
        """Commands (N, 3) at x-y whose tool lands at height z, and the positions (N, 3) reached by the
        commands of the last iteration (within 1e-12 mm of the returned ones)."""
        reached = [None]

        def height(cz: np.ndarray) -> np.ndarray:
            reached[0] = self.physical_from_command(np.column_stack([xy, cz]))
            return reached[0][:, 2]

        res = fixed_point_inverse(height, z, start_z, tol=_SOLVE_TOL, max_iter=_SOLVE_ITER)
        c = np.column_stack([xy, res.x])
        if not res.all_converged:
            _not_converged(c, res.residual)
        return c, reached[0]

    def command_at_height(self, commanded_xy, z) -> np.ndarray:
        """(N, 3) commands with the given x-y whose tool lands at height z [mm].

        Parameters
        ----------
        commanded_xy : (N, 2) array_like
            Commanded x-y [mm], held fixed.
        z : float or (N,) array_like
            Physical height to reach [mm].
        """
        xy = np.atleast_2d(np.asarray(commanded_xy, dtype=float))
        zt = np.array(np.broadcast_to(np.asarray(z, dtype=float), (len(xy),)))
        return self._at_height(xy, zt)[0]

    def z_deviation(self, commanded_xy, z: float) -> np.ndarray:
        """(N,) Δz at commanded x-y: c_z - z with the tool landing at height z [mm].

        The compensation looks z up at the commanded (compensated) x-y, eq. 11;
        c_z is solved with the commanded x-y held fixed.
        """
        return self.command_at_height(commanded_xy, z)[:, 2] - float(z)

    def _xy_commands(self, t: np.ndarray, z: float, height: str, start=None) -> np.ndarray:
        """(N, 3) commands whose tool lands at x-y ``t`` (at height z, or commanded at height z)."""
        if height == "physical":
            return self.command_from_physical(np.column_stack([t, np.full(len(t), float(z))]), start)
        c = np.column_stack([t, np.full(len(t), float(z))]) if start is None else np.array(start, dtype=float)
        cz = c[:, 2].copy()
        res = fixed_point_inverse(lambda xy: self.physical_from_command(np.column_stack([xy, cz]))[:, :2], t,
                                  c[:, :2], tol=_SOLVE_TOL, max_iter=_SOLVE_ITER)
        if not res.all_converged:
            _not_converged(t, res.residual)
        return np.column_stack([res.x, cz])

    def xy_measured(self, physical_xy, z: float, height: str = "physical") -> np.ndarray:
        """(N, 2) x-y deviation (command - target) as an x-y map measures it [mm].

        Parameters
        ----------
        physical_xy : (N, 2) array_like
            Where the tool landed in x-y [mm].
        z : float
            Height of the scan [mm].
        height : {"physical", "commanded"}
            "physical": the scan ran with the z compensation active, so the tool
            was at height z (the paper's protocol); the result is the exact
            inverse deviation at (x, y, z). "commanded": the scan ran without,
            so the commanded height was z.
        """
        t = np.atleast_2d(np.asarray(physical_xy, dtype=float))
        return self._xy_commands(t, z, height)[:, :2] - t

    def to_dict(self) -> dict:
        return {"nominal": self.nominal.to_dict(), "geometry": self.geometry.to_dict(), "datum": dict(self.datum)}

    @classmethod
    def from_dict(cls, d: dict, where: str = "delta model") -> "DeltaModel":
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be a JSON object (dict), got {type(d).__name__}")
        for key in ("nominal", "geometry"):
            if key not in d:
                raise ValueError(f"{where} is missing field {key!r}")
        return cls(geometry_from_dict(d["nominal"], f"{where}, field 'nominal'"),
                   geometry_from_dict(d["geometry"], f"{where}, field 'geometry'"), d.get("datum"))


def _not_converged(points: np.ndarray, step: np.ndarray) -> None:
    """Raise unless the last step of a fixed-point solve is negligible."""
    bad = np.flatnonzero(~(step < 1e-6))
    if bad.size:
        shown = ", ".join(f"#{i} ({points[i, 0]:.3f}, {points[i, 1]:.3f})" for i in bad[:5])
        more = f" and {bad.size - 5} more" if bad.size > 5 else ""
        raise UnreachableError(f"the command reaching {bad.size} point(s) did not converge (the model's deviation "
                               f"changes too fast there): {shown}{more}", bad)


def geometry_from_dict(d, where: str) -> DeltaGeometry:
    """A DeltaGeometry from a stored geometry (a dict of its fields) or a DeltaGeometry itself.

    Parameters
    ----------
    d : DeltaGeometry or dict
        The fields of :meth:`DeltaGeometry.to_dict` (mm, deg, -).
    where : str
        What is being read, for the error message (e.g. ``"model fitter, field 'nominal'"``).

    Returns
    -------
    DeltaGeometry

    Raises
    ------
    ValueError
        Not a dict, unknown fields or invalid values (the message starts with ``where``).
    """
    if isinstance(d, DeltaGeometry):
        return d
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a geometry object (dict of DeltaGeometry fields), got {type(d).__name__}")
    try:
        return DeltaGeometry(**d)
    except TypeError as exc:
        raise ValueError(f"{where}: not a DeltaGeometry ({exc}); fields are those of DeltaGeometry.to_dict()") from None
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def _command_jacobian(model: DeltaModel, c: np.ndarray, q: np.ndarray, p: np.ndarray | None) -> np.ndarray:
    """:meth:`DeltaModel.command_jacobian` at commands ``c`` (N, 3) with their carriages ``q = h(c)``;
    given the true TCP positions ``p = g(q)`` (N, 3, before the datum), the inverse matrices."""
    phi = math.radians(model.datum["xy_rotation"])
    cs, sn = math.cos(phi), math.sin(phi)
    if p is not None:
        J = position_carriage_jacobian(model.nominal, q) @ inverse_kinematics_jacobian(model.geometry, p)
        if phi:
            J[:, :, 0], J[:, :, 1] = cs * J[:, :, 0] - sn * J[:, :, 1], sn * J[:, :, 0] + cs * J[:, :, 1]
        return J
    J = position_carriage_jacobian(model.geometry, q) @ inverse_kinematics_jacobian(model.nominal, c)
    if phi:
        J[:, 0], J[:, 1] = cs * J[:, 0] - sn * J[:, 1], sn * J[:, 0] + cs * J[:, 1]
    return J


def _model_jacobian(G: np.ndarray, p: np.ndarray, datum: dict) -> np.ndarray:
    """(N, 3, 23) derivative of the datum-applied positions by the 19 geometry and 4 datum parameters,
    from dg/dtheta ``G`` (N, 3, 19) and the positions ``p`` (N, 3) before the datum [mm]."""
    phi = math.radians(datum["xy_rotation"])
    cs, sn = math.cos(phi), math.sin(phi)
    J = np.zeros((len(p), 3, _N_GEO + len(DATUM_PARAMETERS)))
    J[:, 0, :_N_GEO] = cs * G[:, 0] - sn * G[:, 1]
    J[:, 1, :_N_GEO] = sn * G[:, 0] + cs * G[:, 1]
    J[:, 2, :_N_GEO] = G[:, 2]
    for name, col in _DATUM_COLUMN.items():
        if name == "xy_rotation":
            J[:, 0, col] = -math.radians(1.0) * (sn * p[:, 0] + cs * p[:, 1])
            J[:, 1, col] = math.radians(1.0) * (cs * p[:, 0] - sn * p[:, 1])
        else:
            J[:, "xyz".index(name[0]), col] = 1.0
    return J


def _apply_datum(p: np.ndarray, datum: dict) -> np.ndarray:
    phi = math.radians(datum["xy_rotation"])
    out = np.empty_like(p)
    if phi:
        c, s = math.cos(phi), math.sin(phi)
        out[:, 0] = c * p[:, 0] - s * p[:, 1]
        out[:, 1] = s * p[:, 0] + c * p[:, 1]
    else:
        out[:, :2] = p[:, :2]
    out[:, 0] += datum["x_offset"]
    out[:, 1] += datum["y_offset"]
    out[:, 2] = p[:, 2] + datum["z_offset"]
    return out


# ------------------------------------------------------------ observations

_HEIGHTS = ("physical", "commanded")


@dataclass
class Observation:
    """Measured deviations of one direction, in the form a residual needs.

    Attributes
    ----------
    direction : {"x", "y", "z"}
    kind : {"forward", "inverse"}
        "forward": ``points`` are (N, 3) commanded positions and ``values`` =
        r^d - r^p in ``direction`` (an error map). "inverse": ``points`` are
        (N, 2) physical x-y targets of a scan at height ``z`` and ``values`` =
        command - target (what :func:`pkmcal.workflow.calibration.fit_xy` gives a fitter).
    points : ndarray
    values : (N,) ndarray [mm]
    z : float
        Height of an "inverse" observation's scan [mm].
    height : {"physical", "commanded"}
        For x and y: whether the scan's height (``points[:, 2]`` or ``z``) is
        where the tool physically was (z compensation active, the paper's
        protocol) or the commanded height. z maps are always "commanded".
    """

    direction: str
    kind: str
    points: np.ndarray
    values: np.ndarray
    z: float = 0.0
    height: str = "commanded"

    def __post_init__(self):
        if self.direction not in ("x", "y", "z"):
            raise ValueError(f"observation direction must be 'x', 'y' or 'z', got {self.direction!r}")
        if self.kind not in ("forward", "inverse"):
            raise ValueError(f"observation kind must be 'forward' or 'inverse', got {self.kind!r}")
        if self.height not in _HEIGHTS:
            raise ValueError(f"height must be 'physical' or 'commanded', got {self.height!r}")
        if self.kind == "inverse" and self.direction == "z":
            raise ValueError("z observations are forward (commanded x-y); 'inverse' is for x and y")

    @property
    def uses_fixed_carriages(self) -> bool:
        """Whether the carriages do not depend on the model (forward at commanded height)."""
        return self.kind == "forward" and (self.direction == "z" or self.height == "commanded")

    def predict(self, model: DeltaModel) -> np.ndarray:
        """The model's value of each observation (N,) [mm]."""
        k = "xyz".index(self.direction)
        if self.kind == "forward":
            if self.uses_fixed_carriages:
                phys = model.physical_from_command(self.points)
            else:
                phys = model.physical_from_command(model.command_at_height(self.points[:, :2], self.points[:, 2]))
            return self.points[:, k] - phys[:, k]
        return model.xy_measured(self.points, self.z, self.height)[:, k]


def _map_items(maps) -> list:
    """(key, map) pairs of the ``maps`` argument; plane collections (a dict or list of maps, or an object
    with a ``maps`` dict such as :class:`pkmcal.volumetric.PlaneMaps`) are flattened."""
    if isinstance(maps, ErrorMap):
        return [(maps.direction, maps)]
    if isinstance(getattr(maps, "maps", None), dict):
        return list(maps.maps.items())
    if isinstance(maps, dict):
        items = []
        for key, m in maps.items():
            if isinstance(m, (list, tuple)):
                items += [(key, one) for one in m]
            else:
                items.append((key, m))
        return items
    try:
        seq = list(maps)
    except TypeError:
        raise ValueError(f"maps must be an ErrorMap, a list of them, a dict direction -> ErrorMap (or list of "
                         f"ErrorMap, one per plane), or a list of planes, got {type(maps).__name__}") from None
    items = []
    for m in seq:
        inner = getattr(m, "maps", None)
        if isinstance(inner, dict):
            items += list(inner.items())
        elif isinstance(m, (dict, list, tuple)):
            items += _map_items(m)
        else:
            items.append((getattr(m, "direction", None), m))
    return items


def map_height(emap: ErrorMap) -> float:
    """The commanded height of a map's plane [mm]: the median of its points' z."""
    return float(np.median(np.asarray(emap.points, dtype=float)[:, 2]))


def observations_from_maps(maps, xy_height: str = "physical") -> list[Observation]:
    """Forward observations from error maps (usable points only), on one plane or several.

    Parameters
    ----------
    maps : ErrorMap, list, or dict
        One map; a list of maps; a dict direction -> map, or direction -> list of maps (one per
        plane); or a list of planes (each a dict or list of maps, or an object with a ``maps`` dict
        such as :class:`pkmcal.volumetric.PlaneMaps`). A direction may have one map per plane: every
        point is observed at its own commanded height (``points[:, 2]``). x-y maps use their
        physical positions (``ErrorMap.physical``) where set.
    xy_height : {"physical", "commanded"}
        Whether the x-y maps were scanned with the z compensation active (the
        tool at the grid's height; the paper's protocol) or without.

    Raises
    ------
    ValueError
        Not an ErrorMap, a dict key that is not the map's direction, two maps of
        one direction on one plane, or a map without usable points.
    """
    items = _map_items(maps)
    if not items:
        raise ValueError("no error map given; pass at least one of the z, x and y maps")
    if xy_height not in _HEIGHTS:
        raise ValueError(f"xy_height must be 'physical' (x-y scanned with z compensation) or 'commanded', "
                         f"got {xy_height!r}")
    out, seen = [], {}
    for key, m in items:
        if not isinstance(m, ErrorMap):
            raise ValueError(f"maps[{key!r}] is a {type(m).__name__}, not an ErrorMap")
        if m.direction not in ("x", "y", "z"):
            raise ValueError(f"maps[{key!r}] has direction {m.direction!r}; expected 'x', 'y' or 'z'")
        if key != m.direction:
            raise ValueError(f"maps[{key!r}] holds a {m.direction!r} map; use the map's direction as its key")
        h = map_height(m)
        for other in seen.get(m.direction, []):
            if abs(other - h) < 1e-6:
                raise ValueError(f"two {m.direction!r} maps on the plane at z = {h:g} mm given; pass one map per "
                                 "direction and plane")
        seen.setdefault(m.direction, []).append(h)
        ok = m.usable.copy()
        k = "xyz".index(m.direction)
        pts = np.asarray(m.points, dtype=float)
        if m.physical is not None and m.direction in "xy":
            phys = np.asarray(m.physical, dtype=float)[:, k]
            ok &= np.isfinite(phys)
            values = pts[:, k] - phys
        else:
            values = np.asarray(m.deviation, dtype=float)
        ok &= np.isfinite(pts).all(axis=1)
        if not ok.any():
            raise ValueError(f"the {m.direction} error map at z = {h:g} mm has no usable point to identify from")
        out.append(Observation(m.direction, "forward", pts[ok], values[ok],
                               height="commanded" if m.direction == "z" else xy_height))
    return out


# ------------------------------------------------------------------ result

@dataclass(frozen=True)
class Degeneracy:
    """A combination of parameters that the data cannot separate.

    Attributes
    ----------
    singular_value : float
        Its singular value relative to the largest one of the scaled Jacobian.
    components : dict
        Parameter name -> weight in the combination (in units of each
        parameter's typical size, :data:`FAMILIES`; unit norm), the largest first;
        weights below 10 % of the largest are left out.
    """

    singular_value: float
    components: dict

    def __str__(self) -> str:
        terms = " ".join(f"{w:+.2f}*{n}" for n, w in self.components.items())
        return f"{terms} (relative singular value {self.singular_value:.2e})"


@dataclass
class IdentificationResult:
    """The outcome of :func:`identify_geometry`.

    Attributes
    ----------
    nominal, geometry : DeltaGeometry
        The controller's geometry and the identified one.
    params : dict
        Identified value of every free parameter and datum parameter
        (names as in :attr:`summary_frame`; mm, deg, -).
    std : dict
        Standard deviations from sigma^2 (J^T J)^-1 at the solution; inf for
        parameters that take part in an unidentifiable combination.
    datum : dict
        ``z_offset``, ``x_offset``, ``y_offset`` [mm], ``xy_rotation`` [deg]
        (0 for those not fitted).
    free : tuple of str
        The free families.
    gauges : list of str
        The exact gauge freedoms removed, in words.
    cost : float
        Final least-squares cost 0.5 * sum(weighted residual^2).
    rms : dict
        RMS residual per direction [mm] (unweighted).
    max_abs : dict
        Largest absolute residual per direction [mm].
    weights : dict
        Weight of each direction's residuals [1/mm].
    n_points : dict
        Observations per direction.
    condition_number : float
        Of the scaled geometric Jacobian (datum projected out), over all its
        singular values (inf if one is 0).
    singular_values : (n,) ndarray
        Its singular values relative to the largest.
    correlation : DataFrame
        Correlation matrix of the parameters (NaN where a std is inf).
    unidentifiable : list of Degeneracy
    held_loading : dict
        Per parameter, its largest weight in a held (unidentifiable)
        combination. The identified value is the one with those combinations at
        their start values, so it may be off by about held_loading x (the
        combination's true size in typical units) x the parameter's typical size;
        above 0.1 the std is set to inf.
    ls_result : scipy.optimize.OptimizeResult
        Of the final least-squares pass.
    model : DeltaModel
        The identified model (nominal, geometry, datum).
    z_plane : float
        Default working height for :func:`pkmcal.workflow.calibration.model_compensation` [mm].
    """

    nominal: DeltaGeometry
    geometry: DeltaGeometry
    params: dict
    std: dict
    datum: dict
    free: tuple
    gauges: list
    cost: float
    rms: dict
    max_abs: dict
    weights: dict
    n_points: dict
    condition_number: float
    singular_values: np.ndarray
    correlation: pd.DataFrame
    unidentifiable: list
    held_loading: dict
    ls_result: object = field(repr=False)
    model: DeltaModel = field(repr=False)
    z_plane: float = 0.0

    @property
    def directions(self) -> tuple[str, ...]:
        """Directions that were measured, in x, y, z order."""
        return tuple(d for d in "xyz" if d in self.n_points)

    def summary_frame(self) -> pd.DataFrame:
        """One row per identified parameter.

        Columns: parameter, unit, nominal, identified, change (identified -
        nominal), std, held_loading (see the attribute) and identifiable (std
        finite).
        """
        nom = dict(zip(GEOMETRY_NAMES, geometry_vector(self.nominal)))
        rows = []
        for name, value in self.params.items():
            n0 = nom.get(name, 0.0)
            rows.append({"parameter": name, "unit": _UNITS[name], "nominal": n0, "identified": value,
                         "change": value - n0, "std": self.std[name],
                         "held_loading": self.held_loading.get(name, 0.0),
                         "identifiable": bool(np.isfinite(self.std[name]))})
        return pd.DataFrame(rows, columns=["parameter", "unit", "nominal", "identified", "change", "std",
                                           "held_loading", "identifiable"])

    def describe(self) -> str:
        """A short text report: fit quality, conditioning and the unseparable combinations."""
        lines = [f"free: {', '.join(self.free)}",
                 "rms residual: " + ", ".join(f"{d} {self.rms[d]:.4g} mm" for d in self.directions),
                 f"condition number of the scaled Jacobian: {self.condition_number:.3g}"]
        lines += [f"gauge: {g}" for g in self.gauges]
        if self.unidentifiable:
            lines.append("not separable from these data (held at nominal):")
            lines += [f"  {d}" for d in self.unidentifiable]
        return "\n".join(lines)


# ------------------------------------------------------------- identification

def parameter_basis(nominal: DeltaGeometry, families, directions) -> tuple[np.ndarray, list[str]]:
    """The free geometric changes of an identification, and the gauge freedoms held.

    Parameters
    ----------
    nominal : DeltaGeometry
        The controller's geometry.
    families : iterable of str
        Free families (:data:`FAMILIES`, e.g. from :func:`resolve_free`).
    directions : iterable of str
        The measured directions ("x", "y", "z"); they decide how the gauges are worded.

    Returns
    -------
    B : (19, k) ndarray
        One column per free variable: the change of the geometry vector
        (:data:`GEOMETRY_NAMES`; mm, deg, -) for a unit change of the variable,
        which is one typical size of its family (:data:`FAMILIES`).
    gauges : list of str
        The exact gauge freedoms removed, in words.
    """
    cols, gauges = [], []
    zs = _zero_sum_basis()
    for fam in families:
        size, scale, _ = FAMILIES[fam]
        if fam == "rod_length_common":
            block = np.ones((3, 1))
            sl = _SLICE["rod_length"]
        elif fam == "tower_radius":
            block = np.ones((1, 1))
            sl = _SLICE["tower_radius"]
        else:
            sl = _SLICE[fam]
            block = np.eye(3)
            if fam == "tower_angles":
                block = zs
                gauges.append("mean of tower_angles held at nominal: a common rotation of the towers rotates "
                              "the whole machine, which is the x-y datum's rotation (and invisible in z)")
            elif fam == "endstop_offset":
                # Moving the three carriages along their towers by the same
                # amount moves the tool as a whole (exactly vertically for
                # vertical towers); the singular values show it null with
                # tilted towers as well, together with small changes of the
                # radius and angles (relative 2e-16 with the analytic Jacobian).
                block = zs
                gauges.append("mean of endstop_offset held at nominal: a common endstop shift moves the tool as "
                              "a whole, which " + ("the z datum's offset absorbs" if "z" in directions
                                                   else "x-y maps cannot see"))
        for j in range(block.shape[1]):
            c = np.zeros(_N_GEO)
            c[sl] = block[:, j] * scale
            cols.append(c)
    return np.column_stack(cols), gauges


def datum_names(directions) -> list[str]:
    """The datum parameters (:data:`DATUM_PARAMETERS`) that maps of the given directions fit.

    Parameters
    ----------
    directions : iterable of str
        Measured directions ("x", "y", "z").

    Returns
    -------
    list of str
        ``z_offset`` with z; ``xy_rotation`` with x or y; ``x_offset`` with x; ``y_offset`` with y.
    """
    names = []
    if "z" in directions:
        names.append("z_offset")
    if "x" in directions or "y" in directions:
        names.append("xy_rotation")
    if "x" in directions:
        names.append("x_offset")
    if "y" in directions:
        names.append("y_offset")
    return names


class _Problem:
    """Residuals of observations as a function of scaled variables (geometric u_g, datum u_d)."""

    def __init__(self, observations, nominal, start_vector, start_datum, basis, datum_names, weights):
        self.obs = observations
        self.nominal = nominal
        self.p0 = start_vector
        self.d0 = start_datum
        self.B = basis
        self.dnames = datum_names
        self.dscale = np.array([DATUM_PARAMETERS[n][0] for n in datum_names])
        self.weights = weights
        self.m = sum(len(o.values) for o in observations)
        # Observations that need the same model evaluation (the x and y maps of
        # one scan) share it: group them by kind, height and points.
        self._group, self._groups = [], []
        for o in observations:
            key = (o.kind, o.uses_fixed_carriages, o.height, o.z)
            for gi, (k, pts) in enumerate(self._groups):
                if k == key and pts.shape == o.points.shape and np.array_equal(pts, o.points):
                    self._group.append(gi)
                    break
            else:
                self._group.append(len(self._groups))
                self._groups.append((key, o.points))
        # h of the nominal does not depend on the parameters: the carriages of
        # forward observations at commanded height are computed once.
        self._q = [carriages_from_position(nominal, pts) if k[1] else None for k, pts in self._groups]
        # Solutions of the inner solves, the next evaluation's first guess.
        self._warm = [None] * len(self._groups)
        # The point of the last complete evaluation and its inner solutions: least_squares asks for the
        # Jacobian where it has just evaluated the residuals, whose solves need not be repeated.
        self._solved = (None, None)
        # Per group, the inverse derivative of position by command from the last Jacobian (forward:
        # (N,) 1 / (d phi_z / d c_z); inverse at physical height: (N, 3, 3)): warm-started solves
        # step by it (a chord iteration) and need about half the model evaluations of plain
        # fixed-point steps, to the same stopping rule.
        self._gain = [None] * len(self._groups)

    def model(self, ug, ud) -> DeltaModel:
        p = self.p0 + self.B @ ug
        datum = dict(self.d0)
        for n, v, s in zip(self.dnames, ud, self.dscale):
            datum[n] = self.d0.get(n, 0.0) + v * s
        return DeltaModel(self.nominal, geometry_from_vector(self.nominal, p), datum)

    def _evaluate_group(self, gi: int, model: DeltaModel) -> np.ndarray:
        """(N, 3) deviation r^d - r^p of one group (forward) or command - target (inverse)."""
        (kind, fixed, height, z), pts = self._groups[gi]
        if fixed:
            return pts - model.physical_from_carriages(self._q[gi])
        try:
            return self._solve_group(gi, model, self._warm[gi])
        except UnreachableError:
            if self._warm[gi] is None:
                raise
            # The first guess came from a rejected trial step; start afresh.
            return self._solve_group(gi, model, None)

    def _solve_group(self, gi: int, model: DeltaModel, warm) -> np.ndarray:
        (kind, fixed, height, z), pts = self._groups[gi]
        gain = None if warm is None else self._gain[gi]
        if kind == "forward":
            if gain is None:
                c, phys = model._at_height(pts[:, :2], pts[:, 2].copy(), None if warm is None else warm[:, 2].copy())
            else:
                c, phys = _chord_height(model, pts, warm, gain)
            self._warm[gi] = c
            return pts - phys
        if height == "physical" and gain is not None:
            c = _chord_target(model, np.column_stack([pts, np.full(len(pts), float(z))]), warm, gain)
        else:
            c = model._xy_commands(pts, z, height, warm)
        self._warm[gi] = c
        out = np.zeros((len(pts), 3))
        out[:, :2] = c[:, :2] - pts
        return out

    def raw(self, ug, ud) -> list[np.ndarray]:
        """Unweighted residuals (model - measured) per observation [mm]."""
        model = self.model(ug, ud)
        cache = {}
        out = []
        for o, gi in zip(self.obs, self._group):
            if gi not in cache:
                cache[gi] = self._evaluate_group(gi, model)
            out.append(cache[gi][:, "xyz".index(o.direction)] - o.values)
        self._solved = (self._point_key(ug, ud), list(self._warm))
        return out

    @staticmethod
    def _point_key(ug, ud) -> bytes:
        return np.asarray(ug, dtype=float).tobytes() + b"|" + np.asarray(ud, dtype=float).tobytes()

    def weighted(self, ug, ud) -> np.ndarray:
        try:
            parts = self.raw(ug, ud)
        except UnreachableError:
            # A trial step outside the machine's reach: a large residual makes
            # the trust region reject it.
            self._warm = [None] * len(self._groups)
            return np.full(self.m, 1e3)
        return np.concatenate([self.weights[o.direction] * r for o, r in zip(self.obs, parts)])

    def jacobian(self, ug, ud, directions: np.ndarray | None = None) -> np.ndarray:
        """Jacobian of the weighted residuals along the columns of ``directions`` (analytic).

        Parameters
        ----------
        ug, ud : ndarray
            The point (scaled geometric and datum variables).
        directions : (n_g + n_d, k) ndarray or None
            Directions in the variable space (None: the unit vectors).

        Returns
        -------
        (m, k) ndarray

        Notes
        -----
        The positions reached at fixed commands are differentiated analytically
        (:meth:`DeltaModel.parameter_jacobian`: the trilateration's derivative
        by the geometry, and the datum's). Residuals that need an inner solve
        (the command reaching a height or a target) are differentiated by the
        implicit-function theorem, with the 3 x 3 derivative of position by
        command (:meth:`DeltaModel.command_jacobian`). So a Jacobian costs the
        inner solves of one evaluation (warm-started) and no model evaluation
        per direction.
        """
        n_g, n_d = len(ug), len(ud)
        D = np.eye(n_g + n_d) if directions is None else directions
        model0 = self.model(ug, ud)
        # Scaled variables -> the model's 23 parameters (19 geometric, 4 datum), then the directions.
        T = np.zeros((_N_GEO + len(DATUM_PARAMETERS), n_g + n_d))
        T[:_N_GEO, :n_g] = self.B
        for j, (n, s) in enumerate(zip(self.dnames, self.dscale)):
            T[_DATUM_COLUMN[n], n_g + j] = s
        TD = T @ D
        key, solved = self._solved
        if key != self._point_key(ug, ud):
            solved = None
        # The commands that solve each inner problem at this point; the derivatives by the parameters of
        # the positions they reach, for all those groups in one pass (per point, so the same values as
        # group by group, at a fraction of the calls).
        live = [gi for gi, ((_, fixed, _, _), _) in enumerate(self._groups) if not fixed]
        commands = {}
        for gi in live:
            if solved is None:
                self._evaluate_group(gi, model0)
                commands[gi] = self._warm[gi]
            else:
                commands[gi] = solved[gi]
        # The carriages of every group (fixed ones: held; the others: of the commands that solve their
        # inner problem), then the positions' derivatives by the parameters for all of them in one pass.
        q_live = carriages_from_position(self.nominal, np.concatenate([commands[gi] for gi in live])) if live else None
        qs, offset = {}, 0
        for gi, ((_, fixed, _, _), _) in enumerate(self._groups):
            if fixed:
                qs[gi] = self._q[gi]
            else:
                qs[gi] = q_live[offset:offset + len(commands[gi])]
                offset += len(commands[gi])
        q_all = np.concatenate([qs[gi] for gi in range(len(self._groups))])
        p_all, _, G_all = position_jacobians(model0.geometry, q_all)
        dphi_all = _model_jacobian(G_all, p_all, model0.datum) @ TD
        ends = np.cumsum([len(qs[gi]) for gi in range(len(self._groups))])
        at = {gi: slice(int(b - len(qs[gi])), int(b)) for gi, b in enumerate(ends)}
        # The derivative of position by command, per kind of inner problem, one pass per kind.
        by_kind: dict[str, list[int]] = {}
        for gi in live:
            kind, _, height, _ = self._groups[gi][0]
            by_kind.setdefault("forward" if kind == "forward" else
                               "physical" if height == "physical" else "commanded", []).append(gi)
        dcs = {}
        for kname, gis in by_kind.items():
            c_k = np.concatenate([commands[gi] for gi in gis])
            q_k = np.concatenate([qs[gi] for gi in gis])
            if kname == "forward":
                d = _command_jacobian(model0, c_k, q_k, None)
            elif kname == "physical":
                d = _command_jacobian(model0, c_k, q_k, np.concatenate([p_all[at[gi]] for gi in gis]))
            else:
                d = model0.command_jacobian(c_k)
            offset = 0
            for gi in gis:
                dcs[gi] = d[offset:offset + len(commands[gi])]
                offset += len(commands[gi])
        blocks = []
        for gi, ((kind, fixed, height, z), pts) in enumerate(self._groups):
            if fixed:
                blocks.append(-dphi_all[at[gi]])
                continue
            dphi, dc = dphi_all[at[gi]], dcs[gi]
            if kind == "forward":
                # c_z solves phi_z(c) = z: dc_z = -dphi_z / (d phi_z / d c_z); dphi/dc = R (dg/dq) (dh/dr).
                self._gain[gi] = 1.0 / dc[:, 2, 2]
                dcz = -dphi[:, 2, :] / dc[:, 2, 2][:, None]
                blocks.append(-(dphi + dc[:, :, 2][:, :, None] * dcz[:, None, :]))
            elif height == "physical":
                # c solves phi(c) = target: dc = -(dphi/dc)^-1 dphi.
                self._gain[gi] = dc
                out = -(self._gain[gi] @ dphi)
                out[:, 2, :] = 0.0
                blocks.append(out)
            else:
                # c_xy solves phi_xy(c_xy, c_z) = target at fixed c_z: the 2 x 2 block's inverse.
                a, b, e, f = dc[:, 0, 0], dc[:, 0, 1], dc[:, 1, 0], dc[:, 1, 1]
                det = a * f - b * e
                out = np.zeros_like(dphi)
                out[:, 0, :] = -(f[:, None] * dphi[:, 0, :] - b[:, None] * dphi[:, 1, :]) / det[:, None]
                out[:, 1, :] = -(a[:, None] * dphi[:, 1, :] - e[:, None] * dphi[:, 0, :]) / det[:, None]
                blocks.append(out)
        rows = [self.weights[o.direction] * blocks[gi][:, "xyz".index(o.direction), :]
                for o, gi in zip(self.obs, self._group)]
        return np.vstack(rows)


def _chord_height(model: DeltaModel, pts: np.ndarray, warm: np.ndarray, gain: np.ndarray):
    """:meth:`DeltaModel._at_height` from the commands ``warm`` (N, 3), stepping c_z by ``gain`` (N,) times
    the height error (a chord iteration; the same stopping rule and errors)."""
    xy, z, cz0 = pts[:, :2], pts[:, 2], warm[:, 2]
    reached = [None]

    def height(y: np.ndarray) -> np.ndarray:
        reached[0] = model.physical_from_command(np.column_stack([xy, cz0 + gain * (y - z)]))
        return reached[0][:, 2]

    res = fixed_point_inverse(height, z, None, tol=_SOLVE_TOL, max_iter=_SOLVE_ITER)
    c = np.column_stack([xy, cz0 + gain * (res.x - z)])
    if not res.all_converged:
        _not_converged(c, res.residual)
    return c, reached[0]


def _chord_target(model: DeltaModel, t: np.ndarray, warm: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """:meth:`DeltaModel.command_from_physical` of the (N, 3) targets ``t`` from the commands ``warm``,
    stepping by ``gain`` (N, 3, 3) times the position error (a chord iteration; the same stopping rule
    and errors)."""

    def commands(y: np.ndarray) -> np.ndarray:
        return warm + (gain @ (y - t)[:, :, None])[:, :, 0]

    res = fixed_point_inverse(lambda y: model.physical_from_command(commands(y)), t, None, tol=_SOLVE_TOL,
                              max_iter=_SOLVE_ITER)
    if not res.all_converged:
        _not_converged(t, res.residual)
    return commands(res.x)


def _project_datum(J: np.ndarray, n_g: int) -> np.ndarray:
    """The geometric columns of J with the datum columns' span projected out."""
    Jg, Jd = J[:, :n_g], J[:, n_g:]
    if Jd.shape[1]:
        Q, _ = np.linalg.qr(Jd)
        Jg = Jg - Q @ (Q.T @ Jg)
    return Jg


def _svd_split(Jg: np.ndarray, null_tol: float):
    """Right singular vectors of Jg split at ``null_tol`` relative singular value."""
    _, s, Vt = np.linalg.svd(Jg, full_matrices=False)
    rel = s / s[0] if s.size and s[0] > 0 else np.zeros_like(s)
    keep = rel >= null_tol
    return Vt.T[:, keep], Vt.T[:, ~keep]


def _fit(problem: _Problem, ug0, ud0, V_keep, loss, f_scale, max_nfev, prior: float = 0.0):
    """Least squares over ug = ug0 + V_keep a and the datum ud.

    ``prior`` > 0 adds the rows prior * ug: a weak pull of the geometric
    variables toward the start, which keeps poorly determined combinations
    from running away before they can be recognised.
    """
    k = V_keep.shape[1]
    n_d = len(ud0)
    D = np.zeros((len(ug0) + n_d, k + n_d))
    D[:len(ug0), :k] = V_keep
    D[len(ug0):, k:] = np.eye(n_d)

    P = np.hstack([prior * V_keep, np.zeros((len(ug0), n_d))]) if prior > 0 else np.zeros((0, k + n_d))

    def fun(x):
        r = problem.weighted(ug0 + V_keep @ x[:k], x[k:])
        if prior > 0:
            r = np.concatenate([r, prior * (ug0 + V_keep @ x[:k])])
        return r

    def jac(x):
        try:
            J = problem.jacobian(ug0 + V_keep @ x[:k], x[k:], D)
        except UnreachableError:
            J = np.zeros((problem.m, k + n_d))
        return np.vstack([J, P])

    x0 = np.concatenate([np.zeros(k), ud0])
    # A box of _BOX typical sizes about the start of the pass keeps weakly
    # determined combinations from running away (and out of the machine's
    # reach) before the std_tol test can hold them.
    res = least_squares(fun, x0, jac=jac, method="trf", loss=loss, f_scale=f_scale, x_scale=1.0,
                        bounds=(x0 - _BOX, x0 + _BOX), max_nfev=max_nfev, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return ug0 + V_keep @ res.x[:k], res.x[k:], res


def _direction_rms(problem: _Problem, ug, ud) -> dict:
    raw = problem.raw(ug, ud)
    out = {}
    for d in sorted({o.direction for o in problem.obs}):
        r = np.concatenate([x for o, x in zip(problem.obs, raw) if o.direction == d])
        out[d] = (float(np.sqrt(np.mean(r ** 2))), float(np.max(np.abs(r))))
    return out


def _sigma2(problem: _Problem, ug, ud, n_free: int) -> tuple[float, np.ndarray]:
    resid = problem.weighted(ug, ud)
    return float(resid @ resid) / max(problem.m - n_free, 1), resid


def identify_observations(observations: list[Observation], nominal: DeltaGeometry, *, free="full",
                          start: DeltaGeometry | None = None, weights="auto", loss: str = "linear",
                          f_scale: float = 3.0, null_tol: float = 1e-6, std_tol: float = 1.0,
                          regularization: float = 1e-3, max_nfev: int | None = None,
                          z_plane: float = 0.0) -> IdentificationResult:
    """:func:`identify_geometry` on prepared :class:`Observation` objects.

    ``start``: the geometry to start from and to hold the unidentifiable
    combinations at (default: ``nominal``). Other parameters as for
    :func:`identify_geometry`.
    """
    if not isinstance(nominal, DeltaGeometry):
        raise TypeError(f"nominal must be a DeltaGeometry, got {type(nominal).__name__}")
    if start is not None and not isinstance(start, DeltaGeometry):
        raise TypeError(f"start must be a DeltaGeometry or None, got {type(start).__name__}")
    families = resolve_free(free)
    if loss not in ("linear", "soft_l1", "huber", "cauchy", "arctan"):
        raise ValueError(f"unknown loss {loss!r}; use 'linear', 'soft_l1', 'huber', 'cauchy' or 'arctan'")
    if not (np.isfinite(f_scale) and f_scale > 0):
        raise ValueError(f"f_scale must be a positive number, got {f_scale!r}")
    if not (0 < null_tol < 1):
        raise ValueError(f"null_tol must lie in (0, 1), got {null_tol!r}")
    if not (np.isfinite(regularization) and regularization >= 0):
        raise ValueError(f"regularization must be a number >= 0, got {regularization!r}")
    if not (std_tol > 0):
        raise ValueError(f"std_tol must be a positive number (or inf to switch the test off), got {std_tol!r}")
    if not observations:
        raise ValueError("no observations given")
    directions = sorted({o.direction for o in observations})
    n_points = {d: int(sum(len(o.values) for o in observations if o.direction == d)) for d in directions}
    start = nominal if start is None else start
    B, gauges = parameter_basis(nominal, families, directions)
    dnames = datum_names(directions)
    n_unknown = B.shape[1] + len(dnames)
    if sum(n_points.values()) <= n_unknown:
        raise ValueError(f"too few points: identifying {n_unknown} parameters needs more than {n_unknown} "
                         f"measured values, got {sum(n_points.values())}")
    if isinstance(weights, str) and weights == "auto":
        w = {d: 1.0 for d in directions}
        auto = len(directions) > 1 or loss != "linear"
    elif weights is None:
        w, auto = {d: 1.0 for d in directions}, False
    elif isinstance(weights, dict):
        missing = [d for d in directions if d not in weights]
        if missing:
            raise ValueError(f"weights has no entry for direction(s) {missing}; give a weight [1/mm] per measured "
                             "direction, or weights='auto'")
        w = {d: float(weights[d]) for d in directions}
        if not all(np.isfinite(v) and v > 0 for v in w.values()):
            raise ValueError(f"weights must be positive numbers, got {weights!r}")
        auto = False
    else:
        raise ValueError(f"weights must be 'auto', None or a dict direction -> weight, got {weights!r}")

    problem = _Problem(observations, nominal, geometry_vector(start), {}, B, dnames, w)
    n_g = B.shape[1]
    ug, ud = np.zeros(n_g), np.zeros(len(dnames))
    try:
        problem.raw(ug, ud)
    except UnreachableError as exc:
        raise ValueError(f"the measured points are outside the reach of the starting geometry: {exc}") from None
    ug, ud, res, V_keep, V_null = _fit_visible(problem, ug, ud, null_tol, "linear" if auto else loss, f_scale,
                                               max_nfev, regularization)
    if auto:
        # Each direction weighted by the inverse of its rms residual: the maps
        # have different noise and non-geometric content (z of a few
        # micrometres, x-y of tenths of a millimetre on a typical machine).
        problem.weights = {d: 1.0 / max(v[0], 1e-9) for d, v in _direction_rms(problem, ug, ud).items()}
        ug, ud, res, V_keep, V_null = _fit_visible(problem, ug, ud, null_tol, loss, f_scale, max_nfev,
                                                   regularization)
    # Combinations the data determine worse than std_tol typical sizes are
    # not separable in practice: hold them at the start too. The noise level
    # is the one a Gauss-Newton step without the pull would leave (the pull
    # itself leaves a residual on exact data, which is no noise).
    J = problem.jacobian(ug, ud)
    Jk = _project_datum(J, n_g) @ V_keep
    if Jk.shape[1]:
        r = problem.weighted(ug, ud)
        Jr = np.hstack([J[:, :n_g] @ V_keep, J[:, n_g:]])
        step = np.linalg.lstsq(Jr, -r, rcond=None)[0]
        left = r + Jr @ step
        sigma2 = float(left @ left) / max(problem.m - Jr.shape[1], 1)
        _, s, Wt = np.linalg.svd(Jk, full_matrices=False)
        with np.errstate(divide="ignore"):
            loose = np.sqrt(sigma2) / s > std_tol
        if loose.any():
            V_null = np.hstack([V_null, V_keep @ Wt[loose].T])
            V_keep = V_keep @ Wt[~loose].T
    # Without the pull toward the start, the determined combinations take the
    # values the data give them.
    ug, ud, res = _fit(problem, V_keep @ (V_keep.T @ ug), ud, V_keep, loss, f_scale, max_nfev)
    return _result(problem, ug, ud, res, families, gauges, V_keep, V_null, n_points, z_plane)


def _fit_visible(problem: _Problem, ug, ud, null_tol, loss, f_scale, max_nfev, prior):
    """Fit over the combinations the data can see at all.

    Combinations with a relative singular value below ``null_tol`` at the
    current point are held at the start (their component of ``ug`` removed).
    A combination can be invisible at the symmetric nominal geometry and
    visible away from it, so the split is repeated at the solution until no
    new combination appears.
    """
    n_g = len(ug)
    n_kept = -1
    for _ in range(4):
        Jg = _project_datum(problem.jacobian(ug, ud), n_g)
        V_keep, V_null = _svd_split(Jg, null_tol)
        if V_keep.shape[1] <= n_kept:
            break
        n_kept = V_keep.shape[1]
        s_max = float(np.linalg.norm(Jg, 2)) if Jg.size else 0.0
        ug, ud, res = _fit(problem, V_keep @ (V_keep.T @ ug), ud, V_keep, loss, f_scale, max_nfev,
                           prior * s_max)
    return ug, ud, res, V_keep, V_null


def _result(problem: _Problem, ug, ud, res, families, gauges, V_keep, V_null, n_points, z_plane):
    n_g, n_d = len(ug), len(ud)
    J = problem.jacobian(ug, ud)
    Jg = _project_datum(J, n_g)
    s_all = np.linalg.svd(Jg, compute_uv=False)
    s_max = s_all[0] if s_all.size and s_all[0] > 0 else 1.0
    rel = s_all / s_max
    cond = float(1.0 / rel[-1]) if rel.size and rel[-1] > 0 else math.inf
    stats = _direction_rms(problem, ug, ud)
    sigma2, resid = _sigma2(problem, ug, ud, V_keep.shape[1] + n_d)

    # Covariance of the identifiable part, mapped to the named parameters.
    Jr = np.hstack([J[:, :n_g] @ V_keep, J[:, n_g:]])
    if Jr.shape[1]:
        _, s, Vt = np.linalg.svd(Jr, full_matrices=False)
        good = s > s[0] * 1e-12
        cov_r = (Vt[good].T / s[good] ** 2) @ Vt[good] * sigma2
    else:
        cov_r = np.zeros((0, 0))
    geo_idx = sorted({i for fam in families for i in
                      range(*_SLICE["rod_length" if fam == "rod_length_common" else fam].indices(_N_GEO))})
    names = [GEOMETRY_NAMES[i] for i in geo_idx] + list(problem.dnames)
    T = np.zeros((len(names), Jr.shape[1]))
    T[:len(geo_idx), :V_keep.shape[1]] = (problem.B @ V_keep)[geo_idx]
    T[len(geo_idx):, V_keep.shape[1]:] = np.diag(problem.dscale)
    cov = T @ cov_r @ T.T
    std = np.sqrt(np.clip(np.diag(cov), 0, None))

    # Held combinations, in the parameters' typical units, largest weight first.
    degeneracies, loading = [], np.zeros(_N_GEO)
    for j in range(V_null.shape[1]):
        w = (problem.B @ V_null[:, j]) / _SCALES
        norm = np.linalg.norm(w)
        if norm == 0:
            continue
        w /= norm
        loading = np.maximum(loading, np.abs(w))
        order = np.argsort(-np.abs(w))
        big = [i for i in order if abs(w[i]) >= 0.1 * abs(w[order[0]])]
        sv = float(np.linalg.norm(Jg @ V_null[:, j]) / s_max)
        degeneracies.append(Degeneracy(sv, {GEOMETRY_NAMES[i]: float(w[i]) for i in big}))
    degeneracies.sort(key=lambda d: d.singular_value)
    for k, i in enumerate(geo_idx):
        if loading[i] > _LOADING_TOL:
            std[k] = math.inf
    finite = np.isfinite(std)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr[~finite, :] = np.nan
    corr[:, ~finite] = np.nan
    np.fill_diagonal(corr, np.where(finite & (std > 0), 1.0, np.nan))

    model = problem.model(ug, ud)
    p = geometry_vector(model.geometry)
    values = [float(p[i]) for i in geo_idx] + [model.datum[n] for n in problem.dnames]
    return IdentificationResult(
        nominal=problem.nominal, geometry=model.geometry, params=dict(zip(names, values)),
        std=dict(zip(names, (float(v) for v in std))), datum=dict(model.datum), free=tuple(families),
        gauges=list(gauges), cost=float(0.5 * resid @ resid), rms={d: v[0] for d, v in stats.items()},
        max_abs={d: v[1] for d, v in stats.items()}, weights=dict(problem.weights), n_points=dict(n_points),
        condition_number=cond, singular_values=rel, correlation=pd.DataFrame(corr, index=names, columns=names),
        unidentifiable=degeneracies, held_loading={GEOMETRY_NAMES[i]: float(loading[i]) for i in geo_idx},
        ls_result=res, model=model, z_plane=float(z_plane))


def identify_geometry(maps, nominal: DeltaGeometry, *, free="full", z_plane: float = 0.0, weights="auto",
                      loss: str = "linear", f_scale: float = 3.0, null_tol: float = 1e-6, std_tol: float = 1.0,
                      xy_height: str = "physical", regularization: float = 1e-3,
                      start: DeltaGeometry | None = None, max_nfev: int | None = None) -> IdentificationResult:
    """Identify the machine's geometry from its error maps (model-based calibration).

    Parameters
    ----------
    maps : ErrorMap, list, or dict
        Any of the z map (:func:`pkmcal.workflow.calibration.load_z_map`) and the x and
        y maps (:func:`pkmcal.workflow.calibration.load_xy_maps`); usable points only.
        Maps measured on several planes (a list of :class:`pkmcal.volumetric.PlaneMaps`, or of
        dicts direction -> map, one per plane; see :func:`observations_from_maps`) are
        identified together, each point at its own commanded height (``points[:, 2]``), with one
        datum for all planes (the planes' x-y maps share one board datum, their z maps the
        table's). One plane cannot tell a carriage scale from the rod length (both change the
        carriage height a position needs, nearly alike across one plane); planes at several
        heights can, since a scale error grows with the carriage height and a rod error does not.
    nominal : DeltaGeometry
        The controller's geometry (what the machine was commanded with).
    free : str or iterable of str
        A preset of :data:`PRESETS` (``"rrf4"``, ``"rrf6"``, ``"rrf7"``,
        ``"full"``) or families of :data:`FAMILIES`.
    z_plane : float
        Working height [mm] that :func:`pkmcal.workflow.calibration.model_compensation` uses by default.
    weights : "auto", None or dict
        Weight [1/mm] of each direction's residuals. "auto": a first unweighted
        pass, then each direction weighted by 1 / its rms residual (only if
        several directions or a robust loss). None: all 1.
    loss : str
        ``scipy.optimize.least_squares`` loss: "linear" (least squares) or a
        robust one ("soft_l1", "huber", "cauchy", "arctan") that bounds the
        influence of outliers and of local non-geometric errors.
    f_scale : float
        Residual size at which a robust loss sets in, in weighted units (with
        ``weights="auto"``: multiples of each direction's rms residual).
    null_tol : float
        Combinations whose relative singular value (scaled geometric Jacobian,
        datum projected out) is below this have no visible effect: they are
        held at the start geometry from the outset.
    std_tol : float
        After the fit, combinations whose standard deviation exceeds this many
        typical sizes (:data:`FAMILIES`) are held at the start geometry too,
        and the fit is repeated. Both kinds are reported in
        :attr:`IdentificationResult.unidentifiable`.
    regularization : float
        Weight, relative to the largest singular value, of a pull toward the
        start geometry in the exploratory passes (0: none), so that poorly
        determined combinations cannot run away before the ``std_tol`` test
        sees them. The final pass has no pull.
    xy_height : {"physical", "commanded"}
        How the x-y maps were scanned: "physical" with the z compensation
        active (:func:`pkmcal.workflow.procedures.run_xy_scan` with ``z_compensation``,
        the paper's protocol), so the tool was at the grid's height;
        "commanded" without, so the command was at the grid's height. Tilted
        towers make the x-y deviation depend on the height.
    start : DeltaGeometry, optional
        Starting geometry (default ``nominal``).
    max_nfev : int, optional
        Limit of residual evaluations per pass.

    Returns
    -------
    IdentificationResult

    Raises
    ------
    ValueError
        Bad maps (see :func:`observations_from_maps`), unknown ``free``, too few
        points, or points out of the starting geometry's reach.

    Examples
    --------
    >>> from pkmcal.kinematics import DeltaGeometry
    >>> from pkmcal.workspace import CircularGrid
    >>> nominal = DeltaGeometry()
    >>> true = nominal.replace(endstop_offset=(0.5, -0.3, -0.2), tower_radius=175.8)
    >>> pts = CircularGrid(120.0, 10.0).points
    >>> dz = pts[:, 2] - DeltaModel(nominal, true).physical_from_command(pts)[:, 2]
    >>> n = len(pts)
    >>> emap = ErrorMap("z", pts, dz - dz[n // 2], np.zeros(n), np.ones(n, int), np.zeros(n, int),
    ...                 np.full(n, "", dtype=object))
    >>> res = identify_geometry(emap, nominal, free="rrf4")
    >>> round(res.params["tower_radius"], 6)
    175.8
    """
    return identify_observations(observations_from_maps(maps, xy_height), nominal, free=free, start=start,
                                 weights=weights, loss=loss, f_scale=f_scale, null_tol=null_tol, std_tol=std_tol,
                                 regularization=regularization, max_nfev=max_nfev, z_plane=z_plane)


def in_gauge(geometry: DeltaGeometry, nominal: DeltaGeometry) -> DeltaGeometry:
    """A geometry expressed in the identification's gauge: the mean endstop offset and the mean tower
    angle of ``nominal`` (the two exact gauge freedoms, see the module docstring).

    Parameters
    ----------
    geometry, nominal : DeltaGeometry

    Returns
    -------
    DeltaGeometry
        ``geometry`` with its endstop offsets and tower angles shifted by a common amount.
    """
    return geometry.replace(**{f: tuple(float(v) for v in np.array(getattr(geometry, f)) - np.mean(getattr(geometry, f))
                                        + np.mean(getattr(nominal, f)))
                               for f in ("endstop_offset", "tower_angles")})


def parameter_estimates(result: IdentificationResult, reference: DeltaGeometry | None = None) -> pd.DataFrame:
    """Each identified parameter's estimate and standard uncertainty, optionally against a reference.

    Parameters
    ----------
    result : IdentificationResult
    reference : DeltaGeometry, optional
        A geometry to compare with (a simulated machine's true geometry, or a measured one). It is
        taken in the identification's gauge (:func:`in_gauge`), which the data cannot fix.

    Returns
    -------
    DataFrame
        One row per parameter (geometric, then datum): ``parameter``, ``unit``, ``estimate``, ``std``
        (1 sigma; inf where not separable from these data), ``identifiable``, and with a reference
        ``reference``, ``error`` (estimate - reference) and ``error_in_std`` (error / std); NaN for the
        datum parameters, which a geometry does not hold.
    """
    rows = []
    ref = None
    if reference is not None:
        if not isinstance(reference, DeltaGeometry):
            raise TypeError(f"reference must be a DeltaGeometry, got {type(reference).__name__}")
        ref = dict(zip(GEOMETRY_NAMES, geometry_vector(in_gauge(reference, result.nominal))))
    for name, value in result.params.items():
        std = result.std[name]
        row = {"parameter": name, "unit": _UNITS[name], "estimate": value, "std": std,
               "identifiable": bool(np.isfinite(std))}
        if ref is not None:
            r = ref.get(name, math.nan)
            err = value - r
            row.update(reference=r, error=err,
                       error_in_std=err / std if np.isfinite(std) and std > 0 else math.nan)
        rows.append(row)
    cols = ["parameter", "unit", "estimate", "std", "identifiable"]
    if ref is not None:
        cols += ["reference", "error", "error_in_std"]
    return pd.DataFrame(rows, columns=cols)
