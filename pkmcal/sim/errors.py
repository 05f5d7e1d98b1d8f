"""Non-geometric error terms: smooth displacement fields over the workspace.

No delta kinematic model contains these (frame warp, rod bending, rail waviness,
belt pitch errors). They are what a modeless calibration can catch and a
model-based one cannot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Bump", "Wave", "ErrorField"]


@dataclass(frozen=True)
class Bump:
    """A Gaussian bump of displacement.

    Parameters
    ----------
    center : (2,) floats
        Bump centre (x, y) [mm].
    sigma : float
        Width (standard deviation) [mm].
    amplitude : (3,) floats
        Peak displacement (dx, dy, dz) [mm].
    """

    center: tuple[float, float]
    sigma: float
    amplitude: tuple[float, float, float]

    def displacement(self, xy: np.ndarray) -> np.ndarray:
        d2 = ((xy - np.asarray(self.center)) ** 2).sum(axis=1)
        w = np.exp(-0.5 * d2 / self.sigma ** 2)
        return w[:, None] * np.asarray(self.amplitude)


@dataclass(frozen=True)
class Wave:
    """A plane wave of displacement, ``amplitude * sin(2 pi s / wavelength + phase)``.

    Parameters
    ----------
    direction : float
        Direction of propagation in the x-y plane [deg from +x].
    wavelength : float
        [mm].
    phase : float
        [deg].
    amplitude : (3,) floats
        (dx, dy, dz) [mm].
    """

    direction: float
    wavelength: float
    phase: float
    amplitude: tuple[float, float, float]

    def displacement(self, xy: np.ndarray) -> np.ndarray:
        a = np.radians(self.direction)
        s = xy[:, 0] * np.cos(a) + xy[:, 1] * np.sin(a)
        w = np.sin(2 * np.pi * s / self.wavelength + np.radians(self.phase))
        return w[:, None] * np.asarray(self.amplitude)


@dataclass(frozen=True)
class ErrorField:
    """Sum of bumps and waves: a displacement (N, 3) [mm] at positions (N, 2|3) [mm]."""

    bumps: tuple[Bump, ...] = field(default_factory=tuple)
    waves: tuple[Wave, ...] = field(default_factory=tuple)

    def displacement(self, points) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points, dtype=float))
        xy = p[:, :2]
        out = np.zeros((len(p), 3))
        for term in (*self.bumps, *self.waves):
            out += term.displacement(xy)
        return out

    def to_dict(self) -> dict:
        return {
            "bumps": [{"center": list(b.center), "sigma": b.sigma, "amplitude": list(b.amplitude)}
                      for b in self.bumps],
            "waves": [{"direction": w.direction, "wavelength": w.wavelength, "phase": w.phase,
                       "amplitude": list(w.amplitude)} for w in self.waves],
        }
