"""pkmcal.workflow.recordings: which recording of a real rig a notebook input stands for."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from pkmcal.workflow.recordings import input_for_rig, recorded_on

RIG = "bench-delta"
Z = "02_z_measurement/*/z"
XY = "03_xy_measurement/*/xy"
INTR = "01_camera_intrinsics/*/camera_intrinsics.json"


def session(folder: Path, rig: str = RIG, finished=True, mtime: float | None = None) -> Path:
    """A fake session folder: the two fields of metadata.json that recorded_on reads."""
    folder.mkdir(parents=True)
    meta = folder / "metadata.json"
    meta.write_text(json.dumps({"kind": "z", "identity": {"machine": rig}, "finished": finished}), encoding="utf-8")
    if mtime is not None:
        os.utime(meta, (mtime, mtime))
    return folder


def intrinsics(folder: Path, rig: str | None = RIG, mtime: float | None = None) -> Path:
    """A fake intrinsics file, with a rig.json beside it unless rig is None (a simulated run writes none)."""
    folder.mkdir(parents=True)
    path = folder / "camera_intrinsics.json"
    path.write_text("{}", encoding="utf-8")
    if rig is not None:
        (folder / "rig.json").write_text(json.dumps({"rig": rig, "rig_file": "bench.toml"}), encoding="utf-8")
    if mtime is not None:
        os.utime(path, (mtime, mtime))
    return path


@pytest.fixture
def tree(tmp_path):
    """data/ with the simulated samples, work/ for the notebooks' recordings."""
    data, work = tmp_path / "data", tmp_path / "work"
    session(data / "sample_z_session", rig="paper_like")
    session(data / "sample_xy_session", rig="paper_like")
    (data / "camera_intrinsics.json").write_text("{}", encoding="utf-8")
    work.mkdir()
    return data, work


def choose(tree, name, path, pattern, notebook, rig_name=RIG, need=None):
    data, work = tree
    return input_for_rig(name, path, rig_name=rig_name, rig_file="rigs/bench.toml", data=data, work=work,
                         pattern=pattern, notebook=notebook, need=need)


# ------------------------------------------------------------------ recorded_on

def test_recorded_on_reads_a_finished_session_and_the_rig_json_of_a_file(tmp_path):
    assert recorded_on(session(tmp_path / "a", finished="2026-01-01T00:00:00+00:00")) == RIG
    assert recorded_on(str(session(tmp_path / "b", rig="other"))) == "other"
    assert recorded_on(intrinsics(tmp_path / "c")) == RIG


@pytest.mark.parametrize("finished", [None, False, ""])
def test_recorded_on_knows_no_rig_for_an_unfinished_session(tmp_path, finished):
    assert recorded_on(session(tmp_path / "s", finished=finished)) is None


@pytest.mark.parametrize("metadata", ["{not json", "[1, 2]", '{"finished": true}', '{"identity": "x", "finished": true}',
                                      '{"identity": {}, "finished": true}'])
def test_recorded_on_knows_no_rig_for_a_malformed_metadata_file(tmp_path, metadata):
    (tmp_path / "metadata.json").write_text(metadata, encoding="utf-8")
    assert recorded_on(tmp_path) is None


def test_recorded_on_knows_no_rig_without_metadata_or_rig_json(tmp_path):
    assert recorded_on(tmp_path) is None                                  # a folder that is no session
    assert recorded_on(intrinsics(tmp_path / "a", rig=None)) is None      # no rig.json beside it
    assert recorded_on(tmp_path / "nowhere.json") is None
    bad = intrinsics(tmp_path / "b")
    bad.with_name("rig.json").write_text('{"name": "x"}', encoding="utf-8")
    assert recorded_on(bad) is None


# ------------------------------------------------------------------ input_for_rig

def test_the_simulated_backend_uses_the_paths_as_given(tree, tmp_path):
    data, _ = tree
    session(tree[1] / "02_z_measurement" / "a" / "z")          # a recording exists, yet is not taken
    assert choose(tree, "SESSION", data / "sample_z_session", Z, "notebook 02", rig_name=None) == \
        data / "sample_z_session"
    got = choose(tree, "SESSION", str(tmp_path / "nowhere"), Z, "notebook 02", rig_name=None)
    assert got == tmp_path / "nowhere" and isinstance(got, Path)


def test_a_path_recorded_on_the_rig_is_kept(tree, tmp_path):
    _, work = tree
    mine = session(tmp_path / "elsewhere" / "z", mtime=1_000_000)
    session(work / "02_z_measurement" / "newer" / "z", mtime=2_000_000)
    assert choose(tree, "SESSION", mine, Z, "notebook 02") == mine, "not replaced by a newer one"
    assert choose(tree, "SESSION", str(mine), Z, "notebook 02") == mine
    calibrated = intrinsics(tmp_path / "cal")
    assert choose(tree, "INTRINSICS", calibrated, INTR, "notebook 01") == calibrated


def test_a_sample_is_replaced_by_the_newest_finished_recording_of_the_rig(tree):
    data, work = tree
    z = work / "02_z_measurement"
    session(z / "a" / "z", mtime=1_000_000)
    new = session(z / "b" / "z", mtime=2_000_000)
    session(z / "c" / "z", finished=None, mtime=3_000_000)       # interrupted: never finished
    session(z / "d" / "z", finished=False, mtime=4_000_000)
    session(z / "e" / "z", rig="another-rig", mtime=5_000_000)
    session(z / "f" / "resume_demo", mtime=6_000_000)             # not matched by the pattern
    session(work / "03_xy_measurement" / "g" / "xy", mtime=7_000_000)
    assert choose(tree, "SESSION", data / "sample_z_session", Z, "notebook 02") == new


def test_unfinished_sessions_are_never_taken(tree):
    data, work = tree
    session(work / "02_z_measurement" / "a" / "z", finished=None)
    session(work / "02_z_measurement" / "b" / "z", finished=False)
    with pytest.raises(FileNotFoundError, match=r"notebook 02 has written none for that rig"):
        choose(tree, "SESSION", data / "sample_z_session", Z, "notebook 02")


def test_the_sample_is_recognised_however_the_data_path_is_written(tree, monkeypatch):
    data, work = tree
    new = session(work / "02_z_measurement" / "a" / "z")
    monkeypatch.chdir(work)
    assert choose(tree, "SESSION", Path("..") / "data" / "sample_z_session", Z, "notebook 02") == new


def test_intrinsics_belong_to_a_rig_through_their_rig_json(tree):
    data, work = tree
    cal = work / "01_camera_intrinsics"
    mine = intrinsics(cal / "a", mtime=1_000_000)
    intrinsics(cal / "b", rig=None, mtime=2_000_000)          # a simulated run of notebook 01
    intrinsics(cal / "c", rig="another-rig", mtime=3_000_000)
    assert choose(tree, "INTRINSICS", data / "camera_intrinsics.json", INTR, "notebook 01") == mine


def test_need_filters_the_candidates_and_the_given_path(tree, tmp_path):
    data, work = tree
    processed = session(work / "03_xy_measurement" / "a" / "xy", mtime=1_000_000)
    (processed / "xy_results.csv").write_text("", encoding="utf-8")
    session(work / "03_xy_measurement" / "b" / "xy", mtime=2_000_000)       # newer, not processed
    need = lambda p: (p / "xy_results.csv").is_file()  # noqa: E731
    assert choose(tree, "XY_SESSION", data / "sample_xy_session", XY, "notebook 03", need=need) == processed
    unprocessed = session(tmp_path / "mine" / "xy")
    with pytest.raises(ValueError, match=r"XY_SESSION = .*mine/xy is not a finished recording of the rig "
                                         r"'bench-delta' .*\(recorded on: bench-delta\)"):
        choose(tree, "XY_SESSION", unprocessed, XY, "notebook 03", need=need)


def test_equally_old_recordings_are_chosen_the_same_way_every_time(tree):
    data, work = tree
    for run in ("b", "a", "c"):
        session(work / "02_z_measurement" / run / "z", mtime=1_000_000)
    assert choose(tree, "SESSION", data / "sample_z_session", Z, "notebook 02") == work / "02_z_measurement/c/z"


def test_a_path_of_another_rig_is_refused_naming_the_variable_and_the_rigs(tree, tmp_path):
    _, work = tree
    session(work / "02_z_measurement" / "a" / "z")               # there is one of this rig: still refused
    theirs = session(tmp_path / "elsewhere" / "z", rig="another-rig")
    with pytest.raises(ValueError, match=r"^SESSION = .*elsewhere/z is not a finished recording of the rig "
                                         r"'bench-delta' of rigs/bench.toml \(recorded on: another-rig\): set "
                                         r"SESSION in the first cell to what notebook 02 wrote with "
                                         r"BACKEND = \"real\" and this RIG_FILE$"):
        choose(tree, "SESSION", theirs, Z, "notebook 02")
    unfinished = session(tmp_path / "elsewhere2" / "z", finished=None)
    with pytest.raises(ValueError, match=r"\(recorded on: unknown, or unfinished\): set SESSION in the first cell"):
        choose(tree, "SESSION", unfinished, Z, "notebook 02")
    with pytest.raises(ValueError, match=r"INTRINSICS = .*nowhere.json is not a finished recording .*unknown"):
        choose(tree, "INTRINSICS", tmp_path / "nowhere.json", INTR, "notebook 01")


def test_nothing_recorded_on_the_rig_says_which_notebook_to_run_first(tree):
    data, work = tree
    session(work / "02_z_measurement" / "a" / "z", rig="another-rig")
    with pytest.raises(FileNotFoundError, match=r"^SESSION = .*sample_z_session is not a finished recording of "
                                                r"the rig 'bench-delta' of rigs/bench.toml, and notebook 02 has "
                                                r"written none for that rig \(.*02_z_measurement/\*/z\): run "
                                                r"notebook 02 with BACKEND = \"real\" and this RIG_FILE first, or "
                                                r"set SESSION in the first cell$"):
        choose(tree, "SESSION", data / "sample_z_session", Z, "notebook 02")
    with pytest.raises(FileNotFoundError, match=r"run notebook 01 with BACKEND"):        # work/ has no such folder
        choose(tree, "INTRINSICS", data / "camera_intrinsics.json", INTR, "notebook 01")
