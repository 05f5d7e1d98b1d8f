"""Tests of pkmcal.workspace: the circular grid, the zig-zag path and the cycle plan."""

import numpy as np
import pytest

from pkmcal.workspace import PAPER_RADIUS, CircularGrid, cycle_plan, z_touch_moves, zigzag_order


# -- grid counts (the paper's section 3) ------------------------------------------

def test_paper_grid_counts():
    assert PAPER_RADIUS == 127.49
    assert CircularGrid(PAPER_RADIUS, 5.0).size == 2053
    assert len(CircularGrid(PAPER_RADIUS, 5.0).points) == 2053
    assert CircularGrid(PAPER_RADIUS, 2.5).size == 8161
    assert len(CircularGrid(PAPER_RADIUS, 2.5).points) == 8161


def test_small_grid_hand_counted():
    # spacing 1 in radius 1: the centre and its four neighbours (the diagonals are at sqrt 2)
    assert CircularGrid(1.0, 1.0).size == 5
    # radius 2: 5x5 square minus the four corners (sqrt 8) and the four (2,1)-type points (sqrt 5)
    assert CircularGrid(2.0, 1.0).size == 13


@pytest.mark.parametrize("spacing", [5.0, 10.0, 25.0])
def test_points_lie_within_the_radius_on_the_lattice(spacing):
    g = CircularGrid(PAPER_RADIUS, spacing, z=3.5, center=(10.0, -20.0))
    p = g.points
    assert p.shape == (g.size, 3)
    assert np.all(np.hypot(p[:, 0] - 10.0, p[:, 1] + 20.0) <= PAPER_RADIUS + 1e-9)
    np.testing.assert_array_equal(p[:, 2], 3.5)
    steps = (p[:, :2] - np.array([10.0, -20.0])) / spacing
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert len({tuple(r) for r in np.round(steps).astype(int)}) == g.size   # no point twice
    # the centre is a grid point
    assert np.min(np.hypot(p[:, 0] - 10.0, p[:, 1] + 20.0)) < 1e-12


def test_point_exactly_on_the_circle_counts():
    g = CircularGrid(10.0, 5.0)
    r = np.hypot(g.points[:, 0], g.points[:, 1])
    assert np.isclose(r, 10.0).sum() == 4


def test_grid_dict_round_trip():
    g = CircularGrid(100.0, 7.5, z=2.0, center=(1.0, 2.0))
    g2 = CircularGrid.from_dict(g.to_dict())
    assert g2 == g
    np.testing.assert_array_equal(g2.points, g.points)


# -- zig-zag path ------------------------------------------------------------------

@pytest.mark.parametrize("spacing", [5.0, 20.0])
def test_zigzag_visits_every_point_once(spacing):
    g = CircularGrid(PAPER_RADIUS, spacing)
    order = zigzag_order(g)
    assert order.shape == (g.size,)
    np.testing.assert_array_equal(np.sort(order), np.arange(g.size))


@pytest.mark.parametrize("spacing", [5.0, 20.0])
def test_zigzag_rows_are_boustrophedon(spacing):
    g = CircularGrid(PAPER_RADIUS, spacing)
    p = g.points[zigzag_order(g)]
    y = p[:, 1]
    assert np.all(np.diff(y) >= -1e-12), "rows must go from low to high y"
    rows = np.unique(np.round(y / spacing).astype(int))
    for k, j in enumerate(rows):
        row = p[np.isclose(y, j * spacing)]
        dx = np.diff(row[:, 0])
        # consecutive points in a row are one spacing apart, x up on even rows, down on odd ones
        np.testing.assert_allclose(dx, spacing if k % 2 == 0 else -spacing, rtol=0, atol=1e-9)
    # between rows the path steps one row up, never jumping across the circle
    assert np.max(np.diff(y)) <= spacing + 1e-9


# -- cycle plan ----------------------------------------------------------------------

GRID = CircularGrid(PAPER_RADIUS, 25.0)


def test_cycle_plan_blocks_is_three_forward_then_three_reverse():
    plan = cycle_plan(GRID, 6, "blocks")
    assert [c for c, _, _ in plan] == [0, 1, 2, 3, 4, 5]
    assert [d for _, d, _ in plan] == ["forward"] * 3 + ["reverse"] * 3
    base = zigzag_order(GRID)
    for _, d, order in plan:
        np.testing.assert_array_equal(order, base if d == "forward" else base[::-1])


def test_cycle_plan_alternate_and_forward():
    assert [d for _, d, _ in cycle_plan(GRID, 4, "alternate")] == ["forward", "reverse", "forward", "reverse"]
    assert [d for _, d, _ in cycle_plan(GRID, 3, "forward")] == ["forward"] * 3
    assert [d for _, d, _ in cycle_plan(GRID, 1)] == ["forward"]
    # odd number of blocks: the extra cycle goes forward
    assert [d for _, d, _ in cycle_plan(GRID, 5, "blocks")] == ["forward"] * 3 + ["reverse"] * 2


def test_cycle_plan_orders_are_independent_copies():
    plan = cycle_plan(GRID, 2, "alternate")
    plan[0][2][:] = 0
    np.testing.assert_array_equal(cycle_plan(GRID, 2, "alternate")[0][2], zigzag_order(GRID))
    assert not np.shares_memory(plan[0][2], plan[1][2])


def test_z_touch_moves():
    m = z_touch_moves([1.0, 2.0, 0.5], 10.0)
    np.testing.assert_array_equal(m, [[1.0, 2.0, 10.5], [1.0, 2.0, 0.5]])


# -- bad inputs ------------------------------------------------------------------------

@pytest.mark.parametrize("radius, spacing, match", [
    (127.49, 0.0, "spacing must be a positive number"),
    (127.49, -5.0, "spacing must be a positive number"),
    (127.49, np.nan, "spacing must be a positive number"),
    (-127.49, 5.0, "radius must be a positive number"),
    (0.0, 5.0, "radius must be a positive number"),
    (np.inf, 5.0, "radius must be a positive number"),
    (10.0, 12.0, "larger than the radius"),
])
def test_bad_grid_raises(radius, spacing, match):
    with pytest.raises(ValueError, match=match):
        CircularGrid(radius, spacing)


@pytest.mark.parametrize("cycles", [0, -1, 2.5])
def test_bad_cycles_raise(cycles):
    with pytest.raises(ValueError, match="cycles must be a whole number >= 1"):
        cycle_plan(GRID, cycles)


def test_bad_directions_raise():
    with pytest.raises(ValueError, match="'alternate', 'blocks' or 'forward'"):
        cycle_plan(GRID, 2, "backwards")
