"""The laser spot in the laser image (laser on, LEDs off).

The laser image is, per pixel, ``ambient x reflectance + spot irradiance x
reflectance``, blurred by the lens and quantised. On a black-and-white board the
part of the spot on a black square is much dimmer, so a threshold-and-centroid
locator (the paper's) sees a spot cut by the edge and reports it shifted toward
the white square -- the "bumps" of the paper's section 4.

- :func:`locate_spot_threshold` -- the paper's: threshold (half-way between
  the background and the peak, or given) and the centroid of the blob.
- :func:`locate_spot_weighted` -- a least-squares fit of an elliptical
  Gaussian spot over the unsaturated pixels of a region around the spot, with
  a background term, and *reflectance-normalised* with the LED image: the model
  is ``laser = c0 + c1 R + G(x) (alpha + beta R)`` where ``R`` is the LED image
  divided by its local white level. The fit finds how strongly the spot
  follows the reflectance (``beta / (alpha + beta)``: about 1 on a printed
  black/white board, 0 on a board whose colours reflect the laser alike), so
  its centre is the centre of the irradiance, unbiased by black squares.
  Saturated pixels are left out (the unsaturated flanks fix the centre) and
  counted.

Both work on the original (distorted) image; the caller undistorts the centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .corners import DetectionFailure, as_gray

__all__ = ["Spot", "locate_spot_threshold", "locate_spot_weighted"]


@dataclass
class Spot:
    """A located laser spot.

    Attributes
    ----------
    center_px : (2,) ndarray
        Spot centre in the (distorted) image [px], OpenCV convention.
    peak : float
        Brightest pixel of the spot (3 x 3 mean) [DN].
    area_px : float
        Pixels above half the peak (above the threshold for the threshold locator) [px].
    saturated_px : int
        Pixels of the spot region at or above the saturation level.
    method : str
        ``"threshold"``, ``"gauss-reflectance"`` (Gaussian fit with the LED
        image), ``"gauss"`` (Gaussian fit without it) or ``"centroid"`` (the
        fit's fallback: background-subtracted, normalised, weighted centroid).
    quality : dict
        Diagnostics: ``background`` [DN], ``sigma_px`` (fitted spot size),
        ``coupling`` (how much the spot follows the reflectance, 0 to 1),
        ``fit_rms`` [DN], ``n_fit_px``.
    """

    center_px: np.ndarray
    peak: float
    area_px: float
    saturated_px: int
    method: str
    quality: dict = field(default_factory=dict)


@dataclass
class _Coarse:
    peak_xy: np.ndarray      # (2,) int, full-resolution brightest pixel
    peak: float              # 3x3 mean at peak [DN]
    background: float        # [DN]
    noise: float             # [DN]
    sigma: float             # rough spot size [px]
    step: int


def _coarse_step(shape) -> int:
    return int(max(2, min(8, round(min(shape) / 90))))


def _noise_level(gray: np.ndarray) -> float:
    """Robust pixel noise [DN] from differences of horizontal neighbours on a sparse grid."""
    a = gray[::7, 0:-1:5].astype(np.int16)
    b = gray[::7, 1::5].astype(np.int16)
    n = min(a.shape[1], b.shape[1])
    d = np.abs(a[:, :n] - b[:, :n])
    return float(np.median(d)) * 1.4826 / np.sqrt(2.0) + 0.3


def _find_spot(gray: np.ndarray, border: int) -> _Coarse:
    """Where the spot is, roughly; the failures that do not need a fit.

    The laser image also shows the board, dimly, under the room light. A
    morphological top-hat of the downscaled image (image minus its opening by a
    few coarse pixels) removes that background, which varies only on the scale
    of the squares, and leaves the spot: a spot on a black square, ten times
    dimmer than on white, is found as surely as one on white.
    """
    h, w = gray.shape
    step = _coarse_step(gray.shape)
    ws, hs = w // step, h // step
    small = cv2.resize(gray[:hs * step, :ws * step], (ws, hs), interpolation=cv2.INTER_AREA)
    opened = cv2.morphologyEx(small, cv2.MORPH_OPEN, np.ones((7, 7), np.uint8))
    top = cv2.subtract(small, opened)
    _, tmax, _, (sx, sy) = cv2.minMaxLoc(top)
    hist = cv2.calcHist([top], [0], None, [256], [0, 256]).ravel()
    cdf = np.cumsum(hist) / hist.sum()
    # Robust spread of the top-hat background: its 90th percentile.
    t90 = float(np.searchsorted(cdf, 0.9))
    noise = _noise_level(gray)
    bg = float(opened[sy, sx])
    x0, x1 = max(sx * step - step, 0), min((sx + 2) * step, w)
    y0, y1 = max(sy * step - step, 0), min((sy + 2) * step, h)
    win = cv2.blur(gray[y0:y1, x0:x1], (3, 3))
    _, pmax, _, (px, py) = cv2.minMaxLoc(win)
    peak_xy = np.array([px + x0, py + y0])
    if tmax < max(5.0, 4.0 * t90 + 2.0) or pmax - bg < max(8.0, 5.0 * noise):
        raise DetectionFailure("spot_not_found", f"no laser spot in the laser image: the brightest local "
                               f"bump is {pmax - bg:.0f} DN over its background of {bg:.0f} DN (pixel noise "
                               f"{noise:.1f} DN); check that the laser is on, the LEDs off, and the spot "
                               "inside the view")
    # The spot's extent: the connected region of the top-hat above 20 % of its peak.
    mask = (top > 0.2 * tmax).astype(np.uint8)
    _, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    comp = lab[sy, sx]
    bx, by, bw, bh, _ = stats[comp]
    fx0, fy0 = bx * step, by * step
    fx1, fy1 = (bx + bw) * step - 1, (by + bh) * step - 1
    m = border
    if fx0 < m or fy0 < m or fx1 > (ws * step - 1) - m or fy1 > (hs * step - 1) - m \
            or bx == 0 or by == 0 or bx + bw == ws or by + bh == hs:
        raise DetectionFailure("spot_outside_view", f"the laser spot (peak at x={peak_xy[0]}, y={peak_xy[1]} px, "
                               f"extent x {fx0}-{fx1}, y {fy0}-{fy1} px) touches the image border; the spot "
                               "must be fully in view: centre the camera on the laser or move the point inwards")
    # At 20 % of the peak a Gaussian spans +-1.79 sigma; the larger side survives a black square.
    sigma = max(bw, bh) * step / 2.0 / 1.79
    return _Coarse(peak_xy=peak_xy, peak=float(pmax), background=bg, noise=noise, sigma=max(sigma, 1.5),
                   step=step)


def _roi(co: _Coarse, shape, k: float = 3.5, pad: int = 4):
    h, w = shape
    r = int(np.ceil(k * co.sigma)) + pad
    x0 = max(co.peak_xy[0] - r, 0)
    x1 = min(co.peak_xy[0] + r + 1, w)
    y0 = max(co.peak_xy[1] - r, 0)
    y1 = min(co.peak_xy[1] + r + 1, h)
    return x0, x1, y0, y1


def locate_spot_threshold(laser_image, *, threshold: float | None = None, border: int = 12) -> Spot:
    """The paper's locator: threshold the laser image, centroid of the spot's blob.

    Parameters
    ----------
    laser_image : (H, W) ndarray of uint8
        Laser on, LEDs off.
    threshold : float, optional
        Absolute threshold [DN]. Default: half-way between the background
        (the image median) and the spot's peak.
    border : int
        A spot reaching within this distance of the image edge is rejected [px].

    Returns
    -------
    Spot
        ``center_px`` is the unweighted centroid of the blob's pixels.

    Raises
    ------
    DetectionFailure
        ``"corrupt_image"``, ``"spot_not_found"``, ``"spot_outside_view"``.
    """
    gray = as_gray(laser_image, "laser_image")
    co = _find_spot(gray, border)
    x0, x1, y0, y1 = _roi(co, gray.shape, k=4.0)
    roi = gray[y0:y1, x0:x1]
    thr = co.background + 0.5 * (co.peak - co.background) if threshold is None else float(threshold)
    mask = (roi > thr).astype(np.uint8)
    _, lab, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
    comp = lab[co.peak_xy[1] - y0, co.peak_xy[0] - x0]
    if comp == 0:
        raise DetectionFailure("spot_not_found", f"no pixel of the spot is above the threshold {thr:.0f} DN "
                               f"(peak {co.peak:.0f} DN); lower the threshold")
    area = float(stats[comp, cv2.CC_STAT_AREA])
    c = cent[comp] + np.array([x0, y0])
    sat = int(np.count_nonzero((lab == comp) & (roi >= 255)))
    return Spot(center_px=np.asarray(c, dtype=float), peak=co.peak, area_px=area, saturated_px=sat,
                method="threshold", quality={"background": co.background, "threshold": thr,
                                             "noise": co.noise})


def _white_level(led: np.ndarray, step: int, pts: np.ndarray) -> np.ndarray:
    """The LED image's local white level [DN] at (N, 2) pixel positions.

    A max filter wider than a square (a third of the view) then a blur: a
    smooth map of the lighting, so that LED / white is the reflectance (1 on
    white) and the lighting's own gradient does not tilt the spot.
    """
    h, w = led.shape
    ws, hs = w // step, h // step
    small = cv2.resize(led[:hs * step, :ws * step], (ws, hs), interpolation=cv2.INTER_AREA)
    k = max(3, (min(ws, hs) // 3) | 1)
    white = cv2.dilate(small, np.ones((k, k), np.uint8)).astype(np.float32)
    white = cv2.GaussianBlur(white, (0, 0), k / 2.0)
    q = (pts + 0.5) / step - 0.5
    xs = np.clip(q[:, 0], 0, ws - 1.001)
    ys = np.clip(q[:, 1], 0, hs - 1.001)
    x0 = xs.astype(np.intp)
    y0 = ys.astype(np.intp)
    fx, fy = xs - x0, ys - y0
    v = ((white[y0, x0] * (1 - fx) + white[y0, x0 + 1] * fx) * (1 - fy)
         + (white[y0 + 1, x0] * (1 - fx) + white[y0 + 1, x0 + 1] * fx) * fy)
    return np.maximum(v, 1.0)


def _reflectance_roi(led: np.ndarray, step: int, x0: int, x1: int, y0: int, y1: int,
                     snap_radius: int) -> np.ndarray | None:
    """Relative reflectance (about 1 on white) over an ROI of the LED image, denoised.

    The LED image's noise would enter the spot model through R; inside a
    square the reflectance is flat, so the pixels farther than ``snap_radius``
    from a black/white boundary get their class's mean, and only the edge band
    keeps its measured (sub-pixel) values. None when the ROI holds one colour.
    """
    roi = led[y0:y1, x0:x1].astype(np.float64)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    white = _white_level(led, step, np.stack([xx.ravel(), yy.ravel()], axis=1)).reshape(roi.shape)
    R = roi / white
    lo, hi = np.percentile(R, [5, 95])
    if hi - lo < 0.1:
        return None
    t = 0.5 * (lo + hi)
    for _ in range(3):
        m = R > t
        if m.all() or not m.any():
            return None
        t = 0.5 * (R[m].mean() + R[~m].mean())
    is_white = (R > t).astype(np.uint8)
    if snap_radius > 0:
        k = np.ones((2 * snap_radius + 1, 2 * snap_radius + 1), np.uint8)
        wi = cv2.erode(is_white, k, borderType=cv2.BORDER_REPLICATE) > 0
        bi = cv2.erode(1 - is_white, k, borderType=cv2.BORDER_REPLICATE) > 0
        if wi.any():
            R[wi] = R[wi].mean()
        if bi.any():
            R[bi] = R[bi].mean()
    return R


def _fit_gauss(x, y, z, R, c_init, sigma_init, bg_init, iters=15):
    """Levenberg-Marquardt fit of z = c0 + c1 R + G (alpha + beta R), G an elliptical Gaussian.

    Parameters ``p = (cx, cy, a11, a12, a22, c0, c1, alpha, beta)`` with the
    inverse covariance ``[[a11, a12], [a12, a22]]`` [1/px^2]; without
    reflectance (R is None) ``c1`` and ``beta`` are dropped.
    Returns (p, rms) or None when the fit fails.
    """
    with_r = R is not None
    a0 = 1.0 / sigma_init ** 2
    amp = max(float(z.max() - bg_init), 1.0)
    if with_r:
        p = np.array([c_init[0], c_init[1], a0, 0.0, a0, bg_init, 0.0, 0.0, amp])
    else:
        p = np.array([c_init[0], c_init[1], a0, 0.0, a0, bg_init, amp])
    # Parameter scales, so one damping factor suits them all.
    def model(p):
        dx = x - p[0]
        dy = y - p[1]
        q = p[2] * dx * dx + 2 * p[3] * dx * dy + p[4] * dy * dy
        G = np.exp(-0.5 * np.minimum(q, 80.0))
        if with_r:
            A = p[7] + p[8] * R
            f = p[5] + p[6] * R + G * A
        else:
            A = p[6]
            f = p[5] + G * A
        return f, G, A, dx, dy

    f, G, A, dx, dy = model(p)
    r = z - f
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(iters):
        AG = A * G
        cols = [AG * (p[2] * dx + p[3] * dy), AG * (p[3] * dx + p[4] * dy), -0.5 * AG * dx * dx,
                -AG * dx * dy, -0.5 * AG * dy * dy, np.ones_like(x)]
        if with_r:
            cols += [R, G, G * R]
        else:
            cols += [G]
        J = np.stack(cols, axis=1)
        JTJ = J.T @ J
        g = J.T @ r
        d = np.diag(JTJ).copy()
        d[d <= 0] = 1.0
        improved = False
        for _ in range(8):
            try:
                step = np.linalg.solve(JTJ + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            pn = p + step
            if pn[2] <= 0 or pn[4] <= 0 or pn[2] * pn[4] - pn[3] ** 2 <= 0:
                lam *= 10
                continue
            fn, Gn, An, dxn, dyn = model(pn)
            rn = z - fn
            cn = float(rn @ rn)
            if cn < cost:
                small = abs(step[0]) < 1e-4 and abs(step[1]) < 1e-4
                p, f, G, A, dx, dy, r, cost = pn, fn, Gn, An, dxn, dyn, rn, cn
                lam = max(lam / 10, 1e-7)
                improved = True
                break
            lam *= 10
        if not improved or small:
            break
    if not np.isfinite(p).all():
        return None
    return p, float(np.sqrt(cost / max(len(z) - len(p), 1)))


def locate_spot_weighted(laser_image, led_image=None, *, saturation: float = 250, border: int = 12,
                         max_fit_px: int = 6000, snap_radius: int = 3) -> Spot:
    """Unbiased spot centre: a reflectance-normalised, saturation-aware Gaussian fit.

    1. The spot is found on a downscaled image; its region of interest (about
       +-3.5 sigma) is cut from the full-resolution image.
    2. With ``led_image``: ``R`` = LED image / its local white level (a smooth
       map of the lighting), the board's reflectance seen by the camera through
       the same blur.
    3. Least-squares fit over the unsaturated pixels (``< saturation``) of
       ``laser = c0 + c1 R + G(x) (alpha + beta R)``: ``c0 + c1 R`` is the dim
       board under ambient light, ``G`` an elliptical Gaussian (centre, 2x2
       inverse covariance); ``alpha + beta R`` lets the data say how much the
       spot's brightness follows the reflectance. The centre of ``G`` is the
       centre of the irradiance: the black squares do not pull it toward the
       white one.
    4. If the fit fails, a background-subtracted, reflectance-normalised,
       intensity-weighted centroid is returned (``method="centroid"``).

    Parameters
    ----------
    laser_image : (H, W) ndarray of uint8
        Laser on, LEDs off.
    led_image : (H, W) ndarray of uint8, optional
        Laser off, LEDs on, same pose. Without it the fit has no reflectance
        term and is biased near black/white edges like any centroid.
    saturation : float
        Pixels at or above this level are clipped and left out of the fit [DN].
    border : int
        A spot reaching within this distance of the image edge is rejected [px].
    max_fit_px : int
        The fit uses a regular subsample of the region with at most about this
        many pixels (speed).
    snap_radius : int
        LED pixels farther than this from a black/white boundary take their
        square's mean reflectance (removes the LED image's noise from the
        model); about 2.5 x the blur sigma + 1 [px]; 0 keeps the raw values.

    Returns
    -------
    Spot

    Raises
    ------
    DetectionFailure
        ``"corrupt_image"``, ``"wrong_size"`` (LED and laser images differ),
        ``"spot_not_found"``, ``"spot_outside_view"``.
    """
    gray = as_gray(laser_image, "laser_image")
    led = None
    if led_image is not None:
        led = as_gray(led_image, "led_image")
        if led.shape != gray.shape:
            raise DetectionFailure("wrong_size", f"laser image {gray.shape} and LED image {led.shape} differ "
                                   "in size; pass the two images of one grid point")
    co = _find_spot(gray, border)
    x0, x1, y0, y1 = _roi(co, gray.shape)
    sub = max(1, int(np.ceil(np.sqrt((x1 - x0) * (y1 - y0) / max_fit_px))))
    # Offset the subsampling grid so it is centred on the peak (symmetric sampling).
    ox = (co.peak_xy[0] - x0) % sub
    oy = (co.peak_xy[1] - y0) % sub
    roi = gray[y0 + oy:y1:sub, x0 + ox:x1:sub].astype(np.float64)
    yy, xx = np.mgrid[y0 + oy:y1:sub, x0 + ox:x1:sub]
    x = xx.ravel().astype(np.float64)
    y = yy.ravel().astype(np.float64)
    z = roi.ravel()
    sat_mask = z >= saturation
    full_roi = gray[y0:y1, x0:x1]
    n_sat = int(np.count_nonzero(full_roi >= saturation))
    half = co.background + 0.5 * (co.peak - co.background)
    area = float(np.count_nonzero(full_roi > half))
    R = None
    if led is not None:
        R2 = _reflectance_roi(led, co.step, x0, x1, y0, y1, snap_radius)
        if R2 is not None:
            R = R2[oy::sub, ox::sub].ravel()
    keep = ~sat_mask
    xc, yc = float(co.peak_xy[0]), float(co.peak_xy[1])
    # The fallback centroid doubles as the fit's start.
    Rk = R if R is not None else 1.0
    s_est = np.clip((z - co.background * (Rk if R is not None else 1.0)) / np.maximum(Rk, 0.05), 0, None)
    wgt = np.where(s_est > 0.2 * s_est.max(), s_est, 0.0)
    if wgt.sum() > 0:
        xc, yc = float((wgt * x).sum() / wgt.sum()), float((wgt * y).sum() / wgt.sum())
    quality = {"background": co.background, "noise": co.noise, "roi": (int(x0), int(x1), int(y0), int(y1)),
               "subsample": sub}
    res = None
    if keep.sum() > 30:
        res = _fit_gauss(x[keep], y[keep], z[keep], None if R is None else R[keep], (xc, yc), co.sigma,
                         co.background)
    method = "centroid"
    center = np.array([xc, yc])
    if res is not None:
        p, rms = res
        inside = x0 <= p[0] <= x1 - 1 and y0 <= p[1] <= y1 - 1
        if inside and np.hypot(p[0] - xc, p[1] - yc) < 2.0 * co.sigma:
            center = p[:2].copy()
            method = "gauss-reflectance" if R is not None else "gauss"
            cov = np.linalg.inv(np.array([[p[2], p[3]], [p[3], p[4]]]))
            quality.update(sigma_px=float(np.sqrt(np.sqrt(max(np.linalg.det(cov), 0.0)))), fit_rms=rms,
                           n_fit_px=int(keep.sum()))
            if R is not None:
                tot = p[7] + p[8]
                quality["coupling"] = float(p[8] / tot) if abs(tot) > 1e-9 else float("nan")
    return Spot(center_px=center, peak=co.peak, area_px=area, saturated_px=n_sat, method=method,
                quality=quality)
