"""Ground-truth verification (pkmcal.studies.truth), learning curves and studies (pkmcal.studies.study)."""

import re
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import pandas as pd
import pytest

from pkmcal.compensation import Compensation, Region
from pkmcal.drivers import open_sim_rig
from pkmcal.workflow.procedures import run_xy_scan
from pkmcal.sim import load_machine_spec
from pkmcal.studies.truth import direct_xy_maps, oracle_compensations, true_verification
from pkmcal.studies.study import (RESULT_COLUMNS, StudyError, calibrate_and_verify, learning_curve, load_results,
                                  load_study, run_study, session_needed, study_from_dict)
from pkmcal.workspace import CircularGrid

TINY = """
name = "tiny"
description = "a small delta for fast tests"
seed = 5
[workspace]
radius = 80.0
[nominal]
tower_radius = 175.0
rod_length = 350.0
[true]
tower_radius = 175.8
rod_length = [349.5, 350.3, 350.1]
endstop_offset = [0.6, -0.3, 0.1]
[backlash]
carriages = [0.01, 0.02, 0.01]
[noise]
repeatability = 0.002
[indicator]
preload = 6.0
[[errors.bumps]]
center = [30.0, -20.0]
sigma = 20.0
amplitude = [0.2, -0.1, 0.01]
[[errors.waves]]
direction = 30.0
wavelength = 60.0
phase = 10.0
amplitude = [0.02, 0.01, 0.002]
"""


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return p


# ------------------------------------------------------------------------ truth

def test_identity_compensation_reproduces_the_raw_error(tiny):
    rig = open_sim_rig(tiny)
    grid = CircularGrid(80.0, 20.0)
    ident = Compensation.identity(Region((0.0, 0.0), 80.0))
    v = true_verification(rig, ident, grid, xy_datum=None)
    raw = true_verification(open_sim_rig(tiny), None, grid, xy_datum=None)
    pts = grid.points
    w = rig.world
    # x-y: the deterministic error at mid-backlash; what is left is backlash and repeatability
    truth = pts - w.true_position_map(pts, (0.0, 0.0, 0.0))
    level = max(w.spec.backlash) + 4 * w.spec.repeatability   # [mm]
    for k, a in enumerate("xy"):
        assert np.max(np.abs(v[a].deviation - truth[:, k])) < 1.5 * level
        assert np.mean(np.abs(v[a].deviation)) > 0.3          # the raw error is far above that
        # the identity sends the same commands as no compensation: the same run, to the last bit
        np.testing.assert_allclose(v[a].deviation, raw[a].deviation, atol=1e-12)
    # z: height above the table relative to the datum touch at the centre, carriages fed down
    tz = w.true_position_map(pts, (-1.0, -1.0, -1.0))
    c = w.table_height(tz[:, :2]) - tz[:, 2]
    c0 = w.table_height(np.zeros((1, 2)))[0] - w.true_position_map(np.zeros((1, 3)), (-1.0, -1.0, -1.0))[0, 2]
    assert np.max(np.abs(v["z"].deviation - (c - c0))) < level
    assert v["z"].meta["kind"] == "true-verification" and v["z"].meta["measurement_time_s"] > 0
    assert (v["x"].count == 1).all()


def test_oracle_true_verification_is_at_backlash_and_repeatability_level(tiny):
    rig = open_sim_rig(tiny)
    grid = CircularGrid(80.0, 10.0)
    v = true_verification(rig, "oracle", grid, cycles=2)
    assert set(v) == {"x", "y", "z"}
    spec = rig.world.spec
    level = max(spec.backlash) + 3 * spec.repeatability        # [mm]
    for a in "xyz":
        assert np.mean(np.abs(v[a].deviation)) < 0.5 * level
        assert np.max(np.abs(v[a].deviation)) < 2 * level
        assert (v[a].count == 2).all()
    z_only = true_verification(rig, oracle_compensations(rig), grid, directions=["z"])
    assert list(z_only) == ["z"]
    with pytest.raises(ValueError, match="directions"):
        true_verification(rig, "oracle", grid, directions=["w"])
    with pytest.raises(ValueError, match="'oracle'"):
        true_verification(rig, "magic", grid)


def test_truth_needs_a_simulated_rig(tiny):
    rig = open_sim_rig(tiny)
    del rig.world
    with pytest.raises(ValueError, match="simulated rig"):
        true_verification(rig, None, CircularGrid(80.0, 20.0))


def test_direct_measurement_clock_and_accuracy(tiny, tmp_path):
    grid = CircularGrid(80.0, 20.0)
    rig = open_sim_rig(tiny)
    run_xy_scan(rig, tmp_path / "xy", grid, cycles=2, directions="blocks", progress=False)
    from pkmcal.session import Session

    t_images = Session.load(tmp_path / "xy").metadata["info"]["measurement_time_s"]
    rig2 = open_sim_rig(tiny)
    ex, ey, _ = direct_xy_maps(rig2, grid, cycles=2, directions="blocks", rng=np.random.default_rng(0))
    # the same motions and frame times as the image procedure: the same simulated clock
    assert ex.meta["measurement_time_s"] == pytest.approx(t_images, rel=1e-9)
    assert ex.meta["measurement"] == "direct" and (ex.count == 2).all()
    truth = true_verification(open_sim_rig(tiny), None, grid)  # rigid datum, like the board's
    for m, a in ((ex, "x"), (ey, "y")):
        assert np.max(np.abs(m.deviation - truth[a].deviation)) < 0.03
    with pytest.raises(ValueError, match="sigma"):
        direct_xy_maps(rig2, grid, sigma=-1.0)


# ------------------------------------------------------------------------ learning curve

def test_calibrate_and_verify_and_learning_curve(tiny):
    rows = calibrate_and_verify(tiny, 20.0, ["cubic", "bilinear"], cycles=1, verify_spacing=10.0)
    f = pd.DataFrame(rows, columns=RESULT_COLUMNS)
    assert set(f["scheme"]) == {"cubic", "bilinear", "oracle"} and set(f["direction"]) == {"x", "y", "z"}
    assert (f.loc[f["scheme"] == "oracle", "ratio_to_oracle"] == 1.0).all()
    assert (f["session_s"] > 0).all() and (f["error"] == "").all()
    lc = learning_curve(tiny, ["bilinear"], spacings=(40.0, 20.0), cycles=1, directions=("z",), verify_spacing=10.0)
    assert list(dict.fromkeys(lc["spacing"])) == [40.0, 20.0]
    z = lc[lc["scheme"] == "bilinear"].set_index("spacing")
    assert z.loc[20.0, "n_points"] > z.loc[40.0, "n_points"]
    assert z.loc[20.0, "session_s"] > z.loc[40.0, "session_s"]  # more points take longer to measure
    assert np.isnan(z["xy_session_s"]).all()
    need = session_needed(lc, target=1e3)
    assert need.iloc[0]["reached"] and need.iloc[0]["spacing"] == 40.0
    need = session_needed(lc, target=1e-9)
    assert not need.iloc[0]["reached"]
    with pytest.raises(ValueError, match="x and y are measured together"):
        calibrate_and_verify(tiny, 20.0, ["cubic"], directions=("x", "z"))
    with pytest.raises(ValueError, match="measurement"):
        calibrate_and_verify(tiny, 20.0, ["cubic"], measurement="guess")


# ------------------------------------------------------------------------ study files

def _study_file(tmp_path, tiny, extra="", body=None):
    text = body if body is not None else f"""
name = "t"
machine = "{tiny.name}"
machines = 2
seed = 3
schemes = ["bilinear", "cubic"]
spacings = [40.0, 20.0]
directions = ["z"]
cycles = 1
verify_spacing = 20.0
{extra}
"""
    p = tmp_path / "study.toml"
    p.write_text(text)
    return p


def test_study_sampling_is_deterministic_and_applies_vary(tmp_path, tiny):
    p = _study_file(tmp_path, tiny, """
[[vary]]
field = "errors.bumps[*].amplitude"
how = "scale"
dist = "constant"
value = 2.0
[[vary]]
field = "noise.repeatability"
dist = "uniform"
low = 0.001
high = 0.003
[[vary]]
field = "true.endstop_offset"
how = "add"
dist = "normal"
mean = 0.0
std = 0.1
per = "element"
""")
    st = load_study(p)
    specs = st.machine_specs()
    base = load_machine_spec(tiny).to_dict()
    assert len(specs) == 2 and len(st.tasks()) == 4
    for s in specs:
        np.testing.assert_allclose(s["errors"]["bumps"][0]["amplitude"],
                                   2 * np.asarray(base["errors"]["bumps"][0]["amplitude"]))
        assert 0.001 <= s["noise"]["repeatability"] <= 0.003
    assert specs[0]["noise"]["repeatability"] != specs[1]["noise"]["repeatability"]
    assert specs[0]["seed"] != specs[1]["seed"]
    assert load_study(p).machine_specs() == specs and load_study(p).fingerprint() == st.fingerprint()
    ids = [t["task_id"] for t in st.tasks()]
    assert ids == ["m000-s40", "m000-s20", "m001-s40", "m001-s20"]


@pytest.mark.parametrize("extra, match", [
    ("colour = 3", r"unknown field 'colour'"),
    ("verify_cycles = 'two'", r"field 'verify_cycles': must be a whole number"),
    ("xy_sigma = -1.0", r"field 'xy_sigma': must not be negative"),
    ('measurement = "photo"', r"field 'measurement'"),
    ("[[vary]]\nfield = \"errors.bumpz[*].sigma\"\ndist = \"uniform\"\nlow = 1\nhigh = 2",
     r"field 'vary\[0\]\.field'.*no 'bumpz'.*did you mean 'bumps'"),
    ("[[vary]]\nfield = \"noise.repeatability\"\ndist = \"uniformm\"\nlow = 1\nhigh = 2",
     r"field 'vary\[0\]\.dist'.*did you mean 'uniform'"),
    ("[[vary]]\nfield = \"noise.repeatability\"\ndist = \"uniform\"\nlow = 1",
     r"field 'vary\[0\]\.high': missing"),
    ("[[vary]]\nfield = \"noise.repeatability\"\ndist = \"uniform\"\nlow = 2\nhigh = 1",
     r"field 'vary\[0\]\.high': must be above low"),
    ("[[vary]]\nfield = \"errors.bumps[3].sigma\"\ndist = \"constant\"\nvalue = 1",
     r"index 3 is out of range"),
    ("[[vary]]\nfield = \"errors.bumps[*].sigma\"\ndist = \"constant\"\nvalue = -5",
     r"invalid machine.*sigma"),
    ("[[vary]]\nfield = \"noise.repeatability\"\ndist = \"constant\"\nvalue = 1\nper = \"entry\"",
     r"field 'vary\[0\]\.per'"),
    ("[[vary]]\nfield = \"name\"\ndist = \"constant\"\nvalue = 1", r"not a number"),
    ("[[vary]]\nfeild = \"noise.repeatability\"\ndist = \"constant\"\nvalue = 1",
     r"unknown field 'vary\[0\]\.feild' \(did you mean 'field'\?\)"),
])
def test_study_validation_names_file_and_field(tmp_path, tiny, extra, match):
    p = _study_file(tmp_path, tiny, extra)
    with pytest.raises(StudyError) as exc:
        load_study(p)
    msg = str(exc.value)
    assert str(p) in msg
    assert re.search(match, msg), msg


def test_study_file_errors(tmp_path, tiny):
    with pytest.raises(FileNotFoundError, match="nowhere.toml"):
        load_study(tmp_path / "nowhere.toml")
    p = _study_file(tmp_path, tiny, body='name = "x"\nmachine = \n')
    with pytest.raises(StudyError, match=r"not valid TOML.*line 2"):
        load_study(p)
    p = _study_file(tmp_path, tiny, body='machine = "paper_like"\nschemes = ["cubic", "nope"]\nspacings = [10.0]\n')
    with pytest.raises(StudyError, match=r"field 'schemes'.*unknown fitting scheme 'nope'"):
        load_study(p)
    p = _study_file(tmp_path, tiny, body='machine = "paper_like"\nschemes = ["cubic"]\n')
    with pytest.raises(StudyError, match=r"field 'spacings': missing"):
        load_study(p)
    p = _study_file(tmp_path, tiny, body='machine = "no_such.toml"\nschemes = ["cubic"]\nspacings = [10.0]\n')
    with pytest.raises(StudyError, match=r"field 'machine'.*no_such.toml"):
        load_study(p)
    with pytest.raises(StudyError, match=r"<dict>: field 'directions'"):
        study_from_dict({"machine": "paper_like", "schemes": ["cubic"], "spacings": [10.0],
                         "directions": ["x", "z"]})


# ------------------------------------------------------------------------ running studies

class _Recording(ThreadPoolExecutor):
    """Runs tasks in threads, records their ids, and fails the ones named in ``fail``."""

    def __init__(self, fail=()):
        super().__init__(max_workers=2)
        self.fail = set(fail)
        self.submitted = []

    def submit(self, fn, task):
        self.submitted.append(task["task_id"])
        if task["task_id"] in self.fail:
            f = Future()
            f.set_exception(RuntimeError("simulated crash"))
            return f
        return super().submit(fn, task)


def _no_timing(frame):
    return frame.drop(columns=["fit_s"]).reset_index(drop=True)


def test_study_resume_skips_finished_tasks_and_matches_uninterrupted_run(tmp_path, tiny):
    p = _study_file(tmp_path, tiny)
    with ThreadPoolExecutor(2) as ex:
        full = run_study(p, tmp_path / "full", executor=ex)
    assert list(full.columns) == RESULT_COLUMNS
    assert list(dict.fromkeys(full["task_id"])) == ["m000-s40", "m000-s20", "m001-s40", "m001-s20"]
    crashing = _Recording(fail={"m000-s20", "m001-s40"})
    with pytest.raises(RuntimeError, match="2 of 4 study task"):
        run_study(p, tmp_path / "part", executor=crashing)
    crashing.shutdown()
    part = load_results(tmp_path / "part")
    assert set(part["task_id"]) == {"m000-s40", "m001-s20"}     # a consistent table of the finished tasks
    with pytest.raises(FileExistsError, match="resume=True"):
        run_study(p, tmp_path / "part")
    again = _Recording()
    resumed = run_study(p, tmp_path / "part", executor=again, resume=True)
    again.shutdown()
    assert sorted(again.submitted) == ["m000-s20", "m001-s40"]    # only the missing tasks ran
    pd.testing.assert_frame_equal(_no_timing(resumed), _no_timing(full))
    nothing = _Recording()
    run_study(p, tmp_path / "part", executor=nothing, resume=True)
    nothing.shutdown()
    assert nothing.submitted == []
    other = _study_file(tmp_path, tiny, "xy_sigma = 0.01")
    with pytest.raises(StudyError, match="another study"):
        run_study(other, tmp_path / "part", resume=True)


def test_study_on_the_default_process_pool(tmp_path, tiny):
    p = _study_file(tmp_path, tiny, body=f"""
machine = "{tiny.name}"
machines = 1
schemes = ["bilinear"]
spacings = [40.0, 20.0]
directions = ["z"]
cycles = 1
verify_spacing = 20.0
""")
    table = run_study(p, tmp_path / "out")
    assert set(table["task_id"]) == {"m000-s40", "m000-s20"}
    assert (tmp_path / "out" / "results.csv").is_file() and (tmp_path / "out" / "study.json").is_file()
    assert (table["error"].fillna("") == "").all()


def test_study_on_a_dask_cluster(tmp_path, tiny):
    distributed = pytest.importorskip("dask.distributed")
    p = _study_file(tmp_path, tiny, body=f"""
machine = "{tiny.name}"
schemes = ["bilinear"]
spacings = [40.0]
directions = ["z"]
cycles = 1
verify_spacing = 20.0
""")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False) as cluster, \
            distributed.Client(cluster) as client:
        table = run_study(p, tmp_path / "dask", executor=client.get_executor())
    assert set(table["task_id"]) == {"m000-s40"}


def test_strong_error_presets_load_and_exceed_paper_like():
    from pkmcal.sim.spec import preset_names

    assert {"strong_bumps", "warped_frame"} <= set(preset_names())
    from pkmcal.fitting import make_fitter

    xy = CircularGrid(127.49, 5.0).points

    def strength(spec):
        """RMS over the workspace of the non-geometric displacement, and of what a cubic leaves of it [mm]."""
        d = spec.errors.displacement(xy)
        left = [d[:, k] - make_fitter("cubic").fit(xy[:, :2], d[:, k]).predict(xy[:, :2]) for k in range(3)]
        return np.sqrt(np.mean(d ** 2, axis=0)), np.sqrt(np.mean(np.square(left), axis=1))

    base = load_machine_spec("paper_like")
    ref_rms, ref_left = strength(base)
    for name in ("strong_bumps", "warped_frame"):
        spec = load_machine_spec(name)          # validated, and the workspace is reachable (or it raises)
        assert spec.nominal == base.nominal and spec.workspace_radius == base.workspace_radius
        assert len(spec.errors.bumps) > len(base.errors.bumps)
        assert min(w.wavelength for w in spec.errors.waves) < min(w.wavelength for w in base.errors.waves)
        rms, left = strength(spec)
        assert (rms > 1.5 * ref_rms).all(), (name, rms, ref_rms)       # stronger in x, y and z
        assert (left > 1.4 * ref_left).all(), (name, left, ref_left)   # and less of it is a cubic
        rig = open_sim_rig(name)
        assert rig.world.spec.name == name
    warp = load_machine_spec("warped_frame")
    assert max(b.sigma for b in warp.errors.bumps) >= 55.0                # the broad frame warp
    assert max(w.wavelength for w in warp.errors.waves) >= 200.0
