"""Digimatic dial indicator behind a serial converter, and an emulated converter for tests.

A Mitutoyo Digimatic indicator (the paper's ID-110M) has no serial port of its
own: a *converter* (Mitutoyo's DMX/USB-ITN family, or any of the small
Digimatic-to-RS-232/USB boxes) clocks the reading out of the indicator's data
cable when the computer asks for it. The usual dialogue, 9600 baud 8N1::

    computer  -> converter   b"1\\r"                 (request a reading)
    converter -> computer    b"01A+00012.345\\r"     (channel 01, A = data, +12.345)
    converter -> computer    b"91 1\\r"              (error header 91: no data / out of range)

Converters differ, so the request, the reply pattern, the unit and the sign
are settings of :class:`DigimaticIndicator`.

Where the unit of a reading comes from:

- the **Digimatic frame** itself, when the converter forwards it: the 13
  nibbles the indicator clocks out, sent as 13 hexadecimal characters
  (``FFFF001234530`` is +12.345 mm; spaces between them are allowed): ``d1-d4`` all ``F``, ``d5`` the
  sign (0 ``+``, 8 ``-``), ``d6-d11`` six BCD digits (most significant first),
  ``d12`` the decimal point position (0 to 5 digits after it), ``d13`` the
  unit flag (0 mm, 1 inch; 2-4 mm and 5-7 inch with a GO/NG result). The
  driver recognises such a reply whatever ``reply_pattern`` says, and reads its
  unit from the flag, never from the count of decimals;
- a ``reply_pattern`` with a named group ``unit`` (``mm``/``m``/``0`` or
  ``in``/``inch``/``i``/``"``/``1``), for converters that print the unit;
- otherwise the ``unit`` setting. Mitutoyo's ASCII reply ``01A+00012.345``
  carries no unit (``0`` code, ``1`` channel, ``A`` measurement item, the sign
  and the number with its decimal point): there the count of decimals is the
  only trace of the indicator's unit (a 0.001 mm indicator shows 3 decimals in
  mm, 5 in inch), which ``check_decimals`` compares with ``unit`` and
  ``resolution``.

:class:`EmulatedDigimatic` plays the converter on a pseudo-terminal or a local
TCP socket, answering with the spindle compression of a
:class:`pkmcal.sim.SimWorld` (or any function), with injectable faults (no
answer, empty answer, garbled answer, error code, disconnect). The driver opens
it exactly like a real port (``DigimaticIndicator.open(emulator.serve_pty())``
or ``DigimaticIndicator.open(f"socket://127.0.0.1:{emulator.serve_socket()}")``).
"""

from __future__ import annotations

import math
import os
import re
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import serial

from pkmcal.common.checks import positive, whole
from pkmcal.drivers.base import DeviceError, IndicatorError

__all__ = ["DigimaticIndicator", "EmulatedDigimatic", "DIGIMATIC_FAULTS", "DEFAULT_REPLY_PATTERN",
           "open_serial", "parse_digimatic_frame", "digimatic_frame", "FRAME_UNITS", "REPLY_FORMATS"]

DEFAULT_REPLY_PATTERN = r"^01A([+-])(\d+\.\d+)\r?$"
"""Reply of the Mitutoyo-style converters: ``01A`` + sign + digits with a decimal point."""

INCH = 25.4  # mm per inch

FRAME_UNITS = {0: "mm", 1: "inch", 2: "mm", 3: "mm", 4: "mm", 5: "inch", 6: "inch", 7: "inch"}
"""The unit flag ``d13`` of a Digimatic frame: 0 mm, 1 inch; instruments with a tolerance
judgement send 2/3/4 (mm: +NG, GO, -NG) and 5/6/7 (inch: +NG, GO, -NG)."""

_FRAME_LIKE = re.compile(r"[Ff]{4}[0-9A-Fa-f]*|[0-9A-Fa-f]{13}")
_UNIT_WORDS = {"mm": "mm", "m": "mm", "0": "mm", "in": "inch", "inch": "inch", "i": "inch", '"': "inch", "1": "inch"}


def parse_digimatic_frame(frame: str) -> tuple[float, str, int]:
    """The reading of a Digimatic frame: (value, unit, decimals).

    Parameters
    ----------
    frame : str
        The 13 nibbles ``d1 .. d13`` as hexadecimal characters, e.g.
        ``"FFFF001234530"`` (spaces between nibbles are ignored): ``FFFF``,
        the sign (0 ``+``, 8 ``-``), six BCD digits, the
        decimal point position (digits after the point, 0 to 5), the unit flag
        (:data:`FRAME_UNITS`).

    Returns
    -------
    value : float
        The reading in the frame's unit: ``sign * int(d6..d11) * 10**-d12``.
    unit : {"mm", "inch"}
        From the unit flag ``d13``.
    decimals : int
        ``d12``.

    Raises
    ------
    ValueError
        The frame is malformed; the message names the nibble and what it must be.

    Examples
    --------
    >>> parse_digimatic_frame("FFFF001234530")
    (12.345, 'mm', 3)
    >>> parse_digimatic_frame("FFFF800048631")
    (-0.486, 'inch', 3)
    """
    f = "".join(str(frame).split()).upper()
    if len(f) != 13 or any(c not in "0123456789ABCDEF" for c in f):
        raise ValueError(f"a Digimatic frame is 13 hexadecimal nibbles (FFFF, sign, 6 digits, decimal point, unit); "
                         f"{f!r} has {len(f)} characters" + ("" if all(c in "0123456789ABCDEF" for c in f)
                                                             else " and some that are not hexadecimal"))
    if f[:4] != "FFFF":
        raise ValueError(f"nibbles d1-d4 of a Digimatic frame are FFFF, got {f[:4]!r}")
    if f[4] not in "08":
        raise ValueError(f"nibble d5 (the sign) must be 0 (+) or 8 (-), got {f[4]!r}")
    bad = [f"d{6 + i}={c!r}" for i, c in enumerate(f[5:11]) if c not in "0123456789"]
    if bad:
        raise ValueError(f"nibbles d6-d11 (the digits) must be 0 to 9, got {', '.join(bad)}")
    point = int(f[11], 16)
    if point > 5:
        raise ValueError(f"nibble d12 (the decimal point position) must be 0 to 5, got {f[11]!r}")
    flag = int(f[12], 16)
    if flag not in FRAME_UNITS:
        raise ValueError(f"nibble d13 (the unit) must be 0 (mm) or 1 (inch) (2-7 with a GO/NG result), got {f[12]!r}")
    value = int(f[5:11]) / 10 ** point
    return (-value if f[4] == "8" else value) + 0.0, FRAME_UNITS[flag], point


def digimatic_frame(value: float, decimals: int = 3, unit: str = "mm") -> str:
    """The Digimatic frame (13 hexadecimal characters) of a reading shown with ``decimals`` decimals.

    Parameters
    ----------
    value : float
        In ``unit`` [mm or inch]; must fit six digits at ``decimals``.
    decimals : int
        0 to 5: the decimal point position ``d12``.
    unit : {"mm", "inch"}

    Raises
    ------
    ValueError
        ``decimals``, ``unit`` or the size of ``value`` out of the frame's range.

    Examples
    --------
    >>> digimatic_frame(-0.486, 3, "inch")
    'FFFF800048631'
    """
    whole(decimals, "decimals", "Digimatic frame", minimum=0, maximum=5)
    if unit not in ("mm", "inch"):
        raise ValueError(f"Digimatic frame: unit must be 'mm' or 'inch', got {unit!r}")
    value = float(value)
    count = round(abs(value) * 10 ** int(decimals)) if math.isfinite(value) else math.inf
    if count > 999_999:
        raise ValueError(f"Digimatic frame: {value!r} does not fit six digits with {decimals} decimals")
    sign = "8" if value < 0 and count else "0"
    return f"FFFF{sign}{count:06d}{int(decimals)}{0 if unit == 'mm' else 1}"

try:  # a pty or USB adapter that went away fails tcdrain/tcflush with termios.error, not an OSError
    import termios

    _PORT_ERRORS: tuple = (OSError, termios.error)
except ImportError:  # pragma: no cover - Windows
    _PORT_ERRORS = (OSError,)


def open_serial(url_or_port: str, *, baudrate: int, timeout: float, what: str):
    """Open a serial port or a pyserial URL (``socket://host:port``, ``rfc2217://``, ``loop://``).

    8 data bits, no parity, 1 stop bit; ``timeout`` is the port's read timeout [s].

    Raises
    ------
    DeviceError
        The port cannot be opened; the message names it (``what``: the device).
    """
    try:
        return serial.serial_for_url(str(url_or_port), baudrate=int(baudrate), bytesize=serial.EIGHTBITS,
                                     parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE, timeout=timeout,
                                     write_timeout=max(timeout, 1.0))
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DeviceError(f"{what}: cannot open '{url_or_port}': {exc}. Check the port name "
                          "(pkmcal.drivers.list_serial_ports() lists the ports this computer sees), that the "
                          "device is plugged in and that no other program holds the port.") from None


def _decimals_for(step: float) -> int:
    """Decimals a display of resolution ``step`` shows (0.001 -> 3, 0.0005 -> 4)."""
    return max(0, math.ceil(-math.log10(step) - 1e-9))


class DigimaticIndicator:
    """A Digimatic indicator read through a serial converter (the ``Indicator`` Protocol).

    Parameters
    ----------
    transport : serial-like
        An open port: ``write(bytes)``, ``read(n) -> bytes`` (returns fewer bytes,
        or none, after its timeout), optionally ``reset_input_buffer()``,
        ``flush()`` and ``close()``. A ``serial.Serial`` or
        ``serial.serial_for_url(...)`` object, as :meth:`open` makes.
    request : bytes
        What asks the converter for one reading.
    reply_pattern : str
        Regular expression a good reply (terminator stripped of ``\\n``, the
        ``\\r`` kept) must match. Its groups give the value: named groups
        ``sign`` and ``value``, or two groups (sign, digits), or one group (a
        signed number); a named group ``unit`` gives the reply's own unit
        (``mm``, ``m``, ``0`` / ``in``, ``inch``, ``i``, ``"``, ``1``). A reply
        that is a Digimatic frame (13 hexadecimal nibbles, ``FFFF...``) is read
        as one whatever the pattern, with the unit of its flag.
    unit : {"mm", "inch"}
        Unit of the numbers of replies that do not say theirs (Mitutoyo's
        ``01A`` format); inch readings are converted to mm.
    sign : {+1, -1}
        -1 flips the reading, for an indicator mounted or counting the other way
        (the reading must *grow* as the spindle is pushed in).
    timeout : float
        Longest wait for a complete reply [s].
    retries : int
        Extra requests after a timeout or an unreadable (garbled) reply. A reply
        the converter sends on purpose (an error code, an empty line for "no
        data") is not retried here: the procedures retry those.
    travel, resolution : float
        Spindle stroke and display step [mm] (the ID-110M: 12.7 and 0.001).
    check_decimals : bool
        Refuse a reply without a unit of its own whose number of decimals does
        not fit ``unit`` and ``resolution`` (3 for 0.001 mm in mm mode, 5 in
        inch mode): this is how an indicator switched to the other unit is
        caught when the converter does not say the unit. A reply that says its
        unit (a frame, a ``unit`` group) is converted by that unit instead.
    port : str, optional
        Name of the port for messages (default: the transport's ``port`` or ``repr``).

    Raises
    ------
    ValueError
        Bad settings.
    """

    def __init__(self, transport, *, request: bytes = b"1\r", reply_pattern: str = DEFAULT_REPLY_PATTERN,
                 unit: str = "mm", sign: int = +1, timeout: float = 1.0, retries: int = 2,
                 travel: float = 12.7, resolution: float = 0.001, check_decimals: bool = True,
                 port: str | None = None):
        if isinstance(request, str):
            request = request.encode("ascii")
        if not isinstance(request, (bytes, bytearray)) or not request:
            raise ValueError(f"Digimatic indicator: 'request' must be non-empty bytes, got {request!r}")
        try:
            self._pattern = re.compile(reply_pattern)
        except (re.error, TypeError) as exc:
            raise ValueError(f"Digimatic indicator: 'reply_pattern' {reply_pattern!r} is not a regular "
                             f"expression: {exc}") from None
        names = self._pattern.groupindex
        if not ({"value"} <= set(names) or self._pattern.groups in (1, 2)):
            raise ValueError(f"Digimatic indicator: 'reply_pattern' {reply_pattern!r} must have named groups "
                             "'sign' and 'value', or two groups (sign, digits), or one group (a signed number)")
        if unit not in ("mm", "inch"):
            raise ValueError(f"Digimatic indicator: 'unit' must be 'mm' or 'inch', got {unit!r}")
        if sign not in (1, -1) or isinstance(sign, bool):
            raise ValueError(f"Digimatic indicator: 'sign' must be +1 or -1, got {sign!r}")
        for name, v, u in (("timeout", timeout, "s"), ("travel", travel, "mm"), ("resolution", resolution, "mm")):
            positive(v, f"'{name}'", "Digimatic indicator", unit=u, strict=True)
        whole(retries, "'retries'", "Digimatic indicator", minimum=0, strict=True)
        self.transport = transport
        self.request = bytes(request)
        self.reply_pattern = reply_pattern
        self.unit = unit
        self.sign = int(sign)
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.travel = float(travel)
        self.resolution = float(resolution)
        self.check_decimals = bool(check_decimals)
        self.port = port or str(getattr(transport, "port", None) or getattr(transport, "name", None)
                                or repr(transport))
        self.decimals = (_decimals_for(self.resolution) if unit == "mm"
                         else _decimals_for(self.resolution / INCH))
        self._reopen: Callable[[], object] | None = None
        self._broken: Exception | None = None
        self._closed = False

    # ---------------------------------------------------------------- opening
    @classmethod
    def open(cls, url_or_port: str, *, baudrate: int = 9600, **kw) -> "DigimaticIndicator":
        """Open the converter on a serial port (``/dev/ttyUSB0``, ``COM3``) or a pyserial URL.

        9600 baud, 8 data bits, no parity, 1 stop bit. Keyword arguments as the
        class. After a lost connection (cable pulled, adapter reset) the next
        :meth:`read` opens the port again.

        Raises
        ------
        DeviceError
            The port cannot be opened; the message names it.
        """
        timeout = float(kw.get("timeout", 1.0))
        what = "Digimatic indicator"

        def connect():
            return open_serial(url_or_port, baudrate=baudrate, timeout=min(timeout, 0.5), what=what)

        ind = cls(connect(), port=str(url_or_port), **kw)
        ind._reopen = connect
        ind.baudrate = int(baudrate)
        return ind

    def describe(self) -> dict:
        """Settings for session metadata (no secrets)."""
        return {"driver": "digimatic", "port": self.port, "baudrate": getattr(self, "baudrate", None),
                "request": self.request.decode("ascii", "replace"),
                "reply_pattern": self.reply_pattern, "unit": self.unit, "sign": self.sign,
                "timeout": self.timeout, "retries": self.retries, "travel": self.travel,
                "resolution": self.resolution}

    def close(self) -> None:
        """Close the port (safe to call twice)."""
        self._closed = True
        self._drop()

    def _drop(self) -> None:
        t, self.transport = self.transport, None
        close = getattr(t, "close", None)
        if callable(close):
            try:
                close()
            except OSError:
                pass

    # ---------------------------------------------------------------- reading
    def read(self) -> float:
        """One reading [mm], growing as the spindle is pushed in.

        Raises
        ------
        IndicatorError
            No complete reply within ``timeout`` after ``retries`` + 1 requests
            (names the port and the timeout), a lost connection, an error code or
            an empty line from the converter, or a reply that does not match
            ``reply_pattern`` (the bytes are shown).
        """
        problems = []
        for _ in range(self.retries + 1):
            try:
                line = self._exchange()
            except _Timeout as exc:
                problems.append(str(exc))
                continue
            except _Lost as exc:
                raise IndicatorError(
                    f"Digimatic indicator on {self.port}: the connection was lost ({exc}); check the cable and "
                    "the converter's USB plug (the port is opened again on the next reading)") from None
            try:
                return self._parse(line)
            except _Garbled as exc:
                problems.append(str(exc))
                continue
        if all(p.startswith("no reply") for p in problems):
            got = problems[-1][len("no reply"):]
            raise IndicatorError(
                f"Digimatic indicator on {self.port}: no reply within the {self.timeout:g} s timeout to "
                f"{len(problems)} request(s) {self.request!r}{got}. Check that the indicator is switched on and "
                "plugged into the converter, the cable, and "
                "the port settings (9600 baud 8N1 by default).")
        raise IndicatorError(f"Digimatic indicator on {self.port}: {len(problems)} request(s) without a "
                             f"usable reply; last: {problems[-1]}")

    def _transport(self):
        if self._closed:
            raise IndicatorError(f"Digimatic indicator on {self.port}: the port is closed; open the indicator again")
        if self.transport is None or self._broken is not None:
            if self._reopen is None:
                if self.transport is None:
                    raise _Lost("the port is closed")
                raise _Lost(str(self._broken))
            self._drop()
            try:
                self.transport = self._reopen()
            except Exception as exc:  # DeviceError naming the port
                raise _Lost(f"opening the port again failed: {exc}") from None
            self._broken = None
        return self.transport

    def _exchange(self) -> bytes:
        """Flush stale input, send the request, return the reply line (up to ``\\r`` or ``\\n``)."""
        t = self._transport()
        try:
            reset = getattr(t, "reset_input_buffer", None)
            if callable(reset):
                reset()
            t.write(self.request)
            flush = getattr(t, "flush", None)
            if callable(flush):
                flush()
            deadline = time.monotonic() + self.timeout
            buf = bytearray()
            while True:
                chunk = t.read(1)
                if chunk:
                    if chunk in (b"\r", b"\n"):
                        if chunk == b"\n" and not buf:
                            continue   # the \n of a \r\n ending
                        return bytes(buf) + chunk
                    buf += chunk
                    if len(buf) > 256:
                        raise _Garbled(f"reply of more than 256 bytes without a line end: {bytes(buf[:64])!r}...")
                elif time.monotonic() >= deadline:
                    shown = f" (received {bytes(buf)!r} without the line end)" if buf else ""
                    raise _Timeout(f"no reply{shown}")
        except _PORT_ERRORS + (serial.SerialException,) as exc:
            self._broken = exc
            raise _Lost(str(exc) or type(exc).__name__) from None

    def _parse(self, line: bytes) -> float:
        """Reply line (with its ``\\r``/``\\n`` ending) -> reading [mm]."""
        body = line.rstrip(b"\r\n")
        if not body.strip():
            raise IndicatorError(
                f"Digimatic indicator on {self.port}: no data (the converter answered an empty line "
                f"{line!r}): the indicator is off, asleep, or its cable is not in the converter")
        m = self._pattern.search(line.rstrip(b"\n").decode("ascii", "replace"))
        text = body.decode("ascii", "replace").strip()
        frame = "".join(text.split())
        if m is None and _FRAME_LIKE.fullmatch(frame):
            try:
                value, unit, _ = parse_digimatic_frame(frame)
            except ValueError as exc:
                raise _Garbled(f"reply {line!r} is not a valid Digimatic frame: {exc} (a converter that forwards "
                               "the frame, with noise on the line or a wrong baud rate)") from None
            return self.sign * (value * INCH if unit == "inch" else value)
        if m is None and (text.startswith("91") or text[:1] in ("E", "e")):
            raise IndicatorError(
                f"Digimatic indicator on {self.port}: the converter answered with the error {line!r} (no data "
                "or out of range: the indicator gives no reading; check that it is on, shows a number, and "
                "that its cable sits firmly in the converter)")
        if m is None:
            raise _Garbled(f"reply {line!r} does not match the reply pattern {self.reply_pattern!r} (a different "
                           "converter, a wrong baud rate, or noise on the line)")
        names = self._pattern.groupindex
        if "value" in names:
            digits, sgn = m.group("value"), (m.group("sign") if "sign" in names else "")
        elif self._pattern.groups == 2:
            sgn, digits = m.group(1), m.group(2)
        else:
            sgn, digits = "", m.group(1)
        try:
            value = float(f"{sgn or ''}{digits}")
        except (TypeError, ValueError):
            raise _Garbled(f"reply {line!r}: {sgn or ''}{digits!r} is not a number") from None
        if not math.isfinite(value):
            raise _Garbled(f"reply {line!r}: {value} is not a finite number")
        said = m.group("unit") if "unit" in names else None
        if said is not None:
            unit = _UNIT_WORDS.get(said.strip().lower())
            if unit is None:
                raise _Garbled(f"reply {line!r}: its unit {said!r} is neither mm (mm, m, 0) nor inch (in, inch, i, "
                               "\", 1); check reply_pattern's group 'unit'")
            return self.sign * (value * INCH if unit == "inch" else value)
        if self.check_decimals:
            shown = digits.split(".")[1] if "." in digits else ""
            if len(shown) != self.decimals:
                other = "inch" if self.unit == "mm" else "mm"
                raise IndicatorError(
                    f"Digimatic indicator on {self.port}: the reply {line!r} has {len(shown)} decimals, but a "
                    f"{self.resolution:g} mm indicator in {self.unit} mode shows {self.decimals}: it looks to be "
                    f"switched to {other}. Switch the indicator to {self.unit} (its in/mm key), or set "
                    f"unit = \"{other}\" in the rig file (or check_decimals = false for another resolution).")
        if self.unit == "inch":
            value *= INCH
        return self.sign * value


class _Timeout(Exception):
    pass


class _Lost(Exception):
    pass


class _Garbled(Exception):
    pass


# ======================================================================== emulator

REPLY_FORMATS = ("01A", "frame")
"""What :class:`EmulatedDigimatic` answers: ``"01A"`` Mitutoyo's ASCII reply (``01A+00012.345\\r``,
no unit in it), ``"frame"`` the 13-nibble Digimatic frame in hexadecimal (``FFFF001234530\\r``,
unit flag last)."""

DIGIMATIC_FAULTS = ("silent", "empty", "garbled", "error", "partial", "disconnect", "inch")
"""Faults :class:`EmulatedDigimatic` can play, one per request:

``silent``      no answer at all (the driver times out);
``empty``       an empty line ``\\r`` (no data);
``garbled``     a reply with corrupted bytes (line noise, wrong baud rate);
``error``       the converter's error code (``91 1\\r``: no data / out of range);
``partial``     the first half of a reply, no line end (the driver times out and shows it);
``disconnect``  the connection is dropped (a socket client may connect again; a pty is gone);
``inch``        the reading in inch (an indicator switched to inch): 5 decimals, and the
                inch flag in a frame.
"""


class EmulatedDigimatic:
    """A Digimatic converter played on a pty or a local TCP socket, for tests.

    Parameters
    ----------
    world : SimWorld or callable or None
        Where readings come from: a SimWorld (its ``indicator_compression()``,
        plus the indicator's noise, clamped to the travel and quantised to the
        resolution, like :class:`pkmcal.drivers.SimIndicator`; each reading
        advances ``world.time`` by the indicator's read time), a function
        ``() -> float`` [mm], or None for the constant ``value``.
    faults : mapping or sequence, optional
        ``{request number (0-based): fault}``, or a sequence of faults for the
        first requests (None = a normal answer). Names in :data:`DIGIMATIC_FAULTS`.
        More can be queued with :meth:`inject`.
    value : float
        The constant reading when ``world`` is None [mm].
    rng : numpy.random.Generator, optional
        Noise of a SimWorld reading; default ``default_rng(world.spec.seed + 1)``.
    request : bytes
        The request it answers.
    error_reply : bytes
        What the ``error`` fault sends.
    reply_format : {"01A", "frame"}
        How readings are sent (:data:`REPLY_FORMATS`).

    Attributes
    ----------
    requests : int
        Requests answered (or faulted) so far.
    received : bytearray
        Every byte received, for protocol tests.
    sent : list of bytes
        Every reply sent, in order.
    """

    def __init__(self, world=None, *, faults: Mapping[int, str] | Sequence[str | None] | None = None,
                 value: float = 5.0, rng: np.random.Generator | None = None, request: bytes = b"1\r",
                 error_reply: bytes = b"91 1\r", reply_format: str = "01A"):
        if reply_format not in REPLY_FORMATS:
            raise ValueError(f"EmulatedDigimatic: reply_format must be one of {', '.join(REPLY_FORMATS)}, "
                             f"got {reply_format!r}")
        self.reply_format = reply_format
        self.world = None
        self.value_fn: Callable[[], float] | None = None
        if world is None:
            self.value_fn = lambda: float(value)
        elif callable(world) and not hasattr(world, "indicator_compression"):
            self.value_fn = world
        else:
            self.world = world
            self._rng = rng if rng is not None else np.random.default_rng(world.spec.seed + 1)
        self.request = bytes(request)
        self.error_reply = bytes(error_reply)
        self._planned: dict[int, str] = {}
        if isinstance(faults, Mapping):
            self._planned = {int(k): v for k, v in faults.items()}
        elif faults is not None:
            self._planned = {i: f for i, f in enumerate(faults) if f is not None}
        for f in self._planned.values():
            _check_fault(f)
        self._queue: deque[str] = deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closers: list[Callable[[], None]] = []
        self.requests = 0
        self.received = bytearray()
        self.sent: list[bytes] = []
        self.connections = 0

    # ---------------------------------------------------------------- faults
    def inject(self, fault: str, count: int = 1) -> None:
        """Play ``fault`` on the next ``count`` requests (after those already queued)."""
        _check_fault(fault)
        with self._lock:
            self._queue.extend([fault] * int(count))

    def clear_faults(self) -> None:
        """Forget every planned and queued fault: answer normally from now on."""
        with self._lock:
            self._queue.clear()
            self._planned.clear()

    def _next_fault(self) -> str | None:
        with self._lock:
            n = self.requests
            self.requests += 1
            if n in self._planned:
                return self._planned.pop(n)
            return self._queue.popleft() if self._queue else None

    # ---------------------------------------------------------------- answers
    def reading(self) -> float:
        """The reading a request gets now [mm]."""
        if self.world is None:
            return float(self.value_fn())
        spec = self.world.spec.indicator
        self.world.time += spec.read_time
        c = self.world.indicator_compression()
        if 0.0 < c < spec.travel and spec.noise > 0:
            c += self._rng.normal(0.0, spec.noise)
        c = min(max(c, 0.0), spec.travel)
        return round(c / spec.resolution) * spec.resolution

    def answer(self, fault: str | None) -> bytes | None:
        """The bytes sent for one request (None: nothing, or a disconnect)."""
        if fault in ("silent", "disconnect"):
            return None
        if fault == "empty":
            return b"\r"
        if fault == "error":
            return self.error_reply
        v = self.reading()
        if self.reply_format == "frame":
            good = (digimatic_frame(v / INCH, 5, "inch") if fault == "inch" else digimatic_frame(v, 3)) + "\r"
            good = good.encode("ascii")
        elif fault == "inch":
            return f"01A{'-' if v < 0 else '+'}{abs(v) / INCH:09.5f}\r".encode("ascii")
        else:
            good = f"01A{'-' if v < 0 else '+'}{abs(v):09.3f}\r".encode("ascii")
        if fault == "garbled":
            return good[:4] + b"\xfe?" + good[6:]
        if fault == "partial":
            return good[: len(good) // 2]
        return good

    def _handle(self, data: bytes, buf: bytearray, send: Callable[[bytes], None]) -> bool:
        """Consume received bytes; send answers. Returns False when the fault is a disconnect."""
        self.received += data
        buf += data
        while True:
            i = buf.find(self.request)
            if i < 0:
                keep = len(self.request) - 1
                del buf[: max(0, len(buf) - keep)]
                return True
            del buf[: i + len(self.request)]
            fault = self._next_fault()
            if fault == "disconnect":
                return False
            reply = self.answer(fault)
            if reply:
                # recorded before it is written: a client that has read a reply finds it in ``sent``
                # (after the write, the emulator's thread could still be between the two when the
                # client has read it and looks)
                self.sent.append(reply)
                send(reply)

    # ---------------------------------------------------------------- serving
    def serve_pty(self) -> str:
        """Serve on a new pseudo-terminal; returns its device path (``/dev/pts/N``).

        After a ``disconnect`` fault the pty is closed (like an unplugged USB
        adapter): the path does not come back.
        """
        import tty   # optional: POSIX only (tty needs termios), and only the emulator needs it

        master, slave = os.openpty()
        tty.setraw(slave)
        path = os.ttyname(slave)
        state = {"open": True}

        def close():
            if state["open"]:
                state["open"] = False
                for fd in (master, slave):
                    try:
                        os.close(fd)
                    except OSError:
                        pass

        def send(data: bytes):
            os.write(master, data)

        def loop():
            buf = bytearray()
            try:
                while not self._stop.is_set():
                    r, _, _ = select.select([master], [], [], 0.02)
                    if not r:
                        continue
                    try:
                        data = os.read(master, 4096)
                    except OSError:
                        break
                    if not data:
                        break
                    if not self._handle(data, buf, send):
                        break
            finally:
                close()

        self._start(loop, close)
        return path

    def serve_socket(self, port: int = 0) -> int:
        """Serve on ``127.0.0.1:port`` (0: a free port); returns the port.

        One client at a time; after a ``disconnect`` fault (or the client
        closing) the next client is accepted. Open it as
        ``socket://127.0.0.1:<port>``.
        """
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", int(port)))
        srv.listen(1)
        conns: list[socket.socket] = []

        def close():
            for s in conns + [srv]:
                try:
                    s.close()
                except OSError:
                    pass

        def loop():
            try:
                while not self._stop.is_set():
                    r, _, _ = select.select([srv], [], [], 0.02)
                    if not r:
                        continue
                    try:
                        conn, _ = srv.accept()
                    except OSError:
                        break
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    conns.append(conn)
                    self.connections += 1
                    self._serve_conn(conn)
                    conns.remove(conn)
                    try:
                        conn.close()
                    except OSError:
                        pass
            finally:
                close()

        self._start(loop, close)
        return srv.getsockname()[1]

    def _serve_conn(self, conn: socket.socket) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([conn], [], [], 0.02)
            except (OSError, ValueError):
                return
            if not r:
                continue
            try:
                data = conn.recv(4096)
            except OSError:
                return
            if not data:
                return
            try:
                if not self._handle(data, buf, conn.sendall):
                    # an abrupt drop: RST rather than an orderly close
                    conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    return
            except OSError:
                return

    def _start(self, loop, close) -> None:
        t = threading.Thread(target=loop, name="EmulatedDigimatic", daemon=True)
        self._closers.append(close)
        self._threads.append(t)
        t.start()

    def stop(self) -> None:
        """Stop serving and close every pty and socket (safe to call twice)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        for close in self._closers:
            close()
        self._threads.clear()
        self._closers.clear()

    def __enter__(self) -> "EmulatedDigimatic":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _check_fault(fault) -> None:
    if fault not in DIGIMATIC_FAULTS:
        raise ValueError(f"EmulatedDigimatic: unknown fault {fault!r}; known: {', '.join(DIGIMATIC_FAULTS)}")
