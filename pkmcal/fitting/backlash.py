"""Each carriage's lost motion (backlash), identified from the forward and reverse cycles.

A carriage that reverses does not follow its command until the slack in its belt and pulley
is taken up: it stops short by its lost motion b_i [mm]. Whichever way the carriage came, it
sits b_i / 2 from the mid-backlash position, on the side it came from:

    q_true = h(r^d) - 1/2 d_i b_i,         d_i = +1 (came up) or -1 (came down),

so the tool lands at r^p = g*(q_true) ~ g*(h(r^d)) - 1/2 J(q) diag(d) b, with J = dg/dq.
The forward and reverse cycles (the paper's section 3.2: 3 forward, 3 reverse) approach every
grid point from both sides: the readings of one point differ by the take-up of the carriages
that reversed between the cycles, J(q) diag(d_fwd - d_rev) b / 2. Those differences, over all
points, are linear in b: :func:`fit_backlash` takes the per-point means out (the error map and
every datum are the same for all readings of a point) and solves for b by least squares, with
the covariance of the estimate. Optionally b_i varies linearly with the carriage height
(a belt's stretch grows with its free length): b_i(q_i) = b_i + s_i (q_i - q_ref,i).

The direction of each carriage at a reading follows from the commands the machine was sent, in
order, through the controller's inverse kinematics h (:func:`carriage_directions`).

This module is arrays in, arrays out; :mod:`pkmcal.workflow.backlash` takes them from a session,
:mod:`pkmcal.backlash` turns the estimate into a direction-aware correction.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pkmcal.common.atomic import atomic_write
from pkmcal.kinematics import DeltaGeometry, carriages_from_position, position_from_carriages

__all__ = ["BacklashError", "Backlash", "BacklashFit", "MAX_BACKLASH", "TOWERS", "HOW_TO_MEASURE", "carriage_directions",
           "position_jacobian", "fit_backlash", "check_backlash"]

MAX_BACKLASH = 1.0
"""Largest lost motion accepted per carriage [mm]: more than a millimetre is a loose belt, not backlash."""
TOWERS = ("A", "B", "C")

HOW_TO_MEASURE = ("measure an x-y session with forward and reverse cycles (the paper's 3 forward and 3 reverse: "
                  "cycles=6, directions='blocks', or any even number of cycles with directions='alternate'; "
                  "pkmcal demo without --quick scans 2 cycles, one each way), so that every grid point is "
                  "approached from both sides")
"""What the refusals say about how to measure the backlash."""


class BacklashError(ValueError):
    """The backlash cannot be identified from the data, or an estimate is out of range."""


def check_backlash(values, where: str = "backlash") -> np.ndarray:
    """``values`` (3,) [mm] checked to be lost motions: finite, >= 0 and <= :data:`MAX_BACKLASH`.

    Raises
    ------
    BacklashError
        Naming ``where``, the carriage (tower A, B or C) and the value.

    Examples
    --------
    >>> check_backlash([0.02, 0.03, 0.015]).tolist()
    [0.02, 0.03, 0.015]
    >>> check_backlash([0.02, -0.01, 0.0], "fit.json")
    Traceback (most recent call last):
    ...
    pkmcal.fitting.backlash.BacklashError: fit.json: the lost motion of carriage B (tower B) is -0.01 mm, negative: ...
    """
    b = np.asarray(values, dtype=float).reshape(-1)
    if b.shape != (3,):
        raise BacklashError(f"{where}: give one lost motion per carriage (towers A, B, C) [mm], got {b.size} values")
    for tower, v in zip(TOWERS, b):
        if not np.isfinite(v):
            raise BacklashError(f"{where}: the lost motion of carriage {tower} (tower {tower}) is {v}, not a number")
        if v < 0:
            raise BacklashError(f"{where}: the lost motion of carriage {tower} (tower {tower}) is {v:.6g} mm, "
                                "negative: a carriage cannot overshoot on reversal. The fit is not backlash (check "
                                "the session's directions and that the x-y readings are of this machine); give 0 "
                                "for a carriage without backlash")
        if v > MAX_BACKLASH:
            raise BacklashError(f"{where}: the lost motion of carriage {tower} (tower {tower}) is {v:.6g} mm, more "
                                f"than {MAX_BACKLASH:g} mm: that is a loose belt or a slipping pulley, not "
                                "backlash; tighten it and measure again")
    return b


def carriage_directions(geometry: DeltaGeometry, commands, *, start=None, start_directions=(-1.0, -1.0, -1.0),
                        tol: float = 1e-9) -> np.ndarray:
    """Which way each carriage last moved when it arrived at each command.

    Parameters
    ----------
    geometry : DeltaGeometry
        The controller's (nominal) geometry: h of the commands.
    commands : (N, 3) array_like
        Commanded positions r^d in the order they were sent [mm] (what the controller got, after
        any compensation).
    start : (3,) array_like or None
        Where the machine was before the first command [mm]; None: unknown, the first command's
        directions are ``start_directions``.
    start_directions : (3,) floats
        Directions before the first move (+1 up, -1 down). Homing runs the carriages up to the
        endstops, so after it the first move goes down: the default (-1, -1, -1) is the direction
        of that first move when ``start`` is None.
    tol : float
        A carriage that moves less than this [mm] keeps its direction.

    Returns
    -------
    (N, 3) ndarray of float
        +1 (the carriage came up) or -1 (down) per command and carriage.

    Examples
    --------
    >>> g = DeltaGeometry()
    >>> r = [[0.0, 0.0, 10.0], [0.0, 0.0, 5.0], [0.0, 0.0, 5.0], [0.0, 0.0, 8.0]]
    >>> carriage_directions(g, r, start=[0.0, 0.0, 100.0]).tolist()[1:]
    [[-1.0, -1.0, -1.0], [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
    """
    r = np.atleast_2d(np.asarray(commands, dtype=float))
    q = carriages_from_position(geometry, r)
    d0 = np.asarray(start_directions, dtype=float).reshape(3)
    if start is None:
        q0 = q[:1]
        first = d0
    else:
        q0 = carriages_from_position(geometry, np.asarray(start, dtype=float).reshape(1, 3))
        first = None
    dq = np.diff(np.concatenate([q0, q]), axis=0)
    step = np.where(np.abs(dq) > tol, np.sign(dq), 0.0)
    if first is not None:
        step[0] = first
    else:
        step[0] = np.where(step[0] != 0, step[0], d0)
    return _fill_forward(step)


def _fill_forward(step: np.ndarray) -> np.ndarray:
    """Replace the zeros of each column by the last non-zero value above (the first row is non-zero)."""
    idx = np.where(step != 0, np.arange(len(step))[:, None], 0)
    np.maximum.accumulate(idx, axis=0, out=idx)
    return np.take_along_axis(step, idx, axis=0)


def position_jacobian(geometry: DeltaGeometry, carriages, step: float = 1e-3) -> np.ndarray:
    """dg/dq of the forward kinematics at (N, 3) carriage positions: (N, 3, 3) [mm/mm].

    ``J[n, k, i]`` is how far the TCP moves along axis k per mm of carriage i, by central
    differences of :func:`pkmcal.kinematics.position_from_carriages` (``step`` [mm]; the
    kinematics is smooth, so the error is of order step^2 times its curvature: below 1e-7).
    """
    q = np.atleast_2d(np.asarray(carriages, dtype=float))
    n = len(q)
    J = np.empty((n, 3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = step
        J[:, :, i] = (position_from_carriages(geometry, q + e) - position_from_carriages(geometry, q - e)) / (2 * step)
    return J


@dataclass
class Backlash:
    """Each carriage's lost motion, as identified (or given), with the geometry it is for.

    Attributes
    ----------
    values : (3,) ndarray
        b_i [mm] of towers A, B, C at the reference heights.
    std : (3,) ndarray or None
        Standard uncertainty of each b_i [mm] (from the fit's covariance); None if given by hand.
    slope : (3,) ndarray
        s_i [mm per mm of carriage height]: b_i(q_i) = b_i + s_i (q_i - reference_i); zeros when
        the fit took b as constant.
    reference : (3,) ndarray
        q_ref,i [mm]: the carriage heights the values refer to (the mean over the readings).
    geometry : DeltaGeometry
        The controller's geometry whose h and g the directions and the correction use.
    z_reference : (3,) ndarray or None
        The carriage directions the z map was measured with: the z scan feeds down onto the
        table at every point, so (-1, -1, -1). None: the z map is at mid-backlash too.
    meta : dict
        Where it came from (session, readings, residual), free JSON data.
    """

    values: np.ndarray
    geometry: DeltaGeometry = field(default_factory=DeltaGeometry)
    std: np.ndarray | None = None
    slope: np.ndarray = field(default_factory=lambda: np.zeros(3))
    reference: np.ndarray = field(default_factory=lambda: np.zeros(3))
    z_reference: np.ndarray | None = field(default_factory=lambda: -np.ones(3))
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.values = check_backlash(self.values, self.meta.get("source", "backlash"))
        self.slope = np.asarray(self.slope, dtype=float).reshape(3)
        self.reference = np.asarray(self.reference, dtype=float).reshape(3)
        if self.std is not None:
            self.std = np.asarray(self.std, dtype=float).reshape(3)
        if self.z_reference is not None:
            self.z_reference = np.asarray(self.z_reference, dtype=float).reshape(3)

    def at(self, carriages) -> np.ndarray:
        """b_i at (N, 3) carriage heights [mm] (the slope applied), clipped to [0, MAX_BACKLASH]: (N, 3)."""
        q = np.atleast_2d(np.asarray(carriages, dtype=float))
        b = self.values + self.slope * (q - self.reference)
        return np.clip(b, 0.0, MAX_BACKLASH)

    def to_dict(self) -> dict:
        """Plain-data form (the ``pkmcal backlash`` JSON file)."""
        return {"format": "pkmcal-backlash", "version": 1, "towers": list(TOWERS),
                "values": self.values.tolist(), "std": None if self.std is None else self.std.tolist(),
                "slope": self.slope.tolist(), "reference": self.reference.tolist(),
                "z_reference": None if self.z_reference is None else self.z_reference.tolist(),
                "geometry": self.geometry.to_dict(), "meta": dict(self.meta)}

    @classmethod
    def from_dict(cls, d, *, source: str = "<dict>") -> "Backlash":
        """The inverse of :meth:`to_dict`; BacklashError naming ``source`` and the field."""
        if not isinstance(d, dict) or d.get("format") != "pkmcal-backlash":
            raise BacklashError(f"{source}: not a pkmcal backlash file (field 'format' must be 'pkmcal-backlash'); "
                                "write one with pkmcal backlash SESSION -o backlash.json")

        def vec(name, default=None):
            v = d.get(name, default)
            if v is None:
                return None
            try:
                a = np.asarray(v, dtype=float).reshape(3)
            except (TypeError, ValueError):
                raise BacklashError(f"{source}: field '{name}' must be 3 numbers (towers A, B, C), got {v!r}") from None
            if not np.isfinite(a).all():
                raise BacklashError(f"{source}: field '{name}' must be finite, got {v!r}")
            return a

        if "values" not in d:
            raise BacklashError(f"{source}: field 'values' (the lost motion per carriage [mm]) is missing")
        try:
            geometry = DeltaGeometry(**d["geometry"]) if isinstance(d.get("geometry"), dict) else DeltaGeometry()
        except (TypeError, ValueError) as exc:
            raise BacklashError(f"{source}: field 'geometry': {exc}") from None
        meta = dict(d.get("meta") or {})
        meta.setdefault("source", source)
        values = d["values"]
        try:
            values = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            raise BacklashError(f"{source}: field 'values' must be 3 numbers [mm], got {values!r}") from None
        check_backlash(values, f"{source}, field 'values'")
        return cls(values=values, geometry=geometry, std=vec("std"), slope=vec("slope", [0, 0, 0]),
                   reference=vec("reference", [0, 0, 0]),
                   z_reference=vec("z_reference") if "z_reference" in d else -np.ones(3), meta=meta)

    def save(self, path) -> None:
        """Write the JSON file atomically."""
        atomic_write(path, json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n")

    @classmethod
    def load(cls, path) -> "Backlash":
        """Read a file written by :meth:`save`; BacklashError naming the file and the field."""
        path = Path(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except UnicodeDecodeError as exc:
            raise BacklashError(f"{path}: not a text (UTF-8) file: {exc}") from None
        except json.JSONDecodeError as exc:
            raise BacklashError(f"{path}: not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
        return cls.from_dict(d, source=str(path))


@dataclass
class BacklashFit:
    """The result of :func:`fit_backlash`.

    Attributes
    ----------
    values, std : (3,) ndarray
        b_i and its standard uncertainty [mm].
    slope, slope_std : (3,) ndarray
        s_i and its uncertainty [mm/mm] (zeros without ``height_slope``).
    reference : (3,) ndarray
        q_ref,i [mm], the mean carriage heights of the readings.
    covariance : (p, p) ndarray
        Covariance of the parameters (b, then s if fitted) [mm^2, ...].
    residual_rms : float
        RMS of the readings about their point means after the fit [mm]: the repeatability.
    readings, points : int
        Readings and grid points used.
    """

    values: np.ndarray
    std: np.ndarray
    slope: np.ndarray
    slope_std: np.ndarray
    reference: np.ndarray
    covariance: np.ndarray
    residual_rms: float
    readings: int
    points: int

    def backlash(self, geometry: DeltaGeometry, *, z_reference=(-1.0, -1.0, -1.0), meta: dict | None = None,
                 clip: bool = False) -> Backlash:
        """The estimate as a :class:`Backlash` (checked: a negative or > 1 mm value is refused, naming
        the carriage; ``clip`` sets a slightly negative estimate, within 3 standard uncertainties of 0,
        to 0 instead)."""
        v = self.values.copy()
        if clip:
            small = (v < 0) & (v > -3 * self.std)
            v[small] = 0.0
        m = {"readings": self.readings, "points": self.points, "residual_rms": self.residual_rms,
             "method": "fit_backlash"}
        m.update(meta or {})
        return Backlash(values=v, geometry=geometry, std=self.std.copy(), slope=self.slope.copy(),
                        reference=self.reference.copy(),
                        z_reference=None if z_reference is None else np.asarray(z_reference, dtype=float),
                        meta=m)


def fit_backlash(point, measured, directions, jacobian, *, carriages=None, height_slope: bool = False) -> BacklashFit:
    """Least-squares lost motion per carriage from direction-split readings.

    Model, per reading n of grid point p(n) and measured axis k:
    ``measured[n, k] = m[p(n), k] - 1/2 sum_i jacobian[n, k, i] d[n, i] b_i(q[n, i]) + noise``,
    with one free mean m per point and axis (the error map, the datum: whatever is the same for
    all readings of a point), b_i(q) = b_i (+ s_i (q - q_ref,i) with ``height_slope``).

    Parameters
    ----------
    point : (N,) array_like of int
        Grid point of each reading.
    measured : (N, K) array_like
        The measured physical coordinates [mm] (K = 2 for the camera's x and y, 3 with z).
    directions : (N, 3) array_like
        Each carriage's direction at the reading (+1 came up, -1 came down):
        :func:`carriage_directions` of the commands in the order they were sent.
    jacobian : (N, K, 3) array_like
        d(measured axis k)/d(carriage i) at the reading [mm/mm]: the rows of
        :func:`position_jacobian` for the measured axes.
    carriages : (N, 3) array_like, optional
        Carriage heights of the readings [mm]; needed with ``height_slope``.
    height_slope : bool
        Fit b_i linearly in the carriage height.

    Returns
    -------
    BacklashFit

    Raises
    ------
    BacklashError
        The readings do not approach the points from both sides (a session without reverse cycles),
        or too few readings; the message says how to measure it.
    """
    p = np.asarray(point, dtype=np.int64).reshape(-1)
    y = np.asarray(measured, dtype=float)
    if y.ndim == 1:
        y = y[:, None]
    d = np.asarray(directions, dtype=float)
    J = np.asarray(jacobian, dtype=float)
    n, K = y.shape
    if p.shape != (n,) or d.shape != (n, 3) or J.shape != (n, K, 3):
        raise ValueError(f"point (N,), measured (N, K), directions (N, 3) and jacobian (N, K, 3) must agree: got "
                         f"{p.shape}, {y.shape}, {d.shape}, {J.shape}")
    ok = np.isfinite(y).all(axis=1) & np.isfinite(d).all(axis=1) & np.isfinite(J).all(axis=(1, 2))
    q = None
    if height_slope:
        if carriages is None:
            raise ValueError("height_slope needs the carriage heights of the readings (carriages=)")
        q = np.asarray(carriages, dtype=float).reshape(n, 3)
        ok &= np.isfinite(q).all(axis=1)
    p, y, d, J = p[ok], y[ok], d[ok], J[ok]
    # Only points with readings from more than one set of directions carry information.
    code = ((d > 0) * np.array([1, 2, 4])).sum(axis=1)
    _, pi = np.unique(p, return_inverse=True)
    lo = np.full(pi.max() + 1 if pi.size else 0, 8)
    hi = np.full_like(lo, -1)
    np.minimum.at(lo, pi, code)
    np.maximum.at(hi, pi, code)
    informative = lo[pi] != hi[pi]
    if informative.sum() < 4:
        raise BacklashError("the backlash cannot be identified from these readings: no grid point was approached "
                            "with its carriages reversed (a session without reverse cycles, or with one cycle); "
                            + HOW_TO_MEASURE)
    keep = informative
    p, y, d, J, pi = p[keep], y[keep], d[keep], J[keep], pi[keep]
    if q is not None:
        q = q[ok][keep]
    _, g = np.unique(pi, return_inverse=True)
    groups = g.max() + 1
    # Regressors: X[n, k, i] = -1/2 J[n, k, i] d[n, i] (and the same times (q - q_ref) for the slope).
    X = -0.5 * J * d[:, None, :]
    ref = np.zeros(3)
    if q is not None:
        ref = q.mean(axis=0)
        X = np.concatenate([X, X * (q - ref)[:, None, :]], axis=2)
    npar = X.shape[2]
    counts = np.bincount(g, minlength=groups).astype(float)

    def demean(a):
        flat = a.reshape(len(a), -1)
        s = np.zeros((groups, flat.shape[1]))
        np.add.at(s, g, flat)
        return (flat - (s / counts[:, None])[g]).reshape(a.shape)

    Xc = demean(X).transpose(1, 0, 2).reshape(K * len(g), npar)
    yc = demean(y).T.reshape(K * len(g))
    A = Xc.T @ Xc
    scale = np.sqrt(np.diag(A))
    if not (scale > 0).all() or np.linalg.cond(A / np.outer(scale, scale)) > 1e10:
        raise BacklashError("the backlash cannot be identified from these readings: the carriages' reversals "
                            "between the cycles do not separate the three carriages (some carriage never "
                            "reverses between readings of a point); " + HOW_TO_MEASURE)
    beta = np.linalg.solve(A, Xc.T @ yc)
    res = yc - Xc @ beta
    dof = len(yc) - npar - K * groups
    if dof < 1:
        raise BacklashError(f"the backlash cannot be identified from {len(p)} readings of {groups} points: too few "
                            "for the fit; " + HOW_TO_MEASURE)
    sigma2 = float(res @ res) / dof
    cov = sigma2 * np.linalg.inv(A)
    std = np.sqrt(np.diag(cov))
    b, sb = beta[:3], std[:3]
    s = beta[3:] if npar > 3 else np.zeros(3)
    ss = std[3:] if npar > 3 else np.zeros(3)
    return BacklashFit(values=b, std=sb, slope=s, slope_std=ss, reference=ref, covariance=cov,
                       residual_rms=float(np.sqrt(sigma2)), readings=int(len(p)), points=int(groups))
