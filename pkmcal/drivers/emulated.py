"""An emulated G-code firmware, to test the real drivers over real byte streams.

:class:`EmulatedFirmware` is a small G-code interpreter that answers like
Marlin, RepRapFirmware or Klipper: ``ok`` after each line, ``N<n> ... *<xor>``
line numbers and checksums with ``Resend:`` (Marlin) / ``rs`` (RRF) on a bad
line, ``M114`` in each firmware's format, errors as ``Error:...`` or
``!! ...``, ``echo:busy: processing`` keep-alives while a long command runs,
and an emergency parser that acts on ``M112`` as soon as it arrives.

Behind it sits a position, or a whole :class:`pkmcal.sim.SimWorld`: moves go
to ``world.move``, ``M400`` settles it, outputs land in ``world.outputs``, so
a complete procedure runs over :class:`~pkmcal.drivers.controller.GcodeController`
and the simulated indicator and camera of the same world see the result.

It serves a pseudo-terminal (:meth:`EmulatedFirmware.serve_pty`, open the
returned device with ``serial.Serial``) or a TCP socket
(:meth:`EmulatedFirmware.serve_socket`, open ``socket://127.0.0.1:PORT``), and
:class:`FakeMoonraker` serves Moonraker's HTTP API over the same interpreter.

Faults are injected on request (:class:`Faults`, or the methods
:meth:`~EmulatedFirmware.drop_replies`, :meth:`~EmulatedFirmware.garble_next`,
:meth:`~EmulatedFirmware.noise_next`, :meth:`~EmulatedFirmware.noise_bytes_next`,
:meth:`~EmulatedFirmware.duplicate_ok`, :meth:`~EmulatedFirmware.lose_next`,
:meth:`~EmulatedFirmware.request_resend`, :meth:`~EmulatedFirmware.disconnect`,
:meth:`~EmulatedFirmware.busy`, :meth:`~EmulatedFirmware.fail_next`,
:meth:`~EmulatedFirmware.halt`).
"""

from __future__ import annotations

import json
import os
import random
import re
import select
import socket
import threading
import time
import queue
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

import numpy as np

from pkmcal.drivers.controller import PLACEHOLDERS, checksum, get_dialect, parse_outputs, template_regex
from pkmcal.sim.world import EnvelopeError as SimEnvelopeError

__all__ = ["EmulatedFirmware", "Faults", "FakeMoonraker"]

_M112_RE = re.compile(r"^\s*(?:N\d+\s*)?M112(?!\d)", re.IGNORECASE)
_WORD_RE = re.compile(r"([A-Z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")


@dataclass
class Faults:
    """Faults to inject into the next commands (each counts down as it fires).

    drop_replies : the next N commands get no reply at all (executed, reply lost).
    noise_next : a garbage line precedes the reply of the next N commands.
    noise_bytes : the replies of the next N commands come with bursts of noise
        bytes (not printable ASCII) glued in front of each line, and a line of
        noise of its own before them.
    extra_ok : the replies of the next N commands are followed at once by a second ``ok``.
    late_ok : the replies of the next N commands are followed by a second ``ok``
        ``late_ok_delay`` seconds later (it arrives while the host waits for a
        later command's reply).
    late_ok_delay : [s]
    lose_next : the next N commands are acknowledged with ``ok`` but never run
        (a line lost inside the firmware).
    garble_next : the reply lines (``ok`` included) of the next N commands are corrupted.
    resend_next : the next N numbered lines are rejected as corrupted (resend request).
    disconnect_after : the stream is closed after this many more commands.
    busy_for : the next command answers ``busy:`` for this many seconds before its reply.
    error_next : the next command fails with this firmware message.
    halt_next : the next command halts the firmware with this message.
    """

    drop_replies: int = 0
    noise_next: int = 0
    noise_bytes: int = 0
    extra_ok: int = 0
    late_ok: int = 0
    late_ok_delay: float = 0.05
    lose_next: int = 0
    garble_next: int = 0
    resend_next: int = 0
    disconnect_after: int | None = None
    busy_for: float = 0.0
    error_next: str | None = None
    halt_next: str | None = None


@dataclass
class _Reply:
    lines: list = field(default_factory=list)
    delay: float = 0.0          # seconds before the lines go out (busy keep-alives meanwhile)
    late: list = field(default_factory=list)   # lines sent late_delay seconds after the reply
    late_delay: float = 0.0
    drop: bool = False
    close_after: bool = False


_BOOT = {
    "marlin": "FIRMWARE_NAME:Marlin 2.1.2 (pkmcal emulated) SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin "
              "PROTOCOL_VERSION:1.0 MACHINE_TYPE:pkmcal delta EXTRUDER_COUNT:0",
    "reprap": "FIRMWARE_NAME: RepRapFirmware for Duet 3 (pkmcal emulated) FIRMWARE_VERSION: 3.5.0 "
              "ELECTRONICS: emulated",
    "klipper": "FIRMWARE_NAME:Klipper FIRMWARE_VERSION:v0.12.0 (pkmcal emulated)",
}


class EmulatedFirmware:
    """A G-code interpreter that answers like Marlin, RepRapFirmware or Klipper.

    Parameters
    ----------
    dialect : {"marlin", "reprap", "klipper"}
    world : pkmcal.sim.SimWorld, optional
        The simulated machine behind the firmware; without it only a position
        is kept.
    faults : Faults, optional
    outputs : dict, optional
        The same output settings as the controller's (see
        :func:`pkmcal.drivers.controller.parse_outputs`), so that pins map to the
        output names ``world.outputs`` uses.
    time_scale : float
        Real seconds per second of motion (0: motion is instantaneous). With
        ``time_scale > 0``, ``G1`` answers at once and ``M400`` waits until the
        moves would have finished.
    busy_interval : float
        Period of the ``busy:`` keep-alives [s].
    require_homing : bool, optional
        Refuse moves before ``G28`` (default: Klipper and RRF yes, Marlin no).
    home_position : (3,) floats
        Position after ``G28`` without a world [mm].
    advanced_ok : bool
        Acknowledge like Marlin's ``ADVANCED_OK``: ``ok N<line> P<planner> B<buffer>``
        (``ok P.. B..`` for a line without a number).
    seed : int
        Seed of the noise bytes.

    Attributes
    ----------
    received : list of bytes
        Every line received, as received (line numbers and checksums included).
    commands : list of str
        Every command executed (without line number and checksum).
    outputs : dict
        Output values 0..1 by output name (or ``"pin <p>"`` for unnamed pins).
    position : (3,) ndarray
        The current position in G-code coordinates [mm].
    halted : str or None
        The halt message once the firmware has stopped.
    """

    def __init__(self, dialect: str = "marlin", world=None, *, faults: Faults | None = None,
                 outputs: dict | None = None, time_scale: float = 0.0, busy_interval: float = 0.1,
                 require_homing: bool | None = None, home_position=(0.0, 0.0, 100.0), advanced_ok: bool = False,
                 seed: int = 0):
        self.dialect = get_dialect(dialect)
        self.world = world
        self.faults = faults if faults is not None else Faults()
        self.time_scale = float(time_scale)
        self.busy_interval = float(busy_interval)
        self.require_homing = (self.dialect.name != "marlin") if require_homing is None else bool(require_homing)
        self.home_position = np.asarray(home_position, dtype=float).reshape(3)
        self.advanced_ok = bool(advanced_ok)
        self._noise = random.Random(seed)
        self._line_n: int | None = None          # number of the line being run (None: unnumbered)
        self._specs = parse_outputs(self.dialect, outputs)
        self._by_pin: dict[str, str] = {}
        self._spindle: str | None = None
        self.ports: dict[int, str] = {}
        self._templates: list = []
        for name, spec in self._specs.items():
            if spec.kind == "template":
                regex, placeholder = template_regex(spec.pin)
                self._templates.append((name, regex, PLACEHOLDERS[placeholder]))
            elif spec.kind == "spindle":
                self._spindle = name
            elif self.dialect.name == "reprap":
                if spec.pin is not None:
                    self._by_pin[str(spec.pin)] = name
                else:                      # a port that config.g creates
                    self.ports[spec.port] = f"port{spec.port}"
                    self._by_pin[f"port{spec.port}"] = name
            else:
                self._by_pin[str(spec.pin)] = name
        self.received: list[bytes] = []
        self.commands: list[str] = []
        self.outputs: dict[str, float] = {}
        self.halted: str | None = None
        self.homed = False
        self.absolute = True
        self.feedrate: float | None = None       # mm/min
        self._offset = np.zeros(3)               # G-code position minus machine position (G92)
        self.position = (world.commanded if world is not None else np.zeros(3)).astype(float)
        self.last_n = 0
        self.moving_until = 0.0
        self._lock = threading.RLock()
        self._estop = threading.Event()
        self._stopped = threading.Event()
        self._links: list[_Link] = []
        self._servers: list = []
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------ fault methods
    def drop_replies(self, n: int = 1) -> None:
        """The next ``n`` commands get no reply (the reply never comes)."""
        with self._lock:
            self.faults.drop_replies = int(n)

    def garble_next(self, n: int = 1) -> None:
        """Corrupt every reply line, ``ok`` included, of the next ``n`` commands."""
        with self._lock:
            self.faults.garble_next = int(n)

    def noise_next(self, n: int = 1) -> None:
        """Put a garbage line before the reply of the next ``n`` commands."""
        with self._lock:
            self.faults.noise_next = int(n)

    def noise_bytes_next(self, n: int = 1) -> None:
        """Glue bursts of noise bytes in front of the reply lines of the next ``n`` commands."""
        with self._lock:
            self.faults.noise_bytes = int(n)

    def duplicate_ok(self, n: int = 1, *, late: float | None = None) -> None:
        """Send a second ``ok`` after the replies of the next ``n`` commands: at once, or ``late`` s later."""
        with self._lock:
            if late is None:
                self.faults.extra_ok = int(n)
            else:
                self.faults.late_ok = int(n)
                self.faults.late_ok_delay = float(late)

    def lose_next(self, n: int = 1) -> None:
        """Acknowledge the next ``n`` commands with ``ok`` without running them."""
        with self._lock:
            self.faults.lose_next = int(n)

    def request_resend(self, n: int = 1) -> None:
        """Reject the next ``n`` numbered lines as corrupted (the firmware asks for them again)."""
        with self._lock:
            self.faults.resend_next = int(n)

    def disconnect(self, after: int | None = None) -> None:
        """Close the stream now, or after ``after`` more commands."""
        if after is None or after <= 0:
            for link in list(self._links):
                link.close()
        else:
            with self._lock:
                self.faults.disconnect_after = int(after)

    def busy(self, seconds: float) -> None:
        """Answer ``busy:`` for ``seconds`` before the reply to the next command."""
        with self._lock:
            self.faults.busy_for = float(seconds)

    def fail_next(self, message: str = "Simulated failure") -> None:
        """The next command fails with the firmware error ``message``."""
        with self._lock:
            self.faults.error_next = str(message)

    def halt(self, message: str | None = None) -> None:
        """The next command halts the firmware with ``message``."""
        with self._lock:
            self.faults.halt_next = message or {"klipper": "MCU 'mcu' shutdown: Timer too close",
                                                "reprap": "Emergency stop, attached to a halt"}.get(
                self.dialect.name, "Printer halted. kill() called!")

    # ------------------------------------------------------------------ emergency parser
    def emergency(self, reason: str = "M112") -> list[str]:
        """Halt at once (the emergency parser); returns the lines the firmware prints."""
        self._estop.set()
        with self._lock:
            if self.halted is None:
                self.halted = {"klipper": "Shutdown due to M112 command",
                               "reprap": "Emergency stop"}.get(self.dialect.name, "Printer halted. kill() called!")
            return self._halt_lines(self.halted)

    def _halt_lines(self, msg: str) -> list[str]:
        if self.dialect.name == "klipper":
            return [f"!! {msg}", "// Klipper state: Shutdown"]
        if self.dialect.name == "reprap":
            return [f"Error: {msg}"]
        return [f"Error:{msg}"]

    def _error(self, msg: str) -> list[str]:
        if self.dialect.name == "klipper":
            return [f"!! {msg}", "ok"]
        if self.dialect.name == "reprap":
            return [f"Error: {msg}", "ok"]
        return [f"Error:{msg}", "ok"]

    @property
    def moving(self) -> bool:
        """Whether emulated motion is still running (only with ``time_scale > 0``)."""
        return time.monotonic() < self.moving_until

    # ------------------------------------------------------------------ the interpreter
    def process(self, raw) -> _Reply:
        """Execute one received line; returns the reply (lines, delay, faults)."""
        if isinstance(raw, str):
            raw = raw.encode("utf-8", "replace")
        raw = bytes(raw).rstrip(b"\r\n")
        with self._lock:
            self.received.append(raw)
            text = raw.decode("ascii", "replace")
            text = text.split(";", 1)[0].strip()
            if not text:
                return _Reply([])
            if self.halted is not None:
                if self.dialect.name == "klipper":
                    return _Reply(["// Klipper state: Shutdown", f"!! {self.halted}", "ok"])
                return _Reply([])                        # a halted Marlin/RRF says nothing
            cmd, reject = self._unframe(text)
            if reject is not None:
                return _Reply(reject)
            f = self.faults
            if f.halt_next is not None:
                msg, f.halt_next = f.halt_next, None
                self.commands.append(cmd)
                self.halted = msg
                self._estop.set()
                return _Reply(self._halt_lines(msg))
            if f.error_next is not None:
                msg, f.error_next = f.error_next, None
                self.commands.append(cmd)
                reply = _Reply(self._error(msg))
            elif f.lose_next > 0:
                f.lose_next -= 1
                reply = _Reply(["ok"])                   # acknowledged, never run (not in self.commands)
            else:
                self.commands.append(cmd)
                lines, delay = self._execute(cmd)
                reply = _Reply(lines, delay)
            if self.advanced_ok:
                ok = f"ok N{self._line_n} P15 B3" if self._line_n is not None else "ok P15 B3"
                reply.lines = [ok if s == "ok" else s for s in reply.lines]
            oks = [s for s in reply.lines if s.lower().startswith("ok")][-1:]
            if f.extra_ok > 0 and oks:
                f.extra_ok -= 1
                reply.lines = reply.lines + oks
            if f.late_ok > 0 and oks:
                f.late_ok -= 1
                reply.late, reply.late_delay = oks, f.late_ok_delay
            if f.busy_for > 0:
                reply.delay += f.busy_for
                f.busy_for = 0.0
            if f.noise_next > 0:
                f.noise_next -= 1
                reply.lines = ["\x8f\xff#%\x01\x9e"] + reply.lines
            if f.noise_bytes > 0:
                f.noise_bytes -= 1
                reply.lines = [self._noise_burst()] + [self._noise_burst() + s for s in reply.lines]
            if f.garble_next > 0:
                f.garble_next -= 1
                reply.lines = [_garble(s) for s in reply.lines]
            if f.drop_replies > 0:
                f.drop_replies -= 1
                reply.drop = True
            if f.disconnect_after is not None:
                f.disconnect_after -= 1
                if f.disconnect_after <= 0:
                    f.disconnect_after = None
                    reply.close_after = True
            return reply

    def _noise_burst(self) -> str:
        """1 to 6 noise characters (sent as the same bytes) that end in one not printable in ASCII."""
        rng = self._noise
        printable = "#%&~^|"                     # no letters: noise never spells a reply
        body = "".join(rng.choice(_NOISE) if rng.random() < 0.7 else rng.choice(printable)
                       for _ in range(rng.randint(0, 5)))
        return body + rng.choice(_NOISE)

    def _unframe(self, text: str) -> tuple[str, list | None]:
        """Strip and check the line number and checksum: (command, None) or ("", reject lines)."""
        self._line_n = None
        star = text.rfind("*")
        has_n = text[:1] in "Nn" and len(text) > 1 and text[1].isdigit()
        if self.dialect.name == "klipper":      # Klipper ignores line numbers and checksums
            body = text[:star] if star >= 0 else text
            return (re.sub(r"^[Nn]\d+\s*", "", body).strip(), None)
        if not has_n:
            if star >= 0:
                return "", self._resend("No Line Number with checksum")
            return text, None
        m = re.match(r"^[Nn](\d+)\s*(.*)$", text[:star] if star >= 0 else text)
        n, cmd = int(m.group(1)), m.group(2).strip()
        if star < 0:
            return "", self._resend("No Checksum with line number")
        try:
            given = int(text[star + 1:].strip())
        except ValueError:
            return "", self._resend("checksum mismatch")
        if self.faults.resend_next > 0:
            self.faults.resend_next -= 1
            return "", self._resend("checksum mismatch")
        if checksum(text[:star]) != given:
            return "", self._resend("checksum mismatch")
        if not cmd.upper().startswith("M110") and n != self.last_n + 1:
            return "", self._resend("Line Number is not Last Line Number+1")
        self.last_n = n
        self._line_n = n
        return cmd, None

    def _resend(self, why: str) -> list[str]:
        if self.dialect.name == "reprap":
            return [f"rs {self.last_n + 1}", "ok"]
        return [f"Error:{why}, Last Line: {self.last_n}", f"Resend: {self.last_n + 1}", "ok"]

    def _motion_left(self) -> float:
        return max(0.0, self.moving_until - time.monotonic())

    def _execute(self, cmd: str) -> tuple[list[str], float]:
        parts = cmd.split(None, 1)
        word = parts[0].upper()
        arg = parts[1] if len(parts) > 1 else ""
        m = re.fullmatch(r"([GM])0*(\d+)", word)
        if m:
            word = m.group(1) + m.group(2)
        params = {k: float(v) for k, v in _WORD_RE.findall(arg.upper())}
        d = self.dialect.name
        for name, regex, full in self._templates:
            m = regex.fullmatch(cmd)
            if m:
                value = float(m.group(1)) / full
                if not 0.0 <= value <= 1.0:
                    return self._error(f"{cmd}: value out of range"), 0.0
                self._set(name, value)
                return ["ok"], 0.0
        if word in ("G0", "G1"):
            return self._move(params), 0.0
        if word == "G28":
            delay = self._motion_left()
            if self.world is not None:
                self.world.home()
                self.position = self.world.commanded
                delay += self.world.spec.motion.home_time * self.time_scale
            else:
                self.position = self.home_position.copy()
            self._offset = np.zeros(3)
            self.homed = True
            self.moving_until = time.monotonic() + delay
            return ["ok"], delay
        if word == "M400":
            delay = self._motion_left()
            if self.world is not None:
                self.world.settle()
            return ["ok"], delay
        if word == "G4":
            seconds = params.get("P", 0.0) / 1000.0 + params.get("S", 0.0)
            if self.world is not None:
                self.world.time += seconds
            return ["ok"], self._motion_left() + seconds * self.time_scale
        if word in ("G21", "G90", "G91", "M110"):
            if word == "G90":
                self.absolute = True
            elif word == "G91":
                self.absolute = False
            elif word == "M110" and "N" in params and d != "klipper":
                self.last_n = int(params["N"])
            return ["ok"], 0.0
        if word == "G92":
            for i, ax in enumerate("XYZ"):
                if ax in params:
                    self._offset[i] += params[ax] - self.position[i]
                    self.position[i] = params[ax]
            return ["ok"], 0.0
        if word == "M114":
            return [self._m114(), "ok"], 0.0
        if word == "M115":
            return [_BOOT[d], "ok"], 0.0
        if word == "M105":
            return ["ok T:25.0 /0.0 B:25.0 /0.0 @:0 B@:0"], 0.0
        if word == "M112":
            return self.emergency(), 0.0
        if word == "M42" and d in ("marlin", "reprap"):
            return self._m42(params), 0.0
        if word == "M950" and d == "reprap":
            pin = re.search(r'C\s*"([^"]*)"', arg)
            if "P" not in params or pin is None:
                return self._error('M950: expected P<port> C"<pin>"'), 0.0
            self.ports[int(params["P"])] = pin.group(1)
            return ["ok"], 0.0
        if word == "SET_PIN" and d == "klipper":
            kv = dict(re.findall(r"(\w+)=(\S+)", arg))
            pin = kv.get("PIN")
            if pin is None or pin not in self._by_pin:
                return self._error(f"The value '{pin}' is not valid for PIN"), 0.0
            try:
                value = float(kv.get("VALUE", "nan"))
            except ValueError:
                value = float("nan")
            if not 0.0 <= value <= 1.0:
                return self._error(f"Error on 'SET_PIN PIN={pin}': VALUE must be between 0 and 1"), 0.0
            self._set(self._by_pin[pin], value)
            return ["ok"], 0.0
        if word in ("M3", "M4", "M5") and self._spindle is not None:
            s_max = self._specs[self._spindle].s_max
            value = 0.0 if word == "M5" else min(max(params.get("S", s_max) / s_max, 0.0), 1.0)
            self._set(self._spindle, value)
            return ["ok"], 0.0
        if d == "klipper":
            return [f'// Unknown command:"{word}"', "ok"], 0.0
        if d == "reprap":
            return [f"Error: Unknown command: {cmd}", "ok"], 0.0
        return [f'echo:Unknown command: "{cmd}"', "ok"], 0.0

    def _move(self, params: dict) -> list[str]:
        if self.require_homing and not self.homed:
            if self.dialect.name == "klipper":
                p = self.position
                return self._error(f"Must home axis first: {p[0]:.3f} {p[1]:.3f} {p[2]:.3f} [0.000]")
            return self._error("G0/G1: insufficient axes homed")
        target = self.position.copy()
        for i, ax in enumerate("XYZ"):
            if ax in params:
                target[i] = params[ax] if self.absolute else target[i] + params[ax]
        if "F" in params:
            if params["F"] <= 0:
                return self._error("G1: feed rate must be positive")
            self.feedrate = params["F"]
        speed = self.feedrate / 60.0 if self.feedrate else None
        machine = target - self._offset
        if self.world is not None:
            try:
                duration = self.world.move(machine, speed)
            except SimEnvelopeError as exc:
                if self.dialect.name == "klipper":
                    return self._error(f"Move out of range: {target[0]:.3f} {target[1]:.3f} {target[2]:.3f} "
                                       "[0.000]")
                return self._error(f"G1: target position not reachable ({exc})")
        else:
            dist = float(np.linalg.norm(target - self.position))
            duration = dist / speed if speed else 0.0
        self.position = target
        self.moving_until = max(time.monotonic(), self.moving_until) + duration * self.time_scale
        return ["ok"]

    def _m114(self) -> str:
        x, y, z = self.position
        if self.dialect.name == "marlin":
            return f"X:{x:.2f} Y:{y:.2f} Z:{z:.2f} E:0.00 Count X:0 Y:0 Z:0"
        if self.dialect.name == "reprap":
            mx, my, mz = self.position - self._offset
            return (f"X:{x:.3f} Y:{y:.3f} Z:{z:.3f} E:0.000 Count 0 0 0 Machine {mx:.3f} {my:.3f} {mz:.3f} "
                    "Bed comp 0.000")
        return f"X:{x:.3f} Y:{y:.3f} Z:{z:.3f} E:0.000"

    def _m42(self, params: dict) -> list[str]:
        if "P" not in params or "S" not in params:
            return self._error("M42: expected P and S")
        p, s = int(params["P"]), params["S"]
        if self.dialect.name == "marlin":
            if not 0 <= s <= 255:
                return self._error("M42: S must be 0..255")
            key, value = str(p), s / 255.0
        else:
            if p not in self.ports:
                return self._error(f"M42: GPIO port {p} has not been configured (use M950)")
            if s < 0 or s > 255:
                return self._error("M42: S must be 0..1")
            key, value = self.ports[p], (s if s <= 1.0 else s / 255.0)
        name = self._by_pin.get(key)
        self._set(name if name is not None else f"pin {key}", value)
        return ["ok"]

    def _set(self, name: str, value: float) -> None:
        self.outputs[name] = float(value)
        if self.world is not None:
            self.world.outputs[name] = float(value)

    # ------------------------------------------------------------------ serving byte streams
    def serve_pty(self) -> str:
        """Serve on a new pseudo-terminal; returns the device path for ``serial.Serial``."""
        import tty   # optional: POSIX only (tty needs termios), and only the pseudo-terminal needs it

        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        path = os.ttyname(slave)

        def read(timeout):
            r, _, _ = select.select([master], [], [], timeout)
            if not r:
                return None
            try:
                return os.read(master, 4096)
            except OSError:
                return b""

        def write(data):
            view = memoryview(data)
            while view:
                n = os.write(master, view)
                view = view[n:]

        def close():
            for fd in (master, slave):
                try:
                    os.close(fd)
                except OSError:
                    pass

        self._start_link(_Link(self, read, write, close, path))
        return path

    def serve_socket(self, port: int = 0) -> int:
        """Serve on a TCP socket on 127.0.0.1; returns the port (``socket://127.0.0.1:PORT``)."""
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", int(port)))
        srv.listen(1)
        self._servers.append(srv)

        def accept():
            while not self._stopped.is_set():
                try:
                    r, _, _ = select.select([srv], [], [], 0.05)
                    if not r:
                        continue
                    conn, _ = srv.accept()
                except (OSError, ValueError):
                    return
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._start_link(_socket_link(self, conn))

        t = threading.Thread(target=accept, name="emulated-firmware-accept", daemon=True)
        t.start()
        self._threads.append(t)
        return srv.getsockname()[1]

    def _start_link(self, link: "_Link") -> None:
        self._links.append(link)
        link.start()

    def stop(self) -> None:
        """Close every stream and server and stop the threads."""
        self._stopped.set()
        for link in list(self._links):
            link.close()
        for srv in self._servers:
            try:
                srv.close()
            except OSError:
                pass
        for link in list(self._links):
            link.join()
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
        return False


_NOISE = "".join(chr(c) for c in [*range(0x00, 0x09), 0x0B, 0x0C, *range(0x0E, 0x20), *range(0x7F, 0x100)])
"""Noise characters: every byte but the printable ASCII ones, tab and the line feed."""


def _garble(line: str) -> str:
    """A corrupted copy of a reply line (bytes that do not decode)."""
    return "".join(chr(0x80 | (ord(c) & 0x7F)) if i % 2 == 0 else c for i, c in enumerate(line)) or "\x9f"


class _Link:
    """One byte stream between the firmware and a driver: a reader and a worker thread."""

    def __init__(self, fw: EmulatedFirmware, read, write, close, name: str):
        self.fw, self._read, self._write_raw, self._close_raw, self.name = fw, read, write, close, name
        self._queue: queue.Queue = queue.Queue()
        self._closed = threading.Event()
        self._wlock = threading.Lock()
        self._threads = [threading.Thread(target=self._reader, name=f"fw-read {name}", daemon=True),
                         threading.Thread(target=self._worker, name=f"fw-work {name}", daemon=True)]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def join(self) -> None:
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        with self._wlock:
            self._close_raw()

    def write_lines(self, lines) -> None:
        if not lines or self._closed.is_set():
            return
        data = "".join(s + "\n" for s in lines).encode("latin-1", "replace")
        with self._wlock:
            try:
                self._write_raw(data)
            except OSError:
                pass

    def _reader(self) -> None:
        buf = bytearray()
        while not self._closed.is_set():
            try:
                data = self._read(0.05)
            except (OSError, ValueError):
                break
            if data is None:
                continue
            if data == b"":
                break                          # the driver hung up
            buf += data
            while True:
                i = buf.find(b"\n")
                if i < 0:
                    break
                line = bytes(buf[:i])
                del buf[:i + 1]
                if _M112_RE.match(line.decode("ascii", "replace")):
                    self.fw.received.append(line)
                    self.write_lines(self.fw.emergency())
                else:
                    self._queue.put(line)
        self._queue.put(None)

    def _worker(self) -> None:
        fw = self.fw
        while True:
            try:
                line = self._queue.get(timeout=0.05)
            except queue.Empty:
                if self._closed.is_set():
                    return
                continue
            if line is None or self._closed.is_set():
                return
            reply = fw.process(line)
            if reply.delay > 0:
                end = time.monotonic() + reply.delay
                busy = {"marlin": "echo:busy: processing", "reprap": "busy: processing"}.get(fw.dialect.name)
                while not self._closed.is_set():
                    left = end - time.monotonic()
                    if left <= 0:
                        break
                    if fw._estop.wait(min(left, fw.busy_interval)):
                        break
                    if busy and time.monotonic() < end:
                        self.write_lines([busy])
                if fw._estop.is_set() and fw.dialect.name != "klipper":
                    continue                   # halted while busy: no reply
            if not reply.drop:
                self.write_lines(reply.lines)
                if reply.late:
                    timer = threading.Timer(reply.late_delay, self.write_lines, [reply.late])
                    timer.daemon = True
                    timer.start()
            if reply.close_after:
                self.close()
                return


def _socket_link(fw: EmulatedFirmware, conn: socket.socket) -> _Link:
    def read(timeout):
        r, _, _ = select.select([conn], [], [], timeout)
        if not r:
            return None
        try:
            return conn.recv(4096)
        except OSError:
            return b""

    def close():
        try:
            conn.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        conn.close()

    return _Link(fw, read, conn.sendall, close, f"socket {conn.getsockname()}")


# ---------------------------------------------------------------------------- Moonraker

class FakeMoonraker:
    """A small Moonraker HTTP API over an :class:`EmulatedFirmware` in the Klipper dialect.

    Serves ``POST /printer/gcode/script`` (JSON ``{"script": ...}`` or
    ``?script=``; blocks until the script has run; ``{"result": "ok"}``; a
    Klipper error gives HTTP 400 with ``{"error": {"code": 400, "message":
    ...}}``), ``GET /printer/objects/query?toolhead=position``,
    ``GET /printer/info`` and ``POST /printer/emergency_stop``, on 127.0.0.1.

    Parameters
    ----------
    firmware : EmulatedFirmware
        Must use the Klipper dialect.
    """

    def __init__(self, firmware: EmulatedFirmware):
        if firmware.dialect.name != "klipper":
            raise ValueError(f"Moonraker fronts Klipper: the firmware must use dialect 'klipper', got "
                             f"{firmware.dialect.name!r}")
        self.firmware = firmware
        self.requests: list[tuple[str, str, object]] = []    # (method, path, body)
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self, port: int = 0) -> str:
        """Start serving; returns the base URL ``http://127.0.0.1:PORT``."""
        fake = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):   # keep test output clean
                pass

            def _send(self, status: int, payload) -> None:
                body = json.dumps(payload).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def _error(self, status: int, message: str) -> None:
                self._send(status, {"error": {"code": status, "message": message, "traceback": ""}})

            def do_GET(self):
                url = urlsplit(self.path)
                fake.requests.append(("GET", url.path, url.query))
                fw = fake.firmware
                if url.path == "/printer/info":
                    state = "shutdown" if fw.halted else "ready"
                    self._send(200, {"result": {"state": state, "state_message": fw.halted or "Printer is ready",
                                                "software_version": "v0.12.0 (pkmcal emulated)"}})
                elif url.path == "/printer/objects/query":
                    q = parse_qs(url.query, keep_blank_values=True)
                    status = {}
                    if "toolhead" in q:
                        with fw._lock:
                            p = fw.position - fw._offset
                        status["toolhead"] = {"position": [float(p[0]), float(p[1]), float(p[2]), 0.0],
                                              "homed_axes": "xyz" if fw.homed else ""}
                    self._send(200, {"result": {"eventtime": time.monotonic(), "status": status}})
                else:
                    self._error(404, "Not Found")

            def do_POST(self):
                url = urlsplit(self.path)
                n = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(n) if n else b""
                try:
                    body = json.loads(raw) if raw else {}
                except ValueError:
                    body = {}
                fake.requests.append(("POST", url.path, body))
                fw = fake.firmware
                if url.path == "/printer/emergency_stop":
                    fw.emergency()
                    self._send(200, {"result": "ok"})
                elif url.path == "/printer/gcode/script":
                    script = body.get("script") if isinstance(body, dict) else None
                    if script is None:
                        script = (parse_qs(url.query).get("script") or [None])[0]
                    if not isinstance(script, str):
                        self._error(400, "No data for argument: script")
                        return
                    self._run(script)
                else:
                    self._error(404, "Not Found")

            def _run(self, script: str) -> None:
                fw = fake.firmware
                for line in script.split("\n"):
                    reply = fw.process(line)
                    if reply.drop:                 # the reply never comes: hold the request
                        fake._stop.wait(60.0)
                        self.close_connection = True
                        return
                    if reply.delay > 0 and fake._stop.wait(reply.delay):
                        return
                    for s in reply.lines:
                        if s.startswith("!!"):
                            self._error(400, s[2:].strip())
                            return
                        if s.startswith("// Klipper state:") and "ready" not in s.lower():
                            self._error(400, f"Klippy state: {s.split(':', 1)[1].strip()}")
                            return
                self._send(200, {"result": "ok"})

        self._server = ThreadingHTTPServer(("127.0.0.1", int(port)), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="fake-moonraker", daemon=True)
        self._thread.start()
        return f"http://127.0.0.1:{self._server.server_address[1]}"

    def stop(self) -> None:
        self._stop.set()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
        return False
