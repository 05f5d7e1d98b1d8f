"""The measurement lattice: x-y points at ``origin + (i, j) * spacing`` [mm].

A measurement grid (:class:`pkmcal.workspace.CircularGrid`) is a square
lattice clipped to the circular workspace. The grid interpolators
(:mod:`pkmcal.fitting.grid`) need their data on it, the firmware meshes
(:mod:`pkmcal.fitting.mesh`, :mod:`pkmcal.export.firmware`) place their nodes
on it, and the hybrid scheme checks whether a residual lies on it. These are
the helpers they share.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LATTICE_TOL", "infer_spacing", "lattice_indices"]

LATTICE_TOL = 1e-6
"""Allowed distance of a point from its lattice node, as a fraction of the spacing."""


def infer_spacing(points: np.ndarray) -> float:
    """The lattice spacing of a set of points: their smallest positive coordinate difference.

    Parameters
    ----------
    points : (N, 2) ndarray
        Finite x-y positions [mm], on a square lattice (not necessarily every
        node; rounding noise in the coordinates is tolerated).

    Returns
    -------
    float
        Spacing [mm].

    Raises
    ------
    ValueError
        If all points have the same coordinates (no difference to take).

    Examples
    --------
    >>> infer_spacing(np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 10.0]]))
    5.0
    """
    diffs = []
    for c in range(2):
        u = np.sort(points[:, c])
        d = np.diff(u)
        # Coordinates meant to be equal differ by rounding noise; a relative
        # threshold on the extent separates that from real lattice steps.
        tol = 1e-9 * max(float(u[-1] - u[0]), np.finfo(float).tiny)
        diffs.append(d[d > tol])
    diffs = np.concatenate(diffs)
    if diffs.size == 0:
        raise ValueError("cannot infer the lattice spacing: all points have the same coordinates; "
                         "pass spacing= (and origin=) explicitly")
    return float(diffs.min())


def lattice_indices(points: np.ndarray, spacing: float, origin=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The nearest lattice node of each point, and whether the point is on it.

    Parameters
    ----------
    points : (N, 2) ndarray
        Finite x-y positions [mm].
    spacing : float
        Lattice spacing [mm].
    origin : (2,) array_like
        A lattice node (x, y) [mm].

    Returns
    -------
    indices : (N, 2) ndarray of int64
        Lattice index (i, j) of the nearest node: the node is at
        ``origin + (i, j) * spacing``.
    on_lattice : (N,) ndarray of bool
        Whether the point is within :data:`LATTICE_TOL` x ``spacing`` of its
        node in both coordinates.

    Examples
    --------
    >>> ij, on = lattice_indices(np.array([[10.0, -5.0], [2.5, 0.0]]), 5.0)
    >>> ij.tolist(), on.tolist()
    ([[2, -1], [0, 0]], [True, False])
    """
    f = (points - np.asarray(origin)) / spacing
    ij = np.rint(f)
    on = ~(np.abs(f - ij) > LATTICE_TOL).any(axis=1)
    return ij.astype(np.int64), on
