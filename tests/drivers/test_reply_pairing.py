"""Every reply paired with the command it answers (issue 12, item 6).

A firmware that sends an ``ok`` twice, or late, or noise bytes on the line,
must never make :meth:`GcodeController.wait_until_stopped` return while the
machine still moves, nor somewhere else than it was sent: a reading taken then
would be wrong without a word. These tests play those faults from the emulated
firmware in every dialect, over the pseudo-terminal and the socket, and check
each stop against the firmware's own state (``fw.moving``, ``fw.position``).
"""

import re
import time

import numpy as np
import pytest
import serial
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pkmcal.drivers import DeviceError
from pkmcal.drivers.controller import GcodeController
from pkmcal.drivers.emulated import EmulatedFirmware, FakeMoonraker
from pkmcal.drivers.moonraker import MoonrakerController
from pkmcal.drivers.safety import Envelope

ENVELOPE = Envelope(130.0, -5.0, 300.0)
DIALECTS = ["marlin", "reprap", "klipper"]
VIAS = ["pty", "socket"]


def open_controller(fw, via, **kw):
    if via == "pty":
        port = serial.Serial(fw.serve_pty(), timeout=0.05)
    else:
        port = serial.serial_for_url(f"socket://127.0.0.1:{fw.serve_socket()}", timeout=0.05)
    kw.setdefault("timeout", 2.0)
    kw.setdefault("move_timeout", 10.0)
    try:
        return GcodeController(port, dialect=fw.dialect.name, envelope=ENVELOPE, **kw)
    except BaseException:
        port.close()
        raise


@pytest.fixture
def firmware():
    """make(dialect, **EmulatedFirmware keywords) -> a firmware whose moves take real time (and are stopped after)."""
    made = []

    def make(dialect, **kw):
        kw.setdefault("time_scale", 0.02)          # 30 mm at 10 mm/s: 3 s of motion, 60 ms here
        kw.setdefault("busy_interval", 0.05)
        fw = EmulatedFirmware(dialect, **kw)
        made.append(fw)
        return fw

    yield make
    for fw in made:
        fw.stop()


FAULTS = {
    "extra ok": lambda fw: fw.duplicate_ok(1000),
    "late ok": lambda fw: fw.duplicate_ok(1000, late=0.03),
    "noise bytes": lambda fw: fw.noise_bytes_next(1000),
    "all three": lambda fw: (fw.duplicate_ok(1000), fw.noise_bytes_next(1000), fw.duplicate_ok(1000, late=0.02)),
}

TARGETS = [(0.0, 0.0, 30.0), (10.0, -5.0, 2.0), (-20.0, 15.0, 33.0), (5.0, 5.0, 4.5), (0.0, -30.0, 36.0),
           (1.234, 2.345, 3.456)]


def move_and_stop_loop(fw, ctrl):
    """Moves and stops; after each stop the firmware must have stopped, at the target."""
    for target in TARGETS:
        ctrl.move_to(target, speed=10.0)
        ctrl.wait_until_stopped()
        assert not fw.moving, f"wait_until_stopped returned while the machine still moved towards {target}"
        np.testing.assert_allclose(fw.position, target, atol=1e-9)
        np.testing.assert_allclose(ctrl.query_position(), target, atol=0.005)


@pytest.mark.parametrize("via", VIAS)
@pytest.mark.parametrize("dialect", DIALECTS)
@pytest.mark.parametrize("fault", list(FAULTS))
def test_no_stop_returns_early_whatever_the_line_adds(firmware, dialect, via, fault):
    fw = firmware(dialect)
    ctrl = open_controller(fw, via)
    try:
        ctrl.home()
        FAULTS[fault](fw)
        move_and_stop_loop(fw, ctrl)
        if "ok" in fault or fault == "all three":
            assert ctrl.stray_oks > 0            # the surplus oks were seen, and set aside
        if "noise" in fault or fault == "all three":
            assert ctrl.garbled_lines > 0
    finally:
        ctrl.close()


@pytest.mark.parametrize("dialect", DIALECTS)
def test_the_loop_of_the_issue_without_faults_is_unchanged(firmware, dialect):
    fw = firmware(dialect)
    ctrl = open_controller(fw, "pty")
    try:
        ctrl.home()
        move_and_stop_loop(fw, ctrl)
        assert ctrl.stray_oks == 0 and ctrl.garbled_lines == 0
        # G1, M400, M114 per stop (plus the query of the loop): nothing else is sent
        stops = fw.commands[fw.commands.index("G28"):]
        assert stops.count("M400") == len(TARGETS) + 1 and stops.count("M114") == 2 * len(TARGETS) + 1
    finally:
        ctrl.close()


@pytest.mark.parametrize("via", VIAS)
@pytest.mark.parametrize("late", [None, 0.03])
def test_advanced_ok_pairs_every_reply_exactly(firmware, via, late):
    """With Marlin's ADVANCED_OK the ok names its line: every reply, not only the stops, is the right one."""
    fw = firmware("marlin", advanced_ok=True)
    ctrl = open_controller(fw, via)
    try:
        fw.duplicate_ok(1000, late=late)
        for target in TARGETS[:4]:
            ctrl.move_to(target, speed=10.0)
            info = ctrl.send("M115")
            assert any("FIRMWARE_NAME:Marlin" in s for s in info), info
            ctrl.wait_until_stopped()
            assert not fw.moving
            time.sleep(0.04)                      # let a late duplicate of the M114's ok arrive
            assert any(s.startswith("X:") for s in ctrl.send("M114"))
        assert ctrl.stray_oks > 0
    finally:
        ctrl.close()


@pytest.mark.parametrize("via", VIAS)
@pytest.mark.parametrize("dialect", DIALECTS)
def test_a_move_lost_inside_the_firmware_is_caught_at_the_stop(firmware, dialect, via):
    fw = firmware(dialect, time_scale=0.0)
    ctrl = open_controller(fw, via)
    try:
        ctrl.home()
        ctrl.move_to([0, 0, 20])
        ctrl.wait_until_stopped()
        fw.lose_next(1)
        ctrl.move_to([10, 0, 20])               # acknowledged, never run
        with pytest.raises(DeviceError, match=r"after the stop the firmware reports the machine at "
                                              r"\(0\.000, 0\.000, 20\.000\) mm, but the last move went to "
                                              r"\(10\.000, 0\.000, 20\.000\) mm \(X off by 10\.0000 mm.*home"):
            ctrl.wait_until_stopped()
        with pytest.raises(DeviceError, match="command refused: the machine stopped elsewhere"):
            ctrl.move_to([10, 0, 20])
    finally:
        ctrl.close()


def test_moonraker_pairs_by_http_and_needs_no_m114(firmware):
    """Each script request returns when its G-code has completed: surplus oks on Klipper's side change nothing."""
    fw = firmware("klipper", outputs={"laser": "laser"})
    fake = FakeMoonraker(fw)
    url = fake.start()
    try:
        ctrl = MoonrakerController(url, envelope=ENVELOPE, outputs={"laser": "laser"}, timeout=2.0, move_timeout=10.0)
        ctrl.home()
        fw.duplicate_ok(1000)
        fw.duplicate_ok(1000, late=0.02)
        queries = sum(path == "/printer/objects/query" for _, path, _ in fake.requests)
        for target in TARGETS[:3]:
            ctrl.move_to(target, speed=10.0)
            ctrl.wait_until_stopped()
            assert not fw.moving
            np.testing.assert_allclose(fw.position, target)
        assert sum(path == "/printer/objects/query" for _, path, _ in fake.requests) == queries
        assert "M114" not in fw.commands
    finally:
        fake.stop()


# -- the driver alone, on a scripted port: what it makes of each kind of reply ----------------------------

class Port:
    """A pyserial stand-in that answers each line through ``answer(command, line number) -> bytes``."""

    port = "scripted://pairing"

    def __init__(self, answer):
        self.answer = answer
        self.timeout = 0.05
        self.written = bytearray()
        self._in = bytearray()
        self._part = bytearray()

    def write(self, data):
        self.written += data
        self._part += data
        while b"\n" in self._part:
            i = self._part.index(b"\n")
            line = bytes(self._part[:i]).decode()
            del self._part[:i + 1]
            m = re.match(r"^N(\d+) (.*)\*\d+$", line)
            n, cmd = (int(m.group(1)), m.group(2)) if m else (None, line)
            self._in += self.answer(cmd, n)
        return len(data)

    @property
    def in_waiting(self):
        return len(self._in)

    def read(self, n=1):
        if not self._in:
            time.sleep(self.timeout)
            return b""
        out = bytes(self._in[:n])
        del self._in[:n]
        return out

    def close(self):
        pass


def position_answer(position_line=b"X:0.000 Y:0.000 Z:0.000 E:0.000", extra=None):
    def answer(cmd, n):
        if extra is not None and cmd in extra:
            return extra[cmd]
        if cmd == "M114":
            return position_line + b"\nok\n"
        return b"ok\n"
    return answer


@pytest.mark.parametrize("noise", [b"\x00", b"\xff\xfe", b"\x11\x13", b"\x8f#%\x01\x9e", b"~\x00", b"\x00\r",
                                   b"\xc3\xa9"])          # the last is valid UTF-8 ('\xe9'): still noise before 'ok'
@pytest.mark.parametrize("reply", [b"ok", b"ok N2 P15 B3", b"ok T:25.0 /0.0 B:25.0 /0.0"])
def test_noise_bytes_in_front_of_an_ok_are_dropped(noise, reply):
    port = Port(position_answer(extra={"G21": noise + reply + b"\n"}))
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE, timeout=0.5)
    assert ctrl.garbled_lines == 1 and ctrl.stray_oks == 0
    assert [s for d, s in ctrl.log if d == ">"][-1].split("*")[0].endswith("M114")   # the handshake went on


@pytest.mark.parametrize("reply", [b"o\xffk", b"\xffo k", b"\x00okay", b"\x00 ok", b"\xff\xfe"])
def test_a_line_that_noise_cut_into_is_not_an_ok(reply):
    port = Port(position_answer(extra={"G21": reply + b"\n"}))
    with pytest.raises(DeviceError, match=r"no reply to 'G21'.*garbled"):
        GcodeController(port, dialect="marlin", envelope=ENVELOPE, timeout=0.3)


def test_non_ascii_text_of_the_firmware_is_kept():
    port = Port(position_answer(extra={"M115": "FIRMWARE_NAME:Klipper µ-build ok\n".encode() + b"ok\n"}))
    ctrl = GcodeController(port, dialect="klipper", envelope=ENVELOPE, timeout=0.5)
    assert ctrl.firmware == "FIRMWARE_NAME:Klipper µ-build ok" and ctrl.garbled_lines == 0


def test_an_ok_before_the_position_line_is_skipped():
    port = Port(position_answer(extra={"M114": b"ok\nX:1.000 Y:2.000 Z:3.000 E:0.000\nok\n"}))
    ctrl = GcodeController(port, dialect="klipper", envelope=ENVELOPE, timeout=0.5)
    np.testing.assert_allclose(ctrl.position, [1, 2, 3])
    assert ctrl.stray_oks == 1


def test_a_reply_without_a_position_names_m114_and_the_dialect():
    port = Port(position_answer(extra={"M114": b"ok\n"}))
    with pytest.raises(DeviceError, match=r"could not read a position \(X:\.\. Y:\.\. Z:\.\.\) in the reply to "
                                          r"'M114' within .* 1 'ok' came without one; check the dialect setting"):
        GcodeController(port, dialect="marlin", envelope=ENVELOPE, timeout=0.3)


def test_an_ok_naming_an_earlier_line_is_not_this_lines():
    # ADVANCED_OK: G21 is line 2; "ok N1" is line 1's ok once more
    port = Port(position_answer(extra={"G21": b"ok N1 P15 B3\nok N2 P15 B3\n"}))
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE, timeout=0.5)
    assert ctrl.stray_oks == 1
    lines = bytes(port.written).decode().splitlines()
    assert [s.split("*")[0] for s in lines] == ["N0 M110 N0", "N1 M115", "N2 G21", "N3 G90", "N4 M114"]


def test_oks_that_arrived_before_a_line_was_sent_are_dropped():
    ctrl = GcodeController(Port(position_answer()), dialect="klipper", envelope=ENVELOPE, timeout=0.5)
    ctrl.transport._in += b"ok\nok\n"           # two surplus oks, after the last reply
    ctrl.transport.answer = position_answer(extra={"M115": b"FIRMWARE_NAME:Klipper\nok\n"})
    assert ctrl.send("M115") == ["FIRMWARE_NAME:Klipper"]
    assert ctrl.stray_oks == 2


@pytest.mark.parametrize("reported, tolerance, ok", [
    (b"X:10.235 Y:0.000 Z:5.000", 0.0, True),
    (b"X:10.24 Y:0.00 Z:5.00", 0.0, True),     # 10.235 shown with 2 decimals
    (b"X:10.23 Y:0.00 Z:5.00", 0.0, True),
    (b"X:10.25 Y:0.00 Z:5.00", 0.0, False),
    (b"X:10.240 Y:0.000 Z:5.000", 0.0, False),  # 3 decimals shown: 5 um off is too much
    (b"X:10.240 Y:0.000 Z:5.000", 0.01, True),
    (b"X:10.235 Y:0.000 Z:5.100", 0.0, False),
])
def test_the_position_after_a_stop_must_be_the_target_within_the_reports_resolution(reported, tolerance, ok):
    at = [b"X:0.00 Y:0.00 Z:0.00"]
    port = Port(lambda cmd, n: (at[0] + b"\nok\n") if cmd == "M114" else b"ok\n")
    ctrl = GcodeController(port, dialect="marlin", envelope=ENVELOPE, timeout=0.5, position_tolerance=tolerance)
    ctrl.move_to([10.235, 0.0, 5.0])
    at[0] = reported
    if ok:
        ctrl.wait_until_stopped()
    else:
        with pytest.raises(DeviceError, match="after the stop the firmware reports the machine at"):
            ctrl.wait_until_stopped()


def test_a_raw_line_leaves_the_target_to_the_firmware():
    at = [b"X:0.000 Y:0.000 Z:0.000"]
    port = Port(lambda cmd, n: (at[0] + b"\nok\n") if cmd == "M114" else b"ok\n")
    ctrl = GcodeController(port, dialect="klipper", envelope=ENVELOPE, timeout=0.5)
    ctrl.move_to([1, 2, 3])
    ctrl.send("G91")                              # the user's own line: anything may follow
    at[0] = b"X:7.000 Y:8.000 Z:9.000"
    ctrl.wait_until_stopped()                     # no target to compare: the firmware's position is taken
    with pytest.raises(ValueError, match="position_tolerance"):
        GcodeController(port, dialect="klipper", envelope=ENVELOPE, position_tolerance=-1, connect=False)


# -- a family of random schedules: surplus oks now or one reply later, noise bytes -------------------------

@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(["none", "extra", "next", "noise", "extra+noise"]),
                          st.tuples(st.integers(-50, 50), st.integers(-50, 50), st.integers(0, 60))),
                min_size=1, max_size=8),
       st.sampled_from(DIALECTS), st.booleans())
def test_random_schedules_of_surplus_oks_and_noise(schedule, dialect, advanced):
    """A scripted firmware that goes where it is sent, with surplus oks and noise in a random order.

    'next' is a late ok: it comes in front of the next command's reply. Each stop must report the
    target, and (ADVANCED_OK) each M115 must get its own reply.
    """
    state = {"at": [0.0, 0.0, 0.0], "pending": b"", "fault": "none"}

    def answer(cmd, n):
        ok = (f"ok N{n} P15 B3" if advanced and n is not None else "ok").encode()
        words = cmd.split()
        if words[0] == "G1":
            for w in words[1:]:
                if w[0] in "XYZ":
                    state["at"]["XYZ".index(w[0])] = float(w[1:])
        body = b""
        if cmd == "M114":
            body = ("X:{:.3f} Y:{:.3f} Z:{:.3f} E:0.000".format(*state["at"])).encode() + b"\n"
        elif cmd == "M115":
            body = b"FIRMWARE_NAME:scripted\n"
        fault = state["fault"]
        if "noise" in fault:                       # a line of noise, and noise glued in front of the ok
            ok = b"\x11\x9f~\x00" + ok
            body = b"\x00\xfe\n" + body
        reply, state["pending"] = state["pending"] + body + ok + b"\n", b""
        if "extra" in fault:
            reply += ok + b"\n"
        if fault == "next":
            state["pending"] = ok + b"\n"
        return reply

    port = Port(answer)
    ctrl = GcodeController(port, dialect=dialect, envelope=ENVELOPE, timeout=0.3,
                           line_numbers=True if advanced else None)
    for fault, target in schedule:
        state["fault"] = fault
        ctrl.move_to(target)
        ctrl.wait_until_stopped()
        np.testing.assert_allclose(state["at"], target)
        if advanced:                               # the ok's own fields ("N8 P15 B3") stay in the reply, as before
            assert [s for s in ctrl.send("M115") if not s.startswith("N")] == ["FIRMWARE_NAME:scripted"]
