"""The image review of an x-y session: re-measuring a stop, rectifying, drawing, and the review flags."""

import json

import numpy as np
import pytest
from matplotlib.figure import Figure

from pkmcal.workflow.calibration import load_xy_maps
from pkmcal.drivers import open_sim_rig
from pkmcal.workflow.procedures import run_xy_scan
from pkmcal.workflow.review import REVIEW_FORMAT, ReviewFlags, draw_review, rectify, review_point, review_quality
from pkmcal.session import Session
from pkmcal.workspace import CircularGrid
from pkmcal.workflow.xyprocess import load_xy_results, process_xy_session

GRID = CircularGrid(15.0, 10.0)   # 9 points
DARK_STOP = 3                      # 1-based stop whose LEDs stay off


class _LedsStayOff:
    """A Machine whose LEDs do not switch on during one stop (a loose connector)."""

    def __init__(self, inner, stop):
        self.inner, self.stop, self.moves = inner, stop, 0

    def home(self):
        self.inner.home()

    def move_to(self, commanded, *, speed=None):
        self.moves += 1
        self.inner.move_to(commanded, speed=speed)

    def wait_until_stopped(self):
        self.inner.wait_until_stopped()

    def set_output(self, name, value):
        off = name == "leds" and self.moves == self.stop
        self.inner.set_output(name, 0.0 if off else value)

    @property
    def position(self):
        return self.inner.position


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("review") / "xy"
    rig = open_sim_rig("paper_like")
    rig.machine = _LedsStayOff(rig.machine, DARK_STOP)
    run_xy_scan(rig, folder, GRID, cycles=1, directions="alternate", progress=False)
    intr = rig.camera.intrinsics
    process_xy_session(folder, intrinsics=intr, workers=1, progress=False)
    return folder, intr


@pytest.fixture(scope="module")
def dark_point(session):
    rec = Session.load(session[0]).records()
    return int(rec.loc[rec["seq"] == DARK_STOP - 1, "point"].iloc[0])


def _good_point(session_folder, dark):
    res = load_xy_results(session_folder)
    return int(res.loc[(res["flag"] == "") & (res["point"] != dark), "point"].iloc[0])


def test_review_point_measures_like_the_processing(session, dark_point):
    folder, intr = session
    p = _good_point(folder, dark_point)
    r = review_point(folder, p, 0, intrinsics=intr)
    assert r.measurement is not None and r.failure == "" and r.flag == "" and r.reason == ""
    assert r.laser.shape == r.led.shape == (875, 700)
    assert len(r.corners) >= 4 and r.corners.lines is None
    row = r.result
    assert row["point"] == p
    np.testing.assert_allclose(r.measurement.fraction, [row["frac_u"], row["frac_v"]], atol=1e-6)
    q = review_quality(r)
    assert q["n_corners"] == row["n_corners"] and q["flag"] == "" and q["square_colour"] in ("white", "black")
    assert 0 <= q["fraction_u"] < 10 and 0 <= q["fraction_v"] < 10


def test_paper_detector_keeps_its_lines(session, dark_point):
    folder, intr = session
    r = review_point(folder, _good_point(folder, dark_point), 0, intrinsics=intr, detector="paper")
    assert r.measurement is not None and r.measurement.detector == "paper"
    assert r.corners.lines and all(ln.family in (0, 1) for ln in r.corners.lines)
    fig = draw_review(r)
    assert len(fig.axes[1].lines) >= len(r.corners.lines)


def test_the_dark_stop_is_flagged_with_its_reason(session, dark_point):
    folder, intr = session
    r = review_point(folder, dark_point, 0, intrinsics=intr)
    assert r.measurement is None
    assert r.flag == "dark_image" and "dark" in r.reason and r.result["flag"] == "dark_image"
    assert "dark_image" in r.failure
    q = review_quality(r)
    assert q["flag"] == "dark_image" and q["reason"] and np.isnan(q["fraction_u"])
    fig = draw_review(r)
    texts = [t.get_text() for t in fig.axes[2].texts]
    assert any("dark" in t for t in texts), texts
    assert "dark_image" in fig.get_suptitle()


def test_review_without_results_table_still_reports_the_failure(session, dark_point, tmp_path):
    folder, intr = session
    r = review_point(folder, dark_point, 0, intrinsics=intr, results=load_xy_results(folder).iloc[0:0])
    assert r.result == {} and r.flag == "dark_image" and r.reason.startswith("dark_image")


def test_unknown_stop_is_refused(session):
    folder, intr = session
    with pytest.raises(KeyError, match="no stop at grid point 99"):
        review_point(folder, 99, 0, intrinsics=intr)
    with pytest.raises(KeyError, match="cycles"):
        review_point(folder, 0, 3, intrinsics=intr)


def test_draw_review_returns_a_pyplot_free_figure(session, dark_point):
    import matplotlib.pyplot as plt

    folder, intr = session
    before = plt.get_fignums()
    fig = draw_review(review_point(folder, _good_point(folder, dark_point), 0, intrinsics=intr))
    assert isinstance(fig, Figure) and plt.get_fignums() == before
    labels = [ax.get_label() for ax in fig.axes]
    assert labels == ["review:laser", "review:led", "review:rectified"]
    assert [a.get_label() for a in fig.axes[2].child_axes] == ["review:spot"]
    again = draw_review(review_point(folder, _good_point(folder, dark_point), 0, intrinsics=intr), fig=fig)
    assert again is fig and len([a for a in fig.axes if a.get_label() == "review:laser"]) == 1
    fig.canvas.draw()


def test_rectify_puts_the_squares_where_the_homography_says(session, dark_point):
    folder, intr = session
    r = review_point(folder, _good_point(folder, dark_point), 0, intrinsics=intr)
    m = r.measurement
    i, j = m.square_index
    k = 10.0
    win = ((i - 1) * 10.0, (i + 2) * 10.0, (j - 1) * 10.0, (j + 2) * 10.0)
    img, extent = rectify(r.led, m.homography, intrinsics=intr, px_per_mm=k, window=win)
    assert img.shape == (300, 300) and img.dtype == np.uint8
    assert extent == pytest.approx(win)

    def level(u, v):
        col, row = int((u - extent[0]) * k), int((extent[3] - v) * k)
        return float(img[row - 5:row + 5, col - 5:col + 5].mean())

    centre = level((i + 0.5) * 10, (j + 0.5) * 10)
    right = level((i + 1.5) * 10, (j + 0.5) * 10)
    above = level((i + 0.5) * 10, (j + 1.5) * 10)
    diagonal = level((i + 1.5) * 10, (j + 1.5) * 10)
    assert (centre > right) == m.square_is_white and (centre > above) == m.square_is_white
    assert abs(centre - diagonal) < 40 and abs(centre - right) > 80
    # the default window is the whole view
    full, ext = rectify(r.led, m.homography, intrinsics=intr, px_per_mm=2.0)
    assert ext[1] - ext[0] > 25 and ext[3] - ext[2] > 30 and full.shape[0] > 60
    with pytest.raises(ValueError, match="empty"):
        rectify(r.led, m.homography, window=(0, 0, 0, 1))


def test_review_flags_persist_and_feed_the_map(session, dark_point, tmp_path):
    folder = session[0]
    path = tmp_path / "review.json"
    flags = ReviewFlags(path, session=folder)
    assert flags.points == [] and not path.exists()
    good = _good_point(folder, dark_point)
    flags.flag(good, "spot looks smeared")
    flags.flag(good + 1)
    flags.unflag(good + 1)
    data = json.loads(path.read_text())
    assert data["format"] == REVIEW_FORMAT and data["excluded"] == [{"point": good, "note": "spot looks smeared"}]
    again = ReviewFlags(path, session=folder)
    assert again.points == [good] and again.notes == {good: "spot looks smeared"} and len(again) == 1
    base = load_xy_maps(folder, progress=False)[0]
    excl = load_xy_maps(folder, exclude=again.points, progress=False)[0]
    assert excl.usable.sum() == base.usable.sum() - 1 and excl.flags[good] == "excluded"
    with pytest.raises(ValueError, match="reviews the session"):
        ReviewFlags(path, session=tmp_path / "other")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="not a review file"):
        ReviewFlags(bad)
    with pytest.raises(ValueError, match="negative"):
        again.flag(-1)


def test_browser_draws_switches_and_flags_without_a_frontend(session, dark_point, tmp_path):
    from pkmcal.workflow.review import ReviewBrowser

    folder, intr = session
    flags = ReviewFlags(tmp_path / "review.json", session=folder)
    b = ReviewBrowser(folder, flags, intrinsics=intr)
    labels = dict((p, lab) for lab, p in b.point.options)
    assert len(labels) == GRID.size and "dark_image" in labels[dark_point]
    fig = b.show(dark_point)
    assert fig is b.figure and b.review.point == dark_point and b.review.flag == "dark_image"
    assert "dark_image" in b.quality.value
    good = _good_point(folder, dark_point)
    b.point.value = good                       # what the dropdown does: redraws
    assert b.review.point == good and b.review.measurement is not None
    b.detector.value = "paper"
    assert b.review.detector == "paper" and b.review.corners.lines
    b.note.value = "smeared"
    b.leave_out.click()
    assert flags.points == [good] and ReviewFlags(flags.path).notes == {good: "smeared"}
    assert "left out" in dict((p, lab) for lab, p in b.point.options)[good] and str(good) in b.status.value
    assert b.point.value == good
    b.take_back.click()
    assert flags.points == [] and ReviewFlags(flags.path).points == []
