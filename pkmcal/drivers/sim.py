"""Simulated devices: the Machine, Indicator and Clock Protocols over one SimWorld."""

from __future__ import annotations

import numpy as np

from pkmcal.sim.camera import camera_for_world
from pkmcal.sim.spec import MachineSpec
from pkmcal.sim.world import SimWorld
from pkmcal.drivers.base import IndicatorError, Rig

__all__ = ["SimMachine", "SimIndicator", "SimClock", "open_sim_rig"]


class SimClock:
    """The simulated motion clock [s]: advances with moves, settling and readings."""

    def __init__(self, world: SimWorld):
        self.world = world

    def now(self) -> float:
        return self.world.time


class SimMachine:
    """Simulated controller: nominal kinematics, true mechanics (see SimWorld)."""

    def __init__(self, world: SimWorld):
        self.world = world

    def home(self) -> None:
        self.world.home()

    def move_to(self, commanded, *, speed: float | None = None) -> None:
        self.world.move(commanded, speed)

    def wait_until_stopped(self) -> None:
        self.world.settle()

    def set_output(self, name: str, value: float) -> None:
        if not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"output '{name}': value must be between 0 and 1, got {value!r}")
        self.world.set_output(name, value)

    def dwell(self, seconds: float) -> None:
        """Stand still for ``seconds`` of simulated time (G4), e.g. while the laser burns a dot."""
        self.world.wait(seconds)

    @property
    def position(self) -> np.ndarray:
        return self.world.commanded


class SimIndicator:
    """Simulated Digimatic indicator: 0.001 mm steps, finite travel, own noise.

    The reading is the spindle compression where the simulated tip really is,
    plus noise, quantised to the resolution. At the ends of its travel it reads
    0 (spindle free) or ``travel`` (bottomed out), like a real one.
    """

    def __init__(self, world: SimWorld, rng: np.random.Generator | None = None):
        self.world = world
        spec = world.spec.indicator
        self.travel = spec.travel
        self.resolution = spec.resolution
        self._noise = spec.noise
        self._read_time = spec.read_time
        self._rng = rng if rng is not None else np.random.default_rng(world.spec.seed + 1)
        self.fail_next: int = 0   # test hook: number of next reads that return no data

    def read(self) -> float:
        self.world.time += self._read_time
        if self.fail_next > 0:
            self.fail_next -= 1
            raise IndicatorError("simulated indicator: no data (the converter answered nothing)")
        c = self.world.indicator_compression()
        if 0.0 < c < self.travel and self._noise > 0:
            c += self._rng.normal(0.0, self._noise)
        c = min(max(c, 0.0), self.travel)
        return round(c / self.resolution) * self.resolution


def open_sim_rig(spec: MachineSpec | str = "paper_like", *, seed: int | None = None) -> Rig:
    """A Rig of simulated devices sharing one SimWorld.

    Parameters
    ----------
    spec : MachineSpec or str
        Machine, preset name or TOML path.
    seed : int, optional
        Overrides the spec's seed (noise streams).
    """
    world = SimWorld(spec)
    if seed is not None:
        world.spec = world.spec.replace(seed=int(seed))
        world.rng = np.random.default_rng(int(seed))
    rig = Rig(machine=SimMachine(world), indicator=SimIndicator(world),
              camera=camera_for_world(world, seed=world.spec.seed + 2), clock=SimClock(world),
              workspace_radius=world.spec.workspace_radius,
              name=world.spec.name, info={"backend": "sim", "machine": world.spec.name,
                                          "seed": world.spec.seed, "camera": "sim"})
    rig.world = world  # for the oracle and ground-truth tests only
    return rig
