"""Tests of the simulated sheet and scanner (pkmcal.sim.engrave, pkmcal.sim.scanner) and of the scan
processing in pkmcal.vision.engraved (detection accuracy, registration, scanner calibration)."""

import tracemalloc

import numpy as np
import pytest

from pkmcal.workflow.engraving import engraving_fiducials, engraving_grid
from pkmcal.sim.engrave import BurnSpec, MarkSet, SheetSpec, burn_marks, mark_darkness, reference_marks
from pkmcal.sim.scanner import ScannerSpec, reference_target, scan_reference, scan_sheet
from pkmcal.vision.engraved import (EXPECTED_ROTATION, ScanError, ScannerCalibration, calibrate_scanner,
                                    detect_marks, match_marks, register_marks)

SHEET = SheetSpec(size=(120.0, 100.0), offset=(1.5, -1.0), rotation=0.4)


def burns_at(xy, power=1.0, duration=0.05, z=0.0):
    return [{"tcp": np.r_[p, z], "end_tcp": np.r_[p, z], "power": power, "duration": duration, "table_z": 0.0}
            for p in np.asarray(xy, dtype=float)]


def grid_marks(sheet=SHEET, radius=45.0, seed=0, warp=None):
    pts = engraving_grid(4.0, radius, sheet.size, margin=5.0)
    fid = engraving_fiducials(pts)
    xy = np.vstack([pts, fid])
    phys = xy if warp is None else warp(xy)
    durations = [0.05] * len(pts) + [0.4] * len(fid)
    burns = [b | {"duration": d} for b, d in zip(burns_at(phys), durations)]
    return pts, fid, burn_marks(burns, sheet, rng=np.random.default_rng(seed))


def matched_truth_error(det, truth, dpi):
    """(K,) distance [mm] from each true mark centre to the nearest detection."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(det.centers_px).query(truth.centers_px[truth.on_image])
    return d * 25.4 / dpi


# -- the scanner model ------------------------------------------------------------------------------------------

def test_a4_at_1200_dpi_has_the_expected_size():
    assert ScannerSpec().shape == (14031, 9921)
    assert ScannerSpec(dpi=300).shape == (3508, 2480)
    with pytest.raises(ValueError, match="dpi"):
        ScannerSpec(dpi=0)


def test_scan_image_model():
    pts, fid, marks = grid_marks()
    sc = ScannerSpec(dpi=300, area=(100.0, 120.0), placement=(3.0, 4.0), placement_jitter=0.0)
    img, truth = scan_sheet(SHEET, marks, sc, np.random.default_rng(1))
    assert img.dtype == np.uint8 and img.shape == sc.shape
    np.testing.assert_allclose(truth.scan_mm_from_sheet(marks.center), truth.centers_mm)
    np.testing.assert_allclose(truth.centers_px, truth.centers_mm / (25.4 / 300) - 0.5)
    # machine +x runs down the image, +y to the right: the (-x, -y) corner is at the top-left
    c = truth.centers_mm
    x_m = SHEET.machine_from_sheet(marks.center)
    assert np.corrcoef(c[:, 1], x_m[:, 0])[0, 1] > 0.999 and np.corrcoef(c[:, 0], x_m[:, 1])[0, 1] > 0.999
    # marks are dark where the truth says, the paper is white but uneven and noisy, the lid shows at the corner
    r, q = np.round(truth.centers_px[:, 1]).astype(int), np.round(truth.centers_px[:, 0]).astype(int)
    paper = img[100:200, 100:200].astype(float)                    # on the sheet, outside the grid
    assert np.all(img[r, q] < np.median(paper) - 60)
    assert 215 < np.median(paper) < 240 and 1.0 < paper.std() < 6.0
    lid = img[2:25, 2:25].astype(float)                            # the sheet's corner lies at (3, 4) mm
    assert np.median(lid) < np.median(paper) - 10
    # a second scan of the same sheet: same marks, other noise
    img2, truth2 = scan_sheet(SHEET, marks, sc, np.random.default_rng(2), placement=(0.0, (3.0, 4.0)))
    assert not np.array_equal(img, img2)


def test_upside_down_turns_the_sheet_on_the_glass():
    _, _, marks = grid_marks()
    sc = ScannerSpec(dpi=150, area=(100.0, 120.0))
    _, up = scan_sheet(SHEET, marks, sc, np.random.default_rng(1), placement=(0.0, (0.0, 0.0)))
    _, down = scan_sheet(SHEET, marks, sc, np.random.default_rng(1), upside_down=True, placement=(0.0, (0.0, 0.0)))
    D = sc.distortion
    flipped = (np.array([SHEET.size[1], SHEET.size[0]]) - np.linalg.solve(D, up.centers_mm.T).T) @ D.T
    np.testing.assert_allclose(down.centers_mm, flipped, atol=1e-9)
    assert down.upside_down and down.rotation == 180.0


def test_burn_model():
    spec = BurnSpec()
    sheet = SheetSpec()
    m = burn_marks(burns_at([[0.0, 0.0]] * 400), sheet, spec, np.random.default_rng(0))
    d = 2 * m.radius
    assert abs(np.median(d) - spec.diameter) < 0.01 and 0.003 < d.std() < 0.03
    # more dose, bigger; defocus widens the beam; too little dose leaves no mark
    big = burn_marks(burns_at([[0.0, 0.0]], duration=0.4), sheet, BurnSpec(power_jitter=0), None)
    assert 1.4 < 2 * big.radius[0] / spec.diameter < 1.8
    far = burn_marks(burns_at([[0.0, 0.0]], z=3.0), sheet, BurnSpec(power_jitter=0), None)
    assert far.width[0] > 1.2 * spec.waist
    assert len(burn_marks(burns_at([[0.0, 0.0]], duration=0.01), sheet, spec, None)) == 0
    # a burn while moving leaves a row of dots along the path
    moving = [{"tcp": np.array([0.0, 0.0, 0.0]), "end_tcp": np.array([1.0, 0.0, 0.0]), "power": 1.0,
               "duration": 0.5, "table_z": 0.0}]
    row = burn_marks(moving, sheet, spec, None)
    path = sheet.machine_from_sheet(row.center)
    assert len(row) > 5 and np.ptp(path[:, 0]) > 0.8 and np.ptp(path[:, 1]) < 1e-9
    # the outline is irregular but the darkness centroid stays at the beam axis
    yy, xx = np.mgrid[-0.4:0.4:161j, -0.4:0.4:161j]
    k = int(np.argmax(np.abs(m.harmonics).sum(axis=(1, 2))))
    dk = mark_darkness(m, k, xx, yy)
    assert abs((dk * xx).sum() / dk.sum()) < 2e-3 and abs((dk * yy).sum() / dk.sum()) < 2e-3
    assert mark_darkness(m, np.array([k, k]), np.stack([xx, xx]), np.stack([yy, yy])).shape == (2,) + xx.shape


def test_full_size_render_stays_in_uint8_and_float32_strips():
    pts, fid, marks = grid_marks(SheetSpec(), radius=60.0)
    sc = ScannerSpec(dpi=600)
    tracemalloc.start()
    img, _ = scan_sheet(SheetSpec(), marks, sc, np.random.default_rng(0))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert img.shape == (7016, 4961)
    # the image itself plus float32 strips and the coarse texture: a float64 copy alone would be 8x
    assert peak < 2.5 * img.nbytes, peak / img.nbytes


# -- detection and registration ------------------------------------------------------------------------------------

@pytest.mark.parametrize("dpi", [600])
def test_detection_accuracy_against_truth(dpi):
    pts, fid, marks = grid_marks()
    sc = ScannerSpec(dpi=dpi, area=(100.0, 120.0))
    img, truth = scan_sheet(SHEET, marks, sc, np.random.default_rng(3))
    det = detect_marks(img, dpi)
    assert len(det) == len(marks)
    err = matched_truth_error(det, truth, dpi)
    assert err.mean() < 0.005 and err.max() < 0.02
    assert np.all((det.diameter_mm > 0.2) & (det.diameter_mm < 0.7)) and np.all(det.elongation < 1.7)


def test_detection_at_1200_dpi_on_a_small_region():
    sheet = SheetSpec(size=(60.0, 40.0), offset=(0.0, 0.0), rotation=0.3)
    pts = engraving_grid(4.0, 25.0, sheet.size, margin=4.0)
    marks = burn_marks(burns_at(pts), sheet, rng=np.random.default_rng(7))
    sc = ScannerSpec(dpi=1200, area=(40.0, 60.0))
    img, truth = scan_sheet(sheet, marks, sc, np.random.default_rng(8))
    det = detect_marks(img, 1200)
    assert len(det) == len(marks)
    err = matched_truth_error(det, truth, 1200)
    assert err.mean() < 0.004 and np.percentile(err, 95) < 0.008, (err.mean(), err.max())


def test_detection_input_errors():
    img = np.full((200, 200), 230, np.uint8)
    with pytest.raises(ScanError, match="dpi must be a positive"):
        detect_marks(img, -300)
    with pytest.raises(ScanError, match="dpi must be"):
        detect_marks(img, "high")
    with pytest.raises(ScanError, match="greyscale"):
        detect_marks(np.zeros((10, 10, 2), np.uint8), 300)
    with pytest.raises(ScanError, match="dtype float"):
        detect_marks(img.astype(float), 300)
    with pytest.raises(ScanError, match="mark_size"):
        detect_marks(img, 300, mark_size=(1.0, 0.5))
    colour = np.dstack([img] * 3)
    assert len(detect_marks(colour, 300)) == 0
    assert len(detect_marks((img.astype(np.uint16) * 257), 300)) == 0


def test_registration_recovers_a_known_pose_and_scale():
    rng = np.random.default_rng(0)
    p = engraving_grid(4.0, 60.0)
    ang, t, sx, sy = EXPECTED_ROTATION + 0.7, np.array([120.0, -80.0]), 1.002, 0.97
    a = np.radians(ang)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    view = (p * [sx, sy]) @ R.T + t + rng.normal(0, 0.002, p.shape)
    rep, measured = register_marks(p, view)
    assert abs(rep.rotation_deg - 0.7) < 1e-3
    assert abs(rep.sx - sx) < 1e-4 and abs(rep.sy - sy) < 1e-4 and abs(rep.skew) < 1e-4
    # the rigid fit keeps the scale error in the deviations: y shrinks towards the centroid
    dev = p - measured
    slope = np.polyfit(p[:, 1], dev[:, 1], 1)[0]
    assert abs(slope - (1 - sy)) < 1e-3
    rep0, m0 = register_marks(p, p @ R.T + t)
    np.testing.assert_allclose(m0, p, atol=1e-9)
    np.testing.assert_allclose(rep0.translation, t, atol=1e-9)


def test_matching_survives_errors_larger_than_half_the_spacing():
    """A smooth error field of up to 3 mm (the uncalibrated machine) on a 4 mm grid."""
    p = engraving_grid(4.0, 60.0)
    fid = engraving_fiducials(p)

    def warp(xy):
        return xy + np.column_stack([3.0 * np.sin(xy[:, 1] / 40.0), 2.5 * np.cos(xy[:, 0] / 35.0)])

    allp = warp(np.vstack([p, fid]))
    a = np.radians(EXPECTED_ROTATION + 0.4)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    view = allp @ R.T + [100.0, -150.0]
    scan = view * [1.0, -1.0]
    order = np.random.default_rng(1).permutation(len(scan))
    m = match_marks(scan[order], p, fid)
    inv = np.argsort(order)
    np.testing.assert_array_equal(m.index, inv[:len(p)])
    np.testing.assert_array_equal(m.fiducial_index, inv[len(p):])
    assert m.registration.n_missing == 0 and m.registration.n_extra == 0


def test_scale_error_of_the_machine_shows_in_sx_sy():
    pts, fid, marks = grid_marks(warp=lambda xy: xy * [1.0, 0.97])
    sc = ScannerSpec(dpi=300, area=(100.0, 120.0))
    img, _ = scan_sheet(SHEET, marks, sc, np.random.default_rng(3))
    m = match_marks(detect_marks(img, 300), pts, fid)
    assert abs(m.registration.sy - 0.97) < 2e-3 and abs(m.registration.sx - 1.0) < 2e-3


# -- scanner calibration -------------------------------------------------------------------------------------------

def test_calibrate_scanner_recovers_its_distortion():
    sc = ScannerSpec(dpi=300, scale=(1.0008, 0.9991), skew=0.05)
    img, ref, _ = scan_reference(sc, np.random.default_rng(0))
    cal = calibrate_scanner(img, ref, 300)
    np.testing.assert_allclose(cal.matrix, sc.distortion, atol=3e-5)
    assert abs(cal.skew - 0.05) < 3e-3 and cal.n_points == len(ref) and cal.rms < 0.003
    np.testing.assert_allclose(cal.distort(cal.correct([[10.0, 20.0]])), [[10.0, 20.0]])


def test_scanner_calibration_removes_the_scanner_scale_error():
    sc = ScannerSpec(dpi=300, area=(100.0, 120.0), scale=(1.001, 0.999), skew=0.04)
    pts, fid, marks = grid_marks()
    img, _ = scan_sheet(SHEET, marks, sc, np.random.default_rng(3))
    det = detect_marks(img, 300)
    raw = match_marks(det, pts, fid).registration
    # the sheet lies turned a quarter turn: the carriage axis (sy of the scanner) is the machine's x
    assert abs(raw.sx - 0.999) < 3e-4 and abs(raw.sy - 1.001) < 3e-4
    ref_img, ref, _ = scan_reference(sc, np.random.default_rng(4), shape=(10, 8))
    cal = calibrate_scanner(ref_img, ref, 300)
    fixed = match_marks(det, pts, fid, scanner_calibration=cal).registration
    assert fixed.scanner_calibrated and not raw.scanner_calibrated
    assert abs(fixed.sx - 1) < 2e-4 and abs(fixed.sy - 1) < 2e-4 and abs(fixed.skew) < 2e-4


def test_scanner_calibration_errors_and_file(tmp_path):
    sc = ScannerSpec(dpi=300, area=(100.0, 120.0))
    img, ref, _ = scan_reference(sc, np.random.default_rng(0), shape=(10, 8))
    bent = ref.copy()
    bent[3] += [0.5, 0.0]
    with pytest.raises(ScanError, match=r"square lattice.*point 3"):
        calibrate_scanner(img, bent, 300)
    with pytest.raises(ScanError, match="dots"):
        calibrate_scanner(np.full((500, 400), 230, np.uint8), ref, 300)
    with pytest.raises(ScanError, match="reference_points_mm"):
        calibrate_scanner(img, ref[:4], 300)
    cal = calibrate_scanner(img, ref, 300)
    path = tmp_path / "scanner.json"
    cal.save(path)
    back = ScannerCalibration.load(path)
    np.testing.assert_allclose(back.matrix, cal.matrix)
    assert back.dpi == 300
    (tmp_path / "bad.json").write_text('{"format": "pkmcal-scanner-calibration", "dpi": 300}')
    with pytest.raises(ValueError, match=r"bad.json.*'matrix'"):
        ScannerCalibration.load(tmp_path / "bad.json")
    (tmp_path / "junk.json").write_text("{nope")
    with pytest.raises(ValueError, match="junk.json"):
        ScannerCalibration.load(tmp_path / "junk.json")
    with pytest.raises(FileNotFoundError, match="absent.json"):
        ScannerCalibration.load(tmp_path / "absent.json")
    # a calibration at another resolution is refused
    pts, fid, marks = grid_marks()
    scan, _ = scan_sheet(SHEET, marks, ScannerSpec(dpi=150, area=(100.0, 120.0)), np.random.default_rng(0))
    with pytest.raises(ScanError, match="calibration was made at 300 dpi"):
        match_marks(detect_marks(scan, 150), pts, fid, scanner_calibration=cal)


def test_reference_target_and_marks():
    ref = reference_target(5.0, (4, 3))
    assert ref.shape == (12, 2) and ref.max(axis=0).tolist() == [15.0, 10.0]
    m = reference_marks(ref, diameter=0.5)
    assert isinstance(m, MarkSet) and np.allclose(2 * m.radius, 0.5) and not m.harmonics.any()
