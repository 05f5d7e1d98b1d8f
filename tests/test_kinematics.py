"""Tests of pkmcal.kinematics: the controller's inverse h and forward g."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pkmcal.kinematics import (DeltaGeometry, UnreachableError, carriages_from_position,
                               position_from_carriages)

TOL = 1e-9  # mm


def perturbed_geometry(rng: np.random.Generator) -> DeltaGeometry:
    """A geometry with every kind of error: radius, rods, angles, tilts, scale, endstops, tool."""
    return DeltaGeometry(
        tower_radius=rng.uniform(160.0, 190.0),
        rod_length=rng.uniform(340.0, 360.0, 3),
        tower_angles=np.array([210.0, 330.0, 90.0]) + rng.uniform(-1.0, 1.0, 3),
        endstop_offset=rng.uniform(-3.0, 3.0, 3),
        tower_tilt_radial=rng.uniform(-1.0, 1.0, 3),
        tower_tilt_tangential=rng.uniform(-1.0, 1.0, 3),
        carriage_scale=rng.uniform(0.98, 1.02, 3),
        tool_offset=rng.uniform(-10.0, 10.0, 3),
    )


def random_points(rng: np.random.Generator, n: int, radius: float = 127.49, z=(-5.0, 200.0)) -> np.ndarray:
    """n points uniform in a cylinder of the paper's workspace radius."""
    r = radius * np.sqrt(rng.uniform(size=n))
    a = rng.uniform(0.0, 2.0 * np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(*z, n)])


GEOMETRIES = [DeltaGeometry()] + [perturbed_geometry(np.random.default_rng(s)) for s in range(5)]


# -- round trips ---------------------------------------------------------------

@pytest.mark.parametrize("geom", GEOMETRIES, ids=["nominal"] + [f"perturbed{s}" for s in range(5)])
def test_round_trip_h_then_g(geom):
    p = random_points(np.random.default_rng(11), 400)
    q = geom.carriages_from_position(p)
    assert q.shape == (400, 3)
    np.testing.assert_allclose(geom.position_from_carriages(q), p, rtol=0, atol=TOL)


@pytest.mark.parametrize("geom", GEOMETRIES, ids=["nominal"] + [f"perturbed{s}" for s in range(5)])
def test_round_trip_g_then_h(geom):
    # Reachable joint triples: those of random reachable positions, jittered by a few mm.
    rng = np.random.default_rng(12)
    q = geom.carriages_from_position(random_points(rng, 400)) + rng.uniform(-3.0, 3.0, (400, 3))
    p = geom.position_from_carriages(q)
    np.testing.assert_allclose(geom.carriages_from_position(p), q, rtol=0, atol=TOL)


def test_perturbations_change_the_carriages():
    """Each perturbation must matter; otherwise the round trips above prove nothing about it."""
    base = DeltaGeometry()
    p = random_points(np.random.default_rng(3), 20)
    q0 = base.carriages_from_position(p)
    changes = {"tower_tilt_radial": (0.5, -0.3, 0.2), "tower_tilt_tangential": (0.4, 0.1, -0.6),
               "carriage_scale": (1.01, 0.99, 1.005), "endstop_offset": (1.0, -2.0, 0.5),
               "tool_offset": (3.0, -2.0, 5.0), "rod_length": (349.0, 351.0, 350.5),
               "tower_angles": (210.5, 329.5, 90.2)}
    for name, value in changes.items():
        q = base.replace(**{name: value}).carriages_from_position(p)
        assert np.abs(q - q0).max() > 1e-3, name


geometry_strategy = st.builds(
    DeltaGeometry,
    tower_radius=st.floats(150.0, 200.0),
    rod_length=st.tuples(*[st.floats(335.0, 365.0)] * 3),
    tower_angles=st.tuples(st.floats(208.0, 212.0), st.floats(328.0, 332.0), st.floats(88.0, 92.0)),
    endstop_offset=st.tuples(*[st.floats(-5.0, 5.0)] * 3),
    tower_tilt_radial=st.tuples(*[st.floats(-1.5, 1.5)] * 3),
    tower_tilt_tangential=st.tuples(*[st.floats(-1.5, 1.5)] * 3),
    carriage_scale=st.tuples(*[st.floats(0.97, 1.03)] * 3),
    tool_offset=st.tuples(*[st.floats(-15.0, 15.0)] * 3),
)
point_strategy = st.tuples(st.floats(0.0, 127.49), st.floats(0.0, 2 * np.pi), st.floats(-5.0, 200.0)).map(
    lambda t: np.array([t[0] * np.cos(t[1]), t[0] * np.sin(t[1]), t[2]]))


@settings(max_examples=150, deadline=None, database=None)
@given(geom=geometry_strategy, p=point_strategy)
def test_round_trip_hypothesis(geom, p):
    q = carriages_from_position(geom, p)
    assert q.shape == (3,)
    np.testing.assert_allclose(position_from_carriages(geom, q), p, rtol=0, atol=TOL)
    np.testing.assert_allclose(carriages_from_position(geom, position_from_carriages(geom, q)), q,
                               rtol=0, atol=TOL)


# -- known values ----------------------------------------------------------------

def test_centre_carriage_height_hand_computed():
    g = DeltaGeometry(tower_radius=100.0, rod_length=200.0)
    q = g.carriages_from_position([0.0, 0.0, 0.0])
    np.testing.assert_allclose(q, np.full(3, np.sqrt(200.0 ** 2 - 100.0 ** 2)), rtol=0, atol=1e-12)
    # z adds one to one on every carriage for vertical towers
    np.testing.assert_allclose(g.carriages_from_position([0.0, 0.0, 25.0]), q + 25.0, rtol=0, atol=1e-12)


def test_point_on_tower_radial_line_hand_computed():
    """40 mm out from the centre towards tower A (210 deg), 10 mm up: tower A's foot is
    60 mm away; towers B and C are sqrt(40^2 + 100^2 + 40*100) = sqrt(15600) mm away."""
    g = DeltaGeometry(tower_radius=100.0, rod_length=200.0)
    th = np.radians(210.0)
    q = g.carriages_from_position([40.0 * np.cos(th), 40.0 * np.sin(th), 10.0])
    expected = [10.0 + np.sqrt(200.0 ** 2 - 60.0 ** 2), 10.0 + np.sqrt(200.0 ** 2 - 15600.0),
                10.0 + np.sqrt(200.0 ** 2 - 15600.0)]
    np.testing.assert_allclose(q, expected, rtol=0, atol=1e-12)


def test_endstop_scale_and_tool_offset_hand_computed():
    """q = (a - o) / s, with a the travel along the tower of the effector point p = r - tool."""
    g = DeltaGeometry(tower_radius=100.0, rod_length=200.0, endstop_offset=(1.0, -2.0, 3.0),
                      carriage_scale=(1.0, 2.0, 0.5), tool_offset=(0.0, 0.0, -7.0))
    a = np.sqrt(200.0 ** 2 - 100.0 ** 2) + 7.0  # TCP at the origin: effector point 7 mm up
    np.testing.assert_allclose(g.carriages_from_position([0.0, 0.0, 0.0]),
                               [(a - 1.0) / 1.0, (a + 2.0) / 2.0, (a - 3.0) / 0.5], rtol=0, atol=1e-12)


def test_tower_feet_and_directions():
    g = DeltaGeometry(tower_radius=100.0, tower_tilt_radial=(0.0, 0.0, 45.0))
    feet = g.tower_feet
    np.testing.assert_allclose(feet[2], [0.0, 100.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(g.tower_directions, axis=1), 1.0, atol=1e-12)
    # tower C (90 deg) leaning outwards by 45 deg: direction (0, 1, 1)/sqrt(2)
    np.testing.assert_allclose(g.tower_directions[2], [0.0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(g.tower_directions[0], [0.0, 0.0, 1.0], atol=1e-12)
    # leaning counter-clockwise: at 90 deg the tangential direction is -x
    gt = DeltaGeometry(tower_radius=100.0, tower_tilt_tangential=(0.0, 0.0, 45.0))
    np.testing.assert_allclose(gt.tower_directions[2], [-np.sqrt(0.5), 0.0, np.sqrt(0.5)], atol=1e-12)


def test_tilted_tower_carriage_hand_computed():
    """Tower C (foot (0, R, 0)) tilted by alpha: at the centre, travel along the tower
    a = -R sin(alpha) + sqrt(L^2 - R^2 cos^2(alpha)) for a radial tilt (outwards), and
    a = sqrt(L^2 - R^2) for a tangential one (the tower leans across the line to the centre)."""
    R, L, alpha = 100.0, 200.0, np.radians(30.0)
    radial = DeltaGeometry(tower_radius=R, rod_length=L, tower_tilt_radial=(0.0, 0.0, 30.0))
    q = radial.carriages_from_position([0.0, 0.0, 0.0])
    np.testing.assert_allclose(q[2], -R * np.sin(alpha) + np.sqrt(L ** 2 - R ** 2 * np.cos(alpha) ** 2), atol=1e-12)
    np.testing.assert_allclose(q[:2], np.sqrt(L ** 2 - R ** 2), atol=1e-12)
    # tangential: a point 10 mm towards -x (where tower C's top leans) is reached higher up
    tang = DeltaGeometry(tower_radius=R, rod_length=L, tower_tilt_tangential=(0.0, 0.0, 30.0))
    np.testing.assert_allclose(tang.carriages_from_position([0.0, 0.0, 0.0])[2], np.sqrt(L ** 2 - R ** 2),
                               atol=1e-12)
    # p = (-10, 0, 0): d = p - B = (-10, -R, 0), u = (-sin, 0, cos): ud = 10 sin(alpha)
    ud = 10.0 * np.sin(alpha)
    np.testing.assert_allclose(tang.carriages_from_position([-10.0, 0.0, 0.0])[2],
                               ud + np.sqrt(ud ** 2 - (100.0 + R ** 2) + L ** 2), atol=1e-12)


# -- shapes ----------------------------------------------------------------------

def test_shapes_single_and_batch():
    g = DeltaGeometry()
    p = random_points(np.random.default_rng(5), 7)
    q = g.carriages_from_position(p)
    assert q.shape == (7, 3)
    assert g.carriages_from_position(p[2]).shape == (3,)
    np.testing.assert_allclose(g.carriages_from_position(p[2]), q[2], atol=1e-12)
    assert g.position_from_carriages(q).shape == (7, 3)
    assert g.position_from_carriages(q[0]).shape == (3,)
    assert g.carriages_from_position(p.tolist()).shape == (7, 3)


@pytest.mark.parametrize("bad", [np.zeros(2), np.zeros(4), np.zeros((5, 2)), np.zeros((5, 4)),
                                 np.zeros((2, 3, 3)), 1.0])
def test_wrong_shapes_raise(bad):
    g = DeltaGeometry()
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        g.carriages_from_position(bad)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        g.position_from_carriages(bad)


# -- errors ----------------------------------------------------------------------

def test_unreachable_position_names_index_and_coordinates():
    g = DeltaGeometry()
    p = np.array([[0.0, 0.0, 0.0], [600.0, 0.0, 1.0], [10.0, 20.0, 30.0], [0.0, -700.5, 2.25]])
    with pytest.raises(UnreachableError) as info:
        g.carriages_from_position(p)
    err = info.value
    assert isinstance(err, ValueError)
    np.testing.assert_array_equal(err.indices, [1, 3])
    msg = str(err)
    assert "2 point(s)" in msg
    assert "#1 (600.000, 0.000, 1.000)" in msg
    assert "#3 (0.000, -700.500, 2.250)" in msg
    assert "#0" not in msg and "#2" not in msg


def test_non_finite_position_is_unreachable():
    with pytest.raises(UnreachableError) as info:
        DeltaGeometry().carriages_from_position([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    np.testing.assert_array_equal(info.value.indices, [1])


def test_inconsistent_carriages_raise():
    g = DeltaGeometry()
    q = g.carriages_from_position(np.zeros((3, 3)))
    q[2, 2] += 1000.0  # tower C's carriage far above the others: the rods cannot meet
    with pytest.raises(UnreachableError) as info:
        g.position_from_carriages(q)
    np.testing.assert_array_equal(info.value.indices, [2])
    assert "#2 (" in str(info.value)


@pytest.mark.parametrize("kwargs, word", [
    ({"rod_length": -350.0}, "rod_length"),
    ({"rod_length": (350.0, 0.0, 350.0)}, "rod_length"),
    ({"tower_radius": -175.0}, "tower_radius"),
    ({"tower_radius": 0.0}, "tower_radius"),
    ({"carriage_scale": (1.0, -1.0, 1.0)}, "carriage_scale"),
    ({"endstop_offset": (0.0, np.inf, 0.0)}, "endstop_offset"),
    ({"tool_offset": (1.0, 2.0)}, None),  # a pair cannot be a triple
])
def test_invalid_geometry_raises(kwargs, word):
    with pytest.raises(ValueError, match=word):
        DeltaGeometry(**kwargs)


def test_geometry_to_dict_round_trip():
    g = perturbed_geometry(np.random.default_rng(9))
    g2 = DeltaGeometry(**g.to_dict())
    assert g2 == g
    p = random_points(np.random.default_rng(1), 10)
    np.testing.assert_array_equal(g2.carriages_from_position(p), g.carriages_from_position(p))
