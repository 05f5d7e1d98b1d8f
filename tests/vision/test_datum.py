"""Datum frame: rigid fit and square unwrapping from commanded positions."""

import numpy as np
import pytest

from pkmcal.vision.datum import RigidTransform, fit_rigid, unwrap_squares
from pkmcal.workspace import CircularGrid

SQUARE = 10.0


def _field(xy):
    """A smooth error field growing toward the rim, ~2.5 mm at the edge (paper-like)."""
    x, y = xy[:, 0] / 127.0, xy[:, 1] / 127.0
    return np.column_stack([1.2 * x ** 3 + 0.6 * x * y + 0.3, -1.0 * y ** 3 + 0.8 * x ** 2 - 0.2])


def _measure(grid_spacing=5.0, rotation=1.5, origin=(-163.7, -171.2), field=_field):
    cmd = CircularGrid(127.49, grid_spacing).points[:, :2]
    phys = cmd + field(cmd)
    T = RigidTransform(rotation, origin)
    board = T.board_from_machine(phys)
    frac = np.mod(board, SQUARE)
    idx = np.floor(board / SQUARE).astype(int)
    white = (idx.sum(axis=1) % 2) == 0
    return cmd, phys, board, frac, white


def test_fit_rigid_recovers_rotation_translation_and_reports_scale():
    rng = np.random.default_rng(1)
    b = rng.uniform(-100, 100, (200, 2))
    T = RigidTransform(2.3, (5.0, -7.0))
    m = T.machine_from_board(b)
    fit = fit_rigid(b, m)
    assert fit.rotation == pytest.approx(2.3, abs=1e-9)
    assert fit.translation == pytest.approx((5.0, -7.0), abs=1e-9)
    assert fit.rms < 1e-9 and fit.scale == pytest.approx(1.0, abs=1e-12)
    fit_scaled = fit_rigid(b * 0.97, m)
    assert fit_scaled.scale == pytest.approx(1 / 0.97, rel=1e-9)


def test_fit_rigid_needs_points():
    with pytest.raises(ValueError, match="at least 2"):
        fit_rigid(np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        fit_rigid(np.zeros((3, 3)), np.zeros((3, 3)))


def test_unwrap_recovers_the_board_up_to_a_whole_square_shift():
    cmd, phys, board, frac, white = _measure()
    res = unwrap_squares(cmd, frac, white, SQUARE, rotation_guess=0.0)
    assert (res.flags == "").all()
    shift = res.board - board
    # one global shift by whole squares, the same for every point
    assert np.allclose(shift, shift[0], atol=1e-9)
    assert np.allclose(np.round(shift[0] / SQUARE) * SQUARE, shift[0], atol=1e-9)
    # physical positions through the fitted datum: the error field less a rigid motion
    est = res.transform.machine_from_board(res.board)
    check = fit_rigid(est, phys)
    assert check.rms < 1e-9


def test_unwrap_flags_a_point_whose_error_exceeds_the_square():
    cmd, phys, board, frac, white = _measure()
    bad = int(np.argmin(np.linalg.norm(cmd - [60.0, 40.0], axis=1)))
    frac = frac.copy()
    frac[bad] = np.mod(frac[bad] + [SQUARE / 2, 0.0], SQUARE)  # half a square off: cannot be decided
    res = unwrap_squares(cmd, frac, white, SQUARE)
    assert res.flags[bad] in ("ambiguous square", "square colour mismatch")
    assert (res.flags != "").sum() <= 3


def test_unwrap_colour_mismatch_is_flagged():
    cmd, phys, board, frac, white = _measure()
    white = white.copy()
    white[10] = ~white[10]
    res = unwrap_squares(cmd, frac, white, SQUARE)
    assert res.flags[10] == "square colour mismatch"


def test_unwrap_skips_unmeasured_points_and_needs_three():
    cmd, phys, board, frac, white = _measure(grid_spacing=20.0)
    frac = frac.copy()
    frac[3] = np.nan
    res = unwrap_squares(cmd, frac, white, SQUARE)
    assert res.flags[3] == "not measured" and np.isnan(res.board[3]).all()
    with pytest.raises(ValueError, match="at least 3"):
        unwrap_squares(cmd[:2], frac[:2], white[:2], SQUARE)
