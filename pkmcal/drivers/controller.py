"""G-code motion controllers: Marlin, RepRapFirmware and Klipper over a byte stream.

:class:`GcodeController` implements the :class:`~pkmcal.drivers.Machine`
Protocol over any pyserial-like transport (a USB serial port, Klipper's
``/tmp/printer`` pseudo-terminal, ``socket://host:port``). The protocol is
the strict ping-pong every host uses: send one line, wait for its ``ok``.

What the driver guarantees:

- **every wait has a timeout**: a reply that never comes raises
  :class:`~pkmcal.drivers.DeviceError` naming the command and the timeout;
  ``busy:`` keep-alive lines extend the wait (the firmware is alive), up to
  ``move_timeout`` in total;
- **line numbers and checksums** (Marlin, RepRapFirmware): every line is sent
  as ``N<n> <command>*<xor>`` after ``M110 N0``; a ``Resend: n`` (or ``rs n``)
  request re-sends from line *n* at most ``max_resends`` times per command;
- **firmware errors** (``Error:...``, Klipper ``!! ...``, an unknown command)
  raise :class:`FirmwareError` carrying the firmware's own message verbatim; a
  halt (``Printer halted``, Klipper ``Shutdown``, an M112) leaves the controller
  refusing every further command until it is reconnected;
- **every reply paired with its command**: an ``ok`` that arrives before a
  line is sent answers nothing the driver is waiting for (a duplicate, or a
  late one) and is discarded; an ``ok`` that carries the line number
  (Marlin's ``ADVANCED_OK``, ``ok N12 P15 B3``) of an earlier line is
  discarded too; the count of discarded ones is :attr:`GcodeController.stray_oks`;
- **readings only after a real stop, at the commanded place**:
  :meth:`GcodeController.wait_until_stopped` sends ``M400`` (finish all moves)
  and then ``M114``, and returns only on the *position line* of the ``M114``
  reply. The firmware runs its commands in order, so that line cannot come
  before the moves have ended, whatever surplus ``ok`` came before it; and the
  position it reports must be the last move's target within the resolution of
  the report, or the wait raises :class:`~pkmcal.drivers.DeviceError`;
- **line noise**: bytes that are not printable ASCII in front of a reply
  (``b"\\x00\\xffok"``) are dropped and the reply is read; a line that is all
  noise is counted in :attr:`GcodeController.garbled_lines` and ignored;
- **envelope**: every move target is checked against the rig's
  :class:`~pkmcal.drivers.safety.Envelope` *before* anything is written;
- **emergency stop**: a ``KeyboardInterrupt`` while the driver waits and the
  machine may be moving sends ``M112`` at once and re-raises. It goes as a
  bare line, without line number or checksum: Marlin's emergency parser
  (``EMERGENCY_PARSER`` in Configuration_adv.h; without it M112 waits behind
  the queued commands), RepRapFirmware and Klipper act on it as it arrives.

A driver that has lost step with the firmware (a timeout, an interrupted wait)
refuses further commands: close it and open it again.
"""

from __future__ import annotations

import re
import threading
import time
from collections import deque
from dataclasses import dataclass
from functools import reduce

import numpy as np
import serial

from pkmcal.common.checks import non_negative, positive, whole
from pkmcal.drivers.base import DeviceError
from pkmcal.drivers.safety import Envelope

__all__ = ["GcodeController", "GcodeMachine", "FirmwareError", "Dialect", "DIALECTS", "get_dialect", "OutputSpec",
           "parse_outputs", "output_command", "template_regex", "checksum", "numbered_line", "parse_position",
           "format_number", "PLACEHOLDERS", "HALT_RE"]

_POLL = 0.05          # transport read timeout [s]: how often a wait checks its deadline
_HISTORY = 64         # numbered lines kept for resend requests


class FirmwareError(DeviceError):
    """The firmware reported an error.

    Attributes
    ----------
    firmware_message : str
        The firmware's own line, verbatim (e.g. ``"!! Must home axis first: ..."``).
    command : str or None
        The command it answered.
    halted : bool
        The firmware has stopped (halt, shutdown, emergency stop): it must be
        reset before the machine can move again.
    """

    def __init__(self, message: str, firmware_message: str, *, command: str | None = None, halted: bool = False):
        super().__init__(message)
        self.firmware_message = firmware_message
        self.command = command
        self.halted = halted


# ---------------------------------------------------------------------------- dialects

@dataclass(frozen=True)
class Dialect:
    """What differs between firmwares on the wire.

    name : ``"marlin"``, ``"reprap"`` or ``"klipper"``.
    line_numbers : default for ``N<n> ... *<xor>`` framing.
    ok_after_resend : the firmware acknowledges a line it rejected with an
        ``ok`` after its resend request (Marlin's ``Resend: n`` then ``ok``;
        RepRapFirmware answers its internal ``M998`` with ``rs n`` then ``ok``);
        the driver swallows that ``ok`` so that the next one belongs to the
        re-sent line.
    pin_output : how a digital/PWM output is switched: ``"m42_255"`` (Marlin
        ``M42 P<pin> S<0-255>``), ``"m42_1"`` (RRF ``M42 P<port> S<0-1>``, ports
        created with ``M950``) or ``"set_pin"`` (Klipper ``SET_PIN``).
    """

    name: str
    label: str
    line_numbers: bool
    ok_after_resend: bool
    pin_output: str


DIALECTS: dict[str, Dialect] = {
    "marlin": Dialect("marlin", "Marlin", line_numbers=True, ok_after_resend=True, pin_output="m42_255"),
    "reprap": Dialect("reprap", "RepRapFirmware", line_numbers=True, ok_after_resend=True, pin_output="m42_1"),
    "klipper": Dialect("klipper", "Klipper", line_numbers=False, ok_after_resend=False, pin_output="set_pin"),
}
_ALIASES = {"rrf": "reprap", "reprapfirmware": "reprap", "duet": "reprap"}


def get_dialect(dialect) -> Dialect:
    """The :class:`Dialect` of a name (``marlin``, ``reprap``/``rrf``, ``klipper``) or a Dialect."""
    if isinstance(dialect, Dialect):
        return dialect
    key = str(dialect).strip().lower()
    key = _ALIASES.get(key, key)
    if key not in DIALECTS:
        raise ValueError(f"unknown G-code dialect {dialect!r}; use one of {sorted(DIALECTS)} (or 'rrf')")
    return DIALECTS[key]


# ---------------------------------------------------------------------------- formatting

def checksum(text: str) -> int:
    """XOR of the bytes of ``text`` (the RepRap line checksum)."""
    return reduce(lambda a, b: a ^ b, text.encode("ascii"), 0)


def numbered_line(n: int, command: str) -> str:
    """``N<n> <command>*<checksum>``: a line with number and checksum."""
    body = f"N{int(n)} {command}"
    return f"{body}*{checksum(body)}"


def format_number(value: float, decimals: int = 3) -> str:
    """A number rounded to ``decimals`` without trailing zeros (``10`` , ``0.5``, ``-1.25``)."""
    s = f"{round(float(value), decimals) + 0.0:.{decimals}f}"
    if "." in s:
        s = s.rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _coord(value: float, decimals: int) -> str:
    return f"{round(float(value), decimals) + 0.0:.{decimals}f}"


_POS_RE = re.compile(r"X:\s*(-?\d+(?:\.\d*)?)\s+Y:\s*(-?\d+(?:\.\d*)?)\s+Z:\s*(-?\d+(?:\.\d*)?)")


def _position_and_step(lines) -> tuple[np.ndarray, np.ndarray] | None:
    """The first position (3,) [mm] in ``lines`` and the step (3,) [mm] of its last shown digits."""
    for line in lines:
        m = _POS_RE.search(line)
        if m:
            groups = m.groups()
            step = [10.0 ** -len(g.split(".")[1]) if "." in g else 1.0 for g in groups]
            return np.array([float(g) for g in groups]), np.array(step)
    return None


def parse_position(lines) -> np.ndarray | None:
    """The first ``X:.. Y:.. Z:..`` position (3,) [mm] in an ``M114`` reply, or None.

    Accepts Marlin (``X:0.00 Y:0.00 Z:0.00 E:0.00 Count X:0 ...``),
    RepRapFirmware (``X:0.000 Y:0.000 Z:0.000 E:0.000 Count 0 0 0 Machine ...``)
    and Klipper (``X:0.000 Y:0.000 Z:0.000 E:0.000``).
    """
    if isinstance(lines, str):
        lines = [lines]
    for line in lines:
        m = _POS_RE.search(line)
        if m:
            return np.array([float(g) for g in m.groups()])
    return None


# ---------------------------------------------------------------------------- outputs

@dataclass(frozen=True)
class OutputSpec:
    """How one named output (``"laser"``, ``"leds"``) is switched.

    kind : ``"pin"`` (M42 / SET_PIN), ``"spindle"`` (``M3 S..`` / ``M5``) or
        ``"template"`` (a G-code line with a placeholder).
    pin : Marlin pin number, RRF pin name (``"out3"``), Klipper ``output_pin``
        name, or the template.
    port : RRF GPIO port number (``M42 P<port>``).
    create : RRF: send ``M950 P<port> C"<pin>"`` at connect.
    s_max : spindle: the ``S`` value of full power (``M3 S<s_max>``).
    """

    name: str
    kind: str
    pin: object = None
    port: int | None = None
    create: bool = False
    s_max: float = 255.0


PLACEHOLDERS = {"value": 1.0, "pwm": 255.0, "percent": 100.0}
"""Placeholders of an output template and the value each takes at full power: ``{value}`` 0..1,
``{pwm}`` 0..255, ``{percent}`` 0..100 (an output at ``v`` in 0..1 writes ``v * PLACEHOLDERS[name]``)."""


def _is_template(spec) -> bool:
    return isinstance(spec, str) and "{" in spec


def _check_template(where: str, text: str) -> str:
    text = text.strip()
    names = re.findall(r"\{(\w*)\}", text)
    if (not names or any(n not in PLACEHOLDERS for n in names) or text.count("{") != len(names)
            or text.count("}") != len(names) or "\n" in text or ";" in text or not text.isascii()):
        raise ValueError(f"{where}: a G-code template must be one line holding {{value}} (0..1), {{pwm}} (0..255) "
                         f"or {{percent}} (0..100), e.g. \"M106 P1 S{{pwm}}\"; got {text!r}")
    return text


def template_regex(template: str) -> tuple[re.Pattern, str]:
    """A regular expression matching the commands a template makes, and its placeholder name."""
    name = re.findall(r"\{(\w*)\}", template)[0]
    parts = re.split(r"\{\w*\}", template)
    return re.compile(r"(-?\d+(?:\.\d*)?)".join(re.escape(p) for p in parts), re.IGNORECASE), name


def _is_spindle(spec) -> bool:
    if isinstance(spec, str):
        return spec.strip().upper() in ("M3", "M3/M5", "SPINDLE")
    if isinstance(spec, dict):
        return str(spec.get("mode", "")).strip().upper() in ("M3", "M3/M5", "SPINDLE")
    return False


def parse_outputs(dialect, outputs: dict | None) -> dict[str, OutputSpec]:
    """Output settings of a rig file -> :class:`OutputSpec` by name.

    Per dialect (``name = spec``):

    - Marlin: a pin number, ``laser = 4`` (``M42 P4 S0-255``);
    - RepRapFirmware: a pin name, ``laser = "out3"`` (ports numbered 0, 1, ...
      in order and created with ``M950 P<port> C"out3"`` at connect), or
      ``{port = 5, pin = "out3"}``, or ``{port = 5}`` for a port config.g creates;
    - Klipper: an ``[output_pin NAME]`` name, ``laser = "laser"`` (``SET_PIN``);
    - any dialect: ``"M3"`` or ``{mode = "M3", s_max = 1000}``: laser power by
      ``M3 S<value*s_max>`` and ``M5`` (Marlin LASER_FEATURE, RRF laser mode);
    - any dialect: a G-code template with ``{value}`` (0..1), ``{pwm}``
      (0..255) or ``{percent}`` (0..100), e.g. ``leds = "M106 P1 S{pwm}"``
      (LEDs on a fan output) or ``"SET_LED LED=ring WHITE={value}"`` (Klipper).

    Raises
    ------
    ValueError
        Naming the output and the expected form.
    """
    d = get_dialect(dialect)
    if outputs is None:
        return {}
    if not isinstance(outputs, dict):
        raise ValueError(f"outputs must map output names ('laser', 'leds') to pin settings, got "
                         f"{type(outputs).__name__}")
    specs: dict[str, OutputSpec] = {}
    used_ports = {int(s["port"]) for s in outputs.values() if isinstance(s, dict) and "port" in s
                  and not _is_spindle(s) and isinstance(s["port"], (int, float, str)) and str(s["port"]).isdigit()}
    next_port = 0
    for name, spec in outputs.items():
        name = str(name)
        where = f"output '{name}' ({d.label})"
        if _is_template(spec):
            specs[name] = OutputSpec(name, "template", pin=_check_template(where, spec))
            continue
        if _is_spindle(spec):
            s_max = positive(spec.get("s_max", 255.0) if isinstance(spec, dict) else 255.0, "s_max", where,
                             hint="the M3 S value of full power")
            specs[name] = OutputSpec(name, "spindle", s_max=s_max)
            continue
        pin = spec.get("pin") if isinstance(spec, dict) else spec
        if d.pin_output == "m42_255":
            try:
                pin_n = int(str(pin).strip())
            except (TypeError, ValueError):
                raise ValueError(f"{where}: expected a Marlin pin number (M42 P<pin>), e.g. {name} = 4, or "
                                 f"'M3' for laser power by M3/M5; got {spec!r}") from None
            specs[name] = OutputSpec(name, "pin", pin=whole(pin_n, "pin number", where, minimum=0))
        elif d.pin_output == "m42_1":
            if isinstance(spec, dict) and "port" in spec:
                try:
                    port = int(spec["port"])
                except (TypeError, ValueError):
                    raise ValueError(f"{where}: 'port' must be a GPIO port number, got {spec['port']!r}") from None
                pin_name = spec.get("pin")
                if pin_name is not None and not (isinstance(pin_name, str) and pin_name.strip()
                                                 and '"' not in pin_name and pin_name.isascii()):
                    raise ValueError(f"{where}: 'pin' must be a pin name such as \"out3\", got {pin_name!r}")
                specs[name] = OutputSpec(name, "pin", pin=None if pin_name is None else str(pin_name), port=port,
                                         create=pin_name is not None)
            elif isinstance(pin, str) and pin.strip() and '"' not in pin and pin.isascii():
                while next_port in used_ports:
                    next_port += 1
                specs[name] = OutputSpec(name, "pin", pin=pin.strip(), port=next_port, create=True)
                used_ports.add(next_port)
            else:
                raise ValueError(f"{where}: expected a pin name, e.g. {name} = \"out3\" (created with M950 at "
                                 f"connect), or {{port = 5, pin = \"out3\"}}, or {{port = 5}} for a port that "
                                 f"config.g creates; got {spec!r}")
        else:
            if not (isinstance(pin, str) and re.fullmatch(r"[A-Za-z0-9_]+", pin.strip() or "")):
                raise ValueError(f"{where}: expected the name of an [output_pin NAME] section of printer.cfg, "
                                 f"e.g. {name} = \"laser\"; got {spec!r}")
            specs[name] = OutputSpec(name, "pin", pin=pin.strip())
    return specs


def output_command(dialect, spec: OutputSpec, value: float) -> str:
    """The G-code line that sets output ``spec`` to ``value`` (0..1)."""
    d = get_dialect(dialect)
    v = float(value)
    if spec.kind == "spindle":
        return "M5" if v == 0.0 else f"M3 S{format_number(v * spec.s_max)}"
    if spec.kind == "template":
        return spec.pin.format(value=format_number(v), pwm=int(round(v * 255)), percent=format_number(v * 100))
    if d.pin_output == "m42_255":
        return f"M42 P{spec.pin} S{int(round(v * 255))}"
    if d.pin_output == "m42_1":
        return f"M42 P{spec.port} S{format_number(v)}"
    return f"SET_PIN PIN={spec.pin} VALUE={format_number(v)}"


# ---------------------------------------------------------------------------- reply classes

_RESEND_RE = re.compile(r"^(?:resend|rs)\b\s*:?\s*N?:?\s*(\d+)", re.IGNORECASE)
_RESEND_ERROR_RE = re.compile(r"checksum|line number|last line", re.IGNORECASE)
HALT_RE = re.compile(r"halted|kill\(\)|killed|shutdown|emergency stop|system stopped|not ready", re.IGNORECASE)
"""Words of a firmware message that says it has stopped (Marlin ``Printer halted``/``kill()``,
RepRapFirmware ``emergency stop``, Klipper ``Shutdown``/``not ready``): search an error line with it;
a match means the firmware must be reset before the machine moves again."""
_BUSY_RE = re.compile(r"^(?:echo:\s*)?busy\s*:", re.IGNORECASE)
_TEMP_RE = re.compile(r"^(?:T\d?|B|C|P|A):\s*-?\d", re.IGNORECASE)
_KLIPPER_STATE_RE = re.compile(r"^//\s*Klipper state:\s*(.*)$", re.IGNORECASE)
_UNKNOWN_RE = re.compile(r"unknown command", re.IGNORECASE)
_OK_LINE_RE = re.compile(r"^N(\d+)\b")       # after "ok": Marlin ADVANCED_OK's "N<line> P<planner> B<buffer>"
_REPLY_START_RE = re.compile(r"^(?:ok\b|ok:|X:|echo:|busy:|error|!!|//|resend\b|rs\s)", re.IGNORECASE)


def _is_ok(s: str) -> bool:
    low = s.lower()
    return low == "ok" or low.startswith("ok ") or low.startswith("ok:") or low.startswith("ok\t")


def _after_noise(raw: bytes) -> str | None:
    """The reply at the end of a line that noise bytes came in front of, or None.

    ``b"\\x00\\xfe~\\x11ok"`` -> ``"ok"``: what follows the last byte that is not
    printable ASCII, if it starts like a firmware reply (``ok``, ``X:``, ``echo:``,
    ``busy:``, ``Error``, ``!!``, ``//``, ``Resend``, ``rs``) right after that byte.
    Anything else (noise inside a reply, a reply that lost its start, a text with
    a non-ASCII character and a space before ``ok``) is None.
    """
    raw = raw.rstrip(b"\r")
    i = len(raw)
    while i > 0 and (0x20 <= raw[i - 1] <= 0x7E or raw[i - 1] == 0x09):
        i -= 1
    if i == 0:
        return None            # nothing but printable bytes: not a noise prefix
    s = raw[i:].decode("ascii").rstrip()
    return s if _REPLY_START_RE.match(s) else None


def _reply_text(raw: bytes) -> tuple[str | None, bool]:
    """A received line -> (its text or None, whether noise bytes were in it).

    A clean line is its UTF-8 text (Klipper messages may hold non-ASCII text).
    A line with bytes that do not decode, control characters, or non-ASCII
    characters right before a reply (noise that happens to be valid UTF-8) gives
    the reply behind the noise (:func:`_after_noise`), or None when nothing is left.
    """
    try:
        s = raw.decode("utf-8").rstrip("\r")
    except UnicodeDecodeError:
        return _after_noise(raw), True
    if any((ord(c) < 32 and c != "\t") or ord(c) == 127 for c in s):
        return _after_noise(raw), True
    if not s.isascii():
        behind = _after_noise(raw)
        if behind is not None:
            return behind, True
    return s, False


def _fmt_point(p) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in np.asarray(p, dtype=float)) + ")"


# ---------------------------------------------------------------------------- common Machine logic

class GcodeMachine:
    """The :class:`~pkmcal.drivers.Machine` Protocol in G-code, whatever carries the lines.

    What :class:`GcodeController` (a byte stream) and
    :class:`~pkmcal.drivers.moonraker.MoonrakerController` (HTTP) share: homing, moves checked
    against the envelope, ``M400`` stops, outputs, faults that refuse further commands, and the
    emergency stop on a ``KeyboardInterrupt`` while the machine may move.

    Parameters
    ----------
    dialect : {"marlin", "reprap", "klipper"} or Dialect
    envelope : Envelope
        The machine's safe limits; every move is checked before it is sent.
    timeout, move_timeout : float
        Longest wait for an ordinary command, and for ``G1``, ``G28``, ``M400`` and ``G4`` [s].
    outputs : dict or None
        ``{"laser": spec, "leds": spec}``, see :func:`parse_outputs`.
    feed : float
        Speed of moves without an explicit speed [mm/s].
    decimals : int
        Decimals of the coordinates sent (0 to 6; 3: 1 µm).
    settle : float
        Dwell after ``M400`` in :meth:`wait_until_stopped` [s].

    Notes
    -----
    A subclass sets ``_where`` (the port or address) and ``_who`` (how messages name the
    controller), and implements ``_run(command, timeout, **kw) -> list[str]`` (send one line, wait
    for its acknowledgement, return the reply's information lines; ``kw`` are the keywords its own
    ``_call`` calls pass), ``query_position()``, ``emergency_stop(reason)`` and
    ``_on_interrupt(command)`` (what an interrupted wait leaves behind). It may override
    ``_release()`` to free its transport when closed, and ``_confirm_stop()`` to check the end of
    a stop (see :meth:`wait_until_stopped`). Its ``connect()`` uses ``_call`` and
    ``_connect_outputs``.
    """

    def __init__(self, dialect, envelope: Envelope, timeout: float, move_timeout: float, outputs: dict | None,
                 feed: float, decimals: int, settle: float):
        self.dialect = get_dialect(dialect)
        if not isinstance(envelope, Envelope):
            raise TypeError("envelope must be a pkmcal.drivers.safety.Envelope(radius, z_min, z_max) with the "
                            f"machine's safe limits, got {type(envelope).__name__}")
        self.envelope = envelope
        self.timeout = positive(timeout, "timeout", unit="s")
        self.move_timeout = positive(move_timeout, "move_timeout", unit="s")
        self.feed = positive(feed, "feed", unit="mm/s")
        self.decimals = whole(decimals, "decimals", minimum=0, maximum=6, hint="of the coordinates sent")
        self.settle = non_negative(settle, "settle", unit="s", hint="a dwell after each stop")
        self.outputs = parse_outputs(self.dialect, outputs)
        self.output_values: dict[str, float] = {}
        self._position: np.ndarray | None = None
        self._target: np.ndarray | None = None   # where the last move was sent; None: the firmware's to say
        self._motion_pending = False
        self._fault: str | None = None
        self._closed = False

    # -- the Machine Protocol --------------------------------------------------
    def home(self) -> None:
        """Run the homing cycle (``G28``), wait for the end of motion, read the position."""
        self._call("G28", motion=True)
        self._target = None                  # where homing ends is the firmware's to say
        reported = self._wait_stopped()
        self._position = reported if reported is not None else self.query_position()

    def move_to(self, commanded, *, speed: float | None = None) -> None:
        """Send ``G1 X.. Y.. Z.. F..`` to ``commanded`` (3,) [mm] at ``speed`` [mm/s].

        Raises
        ------
        EnvelopeError
            The command (as rounded for sending) lies outside the envelope;
            nothing is written.
        """
        try:
            p = np.asarray(commanded, dtype=float).reshape(3)
        except (TypeError, ValueError):
            raise ValueError(f"move target must be a position (x, y, z) [mm], got {commanded!r}") from None
        cmd = np.round(p, self.decimals) + 0.0
        self.envelope.check(cmd, what="move to")
        f = self.feed if speed is None else positive(speed, "speed", unit="mm/s")
        line = (f"G1 X{_coord(cmd[0], self.decimals)} Y{_coord(cmd[1], self.decimals)} "
                f"Z{_coord(cmd[2], self.decimals)} F{format_number(f * 60.0, 1)}")
        self._call(line, motion=True)
        self._position = cmd
        self._target = cmd

    def wait_until_stopped(self) -> None:
        """``M400``: return once every queued move has finished (then dwell ``settle`` s).

        :class:`GcodeController` then confirms the stop with ``M114``: it returns only on the
        position line of that reply, which the firmware sends after the moves have ended, and
        only if the position is the last move's target (see :meth:`GcodeController.wait_until_stopped`).

        Raises
        ------
        DeviceError
            No acknowledgement in time, or (serial controllers) the machine stopped elsewhere than
            the last move was sent.
        """
        self._wait_stopped()

    def _wait_stopped(self) -> np.ndarray | None:
        """``M400``, the ``settle`` dwell and :meth:`_confirm_stop`; the reported position (3,) [mm] or None."""
        self._call("M400", motion=True)
        if self.settle > 0:
            self._call(f"G4 P{int(round(self.settle * 1000))}", motion=True)
        reported = self._confirm_stop()
        self._motion_pending = False
        return reported

    def _confirm_stop(self) -> np.ndarray | None:
        """Check the end of a stop; the position (3,) [mm] the firmware reported, or None (not checked).

        Moonraker needs no check: each HTTP request returns when its G-code has completed, so the
        answer to ``M400`` cannot be another command's.
        """
        return None

    def set_output(self, name: str, value: float) -> None:
        """Switch output ``name`` to ``value`` (0 off .. 1 full on)."""
        name = str(name)
        if name not in self.outputs:
            raise ValueError(f"output '{name}' is not configured for this {self.dialect.label} controller "
                             f"(configured: {sorted(self.outputs) or 'none'}); add it to the controller's "
                             "outputs in the rig file, e.g. laser = 4 (Marlin pin), \"out3\" (RRF) or "
                             "\"laser\" (Klipper output_pin)")
        v = float(value)
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"output '{name}': value must be between 0 and 1, got {value!r}")
        self._call(output_command(self.dialect, self.outputs[name], v))
        self.output_values[name] = v

    @property
    def position(self) -> np.ndarray:
        """The last commanded position (3,) [mm] (after homing: the firmware's)."""
        if self._position is None:
            return np.full(3, np.nan)
        return self._position.copy()

    # -- helpers ----------------------------------------------------------------
    def _check_fault(self) -> None:
        if self._closed:
            raise DeviceError(f"{self._who}: the connection is closed; open the controller again")
        if self._fault is not None:
            raise DeviceError(f"{self._who}: command refused: {self._fault}")

    def _call(self, command: str, *, motion: bool = False, **run_kw) -> list[str]:
        self._check_fault()
        if motion:
            self._motion_pending = True
        try:
            return self._run(command, self.move_timeout if motion else self.timeout, **run_kw)
        except KeyboardInterrupt:
            if motion or self._motion_pending:
                self.emergency_stop(reason=f"interrupted by the user while waiting for '{command}'")
            else:
                self._on_interrupt(command)
            raise

    def _connect_outputs(self) -> None:
        for spec in self.outputs.values():
            if spec.create:
                self._call(f'M950 P{spec.port} C"{spec.pin}"')
        for name in self.outputs:
            self.set_output(name, 0.0)

    def _outputs_off_quietly(self) -> None:
        if self._fault is not None:
            return
        for name, v in list(self.output_values.items()):
            if v != 0.0:
                try:
                    self.set_output(name, 0.0)
                except (DeviceError, ValueError):
                    return

    def close(self) -> None:
        """Switch the outputs off (when the firmware still answers) and release the connection."""
        if self._closed:
            return
        try:
            self._outputs_off_quietly()
        finally:
            self._closed = True
            self._release()

    def _release(self) -> None:
        """Free the transport after :meth:`close`; nothing to free by default (HTTP requests)."""

    def describe(self) -> dict:
        """Rig metadata: backend, dialect, where, firmware."""
        return {"backend": type(self).__name__, "dialect": self.dialect.name, "port": self._where,
                "firmware": getattr(self, "firmware", None), "envelope": self.envelope.to_dict()}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


# ---------------------------------------------------------------------------- the serial controller

class GcodeController(GcodeMachine):
    """A Marlin, RepRapFirmware or Klipper motion controller over a byte stream.

    Parameters
    ----------
    transport : pyserial-like
        Has ``write(bytes)``, ``read(n)``, a settable ``timeout`` and ``close()``
        (``serial.Serial``, ``serial.serial_for_url("socket://...")``). Its
        ``timeout`` is set to a short poll interval.
    dialect : {"marlin", "reprap", "klipper"}
    envelope : Envelope
        The machine's safe limits; every move is checked before it is sent.
    timeout : float
        Longest wait for the reply to an ordinary command [s].
    move_timeout : float
        Longest wait for ``G1``, ``G28``, ``M400`` and ``G4`` [s], and for a
        command answered by ``busy:`` keep-alives.
    outputs : dict, optional
        ``{"laser": spec, "leds": spec}``, see :func:`parse_outputs`.
    line_numbers : bool, optional
        ``N<n> ... *<xor>`` framing; default on for Marlin and RRF, off for Klipper.
    max_resends : int
        Resend requests accepted per command before giving up.
    feed : float
        Speed of moves without an explicit speed [mm/s].
    decimals : int
        Decimals of the coordinates sent [mm] (3: 1 µm).
    settle : float
        Dwell after ``M400`` in :meth:`wait_until_stopped` (``G4``) [s].
    position_tolerance : float
        How far [mm] the position reported after a stop may be from the last
        move's target *beyond* half the last digit of the report (Marlin reports
        2 decimals, RRF and Klipper 3). 0 by default: these firmwares report the
        commanded position itself.
    boot_wait : float
        Seconds to wait (discarding the boot messages) before the handshake;
        Marlin boards on USB reset when the port opens (2 s is usual).
    connect : bool
        Run the connect sequence now.

    The connect sequence is: ``M110 N0`` (with line numbers), ``M115``
    (firmware name, kept in :attr:`firmware`), ``G21``, ``G90``, the RRF
    ``M950`` port creations, every output off, ``M114``.

    Attributes
    ----------
    firmware : str or None
        The firmware's name line from ``M115``.
    stray_oks : int
        Surplus ``ok`` lines discarded so far: ones that came while no line was
        waiting for one, ones whose line number (``ADVANCED_OK``) was an earlier
        line's, and ones that came before the position line of an ``M114``.
    garbled_lines : int
        Lines that held bytes which are not text (noise, a wrong baud rate).
    log : collections.deque
        The last 400 lines, ``(">", sent)`` and ``("<", received)``.

    Notes
    -----
    How a reply is paired with its command: Marlin, RepRapFirmware and Klipper
    answer every line with one ``ok``, in order, but a firmware (or a USB link)
    can send one twice, or late. Before each line is sent, every ``ok`` already
    received is surplus and dropped. With line numbers, an ``ok`` that names an
    earlier line (``ADVANCED_OK``) is dropped. What neither rule can see (a
    duplicate without a line number that arrives after the next line went out)
    is caught at the next stop: :meth:`wait_until_stopped` ends on the position
    line of ``M114``, which only the firmware's answer to that ``M114`` holds,
    so every reading is taken after the real end of the moves.
    """

    def __init__(self, transport, *, dialect="marlin", envelope: Envelope, timeout: float = 10.0,
                 move_timeout: float = 120.0, outputs: dict | None = None, line_numbers: bool | None = None,
                 max_resends: int = 3, feed: float = 50.0, decimals: int = 3, settle: float = 0.0,
                 position_tolerance: float = 0.0, boot_wait: float = 0.0, connect: bool = True):
        super().__init__(dialect, envelope, timeout, move_timeout, outputs, feed, decimals, settle)
        self.transport = transport
        self.line_numbers = self.dialect.line_numbers if line_numbers is None else bool(line_numbers)
        self.max_resends = whole(max_resends, "max_resends", minimum=0)
        self.position_tolerance = non_negative(position_tolerance, "position_tolerance", unit="mm",
                                               hint="added to the resolution of the position after a stop")
        self.boot_wait = float(boot_wait)
        self._where = str(getattr(transport, "port", None) or getattr(transport, "name", None) or transport)
        self._who = f"{self.dialect.label} controller on {self._where}"
        self._lock = threading.RLock()
        self._buf = bytearray()
        self._n = 0
        self._history: dict[int, bytes] = {}
        self._connected = False
        self.firmware: str | None = None
        self.garbled_lines = 0
        self.stray_oks = 0
        self.log: deque = deque(maxlen=400)   # (">" sent | "<" received, line) for diagnostics
        try:
            transport.timeout = _POLL
        except (AttributeError, ValueError):
            pass
        if connect:
            self.connect()

    @classmethod
    def open(cls, url_or_port: str, baudrate: int = 115200, *, boot_wait: float | None = None, **kwargs):
        """Open a serial port or a pyserial URL and connect.

        Parameters
        ----------
        url_or_port : str
            ``/dev/ttyACM0``, ``COM3``, ``/tmp/printer`` (Klipper), ``socket://host:port``.
        baudrate : int
        boot_wait : float, optional
            Default 2 s for Marlin on a serial device (the board resets when the
            port opens), else 0.
        **kwargs
            As the constructor (``dialect=``, ``envelope=``, ...).
        """
        try:
            transport = serial.serial_for_url(url_or_port, baudrate=int(baudrate), timeout=_POLL)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(
                f"cannot open the controller port {url_or_port!r}: {exc}. Check the device name (Linux "
                "/dev/ttyACM0 or /dev/ttyUSB0, Windows COMn, Klipper /tmp/printer), that no other program "
                "(OctoPrint, a terminal) holds it, and that you may use it (Linux: the dialout group).") from None
        if boot_wait is None:
            marlin = get_dialect(kwargs.get("dialect", "marlin")).name == "marlin"
            boot_wait = 2.0 if marlin and "://" not in str(url_or_port) else 0.0
        try:
            return cls(transport, boot_wait=boot_wait, **kwargs)
        except BaseException:
            transport.close()
            raise

    # -- connection ---------------------------------------------------------------
    def connect(self) -> None:
        """The connect sequence (see the class docstring)."""
        with self._lock:
            if self.boot_wait > 0:
                end = time.monotonic() + self.boot_wait
                while self._readline(end) is not None:
                    pass
            if self.line_numbers:
                self._n = 0
                self._call("M110 N0")   # framed as N0, so the next line is N1
            info = self._call("M115")
            self.firmware = next((s for s in info if "FIRMWARE" in s.upper()), " ".join(info) or None)
            self._call("G21")
            self._call("G90")
            self._connect_outputs()
            self._position = self.query_position()
            self._connected = True

    def _release(self) -> None:
        """Close the transport."""
        try:
            self.transport.close()
        except Exception:   # the port may already be gone
            pass

    # -- queries ------------------------------------------------------------------
    def query_position(self) -> np.ndarray:
        """The firmware's position (3,) [mm] from ``M114``.

        Marlin and RRF report the position the queued moves end at: call
        :meth:`wait_until_stopped` first for the position of a stopped machine.
        An ``ok`` that comes before the position line answers an earlier
        command and is skipped.
        """
        return _position_and_step(self._call("M114", position=True))[0]

    def wait_until_stopped(self) -> None:
        """``M400`` (and the ``settle`` dwell), then ``M114``: return once the machine stands at the target.

        Returns on the position line of the ``M114`` reply: the firmware runs its
        commands in order, so that line comes only after ``M400`` has ended, even
        if a duplicate ``ok`` was taken for the ``M400``'s.

        Raises
        ------
        DeviceError
            No acknowledgement in time; or the position reported differs from the
            last move's target by more than half the report's last digit plus
            ``position_tolerance`` (a move lost or changed on the way): the
            controller then refuses further commands, as its position is unknown.
        """
        self._wait_stopped()

    def _confirm_stop(self) -> np.ndarray:
        p, step = _position_and_step(self._call("M114", motion=True, position=True))
        target = self._target
        if target is not None:
            # half the report's last digit, the float rounding of a 32-bit firmware, and the user's margin
            allowed = 0.5 * step + 1e-6 * (1.0 + np.abs(target)) + self.position_tolerance
            off = np.abs(p - target)
            if np.any(off > allowed):
                axis = "XYZ"[int(np.argmax(off - allowed))]
                raise self._fail(
                    f"after the stop the firmware reports the machine at {_fmt_point(p)} mm, but the last move "
                    f"went to {_fmt_point(target)} mm ({axis} off by {float(np.max(off)):.4f} mm; its report "
                    f"allows {float(np.max(allowed)):.4f}): a move was lost or changed on the way, and a reading "
                    "here would be taken at the wrong place. Close the controller, open it again, home and resume "
                    "the session (or raise position_tolerance if the firmware reports step-rounded positions)",
                    fault="the machine stopped elsewhere than it was sent; reconnect and home")
        else:
            self._target = p
        return p

    def send(self, command: str, *, timeout: float | None = None) -> list[str]:
        """Send one raw G-code line and wait for its ``ok``; returns the reply lines.

        For commands the driver has no method for (e.g. ``M503``); moves sent
        this way are NOT checked against the envelope, and the next
        :meth:`wait_until_stopped` takes the position the firmware reports as the
        target.
        """
        command = str(command).strip()
        if not command or "\n" in command:
            raise ValueError(f"send() takes one G-code line, got {command!r}")
        self._check_fault()
        self._target = None      # a raw line may move the machine: the next stop takes the firmware's position
        try:
            return self._run(command, self.timeout if timeout is None else positive(timeout, "timeout", unit="s"))
        except KeyboardInterrupt:
            self.emergency_stop(reason=f"interrupted by the user while waiting for '{command}'")
            raise

    # -- emergency stop -----------------------------------------------------------
    def emergency_stop(self, reason: str = "emergency_stop() called") -> None:
        """Send ``M112`` at once, without line number or checksum, and refuse further commands.

        A bare ``M112`` is acted on as soon as it arrives by Marlin's emergency
        parser (enable EMERGENCY_PARSER in Configuration_adv.h), by RepRapFirmware
        and by Klipper (which scans its input for M112). The firmware then has
        to be reset (Klipper: FIRMWARE_RESTART; Marlin/RRF: reset or power cycle).
        """
        self._fault = f"emergency stop sent ({reason}); reset the firmware and reconnect"
        self._motion_pending = False
        try:
            self.transport.write(b"M112\n")
            flush = getattr(self.transport, "flush", None)
            if callable(flush):
                flush()
            self.log.append((">", "M112"))
        except Exception as exc:   # the port is gone: the user must use the hardware stop
            raise DeviceError(f"{self._who}: could not send the emergency stop M112 ({exc}); USE THE MACHINE'S "
                              "HARDWARE STOP OR CUT ITS POWER") from None

    def _on_interrupt(self, command: str) -> None:
        self._fault = (f"the wait for '{command}' was interrupted, so the replies are out of step; close the "
                       "controller and open it again")

    # -- the wire -------------------------------------------------------------------
    def _frame(self, command: str) -> bytes:
        if not self.line_numbers:
            return (command + "\n").encode("ascii")
        n = self._n
        self._n += 1
        data = (numbered_line(n, command) + "\n").encode("ascii")
        self._history[n] = data
        self._history.pop(n - _HISTORY, None)
        return data

    def _write(self, data: bytes) -> None:
        try:
            self.transport.write(data)
        except Exception as exc:
            self._fault = f"the connection was lost ({exc})"
            raise DeviceError(f"{self._who}: lost the connection while sending ({exc}); check the cable and the "
                              "controller's power, then reconnect and resume the session") from None
        self.log.append((">", data.decode("ascii").rstrip("\n")))

    def _read_some(self) -> bytes:
        t = self.transport
        try:
            try:
                n = int(getattr(t, "in_waiting", 0) or 0)
            except (OSError, ValueError, TypeError):
                n = 0
            return t.read(max(1, n)) or b""
        except KeyboardInterrupt:
            raise
        except Exception as exc:
            self._fault = f"the connection was lost ({exc})"
            raise DeviceError(f"{self._who}: lost the connection ({exc}); check the cable and the "
                              "controller's power, then reconnect and resume the session") from None

    def _readline(self, deadline: float) -> bytes | None:
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                line = bytes(self._buf[:i])
                del self._buf[:i + 1]
                return line
            if time.monotonic() >= deadline:
                return None
            data = self._read_some()
            if data:
                self._buf += data


    def _discard_stale(self) -> None:
        """Drop every ``ok`` received before a line is sent: in ping-pong, it answers nothing.

        Reads only what the transport already holds (``in_waiting``), so it never
        waits; the other lines are kept for the reply that follows.
        """
        while True:
            try:
                waiting = int(getattr(self.transport, "in_waiting", 0) or 0)
            except (OSError, ValueError, TypeError, serial.SerialException):
                waiting = 0    # a lost port shows in the write or the wait that follows
            if waiting <= 0:
                break
            data = self._read_some()
            if not data:
                break
            self._buf += data
        if b"\n" not in self._buf:
            return
        *lines, tail = bytes(self._buf).split(b"\n")
        kept = bytearray()
        for raw in lines:
            s, noisy = _reply_text(raw)
            s = (s or "").strip()
            if _is_ok(s):
                self.garbled_lines += noisy
                self.stray_oks += 1
                self.log.append(("<", s))
            else:
                kept += raw + b"\n"
        self._buf = kept + tail

    def _run(self, command: str, timeout: float, *, position: bool = False) -> list[str]:
        with self._lock:
            self._discard_stale()
            data = self._frame(command)
            n = self._n - 1
            self._write(data)
            return self._wait_ok(command, n, timeout, position=position)

    def _fail(self, message: str, fault: str | None = None) -> DeviceError:
        if fault is not None:
            self._fault = fault
        return DeviceError(f"{self._who}: {message}")

    def _firmware_error(self, command: str, line: str, *, halted: bool, in_step: bool) -> FirmwareError:
        if halted:
            self._fault = f"the firmware halted ({line}); reset it and reconnect"
            self._motion_pending = False
            what = ("the firmware halted. Find the cause, reset the firmware (Klipper: FIRMWARE_RESTART; "
                    "Marlin/RRF: reset button or power cycle), then reconnect, home and resume the session")
        elif in_step:
            what = "fix the cause and resume the session"
        else:
            self._fault = f"the firmware reported '{line}' and did not acknowledge; reconnect"
            what = "the controller did not acknowledge after the error; reconnect and resume the session"
        return FirmwareError(f"{self._who}: the firmware answered '{command}' with: {line} -- {what}", line,
                             command=command, halted=halted)

    def _wait_ok(self, command: str, n: int, timeout: float, *, position: bool = False) -> list[str]:
        """Wait for the ``ok`` of line ``n``; returns the information lines of the reply.

        ``position``: the reply must hold a position line (``M114``); an ``ok``
        before it answered an earlier command and is skipped.
        """
        start = time.monotonic()
        deadline = start + timeout
        cap = start + max(timeout, self.move_timeout)
        info: list[str] = []
        pending_error: str | None = None
        resend_error: str | None = None
        resends = 0
        swallow = 0
        skipped = 0
        garbled: bytes | None = None
        while True:
            raw = self._readline(deadline)
            now = time.monotonic()
            if raw is None:
                if pending_error is not None:
                    raise self._firmware_error(command, pending_error, halted=False, in_step=False)
                note = (f"; the last line received was garbled ({garbled[:60]!r}): check the baud rate, the "
                        "cable and interference" if garbled is not None else "")
                if position and skipped:
                    raise self._fail(
                        f"could not read a position (X:.. Y:.. Z:..) in the reply to '{command}' within "
                        f"{now - start:.3g} s: {skipped} 'ok' came without one{note}; check the dialect setting",
                        fault=f"'{command}' got no position (timeout), the replies are out of step; reconnect")
                raise self._fail(
                    f"no reply to '{command}' within {now - start:.3g} s (timeout {timeout:g} s){note}. The "
                    "controller stopped answering: check its power, the cable and the baud rate, then reconnect "
                    "and resume the session",
                    fault=f"'{command}' was never acknowledged (timeout), the replies are out of step; reconnect")
            s, noisy = _reply_text(raw)    # a reply behind noise bytes is still the reply
            if noisy:
                garbled = raw
                self.garbled_lines += 1
                self.log.append(("<", repr(raw)))
            if s is None:
                continue
            s = s.strip()
            if not s:
                continue
            self.log.append(("<", s))
            if _is_ok(s):
                if swallow:
                    swallow -= 1
                    continue
                rest = s[2:].strip(" :\t")
                echoed = _OK_LINE_RE.match(rest)
                if self.line_numbers and echoed and int(echoed.group(1)) < n:
                    self.stray_oks += 1       # the ok of an earlier line, again
                    continue
                if (position and pending_error is None and resend_error is None
                        and _position_and_step(info + [rest]) is None):
                    self.stray_oks += 1       # an earlier command's ok: the position line is still to come
                    skipped += 1
                    info.clear()
                    continue
                if rest:
                    info.append(rest)
                if pending_error is not None or resend_error is not None:
                    raise self._firmware_error(command, pending_error or resend_error, halted=False, in_step=True)
                return info
            m = _RESEND_RE.match(s)
            if m:
                k = int(m.group(1))
                resends += 1
                resend_error = None
                if not self.line_numbers:
                    raise self._fail(f"the firmware asked to resend line {k} but line numbers are off; turn "
                                     "line_numbers on for this firmware", fault=f"unexpected resend request '{s}'")
                if resends > self.max_resends:
                    raise self._fail(
                        f"the firmware asked to resend '{command}' (line {n}) {resends} times (max_resends "
                        f"{self.max_resends}): the line arrives corrupted. Check the cable, the baud rate and "
                        "electrical interference (motor cables beside the USB cable), then reconnect and resume",
                        fault="too many resend requests; reconnect")
                if k not in self._history or k > n:
                    raise self._fail(f"the firmware asked to resend line {k}, which was not sent recently (last "
                                     f"line {n}); reconnect", fault=f"resend of unknown line {k}")
                if self.dialect.ok_after_resend:
                    swallow += 1
                swallow += n - k          # lines k..n-1, acknowledged before, are acknowledged again
                for j in range(k, n + 1):
                    self._write(self._history[j])
                deadline = max(deadline, now + timeout)
                continue
            low = s.lower()
            if low.startswith("error") or s.startswith("!!"):
                if self.line_numbers and low.startswith("error") and _RESEND_ERROR_RE.search(s):
                    resend_error = s          # a resend request follows
                    continue
                if HALT_RE.search(s):
                    raise self._firmware_error(command, s, halted=True, in_step=False)
                if pending_error is None:
                    pending_error = s
                deadline = min(deadline, now + self.timeout)   # its ok follows at once
                continue
            k_state = _KLIPPER_STATE_RE.match(s)
            if k_state:
                if k_state.group(1).strip().lower() != "ready":
                    raise self._firmware_error(command, s, halted=True, in_step=False)
                continue
            if _BUSY_RE.match(s):
                deadline = min(cap, max(deadline, now + self.timeout))
                continue
            if _UNKNOWN_RE.search(s):
                if pending_error is None:
                    pending_error = s
                continue
            if low.startswith("echo:") or _TEMP_RE.match(s) or low.startswith("wait"):
                continue
            if low == "start" and self._connected:
                self._fault = "the controller restarted; reconnect and home it"
                raise self._fail("the controller restarted (it printed 'start'): its position is lost. Check "
                                 "its power supply, then reconnect, home and resume the session")
            info.append(s)
