"""Crash-safe, resumable measurement sessions.

A *session* is a folder holding the raw record of one measurement run:

``metadata.json``
    What the run is (``kind``, ``columns``, ``identity``), the setup it was
    measured with (``fingerprint``), the columns that tell its records apart
    (``key``), free ``info``, and timestamps. Always replaced atomically, so it
    is either the old or the new version, never half of one.
``records.csv``
    One line per reading, appended and ``os.fsync``'ed as each reading is
    taken. It is never rewritten, only appended to (and, on resume, cut back
    to its last complete line).
``records.torn``
    Only after a resume that found a half-written last line: the bytes that
    were cut off, kept so that nothing is silently destroyed.
``session.lock``
    Present while a writer has the session open.

A run that stopped part-way (crash, Ctrl-C, power cut, SIGKILL) is continued
with ``Session.open(..., resume=True)`` and :meth:`Session.done`, which tells
which readings are already on disk::

    with Session.open(folder, kind="z", columns=["point", "cycle", "z"],
                      identity=plan, resume=True) as s:
        done = s.done(["point", "cycle"])
        for point, cycle in plan_order:
            if (point, cycle) not in done:
                s.append({"point": point, "cycle": cycle, "z": measure(point)})
        s.finish()

What a resume checks
--------------------
A session holds one measurement, so a resume must continue the same one:

- ``kind``, ``columns`` and ``identity`` (the plan: grid, cycles, settings,
  compensation) must equal the stored ones;
- ``fingerprint`` (the setup: machine, rig, tool, versions) must equal the
  stored one, or the resume is refused with the first differing field named,
  e.g. ``fingerprint.machine_spec.true.tower_radius``. A session written before
  fingerprints were stored has none: it resumes on its identity alone, as it
  always did, and from that resume on it holds the fingerprint given then
  (``info.fingerprint_since`` says when), which later resumes must match;
- no two records may hold the same ``key`` (a record without a key is its own
  key: no line may repeat another). A repeated record is refused on load and
  on resume, naming the file and both line numbers, and the file is left as it
  is.

Files named in records
----------------------
A record may name a file of the session (an x-y scan's images), as a path
relative to the session folder. :func:`session_file` is the only way to turn
it into a path: an absolute path, a ``..`` or a symbolic link that leaves the
folder is refused, naming the line, so a records file cannot make pkmcal open
a file elsewhere.

Values in ``records.csv``
-------------------------
Floats are written with ``repr(float(v))`` (shortest string that round-trips),
so they read back bit-for-bit; ints with ``str(int(v))``; strings as given;
``None`` as an empty field. Reading back, a field is an ``int`` if it looks
like one (``[+-]digits``), else a ``float`` if it looks like one (including
``inf`` and ``nan``), else it stays a ``str``; an empty field is missing.
Consequently a string that looks like a number (``"12"``) reads back as a
number, and ``""`` reads back like ``None``.
"""

from __future__ import annotations

import copy
import csv
import errno
import importlib.metadata
import io
import json
import math
import os
import re
import socket
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pkmcal.common.atomic import atomic_write, fsync_dir

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

__all__ = [
    "Session",
    "SessionError",
    "SessionExistsError",
    "SessionMismatchError",
    "CorruptRecordsError",
    "DuplicateRecordError",
    "OutsideSessionError",
    "session_file",
    "record_line",
    "pkmcal_version",
    "FORMAT",
    "VERSION",
]

FORMAT = "pkmcal-session"
"""Value of the ``format`` field of every session's metadata.json."""

VERSION = 1
"""Version of the session layout written (and the only one read) by this module."""

METADATA_NAME = "metadata.json"
RECORDS_NAME = "records.csv"
TORN_NAME = "records.torn"
LOCK_NAME = "session.lock"

# Leftovers of an atomic write interrupted by a crash. They are ours, so they
# neither make a folder "not a session" nor survive the next writer.
_TEMP_RE = re.compile(r"^\.(?:metadata\.json|records\.csv)\..*\.tmp$")

_INT_RE = re.compile(r"[+-]?[0-9]+")
_FLOAT_RE = re.compile(
    r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|inf|infinity|nan)",
    re.IGNORECASE,
)

_MISSING = object()


# --------------------------------------------------------------------------- errors


class SessionError(Exception):
    """Base class of session errors; the message names the folder or file concerned.

    Attributes
    ----------
    path : pathlib.Path or None
        The folder or file the error is about.
    """

    def __init__(self, message: str, *, path: os.PathLike | str | None = None):
        super().__init__(message)
        self.path = None if path is None else Path(path)


class SessionExistsError(SessionError):
    """The folder already holds a session and ``resume=False`` was passed.

    Attributes
    ----------
    count : int
        Number of records already in the session.
    """

    def __init__(self, message: str, *, path, count: int):
        super().__init__(message, path=path)
        self.count = count


class SessionMismatchError(SessionError):
    """Resuming into a folder made for another kind, columns, grid or plan.

    Attributes
    ----------
    field : str
        Path of the first differing field, e.g. ``"identity.grid.spacing"``.
    on_disk, requested
        The two differing values (``None`` stands in for a missing one in
        these attributes; the message says "missing").
    """

    def __init__(self, message: str, *, path, field: str, on_disk, requested):
        super().__init__(message, path=path)
        self.field = field
        self.on_disk = on_disk
        self.requested = requested


class CorruptRecordsError(SessionError):
    """A bad line in records.csv that is not the last one (the file is left untouched).

    Attributes
    ----------
    line : int
        1-based line number of the bad line (the header is line 1).
    """

    def __init__(self, message: str, *, path, line: int):
        super().__init__(message, path=path)
        self.line = line


class DuplicateRecordError(CorruptRecordsError):
    """records.csv holds the same record twice (the file is left untouched).

    Attributes
    ----------
    line : int
        1-based line number of the repeated line (the header is line 1).
    first_line : int
        1-based line number of the earlier line it repeats.
    """

    def __init__(self, message: str, *, path, line: int, first_line: int):
        super().__init__(message, path=path, line=line)
        self.first_line = first_line


class OutsideSessionError(SessionError):
    """A record names a file outside its session folder (nothing was opened).

    Attributes
    ----------
    line : int or None
        1-based line number of the record in records.csv, when known.
    name : str
        The path as the record gives it.
    """

    def __init__(self, message: str, *, path, line: int | None, name: str):
        super().__init__(message, path=path)
        self.line = line
        self.name = name


# --------------------------------------------------------------------------- helpers


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def pkmcal_version() -> str:
    """The installed pkmcal's version (``"unknown"`` when it runs from a tree that is not installed)."""
    try:
        return importlib.metadata.version("pkmcal")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _atomic_write(target: Path, data: bytes) -> None:
    """Replace ``target`` with ``data`` so that a crash leaves either the old or the new file."""
    atomic_write(target, data)


def _parse_value(text: str):
    """Field text -> None (empty), int, float or str; see the module docstring."""
    if text == "":
        return None
    if _INT_RE.fullmatch(text):
        return int(text)
    if _FLOAT_RE.fullmatch(text):
        return float(text)
    return text


def _field_class(text: str) -> str:
    if text == "":
        return "empty"
    if _INT_RE.fullmatch(text):
        return "int"
    if _FLOAT_RE.fullmatch(text):
        return "float"
    return "str"


def _format_value(column: str, value) -> str:
    if value is None:
        return ""
    # bool is an int subclass; writing it as 1/0 or "True" would both come back
    # as something else, so make the caller choose.
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"column {column!r}: bool values are not supported; "
                        f"store int(value) or a string")
    if isinstance(value, str):
        if "\n" in value or "\r" in value or "\0" in value:
            raise ValueError(f"column {column!r}: strings may not contain line breaks or NUL, "
                             f"got {value!r}")
        return value
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        # float() first: repr(np.float64) is "np.float64(...)" under numpy 2.
        return repr(float(value))
    raise TypeError(f"column {column!r}: cannot store a {type(value).__name__} "
                    f"({value!r}); use int, float, str or None")


def _csv_lines(rows: list[list[str]]) -> bytes:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue().encode("utf-8")


def _csv_line(fields: list[str]) -> bytes:
    return _csv_lines([fields])


def _parse_csv_line(raw: bytes) -> list[str] | None:
    """One line (without its newline) -> fields, or None if it is not a clean CSV line."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        return None
    # NULs are what a power cut typically leaves where data had not reached the disk.
    if "\0" in text or "\r" in text:
        return None
    try:
        rows = list(csv.reader([text], strict=True))
    except csv.Error:
        return None
    return rows[0] if len(rows) == 1 else []


def _show(value) -> str:
    if value is _MISSING:
        return "missing"
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 200 else text[:197] + "..."


def _json_normalise(value, what: str):
    # What is compared on resume is what JSON gives back (tuples become lists,
    # keys become strings), so compare the requested value in that form too.
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{what} must be JSON-serialisable: {exc}") from None


def _same_scalar(a, b) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
            return True
        # 5 and 5.0 are the same grid spacing.
        return a == b
    return type(a) is type(b) and a == b


def _first_difference(disk, req, path: str):
    """First differing (path, on_disk, requested) between two JSON values, or None."""
    if isinstance(disk, dict) and isinstance(req, dict):
        for key in list(req) + [k for k in disk if k not in req]:
            sub = f"{path}.{key}"
            if key not in disk:
                return sub, _MISSING, req[key]
            if key not in req:
                return sub, disk[key], _MISSING
            diff = _first_difference(disk[key], req[key], sub)
            if diff:
                return diff
        return None
    if isinstance(disk, list) and isinstance(req, list):
        for i in range(max(len(disk), len(req))):
            sub = f"{path}[{i}]"
            if i >= len(disk):
                return sub, _MISSING, req[i]
            if i >= len(req):
                return sub, disk[i], _MISSING
            diff = _first_difference(disk[i], req[i], sub)
            if diff:
                return diff
        return None
    if isinstance(disk, (dict, list)) or isinstance(req, (dict, list)):
        return path, disk, req
    return None if _same_scalar(disk, req) else (path, disk, req)


# --------------------------------------------------------------------------- records scanning


@dataclass
class _Torn:
    offset: int  # where the bad last line starts; the file is cut back to here
    data: bytes
    line: int


class _Scanner:
    """Incremental reader of records.csv data lines.

    Keeps the raw field strings of every good line and, per column, the class
    of values seen so far, which is what lets a garbled last line be told from
    a good one; and the line of every record key seen, which is what tells a
    repeated record.
    """

    def __init__(self, file: Path, columns: list[str], key: list[str] | None = None):
        self.file = file
        self.columns = columns
        self.rows: list[list[str]] = []
        self.classes: list[set[str]] = [set() for _ in columns]
        self.end = 0          # byte offset just past the last good line
        self.next_line = 2    # 1-based number of the next line to read (header is 1)
        self.key = None if key is None else list(key)
        self._key_idx = None if key is None else [columns.index(c) for c in key]
        self.lines: dict[tuple, int] = {}   # record key -> line number

    def record_key(self, fields: list[str]) -> tuple:
        """The key of a record: its key columns' values, or, without a key, its whole text."""
        if self._key_idx is None:
            return tuple(fields)
        return tuple(_parse_value(fields[i]) for i in self._key_idx)

    def describe_key(self, key: tuple) -> str:
        if self.key is None:
            return ""
        return " (" + ", ".join(f"{c} = {_show(v)}" for c, v in zip(self.key, key)) + ")"

    def repeated(self, fields: list[str]) -> int | None:
        """Line number of an earlier record with the key of ``fields``, or None."""
        return self.lines.get(self.record_key(fields))

    def add(self, fields: list[str]) -> None:
        """Take a good line as the next record (line ``next_line``)."""
        self.lines.setdefault(self.record_key(fields), self.next_line)
        self.next_line += 1
        self.rows.append(fields)
        for cls, text in zip(self.classes, fields):
            cls.add(_field_class(text))

    def _fits_types(self, fields: list[str]) -> bool:
        for cls, text in zip(self.classes, fields):
            numeric = bool(cls) and cls <= {"int", "float", "empty"} and cls != {"empty"}
            if numeric and _field_class(text) == "str":
                return False
        return True

    def feed(self, data: bytes, offset: int) -> _Torn | None:
        """Consume ``data`` (file bytes from ``offset == self.end``).

        Returns the bad last line, if any, without consuming it; raises
        :class:`CorruptRecordsError` for a bad line that is not the last.
        """
        lines = []  # (start offset, raw line without newline or None if no newline)
        pos = 0
        while pos < len(data):
            nl = data.find(b"\n", pos)
            if nl < 0:
                lines.append((pos, data[pos:], False))
                break
            lines.append((pos, data[pos:nl], True))
            pos = nl + 1
        for k, (start, raw, complete) in enumerate(lines):
            last = k == len(lines) - 1
            line_no = self.next_line
            fields = _parse_csv_line(raw) if complete else None
            good = fields is not None and len(fields) == len(self.columns)
            if good and last:
                # A complete-looking last line can still be garbage written
                # during a power cut; a number column that suddenly holds text
                # gives it away.
                good = self._fits_types(fields)
            if not good:
                if last:
                    return _Torn(offset + start, data[start:], line_no)
                why = ("wrong number of fields" if fields is not None
                       else "not a valid CSV line of text")
                raise CorruptRecordsError(
                    f"{self.file}: line {line_no} is corrupt ({why}; expected "
                    f"{len(self.columns)} fields {self.columns}) and is not the last line, "
                    f"so it cannot be a reading cut short by a crash; the file was not "
                    f"modified. Inspect it and repair it by hand.",
                    path=self.file, line=line_no)
            first = self.repeated(fields)
            if first is not None:
                raise self.duplicate(fields, line_no, first)
            self.add(fields)
            self.end = offset + start + len(raw) + 1
        return None

    def duplicate(self, fields: list[str], line: int, first: int) -> DuplicateRecordError:
        if self.key is None:
            what = f"line {line} repeats line {first} exactly"
        else:
            what = (f"lines {first} and {line} hold the same record"
                    f"{self.describe_key(self.record_key(fields))}")
        return DuplicateRecordError(
            f"{self.file}: {what}; a session holds each reading once, so one of them was "
            f"copied in by hand or by a tool. The file was not modified: delete the line "
            f"that does not belong (or restore the file from a backup), then load the "
            f"session again.", path=self.file, line=line, first_line=first)


def _read_header(file: Path, data: bytes, columns: list[str]) -> tuple[int, bool]:
    """Check the header line; return (offset past it, whether its newline is missing)."""
    nl = data.find(b"\n")
    raw = data if nl < 0 else data[:nl]
    fields = _parse_csv_line(raw)
    if fields != columns:
        shown = raw[:200].decode("utf-8", "replace")
        raise CorruptRecordsError(
            f"{file}: line 1 (header) is {shown!r}, expected the columns {columns}",
            path=file, line=1)
    return (len(data), True) if nl < 0 else (nl + 1, False)


# --------------------------------------------------------------------------- files named in records


def record_line(index: int) -> int:
    """The line of records.csv that holds row ``index`` of :meth:`Session.records` (header: line 1).

    >>> record_line(0)
    2
    """
    return int(index) + 2


def session_file(folder, name, *, line: int | None = None, column: str | None = None) -> Path:
    """The path of a file that a record of the session in ``folder`` names, checked to stay inside it.

    Parameters
    ----------
    folder : str or os.PathLike
        The session folder.
    name : str
        The path as the record gives it, relative to ``folder`` with ``/``
        between its parts (``images/c00/p00012_laser.png``).
    line : int, optional
        The record's line in records.csv (:func:`record_line`), named in the error.
    column : str, optional
        The column that holds ``name``, named in the error.

    Returns
    -------
    pathlib.Path
        ``folder / name``. Nothing is opened.

    Raises
    ------
    OutsideSessionError
        ``name`` is empty, absolute, holds a backslash, a NUL or a ``..`` part,
        or leads out of ``folder`` through a symbolic link.

    Examples
    --------
    >>> session_file("s", "images/c00/p00000_laser.png").as_posix()
    's/images/c00/p00000_laser.png'
    >>> session_file("s", "../x.png", line=7, column="laser_png")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    pkmcal.session.OutsideSessionError: s/records.csv: line 7, column 'laser_png': ...
    """
    folder = Path(folder)
    text = name if isinstance(name, str) else ""
    parts = text.split("/")
    if not isinstance(name, str) or not name:
        why = f"{_show(name)} is not a file name"
    elif "\0" in text or "\\" in text:
        why = "it holds a NUL or a backslash"
    elif text.startswith("/") or (len(text) > 1 and text[1] == ":"):
        why = "it is an absolute path"
    elif ".." in parts:
        why = "it climbs out of the folder with '..'"
    else:
        target = folder / text
        try:
            inside = target.resolve().is_relative_to(folder.resolve())
        except (OSError, RuntimeError):  # a symlink loop
            inside = False
        if inside:
            return target
        why = "a symbolic link leads it out of the folder"
    where = ", ".join(x for x in (f"line {line}" if line is not None else "",
                                  f"column {column!r}" if column else "") if x)
    raise OutsideSessionError(
        f"{folder / RECORDS_NAME}: {where + ': ' if where else ''}the record names the file "
        f"{_show(name)}, which is not inside the session folder ({why}); a record may name only "
        f"files of its session, as paths relative to it such as images/c00/p00000_laser.png. "
        f"Nothing was opened: correct the record, or take that stop again in a new session.",
        path=folder / RECORDS_NAME, line=line, name=text)


# --------------------------------------------------------------------------- lock


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or None
    except OSError:
        return None


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    if os.name == "nt":  # pragma: no cover
        # os.kill would terminate the process on Windows; assume alive and let
        # the user delete the lock by hand.
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        # A zombie has exited; it only waits to be reaped by its parent.
        if stat.rsplit(")", 1)[1].split()[0] in ("Z", "X"):
            return False
    except (OSError, IndexError):
        pass
    return True


class _Lock:
    """``session.lock``: created with O_EXCL and holding the owner's pid.

    Where ``fcntl`` exists the lock file is also ``flock``'ed for as long as it
    is held. The kernel drops that lock when the owner dies, which makes the
    take-over of a stale lock race-free: only the process that gets the flock
    may rewrite the file.
    """

    def __init__(self, folder: Path):
        self.file = folder / LOCK_NAME
        self.fd: int | None = None

    @staticmethod
    def _flock(fd: int) -> bool:
        if fcntl is None:  # pragma: no cover
            return True
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                return False
            raise
        return True

    @staticmethod
    def _owner_bytes() -> bytes:
        return f"{os.getpid()}\n{socket.gethostname()}\n{_boot_id() or ''}\n".encode()

    @staticmethod
    def _read_owner(fd: int) -> tuple[int | None, str | None, str | None]:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 4096).decode("utf-8", "replace")
        parts = text.split("\n")
        try:
            pid = int(parts[0])
        except ValueError:
            pid = None
        host = parts[1] if len(parts) > 1 and parts[1] else None
        boot = parts[2] if len(parts) > 2 and parts[2] else None
        return pid, host, boot

    def _same_file(self, fd: int) -> bool:
        try:
            return os.stat(self.file).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            return False

    def _claim(self, fd: int) -> None:
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        _write_all(fd, self._owner_bytes())
        os.fsync(fd)
        self.fd = fd

    def _refuse(self, pid, host) -> SessionError:
        if pid is None:
            return SessionError(
                f"{self.file.parent}: the session is already open for writing by another "
                f"process (lock file {self.file} is held but holds no valid pid); close "
                f"it there first", path=self.file)
        where = f" on host {host}" if host and host != socket.gethostname() else ""
        return SessionError(
            f"{self.file.parent}: the session is already open for writing by process "
            f"{pid}{where} (lock file {self.file}); close it there first. If process {pid} "
            f"is not a pkmcal session writer, delete {self.file}.", path=self.file)

    def _take_over(self) -> bool:
        try:
            fd = os.open(self.file, os.O_RDWR)
        except FileNotFoundError:
            return False  # released meanwhile: try creating it again
        try:
            locked = self._flock(fd)
            pid, host, boot = self._read_owner(fd)
            if not locked:
                raise self._refuse(pid, host)
            if not self._same_file(fd):
                os.close(fd)
                return False
            if pid is not None:
                if host is not None and host != socket.gethostname():
                    raise self._refuse(pid, host)
                rebooted = boot is not None and _boot_id() not in (None, boot)
                if not rebooted and _pid_alive(pid):
                    raise self._refuse(pid, host)
            self._claim(fd)
            return True
        except BaseException:
            if self.fd != fd:
                os.close(fd)
            raise

    def acquire(self) -> None:
        for _ in range(20):
            try:
                fd = os.open(self.file, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                if self._take_over():
                    return
                continue
            if not self._flock(fd):
                # Someone opened the new file and took it over before we
                # flocked it; they hold it now.
                os.close(fd)
                continue
            try:
                self._claim(fd)
            except BaseException:
                os.close(fd)
                raise
            return
        raise SessionError(f"{self.file}: could not take the session lock, "
                           f"it keeps changing hands", path=self.file)

    def release(self) -> None:
        fd, self.fd = self.fd, None
        if fd is None:
            return
        try:
            if self._same_file(fd):
                os.unlink(self.file)
        finally:
            os.close(fd)


# --------------------------------------------------------------------------- session


def _check_columns(columns) -> list[str]:
    if isinstance(columns, str) or not isinstance(columns, Iterable):
        raise TypeError(f"columns must be a list of column names, got {columns!r}")
    columns = list(columns)
    if not columns:
        raise ValueError("columns must name at least one column")
    for c in columns:
        if not isinstance(c, str) or not c or any(ch in c for ch in "\n\r\0"):
            raise ValueError(f"column names must be non-empty strings without line breaks, "
                             f"got {c!r}")
    dup = sorted({c for c in columns if columns.count(c) > 1})
    if dup:
        raise ValueError(f"duplicate column names: {dup}")
    return columns


def _check_key(key, columns: list[str]) -> list[str] | None:
    if key is None:
        return None
    if isinstance(key, str) or not isinstance(key, Iterable):
        raise TypeError(f"key must be a list of column names, got {key!r}")
    key = list(key)
    if not key:
        raise ValueError("key must name at least one column (or be None: the whole record is its key)")
    unknown = [c for c in key if c not in columns]
    if unknown:
        raise ValueError(f"key columns {unknown} are not columns of the session (columns are {columns})")
    if len(set(key)) != len(key):
        raise ValueError(f"key names a column twice: {key}")
    return key


def _read_metadata(folder: Path) -> dict:
    file = folder / METADATA_NAME
    try:
        text = file.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SessionError(f"{file}: not UTF-8 text (byte {exc.start}); the session "
                           f"metadata is damaged", path=file) from None
    except OSError as exc:
        raise SessionError(f"{file}: cannot read the session metadata: {exc.strerror}",
                           path=file) from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SessionError(f"{file}: not valid JSON: {exc.msg} at line {exc.lineno} "
                           f"column {exc.colno} (char {exc.pos}); the session metadata "
                           f"is damaged", path=file) from None
    if not isinstance(meta, dict):
        raise SessionError(f"{file}: expected a JSON object, got {type(meta).__name__}",
                           path=file)
    if meta.get("format") != FORMAT:
        raise SessionError(f"{file}: field 'format' is {_show(meta.get('format', _MISSING))}, "
                           f"expected {FORMAT!r}: not a pkmcal session", path=file)
    if meta.get("version") != VERSION:
        raise SessionError(f"{file}: field 'version' is {_show(meta.get('version', _MISSING))}; "
                           f"this pkmcal reads session version {VERSION} only", path=file)
    for field, typ in (("kind", str), ("columns", list), ("identity", dict)):
        if not isinstance(meta.get(field), typ):
            raise SessionError(f"{file}: field {field!r} is {_show(meta.get(field, _MISSING))}, "
                               f"expected a {typ.__name__}", path=file)
    if not all(isinstance(c, str) for c in meta["columns"]):
        raise SessionError(f"{file}: field 'columns' must hold strings, "
                           f"got {_show(meta['columns'])}", path=file)
    if not isinstance(meta.get("info", {}), dict):
        raise SessionError(f"{file}: field 'info' is {_show(meta['info'])}, expected an object",
                           path=file)
    key = meta.get("key")
    if key is not None and not (isinstance(key, list) and key and len(set(map(str, key))) == len(key)
                                and all(isinstance(c, str) and c in meta["columns"] for c in key)):
        raise SessionError(f"{file}: field 'key' is {_show(key)}, expected a list of distinct column "
                           f"names out of 'columns' {meta['columns']}", path=file)
    if not isinstance(meta.get("fingerprint", {}), (dict, type(None))):
        raise SessionError(f"{file}: field 'fingerprint' is {_show(meta['fingerprint'])}, expected an "
                           f"object", path=file)
    meta.setdefault("info", {})
    return meta


def _foreign_entries(folder: Path) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n != LOCK_NAME and not _TEMP_RE.match(n))


class Session:
    """A measurement session folder, open for appending (:meth:`open`) or read-only (:meth:`load`).

    Do not call the constructor; use :meth:`open` or :meth:`load`.

    Notes
    -----
    Every :meth:`append` is on disk (written and ``fsync``'ed) when it returns.
    The ``updated`` timestamp in the metadata is refreshed whenever the
    metadata is rewritten (:meth:`update_info`, :meth:`finish`, and
    :meth:`close` after appends), not on every append.
    """

    def __init__(self, folder: Path, meta: dict, scanner: _Scanner, *, writable: bool,
                 fd: int | None = None, lock: _Lock | None = None):
        self._folder = folder
        self._meta = meta
        self._scanner = scanner
        self._writable = writable
        self._fd = fd
        self._lock = lock
        self._closed = False
        self._broken: str | None = None
        self._dirty = False

    # ------------------------------------------------------------------ opening

    @classmethod
    def open(cls, path, *, kind: str, columns: list[str], identity: dict,
             info: dict | None = None, resume: bool = False, fingerprint: dict | None = None,
             key: list[str] | None = None) -> "Session":
        """Create a session, or continue one that stopped part-way.

        Parameters
        ----------
        path : str or os.PathLike
            Session folder. Created (with parents) if absent; an existing
            empty folder is used as is.
        kind : str
            What is measured, e.g. ``"z"`` or ``"z-verification"``.
        columns : list of str
            CSV columns of the records, in order.
        identity : dict
            JSON-able description of the grid/plan/machine. On resume it must
            equal the stored one (ints and floats of equal value are equal).
        info : dict, optional
            Free JSON-able metadata, not compared; merged into the stored
            ``info`` (on resume too).
        resume : bool
            Continue the session already in ``path``. With ``resume=True`` an
            absent or empty folder simply starts a new session.
        fingerprint : dict, optional
            JSON-able description of the setup that defines the measurement
            (machine, rig, tool, versions). On resume it must equal the stored
            one; see "What a resume checks" in the module docstring for a
            session that has none.
        key : list of str, optional
            Columns that tell the records apart, e.g. ``["phase", "cycle",
            "seq"]``: no two records may hold the same values in them. Without
            a key no record may repeat another line for line. Stored in the
            metadata; on resume it must equal the stored one (a session that
            stored none takes it on).

        Returns
        -------
        Session
            Open for appending, holding ``session.lock`` until :meth:`close`.

        Raises
        ------
        SessionExistsError
            ``path`` already holds a session and ``resume`` is False.
        SessionMismatchError
            On resume, ``kind``, ``columns``, ``identity``, ``fingerprint`` or
            ``key`` differ from the stored ones.
        CorruptRecordsError
            On resume, records.csv has a bad line that is not its last line.
        DuplicateRecordError
            On resume, two lines of records.csv hold the same record (the
            file is left as it is).
        SessionError
            ``path`` is not a session (and not empty), the metadata is
            unreadable, or another process has the session open.

        Notes
        -----
        On resume a bad last line of records.csv (no trailing newline, wrong
        number of fields, undecodable bytes, or text in a column that held
        only numbers so far) is the remains of a write cut short: its bytes
        are appended to ``records.torn`` (followed by a newline if they lack
        one), then records.csv is truncated to its last good line. The
        metadata ``info`` gets the resume time appended to ``resumed`` and
        the cut bytes added to ``torn_bytes``; ``finished`` is cleared.
        """
        folder = Path(path)
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"kind must be a non-empty string, got {kind!r}")
        columns = _check_columns(columns)
        key = _check_key(key, columns)
        if not isinstance(identity, Mapping):
            raise TypeError(f"identity must be a dict, got {type(identity).__name__}")
        identity = _json_normalise(dict(identity), "identity")
        info = _json_normalise(dict(info or {}), "info")
        if fingerprint is not None:
            if not isinstance(fingerprint, Mapping):
                raise TypeError(f"fingerprint must be a dict, got {type(fingerprint).__name__}")
            fingerprint = _json_normalise(dict(fingerprint), "fingerprint")
        setup = {"identity": identity, "info": info, "fingerprint": fingerprint, "key": key}

        if folder.exists() and not folder.is_dir():
            raise SessionError(f"{folder}: exists and is not a folder", path=folder)
        # Refuse a foreign folder before putting a lock file into it.
        if folder.is_dir() and not (folder / METADATA_NAME).exists() and _foreign_entries(folder):
            raise cls._not_a_session(folder)
        folder.mkdir(parents=True, exist_ok=True)

        lock = _Lock(folder)
        lock.acquire()
        try:
            for name in os.listdir(folder):
                if _TEMP_RE.match(name):
                    os.unlink(folder / name)
            if (folder / METADATA_NAME).exists():
                if not resume:
                    raise cls._exists(folder)
                session = cls._resume(folder, kind, columns, lock, **setup)
            else:
                if _foreign_entries(folder):
                    raise cls._not_a_session(folder)
                session = cls._create(folder, kind, columns, lock, **setup)
        except BaseException:
            lock.release()
            raise
        return session

    @staticmethod
    def _not_a_session(folder: Path) -> SessionError:
        names = _foreign_entries(folder)
        shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
        return SessionError(f"{folder}: the folder is not empty ({shown}) but has no "
                            f"{METADATA_NAME}: it is not a pkmcal session; choose a new "
                            f"or empty folder", path=folder)

    @staticmethod
    def _exists(folder: Path) -> SessionExistsError:
        try:
            meta = _read_metadata(folder)
            kind = f" of kind {meta['kind']!r}"
        except SessionError:
            kind = ""
        try:
            data = (folder / RECORDS_NAME).read_bytes()
            # A rough count is enough for the message; a torn last line has no newline.
            count = max(data.count(b"\n") - 1, 0)
        except OSError:
            count = 0
        return SessionExistsError(
            f"{folder}: already holds a pkmcal session{kind} with {count} records; "
            f"pass resume=True to continue it, or choose a new folder",
            path=folder, count=count)

    @classmethod
    def _create(cls, folder, kind, columns, lock, *, identity, info, fingerprint, key) -> "Session":
        now = _now()
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "kind": kind,
            "columns": columns,
            "identity": identity,
            **({} if fingerprint is None else {"fingerprint": fingerprint}),
            **({} if key is None else {"key": key}),
            "info": info,
            "pkmcal": pkmcal_version(),
            "created": now,
            "updated": now,
            "finished": None,
        }
        # Metadata first: a crash before records.csv exists leaves a session
        # that resume recognises and completes, not an unknown folder.
        cls._write_metadata_file(folder, meta)
        records = folder / RECORDS_NAME
        _atomic_write(records, _csv_line(columns))
        scanner = _Scanner(records, columns, key)
        scanner.end = records.stat().st_size
        fd = os.open(records, os.O_WRONLY | os.O_APPEND)
        return cls(folder, meta, scanner, writable=True, fd=fd, lock=lock)

    @classmethod
    def _resume(cls, folder, kind, columns, lock, *, identity, info, fingerprint, key) -> "Session":
        meta = _read_metadata(folder)
        for field, disk, req in (("kind", meta["kind"], kind),
                                 ("columns", meta["columns"], columns)):
            if disk != req:
                raise cls._mismatch(folder, field, disk, req)
        diff = _first_difference(meta["identity"], identity, "identity")
        if diff:
            raise cls._mismatch(folder, *diff)
        stored = meta.get("fingerprint")
        if stored is not None:
            diff = _first_difference(stored, _MISSING if fingerprint is None else fingerprint, "fingerprint")
            if diff:
                raise cls._mismatch(folder, *diff)
        elif fingerprint is not None:
            # Written before fingerprints were stored: resumed on its identity, as it always
            # was; the setup of this resume is what later resumes are held to.
            meta["fingerprint"] = fingerprint
            info = {**info, "fingerprint_since": _now()}
        if meta.get("key") is not None and key is not None and meta["key"] != key:
            raise cls._mismatch(folder, "key", meta["key"], key)
        key = meta.get("key") or key
        if key is not None:
            meta["key"] = key

        records = folder / RECORDS_NAME
        scanner = _Scanner(records, columns, key)
        torn_bytes = 0
        data = records.read_bytes() if records.exists() else b""
        if not data:
            # Crash between writing metadata.json and records.csv at creation.
            _atomic_write(records, _csv_line(columns))
            scanner.end = records.stat().st_size
        else:
            header_end, header_unterminated = _read_header(records, data, columns)
            scanner.end = header_end
            torn = scanner.feed(data[header_end:], header_end)
            if torn is not None:
                torn_bytes = len(torn.data)
                cls._save_torn(folder, torn.data)
                with open(records, "r+b") as f:
                    f.truncate(torn.offset)
                    f.flush()
                    os.fsync(f.fileno())
            if header_unterminated:
                with open(records, "ab") as f:
                    f.write(b"\n")
                    f.flush()
                    os.fsync(f.fileno())
                scanner.end += 1

        meta["info"].update(info)
        resumed = meta["info"].get("resumed")
        meta["info"]["resumed"] = (list(resumed) if isinstance(resumed, list) else []) + [_now()]
        previous = meta["info"].get("torn_bytes")
        meta["info"]["torn_bytes"] = (previous if isinstance(previous, int) else 0) + torn_bytes
        meta["finished"] = None
        fd = os.open(records, os.O_WRONLY | os.O_APPEND)
        session = cls(folder, meta, scanner, writable=True, fd=fd, lock=lock)
        try:
            session._write_metadata()
        except BaseException:
            os.close(fd)
            raise
        return session

    @staticmethod
    def _mismatch(folder, field, disk, req) -> SessionMismatchError:
        if field.startswith("fingerprint"):
            message = (f"{folder}: cannot resume, the session was measured with another setup: "
                       f"{field}: on disk {_show(disk)}, requested {_show(req)}. Resume it with the "
                       f"setup it was measured with (the original machine file, rig file, tool and "
                       f"pkmcal version), or choose a new session folder for this setup")
        else:
            message = (f"{folder}: cannot resume, the session was made for another "
                       f"{'grid/plan' if field.startswith('identity') else 'record layout'}: "
                       f"{field}: on disk {_show(disk)}, requested {_show(req)}; "
                       f"choose a new folder for the new plan")
        return SessionMismatchError(
            message,
            path=folder, field=field,
            on_disk=None if disk is _MISSING else disk,
            requested=None if req is _MISSING else req)

    @staticmethod
    def _save_torn(folder: Path, data: bytes) -> None:
        file = folder / TORN_NAME
        existed = file.exists()
        fd = os.open(file, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            # One fragment per line, so successive fragments stay apart.
            _write_all(fd, data if data.endswith(b"\n") else data + b"\n")
            os.fsync(fd)
        finally:
            os.close(fd)
        if not existed:
            fsync_dir(folder)

    @classmethod
    def load(cls, path, *, key: list[str] | None = None) -> "Session":
        """Open an existing session read-only, e.g. for analysis.

        Parameters
        ----------
        path : str or os.PathLike
            Session folder.
        key : list of str, optional
            The columns that tell the records apart, for a session whose
            metadata stores none (written before keys were stored); the
            stored key, when there is one, is used instead.

        Returns
        -------
        Session
            Read-only: :meth:`append` raises :class:`SessionError`. No lock
            is taken, so a session being written can be watched;
            :meth:`records`, :attr:`count`, :meth:`done` and :attr:`metadata`
            reflect the files at the time of the call.

        Raises
        ------
        SessionError
            No session in ``path`` or unreadable metadata.
        CorruptRecordsError
            records.csv has a bad line that is not its last line.
        DuplicateRecordError
            Two lines of records.csv hold the same record.

        Notes
        -----
        A bad last line (a write cut short) is left out of the records; the
        files are never modified.
        """
        folder = Path(path)
        if not (folder / METADATA_NAME).is_file():
            raise SessionError(f"{folder}: no {METADATA_NAME}, not a pkmcal session",
                               path=folder)
        meta = _read_metadata(folder)
        columns = list(meta["columns"])
        key = meta.get("key") or _check_key(key, columns)
        scanner = _Scanner(folder / RECORDS_NAME, columns, key)
        session = cls(folder, meta, scanner, writable=False)
        session._refresh()
        return session

    # ------------------------------------------------------------------ reading

    def _refresh(self) -> None:
        if self._writable:
            return  # the writer's in-memory rows are the file
        file = self._scanner.file
        columns = self._scanner.columns
        try:
            with open(file, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                if size < self._scanner.end:
                    # Not the file we read before: start over.
                    self._scanner = _Scanner(file, columns, self._scanner.key)
                if self._scanner.end == 0:
                    data = f.read()
                    if not data:
                        return
                    header_end, unterminated = _read_header(file, data, columns)
                    if unterminated:
                        return  # the writer completes the header line on resume
                    self._scanner.end = header_end
                    data = data[header_end:]
                else:
                    f.seek(self._scanner.end)
                    data = f.read()
        except FileNotFoundError:
            return  # created but crashed before records.csv: no records yet
        self._scanner.feed(data, self._scanner.end)

    @property
    def path(self) -> Path:
        """pathlib.Path: the session folder."""
        return self._folder

    @property
    def key(self) -> list[str] | None:
        """list of str or None: the columns that tell the records apart (None: the whole record)."""
        return None if self._scanner.key is None else list(self._scanner.key)

    def file(self, name, *, line: int | None = None, column: str | None = None) -> Path:
        """The session's file that a record names, refused if it lies outside the folder.

        Parameters and errors as :func:`session_file`, with this session's folder.
        """
        return session_file(self._folder, name, line=line, column=column)

    @property
    def columns(self) -> list[str]:
        """list of str: the record columns."""
        return list(self._scanner.columns)

    @property
    def writable(self) -> bool:
        """bool: True if opened with :meth:`open` (and not closed)."""
        return self._writable and not self._closed

    @property
    def metadata(self) -> dict:
        """dict: a copy of the metadata (re-read from disk for a read-only session)."""
        if not self._writable:
            self._meta = _read_metadata(self._folder)
        return copy.deepcopy(self._meta)

    @property
    def count(self) -> int:
        """int: number of complete records."""
        self._refresh()
        return len(self._scanner.rows)

    def done(self, key_columns: list[str]) -> set[tuple]:
        """Key tuples already recorded.

        Parameters
        ----------
        key_columns : list of str
            Columns making up the key, e.g. ``["point", "cycle"]``.

        Returns
        -------
        set of tuple
            One tuple per distinct key, values parsed field by field: ``int``
            if the text looks like an int, else ``float`` if it looks like a
            float, else ``str``; an empty field gives ``None``.

        Raises
        ------
        KeyError
            A key column is not a column of the session.
        """
        if isinstance(key_columns, str):
            key_columns = [key_columns]
        idx = []
        for c in key_columns:
            if c not in self._scanner.columns:
                raise KeyError(f"{self._scanner.file}: no column {c!r} "
                               f"(columns are {self._scanner.columns})")
            idx.append(self._scanner.columns.index(c))
        self._refresh()
        return {tuple(_parse_value(row[i]) for i in idx) for row in self._scanner.rows}

    def records(self):
        """All complete records as a DataFrame.

        Returns
        -------
        pandas.DataFrame
            One column per session column, in order. A column whose fields
            all look like ints is ``int64``; one whose fields all look like
            numbers (or are empty, which becomes NaN) is ``float64`` with the
            exact values appended; any other column holds the strings as
            written (``object``). Row ``i`` is line ``i + 2`` of records.csv
            (:func:`record_line`).
        """

        self._refresh()
        rows = self._scanner.rows
        data = {}
        for j, (name, cls) in enumerate(zip(self._scanner.columns, self._scanner.classes)):
            col = [row[j] for row in rows]
            if cls and cls <= {"int"}:
                values = [int(s) for s in col]
                try:
                    data[name] = np.array(values, dtype=np.int64)
                except OverflowError:
                    data[name] = np.array(values, dtype=object)
            elif cls and cls <= {"int", "float", "empty"} and cls != {"empty"}:
                data[name] = np.array([float(s) if s else math.nan for s in col], dtype=float)
            else:
                data[name] = np.array(col, dtype=object)
        return pd.DataFrame(data, columns=self._scanner.columns)

    # ------------------------------------------------------------------ writing

    def _check_open(self) -> None:
        if not self._writable:
            raise SessionError(f"{self._folder}: the session was opened read-only "
                               f"(Session.load); use Session.open(..., resume=True) to append",
                               path=self._folder)
        if self._closed:
            raise SessionError(f"{self._folder}: the session is closed", path=self._folder)

    def _check_writable(self) -> None:
        self._check_open()
        if self._broken:
            raise SessionError(f"{self._folder}: {self._broken}", path=self._folder)
        if self._meta.get("finished"):
            raise SessionError(f"{self._folder}: the session was finished at "
                               f"{self._meta['finished']}; reopen it with resume=True "
                               f"to add records", path=self._folder)

    def _format_row(self, row) -> list[str]:
        if not isinstance(row, Mapping):
            row = dict(row)
        columns = self._scanner.columns
        for c in columns:
            if c not in row:
                raise KeyError(f"{self._scanner.file}: row has no value for column {c!r}")
        extra = [k for k in row if k not in columns]
        if extra:
            raise ValueError(f"{self._scanner.file}: row has keys that are not columns: "
                             f"{extra} (columns are {columns})")
        return [_format_value(c, row[c]) for c in columns]

    def _write_lines(self, rows: list[list[str]]) -> None:
        data = _csv_lines(rows)
        try:
            _write_all(self._fd, data)
            os.fsync(self._fd)
        except BaseException as exc:
            # Take back a partial write, or the next append would glue onto it
            # and turn it into a corrupt middle line.
            try:
                os.ftruncate(self._fd, self._scanner.end)
                os.fsync(self._fd)
            except OSError:
                self._broken = (f"writing to {self._scanner.file} failed ({exc!r}) and the "
                                f"partial line could not be removed; close the session and "
                                f"reopen it with resume=True")
            raise
        for r in rows:
            self._scanner.add(r)
        self._scanner.end += len(data)
        self._dirty = True

    def append(self, row: Mapping[str, Any]) -> None:
        """Write one record and make it durable (flush + fsync) before returning.

        Parameters
        ----------
        row : mapping
            One value per column: int, float (numpy scalars too), str without
            line breaks, or None.

        Raises
        ------
        KeyError
            A column has no value in ``row``.
        ValueError
            ``row`` has keys that are not columns, a string holds a line
            break, or the record repeats one already in the session (its key,
            or, without a key, every field).
        TypeError
            A value of an unsupported type (including bool).
        SessionError
            The session is read-only, closed or finished.
        """
        self._check_writable()
        self._write_lines(self._check_new([self._format_row(row)]))

    def append_many(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Write several records with a single fsync.

        All rows are checked before anything is written, so an invalid row
        writes none of them. A crash during the call may keep any leading
        part of the batch.

        Parameters
        ----------
        rows : iterable of mapping
            As for :meth:`append`.
        """
        self._check_writable()
        lines = self._check_new([self._format_row(r) for r in rows])
        if lines:
            self._write_lines(lines)

    def _check_new(self, lines: list[list[str]]) -> list[list[str]]:
        """Refuse records that repeat one on disk or one before them in ``lines``."""
        batch: dict[tuple, int] = {}
        for k, fields in enumerate(lines):
            line = self._scanner.next_line + k
            key = self._scanner.record_key(fields)
            first = self._scanner.lines.get(key, batch.get(key))
            if first is not None:
                what = (f"its key{self._scanner.describe_key(key)} is that of line {first}"
                        if self._scanner.key is not None else f"it repeats line {first} exactly")
                raise ValueError(f"{self._scanner.file}: the record for line {line} was not written: "
                                 f"{what}; a session holds each reading once")
            batch[key] = line
        return lines

    @staticmethod
    def _write_metadata_file(folder: Path, meta: dict) -> None:
        text = json.dumps(meta, indent=2) + "\n"
        _atomic_write(folder / METADATA_NAME, text.encode("utf-8"))

    def _write_metadata(self) -> None:
        self._meta["updated"] = _now()
        self._write_metadata_file(self._folder, self._meta)
        self._dirty = False

    def update_info(self, **kw) -> None:
        """Merge ``kw`` into the metadata ``info`` and rewrite metadata.json atomically.

        Parameters
        ----------
        **kw
            JSON-able values.
        """
        self._check_open()
        kw = _json_normalise(kw, "info values")
        self._meta["info"].update(kw)
        self._write_metadata()

    def finish(self, **kw) -> None:
        """Mark the session finished (timestamp), merging ``kw`` into ``info``.

        After this, :meth:`append` is refused until the session is reopened
        with ``resume=True`` (which clears ``finished``).

        Parameters
        ----------
        **kw
            JSON-able values for ``info``, e.g. a summary of the run.
        """
        self._check_open()
        kw = _json_normalise(kw, "info values")
        self._meta["info"].update(kw)
        self._meta["finished"] = _now()
        self._write_metadata()

    def close(self) -> None:
        """Release the records file and the lock; refresh ``updated`` if records were appended.

        Safe to call more than once. Read-only sessions have nothing to release.
        """
        if self._closed:
            return
        self._closed = True
        if not self._writable:
            return
        try:
            if self._dirty:
                self._write_metadata()
        finally:
            try:
                os.close(self._fd)
            finally:
                self._lock.release()

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        try:
            self.close()
        except Exception:
            # The exception already in flight is the one worth seeing; the
            # records are durable regardless of this metadata refresh.
            pass

    def __repr__(self) -> str:
        mode = "closed" if self._closed else ("writable" if self._writable else "read-only")
        return (f"<Session {self._meta.get('kind')!r} at {str(self._folder)!r}: "
                f"{len(self._scanner.rows)} records, {mode}>")
