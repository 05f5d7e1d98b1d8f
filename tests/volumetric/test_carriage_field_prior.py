"""The carriage scheme's prior on the common z field (``fit_carriage(field_sigma_z=...)``).

paper_like's tower B has a rail wave of 100.2 mm: with planes 100 mm apart it is (nearly) the same on
every plane at a grid point, so a free common field takes it and is wrong half-way between the planes.
With the field's prior size estimated from the data ("ml") the towers keep part of it.
"""

import dataclasses

import numpy as np
import pytest

from pkmcal.sim import OracleCompensation, SimWorld
from pkmcal.sim.towers import RodPairs, TowerTerms
from pkmcal.studies.volumetric import fit_volumetric
from pkmcal.volumetric import PlaneMaps, load_volumetric
from pkmcal.volumetric.carriage import fit_carriage

HEIGHTS = (0.0, 50.0, 100.0, 150.0, 200.0)


@pytest.fixture(scope="module")
def planes(paper_planes):
    return [paper_planes[h] for h in (0.0, 100.0, 200.0)]


@pytest.fixture(scope="module")
def free(planes, paper_oracle):
    return fit_carriage(planes, paper_oracle.world.spec.nominal)


@pytest.fixture(scope="module")
def ml(planes, paper_oracle):
    return fit_carriage(planes, paper_oracle.world.spec.nominal, field_sigma_z="ml")


def _errors(comp, oracle, error_at):
    return np.array([error_at(comp, oracle, h) for h in HEIGHTS])


def test_ml_prior_holds_the_aliased_wave_between_the_planes(free, ml, paper_oracle, error_at):
    e_free = _errors(free, paper_oracle, error_at)
    e_ml = _errors(ml, paper_oracle, error_at)
    # z half-way between the planes (50, 150 mm): the free field's error about halved
    for i in (1, 3):
        assert e_ml[i, 2] < 0.7 * e_free[i, 2], (HEIGHTS[i], e_ml[i], e_free[i])
        assert e_ml[i, 2] < 0.005, e_ml[i]
    # at the planes z stays at the noise; x and y no worse than 1.5x the free field's plus 1 um
    assert (e_ml[[0, 2, 4], 2] < 0.0025).all(), e_ml
    assert (e_ml[:, :2] < 1.5 * e_free[:, :2] + 0.001).all(), (e_ml, e_free)
    assert ml.fit.field_prior_z == "ml" and free.fit.field_prior_z == "free"
    assert free.fit.field_sigma_z is None
    # paper_like's z frame terms (bumps and waves of 0.0015-0.003 mm) and what the towers leave
    assert 0.0005 < ml.fit.field_sigma_z < 0.006, ml.fit.field_sigma_z


def test_a_loose_prior_gives_the_free_field(free, planes, paper_oracle, error_at):
    """The joint solve with a prior of 1 mm is the alternation's free field to a few micrometres."""
    loose = fit_carriage(planes, paper_oracle.world.spec.nominal, field_sigma_z=1.0)
    assert loose.fit.field_prior_z == "given" and loose.fit.field_sigma_z == 1.0
    d = np.abs(_errors(loose, paper_oracle, error_at) - _errors(free, paper_oracle, error_at))
    assert d.max() < 0.0015, d


def _with_field(plane: PlaneMaps, amplitude: float) -> PlaneMaps:
    """The plane with a z field common to all heights added: amplitude * sin(x / 30) cos(y / 40) [mm]."""
    z = plane.z
    pts = np.asarray(z.points)
    f = amplitude * np.sin(pts[:, 0] / 30.0) * np.cos(pts[:, 1] / 40.0)
    return PlaneMaps(plane.height, x=plane.x, y=plane.y, z=dataclasses.replace(z, deviation=np.asarray(z.deviation) - f),
                     setup=plane.setup)


def test_ml_prior_size_follows_the_field(make_plane, error_at):
    """On a machine without tower terms, a common z field of known size: the estimated prior is that size,
    and the compensation holds the field at every height as the free one does."""
    spec = SimWorld("paper_like").spec
    spec = spec.replace(towers=TowerTerms(), rods=RodPairs())
    oracle = OracleCompensation(SimWorld(spec))
    amp = 0.04
    base = [make_plane(oracle, h, seed=int(h) + 5) for h in (0.0, 100.0, 200.0)]
    planes = [_with_field(p, amp) for p in base]
    fit = fit_carriage(planes, spec.nominal, field_sigma_z="ml")
    free = fit_carriage(planes, spec.nominal)
    pts = np.asarray(planes[0].z.points)
    rms = float(np.sqrt(np.mean((amp * np.sin(pts[:, 0] / 30.0) * np.cos(pts[:, 1] / 40.0)) ** 2)))
    assert 0.6 * rms < fit.fit.field_sigma_z < 1.5 * rms, (fit.fit.field_sigma_z, rms)
    # the added field is physical: the maps say the tool is higher by f, so the command that reaches a target
    # is the oracle's less f in z; both fits hold it to a few micrometres at and between the planes
    for h in HEIGHTS:
        t = np.array([[30.0 * np.pi / 2, 0.0, h], [-20.0, 35.0, h], [60.0, -70.0, h]])
        f = amp * np.sin(t[:, 0] / 30.0) * np.cos(t[:, 1] / 40.0)
        want = oracle.deviation(t)[:, 2] - f
        for comp in (fit, free):
            got = comp.deviation(t)[:, 2]
            assert np.abs(got - want).max() < 0.006, (h, comp.fit.field_prior_z, got - want)


@pytest.mark.parametrize("value, words", [(-0.01, "field_sigma_z"), (0.0, "field_sigma_z"),
                                          (float("nan"), "field_sigma_z"), ("mle", "field_sigma_z='mle'")])
def test_bad_prior_is_refused_naming_it(planes, paper_oracle, value, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(")):
        fit_carriage(planes, paper_oracle.world.spec.nominal, field_sigma_z=value)


def test_carriage_ml_scheme(planes, paper_oracle, tmp_path):
    nominal = paper_oracle.world.spec.nominal
    got = fit_volumetric(planes, nominal, schemes=("carriage-ml",), single_plane=False)
    comp = got["carriage-ml"]
    assert comp.fit.field_prior_z == "ml"
    # two planes: skipped, as carriage-cv is (the pulley harmonics both planes see alike are the field's)
    assert fit_volumetric([planes[0], planes[2]], nominal, schemes=("carriage-ml",), single_plane=False) == {}
    # the file keeps the fit's prior and gives the same commands
    path = tmp_path / "ml.json"
    comp.save(path)
    back = load_volumetric(path)
    assert back.meta["fit"]["field_prior_z"] == "ml"
    assert back.meta["fit"]["field_sigma_z"] == pytest.approx(comp.fit.field_sigma_z)
    t = np.array([[10.0, -20.0, 50.0], [-60.0, 40.0, 150.0]])
    np.testing.assert_array_equal(back.command_from_physical(t), comp.command_from_physical(t))
