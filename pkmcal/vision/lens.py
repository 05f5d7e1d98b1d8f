"""Judging a lens calibration: where two lens models disagree, and the distortion field.

A calibration's RMS reprojection error only says how well the model fits the
corners it was given. How good it is elsewhere in the image shows when its
*undistortion* is compared, pixel by pixel, with another one: the simulator's
true lens, or a second calibration of the same photos with another distortion
model (notebook 01, section 4). Where they differ by more than a pixel, the
photos did not pin the lens down there (typically the image corners, where no
board corner was).

Pixel coordinates are OpenCV's (x = column, y = row) [px].
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from pkmcal.vision.intrinsics import Intrinsics

__all__ = ["INTRINSICS_PARAMETERS", "pixel_lattice", "undistortion_difference", "distortion_field",
           "intrinsics_table"]

# The rows of intrinsics_table: the camera matrix [px], then OpenCV's five distortion terms [-].
INTRINSICS_PARAMETERS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def pixel_lattice(width: int, height: int, step: int, start: int = 0) -> tuple[np.ndarray, tuple[int, int]]:
    """Pixel centres on a square lattice over the image, row by row.

    Parameters
    ----------
    width, height : int
        Image size [px].
    step : int
        Lattice spacing [px].
    start : int
        Column and row of the first lattice point [px].

    Returns
    -------
    pixels : (R * C, 2) ndarray of float
        (column, row) [px], the columns running fastest.
    shape : (R, C)
        Rows and columns of the lattice: ``values.reshape(shape)`` is an image of
        per-pixel values (row 0 at the top).

    Examples
    --------
    >>> pix, shape = pixel_lattice(700, 875, 5)
    >>> shape, pix[:2].tolist()
    ((175, 140), [[0.0, 0.0], [5.0, 0.0]])
    """
    for name, v in (("width", width), ("height", height), ("step", step)):
        if isinstance(v, bool) or int(v) != v or v <= 0:
            raise ValueError(f"pixel_lattice: {name} must be a positive whole number of pixels, got {v!r}")
    if isinstance(start, bool) or int(start) != start or start < 0:
        raise ValueError(f"pixel_lattice: start must be a whole number of pixels >= 0, got {start!r}")
    ys, xs = np.mgrid[int(start):int(height):int(step), int(start):int(width):int(step)]
    return np.column_stack([xs.ravel(), ys.ravel()]).astype(float), xs.shape


def undistortion_difference(model: Intrinsics, reference: Intrinsics, *, step: int = 5, width: int | None = None,
                            height: int | None = None) -> np.ndarray:
    """How far one lens model's undistortion puts each pixel from another's.

    Parameters
    ----------
    model, reference : Intrinsics
        The two calibrations (or a calibration and the simulator's true lens,
        ``CameraSpec.intrinsics``).
    step : int
        Lattice spacing of the pixels compared [px] (see :func:`pixel_lattice`).
    width, height : int, optional
        Image size [px]; default ``model``'s.

    Returns
    -------
    (R, C) ndarray
        ``|model.undistort_points(p) - reference.undistort_points(p)|`` at the
        lattice pixels p, as an image (row 0 at the top) [px, undistorted
        pixels of the same camera matrix].
    """
    width = model.width if width is None else width
    height = model.height if height is None else height
    pix, shape = pixel_lattice(width, height, step)
    return np.hypot(*(model.undistort_points(pix) - reference.undistort_points(pix)).T).reshape(shape)


def distortion_field(intrinsics: Intrinsics, *, step: int = 60, start: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Where the lens moves the pixels of an ideal pinhole camera.

    Parameters
    ----------
    intrinsics : Intrinsics
    step, start : int
        The lattice of pixels (see :func:`pixel_lattice`) over the calibrated
        image size [px].

    Returns
    -------
    pixels : (N, 2) ndarray
        Ideal (undistorted) pixel positions (column, row) [px].
    shift : (N, 2) ndarray
        ``intrinsics.distort_points(pixels) - pixels`` [px]: zero at the
        principal point, pointing inwards for a barrel distortion (k1 < 0).
    """
    pixels, _ = pixel_lattice(intrinsics.width, intrinsics.height, step, start)
    return pixels, intrinsics.distort_points(pixels) - pixels


def intrinsics_table(calibrations: Mapping[str, Intrinsics]) -> pd.DataFrame:
    """The parameters of several calibrations side by side.

    Parameters
    ----------
    calibrations : mapping of str to Intrinsics
        A column name for each (e.g. ``{"5 terms": free, "k3 fixed at 0": fixed}``).

    Returns
    -------
    DataFrame
        Index :data:`INTRINSICS_PARAMETERS` (fx, fy, cx, cy [px]; k1, k2, p1, p2,
        k3 [-]), one column per calibration, in the order given.

    Raises
    ------
    ValueError
        A calibration has fewer than five distortion coefficients (the 4-term
        model has no k3); the message names its column.
    """
    columns = {}
    for name, c in calibrations.items():
        if c.dist.size < 5:
            raise ValueError(f"intrinsics_table: calibration {name!r} has {c.dist.size} distortion coefficients; "
                             "the table needs k1, k2, p1, p2, k3 (calibrate with the 5-term model or longer)")
        columns[name] = [c.fx, c.fy, c.cx, c.cy, *c.dist[:5]]
    return pd.DataFrame(columns, index=list(INTRINSICS_PARAMETERS))
