"""Whole sessions over the real drivers and emulated devices, with faults on the wire.

The rig is opened from a rig file, as on the real machine; only the ports are
overridden: GcodeController talks to an EmulatedFirmware (Marlin dialect) and
DigimaticIndicator to an EmulatedDigimatic, both over pseudo-terminals (or
sockets), both in front of one SimWorld. Each fault either is absorbed
(retried within limits) and the scan completes, or stops the scan with a
clear error; then the session on disk is a clean prefix of the plan, and
``resume=True`` with the fault cleared completes it. The final records are
those of an uninterrupted session: the same stops in the same order, no
duplicates, no gaps, and readings that agree to the machine's noise.
"""

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from pkmcal.drivers import DeviceError, EmulatedDigimatic, IndicatorError, open_rig
from pkmcal.drivers.emulated import EmulatedFirmware
from pkmcal.drivers.controller import FirmwareError
from pkmcal.workflow.procedures import ZScanSettings, run_xy_scan, run_z_scan, xy_plan, z_plan
from pkmcal.session import Session
from pkmcal.sim import SimWorld
from pkmcal.drivers.sim import camera_for_world
from pkmcal.workspace import PAPER_RADIUS, CircularGrid

ROOT = Path(__file__).resolve().parents[2]
GRID = CircularGrid(PAPER_RADIUS, 40.0)          # 37 points
CYCLES = 2
SETTINGS = ZScanSettings(datum_touches=3, read_retries=2)
XY_GRID = CircularGrid(40.0, 20.0)                # 9 points
OUTPUTS = {"laser": 4, "leds": 5}
KEY = ["phase", "cycle", "seq"]
SAME = ["phase", "cycle", "direction", "seq", "point", "x", "y", "z"]

RIG_FILE = """
[rig]
name = "emulated-delta"
backend = "real"

[machine]
driver = "marlin"
port = "/dev/ttyACM0"        # overridden by the emulator's stream
boot_wait = 0.0
timeout = 0.5
move_timeout = 1.0
max_resends = 3

[machine.outputs]
laser = 4
leds = 5

[envelope]
radius = 135.0
z_min = -5.0
z_max = 250.0

[indicator]
driver = "digimatic"
port = "/dev/ttyUSB0"        # overridden by the emulator's stream
timeout = 0.2
retries = 1
"""


class Bench:
    """One simulated machine behind an emulated Marlin board and an emulated Digimatic converter."""

    def __init__(self, folder: Path, *, how: str = "pty", seed: int | None = None):
        self.world = SimWorld("paper_like")
        if seed is not None:
            self.world.rng = np.random.default_rng(seed)
        self.fw = EmulatedFirmware("marlin", self.world, outputs=OUTPUTS)
        self.ind = EmulatedDigimatic(self.world)
        self.camera = camera_for_world(self.world)
        self.how = how
        self.rig_file = folder / "rig.toml"
        self.rig_file.write_text(RIG_FILE)
        self.rigs = []

    def _url(self, emulator) -> str:
        if self.how == "pty":
            return emulator.serve_pty()
        return f"socket://127.0.0.1:{emulator.serve_socket()}"

    def open(self, *, camera: bool = False):
        transports = {"machine": self._url(self.fw), "indicator": self._url(self.ind)}
        if camera:
            transports["camera"] = self.camera
        rig = open_rig(self.rig_file, transports=transports)
        self.rigs.append(rig)
        return rig

    def reset_firmware(self):
        """A power cycle of the controller board: a new firmware on the same machine."""
        self.fw.stop()
        self.fw = EmulatedFirmware("marlin", self.world, outputs=OUTPUTS)

    def stop(self):
        for rig in self.rigs:
            try:
                rig.close()
            except Exception:
                pass
        self.fw.stop()
        self.ind.stop()


@pytest.fixture
def bench(tmp_path):
    benches = []

    def make(**kw):
        b = Bench(tmp_path, **kw)
        benches.append(b)
        return b

    yield make
    for b in benches:
        b.stop()


def planned(grid=GRID, cycles=CYCLES):
    return [(p, c, s) for p, c, _, s, _ in z_plan(grid, cycles, "blocks", SETTINGS.datum_touches)]


def keys(df):
    return list(zip(df["phase"], df["cycle"], df["seq"]))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted z session over the emulated devices."""
    folder = tmp_path_factory.mktemp("reference")
    b = Bench(folder)
    try:
        rig = b.open()
        run_z_scan(rig, folder / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False)
    finally:
        b.stop()
    df = Session.load(folder / "z").records()
    assert keys(df) == planned()
    return df


def at_reading(rig, k, action):
    """Fire ``action`` (a fault injected into an emulator) just before the k-th reading (1-based)."""
    real = rig.indicator.read
    count = {"n": 0}

    def read():
        count["n"] += 1
        if count["n"] == k:
            action()
        return real()

    rig.indicator.read = read
    return count


def check_prefix(path, n_min=1):
    """The session on disk: a clean prefix of the plan, not finished, nothing torn."""
    s = Session.load(path)
    df = s.records()
    assert keys(df) == planned()[:len(df)]
    assert len(df) >= n_min
    assert s.metadata["finished"] is None
    assert (Path(path) / "records.csv").read_bytes().endswith(b"\n")
    return len(df)


def check_complete(path, reference):
    s = Session.load(path)
    df = s.records()
    k = keys(df)
    assert not [x for x, v in Counter(k).items() if v > 1], "duplicates"
    assert k == planned(), "gaps or another order"
    assert s.metadata["finished"] is not None
    assert df[SAME].equals(reference[SAME])
    # the same stops read the same z error, to the machine's repeatability and the indicator's noise
    diff = np.abs(df["reading"].to_numpy() - reference["reading"].to_numpy())
    assert diff.max() < 0.03, diff.max()
    return s


# ---------------------------------------------------------------- faults the drivers absorb

@pytest.mark.parametrize("fault", [
    "firmware-noise-line", "firmware-resend", "firmware-busy", "indicator-empty-once",
    "indicator-silent-once", "indicator-garbled-once", "indicator-empty-twice",
])
def test_transient_faults_are_retried_and_the_scan_completes(bench, tmp_path, reference, fault):
    b = bench()
    rig = b.open()
    action = {
        "firmware-noise-line": lambda: b.fw.noise_next(3),
        "firmware-resend": lambda: b.fw.request_resend(2),
        "firmware-busy": lambda: b.fw.busy(0.3),
        "indicator-empty-once": lambda: b.ind.inject("empty"),
        "indicator-silent-once": lambda: b.ind.inject("silent"),
        "indicator-garbled-once": lambda: b.ind.inject("garbled"),
        "indicator-empty-twice": lambda: b.ind.inject("empty", count=2),   # read_retries = 2
    }[fault]
    k = 70 if fault == "firmware-busy" else 20     # late, so the controller's log still holds the busy lines
    fired = at_reading(rig, k, action)
    run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False)
    assert fired["n"] >= k
    s = check_complete(tmp_path / "z", reference)
    assert "resumed" not in s.metadata["info"]
    # the fault did happen on the wire
    readings = len(planned())
    evidence = {
        "firmware-noise-line": lambda: rig.machine.garbled_lines == 3,
        "firmware-resend": lambda: len(b.fw.received) - len(b.fw.commands) == 2,   # two lines sent twice
        "firmware-busy": lambda: any("busy" in line for _, line in rig.machine.log),
        "indicator-empty-once": lambda: b.ind.sent.count(b"\r") == 1 and b.ind.requests == readings + 1,
        "indicator-silent-once": lambda: b.ind.requests == readings + 1 and len(b.ind.sent) == readings,
        "indicator-garbled-once": lambda: sum(b"\xfe" in r for r in b.ind.sent) == 1,
        "indicator-empty-twice": lambda: b.ind.sent.count(b"\r") == 2 and b.ind.requests == readings + 2,
    }[fault]
    assert evidence()
    if fault.startswith("firmware"):
        assert all(line.startswith(b"N") for line in b.fw.received)      # line numbers and checksums in use


def test_indicator_socket_disconnect_is_absorbed_by_a_reconnect(bench, tmp_path, reference):
    b = bench(how="socket")
    rig = b.open()
    at_reading(rig, 15, lambda: b.ind.inject("disconnect"))
    run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False)
    check_complete(tmp_path / "z", reference)
    assert b.ind.connections == 2


# ---------------------------------------------------------------- faults that stop the scan; resume completes it

FATAL = {
    # fault: (inject(bench), exception, words in the message, clear(bench))
    "firmware-no-reply": (lambda b: b.fw.drop_replies(1), DeviceError, r"no reply to 'G1 X.*within", None),
    "firmware-garbled-ok": (lambda b: b.fw.garble_next(1), DeviceError, r"garbled", None),
    "firmware-too-many-resends": (lambda b: b.fw.request_resend(10), DeviceError, r"resend .* times \(max_resends 3\)",
                                  None),
    "firmware-disconnect": (lambda b: b.fw.disconnect(), DeviceError, r"lost the connection", None),
    "firmware-error": (lambda b: b.fw.fail_next("Error:Probing failed"), FirmwareError, r"Error:Probing failed", None),
    "firmware-halt": (lambda b: b.fw.halt(), FirmwareError, r"halted", lambda b: b.reset_firmware()),
    "indicator-no-data": (lambda b: b.ind.inject("empty", count=3), IndicatorError,
                          r"no data .* at grid point \d+ \(.*\), 3 attempts", None),
    "indicator-error-code": (lambda b: b.ind.inject("error", count=3), IndicatorError,
                             r"answered with the error b'91 1\\r'.*at grid point", None),
    "indicator-unplugged": (lambda b: b.ind.inject("disconnect"), IndicatorError,
                            r"connection was lost.*at grid point", None),
}


@pytest.mark.parametrize("fault", list(FATAL))
def test_a_fatal_fault_stops_the_scan_and_resume_completes_it(bench, tmp_path, reference, fault):
    inject, exc_type, words, clear = FATAL[fault]
    b = bench()
    rig = b.open()
    at_reading(rig, 25, lambda: inject(b))
    with pytest.raises(exc_type, match=words):
        run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False)
    n = check_prefix(tmp_path / "z", n_min=24)
    assert n <= 25
    rig.close()
    # the operator fixes the cause (plugs the cable back in, resets the board) and opens the rig again
    b.fw.faults.drop_replies = b.fw.faults.garble_next = b.fw.faults.resend_next = 0
    b.ind.clear_faults()
    if clear is not None:
        clear(b)
    run_z_scan(b.open(), tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False, resume=True)
    s = check_complete(tmp_path / "z", reference)
    assert len(s.metadata["info"]["resumed"]) == 1


def test_resume_with_the_fault_still_there_adds_nothing_wrong(bench, tmp_path, reference):
    """A dead indicator: every attempt stops at once, the session stays a clean prefix."""
    b = bench()
    rig = b.open()
    at_reading(rig, 10, lambda: b.ind.inject("empty", count=100))
    with pytest.raises(IndicatorError):
        run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False)
    n = check_prefix(tmp_path / "z")
    with pytest.raises(IndicatorError, match="no data"):
        run_z_scan(b.open(), tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False, resume=True)
    assert check_prefix(tmp_path / "z") == n
    b.ind.clear_faults()
    run_z_scan(b.open(), tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False, resume=True)
    check_complete(tmp_path / "z", reference)


def test_a_socket_firmware_disconnect_mid_session(bench, tmp_path, reference):
    b = bench(how="socket")
    rig = b.open()
    b.fw.disconnect(after=90)     # commands, not readings: somewhere in the first cycle
    with pytest.raises(DeviceError, match="lost the connection|no reply"):
        run_z_scan(rig, tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False)
    check_prefix(tmp_path / "z")
    run_z_scan(b.open(), tmp_path / "z", GRID, cycles=CYCLES, settings=SETTINGS, progress=False, resume=True)
    check_complete(tmp_path / "z", reference)


# ---------------------------------------------------------------- the x-y scan: a camera without a frame

def test_xy_scan_camera_no_frame_stops_and_resume_completes(bench, tmp_path):
    ref_bench = bench()
    run_xy_scan(ref_bench.open(camera=True), tmp_path / "ref", XY_GRID, cycles=1, progress=False)
    ref = Session.load(tmp_path / "ref").records()

    b = bench()
    rig = b.open(camera=True)
    plan = xy_plan(XY_GRID, 1, "blocks")
    grabs = {"n": 0}
    real = b.camera.grab

    def grab():       # the camera drops out at the 4th stop's LED image
        grabs["n"] += 1
        if grabs["n"] == 8:
            b.camera.fail_next = 1
        return real()

    b.camera.grab = grab
    with pytest.raises(DeviceError, match=r"no frame.*LED image at grid point \d+"):
        run_xy_scan(rig, tmp_path / "xy", XY_GRID, cycles=1, progress=False)
    s = Session.load(tmp_path / "xy")
    df = s.records()
    assert s.metadata["finished"] is None
    assert list(zip(df["cycle"], df["seq"])) == [(c, k) for _, c, _, k, _ in plan][:len(df)] and len(df) == 3
    for name in list(df["laser_png"]) + list(df["led_png"]):
        assert (tmp_path / "xy" / name).stat().st_size > 0
    b.camera.grab = real
    run_xy_scan(b.open(camera=True), tmp_path / "xy", XY_GRID, cycles=1, progress=False, resume=True)
    df = Session.load(tmp_path / "xy").records()
    cols = ["phase", "cycle", "direction", "seq", "point", "x", "y", "z", "laser_png", "led_png"]
    assert df[cols].equals(ref[cols])
    assert Session.load(tmp_path / "xy").metadata["finished"] is not None


# ---------------------------------------------------------------- SIGKILL part-way, resume in a new process

CHILD = textwrap.dedent("""
    import sys
    from pathlib import Path
    from pkmcal.drivers import EmulatedDigimatic, open_rig
    from pkmcal.drivers.emulated import EmulatedFirmware
    from pkmcal.workflow.procedures import ZScanSettings, run_z_scan
    from pkmcal.sim import SimWorld
    from pkmcal.workspace import PAPER_RADIUS, CircularGrid

    rig_file, session, resume, time_scale = sys.argv[1], sys.argv[2], sys.argv[3] == "1", float(sys.argv[4])
    world = SimWorld("paper_like")
    fw = EmulatedFirmware("marlin", world, outputs={"laser": 4, "leds": 5}, time_scale=time_scale)
    ind = EmulatedDigimatic(world)
    rig = open_rig(rig_file, transports={"machine": fw.serve_pty(), "indicator": ind.serve_pty()})
    print("started", flush=True)
    run_z_scan(rig, session, CircularGrid(PAPER_RADIUS, 40.0), cycles=2,
               settings=ZScanSettings(datum_touches=3, read_retries=2), resume=resume, progress=False)
    rig.close()
    fw.stop()
    ind.stop()
    print("done", flush=True)
""")


def _child(rig_file, session, *, resume, time_scale):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-c", CHILD, str(rig_file), str(session), "1" if resume else "0",
                             str(time_scale)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_sigkill_mid_scan_over_emulated_devices_then_resume_in_a_new_process(tmp_path, reference):
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(RIG_FILE.replace("move_timeout = 1.0", "move_timeout = 10.0"))
    session = tmp_path / "z"
    # slow motion (M400 waits a hundredth of the simulated motion time), so the kill lands mid-scan
    proc = _child(rig_file, session, resume=False, time_scale=0.01)
    try:
        assert proc.stdout.readline() == "started\n", proc.stderr.read()
        deadline = time.monotonic() + 60
        count = 0
        while time.monotonic() < deadline:
            if (session / "records.csv").exists():
                count = Session.load(session).count
                if count >= 20:
                    break
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)    # no cleanup handlers, no finally blocks
    finally:
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, err
    n = check_prefix(session, n_min=20)
    assert n < len(planned()), "the scan finished before the kill"
    assert (session / "session.lock").exists()          # a stale lock: the new process takes it over

    proc = _child(rig_file, session, resume=True, time_scale=0.0)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert out.splitlines() == ["started", "done"]
    s = check_complete(session, reference)
    assert len(s.metadata["info"]["resumed"]) == 1
    assert s.metadata["info"]["rig"]["rig_file"] == "rig.toml"
