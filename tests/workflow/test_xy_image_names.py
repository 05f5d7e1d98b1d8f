"""process_xy_session checks the image names of a whole session folder by folder (issue 14, speed).

A folder is resolved once and each file in it only looked at (is it itself a symbolic link?);
these tests hold that shortcut to what Session.file decides for every name: a file that is a
symbolic link out of the session is refused naming its line and column, one that points inside
is processed, a missing file or an unusual name is flagged, not refused. On the 9-pair sample
of data/sample_xy_images (copied).
"""

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pkmcal.session import OutsideSessionError
from pkmcal.workflow.xyprocess import process_xy_session

SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample_xy_images"


@pytest.fixture
def folder(tmp_path):
    dst = tmp_path / "xy"
    shutil.copytree(SAMPLE, dst)
    (dst / "xy_results.csv").unlink()
    return dst


def _set_name(folder, line, column, name):
    lines = (folder / "records.csv").read_text().split("\n")
    header = lines[0].split(",")
    fields = lines[line - 1].split(",")
    fields[header.index(column)] = name
    lines[line - 1] = ",".join(fields)
    (folder / "records.csv").write_text("\n".join(lines))


def test_an_image_file_that_links_out_of_the_session_is_refused(folder, tmp_path):
    image = folder / "images" / "c00" / "p00002_led.png"
    outside = tmp_path / "elsewhere.png"
    shutil.copy(image, outside)
    image.unlink()
    image.symlink_to(outside)
    with pytest.raises(OutsideSessionError, match="symbolic link") as err:
        process_xy_session(folder, workers=1, progress=False, write=False)
    assert str(err.value).startswith(f"{folder / 'records.csv'}: line 4, column 'led_png': ")
    assert not (folder / "xy_results.csv").exists()


def test_links_inside_missing_files_and_unusual_names_are_processed_or_flagged(folder):
    ref = process_xy_session(SAMPLE, workers=1, progress=False, write=False)
    images = folder / "images" / "c00"
    (images / "p00001_laser.png").unlink()
    (images / "p00001_laser.png").symlink_to(images / "p00003_laser.png")       # inside: processed
    (images / "p00004_led.png").unlink()                                        # missing: flagged
    shutil.copy(images / "p00005_led.png", images / "p 5 led.png")
    _set_name(folder, 5, "led_png", "images/c00/p 5 led.png")                  # a space: checked in full
    _set_name(folder, 8, "laser_png", "images/c00/./p00006_laser.png")
    got = process_xy_session(folder, workers=1, progress=False, write=False)
    flags = dict(zip(got["point"], got["flag"]))
    assert flags[4] == "corrupt_image" and "p00004_led.png" in got.loc[got["point"] == 4, "reason"].item()
    same = [p for p in ref["point"] if p not in (1, 4)]
    for p in same:
        a, b = ref.loc[ref["point"] == p].iloc[0], got.loc[got["point"] == p].iloc[0]
        assert a["flag"] == b["flag"], p
        assert a["flag"] or (a["frac_u"], a["frac_v"]) == (b["frac_u"], b["frac_v"]), p
    assert (ref["flag"] == "").sum() >= 6 and flags[1] == "" and flags[5] == "" and flags[6] == ref.set_index("point")["flag"][6]


def test_colour_pngs_are_converted_to_grey_as_the_camera_driver_does(folder):
    # A colour image pair written by another tool (BGR): processed through the same BGR-to-grey
    # conversion as a colour camera's frames, not by its first (blue) channel. Here the blue channel
    # is the negative of the picture, so the first channel alone would find no spot.
    images = folder / "images" / "c00"
    for kind in ("laser", "led"):
        p = images / f"p00002_{kind}.png"
        g = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert g.ndim == 2
        cv2.imwrite(str(p), np.dstack([255 - g, g, g]))
    ref = process_xy_session(SAMPLE, workers=1, progress=False, write=False).set_index("point").loc[2]
    got = process_xy_session(folder, workers=1, progress=False, write=False).set_index("point").loc[2]
    assert ref["flag"] == "" and got["flag"] == "", got["reason"]
    assert abs(got["frac_u"] - ref["frac_u"]) < 0.01 and abs(got["frac_v"] - ref["frac_v"]) < 0.01   # [mm]
    assert got["square_white"] == ref["square_white"]
