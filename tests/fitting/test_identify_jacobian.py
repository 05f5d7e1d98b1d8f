"""The analytic derivatives behind the identification's Jacobian, against careful central differences.

pkmcal.kinematics.position_parameter_jacobian / position_carriage_jacobian / inverse_kinematics_jacobian
and DeltaModel.parameter_jacobian / command_jacobian, on a random geometry with every kind of error
(tilted towers, unequal rods, scales, a tool offset, a rotated and shifted datum). Central differences
with a step of 1e-4 (1e-6 for the scales) have errors of order 1e-9 here (curvature x step^2 plus
rounding / step); the analytic forms must agree to far better than the fits need (1e-6 relative).
"""

import numpy as np
import pytest

from pkmcal.fitting.identify import DATUM_PARAMETERS, GEOMETRY_NAMES, DeltaModel, geometry_from_vector, geometry_vector
from pkmcal.kinematics import (GEOMETRY_PARAMETER_ORDER, DeltaGeometry, UnreachableError, carriages_from_position,
                               inverse_kinematics_jacobian, position_carriage_jacobian, position_from_carriages,
                               position_jacobians, position_parameter_jacobian)

NOMINAL = DeltaGeometry(tool_offset=(0.5, 1.0, -2.0))


def random_geometry(seed):
    rng = np.random.default_rng(seed)
    return NOMINAL.replace(tower_radius=175.0 + rng.normal(0, 1.0), rod_length=tuple(350.0 + rng.normal(0, 1.0, 3)),
                           tower_angles=tuple(np.array([210.0, 330.0, 90.0]) + rng.normal(0, 0.3, 3)),
                           endstop_offset=tuple(rng.normal(0, 1.0, 3)), tower_tilt_radial=tuple(rng.normal(0, 0.3, 3)),
                           tower_tilt_tangential=tuple(rng.normal(0, 0.3, 3)),
                           carriage_scale=tuple(1.0 + rng.normal(0, 0.003, 3)), tool_offset=(0.7, 1.2, -2.5))


def commands(seed, n=25):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-90, 90, (n, 2)), rng.uniform(0, 200, n)])


def steps():
    # Scales are dimensionless (errors of 1e-3): a smaller step for the same relative accuracy.
    return np.array([1e-6 if n.startswith("carriage_scale") else 1e-4 for n in GEOMETRY_NAMES])


@pytest.mark.parametrize("seed", [1, 2])
def test_parameter_jacobian_equals_central_differences(seed):
    g = random_geometry(seed)
    q = carriages_from_position(NOMINAL, commands(seed))
    J = position_parameter_jacobian(g, q)
    assert GEOMETRY_PARAMETER_ORDER == GEOMETRY_NAMES and J.shape == (len(q), 3, 19)
    p0 = geometry_vector(g)
    for m, h in enumerate(steps()):
        e = np.zeros(19)
        e[m] = h
        fd = (position_from_carriages(geometry_from_vector(g, p0 + e), q)
              - position_from_carriages(geometry_from_vector(g, p0 - e), q)) / (2 * h)
        scale = max(np.abs(fd).max(), 1.0)
        assert np.abs(J[:, :, m] - fd).max() < 1e-6 * scale, GEOMETRY_NAMES[m]
    # Every parameter moves the tool somewhere (no column silently zero).
    assert (np.abs(J).max(axis=(0, 1)) > 0.1).all()


def test_carriage_and_inverse_kinematics_jacobians():
    g = random_geometry(3)
    r = commands(3)
    q = carriages_from_position(g, r)
    J = position_carriage_jacobian(g, q)
    fd = np.empty_like(J)
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-4
        fd[:, :, i] = (position_from_carriages(g, q + e) - position_from_carriages(g, q - e)) / 2e-4
    assert np.abs(J - fd).max() < 1e-7
    # dh/dr is the inverse of dg/dq at the same point.
    Jh = inverse_kinematics_jacobian(g, r)
    assert np.abs(Jh @ J - np.eye(3)).max() < 1e-12
    # The one-pass form gives the same three things.
    p, Jq, Jp = position_jacobians(g, q)
    assert np.abs(p - r).max() < 1e-9
    assert np.array_equal(Jq, J) and np.array_equal(Jp, position_parameter_jacobian(g, q))


def test_delta_model_jacobians_with_a_datum():
    g = random_geometry(4)
    datum = {"z_offset": 0.3, "xy_rotation": 0.4, "x_offset": -1.0, "y_offset": 0.6}
    c = commands(4)
    q = carriages_from_position(NOMINAL, c)
    model = DeltaModel(NOMINAL, g, datum)
    J = model.parameter_jacobian(q)
    p0 = geometry_vector(g)
    for m, h in enumerate(steps()):
        e = np.zeros(19)
        e[m] = h
        fd = (DeltaModel(NOMINAL, geometry_from_vector(g, p0 + e), datum).physical_from_carriages(q)
              - DeltaModel(NOMINAL, geometry_from_vector(g, p0 - e), datum).physical_from_carriages(q)) / (2 * h)
        assert np.abs(J[:, :, m] - fd).max() < 1e-6 * max(np.abs(fd).max(), 1.0), GEOMETRY_NAMES[m]
    for k, name in enumerate(DATUM_PARAMETERS):
        fd = (DeltaModel(NOMINAL, g, {**datum, name: datum[name] + 1e-4}).physical_from_carriages(q)
              - DeltaModel(NOMINAL, g, {**datum, name: datum[name] - 1e-4}).physical_from_carriages(q)) / 2e-4
        assert np.abs(J[:, :, 19 + k] - fd).max() < 1e-7, name
    Jc = model.command_jacobian(c)
    fd = np.empty_like(Jc)
    for a in range(3):
        e = np.zeros(3)
        e[a] = 1e-4
        fd[:, :, a] = (model.physical_from_command(c + e) - model.physical_from_command(c - e)) / 2e-4
    assert np.abs(Jc - fd).max() < 1e-7
    assert np.abs(model.command_jacobian(c, inverse=True) @ Jc - np.eye(3)).max() < 1e-12


def test_jacobians_refuse_unreachable_carriages():
    g = random_geometry(5)
    q = carriages_from_position(NOMINAL, commands(5, 3))
    q[1] = [0.0, 900.0, 0.0]
    with pytest.raises(UnreachableError) as info:
        position_parameter_jacobian(g, q)
    assert info.value.indices.tolist() == [1]
