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
  is ``laser = c0 + c1 R + G (alpha + beta R) + beta s2 grad G . grad R`` where
  ``R`` is the LED image over the region divided by its white level (the
  reflectance as the camera sees it, through the same blur) and the last term
  is the lens blur acting on the product of spot and reflectance. The fit
  finds how strongly the spot follows the reflectance (``beta / (alpha +
  beta)``: about 1 on a printed black/white board, 0 on a board whose colours
  reflect the laser alike), so its centre is the centre of the irradiance,
  unbiased by black squares. Saturated pixels are left out (the unsaturated
  flanks fix the centre) and counted.

Both work on the original (distorted) image; the caller undistorts the centre.
(The paper thresholds the reprojected image; thresholding the original and
mapping the centre through the homography is the same up to the blob's
perspective, and does not resample the image.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit

from pkmcal.vision.corners import DetectionFailure, as_gray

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
        Diagnostics: ``background`` [DN], ``noise`` [DN], ``roi`` (x0, x1,
        y0, y1) [px]; for the fit ``sigma_px`` (spot size, geometric mean of
        the ellipse's axes), ``coupling`` (how much the spot follows the
        reflectance, about 0 to 1), ``blur_var_px2`` (blur measured on the LED
        image's edges), ``fit_rms`` [DN], ``n_fit_px``, ``fit_iterations``.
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
    background: float        # local background under the spot [DN]
    noise: float             # [DN]
    sigma: float             # rough spot size [px]


_NO_R = np.empty((0, 0))   # R2 for _fit_samples without a reflectance


def _coarse_step(shape) -> int:
    return int(max(2, min(8, round(min(shape) / 90))))


def _median(v: np.ndarray) -> float:
    """Median of a short 1-D array (np.median's generality costs more than the sort)."""
    s = np.sort(v)
    n = len(s)
    return 0.5 * float(s[(n - 1) // 2] + s[n // 2])


def _noise_level(gray: np.ndarray) -> float:
    """Robust pixel noise [DN] from differences of horizontal neighbours on a sparse grid.

    The median of |g[i, j + 1] - g[i, j]| over rows 3, 16, 29, ... and columns 0, 5, 10, ...,
    from a histogram of the differences (compiled: a sort of the 9000 values cost more than
    finding the spot).
    """
    return _noise_median(gray) * 1.4826 / np.sqrt(2.0) + 0.3


@njit(cache=True, nogil=True)
def _noise_median(gray):
    """The median of :func:`_noise_level`'s differences (as np.median: the mean of the two middle
    values for an even count; NaN for none)."""
    h, w = gray.shape
    hist = np.zeros(256, np.int64)
    n_cols = min(len(range(0, w - 1, 5)), len(range(1, w, 5)))
    total = 0
    for i in range(3, h, 13):
        for k in range(n_cols):
            j = 5 * k
            d = np.int32(gray[i, j + 1]) - np.int32(gray[i, j])
            hist[abs(d)] += 1
            total += 1
    if total == 0:
        return np.nan
    lo_rank = (total - 1) // 2
    hi_rank = total // 2
    lo = -1
    hi = -1
    c = 0
    for v in range(256):
        c += hist[v]
        if lo < 0 and c > lo_rank:
            lo = v
        if hi < 0 and c > hi_rank:
            hi = v
            break
    return 0.5 * (lo + hi)


@njit(cache=True, nogil=True)
def _brightest(gray, hist8):
    """The brightest pixel of the image (the first in row order, as cv2.minMaxLoc) as (value, x, y),
    and into hist8 the histogram of every 8th pixel of every 8th row (``gray[::8, ::8]``).

    One pass: each row's maximum first (a reduction that vectorises), its position only when
    it is a new maximum.
    """
    h, w = gray.shape
    best = -1
    bx = 0
    by = 0
    for i in range(h):
        row = gray[i]
        m = np.uint8(0)
        for j in range(w):
            m = max(m, row[j])
        if np.int64(m) > best:
            for j in range(w):
                if row[j] == m:
                    bx = j
                    break
            best = np.int64(m)
            by = i
        if i % 8 == 0:
            for j in range(0, w, 8):
                hist8[row[j]] += 1
    return best, bx, by


@njit(cache=True, nogil=True)
def _block_means(gray, step, small):
    """small (hs, ws) = the means of gray's step x step blocks, rounded as cv2.resize(INTER_AREA)
    rounds them for an integer factor (half up for 2, half to even otherwise)."""
    hs, ws = small.shape
    area = step * step
    used = ws * step
    # Column sums over each band of rows first: a plain add along the row, which vectorises.
    col = np.zeros(used, np.int32)
    for bi in range(hs):
        for j in range(used):
            col[j] = 0
        for i in range(bi * step, (bi + 1) * step):
            row = gray[i]
            for j in range(used):
                col[j] += row[j]
        for jb in range(ws):
            t = 0
            for k in range(jb * step, (jb + 1) * step):
                t += col[k]
            if step == 2:
                small[bi, jb] = (t + 2) >> 2
            else:
                small[bi, jb] = np.uint8(np.rint(t / area))


@njit(cache=True, nogil=True)
def _component_box(img, thr, sy, sx):
    """The bounding box (x, y, width, height) [px] of the 8-connected region of pixels above thr
    that holds (sx, sy), as cv2.connectedComponentsWithStats gives it; the seed must be above thr."""
    h, w = img.shape
    seen = np.zeros((h, w), np.bool_)
    stack = np.empty(h * w, np.int64)
    stack[0] = sy * w + sx
    seen[sy, sx] = True
    top = 1
    x0 = sx
    x1 = sx
    y0 = sy
    y1 = sy
    while top > 0:
        top -= 1
        k = stack[top]
        y = k // w
        x = k - y * w
        x0 = min(x0, x)
        x1 = max(x1, x)
        y0 = min(y0, y)
        y1 = max(y1, y)
        for dy in range(-1, 2):
            yy = y + dy
            if yy < 0 or yy >= h:
                continue
            for dx in range(-1, 2):
                xx = x + dx
                if xx < 0 or xx >= w or seen[yy, xx]:
                    continue
                if img[yy, xx] > thr:
                    seen[yy, xx] = True
                    stack[top] = yy * w + xx
                    top += 1
    return x0, y0, x1 - x0 + 1, y1 - y0 + 1


def _spot_outside(peak_xy, box, shape, border):
    """DetectionFailure("spot_outside_view") if the spot's extent ``box`` = (x0, y0, x1, y1) [px]
    comes closer than ``border`` to the image edge (a box of None reaches the edge)."""
    h, w = shape
    if box is None:
        where = "reaches the image edge"
    else:
        x0, y0, x1, y1 = box
        if x0 >= border and y0 >= border and x1 <= w - 1 - border and y1 <= h - 1 - border:
            return
        where = f"spans x {x0}-{x1}, y {y0}-{y1} px, within {border} px of the image edge"
    raise DetectionFailure("spot_outside_view", f"the laser spot (peak at x={int(peak_xy[0])}, y={int(peak_xy[1])} "
                           f"px) {where}; the spot must be fully in view: centre the camera on the laser "
                           "or move the grid point inwards")


def _find_spot_fast(gray: np.ndarray, border: int, r: int = 40) -> _Coarse | None:
    """The common case in a few tenths of a millisecond: a spot far brighter than the board.

    The brightest pixel, if it stands well above the 99th percentile of the
    image, is the spot; its extent is read in a window around it. None when
    the case is not clear (a spot on a black square, a spot larger than the
    window): then :func:`_find_spot` decides.
    """
    h, w = gray.shape
    hist = np.zeros(256, np.int64)
    gmax, gx, gy = _brightest(gray, hist)
    # The 99th percentile of the subsample as np.searchsorted found it on calcHist's float32
    # counts: the first level whose count reaches 0.99 x the total, in float32.
    cum = np.cumsum(hist)
    p99 = float(np.searchsorted(cum.astype(np.float32), np.float32(0.99) * np.float32(cum[-1])))
    if gmax - p99 < 60:
        return None
    x0, x1 = max(gx - r, 0), min(gx + r + 1, w)
    y0, y1 = max(gy - r, 0), min(gy + r + 1, h)
    win = cv2.blur(gray[y0:y1, x0:x1], (3, 3))
    _, pmax, _, (px, py) = cv2.minMaxLoc(win)
    ring = np.concatenate([win[0], win[-1], win[:, 0], win[:, -1]]).astype(np.float64)
    bg = _median(ring)
    if pmax - bg < 60:
        return None
    bx, by, bw, bh = _component_box(win, bg + 0.2 * (pmax - bg), py, px)
    # A spot reaching the window's edge (inside the image) is bigger than the window.
    if (bx == 0 and x0 > 0) or (by == 0 and y0 > 0) or (bx + bw == x1 - x0 and x1 < w) \
            or (by + bh == y1 - y0 and y1 < h):
        return None
    peak_xy = np.array([px + x0, py + y0])
    _spot_outside(peak_xy, (bx + x0, by + y0, bx + x0 + bw - 1, by + y0 + bh - 1), gray.shape, border)
    # The ring crosses board edges: a median, not a standard deviation.
    noise = _median(np.abs(np.diff(ring))) * 1.4826 / np.sqrt(2.0) + 0.3
    sigma = max(bw, bh) / 2.0 / 1.79
    return _Coarse(peak_xy=peak_xy, peak=float(pmax), background=bg, noise=noise, sigma=max(sigma, 1.5))


def _find_spot(gray: np.ndarray, border: int) -> _Coarse:
    """Where the spot is, roughly; the failures that do not need a fit.

    The laser image also shows the board, dimly, under the room light. A
    morphological top-hat of the downscaled image (image minus its opening by a
    few coarse pixels) removes that background, which varies only on the scale
    of the squares, and leaves the spot: a spot on a black square, ten times
    dimmer than on white, is found as surely as one on white.
    """
    fast = _find_spot_fast(gray, border)
    if fast is not None:
        return fast
    h, w = gray.shape
    step = _coarse_step(gray.shape)
    ws, hs = w // step, h // step
    small = np.empty((hs, ws), np.uint8)
    _block_means(gray, step, small)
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
    bx, by, bw, bh = _component_box(top, 0.2 * tmax, sy, sx)
    fx0, fy0 = bx * step, by * step
    fx1, fy1 = (bx + bw) * step - 1, (by + bh) * step - 1
    edge = bx == 0 or by == 0 or bx + bw == ws or by + bh == hs
    _spot_outside(peak_xy, None if edge else (fx0, fy0, fx1, fy1), gray.shape, border)
    # At 20 % of the peak a Gaussian spans +-1.79 sigma; the larger side survives a black square.
    sigma = max(bw, bh) * step / 2.0 / 1.79
    return _Coarse(peak_xy=peak_xy, peak=float(pmax), background=bg, noise=noise, sigma=max(sigma, 1.5))


def _find_spot_on_residual(gray: np.ndarray, led: np.ndarray, border: int) -> _Coarse:
    """Find a dim spot (on a black square) where the board itself is brighter.

    Under room light the white squares of the laser image can outshine a spot on
    a black square, and the search above latches onto a sliver of white at the
    edge. The LED image predicts the board's part of the laser image,
    ``a + b * led`` (a, b from the dark and the bright LED pixels); what is left
    is the spot alone.
    """
    step = 4
    g = gray[::step, ::step].astype(np.float32)
    l_small = led[::step, ::step].astype(np.float32)
    mid = float(np.median(l_small))
    dark, bright = l_small < mid, l_small >= mid
    ld, lb = float(np.median(l_small[dark])), float(np.median(l_small[bright]))
    gd, gb = float(np.median(g[dark])), float(np.median(g[bright]))
    b = (gb - gd) / (lb - ld) if lb - ld > 5 else 0.0
    a = gd - b * ld
    resid = gray.astype(np.float32) - (a + b * led.astype(np.float32))
    co = _find_spot(np.clip(resid + 10.0, 0, 255).astype(np.uint8), border)
    px, py = int(co.peak_xy[0]), int(co.peak_xy[1])
    return _Coarse(peak_xy=co.peak_xy, peak=float(gray[py, px]), background=float(a + b * float(led[py, px])),
                   noise=co.noise, sigma=co.sigma)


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
        Absolute threshold [DN]. Default: half-way between the local
        background under the spot and the spot's peak.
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


def _reflectance_roi(led: np.ndarray, x0: int, x1: int, y0: int, y1: int, snap_radius: int) -> tuple[np.ndarray, float] | None:
    """Relative reflectance (about 1 on white) over an ROI of the LED image, denoised.

    The LED image's noise would enter the spot model through R; inside a
    square the reflectance is flat, so the pixels farther than ``snap_radius``
    from a black/white boundary get their class's mean, and only the edge band
    keeps its measured (sub-pixel) values. Also returns the blur variance
    measured on the edges [px^2]. None when the ROI holds one colour.

    The work is :func:`_reflectance_kernel` (compiled): thresholds, the blur
    from the edge gradients and the snapping cost ~40 numpy operations here.
    """
    roi = np.ascontiguousarray(led[y0:y1, x0:x1])
    R = np.empty(roi.shape)
    blur_var = _reflectance_kernel(roi, int(snap_radius), R)
    if blur_var < 0:
        return None
    return R, float(blur_var)


@njit(cache=True, nogil=True)
def _reflectance_kernel(roi, snap_radius, R):
    """Fill R (h, w) from the uint8 roi and return the blur variance [px^2], or -1 for one colour.

    The steps of :func:`_reflectance_roi`: the 5 % and 95 % levels; three rounds of the
    threshold half-way between the two classes' means (from the histogram: the same integer
    sums, without a pass over the pixels per round); R = roi / the white mean;
    the blur from the edge band (|grad R| > 3 % of the contrast, central differences as
    np.gradient), sum|grad R| / sum|grad R|^2 = 2 sqrt(pi) sigma / dR; then the pixels
    whose (2 r + 1)^2 neighbourhood (edge pixels repeated) is all one class take its mean
    (the erosion separable: white counts along the rows, then their columns).
    """
    h, w = roi.shape
    n = h * w
    hist = np.zeros(256, np.int64)
    for i in range(h):
        for j in range(w):
            hist[roi[i, j]] += 1
    lo = -1.0
    hi = -1.0
    c = 0
    for v in range(256):
        c += hist[v]
        if lo < 0 and c / n >= 0.05:
            lo = float(v)
        if hi < 0 and c / n >= 0.95:
            hi = float(v)
    if hi - lo < 0.1 * max(hi, 1.0):
        return -1.0
    # The class means from the histogram (the same sums, grouped by level).
    t = 0.5 * (lo + hi)
    for _ in range(3):
        sw = 0.0
        nw = 0
        sb = 0.0
        nb = 0
        for v in range(256):
            if hist[v] == 0:
                continue
            if v > t:
                sw += v * hist[v]
                nw += hist[v]
            else:
                sb += v * hist[v]
                nb += hist[v]
        if nw == 0 or nb == 0:
            return -1.0
        t = 0.5 * (sw / nw + sb / nb)
    sw = 0.0
    nw = 0
    for v in range(256):
        if v > t:
            sw += v * hist[v]
            nw += hist[v]
    lev_w = sw / nw
    white = np.empty((h, w), np.bool_)
    sb = 0.0
    nb = 0
    t /= lev_w
    for i in range(h):
        for j in range(w):
            rv = roi[i, j] / lev_w
            R[i, j] = rv
            wv = rv > t
            white[i, j] = wv
            if not wv:
                sb += rv
                nb += 1
    dR = 1.0 - sb / nb
    s1 = 0.0
    s2 = 0.0
    nband = 0
    thr = 0.03 * dR
    for i in range(h):
        for j in range(w):
            if h < 2:
                gy = 0.0
            elif i == 0:
                gy = R[1, j] - R[0, j]
            elif i == h - 1:
                gy = R[h - 1, j] - R[h - 2, j]
            else:
                gy = 0.5 * (R[i + 1, j] - R[i - 1, j])
            if w < 2:
                gx = 0.0
            elif j == 0:
                gx = R[i, 1] - R[i, 0]
            elif j == w - 1:
                gx = R[i, w - 1] - R[i, w - 2]
            else:
                gx = 0.5 * (R[i, j + 1] - R[i, j - 1])
            # hypot only near the threshold's circle and beyond (a multiply instead of a libm call).
            if gx * gx + gy * gy >= 0.999999 * thr * thr:
                gm = np.hypot(gx, gy)
                if gm > thr:
                    s1 += gm
                    s2 += gm * gm
                    nband += 1
    blur_var = 0.7
    if nband > 10:
        sig = dR * s1 / (2.0 * np.sqrt(np.pi) * s2)
        blur_var = min(max(sig * sig - 0.25, 0.0), 9.0)
    if snap_radius > 0:
        r = snap_radius
        # Erosion by a square, separably, by running counts of white pixels (edge pixels repeated).
        cw = np.empty((h, w), np.int32)   # white count in the row window
        cnt_w = np.empty((h, w), np.int32)
        for i in range(h):
            for j in range(w):
                k0 = max(j - r, 0)
                k1 = min(j + r, w - 1)
                s = 0
                for k in range(k0, k1 + 1):
                    s += white[i, k]
                cw[i, j] = s
                cnt_w[i, j] = k1 - k0 + 1
        sw = 0.0
        nw = 0
        sb = 0.0
        nb = 0
        snapw = np.zeros((h, w), np.bool_)
        snapb = np.zeros((h, w), np.bool_)
        for i in range(h):
            k0 = max(i - r, 0)
            k1 = min(i + r, h - 1)
            for j in range(w):
                aw = True
                ab = True
                for k in range(k0, k1 + 1):
                    c_ = cw[k, j]
                    aw = aw and c_ == cnt_w[k, j]
                    ab = ab and c_ == 0
                snapw[i, j] = aw
                snapb[i, j] = ab
                if aw:
                    sw += R[i, j]
                    nw += 1
                if ab:
                    sb += R[i, j]
                    nb += 1
        mw = sw / nw if nw else 0.0
        mb = sb / nb if nb else 0.0
        for i in range(h):
            for j in range(w):
                if snapw[i, j]:
                    R[i, j] = mw
                elif snapb[i, j]:
                    R[i, j] = mb
    return blur_var


def _better_start(full, R2, x0, y0, cands, sigma) -> np.ndarray:
    """Of candidate spot centres, the one whose Gaussian explains the region best.

    One linear least-squares solve per candidate (background, reflectance,
    spot, spot x reflectance) on every other pixel: it tells a spot that
    follows the reflectance (its centre is the normalised centroid) from one
    that does not (the plain centroid) before the full fit.
    """
    z = full[::2, ::2].ravel()
    R = R2[::2, ::2].ravel()
    h, w = full[::2, ::2].shape
    # The pixel positions of the subsample, row by row [px].
    x = np.tile(np.arange(x0, x0 + 2 * w, 2, dtype=np.float64), h)
    y = np.repeat(np.arange(y0, y0 + 2 * h, 2, dtype=np.float64), w)
    best, best_cost = cands[0], np.inf
    for c in cands:
        cost = _candidate_cost(z, R, x, y, float(c[0]), float(c[1]), float(sigma))
        if cost < 0:
            # Ill-conditioned normal equations (e.g. R constant here): least squares decides.
            G = np.exp(-0.5 * ((x - c[0]) ** 2 + (y - c[1]) ** 2) / sigma ** 2)
            B = np.stack([np.ones_like(z), R, G, G * R], axis=1)
            coef, *_ = np.linalg.lstsq(B, z, rcond=None)
            r = z - B @ coef
            cost = float(r @ r)
        if cost < best_cost:
            best, best_cost = c, cost
    return np.asarray(best, dtype=float)


@njit(cache=True, nogil=True)
def _candidate_cost(z, R, x, y, cx, cy, sigma):
    """Residual sum of squares of :func:`_better_start`'s linear fit for one centre, or -1.

    Columns (1, R, G, G R), G a round Gaussian of ``sigma`` at (cx, cy); -1 when the
    normal equations are too ill-conditioned to trust.
    """
    n = len(z)
    G = np.empty(n)
    for k in range(n):
        G[k] = np.exp(-0.5 * ((x[k] - cx) ** 2 + (y[k] - cy) ** 2) / sigma ** 2)
    coef = np.empty(4)
    if not _linear_start(z, R, G, R, True, coef):
        return -1.0
    cost = 0.0
    for k in range(n):
        r = z[k] - (coef[0] + coef[1] * R[k] + coef[2] * G[k] + coef[3] * G[k] * R[k])
        cost += r * r
    return cost


@njit(cache=True, nogil=True)
def _spot_model(x, y, z, R, Rx, Ry, s2, with_r, p, G, Rq, r):
    """Fill G, Rq and the residual r = z - model(p) (the model of :func:`_fit_gauss`); return r . r."""
    cost = 0.0
    for k in range(len(z)):
        dx = x[k] - p[0]
        dy = y[k] - p[1]
        ux = p[2] * dx + p[3] * dy
        uy = p[3] * dx + p[4] * dy
        q = dx * ux + dy * uy
        if q > 80.0:
            q = 80.0
        g = np.exp(-0.5 * q)
        G[k] = g
        if with_r:
            rq = (ux * Rx[k] + uy * Ry[k]) * (-s2) + R[k]
            Rq[k] = rq
            m = p[5] + p[6] * R[k] + g * (p[7] + p[8] * rq)
        else:
            m = p[5] + p[6] * g
        r[k] = z[k] - m
        cost += r[k] * r[k]
    return cost


@njit(cache=True, nogil=True)
def _spot_jacobian(x, y, R, Rx, Ry, s2, with_r, fixed, qv, p, G, Rq, JT):
    """The Jacobian of the spot model at p, transposed: JT (nf, N), one row per parameter.

    With ``fixed`` the ellipse's shape is ``qv`` and its one size parameter t replaces
    (a11, a12, a22): rows (cx, cy, t, c0, ...) instead of (cx, cy, a11, a12, a22, c0, ...).
    Returns nf.
    """
    npar = 9 if with_r else 7
    row = np.empty(npar)
    for k in range(len(x)):
        dx = x[k] - p[0]
        dy = y[k] - p[1]
        ux = p[2] * dx + p[3] * dy
        uy = p[3] * dx + p[4] * dy
        gk = G[k]
        if with_r:
            rq = Rq[k]
            gw = gk * (p[7] + p[8] * rq)          # G times d f / d G
            gg = p[8] * s2 * gk
            row[0] = ux * gw + gg * (p[2] * Rx[k] + p[3] * Ry[k])
            row[1] = uy * gw + gg * (p[3] * Rx[k] + p[4] * Ry[k])
            row[2] = -0.5 * dx * dx * gw - gg * dx * Rx[k]
            row[3] = -dx * dy * gw - gg * (dy * Rx[k] + dx * Ry[k])
            row[4] = -0.5 * dy * dy * gw - gg * dy * Ry[k]
            row[5] = 1.0
            row[6] = R[k]
            row[7] = gk
            row[8] = gk * rq
        else:
            ag = p[6] * gk
            row[0] = ag * ux
            row[1] = ag * uy
            row[2] = -0.5 * ag * dx * dx
            row[3] = -ag * dx * dy
            row[4] = -0.5 * ag * dy * dy
            row[5] = 1.0
            row[6] = gk
        if fixed:
            JT[0, k] = row[0]
            JT[1, k] = row[1]
            JT[2, k] = row[2] * qv[0] + row[3] * qv[1] + row[4] * qv[2]
            for c in range(5, npar):
                JT[c - 2, k] = row[c]
        else:
            for c in range(npar):
                JT[c, k] = row[c]
    return npar - 2 if fixed else npar


@njit(cache=True, nogil=True, fastmath=True)
def _gram(JT, r, nf, JTJ, g):
    """JTJ = J^T J and g = J^T r from JT (nf rows used); fastmath lets the sums vectorise."""
    n = JT.shape[1]
    for a in range(nf):
        s = 0.0
        for k in range(n):
            s += JT[a, k] * r[k]
        g[a] = s
        for b in range(a, nf):
            s = 0.0
            for k in range(n):
                s += JT[a, k] * JT[b, k]
            JTJ[a, b] = s
            JTJ[b, a] = s


@njit(cache=True, nogil=True)
def _solve_small(A, b, n, tiny=0.0):
    """x with A[:n, :n] x = b[:n] by LU with partial pivoting (LAPACK's gesv).

    None if singular: a pivot at or below ``tiny`` (0: exactly singular, as gesv).
    """
    M = A[:n, :n].copy()
    x = b[:n].copy()
    for c in range(n):
        piv = c
        best = abs(M[c, c])
        for i in range(c + 1, n):
            if abs(M[i, c]) > best:
                best = abs(M[i, c])
                piv = i
        if best <= tiny:
            return None
        if piv != c:
            for j in range(n):
                t = M[c, j]
                M[c, j] = M[piv, j]
                M[piv, j] = t
            t = x[c]
            x[c] = x[piv]
            x[piv] = t
        for i in range(c + 1, n):
            f = M[i, c] / M[c, c]
            if f != 0.0:
                for j in range(c + 1, n):
                    M[i, j] -= f * M[c, j]
                x[i] -= f * x[c]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for j in range(i + 1, n):
            s -= M[i, j] * x[j]
        x[i] = s / M[i, i]
    return x


@njit(cache=True, nogil=True)
def _linear_start(z, R, G, Rq, with_r, out):
    """The linear parameters (c0, c1, alpha, beta) or (c0, A) for fixed G, Rq, by least squares.

    Normal equations on unit-scaled columns; False (out untouched) when they are too
    ill-conditioned to trust (e.g. R constant over the region), for np.linalg.lstsq to decide.
    """
    m = 4 if with_r else 2
    n = len(z)
    B = np.empty((m, n))
    for k in range(n):
        B[0, k] = 1.0
        if with_r:
            B[1, k] = R[k]
            B[2, k] = G[k]
            B[3, k] = G[k] * Rq[k]
        else:
            B[1, k] = G[k]
    N = np.empty((m, m))
    b = np.empty(m)
    _gram(B, z, m, N, b)
    scale = np.empty(m)
    for a in range(m):
        if N[a, a] <= 0.0:
            return False
        scale[a] = 1.0 / np.sqrt(N[a, a])
    for a in range(m):
        b[a] *= scale[a]
        for c in range(m):
            N[a, c] *= scale[a] * scale[c]
    sol = _solve_small(N, b, m, 1e-8)
    if sol is None:
        return False
    for a in range(m):
        out[a] = sol[a] * scale[a]
    return True


@njit(cache=True, nogil=True)
def _lm_spot(x, y, z, R, Rx, Ry, s2, with_r, fixed, qv, p, cost, iters):
    """Levenberg-Marquardt iterations of :func:`_fit_gauss` from p (its cost given); p is updated in place.

    Returns (cost, iterations used).
    """
    n = len(z)
    npar = 9 if with_r else 7
    G = np.empty(n)
    Rq = np.empty(n)
    r = np.empty(n)
    Gn = np.empty(n)
    Rqn = np.empty(n)
    rn = np.empty(n)
    JTJ = np.empty((npar, npar))
    JT = np.empty((npar, n))
    g = np.empty(npar)
    A = np.empty((npar, npar))
    pn = np.empty(npar)
    _spot_model(x, y, z, R, Rx, Ry, s2, with_r, p, G, Rq, r)
    lam = 1e-4
    n_iter = 0
    for it in range(1, iters + 1):
        n_iter = it
        nf = _spot_jacobian(x, y, R, Rx, Ry, s2, with_r, fixed, qv, p, G, Rq, JT)
        _gram(JT, r, nf, JTJ, g)
        improved = False
        done = False
        for _ in range(8):
            for a in range(nf):
                for b in range(nf):
                    A[a, b] = JTJ[a, b]
                d = JTJ[a, a]
                A[a, a] += lam * (d if d > 0 else 1.0)
            step = _solve_small(A, g, nf, 0.0)
            if step is None:
                lam *= 10
                continue
            if fixed:
                pn[0] = p[0] + step[0]
                pn[1] = p[1] + step[1]
                for c in range(3):
                    pn[2 + c] = p[2 + c] + step[2] * qv[c]
                for c in range(3, nf):
                    pn[c + 2] = p[c + 2] + step[c]
            else:
                for c in range(npar):
                    pn[c] = p[c] + step[c]
            if pn[2] <= 0 or pn[4] <= 0 or pn[2] * pn[4] - pn[3] ** 2 <= 0:
                lam *= 10
                continue
            cn = _spot_model(x, y, z, R, Rx, Ry, s2, with_r, pn, Gn, Rqn, rn)
            if cn < cost:
                done = (abs(step[0]) < 2e-3 and abs(step[1]) < 2e-3) or cost - cn < 1e-7 * cost
                p[:] = pn
                G, Gn = Gn, G
                Rq, Rqn = Rqn, Rq
                r, rn = rn, r
                cost = cn
                lam = max(lam / 10, 1e-7)
                improved = True
                break
            lam *= 10
        if not improved or done:
            break
    return cost, n_iter


def _fit_gauss(x, y, z, R, Rx, Ry, blur_var, starts, sigma_init, iters=12, shape=None):
    """Levenberg-Marquardt fit of the spot model to pixel values.

    With reflectance (``R`` given)::

        z = c0 + c1 R + alpha G + beta (G R + s2 grad G . grad R)

    ``G`` an elliptical Gaussian (centre ``cx, cy``, inverse covariance
    ``[[a11, a12], [a12, a22]]`` [1/px^2]). The ``s2`` term is the first-order
    effect of the lens blur (variance ``s2 = blur_var`` [px^2]) acting on the
    product of spot and reflectance, blur(G R) = G blur(R) + s2 grad G . grad
    blur(R) + ...: without it the centre is pulled toward a nearby edge by
    about s2 / sigma. ``s2`` is measured on the LED image's edges, not fitted:
    a free coefficient would trade off against the centre. Without
    reflectance: ``z = c0 + A G``.

    Parameters
    ----------
    x, y, z : (N,) ndarrays
        Pixel positions [px] and values [DN].
    R, Rx, Ry : (N,) ndarrays or None
        Relative reflectance and its gradient [1/px] at the pixels.
    blur_var : float
        s2 [px^2].
    starts : sequence of (2,) arrays
        Candidate starting centres [px]; the best by initial residual is used.
    sigma_init : float
        Starting spot size [px].
    shape : (2, 2) ndarray, optional
        The spot's inverse covariance up to a factor (``det = 1``): only that
        factor (the size) is fitted, not the ellipse.

    Returns
    -------
    (p, rms, n_iter) or None
        ``p = (cx, cy, a11, a12, a22, c0, c1, alpha, beta)`` (with
        reflectance) or ``(cx, cy, a11, a12, a22, c0, A)``; rms residual [DN];
        iterations used.
    """
    with_r = R is not None
    n = len(z)
    npar = 9 if with_r else 7
    s2 = float(blur_var)
    a0 = 1.0 / sigma_init ** 2
    p = np.zeros(npar)
    p[2:5] = (a0, 0.0, a0)
    qv = np.zeros(3)
    if shape is not None:
        Q = np.asarray(shape, dtype=float)
        qv = np.array([Q[0, 0], Q[0, 1], Q[1, 1]]) / np.sqrt(max(np.linalg.det(Q), 1e-18))
        p[2:5] = a0 * qv
    x, y, z = (np.ascontiguousarray(v, dtype=np.float64) for v in (x, y, z))
    if with_r:
        R, Rx, Ry = (np.ascontiguousarray(v, dtype=np.float64) for v in (R, Rx, Ry))
    else:
        R = Rx = Ry = np.empty(0)
    G, Rq, r = np.empty(n), np.empty(n), np.empty(n)
    # The linear parameters for each starting centre (one least-squares solve
    # each); the fit starts from the one that explains the pixels best.
    best = None
    for c in starts:
        pc = p.copy()
        pc[:2] = c
        _spot_model(x, y, z, R, Rx, Ry, s2, with_r, pc, G, Rq, r)
        lin = np.empty(npar - 5)
        if not _linear_start(z, R, G, Rq, with_r, lin):
            B = np.stack([np.ones(n), R, G, G * Rq] if with_r else [np.ones(n), G], axis=1)
            lin, *_ = np.linalg.lstsq(B, z, rcond=None)
        pc[5:] = lin
        cc = _spot_model(x, y, z, R, Rx, Ry, s2, with_r, pc, G, Rq, r)
        if best is None or cc < best[0]:
            best = (cc, pc)
    cost, p = best
    # The iterations run compiled (numba): in numpy, some 40 array operations per step
    # on a few thousand pixels cost more than the rest of the measurement.
    cost, n_iter = _lm_spot(x, y, z, R, Rx, Ry, s2, with_r, shape is not None, qv, p, cost, int(iters))
    if not np.isfinite(p).all():
        return None
    return p, float(np.sqrt(cost / max(n - npar, 1))), n_iter


@njit(cache=True, nogil=True)
def _gradient2d(f):
    """np.gradient of a 2-D float array (central differences, one-sided at the edges): (d/dy, d/dx)."""
    h, w = f.shape
    gy = np.zeros((h, w))
    gx = np.zeros((h, w))
    for i in range(h):
        for j in range(w):
            if h > 1:
                if i == 0:
                    gy[i, j] = f[1, j] - f[0, j]
                elif i == h - 1:
                    gy[i, j] = f[h - 1, j] - f[h - 2, j]
                else:
                    gy[i, j] = (f[i + 1, j] - f[i - 1, j]) / 2.0
            if w > 1:
                if j == 0:
                    gx[i, j] = f[i, 1] - f[i, 0]
                elif j == w - 1:
                    gx[i, j] = f[i, w - 1] - f[i, w - 2]
                else:
                    gx[i, j] = (f[i, j + 1] - f[i, j - 1]) / 2.0
    return gy, gx


@njit(cache=True, nogil=True)
def _centroid_kernel(full, bg, R2, normalised, x0, y0, out):
    """Weighted centroid and size of the spot image of :func:`locate_spot_weighted`.

    The image is ``full - bg`` or, ``normalised``, ``(full - bg R2) / max(R2, 0.05)``; its
    pixels above 20 % of its maximum weigh by their value; the size is from the area above
    half the maximum (2 pi ln2 sigma^2 for a Gaussian). out = (cx, cy, sigma) [px];
    False when the weights sum to <= 0.
    """
    h, w = full.shape
    img = np.empty((h, w))
    m = -np.inf
    for i in range(h):
        for j in range(w):
            if normalised:
                v = (full[i, j] - bg * R2[i, j]) / max(R2[i, j], 0.05)
            else:
                v = full[i, j] - bg
            img[i, j] = v
            if v > m:
                m = v
    sw = 0.0
    sx = 0.0
    sy = 0.0
    n_half = 0
    for i in range(h):
        for j in range(w):
            v = img[i, j]
            if v > 0.2 * m:
                sw += v
                sx += v * (j + x0)
                sy += v * (i + y0)
            if v > 0.5 * m:
                n_half += 1
    if sw <= 0:
        return False
    out[0] = sx / sw
    out[1] = sy / sw
    out[2] = np.sqrt(n_half / (2 * np.pi * np.log(2)))
    return True


@njit(cache=True, nogil=True)
def _fit_samples(full, R2, with_r, fy0, fy1, fx0, fx1, oy, ox, sub, x0, y0, saturation, half):
    """The fit's pixels of :func:`locate_spot_weighted`, in one pass.

    Over the fit region ``full[fy0:fy1, fx0:fx1]`` (indices into the first region, whose
    corner is pixel (x0, y0)): the saturated pixels (``>= saturation``) and those above
    ``half``, counted on every pixel; and every ``sub``-th pixel from (fy0 + oy, fx0 + ox)
    that is below saturation: its position x, y [px], value z [DN] and, ``with_r``, the
    reflectance R and its gradient (np.gradient's differences on R2: central inside,
    one-sided at R2's edges). Returns (x, y, z, R, Rx, Ry, n_saturated, n_above_half).
    """
    n_sat = 0
    n_half = 0
    for i in range(fy0, fy1):
        for j in range(fx0, fx1):
            v = full[i, j]
            if v >= saturation:
                n_sat += 1
            if v > half:
                n_half += 1
    ni = len(range(fy0 + oy, fy1, sub))
    nj = len(range(fx0 + ox, fx1, sub))
    m = ni * nj
    x = np.empty(m)
    y = np.empty(m)
    z = np.empty(m)
    nr = m if with_r else 0
    R = np.empty(nr)
    Rx = np.empty(nr)
    Ry = np.empty(nr)
    hh, ww = R2.shape
    k = 0
    for i in range(fy0 + oy, fy1, sub):
        for j in range(fx0 + ox, fx1, sub):
            v = full[i, j]
            if not v < saturation:
                continue
            x[k] = x0 + j
            y[k] = y0 + i
            z[k] = v
            if with_r:
                R[k] = R2[i, j]
                if ww < 2:
                    Rx[k] = 0.0
                elif j == 0:
                    Rx[k] = R2[i, 1] - R2[i, 0]
                elif j == ww - 1:
                    Rx[k] = R2[i, ww - 1] - R2[i, ww - 2]
                else:
                    Rx[k] = (R2[i, j + 1] - R2[i, j - 1]) / 2.0
                if hh < 2:
                    Ry[k] = 0.0
                elif i == 0:
                    Ry[k] = R2[1, j] - R2[0, j]
                elif i == hh - 1:
                    Ry[k] = R2[hh - 1, j] - R2[hh - 2, j]
                else:
                    Ry[k] = (R2[i + 1, j] - R2[i - 1, j]) / 2.0
            k += 1
    kr = k if with_r else 0
    return x[:k], y[:k], z[:k], R[:kr], Rx[:kr], Ry[:kr], n_sat, n_half


def locate_spot_weighted(laser_image, led_image=None, *, saturation: float = 250, border: int = 12,
                         max_fit_px: int = 6000, snap_radius: int = 3, shape=None) -> Spot:
    """Unbiased spot centre: a reflectance-normalised, saturation-aware Gaussian fit.

    1. The spot is found (the brightest pixel when it stands out from the
       board, else a top-hat of the downscaled image, which also finds a dim
       spot on a black square); a region of about +-3.5 sigma is cut from the
       full-resolution image.
    2. With ``led_image``: ``R`` = LED image over the region / its white
       level, the board's reflectance seen by the camera through the same blur;
       inside the squares (away from the edges) it is replaced by its mean per
       colour, so that the LED image's noise does not enter the model.
    3. Levenberg-Marquardt fit over the unsaturated pixels (``< saturation``)
       of ``laser = c0 + c1 R + G (alpha + beta R) + beta s2 grad G . grad R``:
       ``c0 + c1 R`` is the dim board under ambient light, ``G`` an elliptical
       Gaussian (centre, 2 x 2 inverse covariance); ``alpha + beta R`` lets the
       data say how much the spot's brightness follows the reflectance; the
       last term is the lens blur (variance ``s2``, measured on the LED
       image's edges) acting on spot x reflectance, which would otherwise pull
       the centre toward a nearby edge by about s2 / sigma. The centre of
       ``G`` is the centre of the irradiance: the black squares do not pull it
       toward the white one. The fit starts from the plain or from the
       reflectance-normalised centroid, whichever explains the region better.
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
    shape : (2, 2) ndarray or callable, optional
        The spot's shape in the image as an inverse covariance up to a factor
        (or a function of the spot's rough position (2,) [px] that returns
        it), e.g. from the board homography for a spot that is round on the
        table (``measure_point(spot_shape="round")``). Fixing the ellipse
        leaves one size parameter: on an edge, where half of the spot is dim,
        a free ellipse trades its width against the centre and is about twice
        as noisy. A wrong shape biases spots on edges, so the default is a
        free ellipse.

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
    try:
        co = _find_spot(gray, border)
    except DetectionFailure:
        if led is None:
            raise
        co = _find_spot_on_residual(gray, led, border)
    x0, x1, y0, y1 = _roi(co, gray.shape)
    quality = {"background": co.background, "noise": co.noise}
    full = gray[y0:y1, x0:x1].astype(np.float64)
    R2 = None
    blur_var = 0.0
    if led is not None:
        rr = _reflectance_roi(led, x0, x1, y0, y1, snap_radius)
        if rr is not None:
            R2, blur_var = rr
            quality["blur_var_px2"] = blur_var
    # Two weighted centroids and sizes: of the background-subtracted image (right
    # when the spot does not follow the reflectance) and of the same divided by
    # R (right when it does). The fit starts from the one that explains the
    # region better; the normalised one is the fallback.
    def centroid(normalised):
        out = np.empty(3)
        if not _centroid_kernel(full, co.background, R2 if normalised else full, normalised, x0, y0, out):
            return np.array(co.peak_xy, dtype=float), co.sigma
        return out[:2].copy(), float(out[2])

    c_raw, sig_raw = centroid(False)
    c_norm, sig_norm = c_raw, sig_raw
    if R2 is not None:
        c_norm, sig_norm = centroid(True)
    sig0 = min(max(max(sig_raw, sig_norm), 1.0), co.sigma * 1.5)
    start = c_raw
    if R2 is not None and np.hypot(*(c_norm - c_raw)) > 0.3:
        start = _better_start(full, R2, x0, y0, (c_raw, c_norm), sig0)
    xc, yc = float(start[0]), float(start[1])
    mid = np.rint(start).astype(int)
    # The fit region: +-3.2 sigma around the start, inside the first region.
    r = int(np.ceil(3.2 * sig0)) + 3
    fx0, fx1 = max(mid[0] - r, x0), min(mid[0] + r + 1, x1)
    fy0, fy1 = max(mid[1] - r, y0), min(mid[1] + r + 1, y1)
    quality["roi"] = (int(fx0), int(fx1), int(fy0), int(fy1))
    half = co.background + 0.5 * (co.peak - co.background)
    sub = max(1, int(np.ceil(np.sqrt((fy1 - fy0) * (fx1 - fx0) / max_fit_px))))
    quality["subsample"] = sub
    # The subsampling grid is offset to be centred on the start (symmetric sampling); the
    # saturated pixels are left out of the fit.
    with_r = R2 is not None
    x, y, z, R, Rx, Ry, n_sat, n_half = _fit_samples(
        full, R2 if with_r else _NO_R, with_r, int(fy0 - y0), int(fy1 - y0), int(fx0 - x0), int(fx1 - x0),
        int((mid[1] - fy0) % sub), int((mid[0] - fx0) % sub), sub, int(x0), int(y0), float(saturation), half)
    area = float(n_half)
    if not with_r:
        R = Rx = Ry = None
    starts = [start]
    if callable(shape):
        shape = shape(np.asarray(start, dtype=float))
    res = None
    if len(z) > 30:
        res = _fit_gauss(x, y, z, R, Rx, Ry, blur_var if with_r else 0.0, starts, sig0, shape=shape)
    method = "centroid"
    center = c_norm.copy()
    if res is not None:
        p, rms, n_iter = res
        quality["fit_iterations"] = n_iter
        inside = fx0 <= p[0] <= fx1 - 1 and fy0 <= p[1] <= fy1 - 1
        if inside and np.hypot(p[0] - xc, p[1] - yc) < 2.0 * sig0:
            center = p[:2].copy()
            method = "gauss-reflectance" if R is not None else "gauss"
            # det of the covariance = 1 / det of the inverse covariance, positive (the fit keeps it so).
            det_inv = p[2] * p[4] - p[3] ** 2
            quality.update(sigma_px=float((1.0 / det_inv) ** 0.25), fit_rms=rms, n_fit_px=len(z))
            if R is not None:
                tot = p[7] + p[8]
                quality["coupling"] = float(p[8] / tot) if abs(tot) > 1e-9 else float("nan")
    return Spot(center_px=center, peak=co.peak, area_px=area, saturated_px=n_sat, method=method,
                quality=quality)
