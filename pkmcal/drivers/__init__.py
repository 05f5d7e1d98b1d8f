"""Devices behind Protocols (base), their simulated twins (sim)."""

from .base import (Camera, Clock, CompensatedMachine, DeviceError, Indicator, IndicatorError, Machine, Rig,
                   WallClock)
from .sim import SimClock, SimIndicator, SimMachine, open_sim_rig


def open_rig(spec="sim", *, seed=None) -> Rig:
    """Build a Rig: ``"sim"`` (the ``paper_like`` simulated machine), a preset
    name, a machine TOML file, or a MachineSpec, all simulated."""
    return open_sim_rig("paper_like" if spec == "sim" else spec, seed=seed)


__all__ = ["Machine", "Indicator", "Camera", "Clock", "Rig", "DeviceError", "IndicatorError", "WallClock",
           "CompensatedMachine", "SimMachine", "SimIndicator", "SimClock", "open_sim_rig", "open_rig"]
