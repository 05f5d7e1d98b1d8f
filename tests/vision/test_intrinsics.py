"""Tests of pkmcal.vision.intrinsics: camera calibration, undistortion and the intrinsics file."""

import json
from pathlib import Path

import numpy as np
import pytest

from pkmcal.sim.camera import CameraSpec, render_calibration_views
from pkmcal.vision.intrinsics import Intrinsics, IntrinsicsError, calibrate_camera, find_chessboard

REAL = Path("/work/shared/realdata/chessboard/Barry-Liang__stereoCalibrate")
PATTERN = (9, 6)
SQUARE = 3.0


@pytest.fixture(scope="module")
def spec():
    return CameraSpec()


@pytest.fixture(scope="module")
def views(spec):
    return render_calibration_views(spec, 14, PATTERN, SQUARE, np.random.default_rng(3))


@pytest.fixture(scope="module")
def calibrated(views):
    return calibrate_camera(views, PATTERN, SQUARE)


def test_render_calibration_views(views, spec):
    assert len(views) == 14
    assert all(v.shape == (spec.height, spec.width) and v.dtype == np.uint8 for v in views)
    assert all(find_chessboard(v, PATTERN) is not None for v in views)
    # varied poses, not one image repeated
    assert len({v.tobytes() for v in views}) == len(views)


def test_calibration_recovers_the_simulated_camera(calibrated, spec):
    c = calibrated
    assert c.rms < 0.5
    assert c.fx == pytest.approx(spec.fx, rel=0.01)
    assert c.fy == pytest.approx(spec.fy, rel=0.01)
    assert c.cx == pytest.approx(spec.cx, rel=0.01)
    assert c.cy == pytest.approx(spec.cy, rel=0.01)
    assert c.dist[0] == pytest.approx(spec.dist[0], abs=0.03)
    assert (c.width, c.height) == (spec.width, spec.height)
    assert len(c.per_view_errors) == len(c.views) == 14
    assert c.rejected == ()


def test_calibration_skips_and_lists_views_without_the_pattern(views):
    blank = np.full_like(views[0], 128)
    c = calibrate_camera([blank, *views[:5], views[0][:400]], PATTERN, SQUARE)
    assert c.views == (1, 2, 3, 4, 5)
    reasons = dict(c.rejected)
    assert set(reasons) == {0, 6}
    assert "not found" in reasons[0]
    assert "size" in reasons[6]


def test_too_few_views(views):
    blank = np.zeros_like(views[0])
    with pytest.raises(ValueError, match=r"found 2 of 3 images") as info:
        calibrate_camera([views[0], blank, views[1]], PATTERN, SQUARE)
    assert "image 1" in str(info.value) and "inner corners" in str(info.value)
    with pytest.raises(ValueError, match="found 0 of 0"):
        calibrate_camera([], PATTERN, SQUARE)


def test_undistort_points_inverts_distort_points(spec):
    intr = spec.intrinsics
    rng = np.random.default_rng(1)
    px = rng.uniform([0, 0], [spec.width, spec.height], (200, 2))
    np.testing.assert_allclose(intr.distort_points(intr.undistort_points(px)), px, atol=1e-5)
    # the centre of distortion does not move; the corners move inward-outward by pixels
    c = np.array([[spec.cx, spec.cy]])
    np.testing.assert_allclose(intr.undistort_points(c), c, atol=1e-9)
    corner = intr.undistort_points([[0.0, 0.0]])
    assert np.linalg.norm(corner - [0.0, 0.0]) > 2.0
    assert intr.undistort_points(np.zeros((0, 2))).shape == (0, 2)


def test_undistort_image_straightens_the_board(views, spec):
    intr = spec.intrinsics
    img = views[0]
    corners = find_chessboard(img, PATTERN)
    straight = find_chessboard(intr.undistort_image(img), PATTERN)
    assert straight is not None
    assert intr.undistort_image(img).shape == img.shape
    np.testing.assert_allclose(straight, intr.undistort_points(corners), atol=0.15)
    with pytest.raises(ValueError, match="700 x 875"):
        intr.undistort_image(img[:100])


def test_save_load_round_trip(calibrated, tmp_path):
    path = calibrated.save(tmp_path / "camera.json")
    back = Intrinsics.load(path)
    np.testing.assert_array_equal(back.K, calibrated.K)
    np.testing.assert_array_equal(back.dist, calibrated.dist)
    assert (back.width, back.height, back.rms) == (calibrated.width, calibrated.height, calibrated.rms)
    assert back.per_view_errors == calibrated.per_view_errors and back.views == calibrated.views
    assert not list(tmp_path.glob("*.tmp"))
    # a spec's intrinsics have no rms
    spec_intr = CameraSpec().intrinsics
    assert Intrinsics.load(spec_intr.save(tmp_path / "spec.json")).rms is None


def _write(tmp_path, data, name="bad.json"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


def test_load_errors_name_the_file_and_the_field(tmp_path):
    good = CameraSpec().intrinsics.to_dict()
    with pytest.raises(IntrinsicsError, match="missing.json' not found"):
        Intrinsics.load(tmp_path / "missing.json")
    with pytest.raises(IntrinsicsError, match=r"bad.json: not valid JSON: .*line 1"):
        Intrinsics.load(_write(tmp_path, "{K: 1"))
    cases = [
        ({k: v for k, v in good.items() if k != "K"}, "missing field 'K'"),
        ({**good, "K": [[1, 0], [0, 1]]}, "field 'K'"),
        ({**good, "K": [[0, 0, 1], [0, 500, 1], [0, 0, 1]]}, "field 'K'"),
        ({**good, "dist": [0.1, 0.2, 0.3]}, "field 'dist'"),
        ({**good, "width": -700}, "field 'width'"),
        ({**good, "height": 875.5}, "field 'height'"),
        ({**good, "rms": "small"}, "field 'rms'"),
        ({**good, "format": "other/9"}, "field 'format'"),
    ]
    for data, message in cases:
        path = _write(tmp_path, data)
        with pytest.raises(IntrinsicsError, match=message) as info:
            Intrinsics.load(path)
        assert str(path) in str(info.value)
    with pytest.raises(IntrinsicsError, match="JSON object"):
        Intrinsics.load(_write(tmp_path, "[1, 2]"))


@pytest.mark.skipif(not REAL.is_dir(), reason=f"real chessboard photos not available ({REAL})")
def test_calibration_on_real_photos():
    files = sorted(REAL.glob("left*.jpg"))
    if len(files) < 3:
        pytest.skip(f"fewer than 3 left*.jpg photos in {REAL}")
    c = calibrate_camera(files, (9, 6), 1.0)
    assert (c.width, c.height) == (640, 512)
    assert len(c.views) >= 3
    assert c.rms < 1.0
    assert 0 < c.cx < c.width and 0 < c.cy < c.height
