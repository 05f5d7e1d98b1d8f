"""The carriage-space scheme (pkmcal.volumetric.carriage) against the twin's truth.

Synthetic maps: on grids CircularGrid(127.49, 10.0, z=h) the physical position of every commanded
point is the oracle's forward map (the deterministic truth, tower terms included) plus Gaussian noise,
and the deviation is command minus physical, as an x-y scan and a z scan give it.
"""

import json

import numpy as np
import pytest

from pkmcal.compensation import CompensationFileError
from pkmcal.errormap import ErrorMap
from pkmcal.sim.oracle import OracleCompensation
from pkmcal.sim.world import SimWorld
from pkmcal.volumetric import (OutsideVolumeError, PlaneMaps, load_compensation, load_volumetric)
from pkmcal.volumetric.carriage import CarriageCompensation, fit_carriage, pulley_separation
from pkmcal.workspace import CircularGrid

NOISE = (0.004, 0.004, 0.001)          # camera-laser x, y and indicator z [mm]


def _plane(oracle, h, rng, spacing=10.0):
    g = CircularGrid(127.49, spacing, z=h)
    pts = g.points
    phys = oracle.physical_from_command(pts)
    n = len(pts)
    maps = {}
    for j, d in enumerate("xyz"):
        dev = pts[:, j] - phys[:, j] + rng.normal(0.0, NOISE[j], n)
        maps[d] = ErrorMap(d, pts, dev, np.zeros(n), np.ones(n, int), np.zeros(n, int), np.full(n, "", dtype=object),
                           {"grid": g.to_dict(), "source": f"synthetic {d} map at z = {h:g}"})
    return PlaneMaps(h, **maps)


@pytest.fixture(scope="module")
def twin():
    world = SimWorld("paper_like")
    return world, OracleCompensation(world)


@pytest.fixture(scope="module")
def three(twin):
    world, oracle = twin
    rng = np.random.default_rng(11)
    return fit_carriage([_plane(oracle, h, rng) for h in (0.0, 100.0, 200.0)], world.spec.nominal)


@pytest.fixture(scope="module")
def two(twin):
    world, oracle = twin
    rng = np.random.default_rng(12)
    return fit_carriage([_plane(oracle, h, rng) for h in (0.0, 200.0)], world.spec.nominal)


def _errors(comp, oracle, h, extrapolate=False):
    t = CircularGrid(127.49, 15.0, z=h).points
    got = comp.deviation(t, extrapolate=extrapolate)
    truth = oracle.deviation(t)
    return np.abs(got - truth).mean(axis=0), np.abs(truth).mean(axis=0)


# z at the top plane to 0.003 mm: the fit takes each plane's set-up error (height, tilt) with the plate's
# tolerance as its prior, and the top plane's carriage heights no other plane sees, so the data tell its
# height error from the towers' upper ends only weakly (these maps have none; the fit shrinks it to ~2 um)
@pytest.mark.parametrize("h, xy, z", [(0, 0.006, 0.002), (50, 0.015, 0.008), (100, 0.006, 0.002),
                                      (150, 0.015, 0.008), (200, 0.006, 0.003)])
def test_three_planes_against_truth(three, twin, h, xy, z):
    err, before = _errors(three, twin[1], h)
    assert err[0] < xy and err[1] < xy and err[2] < z, (h, err)
    assert (err < before / 50).all()


def test_extrapolation_above_the_top_plane(three, twin):
    t = CircularGrid(127.49, 15.0, z=220.0).points
    with pytest.raises(OutsideVolumeError, match="above the top plane"):
        three.command_from_physical(t)
    err, before = _errors(three, twin[1], 220.0, extrapolate=True)
    assert err[0] < 0.02 and err[1] < 0.02 and err[2] < 0.012, err


def test_two_planes_hold_between(two, twin):
    """Planes 0 and 200 mm: the pulley's period (40 mm) is seen at one phase on both, so it is left to the
    common field; half-way the error is the eccentricity's, still far below the uncompensated one."""
    assert two.fit.pulley_aliased == [1, 2]
    for h in (0.0, 200.0):
        err, _ = _errors(two, twin[1], h)
        assert (err[:2] < 0.006).all() and err[2] < 0.003, (h, err)
    err, before = _errors(two, twin[1], 100.0)
    assert err[0] < 0.08 and err[1] < 0.08 and err[2] < 0.03, err
    assert (err < before / 20).all()


def test_eccentricity_recovered(three, twin):
    towers = twin[0].spec.towers
    got = three.fit.eccentricity
    for k, e in enumerate(got):
        assert e["amplitude"] == pytest.approx(towers.eccentricity[k], abs=0.0015)
        dphi = (e["phase"] - towers.eccentricity_phase[k] + 180.0) % 360.0 - 180.0
        assert abs(dphi) < 6.0, (k, e)
        assert e["amplitude_std"] < 0.002


def test_pulley_separation():
    assert pulley_separation([0.0, 100.0, 200.0], 40.0, 2) == pytest.approx([8 / 9, 0.0])
    assert pulley_separation([0.0, 20.0], 40.0, 1) == pytest.approx([1.0])
    assert pulley_separation([0.0, 200.0], 40.0, 1) == pytest.approx([0.0], abs=1e-12)


def test_file_round_trip(three, tmp_path):
    path = tmp_path / "carriage.json"
    three.save(path)
    back = load_volumetric(path)
    assert isinstance(back, CarriageCompensation) and back.kind == "carriage"
    assert isinstance(load_compensation(path), CarriageCompensation)
    rng = np.random.default_rng(3)
    r, a = 120.0 * np.sqrt(rng.uniform(size=400)), rng.uniform(0, 2 * np.pi, 400)
    t = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0.0, 200.0, 400)])
    np.testing.assert_array_equal(back.command_from_physical(t), three.command_from_physical(t))


def test_inverse_reaches_the_fitted_map(three):
    rng = np.random.default_rng(4)
    r, a = 125.0 * np.sqrt(rng.uniform(size=2000)), rng.uniform(0, 2 * np.pi, 2000)
    t = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0.0, 200.0, 2000)])
    c = three.command_from_physical(t)
    assert np.abs(three.physical_from_command(c) - t).max() < 2e-5
    # the direct inverse (per-tower Newton, one trilateration) against the fixed-point iteration
    assert np.abs(c - three.command_by_iteration(t)).max() < 2e-5


def test_broken_file_names_the_field(three, tmp_path):
    d = three.to_dict()
    del d["state"]["model"]["towers"]["B"]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CompensationFileError, match="state.model.towers"):
        load_volumetric(path)


def test_refusals(twin):
    world, oracle = twin
    rng = np.random.default_rng(5)
    p0 = _plane(oracle, 0.0, rng, spacing=20.0)
    with pytest.raises(ValueError, match="at least 2 planes"):
        fit_carriage([p0], world.spec.nominal)
    p1 = _plane(oracle, 100.0, rng, spacing=20.0)
    with pytest.raises(ValueError, match="not among the tools"):
        fit_carriage([p0, p1], world.spec.nominal, tool="spindle")
    shifted = PlaneMaps(100.0, **{d: ErrorMap(d, m.points + [3.0, 3.0, 0.0], m.deviation, m.spread, m.count,
                                              m.rejected, m.flags, m.meta) for d, m in p1.maps.items()})
    with pytest.raises(ValueError, match="same x-y grid"):
        fit_carriage([p0, shifted], world.spec.nominal)


def test_beyond_the_fitted_travel_the_towers_follow_their_trend(three):
    """Past the carriage range fitted, each tower function goes on from its end value with the slope of its
    least-squares line over the range (a belt's scale, a rail's tilt), not the slope of its last wiggle."""
    m = three.model
    for k in range(3):
        lo, hi = m.q_range[k]
        inside = np.linspace(lo, np.nextafter(hi, lo), 400)
        f_in = m.tower_functions(k, inside)
        above = hi + np.array([5.0, 20.0, 60.0])
        below = lo - np.array([5.0, 20.0])
        f_up, f_down = m.tower_functions(k, above), m.tower_functions(k, below)
        f_hi, f_lo = m.tower_functions(k, [hi]), m.tower_functions(k, [lo])
        for name in ("axial", "radial", "tangential"):
            trend = np.polyfit(inside, f_in[name], 1)[0]
            np.testing.assert_allclose(f_up[name], f_hi[name] + trend * (above - hi), atol=1e-9)
            np.testing.assert_allclose(f_down[name], f_lo[name] + trend * (below - lo), atol=1e-9)
            # the end slope differs from the trend on these fitted functions (the test would not see a change)
            end = (m.tower_functions(k, [hi])[name] - m.tower_functions(k, [hi - 0.5])[name]) / 0.5
            assert abs(end[0] - trend) > 1e-6, (k, name)
