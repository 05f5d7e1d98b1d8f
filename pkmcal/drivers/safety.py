"""Safety checks between the procedures and a real machine.

Two independent guards stand between a target and the motors:

- the **envelope** (:class:`Envelope`): the volume the machine may be sent to,
  taken from the rig file (a cylinder about the delta's axis: a radius in x-y
  and a z range). A controller checks every *final* command against it before
  a single byte is written, so neither a wrong grid nor a wrong compensation can
  drive the effector into the frame;
- the **correction limit** (:class:`SafeCompensatedMachine`,
  :func:`check_compensation`): a compensation moves a command by at most a few
  millimetres (the paper's largest errors are about 2.7 mm). A command that
  differs from its target by more than ``max_correction`` comes from a corrupt
  or wrong compensation file and is refused, naming the target and the size.
"""

from __future__ import annotations

import numpy as np

from pkmcal.common.checks import positive
from pkmcal.drivers.base import CompensatedMachine, DeviceError

__all__ = ["Envelope", "EnvelopeError", "CorrectionError", "SafeCompensatedMachine", "check_compensation",
           "correction_size"]


class EnvelopeError(DeviceError, ValueError):
    """A command outside the machine's envelope; nothing was sent."""


class CorrectionError(DeviceError, ValueError):
    """A compensated command differs from its target by more than the allowed correction."""


def _fmt_point(p) -> str:
    p = np.asarray(p, dtype=float).reshape(-1)
    return "(" + ", ".join(f"{v:.3f}" for v in p) + ")"


class Envelope:
    """The volume a machine may be commanded to: a vertical cylinder about its axis.

    Parameters
    ----------
    radius : float
        Largest distance of a command from the machine axis (x, y) = (0, 0) in
        the x-y plane [mm], > 0. Use the machine's safe reach, which must exceed
        the measurement grid by the largest correction a compensation may add.
    z_min, z_max : float
        Allowed range of the commanded z [mm], z_min < z_max.

    Raises
    ------
    ValueError
        Non-finite or inconsistent limits.
    """

    def __init__(self, radius: float, z_min: float, z_max: float):
        try:
            radius, z_min, z_max = float(radius), float(z_min), float(z_max)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"envelope limits must be numbers [mm]: {exc}") from None
        radius = positive(radius, "envelope radius", unit="mm")
        if not (np.isfinite(z_min) and np.isfinite(z_max) and z_min < z_max):
            raise ValueError(f"envelope z range must be finite with z_min < z_max [mm], got "
                             f"z_min={z_min!r}, z_max={z_max!r}")
        self.radius = radius
        self.z_min = z_min
        self.z_max = z_max

    def __repr__(self) -> str:
        return f"Envelope(radius={self.radius:g}, z_min={self.z_min:g}, z_max={self.z_max:g})"

    def to_dict(self) -> dict:
        return {"radius": self.radius, "z_min": self.z_min, "z_max": self.z_max}

    @classmethod
    def from_dict(cls, d: dict) -> "Envelope":
        return cls(d["radius"], d["z_min"], d["z_max"])

    def contains(self, points, tol: float = 1e-9) -> np.ndarray:
        """Whether points lie in the envelope.

        Parameters
        ----------
        points : (N, 3) or (3,) array_like
            Commands (x, y, z) [mm].
        tol : float
            Absolute tolerance [mm] on every limit.

        Returns
        -------
        inside : (N,) or () ndarray of bool
            False for non-finite points.
        """
        p = np.asarray(points, dtype=float)
        with np.errstate(invalid="ignore"):
            r = np.hypot(p[..., 0], p[..., 1])
            ok = (r <= self.radius + tol) & (p[..., 2] >= self.z_min - tol) & (p[..., 2] <= self.z_max + tol)
        return ok & np.isfinite(p).all(axis=-1)

    def check(self, point, *, what: str = "command") -> np.ndarray:
        """Raise :class:`EnvelopeError` unless ``point`` lies in the envelope.

        Parameters
        ----------
        point : (3,) array_like
            A command (x, y, z) [mm].
        what : str
            What the point is, for the message (e.g. ``"move to grid point 12"``).

        Returns
        -------
        point : (3,) ndarray
            The checked point as floats.
        """
        try:
            p = np.asarray(point, dtype=float).reshape(3)
        except (TypeError, ValueError):
            raise EnvelopeError(f"{what} {point!r} refused: not a position (x, y, z) [mm]; nothing was "
                                "sent") from None
        if not np.isfinite(p).all():
            raise EnvelopeError(f"{what} {p.tolist()} refused: not a finite position; nothing was sent")
        r = float(np.hypot(p[0], p[1]))
        tol = 1e-9
        if r > self.radius + tol:
            raise EnvelopeError(
                f"{what} {_fmt_point(p)} refused: it lies {r:.3f} mm from the machine axis, outside the "
                f"envelope radius {self.radius:g} mm; nothing was sent. Check the grid and the compensation, "
                "or the envelope in the rig file.")
        if p[2] < self.z_min - tol:
            raise EnvelopeError(
                f"{what} {_fmt_point(p)} refused: z {p[2]:.3f} mm is below the envelope's z_min "
                f"{self.z_min:g} mm; nothing was sent. Check the grid height and the compensation, or the "
                "envelope in the rig file.")
        if p[2] > self.z_max + tol:
            raise EnvelopeError(
                f"{what} {_fmt_point(p)} refused: z {p[2]:.3f} mm is above the envelope's z_max "
                f"{self.z_max:g} mm; nothing was sent. Check the retreat height, or the envelope in the rig "
                "file.")
        return p


def correction_size(commands, targets) -> np.ndarray:
    """Euclidean size |command - target| of corrections (N,) [mm]; inf where not finite."""
    d = np.linalg.norm(np.atleast_2d(np.asarray(commands, dtype=float))
                       - np.atleast_2d(np.asarray(targets, dtype=float)), axis=1)
    return np.where(np.isfinite(d), d, np.inf)


class SafeCompensatedMachine(CompensatedMachine):
    """A :class:`~pkmcal.drivers.CompensatedMachine` that refuses implausible corrections.

    Every ``move_to(target)`` computes the compensated command, and refuses
    it (:class:`CorrectionError`, nothing sent) when ``|command - target|``
    exceeds ``max_correction`` or is not finite: a compensation that moves a
    command by centimetres is corrupt, not a calibration. When an ``envelope``
    is given the command is also checked against it here (the G-code
    controllers check their own envelope as well).

    Parameters
    ----------
    machine : Machine
    compensation : Compensation
        Anything with ``command_from_physical(targets (N, 3), extrapolate=) -> (N, 3)``.
    max_correction : float
        Largest allowed correction [mm] (default 4 mm: above the paper's
        largest error per axis, 2.7 mm, which combined over x, y and z reaches about 3.2 mm).
    extrapolate : bool
        Passed to the compensation.
    envelope : Envelope, optional
    """

    def __init__(self, machine, compensation, *, max_correction: float = 4.0, extrapolate: bool = False,
                 envelope: Envelope | None = None):
        super().__init__(machine, compensation, extrapolate=extrapolate)
        self.max_correction = positive(max_correction, "max_correction", unit="mm")
        self.envelope = envelope

    def command_for(self, target) -> np.ndarray:
        """The checked command (3,) [mm] for a physical target (3,) [mm]."""
        t = np.asarray(target, dtype=float).reshape(3)
        cmd = np.asarray(self.compensation.command_from_physical(t[None, :], extrapolate=self.extrapolate),
                         dtype=float).reshape(-1, 3)[0]
        size = float(correction_size(cmd, t)[0])
        if size > self.max_correction:
            shown = "not finite" if not np.isfinite(size) else f"{size:.3f} mm"
            raise CorrectionError(
                f"compensated command {_fmt_point(cmd)} for target {_fmt_point(t)} refused: its correction "
                f"is {shown}, more than max_correction {self.max_correction:g} mm; nothing was sent. The "
                "compensation file is corrupt or belongs to another machine: check it with "
                "pkmcal.drivers.safety.check_compensation.")
        if self.envelope is not None:
            self.envelope.check(cmd, what=f"compensated command for target {_fmt_point(t)}")
        return cmd

    def move_to(self, commanded, *, speed: float | None = None) -> None:
        target = np.asarray(commanded, dtype=float).reshape(3)
        cmd = self.command_for(target)
        self.inner.move_to(cmd, speed=speed)
        self._target = target


def check_compensation(compensation, region_points, max_correction: float = 4.0, *, envelope=None,
                       extrapolate: bool = False, source: str | None = None) -> float:
    """Validate a whole compensation at load time.

    Evaluates the compensation at ``region_points`` (typically a dense grid of
    its region) and refuses it if any correction is not finite or larger than
    ``max_correction``, or (with ``envelope``) if any command leaves the
    envelope.

    Parameters
    ----------
    compensation : Compensation
    region_points : (N, 3) array_like
        Physical targets [mm] to check.
    max_correction : float
        Largest allowed |command - target| [mm].
    envelope : Envelope, optional
    extrapolate : bool
        Passed to ``command_from_physical``.
    source : str, optional
        Where the compensation came from (file name), for the message.

    Returns
    -------
    float
        The largest correction found [mm].

    Raises
    ------
    CorrectionError
        Naming the worst target, its correction and how many targets fail.
    EnvelopeError
        A command outside the envelope.
    """
    limit = positive(max_correction, "max_correction", unit="mm")
    t = np.atleast_2d(np.asarray(region_points, dtype=float))
    if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
        raise ValueError(f"region_points must have shape (N, 3) with N >= 1 [mm], got shape {np.shape(region_points)}")
    cmd = np.asarray(compensation.command_from_physical(t, extrapolate=extrapolate), dtype=float).reshape(t.shape)
    size = correction_size(cmd, t)
    where = f"compensation {source}" if source else "the compensation"
    bad = np.flatnonzero(size > limit)
    if bad.size:
        i = int(bad[np.argmax(size[bad])])
        shown = "not finite" if not np.isfinite(size[i]) else f"{size[i]:.3f} mm"
        raise CorrectionError(
            f"{where} refused: {bad.size} of {len(t)} checked target(s) get a correction above max_correction "
            f"{limit:g} mm; the worst, target #{i} {_fmt_point(t[i])}, gets {shown} (command "
            f"{_fmt_point(cmd[i])}). The file is corrupt or belongs to another machine; re-run the "
            "calibration or load the right file.")
    if envelope is not None:
        out = np.flatnonzero(~envelope.contains(cmd))
        if out.size:
            i = int(out[0])
            envelope.check(cmd[i], what=f"{where}: command for target #{i} {_fmt_point(t[i])} "
                                        f"({out.size} of {len(t)} outside)")
    return float(size.max())
