"""The simulated laser engraving: burns on a sheet of cardboard lying on the table.

The world records every switch-on of the laser output with where the tool
really was (:attr:`pkmcal.sim.world.SimWorld.burns`); :func:`burn_marks` turns
those records into marks in the sheet's own frame, and
:func:`pkmcal.sim.scanner.scan_sheet` renders the sheet as a flatbed scanner
sees it.

The burn model: a Gaussian beam of 1/e^2 radius ``w`` (growing with defocus
as ``w0 * sqrt(1 + (dz / z_R)^2)``) deposits a dose whose peak over the
paper's charring threshold is ``F0``; the paper chars where the dose exceeds
the threshold, a disc of radius ``w * sqrt(ln(F0) / 2)``, darker where the
dose is higher. Each mark has a seeded random dose (power jitter), darkness,
a slightly irregular outline (harmonics 2 to 5 of its radius, which move its
centroid by well under a micrometre) and a char texture.

Frames: sheet coordinates ``h`` [mm] run from the sheet corner that lay at
the machine's front-left (-x, -y), ``h_x`` along the 297 mm edge (machine x),
``h_y`` along the 210 mm edge (machine y).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pkmcal.common.checks import finite_vector, positive

__all__ = ["SheetSpec", "BurnSpec", "MarkSet", "burn_marks", "mark_darkness", "reference_marks", "rotation_matrix"]

N_HARMONICS = 4          # outline harmonics k = 2 .. 5
N_SPECKLE = 6            # plane waves of the char texture


def rotation_matrix(deg: float) -> np.ndarray:
    """(2, 2) rotation by ``deg`` [deg], counter-clockwise: a sheet's or a scan's in-plane turn."""
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


@dataclass(frozen=True)
class SheetSpec:
    """A sheet of thin cardboard on the machine table.

    Parameters
    ----------
    size : (2,) floats
        (length along machine x, width along machine y) [mm]; A4 landscape.
    offset : (2,) floats
        Machine (x, y) of the sheet centre [mm]: it is laid by hand, a few mm off.
    rotation : float
        Angle of the sheet's long edge from the machine x axis [deg].
    reflectance : float
        Paper white as a fraction of the scanner's white reference.
    texture : float
        Relative standard deviation of the paper texture (fibres, sizing).
    thickness : float
        [mm]; the sheet surface lies this far above the table.
    """

    size: tuple[float, float] = (297.0, 210.0)
    offset: tuple[float, float] = (2.4, -1.7)
    rotation: float = 0.5
    reflectance: float = 0.955
    texture: float = 0.012
    thickness: float = 0.3

    def __post_init__(self):
        size = finite_vector(self.size, "sheet size", size=2, unit="mm", hint="length along x, width along y")
        for label, v in zip(("length", "width"), size):
            positive(v, f"sheet {label}", unit="mm")
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "offset", tuple(float(v) for v in self.offset))
        positive(self.reflectance, "sheet reflectance", maximum=1,
                 hint="paper white as a fraction of the scanner's white reference")

    def sheet_from_machine(self, xy) -> np.ndarray:
        """(N, 2) machine x-y [mm] -> (N, 2) sheet coordinates [mm]."""
        p = np.atleast_2d(np.asarray(xy, dtype=float))[:, :2]
        return (p - np.asarray(self.offset)) @ rotation_matrix(self.rotation) + 0.5 * np.asarray(self.size)

    def machine_from_sheet(self, h) -> np.ndarray:
        """(N, 2) sheet coordinates [mm] -> (N, 2) machine x-y [mm]."""
        q = np.atleast_2d(np.asarray(h, dtype=float)) - 0.5 * np.asarray(self.size)
        return q @ rotation_matrix(self.rotation).T + np.asarray(self.offset)

    def replace(self, **changes) -> "SheetSpec":
        return replace(self, **changes)


@dataclass(frozen=True)
class BurnSpec:
    """A diode laser on thin cardboard.

    Parameters
    ----------
    diameter : float
        Mark diameter at the reference dose, in focus [mm].
    dose_ratio : float
        Peak dose over the charring threshold at the reference dose (> 1).
    reference_power : float
        Laser output (0-1) of the reference dose.
    reference_dwell : float
        Burn time of the reference dose [s].
    rayleigh : float
        Rayleigh length of the focused beam [mm]: the beam widens with defocus.
    darkness : float
        Reflectance lost where the paper is fully charred (0-1).
    power_jitter, darkness_jitter : float
        Relative standard deviation of each mark's dose and darkness.
    irregularity : float
        Standard deviation of each outline harmonic (k = 2 to 5), relative to the radius.
    speckle : float
        Relative amplitude of the char texture inside a mark.
    """

    diameter: float = 0.35
    dose_ratio: float = 4.0
    reference_power: float = 1.0
    reference_dwell: float = 0.05
    rayleigh: float = 4.0
    darkness: float = 0.75
    power_jitter: float = 0.05
    darkness_jitter: float = 0.05
    irregularity: float = 0.03
    speckle: float = 0.06

    def __post_init__(self):
        positive(self.diameter, "burn diameter", unit="mm", hint="at the reference dose, in focus")
        if not self.dose_ratio > 1:
            raise ValueError(f"burn dose_ratio must be > 1 (the reference dose must char the paper), "
                             f"got {self.dose_ratio!r}")
        positive(self.darkness, "burn darkness", maximum=1, hint="the reflectance lost where fully charred")

    @property
    def waist(self) -> float:
        """1/e^2 beam radius in focus [mm] that gives ``diameter`` at the reference dose."""
        return 0.5 * self.diameter / np.sqrt(0.5 * np.log(self.dose_ratio))


@dataclass
class MarkSet:
    """Marks on a sheet, one row each.

    Attributes
    ----------
    center : (K, 2) ndarray
        Mark centre in sheet coordinates [mm]: where the beam axis was.
    peak : (K,) ndarray
        Peak dose over the charring threshold (> 1).
    width : (K,) ndarray
        1/e^2 beam radius at the sheet [mm].
    darkness : (K,) ndarray
        Reflectance lost where fully charred.
    harmonics : (K, 4, 2) ndarray
        Outline harmonics k = 2..5: (cos, sin) coefficients, relative to the radius.
    speckle : (K,) ndarray
        Char texture amplitude.
    seed : (K,) ndarray of int
        Seed of each mark's texture (the texture is fixed to the sheet).
    source : (K,) ndarray of int
        Index of the burn record each mark came from (-1: none).
    """

    center: np.ndarray
    peak: np.ndarray
    width: np.ndarray
    darkness: np.ndarray
    harmonics: np.ndarray
    speckle: np.ndarray
    seed: np.ndarray
    source: np.ndarray = field(default=None)

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=float).reshape(-1, 2)
        k = len(self.center)
        if self.source is None:
            self.source = np.full(k, -1, dtype=int)

    def __len__(self) -> int:
        return len(self.center)

    @property
    def radius(self) -> np.ndarray:
        """(K,) charred radius [mm] (of the round outline)."""
        return self.width * np.sqrt(0.5 * np.log(np.maximum(self.peak, 1.0)))

    def subset(self, index) -> "MarkSet":
        """The marks at ``index`` (int array or bool mask)."""
        return MarkSet(self.center[index], self.peak[index], self.width[index], self.darkness[index],
                       self.harmonics[index], self.speckle[index], self.seed[index], self.source[index])

    @classmethod
    def concatenate(cls, sets) -> "MarkSet":
        sets = list(sets)
        return cls(*(np.concatenate([getattr(s, f) for s in sets]) for f in
                     ("center", "peak", "width", "darkness", "harmonics", "speckle", "seed", "source")))


def burn_marks(burns, sheet: SheetSpec, spec: BurnSpec | None = None,
               rng: np.random.Generator | None = None) -> MarkSet:
    """Turn the world's burn records into marks on the sheet.

    Parameters
    ----------
    burns : sequence of dict
        :attr:`SimWorld.burns` records (``tcp``, ``end_tcp``, ``power``,
        ``duration``, ``table_z``); a record still on (duration None) is skipped.
        A burn during which the tool moved becomes a row of dots along the path.
    sheet : SheetSpec
    spec : BurnSpec, optional
    rng : numpy.random.Generator, optional
        Source of the mark-to-mark variation (default: seed 0).

    Returns
    -------
    MarkSet
        One mark per burn that chars the paper, ``source`` = index of its burn.
        Burns too weak to char the paper leave no mark.
    """
    spec = spec or BurnSpec()
    rng = rng if rng is not None else np.random.default_rng(0)
    w0 = spec.waist
    centers, doses, widths, src = [], [], [], []
    ref = spec.reference_power * spec.reference_dwell
    for i, b in enumerate(burns):
        if b.get("duration") is None:
            continue
        dose = float(b["power"]) * float(b["duration"]) / ref
        a = np.asarray(b["tcp"], dtype=float)
        e = np.asarray(b["end_tcp"] if b.get("end_tcp") is not None else a, dtype=float)
        n = max(1, int(np.ceil(np.linalg.norm(e[:2] - a[:2]) / (0.25 * w0))))
        for t in (np.arange(n) + 0.5) / n if n > 1 else (0.0,):
            p = a + t * (e - a)
            dz = p[2] - float(b["table_z"]) - sheet.thickness
            w = w0 * np.sqrt(1.0 + (dz / spec.rayleigh) ** 2)
            centers.append(p[:2])
            doses.append(dose / n)
            widths.append(w)
            src.append(i)
    k = len(centers)
    if k == 0:
        return MarkSet(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, N_HARMONICS, 2)),
                       np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=int))
    doses = np.asarray(doses) * np.exp(rng.normal(0.0, spec.power_jitter, k))
    widths = np.asarray(widths)
    peak = spec.dose_ratio * doses * (w0 / widths) ** 2
    darkness = np.clip(spec.darkness * (1.0 + rng.normal(0.0, spec.darkness_jitter, k)), 0.05, 0.98)
    harmonics = rng.normal(0.0, spec.irregularity, (k, N_HARMONICS, 2))
    seeds = rng.integers(0, 2 ** 62, k)
    marks = MarkSet(sheet.sheet_from_machine(np.asarray(centers)), peak, widths, darkness, harmonics,
                    np.full(k, spec.speckle), seeds, np.asarray(src, dtype=int))
    return marks.subset(marks.peak > 1.0)


def reference_marks(points, diameter: float = 0.4, darkness: float = 0.8) -> MarkSet:
    """Perfect round dots (a printed or chrome-on-glass reference target) at (K, 2) sheet points [mm]."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    k = len(pts)
    # A steep profile: a high dose ratio gives a hard-edged disc of the given diameter.
    ratio = 50.0
    w = 0.5 * diameter / np.sqrt(0.5 * np.log(ratio))
    return MarkSet(pts, np.full(k, ratio), np.full(k, w), np.full(k, darkness), np.zeros((k, N_HARMONICS, 2)),
                   np.zeros(k), np.arange(k, dtype=np.int64), np.arange(k))


def _speckle_waves(seed: int) -> np.ndarray:
    """(N_SPECKLE, 3) plane waves (kx, ky [rad/mm], phase) of a mark's char texture."""
    r = np.random.default_rng(int(seed))
    lam = r.uniform(0.03, 0.08, N_SPECKLE)
    ang = r.uniform(0, 2 * np.pi, N_SPECKLE)
    ph = r.uniform(0, 2 * np.pi, N_SPECKLE)
    return np.stack([2 * np.pi * np.cos(ang) / lam, 2 * np.pi * np.sin(ang) / lam, ph], axis=1)


def mark_darkness(marks: MarkSet, k, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Reflectance loss of marks ``k`` at sheet offsets (dx, dy) [mm] from their centres.

    Parameters
    ----------
    marks : MarkSet
    k : int or (B,) array of int
        The mark(s).
    dx, dy : ndarray
        Offsets in sheet coordinates [mm]: any shape for one mark, (B, ...) for B marks.

    Returns
    -------
    darkness : ndarray, the shape of ``dx``, in [0, 1)
    """
    single = np.ndim(k) == 0
    k = np.atleast_1d(np.asarray(k, dtype=np.int64))
    dx = np.asarray(dx)
    dy = np.asarray(dy)
    if single:
        dx, dy = dx[None], dy[None]
    extra = (1,) * (dx.ndim - 1)
    dt = dx.dtype if dx.dtype in (np.float32, np.float64) else np.float64

    def col(a):
        return np.asarray(a, dtype=dt).reshape((-1,) + extra)

    r2 = dx * dx + dy * dy
    h = marks.harmonics[k]
    if np.any(h):
        # cos and sin of k * theta by the angle-addition recurrence (no trigonometry per pixel)
        inv = 1.0 / np.sqrt(r2 + dt.type(1e-12))
        c1, s1 = dx * inv, dy * inv
        ck, sk = c1 * c1 - s1 * s1, 2 * c1 * s1
        rho = 1.0 + col(h[:, 0, 0]) * ck + col(h[:, 0, 1]) * sk
        for j in range(1, h.shape[1]):
            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
            rho += col(h[:, j, 0]) * ck + col(h[:, j, 1]) * sk
        r2 = r2 / (rho * rho)
    ratio = col(marks.peak[k]) * np.exp(-2.0 * r2 / col(marks.width[k] ** 2))
    # Char density grows with the dose above threshold and saturates.
    dark = col(marks.darkness[k]) * (1.0 - np.exp(-np.maximum(ratio - 1.0, 0.0) / dt.type(1.5)))
    sp = marks.speckle[k]
    if np.any(sp > 0):
        waves = np.stack([_speckle_waves(sd) for sd in marks.seed[k]])     # (B, N_SPECKLE, 3)
        tex = np.zeros_like(dx)
        for j in range(N_SPECKLE):
            tex += np.cos(col(waves[:, j, 0]) * dx + col(waves[:, j, 1]) * dy + col(waves[:, j, 2]))
        dark = dark * (1.0 + col(sp) * tex / dt.type(np.sqrt(0.5 * N_SPECKLE)))
    out = np.clip(dark, 0.0, 0.99)
    return out[0] if single else out
