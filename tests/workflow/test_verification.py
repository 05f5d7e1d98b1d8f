"""Tests of pkmcal.workflow.verification: the indicator, camera-laser and engraving verifications side by side."""

import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.figure import Figure

from pkmcal.drivers import open_sim_rig
from pkmcal.errormap import ErrorMap, table2_frame
from pkmcal.export.table2 import PAPER_TABLE2_FULL
from pkmcal.sim import OracleCompensation
from pkmcal.sim.engrave import SheetSpec
from pkmcal.sim.scanner import ScannerSpec
from pkmcal.vision.datum import RigidTransform
from pkmcal.vision.intrinsics import Intrinsics
from pkmcal.workflow.calibration import table2_rows
from pkmcal.workflow.engraving import engraving_grid, verify_by_engraving
from pkmcal.workflow.verification import (SchemeVerification, VerificationRuns, beside_paper, camera_laser_agreement,
                                          command_checks, deviation_summary, fiducial_window, mark_closeup,
                                          registration_table, row_stripes, sheet_summary, uniform_scale_model,
                                          verification_rows, verify_scheme)
from pkmcal.workspace import CircularGrid

DATA = Path(__file__).resolve().parents[2] / "data"


def emap(direction, xy, deviation, flags=None):
    """An ErrorMap on the points xy (N, 2) [mm] with one reading per point."""
    xy = np.asarray(xy, dtype=float)
    n = len(xy)
    return ErrorMap(direction, np.column_stack([xy, np.zeros(n)]), np.asarray(deviation, dtype=float),
                    np.zeros(n), np.ones(n, dtype=int), np.zeros(n, dtype=int),
                    np.array([""] * n if flags is None else flags, dtype=object))


def sheet(points, dx, dy, **registration):
    """Enough of an EngravingResult for the functions that read its maps and registration."""
    ex, ey = emap("x", points, dx), emap("y", points, dy)
    reg = SimpleNamespace(**{"sx": 1.0, "sy": 1.0, **registration})
    stats = {"x": ex.stats(), "y": ey.stats()}
    return SimpleNamespace(nominal=np.asarray(points, dtype=float), error_x=ex, error_y=ey, registration=reg,
                           stats=lambda: stats,
                           table2_rows=lambda stage, scheme: [{"setup": "engraving", "direction": a, "stage": stage,
                                                               "scheme": scheme, **s} for a, s in stats.items()])


@pytest.fixture(scope="module")
def engraved():
    """One small uncompensated sheet of paper_like, engraved, scanned at 300 dpi and processed (full-size preview)."""
    rig = open_sim_rig("paper_like", seed=4)
    return verify_by_engraving(rig, None, dpi=300, seed=2, radius=40.0, sheet=SheetSpec(), scanner=ScannerSpec(),
                               preview_height=10**6)


def test_sheet_summary_and_registration_table(engraved):
    n = len(engraved.nominal)
    s = sheet_summary({"before": engraved, "again": engraved})
    assert list(s.columns) == ["before", "again"]
    assert s.loc["marks found", "before"] == n + 3 and s.loc["grid points matched", "before"] == n
    assert s.loc["missing", "before"] == 0 and s.loc["extra", "before"] == 0
    assert s.loc["scan [px]", "before"] == "x".join(str(v) for v in engraved.detection.shape)
    assert s.loc["machine time of the job [min]", "before"] == round(engraved.timings["machine_time_s"] / 60, 1)
    without = SimpleNamespace(**{**vars(engraved), "timings": {"process_s": 1.234}})   # a real scan: no machine time
    assert "machine time of the job [min]" not in sheet_summary({"real": without}).index
    r = registration_table({"before": engraved})
    rep = engraved.registration
    assert "rigid" not in r.index and r.loc["sy", "before"] == rep.sy and r.loc["n_points", "before"] == n
    assert r.loc["translation", "before"] == f"({rep.translation[0]:.2f}, {rep.translation[1]:.2f})"
    assert r.loc["(sx - 1), (sy - 1) [%]", "before"] == f"({100 * (rep.sx - 1):+.3f}, {100 * (rep.sy - 1):+.3f})"


def test_mark_closeup_shows_the_dot_next_to_the_L(engraved):
    col, row, size = fiducial_window(engraved, 4.0)
    L_px = engraved.detection.centers_px[engraved.match.fiducial_index]
    np.testing.assert_allclose([col + size / 2, row + size / 2], L_px.mean(axis=0))
    assert size == pytest.approx(2 * 3.2 * 4.0 * 300 / 25.4)
    assert engraved.preview.shape == tuple(engraved.detection.shape)          # the full scan
    fig, mark = mark_closeup(engraved, engraved.preview, 4.0, label="before")
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    assert fig.axes[0].get_title() == "before: the corner with the L (300 dpi)"
    j = int(mark.name.split()[-1])
    k = engraved.match.index[j]
    np.testing.assert_allclose(engraved.nominal[j], engraved.fiducials[0] - 2.0)   # the L's cell's lower-left corner
    assert mark["diameter [mm]"] == round(float(engraved.detection.diameter_mm[k]), 3)
    assert mark["Δx_v, Δy_v of this point [mm]"] == (f"({engraved.error_x.deviation[j]:.3f}, "
                                                    f"{engraved.error_y.deviation[j]:.3f})")
    assert len(fig.axes[0].images[0].get_array()) == int(size)               # the window, at full resolution


def test_camera_laser_agreement_takes_out_a_rigid_datum_offset():
    grid = CircularGrid(60.0, 10.0).points[:, :2]
    p = engraving_grid(4.0, 50.0)

    def field(xy):        # a smooth error field [mm], bilinear-friendly
        return np.column_stack([0.3 + 8e-3 * xy[:, 0] - 4e-3 * xy[:, 1], -0.2 + 4e-3 * xy[:, 0] + 1e-2 * xy[:, 1]])

    ex, ey = emap("x", grid, field(grid)[:, 0]), emap("y", grid, field(grid)[:, 1])
    # the engraving sees the same machine from another datum: its measured positions p - ev are the
    # camera-laser ones p - field moved rigidly by -0.05 deg and (0.05, -0.03) mm
    a = np.radians(-0.05)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    phys_cl = p - field(p)
    phys_ev = (phys_cl - [0.05, -0.03]) @ R          # R^T (phys_cl - t)
    res = sheet(p, *(p - phys_ev).T)
    table, offset = camera_laser_agreement(res, ex, ey)
    assert isinstance(offset, RigidTransform)
    assert offset.rotation == pytest.approx(-0.05, abs=1e-4)
    np.testing.assert_allclose(offset.translation, (0.05, -0.03), atol=1e-4)
    assert list(table.columns) == ["x", "y"]
    assert table.loc["... less a rigid datum offset [mm]"].max() < 1e-4
    assert table.loc["RMS of the difference [mm]"].min() > 0.02
    assert table.loc["correlation"].min() > 0.95
    np.testing.assert_allclose(table.loc["RMS of the camera-laser map there [mm]"],
                               np.sqrt(np.mean(field(p) ** 2, axis=0)), rtol=1e-3)
    # a missing mark leaves its point out
    dev = res.error_x.deviation.copy()
    dev[3] = np.nan
    t2, _ = camera_laser_agreement(sheet(p, dev, res.error_y.deviation), ex, ey)
    assert np.isfinite(t2.to_numpy()).all()


def test_row_stripes_separates_the_row_parity():
    p = engraving_grid(4.0, 50.0)
    rows = np.searchsorted(np.unique(p[:, 1]), p[:, 1])
    dx = np.where(rows % 2 == 0, 0.02, -0.01)           # backlash: the +x rows sit apart from the -x rows
    t = row_stripes({"after": sheet(p, dx, np.full(len(p), 0.005))}, ring_edges=(0.0, 30.0), radius=50.0)
    s = t["after"]
    assert s["mean Δx_v, even rows (+x) [mm]"] == pytest.approx(0.02)
    assert s["mean Δx_v, odd rows (-x) [mm]"] == pytest.approx(-0.01)
    assert s["even - odd [mm]"] == pytest.approx(0.03)
    assert s["mean |Δx_v - row-parity mean| [mm]"] == pytest.approx(0.0, abs=1e-15)
    assert s["even - odd in y [mm]"] == pytest.approx(0.0, abs=1e-15)
    assert list(t.index[-2:]) == ["mean |Δx_v|, |Δy_v|, r in [0, 30] mm", "mean |Δx_v|, |Δy_v|, r in [30, 50] mm"]
    r = np.hypot(*p.T)
    inner = r < 30
    assert s.iloc[-2] == f"({np.abs(dx[inner]).mean():.4f}, 0.0050)"
    assert s.iloc[-1] == f"({np.abs(dx[~inner]).mean():.4f}, 0.0050)"
    with pytest.raises(ValueError, match="increasing"):
        row_stripes({}, ring_edges=(50.0, 30.0))


def test_misprint_summaries():
    s = deviation_summary({"mean_abs": 0.1, "max_abs": 0.3}, {"mean_abs": 0.2, "max_abs": 0.4}, 0.97)
    assert list(s.values()) == [0.1, 0.2, 0.3, 0.4, 0.97]
    p = engraving_grid(4.0, 127.49)
    y_rel = p[:, 1] - p[:, 1].mean()
    eps = 0.03
    bad = sheet(p, np.zeros(len(p)), eps * y_rel, sy=1 - eps)      # a board 3 % short: Δy_v = ε (y - ȳ)
    m = uniform_scale_model(p, sheet=bad)
    assert m["mean |y - ȳ| of the grid [mm]"] == pytest.approx(np.abs(y_rel).mean())
    assert m["|sy - 1| of the misprinted sheet [%]"] == pytest.approx(3.0)
    predicted = m["predicted mean |Δŷ_v| = |sy - 1| · mean |y - ȳ| [mm]"]
    assert predicted == pytest.approx(m["measured mean |Δŷ_v| [mm]"])
    mean_paper, max_paper = PAPER_TABLE2_FULL[("engraving", "y", "after")]
    assert m["the paper's mean |Δŷ_v| [mm]"] == mean_paper
    assert m["uniform y scale error giving the paper's max [%]"] == pytest.approx(100 * max_paper / np.abs(y_rel).max())
    mx = uniform_scale_model(p, axis="x", paper=(0.1, 0.2))
    assert len(mx) == 6 and mx["the paper's mean |Δx̂_v| [mm]"] == 0.1
    with pytest.raises(ValueError, match="axis"):
        uniform_scale_model(p, axis="z")


def test_command_checks():
    class Shift:
        def command_from_physical(self, targets):
            return np.asarray(targets) + [0.3, -0.4, 0.0]

    targets = np.column_stack([engraving_grid(4.0, 50.0), np.zeros(len(engraving_grid(4.0, 50.0)))])
    t = command_checks({"shift": Shift()}, targets)
    assert t.loc["largest correction [mm]", "shift"] == pytest.approx(0.5)
    assert t.loc["mean correction [mm]", "shift"] == pytest.approx(0.5)
    assert t.loc["largest command radius [mm]", "shift"] == pytest.approx(
        np.hypot(targets[:, 0] + 0.3, targets[:, 1] - 0.4).max())
    assert t.loc["z of the commands [mm]", "shift"] == "0.000 to 0.000"


def test_table2_rows_and_beside_paper():
    xy = CircularGrid(30.0, 10.0).points[:, :2]
    z, x, y = (emap(d, xy, np.linspace(-0.5, 0.5, len(xy)) * k) for k, d in ((1, "z"), (2, "x"), (3, "y")))
    after = {name: SchemeVerification(emap("z", xy, z.deviation / f), emap("x", xy, x.deviation / f),
                                      emap("y", xy, y.deviation / f), RigidTransform(0.0, (0.0, 0.0)))
             for name, f in (("cubic", 10.0), ("bilinear", 20.0))}
    before_sheet = sheet(xy, x.deviation, y.deviation)
    rows = verification_rows((z, x, y), before_sheet, after, {"bilinear": sheet(xy, x.deviation / 30, y.deviation)})
    table = table2_frame(rows)
    assert len(table) == 3 + 2 + 2 * 3 + 2
    assert rows[0] == table2_rows(z, "before", "none")
    assert list(table["setup"]) == (["indicator", "camera_laser", "camera_laser", "engraving", "engraving"]
                                    + ["indicator", "camera_laser", "camera_laser"] * 2 + ["engraving"] * 2)
    assert list(table["scheme"][5:]) == ["cubic"] * 3 + ["bilinear"] * 5
    assert table["mean_abs"].iloc[5] == pytest.approx(z.stats()["mean_abs"] / 10)
    tidy = beside_paper(table)
    for _, r in tidy.iterrows():
        assert (r["paper mean_abs"], r["paper max_abs"]) == PAPER_TABLE2_FULL[(r.setup, r.direction, r.stage)]
    np.testing.assert_allclose(tidy["ours / paper (mean)"], tidy["mean_abs"] / tidy["paper mean_abs"])
    assert list(tidy.columns[:len(table.columns)]) == list(table.columns)
    with pytest.raises(KeyError):
        beside_paper(table, paper={})


def test_verify_scheme_measures_once_or_reads_notebook_06(tmp_path):
    rig = open_sim_rig("paper_like", seed=6)
    comp = OracleCompensation(rig.world, directions=(0.0, 0.0, 0.0))
    intrinsics = Intrinsics.load(DATA / "camera_intrinsics.json")
    grid = CircularGrid(20.0, 20.0)
    runs = VerificationRuns({"oracle": comp}, rig=rig, z_grid=grid, xy_grid=grid, work=tmp_path / "work",
                            intrinsics=intrinsics)
    assert "oracle" in runs and "cubic" not in runs and list(runs) == ["oracle"] and len(runs) == 1
    assert runs.done == {}                             # asking which schemes there are verifies nothing
    v = runs["oracle"]
    assert isinstance(v, SchemeVerification) and runs["oracle"] is v and list(runs.done) == ["oracle"]
    assert len(v.z.points) == grid.size and v.xy == (v.x, v.y)
    assert v.z.stats()["mean_abs"] < 0.01 and v.x.stats()["mean_abs"] < 0.05
    assert sorted(p.name for p in (tmp_path / "work").iterdir()) == ["verify_xy_oracle", "verify_z_oracle"]
    with pytest.raises(KeyError, match="'cubic'"):
        runs["cubic"]
    # the same sessions laid out as a notebook-06 run folder are read back, not measured again
    run06 = tmp_path / "06_run"
    run06.mkdir()
    shutil.copytree(tmp_path / "work" / "verify_z_oracle", run06 / "oracle")
    shutil.copytree(tmp_path / "work" / "verify_xy_oracle", run06 / "xy_oracle")
    read = verify_scheme("oracle", run_folder=run06, intrinsics=intrinsics)
    np.testing.assert_array_equal(read.z.deviation, v.z.deviation)
    np.testing.assert_allclose(read.x.deviation, v.x.deviation, atol=1e-7)   # the results table keeps 9 digits
    np.testing.assert_allclose(read.y.deviation, v.y.deviation, atol=1e-7)
    assert read.datum.rotation == pytest.approx(v.datum.rotation, abs=1e-6)
    with pytest.raises(FileNotFoundError, match="'cubic'"):
        verify_scheme("cubic", run_folder=run06)
    with pytest.raises(ValueError, match="VERIFY_06"):
        verify_scheme("oracle", comp)                   # a real machine: nothing to read, nothing to move
    with pytest.raises(ValueError, match="z_grid, xy_grid, work"):
        verify_scheme("oracle", comp, rig=rig)
