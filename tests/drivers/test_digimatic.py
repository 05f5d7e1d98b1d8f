"""Tests of pkmcal.drivers.digimatic: the Digimatic indicator driver and its emulated converter.

Protocol tests check the exact bytes on the wire; fault tests check that every
failure becomes an IndicatorError that says what happened and where.
"""

import time

import numpy as np
import pytest

from pkmcal.drivers import DeviceError, Indicator, IndicatorError, SimIndicator
from pkmcal.drivers.digimatic import DIGIMATIC_FAULTS, DigimaticIndicator, EmulatedDigimatic
from pkmcal.sim import SimWorld


class FakePort:
    """A scripted serial port: each complete request gets the next scripted reply (None: silence)."""

    def __init__(self, script, *, stale=b"", request=b"1\r"):
        self.script = list(script)
        self.inbuf = bytearray(stale)
        self.written = bytearray()
        self.request = request
        self.resets = 0
        self.closed = False
        self.port = "FAKE0"
        self._pending = bytearray()

    def reset_input_buffer(self):
        self.resets += 1
        self.inbuf.clear()

    def write(self, data):
        self.written += data
        self._pending += data
        while self.request in self._pending:
            i = self._pending.index(self.request)
            del self._pending[: i + len(self.request)]
            reply = self.script.pop(0) if self.script else None
            if reply:
                self.inbuf += reply
        return len(data)

    def read(self, n=1):
        if self.inbuf:
            out = bytes(self.inbuf[:n])
            del self.inbuf[:n]
            return out
        time.sleep(0.001)
        return b""

    def close(self):
        self.closed = True


def fake(script, **kw):
    kw.setdefault("timeout", 0.05)
    port = FakePort(script, stale=kw.pop("stale", b""), request=kw.get("request", b"1\r"))
    return DigimaticIndicator(port, **kw), port


# ------------------------------------------------------------------ parsing and protocol

def test_a_reading_is_parsed_and_the_request_is_exactly_1_cr():
    ind, port = fake([b"01A+00012.345\r", b"01A-00000.020\r\n"])
    assert isinstance(ind, Indicator)
    assert ind.read() == pytest.approx(12.345, abs=1e-12)
    assert ind.read() == pytest.approx(-0.020, abs=1e-12)
    assert bytes(port.written) == b"1\r1\r"
    assert port.resets == 2          # stale input flushed before every request


def test_stale_input_is_flushed_before_the_request():
    ind, port = fake([b"01A+00004.000\r"], stale=b"01A+00001.000\r01A+0000")
    assert ind.read() == pytest.approx(4.0)


def test_the_sign_setting_flips_the_reading():
    ind, _ = fake([b"01A+00003.210\r"], sign=-1)
    assert ind.read() == pytest.approx(-3.21)
    with pytest.raises(ValueError, match="'sign' must be \\+1 or -1"):
        fake([], sign=2)


def test_inch_replies_are_converted_or_refused():
    ind, _ = fake([b"01A+000.48600\r"], unit="inch")
    assert ind.read() == pytest.approx(0.486 * 25.4)
    ind, _ = fake([b"01A+000.48600\r"])           # an inch reply to an indicator set up for mm
    with pytest.raises(IndicatorError, match=r"5 decimals.*shows 3.*switched to inch.*unit = \"inch\""):
        ind.read()
    ind, _ = fake([b"01A+00012.345\r"], unit="inch")   # a mm reply to an inch setup
    with pytest.raises(IndicatorError, match="switched to mm"):
        ind.read()
    ind, _ = fake([b"01A+00012.3455\r"], check_decimals=False)
    assert ind.read() == pytest.approx(12.3455)


def test_a_custom_reply_pattern_with_named_groups():
    ind, port = fake([b"+12.50 mm\r"], request=b"?\r", reply_pattern=r"^(?P<value>[+-]\d+\.\d+) mm\r$",
                     resolution=0.01)
    assert ind.read() == pytest.approx(12.5)
    assert bytes(port.written) == b"?\r"
    ind, _ = fake([b"X-7.125\r"], reply_pattern=r"^X(?P<sign>[+-])(?P<value>\d+\.\d+)\r$")
    assert ind.read() == pytest.approx(-7.125)


@pytest.mark.parametrize("kw, words", [
    ({"reply_pattern": "01A(["}, "not a regular expression"),
    ({"reply_pattern": "01A"}, "must have named groups"),
    ({"unit": "um"}, "'unit' must be 'mm' or 'inch'"),
    ({"timeout": 0}, "'timeout' must be a positive number"),
    ({"retries": -1}, "'retries' must be a whole number"),
    ({"request": b""}, "'request' must be non-empty"),
])
def test_bad_settings_are_refused(kw, words):
    with pytest.raises(ValueError, match=words):
        DigimaticIndicator(FakePort([]), **kw)


# ------------------------------------------------------------------ error replies

def test_an_empty_line_is_no_data():
    ind, port = fake([b"\r"])
    with pytest.raises(IndicatorError, match=r"FAKE0: no data \(the converter answered an empty line b'\\r'\)"):
        ind.read()
    assert bytes(port.written) == b"1\r"     # not retried by the driver: the procedure retries


@pytest.mark.parametrize("reply", [b"91 1\r", b"91\r", b"E01\r"])
def test_an_error_code_is_reported_with_its_bytes(reply):
    ind, _ = fake([reply])
    with pytest.raises(IndicatorError) as info:
        ind.read()
    assert "answered with the error" in str(info.value) and repr(reply) in str(info.value)
    assert "FAKE0" in str(info.value)


def test_a_garbled_reply_is_retried_then_shown():
    ind, port = fake([b"01A+\xfe?012.345\r", b"01A+00012.345\r"], retries=1)
    assert ind.read() == pytest.approx(12.345)
    assert bytes(port.written) == b"1\r1\r"
    ind, port = fake([b"01A+\xfe?012.345\r"] * 3, retries=2)
    with pytest.raises(IndicatorError) as info:
        ind.read()
    msg = str(info.value)
    assert "3 request(s) without a usable reply" in msg
    assert "b'01A+\\xfe?012.345\\r' does not match the reply pattern" in msg
    assert bytes(port.written) == b"1\r" * 3


def test_a_timeout_is_retried_then_names_the_port_and_the_timeout():
    ind, port = fake([None, b"01A+00001.500\r"], retries=2)
    assert ind.read() == pytest.approx(1.5)
    assert bytes(port.written) == b"1\r1\r"
    ind, port = fake([None, None, None], retries=2, timeout=0.03)
    with pytest.raises(IndicatorError) as info:
        ind.read()
    msg = str(info.value)
    assert "FAKE0" in msg and "no reply within the 0.03 s timeout to 3 request(s)" in msg
    assert "9600 baud 8N1" in msg
    assert bytes(port.written) == b"1\r" * 3


def test_a_reply_without_line_end_is_shown():
    ind, _ = fake([b"01A+0001"], retries=0)
    with pytest.raises(IndicatorError, match=r"received b'01A\+0001' without the line end"):
        ind.read()


def test_close_closes_the_port_and_reading_after_close_fails():
    ind, port = fake([b"01A+00001.000\r"])
    ind.close()
    ind.close()
    assert port.closed
    with pytest.raises(IndicatorError, match="the port is closed"):
        ind.read()


# ------------------------------------------------------------------ the emulated converter over pty and socket

@pytest.fixture
def world():
    w = SimWorld("paper_like")
    w.move([0.0, 0.0, 0.0])
    return w


def urls(emulator):
    return {"pty": emulator.serve_pty(), "socket": f"socket://127.0.0.1:{emulator.serve_socket()}"}


@pytest.mark.parametrize("how", ["pty", "socket"])
def test_emulator_reads_like_the_sim_indicator(how):
    """Same world, same noise stream: the real driver over the emulator reads what SimIndicator reads."""
    w_sim, w_emu = SimWorld("paper_like"), SimWorld("paper_like")
    sim = SimIndicator(w_sim)
    with EmulatedDigimatic(w_emu) as emu:
        url = urls(emu)[how]
        ind = DigimaticIndicator.open(url, timeout=2.0)
        read = []
        try:
            for target in ([0.0, 0.0, 0.0], [60.0, -40.0, 0.0], [-100.0, 20.0, 0.5]):
                for w in (w_sim, w_emu):
                    w.move(target)
                values = [ind.read() for _ in range(3)]
                expected = [sim.read() for _ in range(3)]
                np.testing.assert_allclose(values, expected, atol=1e-9)
                read += values
                assert all(0 < v < 12.7 for v in values)
            assert w_emu.time == pytest.approx(w_sim.time)    # each reading takes the indicator's read time
        finally:
            ind.close()
        assert bytes(emu.received) == b"1\r" * 9
        assert emu.sent == [f"01A+{v:09.3f}\r".encode() for v in read]
        assert all(len(s) == 14 for s in emu.sent)


def test_emulator_reply_bytes_for_a_value_function():
    with EmulatedDigimatic(lambda: -1.25) as emu:
        ind = DigimaticIndicator.open(emu.serve_pty(), timeout=2.0)
        assert ind.read() == pytest.approx(-1.25)
        ind.close()
    assert emu.sent == [b"01A-00001.250\r"]


def test_open_uses_9600_8n1():
    import serial

    with EmulatedDigimatic(value=2.0) as emu:
        ind = DigimaticIndicator.open(emu.serve_pty())
        t = ind.transport
        assert (t.baudrate, t.bytesize, t.parity, t.stopbits) == (9600, 8, serial.PARITY_NONE, 1)
        assert ind.describe()["port"] == ind.port and ind.describe()["driver"] == "digimatic"
        ind.close()


def test_open_of_a_missing_port_names_it():
    with pytest.raises(DeviceError, match=r"cannot open '/dev/does-not-exist-77'.*list_serial_ports"):
        DigimaticIndicator.open("/dev/does-not-exist-77")


@pytest.mark.parametrize("how", ["pty", "socket"])
@pytest.mark.parametrize("fault, words", [("empty", "no data"), ("error", "answered with the error b'91 1\\\\r'"),
                                          ("inch", "switched to inch")])
def test_emulator_faults_become_clear_errors_and_the_next_reading_works(how, fault, words):
    with EmulatedDigimatic(value=3.5, faults={1: fault}) as emu:
        ind = DigimaticIndicator.open(urls(emu)[how], timeout=2.0)
        assert ind.read() == pytest.approx(3.5)
        with pytest.raises(IndicatorError, match=words):
            ind.read()
        assert ind.read() == pytest.approx(3.5)
        ind.close()


@pytest.mark.parametrize("fault", ["silent", "garbled", "partial"])
def test_emulator_transient_faults_are_retried_by_the_driver(fault):
    with EmulatedDigimatic(value=3.5) as emu:
        ind = DigimaticIndicator.open(emu.serve_pty(), timeout=0.2, retries=1)
        emu.inject(fault)
        assert ind.read() == pytest.approx(3.5)
        assert emu.requests == 2
        emu.inject(fault, count=2)
        with pytest.raises(IndicatorError, match="no reply within|does not match"):
            ind.read()
        ind.close()


def test_socket_disconnect_is_an_error_then_the_driver_reconnects():
    with EmulatedDigimatic(value=7.0) as emu:
        ind = DigimaticIndicator.open(f"socket://127.0.0.1:{emu.serve_socket()}", timeout=2.0)
        assert ind.read() == pytest.approx(7.0)
        emu.inject("disconnect")
        with pytest.raises(IndicatorError, match="connection was lost"):
            ind.read()
        assert ind.read() == pytest.approx(7.0)        # opened again
        assert emu.connections == 2
        ind.close()


def test_pty_disconnect_is_an_error_and_stays_one():
    """A pty that goes away is an unplugged adapter: the port does not come back."""
    with EmulatedDigimatic(value=7.0) as emu:
        path = emu.serve_pty()
        ind = DigimaticIndicator.open(path, timeout=1.0)
        assert ind.read() == pytest.approx(7.0)
        emu.inject("disconnect")
        with pytest.raises(IndicatorError, match=f"on {path}: the connection was lost"):
            ind.read()
        with pytest.raises(IndicatorError, match="opening the port again failed"):
            ind.read()
        ind.close()


def test_a_transport_given_directly_is_not_reopened():
    import serial

    with EmulatedDigimatic(value=1.0, faults=["disconnect"]) as emu:
        port = serial.serial_for_url(f"socket://127.0.0.1:{emu.serve_socket()}", timeout=0.2)
        ind = DigimaticIndicator(port, timeout=1.0)
        with pytest.raises(IndicatorError, match="connection was lost"):
            ind.read()
        with pytest.raises(IndicatorError, match="connection was lost"):
            ind.read()
        ind.close()


def test_emulator_fault_plans():
    emu = EmulatedDigimatic(value=1.0, faults=[None, "empty", None, "error"])
    assert [emu._next_fault() for _ in range(5)] == [None, "empty", None, "error", None]
    emu.inject("garbled", count=2)
    emu.clear_faults()
    assert emu._next_fault() is None
    with pytest.raises(ValueError, match="unknown fault 'smoke'.*silent"):
        EmulatedDigimatic(faults={0: "smoke"})
    with pytest.raises(ValueError, match="unknown fault"):
        emu.inject("smoke")
    assert set(DIGIMATIC_FAULTS) >= {"silent", "empty", "garbled", "error", "disconnect"}
    assert emu.answer("garbled") != emu.answer(None) and emu.answer("empty") == b"\r"
    assert emu.answer("silent") is None and emu.answer("error") == b"91 1\r"


def test_garbage_before_a_request_is_ignored_by_the_emulator():
    with EmulatedDigimatic(value=2.5) as emu:
        import serial

        port = serial.serial_for_url(emu.serve_pty(), timeout=1.0)
        port.write(b"xx\r1\r")
        assert port.read_until(b"\r") == b"01A+00002.500\r"
        port.close()
    assert emu.requests == 1 and bytes(emu.received) == b"xx\r1\r"


@pytest.mark.parametrize("where", ["write", "flush", "reset_input_buffer", "read"])
def test_a_port_that_goes_away_is_a_lost_connection(where):
    """An unplugged adapter fails in write, tcdrain (flush), tcflush or read; termios.error is no OSError."""
    import termios

    import serial

    class GonePort(FakePort):
        def fail(self, *a):
            raise {"write": OSError(5, "Input/output error"), "flush": termios.error(5, "Input/output error"),
                   "reset_input_buffer": termios.error(5, "Input/output error"),
                   "read": serial.SerialException("device reports readiness to read but returned no data")}[where]

    port = GonePort([b"01A+00001.000\r"])
    setattr(port, where, port.fail)
    ind = DigimaticIndicator(port, timeout=0.05)
    with pytest.raises(IndicatorError, match="FAKE0: the connection was lost"):
        ind.read()
    with pytest.raises(IndicatorError, match="the connection was lost"):   # not opened from a port name: stays lost
        ind.read()
