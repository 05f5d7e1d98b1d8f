"""A simulated flatbed scanner: the engraved sheet as a greyscale image.

Frames. The glass frame ``g`` [mm] has its origin at the scan area's top-left
corner, x along the sensor line (image columns) and y along the carriage travel
(image rows, downwards). The scanner's own geometry error maps the glass to the
scan: ``s = D g`` with ``D = [[sx, k], [0, sy]]`` (scale per axis and the skew
``k = tan(skew)`` of the carriage direction), and the scan's pixel (column, row)
covers ``s`` in ``[c, c + 1) * 25.4 / dpi``; pixel centres, OpenCV's integer
pixel coordinates, are at ``(c + 0.5) * 25.4 / dpi`` mm.

The landscape sheet lies on the portrait glass turned a quarter turn clockwise
(as seen in the scan): its machine +x edge runs down the image, its machine +y
edge to the right, so the corner that lay at the machine's front-left (-x, -y)
is at the top-left of the scan. ``upside_down=True`` turns it 180 degrees.

The image is rendered in strips of float32 (the full A4 at 1200 dpi is
9921 x 14031 pixels, 139 MB as uint8), the marks in small patches around each.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from pkmcal.common.checks import positive
from pkmcal.sim.engrave import MarkSet, SheetSpec, mark_darkness, reference_marks, rotation_matrix

__all__ = ["ScannerSpec", "ScanTruth", "scan_sheet", "reference_target", "scan_reference", "DUST_NONE"]

MM_PER_INCH = 25.4
DUST_NONE = np.zeros((0, 3))
# The sheet as it lies on the glass, seen in the scan: a quarter turn clockwise.
# g = QUARTER @ h maps sheet x (machine x) down the image and sheet y to the right.
QUARTER = np.array([[0.0, 1.0], [1.0, 0.0]])


@dataclass(frozen=True)
class ScannerSpec:
    """A flatbed scanner (CIS sensor, white lid).

    Parameters
    ----------
    dpi : int
        Resolution [dots per inch]; the paper scans at 1200.
    area : (2,) floats
        Scanned area (width along the sensor, length along the carriage) [mm].
    scale : (2,) floats
        The scanner's own scale error per axis (sensor, carriage): 1.0004 = 0.04 % long.
    skew : float
        Angle of the carriage travel from the sensor's normal [deg].
    blur : float
        Standard deviation of the optics' point spread [mm].
    white : float
        Grey level of a perfect white reflector.
    unevenness : float
        Relative amplitude of the uneven white along the sensor (and a third of
        it along the carriage).
    noise : float
        Sensor noise standard deviation [grey levels].
    lid : float
        Reflectance of the lid, seen where the sheet does not cover the glass.
    placement : (2,) floats
        Mean offset of the sheet's corner from the glass corner [mm] (pushed to the corner).
    placement_jitter : float
        Standard deviation of the placement offset [mm].
    rotation_jitter : float
        Standard deviation of the sheet's angle on the glass [deg].
    """

    dpi: int = 1200
    area: tuple[float, float] = (210.0, 297.0)
    scale: tuple[float, float] = (1.0004, 0.99955)
    skew: float = 0.02
    blur: float = 0.025
    white: float = 242.0
    unevenness: float = 0.008
    noise: float = 1.5
    lid: float = 0.86
    placement: tuple[float, float] = (0.6, 0.6)
    placement_jitter: float = 0.25
    rotation_jitter: float = 0.15

    def __post_init__(self):
        positive(self.dpi, "scanner dpi", hint="dots per inch, e.g. 1200")
        object.__setattr__(self, "area", tuple(float(v) for v in self.area))
        object.__setattr__(self, "scale", tuple(float(v) for v in self.scale))
        object.__setattr__(self, "placement", tuple(float(v) for v in self.placement))

    @property
    def distortion(self) -> np.ndarray:
        """D (2, 2): scan mm from glass mm (y down)."""
        sx, sy = self.scale
        return np.array([[sx, np.tan(np.radians(self.skew)) * sy], [0.0, sy]])

    @property
    def shape(self) -> tuple[int, int]:
        """Image (height, width) [px]."""
        px = MM_PER_INCH / self.dpi
        return int(round(self.area[1] / px)), int(round(self.area[0] / px))

    def replace(self, **changes) -> "ScannerSpec":
        return replace(self, **changes)


@dataclass
class ScanTruth:
    """Ground truth of one simulated scan (tests and benchmarks only).

    Attributes
    ----------
    centers_px : (K, 2) ndarray
        True centre of every mark in OpenCV pixel coordinates (column, row).
    centers_mm : (K, 2) ndarray
        The same in scan mm, ``(px + 0.5) * 25.4 / dpi``.
    on_image : (K,) bool
        Mark centre inside the image.
    scan_from_sheet : (2, 3) ndarray
        Affine map sheet mm -> scan mm (placement and scanner distortion).
    distortion : (2, 2) ndarray
        The scanner's D.
    rotation : float
        Sheet angle on the glass [deg] (180 added when upside down).
    upside_down : bool
    dpi : float
    dust_mm : (J, 3) ndarray
        Dust specks: scan mm (x, y) and diameter [mm].
    """

    centers_px: np.ndarray
    centers_mm: np.ndarray
    on_image: np.ndarray
    scan_from_sheet: np.ndarray
    distortion: np.ndarray
    rotation: float
    upside_down: bool
    dpi: float
    dust_mm: np.ndarray = field(default_factory=lambda: DUST_NONE.copy())

    def scan_mm_from_sheet(self, h) -> np.ndarray:
        """(N, 2) sheet mm -> (N, 2) scan mm."""
        h = np.atleast_2d(np.asarray(h, dtype=float))
        return h @ self.scan_from_sheet[:, :2].T + self.scan_from_sheet[:, 2]


def _placement(sheet: SheetSpec, scanner: ScannerSpec, rng, upside_down: bool, placement):
    """glass = G h + g0: the sheet's pose on the glass."""
    if placement is None:
        ang = float(rng.normal(0.0, scanner.rotation_jitter))
        off = np.asarray(scanner.placement) + rng.normal(0.0, scanner.placement_jitter, 2)
    else:
        ang, off = float(placement[0]), np.asarray(placement[1], dtype=float)
    M = QUARTER.copy()
    c = np.zeros(2)
    if upside_down:
        M = -M
        c = np.array([sheet.size[1], sheet.size[0]])
    R = rotation_matrix(ang)
    G = R @ M
    g0 = R @ c + off
    return G, g0, ang + (180.0 if upside_down else 0.0)


def _lowres_field(sheet_poly_px, shape, q, sheet: SheetSpec, scanner: ScannerSpec, rng):
    """Reflectance on a coarse grid (q pixels per cell): sheet with its texture, the lid, the shadow
    along the sheet's edge. float32 (H/q + 3, W/q + 3)."""

    H, W = shape
    hl, wl = H // q + 3, W // q + 3
    tex = rng.standard_normal((hl, wl), dtype=np.float32)
    tex = cv2.GaussianBlur(tex, (0, 0), 0.8)
    tex *= np.float32(sheet.texture / max(float(tex.std()), 1e-6))
    # Signed distance to the sheet outline (positive inside) on the coarse grid [px].
    cols = (np.arange(wl, dtype=np.float32) + 0.5) * q - 0.5
    rows = (np.arange(hl, dtype=np.float32) + 0.5) * q - 0.5
    d = np.full((hl, wl), np.inf, dtype=np.float32)
    poly = np.asarray(sheet_poly_px)
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    for i in range(4):
        a, b = poly[i], poly[(i + 1) % 4]
        t = (b - a) / np.linalg.norm(b - a)
        n = (np.array([-t[1], t[0]]) * np.sign(area2)).astype(np.float32)   # inward normal
        de = n[0] * cols[None, :] + (n[1] * rows[:, None] - np.float32(n @ a))
        np.minimum(d, de, out=d)
        del de
    # in place from here on: the coarse grid is a sixth of the image in area, a float32 each
    d *= np.float32(MM_PER_INCH / scanner.dpi)                      # distance [mm]
    shadow = d / np.float32(0.06)
    np.square(shadow, out=shadow)
    shadow *= np.float32(-0.5)
    np.exp(shadow, out=shadow)
    shadow *= np.float32(0.22)
    d /= np.float32(0.05)
    d += np.float32(0.5)
    np.clip(d, 0, 1, out=d)                                         # inside: 0 on the lid, 1 on the sheet
    tex += np.float32(1.0)
    tex *= np.float32(sheet.reflectance)
    tex -= np.float32(scanner.lid)
    tex *= d
    tex += np.float32(scanner.lid)
    tex -= shadow
    return tex


def _strip_field(low, q, r0, r1, W):
    """Rows r0:r1 of the coarse field, bilinearly upsampled exactly as a full-image resize would."""

    b0 = max(r0 // q - 1, 0)
    b1 = min(r1 // q + 2, low.shape[0])
    block = low[b0:b1]
    up = cv2.resize(block, (block.shape[1] * q, block.shape[0] * q), interpolation=cv2.INTER_LINEAR)
    return up[r0 - q * b0:r1 - q * b0, :W]


def _patches(marks: MarkSet, A_px, b_px, blur_px, shape, dust_px, batch: int = 128):
    """Darkness patches (row0, col0, float32 array) of every mark and dust speck, sorted by row0.

    Marks are rendered in batches of similar size on one common patch grid each
    (sheet offsets are affine in the pixel grid), supersampled, then blurred by
    the optics' point spread.
    """

    H, W = shape
    out = []
    Ainv = np.linalg.inv(A_px)
    px_mm = 1.0 / np.sqrt(abs(np.linalg.det(A_px)))
    ss = 3 if px_mm > 0.06 else 2 if px_mm > 0.03 else 1
    if len(marks):
        centers = marks.center @ A_px.T + b_px - 0.5
        # the outline's radius factor is at most 1 + the sum of the harmonics' amplitudes
        amp = np.hypot(marks.harmonics[..., 0], marks.harmonics[..., 1]).sum(axis=1)
        reach = marks.radius * (1.0 + amp) / px_mm + 3.5 * blur_px + 2
        inside = (centers[:, 0] + reach > 0) & (centers[:, 0] - reach < W) & (centers[:, 1] + reach > 0) & \
                 (centers[:, 1] - reach < H)
        todo = np.flatnonzero(inside)
        todo = todo[np.argsort(reach[todo])]
        sub = (np.arange(ss, dtype=np.float64) + 0.5) / ss - 0.5
        for b0 in range(0, len(todo), batch):
            ks = todo[b0:b0 + batch]
            R = int(np.ceil(reach[ks].max()))
            n = 2 * R + 1
            g = (np.arange(-R, R + 1)[:, None] + sub[None, :]).ravel()          # pixel offsets, supersampled
            gx, gy = np.meshgrid(g, g, indexing="xy")
            # sheet offset = Ainv (pixel-continuous - b) - center, pixel-continuous = origin + grid + 0.5
            org = np.round(centers[ks]).astype(np.int64)                         # patch centre pixels
            base = (org + 0.5 - b_px) @ Ainv.T - marks.center[ks]               # (B, 2)
            dxg = (Ainv[0, 0] * gx + Ainv[0, 1] * gy).astype(np.float32)
            dyg = (Ainv[1, 0] * gx + Ainv[1, 1] * gy).astype(np.float32)
            dx = dxg[None] + base[:, 0, None, None].astype(np.float32)
            dy = dyg[None] + base[:, 1, None, None].astype(np.float32)
            dark = mark_darkness(marks, ks, dx, dy)
            dark = dark.reshape(len(ks), n, ss, n, ss).mean(axis=(2, 4)).astype(np.float32)
            for j, kk in enumerate(ks):
                d = dark[j]
                if blur_px > 0.3:
                    d = cv2.GaussianBlur(d, (0, 0), blur_px, borderType=cv2.BORDER_CONSTANT)
                out.append((int(org[j, 1]) - R, int(org[j, 0]) - R, d))
    for x, y, dia, depth in dust_px:
        rpx = 0.5 * dia
        reach = rpx + 3.5 * blur_px + 3
        c0, c1 = int(np.floor(x - reach)), int(np.ceil(x + reach)) + 1
        r0, r1 = int(np.floor(y - reach)), int(np.ceil(y + reach)) + 1
        if c1 <= 0 or r1 <= 0 or c0 >= W or r0 >= H:
            continue
        yy, xx = np.mgrid[r0:r1, c0:c1].astype(np.float32)
        dist = np.hypot(xx - np.float32(x), yy - np.float32(y))
        dark = (depth * np.clip(rpx - dist + 0.5, 0, 1)).astype(np.float32)
        if blur_px > 0.3:
            dark = cv2.GaussianBlur(dark, (0, 0), blur_px, borderType=cv2.BORDER_CONSTANT)
        out.append((r0, c0, dark))
    out.sort(key=lambda p: p[0])
    return out


def _dust(dust, rng, scanner: ScannerSpec):
    """Dust specks as (J, 4): scan mm x, y, diameter [mm], darkness."""
    if dust is None:
        return np.zeros((0, 4))
    if np.isscalar(dust):
        n = int(dust)
        xy = rng.uniform(0, 1, (n, 2)) * np.asarray(scanner.area)
        dia = np.exp(rng.uniform(np.log(0.03), np.log(0.25), n))
        return np.column_stack([xy, dia, rng.uniform(0.3, 0.8, n)])
    d = np.asarray(dust, dtype=float)
    if d.ndim != 2 or d.shape[1] not in (3, 4):
        raise ValueError(f"dust must be a count or (J, 3) rows of scan x, y and diameter [mm] "
                         f"(optionally a 4th column: darkness), got shape {d.shape}")
    if d.shape[1] == 3:
        d = np.column_stack([d, np.full(len(d), 0.7)])
    return d


def scan_sheet(sheet: SheetSpec, marks: MarkSet, scanner: ScannerSpec | None = None,
               rng: np.random.Generator | None = None, *, upside_down: bool = False, dust=None,
               placement=None, strip: int = 512) -> tuple[np.ndarray, ScanTruth]:
    """Scan the sheet: a greyscale image and the truth of where every mark is in it.

    Parameters
    ----------
    sheet : SheetSpec
    marks : MarkSet
        Marks in sheet coordinates.
    scanner : ScannerSpec, optional
    rng : numpy.random.Generator, optional
        Placement on the glass, paper texture, dust and sensor noise (default seed 0).
    upside_down : bool
        The sheet lies on the glass turned 180 degrees from the expected placement.
    dust : int or (J, 3|4) array_like, optional
        A number of random dust specks, or specks at scan (x, y) [mm] with
        diameter [mm] (and darkness).
    placement : (angle [deg], (2,) offset [mm]), optional
        The sheet's pose on the glass instead of a random one.
    strip : int
        Rows rendered at a time.

    Returns
    -------
    image : (H, W) uint8 ndarray
    truth : ScanTruth
    """
    scanner = scanner or ScannerSpec()
    rng = rng if rng is not None else np.random.default_rng(0)
    H, W = scanner.shape
    dpi = float(scanner.dpi)
    k_px = dpi / MM_PER_INCH
    D = scanner.distortion
    G, g0, total_angle = _placement(sheet, scanner, rng, upside_down, placement)
    # scan mm = D (G h + g0); pixel-continuous = k_px * scan mm
    A_mm, b_mm = D @ G, D @ g0
    A_px, b_px = k_px * A_mm, k_px * b_mm
    corners = np.array([[0, 0], [sheet.size[0], 0], [sheet.size[0], sheet.size[1]], [0, sheet.size[1]]])
    poly_px = corners @ A_px.T + b_px - 0.5
    q = max(1, int(round((MM_PER_INCH / 200.0) * k_px)))
    low = _lowres_field(poly_px, (H, W), q, sheet, scanner, rng)
    dust_mm = _dust(dust, rng, scanner)
    dust_px = np.column_stack([dust_mm[:, :2] * k_px - 0.5, dust_mm[:, 2] * k_px, dust_mm[:, 3]]) \
        if len(dust_mm) else np.zeros((0, 4))
    blur_px = scanner.blur * k_px
    patches = _patches(marks, A_px, b_px, blur_px, (H, W), dust_px)
    starts = np.array([p[0] for p in patches], dtype=np.int64)
    ends = np.array([p[0] + p[2].shape[0] for p in patches], dtype=np.int64)
    # The uneven white: the sensor's response along the line, the lamp's drift along the carriage.
    x = np.linspace(0.0, 1.0, W)
    y = np.linspace(0.0, 1.0, H)
    col_gain = np.ones(W)
    row_gain = np.ones(H)
    for j in range(1, 4):
        col_gain += scanner.unevenness / j * np.sin(2 * np.pi * j * x + rng.uniform(0, 2 * np.pi))
        row_gain += scanner.unevenness / (3 * j) * np.sin(np.pi * j * y + rng.uniform(0, 2 * np.pi))
    col_gain = (scanner.white * col_gain).astype(np.float32)
    row_gain = row_gain.astype(np.float32)
    image = np.empty((H, W), dtype=np.uint8)
    max_h = max((p[2].shape[0] for p in patches), default=0)
    noise = np.float32(scanner.noise)
    for r0 in range(0, H, strip):
        r1 = min(r0 + strip, H)
        f = _strip_field(low, q, r0, r1, W)
        f *= col_gain[None, :]
        f *= row_gain[r0:r1, None]
        lo = np.searchsorted(starts, r0 - max_h, side="left")
        hi = np.searchsorted(starts, r1, side="left")
        for i in range(lo, hi):
            if ends[i] <= r0:
                continue
            pr0, pc0, dark = patches[i]
            a0, a1 = max(pr0, r0), min(pr0 + dark.shape[0], r1)
            c0, c1 = max(pc0, 0), min(pc0 + dark.shape[1], W)
            if a1 <= a0 or c1 <= c0:
                continue
            f[a0 - r0:a1 - r0, c0:c1] *= 1.0 - dark[a0 - pr0:a1 - pr0, c0 - pc0:c1 - pc0]
        if noise > 0:
            f += noise * rng.standard_normal(f.shape, dtype=np.float32)
        np.clip(f + np.float32(0.5), 0, 255, out=f)
        image[r0:r1] = f.astype(np.uint8)
    centers_mm = marks.center @ A_mm.T + b_mm if len(marks) else np.zeros((0, 2))
    centers_px = centers_mm * k_px - 0.5
    on = (centers_px[:, 0] >= 0) & (centers_px[:, 0] <= W - 1) & (centers_px[:, 1] >= 0) & \
         (centers_px[:, 1] <= H - 1)
    truth = ScanTruth(centers_px, centers_mm, on, np.column_stack([A_mm, b_mm]), D, total_angle,
                      bool(upside_down), dpi, dust_mm[:, :3].copy())
    return image, truth


def reference_target(pitch: float = 10.0, shape: tuple[int, int] = (28, 20)) -> np.ndarray:
    """A precise dot grid (a glass grid scale): (nx * ny, 2) points [mm], from (0, 0).

    Parameters
    ----------
    pitch : float
        Dot spacing [mm].
    shape : (nx, ny)
        Dots along x and y.
    """
    i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="xy")
    return np.column_stack([i.ravel(), j.ravel()]).astype(float) * float(pitch)


def scan_reference(scanner: ScannerSpec | None = None, rng: np.random.Generator | None = None, *,
                   pitch: float = 10.0, shape: tuple[int, int] = (28, 20), dot: float = 0.4,
                   placement=None) -> tuple[np.ndarray, np.ndarray, ScanTruth]:
    """Scan a precise reference dot grid with the same scanner, for :func:`pkmcal.vision.engraved.calibrate_scanner`.

    The target (white, dots exact to the micrometre) lies on the glass like a
    sheet; its dots are centred on it.

    Returns
    -------
    image : (H, W) uint8
    reference_points : (K, 2) ndarray
        The dots in the target's own frame [mm] (what its certificate states).
    truth : ScanTruth
    """
    scanner = scanner or ScannerSpec()
    pts = reference_target(pitch, shape)
    span = pts.max(axis=0)
    size = (float(scanner.area[1]) - 2.0, float(scanner.area[0]) - 2.0)
    offset = 0.5 * (np.asarray(size) - span)
    sheet = SheetSpec(size=size, offset=(0.0, 0.0), rotation=0.0, reflectance=0.97, texture=0.003)
    image, truth = scan_sheet(sheet, reference_marks(pts + offset, diameter=dot), scanner, rng,
                              placement=placement)
    return image, pts, truth
