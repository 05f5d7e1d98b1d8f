"""The carriage-space fit takes each plane's set-up errors (pkmcal.volumetric.carriage, plane_errors).

Synthetic maps from the twin's exact map (as tests/volumetric/test_carriage.py) on planes at 0, 100 and
200 mm; the 100 mm plane's maps carry a known set-up error, as a plate on gauge blocks gives one: its
z map a height error and a tilt, its x-y maps a re-placement shift. The fit must find them within their
uncertainties, and the compensation at 100 mm must follow the machine, not the plate.
"""

import math

import numpy as np
import pytest

from pkmcal.errormap import ErrorMap
from pkmcal.sim.oracle import OracleCompensation
from pkmcal.sim.world import SimWorld
from pkmcal.volumetric import PlaneMaps
from pkmcal.volumetric.carriage import fit_carriage
from pkmcal.workspace import CircularGrid

NOISE = (0.003, 0.003, 0.001)           # [mm] x, y, z
OFFSET, SLOPE_X = -0.004, 0.002         # the 100 mm plate: height error [mm] (as the map sees it), tilt [deg]
SHIFT_X = 0.006                         # its re-placement shift in x [mm]


def _plane(oracle, h, rng, set_up=False):
    g = CircularGrid(127.49, 10.0, z=h)
    pts = g.points
    phys = oracle.physical_from_command(pts)
    n = len(pts)
    if set_up:
        # observed = machine + set-up error: the plate's surface is lower by the height error
        phys = phys + np.column_stack([np.full(n, SHIFT_X), np.zeros(n),
                                       OFFSET + math.tan(math.radians(SLOPE_X)) * pts[:, 0]])
    maps = {}
    for j, d in enumerate("xyz"):
        dev = pts[:, j] - phys[:, j] + rng.normal(0.0, NOISE[j], n)
        maps[d] = ErrorMap(d, pts, dev, np.zeros(n), np.ones(n, int), np.zeros(n, int), np.full(n, "", dtype=object),
                           {"grid": g.to_dict(), "source": f"synthetic {d} map at z = {h:g}"})
    return PlaneMaps(h, **maps)


@pytest.fixture(scope="module")
def fits():
    world = SimWorld("paper_like")
    oracle = OracleCompensation(world)
    rng = np.random.default_rng(5)
    planes = [_plane(oracle, h, rng, set_up=(h == 100.0)) for h in (0.0, 100.0, 200.0)]
    with_errors = fit_carriage(planes, world.spec.nominal)
    without = fit_carriage(planes, world.spec.nominal, plane_errors=False)
    return oracle, with_errors, without


def test_set_up_errors_found(fits):
    _, comp, _ = fits
    got = {(e["height"], e["term"]): e for e in comp.fit.plane_errors}
    assert {h for h, _ in got} == {100.0, 200.0}          # the lowest plane is the datum
    for term, true in (("z offset", OFFSET), ("z slope x", SLOPE_X), ("x shift", SHIFT_X), ("z slope y", 0.0)):
        e = got[(100.0, term)]
        assert e["std"] > 0 and abs(e["value"] - true) < 2.5 * e["std"], (term, e)
    # the offset is told from the towers' errors: its uncertainty is well below the prior's 0.003 mm
    assert got[(100.0, "z offset")]["std"] < 0.002


def test_compensation_follows_the_machine_not_the_plate(fits):
    oracle, comp, without = fits
    t = CircularGrid(120.0, 15.0, z=100.0, center=(5.0, 5.0)).points
    truth = oracle.deviation(t)
    err = np.abs(comp.deviation(t) - truth).mean(axis=0)
    err_without = np.abs(without.deviation(t) - truth).mean(axis=0)
    # without the set-up terms the compensation follows the plate's height error at its plane
    assert err_without[2] > 0.003
    assert err[2] < 0.5 * err_without[2] and err[2] < 0.002, (err, err_without)
    assert err[0] < 0.6 * err_without[0], (err, err_without)


def test_plane_errors_off_is_the_old_model(fits):
    _, _, without = fits
    assert without.fit.plane_errors == []


def test_bad_plane_sigma_refused():
    world = SimWorld("paper_like")
    oracle = OracleCompensation(world)
    rng = np.random.default_rng(1)
    planes = [_plane(oracle, h, rng) for h in (0.0, 200.0)]
    with pytest.raises(ValueError, match="plane_height_sigma"):
        fit_carriage(planes, world.spec.nominal, plane_height_sigma=0.0)


def test_smoothing_chosen_by_leaving_planes_out():
    """smoothing='cv': one score per candidate, the fit made with the best; refused with two planes."""
    world = SimWorld("paper_like")
    oracle = OracleCompensation(world)
    rng = np.random.default_rng(3)
    g = 20.0
    planes = []
    for h in (0.0, 100.0, 200.0):
        grid = CircularGrid(127.49, g, z=h)
        pts = grid.points
        phys = oracle.physical_from_command(pts)
        n = len(pts)
        maps = {d: ErrorMap(d, pts, pts[:, j] - phys[:, j] + rng.normal(0.0, NOISE[j], n), np.zeros(n),
                            np.ones(n, int), np.zeros(n, int), np.full(n, "", dtype=object),
                            {"grid": grid.to_dict(), "source": f"synthetic {d} map at z = {h:g}"})
                for j, d in enumerate("xyz")}
        planes.append(PlaneMaps(h, **maps))
    comp = fit_carriage(planes, world.spec.nominal, smoothing="cv", knot_spacing=60.0)
    cv = comp.fit.smoothing_cv
    assert [r["smoothing"] for r in cv] == [0.01, 0.03, 0.1, 0.3]
    assert all(len(r["per_plane"]) == 3 and r["score"] > 0 for r in cv)
    best = min(cv, key=lambda r: r["score"])["smoothing"]
    assert comp.meta["fit"]["smoothing_cv"] == cv
    again = fit_carriage(planes, world.spec.nominal, smoothing=best, knot_spacing=60.0)
    t = CircularGrid(100.0, 25.0, z=50.0).points
    np.testing.assert_allclose(comp.deviation(t), again.deviation(t), atol=1e-12)
    with pytest.raises(ValueError, match="three planes"):
        fit_carriage(planes[:2], world.spec.nominal, smoothing="cv")
    with pytest.raises(ValueError, match="'cv'"):
        fit_carriage(planes, world.spec.nominal, smoothing="auto")


def test_noise_weights_are_the_maps_noise(fits):
    """The fit weights each direction by the noise of its between-plane residual: z's is the maps' 1 um
    (not the frame's tenths of a mm that the whole residual holds before the common field is fitted);
    x-y's is their 3 um plus what the model cannot hold between the planes."""
    _, comp, _ = fits
    assert 0.0009 < comp.fit.sigma["z"] < 0.0015, comp.fit.sigma
    assert NOISE[0] < comp.fit.sigma["x"] < 0.008 and NOISE[1] < comp.fit.sigma["y"] < 0.008, comp.fit.sigma
