"""Tests of pkmcal.workflow.procedures: the z scan, its records, resuming and its failures."""

import dataclasses
import re
from collections import Counter

import numpy as np
import pytest

from pkmcal.drivers import IndicatorError, Rig, open_rig
from pkmcal.workflow.procedures import (Z_COLUMNS, IndicatorRangeError, ZScanSettings, datum_index, run_z_scan,
                                        session_grid, z_plan)
from pkmcal.session import Session, SessionExistsError, SessionMismatchError
from pkmcal.sim import load_machine_spec
from pkmcal.workspace import PAPER_RADIUS, CircularGrid

GRID = CircularGrid(PAPER_RADIUS, 30.0)
SETTINGS = ZScanSettings(datum_touches=3)
CYCLES = 2
KEY = ["phase", "cycle", "seq"]


def planned_keys(grid=GRID, cycles=CYCLES, directions="blocks", touches=3):
    return [(p, c, s) for p, c, _, s, _ in z_plan(grid, cycles, directions, touches)]


def keys_of(path):
    df = Session.load(path).records()
    return list(zip(df["phase"], df["cycle"], df["seq"]))


class InterruptingIndicator:
    """Wraps an Indicator; raises KeyboardInterrupt on the read after ``n`` good ones."""

    def __init__(self, inner, n):
        self.inner, self.n, self.reads = inner, n, 0
        self.travel, self.resolution = inner.travel, inner.resolution

    def read(self):
        if self.reads >= self.n:
            raise KeyboardInterrupt
        self.reads += 1
        return self.inner.read()


class StuckIndicator:
    """Wraps an Indicator; from read number ``n`` on it returns ``value``."""

    def __init__(self, inner, n, value):
        self.inner, self.n, self.value, self.reads = inner, n, value, 0
        self.travel, self.resolution = inner.travel, inner.resolution

    def read(self):
        self.reads += 1
        return self.value if self.reads > self.n else self.inner.read()


class DeadIndicator:
    travel, resolution = 12.7, 0.001

    def __init__(self):
        self.reads = 0

    def read(self):
        self.reads += 1
        raise IndicatorError("no data")


def with_indicator(rig, indicator):
    return Rig(machine=rig.machine, indicator=indicator, clock=rig.clock, name=rig.name, info=rig.info)


# -- a complete scan ---------------------------------------------------------------------

def test_z_scan_writes_every_reading(tmp_path):
    rig = open_rig("sim")
    session = run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False)
    assert session.path == tmp_path / "z"
    df = Session.load(tmp_path / "z").records()
    assert list(df.columns) == Z_COLUMNS
    scan, datum = df[df["phase"] == "scan"], df[df["phase"] == "datum"]
    assert len(scan) == GRID.size * CYCLES
    assert len(datum) == SETTINGS.datum_touches
    assert (datum["point"] == datum_index(GRID)).all()
    keys = keys_of(tmp_path / "z")
    assert len(set(keys)) == len(keys)
    assert keys == planned_keys()
    # every grid point once per cycle, at its own coordinates
    for c in range(CYCLES):
        np.testing.assert_array_equal(np.sort(scan[scan["cycle"] == c]["point"]), np.arange(GRID.size))
    np.testing.assert_allclose(scan[["x", "y", "z"]].to_numpy(), GRID.points[scan["point"].to_numpy()])
    assert set(scan["direction"]) == {"forward", "reverse"}
    # readings are within the travel, and the simulated clock runs forward
    assert ((df["reading"] > 0.05) & (df["reading"] < 12.65)).all()
    assert (np.diff(df["t_sim"].to_numpy()) > 0).all()
    meta = Session.load(tmp_path / "z").metadata
    assert meta["finished"] is not None
    assert meta["identity"]["points"] == GRID.size and meta["identity"]["cycles"] == CYCLES
    assert meta["info"]["readings_planned"] == len(df)
    assert meta["info"]["measurement_time_s"] > 0
    assert session_grid(tmp_path / "z") == GRID


def test_z_scan_refuses_an_existing_session(tmp_path):
    rig = open_rig("sim")
    run_z_scan(rig, tmp_path / "z", GRID, cycles=1, settings=SETTINGS, progress=False)
    with pytest.raises(SessionExistsError):
        run_z_scan(rig, tmp_path / "z", GRID, cycles=1, settings=SETTINGS, progress=False)


def test_resume_of_a_finished_session_takes_no_reading(tmp_path):
    rig = open_rig("sim")
    run_z_scan(rig, tmp_path / "z", GRID, cycles=1, settings=SETTINGS, progress=False)
    counting = InterruptingIndicator(rig.indicator, 0)   # any read would raise
    run_z_scan(with_indicator(rig, counting), tmp_path / "z", GRID, cycles=1, settings=SETTINGS,
               resume=True, progress=False)
    assert keys_of(tmp_path / "z") == planned_keys(cycles=1)


# -- interruption and resume ---------------------------------------------------------------

@pytest.mark.parametrize("n", [0, 2, 40, 3 + GRID.size + 5])
def test_resume_after_interruption_gives_the_uninterrupted_keys(tmp_path, n):
    rig = open_rig("sim")
    with pytest.raises(KeyboardInterrupt):
        run_z_scan(with_indicator(rig, InterruptingIndicator(rig.indicator, n)), tmp_path / "z", GRID,
                   cycles=CYCLES, settings=SETTINGS, progress=False)
    assert keys_of(tmp_path / "z") == planned_keys()[:n]
    assert Session.load(tmp_path / "z").metadata["finished"] is None
    run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, resume=True, progress=False)
    keys = keys_of(tmp_path / "z")
    assert not [k for k, v in Counter(keys).items() if v > 1], "duplicates"
    assert set(keys) == set(planned_keys()), "gaps"
    assert len(keys) == len(planned_keys())
    meta = Session.load(tmp_path / "z").metadata
    assert meta["finished"] is not None
    # the measurement time adds up over both runs
    assert meta["info"]["measurement_time_s"] > 0


def test_resume_with_another_grid_names_the_field(tmp_path):
    rig = open_rig("sim")
    with pytest.raises(KeyboardInterrupt):
        run_z_scan(with_indicator(rig, InterruptingIndicator(rig.indicator, 10)), tmp_path / "z", GRID,
                   cycles=CYCLES, settings=SETTINGS, progress=False)
    other = CircularGrid(PAPER_RADIUS, 25.0)
    with pytest.raises(SessionMismatchError) as info:
        run_z_scan(rig, tmp_path / "z", other, cycles=CYCLES, settings=SETTINGS, resume=True, progress=False)
    assert info.value.field == "identity.grid.spacing"
    assert "identity.grid.spacing" in str(info.value)
    with pytest.raises(SessionMismatchError) as info:
        run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES + 1, settings=SETTINGS, resume=True,
                   progress=False)
    assert "cycles" in info.value.field
    # the refused resumes changed nothing
    assert keys_of(tmp_path / "z") == planned_keys()[:10]


def test_torn_last_line_is_cut_on_resume(tmp_path):
    rig = open_rig("sim")
    with pytest.raises(KeyboardInterrupt):
        run_z_scan(with_indicator(rig, InterruptingIndicator(rig.indicator, 12)), tmp_path / "z", GRID,
                   cycles=CYCLES, settings=SETTINGS, progress=False)
    half = b"scan,0,forward,9,17,-30.0,6"
    with open(tmp_path / "z" / "records.csv", "ab") as f:
        f.write(half)
    run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, resume=True, progress=False)
    keys = keys_of(tmp_path / "z")
    assert len(keys) == len(set(keys)) == len(planned_keys())
    assert set(keys) == set(planned_keys())
    assert (tmp_path / "z" / "records.torn").read_bytes().startswith(half)
    text = (tmp_path / "z" / "records.csv").read_bytes()
    assert half not in text and text.endswith(b"\n")
    assert Session.load(tmp_path / "z").metadata["info"]["torn_bytes"] == len(half)


# -- indicator failures -----------------------------------------------------------------------

def test_indicator_out_of_contact_names_the_point_and_resume_works(tmp_path):
    """A preload too small for the machine's z errors: the spindle loses contact somewhere."""
    spec = load_machine_spec("paper_like")
    short = spec.replace(indicator=dataclasses.replace(spec.indicator, preload=3.0))
    rig = open_rig(short)
    with pytest.raises(IndicatorRangeError) as info:
        run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False)
    msg = str(info.value)
    assert "does not touch the table" in msg
    done = keys_of(tmp_path / "z")
    plan = z_plan(GRID, CYCLES, "blocks", SETTINGS.datum_touches)
    assert SETTINGS.datum_touches <= len(done) < len(plan)   # failed in the scan, not at the datum
    assert done == planned_keys()[:len(done)]
    point = plan[len(done)][4]
    x, y, z = GRID.points[point]
    assert f"grid point {point} ({x:.3f}, {y:.3f}, {z:.3f})" in msg
    assert Session.load(tmp_path / "z").metadata["finished"] is None
    assert "new session" in msg
    # the indicator set with the right preload reads from another zero: the session's readings
    # cannot be continued with it (issue 12, item 2), a new session completes
    fixed = open_rig(spec)
    before = (tmp_path / "z" / "records.csv").read_bytes()
    with pytest.raises(SessionMismatchError, match=r"fingerprint\.machine_spec\.indicator\.preload: on disk 3\.0, "
                                                   r"requested 6\.0") as err:
        run_z_scan(fixed, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, resume=True, progress=False)
    assert "choose a new session folder" in str(err.value)
    assert (tmp_path / "z" / "records.csv").read_bytes() == before
    run_z_scan(fixed, tmp_path / "z2", GRID, cycles=CYCLES, settings=SETTINGS, progress=False)
    keys = keys_of(tmp_path / "z2")
    assert keys == planned_keys()


@pytest.mark.parametrize("value, words", [(0.0, "does not touch the table"), (12.7, "end of its 12.7 mm travel"),
                                          (0.04, "does not touch"), (12.66, "travel")])
def test_indicator_at_the_end_of_its_travel_raises(tmp_path, value, words):
    rig = open_rig("sim")
    n = 7
    with pytest.raises(IndicatorRangeError) as info:
        run_z_scan(with_indicator(rig, StuckIndicator(rig.indicator, n, value)), tmp_path / "z", GRID,
                   cycles=1, settings=SETTINGS, progress=False)
    plan = z_plan(GRID, 1, "blocks", SETTINGS.datum_touches)
    point = plan[n][4]
    x, y, z = GRID.points[point]
    assert words in str(info.value)
    assert f"grid point {point} ({x:.3f}, {y:.3f}, {z:.3f})" in str(info.value)
    assert f"{value:.3f} mm" in str(info.value)
    assert keys_of(tmp_path / "z") == planned_keys(cycles=1)[:n]
    run_z_scan(rig, tmp_path / "z", GRID, cycles=1, settings=SETTINGS, resume=True, progress=False)
    assert keys_of(tmp_path / "z") == planned_keys(cycles=1)


def test_indicator_error_is_retried(tmp_path):
    rig = open_rig("sim")
    rig.indicator.fail_next = SETTINGS.read_retries   # every retry but the last fails
    run_z_scan(rig, tmp_path / "z", GRID, cycles=1, settings=SETTINGS, progress=False)
    assert keys_of(tmp_path / "z") == planned_keys(cycles=1)
    assert rig.indicator.fail_next == 0


def test_indicator_error_after_the_retries_names_the_point(tmp_path):
    rig = open_rig("sim")
    dead = DeadIndicator()
    with pytest.raises(IndicatorError) as info:
        run_z_scan(with_indicator(rig, dead), tmp_path / "z", GRID, cycles=1, settings=SETTINGS, progress=False)
    assert dead.reads == SETTINGS.read_retries + 1
    d = datum_index(GRID)
    x, y, z = GRID.points[d]
    msg = str(info.value)
    assert f"grid point {d} ({x:.3f}, {y:.3f}, {z:.3f})" in msg
    assert re.search(rf"{SETTINGS.read_retries + 1} attempts", msg)
    assert "no data" in msg
    assert keys_of(tmp_path / "z") == []
    # cable fixed: resume completes
    run_z_scan(rig, tmp_path / "z", GRID, cycles=1, settings=SETTINGS, resume=True, progress=False)
    assert keys_of(tmp_path / "z") == planned_keys(cycles=1)


def test_rig_without_indicator_raises_value_error(tmp_path):
    rig = open_rig("sim")
    with pytest.raises(ValueError, match="no indicator"):
        run_z_scan(with_indicator(rig, None), tmp_path / "z", GRID, cycles=1, settings=SETTINGS, progress=False)
    assert not (tmp_path / "z").exists()


def test_z_plan_and_datum_index():
    plan = z_plan(GRID, 2, "alternate", 4)
    d = datum_index(GRID)
    assert np.allclose(GRID.points[d, :2], 0.0)
    assert plan[:4] == [("datum", -1, "datum", k, d) for k in range(4)]
    scan = plan[4:]
    assert len(scan) == 2 * GRID.size
    assert [s for _, c, _, s, _ in scan if c == 1] == list(range(GRID.size))
    assert [p for _, c, _, _, p in scan if c == 1] == [p for _, c, _, _, p in scan if c == 0][::-1]
    off = CircularGrid(50.0, 10.0, center=(3.0, 4.0))
    assert np.allclose(off.points[datum_index(off), :2], [3.0, 4.0])


# -- calibration end to end (accuracy; the oracle test reads ground truth) ----------------------

@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """paper_like calibrated on a 10 mm grid, 2 cycles; verification grid 20 mm."""
    from pkmcal.workflow.calibration import load_z_map, z_compensation

    folder = tmp_path_factory.mktemp("calibration")
    rig = open_rig("sim")
    settings = ZScanSettings(datum_touches=5)
    run_z_scan(rig, folder / "z", CircularGrid(PAPER_RADIUS, 10.0), cycles=2, directions="alternate",
               settings=settings, progress=False)
    emap = load_z_map(folder / "z")
    return {"rig": rig, "folder": folder, "settings": settings, "emap": emap,
            "cubic": z_compensation(emap, "cubic"), "verify": CircularGrid(PAPER_RADIUS, 20.0)}


def test_calibration_map_before(calibrated):
    emap = calibrated["emap"]
    assert emap.points.shape == (CircularGrid(PAPER_RADIUS, 10.0).size, 3)
    assert emap.usable.all()
    assert (emap.count == 2).all()
    assert emap.stats()["mean_abs"] > 0.3
    assert emap.meta["measurement_time_s"] > 0


def test_cubic_compensation_verified_far_below_before(calibrated):
    """Accuracy (measured with the indicator, no ground truth read): the cubic z compensation
    brings the verified mean abs deviation below 0.02 mm, from more than 0.3 mm without
    compensation (Table II, before / after)."""
    from pkmcal.workflow.calibration import table2_rows, verify_z

    c = calibrated
    before = verify_z(c["rig"], None, c["verify"], c["folder"] / "v_none", settings=c["settings"],
                      progress=False)
    after = verify_z(c["rig"], c["cubic"], c["verify"], c["folder"] / "v_cubic", settings=c["settings"],
                     progress=False)
    assert before.stats()["mean_abs"] > 0.3
    assert after.stats()["mean_abs"] < 0.02
    assert after.stats()["points"] == c["verify"].size
    assert after.stats()["mean_abs"] < before.stats()["mean_abs"] / 20
    row = table2_rows(after, "after", "cubic")
    assert row["stage"] == "after" and row["scheme"] == "cubic" and row["mean_abs"] < 0.02


def test_oracle_verification_is_the_noise_floor(calibrated):
    """Ground truth (OracleCompensation over rig.world): the exact inverse leaves only noise,
    quantisation and backlash scatter: mean abs below 0.01 mm."""
    from pkmcal.workflow.calibration import verify_z
    from pkmcal.sim import OracleCompensation

    c = calibrated
    oracle = verify_z(c["rig"], OracleCompensation(c["rig"].world), c["verify"], c["folder"] / "v_oracle",
                      settings=c["settings"], progress=False)
    assert oracle.stats()["mean_abs"] < 0.01
    assert Session.load(c["folder"] / "v_oracle").metadata["identity"]["compensation"]["name"] == "oracle"


def test_resume_with_another_compensation_is_refused(calibrated, tmp_path):
    """An uncompensated run cannot be continued with a compensation (mixed readings)."""
    c = calibrated
    rig = c["rig"]
    with pytest.raises(KeyboardInterrupt):
        run_z_scan(with_indicator(rig, InterruptingIndicator(rig.indicator, 5)), tmp_path / "v", GRID,
                   cycles=1, settings=SETTINGS, progress=False, kind="z-verification")
    with pytest.raises(SessionMismatchError) as info:
        run_z_scan(rig, tmp_path / "v", GRID, cycles=1, settings=SETTINGS, compensation=c["cubic"],
                   resume=True, progress=False, kind="z-verification")
    assert info.value.field == "identity.compensation"


def test_grid_that_does_not_fit_the_workspace_is_refused_before_anything_is_written(tmp_path):
    from pkmcal.drivers import open_sim_rig
    from pkmcal.workflow.procedures import run_z_scan
    from pkmcal.workspace import CircularGrid

    rig = open_sim_rig("paper_like")
    t0 = rig.clock.now()
    with pytest.raises(ValueError, match=r"does not fit the workspace.*grid point \d+ .*radius of at most 127.49"):
        run_z_scan(rig, tmp_path / "s", CircularGrid(140.0, 20.0), cycles=1, progress=False)
    assert not (tmp_path / "s").exists()
    assert rig.clock.now() == t0  # nothing moved


def test_resume_with_a_refitted_compensation_of_the_same_scheme_is_refused(tmp_path):
    """Two cubic fits of different data carry different hashes, so a verification
    session cannot silently continue with another calibration."""
    from pkmcal.compensation import Compensation, Region
    from pkmcal.drivers import open_sim_rig
    from pkmcal.fitting import PolynomialFitter
    from pkmcal.workflow.procedures import run_z_scan
    from pkmcal.workspace import CircularGrid

    xy = CircularGrid(PAPER_RADIUS, 20.0).points[:, :2]
    comp = [Compensation(z=PolynomialFitter(3).fit(xy, k * 1e-3 * xy[:, 0]), region=Region((0.0, 0.0), PAPER_RADIUS))
            for k in (1.0, 2.0)]
    grid = CircularGrid(PAPER_RADIUS, 40.0)
    rig = open_sim_rig("paper_like")

    class Stop(Exception):
        pass

    calls = {"n": 0}
    real = rig.indicator.read

    def flaky():
        calls["n"] += 1
        if calls["n"] == 8:
            raise Stop()
        return real()

    rig.indicator.read = flaky
    with pytest.raises(Stop):
        run_z_scan(rig, tmp_path / "v", grid, cycles=1, compensation=comp[0], progress=False)
    rig.indicator.read = real
    with pytest.raises(SessionMismatchError, match="compensation"):
        run_z_scan(rig, tmp_path / "v", grid, cycles=1, compensation=comp[1], resume=True, progress=False)
    run_z_scan(rig, tmp_path / "v", grid, cycles=1, compensation=comp[0], resume=True, progress=False)
    assert Session.load(tmp_path / "v").metadata["finished"]


def test_a_rig_with_max_correction_refuses_a_corrupt_compensation_before_moving(tmp_path):
    """A rig opened from a rig file carries max_correction: a compensation that would move a
    command by 5 mm (a corrupt file) is refused at the first compensated move, nothing is sent."""
    from pkmcal.compensation import Compensation, Region
    from pkmcal.drivers import CorrectionError
    from pkmcal.fitting import make_fitter

    rig = open_rig("sim")
    rig.max_correction = 1.0
    grid = CircularGrid(40.0, 20.0)
    corrupt = Compensation(z=make_fitter("poly", degree=0).fit(grid.points[:, :2], np.full(grid.size, 5.0)),
                           region=Region((0.0, 0.0), 130.0))
    moves_before = rig.world.move_count
    sent = []
    inner_move = rig.machine.move_to
    rig.machine.move_to = lambda c, **kw: (sent.append(np.array(c)), inner_move(c, **kw))
    with pytest.raises(CorrectionError, match="max_correction 1 mm"):
        run_z_scan(rig, tmp_path / "s", grid, cycles=1, compensation=corrupt, progress=False)
    # only the uncompensated datum touches were made; no command carrying the 5 mm was sent
    assert rig.world.move_count > moves_before
    retreat_z = max(c[2] for c in sent)
    assert not any(np.isclose(c[2], retreat_z + 5.0) or np.isclose(c[2], grid.z + 5.0) for c in sent)
    records = Session.load(tmp_path / "s").records()
    assert set(records["phase"]) == {"datum"}
