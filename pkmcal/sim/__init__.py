"""The simulated machine and its world: the twin every notebook and test runs on."""

from pkmcal.sim.errors import Bump, ErrorField, Wave
from pkmcal.sim.oracle import OracleCompensation
from pkmcal.sim.spec import (IndicatorSpec, MachineSpec, MachineSpecError, MotionModel, TableSpec,
                             load_machine_spec, machine_spec_from_dict, preset_names)
from pkmcal.sim.world import EnvelopeError, SimWorld

__all__ = ["Bump", "Wave", "ErrorField", "OracleCompensation", "MachineSpec", "MachineSpecError",
           "MotionModel", "TableSpec", "IndicatorSpec", "load_machine_spec", "machine_spec_from_dict",
           "preset_names", "SimWorld", "EnvelopeError"]
