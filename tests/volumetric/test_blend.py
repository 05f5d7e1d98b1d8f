"""Tests of pkmcal.volumetric.blend: per-plane fits (eq. 11) blended in z, against the simulator's truth."""

import dataclasses
import json

import numpy as np
import pytest

from pkmcal.compensation import CompensationFileError
from pkmcal.fitting import make_fitter
from pkmcal.fitting.grid import predict_stacked
from pkmcal.sim import OracleCompensation, SimWorld, load_machine_spec, machine_spec_from_dict
from pkmcal.volumetric import (BlendCompensation, OutsideVolumeError, PlaneMaps, blend_weights, fit_blend,
                               load_compensation, load_volumetric)
from pkmcal.volumetric.blend import fit_plane, volume_of
from pkmcal.workflow.calibration import xyz_compensation


def smooth_spec():
    """paper_like's geometry, bumps and waves, without the terms that live on the towers: its error
    changes with height only through the geometry, smoothly."""
    d = load_machine_spec("paper_like").to_dict()
    keep = {k: d[k] for k in ("name", "workspace", "nominal", "true", "errors")}
    return machine_spec_from_dict(keep, "smooth paper_like")


@pytest.fixture(scope="module")
def smooth(make_plane):
    oracle = OracleCompensation(SimWorld(smooth_spec()))
    return oracle, {h: make_plane(oracle, h, seed=int(h) + 3) for h in (0.0, 100.0, 200.0)}


# ------------------------------------------------------------------ weights

@pytest.mark.parametrize("blend", ["linear", "cubic"])
def test_blend_weights_interpolate_the_planes_and_continue_straight(blend):
    h = np.array([0.0, 60.0, 100.0, 200.0])
    z = np.linspace(-40.0, 260.0, 301)
    w = blend_weights(h, z, blend)
    assert w.shape == (301, 4)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(blend_weights(h, h, blend), np.eye(4), atol=1e-12)
    # Straight lines are reproduced everywhere, extrapolation included.
    np.testing.assert_allclose(w @ h, z, atol=1e-9)
    np.testing.assert_allclose(w @ (3.0 - 0.01 * h), 3.0 - 0.01 * z, atol=1e-9)
    # Beyond the ends: straight lines (second differences vanish).
    for out in (z < -1.0, z > 201.0):
        np.testing.assert_allclose(np.diff(w[out], 2, axis=0), 0.0, atol=1e-12)


def test_linear_weights_use_the_neighbouring_planes_and_cubic_is_smooth():
    h = [0.0, 100.0, 200.0]
    np.testing.assert_allclose(blend_weights(h, [25.0, 150.0], "linear"), [[0.75, 0.25, 0.0], [0.0, 0.5, 0.5]])
    # A curved profile through the planes: the cubic blend has no kink at the middle plane.
    v = np.array([0.0, 1.0, 0.0])
    eps = 1e-4
    left = (blend_weights(h, [100.0], "cubic") - blend_weights(h, [100.0 - eps], "cubic")) @ v / eps
    right = (blend_weights(h, [100.0 + eps], "cubic") - blend_weights(h, [100.0], "cubic")) @ v / eps
    assert abs(left[0] - right[0]) < 1e-3
    lin_left = (blend_weights(h, [100.0], "linear") - blend_weights(h, [100.0 - eps], "linear")) @ v / eps
    assert lin_left[0] == pytest.approx(0.01)


def test_blend_weights_refuse_bad_input():
    with pytest.raises(ValueError, match="three or more heights"):
        blend_weights([0.0, 100.0], [50.0], "cubic")
    with pytest.raises(ValueError, match="unknown blend 'spline'"):
        blend_weights([0.0, 100.0], [50.0], "spline")
    with pytest.raises(ValueError, match="strictly increasing"):
        blend_weights([0.0, 0.0, 10.0], [5.0])


# ------------------------------------------------------------------ against the truth

def test_each_plane_is_its_own_single_plane_compensation(paper_planes):
    planes = list(paper_planes.values())
    for blend in ("linear", "cubic"):
        comp = fit_blend(planes, "bicubic", blend)
        for k, p in enumerate(planes):
            t = np.column_stack([np.random.default_rng(k).uniform(-85, 85, (400, 2)), np.full(400, p.height)])
            one = xyz_compensation(p.x, p.y, p.z, "bicubic")
            np.testing.assert_allclose(comp.deviation(t), one.deviation(t), rtol=0, atol=1e-8)
            np.testing.assert_allclose(comp.plane_compensation(k).deviation(t), one.deviation(t), rtol=0, atol=1e-8)


@pytest.mark.parametrize("scheme", ["poly7", "rbf"])
def test_scattered_schemes_per_plane_as_eq11_does(paper_planes, scheme):
    p = paper_planes[100.0]
    fit = fit_plane(p, scheme)
    one = xyz_compensation(p.x, p.y, p.z, scheme)
    xy = np.random.default_rng(0).uniform(-80, 80, (300, 2))
    for d in "xyz":
        np.testing.assert_allclose(fit[d].predict(xy), one.fitters[d].predict(xy), rtol=0, atol=1e-9)


def test_smooth_machine_between_and_above_the_planes(smooth, error_at):
    oracle, planes = smooth
    comp = fit_blend(list(planes.values()))
    assert comp.blend.blend == "linear" and comp.scheme == "bicubic"
    for z in (0.0, 50.0, 100.0, 150.0, 200.0):
        err = error_at(comp, oracle, z)
        # The maps' noise (2 and 1 micrometres) and the 10 mm lattice: a few micrometres at any height.
        assert err[:2].max() < 0.004 and err[2] < 0.002, (z, err)
    with pytest.raises(OutsideVolumeError, match="above the top plane"):
        comp.deviation([0.0, 0.0, 220.0])
    err = error_at(comp, oracle, 220.0, extrapolate=True)
    assert err[:2].max() < 0.005 and err[2] < 0.002, err
    # Two planes are enough for a smooth machine.
    two = fit_blend([planes[0.0], planes[200.0]])
    for z in (50.0, 100.0, 150.0):
        err = error_at(two, oracle, z)
        assert err[:2].max() < 0.005 and err[2] < 0.002, (z, err)


def test_paper_like_between_the_planes_far_better_than_one_plane(paper_oracle, paper_planes, error_at):
    planes = list(paper_planes.values())
    single = xyz_compensation(planes[0].x, planes[0].y, planes[0].z, "bicubic")
    for blend in ("linear", "cubic"):
        comp = fit_blend(planes, blend=blend)
        for z in (50.0, 150.0):
            err = error_at(comp, paper_oracle, z)
            one = error_at(single, paper_oracle, z)
            # Tower terms (a pulley's 40 mm period) are not held by planes 100 mm apart: a few
            # hundredths; one plane's correction applied there is off by tenths (the lean).
            assert err[:2].max() < 0.06 and err[2] < 0.03, (blend, z, err)
            assert err[:2].max() < 0.15 * one[:2].max(), (blend, z, err, one)
        at_plane = error_at(comp, paper_oracle, 100.0)
        assert at_plane[:2].max() < 0.004 and at_plane[2] < 0.003
        above = error_at(comp, paper_oracle, 220.0, extrapolate=True)
        assert above[:2].max() < 0.1 and above[2] < 0.05


def test_zero_noise_plane_height_is_exact_to_the_lattice(make_plane, error_at):
    oracle = OracleCompensation(SimWorld(smooth_spec()))
    planes = [make_plane(oracle, h, noise=(0.0, 0.0)) for h in (0.0, 150.0)]
    comp = fit_blend(planes)
    err = error_at(comp, oracle, 150.0)
    assert err.max() < 1e-3


# ------------------------------------------------------------------ file, directions, refusals

def test_file_round_trip_and_plane_export(paper_planes, tmp_path):
    comp = fit_blend(list(paper_planes.values()), "bicubic", "cubic", meta={"machine": "paper_like"})
    path = tmp_path / "blend.json"
    comp.save(path)
    back = load_volumetric(path)
    assert isinstance(back, BlendCompensation) and back.kind == "blend"
    assert back.heights == [0.0, 100.0, 200.0] and back.blend.blend == "cubic" and back.meta["machine"] == "paper_like"
    t = np.column_stack([np.random.default_rng(5).uniform(-80, 80, (500, 2)),
                         np.random.default_rng(6).uniform(0, 200, 500)])
    np.testing.assert_array_equal(back.command_from_physical(t), comp.command_from_physical(t))
    assert isinstance(load_compensation(path), BlendCompensation)
    mesh = comp.plane(100.0)
    t100 = t.copy()
    t100[:, 2] = 100.0
    np.testing.assert_allclose(mesh.deviation(t100), comp.deviation(t100), rtol=0, atol=5e-3)


def test_a_broken_state_names_the_field(paper_planes, tmp_path):
    comp = fit_blend(list(paper_planes.values()))
    d = comp.to_dict()
    d["state"]["fitters"][1]["y"] = {"scheme": "bicubic", "nodes": "garbage", "fitted_spacing": 10.0,
                                     "index_origin": [0, 0]}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CompensationFileError, match=r"state\.fitters\[1\]\.y"):
        load_volumetric(path)
    d = comp.to_dict()
    d["state"]["heights"] = [0.0, 100.0]
    path.write_text(json.dumps(d))
    with pytest.raises(CompensationFileError, match=r"state\.fitters"):
        load_volumetric(path)
    d = comp.to_dict()
    del d["state"]["blend"]
    path.write_text(json.dumps(d))
    with pytest.raises(CompensationFileError, match="missing field 'blend'"):
        load_volumetric(path)


def test_z_only_planes(paper_planes, paper_oracle, error_at):
    planes = [PlaneMaps(p.height, z=p.z) for p in paper_planes.values()]
    comp = fit_blend(planes)
    assert comp.blend.directions == ("z",)
    t = np.array([[10.0, -20.0, 50.0]])
    dev = comp.deviation(t)
    assert dev[0, 0] == 0.0 and dev[0, 1] == 0.0 and dev[0, 2] != 0.0


def test_refusals(paper_planes):
    p0, p100, p200 = paper_planes.values()
    with pytest.raises(ValueError, match="at least 2 planes"):
        fit_blend([p0])
    with pytest.raises(ValueError, match="three or more heights"):
        fit_blend([p0, p200], blend="cubic")
    with pytest.raises(ValueError, match="unknown blend"):
        fit_blend([p0, p200], blend="quadratic")
    with pytest.raises(ValueError, match="z = 100 mm has no x or y map"):
        fit_blend([p0, PlaneMaps(100.0, z=p100.z), p200])
    with pytest.raises(ValueError, match="hybrid3d"):
        fit_blend([p0, p200], "model")
    with pytest.raises(ValueError, match="unknown plane scheme"):
        fit_blend([p0, p200], "bicubicc")
    with pytest.raises(ValueError, match="same height"):
        fit_blend([p0, PlaneMaps(0.0, z=p0.z)])
    with pytest.raises(ValueError, match="outside the machine's z range"):
        fit_blend([p0, p200], z_range=(-5.0, 150.0))
    no_phys = PlaneMaps(100.0, x=dataclasses.replace(p100.x, physical=None), y=p100.y, z=p100.z)
    with pytest.raises(ValueError, match="no physical positions"):
        fit_blend([p0, no_phys])


def test_volume_of_the_planes(paper_planes):
    vol = volume_of(list(paper_planes.values()))
    assert vol.z_min == 0.0 and vol.z_max == 200.0
    assert vol.region.radius == pytest.approx(127.49) and vol.region.center == (0.0, 0.0)


# ------------------------------------------------------------------ evaluating planes together

@pytest.mark.parametrize("scheme", ["bicubic", "bilinear"])
def test_predict_stacked_equals_each_fitter(scheme, paper_planes):
    fitters = [fit_plane(p, scheme)[d] for p in paper_planes.values() for d in "xyz"]
    xy = np.random.default_rng(2).uniform(-150, 150, (2000, 2))
    xy[7] = np.nan
    got = predict_stacked(fitters, xy)
    want = np.column_stack([f.predict(xy) for f in fitters])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.isnan(got[7]).all() and np.isfinite(np.delete(got, 7, axis=0)).all()
    mixed = fitters[:2] + [make_fitter("cubic").fit(xy[10:60], np.arange(50.0))]
    np.testing.assert_allclose(predict_stacked(mixed, xy[:20]),
                               np.column_stack([f.predict(xy[:20]) for f in mixed]), rtol=0, atol=1e-12)


@pytest.mark.parametrize("scheme", ["bicubic", "bilinear"])
def test_linear_blend_evaluates_two_planes_as_the_weights_do(scheme, paper_planes):
    """The linear blend's compensation looks up only the two planes about each height (predict_pairs):
    the same commands as the sum over every plane with blend_weights, eq. 11's order (x-y at the target,
    z at the compensated x-y), inside, between and beyond the planes, NaN rows kept."""
    comp = fit_blend(list(paper_planes.values()), scheme, "linear")
    pb = comp.blend
    rng = np.random.default_rng(4)
    t = np.column_stack([rng.uniform(-120, 120, (3000, 2)), rng.uniform(-30, 230, 3000)])
    t[:3] = [[np.nan, 0.0, 50.0], [0.0, 0.0, np.nan], [10.0, 10.0, 100.0]]
    w = blend_weights(pb.heights, t[:, 2], "linear")
    want = t.copy()
    want[:, :2] += pb.values("xy", t[:, :2], w)
    want[:, 2] += pb.values("z", want[:, :2], w)[:, 0]
    got = pb.compensate(t)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, equal_nan=True)
    assert np.isnan(got[0]).all() and np.isnan(got[1, 2]) and np.isfinite(got[2:]).all()
