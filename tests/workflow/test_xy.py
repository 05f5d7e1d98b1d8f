"""The x-y scan, batch processing of its images, bad images, and the x-y maps."""

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pandas as pd
import pytest

from pkmcal.workflow.calibration import fit_xy, load_xy_maps, xyz_compensation
from pkmcal.drivers import DeviceError, open_sim_rig
from pkmcal.workflow.procedures import XY_COLUMNS, run_xy_scan, take_image_pair
from pkmcal.session import Session, SessionMismatchError
from pkmcal.workspace import CircularGrid
from pkmcal.workflow.xyprocess import load_xy_results, process_xy_session, xy_error_maps

GRID = CircularGrid(40.0, 15.0)  # 1.5 squares: the spot lands on white and on black squares


@pytest.fixture(scope="module")
def xy_session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("xy") / "s"
    rig = open_sim_rig("paper_like")
    run_xy_scan(rig, folder, GRID, cycles=2, directions="alternate", progress=False)
    return folder


def test_scan_records_every_stop_with_both_images(xy_session):
    s = Session.load(xy_session)
    rec = s.records()
    assert list(rec.columns) == XY_COLUMNS
    assert len(rec) == GRID.size * 2
    assert not rec.duplicated(["cycle", "seq"]).any()
    for name in pd.concat([rec["laser_png"], rec["led_png"]]):
        img = cv2.imread(str(xy_session / name), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.shape == (875, 700) and img.dtype == np.uint8
    # laser image: a spot over a dim board (dim itself on a black square); LED image: the board
    peaks = []
    for _, r in rec.iterrows():
        laser = cv2.imread(str(xy_session / r["laser_png"]), cv2.IMREAD_UNCHANGED)
        led = cv2.imread(str(xy_session / r["led_png"]), cv2.IMREAD_UNCHANGED)
        peaks.append(int(laser.max()))
        assert laser.max() > np.median(laser) + 10
        assert np.percentile(led, 90) - np.percentile(led, 10) > 80
    assert max(peaks) > 150


def test_processing_measures_every_pair_in_parallel_or_not(xy_session):
    serial = process_xy_session(xy_session, workers=1, progress=False, write=False)
    with ThreadPoolExecutor(2) as ex:
        parallel = process_xy_session(xy_session, executor=ex, chunk=3, progress=False, write=False)
    assert (serial["flag"] == "").all(), serial[serial["flag"] != ""][["point", "reason"]]
    pd.testing.assert_frame_equal(serial, parallel)
    fr = serial[["frac_u", "frac_v"]].to_numpy()
    assert ((fr >= 0) & (fr < 10)).all()


def test_maps_against_ground_truth(xy_session):
    """Ground truth: the measured x-y deviations follow the oracle's to within a few
    hundredths of a mm once both are put in the same (datum) frame."""
    from pkmcal.sim import OracleCompensation, SimWorld
    from pkmcal.vision.datum import fit_rigid

    process_xy_session(xy_session, workers=1, progress=False)
    ex, ey, T = load_xy_maps(xy_session, progress=False)
    assert ex.usable.all() and ey.usable.all()
    oracle = OracleCompensation(SimWorld("paper_like"), directions=(0, 0, 0))
    pts = GRID.points
    true_phys = oracle.physical_from_command(pts)[:, :2]
    # the datum frame is defined up to a rigid motion: compare after aligning
    al = fit_rigid(ex.physical[:, :2], true_phys)
    meas = al.machine_from_board(ex.physical[:, :2])
    assert np.abs(meas - true_phys).max() < 0.05


def test_bad_images_are_flagged_with_a_reason_and_the_batch_goes_on(xy_session, tmp_path):
    import shutil

    s = tmp_path / "s"
    shutil.copytree(xy_session, s)
    rec = Session.load(s).records()
    led = cv2.imread(str(s / rec.loc[1, "led_png"]), cv2.IMREAD_UNCHANGED)
    (s / rec.loc[0, "laser_png"]).write_bytes(b"\x89PNG\r\n\x1a\n not really")                    # corrupt PNG
    cv2.imwrite(str(s / rec.loc[1, "led_png"]), led[:400, :300])                                  # wrong size
    cv2.imwrite(str(s / rec.loc[2, "led_png"]), np.full_like(led, 4))                             # dark
    cv2.imwrite(str(s / rec.loc[3, "led_png"]), np.full_like(led, 140))                           # no board
    cv2.imwrite(str(s / rec.loc[4, "led_png"]), np.full_like(led, 255))                           # saturated
    cv2.imwrite(str(s / rec.loc[5, "laser_png"]), np.full_like(led, 12))                          # no spot
    laser = cv2.imread(str(s / rec.loc[6, "laser_png"]), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(s / rec.loc[6, "laser_png"]), np.roll(laser, (430, 340), axis=(0, 1)))       # spot at the edge
    res = process_xy_session(s, workers=1, progress=False)
    flags = dict(zip(res.index, res["flag"]))
    assert flags[0] == "corrupt_image"
    assert flags[1] == "wrong_size"
    assert flags[2] == "dark_image"
    assert flags[3] in ("no_board", "too_few_corners", "too_few_lines")
    assert flags[4] == "saturated_image"
    assert flags[5] == "spot_not_found"
    assert flags[6] in ("spot_outside_view", "square_not_enclosed")
    for i in range(7):
        assert res.loc[i, "reason"], i
    assert (res.loc[7:, "flag"] == "").all()
    # the maps leave the flagged readings out; the other cycle still measures those points
    ex, ey, _ = load_xy_maps(s, progress=False)
    assert ex.usable.sum() == GRID.size
    assert load_xy_results(s).shape[0] == len(rec)


def test_a_point_whose_error_exceeds_half_a_square_is_flagged(xy_session):
    res = process_xy_session(xy_session, workers=1, progress=False, write=False)
    res.loc[res["point"] == 3, "frac_u"] = np.mod(res.loc[res["point"] == 3, "frac_u"] + 5.0, 10.0)
    ex, ey, _ = xy_error_maps(res, GRID)
    assert not ex.usable[3]
    assert "ambiguous square" in ex.flags[3] or "colour" in ex.flags[3]
    assert ex.usable.sum() == GRID.size - 1


def test_camera_without_frame_stops_with_the_point_and_resume_completes(tmp_path):
    rig = open_sim_rig("paper_like")
    rig.camera.fail_next = 0
    grab = rig.camera.grab
    n = {"k": 0}

    def flaky():
        n["k"] += 1
        if n["k"] == 7:
            raise DeviceError("simulated camera: no frame")
        return grab()

    rig.camera.grab = flaky
    with pytest.raises(DeviceError, match=r"grid point \d+ .*resume"):
        run_xy_scan(rig, tmp_path / "s", GRID, cycles=1, progress=False)
    done = Session.load(tmp_path / "s").records()
    assert 0 < len(done) < GRID.size
    with pytest.raises(SessionMismatchError):
        run_xy_scan(rig, tmp_path / "s", CircularGrid(40.0, 10.0), cycles=1, progress=False, resume=True)
    run_xy_scan(rig, tmp_path / "s", GRID, cycles=1, progress=False, resume=True)
    rec = Session.load(tmp_path / "s").records()
    assert len(rec) == GRID.size and not rec.duplicated(["cycle", "seq"]).any()


def test_rig_without_camera_is_refused(tmp_path):
    rig = open_sim_rig("paper_like")
    rig.camera = None
    with pytest.raises(ValueError, match="no camera"):
        run_xy_scan(rig, tmp_path / "s", GRID, cycles=1, progress=False)


def test_xy_fit_grid_schemes_invert_the_forward_map():
    """fit_xy with a grid scheme inverts the forward error: commanding f_c(t) lands on t."""
    from pkmcal.errormap import ErrorMap

    g = CircularGrid(127.49, 10.0)
    cmd = g.points
    err = np.column_stack([0.8 * np.sin(cmd[:, 0] / 60.0), 0.5 * np.cos(cmd[:, 1] / 50.0)])  # r^p - r^d
    phys = cmd.copy()
    phys[:, :2] += err
    n = len(cmd)
    mk = lambda a, dev: ErrorMap(a, cmd, dev, np.zeros(n), np.ones(n, int), np.zeros(n, int),  # noqa: E731
                                 np.full(n, "", dtype=object), {"grid": g.to_dict()}, phys)
    ex, ey = mk("x", -err[:, 0]), mk("y", -err[:, 1])
    for scheme in ("bicubic", "cubic"):
        comp = xyz_compensation(ex, ey, None, scheme)
        t = CircularGrid(100.0, 7.0).points
        c = comp.command_from_physical(t)
        landed = c[:, :2] + np.column_stack([0.8 * np.sin(c[:, 0] / 60.0), 0.5 * np.cos(c[:, 1] / 50.0)])
        tol = 0.01 if scheme == "bicubic" else 0.1
        assert np.abs(landed - t[:, :2]).max() < tol, scheme
    fx, fy = fit_xy(ex, ey, "bilinear")
    assert fx.name == "bilinear"


def test_board_print_scale_is_corrected_from_the_rulers(tmp_path):
    """Ground truth: a board printed 3 % short in y (the paper's) makes the uncorrected map
    wrong by ~3 % of y; entering the ruler's scale per axis removes it."""
    from pkmcal.sim import OracleCompensation
    from pkmcal.sim.camera import BoardSpec
    from pkmcal.drivers.sim import camera_for_world
    from pkmcal.vision.datum import fit_rigid

    rig = open_sim_rig("paper_like")
    rig.camera = camera_for_world(rig.world, board=BoardSpec(print_scale=(1.0, 0.97)), seed=5)
    grid = CircularGrid(80.0, 20.0)
    run_xy_scan(rig, tmp_path / "s", grid, cycles=1, progress=False)
    truth = OracleCompensation(rig.world, directions=(0, 0, 0)).physical_from_command(grid.points)[:, :2]

    def worst(board_scale):
        ex, ey, T = load_xy_maps(tmp_path / "s", board_scale=board_scale, progress=False,
                                 positions_path=tmp_path / "s" / "xy_positions.csv")
        al = fit_rigid(ex.physical[:, :2], truth)
        return np.abs(al.machine_from_board(ex.physical[:, :2]) - truth).max(), T

    raw, T_raw = worst((1.0, 1.0))
    fixed, T_fixed = worst((1.0, 0.97))
    assert raw > 1.0          # ~3 % of 80 mm, less what the rigid alignment absorbs
    assert fixed < 0.05
    # the similarity scale of the datum fit shows the misprint (half of 3 %, averaged over x and y)
    assert T_fixed.scale - T_raw.scale == pytest.approx(0.015, abs=0.004)
    pos = pd.read_csv(tmp_path / "s" / "xy_positions.csv")
    assert {"board_u", "board_v", "machine_x", "machine_y", "flag"} <= set(pos.columns)
    with pytest.raises(ValueError, match="board_scale"):
        load_xy_maps(tmp_path / "s", board_scale=(97.0, 100.0), progress=False)


def test_measurement_does_not_depend_on_the_loose_camera_pose():
    """Ground truth: with the camera mount shaken 10 times harder than the default (2 mm,
    2 degrees at every stop) the spot is located as well as with a rigid mount."""
    import dataclasses

    from pkmcal.sim.camera import CameraSpec
    from pkmcal.drivers.sim import camera_for_world
    from pkmcal.vision.measure import measure_point

    errors = {}
    for label, shift, tilt in (("rigid", 0.0, 0.0), ("loose", 2.0, 2.0)):
        rig = open_sim_rig("paper_like")
        spec = dataclasses.replace(CameraSpec(), jitter_shift=shift, jitter_tilt=tilt)
        cam = camera_for_world(rig.world, camera=spec, seed=11)
        err = []
        for p in CircularGrid(60.0, 30.0).points:
            rig.machine.move_to(p)
            rig.machine.wait_until_stopped()
            laser, led = take_image_pair(rig.machine, cam)
            m = measure_point(laser, led, intrinsics=cam.intrinsics, square=10.0)
            true = np.mod(cam.true_spot_board(), 10.0)
            d = np.abs(m.fraction - true)
            err.append(np.minimum(d, 10.0 - d).max())   # fractions wrap at the square side
        errors[label] = (float(np.mean(err)), float(np.max(err)))
    for label, (mean, mx) in errors.items():
        assert mean < 0.006 and mx < 0.02, errors


def test_a_dim_spot_on_a_black_square_is_found_under_room_light():
    """Ground truth: with a weaker laser and more room light, white squares in the laser
    image outshine a spot on a black square; the LED image predicts the board's share of
    the laser image, and the spot is still found, and found right."""
    from pkmcal.sim.camera import LightSpec
    from pkmcal.drivers.sim import camera_for_world
    from pkmcal.vision.measure import measure_point

    rig = open_sim_rig("paper_like")
    cam = camera_for_world(rig.world, lights=LightSpec(laser_power=0.8, ambient=0.1), seed=3)
    on_black, errs = 0, []
    for p in CircularGrid(30.0, 7.5).points:
        rig.machine.move_to(p)
        rig.machine.wait_until_stopped()
        laser, led = take_image_pair(rig.machine, cam)
        true = cam.true_spot_board()
        on_black += not cam.board.is_white(np.floor(true / 10.0).astype(int))
        m = measure_point(laser, led, intrinsics=cam.intrinsics)
        d = np.abs(m.fraction - np.mod(true, 10.0))
        errs.append(np.minimum(d, 10.0 - d).max())
    assert on_black >= 5
    assert max(errs) < 0.05


def test_xy_scan_killed_with_sigkill_resumes_without_gaps_or_duplicates(tmp_path):
    """A scan killed part-way (SIGKILL, no cleanup) resumes: every stop once, each record
    naming two complete, readable images."""
    import os
    import signal
    import subprocess
    import sys
    import time

    folder = tmp_path / "s"
    script = (
        "from pkmcal.drivers import open_sim_rig\n"
        "from pkmcal.workflow.procedures import run_xy_scan\n"
        "from pkmcal.workspace import CircularGrid\n"
        f"run_xy_scan(open_sim_rig('paper_like'), {str(folder)!r}, CircularGrid(40.0, 15.0), cycles=2,\n"
        "            directions='alternate', progress=False)\n")
    proc = subprocess.Popen([sys.executable, "-c", script])
    records = folder / "records.csv"
    deadline = time.time() + 60
    while time.time() < deadline:
        if records.is_file() and records.read_text().count("\n") > 8:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = Session.load(folder).records()
    assert 0 < len(partial) < GRID.size * 2
    rig = open_sim_rig("paper_like")
    run_xy_scan(rig, folder, GRID, cycles=2, directions="alternate", progress=False, resume=True)
    rec = Session.load(folder).records()
    assert len(rec) == GRID.size * 2
    assert not rec.duplicated(["cycle", "seq"]).any()
    for name in pd.concat([rec["laser_png"], rec["led_png"]]):
        img = cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.shape == (875, 700), name


def test_a_spot_lost_in_room_light_is_refused_not_misplaced():
    """Ground truth: with a laser too weak for the room light, spots on black squares are
    lost in the board's light; the measurement then says so (spot_not_found) instead of
    returning a patch of white square a few mm away."""
    from pkmcal.sim.camera import LightSpec
    from pkmcal.drivers.sim import camera_for_world
    from pkmcal.vision.corners import DetectionFailure
    from pkmcal.vision.measure import measure_point

    rig = open_sim_rig("paper_like")
    cam = camera_for_world(rig.world, lights=LightSpec(laser_power=0.4, ambient=0.12), seed=3)
    refused, errs = 0, []
    for p in CircularGrid(60.0, 10.0).points:
        rig.machine.move_to(p)
        rig.machine.wait_until_stopped()
        laser, led = take_image_pair(rig.machine, cam)
        try:
            m = measure_point(laser, led, intrinsics=cam.intrinsics)
        except DetectionFailure as exc:
            assert exc.reason == "spot_not_found"
            refused += 1
            continue
        d = np.abs(m.fraction - np.mod(cam.true_spot_board(), 10.0))
        errs.append(np.minimum(d, 10.0 - d).max())
    assert refused > 10
    assert max(errs) < 1.0   # never a spot in the wrong place (square side 10 mm)


def test_load_verification_reads_a_run_folder_of_notebook_06(tmp_path):
    """calibration.load_verification: the sessions '<scheme>' and 'xy_<scheme>' of a notebook-06 run."""
    import shutil
    from pathlib import Path

    from pkmcal.workflow.calibration import load_verification, load_xy_maps, load_z_map
    from pkmcal.vision.intrinsics import Intrinsics

    data = Path(__file__).resolve().parents[2] / "data"
    run = tmp_path / "run"
    shutil.copytree(data / "sample_z_session", run / "bilinear")
    shutil.copytree(data / "sample_xy_session", run / "xy_bilinear")
    intr = Intrinsics.load(data / "camera_intrinsics.json")
    z, x, y, datum = load_verification(run, "bilinear", intrinsics=intr)
    ez = load_z_map(data / "sample_z_session")
    ex, ey, d2 = load_xy_maps(data / "sample_xy_session", intrinsics=intr, reprocess=False, progress=False)
    np.testing.assert_array_equal(z.deviation, ez.deviation)
    np.testing.assert_array_equal(x.deviation, ex.deviation)
    np.testing.assert_array_equal(y.deviation, ey.deviation)
    assert datum.scale == d2.scale
    with pytest.raises(FileNotFoundError, match="xy_cubic.*run folder of notebook 06"):
        shutil.copytree(data / "sample_z_session", run / "cubic")
        load_verification(run, "cubic", intrinsics=intr)
