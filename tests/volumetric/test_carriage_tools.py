"""The carriage-space scheme's tool path: offsets, the effector rotation and ``with_tool``, against the twin.

The twin is paper_like with its rod-pair differences (the effector turns by up to ~0.05 deg) and the
laser pointer clipped 30 mm beside the tool axis: the x-y maps are of the laser's spot, the z maps of
the indicator's tip, each the tool's true position less its offset (as a datum takes the offset out),
plus noise. The truth for a tool is the oracle's exact inverse for that tool.
"""

import dataclasses

import numpy as np
import pytest

from pkmcal.errormap import ErrorMap
from pkmcal.sim.oracle import OracleCompensation
from pkmcal.sim.spec import load_machine_spec
from pkmcal.sim.towers import ToolOffsets
from pkmcal.sim.world import SimWorld
from pkmcal.volumetric import PlaneMaps, load_volumetric
from pkmcal.volumetric.carriage import CarriageCompensation, CarriageModel, fit_carriage
from pkmcal.workspace import CircularGrid

NOISE = (0.002, 0.001)        # x-y and z [mm]
LASER = (28.0, -12.0, 0.0)    # [mm] from the reference TCP
WORK = (0.0, 0.0, -20.0)


@pytest.fixture(scope="module")
def twin():
    base = load_machine_spec("paper_like")
    spec = dataclasses.replace(base, tools=ToolOffsets(laser=LASER, indicator=base.tools.indicator, work=WORK,
                                                        effector_center=base.tools.effector_center))
    world = SimWorld(spec)
    offsets = {t: spec.tool_offset(t) for t in ("laser", "indicator", "work")}
    oracles = {t: OracleCompensation(world, tool=t, datum=None) for t in (None, "laser", "indicator", "work")}
    return world, offsets, oracles


def _plane(twin, h, rng):
    world, off, orc = twin
    g = CircularGrid(127.49, 10.0, z=h)
    pts = g.points
    n = len(pts)
    xy = orc["laser"].physical_from_command(pts) - off["laser"]
    z = orc["indicator"].physical_from_command(pts) - off["indicator"]
    maps = {}
    for j, d in enumerate("xyz"):
        phys = (z if d == "z" else xy)[:, j] + rng.normal(0.0, NOISE[d == "z"], n)
        maps[d] = ErrorMap(d, pts, pts[:, j] - phys, np.zeros(n), np.ones(n, int), np.zeros(n, int),
                           np.full(n, "", dtype=object), {"grid": g.to_dict(), "source": f"{d} map at z = {h:g}"})
    return PlaneMaps(h, **maps)


@pytest.fixture(scope="module")
def comp(twin):
    world, off, _ = twin
    rng = np.random.default_rng(21)
    tools = {**off, "effector_center": world.spec.tools.effector_center}
    return fit_carriage([_plane(twin, h, rng) for h in (0.0, 100.0, 200.0)], world.spec.nominal, tools=tools)


def _targets(h, n=300, seed=0):
    rng = np.random.default_rng(seed)
    r, a = 120.0 * np.sqrt(rng.uniform(size=n)), rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), np.full(n, float(h))])


def test_fit_takes_the_tools(comp):
    assert comp.tool == "work"                     # the working tool when one is given
    assert comp.model.pair_difference is not None  # the laser is off the pivot: the rotation is fitted
    assert set(comp.tools) == {"laser", "indicator", "work"}
    with pytest.raises(ValueError, match="not among the tools"):
        comp.with_tool("spindle")


@pytest.mark.parametrize("h", [0.0, 100.0, 200.0])
def test_tools_against_truth(comp, twin, h):
    """x-y of the laser and z of the indicator, what the maps measured, to their noise; the tools not
    measured within the lever of a rotation no map sees (the rod-pair differences' tolerance)."""
    _, off, orc = twin
    t = _targets(h, seed=int(h))
    # the indicator at the top plane to 0.0025 mm: that plane's height error is fitted with the plate's
    # tolerance as its prior and only weakly told from the towers' upper ends (test_carriage.py)
    for tool, axes, tol in (("laser", [0, 1], 0.003), ("indicator", [2], 0.0015 if h < 200 else 0.0025),
                            ("work", [0, 1, 2], 0.01), (None, [0, 1, 2], 0.01)):
        got = comp.with_tool(tool).command_from_physical(t)
        truth = orc[tool].command_from_physical(t + (off[tool] if tool else 0.0))
        err = np.abs(got - truth)[:, axes].mean(axis=0)
        assert (err < tol).all(), (tool, h, err)


def test_with_tool_turns_the_lever(comp):
    """With the twin's rod-pair differences put into the fitted model (a rotation of ~0.02 deg), each
    tool's command is the inverse of the fitted map for that tool, and the tools' commands differ by
    the rotation's lever."""
    d = comp.model.to_dict()
    d["pair_difference"] = [0.027, -0.018, 0.013]
    model = CarriageModel.from_dict(d, comp.volume.region, "test")
    turned = CarriageCompensation(model, comp.volume, comp.planes, comp.meta, tools=comp.tools, tool="work")
    t = _targets(100.0, n=2000, seed=5)
    cmds = {}
    for tool in (None, "laser", "work"):
        c = turned.with_tool(tool)
        assert c.model is model and c.tool == tool
        cmds[tool] = c.command_from_physical(t)
        assert np.abs(model.physical_from_command(cmds[tool], c.tool_offset) - t).max() < 2e-5
        assert np.abs(cmds[tool] - c.command_by_iteration(t)).max() < 2e-5
    # the laser 30 mm beside the pivot's axis moves by some ten micrometres with the turn
    _, omega, _ = model.pose(cmds["laser"])
    shift = np.cross(omega, np.asarray(turned.tools["laser"]))
    assert np.abs(shift).max() > 0.005
    # (within the deviation's gradient times it: a few per cent)
    np.testing.assert_allclose(cmds["laser"] - cmds[None], -shift, atol=0.05 * np.abs(shift).max())


def test_tool_survives_the_file(comp, tmp_path):
    path = tmp_path / "carriage.json"
    laser = comp.with_tool("laser")
    laser.save(path)
    back = load_volumetric(path)
    assert back.tool == "laser" and back.tools == laser.tools
    t = _targets(50.0, seed=9)
    np.testing.assert_array_equal(back.command_from_physical(t), laser.command_from_physical(t))
