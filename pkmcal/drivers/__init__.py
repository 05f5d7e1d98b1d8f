"""Devices behind Protocols (base), their simulated twins (sim), the real drivers, and rig files.

``open_rig`` is the one entry point the notebooks use::

    rig = open_rig("sim")                          # the simulated paper_like machine
    rig = open_rig("examples/rigs/marlin_delta.toml")  # the devices a rig file names
"""

from __future__ import annotations

from pathlib import Path

from pkmcal.drivers.base import (Camera, Clock, CompensatedMachine, DeviceError, Indicator, IndicatorError, Machine, Rig,
                                 WallClock)
from pkmcal.drivers.camera import OpenCVCamera, Picamera2Camera, list_cameras, list_serial_ports
from pkmcal.drivers.digimatic import DigimaticIndicator, EmulatedDigimatic
from pkmcal.drivers.emulated import EmulatedFirmware, FakeMoonraker
from pkmcal.drivers.controller import FirmwareError, GcodeController
from pkmcal.drivers.moonraker import MoonrakerController
from pkmcal.drivers.rig import HardwareRig, RigConfig, RigFileError, is_rig_file, load_rig_file
from pkmcal.drivers.safety import CorrectionError, Envelope, EnvelopeError, SafeCompensatedMachine, check_compensation
from pkmcal.drivers.sim import SimClock, SimIndicator, SimMachine, open_sim_rig
from pkmcal.sim.spec import MachineSpec, preset_names


def open_rig(spec="sim", *, seed: int | None = None, transports: dict | None = None) -> Rig:
    """Build a Rig.

    Parameters
    ----------
    spec : str, path, MachineSpec or RigConfig
        ``"sim"`` (the ``paper_like`` simulated machine), a preset name, a
        MachineSpec or a machine-spec TOML file: a simulated rig. A rig file
        (a TOML file with a ``[rig]`` section, see :mod:`pkmcal.drivers.rig`)
        or a loaded :class:`RigConfig`: the devices it names (``backend =
        "real"``) or its simulated machine (``backend = "sim"``).
    seed : int, optional
        Simulated rigs: overrides the spec's seed (noise streams). Real rigs ignore it.
    transports : dict, optional
        Real rigs only: ``{"machine": ..., "indicator": ..., "camera": ...}``
        overriding the ports of the rig file, as a port/URL string or an open
        stream (tests connect the drivers to emulated devices this way).

    Returns
    -------
    Rig
        Close it with ``rig.close()`` when done (real rigs release their ports).

    Raises
    ------
    RigFileError, MachineSpecError
        A malformed file, naming the file, the section and the field.
    DeviceError
        A device of a real rig cannot be opened.
    """
    if isinstance(spec, RigConfig):
        return spec.open(seed=seed, transports=transports)
    if isinstance(spec, (str, Path)) and not isinstance(spec, MachineSpec):
        s = str(spec)
        if s != "sim" and s not in preset_names() and is_rig_file(s):
            return load_rig_file(s).open(seed=seed, transports=transports)
    if transports:
        raise ValueError(f"transports apply only to a rig file with backend = \"real\", not to {spec!r}")
    return open_sim_rig("paper_like" if spec == "sim" else spec, seed=seed)


__all__ = ["Machine", "Indicator", "Camera", "Clock", "Rig", "DeviceError", "IndicatorError", "WallClock",
           "CompensatedMachine", "SimMachine", "SimIndicator", "SimClock", "open_sim_rig", "open_rig",
           "DigimaticIndicator", "EmulatedDigimatic", "OpenCVCamera", "Picamera2Camera", "list_cameras",
           "list_serial_ports", "RigConfig", "RigFileError", "HardwareRig", "load_rig_file", "is_rig_file",
           "Envelope", "EnvelopeError", "CorrectionError", "SafeCompensatedMachine", "check_compensation",
           "GcodeController", "FirmwareError", "MoonrakerController", "EmulatedFirmware", "FakeMoonraker"]

