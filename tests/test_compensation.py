"""Tests of pkmcal.compensation: eq. 11 composition, region checks, the JSON file."""

import json
import os

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pkmcal.compensation import (Compensation, CompensationFileError, OutsideRegionError, Region)
from pkmcal.fitting import BicubicGridFitter, BilinearGridFitter, PolynomialFitter


def circular_lattice(radius, spacing):
    n = int(np.floor(radius / spacing + 1e-9))
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1))
    i, j = i.ravel(), j.ravel()
    keep = (i * i + j * j) * spacing ** 2 <= radius ** 2 * (1 + 1e-12)
    return np.column_stack([i[keep], j[keep]]) * spacing


REGION = Region(center=(0.0, 0.0), radius=100.0)
GRID = circular_lattice(100.0, 5.0)


def fitted(fn, fitter=None):
    """A fitter fitted to fn(points) [mm] on GRID."""
    return (fitter or PolynomialFitter(degree=1)).fit(GRID, fn(GRID))


def targets_in_region(n, seed=0, z=(-5.0, 5.0)):
    rng = np.random.default_rng(seed)
    r = 99.0 * np.sqrt(rng.uniform(size=n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(*z, n)])


def sample_compensation(meta=None):
    return Compensation(
        x=fitted(lambda p: 0.05 + 1e-4 * p[:, 1], PolynomialFitter()),
        y=fitted(lambda p: -0.02 + 2e-4 * p[:, 0] - 1e-6 * p[:, 0] * p[:, 1], BilinearGridFitter()),
        z=fitted(lambda p: 0.3 * np.exp(-(p[:, 0] ** 2 + p[:, 1] ** 2) / 5000.0), BicubicGridFitter()),
        region=REGION, meta={"machine": "test delta", "cycles": 6} if meta is None else meta)


# -- Region ------------------------------------------------------------------

def test_region_contains_and_tolerance():
    r = Region((10.0, -5.0), 20.0)
    pts = np.array([[10.0, -5.0], [30.0, -5.0], [30.0 + 1e-10, -5.0], [30.001, -5.0], [np.nan, 0.0]])
    np.testing.assert_array_equal(r.contains(pts), [True, True, True, False, False])
    assert r.contains(pts, tol=0.01)[3]
    assert r.contains([10.0, 14.0]).shape == ()
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        r.contains(np.zeros((3, 3)))


@pytest.mark.parametrize("kw", [{"center": (0.0, 0.0), "radius": 0.0}, {"center": (0.0, 0.0), "radius": -1.0},
                                {"center": (0.0,), "radius": 1.0}, {"center": (np.nan, 0.0), "radius": 1.0}])
def test_region_validation(kw):
    with pytest.raises(ValueError):
        Region(**kw)


def test_region_is_frozen_and_normalised():
    r = Region([1, 2], 3)
    assert r.center == (1.0, 2.0) and isinstance(r.center, tuple)
    with pytest.raises(AttributeError):
        r.radius = 5.0


# -- composition ---------------------------------------------------------------

def test_identity_without_fitters():
    c = Compensation.identity(REGION)
    assert c.fitters == {"x": None, "y": None, "z": None}
    t = targets_in_region(50)
    np.testing.assert_array_equal(c.command_from_physical(t), t)
    np.testing.assert_array_equal(c.deviation(t), np.zeros_like(t))
    single = c.command_from_physical([1.0, 2.0, 3.0])
    assert single.shape == (3,) and single.tolist() == [1.0, 2.0, 3.0]


def test_eq11_z_is_evaluated_at_compensated_xy():
    # Δx = 0.5 mm, Δy = 0.01 x, Δz = 0.02 x + 0.03 y: by hand for target (10, 20, 1):
    # x_c = 10.5, y_c = 20 + 0.1 = 20.1, z_c = 1 + 0.02*10.5 + 0.03*20.1 = 1.813.
    c = Compensation(x=fitted(lambda p: np.full(len(p), 0.5)),
                     y=fitted(lambda p: 0.01 * p[:, 0]),
                     z=fitted(lambda p: 0.02 * p[:, 0] + 0.03 * p[:, 1]),
                     region=REGION)
    np.testing.assert_allclose(c.command_from_physical([10.0, 20.0, 1.0]), [10.5, 20.1, 1.813], atol=1e-12)
    # Had z been evaluated at the target's x-y it would be 1 + 0.2 + 0.6 = 1.8.
    t = targets_in_region(200, seed=4)
    cmd = c.command_from_physical(t)
    xc = t[:, 0] + 0.5
    yc = t[:, 1] + 0.01 * t[:, 0]
    np.testing.assert_allclose(cmd, np.column_stack([xc, yc, t[:, 2] + 0.02 * xc + 0.03 * yc]), atol=1e-12)
    np.testing.assert_allclose(c.deviation(t), cmd - t, atol=1e-12)


def test_missing_directions_are_identity():
    c = Compensation(z=fitted(lambda p: 0.1 + 0.001 * p[:, 0]), region=REGION)
    t = targets_in_region(20)
    cmd = c.command_from_physical(t)
    np.testing.assert_array_equal(cmd[:, :2], t[:, :2])
    np.testing.assert_allclose(cmd[:, 2], t[:, 2] + 0.1 + 0.001 * t[:, 0], atol=1e-12)
    c = Compensation(x=fitted(lambda p: np.full(len(p), 1.0)), region=REGION)
    np.testing.assert_allclose(c.deviation(t), np.tile([1.0, 0.0, 0.0], (20, 1)), atol=1e-12)


def test_composition_with_grid_fitters():
    zfn = lambda p: 0.01 * p[:, 0] - 0.02 * p[:, 1] + 1e-4 * p[:, 0] * p[:, 1]  # noqa: E731
    c = Compensation(x=fitted(lambda p: 0.2 + 0.001 * p[:, 1], BilinearGridFitter()),
                     z=fitted(zfn, BilinearGridFitter()), region=REGION)
    t = targets_in_region(300, seed=7)
    cmd = c.command_from_physical(t)
    xc = t[:, 0] + 0.2 + 0.001 * t[:, 1]
    expect_z = t[:, 2] + zfn(np.column_stack([xc, t[:, 1]]))
    np.testing.assert_allclose(cmd[:, 2], expect_z, atol=1e-12)


def test_shape_and_value_validation():
    c = sample_compensation()
    with pytest.raises(ValueError, match=r"shape \(N, 3\) or \(3,\).*\(4, 2\)"):
        c.command_from_physical(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="non-finite.*#1"):
        c.command_from_physical([[0, 0, 0], [np.nan, 0, 0]])
    assert c.command_from_physical(np.empty((0, 3))).shape == (0, 3)
    with pytest.raises(TypeError, match="Region"):
        Compensation(region=(0, 0, 100))
    with pytest.raises(TypeError, match="Fitter"):
        Compensation(x=lambda p: p, region=REGION)
    with pytest.raises(ValueError, match="not fitted"):
        Compensation(z=PolynomialFitter(), region=REGION)


# -- region checks ---------------------------------------------------------------

def test_outside_region_error_and_extrapolate():
    c = sample_compensation()
    t = np.array([[0.0, 0.0, 0.0], [50.0, 50.0, 1.0], [99.0, 30.0, 2.0], [-120.0, 0.0, 0.0]])
    with pytest.raises(OutsideRegionError) as exc:
        c.command_from_physical(t)
    err = exc.value
    assert isinstance(err, ValueError)
    np.testing.assert_array_equal(err.indices, [2, 3])
    msg = str(err)
    assert "#2 (x=99, y=30, z=2)" in msg and "#3 (x=-120, y=0, z=0)" in msg
    assert "radius 100 mm" in msg and "pass extrapolate=True to allow it" in msg
    with pytest.raises(OutsideRegionError):
        c.deviation(t)
    out = c.command_from_physical(t, extrapolate=True)
    assert out.shape == t.shape and np.isfinite(out).all()
    np.testing.assert_array_equal(c.deviation(t, extrapolate=True), out - t)
    # A single target also reports index 0.
    with pytest.raises(OutsideRegionError, match="#0"):
        c.command_from_physical([200.0, 0.0, 0.0])


def test_outside_region_message_names_at_most_five():
    c = Compensation.identity(REGION)
    t = np.column_stack([np.arange(200.0, 212.0), np.zeros(12), np.zeros(12)])
    with pytest.raises(OutsideRegionError) as exc:
        c.command_from_physical(t)
    assert len(exc.value.indices) == 12
    msg = str(exc.value)
    assert "#4 " in msg and "#5 " not in msg and "and 7 more" in msg


# -- persistence ----------------------------------------------------------------

def test_save_load_round_trip(tmp_path):
    c = sample_compensation()
    p = tmp_path / "comp.json"
    c.save(p)
    d = json.loads(p.read_text())
    assert d["format"] == "pkmcal-compensation" and d["version"] == 1
    assert set(d["fitters"]) == {"x", "y", "z"}
    assert d["region"] == {"center": [0.0, 0.0], "radius": 100.0}
    assert [d["fitters"][k]["scheme"] for k in "xyz"] == ["cubic", "bilinear", "bicubic"]
    c2 = Compensation.load(p)
    assert c2.region == c.region and c2.meta == c.meta
    t = np.vstack([targets_in_region(2000, seed=1), [[150.0, -150.0, 0.0]]])
    np.testing.assert_array_equal(c2.command_from_physical(t, extrapolate=True),
                                  c.command_from_physical(t, extrapolate=True))
    assert [type(f) for f in c2.fitters.values()] == [type(f) for f in c.fitters.values()]
    assert os.listdir(tmp_path) == ["comp.json"]


def test_save_load_identity_and_str_path(tmp_path):
    p = str(tmp_path / "id.json")
    Compensation.identity(Region((5.0, 5.0), 50.0)).save(p)
    c = Compensation.load(p)
    assert c.fitters == {"x": None, "y": None, "z": None} and c.region.center == (5.0, 5.0)


def test_save_overwrites(tmp_path):
    p = tmp_path / "comp.json"
    sample_compensation(meta={"v": 1}).save(p)
    sample_compensation(meta={"v": 2}).save(p)
    assert Compensation.load(p).meta == {"v": 2}


@pytest.mark.parametrize("meta,exc", [({"bad": object()}, TypeError), ({"bad": float("nan")}, ValueError)])
def test_failed_save_leaves_previous_file_intact(tmp_path, meta, exc):
    p = tmp_path / "comp.json"
    sample_compensation().save(p)
    before = p.read_bytes()
    with pytest.raises(exc, match="file was not changed"):
        sample_compensation(meta=meta).save(p)
    assert p.read_bytes() == before
    assert os.listdir(tmp_path) == ["comp.json"]


def test_failure_during_replace_leaves_previous_file_and_no_temp(tmp_path, monkeypatch):
    p = tmp_path / "comp.json"
    Compensation.identity(REGION).save(p)
    before = p.read_bytes()

    def boom(src, dst):
        raise OSError("disk on fire")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk on fire"):
        sample_compensation().save(p)
    assert p.read_bytes() == before
    assert os.listdir(tmp_path) == ["comp.json"]


def write_json(path, d):
    path.write_text(json.dumps(d))
    return path


def test_load_corrupt_file_names_file_line_and_column(tmp_path):
    p = tmp_path / "comp.json"
    sample_compensation().save(p)
    text = p.read_text()
    p.write_text(text[: len(text) // 2])
    with pytest.raises(CompensationFileError) as exc:
        Compensation.load(p)
    msg = str(exc.value)
    assert str(p) in msg and "not valid JSON" in msg and "line" in msg and "column" in msg
    assert isinstance(exc.value, ValueError)
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(CompensationFileError, match="comp.json"):
        Compensation.load(p)


def test_load_missing_file():
    with pytest.raises(FileNotFoundError):
        Compensation.load("/nonexistent/dir/comp.json")


@pytest.mark.parametrize("field", ["format", "version", "region", "fitters"])
def test_load_missing_field(tmp_path, field):
    d = sample_compensation().to_dict()
    del d[field]
    p = write_json(tmp_path / "c.json", d)
    with pytest.raises(CompensationFileError, match=f"c.json, field '{field}': missing field '{field}'") as exc:
        Compensation.load(p)
    assert exc.value.field == field and exc.value.path == str(p)


def test_load_missing_nested_fields(tmp_path):
    d = sample_compensation().to_dict()
    del d["region"]["radius"]
    with pytest.raises(CompensationFileError, match="field 'region.radius'"):
        Compensation.load(write_json(tmp_path / "c.json", d))
    d = sample_compensation().to_dict()
    del d["fitters"]["x"]["coefficients"][0]
    with pytest.raises(CompensationFileError, match="field 'fitters.x'.*10 coefficients"):
        Compensation.load(write_json(tmp_path / "c.json", d))
    d = sample_compensation().to_dict()
    del d["fitters"]["z"]["index_origin"]
    with pytest.raises(CompensationFileError, match="field 'fitters.z'.*missing field 'index_origin'"):
        Compensation.load(write_json(tmp_path / "c.json", d))


def test_load_unknown_scheme(tmp_path):
    d = sample_compensation().to_dict()
    d["fitters"]["z"]["scheme"] = "nurbs"
    with pytest.raises(CompensationFileError, match="field 'fitters.z'.*unknown fitting scheme 'nurbs'"):
        Compensation.load(write_json(tmp_path / "c.json", d))


def test_load_wrong_version_or_format(tmp_path):
    d = sample_compensation().to_dict()
    d["version"] = 99
    with pytest.raises(CompensationFileError, match="field 'version'.*unsupported format version 99"):
        Compensation.load(write_json(tmp_path / "c.json", d))
    d["version"] = 1
    d["format"] = "something-else"
    with pytest.raises(CompensationFileError, match="field 'format'.*not a pkmcal compensation file"):
        Compensation.load(write_json(tmp_path / "c.json", d))


def test_load_says_what_another_kind_of_file_is(tmp_path):
    # The kind of file is told before any field it lacks: a volumetric file, a backlash file or a
    # newer version is named as such, not as a damaged compensation missing its 'region'.
    vol = {"format": "pkmcal-compensation", "version": 2, "kind": "carriage", "volume": {}, "planes": [],
           "state": {}}
    with pytest.raises(CompensationFileError, match="field 'version'.*version 2 \\(volumetric\\).*--height"):
        Compensation.load(write_json(tmp_path / "v2.json", vol))
    backlash = {"format": "pkmcal-backlash", "version": 1, "towers": ["A", "B", "C"]}
    with pytest.raises(CompensationFileError, match="field 'format'.*backlash file.*--backlash"):
        Compensation.load(write_json(tmp_path / "b.json", backlash))
    newer = {"format": "pkmcal-compensation", "version": 3}
    with pytest.raises(CompensationFileError, match="field 'version'.*unsupported format version 3.*newer"):
        Compensation.load(write_json(tmp_path / "n.json", newer))
    for p in ("v2.json", "b.json", "n.json"):
        assert (tmp_path / p).is_file()       # nothing touched on the way
    with pytest.raises(CompensationFileError, match="top level must be a JSON object"):
        Compensation.load(write_json(tmp_path / "c.json", [1, 2, 3]))


def test_load_unknown_direction_and_unfitted(tmp_path):
    d = sample_compensation().to_dict()
    d["fitters"]["w"] = None
    with pytest.raises(CompensationFileError, match="unknown direction"):
        Compensation.load(write_json(tmp_path / "c.json", d))
    d = Compensation.identity(REGION).to_dict()
    d["fitters"]["z"] = PolynomialFitter().to_dict()
    with pytest.raises(CompensationFileError, match="fitters.z.*no fitted state"):
        Compensation.load(write_json(tmp_path / "c.json", d))


# -- properties ------------------------------------------------------------------

finite = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=30, deadline=None)
@given(finite, finite, finite, st.floats(-99.0, 99.0), st.floats(-70.0, 70.0), finite)
def test_property_constant_deviations(dx, dy, dz, x, y, z):
    c = Compensation(x=fitted(lambda p: np.full(len(p), dx)), y=fitted(lambda p: np.full(len(p), dy)),
                     z=fitted(lambda p: np.full(len(p), dz)), region=REGION)
    t = np.array([x, y, z])
    if REGION.contains(t[:2]):
        np.testing.assert_allclose(c.deviation(t), [dx, dy, dz], atol=1e-9)
    else:
        with pytest.raises(OutsideRegionError):
            c.deviation(t)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10 ** 6, 10 ** 6) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=10),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=5), children, max_size=4),
    max_leaves=10)


@settings(max_examples=30, deadline=None)
@given(st.dictionaries(st.text(max_size=8), json_values, max_size=5))
def test_property_meta_survives_save_load(tmp_path_factory, meta):
    p = tmp_path_factory.mktemp("meta") / "c.json"
    Compensation(region=REGION, meta=meta).save(p)
    assert Compensation.load(p).meta == meta


def test_load_empty_file_says_it_is_empty(tmp_path):
    path = tmp_path / "empty.json"
    path.write_text("  \n", encoding="utf-8")
    with pytest.raises(CompensationFileError, match="empty.json: the file is empty"):
        Compensation.load(path)


DATA = os.path.join(os.path.dirname(__file__), os.pardir, "data")


@pytest.mark.parametrize("name, words", [
    ("camera_intrinsics.json", "the camera's calibration"),
    (os.path.join("sample_z_session", "metadata.json"), "a measurement session's metadata.json"),
])
def test_another_pkmcal_file_given_as_a_compensation_is_named_for_what_it_is(name, words):
    path = os.path.join(DATA, name)
    with pytest.raises(CompensationFileError, match="field 'format'") as exc:
        Compensation.load(path)
    assert words in str(exc.value) and "missing field" not in str(exc.value)
