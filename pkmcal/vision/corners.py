"""Local chessboard corners in a view that sees only a few squares.

The eye-in-hand camera of the x-y measurement (paper, section 2.2) sees about
3.5 x 4.4 squares of a board that is much larger than the view, and its pose
changes a little at every grid point (the mount is not rigid, and there is no
hand-eye calibration). Full-board detectors that need the pattern size do not
apply, so both detectors here find the X-junctions that are in view and label
them on a *local* lattice: integer labels ``(i, j)`` with ``+i`` along the
board's ``+u`` axis and ``+j`` along ``+v``, shifted so that the smallest
labels in view are 0. Which board square label ``(0, 0)`` is follows later from
the commanded position (see :mod:`pkmcal.vision.datum`).

Two detectors:

- :func:`detect_corners_paper` -- the paper's: binarise, Canny edges, RANSAC
  lines (two families), intersections that sit on real X-junctions, then
  ``cv2.cornerSubPix``. Slow but transparent; returns the fitted lines.
- :func:`detect_corners_opencv` -- fast: a saddle (negative Hessian
  determinant) detector on a downscaled image, ``cv2.cornerSubPix`` at full
  resolution, lattice labelling verified by a homography. Optionally seeded
  from a previous homography.

``image_axes`` is the rough camera orientation, two tokens: the image axis and
sign that board ``+u`` roughly points along, then the one for board ``+v``.
``"x+y-"`` (the default) is a camera looking down with its x along machine x:
image +x ~ board +u, image +y ~ board -v. All eight are accepted: ``"x+y+"``,
``"x+y-"``, ``"x-y+"``, ``"x-y-"``, and the 90-degree-swapped ``"y+x+"``,
``"y+x-"``, ``"y-x+"``, ``"y-x-"`` (``"y+x-"``: image +y ~ board +u, image -x ~
board +v). "Roughly" means within +-45 degrees.

Every failure raises :class:`DetectionFailure` with a ``reason`` instead of
returning a doubtful answer.

Speed (issue 14): past OpenCV's filters and ``cornerSubPix``, the fast detector's steps (the
saddle maxima, the ring tests, the edge directions, the lattice labelling and its homographies,
the label checks, the visible board) run as numba kernels, about 0.8 ms of CPU per 700 x 875
view in all (``benchmarks/bench_vision.py``, measured on the shared 2-core machine at load 2,
against 2.3 ms before). They are written with plain loops, not numba's ``np.linalg``,
``np.median`` or array reductions, because those take numba seconds each to compile: a clean
checkout compiles the module's kernels once, in about 27 s of CPU (measured there), and caches
them in ``__pycache__``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit

from pkmcal.common.images import gray8

__all__ = [
    "FAILURE_REASONS",
    "Corners",
    "DetectionFailure",
    "Line",
    "as_gray",
    "detect_corners_opencv",
    "detect_corners_paper",
    "parse_image_axes",
    "square_size_estimate",
    "verify_labels",
]

FAILURE_REASONS = (
    "wrong_size",
    "dark_image",
    "saturated_image",
    "no_board",
    "too_few_lines",
    "too_few_corners",
    "spot_not_found",
    "spot_outside_view",
    "square_not_enclosed",
    "corrupt_image",
    "inconsistent_labels",
)


class DetectionFailure(Exception):
    """A measurement image could not be processed; nothing doubtful is returned.

    Parameters
    ----------
    reason : str
        One of :data:`FAILURE_REASONS`: ``"wrong_size"``, ``"dark_image"``,
        ``"saturated_image"``, ``"no_board"``, ``"too_few_lines"``,
        ``"too_few_corners"``, ``"spot_not_found"``, ``"spot_outside_view"``,
        ``"square_not_enclosed"``, ``"corrupt_image"``, ``"inconsistent_labels"`` (the lattice
        labels fail a check the homography cannot make: the colour of the squares, the
        directions of the board's edges, the size of the squares along each axis).
    message : str
        What was seen and what to do about it.

    Attributes
    ----------
    reason : str
        As given; a procedure can count failures per reason.
    """

    def __init__(self, reason: str, message: str):
        if reason not in FAILURE_REASONS:
            raise ValueError(f"unknown DetectionFailure reason {reason!r}; use one of {FAILURE_REASONS}")
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message


@dataclass
class Line:
    """A straight line fitted to edge pixels (the paper's detector).

    Attributes
    ----------
    point : (2,) ndarray
        A point on the line (the centroid of its inliers) [px].
    direction : (2,) ndarray
        Unit direction [-].
    n_inliers : int
        Edge pixels within the inlier distance.
    rms_px : float
        RMS perpendicular distance of the inliers to the line [px].
    family : int
        0 or 1: the two directions of the board's lines.
    endpoints_px : (2, 2) ndarray
        Extent of the inliers along the line, for drawing [px].
    """

    point: np.ndarray
    direction: np.ndarray
    n_inliers: int
    rms_px: float
    family: int = -1
    endpoints_px: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))

    @property
    def normal(self) -> np.ndarray:
        """(2,) unit normal [-]."""
        return np.array([-self.direction[1], self.direction[0]])

    @property
    def offset(self) -> float:
        """Signed distance of the line from the image origin along :attr:`normal` [px]."""
        return float(self.normal @ self.point)


@dataclass
class Corners:
    """Chessboard corners detected in one LED image, on a local lattice.

    Attributes
    ----------
    image_px : (N, 2) ndarray
        Corner positions as in the (distorted) image [px], OpenCV convention
        (x = column, y = row, pixel centres at integers).
    labels : (N, 2) ndarray of int
        Local lattice labels (i, j): +i along board +u, +j along board +v; the
        smallest label in view is 0 on each axis.
    detector : str
        ``"paper"`` or ``"opencv"`` (``"opencv-seeded"`` when a seed homography was used).
    lines : list of Line or None
        The paper's detector: the fitted lines (for the review notebook); else None.
    quality : dict
        Diagnostics: ``n_candidates``, ``n_rejected``, ``spacing_px`` (mean
        lattice step [px]), ``reproj_rms_px`` (homography fit, labels -> image
        [px]), and for the paper's detector ``n_lines`` and ``line_rms_px``.
    """

    image_px: np.ndarray
    labels: np.ndarray
    detector: str
    lines: list | None
    quality: dict

    def __len__(self) -> int:
        return len(self.image_px)

    def position_of(self, label) -> np.ndarray | None:
        """(2,) image position [px] of the corner with this (i, j) label, or None."""
        hit = np.flatnonzero((self.labels == np.asarray(label, dtype=int)).all(axis=1))
        return self.image_px[hit[0]].copy() if len(hit) else None


# --------------------------------------------------------------------------- helpers


def as_gray(image, name: str = "image") -> np.ndarray:
    """A single-channel uint8 view of a camera frame, or ``DetectionFailure("corrupt_image")``.

    The conversion is :func:`pkmcal.common.images.gray8` (uint16 scaled by 1/257, BGR to grey,
    floats as grey levels); a frame smaller than 16 pixels on a side is refused too.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) ndarray
    name : str
        Used in the message.

    Returns
    -------
    (H, W) ndarray of uint8
    """
    img = gray8(image, name, error=lambda msg: DetectionFailure("corrupt_image", msg))
    if min(img.shape) < 16:
        raise DetectionFailure("corrupt_image", f"{name} has shape {image.shape}; expected (H, W) or "
                               "(H, W, 3) with H, W >= 16")
    return img


_AXES_RE = re.compile(r"^([xy])([+-])([xy])([+-])$")
_AXES_PARSED: dict[str, np.ndarray] = {}


def parse_image_axes(image_axes: str) -> np.ndarray:
    """Image directions of board +u and +v from an ``image_axes`` string.

    Parameters
    ----------
    image_axes : str
        ``"x+y-"`` etc. (see the module docstring).

    Returns
    -------
    (2, 2) ndarray
        Row 0: unit image vector (x, y) that board +u roughly points along;
        row 1: the same for board +v.
    """
    # every detection parses its image_axes: the eight answers are kept (a copy is returned)
    known = _AXES_PARSED.get(image_axes) if isinstance(image_axes, str) else None
    if known is not None:
        return known.copy()
    m = _AXES_RE.match(str(image_axes).replace(" ", ""))
    if m is None or m.group(1) == m.group(3):
        raise ValueError(f"image_axes must be one of x+y+, x+y-, x-y+, x-y-, y+x+, y+x-, y-x+, y-x-; "
                         f"got {image_axes!r}")
    out = np.zeros((2, 2))
    for row, (ax, sg) in enumerate(((m.group(1), m.group(2)), (m.group(3), m.group(4)))):
        out[row, 0 if ax == "x" else 1] = 1.0 if sg == "+" else -1.0
    if isinstance(image_axes, str) and len(_AXES_PARSED) < 64:
        _AXES_PARSED[image_axes] = out.copy()
    return out


@njit(cache=True, nogil=True)
def _bilerp(img, x, y):
    """Bilinear sample of ``img`` at (x, y) [px], clamped at the edges (one point).

    The one sampler of the compiled ring tests and cell checks: the gathers and weights cost a
    dozen numpy calls per use, and the detector samples several hundred points per image.
    """
    h, w = img.shape
    x = min(max(x, 0.0), w - 1.001)
    y = min(max(y, 0.0), h - 1.001)
    x0 = int(x)
    y0 = int(y)
    fx = x - x0
    fy = y - y0
    a = np.float64(img[y0, x0])
    b = np.float64(img[y0, x0 + 1])
    c = np.float64(img[y0 + 1, x0])
    d = np.float64(img[y0 + 1, x0 + 1])
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


_RING_N = 16
_RING_ANGLES = np.arange(_RING_N) * (2 * np.pi / _RING_N)
_RING = np.stack([np.cos(_RING_ANGLES), np.sin(_RING_ANGLES)], axis=1)


def _x_junction_score(img: np.ndarray, pts: np.ndarray, radius: float, contrast: float) -> np.ndarray:
    """How much each point looks like a chessboard X-junction, in [-1, 1].

    Samples a ring around each point: an X-junction alternates dark, bright,
    dark, bright (four sign changes about the ring mean), opposite sides alike,
    with an amplitude comparable to the image contrast. Returns the
    opposite-side correlation times the relative amplitude, or -1 where the
    sign pattern is not an X.
    """
    if len(pts) == 0:
        return np.zeros(0)
    # Compiled (:func:`_x_junction_kernel`): in numpy the ring statistics were a dozen calls.
    pts = np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
    return _x_junction_kernel(np.ascontiguousarray(img), pts, float(radius), float(contrast))


@njit(cache=True, nogil=True)
def _sgn(x):
    return 1 if x > 0 else (-1 if x < 0 else 0)


@njit(cache=True, nogil=True)
def _x_junction_kernel(img, pts, radius, contrast):
    m = _RING_N
    out = np.empty(pts.shape[0])
    v = np.empty(m)
    for p in range(pts.shape[0]):
        mean = 0.0
        for k in range(m):
            v[k] = _bilerp(img, pts[p, 0] + radius * _RING[k, 0], pts[p, 1] + radius * _RING[k, 1])
            mean += v[k]
        mean /= m
        changes = 0
        for k in range(m):
            v[k] -= mean
        for k in range(m):
            if _sgn(v[k]) != _sgn(v[k - 1]):
                changes += 1
        if changes != 4:
            out[p] = -1.0
            continue
        num = 0.0
        vv = 0.0
        oo = 0.0
        av = 0.0
        for k in range(m):
            o = v[(k + m // 2) % m]
            num += v[k] * o
            vv += v[k] * v[k]
            oo += o * o
            av += abs(v[k])
        corr = num / max(np.sqrt(vv * oo), 1e-9)
        amp = av / m / max(contrast, 1e-9)
        out[p] = corr * min(amp / 0.25, 1.0)
    return out


def _subpix(gray: np.ndarray, pts: np.ndarray, half_win: int, iters: int = 40) -> np.ndarray:
    """cv2.cornerSubPix on (N, 2) points [px]; returns (N, 2) float64.

    A window clipped by the image edge biases cornerSubPix, so corners near the
    edge get a smaller window (at least 3 px).
    """
    if len(pts) == 0:
        return np.zeros((0, 2))
    h, w = gray.shape
    pts = np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
    hw_k = _subpix_windows(pts, w, h, int(half_win))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, iters, 0.001)
    if hw_k.min() == half_win:
        # the usual case, no corner near the edge: one call
        c = pts.astype(np.float32).reshape(-1, 1, 2)
        hw = int(half_win)
        return cv2.cornerSubPix(gray, c, (hw, hw), (-1, -1), crit).reshape(-1, 2).astype(np.float64)
    out = pts.copy()
    for hw in np.unique(hw_k):
        sel = hw_k == hw
        c = np.ascontiguousarray(pts[sel], dtype=np.float32).reshape(-1, 1, 2)
        out[sel] = cv2.cornerSubPix(gray, c, (int(hw), int(hw)), (-1, -1), crit).reshape(-1, 2)
    return out


@njit(cache=True, nogil=True)
def _subpix_windows(pts, w, h, half_win):
    """(N,) half window of each point [px]: ``half_win``, or less so as to stay 2 px inside the
    image (at least 3)."""
    out = np.empty(pts.shape[0], np.int64)
    for k in range(pts.shape[0]):
        edge = min(min(pts[k, 0], w - 1 - pts[k, 0]), min(pts[k, 1], h - 1 - pts[k, 1])) - 2
        # np.clip(floor(edge), 3, half_win), with NaN and far-off points at 3
        out[k] = min(int(np.floor(min(edge, 1e9))) if edge >= 3 else 3, half_win)
    return out


def _contrast(gray_small: np.ndarray) -> tuple[float, float]:
    """(dark level, bright level) of an image from its 5th and 95th percentiles [DN]."""
    # Compiled (numba): the detector asks for the levels of a dozen tiles per image.
    lo, hi = _contrast_kernel(np.ascontiguousarray(gray_small, dtype=np.uint8))
    return float(lo), float(hi)


@njit(cache=True, nogil=True)
def _contrast_kernel(img):
    """First levels whose cumulative share reaches 5 % and 95 %, as calcHist's histogram,
    np.cumsum and np.searchsorted find them: the share in float32, compared in float64
    (256 where none does)."""
    hist = np.zeros(256, np.int64)
    for v in img.ravel():
        hist[v] += 1
    total = np.float32(max(img.size, 1))
    lo = 256
    hi = 256
    c = np.float32(0.0)
    for v in range(256):
        c += np.float32(hist[v])
        share = c / total
        if lo == 256 and np.float64(share) >= 0.05:
            lo = v
        if hi == 256 and np.float64(share) >= 0.95:
            hi = v
            break
    return lo, hi


def _apply_h(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    # Compiled: the labelling maps point sets through homographies a dozen times per image,
    # and five numpy operations each cost more than the arithmetic.
    pts = np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
    return _apply_h_kernel(np.ascontiguousarray(H, dtype=np.float64), pts)


@njit(cache=True, nogil=True)
def _apply_h_kernel(H, pts):
    out = np.empty_like(pts)
    for k in range(pts.shape[0]):
        x = pts[k, 0]
        y = pts[k, 1]
        w = x * H[2, 0] + y * H[2, 1] + H[2, 2]
        out[k, 0] = (x * H[0, 0] + y * H[0, 1] + H[0, 2]) / w
        out[k, 1] = (x * H[1, 0] + y * H[1, 1] + H[1, 2]) / w
    return out


# --------------------------------------------------------------------------- lattice labelling


def _two_directions(angles: np.ndarray, weights: np.ndarray | None = None, min_sep_deg: float = 20.0):
    """The two dominant directions (mod pi) of a set of angles [rad], or None.

    A weighted histogram of the angles mod pi (2-degree bins, smoothed over 6 degrees, circular):
    the highest peak, then the highest peak at least ``min_sep_deg`` from it. Unlike a four-fold
    mean, this does not assume the two directions are perpendicular, so a sheared lattice keeps
    its own two directions.
    """
    a = np.ascontiguousarray(np.asarray(angles, dtype=np.float64).ravel())
    if len(a) < 2:
        return None
    w = np.ones(len(a)) if weights is None else np.ascontiguousarray(np.asarray(weights, dtype=np.float64).ravel())
    out = np.empty(2)
    return out if _two_directions_kernel(a, w, float(min_sep_deg), out) else None


_SMOOTH = np.array([1.0, 2.0, 3.0, 2.0, 1.0])
_PEAK_HALF_WIDTH = float(np.radians(8))


@njit(cache=True, nogil=True)
def _two_directions_kernel(angles, w, min_sep_deg, out):
    """:func:`_two_directions` into ``out`` (2,) [rad]; False where it returns None."""
    n = angles.shape[0]
    nb = 90
    a = np.empty(n)
    hist = np.zeros(nb)
    for i in range(n):
        a[i] = angles[i] % np.pi
        hist[min(int(a[i] / np.pi * nb), nb - 1)] += w[i]
    sm = np.empty(nb)
    for i in range(nb):
        t = 0.0
        for j in range(5):
            t += _SMOOTH[j] * hist[(i + j - 2) % nb]
        sm[i] = t
    b1 = 0
    for i in range(nb):
        if sm[i] > sm[b1]:
            b1 = i
    sep = int(np.ceil(min_sep_deg / 2.0))
    b2 = -1
    best = -1.0
    for i in range(nb):
        val = sm[i] if abs((i - b1 + nb // 2) % nb - nb // 2) >= sep else -1.0
        if b2 < 0 or val > best:
            best = val
            b2 = i
    if best <= 0.15 * sm[b1]:
        return False
    for r in range(2):
        b = b1 if r == 0 else b2
        # refine each peak: the circular mean of the angles within 8 degrees of it
        c = (b + 0.5) * np.pi / nb
        sw = 0.0
        swd = 0.0
        hit = False
        for i in range(n):
            d = (a[i] - c + np.pi / 2) % np.pi - np.pi / 2
            if abs(d) < _PEAK_HALF_WIDTH:
                sw += w[i]
                swd += w[i] * d
                hit = True
        out[r] = c + (swd / max(sw, 1e-12) if hit else 0.0)
    return True


_EDGE_RING_N = 48
_EDGE_RING_ANGLES = np.arange(_EDGE_RING_N) * (2 * np.pi / _EDGE_RING_N)
_EDGE_RING = np.stack([np.cos(_EDGE_RING_ANGLES), np.sin(_EDGE_RING_ANGLES)], axis=1)
_EDGE_RING_STEP = 2 * np.pi / _EDGE_RING_N


def _edge_directions(img: np.ndarray, pts: np.ndarray, radius: float) -> np.ndarray | None:
    """Image directions of the board's two edge families, from the X-junctions themselves.

    A ring of ``radius`` [px] around each corner crosses its four edge rays where the grey level
    crosses the ring's mean; the crossing angles, taken mod pi, cluster at the two edge
    directions. This uses the image, not the corners' positions, so it is a labelling basis
    independent of the lattice geometry: on a sheared lattice a diagonal can be as short as a
    side, but no edge runs along it.

    Returns
    -------
    (2, 2) ndarray or None
        Two unit line directions (x, y) [-], or None when fewer than 3 corners show a clean X.
    """
    if len(pts) < 3:
        return None
    out = np.empty((2, 2))
    pts = np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
    return out if _edge_directions_kernel(np.ascontiguousarray(img), pts, float(radius), out) else None


@njit(cache=True, nogil=True)
def _edge_directions_kernel(img, pts, radius, out):
    """:func:`_edge_directions` into ``out`` (2, 2); False where it returns None."""
    m = _EDGE_RING_N
    n = pts.shape[0]
    v = np.empty(m)
    ang = np.empty(4 * n)
    n_ang = 0
    n_good = 0
    for p in range(n):
        mean = 0.0
        for k in range(m):
            v[k] = _bilerp(img, pts[p, 0] + radius * _EDGE_RING[k, 0], pts[p, 1] + radius * _EDGE_RING[k, 1])
            mean += v[k]
        mean /= m
        for k in range(m):
            v[k] -= mean
        n_cross = 0
        for k in range(m):
            s0 = _sgn(v[k])
            if s0 != _sgn(v[(k + 1) % m]) and s0 != 0:
                n_cross += 1
        if n_cross != 4:
            continue
        n_good += 1
        for k in range(m):
            nxt = v[(k + 1) % m]
            s0 = _sgn(v[k])
            if s0 != _sgn(nxt) and s0 != 0:
                ang[n_ang] = (k + v[k] / (v[k] - nxt)) * _EDGE_RING_STEP
                n_ang += 1
    if n_good < 3:
        return False
    dirs = np.empty(2)
    ones = np.empty(n_ang)
    for k in range(n_ang):
        ones[k] = 1.0
    if not _two_directions_kernel(ang[:n_ang], ones, 20.0, dirs):
        return False
    for r in range(2):
        out[r, 0] = np.cos(dirs[r])
        out[r, 1] = np.sin(dirs[r])
    return True


@njit(cache=True, nogil=True)
def _nn_distances(pts):
    """(N,) distance of each point of (N, 2) ``pts`` to its nearest other point [px] (inf alone)."""
    n = pts.shape[0]
    nn = np.empty(n)
    for i in range(n):
        nn[i] = np.inf
    for i in range(n):
        for j in range(n):
            if j != i:
                d = np.hypot(pts[j, 0] - pts[i, 0], pts[j, 1] - pts[i, 1])
                if d < nn[i]:
                    nn[i] = d
    return nn


@njit(cache=True, nogil=True)
def _median_nn_kernel(pts):
    return _median(_nn_distances(pts))


def _median_spacing(pts: np.ndarray) -> float:
    """Median nearest-neighbour distance of (N, 2) points [px], N >= 2 (compiled: one call, no N x N arrays)."""
    return float(_median_nn_kernel(np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2))))


_COS_10 = float(np.cos(np.radians(10)))


@njit(cache=True, nogil=True)
def _lattice_steps_kernel(pts, directions, steps):
    """The steps of :func:`_lattice_vectors` along given edge directions into ``steps`` (2, 2) [px];
    returns the shorter step's length [px], or -1 where fewer than two corners have a neighbour
    along a direction."""
    n = pts.shape[0]
    s = _median(_nn_distances(pts))
    lengths = np.empty(n)
    for a in range(2):
        d0 = directions[a, 0]
        d1 = directions[a, 1]
        n_len = 0
        for i in range(n):
            best = np.inf
            for j in range(n):
                if j == i:
                    continue
                dx = pts[j, 0] - pts[i, 0]
                dy = pts[j, 1] - pts[i, 1]
                dist = np.hypot(dx, dy)
                if abs((dx * d0 + dy * d1) / max(dist, 1e-9)) > _COS_10 and dist < 3.0 * s and dist < best:
                    best = dist
            if best < np.inf:
                lengths[n_len] = best
                n_len += 1
        if n_len < 2:
            return -1.0
        step = _median(lengths[:n_len])
        steps[a, 0] = step * d0
        steps[a, 1] = step * d1
    return min(np.hypot(steps[0, 0], steps[0, 1]), np.hypot(steps[1, 0], steps[1, 1]))


def _lattice_vectors(pts: np.ndarray, axes: np.ndarray, directions: np.ndarray | None = None):
    """Local lattice steps e_u, e_v [px] (image vectors of one square along +u, +v).

    With ``directions`` (the two edge directions in the image, :func:`_edge_directions`) each
    step is the median shortest neighbour vector along its edge direction, whatever the angle
    between the two and their lengths (sheared and stretched squares). Without, the steps come
    from the neighbour vectors alone, which assumes roughly square squares.
    """
    if directions is not None:
        steps = np.empty((2, 2))
        s = _lattice_steps_kernel(np.ascontiguousarray(pts, dtype=np.float64),
                                  np.ascontiguousarray(directions, dtype=np.float64), steps)
        if s < 0:
            return None
        a, b = steps
    else:
        d = pts[None, :, :] - pts[:, None, :]
        dist = np.hypot(d[..., 0], d[..., 1])
        np.fill_diagonal(dist, np.inf)
        s = float(np.median(dist.min(axis=1)))
        mask = (dist > 0.6 * s) & (dist < 1.3 * s)
        vec = d[mask]
        if len(vec) < 2:
            return None
        ang = np.arctan2(vec[:, 1], vec[:, 0])
        # The four lattice directions coincide under angle * 4: their mean gives the orientation.
        theta0 = np.angle(np.mean(np.exp(4j * ang))) / 4.0
        rel = np.mod(ang - theta0 + np.pi / 4, np.pi / 2) - np.pi / 4
        if np.median(np.abs(rel)) > np.radians(20):
            return None
        fam = (np.round((ang - theta0) / (np.pi / 2)).astype(int)) % 2
        steps = []
        for f in (0, 1):
            v = vec[fam == f]
            if len(v) == 0:
                return None
            ref = np.array([np.cos(theta0 + f * np.pi / 2), np.sin(theta0 + f * np.pi / 2)])
            v = np.where((v @ ref)[:, None] < 0, -v, v)
            steps.append(np.median(v, axis=0))
        a, b = steps
    e = np.empty((2, 2))
    gap = _orient_steps(np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
                        np.ascontiguousarray(axes, dtype=np.float64), e)
    if gap < 4.0:
        # Both lattice axes are about 45 degrees from the one image_axes names for +u: which is
        # +u is a guess, and a wrong guess would label every corner wrongly.
        raise DetectionFailure("inconsistent_labels", "both lattice axes are within 4 degrees of being equally "
                               f"near the image direction image_axes gives for board +u ({axes[0].tolist()}); the "
                               "camera is turned about 45 degrees from image_axes. Turn the camera or fix image_axes")
    return e[0], e[1], float(s)


@njit(cache=True, nogil=True)
def _orient_steps(a, b, axes, out):
    """Which of the lattice steps a, b (2,) [px] and their opposites are +u and +v.

    ``axes`` (2, 2): image_axes' rough image directions of +u and +v. Row 0 of ``out`` becomes
    e_u, the step nearest the +u direction; row 1 e_v, the sign of the other step nearest +v.
    Returns how much nearer +u the chosen axis is than the other axis [deg].
    """
    c = np.empty((4, 2))
    for q in range(2):
        c[0, q] = a[q]
        c[1, q] = -a[q]
        c[2, q] = b[q]
        c[3, q] = -b[q]
    k = 0
    cu = np.empty(4)
    for i in range(4):
        cu[i] = (c[i, 0] * axes[0, 0] + c[i, 1] * axes[0, 1]) / np.hypot(c[i, 0], c[i, 1])
        if cu[i] > cu[k]:
            k = i
    rival = max(cu[2], cu[3]) if k < 2 else max(cu[0], cu[1])
    gap = np.degrees(np.arccos(min(max(rival, -1.0), 1.0)) - np.arccos(min(max(cu[k], -1.0), 1.0)))
    o0 = 2 if k < 2 else 0
    v0 = c[o0, 0] * axes[1, 0] + c[o0, 1] * axes[1, 1]
    v1 = c[o0 + 1, 0] * axes[1, 0] + c[o0 + 1, 1] * axes[1, 1]
    kv = o0 if v0 >= v1 else o0 + 1
    for q in range(2):
        out[0, q] = c[k, q]
        out[1, q] = c[kv, q]
    return gap


def _fit_h(labels: np.ndarray, px: np.ndarray) -> np.ndarray | None:
    """Least-squares homography labels -> px, (3, 3), or None if degenerate.

    Normalised DLT (Hartley): the labelling loop calls this several times per
    image, and it is five times faster than cv2.findHomography for 20 points.
    """
    if len(labels) < 4:
        return None
    # Compiled (numba): the same steps in numpy were some 40 calls, several per refit.
    H = np.empty((3, 3))
    src = np.ascontiguousarray(labels, dtype=np.float64).reshape(-1, 2)
    dst = np.ascontiguousarray(px, dtype=np.float64).reshape(-1, 2)
    return H if _fit_h_kernel(src, dst, len(src), H) else None


@njit(cache=True, nogil=True)
def _dlt_normaliser(p, n):
    """Hartley's similarity for the first ``n`` of (N, 2) points: centroid to 0, mean distance sqrt(2)."""
    cx = 0.0
    cy = 0.0
    for k in range(n):
        cx += p[k, 0]
        cy += p[k, 1]
    cx /= n
    cy /= n
    s = 0.0
    for k in range(n):
        s += (p[k, 0] - cx) ** 2 + (p[k, 1] - cy) ** 2
    d = np.sqrt(s / n)
    k = np.sqrt(2.0) / max(d, 1e-12)
    T = np.zeros((3, 3))
    T[0, 0] = k
    T[0, 2] = -k * cx
    T[1, 1] = k
    T[1, 2] = -k * cy
    T[2, 2] = 1.0
    return T


@njit(cache=True, nogil=True)
def _fit_h_kernel(src, dst, n, H):
    """Normalised DLT of :func:`_fit_h` on the first ``n`` rows of ``src`` and ``dst`` into H;
    False where it returns None."""
    mx = 0.0
    my = 0.0
    for k in range(n):
        mx += src[k, 0]
        my += src[k, 1]
    mx /= n
    my /= n
    c00 = 0.0
    c01 = 0.0
    c11 = 0.0
    for k in range(n):
        dx = src[k, 0] - mx
        dy = src[k, 1] - my
        c00 += dx * dx
        c01 += dx * dy
        c11 += dy * dy
    if c00 * c11 - c01 * c01 <= 1e-9 * max(c00 + c11, 1e-12) ** 2:
        return False                     # all on one line
    Ts = _dlt_normaliser(src, n)
    Td = _dlt_normaliser(dst, n)
    A = np.zeros((2 * n, 9))
    for k in range(n):
        ax = Ts[0, 0] * src[k, 0] + Ts[0, 2]
        ay = Ts[1, 1] * src[k, 1] + Ts[1, 2]
        bx = Td[0, 0] * dst[k, 0] + Td[0, 2]
        by = Td[1, 1] * dst[k, 1] + Td[1, 2]
        A[2 * k, 0] = ax
        A[2 * k, 1] = ay
        A[2 * k, 2] = 1.0
        A[2 * k, 6] = -bx * ax
        A[2 * k, 7] = -bx * ay
        A[2 * k, 8] = -bx
        A[2 * k + 1, 3] = ax
        A[2 * k + 1, 4] = ay
        A[2 * k + 1, 5] = 1.0
        A[2 * k + 1, 6] = -by * ax
        A[2 * k + 1, 7] = -by * ay
        A[2 * k + 1, 8] = -by
    # The solution is the right singular vector of A's smallest singular value; a second one
    # near zero means the points do not determine H.
    h = np.empty(9)
    second, largest = _null_vector(A, h)
    if not second >= 1e-9 * largest:
        return False
    # H = Td^-1 Hn Ts, with Td^-1 of the similarity Td written out
    ts = Ts[0, 0]
    td = Td[0, 0]
    Hd = np.empty((3, 3))
    for i in range(3):
        r0 = h[3 * i] * ts
        r1 = h[3 * i + 1] * ts
        r2 = h[3 * i] * Ts[0, 2] + h[3 * i + 1] * Ts[1, 2] + h[3 * i + 2]
        Hd[i, 0] = r0
        Hd[i, 1] = r1
        Hd[i, 2] = r2
    for j in range(3):
        Hd[0, j] = (Hd[0, j] - Td[0, 2] * Hd[2, j]) / td
        Hd[1, j] = (Hd[1, j] - Td[1, 2] * Hd[2, j]) / td
    for i in range(3):
        for j in range(3):
            if not np.isfinite(Hd[i, j]):
                return False
    if abs(Hd[2, 2]) < 1e-15:
        return False
    h22 = Hd[2, 2]
    for i in range(3):
        for j in range(3):
            Hd[i, j] /= h22
    det = (Hd[0, 0] * (Hd[1, 1] * Hd[2, 2] - Hd[1, 2] * Hd[2, 1])
           - Hd[0, 1] * (Hd[1, 0] * Hd[2, 2] - Hd[1, 2] * Hd[2, 0])
           + Hd[0, 2] * (Hd[1, 0] * Hd[2, 1] - Hd[1, 1] * Hd[2, 0]))
    if abs(det) < 1e-12:
        return False
    for i in range(3):
        for j in range(3):
            H[i, j] = Hd[i, j]
    return True


@njit(cache=True, nogil=True)
def _null_vector(A, out):
    """The right singular vector of (m, 9) ``A`` (m >= 8) for its smallest singular value, into
    ``out`` (9,); returns (second smallest, largest) singular value.

    Householder QR first (the 9 x 9 triangle has A's singular values and right singular
    vectors), then one-sided Jacobi (Hestenes) on the triangle: accurate like LAPACK's SVD, and
    a few lines that compile in a fraction of a second where numba's LAPACK bindings took
    seconds.
    """
    m = A.shape[0]
    R = A.copy()
    v = np.empty(m)
    for j in range(min(9, m)):
        norm = 0.0
        for i in range(j, m):
            norm += R[i, j] * R[i, j]
        norm = np.sqrt(norm)
        if norm == 0.0:
            continue
        alpha = -norm if R[j, j] > 0 else norm
        vn = 0.0
        for i in range(j, m):
            v[i] = R[i, j]
        v[j] -= alpha
        for i in range(j, m):
            vn += v[i] * v[i]
        if vn == 0.0:
            continue
        for k in range(j, 9):
            d = 0.0
            for i in range(j, m):
                d += v[i] * R[i, k]
            d *= 2.0 / vn
            for i in range(j, m):
                R[i, k] -= d * v[i]
    U = np.zeros((9, 9))
    for i in range(min(9, m)):
        for k in range(i, 9):
            U[i, k] = R[i, k]
    V = np.zeros((9, 9))
    for i in range(9):
        V[i, i] = 1.0
    for _ in range(60):
        rotated = False
        for p in range(8):
            for q in range(p + 1, 9):
                a = 0.0
                b = 0.0
                g = 0.0
                for i in range(9):
                    a += U[i, p] * U[i, p]
                    b += U[i, q] * U[i, q]
                    g += U[i, p] * U[i, q]
                if g == 0.0 or abs(g) <= 1e-15 * np.sqrt(a * b):
                    continue
                rotated = True
                zeta = (b - a) / (2.0 * g)
                t = (1.0 if zeta >= 0 else -1.0) / (abs(zeta) + np.hypot(1.0, zeta))
                c = 1.0 / np.hypot(1.0, t)
                s = c * t
                for i in range(9):
                    up = U[i, p]
                    uq = U[i, q]
                    U[i, p] = c * up - s * uq
                    U[i, q] = s * up + c * uq
                    vp = V[i, p]
                    vq = V[i, q]
                    V[i, p] = c * vp - s * vq
                    V[i, q] = s * vp + c * vq
        if not rotated:
            break
    sv = np.empty(9)
    for k in range(9):
        t = 0.0
        for i in range(9):
            t += U[i, k] * U[i, k]
        sv[k] = np.sqrt(t)
    k0 = 0
    for k in range(9):
        if sv[k] < sv[k0]:
            k0 = k
    second = np.inf
    largest = 0.0
    for k in range(9):
        largest = max(largest, sv[k])
        if k != k0:
            second = min(second, sv[k])
    for i in range(9):
        out[i] = V[i, k0]
    return second, largest


@njit(cache=True, nogil=True)
def _copy3(src, dst):
    """Copy a 3 x 3 matrix element by element (numba compiles slice assignment slowly)."""
    for i in range(3):
        for j in range(3):
            dst[i, j] = src[i, j]


@njit(cache=True, nogil=True)
def _inv3(M, out):
    """Inverse of the 3 x 3 ``M`` into ``out`` (the adjugate over the determinant); returns the
    determinant (the inverse is not written where it is 0)."""
    c00 = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
    c01 = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
    c02 = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
    det = M[0, 0] * c00 + M[0, 1] * c01 + M[0, 2] * c02
    if det == 0.0:
        return det
    out[0, 0] = c00 / det
    out[1, 0] = c01 / det
    out[2, 0] = c02 / det
    out[0, 1] = (M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2]) / det
    out[1, 1] = (M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]) / det
    out[2, 1] = (M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1]) / det
    out[0, 2] = (M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1]) / det
    out[1, 2] = (M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2]) / det
    out[2, 2] = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]) / det
    return det


@njit(cache=True, nogil=True)
def _median(a):
    """Median of a non-empty 1-D float array, as ``np.median`` (the mean of the two middle values
    for an even length).

    Wirth's selection on a copy. The kernels here use plain loops rather than numba's
    ``np.median``, ``np.sort`` or array reductions, which take it a second or more each to
    compile (the first call after a clean checkout compiles every kernel).
    """
    n = a.shape[0]
    b = np.empty(n)
    for i in range(n):
        b[i] = a[i]
    k = n // 2
    lo = 0
    hi = n - 1
    while lo < hi:
        x = b[k]
        i = lo
        j = hi
        while i <= j:
            while b[i] < x:
                i += 1
            while x < b[j]:
                j -= 1
            if i <= j:
                t = b[i]
                b[i] = b[j]
                b[j] = t
                i += 1
                j -= 1
        if j < k:
            lo = i
        if k < i:
            hi = j
    if n % 2:
        return b[k]
    lower = b[0]                         # b[:k] holds the k smallest: the largest of them
    for q in range(1, k):
        lower = max(lower, b[q])
    return (lower + b[k]) / 2.0


@njit(cache=True, nogil=True)
def _h_map(H, x, y):
    """(x, y) through the homography H: one point, the arithmetic of :func:`_apply_h_kernel`."""
    w = x * H[2, 0] + y * H[2, 1] + H[2, 2]
    return (x * H[0, 0] + y * H[0, 1] + H[0, 2]) / w, (x * H[1, 0] + y * H[1, 1] + H[1, 2]) / w


@njit(cache=True, nogil=True)
def _gather_selected(lab, pts, sel, src, dst):
    """The rows of ``lab`` (N, 2) int and ``pts`` (N, 2) [px] where ``sel``, into the first rows of
    ``src`` (as float) and ``dst``; returns how many."""
    m = 0
    for k in range(sel.shape[0]):
        if sel[k]:
            src[m, 0] = lab[k, 0]
            src[m, 1] = lab[k, 1]
            dst[m, 0] = pts[k, 0]
            dst[m, 1] = pts[k, 1]
            m += 1
    return m


@njit(cache=True, nogil=True)
def _selection_changed(sel, lab, memo_sel, memo_lab):
    """Whether ``sel`` or the labels it selects differ from ``memo_sel`` and theirs, which then
    become them: the labelling often refits the very same set, whose H it has just fitted."""
    n = sel.shape[0]
    changed = False
    for k in range(n):
        if sel[k] != memo_sel[k] or (sel[k] and (lab[k, 0] != memo_lab[k, 0] or lab[k, 1] != memo_lab[k, 1])):
            changed = True
        memo_sel[k] = sel[k]
        memo_lab[k, 0] = lab[k, 0]
        memo_lab[k, 1] = lab[k, 1]
    return changed


@njit(cache=True, nogil=True)
def _round_labels(labf, lab, resid):
    """Nearest integer labels of ``labf`` (N, 2) into ``lab``, and each row's largest distance to them."""
    for k in range(labf.shape[0]):
        r = 0.0
        for c in range(2):
            v = np.rint(labf[k, c])
            lab[k, c] = int(v)
            r = max(r, abs(labf[k, c] - v))
        resid[k] = r


@njit(cache=True, nogil=True)
def _label_kernel(pts, e_u, e_v, s, tol, lab, ok, H):
    """The labelling of :func:`_label_lattice` from the lattice steps e_u, e_v (2,) [px].

    Fills ``lab`` (N, 2) int, ``ok`` (N,) bool (the corners kept) and ``H`` (3, 3, labels -> px);
    returns 0, or 1 when no homography could be fitted, 2 when fewer than 4 corners agree with it.
    """
    n = pts.shape[0]
    M = np.empty((2, 2))
    M[0, 0] = e_u[0]
    M[1, 0] = e_u[1]
    M[0, 1] = e_v[0]
    M[1, 1] = e_v[1]
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    if not abs(det) > 1e-12 * (M[0, 0] ** 2 + M[0, 1] ** 2 + M[1, 0] ** 2 + M[1, 1] ** 2):
        return 1                         # parallel steps: no lattice
    Mi = np.empty((2, 2))
    Mi[0, 0] = M[1, 1] / det
    Mi[0, 1] = -M[0, 1] / det
    Mi[1, 0] = -M[1, 0] / det
    Mi[1, 1] = M[0, 0] / det
    col = np.empty(n)
    for k in range(n):
        col[k] = pts[k, 0]
    cx = _median(col)
    for k in range(n):
        col[k] = pts[k, 1]
    cy = _median(col)
    i0 = 0
    best = np.inf
    for k in range(n):
        d = np.hypot(pts[k, 0] - cx, pts[k, 1] - cy)
        if d < best:
            best = d
            i0 = k
    labf = np.empty((n, 2))
    resid = np.empty(n)
    for k in range(n):
        dx = pts[k, 0] - pts[i0, 0]
        dy = pts[k, 1] - pts[i0, 1]
        labf[k, 0] = dx * Mi[0, 0] + dy * Mi[0, 1]
        labf[k, 1] = dx * Mi[1, 0] + dy * Mi[1, 1]
    _round_labels(labf, lab, resid)
    n_close = 0
    for k in range(n):
        if resid[k] < 0.2:
            n_close += 1
    if n_close / n >= 0.9:
        # Mild perspective: the local lattice steps label the whole view at once.
        for k in range(n):
            ok[k] = resid[k] < 0.2
        radii = (10**6, 0, 0, 0)
        n_radii = 1
    else:
        # Grow the labelled set: a homography fitted on the corners next to the
        # centre extrapolates well over a few squares, and each refit reaches further.
        for k in range(n):
            ok[k] = resid[k] < 0.3 and max(abs(lab[k, 0]), abs(lab[k, 1])) <= 1
        radii = (2, 4, 8, 10**6)
        n_radii = 4
    have_h = False
    Hn = np.empty((3, 3))
    src = np.empty((n, 2))
    dst = np.empty((n, 2))
    # the last fit's set, labels and outcome: refitting the same set gives the same H (still in Hn)
    memo_sel = np.zeros(n, np.bool_)
    memo_lab = np.empty((n, 2), np.int64)
    memo_used = False
    memo_ok = False
    grow_tol = max(tol * 3, 0.08 * s)
    for r in range(n_radii):
        radius = radii[r]
        if _selection_changed(ok, lab, memo_sel, memo_lab) or not memo_used:
            m = _gather_selected(lab, pts, ok, src, dst)
            memo_ok = m >= 4 and _fit_h_kernel(src, dst, m, Hn)
            memo_used = True
        if memo_ok:
            _copy3(Hn, H)
            have_h = True
            Hi = np.empty((3, 3))
            _inv3(H, Hi)
            for k in range(n):
                labf[k, 0], labf[k, 1] = _h_map(Hi, pts[k, 0], pts[k, 1])
        else:
            l0 = lab[i0, 0]
            l1 = lab[i0, 1]
            for k in range(n):
                dx = pts[k, 0] - pts[i0, 0]
                dy = pts[k, 1] - pts[i0, 1]
                labf[k, 0] = dx * Mi[0, 0] + dy * Mi[0, 1] + l0
                labf[k, 1] = dx * Mi[1, 0] + dy * Mi[1, 1] + l1
        _round_labels(labf, lab, resid)
        done = True
        for k in range(n):
            near = max(abs(lab[k, 0] - lab[i0, 0]), abs(lab[k, 1] - lab[i0, 1])) <= radius
            done = done and near
            good = resid[k] < 0.3 and near
            if good and have_h:
                x, y = _h_map(H, np.float64(lab[k, 0]), np.float64(lab[k, 1]))
                good = np.hypot(x - pts[k, 0], y - pts[k, 1]) < grow_tol
            ok[k] = good
        if done:
            break
    if not have_h:
        return 1
    err = np.empty(n)
    good = np.empty(n, np.bool_)
    keep = np.empty(n, np.bool_)
    for it in range(3):
        same = True
        for k in range(n):
            x, y = _h_map(H, np.float64(lab[k, 0]), np.float64(lab[k, 1]))
            err[k] = np.hypot(x - pts[k, 0], y - pts[k, 1])
            good[k] = ok[k] and err[k] < tol
            same = same and good[k] == ok[k]
        if it > 0 and same:
            break
        # Two candidates on one label: keep the one that fits best (the first of equals).
        for k in range(n):
            keep[k] = good[k]
            if good[k]:
                for j in range(n):
                    if (good[j] and j != k and lab[j, 0] == lab[k, 0] and lab[j, 1] == lab[k, 1]
                            and (err[j] < err[k] or (err[j] == err[k] and j < k))):
                        keep[k] = False
                        break
        for k in range(n):
            good[k] = keep[k]
        if _selection_changed(good, lab, memo_sel, memo_lab) or not memo_used:
            m = _gather_selected(lab, pts, good, src, dst)
            memo_ok = m >= 4 and _fit_h_kernel(src, dst, m, Hn)
            memo_used = True
        if not memo_ok:
            break
        _copy3(Hn, H)
        for k in range(n):
            ok[k] = good[k]
    n_ok = 0
    for k in range(n):
        if ok[k]:
            n_ok += 1
    return 2 if n_ok < 4 else 0


def _label_lattice(pts: np.ndarray, axes: np.ndarray, reproj_tol: float | None = None,
                   directions: np.ndarray | None = None):
    """Label corner candidates (N, 2) [px] on a lattice; return (keep index, labels, H, spacing).

    ``directions``: the image's two edge directions (see :func:`_lattice_vectors`). The labelling
    itself is compiled (:func:`_label_kernel`): in numpy its loop was some 60 calls per image.
    """
    n = len(pts)
    if n < 4:
        raise DetectionFailure("too_few_corners", f"only {n} chessboard corner(s) in view, need at least 4; "
                               "bring more of the board into view (lower the camera or check focus)")
    lv = _lattice_vectors(pts, axes, directions)
    if lv is None:
        raise DetectionFailure("too_few_corners", f"{n} corner candidates do not form a lattice; "
                               "check the LED image shows the chessboard")
    e_u, e_v, s = lv
    tol = reproj_tol if reproj_tol is not None else max(2.0, 0.03 * s)
    lab = np.empty((n, 2), dtype=np.int64)
    ok = np.zeros(n, dtype=bool)
    H = np.empty((3, 3))
    status = _label_kernel(np.ascontiguousarray(pts, dtype=np.float64), np.ascontiguousarray(e_u, dtype=np.float64),
                           np.ascontiguousarray(e_v, dtype=np.float64), float(s), float(tol), lab, ok, H)
    if status == 1:
        raise DetectionFailure("too_few_corners", f"{int(ok.sum())} corners are consistent with a lattice "
                               "(need 4 not on one line); bring more of the board into view")
    idx = np.flatnonzero(ok)
    if status == 2:
        raise DetectionFailure("too_few_corners", f"only {len(idx)} corners agree with one homography "
                               "(need 4); the image may be blurred or the board folded")
    labels, H = _kept_labels(lab, idx, H)
    return idx, labels, H, s


def _kept_labels(lab: np.ndarray, idx: np.ndarray, H: np.ndarray):
    """The kept corners' labels shifted to start at 0, (K, 2) int, and H (3, 3) for them."""
    labels = lab[idx]
    shift = labels.min(axis=0)
    labels -= shift
    H = H.copy()
    H[:, 2] += H[:, 0] * shift[0] + H[:, 1] * shift[1]     # H @ [[1, 0, si], [0, 1, sj], [0, 0, 1]]
    return labels, H


_CELL_CENTRE = np.array([[0.5, 0.5], [0.35, 0.35], [0.65, 0.35], [0.35, 0.65], [0.65, 0.65]])
_CELL_CORNERS = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])


@njit(cache=True, nogil=True)
def _cell_contrast(img, H, ci, cj):
    """Grey level at the centre of lattice cell (ci, cj) minus the mean at its four corners [DN].

    (ci, cj) is the label of the cell's lowest corner. The centre is averaged over five points
    within 0.15 square of it (through ``H``), so an edge or a corner in the wrong place cannot
    pass for a square. At a true cell the centre is a dark or light square and the corners are
    X-junctions at mid-grey, so the difference is about half the contrast, with the sign of the
    square's colour; at a cell of a wrongly labelled (e.g. diagonal) lattice the centre lies on an
    edge or a corner and the difference is near zero.
    """
    centre = 0.0
    for q in range(5):
        x, y = _h_map(H, ci + _CELL_CENTRE[q, 0], cj + _CELL_CENTRE[q, 1])
        centre += _bilerp(img, x, y)
    edge = 0.0
    for q in range(4):
        x, y = _h_map(H, ci + _CELL_CORNERS[q, 0], cj + _CELL_CORNERS[q, 1])
        edge += _bilerp(img, x, y)
    return centre / 5 - edge / 4


@njit(cache=True, nogil=True)
def _label_table(labels):
    """(max i + 1, max j + 1) int array: the index of the corner with each label (>= 0), -1 where none."""
    ni = 0
    nj = 0
    for k in range(labels.shape[0]):
        ni = max(ni, labels[k, 0] + 1)
        nj = max(nj, labels[k, 1] + 1)
    table = np.empty((ni, nj), np.int64)
    for i in range(ni):
        for j in range(nj):
            table[i, j] = -1
    for k in range(labels.shape[0]):
        table[labels[k, 0], labels[k, 1]] = k
    return table


@njit(cache=True, nogil=True)
def _label_checks_kernel(img, px, labels, H, directions, has_directions, contrast, out):
    """The figures :func:`_check_labels` judges, into ``out`` (17,).

    0-4: cells with four corners, cells of the agreeing colour, of the wrong colour, the parity
    sign, median |centre - corners| [DN]; 5-8: |cos| of the lattice's u axis to the two edge
    directions, then of its v axis; 9-12 and 13-16, along +u then +v: a step off by more than
    20 % (1) or not (0), the corner index where the step is worst, that step [px], the
    homography's [px].
    """
    table = _label_table(labels)
    ni, nj = table.shape
    devs = np.empty(max((ni - 1) * (nj - 1), 0))
    pars = np.empty_like(devs)
    n_cells = 0
    for i in range(ni - 1):
        for j in range(nj - 1):
            if table[i, j] >= 0 and table[i + 1, j] >= 0 and table[i, j + 1] >= 0 and table[i + 1, j + 1] >= 0:
                devs[n_cells] = _cell_contrast(img, H, np.float64(i), np.float64(j))
                pars[n_cells] = 1.0 if (i + j) % 2 == 0 else -1.0
                n_cells += 1
    votes = 0
    for c in range(n_cells):
        if abs(devs[c]) > 0.2 * contrast:
            votes += _sgn(devs[c] * pars[c])
    sign = _sgn(np.float64(votes))
    n_agree = 0
    n_wrong = 0
    for c in range(n_cells):
        if abs(devs[c]) > 0.2 * contrast:
            sc = _sgn(devs[c] * pars[c])
            if sc == sign:
                n_agree += 1
            elif sc == -sign:
                n_wrong += 1
    out[0] = n_cells
    out[1] = n_agree
    out[2] = n_wrong
    out[3] = sign
    for c in range(n_cells):
        pars[c] = abs(devs[c])          # pars is no longer needed
    out[4] = _median(pars[:n_cells]) if n_cells else np.nan
    n = labels.shape[0]
    if has_directions and n:
        c0 = 0.0
        c1 = 0.0
        for k in range(n):
            c0 += labels[k, 0]
            c1 += labels[k, 1]
        c0 /= n
        c1 /= n
        x0, y0 = _h_map(H, c0, c1)
        xu, yu = _h_map(H, c0 + 0.5, c1)
        xv, yv = _h_map(H, c0, c1 + 0.5)
        ju0, ju1, jv0, jv1 = xu - x0, yu - y0, xv - x0, yv - y0
        for r in range(2):
            out[5 + r] = abs(directions[r, 0] * ju0 + directions[r, 1] * ju1) / max(np.hypot(ju0, ju1), 1e-9)
            out[7 + r] = abs(directions[r, 0] * jv0 + directions[r, 1] * jv1) / max(np.hypot(jv0, jv1), 1e-9)
    for axis in range(2):
        base = 9 + 4 * axis
        bad = False
        worst = -1.0
        for i in range(ni - 1 + axis):
            for j in range(nj - axis):
                a = table[i, j]
                b = table[i + 1 - axis, j + axis]
                if a < 0 or b < 0:
                    continue
                meas = np.hypot(px[b, 0] - px[a, 0], px[b, 1] - px[a, 1])
                xa, ya = _h_map(H, np.float64(labels[a, 0]), np.float64(labels[a, 1]))
                xb, yb = _h_map(H, np.float64(labels[b, 0]), np.float64(labels[b, 1]))
                pred = np.hypot(xb - xa, yb - ya)
                ratio = meas / max(pred, 1e-9)
                if ratio < 0.8 or ratio > 1.25:
                    bad = True
                lr = abs(np.log(ratio))
                if worst < 0 or lr > worst:
                    worst = lr
                    out[base + 1] = a
                    out[base + 2] = meas
                    out[base + 3] = pred
        out[base] = 1.0 if bad else 0.0


def _check_labels(f, px, labels, H, directions, contrast, border):
    """The checks a homography cannot make; raise ``DetectionFailure("inconsistent_labels")``.

    1. Colour parity: every cell whose four corners are labelled must be a dark or a light
       square (:func:`_cell_contrast`), and dark and light must alternate with ``i + j``.
    2. Edge directions: the homography's lattice axes at the centre of the view must run along
       the image's two edge directions (an independent labelling basis, from the image).
    3. Square size along both axes: each step between neighbouring corners along +u and along +v
       must be the homography's step to within 20 %.

    The figures come from one compiled pass (:func:`_label_checks_kernel`), judged by
    :func:`_judge_labels`. Returns the parity sign (+1: cell (0, 0) is light) for the
    visible-board test.
    """
    labels = np.ascontiguousarray(labels, dtype=np.int64)
    out = np.zeros(17)
    dirs = np.zeros((2, 2)) if directions is None else np.ascontiguousarray(directions, dtype=np.float64)
    _label_checks_kernel(np.ascontiguousarray(f), np.ascontiguousarray(px, dtype=np.float64), labels,
                         np.ascontiguousarray(H, dtype=np.float64), dirs, directions is not None, float(contrast), out)
    return _judge_labels(out, labels, directions is not None, contrast)


def _judge_labels(out: np.ndarray, labels: np.ndarray, has_directions: bool, contrast: float) -> int:
    """Raise the first of :func:`_check_labels`' checks that the figures ``out`` (17,) of
    :func:`_label_checks_kernel` fail; else return the parity sign."""
    n_cells, n_agree, n_wrong, sign = int(out[0]), int(out[1]), int(out[2]), int(out[3])
    if n_cells and (sign == 0 or n_agree / n_cells < 0.8 or n_wrong > max(1, 0.1 * n_cells)):
        raise DetectionFailure(
            "inconsistent_labels",
            f"the labelled lattice does not fit the board's colours: {n_agree} of {n_cells} "
            f"cells are a dark or light square alternating as a chessboard's do ({n_wrong} "
            f"the wrong colour, median |centre - corners| {out[4]:.0f} DN against a "
            f"contrast of {contrast:.0f} DN); the corners may be labelled along a diagonal of a sheared "
            "view. Check the camera's tilt and that the board is flat")
    if has_directions and len(labels):
        cu, cv = out[5:7], out[7:9]
        tol = math.cos(math.radians(12.0))
        fit = (cu[0] > tol and cv[1] > tol) or (cu[1] > tol and cv[0] > tol)
        if not fit:
            au = math.degrees(math.acos(min(max(float(cu.max()), -1.0), 1.0)))
            av = math.degrees(math.acos(min(max(float(cv.max()), -1.0), 1.0)))
            raise DetectionFailure(
                "inconsistent_labels",
                f"the labelled lattice's axes are {au:.0f} and {av:.0f} degrees off the board's edge directions "
                "in the image (tolerance 12); the corners may be labelled along a diagonal. Check the "
                "camera's tilt and the image_axes setting")
    for axis in (0, 1):
        base = 9 + 4 * axis
        if out[base]:
            k = int(out[base + 1])
            raise DetectionFailure(
                "inconsistent_labels",
                f"the squares along +{'uv'[axis]} are not one size: the step from corner "
                f"{tuple(int(x) for x in labels[k])} is {out[base + 2]:.1f} px where the lattice's homography "
                f"gives {out[base + 3]:.1f} px; the labels may skip or repeat a row. Check the focus and the lighting")
    return sign


@njit(cache=True, nogil=True)
def _missing_kernel(img, labels, H, border, sign, contrast):
    """The expected corners no candidate gave, (M, 2) int labels, for :func:`_finish`.

    Lattice points within two squares of the labelled ones, in view (inside ``border`` [px]) and
    without a corner; with a parity ``sign`` (not 0) only those whose cells in view (at least two
    of the four) are squares of the board's colours.
    """
    h, w = img.shape
    table = _label_table(labels)
    ni, nj = table.shape
    out = np.empty(((ni + 4) * (nj + 4), 2), np.int64)
    n_out = 0
    for j in range(-2, nj + 2):
        for i in range(-2, ni + 2):
            x, y = _h_map(H, np.float64(i), np.float64(j))
            if not (x >= border and x <= w - 1 - border and y >= border and y <= h - 1 - border):
                continue
            if 0 <= i < ni and 0 <= j < nj and table[i, j] >= 0:
                continue
            if sign != 0:
                n_in = 0
                on_board = True
                for c in range(4):
                    ci = i - 1 + c % 2
                    cj = j - 1 + c // 2
                    cx, cy = _h_map(H, ci + 0.5, cj + 0.5)
                    if not (cx >= 0 and cx <= w - 1 and cy >= 0 and cy <= h - 1):
                        # cells beyond the image edge say nothing
                        continue
                    n_in += 1
                    par = 1.0 if (ci + cj) % 2 == 0 else -1.0
                    if not _cell_contrast(img, H, np.float64(ci), np.float64(cj)) * par * sign > 0.2 * contrast:
                        on_board = False
                        break
                if not on_board or n_in < 2:
                    continue
            out[n_out, 0] = i
            out[n_out, 1] = j
            n_out += 1
    return out[:n_out].copy()


@njit(cache=True, nogil=True)
def _finish_front_kernel(img, pts_all, dedupe_tol, border, axes):
    """:func:`_finish` up to the lattice steps, in one compiled call.

    Merges candidates closer than ``dedupe_tol`` [px] (none when 0), drops those within
    ``border`` [px] of the image edge, finds the edge directions and, when there are at least 4
    corners and directions, the lattice steps e_u, e_v. Returns (pts (N, 2) [px] kept, number
    after the merge, directions (2, 2), found, ready, steps (2, 2) rows e_u, e_v [px], s [px]);
    ready: the steps are there and unambiguous, so :func:`_label_kernel` can label at once;
    otherwise :func:`_label_lattice` labels without directions or raises the failure.
    """
    h, w = img.shape
    n_all = pts_all.shape[0]
    keep = _dedupe_kernel(pts_all, dedupe_tol if n_all >= 2 else 0.0)
    inside = _inside_kernel(pts_all, border, w - 1 - border, border, h - 1 - border)
    n_merged = 0
    n = 0
    for k in range(n_all):
        n_merged += keep[k]
        n += keep[k] and inside[k]
    pts = np.empty((n, 2))
    q = 0
    for k in range(n_all):
        if keep[k] and inside[k]:
            pts[q, 0] = pts_all[k, 0]
            pts[q, 1] = pts_all[k, 1]
            q += 1
    dirs = np.zeros((2, 2))
    found = False
    if n >= 3:
        found = _edge_directions_kernel(img, pts, 0.3 * _median(_nn_distances(pts)), dirs)
    e = np.zeros((2, 2))
    s = -1.0
    ready = False
    if n >= 4 and found:
        steps = np.empty((2, 2))
        s = _lattice_steps_kernel(pts, dirs, steps)
        ready = s >= 0 and _orient_steps(steps[0], steps[1], axes, e) >= 4.0
    return pts, n_merged, dirs, found, ready, e, s


@njit(cache=True, nogil=True)
def _finish_back_kernel(img, px, labels, H, dirs, found, contrast, border, out):
    """The label checks' figures into ``out`` (:func:`_label_checks_kernel`) and the expected
    corners not found (:func:`_missing_kernel`, with the checks' parity sign), in one call."""
    _label_checks_kernel(img, px, labels, H, dirs, found, contrast, out)
    return _missing_kernel(img, labels, H, border, int(out[3]), contrast)


@njit(cache=True, nogil=True)
def _inside_kernel(pts, x_lo, x_hi, y_lo, y_hi):
    """(N,) bool: the points of (N, 2) ``pts`` [px] within [x_lo, x_hi] x [y_lo, y_hi]."""
    out = np.empty(pts.shape[0], np.bool_)
    for k in range(pts.shape[0]):
        out[k] = pts[k, 0] >= x_lo and pts[k, 0] <= x_hi and pts[k, 1] >= y_lo and pts[k, 1] <= y_hi
    return out


@njit(cache=True, nogil=True)
def _reproj_rms_kernel(H, labels, px):
    """RMS distance [px] between the (N, 2) ``px`` and their (N, 2) int ``labels`` through H."""
    t = 0.0
    for k in range(px.shape[0]):
        x, y = _h_map(H, np.float64(labels[k, 0]), np.float64(labels[k, 1]))
        t += np.hypot(x - px[k, 0], y - px[k, 1]) ** 2
    return np.sqrt(t / px.shape[0])


def verify_labels(led_image, image_px, labels) -> None:
    """Check a labelling of chessboard corners against the image; raise if it is doubtful.

    The checks the homography from labels to pixels cannot make (it fits a lattice relabelled
    along a diagonal as well as the right one): the colour parity of every labelled square, the
    lattice axes against the image's edge directions, and the square size along both axes (see
    the detectors' notes). Both detectors run these on every result.

    Parameters
    ----------
    led_image : (H, W) ndarray
        The chessboard image the corners were found in.
    image_px : (N, 2) array_like
        Corner positions [px], N >= 4.
    labels : (N, 2) array_like of int
        Their lattice labels (i, j).

    Raises
    ------
    DetectionFailure
        ``"inconsistent_labels"`` with what failed; ``"too_few_corners"`` if no homography fits.
    """
    gray = as_gray(led_image, "led_image")
    px = np.asarray(image_px, dtype=float).reshape(-1, 2)
    lab = np.asarray(labels).reshape(-1, 2).astype(int)
    if len(lab) != len(px):
        raise ValueError(f"{len(px)} corner positions but {len(lab)} labels")
    lab = lab - lab.min(axis=0)          # the checks index a table by label
    H = _fit_h(lab, px)
    if H is None:
        raise DetectionFailure("too_few_corners", f"{len(px)} labelled corners do not determine a homography "
                               "(need 4, not on one line)")
    f = gray
    lo, hi = _contrast(np.ascontiguousarray(gray[::4, ::4]) if min(gray.shape) >= 128 else gray)
    directions = _edge_directions(f, px, 0.3 * _median_spacing(px))
    _check_labels(f, px, lab, H, directions, max(hi - lo, 1.0), 0)


def _refine_predicted(gray, f, pred, hw, contrast, radius):
    """cornerSubPix from predicted positions (N, 2) [px]; (refined (N, 2), accepted (N,) bool).

    Accepted: two starts a quarter of the window apart converge to within 0.15 px, the result is
    within half the window of the prediction, and it looks like an X-junction.
    """
    if len(pred) == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    a = _subpix(gray, pred, hw)
    b = _subpix(gray, pred + hw / 4.0, hw)
    conv = np.hypot(*(a - b).T) < 0.15
    near = np.hypot(*(a - pred).T) < 0.5 * hw
    score = _x_junction_score(f, a, radius, contrast)
    return a, conv & near & (score > 0.5)


def _finish(gray, pts, axes, border, detector, lines, quality, n_candidates, contrast=None,
            dedupe_tol: float = 0.0) -> Corners:
    """Merging, border rejection, lattice labels, the label checks, the visible board; the shared back end.

    Candidates closer than ``dedupe_tol`` [px] are merged first (two that converged to one
    corner). After labelling (on the edge directions of the image, :func:`_edge_directions`) and
    the homography check, :func:`_check_labels` refuses labels the homography cannot vouch for.
    Then every lattice point in view whose four squares show the board's colours is *expected*
    (:func:`_missing_kernel`); an expected corner that no candidate gave is refined from the
    homography's prediction and kept if it converges (a corner the coarse search missed: uneven
    light, the image edge). The quality dict reports ``n_expected`` and ``n_missing`` (expected
    corners still not found). The steps up to the labels and the checks run compiled, two calls
    (:func:`_finish_front_kernel`, :func:`_finish_back_kernel`).
    """
    h, w = gray.shape
    gray = np.ascontiguousarray(gray)
    f = gray
    if contrast is None:
        lo, hi = _contrast(np.ascontiguousarray(gray[::4, ::4]) if min(h, w) >= 128 else gray)
        contrast = hi - lo
    contrast = max(float(contrast), 1.0)
    pts, n_merged, dirs, found, ready, e, s = _finish_front_kernel(
        gray, np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2)), float(dedupe_tol),
        float(border), np.ascontiguousarray(axes, dtype=np.float64))
    status = -1
    if ready:
        n = len(pts)
        lab = np.empty((n, 2), dtype=np.int64)
        ok = np.zeros(n, dtype=bool)
        H = np.empty((3, 3))
        status = _label_kernel(pts, e[0], e[1], s, max(2.0, 0.03 * s), lab, ok, H)
    if status == 0:
        idx = np.flatnonzero(ok)
        labels, H = _kept_labels(lab, idx, H)
    else:
        idx, labels, H, s = _label_lattice(pts, axes, directions=dirs if found else None)
    px = pts[idx]
    out = np.zeros(17)
    # The visible board: lattice points in view (inside the border) whose cells in view (at least
    # two of the four) are squares of the right colours.
    missing = _finish_back_kernel(gray, px, labels, H, dirs, found, contrast, float(border), out)
    sign = _judge_labels(out, labels, found, contrast)
    n_added = 0
    if len(missing) and sign != 0:
        hw = int(quality.get("subpix_half_window") or min(max(0.07 * s, 5.0), 15.0))
        pred = _apply_h(H, missing)
        ref, acc = _refine_predicted(gray, f, pred, hw, contrast, 0.25 * s)
        err = np.hypot(*(ref - pred).T)
        acc &= err < max(2.0, 0.08 * s)
        if acc.any():
            px = np.concatenate([px, ref[acc]])
            labels = np.concatenate([labels, missing[acc]])
            n_added = int(acc.sum())
            missing = missing[~acc]
            shift = labels.min(axis=0)
            labels = labels - shift
            missing = missing - shift
            Hn = _fit_h(labels, px)
            if Hn is not None:
                H = Hn
    order = np.lexsort((labels[:, 0], labels[:, 1]))
    q = dict(quality)
    q.update(n_candidates=int(n_candidates), n_border_rejected=int(n_merged - len(pts)),
             n_rejected=int(n_candidates - len(idx)), spacing_px=float(s),
             reproj_rms_px=_reproj_rms_kernel(H, labels, px), homography_labels_to_px=H,
             n_expected=int(len(px) + len(missing)), n_missing=int(len(missing)), n_filled=n_added,
             missing_labels=[tuple(int(x) for x in m) for m in missing])
    return Corners(image_px=px[order], labels=labels[order].astype(int), detector=detector, lines=lines,
                   quality=q)


# --------------------------------------------------------------------------- the fast detector


def square_size_estimate(gray: np.ndarray, tiles: int = 3) -> float | None:
    """A quick estimate of the chessboard's square side in the image [px], before any detection.

    Across a step edge the gradient magnitude integrates to the contrast whatever the blur, and a
    chessboard of side ``s`` has ``2 / s`` of edge length per unit area, so ``s = 2 contrast /
    mean |gradient|``. Computed on an image subsampled to about 150 px on its short side, in each
    of ``tiles`` x ``tiles`` tiles with at least half the best tile's contrast, and the smallest
    kept: a tile only partly covered by the board overestimates, never underestimates.

    Parameters
    ----------
    gray : (H, W) ndarray of uint8
    tiles : int
        Tiles per side.

    Returns
    -------
    float or None
        [px]; None when no tile has contrast.
    """
    # about 150 px on the short side is enough to integrate the edges of squares 20 px or more
    k = int(max(2, min(8, min(gray.shape) // 150)))
    # Compiled (:func:`_square_size_kernel`): the Sobel pair, magnitude and tile statistics in one
    # pass over the subsampled pixels, where OpenCV and numpy took a dozen calls and copies.
    s = _square_size_kernel(np.ascontiguousarray(gray, dtype=np.uint8), k, int(tiles))
    return None if s < 0 else float(s)


@njit(cache=True, nogil=True)
def _square_size_kernel(gray, k, tiles):
    """:func:`square_size_estimate` on ``gray[::k, ::k]``; -1 where it returns None.

    The gradient is OpenCV's 3 x 3 Sobel pair (BORDER_REFLECT_101) of the subsampled image and
    its magnitude, as ``cv2.Sobel`` and ``cv2.magnitude`` give them in float32 (exactly: the grey
    levels and their sums are integers). Row by row, with per-column float64 sums (exact for the
    grey levels and their squares) closed at each row of tiles, so the compiler vectorises the
    pixel loops.
    """
    hs = (gray.shape[0] + k - 1) // k
    ws = (gray.shape[1] + k - 1) // k
    th = hs // tiles
    tw = ws // tiles
    if th < 4 or tw < 4:
        return -1.0
    H = th * tiles
    W = tw * tiles
    # the subsampled rows the tiles and their gradient need, as float32
    sm = np.empty((min(H + 1, hs), ws), np.float32)
    for y in range(sm.shape[0]):
        row = gray[y * k]
        for x in range(ws):
            sm[y, x] = row[x * k]
    g = np.empty(W, np.float32)
    col_v = np.zeros(W)
    col_vv = np.zeros(W)
    col_g = np.zeros(W)
    contrast = np.empty((tiles, tiles))
    mean_grad = np.empty((tiles, tiles))
    n = th * tw
    two = np.float32(2.0)
    last = min(W, ws - 1)
    for y in range(H):
        a = sm[abs(y - 1)]
        b = sm[y]
        c = sm[y + 1 if y + 1 < hs else hs - 2]
        for x in range(1, last):
            gx = (a[x + 1] - a[x - 1]) + two * (b[x + 1] - b[x - 1]) + (c[x + 1] - c[x - 1])
            gy = (c[x - 1] - a[x - 1]) + two * (c[x] - a[x]) + (c[x + 1] - a[x + 1])
            g[x] = np.sqrt(gx * gx + gy * gy)
        for x in (0, W - 1):
            xm = abs(x - 1)
            xp = x + 1 if x + 1 < ws else ws - 2
            gx = (a[xp] - a[xm]) + two * (b[xp] - b[xm]) + (c[xp] - c[xm])
            gy = (c[xm] - a[xm]) + two * (c[x] - a[x]) + (c[xp] - a[xp])
            g[x] = np.sqrt(gx * gx + gy * gy)
        for x in range(W):
            v = np.float64(b[x])
            col_v[x] += v
            col_vv[x] += v * v
            col_g[x] += g[x]
        if (y + 1) % th == 0:
            ty = y // th
            for tx in range(tiles):
                sv = 0.0
                svv = 0.0
                sg = 0.0
                for x in range(tx * tw, (tx + 1) * tw):
                    sv += col_v[x]
                    svv += col_vv[x]
                    sg += col_g[x]
                    col_v[x] = 0.0
                    col_vv[x] = 0.0
                    col_g[x] = 0.0
                # a chessboard's grey levels have a standard deviation of half its contrast
                contrast[ty, tx] = 2.0 * np.sqrt(max(n * svv - sv * sv, 0.0) / (n * n))
                mean_grad[ty, tx] = sg / 8.0 / n
    best = 0.0
    for ty in range(tiles):
        for tx in range(tiles):
            best = max(best, contrast[ty, tx])
    s = np.inf
    for ty in range(tiles):
        for tx in range(tiles):
            if contrast[ty, tx] >= 0.5 * best and contrast[ty, tx] >= 8.0:
                s = min(s, 2.0 * contrast[ty, tx] / max(mean_grad[ty, tx], 1e-9))
    return s * k if s < np.inf else -1.0


def _coarse_step(gray: np.ndarray) -> int:
    """Downscale factor of the coarse search from the squares' size: about 12 coarse px a side."""
    s = square_size_estimate(gray)
    if s is None:
        return int(max(2, min(8, round(min(gray.shape) / 90))))
    return int(min(max(math.floor(s / 12.0), 2), 8))


def detect_corners_opencv(led_image, *, image_axes: str = "x+y-", border: int = 12,
                          seed_homography: np.ndarray | None = None, seed_square: float = 10.0,
                          intrinsics=None, coarse_step: int | None = None,
                          subpix_half_window: int | None = None) -> Corners:
    """Chessboard corners in view, fast: saddle points, cornerSubPix, lattice labels.

    A saddle detector (the negative determinant of the Hessian, large at
    X-junctions and zero along straight edges) runs on the image downscaled by
    ``coarse_step``; candidates that look like X-junctions on a ring around them
    are refined with ``cv2.cornerSubPix`` at full resolution, labelled on a
    lattice, and checked with a homography (outliers rejected).

    Parameters
    ----------
    led_image : (H, W) ndarray of uint8
        The chessboard image (laser off, LEDs on).
    image_axes : str
        Rough camera orientation, e.g. ``"x+y-"`` (see the module docstring).
    border : int
        Corners closer than this to the image edge are rejected [px].
    seed_homography : (3, 3) ndarray, optional
        Image px -> local board mm of a previous measurement of the *same*
        view (e.g. ``LocalMeasurement.homography`` of an earlier image at this
        grid point). The corners it predicts are refined directly, skipping
        the coarse search; if fewer than 4 survive, the full search runs.
    seed_square : float
        Square side the seed homography's mm refer to [mm].
    intrinsics : Intrinsics, optional
        When the seed maps *undistorted* pixels (as ``LocalMeasurement.homography``
        does when measured with intrinsics): its ``distort_points`` puts the
        predicted corners back into the image.
    coarse_step : int, optional
        Downscale factor of the coarse search; a square should span at least
        12 coarse pixels. Default: from the squares' size in the image
        (:func:`square_size_estimate`; 8 for the paper's 700 x 875 view), then 2 and 4 times
        finer if too few corners are found, and once finer when an expected corner is missing
        (``quality["n_missing"]``) or the squares are smaller than 8 coarse pixels.
    subpix_half_window : int, optional
        Half window of cornerSubPix [px]; default 0.07 x the lattice spacing,
        clipped to [5, 15].

    Returns
    -------
    Corners

    Raises
    ------
    DetectionFailure
        ``"corrupt_image"``, ``"no_board"`` (no structure: a uniform image),
        ``"too_few_corners"`` (fewer than 4 usable corners).
    """
    gray = as_gray(led_image, "led_image")
    axes = parse_image_axes(image_axes)
    if seed_homography is not None:
        res = _seeded(gray, np.asarray(seed_homography, dtype=float), axes, border, subpix_half_window,
                      float(seed_square), intrinsics)
        if res is not None:
            return res
    first = coarse_step or _coarse_step(gray)
    # The square size sets the scale; squares smaller than estimated (a textured background,
    # a finer board) are found at a finer coarse scale.
    steps = [first] if coarse_step else sorted({first, max(first // 2, 2), max(first // 4, 2)}, reverse=True)
    for k, step in enumerate(steps):
        try:
            res = _detect_at_scale(gray, step, axes, border, subpix_half_window)
        except DetectionFailure as exc:
            if exc.reason != "too_few_corners" or k == len(steps) - 1:
                raise
            continue
        if coarse_step:
            return res
        # Finer whenever part of the visible board is missing, or the squares came out smaller than
        # the coarse search resolves well (under 8 coarse px a side); keep the more complete result.
        finer = min(max(2, int(res.quality["spacing_px"] // 12)), step // 2 if step > 2 else 2)
        if step > 2 and (res.quality["n_missing"] > 0 or res.quality["spacing_px"] < 8 * step):
            try:
                again = _detect_at_scale(gray, finer, axes, border, subpix_half_window)
            except DetectionFailure:
                again = None
            if again is not None and (again.quality["n_missing"], -len(again)) < (res.quality["n_missing"], -len(res)):
                res = again
        res.quality["n_retries"] = k
        return res
    raise AssertionError("unreachable")


def _detect_at_scale(gray, step, axes, border, subpix_half_window) -> Corners:
    """The coarse saddle search at one downscale factor, then refinement and labels."""
    h, w = gray.shape
    ws, hs = w // step, h // step
    # Bilinear sampling (2 x 2 pixels per coarse pixel) is ten times faster than
    # area averaging; the blur below averages the noise, and the coarse
    # positions only seed cornerSubPix.
    small = cv2.resize(gray[:hs * step, :ws * step], (ws, hs), interpolation=cv2.INTER_LINEAR)
    lo, hi = _contrast(small)
    contrast = hi - lo
    if contrast < 8:
        raise DetectionFailure("no_board", f"the LED image has no structure (5-95 % levels {lo:.0f}-{hi:.0f} DN); "
                               "check that the chessboard is in view and in focus")
    f = cv2.GaussianBlur(small.astype(np.float32), (0, 0), 1.0)
    ixx = cv2.Sobel(f, cv2.CV_32F, 2, 0, ksize=3)
    iyy = cv2.Sobel(f, cv2.CV_32F, 0, 2, ksize=3)
    ixy = cv2.Sobel(f, cv2.CV_32F, 1, 1, ksize=3)
    # The saddle response, its 5 x 5 maxima, their sub-pixel peaks and the X-junction test in one
    # compiled call.
    pts, n_saddles, rmax, s_small = _candidates_kernel(f, ixx, iyy, ixy, np.float32(16.0 * contrast * contrast),
                                                       float(contrast), int(step))
    if n_saddles == 0:
        raise DetectionFailure("too_few_corners", "the LED image has contrast but no chessboard X-junction "
                               f"(saddle response max {float(rmax):.4f}); the view must hold at least 4 "
                               "corners: raise the camera, or check the board and the focus")
    n_cand = len(pts)
    if n_cand == 0:
        raise DetectionFailure("too_few_corners", "saddle points were found but none looks like a chessboard "
                               "X-junction; check the board is in view, lit and in focus")
    spacing = s_small * step
    hw = subpix_half_window or int(min(max(0.07 * spacing, 5.0), 15.0))
    pts = _subpix(gray, pts, hw)
    return _finish(gray, pts, axes, border, "opencv", None, {"coarse_step": step, "subpix_half_window": hw},
                   n_cand, contrast, dedupe_tol=0.2 * spacing)


@njit(cache=True, nogil=True)
def _candidates_kernel(f, ixx, iyy, ixy, denom, contrast, step):
    """The coarse search's candidates: ((K, 2) full-resolution positions [px], saddles found,
    response max, median saddle spacing [coarse px]).

    The saddles of :func:`_saddle_kernel` that pass the X-junction ring test on the blurred
    coarse image ``f`` (:func:`_x_junction_kernel`, radius a quarter of their median spacing, 2
    coarse px at least), mapped to full-resolution pixel centres.
    """
    cs, rmax = _saddle_kernel(ixx, iyy, ixy, denom)
    n = cs.shape[0]
    s_small = _median(_nn_distances(cs)) if n >= 2 else 12.0
    score = _x_junction_kernel(f, cs, max(2.0, 0.25 * s_small), contrast)
    out = np.empty((n, 2))
    m = 0
    for k in range(n):
        if score[k] > 0.5:
            out[m, 0] = (cs[k, 0] + 0.5) * step - 0.5
            out[m, 1] = (cs[k, 1] + 0.5) * step - 0.5
            m += 1
    return out[:m].copy(), n, rmax, s_small


@njit(cache=True, nogil=True)
def _saddle_kernel(ixx, iyy, ixy, denom):
    """Saddle candidates of the coarse search: ((K, 2) coarse positions [coarse px], response max).

    The response is ``(ixy^2 - ixx iyy) / denom`` (float32, as numpy computes it from OpenCV's
    float32 derivatives); a candidate is a maximum of its 5 x 5 neighbourhood in the image (what
    ``cv2.dilate`` with a 5 x 5 kernel finds) above 0.004 and above a tenth of the largest
    response, not on the outermost row or column, moved to the vertex of a 3-point parabola per
    axis (at most half a pixel).
    """
    h, w = ixx.shape
    resp = np.empty((h, w), np.float32)
    rmax = -np.inf
    for y in range(h):
        for x in range(w):
            r = (ixy[y, x] * ixy[y, x] - ixx[y, x] * iyy[y, x]) / denom
            resp[y, x] = r
            rmax = max(rmax, np.float64(r))
    thr_abs = np.float32(0.004)
    thr_rel = np.float32(0.1 * max(rmax, 1e-12))
    half = np.float32(0.5)
    # at most one candidate per pixel (a growable buffer cost numba seconds to compile)
    out = np.empty((h * w, 2))
    n = 0
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            r0 = resp[y, x]
            if not (r0 > thr_abs and r0 > thr_rel):
                continue
            peak = True
            for yy in range(max(y - 2, 0), min(y + 3, h)):
                for xx in range(max(x - 2, 0), min(x + 3, w)):
                    if resp[yy, xx] > r0:
                        peak = False
                        break
                if not peak:
                    break
            if not peak:
                continue
            dx = half * (resp[y, x - 1] - resp[y, x + 1]) / min(resp[y, x - 1] + resp[y, x + 1] - np.float32(2) * r0,
                                                                np.float32(-1e-12))
            dy = half * (resp[y - 1, x] - resp[y + 1, x]) / min(resp[y - 1, x] + resp[y + 1, x] - np.float32(2) * r0,
                                                                np.float32(-1e-12))
            out[n, 0] = x + np.float64(min(max(dx, -half), half))
            out[n, 1] = y + np.float64(min(max(dy, -half), half))
            n += 1
    return out[:n].copy(), rmax


@njit(cache=True, nogil=True)
def _dedupe_kernel(pts, tol):
    """(N,) bool: which of (N, 2) ``pts`` [px] to keep when merging points closer than ``tol`` [px]
    (two candidates that converged to one corner): each point before the later ones."""
    n = pts.shape[0]
    keep = np.empty(n, np.bool_)
    for k in range(n):
        keep[k] = True
    for k in range(n):
        if keep[k]:
            for j in range(n):
                if j != k and keep[j] and np.hypot(pts[j, 0] - pts[k, 0], pts[j, 1] - pts[k, 1]) < tol:
                    keep[j] = False
    return keep


def _seeded(gray, H_img_to_mm, axes, border, half_win, sq, intrinsics) -> Corners | None:
    """Refine the corners a previous homography predicts; None if that fails."""
    h, w = gray.shape
    try:
        Hinv = np.linalg.inv(H_img_to_mm)
    except np.linalg.LinAlgError:
        return None
    box = _apply_h(H_img_to_mm, np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float))
    span = np.ptp(box, axis=0)
    lo = np.floor(box.min(axis=0) / sq).astype(int) - 1
    hi = np.ceil(box.max(axis=0) / sq).astype(int) + 1
    if np.any(hi - lo > 200) or not np.isfinite(span).all():
        return None
    I, J = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    grid = np.stack([I.ravel(), J.ravel()], axis=1) * sq
    pred = _apply_h(Hinv, grid)
    if intrinsics is not None:
        pred = _distort(intrinsics, pred)
    m = border + 2
    inside = (pred[:, 0] >= m) & (pred[:, 0] <= w - 1 - m) & (pred[:, 1] >= m) & (pred[:, 1] <= h - 1 - m)
    pred = pred[inside]
    if len(pred) < 4:
        return None
    spacing = _median_spacing(pred)
    hw = half_win or int(min(max(0.07 * spacing, 5.0), 15.0))
    ref = _subpix(gray, pred, hw)
    lo_, hi_ = _contrast(gray[::4, ::4])
    score = _x_junction_score(gray, ref, 0.25 * spacing, max(hi_ - lo_, 1.0))
    good = (np.hypot(*(ref - pred).T) < 0.5 * hw) & (score > 0.5)
    if good.sum() < 4:
        return None
    try:
        return _finish(gray, ref[good], axes, border, "opencv-seeded", None,
                       {"subpix_half_window": hw, "seeded": True}, int(good.sum()), hi_ - lo_)
    except DetectionFailure:
        return None


# --------------------------------------------------------------------------- the paper's detector


def _ransac_lines(pts: np.ndarray, ori: np.ndarray, rng: np.random.Generator, *, tol: float = 1.5,
                  ang_tol_deg: float = 12.0, min_inliers: int = 60, max_lines: int = 40,
                  n_hyp: int = 300, n_score: int = 3000) -> list[Line]:
    """Find lines in edge pixels by RANSAC, removing each line's inliers in turn.

    Parameters
    ----------
    pts : (P, 2) ndarray
        Edge pixel positions [px].
    ori : (P, 2) ndarray
        Unit gradient direction at each edge pixel (the line normal, up to sign).
    rng : numpy.random.Generator
    tol : float
        Inlier distance [px].
    ang_tol_deg : float
        Inlier gradient-direction tolerance [deg].
    min_inliers : int
        Smallest accepted line [edge pixels].

    Returns
    -------
    list of Line
    """
    cos_tol = np.cos(np.radians(ang_tol_deg))
    alive = np.ones(len(pts), bool)
    lines: list[Line] = []
    failures = 0
    while len(lines) < max_lines and failures < 3:
        idx = np.flatnonzero(alive)
        if len(idx) < min_inliers:
            break
        P, O = pts[idx], ori[idx]
        a = rng.integers(0, len(idx), n_hyp)
        b = rng.integers(0, len(idx), n_hyp)
        d = P[b] - P[a]
        ln = np.hypot(d[:, 0], d[:, 1])
        nrm = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(ln, 1e-9)[:, None]
        # Both sample points must have a gradient along the hypothesis' normal.
        okh = (ln > 10) & (np.abs((O[a] * nrm).sum(1)) > cos_tol) & (np.abs((O[b] * nrm).sum(1)) > cos_tol)
        if not okh.any():
            failures += 1
            continue
        nrm, p0 = nrm[okh], P[a[okh]]
        off = (nrm * p0).sum(1)
        sub = rng.choice(len(idx), min(n_score, len(idx)), replace=False)
        Ps, Os = P[sub], O[sub]
        dist = np.abs(Ps @ nrm.T - off[None, :])
        agree = np.abs(Os @ nrm.T) > cos_tol
        score = ((dist < tol) & agree).sum(0)
        k = int(np.argmax(score))
        n_k, o_k = nrm[k], off[k]
        inl = None
        for _ in range(3):
            dist_all = np.abs(P @ n_k - o_k)
            inl = (dist_all < tol) & (np.abs(O @ n_k) > cos_tol)
            if inl.sum() < 2:
                break
            q = P[inl]
            c = q.mean(0)
            # Total least squares: the normal is the covariance's smallest eigenvector.
            _, evecs = np.linalg.eigh(np.cov((q - c).T))
            n_k = evecs[:, 0]
            o_k = float(n_k @ c)
        dist_all = np.abs(P @ n_k - o_k)
        inl = (dist_all < tol) & (np.abs(O @ n_k) > cos_tol)
        if inl.sum() < min_inliers:
            failures += 1
            # Drop the sampled region's support so that a weak candidate does not stall the loop.
            alive[idx[inl]] = False
            continue
        failures = 0
        q = P[inl]
        c = q.mean(0)
        dirv = np.array([n_k[1], -n_k[0]])
        t = (q - c) @ dirv
        rms = float(np.sqrt(np.mean(((q - c) @ n_k) ** 2)))
        lines.append(Line(point=c, direction=dirv, n_inliers=int(inl.sum()), rms_px=rms,
                          endpoints_px=np.stack([c + t.min() * dirv, c + t.max() * dirv])))
        # Remove a band a little wider than the inlier band: binarised edges are
        # one or two pixels thick and would otherwise come back as a twin line.
        band = (np.abs(P @ n_k - o_k) < tol + 1.5) & (np.abs(O @ n_k) > cos_tol)
        alive[idx[band]] = False
    return lines


def _merge_lines(lines: list[Line], ang_deg: float = 2.0, dist_px: float = 3.0) -> list[Line]:
    out: list[Line] = []
    for ln in sorted(lines, key=lambda L: -L.n_inliers):
        dup = False
        for o in out:
            if abs(ln.direction @ o.direction) > np.cos(np.radians(ang_deg)) and abs(o.normal @ (ln.point - o.point)) < dist_px:
                dup = True
                break
        if not dup:
            out.append(ln)
    return out


def detect_corners_paper(led_image, *, image_axes: str = "x+y-", border: int = 12, intrinsics=None,
                         binarize: str = "otsu", rng: np.random.Generator | None = None,
                         subpix: bool = True) -> Corners:
    """Chessboard corners the paper's way: binarise, edges, RANSAC lines, intersections.

    1. Binarise the LED image (Otsu on a lightly blurred image, or a local
       adaptive threshold for uneven lighting).
    2. Canny edges of the binary image: the sides of the squares.
    3. RANSAC line fitting on the edge pixels (vectorised hypotheses from pixel
       pairs whose gradients agree with the line; each line's inliers are
       removed in turn), then total least squares on each line's inliers. With
       ``intrinsics`` the edge pixels are undistorted first, so the lines are
       straight; otherwise distortion is small enough to stay within the
       inlier band and is absorbed by the local refinement.
    4. Two line families by direction; corners are the intersections of a line
       of each family that sit on a real X-junction (ring test on the image).
    5. ``cv2.cornerSubPix`` refinement (``subpix=True``), lattice labels and
       homography check as in :func:`detect_corners_opencv`.

    Parameters
    ----------
    led_image : (H, W) ndarray of uint8
        The chessboard image (laser off, LEDs on).
    image_axes : str
        Rough camera orientation, e.g. ``"x+y-"``.
    border : int
        Corners closer than this to the image edge are rejected [px].
    intrinsics : pkmcal.vision.intrinsics.Intrinsics, optional
        With ``K``, ``dist`` and ``undistort_points``: fit the lines in
        undistorted coordinates.
    binarize : {"otsu", "adaptive"}
    rng : numpy.random.Generator, optional
        For RANSAC sampling; default a fixed seed, so results are repeatable.
    subpix : bool
        Refine the intersections with cv2.cornerSubPix.

    Returns
    -------
    Corners
        ``lines`` holds the fitted :class:`Line` objects (in undistorted pixel
        coordinates when ``intrinsics`` is given).

    Raises
    ------
    DetectionFailure
        ``"corrupt_image"``, ``"no_board"``, ``"too_few_lines"`` (fewer than
        two lines per family), ``"too_few_corners"``.
    """
    gray = as_gray(led_image, "led_image")
    axes = parse_image_axes(image_axes)
    rng = np.random.default_rng(12345) if rng is None else rng
    h, w = gray.shape
    lo, hi = _contrast(gray[::4, ::4])
    if hi - lo < 8:
        raise DetectionFailure("no_board", f"the LED image has no structure (5-95 % levels {lo:.0f}-{hi:.0f} DN); "
                               "check that the chessboard is in view and in focus")
    blur = cv2.GaussianBlur(gray, (5, 5), 1.0)
    if binarize == "otsu":
        _, binary = cv2.threshold(blur, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    elif binarize == "adaptive":
        blk = int(2 * (min(h, w) // 6) + 1)
        binary = cv2.adaptiveThreshold(blur, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY, blk, 0)
    else:
        raise ValueError(f"binarize must be 'otsu' or 'adaptive', got {binarize!r}")
    edges = cv2.Canny(binary, 50, 150)
    m = 3
    edges[:m, :] = 0
    edges[-m:, :] = 0
    edges[:, :m] = 0
    edges[:, -m:] = 0
    ys, xs = np.nonzero(edges)
    if len(xs) < 100:
        raise DetectionFailure("no_board", f"only {len(xs)} edge pixels after binarisation; check the board "
                               "is in view, lit and in focus")
    gx = cv2.Sobel(blur, cv2.CV_32F, 1, 0, ksize=3)[ys, xs]
    gy = cv2.Sobel(blur, cv2.CV_32F, 0, 1, ksize=3)[ys, xs]
    gn = np.maximum(np.hypot(gx, gy), 1e-6)
    ori = np.stack([gx / gn, gy / gn], axis=1).astype(np.float64)
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    if intrinsics is not None:
        pts = np.asarray(intrinsics.undistort_points(pts), dtype=float).reshape(-1, 2)
    min_inl = max(30, int(0.05 * min(h, w)))
    lines = _merge_lines(_ransac_lines(pts, ori, rng, min_inliers=min_inl))
    if len(lines) < 4:
        raise DetectionFailure("too_few_lines", f"{len(lines)} straight lines found in the LED image, need two "
                               "per direction; bring more squares into view or improve focus")
    ang = np.array([np.arctan2(L.direction[1], L.direction[0]) for L in lines])
    # The two families need not be perpendicular (a sheared view): their directions are the two
    # peaks of the lines' directions, weighted by their support.
    fam_dirs = _two_directions(ang, np.array([L.n_inliers for L in lines], dtype=float))
    if fam_dirs is None:
        raise DetectionFailure("too_few_lines", f"the {len(lines)} straight lines found all run one way; "
                               "bring more squares into view or improve focus")
    rel_f = np.abs(np.mod(ang[:, None] - fam_dirs[None, :] + np.pi / 2, np.pi) - np.pi / 2)
    fam = np.argmin(rel_f, axis=1)
    keep = rel_f.min(axis=1) < np.radians(12)
    for L, f in zip(lines, fam):
        L.family = int(f)
    fam_lines = [[L for L, f, k in zip(lines, fam, keep) if f == ff and k] for ff in (0, 1)]
    if min(len(fam_lines[0]), len(fam_lines[1])) < 2:
        raise DetectionFailure("too_few_lines", f"lines per direction: {len(fam_lines[0])} and "
                               f"{len(fam_lines[1])}, need at least 2 each; bring more squares into view")
    A = fam_lines[0]
    B = fam_lines[1]
    inter = []
    for La in A:
        for Lb in B:
            N = np.array([La.normal, Lb.normal])
            if abs(np.linalg.det(N)) < 0.3:
                continue
            inter.append(np.linalg.solve(N, [La.offset, Lb.offset]))
    inter = np.array(inter).reshape(-1, 2)
    if intrinsics is not None and len(inter):
        inter = _distort(intrinsics, inter)
    inside = (inter[:, 0] >= 2) & (inter[:, 0] <= w - 3) & (inter[:, 1] >= 2) & (inter[:, 1] <= h - 3)
    inter = inter[inside]
    if len(inter) < 2:
        raise DetectionFailure("too_few_corners", f"{len(inter)} line intersections in view; bring more "
                               "of the board into view")
    spacing = _median_spacing(inter)
    score = _x_junction_score(blur, inter, 0.25 * spacing, hi - lo)
    cand = inter[score > 0.5]
    n_cand = len(cand)
    hw = int(np.clip(0.07 * spacing, 5, 15))
    if subpix and n_cand:
        ref = _subpix(gray, cand, hw)
        cand = np.where((np.hypot(*(ref - cand).T) < 0.5 * hw)[:, None], ref, cand)
    q = {"n_lines": len(lines), "line_rms_px": float(np.sqrt(np.mean([L.rms_px ** 2 for L in lines]))),
         "n_edge_px": len(xs), "subpix_half_window": hw if subpix else 0}
    return _finish(gray, cand, axes, border, "paper", lines, q, n_cand, hi - lo)


def _distort(intrinsics, pts_undist: np.ndarray) -> np.ndarray:
    """Undistorted px (N, 2) -> distorted px through K and dist (the inverse of undistort_points)."""
    if hasattr(intrinsics, "distort_points"):
        return np.asarray(intrinsics.distort_points(pts_undist), dtype=float).reshape(-1, 2)
    K = np.asarray(intrinsics.K, dtype=float)
    dist = np.asarray(getattr(intrinsics, "dist", np.zeros(5)), dtype=float).ravel()
    xn = np.column_stack([pts_undist, np.ones(len(pts_undist))]) @ np.linalg.inv(K).T
    obj = np.column_stack([xn[:, 0] / xn[:, 2], xn[:, 1] / xn[:, 2], np.ones(len(xn))])
    img, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    return img.reshape(-1, 2)
