"""The simulated eye-in-hand camera, its lights and the printed chessboard.

The x-y measurement of the paper (section 2.2, Figure 5): a laser pointer on the
tool axis marks the table, a loosely mounted camera on the effector takes two
images at every stop — laser on and LEDs off (the *laser image*), then laser off
and LEDs on (the *LED image*) — and the spot is located relative to the corners
of its containing chessboard square.

:class:`SimCamera` renders those images from the *true* physical state of a
:class:`~pkmcal.sim.world.SimWorld`: the effector where ``world.true_tcp()`` puts
it, the camera on its mount plus a new random shift and tilt at every stop (the
mount is loose on purpose: the method must not depend on the camera pose), the
lights from ``world.outputs``. The image is exact and fast: every pixel's
undistorted ray is computed once per camera, so the lens distortion is built
into the rendering; per image the rays are mapped to board coordinates by one
plane homography and the chessboard is evaluated analytically with box-filtered
(anti-aliased) edges.

The laser light that reaches the camera follows the reflectance under it: on a
black square the spot is dimmer, and a spot straddling an edge looks shifted
toward the white square — the bumps the paper reports in section 4. Set
``LightSpec(bias_free=True)`` to treat the reflectance as uniform for the laser.

Frames: the machine frame (x, y, z) [mm]; board coordinates (u, v) [mm] along
the board's edges from its corner (0, 0), in *nominal* mm (what the square side
says); camera frame as OpenCV's (x right, y down, z along the optical axis).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from pkmcal.common.checks import finite_vector, non_negative, positive, whole
from pkmcal.vision.intrinsics import UNDISTORT_CRITERIA, Intrinsics

__all__ = ["BoardSpec", "CameraSpec", "LightSpec", "CameraPose", "Raster", "raster_for", "render_scene",
           "plane_homography", "board_from_xy", "project_board", "render_calibration_views",
           "render_board_view", "calibration_view_poses"]


def _rot2(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s], [s, c]])


def _rx(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# A camera looking straight down: image x along machine +x, image rows along -y.
_R_DOWN = np.diag([1.0, -1.0, -1.0])


# ================================================================ the board

@dataclass(frozen=True)
class BoardSpec:
    """A printed chessboard lying on the table.

    Attributes
    ----------
    square : float
        Nominal (ground-truth) side of the squares [mm].
    squares : (nx, ny) ints
        Number of squares along u and v. The default 34 x 34 of 10 mm covers the
        paper's workspace circle (radius 127.49 mm) plus the camera's view.
    origin : (x, y) floats
        Machine-frame position of the board corner (u, v) = (0, 0) [mm]. The
        default centres the board on the machine origin, plus a deliberate small
        offset (+1.3, -0.8) mm, as a board laid by hand would be.
    rotation : float
        Angle of the board's u axis from the machine x axis, about z [deg].
    print_scale : (sx, sy) floats
        Printed size / nominal size along u and v (the paper found about 0.97 in y).
    reflectance : (black, white) floats
        Diffuse reflectance of the black and the white squares [0..1].
    margin : float
        Width of the unprinted (white) border around the squares [mm].
    background : float
        Reflectance beyond the margin (the table) [0..1].

    Notes
    -----
    Square (i, j) covers ``i*square <= u < (i+1)*square``, ``j*square <= v <
    (j+1)*square`` and is *white when i + j is even*; square (0, 0) is white.
    A machine point is ``origin + Rot(rotation) @ diag(print_scale) @ (u, v)``.
    """

    square: float = 10.0
    squares: tuple[int, int] = (34, 34)
    origin: tuple[float, float] = (-166.62, -172.87)
    rotation: float = 0.7
    print_scale: tuple[float, float] = (1.0, 1.0)
    reflectance: tuple[float, float] = (0.08, 0.85)
    margin: float = 15.0
    background: float = 0.3

    def __post_init__(self):
        positive(self.square, "board square", unit="mm", hint="the side of a square")
        sq = tuple(int(n) for n in self.squares)
        if len(sq) != 2 or min(sq) < 2:
            raise ValueError(f"board squares must be 2 counts of at least 2, got {self.squares!r}")
        object.__setattr__(self, "squares", sq)
        object.__setattr__(self, "origin", finite_vector(self.origin, "board origin", size=2, unit="mm"))
        ps = finite_vector(self.print_scale, "board print_scale", size=2, hint="along u, v")
        for axis, s in zip("uv", ps):
            positive(s, f"board print_scale along {axis}", hint="printed / nominal size")
        object.__setattr__(self, "print_scale", ps)
        refl = finite_vector(self.reflectance, "board reflectance", size=2, hint="black, white")
        if not all(0.0 <= r <= 1.0 for r in (*refl, self.background)):
            raise ValueError(f"reflectances must lie in [0, 1], got {refl} and background {self.background!r}")
        object.__setattr__(self, "reflectance", refl)
        non_negative(self.margin, "board margin", unit="mm", hint="the white border around the squares")

    @property
    def size(self) -> tuple[float, float]:
        """Nominal extent (u, v) of the squares [mm]."""
        return self.squares[0] * self.square, self.squares[1] * self.square

    @property
    def machine_from_board_matrix(self) -> np.ndarray:
        """(2, 2) linear part A of machine = origin + A @ uv [mm/mm]."""
        return _rot2(self.rotation) @ np.diag(self.print_scale)

    def machine_from_board(self, uv) -> np.ndarray:
        """Machine (x, y) (N, 2) [mm] of board points (N, 2) [nominal mm]."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        return np.asarray(self.origin) + uv @ self.machine_from_board_matrix.T

    def board_from_machine(self, xy) -> np.ndarray:
        """Board (u, v) (N, 2) [nominal mm] of machine points (N, 2) [mm] (x, y used)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=float))[:, :2]
        return (xy - np.asarray(self.origin)) @ np.linalg.inv(self.machine_from_board_matrix).T

    def square_index(self, uv) -> np.ndarray:
        """(N, 2) int indices (i, j) of the squares containing board points (N, 2) [mm]."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        return np.floor(uv / self.square).astype(int)

    def is_white(self, ij) -> np.ndarray:
        """(N,) bool: square (i, j) is white when i + j is even."""
        ij = np.atleast_2d(np.asarray(ij))
        return (ij[:, 0] + ij[:, 1]) % 2 == 0

    def reflectance_at(self, uv) -> np.ndarray:
        """Reflectance (N,) at board points (N, 2) [mm], sharp edges (no filtering).

        Inside the squares: ``reflectance[1]`` (white) where i + j is even,
        ``reflectance[0]`` (black) where odd; white on the margin; ``background`` beyond.
        """
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        black, white = self.reflectance
        out = np.where(self.is_white(self.square_index(uv)), white, black)
        lu, lv = self.size
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < lu) & (uv[:, 1] >= 0) & (uv[:, 1] < lv)
        m = self.margin
        on_sheet = (uv[:, 0] >= -m) & (uv[:, 0] < lu + m) & (uv[:, 1] >= -m) & (uv[:, 1] < lv + m)
        return np.where(inside, out, np.where(on_sheet, white, self.background))

    def square_corners(self, ij) -> np.ndarray:
        """(4, 2) board coordinates [mm] of the corners of square (i, j), counter-clockwise from (i, j)."""
        i, j = (int(n) for n in ij)
        s = self.square
        return np.array([[i, j], [i + 1, j], [i + 1, j + 1], [i, j + 1]], dtype=float) * s


# ================================================================ the camera and the lights

@dataclass(frozen=True)
class CameraSpec:
    """A camera with fixed settings on a loose eye-in-hand mount.

    Attributes
    ----------
    width, height : int
        Image size [px] (the paper's Raspberry Pi camera: 700 x 875).
    fx, fy, cx, cy : float
        Pinhole camera matrix [px]. About 1650 px at the ~83 mm from the camera
        to the spot gives ~20 px/mm, a view of about 35 x 44 mm.
    dist : (k1, k2, p1, p2, k3)
        Lens distortion, OpenCV's model [-].
    mount_offset : (x, y, z)
        Camera centre relative to the TCP, machine axes [mm].
    mount_rotation : (roll, pitch, yaw)
        Camera orientation [deg]: ``R = Rz(yaw) Ry(pitch) Rx(roll) R_down``
        (machine from camera), where R_down looks straight down with image
        columns along +x and rows along -y. A positive pitch tilts the optical
        axis toward -x, i.e. toward the tool axis for a camera at +x.
    jitter_shift : float
        Sigma of the random shift of the camera at each stop, per axis [mm].
    jitter_tilt : float
        Sigma of the random tilt at each stop, about each camera axis [deg].
    noise : float
        Sensor noise sigma [grey levels].
    blur : float
        Optical blur, Gaussian sigma [px]; 0 for none.
    gain : float
        Grey levels per unit radiance (irradiance in units of full LED light x
        reflectance): white paper (0.85) under the LEDs comes out at about 200.
    black_level : float
        Dark offset of the sensor [grey levels].
    frame_time : float
        Simulated time a grab takes (exposure and transfer) [s].
    """

    width: int = 700
    height: int = 875
    fx: float = 1650.0
    fy: float = 1652.0
    cx: float = 351.3
    cy: float = 440.2
    dist: tuple[float, float, float, float, float] = (-0.08, 0.02, 0.0005, -0.0003, 0.0)
    mount_offset: tuple[float, float, float] = (22.0, 0.0, 80.0)
    mount_rotation: tuple[float, float, float] = (0.6, 15.4, 1.2)
    jitter_shift: float = 0.3
    jitter_tilt: float = 0.3
    noise: float = 2.0
    blur: float = 0.8
    gain: float = 225.0
    black_level: float = 3.0
    frame_time: float = 0.6

    def __post_init__(self):
        for name in ("width", "height"):
            object.__setattr__(self, name, whole(getattr(self, name), f"camera {name}", unit="px", minimum=16))
        for name in ("fx", "fy"):
            positive(getattr(self, name), f"camera {name}", unit="px")
        object.__setattr__(self, "dist", finite_vector(self.dist, "camera dist", size=5, hint="k1, k2, p1, p2, k3"))
        object.__setattr__(self, "mount_offset", finite_vector(self.mount_offset, "camera mount_offset", size=3, unit="mm"))
        object.__setattr__(self, "mount_rotation", finite_vector(self.mount_rotation, "camera mount_rotation", size=3,
                                                                unit="deg", hint="roll, pitch, yaw"))
        for name, unit in (("jitter_shift", "mm"), ("jitter_tilt", "deg"), ("noise", "grey levels"), ("blur", "px"),
                           ("gain", "grey levels per unit radiance"), ("black_level", "grey levels"),
                           ("frame_time", "s")):
            non_negative(getattr(self, name), f"camera {name}", unit=unit)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix [px]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def intrinsics(self) -> Intrinsics:
        """The true intrinsics (what a perfect calibration would give)."""
        return Intrinsics(K=self.K, dist=np.array(self.dist), width=self.width, height=self.height)

    @property
    def mount_matrix(self) -> np.ndarray:
        """(3, 3) machine-from-camera rotation of the mount without jitter."""
        roll, pitch, yaw = self.mount_rotation
        return _rz(yaw) @ _ry(pitch) @ _rx(roll) @ _R_DOWN


@dataclass(frozen=True)
class LightSpec:
    """The LEDs, the laser pointer and the room light.

    Irradiances are relative to the full LED light at its brightest.

    Attributes
    ----------
    led : float
        LED irradiance at full output [-] (1.0).
    led_falloff : float
        Relative drop of the LED light from the brightest to the darkest part of
        the image [-]: a gradient plus a radial falloff, fixed to the camera
        because the LEDs ride with it.
    led_gradient_angle : float
        Image direction toward which the LED light falls off [deg], from the
        column (x) axis toward the row (y) axis.
    ambient : float
        Room light reaching the board with the LEDs off [-].
    laser_power : float
        Peak irradiance at the centre of the laser spot [-]; above about 1.25 the
        spot saturates on white squares.
    laser_sigma : float
        Gaussian radius (sigma) of the spot on the table [mm].
    laser_offset : (x, y)
        Where the beam (parallel to the tool z axis) meets the table relative to
        the TCP's (x, y) [mm]: the pointer is never exactly on the tool axis.
    bias_free : bool
        Treat the reflectance as uniform (white) for the laser light, which
        removes the black-square bias (for tests and benchmarks).
    """

    led: float = 1.0
    led_falloff: float = 0.15
    led_gradient_angle: float = 30.0
    ambient: float = 0.07
    laser_power: float = 1.1
    laser_sigma: float = 0.35
    laser_offset: tuple[float, float] = (0.12, -0.08)
    bias_free: bool = False

    def __post_init__(self):
        for name in ("led", "ambient", "laser_power"):
            non_negative(getattr(self, name), f"light {name}", hint="relative to the full LED light")
        if not 0 <= self.led_falloff < 1:
            raise ValueError(f"led_falloff must lie in [0, 1), got {self.led_falloff!r}")
        positive(self.laser_sigma, "laser_sigma", unit="mm", hint="the spot's Gaussian radius on the table")
        object.__setattr__(self, "laser_offset", finite_vector(self.laser_offset, "laser_offset", size=2, unit="mm"))


@dataclass(frozen=True, eq=False)
class CameraPose:
    """Where a camera is: ``X_parent = rotation @ X_camera + centre``.

    Attributes
    ----------
    rotation : (3, 3) float64
        Parent-from-camera rotation (its columns are the camera axes in the parent frame).
    centre : (3,) float64
        Camera centre in the parent frame [mm].
    """

    rotation: np.ndarray
    centre: np.ndarray

    @property
    def optical_axis(self) -> np.ndarray:
        """(3,) unit direction of the optical axis in the parent frame."""
        return self.rotation[:, 2].copy()

    def camera_from_parent(self, points) -> np.ndarray:
        """(N, 3) camera-frame coordinates [mm] of (N, 3) parent-frame points [mm]."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return (p - self.centre) @ self.rotation

    def rvec_tvec(self) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV extrinsics (camera from parent): Rodrigues vector (3,) and translation (3,) [mm]."""
        R = self.rotation.T
        rvec, _ = cv2.Rodrigues(R)
        return rvec.ravel(), -R @ self.centre


# ================================================================ the renderer core

class Raster:
    """Per-camera precomputation: every pixel centre's undistorted normalised ray."""

    def __init__(self, spec: CameraSpec):
        h, w = spec.height, spec.width
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        px = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
        norm = cv2.undistortPoints(px, spec.K, np.array(spec.dist), criteria=UNDISTORT_CRITERIA).reshape(h, w, 2)
        self.xn = np.ascontiguousarray(norm[..., 0], dtype=np.float32)
        self.yn = np.ascontiguousarray(norm[..., 1], dtype=np.float32)
        border = np.concatenate([norm[0], norm[-1], norm[:, 0], norm[:, -1]])
        self.border = np.column_stack([border, np.ones(len(border))])        # (M, 3) float64
        self.centre = np.array([*norm[h // 2, w // 2], 1.0])
        # LED falloff shape: half a linear gradient, half radial, both in [0, 1]
        u = (xs - (w - 1) / 2) / ((w - 1) / 2)
        v = (ys - (h - 1) / 2) / ((h - 1) / 2)
        self.u, self.v = u.astype(np.float32), v.astype(np.float32)

    @functools.lru_cache(maxsize=8)
    def illumination(self, falloff: float, angle: float) -> np.ndarray:
        """(H, W) float32 relative LED irradiance in (1 - falloff, 1]."""
        a = math.radians(angle)
        ramp = self.u * math.cos(a) + self.v * math.sin(a)
        ramp = (ramp - ramp.min()) / max(float(np.ptp(ramp)), 1e-12)
        radial = self.u ** 2 + self.v ** 2
        radial = radial / radial.max()
        return (1.0 - falloff * (0.5 * ramp + 0.5 * radial)).astype(np.float32)


@functools.lru_cache(maxsize=4)
def raster_for(spec: CameraSpec) -> Raster:
    """The :class:`Raster` of a camera, cached: building one undistorts every pixel (~0.1 s)."""
    return Raster(spec)


@njit(cache=True, nogil=True, inline="always")
def _wave(x, neg_k, quarter_k):
    """The +-1 square wave of the phase ``x`` [periods, offset by a quarter period], box-filtered: each
    edge is a linear ramp 2/k periods wide (``neg_k`` = -k, ``quarter_k`` = k/4), which is exactly a pixel
    footprint's average over a straight edge. float32 in and out, each step rounded as numpy rounds it (the
    float32 steps in float32, the products with the float64 slope in float64, then to float32)."""
    x = x - np.float32(np.floor(x))
    x = abs(x - np.float32(0.5))
    x = np.float32(np.float64(x) * neg_k)
    x = np.float32(np.float64(x) + quarter_k)
    if x > 1.0:
        x = np.float32(1.0)
    if x < -1.0:
        x = np.float32(-1.0)
    return x


@njit(cache=True, nogil=True)
def _checker(tu, tv, neg_ku, quarter_ku, neg_kv, quarter_kv, scale, bias):
    """In place in ``tu`` (flat float32): ``_wave(tu) * _wave(tv) * scale + bias``, in one
    pass instead of eleven array passes; float32 ``scale`` and ``bias`` (numpy's float32 steps with Python
    float scalars): equal to the numpy steps bit for bit (tests/sim/test_camera_kernel.py)."""
    for i in range(tu.size):
        r = _wave(tu[i], neg_ku, quarter_ku) * _wave(tv[i], neg_kv, quarter_kv)
        tu[i] = r * scale + bias


def _soft_inside(x: np.ndarray, lo: float, hi: float, width: float) -> np.ndarray:
    """(H, W) float32 fraction of each pixel's footprint ``width`` inside [lo, hi]."""
    d = np.minimum(x - lo, hi - x)
    d *= 1.0 / max(width, 1e-9)
    d += 0.5
    np.clip(d, 0.0, 1.0, out=d)
    return d


def _homography_apply(H: np.ndarray, pts_h: np.ndarray) -> np.ndarray:
    q = pts_h @ H.T
    return q[:, :2] / q[:, 2:3]


def _reflectance(raster: Raster, board: BoardSpec, board_from_norm: np.ndarray):
    """Anti-aliased board reflectance seen by every pixel.

    Returns
    -------
    refl : (H, W) float32
    H_loc : (3, 3) homography normalised -> board coordinates shifted by ``offset``
    offset : (2,) [mm] a whole number of pattern periods subtracted from (u, v)
        (keeps float32 exact far from the board corner)
    footprint : (2,) pixel footprint along u and v near the image centre [mm/px]
    """
    H = np.asarray(board_from_norm, dtype=float)
    s = board.square
    period = 2.0 * s
    uc = _homography_apply(H, raster.centre[None, :])[0]
    offset = period * np.round(uc / period)
    T = np.array([[1.0, 0, -offset[0]], [0, 1.0, -offset[1]], [0, 0, 1.0]])
    H_loc = T @ H
    # footprint of one pixel, from the Jacobian at the image centre
    p = raster.centre
    den0 = H_loc[2] @ p
    uv0 = (H_loc[:2] @ p) / den0
    J = (H_loc[:2, :2] - np.outer(uv0, H_loc[2, :2])) / den0          # d(u,v)/d(xn,yn)
    fx_inv = raster.xn[0, 1] - raster.xn[0, 0]                          # ~1/fx
    fy_inv = raster.yn[1, 0] - raster.yn[0, 0]
    footprint = np.abs(J[:, 0]) * abs(fx_inv) + np.abs(J[:, 1]) * abs(fy_inv)

    xn, yn = raster.xn, raster.yn
    den = cv2.addWeighted(xn, float(H_loc[2, 0]), yn, float(H_loc[2, 1]), float(H_loc[2, 2]))
    np.reciprocal(den, out=den)
    # phase in periods, shifted by a quarter so that square centres fall on 1/4 and 3/4
    a = H_loc[0] / period + 0.25 * H_loc[2]
    b = H_loc[1] / period + 0.25 * H_loc[2]
    tu = cv2.addWeighted(xn, float(a[0]), yn, float(a[1]), float(a[2]))
    tu *= den
    tv = cv2.addWeighted(xn, float(b[0]), yn, float(b[1]), float(b[2]))
    tv *= den
    black, white = board.reflectance
    lu, lv = board.size
    ou, ov = offset
    buv = _homography_apply(H, raster.border)
    edges = buv[:, 0].min() < 0 or buv[:, 1].min() < 0 or buv[:, 0].max() > lu or buv[:, 1].max() > lv
    if edges:
        # Past the outermost squares the sheet is white: evaluate the pattern at
        # coordinates clamped half a footprint inside the squares, so that the
        # outer squares reach the border with their own colour, and blend to
        # white with the (box-filtered) inside mask below.
        hu, hv = 0.5 * footprint[0], 0.5 * footprint[1]
        np.clip(tu, (hu - ou) / period + 0.25, (lu - hu - ou) / period + 0.25, out=tu)
        np.clip(tv, (hv - ov) / period + 0.25, (lv - hv - ov) / period + 0.25, out=tv)
    # a box-filtered edge ramps over one footprint: slope 2 / footprint in units of S per mm; the product
    # of the two waves is +1 on white (i + j even), -1 on black (_wave, compiled in one pass)
    ku = np.float64(4.0 * s / max(footprint[0], 1e-9))
    kv = np.float64(4.0 * s / max(footprint[1], 1e-9))
    tu = np.ascontiguousarray(tu)
    _checker(tu.reshape(-1), np.ascontiguousarray(tv).reshape(-1), -ku, 0.25 * ku, -kv, 0.25 * kv,
             np.float32(0.5 * (white - black)), np.float32(0.5 * (white + black)))
    refl = tu
    if edges:
        m = board.margin
        u = cv2.addWeighted(xn, float(H_loc[0, 0]), yn, float(H_loc[0, 1]), float(H_loc[0, 2]))
        u *= den
        v = cv2.addWeighted(xn, float(H_loc[1, 0]), yn, float(H_loc[1, 1]), float(H_loc[1, 2]))
        v *= den
        inside = _soft_inside(u, -ou, lu - ou, footprint[0]) * _soft_inside(v, -ov, lv - ov, footprint[1])
        refl = white + (refl - white) * inside
        sheet = (_soft_inside(u, -m - ou, lu + m - ou, footprint[0])
                 * _soft_inside(v, -m - ov, lv + m - ov, footprint[1]))
        refl = (board.background + (refl - board.background) * sheet).astype(np.float32)
    return refl, H_loc, offset, footprint


def project_board(spec: CameraSpec, board_from_norm: np.ndarray, uv) -> np.ndarray:
    """(N, 2) pixel positions (with distortion) of board points (N, 2) [mm]."""
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    n = _homography_apply(np.linalg.inv(board_from_norm), np.column_stack([uv, np.ones(len(uv))]))
    pts = np.column_stack([n, np.ones(len(n))]).reshape(-1, 1, 3)
    px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), spec.K, np.array(spec.dist))
    return px.reshape(-1, 2)


def render_scene(spec: CameraSpec, board: BoardSpec, board_from_norm: np.ndarray, irradiance,
                 rng: np.random.Generator, spot: dict | None = None) -> np.ndarray:
    """The renderer core: an 8-bit image of a board seen through a plane homography.

    Parameters
    ----------
    board_from_norm : (3, 3)
        Homography from undistorted normalised camera coordinates to board (u, v) [mm].
    irradiance : (H, W) float32 or float
        Light on the board (relative to full LED light) as seen at each pixel.
    spot : dict, optional
        The laser: ``uv`` (2,) centre [mm], ``sigma`` [mm], ``power`` peak
        irradiance, ``bias_free`` bool.
    """
    raster = raster_for(spec)
    refl, H_loc, offset, footprint = _reflectance(raster, board, board_from_norm)
    img = refl * irradiance if isinstance(irradiance, np.ndarray) else refl * np.float32(irradiance)
    if spot is not None and spot["power"] > 0:
        _add_spot(spec, board, board_from_norm, raster, refl, img, H_loc, offset, footprint, spot)
    img *= np.float32(spec.gain)
    img += np.float32(spec.black_level)
    if spec.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), spec.blur, borderType=cv2.BORDER_REFLECT)
    if spec.noise > 0:
        # OpenCV's generator is four times faster than numpy's here; seeding it
        # from ``rng`` for every frame keeps the images reproducible
        noise = np.empty_like(img)
        cv2.setRNGSeed(int(rng.integers(0, 2 ** 31 - 1)))
        cv2.randn(noise, 0.0, float(spec.noise))
        img += noise
    np.maximum(img, 0.0, out=img)
    return cv2.convertScaleAbs(img)        # rounds and saturates at 255


def _add_spot(spec, board, board_from_norm, raster, refl, img, H_loc, offset, footprint, spot):
    sigma = float(spot["sigma"])
    centre_uv = np.asarray(spot["uv"], dtype=float)
    px = project_board(spec, board_from_norm, centre_uv[None, :])[0]
    sx, sy = board.print_scale
    mm_per_px = min(footprint[0] * sx, footprint[1] * sy)
    r = int(math.ceil(5.0 * sigma / max(mm_per_px, 1e-9))) + 3
    x0, x1 = max(int(px[0]) - r, 0), min(int(px[0]) + r + 1, spec.width)
    y0, y1 = max(int(px[1]) - r, 0), min(int(px[1]) + r + 1, spec.height)
    if x0 >= x1 or y0 >= y1:
        return
    xn = raster.xn[y0:y1, x0:x1].astype(np.float64)
    yn = raster.yn[y0:y1, x0:x1].astype(np.float64)
    den = H_loc[2, 0] * xn + H_loc[2, 1] * yn + H_loc[2, 2]
    du = (H_loc[0, 0] * xn + H_loc[0, 1] * yn + H_loc[0, 2]) / den - (centre_uv[0] - offset[0])
    dv = (H_loc[1, 0] * xn + H_loc[1, 1] * yn + H_loc[1, 2]) / den - (centre_uv[1] - offset[1])
    # the spot is round on the table, i.e. in printed (physical) mm
    g = np.exp(-((du * sx) ** 2 + (dv * sy) ** 2) / (2.0 * sigma * sigma))
    r_laser = board.reflectance[1] if spot["bias_free"] else refl[y0:y1, x0:x1]
    img[y0:y1, x0:x1] += (spot["power"] * g * r_laser).astype(np.float32)


def plane_homography(pose: CameraPose, plane_z: float = 0.0, tilt_x: float = 0.0,
                      tilt_y: float = 0.0) -> np.ndarray:
    """(3, 3) homography normalised camera coords -> parent (x, y) of the plane
    z = plane_z + tan(tilt_x) x + tan(tilt_y) y hit by each ray."""
    n = np.array([-math.tan(math.radians(tilt_x)), -math.tan(math.radians(tilt_y)), 1.0])
    C = np.asarray(pose.centre, dtype=float)
    k = plane_z - n @ C
    M = np.vstack([C[0] * n + k * np.array([1.0, 0, 0]), C[1] * n + k * np.array([0, 1.0, 0]), n])
    return M @ pose.rotation


def board_from_xy(board: BoardSpec) -> np.ndarray:
    """(3, 3) homography: machine (x, y) [mm] -> board (u, v) [mm] of the printed board."""
    Ainv = np.linalg.inv(board.machine_from_board_matrix)
    H = np.eye(3)
    H[:2, :2] = Ainv
    H[:2, 2] = -Ainv @ np.asarray(board.origin)
    return H


# ================================================================ calibration views

def render_board_view(camera: CameraSpec, board: BoardSpec, pose: CameraPose, rng: np.random.Generator,
                      lights: LightSpec | None = None) -> np.ndarray:
    """An LED-lit image of ``board`` lying flat at z = 0 seen from ``pose``.

    ``pose`` is the camera in the frame where the board's (x, y) are given by
    ``board.machine_from_board`` (for a calibration board with origin (0, 0) and
    rotation 0, the board frame itself). Returns a (height, width) uint8 image.
    """
    lights = lights or LightSpec()
    raster = raster_for(camera)
    irr = raster.illumination(lights.led_falloff, lights.led_gradient_angle) * np.float32(lights.led)
    irr = irr + np.float32(lights.ambient)
    H = board_from_xy(board) @ plane_homography(pose)
    return render_scene(camera, board, H, irr, rng)


def calibration_view_poses(camera: CameraSpec, n_views: int, pattern_size, square: float,
                           rng: np.random.Generator, *, max_tilt: float = 35.0,
                           fill: tuple[float, float] = (0.5, 0.85), max_tries: int = 200):
    """Varied camera poses that see a whole calibration board, and that board.

    The board has (cols+1) x (rows+1) squares of ``square`` mm and a white
    margin of one square; it lies at z = 0 with its corner at the origin.

    Returns
    -------
    poses : list of CameraPose (board frame)
    board : BoardSpec
    """
    cols, rows = (int(n) for n in pattern_size)
    n_views = whole(n_views, "n_views", minimum=1)
    board = BoardSpec(square=square, squares=(cols + 1, rows + 1), origin=(0.0, 0.0), rotation=0.0,
                      margin=square, background=0.3)
    lu, lv = board.size
    m = board.margin
    outline = np.array([[-m, -m], [lu + m, -m], [lu + m, lv + m], [-m, lv + m]])
    extent = max(lu, lv) + 2 * m
    f = 0.5 * (camera.fx + camera.fy)
    smaller = min(camera.width, camera.height)
    poses = []
    for _ in range(n_views):
        for _try in range(max_tries):
            a, b = rng.uniform(-max_tilt, max_tilt, 2)
            yaw = rng.uniform(-30.0, 30.0)
            R = _rz(yaw) @ _rx(a) @ _ry(b) @ _R_DOWN
            d = f * extent / (rng.uniform(*fill) * smaller)
            target = np.array([lu / 2, lv / 2, 0.0]) + np.r_[rng.normal(0.0, 0.1 * extent, 2), 0.0]
            pose = CameraPose(rotation=R, centre=target - d * R[:, 2])
            if pose.centre[2] <= 0:
                continue
            H = plane_homography(pose)
            # every corner of the sheet in front of the camera and inside the image
            cam = pose.camera_from_parent(np.column_stack([outline, np.zeros(4)]))
            if np.any(cam[:, 2] <= 0):
                continue
            px = project_board(camera, H, outline)
            if np.all((px[:, 0] > 8) & (px[:, 0] < camera.width - 9) & (px[:, 1] > 8)
                      & (px[:, 1] < camera.height - 9)):
                poses.append(pose)
                break
        else:
            raise RuntimeError(f"could not find a pose that sees the whole {cols} x {rows} board with "
                               f"{square} mm squares; use smaller squares or a smaller fill")
    return poses, board


def render_calibration_views(camera_spec, n_views: int = 15, pattern_size=(9, 6), square: float = 3.0,
                             rng: np.random.Generator | None = None, *, lights=None,
                             max_tilt: float = 35.0, fill: tuple[float, float] = (0.5, 0.85)) -> list[np.ndarray]:
    """Photos of a small calibration chessboard taken by a simulated camera.

    The same renderer as the measurement images, so
    calibrating on these recovers the simulated camera's K and distortion.

    Parameters
    ----------
    camera_spec : pkmcal.sim.camera.CameraSpec
        The camera (intrinsics, sensor noise, blur).
    n_views : int
        Number of images.
    pattern_size : (cols, rows)
        Inner corners of the board (it has (cols+1) x (rows+1) squares and a
        white margin of one square).
    square : float
        Square side [mm].
    rng : numpy.random.Generator
        Poses and sensor noise.
    lights : pkmcal.sim.camera.LightSpec, optional
        LED illumination (its uneven falloff is kept).
    max_tilt : float
        Largest tilt of the board about its x and y axes [deg].
    fill : (lo, hi)
        Range of the board's apparent size as a fraction of the image's smaller side.

    Returns
    -------
    list of (height, width) uint8 images
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    poses, board = calibration_view_poses(camera_spec, n_views, pattern_size, square, rng,
                                          max_tilt=max_tilt, fill=fill)
    return [render_board_view(camera_spec, board, pose, rng, lights=lights) for pose in poses]
