"""Images as the vision code wants them: one rule for turning any frame into 8-bit grey.

Every detector (chessboard corners, laser spot, camera calibration, engraved dots) reads its
input through :func:`gray8`, so an image means the same thing to all of them: a 16-bit frame is
scaled by 1/257 (65535 -> 255, the photometry kept), never stretched to its own range, which
would make the same scene look different from frame to frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np

__all__ = ["gray8", "read_image"]


def gray8(image, name: str = "image", *, error: Callable[[str], Exception] = ValueError,
          integer_only: bool = False) -> np.ndarray:
    """A single-channel uint8 image.

    Parameters
    ----------
    image : (H, W), (H, W, 3) or (H, W, 4) ndarray
        uint8 is used as is; uint16 is scaled by 1/257; bool becomes 0/255; other numbers are
        taken as grey levels in [0, 255] (rounded and clipped). Three or four channels are BGR(A)
        (OpenCV's order) and are converted with OpenCV's luminance weights (uint8) or averaged.
    name : str
        What the image is, for the messages (e.g. ``"led_image"``, ``"the scan"``).
    error : callable
        Builds the exception raised for an unusable image from its message (default ValueError).
    integer_only : bool
        Refuse anything but 8- and 16-bit images (scans, whose format is fixed).

    Returns
    -------
    (H, W) ndarray of uint8

    Examples
    --------
    >>> gray8(np.full((2, 2), 65535, dtype=np.uint16))
    array([[255, 255],
           [255, 255]], dtype=uint8)
    """
    if not isinstance(image, np.ndarray) or image.size == 0:
        raise error(f"{name} is not an image (got {type(image).__name__}); pass it as a numpy array")
    img = image
    if img.ndim == 3 and img.shape[2] in (3, 4):
        if img.dtype == np.uint8 or img.dtype == np.uint16:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        elif not integer_only:
            img = np.asarray(img, dtype=np.float64).mean(axis=2)
    if img.ndim != 2:
        raise error(f"{name} has shape {image.shape}; expected a (H, W) grey or (H, W, 3) colour image")
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return (img // 257).astype(np.uint8)
    if integer_only:
        raise error(f"{name} must be an 8- or 16-bit image, got dtype {img.dtype}")
    if img.dtype == bool:
        return img.astype(np.uint8) * 255
    if np.issubdtype(img.dtype, np.number):
        f = np.asarray(img, dtype=np.float64)
        if not np.isfinite(f).all():
            raise error(f"{name} holds {int((~np.isfinite(f)).sum())} non-finite pixels; re-capture the frame")
        return np.clip(np.rint(f), 0, 255).astype(np.uint8)
    raise error(f"{name} has dtype {img.dtype}; expected a numeric image (uint8 or uint16)")


def read_image(path) -> np.ndarray | None:
    """An image file decoded as stored (bit depth and channels kept), or None if unreadable.

    None covers a missing file, an empty one and bytes that do not decode, so that batch
    processing flags the point instead of stopping. ``numpy.fromfile`` + ``cv2.imdecode``
    rather than ``cv2.imread``, which cannot open non-ASCII paths on Windows.
    """
    p = Path(path)
    data = np.fromfile(p, dtype=np.uint8) if p.is_file() else None
    if data is None or data.size == 0:
        return None
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
