"""MachineSpec: everything that defines a simulated machine, loadable from TOML.

A researcher describes a machine in a file::

    name = "my_delta"
    seed = 7

    [nominal]               # what the controller believes (its h and g)
    tower_radius = 175.0
    rod_length = 350.0

    [true]                  # what the machine really is; fields not given = nominal
    tower_radius = 175.6
    endstop_offset = [0.9, -0.4, 0.2]

    [[errors.bumps]]        # non-geometric displacement terms [mm]
    center = [40.0, -30.0]
    sigma = 60.0
    amplitude = [0.05, -0.02, 0.01]

    [towers]                # errors along and across the rails (pkmcal.sim.towers), per tower A, B, C
    eccentricity = [0.02, 0.015, 0.025]     # pulley eccentricity amplitude [mm]
    straightness_radial = 0.03              # peak bow of each rail over the travel [mm]

    [rods]                  # the two rods of each parallelogram pair
    pair_difference = [0.02, -0.015, 0.01]  # [mm]: the effector turns a little
    spacing = 50.0

    [tools]                 # offsets from the reference TCP [mm]
    laser = [30.0, 0.0, 0.0]
    effector_center = [0.0, 0.0, 35.0]

and loads it with :func:`load_machine_spec` or ``pkmcal demo --machine my_delta.toml``.
Every field, its unit and its default are listed in ``SCHEMA`` below; the tower, rod and
tool terms are described in :mod:`pkmcal.sim.towers` (the belt's scale error is
``[true] carriage_scale``, the pairs' mean rod lengths ``[true] rod_length``).

A machine that cannot work is refused on load, naming the field to change, rather than
failing later in a scan: for the nominal and the true geometry alike, over the whole
workspace base (the circle of ``workspace.radius`` in the table plane),

- every rod must reach it and be longer than the distance it spans: it must rise at least
  :data:`MIN_ROD_RISE` degrees from the effector to its carriage, not lie flat;
- the carriages must fix the effector: the three rods must not be (nearly) parallel or in
  one plane, as they are when towers stand at the same angle or the rods hang straight down
  (:data:`MIN_ROD_SPREAD`), and no rod may stand at right angles to its tower;
- a tower is tilted less than 90 degrees from vertical;

and the true machine must follow the controller's commands there and at the homing position.
A number of the right kind may still be out of range, so that the simulator would compute
infinite move times, a NaN or overflowing error field, or a table the indicator cannot reach:
:data:`LIMITS` gives each field's range and why, and the table must lie within the machine's z
range over the workspace base.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from pkmcal.common.checks import finite, non_negative, positive, whole
from pkmcal.common.tomlfile import read_toml
from pkmcal.kinematics import DeltaGeometry, UnreachableError
from pkmcal.sim.errors import Bump, ErrorField, Wave
from pkmcal.sim.towers import TOOLS, RodPairs, ToolOffsets, TowerTerms, effector_pose
from pkmcal.workspace import PAPER_RADIUS

__all__ = [
    "MachineSpec", "MachineSpecError", "MotionModel", "TableSpec", "IndicatorSpec",
    "load_machine_spec", "machine_spec_from_dict", "preset_names", "SCHEMA", "MIN_ROD_RISE", "MIN_ROD_SPREAD",
    "MAX_ROTATION", "LIMITS",
]

MIN_ROD_RISE = 5.0
"""Smallest rise of a rod from the effector to its carriage [deg] anywhere on the workspace base: a rod
flatter than this is hardly longer than the distance it spans (a delta's rods rise 30 to 80 degrees)."""

MIN_ROD_SPREAD = 0.01
"""Smallest volume spanned by the three unit rod vectors (the absolute determinant of the (3, 3) matrix of
the rod directions) [-]: near 0 the carriages no longer fix the effector (0.56 for ``paper_like``)."""


MAX_ROTATION = 1.0
"""Largest effector rotation [deg] that unequal rods may cause on the workspace base: the rotation
model is first order, and a real pair's rods differ by hundredths of a millimetre (about 0.05 deg)."""


LIMITS: dict[str, tuple[float | None, float | None, str, str] | tuple[float, float, str, str, str]] = {
    "motion.speed": (1e-3, None, "mm/s", "slower, a move across the workspace takes days (a delta's rapid "
                     "speed is tens to hundreds of mm/s)"),
    "motion.feed_speed": (1e-3, None, "mm/s", "slower, a feed onto the indicator takes hours (10 mm/s is usual)"),
    "motion.acceleration": (1e-3, None, "mm/s^2", "lower, a move across the workspace takes hours (a delta "
                            "accelerates at hundreds to thousands of mm/s^2)"),
    "motion.settle_time": (None, 3600.0, "s", "a stop that waits an hour is not a machine's settling (0.1 to 1 s "
                           "is usual)"),
    "motion.home_time": (None, 3600.0, "s", "a homing cycle of more than an hour is not a machine's (10 to 30 s "
                         "is usual)"),
    "indicator.read_time": (None, 3600.0, "s", "a reading that takes an hour is not an indicator's (0.1 s is "
                            "usual)"),
    "noise.repeatability": (None, 1.0, "mm", "a carriage that scatters by more than a millimetre at a stop cannot "
                            "be calibrated to hundredths (a real one: a few thousandths)"),
    "backlash.carriages": (None, 1.0, "mm", "lost motion of more than a millimetre is a loose belt, not backlash "
                           "(a real one: hundredths)"),
    "errors.bumps[].sigma": (0.1, 1e4, "mm", "a bump narrower than 0.1 mm is a spike no grid can sample, and one "
                             "wider than 10 m is a constant offset (tens of mm is usual)"),
    "table.flatness[].sigma": (0.1, 1e4, "mm", "a bump narrower than 0.1 mm is a spike no grid can sample, and one "
                               "wider than 10 m is a constant offset (tens of mm is usual)"),
    "errors.bumps[].center": (-1e4, 1e4, "mm", "a bump centred more than 10 m from the machine's axis does not "
                              "touch the workspace"),
    "table.flatness[].center": (-1e4, 1e4, "mm", "a bump centred more than 10 m from the machine's axis does not "
                                "touch the table"),
    "errors.waves[].wavelength": (1.0, None, "mm", "a wave shorter than 1 mm is far below any grid's spacing, "
                                  "noise rather than an error term (tens of mm is usual)"),
    "errors.bumps[].amplitude": (-10.0, 10.0, "mm", "an error of more than 10 mm is not a small error on top of "
                                 "the geometry: describe it in [true] instead"),
    "errors.waves[].amplitude": (-10.0, 10.0, "mm", "an error of more than 10 mm is not a small error on top of "
                                 "the geometry: describe it in [true] instead"),
    "table.flatness[].amplitude": (-10.0, 10.0, "mm", "a table more than 10 mm out of flat is not a surface to "
                                   "calibrate on (a glass sheet: hundredths)"),
    "table.tilt_x": (-45.0, 45.0, "deg", "a table tilted 45 degrees or more is a wall, not a surface the indicator "
                     "can touch (level it within a fraction of a degree)", "open"),
    "table.tilt_y": (-45.0, 45.0, "deg", "a table tilted 45 degrees or more is a wall, not a surface the indicator "
                     "can touch (level it within a fraction of a degree)", "open"),
}
"""Range of the numbers of a machine TOML beyond their kind in ``SCHEMA``: field (``[]`` for every item
of an array of tables) -> (smallest, largest, unit, why), None for no bound, the bounds included; a fifth
item ``"open"`` excludes them. Out of range, the simulator would compute infinite move times, a NaN or
overflowing error field, or readings no scan can use, later, in a scan. ``table.z`` is checked
against the workspace's z range (``workspace.z_max - workspace.z_min``): the indicator must reach the
table."""


class MachineSpecError(ValueError):
    """A machine description is malformed; the message names the source and the field."""


@dataclass(frozen=True)
class MotionModel:
    """Motion-time model of the controller (trapezoidal velocity profiles).

    speed : rapid speed [mm/s]; acceleration [mm/s^2]; feed_speed : speed of the
    z feed onto the indicator [mm/s]; settle_time : wait after each stop [s];
    home_time : duration of a homing cycle [s].
    """

    speed: float = 100.0
    acceleration: float = 1000.0
    feed_speed: float = 10.0
    settle_time: float = 0.3
    home_time: float = 15.0

    def move_time(self, distance: float, speed: float | None = None) -> float:
        """Duration of a point-to-point move of ``distance`` [mm] [s]."""
        v = self.speed if speed is None else speed
        a = self.acceleration
        if distance <= 0:
            return 0.0
        if distance < v * v / a:  # triangular profile: never reaches v
            return 2.0 * math.sqrt(distance / a)
        return distance / v + v / a


@dataclass(frozen=True)
class TableSpec:
    """The table (or the glass sheet on it) that the indicator touches.

    z : height of its nominal plane [mm]; tilt_x, tilt_y : slope about the y and
    x axes [deg]; flatness : bumps of height (amplitude [mm], sigma [mm]) that
    make it not quite flat.
    """

    z: float = 0.0
    tilt_x: float = 0.0
    tilt_y: float = 0.0
    flatness: tuple[Bump, ...] = ()

    def height(self, xy) -> "Any":
        """Surface height (N,) [mm] at (N, 2) points [mm]."""

        xy = np.atleast_2d(np.asarray(xy, dtype=float))
        h = (self.z + np.tan(np.radians(self.tilt_x)) * xy[:, 0]
             + np.tan(np.radians(self.tilt_y)) * xy[:, 1])
        for b in self.flatness:
            h = h + b.displacement(xy)[:, 2]
        return h


@dataclass(frozen=True)
class IndicatorSpec:
    """A Digimatic dial indicator on its mount.

    resolution [mm]; travel [mm] (spindle stroke); noise : reading noise sigma
    [mm]; read_time [s]; preload : how far the spindle sticks out below the TCP,
    i.e. the reading when the TCP is exactly on the table [mm]; offset : lateral
    misalignment of the spindle from the tool axis (x, y) [mm].
    """

    resolution: float = 0.001
    travel: float = 12.7
    noise: float = 0.0005
    read_time: float = 0.1
    preload: float = 5.0
    offset: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class MachineSpec:
    """A simulated machine: nominal and true geometry, error terms, devices.

    Attributes
    ----------
    name : str
    nominal : DeltaGeometry
        The controller's model (its h and g).
    true : DeltaGeometry
        The real machine's geometry (g*), known only to the simulator.
    errors : ErrorField
        Non-geometric displacement of the TCP [mm].
    backlash : (3,) floats
        Lost motion per carriage on reversal [mm].
    repeatability : float
        Sigma of the carriage position at each stop [mm].
    motion, table, indicator : see their classes.
    towers : TowerTerms
        Errors along and across each rail as functions of the carriage height.
    rods : RodPairs
        Length differences within the parallelogram pairs (effector rotation).
    tools : ToolOffsets
        The tools' offsets from the reference TCP and the effector centre.
    workspace_radius : float
        Radius of the usable circular workspace base [mm].
    seed : int
        Seed of the machine's random generator (noise).
    """

    name: str = "custom"
    description: str = ""
    nominal: DeltaGeometry = field(default_factory=DeltaGeometry)
    true: DeltaGeometry = field(default_factory=DeltaGeometry)
    errors: ErrorField = field(default_factory=ErrorField)
    backlash: tuple[float, float, float] = (0.0, 0.0, 0.0)
    repeatability: float = 0.0
    motion: MotionModel = field(default_factory=MotionModel)
    table: TableSpec = field(default_factory=TableSpec)
    indicator: IndicatorSpec = field(default_factory=IndicatorSpec)
    towers: TowerTerms = field(default_factory=TowerTerms)
    rods: RodPairs = field(default_factory=RodPairs)
    tools: ToolOffsets = field(default_factory=ToolOffsets)
    workspace_radius: float = PAPER_RADIUS
    z_min: float = -5.0
    z_max: float = 300.0
    seed: int = 0

    def replace(self, **changes) -> "MachineSpec":
        return replace(self, **changes)

    def tool_offset(self, tool: str | None) -> np.ndarray:
        """(3,) offset [mm] of a tool from the reference TCP.

        Parameters
        ----------
        tool : {None, "laser", "indicator", "work"}
            None: the reference TCP itself (zeros). ``"indicator"``: its tip,
            ``tools.indicator + (indicator.offset, -indicator.preload)``, where the tip is
            when the indicator reads 0 (the spindle out by its preload).
        """
        ToolOffsets.check_name(tool)
        if tool is None:
            return np.zeros(3)
        o = np.array(getattr(self.tools, tool), dtype=float)
        if tool == "indicator":
            o += [self.indicator.offset[0], self.indicator.offset[1], -self.indicator.preload]
        return o

    def to_dict(self) -> dict:
        """Plain data, in the same layout as the TOML file."""
        return {
            "name": self.name, "description": self.description, "seed": self.seed,
            "workspace": {"radius": self.workspace_radius, "z_min": self.z_min, "z_max": self.z_max},
            "nominal": self.nominal.to_dict(), "true": self.true.to_dict(),
            "errors": self.errors.to_dict(),
            "backlash": {"carriages": list(self.backlash)},
            "noise": {"repeatability": self.repeatability},
            "motion": dict(vars(self.motion)),
            "table": {"z": self.table.z, "tilt_x": self.table.tilt_x, "tilt_y": self.table.tilt_y,
                      "flatness": [{"center": list(b.center), "sigma": b.sigma,
                                    "amplitude": b.amplitude[2]} for b in self.table.flatness]},
            "indicator": {**vars(self.indicator), "offset": list(self.indicator.offset)},
            "towers": self.towers.to_dict(), "rods": self.rods.to_dict(), "tools": self.tools.to_dict(),
        }


# ---------------------------------------------------------------- validation

NUM, POS, NONNEG, TRIPLE, PAIR, INT, STR = "number", "positive", "non-negative", "triple", "pair", "int", "str"
# per-tower triples with a sign (amplitudes, periods), per-tower seeds, and x-y-z points
NONNEG3, POS3, SEEDS, POINT = "non-negative triple", "positive triple", "seeds", "point"
GEOMETRY = {
    "tower_radius": POS, "rod_length": TRIPLE, "tower_angles": TRIPLE, "endstop_offset": TRIPLE,
    "tower_tilt_radial": TRIPLE, "tower_tilt_tangential": TRIPLE, "carriage_scale": TRIPLE,
    "tool_offset": TRIPLE,
}
BUMP = {"center": PAIR, "sigma": POS, "amplitude": TRIPLE}
WAVE = {"direction": NUM, "wavelength": POS, "phase": NUM, "amplitude": TRIPLE}
FLAT = {"center": PAIR, "sigma": POS, "amplitude": NUM}
SCHEMA: dict[str, Any] = {
    "name": STR, "description": STR, "seed": INT,
    "workspace": {"radius": POS, "z_min": NUM, "z_max": NUM},
    "nominal": GEOMETRY, "true": GEOMETRY,
    "errors": {"bumps": [BUMP], "waves": [WAVE]},
    "backlash": {"carriages": TRIPLE},
    "noise": {"repeatability": NONNEG},
    "motion": {"speed": POS, "acceleration": POS, "feed_speed": POS, "settle_time": NONNEG, "home_time": NONNEG},
    "table": {"z": NUM, "tilt_x": NUM, "tilt_y": NUM, "flatness": [FLAT]},
    "indicator": {"resolution": POS, "travel": POS, "noise": NONNEG, "read_time": NONNEG,
                  "preload": NUM, "offset": PAIR},
    "towers": {"eccentricity": NONNEG3, "eccentricity_period": POS3, "eccentricity_phase": TRIPLE,
               "profile": NONNEG3, "profile_seed": SEEDS, "straightness_radial": NONNEG3,
               "straightness_tangential": NONNEG3, "straightness_seed": SEEDS, "travel": PAIR},
    "rods": {"pair_difference": TRIPLE, "spacing": POS3, "joint_radius": NONNEG},
    "tools": {"laser": POINT, "indicator": POINT, "work": POINT, "effector_center": POINT},
}
"""Every field of a machine TOML and its kind. Units: [towers] eccentricity [mm] (amplitude),
eccentricity_period [mm], eccentricity_phase [deg], profile [mm] (rms), straightness_* [mm] (peak over
the travel), travel [mm] (carriage heights q at the bottom and top of the travel; default: the workspace
cylinder's, from the nominal kinematics); [rods] pair_difference, spacing [mm]; [tools] [mm] from the
reference TCP; [rods] joint_radius [mm] (effector centre to each pair's joints). Per-tower fields take one number for all three towers or a list of three."""



# the checker of each number kind; strict: TOML gives a string or a bool for a typo, never a number
_NUMBER_CHECKS = {NUM: finite, POS: positive, NONNEG: non_negative, INT: whole}


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check(value, kind, where: str, source: str):
    def fail(msg):
        raise MachineSpecError(f"{source}: field '{where}': {msg}")

    if isinstance(kind, dict):
        if not isinstance(value, dict):
            fail(f"must be a table (section), got {type(value).__name__}")
        for key, v in value.items():
            if key not in kind:
                close = difflib.get_close_matches(key, list(kind), n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else f"; known fields: {', '.join(kind)}"
                raise MachineSpecError(f"{source}: unknown field '{where + '.' if where else ''}{key}'{hint}")
            _check(v, kind[key], f"{where + '.' if where else ''}{key}", source)
        return
    if isinstance(kind, list):
        if not isinstance(value, list):
            fail("must be an array of tables (use [[...]] in TOML)")
        for i, item in enumerate(value):
            _check(item, kind[0], f"{where}[{i}]", source)
        return
    if kind == STR:
        if not isinstance(value, str):
            fail(f"must be a string, got {value!r}")
    elif kind in _NUMBER_CHECKS:
        _NUMBER_CHECKS[kind](value, f"field '{where}'", source, strict=True, error=MachineSpecError)
    elif kind == TRIPLE:
        ok = _is_num(value) or (isinstance(value, list) and len(value) == 3 and all(map(_is_num, value)))
        if not ok:
            fail(f"must be a number or a list of 3 numbers (towers A, B, C / x, y, z), got {value!r}")
    elif kind == PAIR:
        if not (isinstance(value, list) and len(value) == 2 and all(map(_is_num, value))):
            fail(f"must be a list of 2 numbers [x, y], got {value!r}")
    elif kind in (NONNEG3, POS3):
        values = value if isinstance(value, list) else [value]
        if not (_is_num(value) or (isinstance(value, list) and len(value) == 3 and all(map(_is_num, value)))):
            fail(f"must be a finite number or a list of 3 finite numbers (towers A, B, C), got {value!r}")
        for tower, v in zip("ABC", values * 3 if len(values) == 1 else values):
            if (v < 0) if kind == NONNEG3 else (v <= 0):
                fail(f"tower {tower}: must be a {kind[:-len(' triple')]} number, got {v!r}"
                     + (" (an amplitude; its sign comes from the phase or the seed)" if kind == NONNEG3 else ""))
    elif kind == SEEDS:
        def seed_ok(v):
            return isinstance(v, int) and not isinstance(v, bool) and v >= 0
        if not (seed_ok(value) or (isinstance(value, list) and len(value) == 3 and all(map(seed_ok, value)))):
            fail(f"must be a whole number >= 0 or a list of 3 of them (towers A, B, C), got {value!r}")
    elif kind == POINT:
        if not (isinstance(value, list) and len(value) == 3 and all(map(_is_num, value))):
            fail(f"must be a list of 3 finite numbers [x, y, z] (mm), got {value!r}")


def _triple(v):
    return tuple(float(x) for x in v) if isinstance(v, list) else (float(v),) * 3


def _pair(v) -> tuple[float, float]:
    # floats: a TOML integer beyond 64 bits would stay a Python int, which numpy keeps as an object
    return (float(v[0]), float(v[1]))


def _geometry(d: dict, base: DeltaGeometry | None, source: str, where: str) -> DeltaGeometry:
    kw = {k: (_triple(v) if GEOMETRY[k] == TRIPLE else float(v)) for k, v in d.items()}
    try:
        return base.replace(**kw) if base is not None else DeltaGeometry(**kw)
    except ValueError as exc:
        raise MachineSpecError(f"{source}: section '{where}': {exc}") from None


def machine_spec_from_dict(data: dict, source: str = "<dict>") -> MachineSpec:
    """Build a MachineSpec from plain data (the TOML layout), validating every field.

    Raises
    ------
    MachineSpecError
        Naming ``source`` and the offending field.
    """
    _check(data, SCHEMA, "", source)
    nominal = _geometry(data.get("nominal", {}), None, source, "nominal")
    true = _geometry(data.get("true", {}), nominal, source, "true")
    err = data.get("errors", {})
    missing = [f"errors.{kind}[{i}].{k}" for kind, schema in (("bumps", BUMP), ("waves", WAVE))
               for i, item in enumerate(err.get(kind, [])) for k in schema if k not in item]
    t = data.get("table", {})
    missing += [f"table.flatness[{i}].{k}" for i, item in enumerate(t.get("flatness", []))
                for k in FLAT if k not in item]
    if missing:
        raise MachineSpecError(f"{source}: missing field '{missing[0]}'")
    errors = ErrorField(
        bumps=tuple(Bump(_pair(b["center"]), float(b["sigma"]), _triple(b["amplitude"]))
                    for b in err.get("bumps", [])),
        waves=tuple(Wave(float(w["direction"]), float(w["wavelength"]), float(w["phase"]),
                         _triple(w["amplitude"])) for w in err.get("waves", [])),
    )
    table = TableSpec(z=float(t.get("z", 0.0)), tilt_x=float(t.get("tilt_x", 0.0)),
                      tilt_y=float(t.get("tilt_y", 0.0)),
                      flatness=tuple(Bump(_pair(b["center"]), float(b["sigma"]), (0.0, 0.0, float(b["amplitude"])))
                                     for b in t.get("flatness", [])))
    towers, rods, tools = _effector_terms(data, nominal, source)
    ind = dict(data.get("indicator", {}))
    if "offset" in ind:
        ind["offset"] = tuple(float(v) for v in ind["offset"])
    indicator = IndicatorSpec(**ind)
    ws = data.get("workspace", {})
    spec = MachineSpec(
        name=data.get("name", "custom"), description=data.get("description", ""),
        nominal=nominal, true=true, errors=errors,
        backlash=_triple(data.get("backlash", {}).get("carriages", 0.0)),
        repeatability=float(data.get("noise", {}).get("repeatability", 0.0)),
        motion=MotionModel(**{k: float(v) for k, v in data.get("motion", {}).items()}),
        table=table, indicator=indicator, towers=towers, rods=rods, tools=tools,
        workspace_radius=float(ws.get("radius", PAPER_RADIUS)),
        z_min=float(ws.get("z_min", -5.0)), z_max=float(ws.get("z_max", 300.0)),
        seed=whole(data.get("seed", 0), "field 'seed'", source, minimum=0, strict=True,
                   hint="the seed of the simulated noise", error=MachineSpecError),
    )
    if spec.z_min >= spec.z_max:
        raise MachineSpecError(f"{source}: field 'workspace.z_min' ({spec.z_min}) must be below "
                               f"'workspace.z_max' ({spec.z_max})")
    for tower, b in zip("ABC", spec.backlash):
        non_negative(b, f"field 'backlash.carriages' of tower {tower}", source, unit="mm", error=MachineSpecError)
    _check_ranges(data, spec, source)
    if not 0 < spec.indicator.preload < spec.indicator.travel:
        raise MachineSpecError(f"{source}: field 'indicator.preload' ({spec.indicator.preload} mm) must lie "
                               f"within the indicator travel (0, {spec.indicator.travel}) mm")
    _check_geometry(spec, source)
    _check_effector_terms(spec, source)
    return spec


def _check_ranges(data: dict, spec: MachineSpec, source: str) -> None:
    """Refuse a number outside its :data:`LIMITS` (and a table out of the z range), naming the field."""
    def values(node, keys: list[str], where: str):
        if not keys:
            yield where, node
            return
        key, rest = keys[0], keys[1:]
        many = key.endswith("[]")
        name = key[:-2] if many else key
        if not isinstance(node, dict) or name not in node:
            return
        items = list(enumerate(node[name])) if many else [(None, node[name])]
        for i, item in items:
            yield from values(item, rest, f"{where}{'.' if where else ''}{name}{'' if i is None else f'[{i}]'}")

    for field_name, (lo, hi, unit, why, *open_) in LIMITS.items():
        for where, value in values(data, field_name.split("."), ""):
            for v in (value if isinstance(value, list) else [value]):
                if open_:
                    inside = lo < v < hi
                    bounds = f"between {lo:g} and {hi:g} (excluded)"
                else:
                    inside = (lo is None or v >= lo) and (hi is None or v <= hi)
                    bounds = (f"from {lo:g} to {hi:g}" if lo is not None and hi is not None else
                              f"at least {lo:g}" if lo is not None else f"at most {hi:g}")
                if not inside:
                    raise MachineSpecError(f"{source}: field '{where}' {value!r} [{unit}] is out of range: it must "
                                           f"be {bounds} {unit}: {why}")
    span = spec.z_max - spec.z_min
    if not abs(spec.table.z) <= span:
        raise MachineSpecError(
            f"{source}: field 'table.z' {spec.table.z!r} [mm] is out of range: the table lies more than the "
            f"machine's z range ({span:g} mm, 'workspace.z_max' - 'workspace.z_min') from the calibration plane, "
            "where the indicator cannot reach it (a table is within millimetres of z = 0)")
    base = _workspace_base(spec.workspace_radius)
    with np.errstate(all="ignore"):
        height = spec.table.height(base[:, :2])
    i = int(np.argmax(np.where(np.isfinite(height), np.abs(height), np.inf)))
    if not abs(height[i]) <= span:
        x, y = np.round(base[i, :2], 2) + 0.0
        h = f"{height[i]:.1f}" if abs(height[i]) < 1e6 else f"{height[i]:.3g}"
        raise MachineSpecError(
            f"{source}: fields 'table.z' {spec.table.z!r}, 'table.tilt_x' {spec.table.tilt_x!r} and 'table.tilt_y' "
            f"{spec.table.tilt_y!r}: at ({x:.2f}, {y:.2f}) mm of the workspace base the table is {h} mm "
            f"high, more than the machine's z range ({span:g} mm) from the calibration plane, where the indicator "
            "cannot reach it. Level the table (a tilt of a fraction of a degree) and keep it within millimetres "
            "of z = 0.")


def carriage_travel(geometry: DeltaGeometry, radius: float, z_min: float, z_max: float) -> tuple[float, float]:
    """The carriage travel (q_low, q_high) [mm] that a workspace cylinder needs.

    The joint coordinates of the base circle (radius ``radius`` at z = 0) from ``geometry``'s h,
    widened by the z range: q_low = min q + z_min / s, q_high = max q + z_max / s (exact for
    vertical towers, where q rises with z at the rate 1 / s). The default ``[towers] travel``.
    """
    q = geometry.carriages_from_position(_workspace_base(radius))
    s = np.asarray(geometry.carriage_scale)
    return float((q + z_min / s).min()), float((q + z_max / s).max())


def _effector_terms(data: dict, nominal: DeltaGeometry, source: str):
    """The [towers], [rods] and [tools] sections (already checked against SCHEMA) as objects."""
    t = dict(data.get("towers", {}))
    for name in ("profile_seed", "straightness_seed"):
        if name in t and not isinstance(t[name], list):
            t[name] = [t[name]] * 3
    if "travel" in t:
        t["travel"] = tuple(float(v) for v in t["travel"])
        if not t["travel"][0] < t["travel"][1]:
            raise MachineSpecError(f"{source}: field 'towers.travel' {list(t['travel'])}: the carriage height at "
                                   "the bottom of the travel must be below the one at the top [mm]")
    else:
        ws = data.get("workspace", {})
        try:
            t["travel"] = carriage_travel(nominal, float(ws.get("radius", PAPER_RADIUS)),
                                          float(ws.get("z_min", -5.0)), float(ws.get("z_max", 300.0)))
        except UnreachableError:
            t["travel"] = TowerTerms.travel   # the workspace does not fit: _check_geometry says so next
    try:
        towers = TowerTerms(**t)
        rods = RodPairs(**data.get("rods", {}))
        tools = ToolOffsets(**data.get("tools", {}))
    except ValueError as exc:   # SCHEMA has checked every field: a last guard, naming the section
        raise MachineSpecError(f"{source}: section 'towers', 'rods' or 'tools': {exc}") from None
    return towers, rods, tools


def _check_effector_terms(spec: MachineSpec, source: str) -> None:
    """Refuse tower and rod terms that break the true machine on its workspace base, naming the fields."""
    if spec.towers.is_zero and spec.rods.is_zero:
        return
    base = _workspace_base(spec.workspace_radius)
    park = np.array([[0.0, 0.0, min(spec.z_max, 100.0)]])
    # the base, the homing position (both reachable: _check_geometry has seen to it) and the base at the
    # homing height where the controller reaches it
    q = spec.nominal.carriages_from_position(np.vstack([base, park]))
    try:
        q = np.vstack([q, spec.nominal.carriages_from_position(base + park)])
    except UnreachableError:
        pass
    lo, hi = spec.towers.travel
    q_ends = np.array([[lo] * 3, [hi] * 3])
    with np.errstate(all="ignore"):
        axial = spec.towers.axial(np.vstack([q, q_ends]))
        lateral = np.stack(spec.towers.lateral(np.vstack([q, q_ends])))
    if not np.isfinite(axial).all():
        raise MachineSpecError(
            f"{source}: fields 'towers.eccentricity', 'towers.eccentricity_period' and 'towers.profile' "
            f"({list(spec.towers.eccentricity)}, {list(spec.towers.eccentricity_period)}, "
            f"{list(spec.towers.profile)} mm): the error along the rails is not finite. Give amplitudes of "
            "hundredths of a millimetre and a period of tens of millimetres (40 for a 20-tooth GT2 pulley).")
    if not np.isfinite(lateral).all():
        raise MachineSpecError(
            f"{source}: fields 'towers.straightness_radial', 'towers.straightness_tangential' and 'towers.travel' "
            f"({list(spec.towers.straightness_radial)}, {list(spec.towers.straightness_tangential)}, "
            f"{list(spec.towers.travel)} mm): the rails' straightness is not finite. Give peaks of hundredths of "
            "a millimetre over a travel of a few hundred millimetres.")
    try:
        with np.errstate(all="ignore"):
            _, omega = effector_pose(spec.true, spec.towers, spec.rods, q)
    except UnreachableError as exc:
        raise MachineSpecError(
            f"{source}: fields of [towers] (eccentricity, profile, straightness_radial, straightness_tangential): "
            f"the carriages pushed off their rails leave the rods no effector position ({exc}). Real rail errors "
            "are hundredths of a millimetre: make them smaller.") from None
    if omega is not None:
        with np.errstate(all="ignore"):
            angle = np.degrees(np.linalg.norm(omega, axis=1))
        i = int(np.argmax(angle))
        if not angle[i] <= MAX_ROTATION:
            raise MachineSpecError(
                f"{source}: fields 'rods.pair_difference' {list(spec.rods.pair_difference)} and 'rods.spacing' "
                f"{list(spec.rods.spacing)}: the unequal rods turn the effector by {angle[i]:.3g} degrees, more than "
                f"the {MAX_ROTATION} degrees the rotation model holds. Real rods of a pair differ by hundredths "
                "of a millimetre: give a smaller difference or a wider spacing.")


def _workspace_base(radius: float) -> np.ndarray:
    """(145, 3) points [mm] covering the workspace base: its centre and rings at half and full radius, z = 0."""
    a = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    rings = [np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)]) for r in (radius / 2, radius)]
    return np.vstack([np.zeros((1, 3))] + rings)


def _check_geometry(spec: MachineSpec, source: str) -> None:
    """Refuse a machine that cannot work over its workspace base, naming the field (see the module docstring)."""
    base = _workspace_base(spec.workspace_radius)
    for label, geom in (("nominal", spec.nominal), ("true", spec.true)):
        _check_one_geometry(geom, label, base, spec.workspace_radius, source)
    park = np.array([[0.0, 0.0, min(spec.z_max, 100.0)]])   # where homing leaves the simulated machine
    commands = np.vstack([base, park])
    try:
        spec.true.position_from_carriages(spec.nominal.carriages_from_position(commands))
    except UnreachableError as exc:
        differ = [k for k, v in spec.true.to_dict().items() if v != spec.nominal.to_dict()[k]]
        raise MachineSpecError(
            f"{source}: the true geometry cannot follow the controller's commands: the carriage positions that "
            f"the nominal geometry commands leave the true rods no effector position ({exc}; the homing position "
            f"is the last point). The fields of [true] that differ from [nominal] ("
            f"{', '.join('true.' + k for k in differ) or 'none'}) describe another machine than the controller's: "
            "bring them closer to [nominal].") from None


def _check_one_geometry(geom: DeltaGeometry, label: str, base: np.ndarray, radius: float, source: str) -> None:
    towers = "ABC"
    for name in ("tower_tilt_radial", "tower_tilt_tangential"):
        tilts = getattr(geom, name)
        for tower, tilt in zip(towers, tilts):
            if not -90.0 < tilt < 90.0:
                raise MachineSpecError(
                    f"{source}: field '{label}.{name}' {list(tilts)}: tower {tower} is tilted {tilt} degrees from "
                    "vertical, where it lies flat or upside down; a tower's tilt lies between -90 and 90 degrees "
                    "(a real one is within a degree of vertical)")
    try:
        q = geom.carriages_from_position(base)
    except UnreachableError as exc:
        raise MachineSpecError(
            f"{source}: field 'workspace.radius' {radius} mm does not fit the {label} geometry (tower_radius "
            f"{geom.tower_radius}, rod_length {list(geom.rod_length)}): {exc}. Use a smaller radius, or longer "
            f"rods ('{label}.rod_length').") from None
    c = geom._arrays()
    effector = base - c["tool"]
    joints = c["feet"][None] + (c["s"] * q + c["o"])[:, :, None] * c["u"][None]        # (N, 3 towers, 3)
    rods = (joints - effector[:, None, :]) / c["L"][None, :, None]                     # unit rod directions
    rise = np.degrees(np.arcsin(np.clip(rods[..., 2], -1.0, 1.0)))                   # (N, 3)
    along = np.abs(np.einsum("nkj,kj->nk", rods, c["u"]))                             # (N, 3)
    spread = np.abs(np.linalg.det(rods))                                               # (N,)

    def at(i: int) -> str:
        x, y, z = np.round(base[i], 2) + 0.0   # + 0.0: no "-0.00"
        return f"at ({x:.2f}, {y:.2f}, {z:.2f}) mm of the workspace base"

    i, k = np.unravel_index(np.argmin(rise), rise.shape)
    if rise[i, k] < MIN_ROD_RISE:
        span = float(np.hypot(*(joints[i, k, :2] - effector[i, :2])))
        tilt = max(("tower_tilt_radial", "tower_tilt_tangential"), key=lambda n: abs(getattr(geom, n)[k]))
        tilted = abs(getattr(geom, tilt)[k]) >= 45.0
        field = f"{label}.{tilt}" if tilted else f"{label}.rod_length"
        raise MachineSpecError(
            f"{source}: field '{field}': the rod of tower {towers[k]} ({geom.rod_length[k]} mm) is not longer than "
            f"the distance it spans: {at(i)} it spans {span:.2f} mm sideways and rises {rise[i, k]:.1f} degrees "
            f"(at least {MIN_ROD_RISE} needed), so it lies flat and cannot hold the effector. "
            + ("Stand the tower upright (a tilt of a degree or less)." if tilted else
               f"Use longer rods, a smaller '{label}.tower_radius' or a smaller 'workspace.radius'."))
    i, k = np.unravel_index(np.argmin(along), along.shape)
    if along[i, k] < np.sin(np.radians(MIN_ROD_RISE)):
        raise MachineSpecError(
            f"{source}: field '{label}.rod_length': {at(i)} the rod of tower {towers[k]} stands at right angles "
            "to its tower: the carriage is at the end of its reach, where moving it does not move the effector. "
            f"Use longer rods or a smaller 'workspace.radius'.")
    i = int(np.argmin(spread))
    if spread[i] < MIN_ROD_SPREAD:
        if rise[i].min() > 80.0:
            why = (f"field '{label}.tower_radius' {geom.tower_radius} mm: the rods hang almost straight down "
                   f"(rising {rise[i].min():.1f} degrees or more) and cannot move the effector sideways. Use a "
                   "larger tower radius or shorter rods.")
        else:
            why = _towers_out_of_place(geom, label, "their rods run side by side", "the three rods lie nearly in "
                                       "one plane")
        raise MachineSpecError(
            f"{source}: {why} {at(i).capitalize()} the carriages no longer fix the effector (rod spread "
            f"{spread[i]:.3g}, at least {MIN_ROD_SPREAD} needed).")
    # The forward kinematics takes the effector below the carriages; towers tilted or set
    # round the wrong way put it on the other side, where the carriages give another point.
    try:
        miss = np.linalg.norm(geom.position_from_carriages(q) - base, axis=1)
    except UnreachableError:
        miss = np.full(len(base), np.inf)
    i = int(np.argmax(miss))
    if not miss[i] <= 1e-6 * max(1.0, geom.tower_radius):
        why = _towers_out_of_place(geom, label, "", "")
        raise MachineSpecError(
            f"{source}: {why} {at(i).capitalize()} the effector does not hang below the carriages, so the "
            f"carriages that reach it give another point ({miss[i]:.3g} mm away).")


def _towers_out_of_place(geom: DeltaGeometry, label: str, side_by_side: str, flat: str) -> str:
    """Which tower field to blame for a delta whose carriages do not fix its effector, and what to do."""
    towers = "ABC"
    th = np.asarray(geom.tower_angles)
    gaps = {(a, b): abs((th[a] - th[b] + 180.0) % 360.0 - 180.0) for a, b in ((0, 1), (0, 2), (1, 2))}
    (a, b), gap = min(gaps.items(), key=lambda kv: kv[1])
    tilts = {(n, k): getattr(geom, n)[k] for n in ("tower_tilt_radial", "tower_tilt_tangential") for k in range(3)}
    (name, k), tilt = max(tilts.items(), key=lambda kv: abs(kv[1]))
    if gap < 20.0:
        return (f"field '{label}.tower_angles' {list(geom.tower_angles)}: towers {towers[a]} and {towers[b]} "
                f"stand {gap:g} degrees apart{', so ' + side_by_side if side_by_side else ''}. The towers of a "
                "delta stand about 120 degrees apart.")
    if abs(tilt) >= 20.0:
        return (f"field '{label}.{name}' {list(getattr(geom, name))}: tower {towers[k]} is tilted {tilt:g} "
                "degrees from vertical. Stand it upright (a real tower is within a degree of vertical).")
    return (f"fields '{label}.tower_angles' {list(geom.tower_angles)}, '{label}.tower_tilt_radial' and "
            f"'{label}.tower_tilt_tangential'{': ' + flat if flat else ''}. Stand the towers upright and about "
            "120 degrees apart.")


def load_machine_spec(path_or_name) -> MachineSpec:
    """Load a MachineSpec from a TOML file, or a preset by name (e.g. ``"paper_like"``).

    Raises
    ------
    MachineSpecError
        The file is missing or not TOML (with line and column), or a field is wrong.
    """
    if isinstance(path_or_name, MachineSpec):
        return path_or_name
    s = str(path_or_name)
    if s in preset_names():
        text = resources.files("pkmcal.sim").joinpath("presets", f"{s}.toml").read_text(encoding="utf-8")
        return machine_spec_from_dict(tomllib.loads(text), source=f"preset '{s}'")
    path = Path(s)
    if path.is_dir():
        raise MachineSpecError(f"machine file '{path}' is a folder; give a machine TOML file or one of the presets: "
                               f"{', '.join(preset_names())}")
    if not path.is_file():
        close = difflib.get_close_matches(s, preset_names(), n=1)
        hint = f"did you mean the preset '{close[0]}'? " if close else ""
        raise MachineSpecError(f"machine file '{path}' not found; {hint}give a TOML file or one of the presets: "
                               f"{', '.join(preset_names())}")
    data = read_toml(path, MachineSpecError)
    if not data:
        # An empty file would silently be a perfect machine (every error term zero).
        raise MachineSpecError(f"{path}: the machine file is empty; start from a preset's file "
                               f"(pkmcal/sim/presets/, e.g. paper_like.toml) and change what differs")
    return machine_spec_from_dict(data, source=str(path))


def preset_names() -> list[str]:
    """Names of the machine presets shipped with pkmcal."""
    folder = resources.files("pkmcal.sim").joinpath("presets")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))
