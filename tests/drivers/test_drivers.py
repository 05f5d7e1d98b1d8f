"""Tests of pkmcal.drivers: the device Protocols, CompensatedMachine and the simulated rig."""

import numpy as np
import pytest

from pkmcal.drivers import (Clock, CompensatedMachine, Indicator, Machine, Rig, SimClock, SimIndicator,
                            SimMachine, WallClock, open_rig)
from pkmcal.sim import SimWorld


class RecordingMachine:
    """A fake Machine that records every call."""

    def __init__(self):
        self.calls = []
        self._pos = np.zeros(3)

    def home(self):
        self.calls.append(("home",))

    def move_to(self, commanded, *, speed=None):
        self.calls.append(("move_to", np.array(commanded, dtype=float), speed))
        self._pos = np.array(commanded, dtype=float)

    def wait_until_stopped(self):
        self.calls.append(("wait",))

    def set_output(self, name, value):
        self.calls.append(("set_output", name, value))

    @property
    def position(self):
        return self._pos.copy()


class ShiftCompensation:
    """A fake compensation: command = target + (0.1, -0.2, 0.3) + 0.01 * x in z."""

    name = "shift"

    def __init__(self):
        self.seen = []

    def command_from_physical(self, targets, *, extrapolate=False):
        t = np.atleast_2d(np.asarray(targets, dtype=float))
        self.seen.append((t.copy(), extrapolate))
        out = t + np.array([0.1, -0.2, 0.3])
        out[:, 2] += 0.01 * t[:, 0]
        return out


def test_sim_devices_satisfy_the_protocols():
    world = SimWorld("paper_like")
    assert isinstance(SimMachine(world), Machine)
    assert isinstance(SimIndicator(world), Indicator)
    assert isinstance(SimClock(world), Clock)
    assert isinstance(WallClock(), Clock)


def test_protocols_reject_incomplete_devices():
    class NoRead:
        travel = 12.7
        resolution = 0.001

    class NoMove:
        def home(self):
            pass

    assert not isinstance(NoRead(), Indicator)
    assert not isinstance(NoMove(), Machine)
    assert not isinstance(object(), Clock)


def test_fakes_satisfy_the_protocol():
    assert isinstance(RecordingMachine(), Machine)
    assert isinstance(CompensatedMachine(RecordingMachine(), ShiftCompensation()), Machine)


def test_compensated_machine_sends_the_compensated_command():
    inner, comp = RecordingMachine(), ShiftCompensation()
    m = CompensatedMachine(inner, comp)
    target = np.array([10.0, 20.0, 1.0])
    m.move_to(target, speed=7.0)
    kind, sent, speed = inner.calls[-1]
    assert kind == "move_to" and speed == 7.0
    np.testing.assert_allclose(sent, comp.command_from_physical(target)[0], atol=1e-12)
    np.testing.assert_allclose(sent, [10.1, 19.8, 1.4], atol=1e-12)
    # the wrapper reports the physical target, the inner machine the command
    np.testing.assert_array_equal(m.position, target)
    np.testing.assert_allclose(inner.position, [10.1, 19.8, 1.4], atol=1e-12)
    assert comp.seen[0][1] is False  # no extrapolation unless asked
    m.move_to([0.0, 0.0, 0.0])
    assert inner.calls[-1][2] is None


def test_compensated_machine_forwards_extrapolate_and_other_calls():
    inner, comp = RecordingMachine(), ShiftCompensation()
    m = CompensatedMachine(inner, comp, extrapolate=True)
    np.testing.assert_array_equal(m.position, inner.position)  # before any move: the inner's
    m.home()
    m.wait_until_stopped()
    m.set_output("laser", 0.5)
    m.move_to([1.0, 2.0, 3.0])
    assert [c[0] for c in inner.calls] == ["home", "wait", "set_output", "move_to"]
    assert inner.calls[2] == ("set_output", "laser", 0.5)
    assert comp.seen[-1][1] is True


def test_open_rig_sim_builds_paper_like():
    rig = open_rig("sim")
    assert isinstance(rig, Rig)
    assert rig.name == "paper_like"
    assert rig.info["backend"] == "sim" and rig.info["machine"] == "paper_like"
    assert isinstance(rig.machine, SimMachine) and isinstance(rig.machine, Machine)
    assert isinstance(rig.indicator, SimIndicator) and isinstance(rig.indicator, Indicator)
    assert isinstance(rig.clock, SimClock)
    assert rig.indicator.travel == 12.7 and rig.indicator.resolution == 0.001
    rig.close()


def test_open_rig_seed_and_clock():
    rig = open_rig("sim", seed=42)
    assert rig.info["seed"] == 42
    t = rig.clock.now()
    rig.machine.move_to([0.0, 0.0, 50.0])
    assert rig.clock.now() > t
    np.testing.assert_array_equal(rig.machine.position, [0.0, 0.0, 50.0])


def test_sim_outputs_validate_values():
    rig = open_rig("sim")
    rig.machine.set_output("laser", 1.0)
    with pytest.raises(ValueError, match="laser"):
        rig.machine.set_output("laser", 2.0)


def test_rig_close_calls_device_close():
    closed = []

    class ClosingIndicator:
        travel, resolution = 12.7, 0.001

        def read(self):
            return 1.0

        def close(self):
            closed.append("indicator")

    Rig(machine=RecordingMachine(), indicator=ClosingIndicator()).close()
    assert closed == ["indicator"]
