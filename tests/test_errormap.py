"""Tests of pkmcal.errormap: aggregation of raw z readings, flags, files and Table II frames."""

import numpy as np
import pandas as pd
import pytest

from pkmcal.errormap import TABLE2_COLUMNS, ErrorMap, deviation_stats, table2_frame, z_error_map

POINTS = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [-10.0, 0.0, 0.0], [0.0, -10.0, 0.0]])


def records(rows):
    """rows: (phase, point, reading) -> a records frame like a session's."""
    return pd.DataFrame([{"phase": ph, "cycle": -1 if ph == "datum" else 0, "point": p, "reading": r}
                         for ph, p, r in rows])


def datum(value=5.0, n=4):
    return [("datum", 0, value)] * n


def test_sign_convention_larger_reading_is_positive_deviation():
    """Pushed in further than at the datum = the tool is lower = the command must go up (eq. 7)."""
    m = z_error_map(records(datum(5.0) + [("scan", 1, 5.25), ("scan", 2, 4.8), ("scan", 0, 5.0)]), POINTS[:3])
    assert m.direction == "z"
    np.testing.assert_allclose(m.deviation, [0.0, 0.25, -0.2], atol=1e-12)
    assert m.meta["datum_reading"] == pytest.approx(5.0)
    assert m.meta["datum_touches"] == 4


def test_mean_over_cycles_and_spread():
    rows = datum(5.0) + [("scan", 1, 5.1), ("scan", 1, 5.3), ("scan", 2, 4.9)]
    m = z_error_map(records(rows), POINTS[:3])
    assert m.deviation[1] == pytest.approx(0.2)
    assert m.spread[1] == pytest.approx(np.std([5.1, 5.3], ddof=1))
    assert m.spread[2] == 0.0
    np.testing.assert_array_equal(m.count, [0, 2, 1])


def test_planted_outlier_is_flagged_and_ignored():
    rows = datum(5.0) + [("scan", 1, v) for v in (5.101, 5.100, 5.102, 5.099, 5.100, 5.900)]
    rows += [("scan", 2, v) for v in (4.95, 4.951, 4.949)]
    m = z_error_map(records(rows), POINTS[:3])
    assert m.flags[1] == "outlier"
    assert m.rejected[1] == 1 and m.count[1] == 5
    assert m.deviation[1] == pytest.approx(np.mean([5.101, 5.100, 5.102, 5.099, 5.100]) - 5.0, abs=1e-12)
    assert m.flags[2] == "" and m.rejected[2] == 0
    assert m.usable[1]   # an outlier point is still usable (its good readings)


def test_outlier_in_the_datum_is_ignored():
    rows = [("datum", 0, v) for v in (5.000, 5.001, 4.999, 5.000, 7.0)] + [("scan", 1, 5.5)]
    m = z_error_map(records(rows), POINTS[:2])
    assert m.meta["datum_reading"] == pytest.approx(5.0, abs=1e-3)
    assert m.deviation[1] == pytest.approx(0.5, abs=1e-3)


def test_quantised_agreeing_readings_are_not_outliers():
    """The floor of the robust sigma: readings one 0.001 step apart are all kept."""
    rows = datum(5.0) + [("scan", 1, v) for v in (5.100, 5.100, 5.100, 5.100, 5.101, 5.102)]
    m = z_error_map(records(rows), POINTS[:2])
    assert m.rejected[1] == 0 and m.flags[1] == ""


def test_missing_points_are_flagged():
    m = z_error_map(records(datum() + [("scan", 1, 5.1), ("scan", 3, 5.2)]), POINTS)
    np.testing.assert_array_equal(m.flags, ["missing", "", "missing", "", "missing"])
    assert np.isnan(m.deviation[[0, 2, 4]]).all()
    np.testing.assert_array_equal(m.count, [0, 1, 0, 1, 0])
    np.testing.assert_array_equal(m.usable, [False, True, False, True, False])
    st = m.stats()
    assert st["points"] == 2
    assert st["mean_abs"] == pytest.approx(0.15) and st["max_abs"] == pytest.approx(0.2)


def test_exclude_flags_and_leaves_the_original():
    m = z_error_map(records(datum() + [("scan", p, 5.0 + 0.1 * p) for p in range(5)]), POINTS)
    e = m.exclude([1, 3])
    np.testing.assert_array_equal(e.flags, ["", "excluded", "", "excluded", ""])
    np.testing.assert_array_equal(e.usable, [True, False, True, False, True])
    assert e.stats()["points"] == 3 and e.stats()["max_abs"] == pytest.approx(0.4)
    np.testing.assert_array_equal(m.flags, [""] * 5)
    assert m.stats()["points"] == 5
    np.testing.assert_array_equal(e.exclude(2).usable, [True, False, False, False, True])
    with pytest.raises(IndexError, match="out of range"):
        m.exclude([5])
    with pytest.raises(IndexError, match="out of range"):
        m.exclude([-1])


def test_no_datum_raises():
    with pytest.raises(ValueError, match="no datum"):
        z_error_map(records([("scan", 1, 5.0)]), POINTS)


def test_record_outside_the_grid_raises():
    with pytest.raises(ValueError, match="grid point 9"):
        z_error_map(records(datum() + [("scan", 9, 5.0)]), POINTS)


def sample_map():
    rows = datum(5.0) + [("scan", 1, v) for v in (5.101, 5.100, 5.102, 5.099, 5.9)]
    rows += [("scan", 2, 4.9), ("scan", 2, 4.92), ("scan", 4, 5.3), ("scan", 0, 5.0)]
    return z_error_map(records(rows), POINTS, meta={"session": "s/z", "grid": {"radius": 10.0, "spacing": 10.0}})\
        .exclude([4])


def test_save_load_round_trip_values(tmp_path):
    m = sample_map()
    m.save(tmp_path / "z_map.csv")
    assert (tmp_path / "z_map.csv.json").is_file()
    back = ErrorMap.load(tmp_path / "z_map.csv")
    assert back.direction == "z"
    assert back.meta == m.meta
    np.testing.assert_array_equal(back.points, m.points)
    np.testing.assert_allclose(back.deviation, m.deviation, rtol=0, atol=1e-9, equal_nan=True)  # 9 significant digits on disk
    np.testing.assert_allclose(back.spread, m.spread, rtol=0, atol=1e-9, equal_nan=True)  # 9 significant digits on disk
    np.testing.assert_array_equal(back.count, m.count)
    np.testing.assert_array_equal(back.rejected, m.rejected)
    np.testing.assert_array_equal(back.usable, m.usable)
    assert back.stats() == pytest.approx(m.stats())
    for flag in ("outlier", "missing", "excluded"):
        np.testing.assert_array_equal(back.flags == flag, m.flags == flag)


def test_save_load_round_trip_keeps_the_empty_flag(tmp_path):
    m = sample_map()
    m.save(tmp_path / "z_map.csv")
    back = ErrorMap.load(tmp_path / "z_map.csv")
    assert list(back.flags) == list(m.flags)


def test_load_refuses_other_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="error map file missing"):
        ErrorMap.load(tmp_path / "nothing.csv")
    pd.DataFrame({"a": [1]}).to_csv(tmp_path / "other.csv", index=False)
    (tmp_path / "other.csv.json").write_text('{"direction": "z"}')
    with pytest.raises(ValueError, match="not an error map"):
        ErrorMap.load(tmp_path / "other.csv")


def test_deviation_stats():
    st = deviation_stats([0.1, -0.3, np.nan, 0.2])
    assert st == {"mean_abs": pytest.approx(0.2), "max_abs": pytest.approx(0.3), "points": 3}
    assert deviation_stats([np.nan])["points"] == 0 and np.isnan(deviation_stats([])["mean_abs"])


def test_table2_frame_columns():
    rows = [{"direction": "z", "stage": "before", "scheme": "none", "mean_abs": 0.78, "max_abs": 2.0,
             "points": 2053.0},
            {"direction": "z", "stage": "after", "scheme": "cubic", "mean_abs": 0.005, "max_abs": 0.06,
             "points": 8161}]
    df = table2_frame(rows)
    assert list(df.columns) == TABLE2_COLUMNS == ["setup", "direction", "stage", "scheme", "mean_abs", "max_abs",
                                                  "points"]
    assert df["setup"].tolist() == ["indicator", "indicator"]
    assert df["points"].dtype.kind == "i"
    assert df["points"].tolist() == [2053, 8161]
    assert df.loc[1, "scheme"] == "cubic"


def test_table2_frame_setup_default_and_check():
    rows = [{"direction": "x", "stage": "before", "scheme": "none", "mean_abs": 0.6, "max_abs": 2.0, "points": 3},
            {"setup": "engraving", "direction": "x", "stage": "before", "scheme": "none", "mean_abs": 0.6,
             "max_abs": 2.0, "points": 3}]
    assert table2_frame(rows)["setup"].tolist() == ["camera_laser", "engraving"]
    with pytest.raises(ValueError, match="setup must be one of"):
        table2_frame([{**rows[0], "setup": "ruler"}])
