"""Tests of pkmcal.drivers.emulated: the firmware interpreter, its faults, its streams, and whole
procedures run over the real G-code driver against the simulated machine."""

import select
import socket
import time

import cv2
import numpy as np
import pytest
import serial

from pkmcal.drivers import Rig, SimClock, SimIndicator, SimMachine
from pkmcal.drivers.emulated import EmulatedFirmware, FakeMoonraker, Faults
from pkmcal.drivers.controller import GcodeController, parse_position
from pkmcal.drivers.safety import Envelope
from pkmcal.workflow.procedures import XYScanSettings, ZScanSettings, run_xy_scan, run_z_scan
from pkmcal.session import Session
from pkmcal.sim import SimWorld
from pkmcal.drivers.sim import camera_for_world
from pkmcal.workspace import CircularGrid


def line(n, cmd):
    body = f"N{n} {cmd}"
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"{body}*{c}"


def run(fw, text):
    return fw.process(text).lines


# -- line numbers and checksums --------------------------------------------------------------

def test_marlin_checks_checksums_and_line_numbers():
    fw = EmulatedFirmware("marlin")
    assert run(fw, line(1, "G21")) == ["ok"]
    body, cs = line(2, "G90").split("*")
    bad = f"{body}*{int(cs) ^ 1}"
    assert run(fw, bad) == ["Error:checksum mismatch, Last Line: 1", "Resend: 2", "ok"]
    assert run(fw, line(3, "G90")) == ["Error:Line Number is not Last Line Number+1, Last Line: 1", "Resend: 2", "ok"]
    assert run(fw, "N2 G90") == ["Error:No Checksum with line number, Last Line: 1", "Resend: 2", "ok"]
    assert run(fw, "G90*12") == ["Error:No Line Number with checksum, Last Line: 1", "Resend: 2", "ok"]
    assert fw.commands == ["G21"]               # the rejected lines were not executed
    assert run(fw, line(2, "G90")) == ["ok"]
    assert run(fw, line(0, "M110 N0")) == ["ok"] and fw.last_n == 0
    assert run(fw, line(1, "M114")) == ["X:0.00 Y:0.00 Z:0.00 E:0.00 Count X:0 Y:0 Z:0", "ok"]
    assert run(fw, "M105") == ["ok T:25.0 /0.0 B:25.0 /0.0 @:0 B@:0"]   # unnumbered lines are accepted


def test_reprap_resend_is_rs_and_klipper_ignores_numbers():
    fw = EmulatedFirmware("reprap")
    assert run(fw, line(5, "G21")) == ["rs 1", "ok"]
    k = EmulatedFirmware("klipper")
    assert run(k, "N7 G28*0") == ["ok"] and k.commands == ["G28"] and k.homed


@pytest.mark.parametrize("dialect, expected", [
    ("marlin", "X:1.23 Y:-4.00 Z:5.50 E:0.00 Count X:0 Y:0 Z:0"),
    ("reprap", "X:1.234 Y:-4.000 Z:5.500 E:0.000 Count 0 0 0 Machine 1.234 -4.000 5.500 Bed comp 0.000"),
    ("klipper", "X:1.234 Y:-4.000 Z:5.500 E:0.000"),
])
def test_m114_in_each_dialect(dialect, expected):
    fw = EmulatedFirmware(dialect)
    run(fw, "G28")
    assert run(fw, "G1 X1.234 Y-4 Z5.5 F600") == ["ok"]
    reply = run(fw, "M114")
    assert reply == [expected, "ok"]
    np.testing.assert_allclose(parse_position(reply), [1.234, -4, 5.5], atol=0.005)


def test_relative_moves_and_g92():
    fw = EmulatedFirmware("klipper")
    run(fw, "G28")
    run(fw, "G1 X10 Y0 Z50")
    run(fw, "G91")
    run(fw, "G1 X5 Z-10")
    np.testing.assert_allclose(fw.position, [15, 0, 40])
    run(fw, "G90")
    run(fw, "G92 Z0")
    np.testing.assert_allclose(fw.position, [15, 0, 0])
    run(fw, "G1 Z5")                           # G-code z 5 is machine z 45
    np.testing.assert_allclose(fw.position - fw._offset, [15, 0, 45])


def test_moves_homing_and_settling_drive_the_world():
    world = SimWorld("paper_like")
    fw = EmulatedFirmware("marlin", world)
    t0, n0 = world.time, world.move_count
    assert run(fw, "G28") == ["ok"]
    np.testing.assert_allclose(fw.position, world.commanded)
    run(fw, "G1 X20 Y-10 Z5 F600")
    np.testing.assert_allclose(world.commanded, [20, -10, 5])
    t1 = world.time
    run(fw, "M400")
    assert world.time == pytest.approx(t1 + world.spec.motion.settle_time)
    assert world.move_count == n0 + 2 and t1 > t0
    reply = run(fw, "G1 X0 Y0 Z400")           # above the machine's z range: refused, nothing moves
    assert reply[0].startswith("Error:G1: target position not reachable") and reply[-1] == "ok"
    np.testing.assert_allclose(world.commanded, [20, -10, 5])
    k = EmulatedFirmware("klipper", SimWorld("paper_like"))
    run(k, "G28")
    assert run(k, "G1 X0 Y0 Z400") == ["!! Move out of range: 0.000 0.000 400.000 [0.000]", "ok"]


def test_homing_is_required_by_klipper_and_rrf_only():
    assert run(EmulatedFirmware("klipper"), "G1 Z10")[0] == "!! Must home axis first: 0.000 0.000 0.000 [0.000]"
    assert run(EmulatedFirmware("reprap"), "G1 Z10")[0] == "Error: G0/G1: insufficient axes homed"
    assert run(EmulatedFirmware("marlin"), "G1 Z10") == ["ok"]


def test_outputs_reach_the_world():
    world = SimWorld("paper_like")
    fw = EmulatedFirmware("marlin", world, outputs={"laser": 4, "leds": "M3"})
    run(fw, "M42 P4 S255")
    run(fw, "M3 S127.5")
    assert world.outputs == {"laser": 1.0, "leds": 0.5}
    run(fw, "M5")
    run(fw, "M42 P9 S51")
    assert world.outputs["leds"] == 0.0 and fw.outputs["pin 9"] == pytest.approx(0.2)
    assert run(fw, "M42 P4 S300")[0] == "Error:M42: S must be 0..255"

    rrf = EmulatedFirmware("reprap", outputs={"laser": "out3", "leds": {"port": 6}})
    assert run(rrf, "M42 P0 S1")[0] == "Error: M42: GPIO port 0 has not been configured (use M950)"
    run(rrf, 'M950 P0 C"out3"')
    run(rrf, "M42 P0 S0.5")
    run(rrf, "M42 P6 S1")                      # a port created by config.g
    assert rrf.outputs == {"laser": 0.5, "leds": 1.0}

    k = EmulatedFirmware("klipper", outputs={"laser": "laser_pin"})
    assert run(k, "SET_PIN PIN=laser_pin VALUE=0.25") == ["ok"] and k.outputs == {"laser": 0.25}
    assert run(k, "SET_PIN PIN=nope VALUE=1")[0] == "!! The value 'nope' is not valid for PIN"


def test_template_outputs_are_recognised():
    world = SimWorld("paper_like")
    fw = EmulatedFirmware("marlin", world, outputs={"laser": "M106 P1 S{pwm}", "leds": "M710 S{percent}"})
    assert run(fw, "M106 P1 S51") == ["ok"] and run(fw, "M710 S50") == ["ok"]
    assert world.outputs == {"laser": pytest.approx(0.2), "leds": 0.5}
    assert run(fw, "M106 P2 S51")[0] == 'echo:Unknown command: "M106 P2 S51"'   # another fan: not ours


@pytest.mark.parametrize("dialect, expected", [
    ("marlin", 'echo:Unknown command: "M999 S1"'),
    ("reprap", "Error: Unknown command: M999 S1"),
    ("klipper", '// Unknown command:"M999"'),
])
def test_unknown_commands(dialect, expected):
    assert run(EmulatedFirmware(dialect), "M999 S1") == [expected, "ok"]


def test_m115_names_the_firmware():
    assert "FIRMWARE_NAME:Marlin" in run(EmulatedFirmware("marlin"), "M115")[0]
    assert "FIRMWARE_NAME:Klipper" in run(EmulatedFirmware("klipper"), "M115")[0]


# -- faults ----------------------------------------------------------------------------------

def test_fault_injection_counts_down():
    fw = EmulatedFirmware("marlin", faults=Faults(drop_replies=1, noise_next=1))
    r = fw.process("G21")
    assert r.drop and r.lines[0] == "\x8f\xff#%\x01\x9e" and r.lines[1] == "ok"
    r = fw.process("G21")
    assert not r.drop and r.lines == ["ok"]
    fw.garble_next(1)
    garbled = fw.process("G21").lines
    assert garbled != ["ok"] and all(not s.isascii() for s in garbled)
    fw.busy(1.5)
    assert fw.process("G21").delay == pytest.approx(1.5)
    fw.disconnect(after=2)
    assert not fw.process("G21").close_after and fw.process("G21").close_after
    fw.fail_next("Heater switched off")
    assert run(fw, "G21") == ["Error:Heater switched off", "ok"]
    fw.request_resend(1)
    assert run(fw, line(1, "G21"))[1] == "Resend: 1"
    assert run(fw, line(1, "G21")) == ["ok"]


@pytest.mark.parametrize("dialect", ["marlin", "reprap", "klipper"])
def test_surplus_ok_noise_bytes_and_lost_line_faults(dialect):
    fw = EmulatedFirmware(dialect, require_homing=False)
    fw.duplicate_ok(1)
    assert fw.process("G21").lines == ["ok", "ok"]
    assert fw.process("M114").lines[-1:] == ["ok"] and len(fw.process("G21").lines) == 1
    fw.duplicate_ok(2, late=0.25)
    r = fw.process("M114")
    assert r.lines[-1] == "ok" and r.late == ["ok"] and r.late_delay == 0.25
    assert fw.process("G21").late == ["ok"] and fw.process("G21").late == []
    fw.noise_bytes_next(1)
    r = fw.process("M114").lines
    assert len(r) == 3 and r[1].endswith(run(EmulatedFirmware(dialect), "M114")[0]) and r[2].endswith("ok") and r[2] != "ok"
    assert all(0x20 <= ord(line[-1]) <= 0x7E or line is r[0] for line in r)
    assert not (0x20 <= ord(r[0][-1]) <= 0x7E)      # a line of noise alone ends in a noise byte
    assert all(len(line.encode("latin-1")) == len(line) for line in r)   # one byte a character
    fw.lose_next(1)
    assert fw.process("G1 X5 Y5 Z5").lines == ["ok"]
    np.testing.assert_allclose(fw.position, [0, 0, 0])            # acknowledged, not run
    assert "G1 X5 Y5 Z5" not in fw.commands
    fw.process("G1 X5 Y5 Z5")
    np.testing.assert_allclose(fw.position, [5, 5, 5])


def test_noise_bytes_are_seeded():
    a, b = EmulatedFirmware("marlin", seed=3), EmulatedFirmware("marlin", seed=3)
    a.noise_bytes_next(5)
    b.noise_bytes_next(5)
    assert [a.process("G21").lines for _ in range(5)] == [b.process("G21").lines for _ in range(5)]


def test_advanced_ok_names_the_line():
    fw = EmulatedFirmware("marlin", advanced_ok=True)
    assert run(fw, line(1, "G21")) == ["ok N1 P15 B3"]
    assert run(fw, line(2, "M114")) == ["X:0.00 Y:0.00 Z:0.00 E:0.00 Count X:0 Y:0 Z:0", "ok N2 P15 B3"]
    assert run(fw, "G90") == ["ok P15 B3"]                       # a line without a number
    fw.duplicate_ok(1)
    assert run(fw, line(3, "G21")) == ["ok N3 P15 B3", "ok N3 P15 B3"]


@pytest.mark.parametrize("dialect, first, after", [
    ("marlin", ["Error:Printer halted. kill() called!"], []),
    ("klipper", ["!! MCU 'mcu' shutdown: Timer too close", "// Klipper state: Shutdown"],
     ["// Klipper state: Shutdown", "!! MCU 'mcu' shutdown: Timer too close", "ok"]),
])
def test_halt(dialect, first, after):
    fw = EmulatedFirmware(dialect)
    fw.halt()
    assert run(fw, "G21") == first
    assert run(fw, "G21") == after and fw.halted


def test_m112_halts():
    fw = EmulatedFirmware("klipper")
    assert run(fw, "M112") == ["!! Shutdown due to M112 command", "// Klipper state: Shutdown"]
    assert fw.halted == "Shutdown due to M112 command"


def test_fake_moonraker_needs_klipper():
    with pytest.raises(ValueError, match="dialect 'klipper'"):
        FakeMoonraker(EmulatedFirmware("marlin"))


# -- byte streams ------------------------------------------------------------------------------

def read_until(port, marker, limit=5.0):
    out = b""
    end = time.monotonic() + limit
    while marker not in out:
        if time.monotonic() > end:
            pytest.fail(f"no {marker!r} from the firmware, got {out!r}")
        out += port.read(port.in_waiting or 1)
    return out


def test_pty_serves_exact_bytes_and_the_emergency_parser_acts_at_once():
    fw = EmulatedFirmware("marlin", busy_interval=0.05)
    try:
        port = serial.Serial(fw.serve_pty(), timeout=0.05)
        port.write((line(1, "M114") + "\n").encode())
        assert read_until(port, b"ok\n") == b"X:0.00 Y:0.00 Z:0.00 E:0.00 Count X:0 Y:0 Z:0\nok\n"
        fw.busy(10.0)
        port.write((line(2, "M400") + "\n").encode())
        assert read_until(port, b"processing\n").startswith(b"echo:busy: processing\n")
        port.write(b"M112\n")                   # while M400 is still being processed
        rest = read_until(port, b"kill() called!\n").decode().splitlines()
        assert rest[-1] == "Error:Printer halted. kill() called!"
        assert set(rest[:-1]) <= {"echo:busy: processing"}    # M400 itself is never acknowledged
        assert fw.halted and fw.received[-1] == b"M112"
        port.close()
    finally:
        fw.stop()


def test_socket_serves_and_disconnects():
    fw = EmulatedFirmware("klipper")
    try:
        port = fw.serve_socket()
        s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        s.sendall(b"M115\n")
        data = b""
        while b"ok\n" not in data:
            data += s.recv(4096)
        assert data.startswith(b"FIRMWARE_NAME:Klipper") and data.endswith(b"\nok\n")
        fw.disconnect()
        select.select([s], [], [], 2.0)
        assert s.recv(4096) == b""              # the firmware hung up
        s.close()
    finally:
        fw.stop()


# -- whole procedures over the real driver ---------------------------------------------------------

ENVELOPE = Envelope(130.0, -5.0, 300.0)


def gcode_rig(world, dialect, fw, via="pty"):
    if via == "pty":
        transport = serial.Serial(fw.serve_pty(), timeout=0.05)
    else:
        transport = serial.serial_for_url(f"socket://127.0.0.1:{fw.serve_socket()}", timeout=0.05)
    ctrl = GcodeController(transport, dialect=dialect, envelope=ENVELOPE, outputs={"laser": 4, "leds": 5}
                           if dialect == "marlin" else {"laser": "laser", "leds": "leds"}, timeout=2.0)
    return Rig(machine=ctrl, indicator=SimIndicator(world), camera=camera_for_world(world), clock=SimClock(world),
               workspace_radius=world.spec.workspace_radius, name=world.spec.name)


def sim_rig(world):
    return Rig(machine=SimMachine(world), indicator=SimIndicator(world), camera=camera_for_world(world),
               clock=SimClock(world), workspace_radius=world.spec.workspace_radius, name=world.spec.name)


@pytest.mark.parametrize("dialect, via", [("marlin", "pty"), ("klipper", "socket")])
def test_z_scan_over_gcode_gives_the_records_of_the_pure_simulation(tmp_path, dialect, via):
    grid = CircularGrid(60.0, 30.0)
    settings = ZScanSettings(datum_touches=2)
    ref = run_z_scan(sim_rig(SimWorld("paper_like")), tmp_path / "sim", grid, cycles=2, settings=settings,
                     progress=False).records()
    world = SimWorld("paper_like")
    fw = EmulatedFirmware(dialect, world, outputs={"laser": 4, "leds": 5} if dialect == "marlin"
                          else {"laser": "laser", "leds": "leds"})
    try:
        rig = gcode_rig(world, dialect, fw, via)
        got = run_z_scan(rig, tmp_path / "gcode", grid, cycles=2, settings=settings, progress=False).records()
        rig.close()
    finally:
        fw.stop()
    assert len(got) == len(ref) == 2 + 2 * grid.size
    cols = [c for c in ref.columns if c not in ("t_sim", "t_wall")]
    assert got[cols].equals(ref[cols])
    assert fw.commands.count("M400") == len(ref) + 1 and fw.commands.count("G28") == 1


def test_xy_scan_over_gcode_switches_the_lights_the_camera_sees(tmp_path):
    grid = CircularGrid(30.0, 30.0)
    ref_path, got_path = tmp_path / "sim", tmp_path / "gcode"
    run_xy_scan(sim_rig(SimWorld("paper_like")), ref_path, grid, cycles=1, settings=XYScanSettings(),
                progress=False)
    world = SimWorld("paper_like")
    fw = EmulatedFirmware("marlin", world, outputs={"laser": 4, "leds": 5})
    try:
        rig = gcode_rig(world, "marlin", fw)
        run_xy_scan(rig, got_path, grid, cycles=1, progress=False)
        rig.close()
    finally:
        fw.stop()
    ref, got = Session.load(ref_path).records(), Session.load(got_path).records()
    assert list(got["laser_png"]) == list(ref["laser_png"]) and len(got) == grid.size
    for name in list(ref["laser_png"]) + list(ref["led_png"]):
        a = cv2.imread(str(ref_path / name), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(got_path / name), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(a, b), name
    assert "M42 P4 S255" in fw.commands and "M42 P5 S255" in fw.commands
    assert world.outputs == {"laser": 0.0, "leds": 0.0}
