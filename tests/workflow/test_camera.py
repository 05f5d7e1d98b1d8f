"""Tests of pkmcal.workflow.camera: the calibration photos through a rig, and the intrinsics with their rig."""

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from pkmcal.vision.intrinsics import Intrinsics, find_chessboard
from pkmcal.workflow.camera import RIG_NOTE, save_intrinsics, take_calibration_photos
from pkmcal.workflow.recordings import recorded_on

PATTERN = (9, 6)


def board_image(offset=(0, 0), square=30, shape=(480, 640)):
    """A flat 10 x 7 chessboard (9 x 6 inner corners) on a white sheet, grey uint8."""
    img = np.full(shape, 235, np.uint8)
    x0, y0 = 60 + offset[0], 60 + offset[1]
    for j in range(PATTERN[1] + 1):
        for i in range(PATTERN[0] + 1):
            if (i + j) % 2 == 0:
                cv2.rectangle(img, (x0 + i * square, y0 + j * square),
                              (x0 + (i + 1) * square - 1, y0 + (j + 1) * square - 1), 20, -1)
    return cv2.GaussianBlur(img, (3, 3), 0.8)


BLANK = np.full((480, 640), 200, np.uint8)


class FakeRig:
    """A camera that returns the given frames in turn, and a machine that records its outputs."""

    def __init__(self, frames, fail_at=None):
        self.frames = list(frames)
        self.outputs = []
        self.grabs = 0
        self.fail_at = fail_at
        self.machine = SimpleNamespace(set_output=lambda name, value: self.outputs.append((name, value)))
        self.camera = SimpleNamespace(grab=self.grab)
        self.name = "bench-delta"
        self.info = {"camera": {"driver": "opencv", "index": 0}}

    def grab(self):
        if self.fail_at is not None and self.grabs == self.fail_at:
            raise OSError("camera unplugged")
        frame = self.frames[self.grabs]
        self.grabs += 1
        return frame


def test_the_board_images_are_found():
    assert find_chessboard(board_image(), PATTERN) is not None and find_chessboard(BLANK, PATTERN) is None


def test_photos_without_the_board_are_taken_again(tmp_path):
    frames = [BLANK, board_image(), board_image((20, 10)), BLANK, board_image((40, 30)), board_image()]
    rig = FakeRig(frames)
    said, slept = [], []
    views = take_calibration_photos(rig, 3, PATTERN, pause=2.5, folder=tmp_path / "views", notify=said.append,
                                    sleep=slept.append)
    assert len(views) == 3 and rig.grabs == 5                 # the last frame is never taken
    assert all(v is f for v, f in zip(views, [frames[1], frames[2], frames[4]]))
    assert rig.outputs == [("leds", 1.0), ("leds", 0.0)]
    assert slept == [2.5] * 5
    assert said[0] == "photo 1 of 3: move the board to a new pose and hold it still (2.5 s)"
    assert sum("not in this photo: once more" in s for s in said) == 2
    files = sorted((tmp_path / "views").glob("*.png"))
    assert [f.name for f in files] == ["view00.png", "view01.png", "view02.png"]
    for f, v in zip(files, views):
        np.testing.assert_array_equal(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), v)


def test_too_few_photos_say_what_to_check_and_switch_the_leds_off():
    rig = FakeRig([BLANK, board_image(), BLANK, BLANK])
    with pytest.raises(RuntimeError, match=r"only 1 of 2 photos showed the whole board .* in 4 tries"):
        take_calibration_photos(rig, 2, PATTERN, pause=0.0, tries=4, sleep=lambda s: None)
    assert rig.outputs[-1] == ("leds", 0.0)
    rig = FakeRig([board_image()] * 3, fail_at=1)
    with pytest.raises(OSError, match="unplugged"):
        take_calibration_photos(rig, 3, PATTERN, pause=0.0, sleep=lambda s: None)
    assert rig.outputs == [("leds", 1.0), ("leds", 0.0)]
    for bad in ({"n_views": 0}, {"n_views": 2.5}, {"pause": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            take_calibration_photos(rig, **{"n_views": 2, "pattern": PATTERN, **bad})


def test_save_intrinsics_names_the_rig(tmp_path):
    intr = Intrinsics([[900.0, 0, 320.0], [0, 900.0, 240.0], [0, 0, 1]], [-0.1, 0.02, 0, 0, 0], 640, 480, rms=0.05)
    sim = save_intrinsics(intr, tmp_path / "sim" / "camera_intrinsics.json")
    assert sim.is_file() and not (sim.parent / RIG_NOTE).exists() and recorded_on(sim) is None
    real = save_intrinsics(intr, tmp_path / "real" / "camera_intrinsics.json", rig=FakeRig([]),
                           rig_file=tmp_path / "bench.toml")
    note = json.loads((real.parent / RIG_NOTE).read_text())
    assert note == {"rig": "bench-delta", "rig_file": str(tmp_path / "bench.toml"),
                    "camera": {"driver": "opencv", "index": 0}}
    assert recorded_on(real) == "bench-delta"          # what notebooks 03 to 06 look for
    loaded = Intrinsics.load(real)
    assert np.array_equal(loaded.K, intr.K) and loaded.rms == intr.rms
