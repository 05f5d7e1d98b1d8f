"""Tests of pkmcal.common.inversion: the one fixed-point inversion, and its three users."""

import numpy as np
import pytest

from pkmcal.common.inversion import FixedPointResult, fixed_point_inverse
from pkmcal.fitting.identify import DeltaModel
from pkmcal.kinematics import DeltaGeometry, UnreachableError
from pkmcal.sim import OracleCompensation, SimWorld, load_machine_spec


def _forward(x):
    """A smooth map close to the identity (gradient of its deviation 0.02 at most) [mm]."""
    return x + 0.01 * np.sin(x[..., ::-1]) + 0.01 * np.cos(x)


def _old_loop(forward, t, tol, max_iter):
    """The loop as DeltaModel and the oracle wrote it before it was shared."""
    c = t.copy()
    for _ in range(max_iter):
        step = t - forward(c)
        c += step
        if np.max(np.abs(step), initial=0.0) < tol:
            break
    return c


def test_converges_to_the_inverse_and_says_so():
    rng = np.random.default_rng(0)
    t = rng.uniform(-100, 100, (50, 3))
    res = fixed_point_inverse(_forward, t, tol=1e-12, max_iter=60)
    assert isinstance(res, FixedPointResult)
    np.testing.assert_allclose(_forward(res.x), t, rtol=0, atol=1e-11)
    assert res.all_converged and res.converged.shape == (50,) and res.residual.shape == (50,)
    assert np.all(res.residual < 1e-12)
    assert 2 < res.iterations < 60


def test_same_numbers_as_the_loops_it_replaces():
    rng = np.random.default_rng(1)
    t = rng.uniform(-100, 100, (40, 3))
    for tol, n in [(1e-12, 60), (1e-10, 50), (1e-3, 2)]:
        np.testing.assert_array_equal(fixed_point_inverse(_forward, t, tol=tol, max_iter=n).x,
                                      _old_loop(_forward, t, tol, n))


def test_start_is_copied_and_used():
    t = np.array([[1.0, 2.0, 3.0]])
    start = t + 0.5
    keep = start.copy()
    res = fixed_point_inverse(_forward, t, start, tol=1e-12, max_iter=60)
    np.testing.assert_array_equal(start, keep)
    np.testing.assert_allclose(_forward(res.x), t, atol=1e-11)
    assert fixed_point_inverse(_forward, t, start, tol=1e-12, max_iter=1).iterations == 1


def test_non_convergence_is_reported_not_raised():
    t = np.array([[0.0, 0.0], [10.0, 10.0]])

    def steep(x):  # the second point's map has a gradient above 1 there: the iteration diverges
        out = x.copy()
        out[1] += 3.0 * (x[1] - 10.0)
        return out

    res = fixed_point_inverse(steep, t, t + 0.1, tol=1e-9, max_iter=10)
    assert not res.all_converged
    np.testing.assert_array_equal(res.converged, [True, False])
    assert res.residual[0] < 1e-9 < res.residual[1]
    assert res.iterations == 10


def test_one_dimensional_targets_and_nan():
    z = np.array([0.0, 1.0, 2.0])
    res = fixed_point_inverse(lambda c: c + 0.01 * c ** 2, z, tol=1e-13, max_iter=60)
    np.testing.assert_allclose(res.x + 0.01 * res.x ** 2, z, atol=1e-12)
    assert res.residual.shape == (3,) and res.all_converged
    res = fixed_point_inverse(lambda c: c, np.array([[np.nan, 0.0], [1.0, 1.0]]), tol=1e-9, max_iter=5)
    np.testing.assert_array_equal(res.converged, [False, True])
    assert np.isnan(res.residual[0]) and res.iterations == 5


def test_empty_targets():
    res = fixed_point_inverse(_forward, np.zeros((0, 3)), tol=1e-12, max_iter=60)
    assert res.x.shape == (0, 3) and res.all_converged and res.iterations == 1


def test_the_oracle_inverts_the_true_map():
    oracle = OracleCompensation(SimWorld(load_machine_spec("paper_like")))
    rng = np.random.default_rng(2)
    t = np.column_stack([rng.uniform(-80, 80, (30, 2)), np.zeros(30)])
    c = oracle.command_from_physical(t)
    np.testing.assert_allclose(oracle.physical_from_command(c), t, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(c, _old_loop(oracle.physical_from_command, t, oracle.tol, 50))
    # One target alone: its own stopping rule, the same numbers as the old loop.
    np.testing.assert_array_equal(oracle.command_from_physical(t[3]),
                                  _old_loop(oracle.physical_from_command, t[3:4], oracle.tol, 50)[0])


def test_the_delta_model_keeps_its_policy():
    nominal = DeltaGeometry()
    model = DeltaModel(nominal, nominal.replace(tower_radius=nominal.tower_radius + 1.0,
                                                endstop_offset=(0.5, -0.3, -0.2)))
    t = np.array([[10.0, -20.0, 0.0], [0.0, 50.0, 5.0]])
    c = model.command_from_physical(t)
    np.testing.assert_allclose(model.physical_from_command(c), t, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(c, _old_loop(model.physical_from_command, t, 1e-12, 60))
    # Height solve with x-y held: c_z reaches z, x-y unchanged.
    cz = model.command_at_height(t[:, :2], 1.0)
    np.testing.assert_array_equal(cz[:, :2], t[:, :2])
    np.testing.assert_allclose(model.physical_from_command(cz)[:, 2], 1.0, atol=1e-11)
    # A machine whose deviation changes almost as fast as the command (carriages 1.9 times too long):
    # the iteration contracts by 0.9 a step only, and the model raises, naming the point.
    fast = DeltaModel(nominal, nominal.replace(carriage_scale=(1.9, 1.9, 1.9)))
    with pytest.raises(UnreachableError, match=r"did not converge.*#0 \(0.000, 0.000\)"):
        fast.command_from_physical([[0.0, 0.0, 5.0]])
