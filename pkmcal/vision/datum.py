"""Datum frame: from local board measurements to machine-frame positions.

Each image gives the laser spot only *inside its square* (the fraction f, in
[0, s) per axis, and the square's colour): which square of the board it is in
follows from the commanded position, as long as the positioning error is
smaller than half a square (the paper's condition, section 2.2).

Convention (stated in the docs and figures): board coordinates (u, v) [mm] run
along the board's edges from its corner (0, 0); square (i, j) is white when
i + j is even. The board frame is aligned to the machine frame by the rigid
transform  r = R(theta) b + t  fitted by least squares over all points, so the
machine frame's origin and axes are the mean position and orientation of the
measured spots: a pure rotation or translation of the whole error field cannot
be told from the board's placement on the table, and is not an error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["RigidTransform", "fit_rigid", "unwrap_squares", "UnwrapResult"]


@dataclass(frozen=True)
class RigidTransform:
    """machine = R(rotation) @ board + translation (x-y).

    rotation [deg]; translation (2,) [mm]; rms residual [mm]; scale: the
    least-squares similarity scale, reported separately (1 = the board's square
    side is right; a misprinted board shows here).
    """

    rotation: float
    translation: tuple[float, float]
    rms: float = 0.0
    scale: float = 1.0

    @property
    def matrix(self) -> np.ndarray:
        a = np.radians(self.rotation)
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    def machine_from_board(self, uv) -> np.ndarray:
        """(N, 2) board [mm] -> (N, 2) machine [mm]."""
        return np.atleast_2d(uv) @ self.matrix.T + np.asarray(self.translation)

    def board_from_machine(self, xy) -> np.ndarray:
        """(N, 2) machine [mm] -> (N, 2) board [mm]."""
        return (np.atleast_2d(xy) - np.asarray(self.translation)) @ self.matrix

    def to_dict(self) -> dict:
        return {"rotation": self.rotation, "translation": list(self.translation), "rms": self.rms,
                "scale": self.scale}


def fit_rigid(board, machine, weights=None) -> RigidTransform:
    """Least-squares rotation + translation taking ``board`` (N, 2) onto ``machine`` (N, 2) [mm].

    Kabsch in 2-D; the similarity scale of the same fit is reported as ``scale``.
    """
    b = np.asarray(board, dtype=float)
    m = np.asarray(machine, dtype=float)
    if b.shape != m.shape or b.ndim != 2 or b.shape[1] != 2:
        raise ValueError(f"board and machine points must both be (N, 2), got {b.shape} and {m.shape}")
    ok = np.isfinite(b).all(axis=1) & np.isfinite(m).all(axis=1)
    if ok.sum() < 2:
        raise ValueError(f"the datum fit needs at least 2 measured points, got {int(ok.sum())}")
    w = np.ones(len(b)) if weights is None else np.asarray(weights, dtype=float)
    b, m, w = b[ok], m[ok], w[ok]
    w = w / w.sum()
    bc = b - w @ b
    mc = m - w @ m
    # 2-D Kabsch: the angle of the weighted cross-covariance.
    sxx = np.sum(w * (bc[:, 0] * mc[:, 0] + bc[:, 1] * mc[:, 1]))
    sxy = np.sum(w * (bc[:, 0] * mc[:, 1] - bc[:, 1] * mc[:, 0]))
    theta = np.arctan2(sxy, sxx)
    scale = float(np.hypot(sxx, sxy) / np.sum(w * (bc ** 2).sum(axis=1)))
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    t = (w @ m) - R @ (w @ b)
    resid = m - (b @ R.T + t)
    rms = float(np.sqrt(np.sum(w * (resid ** 2).sum(axis=1))))
    return RigidTransform(float(np.degrees(theta)), (float(t[0]), float(t[1])), rms, scale)


@dataclass
class UnwrapResult:
    """Absolute board positions of the spots and how they were decided.

    board : (N, 2) [mm] absolute board coordinates (NaN where not decided).
    index : (N, 2) int square index (i, j).
    flags : (N,) str, "" or the reason a point is left out.
    transform : RigidTransform, the final datum (board -> machine).
    """

    board: np.ndarray
    index: np.ndarray
    flags: np.ndarray
    transform: RigidTransform


def _design(xy: np.ndarray, scale: float) -> np.ndarray:
    x, y = xy[:, 0] / scale, xy[:, 1] / scale
    return np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])


def unwrap_squares(commanded_xy, fraction, square_is_white, square: float, *, rotation_guess: float = 0.0,
                   ring: float | None = None, margin: float = 0.15) -> UnwrapResult:
    """Decide each spot's square from its commanded position, growing out from the centre.

    Points are taken in rings of increasing distance from the centre of the
    commanded positions. For each ring the square index is the one that puts the
    spot nearest its prediction: the datum transform fitted so far plus a smooth
    (quadratic) model of the errors measured so far, so the prediction follows
    the machine's error field outwards and only the change of the error between
    rings must stay below half a square.

    Parameters
    ----------
    commanded_xy : (N, 2) [mm]
    fraction : (N, 2) [mm] spot inside its square, in [0, square); NaN rows are skipped
    square_is_white : (N,) bool, colour of the containing square seen in the LED image
    square : float, square side [mm]
    rotation_guess : board rotation relative to the machine axes [deg], as laid by the operator
    ring : ring width [mm] (default: 2 squares)
    margin : fraction of the square: a spot whose distance to its prediction is
        more than (0.5 - margin) squares on an axis is flagged "ambiguous square".

    Returns
    -------
    UnwrapResult
        Flags: "ambiguous square" (the error may exceed the square side there),
        "square colour mismatch" (the colour seen contradicts the chosen square),
        "not measured".
    """
    cmd = np.asarray(commanded_xy, dtype=float)
    frac = np.asarray(fraction, dtype=float)
    white = np.asarray(square_is_white, dtype=bool)
    n = len(cmd)
    ring = 2 * square if ring is None else ring
    board = np.full((n, 2), np.nan)
    index = np.zeros((n, 2), dtype=int)
    flags = np.full(n, "", dtype=object)
    ok = np.isfinite(frac).all(axis=1)
    flags[~ok] = "not measured"
    if ok.sum() < 3:
        raise ValueError(f"only {int(ok.sum())} measured point(s): the datum needs at least 3")
    center = cmd[ok].mean(axis=0)
    dist = np.linalg.norm(cmd - center, axis=1)
    scale = max(float(dist[ok].max()), 1.0)
    a = np.radians(rotation_guess)
    R0 = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    transform = RigidTransform(rotation_guess, (0.0, 0.0))
    coef = np.zeros((6, 2))
    # The first ring fixes the board's integer offset: any choice is a shift of
    # the whole board by whole squares, which the datum translation absorbs.
    first = ok & (dist <= max(ring, np.sort(dist[ok])[min(2, ok.sum() - 1)]))
    order_edges = np.arange(ring, dist[ok].max() + ring, ring)
    done = np.zeros(n, dtype=bool)
    for k, edge in enumerate(order_edges):
        within = (dist <= edge) | first if k == 0 else dist <= edge
        sel = ok & ~done & within
        if not sel.any():
            continue
        if k == 0:
            pred_board = (cmd[sel] - center) @ R0
        else:
            err = _design(cmd[sel] - center, scale) @ coef
            pred_board = transform.board_from_machine(cmd[sel] + err)
        idx = np.round((pred_board - frac[sel]) / square).astype(int)
        index[sel] = idx
        board[sel] = idx * square + frac[sel]
        done |= sel
        transform = fit_rigid(board[done], cmd[done])
        resid = transform.machine_from_board(board[done]) - cmd[done]
        A = _design(cmd[done] - center, scale)
        coef = np.linalg.lstsq(A, resid, rcond=None)[0] if done.sum() >= 12 else np.zeros((6, 2))
    # Final check: how far is each spot from where its neighbours say it should be? The
    # prediction leaves the point itself out (median error of its nearest measured
    # neighbours), so a wrongly placed point cannot pull its own prediction along.
    err = _design(cmd - center, scale) @ coef
    placed = ok & np.isfinite(board).all(axis=1)
    if placed.sum() > 4:

        resid = np.full((n, 2), np.nan)
        resid[placed] = transform.machine_from_board(board[placed]) - cmd[placed]
        src = np.flatnonzero(placed)
        k = min(9, src.size)
        _, nb = cKDTree(cmd[src]).query(cmd, k=k)
        neighbours = src[nb]                                   # (n, k), may include the point itself
        own = neighbours == np.arange(n)[:, None]
        vals = np.where(own[:, :, None], np.nan, resid[neighbours])
        err = np.nanmedian(vals, axis=1)
    pred = transform.board_from_machine(cmd + err)
    off = np.abs(board - pred) / square
    amb = ok & (off > 0.5 - margin).any(axis=1)
    flags[amb] = "ambiguous square"
    parity_even = ((index[:, 0] + index[:, 1]) % 2 == 0)
    # The board's global offset may be odd: decide which parity is white by majority.
    agree = parity_even[ok] == white[ok]
    white_is_even = agree.mean() >= 0.5
    mismatch = ok & ~amb & ((parity_even == white) != white_is_even)
    flags[mismatch] = "square colour mismatch"
    good = ok & (flags == "")
    if good.sum() >= 3:
        transform = fit_rigid(board[good], cmd[good])
    return UnwrapResult(board, index, flags, transform)
