"""Camera intrinsics: the pinhole matrix K and the lens distortion, and how to get them.

The x-y measurement needs a calibrated pinhole camera (paper, section 2.2): once
the images are undistorted, the homography from the chessboard corners removes
the perspective, and no hand-eye calibration is needed. The intrinsics come
from photos of a chessboard taken from varied angles (:func:`calibrate_camera`);
on the simulator, :func:`pkmcal.sim.camera.render_calibration_views` renders such photos with the
same renderer that takes the measurement images.

Conventions are OpenCV's: pixel coordinates (x = column, y = row) with integer
values at pixel centres, ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` [px] and
distortion ``(k1, k2, p1, p2, k3)`` (dimensionless, on normalised coordinates).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pkmcal.common.checks import non_negative, whole
from pkmcal.common.images import gray8

__all__ = ["Intrinsics", "IntrinsicsError", "calibrate_camera", "find_chessboard",
           "chessboard_object_points"]

FORMAT = "pkmcal.intrinsics/1"
_DIST_LENGTHS = (4, 5, 8, 12, 14)
# undistortPoints runs a fixed 5 iterations by default, which leaves a visible
# error towards the image corners; iterate to convergence instead.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-10)


class IntrinsicsError(ValueError):
    """An intrinsics file is missing or malformed; the message names the file and the field."""


@dataclass(eq=False)
class Intrinsics:
    """A calibrated pinhole camera with lens distortion.

    Attributes
    ----------
    K : (3, 3) float64
        Camera matrix [px].
    dist : (5,) float64
        Distortion (k1, k2, p1, p2, k3); OpenCV's longer forms (4, 8, 12, 14) are kept as given.
    width, height : int
        Image size the calibration holds for [px].
    rms : float or None
        RMS reprojection error of the calibration [px]; None when not calibrated (a spec).
    per_view_errors : tuple of float
        RMS reprojection error of each view used [px].
    views : tuple of int
        Indices (into the images given to :func:`calibrate_camera`) of the views used.
    rejected : tuple of (int, str)
        Views that were skipped, with the reason.
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    rms: float | None = None
    per_view_errors: tuple = ()
    views: tuple = ()
    rejected: tuple = ()
    _maps: tuple | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        self.K = np.array(self.K, dtype=float).reshape(3, 3)
        self.dist = np.array(self.dist, dtype=float).ravel()
        if self.dist.size not in _DIST_LENGTHS:
            raise ValueError(f"dist must have 4, 5, 8, 12 or 14 coefficients, got {self.dist.size}")
        self.width = whole(self.width, "Intrinsics width", unit="px", minimum=1, hint="of the images")
        self.height = whole(self.height, "Intrinsics height", unit="px", minimum=1, hint="of the images")
        if not (np.all(np.isfinite(self.K)) and self.K[0, 0] > 0 and self.K[1, 1] > 0):
            raise ValueError(f"K must be finite with positive fx, fy, got {self.K.tolist()}")
        self.rms = None if self.rms is None else float(self.rms)
        self.per_view_errors = tuple(float(e) for e in self.per_view_errors)
        self.views = tuple(int(v) for v in self.views)
        self.rejected = tuple((int(i), str(r)) for i, r in self.rejected)

    # ------------------------------------------------------------ parameters
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) [px], OpenCV's image size order."""
        return self.width, self.height

    # ------------------------------------------------------------ points and images
    def undistort_points(self, points) -> np.ndarray:
        """Remove the lens distortion from pixel positions.

        Parameters
        ----------
        points : (N, 2) array_like
            Observed (distorted) pixel coordinates [px].

        Returns
        -------
        (N, 2) float64
            Where an ideal pinhole camera with the same K would see them [px].
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 1, 2)
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        out = cv2.undistortPoints(p, self.K, self.dist, P=self.K, criteria=UNDISTORT_CRITERIA)
        return out.reshape(-1, 2)

    def distort_points(self, points) -> np.ndarray:
        """Inverse of :meth:`undistort_points`: ideal pinhole pixels (N, 2) -> observed pixels (N, 2) [px]."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        norm = np.column_stack([(p[:, 0] - self.cx) / self.fx, (p[:, 1] - self.cy) / self.fy, np.ones(len(p))])
        out, _ = cv2.projectPoints(norm.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        return out.reshape(-1, 2)

    def undistort_image(self, image, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """The image an ideal pinhole camera with the same K would take (same size and dtype).

        The remap tables are computed once per Intrinsics and reused.
        """
        img = np.asarray(image)
        if img.shape[:2] != (self.height, self.width):
            raise ValueError(f"image is {img.shape[1]} x {img.shape[0]} px but these intrinsics are for "
                             f"{self.width} x {self.height} px")
        if self._maps is None:
            self._maps = cv2.initUndistortRectifyMap(self.K, self.dist, None, self.K, self.size, cv2.CV_16SC2)
        return cv2.remap(img, self._maps[0], self._maps[1], interpolation, borderMode=cv2.BORDER_CONSTANT)

    # ------------------------------------------------------------ files
    def to_dict(self) -> dict:
        return {"format": FORMAT, "width": self.width, "height": self.height, "K": self.K.tolist(),
                "dist": self.dist.tolist(), "rms": self.rms, "per_view_errors": list(self.per_view_errors),
                "views": list(self.views), "rejected": [list(r) for r in self.rejected]}

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "Intrinsics":
        """Build from :meth:`to_dict` data, checking every field.

        Raises
        ------
        IntrinsicsError
            Naming ``source`` and the offending field.
        """
        def fail(name, msg):
            raise IntrinsicsError(f"{source}: field '{name}': {msg}")

        if not isinstance(data, dict):
            raise IntrinsicsError(f"{source}: expected a JSON object with K, dist, width and height, "
                                  f"got {type(data).__name__}")
        for name in ("K", "dist", "width", "height"):
            if name not in data:
                raise IntrinsicsError(f"{source}: missing field '{name}'")
        fmt = data.get("format", FORMAT)
        if fmt != FORMAT:
            fail("format", f"unknown format {fmt!r}, expected {FORMAT!r}")
        try:
            K = np.array(data["K"], dtype=float)
        except (TypeError, ValueError):
            fail("K", f"must be a 3 x 3 array of numbers, got {data['K']!r}")
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            fail("K", f"must be a 3 x 3 array of finite numbers, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
            fail("K", f"not a camera matrix (fx, fy > 0 and last row 0 0 1): {K.tolist()}")
        try:
            dist = np.array(data["dist"], dtype=float).ravel()
        except (TypeError, ValueError):
            fail("dist", f"must be a list of numbers, got {data['dist']!r}")
        if dist.size not in _DIST_LENGTHS or not np.all(np.isfinite(dist)):
            fail("dist", f"must hold 4, 5, 8, 12 or 14 finite numbers, got {data['dist']!r}")
        for name in ("width", "height"):
            whole(data[name], f"field '{name}'", source, unit="px", minimum=1, strict=True, error=IntrinsicsError)
        rms = data.get("rms")
        if rms is not None:
            non_negative(rms, "field 'rms'", source, unit="px", hint="the reprojection error, or null", strict=True,
                         error=IntrinsicsError)
        try:
            per_view = tuple(float(e) for e in data.get("per_view_errors", []))
            views = tuple(int(v) for v in data.get("views", []))
            rejected = tuple((int(i), str(r)) for i, r in data.get("rejected", []))
        except (TypeError, ValueError) as exc:
            raise IntrinsicsError(f"{source}: malformed calibration report (per_view_errors, views, "
                                  f"rejected): {exc}") from None
        return cls(K=K, dist=dist, width=data["width"], height=data["height"], rms=rms,
                   per_view_errors=per_view, views=views, rejected=rejected)

    def save(self, path) -> Path:
        """Write as JSON, atomically (a temporary file, then a rename). Returns the path."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=2)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path) -> "Intrinsics":
        """Read a file written by :meth:`save`.

        Raises
        ------
        IntrinsicsError
            The file is missing, not JSON (with line and column), or a field is wrong.
        """
        path = Path(path)
        if not path.is_file():
            raise IntrinsicsError(f"intrinsics file '{path}' not found; run the camera calibration "
                                  "(notebook 01) or give the path of its JSON file")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except UnicodeDecodeError as exc:
            raise IntrinsicsError(f"{path}: not a text file ({exc})") from None
        except json.JSONDecodeError as exc:
            raise IntrinsicsError(f"{path}: not valid JSON: {exc}") from None
        return cls.from_dict(data, source=str(path))


# ---------------------------------------------------------------- calibration

def chessboard_object_points(pattern_size, square: float) -> np.ndarray:
    """Board-frame positions (cols*rows, 3) float32 [mm] of the inner corners, in
    OpenCV's detection order (along a row first), z = 0."""
    cols, rows = (int(n) for n in pattern_size)
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    obj = np.zeros((cols * rows, 3), np.float32)
    obj[:, :2] = grid * float(square)
    return obj


def find_chessboard(image, pattern_size, *, detector: str = "auto") -> np.ndarray | None:
    """Inner corners of a full chessboard in an image, to subpixel accuracy.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array
        Grey or BGR image.
    pattern_size : (cols, rows)
        Inner corners per row and per column.
    detector : {"auto", "classic", "sb"}
        ``classic``: cv2.findChessboardCorners + cornerSubPix; ``sb``:
        cv2.findChessboardCornersSB; ``auto``: classic, then SB if it fails.

    Returns
    -------
    (cols*rows, 2) float32 [px] or None
        Corner positions in OpenCV's order, or None if the pattern was not found.
    """
    if detector not in ("auto", "classic", "sb"):
        raise ValueError(f"detector must be 'auto', 'classic' or 'sb', got {detector!r}")
    grey = gray8(np.asarray(image), "the calibration image")
    size = tuple(int(n) for n in pattern_size)
    if detector in ("auto", "classic"):
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(grey, size, None, flags)
        if found:
            # the search window scales with the squares' size in the image, so that
            # it never reaches a neighbouring corner
            spacing = np.median(np.linalg.norm(np.diff(corners.reshape(-1, 2), axis=0), axis=1))
            win = int(np.clip(spacing / 4, 3, 11))
            corners = cv2.cornerSubPix(grey, corners, (win, win), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3))
            return corners.reshape(-1, 2)
    if detector in ("auto", "sb"):
        found, corners = cv2.findChessboardCornersSB(grey, size, None, cv2.CALIB_CB_NORMALIZE_IMAGE)
        if found:
            return corners.reshape(-1, 2).astype(np.float32)
    return None


def calibrate_camera(images, pattern_size=(9, 6), square: float = 1.0, *, detector: str = "auto",
                     flags: int = 0) -> Intrinsics:
    """Calibrate K and the distortion from photos of a chessboard.

    Parameters
    ----------
    images : iterable of arrays or paths
        Grey or BGR images (or image files), all the same size, each showing the
        whole board.
    pattern_size : (cols, rows)
        Inner corners per row and per column (a board of 10 x 7 squares has (9, 6)).
    square : float
        Side of the board's squares [mm]; sets the unit of the extrinsics only.
    detector : str
        See :func:`find_chessboard`.
    flags : int
        cv2.calibrateCamera flags (e.g. ``cv2.CALIB_FIX_K3``).

    Returns
    -------
    Intrinsics
        With ``rms`` (overall RMS reprojection error [px]), ``per_view_errors``
        [px], ``views`` (indices used) and ``rejected`` ((index, reason) pairs).

    Raises
    ------
    ValueError
        Fewer than 3 images show the whole pattern.
    """
    cols, rows = (int(n) for n in pattern_size)
    if cols < 2 or rows < 2:
        raise ValueError(f"pattern_size counts inner corners (cols, rows), each at least 2; got {pattern_size!r}")
    obj = chessboard_object_points((cols, rows), square)
    obj_points, img_points, views, rejected = [], [], [], []
    size = None
    n_images = 0
    for i, item in enumerate(images):
        n_images += 1
        if isinstance(item, (str, os.PathLike)):
            img = cv2.imread(str(item), cv2.IMREAD_GRAYSCALE)
            if img is None:
                rejected.append((i, f"could not read image file '{item}'"))
                continue
        else:
            img = np.asarray(item)
            if img.ndim not in (2, 3) or img.size == 0:
                rejected.append((i, f"not an image (array of shape {img.shape})"))
                continue
        h, w = img.shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            rejected.append((i, f"size {w} x {h} px differs from the first image's {size[0]} x {size[1]} px"))
            continue
        corners = find_chessboard(img, (cols, rows), detector=detector)
        if corners is None:
            rejected.append((i, f"{cols} x {rows} chessboard pattern not found"))
            continue
        obj_points.append(obj)
        img_points.append(corners.reshape(-1, 1, 2))
        views.append(i)
    if len(views) < 3:
        reasons = "; ".join(f"image {i}: {r}" for i, r in rejected[:5])
        raise ValueError(
            f"camera calibration needs at least 3 views showing the whole {cols} x {rows} inner-corner pattern, "
            f"found {len(views)} of {n_images} images" + (f" ({reasons})" if reasons else "")
            + ". Take more photos with the whole board in view from varied angles, and check that "
              "pattern_size counts inner corners (cols, rows), not squares.")
    rms, K, dist, _r, _t, _si, _se, per_view = cv2.calibrateCameraExtended(
        obj_points, img_points, size, None, None, flags=flags)
    return Intrinsics(K=K, dist=dist.ravel(), width=size[0], height=size[1], rms=float(rms),
                      per_view_errors=tuple(np.asarray(per_view).ravel()), views=tuple(views),
                      rejected=tuple(rejected))
