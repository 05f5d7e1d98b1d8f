"""Tests of pkmcal.session: crash-safe, resumable measurement sessions."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from hypothesis import HealthCheck, given, settings, strategies as st

from pkmcal import session as session_mod
from pkmcal.session import (
    CorruptRecordsError,
    DuplicateRecordError,
    OutsideSessionError,
    Session,
    SessionError,
    SessionExistsError,
    SessionMismatchError,
    record_line,
    session_file,
)

COLUMNS = ["point", "cycle", "x", "z", "note"]
IDENTITY = {"grid": {"radius": 127.49, "spacing": 5.0, "center": [0.0, 0.0]},
            "cycles": 6, "directions": "alternate", "machine": "paper_like"}

# Floats chosen to break anything short of exact round-tripping.
TRICKY = [0.1, 1 / 3, -0.0, 5e-324, 1.7976931348623157e308, 2.2250738585072014e-308,
          123456789.12345679, -1e-300, float(np.float64(np.pi)), float("inf")]


def _open(path, **kw):
    kw.setdefault("kind", "z")
    kw.setdefault("columns", COLUMNS)
    kw.setdefault("identity", IDENTITY)
    return Session.open(path, **kw)


def _row(i, z=None, note="ok"):
    return {"point": i, "cycle": i % 3, "x": i * 0.5, "z": i / 7 if z is None else z, "note": note}


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _write_session(path, n=3):
    with _open(path) as s:
        for i in range(n):
            s.append(_row(i))
    return (path / "records.csv").read_bytes()


# ----------------------------------------------------------------------------- basics


def test_create_append_resume_continue_and_exact_floats(tmp_path):
    path = tmp_path / "run"
    with _open(path, info={"operator": "ada"}) as s:
        assert s.count == 0
        for i, z in enumerate(TRICKY[:5]):
            s.append(_row(i, z=z, note='comma, "quote"'))
        assert s.count == 5
    assert sorted(os.listdir(path)) == ["metadata.json", "records.csv"]

    meta = json.loads((path / "metadata.json").read_text())
    assert meta["format"] == "pkmcal-session" and meta["version"] == 1
    assert meta["kind"] == "z" and meta["columns"] == COLUMNS and meta["identity"] == IDENTITY
    assert meta["info"]["operator"] == "ada" and meta["finished"] is None
    assert meta["pkmcal"] and meta["created"].endswith("+00:00") and meta["updated"]

    with _open(path, resume=True) as s:
        assert s.count == 5
        assert s.done(["point", "cycle"]) == {(i, i % 3) for i in range(5)}
        for i, z in enumerate(TRICKY[5:], start=5):
            s.append(_row(i, z=np.float64(z)))
        df = s.records()
    assert s.metadata["info"]["resumed"] and len(s.metadata["info"]["resumed"]) == 1
    assert s.metadata["info"]["torn_bytes"] == 0

    for frame in (df, Session.load(path).records()):
        assert list(frame.columns) == COLUMNS
        assert frame["point"].tolist() == list(range(len(TRICKY)))
        assert frame["point"].dtype == np.int64 and frame["z"].dtype == np.float64
        assert [_bits(v) for v in frame["z"]] == [_bits(v) for v in TRICKY]
        assert frame["note"].tolist()[:5] == ['comma, "quote"'] * 5
        assert frame["note"].tolist()[5:] == ["ok"] * 5


def test_done_parses_ints_floats_strings_and_none(tmp_path):
    with _open(tmp_path / "s", columns=["k", "v"]) as s:
        s.append_many([{"k": 3, "v": 1.0}, {"k": "a", "v": 2.5}, {"k": None, "v": -4}])
        done = s.done(["k", "v"])
    assert done == {(3, 1.0), ("a", 2.5), (None, -4)}
    # (3, 1.0) == (3.0, 1) too, so check the types themselves.
    assert {(type(k), type(v)) for k, v in done} == \
        {(int, float), (str, float), (type(None), int)}
    with pytest.raises(KeyError, match="nope"):
        s.done(["nope"])


def test_append_validation_writes_nothing_on_error(tmp_path):
    path = tmp_path / "s"
    with _open(path) as s:
        s.append(_row(0))
        before = (path / "records.csv").read_bytes()
        bad = _row(1)
        del bad["z"]
        with pytest.raises(KeyError, match="'z'"):
            s.append(bad)
        with pytest.raises(ValueError, match="extra"):
            s.append({**_row(1), "extra": 1})
        with pytest.raises(TypeError, match="bool"):
            s.append(_row(1, note=True))
        with pytest.raises(ValueError, match="line break"):
            s.append(_row(1, note="two\nlines"))
        with pytest.raises(KeyError):
            s.append_many([_row(1), bad])  # first row valid: still nothing written
        assert (path / "records.csv").read_bytes() == before
        assert s.count == 1


def test_failed_write_is_rolled_back(tmp_path, monkeypatch):
    path = tmp_path / "s"
    s = _open(path)
    s.append(_row(0))
    before = (path / "records.csv").read_bytes()
    real_write = os.write

    def half_then_disk_full(fd, data):
        real_write(fd, bytes(data)[: len(data) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "write", half_then_disk_full)
    with pytest.raises(OSError, match="No space"):
        s.append(_row(1))
    monkeypatch.undo()
    assert (path / "records.csv").read_bytes() == before
    s.append(_row(1))
    s.close()
    assert Session.load(path).records()["point"].tolist() == [0, 1]


def test_update_info_finish_and_read_only(tmp_path):
    path = tmp_path / "s"
    with _open(path) as s:
        s.append(_row(0))
        s.update_info(temperature=21.5)
        s.finish(summary={"n": 1})
        with pytest.raises(SessionError, match="finished"):
            s.append(_row(1))
    meta = Session.load(path).metadata
    assert meta["info"]["temperature"] == 21.5 and meta["info"]["summary"] == {"n": 1}
    assert meta["finished"] is not None
    ro = Session.load(path)
    with pytest.raises(SessionError, match="opened read-only"):
        ro.append(_row(1))
    with _open(path, resume=True) as s:
        assert s.metadata["finished"] is None
        s.append(_row(1))
    with pytest.raises(SessionError, match="closed"):
        s.append(_row(2))
    assert ro.count == 2  # a read-only session sees later appends


# ----------------------------------------------------------------------------- refusals


def test_existing_session_without_resume_is_refused(tmp_path):
    path = tmp_path / "s"
    _write_session(path, n=2)
    with pytest.raises(SessionExistsError) as err:
        _open(path)
    msg = str(err.value)
    assert str(path) in msg and "2 records" in msg
    assert "pass resume=True to continue it, or choose a new folder" in msg
    assert err.value.count == 2
    assert not (path / "session.lock").exists()


def test_folder_that_is_not_a_session(tmp_path):
    path = tmp_path / "photos"
    path.mkdir()
    (path / "img.png").write_bytes(b"x")
    for resume in (False, True):
        with pytest.raises(SessionError, match="not a pkmcal session") as err:
            _open(path, resume=resume)
        assert str(path) in str(err.value)
    assert sorted(os.listdir(path)) == ["img.png"]
    (tmp_path / "empty").mkdir()
    _open(tmp_path / "empty").close()  # an empty folder is fine


def test_identity_mismatch_names_the_field_path(tmp_path):
    path = tmp_path / "s"
    _write_session(path)
    other = json.loads(json.dumps(IDENTITY))
    other["grid"]["spacing"] = 2.5
    with pytest.raises(SessionMismatchError) as err:
        _open(path, identity=other, resume=True)
    assert "identity.grid.spacing: on disk 5.0, requested 2.5" in str(err.value)
    assert str(path) in str(err.value)
    assert (err.value.field, err.value.on_disk, err.value.requested) == \
        ("identity.grid.spacing", 5.0, 2.5)

    missing = {k: v for k, v in IDENTITY.items() if k != "cycles"}
    with pytest.raises(SessionMismatchError, match=r"identity\.cycles: on disk 6, requested missing"):
        _open(path, identity=missing, resume=True)
    listy = json.loads(json.dumps(IDENTITY))
    listy["grid"]["center"] = [0.0, 1.0]
    with pytest.raises(SessionMismatchError, match=r"identity\.grid\.center\[1\]"):
        _open(path, identity=listy, resume=True)
    # Same values in another form (tuple, int for float) are the same plan.
    same = json.loads(json.dumps(IDENTITY))
    same["grid"]["center"] = (0, 0)
    same["grid"]["spacing"] = 5
    _open(path, identity=same, resume=True).close()


def test_kind_and_columns_mismatch(tmp_path):
    path = tmp_path / "s"
    _write_session(path)
    with pytest.raises(SessionMismatchError, match="kind: on disk \"z\", requested \"z-verification\""):
        _open(path, kind="z-verification", resume=True)
    with pytest.raises(SessionMismatchError, match="columns: on disk") as err:
        _open(path, columns=COLUMNS[:-1], resume=True)
    assert err.value.field == "columns" and err.value.requested == COLUMNS[:-1]


# ----------------------------------------------------------------------------- torn / corrupt


@pytest.mark.parametrize("torn", [
    b"3,0,1.5,0.12",                   # cut short: no trailing newline
    b'3,0,1.5,0.4285714285714285,"o',  # cut inside a quoted field
    b"3,0\n",                          # wrong field count
    b"\x00\x00\x00\x00\x00\x00\n",     # power cut: zeros where data never arrived
    b"3,0,1.5,zz,ok\n",                # text in a column that only held numbers
])
def test_torn_last_line_is_cut_saved_and_resume_continues(tmp_path, torn):
    path = tmp_path / "s"
    good = _write_session(path, n=3)
    records = path / "records.csv"
    with open(records, "ab") as f:
        f.write(torn)
    damaged = records.read_bytes()

    ro = Session.load(path)
    assert ro.count == 3 and ro.records()["point"].tolist() == [0, 1, 2]
    assert records.read_bytes() == damaged and not (path / "records.torn").exists()

    with _open(path, resume=True) as s:
        assert s.count == 3
        assert records.read_bytes() == good
        saved = torn if torn.endswith(b"\n") else torn + b"\n"
        assert (path / "records.torn").read_bytes() == saved
        assert s.metadata["info"]["torn_bytes"] == len(torn)
        s.append_many([_row(3), _row(4)])
    expected = _write_session(tmp_path / "clean", n=5)
    assert records.read_bytes() == expected
    assert Session.load(path).records()["point"].tolist() == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("bad", [b"garbage\n", b"1,0,0.5,\x00\x00,ok\n", b"\n"])
def test_corrupt_middle_line_is_refused_and_file_untouched(tmp_path, bad):
    path = tmp_path / "s"
    _write_session(path, n=1)
    records = path / "records.csv"
    with open(records, "ab") as f:
        f.write(bad + b"2,2,1.0,0.2857142857142857,ok\n")
    before = records.read_bytes()
    for attempt in (lambda: _open(path, resume=True), lambda: Session.load(path)):
        with pytest.raises(CorruptRecordsError) as err:
            attempt()
        assert err.value.line == 3
        assert "line 3" in str(err.value) and str(records) in str(err.value)
        assert records.read_bytes() == before
    assert not (path / "records.torn").exists() and not (path / "session.lock").exists()


def test_header_must_match_columns(tmp_path):
    path = tmp_path / "s"
    _write_session(path)
    records = path / "records.csv"
    records.write_bytes(records.read_bytes().replace(b"point,cycle", b"point,cyc", 1))
    with pytest.raises(CorruptRecordsError, match="line 1"):
        _open(path, resume=True)


def test_crash_before_records_file_was_created(tmp_path):
    path = tmp_path / "s"
    _write_session(path)
    (path / "records.csv").unlink()
    assert Session.load(path).count == 0
    with _open(path, resume=True) as s:
        s.append(_row(0))
    assert Session.load(path).records()["point"].tolist() == [0]


# ----------------------------------------------------------------------------- SIGKILL


WRITER = textwrap.dedent("""
    import sys
    from pkmcal.session import Session
    path, ready_at = sys.argv[1], int(sys.argv[2])
    s = Session.open(path, kind="z", columns=["point", "cycle", "z"],
                     identity={"plan": "kill"}, resume=True)
    done = s.done(["point"])
    i = 0
    while True:  # until SIGKILL
        if (i,) not in done:
            s.append({"point": i, "cycle": i % 6, "z": i / 7})
        if i == ready_at:
            print("ready", flush=True)
        i += 1
""")


def _run_and_kill(path, ready_at):
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(ready_at)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
    finally:
        proc.kill()  # SIGKILL: no cleanup handlers run
        _, err = proc.communicate()
    assert line == "ready\n", err
    assert proc.returncode == -9


def test_sigkill_while_appending_then_resume(tmp_path):
    path = tmp_path / "s"
    _run_and_kill(path, ready_at=40)
    first = Session.load(path).count
    assert first >= 41
    _run_and_kill(path, ready_at=first + 40)  # resumes over the stale lock and goes on

    with Session.open(path, kind="z", columns=["point", "cycle", "z"],
                      identity={"plan": "kill"}, resume=True) as s:
        n = s.count
        assert n >= first + 41
        done = s.done(["point"])
        s.append_many([{"point": i, "cycle": i % 6, "z": i / 7} for i in range(n + 10)
                       if (i,) not in done])
        df = s.records()
    assert df["point"].tolist() == list(range(n + 10))  # each key once, in order
    assert [_bits(v) for v in df["z"]] == [_bits(i / 7) for i in range(n + 10)]
    assert len(s.metadata["info"]["resumed"]) == 2
    lines = (path / "records.csv").read_bytes().split(b"\n")
    assert lines[-1] == b"" and len(lines) == n + 12


# ----------------------------------------------------------------------------- metadata


@pytest.mark.parametrize("content, needle", [
    (b'{"format": "pkmcal-session", "version": 1,', "not valid JSON"),
    (b"[1, 2]", "expected a JSON object"),
    (b'{"format": "other", "version": 1}', "field 'format'"),
    (b'{"format": "pkmcal-session", "version": 7}', "field 'version'"),
])
def test_corrupt_metadata_gives_clear_error(tmp_path, content, needle):
    path = tmp_path / "s"
    _write_session(path)
    (path / "metadata.json").write_bytes(content)
    for attempt in (lambda: _open(path, resume=True), lambda: Session.load(path)):
        with pytest.raises(SessionError, match=needle) as err:
            attempt()
        assert str(path / "metadata.json") in str(err.value)
    assert not (path / "session.lock").exists()


def test_json_error_position_is_reported(tmp_path):
    path = tmp_path / "s"
    _write_session(path)
    (path / "metadata.json").write_text('{\n  "format": "pkmcal-session",\n  oops\n}')
    with pytest.raises(SessionError, match="line 3 column 3"):
        Session.load(path)


def test_atomic_writes_leave_no_temp_files(tmp_path, monkeypatch):
    path = tmp_path / "s"
    s = _open(path)
    s.append(_row(0))
    s.update_info(a=1)
    assert sorted(os.listdir(path)) == ["metadata.json", "records.csv", "session.lock"]
    before = (path / "metadata.json").read_bytes()

    def crash(*args):
        raise OSError("simulated crash before the rename")

    monkeypatch.setattr(session_mod.os, "replace", crash)
    with pytest.raises(OSError, match="simulated"):
        s.update_info(b=2)
    monkeypatch.undo()
    assert (path / "metadata.json").read_bytes() == before
    assert sorted(os.listdir(path)) == ["metadata.json", "records.csv", "session.lock"]
    s.finish()
    s.close()
    assert sorted(os.listdir(path)) == ["metadata.json", "records.csv"]


def test_leftover_temp_file_from_a_crash_is_cleaned(tmp_path):
    path = tmp_path / "s"
    _write_session(path)
    (path / ".metadata.json.abc123.tmp").write_bytes(b'{"half')
    with _open(path, resume=True):
        pass
    assert sorted(os.listdir(path)) == ["metadata.json", "records.csv"]


# ----------------------------------------------------------------------------- lock


def test_second_writer_refused_in_same_process(tmp_path):
    path = tmp_path / "s"
    with _open(path):
        assert (path / "session.lock").read_text().split("\n")[0] == str(os.getpid())
        with pytest.raises(SessionError, match=f"process {os.getpid()}") as err:
            _open(path, resume=True)
        assert str(path) in str(err.value)
        assert Session.load(path).count == 0  # read-only needs no lock
    assert not (path / "session.lock").exists()
    _open(path, resume=True).close()


HOLDER = textwrap.dedent("""
    import sys
    from pkmcal.session import Session
    s = Session.open(sys.argv[1], kind="z", columns=["a"], identity={}, resume=True)
    print("locked", flush=True)
    sys.stdin.readline()
    s.close()
""")


def test_second_writer_refused_across_processes(tmp_path):
    path = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(path)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "locked\n", proc.stderr.read()
        with pytest.raises(SessionError, match=f"process {proc.pid}"):
            Session.open(path, kind="z", columns=["a"], identity={}, resume=True)
    finally:
        proc.stdin.close()
        proc.wait()
    assert proc.returncode == 0
    Session.open(path, kind="z", columns=["a"], identity={}, resume=True).close()


@pytest.mark.skipif(session_mod.fcntl is None, reason="needs flock")
def test_held_lock_respected_even_if_its_file_is_garbled(tmp_path):
    path = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(path)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "locked\n", proc.stderr.read()
        # Same inode, content no longer names the holder: only the flock protects it.
        with open(path / "session.lock", "r+") as f:
            f.truncate(0)
            f.write("garbage\n")
        with pytest.raises(SessionError, match="already open for writing"):
            Session.open(path, kind="z", columns=["a"], identity={}, resume=True)
        assert (path / "session.lock").read_text() == "garbage\n"
    finally:
        proc.stdin.close()
        proc.wait()
    assert proc.returncode == 0


def test_lock_naming_a_live_pid_is_respected(tmp_path):
    path = tmp_path / "s"
    _write_session(path)
    proc = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.readline()"],
                            stdin=subprocess.PIPE)
    try:
        (path / "session.lock").write_text(f"{proc.pid}\n")
        with pytest.raises(SessionError, match=f"process {proc.pid}"):
            _open(path, resume=True)
    finally:
        proc.stdin.close()
        proc.wait()
    assert (path / "session.lock").read_text() == f"{proc.pid}\n"


@pytest.mark.parametrize("existing", [True, False])
def test_stale_lock_is_taken_over(tmp_path, existing):
    path = tmp_path / "s"
    if existing:
        _write_session(path)
    else:
        path.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    (path / "session.lock").write_text(dead.stdout)
    with _open(path, resume=True) as s:
        assert (path / "session.lock").read_text().split("\n")[0] == str(os.getpid())
        s.append(_row(9))
    assert not (path / "session.lock").exists()
    assert Session.load(path).count == (4 if existing else 1)


# ----------------------------------------------------------------------------- repeated records (issue 12, item 4)


def _lines(path):
    return (path / "records.csv").read_bytes().split(b"\n")


def _insert_line(path, at: int, data: bytes):
    """Put ``data`` in records.csv as line ``at`` (1-based, header = 1), shifting the rest down."""
    lines = _lines(path)[:-1]
    lines.insert(at - 1, data)
    (path / "records.csv").write_bytes(b"\n".join(lines) + b"\n")


@pytest.mark.parametrize("key", [None, ["point", "cycle"]])
@pytest.mark.parametrize("copied, at", [(2, 3), (2, 7), (4, 5), (6, 7), (3, 2)])
def test_a_copied_line_is_refused_on_load_and_resume_naming_both_lines(tmp_path, key, copied, at):
    path = tmp_path / "s"
    with _open(path, key=key) as s:
        s.append_many([_row(i) for i in range(5)])
    _insert_line(path, at, _lines(path)[copied - 1])
    first, repeat = min(copied + (at <= copied), at), max(copied + (at <= copied), at)
    before = (path / "records.csv").read_bytes()
    for attempt in (lambda: Session.load(path), lambda: _open(path, resume=True, key=key),
                    lambda: Session.load(path, key=["point"])):
        with pytest.raises(DuplicateRecordError) as err:
            attempt()
        msg = str(err.value)
        assert (err.value.first_line, err.value.line) == (first, repeat)
        assert str(path / "records.csv") in msg and f"{first}" in msg and f"{repeat}" in msg
        assert "not modified" in msg
        assert isinstance(err.value, CorruptRecordsError)
    assert (path / "records.csv").read_bytes() == before
    assert not (path / "records.torn").exists() and not (path / "session.lock").exists()


def test_two_records_with_one_key_are_refused_even_if_their_values_differ(tmp_path):
    path = tmp_path / "s"
    with _open(path, key=["point", "cycle"]) as s:
        s.append_many([_row(i) for i in range(3)])
    # the same stop measured twice (another z), its key written as another number form
    _insert_line(path, 5, b"+1,01,0.5,9.0,ok")
    before = (path / "records.csv").read_bytes()
    with pytest.raises(DuplicateRecordError, match=r"lines 3 and 5 hold the same record \(point = 1, cycle = 1\)"):
        Session.load(path)
    with pytest.raises(DuplicateRecordError):
        _open(path, resume=True)
    assert (path / "records.csv").read_bytes() == before


def test_append_refuses_a_repeated_record_and_writes_nothing(tmp_path):
    path = tmp_path / "s"
    with _open(path, key=["point", "cycle"]) as s:
        s.append(_row(0))
        before = (path / "records.csv").read_bytes()
        with pytest.raises(ValueError, match=r"line 3 was not written: its key \(point = 0, cycle = 0\) is that "
                                             r"of line 2"):
            s.append(_row(0, z=5.0))
        with pytest.raises(ValueError, match="line 4 was not written"):
            s.append_many([_row(1), _row(1, z=2.0)])   # repeated inside the batch
        assert (path / "records.csv").read_bytes() == before
        s.append(_row(1))
    with _open(tmp_path / "plain") as s:
        s.append(_row(0))
        with pytest.raises(ValueError, match="repeats line 2 exactly"):
            s.append(_row(0))
        s.append(_row(0, z=1.0))                        # another reading of the same point is fine
    assert Session.load(tmp_path / "plain").count == 2


def test_key_is_stored_checked_on_resume_and_taken_on_by_a_session_without_one(tmp_path):
    path = tmp_path / "s"
    with _open(path, key=["point", "cycle"]) as s:
        s.append(_row(0))
    assert json.loads((path / "metadata.json").read_text())["key"] == ["point", "cycle"]
    with pytest.raises(SessionMismatchError, match=r"key: on disk \[\"point\", \"cycle\"\], requested \[\"point\"\]"):
        _open(path, resume=True, key=["point"])
    with _open(path, resume=True) as s:                 # no key given: the stored one holds
        assert s.key == ["point", "cycle"]
        with pytest.raises(ValueError, match="is that of line 2"):
            s.append(_row(0, z=3.0))
    old = tmp_path / "old"
    _write_session(old)                                  # written without a key
    with _open(old, resume=True, key=["point"]) as s:
        assert s.key == ["point"]
    assert Session.load(old).key == ["point"]
    with pytest.raises(ValueError, match="not columns"):
        _open(tmp_path / "bad", key=["nope"])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(2, 12), data=st.data())
def test_any_repeated_record_anywhere_is_found(tmp_path_factory, n, data):
    """Property: whichever line is copied to wherever, load names the two lines and leaves the file."""
    path = tmp_path_factory.mktemp("dup") / "s"
    key = data.draw(st.sampled_from([None, ["point"]]))
    with _open(path, key=key) as s:
        s.append_many([_row(i, note=data.draw(st.sampled_from(["ok", "a,b", 'q"q']))) for i in range(n)])
    copied = data.draw(st.integers(2, n + 1))
    at = data.draw(st.integers(2, n + 2))
    _insert_line(path, at, _lines(path)[copied - 1])
    before = (path / "records.csv").read_bytes()
    with pytest.raises(DuplicateRecordError) as err:
        Session.load(path).records()
    moved = copied + (at <= copied)
    assert (err.value.first_line, err.value.line) == (min(moved, at), max(moved, at))
    assert (path / "records.csv").read_bytes() == before


# ----------------------------------------------------------------------------- fingerprint (issue 12, item 2)

FINGERPRINT = {"machine_spec": {"name": "paper_like", "true": {"tower_radius": 176.23, "rod_length": [348.49, 1, 2]}},
               "seed": 2053, "rig": None, "tool": {"indicator": {"travel": 12.7, "resolution": 0.001}},
               "versions": {"pkmcal": "0.1.0"}}


def _changed(path_, value):
    fp = json.loads(json.dumps(FINGERPRINT))
    node = fp
    for k in path_[:-1]:
        node = node[k]
    node[path_[-1]] = value
    return fp


@pytest.mark.parametrize("where, value, shown", [
    (("machine_spec", "true", "tower_radius"), 180.0, "fingerprint.machine_spec.true.tower_radius: on disk 176.23, "
                                                       "requested 180.0"),
    (("machine_spec", "true", "rod_length"), [348.49, 1, 3], r"fingerprint.machine_spec.true.rod_length\[2\]"),
    (("seed",), 7, "fingerprint.seed: on disk 2053, requested 7"),
    (("rig",), {"envelope": {"radius": 135.0}}, "fingerprint.rig: on disk null"),
    (("tool", "indicator", "travel"), 25.4, "fingerprint.tool.indicator.travel"),
    (("versions", "pkmcal"), "0.2.0", r'fingerprint.versions.pkmcal: on disk "0.1.0", requested "0.2.0"'),
    (("versions", "numpy"), "2.0", "fingerprint.versions.numpy: on disk missing"),
])
def test_resume_with_another_setup_is_refused_naming_the_field(tmp_path, where, value, shown):
    path = tmp_path / "s"
    with _open(path, fingerprint=FINGERPRINT) as s:
        s.append(_row(0))
    before = {n: (path / n).read_bytes() for n in ("metadata.json", "records.csv")}
    with pytest.raises(SessionMismatchError, match=shown) as err:
        _open(path, resume=True, fingerprint=_changed(where, value))
    assert err.value.field.startswith("fingerprint.")
    msg = str(err.value)
    assert str(path) in msg and "original machine file" in msg and "new session folder" in msg
    assert {n: (path / n).read_bytes() for n in before} == before
    with pytest.raises(SessionMismatchError, match="fingerprint: on disk .*requested missing"):
        _open(path, resume=True)                         # a writer that gives none cannot be checked
    with _open(path, resume=True, fingerprint=json.loads(json.dumps(FINGERPRINT))) as s:
        s.append(_row(1))
    assert Session.load(path).metadata["fingerprint"] == FINGERPRINT


def test_a_session_without_a_fingerprint_resumes_and_keeps_the_one_given_then(tmp_path):
    path = tmp_path / "old"
    _write_session(path)                                 # as written before fingerprints were stored
    assert "fingerprint" not in Session.load(path).metadata
    with _open(path, resume=True, fingerprint=FINGERPRINT) as s:
        s.append(_row(5))
    meta = Session.load(path).metadata
    assert meta["fingerprint"] == FINGERPRINT and meta["info"]["fingerprint_since"]
    with pytest.raises(SessionMismatchError, match="fingerprint.seed"):
        _open(path, resume=True, fingerprint=_changed(("seed",), 1))
    other = tmp_path / "old2"
    _write_session(other)
    _open(other, resume=True).close()                    # and without one, as before
    assert "fingerprint" not in Session.load(other).metadata


# ----------------------------------------------------------------------------- files named in records (item 14)

@pytest.mark.parametrize("name, why", [
    ("../x.png", "'..'"), ("images/../../x.png", "'..'"), ("..", "'..'"), ("/etc/passwd", "absolute"),
    ("//server/share/x.png", "absolute"), ("C:/x.png", "absolute"), ("images\\..\\..\\x.png", "backslash"),
    ("images/x\0.png", "NUL"), ("", "not a file name"), (None, "not a file name"), (12, "not a file name"),
])
def test_a_record_naming_a_file_outside_the_session_is_refused(tmp_path, name, why):
    path = tmp_path / "s"
    _write_session(path)
    with pytest.raises(OutsideSessionError, match=why) as err:
        session_file(path, name, line=4, column="laser_png")
    msg = str(err.value)
    assert msg.startswith(f"{path / 'records.csv'}: line 4, column 'laser_png': ")
    assert "Nothing was opened" in msg and err.value.line == 4
    with pytest.raises(OutsideSessionError):
        Session.load(path).file(name)


def test_a_symbolic_link_out_of_the_session_is_refused(tmp_path):
    path = tmp_path / "s"
    _write_session(path)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "x.png").write_bytes(b"x")
    (path / "images").symlink_to(outside, target_is_directory=True)
    (path / "loop").symlink_to(path / "loop")
    for name in ("images/x.png", "loop/x.png"):
        with pytest.raises(OutsideSessionError, match="symbolic link|not inside"):
            session_file(path, name)
    (path / "inner").mkdir()
    (path / "alias").symlink_to(path / "inner", target_is_directory=True)
    assert session_file(path, "alias/y.png") == path / "alias" / "y.png"   # a link that stays inside is fine
    assert session_file(path, "./images2/c00/p.png") == path / "images2" / "c00" / "p.png"
    assert record_line(0) == 2 and record_line(9) == 11


_SEGMENTS = st.sampled_from(["images", "c00", "p00001_laser.png", "..", ".", "", "a..b", "...", "x"])


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(parts=st.lists(_SEGMENTS, min_size=1, max_size=6), lead=st.sampled_from(["", "/"]))
def test_a_name_is_either_refused_or_inside_the_session(tmp_path, parts, lead):
    """Property: session_file never returns a path that resolves outside the folder."""
    path = tmp_path / "s"
    path.mkdir(exist_ok=True)
    name = lead + "/".join(parts)
    try:
        got = session_file(path, name)
    except OutsideSessionError:
        assert name.startswith("/") or ".." in parts or not name
        return
    assert got.resolve().is_relative_to(path.resolve())
