"""Tests of pkmcal.sim: the machine spec, the simulated world, its devices and time model."""

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pkmcal.drivers.base import IndicatorError, Rig
from pkmcal.drivers.sim import SimIndicator, SimMachine, open_sim_rig
from pkmcal.workflow.procedures import ZScanSettings, run_z_scan
from pkmcal.session import Session
from pkmcal.sim import (EnvelopeError, IndicatorSpec, MachineSpec, MachineSpecError, MotionModel,
                        OracleCompensation, SimWorld, load_machine_spec, machine_spec_from_dict,
                        preset_names)
from pkmcal.workspace import PAPER_RADIUS, CircularGrid


# -- helpers -------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string for plain text
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def to_toml(data: dict) -> str:
    """A TOML text of a MachineSpec.to_dict() layout (scalars, tables, arrays of tables)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for section, body in data.items():
        if not isinstance(body, dict):
            continue
        lines.append(f"\n[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in body.items()
                  if not (isinstance(v, list) and v and isinstance(v[0], dict))]
        for k, v in body.items():
            if isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    lines.append(f"\n[[{section}.{k}]]")
                    lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


def clean_spec(**indicator) -> MachineSpec:
    """An ideal machine (true = nominal, no errors, no backlash or noise) with a given indicator."""
    return MachineSpec(name="clean", indicator=IndicatorSpec(**{"noise": 0.0, **indicator}))


def readings(rig, points) -> list[float]:
    out = []
    for p in points:
        rig.machine.move_to(np.asarray(p) + [0.0, 0.0, 10.0])
        rig.machine.move_to(p, speed=10.0)
        rig.machine.wait_until_stopped()
        out.append(rig.indicator.read())
    return out


def best_rigid_residual(xy: np.ndarray, dxy: np.ndarray) -> np.ndarray:
    """Residual of dxy after the least-squares rigid transform (rotation + translation)
    that maps xy to xy + dxy (the alignment of the board to the machine datum)."""
    q = xy + dxy
    pc, qc = xy - xy.mean(0), q - q.mean(0)
    u, _, vt = np.linalg.svd(pc.T @ qc)
    d = np.sign(np.linalg.det(u @ vt))
    rot = (u @ np.diag([1.0, d]) @ vt).T
    return qc - pc @ rot.T


# -- the paper_like preset -----------------------------------------------------------

def test_paper_like_preset_loads():
    assert "paper_like" in preset_names()
    spec = load_machine_spec("paper_like")
    assert spec.name == "paper_like"
    assert spec.workspace_radius == PAPER_RADIUS
    assert spec.indicator.travel == 12.7 and spec.indicator.resolution == 0.001
    assert spec.true != spec.nominal
    assert len(spec.errors.bumps) > 0
    assert load_machine_spec(spec) is spec


def test_rigid_residual_helper_removes_a_rigid_motion():
    """The helper must remove a pure rotation + translation, and keep a non-rigid term."""
    xy = CircularGrid(PAPER_RADIUS, 20.0).points[:, :2]
    a = np.radians(0.3)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    rigid = xy @ rot.T + [0.4, -0.7] - xy
    np.testing.assert_allclose(best_rigid_residual(xy, rigid), 0.0, atol=1e-9)
    warp = np.column_stack([1e-4 * xy[:, 0] ** 2, np.zeros(len(xy))])
    assert np.abs(best_rigid_residual(xy, rigid + warp)).max() > 0.1


def test_paper_like_errors_match_table2_before_calibration():
    """Ground truth (OracleCompensation): the deviation before calibration on the paper's
    5 mm grid (2053 points) matches Table II: z 0.778 / 2.008 mm (relative to the centre),
    x, y about 0.65 / 2.7 mm once the board frame is aligned."""
    world = SimWorld("paper_like")
    grid = CircularGrid(PAPER_RADIUS, 5.0)
    assert grid.size == 2053
    dev = OracleCompensation(world).deviation(grid.points)
    centre = int(np.argmin(np.linalg.norm(grid.points[:, :2], axis=1)))
    dz = np.abs(dev[:, 2] - dev[centre, 2])
    assert dz.mean() == pytest.approx(0.78, rel=0.20)
    assert dz.max() == pytest.approx(2.0, rel=0.20)
    res = np.abs(best_rigid_residual(grid.points[:, :2], dev[:, :2]))
    for k in range(2):
        assert res[:, k].mean() == pytest.approx(0.65, rel=0.25)
        assert res[:, k].max() == pytest.approx(2.7, rel=0.25)


# -- MachineSpec from TOML --------------------------------------------------------------

def test_spec_dict_round_trip_gives_equal_spec_and_behaviour():
    spec = load_machine_spec("paper_like")
    data = json.loads(json.dumps(spec.to_dict()))  # plain JSON/TOML types: lists, not tuples
    again = machine_spec_from_dict(data, source="roundtrip")
    assert again == spec
    pts = CircularGrid(PAPER_RADIUS, 40.0).points
    a, b = open_sim_rig(spec, seed=3), open_sim_rig(again, seed=3)
    ra, rb = readings(a, pts), readings(b, pts)
    assert ra == rb
    assert len(set(ra)) > 1


def test_spec_toml_file_round_trip(tmp_path):
    spec = load_machine_spec("paper_like").replace(name="mine", seed=7)
    path = tmp_path / "mine.toml"
    path.write_text(to_toml(spec.to_dict()), encoding="utf-8")
    again = load_machine_spec(path)
    assert again == spec
    assert load_machine_spec(str(path)) == spec


def test_spec_file_defaults_true_to_nominal(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text('name = "m"\n[nominal]\ntower_radius = 180.0\nrod_length = 360.0\n'
                    '[true]\nendstop_offset = [0.5, 0.0, -0.5]\n', encoding="utf-8")
    spec = load_machine_spec(path)
    assert spec.true.tower_radius == 180.0 and spec.true.rod_length == (360.0,) * 3
    assert spec.true.endstop_offset == (0.5, 0.0, -0.5)
    assert spec.nominal.endstop_offset == (0.0, 0.0, 0.0)


MALFORMED = {
    "unknown field": ("[nominal]\nrod_lenght = 350.0\n", ["nominal.rod_lenght", "did you mean 'rod_length'"]),
    "unknown section": ("[nominl]\ntower_radius = 175.0\n", ["'nominl'", "did you mean 'nominal'"]),
    "unknown bump field": ("[[errors.bumps]]\ncentre = [0.0, 0.0]\nsigma = 5.0\namplitude = 0.1\n",
                           ["errors.bumps[0].centre", "did you mean 'center'"]),
    "wrong type": ('[nominal]\ntower_radius = "big"\n', ["nominal.tower_radius", "must be a positive number"]),
    "wrong type bool": ("[motion]\nspeed = true\n", ["motion.speed", "must be a positive number"]),
    "wrong type seed": ("seed = 1.5\n", ["'seed'", "whole number"]),
    "wrong length": ("[true]\ncarriage_scale = [1.0, 1.0]\n", ["true.carriage_scale", "list of 3 numbers"]),
    "section not a table": ("nominal = 5\n", ["'nominal'", "must be a table"]),
    "negative repeatability": ("[noise]\nrepeatability = -0.1\n", ["noise.repeatability", "must be a non-negative number"]),
    "negative speed": ("[motion]\nspeed = -100.0\n", ["motion.speed", "must be a positive number"]),
    "negative backlash": ("[backlash]\ncarriages = [0.01, -0.02, 0.0]\n", ["backlash.carriages", "negative"]),
    "negative rod": ("[true]\nrod_length = -350.0\n", ["true", "rod_length", "positive"]),
    "preload beyond travel": ("[indicator]\npreload = 20.0\n", ["indicator.preload", "travel"]),
    "z range": ("[workspace]\nz_min = 10.0\nz_max = 5.0\n", ["workspace.z_min", "workspace.z_max"]),
    "radius too large": ("[workspace]\nradius = 300.0\n", ["workspace.radius", "300", "does not fit"]),
    "radius too large for true rods": ("[workspace]\nradius = 150.0\n[true]\nrod_length = 300.0\n",
                                       ["workspace.radius", "true geometry", "does not fit"]),
    # impossible machines (issue 12, item 13): refused on load, naming the field
    "all towers at 90 degrees": ("[true]\ntower_angles = [90.0, 90.0, 90.0]\n",
                                 ["field 'true.tower_angles'", "towers A and B stand 0 degrees apart"]),
    "nominal towers at 90 degrees": ("[nominal]\ntower_angles = 90.0\n", ["field 'nominal.tower_angles'"]),
    "two towers together": ("[nominal]\ntower_angles = [90.0, 90.5, 330.0]\n",
                            ["field 'nominal.tower_angles'", "towers A and B stand 0.5 degrees apart"]),
    "90 degree radial tilt": ("[true]\ntower_tilt_radial = [90.0, 0.0, 0.0]\n",
                              ["field 'true.tower_tilt_radial'", "tower A is tilted 90.0 degrees", "lies flat"]),
    "90 degree tangential tilt": ("[nominal]\ntower_tilt_tangential = [0.0, -90.0, 0.0]\n",
                                  ["field 'nominal.tower_tilt_tangential'", "tower B"]),
    "tilt beyond 90": ("[true]\ntower_tilt_radial = [0.0, 0.0, 135.0]\n", ["true.tower_tilt_radial", "tower C"]),
    "tilt nearly flat": ("[true]\ntower_tilt_radial = [89.0, 0.0, 0.0]\n",
                         ["field 'true.tower_tilt_radial'", "tower A", "not longer than the distance it spans"]),
    "rods that lie flat": ("[nominal]\nrod_length = 303.0\n",
                           ["field 'nominal.rod_length'", "not longer than the distance it spans", "rises"]),
    "rods hanging straight down": ("[nominal]\ntower_radius = 5.0\n[workspace]\nradius = 2.0\n",
                                   ["field 'nominal.tower_radius'", "straight down"]),
    "true machine cannot follow": ("[true]\ntower_tilt_tangential = [0.0, 70.0, 0.0]\n",
                                   ["the true geometry cannot follow", "true.tower_tilt_tangential"]),
    "negative seed": ("seed = -1\n", ["field 'seed' must be a whole number >= 0", "got -1"]),
    "very negative seed": ("seed = -123456789012\n", ["field 'seed'", ">= 0"]),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_malformed_spec_file_names_file_and_field(tmp_path, name):
    text, needles = MALFORMED[name]
    path = tmp_path / "bad_machine.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(MachineSpecError) as info:
        load_machine_spec(path)
    msg = str(info.value)
    assert msg.startswith(str(path)), msg
    for needle in needles:
        assert needle in msg, (needle, msg)


@pytest.mark.parametrize("text, field", [
    ("[[errors.bumps]]\ncenter = [0.0, 0.0]\nsigma = 5.0\n", "errors.bumps[0].amplitude"),
    ("[[errors.waves]]\ndirection = 0.0\nwavelength = 50.0\namplitude = 0.01\n", "errors.waves[0].phase"),
])
def test_spec_missing_error_term_field_names_it(tmp_path, text, field):
    path = tmp_path / "bad_machine.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(MachineSpecError) as info:
        load_machine_spec(path)
    assert str(info.value).startswith(str(path)) and f"missing field '{field}'" in str(info.value)


def test_spec_missing_flatness_field_names_it(tmp_path):
    path = tmp_path / "bad_machine.toml"
    path.write_text("[[table.flatness]]\ncenter = [0.0, 0.0]\nsigma = 50.0\n", encoding="utf-8")
    with pytest.raises(MachineSpecError, match=r"missing field 'table\.flatness\[0\]\.amplitude'"):
        load_machine_spec(path)


def test_not_toml_names_file_and_line(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text('name = "x"\nseed = = 3\n', encoding="utf-8")
    with pytest.raises(MachineSpecError) as info:
        load_machine_spec(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "not valid TOML" in msg and "line 2" in msg


def test_binary_file_names_file(tmp_path):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(MachineSpecError, match="binary.toml"):
        load_machine_spec(path)


def test_empty_machine_file_is_refused_not_a_perfect_machine(tmp_path):
    path = tmp_path / "empty.toml"
    path.write_text("# nothing yet\n", encoding="utf-8")
    with pytest.raises(MachineSpecError, match="empty.toml: the machine file is empty; start from a preset"):
        load_machine_spec(path)


def test_folder_or_misspelt_preset_says_so(tmp_path):
    with pytest.raises(MachineSpecError, match="is a folder"):
        load_machine_spec(tmp_path)
    with pytest.raises(MachineSpecError, match="did you mean the preset 'paper_like'"):
        load_machine_spec("paper_lik")


def test_missing_file_names_it_and_the_presets(tmp_path):
    path = tmp_path / "nowhere.toml"
    with pytest.raises(MachineSpecError) as info:
        load_machine_spec(path)
    assert str(path) in str(info.value) and "not found" in str(info.value)
    assert "paper_like" in str(info.value)


# -- motion: backlash, repeatability, envelope ----------------------------------------------

def test_backlash_from_above_and_below_exact_on_an_ideal_machine():
    """Ground truth (true_tcp): with vertical towers and equal backlash b on each carriage,
    approaching from below leaves the TCP exactly b lower than approaching from above."""
    b = 0.03
    world = SimWorld(MachineSpec(backlash=(b, b, b)))
    p = np.array([30.0, -20.0, 5.0])
    world.move(p + [0.0, 0.0, 10.0]); world.move(p)
    from_above = world.true_tcp()
    world.move(p - [0.0, 0.0, 3.0]); world.move(p)
    from_below = world.true_tcp()
    np.testing.assert_allclose(from_above - from_below, [0.0, 0.0, b], atol=1e-9)
    np.testing.assert_allclose(from_above, p + [0.0, 0.0, b / 2], atol=1e-9)


def test_backlash_from_above_and_below_paper_like():
    """Ground truth (true_tcp): on paper_like (noise off) the z difference between the two
    approaches is about the carriage backlash (their mean at the centre)."""
    spec = load_machine_spec("paper_like").replace(repeatability=0.0)
    world = SimWorld(spec)
    p = np.array([0.0, 0.0, 5.0])
    world.move(p + [0.0, 0.0, 10.0]); world.move(p)
    from_above = world.true_tcp()
    world.move(p - [0.0, 0.0, 10.0]); world.move(p)
    from_below = world.true_tcp()
    assert from_above[2] - from_below[2] == pytest.approx(np.mean(spec.backlash), rel=0.15)
    # without backlash the two approaches land on the same spot
    world0 = SimWorld(spec.replace(backlash=(0.0, 0.0, 0.0)))
    world0.move(p + [0.0, 0.0, 10.0]); world0.move(p)
    a = world0.true_tcp()
    world0.move(p - [0.0, 0.0, 10.0]); world0.move(p)
    np.testing.assert_allclose(world0.true_tcp(), a, atol=1e-12)


def test_repeatability_noise_is_seeded():
    spec = load_machine_spec("paper_like")
    spec = spec.replace(indicator=dataclasses.replace(spec.indicator, noise=0.0))  # machine noise only
    pts = CircularGrid(PAPER_RADIUS, 40.0).points
    a = readings(open_sim_rig(spec, seed=1), pts)
    b = readings(open_sim_rig(spec, seed=1), pts)
    c = readings(open_sim_rig(spec, seed=2), pts)
    assert a == b
    assert a != c
    # and it is the noise that differs: with repeatability 0 the seed does not matter
    quiet = spec.replace(repeatability=0.0)
    assert readings(open_sim_rig(quiet, seed=1), pts) == readings(open_sim_rig(quiet, seed=2), pts)


def test_world_rng_is_used():
    spec = load_machine_spec("paper_like")
    spec = spec.replace(indicator=dataclasses.replace(spec.indicator, noise=0.0))
    pts = CircularGrid(PAPER_RADIUS, 40.0).points
    w1, w2 = SimWorld(spec, rng=np.random.default_rng(5)), SimWorld(spec, rng=np.random.default_rng(5))
    r1 = readings(Rig(SimMachine(w1), SimIndicator(w1)), pts)
    r2 = readings(Rig(SimMachine(w2), SimIndicator(w2)), pts)
    assert r1 == r2


@pytest.mark.parametrize("target, match", [
    ([0.0, 0.0, 400.0], "z outside the machine's range"),
    ([0.0, 0.0, -6.0], "z outside the machine's range"),
    ([400.0, 0.0, 0.0], "outside the reachable workspace"),
    ([np.nan, 0.0, 0.0], "not a finite position"),
])
def test_envelope_error_and_nothing_moves(target, match):
    rig = open_sim_rig("paper_like")
    rig.machine.move_to([10.0, 20.0, 5.0])
    t = rig.clock.now()
    with pytest.raises(EnvelopeError, match=match):
        rig.machine.move_to(target)
    np.testing.assert_array_equal(rig.machine.position, [10.0, 20.0, 5.0])
    assert rig.clock.now() == t


def test_envelope_error_message_has_the_coordinates():
    world = SimWorld("paper_like")
    with pytest.raises(EnvelopeError, match=r"\(0\.000, 0\.000, 400\.000\)"):
        world.move([0.0, 0.0, 400.0])
    assert issubclass(EnvelopeError, ValueError)


# -- the indicator ------------------------------------------------------------------------------

def test_indicator_reading_hand_computed_and_quantised():
    """Ideal machine, noiseless indicator with 5 mm preload: the TCP 0.12345 mm below the
    table plane pushes the spindle in 5.12345 mm, read as 5.123 (0.001 mm steps)."""
    rig = open_sim_rig(clean_spec(preload=5.0))
    for z, expected in [(-0.12345, 5.123), (0.0, 5.0), (1.2346, 3.765), (-3.0, 8.0)]:
        rig.machine.move_to([0.0, 0.0, z])
        assert rig.indicator.read() == pytest.approx(expected, abs=1e-9)


def test_indicator_readings_are_quantised_with_noise():
    rig = open_sim_rig("paper_like", seed=4)
    values = readings(rig, CircularGrid(PAPER_RADIUS, 30.0).points)
    steps = np.asarray(values) / 0.001
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    assert len(set(values)) > 5


def test_indicator_clamps_to_its_travel():
    rig = open_sim_rig(clean_spec(preload=10.0, noise=0.002))
    rig.machine.move_to([0.0, 0.0, -4.0])       # would be 14 mm in: bottomed out at 12.7
    assert rig.indicator.read() == pytest.approx(12.7, abs=1e-9)
    rig.machine.move_to([0.0, 0.0, 20.0])       # 10 mm clear of the table: spindle free
    assert rig.indicator.read() == 0.0
    rig.machine.move_to([0.0, 0.0, 0.0])
    assert 9.9 < rig.indicator.read() < 10.1


def test_indicator_read_takes_time_and_fails_on_request():
    rig = open_sim_rig("paper_like")
    t = rig.clock.now()
    rig.indicator.read()
    assert rig.clock.now() == pytest.approx(t + 0.1)
    rig.indicator.fail_next = 1
    with pytest.raises(IndicatorError):
        rig.indicator.read()
    rig.indicator.read()  # works again


# -- time model -------------------------------------------------------------------------------

def test_move_time_trapezoid_and_triangle():
    m = MotionModel(speed=100.0, acceleration=1000.0)
    # short: never reaches the speed, t = 2 sqrt(d / a)
    assert m.move_time(1.0) == pytest.approx(2.0 * np.sqrt(1.0 / 1000.0), rel=1e-12)
    assert m.move_time(5.0) == pytest.approx(0.1414213562373095, rel=1e-12)
    # long: t = d / v + v / a
    assert m.move_time(100.0) == pytest.approx(1.1, rel=1e-12)
    assert m.move_time(250.0) == pytest.approx(2.6, rel=1e-12)
    # the two profiles meet at d = v^2 / a = 10 mm
    assert m.move_time(10.0) == pytest.approx(0.2, rel=1e-12)
    assert m.move_time(10.0 - 1e-9) == pytest.approx(0.2, rel=1e-6)
    # feed speed: 10 mm at 10 mm/s
    assert m.move_time(10.0, speed=10.0) == pytest.approx(1.01, rel=1e-12)
    assert m.move_time(0.0) == 0.0


def test_sim_move_advances_the_clock_by_the_time_model():
    rig = open_sim_rig("paper_like")
    rig.machine.move_to([0.0, 0.0, 50.0])
    t0 = rig.clock.now()
    rig.machine.move_to([0.0, 0.0, 150.0])
    assert rig.clock.now() - t0 == pytest.approx(1.1, rel=1e-12)
    t0 = rig.clock.now()
    rig.machine.wait_until_stopped()
    assert rig.clock.now() - t0 == pytest.approx(0.3, rel=1e-12)


def test_z_scan_time_per_cycle_matches_the_paper(tmp_path):
    """One cycle of the paper's 2053-point z scan takes about the paper's 61 min (Table I)."""
    rig = open_sim_rig("paper_like")
    grid = CircularGrid(PAPER_RADIUS, 5.0)
    run_z_scan(rig, tmp_path / "z", grid, cycles=1, directions="forward",
               settings=ZScanSettings(datum_touches=1), progress=False)
    minutes = Session.load(tmp_path / "z").metadata["info"]["measurement_time_s"] / 60.0
    assert minutes == pytest.approx(61.0, rel=0.20)


# -- impossible machines: refused on load, or they move over their whole base (issue 12, item 13) --------

_ANGLE = st.floats(-400.0, 400.0, allow_nan=False)
_TILT = st.floats(-100.0, 100.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(angles=st.lists(_ANGLE, min_size=3, max_size=3), tilt_r=st.lists(_TILT, min_size=3, max_size=3),
       tilt_t=st.sampled_from([[0.0, 0.0, 0.0], [0.5, -0.5, 0.2], [0.0, 70.0, 0.0]]),
       tower_radius=st.floats(5.0, 400.0), rod=st.floats(50.0, 600.0), radius=st.floats(10.0, 200.0),
       which=st.sampled_from(["nominal", "true", "both"]))
def test_a_machine_is_refused_naming_a_field_or_moves_over_its_whole_base(angles, tilt_r, tilt_t, tower_radius,
                                                                          rod, radius, which):
    geometry = {"tower_angles": angles, "tower_tilt_radial": tilt_r, "tower_tilt_tangential": tilt_t,
                "tower_radius": tower_radius, "rod_length": rod}
    data = {"workspace": {"radius": radius}}
    for label in (["nominal", "true"] if which == "both" else [which]):
        data[label] = dict(geometry)
    try:
        spec = machine_spec_from_dict(data, source="m.toml")
    except MachineSpecError as exc:
        msg = str(exc)
        assert msg.startswith("m.toml: ") and ("field '" in msg or "fields '" in msg or "[true]" in msg), msg
        return
    world = SimWorld(spec)
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    base = np.vstack([[0.0, 0.0, 0.0], np.column_stack([radius * np.cos(a), radius * np.sin(a), np.zeros(24)])])
    for p in base:
        world.move(p)
        assert np.isfinite(world.true_tcp()).all()
    back = spec.nominal.position_from_carriages(spec.nominal.carriages_from_position(base))
    np.testing.assert_allclose(back, base, atol=1e-6)
