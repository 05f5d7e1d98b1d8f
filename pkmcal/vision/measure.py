"""One x-y measurement: the laser spot in the local chessboard frame.

At every grid point the camera takes a laser image (laser on, LEDs off) and an
LED image (laser off, LEDs on) (paper, section 2.2). :func:`measure_point`
finds the chessboard corners in the LED image and the spot in the laser image,
removes the lens distortion from those pixel positions (not from the images:
too slow), fits the homography from the corners to the board's ground-truth
squares, and maps the spot into the *local* board frame: millimetres from the
corner labelled (0, 0), along the board's u and v axes.

No hand-eye calibration is needed: the homography is fitted anew in every
image, so a loose camera mount does not matter. Which board square the spot is
in is not decided here; it follows from the commanded position later
(:mod:`pkmcal.vision.datum`). What is measured is the spot's position inside
its square (``fraction``) and that square's colour.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit

from pkmcal.common.checks import positive
from pkmcal.vision.corners import Corners, DetectionFailure, as_gray, detect_corners_opencv, detect_corners_paper
from pkmcal.vision.spot import Spot, locate_spot_threshold, locate_spot_weighted

__all__ = ["DARK_LEVEL", "SATURATED_FRACTION", "LocalMeasurement", "check_led_image", "measure_point"]

#: An LED image whose 98th percentile is below this is dark [DN].
DARK_LEVEL = 40.0
#: An LED image with more than this fraction of its pixels at >= 250 DN is saturated [-].
SATURATED_FRACTION = 0.05


@dataclass
class LocalMeasurement:
    """The laser spot of one grid point, in the local lattice frame of the board.

    Attributes
    ----------
    spot_local : (2,) ndarray
        Spot position [mm] in the local lattice frame: corner label (0, 0) at
        (0, 0) mm, +i (label) along +u, +j along +v, ``square`` mm per label.
    square_index : tuple of int
        Local lattice index (qi, qj) of the square that contains the spot.
    fraction : (2,) ndarray
        Spot position inside that square [mm], each in [0, square).
    square_is_white : bool
        Colour of the containing square, read from the LED image.
    homography : (3, 3) ndarray
        Undistorted image px -> local board mm (normalised, ``H[2, 2] = 1``).
    n_corners : int
        Corners used for the homography.
    reproj_rms_px : float
        RMS reprojection error of the corners through the homography [px]
        (undistorted pixels when intrinsics are given).
    detector : str
        ``"opencv"``, ``"opencv-seeded"`` or ``"paper"``.
    locator : str
        The spot method, e.g. ``"gauss-reflectance"`` or ``"threshold"``.
    quality : dict
        Diagnostics: ``spot_px`` (2,) [px] (distorted), ``spot_undistorted_px``,
        ``corners_px`` (N, 2), ``labels`` (N, 2), ``square_corners_detected``
        (0 to 4), ``spot`` (the Spot's quality dict), ``corners`` (the Corners'
        quality dict), ``spot_peak`` [DN], ``spot_saturated_px``, ``led_p98`` [DN].
    """

    spot_local: np.ndarray
    square_index: tuple[int, int]
    fraction: np.ndarray
    square_is_white: bool
    homography: np.ndarray
    n_corners: int
    reproj_rms_px: float
    detector: str
    locator: str
    quality: dict = field(default_factory=dict)


def _hist_levels(gray: np.ndarray) -> dict:
    """Levels of an image from a 4x-subsampled histogram: mean, p05, p50, p95, p98 [DN], saturated fraction."""
    out = np.empty(6)
    _levels_kernel(gray, 4, out)
    return {"p05": out[0], "p50": out[1], "p95": out[2], "p98": out[3], "mean": out[4], "saturated_fraction": out[5]}


@njit(cache=True, nogil=True)
def _levels_kernel(gray, step, out):
    """:func:`_hist_levels` compiled: the histogram of every ``step``-th pixel in each direction;
    the percentiles found as calcHist + cumsum + searchsorted find them (the share in float32,
    compared in float64); out = (p05, p50, p95, p98, mean, saturated fraction)."""
    # Four partial histograms, one per pixel column modulo 4: neighbouring pixels of one grey level
    # would otherwise wait on each other's increment of the same bin.
    part = np.zeros((4, 256), np.int64)
    h, w = gray.shape
    for i in range(0, h, step):
        k = 0
        for j in range(0, w, step):
            part[k, gray[i, j]] += 1
            k = (k + 1) & 3
    hist = np.zeros(256, np.int64)
    for v in range(256):
        hist[v] = part[0, v] + part[1, v] + part[2, v] + part[3, v]
    total = 0
    for v in range(256):
        total += hist[v]
    n32 = np.float32(max(total, 1))
    ks = (0.05, 0.5, 0.95, 0.98)
    for m in range(4):
        out[m] = 256.0
    c = np.float32(0.0)
    s = 0.0
    sat = 0
    for v in range(256):
        c += np.float32(hist[v])
        share = np.float64(c / n32)
        for m in range(4):
            if out[m] == 256.0 and share >= ks[m]:
                out[m] = v
        s += hist[v] * v
        if v >= 250:
            sat += hist[v]
    out[4] = s / max(total, 1)
    out[5] = sat / max(total, 1)


def check_led_image(led_image) -> dict:
    """Exposure checks of an LED image before any detection.

    Parameters
    ----------
    led_image : (H, W) ndarray of uint8

    Returns
    -------
    dict
        Levels ``mean``, ``p05``, ``p50``, ``p95``, ``p98`` [DN] and ``saturated_fraction``.

    Raises
    ------
    DetectionFailure
        ``"dark_image"`` when the 98th percentile is below :data:`DARK_LEVEL`;
        ``"saturated_image"`` when more than :data:`SATURATED_FRACTION` of the
        pixels are at 250 DN or more.
    """
    gray = as_gray(led_image, "led_image")
    lv = _hist_levels(gray)
    if lv["p98"] < DARK_LEVEL:
        raise DetectionFailure("dark_image", f"the LED image is dark (mean {lv['mean']:.1f} DN, 98th percentile "
                               f"{lv['p98']:.0f} DN < {DARK_LEVEL:.0f}); check that the LEDs switch on and "
                               "the exposure / gain are set")
    if lv["saturated_fraction"] > SATURATED_FRACTION:
        raise DetectionFailure("saturated_image", f"{100 * lv['saturated_fraction']:.1f} % of the LED image is "
                               f"saturated (>= 250 DN; limit {100 * SATURATED_FRACTION:.0f} %); lower the "
                               "exposure, gain or LED current so that white squares stay below about 230 DN")
    return lv


def _patch_mean(gray: np.ndarray, xy: np.ndarray, half: int = 2) -> float:
    """Mean of the (2 half + 1)^2 pixels around a position [px] (NaN outside the image)."""
    h, w = gray.shape
    x, y = round(float(xy[0])), round(float(xy[1]))
    x0, x1 = max(x - half, 0), min(x + half + 1, w)
    y0, y1 = max(y - half, 0), min(y + half + 1, h)
    if x0 >= x1 or y0 >= y1:
        return float("nan")
    return float(gray[y0:y1, x0:x1].mean())


def _apply_h(H: np.ndarray, pts) -> np.ndarray:
    # One OpenCV call instead of five numpy operations: measure_point maps points a dozen times.
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 1, 2)
    return cv2.perspectiveTransform(pts, np.asarray(H, dtype=np.float64)).reshape(-1, 2)


@njit(cache=True, nogil=True)
def _inverse_and_errors(H, board, px_u, H_inv, err):
    """H_inv = H^-1 (3 x 3, by the adjugate) and err[k] = |H_inv(board[k]) - px_u[k]| [px].

    Compiled: two np.linalg.inv calls and the mapping of the corners cost a tenth of a
    measurement's CPU time in numpy.
    """
    a, b, c = H[0, 0], H[0, 1], H[0, 2]
    d, e, f = H[1, 0], H[1, 1], H[1, 2]
    g, h, k = H[2, 0], H[2, 1], H[2, 2]
    A = e * k - f * h
    B = f * g - d * k
    C = d * h - e * g
    det = a * A + b * B + c * C
    H_inv[0, 0] = A / det
    H_inv[0, 1] = (c * h - b * k) / det
    H_inv[0, 2] = (b * f - c * e) / det
    H_inv[1, 0] = B / det
    H_inv[1, 1] = (a * k - c * g) / det
    H_inv[1, 2] = (c * d - a * f) / det
    H_inv[2, 0] = C / det
    H_inv[2, 1] = (b * g - a * h) / det
    H_inv[2, 2] = (a * e - b * d) / det
    for n in range(board.shape[0]):
        u = board[n, 0]
        v = board[n, 1]
        w = H_inv[2, 0] * u + H_inv[2, 1] * v + H_inv[2, 2]
        x = (H_inv[0, 0] * u + H_inv[0, 1] * v + H_inv[0, 2]) / w
        y = (H_inv[1, 0] * u + H_inv[1, 1] * v + H_inv[1, 2]) / w
        err[n] = np.sqrt((x - px_u[n, 0]) ** 2 + (y - px_u[n, 1]) ** 2)


def _median(v: np.ndarray) -> float:
    """Median of a short 1-D array (np.median's generality costs more than the sort)."""
    s = np.sort(v)
    n = len(s)
    return 0.5 * float(s[(n - 1) // 2] + s[n // 2])


def _inside_hull(hull: np.ndarray, pts: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    return np.array([cv2.pointPolygonTest(hull, (float(p[0]), float(p[1])), True) >= -tol for p in pts])


def _board_jacobian(H: np.ndarray, intrinsics, xy: np.ndarray) -> np.ndarray:
    """(2, 2) d(board mm) / d(image px) at a (distorted) pixel, by central differences."""
    pts = np.array([xy + [1.0, 0], xy - [1.0, 0], xy + [0, 1.0], xy - [0, 1.0]])
    if intrinsics is not None:
        pts = intrinsics.undistort_points(pts)
    b = _apply_h(H, pts)
    return np.column_stack([(b[0] - b[1]) / 2.0, (b[2] - b[3]) / 2.0])


def _check_spot_size(spot: Spot, corners) -> None:
    """Refuse a "spot" that is no laser spot: a blob as large as a good part of a square.

    With a weak laser and strong room light a spot on a black square can sink into
    the board's own light; the search then returns a patch of white square, far
    larger than any laser spot. Better no answer than a wrong one.
    """
    spacing = float(corners.quality.get("spacing_px", np.nan)) if corners.quality else np.nan
    if not np.isfinite(spacing):
        return
    sigma = float(spot.quality.get("sigma_px", 0.0)) if getattr(spot, "quality", None) else 0.0
    if spot.area_px > 0.1 * spacing ** 2 or sigma > 0.2 * spacing:
        raise DetectionFailure(
            "spot_not_found",
            f"no clear laser spot: the brightest blob covers {spot.area_px:.0f} px (sigma {sigma:.0f} px), "
            f"a good part of a square ({spacing:.0f} px a side); the spot is lost in the board's light. "
            "Raise the laser power or darken the room for the laser image")


def measure_point(laser_image, led_image, *, intrinsics=None, square: float = 10.0, detector: str = "opencv",
                  locator: str = "weighted", image_axes: str = "x+y-", expected_shape=None, border: int = 12,
                  seed_homography: np.ndarray | None = None, spot_shape="free") -> LocalMeasurement:
    """Locate the laser spot of one grid point in the local chessboard frame.

    Parameters
    ----------
    laser_image : (H, W) ndarray of uint8
        Laser on, LEDs off.
    led_image : (H, W) ndarray of uint8
        Laser off, LEDs on, same camera pose.
    intrinsics : pkmcal.vision.intrinsics.Intrinsics, optional
        Camera matrix and distortion; the corner and spot positions are
        undistorted with ``intrinsics.undistort_points`` before the homography.
        Without it the homography absorbs what it can of the distortion.
    square : float
        Side of the board's squares (the ground truth) [mm].
    detector : {"opencv", "paper"}
        :func:`~pkmcal.vision.corners.detect_corners_opencv` (fast) or
        :func:`~pkmcal.vision.corners.detect_corners_paper`.
    locator : {"weighted", "threshold"}
        :func:`~pkmcal.vision.spot.locate_spot_weighted` (with the LED image:
        unbiased by black squares) or
        :func:`~pkmcal.vision.spot.locate_spot_threshold` (the paper's).
    image_axes : str
        Rough camera orientation, e.g. ``"x+y-"`` (see :mod:`pkmcal.vision.corners`).
    expected_shape : (H, W), optional
        The image size the session was set up for [px].
    border : int
        Corners and spots within this distance of the image edge are rejected [px].
    seed_homography : (3, 3) ndarray, optional
        For the opencv detector: a previous ``homography`` of the same view
        (same ``square`` and ``intrinsics``), to skip the coarse corner search.
    spot_shape : {"free", "round"} or (2, 2) ndarray
        The weighted locator's spot model: ``"free"`` fits an ellipse in the
        image; ``"round"`` assumes the spot is round on the board (a round beam
        perpendicular to the table) and takes the ellipse from the homography,
        which halves the noise of spots on black/white edges; an array is the
        spot's inverse covariance on the board, up to a factor (e.g. learned
        from earlier points of the session). A wrong shape biases spots on
        edges, hence the default.

    Returns
    -------
    LocalMeasurement

    Raises
    ------
    DetectionFailure
        ``"corrupt_image"``, ``"wrong_size"``, ``"dark_image"``,
        ``"saturated_image"``, ``"no_board"``, ``"too_few_lines"``,
        ``"too_few_corners"``, ``"spot_not_found"``, ``"spot_outside_view"``,
        ``"square_not_enclosed"``.

    Examples
    --------
    Two images of the simulated camera (:mod:`pkmcal.sim`) at one stop, and
    where the spot is inside its square, against the simulator's truth:

    >>> import numpy as np
    >>> from pkmcal.drivers.sim import camera_for_world
    >>> from pkmcal.sim import SimWorld
    >>> world = SimWorld("paper_like")
    >>> camera = camera_for_world(world, seed=5)
    >>> t = world.move([12.0, -31.0, 0.0])            # the time the move takes [s]
    >>> laser, led = camera.render(laser=1.0, leds=0.0), camera.render(laser=0.0, leds=1.0)
    >>> m = measure_point(laser, led, intrinsics=camera.intrinsics)
    >>> m.fraction.round(2), m.square_is_white
    (array([8.04, 0.33]), False)
    >>> bool(np.abs(m.fraction - camera.true_spot_board() % 10.0).max() < 0.01)   # [mm]
    True
    """
    laser = as_gray(laser_image, "laser_image")
    led = as_gray(led_image, "led_image")
    if expected_shape is not None:
        exp = tuple(int(n) for n in expected_shape)[:2]
        for name, img in (("LED", led), ("laser", laser)):
            if img.shape != exp:
                raise DetectionFailure("wrong_size", f"the {name} image is {img.shape[1]} x {img.shape[0]} px "
                                       f"(W x H), expected {exp[1]} x {exp[0]}; set the camera resolution "
                                       "the session was calibrated for")
    if laser.shape != led.shape:
        raise DetectionFailure("wrong_size", f"laser image {laser.shape} and LED image {led.shape} differ in "
                               "size; pass the two images of one grid point")
    if intrinsics is not None and (int(intrinsics.width), int(intrinsics.height)) != (led.shape[1], led.shape[0]):
        raise DetectionFailure("wrong_size", f"the images are {led.shape[1]} x {led.shape[0]} px but the "
                               f"intrinsics hold for {intrinsics.width} x {intrinsics.height}; recalibrate or "
                               "set the camera resolution back")
    positive(square, "square", unit="mm", hint="the board's square side")
    if detector not in ("opencv", "paper"):
        raise ValueError(f"detector must be 'opencv' or 'paper', got {detector!r}")
    if locator not in ("weighted", "threshold"):
        raise ValueError(f"locator must be 'weighted' or 'threshold', got {locator!r}")
    if isinstance(spot_shape, str):
        if spot_shape not in ("free", "round"):
            raise ValueError(f"spot_shape must be 'free', 'round' or a (2, 2) array, got {spot_shape!r}")
        Qb = np.eye(2) if spot_shape == "round" else None
    else:
        Qb = np.asarray(spot_shape, dtype=float).reshape(2, 2)
        if not (np.isfinite(Qb).all() and np.linalg.det(Qb) > 0 and Qb[0, 0] > 0):
            raise ValueError(f"spot_shape must be positive definite, got {Qb.tolist()}")
    levels = check_led_image(led)

    if detector == "opencv":
        corners: Corners = detect_corners_opencv(led, image_axes=image_axes, border=border,
                                                 seed_homography=seed_homography, seed_square=square,
                                                 intrinsics=intrinsics)
    else:
        corners = detect_corners_paper(led, image_axes=image_axes, border=border, intrinsics=intrinsics)
    px = corners.image_px
    px_u = intrinsics.undistort_points(px) if intrinsics is not None else px
    labels = corners.labels
    board = labels.astype(np.float64) * float(square)
    H, _ = cv2.findHomography(px_u, board, 0)
    if H is None:
        raise DetectionFailure("too_few_corners", f"no homography from {len(px)} corners (degenerate layout); "
                               "bring more of the board into view")
    keep = np.ones(len(px), bool)
    # With distortion removed, a corner off by more than a pixel is a wrong detection.
    refit = False
    H_inv = np.empty((3, 3))
    err = np.empty(len(px))
    for _ in range(2):
        _inverse_and_errors(H, board, px_u, H_inv, err)
        bad = keep & (err > max(1.0, 6.0 * _median(err[keep])))
        if not bad.any() or keep.sum() - bad.sum() < 4:
            break
        keep &= ~bad
        refit = True
        H, _ = cv2.findHomography(px_u[keep], board[keep], 0)
    H = H / H[2, 2]
    _inverse_and_errors(H, board, px_u, H_inv, err)
    reproj = float(np.sqrt(np.mean(err[keep] ** 2)))

    if locator == "weighted":
        shape_in_image = None
        if Qb is not None:
            # The spot's ellipse in the image: its board shape through the local Jacobian.
            def shape_in_image(xy):
                Jb = _board_jacobian(H, intrinsics, xy)
                return Jb.T @ Qb @ Jb
        spot: Spot = locate_spot_weighted(laser, led, border=border, shape=shape_in_image)
    else:
        spot = locate_spot_threshold(laser, border=border)
    _check_spot_size(spot, corners)
    spot_px = np.asarray(spot.center_px, dtype=float)
    spot_u = intrinsics.undistort_points(spot_px[None, :])[0] if intrinsics is not None else spot_px
    spot_local = _apply_h(H, spot_u)[0]
    q = np.floor(spot_local / square).astype(int)
    fraction = spot_local - q * square
    # floor() and the subtraction can round to exactly `square`.
    fraction = np.where(fraction >= square, fraction - square, fraction)
    sq_labels = np.array([[q[0], q[1]], [q[0] + 1, q[1]], [q[0], q[1] + 1], [q[0] + 1, q[1] + 1]])
    lab_k = labels[keep]
    have = set(map(tuple, lab_k.tolist()))
    detected = np.array([tuple(c) in have for c in sq_labels.tolist()])
    if not detected.all():
        hull = cv2.convexHull(lab_k.astype(np.float32).reshape(-1, 1, 2))
        if len(lab_k) < 4 or not _inside_hull(hull, sq_labels.astype(np.float32)).all():
            raise DetectionFailure("square_not_enclosed", f"the spot (at {spot_local.round(2).tolist()} mm, local) "
                                   f"is in square {q.tolist()}, of whose corners {int(detected.sum())} of 4 were "
                                   "detected and which the detected corners do not enclose; the spot's square "
                                   "must be fully in view: move the camera so the spot is nearer the image centre")
    centre_mm = (q + 0.5) * square
    centre_u = _apply_h(H_inv, centre_mm)[0]
    centre_px = intrinsics.distort_points(centre_u[None, :])[0] if (
        intrinsics is not None and hasattr(intrinsics, "distort_points")) else centre_u
    level = _patch_mean(led, centre_px, half=3)
    mid = 0.5 * (levels["p05"] + levels["p95"])
    quality = {"spot_px": spot_px, "spot_undistorted_px": np.asarray(spot_u, dtype=float),
               "corners_px": px[keep], "labels": lab_k, "square_corners_detected": int(detected.sum()),
               "n_rejected_homography": int((~keep).sum()), "spot": spot.quality, "corners": corners.quality,
               "spot_peak": spot.peak, "spot_saturated_px": spot.saturated_px, "spot_area_px": spot.area_px,
               "led_p98": levels["p98"], "square_level": level, "led_mid_level": mid}
    return LocalMeasurement(spot_local=spot_local, square_index=(int(q[0]), int(q[1])), fraction=fraction,
                            square_is_white=bool(level > mid), homography=H, n_corners=int(keep.sum()),
                            reproj_rms_px=reproj, detector=corners.detector, locator=spot.method,
                            quality=quality)
