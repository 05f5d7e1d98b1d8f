"""Tests of pkmcal.drivers.controller and .moonraker: exact bytes, replies, faults, emergency stop, envelope."""

import importlib
import os
import re
import signal
import sys
import threading
import time

import numpy as np
import pytest
import serial

from pkmcal.drivers import CompensatedMachine, DeviceError, Machine
from pkmcal.drivers import controller
from pkmcal.drivers.controller import FirmwareError, GcodeController, parse_outputs, parse_position
from pkmcal.drivers.emulated import EmulatedFirmware, FakeMoonraker
from pkmcal.drivers.moonraker import MoonrakerController, MoonrakerTransport
from pkmcal.drivers.safety import CorrectionError, Envelope, EnvelopeError, SafeCompensatedMachine

ENVELOPE = Envelope(130.0, -5.0, 300.0)
OUTPUTS = {"marlin": {"laser": 4, "leds": 5}, "reprap": {"laser": "out3", "leds": "out4"},
           "klipper": {"laser": "laser", "leds": "leds"}}


def xor_by_hand(text):
    c = 0
    for ch in text:
        c ^= ord(ch)
    return c


def framed(n, cmd):
    body = f"N{n} {cmd}"
    return f"{body}*{xor_by_hand(body)}".encode()


def until(predicate, what, limit=5.0):
    """Poll until ``predicate()`` (a background thread has to act); fail after ``limit`` s."""
    end = time.monotonic() + limit
    while not predicate():
        if time.monotonic() > end:
            pytest.fail(f"gave up waiting for {what}")
        time.sleep(0.01)


def command_of(line):
    """The command in a (possibly numbered) line."""
    line = line.split("*", 1)[0]
    return re.sub(r"^N\d+\s+", "", line).strip()


class ScriptedPort:
    """A loop://-like pyserial stand-in: records the bytes written and answers every line by a rule."""

    port = "scripted://test"

    def __init__(self, rule=None):
        self.rule = rule or (lambda cmd: "ok\n")
        self.written = bytearray()
        self.timeout = 0.05
        self._in = bytearray()
        self._part = bytearray()
        self.closed = False

    def write(self, data):
        self.written += data
        self._part += data
        while b"\n" in self._part:
            i = self._part.index(b"\n")
            line = bytes(self._part[:i]).decode()
            del self._part[:i + 1]
            answer = self.rule(command_of(line))
            self._in += answer.encode("latin-1") if isinstance(answer, str) else answer
        return len(data)

    @property
    def in_waiting(self):
        return len(self._in)

    def read(self, n=1):
        if not self._in:
            time.sleep(self.timeout or 0.0)
            return b""
        out = bytes(self._in[:n])
        del self._in[:n]
        return out

    def close(self):
        self.closed = True


def m114_rule(position_line, extra=None):
    def rule(cmd):
        if extra and cmd in extra:
            return extra[cmd]
        if cmd == "M114":
            return position_line + "\nok\n"
        return "ok\n"
    return rule


def tracking_rule(position_format, home=(0.0, 0.0, 0.0)):
    """A rule of a firmware that goes where it is sent: M114 reports the last G1 target (after G28: home)."""
    at = list(home)

    def rule(cmd):
        words = cmd.split()
        if words[0] == "G28":
            at[:] = home
        elif words[0] == "G1":
            for w in words[1:]:
                if w[0] in "XYZ":
                    at["XYZ".index(w[0])] = float(w[1:])
        elif cmd == "M114":
            return position_format.format(*at) + "\nok\n"
        return "ok\n"
    return rule


@pytest.fixture
def emulated():
    """make(dialect, ...) -> (firmware, controller, port name) over a pseudo-terminal or a socket."""
    made = []

    def make(dialect="marlin", *, world=None, via="pty", fw_kw=None, outputs=None, connect=True, **kw):
        outputs = OUTPUTS[dialect] if outputs is None else outputs
        fw = EmulatedFirmware(dialect, world, outputs=outputs, **(fw_kw or {}))
        if via == "pty":
            name = fw.serve_pty()
            port = serial.Serial(name, timeout=0.05)
        else:
            name = f"socket://127.0.0.1:{fw.serve_socket()}"
            port = serial.serial_for_url(name, timeout=0.05)
        kw.setdefault("timeout", 2.0)
        kw.setdefault("move_timeout", 5.0)
        made.append((fw, port))
        ctrl = GcodeController(port, dialect=dialect, envelope=ENVELOPE, outputs=outputs, connect=connect, **kw)
        made[-1] = (fw, port, ctrl)
        return fw, ctrl, name

    yield make
    for item in made:
        if len(item) == 3:
            try:
                item[2].close()
            except DeviceError:
                pass
        else:
            item[1].close()
        item[0].stop()


# -- exact bytes -----------------------------------------------------------------------

def test_checksum_of_the_handshake_line_computed_by_hand():
    # 'N0 M110 N0': the XOR of its bytes is 125, the well-known handshake of every host.
    assert xor_by_hand("N0 M110 N0") == 125
    port = ScriptedPort(m114_rule("X:0.00 Y:0.00 Z:0.00"))
    GcodeController(port, dialect="marlin", envelope=ENVELOPE)
    assert bytes(port.written).startswith(b"N0 M110 N0*125\n")


def test_marlin_connect_move_wait_home_and_outputs_exact_bytes():
    port = ScriptedPort(tracking_rule("X:{:.2f} Y:{:.2f} Z:{:.2f} E:0.00 Count X:0 Y:0 Z:0", home=(0, 0, 100)))
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE, outputs=OUTPUTS["marlin"])
    connect = [b"N0 M110 N0*125", framed(1, "M115"), framed(2, "G21"), framed(3, "G90"),
               framed(4, "M42 P4 S0"), framed(5, "M42 P5 S0"), framed(6, "M114")]
    assert bytes(port.written) == b"".join(line + b"\n" for line in connect)
    np.testing.assert_array_equal(ctrl.position, [0.0, 0.0, 100.0])

    port.written.clear()
    ctrl.home()
    ctrl.move_to([10.0, -20.5, 30.0], speed=10.0)
    ctrl.move_to([1.23456, 0.0, 5.0])
    ctrl.wait_until_stopped()
    ctrl.set_output("laser", 1.0)
    ctrl.set_output("leds", 0.5)
    ctrl.set_output("leds", 0.0)
    expected = [framed(7, "G28"), framed(8, "M400"), framed(9, "M114"),
                framed(10, "G1 X10.000 Y-20.500 Z30.000 F600"), framed(11, "G1 X1.235 Y0.000 Z5.000 F3000"),
                framed(12, "M400"), framed(13, "M114"),    # the stop is confirmed at the target
                framed(14, "M42 P4 S255"), framed(15, "M42 P5 S128"), framed(16, "M42 P5 S0")]
    assert bytes(port.written) == b"".join(line + b"\n" for line in expected)
    np.testing.assert_array_equal(ctrl.position, [1.235, 0.0, 5.0])


def test_reprap_creates_ports_with_m950_and_switches_0_to_1():
    port = ScriptedPort(m114_rule("X:0.000 Y:0.000 Z:0.000 E:0.000 Count 0 0 0 Machine 0.000 0.000 0.000 "
                                  "Bed comp 0.000"))
    outputs = {"laser": "out3", "leds": {"port": 7, "pin": "out4"}, "spare": {"port": 2}}
    ctrl = GcodeController(port, dialect="rrf", envelope=ENVELOPE, outputs=outputs)
    ctrl.set_output("laser", 1.0)
    ctrl.set_output("leds", 0.25)
    lines = bytes(port.written).decode().splitlines()
    assert [command_of(s) for s in lines] == [
        "M110 N0", "M115", "G21", "G90", 'M950 P0 C"out3"', 'M950 P7 C"out4"', "M42 P0 S0", "M42 P7 S0",
        "M42 P2 S0", "M114", "M42 P0 S1", "M42 P7 S0.25"]
    assert lines[4] == framed(4, 'M950 P0 C"out3"').decode()


def test_klipper_has_no_line_numbers_and_uses_set_pin():
    port = ScriptedPort(tracking_rule("X:{:.3f} Y:{:.3f} Z:{:.3f} E:0.000"))
    ctrl = GcodeController(port, dialect="klipper", envelope=ENVELOPE, outputs={"laser": "laser", "leds": "M3"},
                           settle=0.25)
    port.written.clear()
    ctrl.move_to([0, 0, 10])
    ctrl.wait_until_stopped()
    ctrl.set_output("laser", 1)
    ctrl.set_output("leds", 0.5)
    ctrl.set_output("leds", 0)
    assert bytes(port.written) == (b"G1 X0.000 Y0.000 Z10.000 F3000\nM400\nG4 P250\nM114\n"
                                   b"SET_PIN PIN=laser VALUE=1\nM3 S127.5\nM5\n")


def test_a_loopback_that_only_echoes_times_out_with_the_exact_line_echoed():
    # loop:// returns what is written: the driver reads its own line back, never an 'ok'.
    port = serial.serial_for_url("loop://", timeout=0.05)
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE, timeout=0.2, move_timeout=0.2,
                           connect=False)
    with pytest.raises(DeviceError, match=r"no reply to 'G1 X12\.000 Y34\.000 Z56\.000 F1200'"):
        ctrl.move_to([12.0, 34.0, 56.0], speed=20.0)
    line = framed(0, "G1 X12.000 Y34.000 Z56.000 F1200").decode()
    assert list(ctrl.log) == [(">", line), ("<", line)]
    port.close()


def test_template_outputs():
    port = ScriptedPort(m114_rule("X:0.000 Y:0.000 Z:0.000 E:0.000"))
    ctrl = GcodeController(port, dialect="klipper", envelope=ENVELOPE,
                           outputs={"laser": "M106 P1 S{pwm}", "leds": "SET_LED LED=ring WHITE={value}",
                                    "spare": "M710 S{percent}"})
    port.written.clear()
    ctrl.set_output("laser", 1.0)
    ctrl.set_output("leds", 0.5)
    ctrl.set_output("spare", 0.25)
    assert bytes(port.written) == b"M106 P1 S255\nSET_LED LED=ring WHITE=0.5\nM710 S25\n"
    for bad in ("M106 S{level}", "M106 S{pwm}\nM5", "M106 {pwm} {", "M106 S{}"):
        with pytest.raises(ValueError, match="output 'leds' \\(Marlin\\): a G-code template must be one line"):
            parse_outputs("marlin", {"leds": bad})


def test_line_numbers_can_be_switched_off():
    port = ScriptedPort(m114_rule("X:0.00 Y:0.00 Z:0.00 E:0.00"))
    GcodeController(port, dialect="marlin", envelope=ENVELOPE, line_numbers=False)
    assert bytes(port.written) == b"M115\nG21\nG90\nM114\n"


@pytest.mark.parametrize("dialect", ["marlin", "reprap", "klipper"])
def test_every_dialect_over_a_pty_reaches_the_firmware(emulated, dialect):
    fw, ctrl, _ = emulated(dialect)
    ctrl.home()
    ctrl.move_to([10, 20, 30], speed=10)
    ctrl.wait_until_stopped()
    ctrl.set_output("laser", 1.0)
    np.testing.assert_allclose(ctrl.query_position(), [10, 20, 30])
    assert fw.outputs == {"laser": 1.0, "leds": 0.0}
    assert "G1 X10.000 Y20.000 Z30.000 F600" in fw.commands
    assert fw.commands[-2:] == [("SET_PIN PIN=laser VALUE=1" if dialect == "klipper" else
                                 "M42 P4 S255" if dialect == "marlin" else "M42 P0 S1"), "M114"]
    assert isinstance(ctrl, Machine)
    assert "FIRMWARE_NAME" in ctrl.firmware


def test_open_a_socket_url():
    fw = EmulatedFirmware("marlin")
    port = fw.serve_socket()
    try:
        ctrl = GcodeController.open(f"socket://127.0.0.1:{port}", dialect="marlin", envelope=ENVELOPE, timeout=0.5)
        ctrl.move_to([1, 2, 3])
        assert fw.commands[-1] == "G1 X1.000 Y2.000 Z3.000 F3000"
        ctrl.close()
    finally:
        fw.stop()


def test_open_a_missing_port_names_it():
    with pytest.raises(DeviceError, match=r"cannot open the controller port '/dev/pkmcal-no-such-port'.*dialout"):
        GcodeController.open("/dev/pkmcal-no-such-port", dialect="marlin", envelope=ENVELOPE)


# -- replies ---------------------------------------------------------------------------

@pytest.mark.parametrize("line, expected", [
    ("X:1.00 Y:-2.50 Z:3.00 E:0.00 Count X:100 Y:200 Z:300", [1.0, -2.5, 3.0]),
    ("X:1.000 Y:2.000 Z:3.000 E:0.000 Count 0 0 0 Machine 9.000 9.000 9.000 Bed comp 0.000", [1, 2, 3]),
    ("X:0.000 Y:0.000 Z:0.000 E:0.000", [0, 0, 0]),
])
def test_parse_position_of_each_dialect(line, expected):
    np.testing.assert_allclose(parse_position([line]), expected)
    assert parse_position(["echo:busy: processing"]) is None


@pytest.mark.parametrize("ok", ["ok", "ok N12 P15 B3", "ok T:25.0 /0.0 B:24.9 /0.0 @:0 B@:0", "OK"])
def test_ok_variants_are_accepted_and_noise_lines_ignored(ok):
    chatter = "echo:Active Extruder: 0\n T:25.0 /0.0 @:0\necho:busy: processing\n"
    port = ScriptedPort(m114_rule("X:5.000 Y:6.000 Z:7.000 E:0.000", extra={"G21": chatter + ok + "\n"}))
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE)
    np.testing.assert_allclose(ctrl.query_position(), [5, 6, 7])


def test_marlin_restart_mid_session_is_an_error():
    answers = {"M400": "start\necho:Marlin 2.1.2\nok\n"}
    port = ScriptedPort(m114_rule("X:0.00 Y:0.00 Z:0.00", extra=answers))
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE)
    with pytest.raises(DeviceError, match="restarted.*position is lost"):
        ctrl.wait_until_stopped()
    with pytest.raises(DeviceError, match="command refused"):
        ctrl.move_to([0, 0, 0])


def test_unknown_command_is_a_firmware_error():
    port = ScriptedPort(m114_rule("X:0.00 Y:0.00 Z:0.00",
                                  extra={"M3 S255": 'echo:Unknown command: "M3 S255"\nok\n'}))
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE, outputs={"laser": "M3"})
    with pytest.raises(FirmwareError) as info:
        ctrl.set_output("laser", 1.0)
    assert info.value.firmware_message == 'echo:Unknown command: "M3 S255"'
    ctrl.set_output("laser", 0.0)        # the stream stayed in step: the next command works


def test_output_settings_are_checked():
    with pytest.raises(ValueError, match="output 'laser' \\(Marlin\\): expected a Marlin pin number"):
        parse_outputs("marlin", {"laser": "PA4"})
    with pytest.raises(ValueError, match="output 'leds' \\(Klipper\\).*output_pin"):
        parse_outputs("klipper", {"leds": 5})
    with pytest.raises(ValueError, match="output 'laser' \\(RepRapFirmware\\): expected a pin name"):
        parse_outputs("reprap", {"laser": 3})
    port = ScriptedPort(m114_rule("X:0.00 Y:0.00 Z:0.00"))
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE, outputs={"laser": 4})
    with pytest.raises(ValueError, match="output 'leds' is not configured.*configured: \\['laser'\\]"):
        ctrl.set_output("leds", 1)
    with pytest.raises(ValueError, match="between 0 and 1"):
        ctrl.set_output("laser", 2)
    with pytest.raises(ValueError, match="unknown G-code dialect 'grbl'"):
        GcodeController(port, dialect="grbl", envelope=ENVELOPE)
    with pytest.raises(TypeError, match="envelope must be"):
        GcodeController(port, dialect="marlin", envelope=(100, 0, 1))


# -- faults ----------------------------------------------------------------------------

@pytest.mark.parametrize("dialect", ["marlin", "klipper"])
def test_no_reply_raises_after_the_timeout_naming_the_command(emulated, dialect):
    fw, ctrl, name = emulated(dialect, timeout=0.3)
    fw.drop_replies(1)
    cmd = "M42 P4 S255" if dialect == "marlin" else "SET_PIN PIN=laser VALUE=1"
    with pytest.raises(DeviceError, match=re.escape(f"no reply to '{cmd}'") + r".*timeout 0\.3 s") as info:
        ctrl.set_output("laser", 1.0)
    assert name in str(info.value)
    with pytest.raises(DeviceError, match="out of step"):   # a late ok would be taken for the next one
        ctrl.set_output("laser", 0.0)


def test_noise_line_is_ignored(emulated):
    fw, ctrl, _ = emulated("marlin")
    fw.noise_next(1)
    ctrl.set_output("laser", 1.0)
    assert ctrl.garbled_lines == 1 and fw.outputs["laser"] == 1.0


def test_garbled_ok_gives_a_clear_error(emulated):
    fw, ctrl, _ = emulated("marlin", timeout=0.3, move_timeout=0.5)
    fw.garble_next(1)
    with pytest.raises(DeviceError, match=r"no reply to 'M400'.*garbled.*baud rate"):
        ctrl.wait_until_stopped()


@pytest.mark.parametrize("dialect", ["marlin", "reprap"])
def test_resend_request_resends_the_same_line(emulated, dialect):
    fw, ctrl, _ = emulated(dialect)
    ctrl.home()
    fw.request_resend(2)
    ctrl.move_to([10, 20, 30], speed=10)
    n = int(fw.received[-1].split()[0][1:])
    line = framed(n, "G1 X10.000 Y20.000 Z30.000 F600")
    assert fw.received[-3:] == [line, line, line]
    assert fw.commands.count("G1 X10.000 Y20.000 Z30.000 F600") == 1
    ctrl.wait_until_stopped()           # the extra 'ok's were matched: the next command is in step
    assert fw.received[-2:] == [framed(n + 1, "M400"), framed(n + 2, "M114")]


def test_too_many_resends_raise(emulated):
    fw, ctrl, _ = emulated("marlin", max_resends=3)
    fw.request_resend(10)
    with pytest.raises(DeviceError, match=r"resend 'M400' \(line \d+\) 4 times \(max_resends 3\).*cable"):
        ctrl.wait_until_stopped()


def test_disconnect_on_a_pty_names_the_port(emulated):
    fw, ctrl, name = emulated("marlin")
    fw.disconnect()
    with pytest.raises(DeviceError, match=re.escape(name) + ".*lost the connection"):
        for _ in range(3):               # the first write may still land in the buffer
            ctrl.set_output("laser", 1.0)


def test_disconnect_after_n_commands_on_a_socket(emulated):
    fw, ctrl, name = emulated("marlin", via="socket")
    fw.disconnect(after=3)               # G1, M400 and the M114 that confirms the stop
    ctrl.move_to([1, 2, 3])
    ctrl.wait_until_stopped()
    with pytest.raises(DeviceError, match=re.escape(name) + ".*lost the connection.*reconnect"):
        ctrl.move_to([1, 2, 4])


def test_busy_extends_the_wait(emulated):
    fw, ctrl, _ = emulated("marlin", timeout=0.5, fw_kw={"busy_interval": 0.05})
    fw.busy(1.5)
    ctrl.set_output("laser", 1.0)        # longer than the timeout, but the firmware is alive
    assert fw.outputs["laser"] == 1.0
    assert any(s == "echo:busy: processing" for d, s in ctrl.log if d == "<")


def test_busy_for_longer_than_move_timeout_gives_up(emulated):
    fw, ctrl, _ = emulated("reprap", timeout=0.2, move_timeout=0.6, fw_kw={"busy_interval": 0.05})
    fw.busy(3.0)
    with pytest.raises(DeviceError, match="no reply to 'M42 P0 S1'"):
        ctrl.set_output("laser", 1.0)


@pytest.mark.parametrize("dialect, message, seen", [
    ("marlin", "Heater switched off. Target too low", "Error:Heater switched off. Target too low"),
    ("reprap", "G1: target position not reachable", "Error: G1: target position not reachable"),
    ("klipper", "Move exceeds maximum extrusion", "!! Move exceeds maximum extrusion"),
])
def test_firmware_error_carries_the_message_verbatim(emulated, dialect, message, seen):
    fw, ctrl, _ = emulated(dialect)
    ctrl.home()
    fw.fail_next(message)
    with pytest.raises(FirmwareError) as info:
        ctrl.move_to([1, 2, 3])
    assert info.value.firmware_message == seen and not info.value.halted
    assert seen in str(info.value) and "'G1 X1.000 Y2.000 Z3.000 F3000'" in str(info.value)
    ctrl.move_to([1, 2, 3])              # acknowledged error: still in step
    assert fw.commands[-1] == "G1 X1.000 Y2.000 Z3.000 F3000"


def test_klipper_move_before_homing(emulated):
    fw, ctrl, _ = emulated("klipper")
    with pytest.raises(FirmwareError, match=r"!! Must home axis first: 0\.000 0\.000 0\.000 \[0\.000\]"):
        ctrl.move_to([0, 0, 10])


@pytest.mark.parametrize("dialect, seen", [("marlin", "Error:Printer halted. kill() called!"),
                                           ("klipper", "!! MCU 'mcu' shutdown: Timer too close")])
def test_halt_stops_the_controller(emulated, dialect, seen):
    fw, ctrl, _ = emulated(dialect)
    ctrl.home()
    fw.halt()
    with pytest.raises(FirmwareError) as info:
        ctrl.move_to([0, 0, 50])
    assert info.value.halted and info.value.firmware_message == seen
    assert "reset" in str(info.value).lower()
    n = len(fw.received)
    with pytest.raises(DeviceError, match="command refused: the firmware halted"):
        ctrl.move_to([0, 0, 40])
    assert len(fw.received) == n          # nothing more is sent


# -- emergency stop --------------------------------------------------------------------

class InterruptingPort:
    """Wraps a serial port; its read raises KeyboardInterrupt once armed (a user's Ctrl-C)."""

    def __init__(self, inner):
        self.inner = inner
        self.armed = False

    timeout = property(lambda self: self.inner.timeout, lambda self, v: setattr(self.inner, "timeout", v))
    port = property(lambda self: self.inner.port)
    in_waiting = property(lambda self: self.inner.in_waiting)

    def write(self, data):
        return self.inner.write(data)

    def read(self, n=1):
        if self.armed:
            self.armed = False
            raise KeyboardInterrupt
        return self.inner.read(n)

    def close(self):
        self.inner.close()


def test_keyboard_interrupt_during_m400_sends_m112(tmp_path):
    fw = EmulatedFirmware("marlin", outputs=OUTPUTS["marlin"])
    port = InterruptingPort(serial.Serial(fw.serve_pty(), timeout=0.05))
    try:
        ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE, outputs=OUTPUTS["marlin"], timeout=2.0)
        ctrl.move_to([0, 0, 50])
        fw.busy(5.0)
        port.armed = True
        with pytest.raises(KeyboardInterrupt):
            ctrl.wait_until_stopped()
        until(lambda: fw.halted is not None, "the firmware to receive M112")
        assert b"M112" in fw.received        # bare: no line number, no checksum
        with pytest.raises(DeviceError, match="emergency stop sent"):
            ctrl.move_to([0, 0, 40])
        ctrl.close()
    finally:
        fw.stop()


def test_sigint_from_another_thread_during_a_move_sends_m112(emulated):
    fw, ctrl, _ = emulated("klipper")
    ctrl.home()
    fw.busy(5.0)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT)).start()
            ctrl.move_to([0, 0, 50])
    finally:
        signal.signal(signal.SIGINT, old)
    until(lambda: fw.halted is not None, "the firmware to receive M112")
    assert b"M112" in fw.received


def test_interrupt_while_idle_does_not_stop_but_refuses_further_commands():
    port = InterruptingPort(ScriptedPort(m114_rule("X:0.00 Y:0.00 Z:0.00")))
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE)
    port.armed = True
    with pytest.raises(KeyboardInterrupt):
        ctrl.query_position()
    assert b"M112" not in port.inner.written
    with pytest.raises(DeviceError, match="interrupted.*open it again"):
        ctrl.query_position()


def test_explicit_emergency_stop(emulated):
    fw, ctrl, _ = emulated("reprap")
    ctrl.emergency_stop()
    until(lambda: fw.halted is not None, "the firmware to receive M112")
    with pytest.raises(DeviceError, match="emergency stop sent"):
        ctrl.home()


def test_wait_until_stopped_returns_only_when_motion_has_ended(emulated):
    fw, ctrl, _ = emulated("marlin", fw_kw={"time_scale": 0.02, "busy_interval": 0.05})
    ctrl.move_to([0, 0, 30], speed=10.0)  # 30 mm at 10 mm/s: 3 s of motion, 0.06 s here
    ctrl.move_to([0, 0, 0], speed=10.0)
    ctrl.wait_until_stopped()
    assert not fw.moving


# -- envelope and compensation -----------------------------------------------------------

def test_a_command_outside_the_envelope_is_never_written():
    port = ScriptedPort(m114_rule("X:0.00 Y:0.00 Z:0.00"))
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE)
    before = bytes(port.written)
    with pytest.raises(EnvelopeError, match=r"move to \(100\.000, 100\.000, 0\.000\) refused.*141\.421 mm.*130"):
        ctrl.move_to([100, 100, 0])
    with pytest.raises(EnvelopeError, match="above the envelope's z_max 300"):
        ctrl.move_to([0, 0, 301])
    with pytest.raises(EnvelopeError, match="not a finite position"):
        ctrl.move_to([0, np.nan, 0])
    assert bytes(port.written) == before


class ShiftX:
    """A compensation that adds ``dx`` to x."""

    def __init__(self, dx):
        self.dx = dx

    def command_from_physical(self, targets, *, extrapolate=False):
        t = np.atleast_2d(np.asarray(targets, dtype=float)).copy()
        t[:, 0] += self.dx
        return t


def test_compensated_command_outside_the_envelope_is_refused(emulated):
    fw, ctrl, _ = emulated("marlin")
    n = len(fw.received)
    with pytest.raises(EnvelopeError, match=r"move to \(132\.000, 0\.000, 0\.000\) refused"):
        CompensatedMachine(ctrl, ShiftX(2.0)).move_to([130.0, 0.0, 0.0])   # the target itself is inside
    assert len(fw.received) == n


def test_max_correction_refuses_a_corrupt_compensation(emulated):
    fw, ctrl, _ = emulated("marlin")
    n = len(fw.received)
    safe = SafeCompensatedMachine(ctrl, ShiftX(40.0), max_correction=3.0)
    with pytest.raises(CorrectionError, match=r"target \(10\.000, 0\.000, 5\.000\).*40\.000 mm.*max_correction 3"):
        safe.move_to([10.0, 0.0, 5.0])
    assert len(fw.received) == n
    SafeCompensatedMachine(ctrl, ShiftX(0.5)).move_to([10.0, 0.0, 5.0])
    assert fw.commands[-1] == "G1 X10.500 Y0.000 Z5.000 F3000"


# -- Moonraker ---------------------------------------------------------------------------

@pytest.fixture
def moonraker():
    made = []

    def make(**kw):
        fw = EmulatedFirmware("klipper", outputs={"laser": "laser", "leds": "leds"})
        fake = FakeMoonraker(fw)
        url = fake.start()
        made.append(fake)
        kw.setdefault("timeout", 2.0)
        ctrl = MoonrakerController(url, envelope=ENVELOPE, outputs={"laser": "laser", "leds": "leds"}, **kw)
        return fw, fake, ctrl

    yield make
    for fake in made:
        fake.stop()


def test_moonraker_scripts_position_and_outputs(moonraker):
    fw, fake, ctrl = moonraker()
    assert isinstance(ctrl, Machine)
    ctrl.home()
    ctrl.move_to([5, -5, 20], speed=10)
    ctrl.wait_until_stopped()
    ctrl.set_output("leds", 1.0)
    assert fw.commands == ["G21", "G90", "SET_PIN PIN=laser VALUE=0", "SET_PIN PIN=leds VALUE=0", "G28", "M400",
                           "G1 X5.000 Y-5.000 Z20.000 F600", "M400", "SET_PIN PIN=leds VALUE=1"]
    scripts = [body["script"] for method, path, body in fake.requests if path == "/printer/gcode/script"]
    assert scripts == fw.commands
    assert ("GET", "/printer/objects/query", "toolhead=position") in fake.requests
    np.testing.assert_allclose(ctrl.query_position(), [5, -5, 20])
    assert fw.outputs["leds"] == 1.0


def test_moonraker_error_carries_klipper_message(moonraker):
    fw, fake, ctrl = moonraker()
    with pytest.raises(FirmwareError) as info:
        ctrl.move_to([0, 0, 10])
    assert info.value.firmware_message == "Must home axis first: 0.000 0.000 0.000 [0.000]"
    assert "HTTP 400" in str(info.value)


def test_moonraker_emergency_stop_and_shutdown(moonraker):
    fw, fake, ctrl = moonraker()
    ctrl.emergency_stop()
    assert fw.halted is not None and ("POST", "/printer/emergency_stop", {}) in fake.requests
    with pytest.raises(DeviceError, match="emergency stop sent"):
        ctrl.home()
    with pytest.raises(DeviceError, match=r"Klipper is not ready \(state 'shutdown'\): Shutdown due to M112"):
        MoonrakerController(fake_url(fake), envelope=ENVELOPE)


def fake_url(fake):
    return f"http://127.0.0.1:{fake._server.server_address[1]}"


def test_moonraker_halt_during_a_script(moonraker):
    fw, fake, ctrl = moonraker()
    fw.halt()
    with pytest.raises(FirmwareError) as info:
        ctrl.home()
    assert info.value.halted and "shutdown" in info.value.firmware_message
    with pytest.raises(DeviceError, match="Klipper shut down"):
        ctrl.home()


def test_moonraker_timeout_names_the_script(moonraker):
    fw, fake, ctrl = moonraker(timeout=0.3)
    fw.busy(3.0)
    with pytest.raises(DeviceError, match=r"did not answer 'SET_PIN PIN=laser VALUE=1' within 0\.3 s"):
        ctrl.set_output("laser", 1.0)


def test_moonraker_keyboard_interrupt_posts_the_emergency_stop(moonraker, monkeypatch):
    fw, fake, ctrl = moonraker()
    ctrl.home()
    real = ctrl.transport.script

    def script(text, timeout=None):
        if text == "M400":
            raise KeyboardInterrupt
        return real(text, timeout=timeout)

    monkeypatch.setattr(ctrl.transport, "script", script)
    ctrl.move_to([0, 0, 50])
    with pytest.raises(KeyboardInterrupt):
        ctrl.wait_until_stopped()
    assert fw.halted is not None


def test_moonraker_unreachable():
    with socket_port() as port:
        pass                               # a port nobody listens on
    with pytest.raises(DeviceError, match=rf"cannot reach Moonraker at http://127\.0\.0\.1:{port}.*7125"):
        MoonrakerController(f"127.0.0.1:{port}", envelope=ENVELOPE, timeout=1.0)
    with pytest.raises(ValueError, match="http://host:7125"):
        MoonrakerTransport("ftp://printer")


class socket_port:
    def __enter__(self):
        import socket

        self.s = socket.socket()
        self.s.bind(("127.0.0.1", 0))
        return self.s.getsockname()[1]

    def __exit__(self, *exc):
        self.s.close()


def test_the_old_module_path_still_works_with_a_deprecation_warning(monkeypatch):
    monkeypatch.delitem(sys.modules, "pkmcal.drivers.gcode", raising=False)
    with pytest.warns(DeprecationWarning, match="pkmcal.drivers.gcode has moved to pkmcal.drivers.controller"):
        old = importlib.import_module("pkmcal.drivers.gcode")
    assert old is controller and old.GcodeController is GcodeController
