"""Firmware z maps (pkmcal.export.firmware, pkmcal.studies.realmaps, ``pkmcal firmware``): formats, round trips, bad input."""

import datetime as dt
import json
import tracemalloc

import numpy as np
import pytest

from pkmcal.studies import realmaps
from pkmcal.cli import main
from pkmcal.compensation import Compensation, Region
from pkmcal.errormap import ErrorMap
from pkmcal.common.paths import OutputPathError
from pkmcal.export.firmware import (MAX_AXIS_NODES, MAX_MESH_NODES, FirmwareMapError, fitter_from_mesh,
                                    klipper_profiles, load_firmware_map, read_firmware_mesh, read_klipper_mesh,
                                    read_rrf_heightmap, write_klipper_mesh, write_rrf_heightmap)
from pkmcal.fitting import KlipperMeshFitter, PolynomialFitter
from pkmcal.workspace import CircularGrid

RRF_V2 = """RepRapFirmware height map file v2 generated at 2024-05-01 10:00, min error -0.050, max error 0.100
xmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum
-20.00,20.00,-10.00,10.00,-1.00,20.00,10.00,3,3
  0.100,  0.020,      0
 -0.050,  0.000,  0.030
  0.010,  0.040,  0.060
"""

KLIPPER_CFG = """[printer]
kinematics: delta

[bed_mesh]
speed: 50
mesh_radius: 20
round_probe_count: 5

[gcode_macro X]
gcode:
    G28
    [bed_mesh fake]

#*# <---------------------- SAVE_CONFIG ---------------------->
#*# DO NOT EDIT THIS BLOCK OR BELOW. The contents are auto-generated.
#*#
#*# [bed_mesh default]
#*# version = 1
#*# points =
#*# \t0.010000, 0.020000, 0.030000
#*# \t0.040000, 0.050000, 0.060000
#*# \t0.070000, 0.080000, 0.090000
#*# x_count = 3
#*# y_count = 3
#*# mesh_x_pps = 2
#*# mesh_y_pps = 2
#*# algo = lagrange
#*# tension = 0.2
#*# min_x = -10.0
#*# max_x = 10.0
#*# min_y = -10.0
#*# max_y = 10.0
#*#
#*# [bed_mesh other]
#*# version = 1
#*# points =
#*# \t-0.100000, 0.200000, 0.300000, 0.100000
#*# \t0.000000, 0.100000, 0.200000, 0.300000
#*# \t0.400000, 0.500000, 0.600000, 0.700000
#*# x_count = 4
#*# y_count = 3
#*# mesh_x_pps = 1
#*# mesh_y_pps = 0
#*# algo = lagrange
#*# tension = 0.2
#*# min_x = 0.0
#*# max_x = 30.0
#*# min_y = 0.0
#*# max_y = 20.0
"""


def write(tmp_path, text, name="map.txt"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def z_true(p):
    return 0.05 - 4e-4 * p[:, 0] + 2e-4 * p[:, 1] + 3e-6 * p[:, 0] * p[:, 1] - 2e-6 * p[:, 1] ** 2


@pytest.fixture
def comp():
    grid = CircularGrid(60.0, 5.0)
    p = grid.points[:, :2]
    return Compensation(z=PolynomialFitter(3).fit(p, z_true(p)), region=Region((0.0, 0.0), 60.0))


def z_map(grid, values):
    n = grid.size
    return ErrorMap("z", grid.points, values, np.zeros(n), np.ones(n, int), np.zeros(n, int),
                    np.full(n, "", dtype=object), {"grid": grid.to_dict()})


# -- RepRapFirmware reading ---------------------------------------------------------------------


def test_rrf_read_tells_bare_zero_from_probed_zero(tmp_path):
    m = read_rrf_heightmap(write(tmp_path, RRF_V2))
    assert m.format == "rrf" and m.shape == (3, 3)
    np.testing.assert_array_equal(m.x, [-20, 0, 20])
    np.testing.assert_array_equal(m.y, [-10, 0, 10])
    assert np.isnan(m.values[0, 2]) and m.flags[0, 2] == "unprobed"
    assert m.values[1, 1] == 0.0 and m.flags[1, 1] == ""
    assert m.values[2, 0] == 0.010 and m.params["label_version"] == 1
    e = m.to_error_map()
    assert e.direction == "z" and e.points.shape == (9, 3) and (e.points[:, 2] == 0).all()
    assert e.usable.sum() == 8 and not e.usable[2]  # index j * nx + i
    assert e.meta["firmware_value"][2] is None and e.meta["format"] == "rrf"


def test_rrf_other_label_lines_and_zero_outside_radius(tmp_path):
    old = ("RepRapFirmware height map file v1 generated at 2017-01-01 10:00\n"
           "xmin,xmax,ymin,ymax,radius,spacing,xnum,ynum\n"
           "0.00,10.00,0.00,10.00,-1.00,10.00,2,2\n0.1,0.2\n0.3,0.4\n")
    m = read_rrf_heightmap(write(tmp_path, old))
    assert m.params["label_version"] == 0 and m.params["yspacing"] == 10.0
    np.testing.assert_array_equal(m.values, [[0.1, 0.2], [0.3, 0.4]])
    new = ("RepRapFirmware height map file v2 generated at 2024-01-01 10:00\n"
           "axis0,axis1,min0,max0,min1,max1,radius,spacing0,spacing1,num0,num1\n"
           "X,Y,-30.00,30.00,-30.00,30.00,35.00,30.00,30.00,3,3\n"
           "  0.000,  0.010,  0.000\n  0.020,  0.030,  0.040\n      0,  0.050,      0\n")
    m = read_rrf_heightmap(write(tmp_path, new, "new.csv"))
    assert m.params["label_version"] == 2 and m.params["axes"] == ["X", "Y"]
    # 0.000 at a corner outside the radius is not a measurement (RRF never probes there) ...
    assert m.flags[0, 0] == "unprobed" and m.flags[0, 2] == "unprobed" and m.flags[2, 0] == "unprobed"
    assert m.to_error_map().usable.sum() == 5
    # ... but the firmware would use it as stored
    assert m.has_value[0, 0] and fitter_from_mesh(m).probed_[0, 0]


@pytest.mark.parametrize("text,line,match", [
    ("RRF height map\nxmin\n1\n", 1, "line 1 should start with"),
    ("", 1, "line 1 should start with"),
    ("RepRapFirmware height map file v2\nxmin,ymin\n0\n", 2, "unknown label line"),
    ("RepRapFirmware height map file v2\nxmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
     "0,10,0,10,-1,ten,10,2,2\n", 3, "parameter 'xspacing': 'ten' is not a number"),
    ("RepRapFirmware height map file v2\nxmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
     "0,10,0,10,-1,10,10\n", 3, "has 7 fields"),
    ("RepRapFirmware height map file v2\nxmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
     "0,10,0,10,-1,10,10,2.5,2\n", 3, "xnum must be a whole number"),
    ("RepRapFirmware height map file v2\naxis0,axis1,min0,max0,min1,max1,radius,spacing0,spacing1,num0,num1\n"
     "U,V,0,10,0,10,-1,10,10,2,2\n0.1,0.2\n0.3,0.4\n", 3, "axes U,V"),
    ("RepRapFirmware height map file v2\nxmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
     "0,10,0,10,-1,10,10,2,2\n0.1,0.2\n0.3\n", 5, "row 2 of 2 has 1 values, expected xnum = 2"),
    ("RepRapFirmware height map file v2\nxmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
     "0,10,0,10,-1,10,10,2,2\n0.1,0.2\n0.3,abc\n", 5, "row 2, column 2: 'abc' is not a number"),
    ("RepRapFirmware height map file v2\nxmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
     "0,10,0,10,-1,10,10,2,2\n0.1,nan\n0.3,0.4\n", 4, "row 1, column 2: 'nan' is not a finite number"),
    ("RepRapFirmware height map file v2\nxmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
     "0,10,0,10,-1,10,10,2,3\n0.1,0.2\n0.3,0.4\n", 5, "ends after 2 of 3 rows"),
    ("RepRapFirmware height map file v2\nxmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
     "0,10,0,10,-1,10,10,2,2\n0.1,0.2\n0.3,0.4\n0.5,0.6\n", 6, "unexpected text after the 2 rows"),
    ("RepRapFirmware height map file v2\nxmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
     "0,10,0,10,-1,10,10,2,2\n\n0.3,0.4\n", 4, "row 1 of 2 is empty"),
])
def test_rrf_bad_files_name_the_line(tmp_path, text, line, match):
    p = write(tmp_path, text, "heightmap.csv")
    with pytest.raises(FirmwareMapError, match=match) as ei:
        read_rrf_heightmap(p)
    assert ei.value.line == line and str(p) in str(ei.value) and f"line {line}" in str(ei.value)


def test_binary_and_non_utf8_files_are_refused(tmp_path):
    p = tmp_path / "heightmap.csv"
    p.write_bytes(b"RepRapFirmware height map file v2\x00\x01\x02")
    with pytest.raises(FirmwareMapError, match="binary file"):
        read_firmware_mesh(p)
    p.write_bytes(b"[bed_mesh x]\nversion = 1\n\xff\xfe\n")
    with pytest.raises(FirmwareMapError, match="not a UTF-8 text file") as ei:
        read_klipper_mesh(p)
    assert ei.value.line == 3
    with pytest.raises(FileNotFoundError):
        read_firmware_mesh(tmp_path / "missing.csv")
    with pytest.raises(FirmwareMapError, match="neither a RepRapFirmware"):
        read_firmware_mesh(write(tmp_path, "hello\n"))


# -- RepRapFirmware writing ---------------------------------------------------------------------


def test_rrf_round_trip_from_a_compensation(tmp_path, comp):
    when = dt.datetime(2024, 5, 1, 12, 30)
    out = tmp_path / "heightmap.csv"
    mesh = write_rrf_heightmap(out, comp, spacing=10.0, generated_at=when)
    lines = out.read_text().splitlines()
    assert lines[0].startswith("RepRapFirmware height map file v2 generated at 2024-05-01 12:30, min error ")
    assert lines[1] == "xmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum"
    assert lines[2] == "-60.00,60.00,-60.00,60.00,-1.00,10.00,10.00,13,13"
    assert len(lines) == 3 + 13 and all(len(r.split(",")) == 13 for r in lines[3:])
    back = read_rrf_heightmap(out)
    np.testing.assert_array_equal(back.values, mesh.values)
    np.testing.assert_array_equal(back.flags, mesh.flags)
    gx, gy = np.meshgrid(back.x, back.y)
    inside = np.hypot(gx, gy) <= 60.0 + 1e-9
    truth = comp.fitters["z"].predict(back.points).reshape(13, 13)
    assert np.abs(back.values[inside] - truth[inside]).max() <= 5e-4 + 1e-12
    assert (back.flags[~inside] == "unprobed").all() and np.isnan(back.values[~inside]).all()
    assert mesh.params["left_out"] == int((~inside).sum())
    # what RRF does with it: nodes as written, the corners from its plane
    f = fitter_from_mesh(out, edge_epsilon=0.0)
    np.testing.assert_allclose(f.predict(back.points)[inside.ravel()], back.values[inside], atol=1e-15)


def test_rrf_write_options(tmp_path, comp):
    mesh = write_rrf_heightmap(tmp_path / "a.csv", comp, radius=45.0, axis_labels=True, extrapolate=True)
    text = (tmp_path / "a.csv").read_text().splitlines()
    assert text[1].startswith("axis0,axis1") and text[2].startswith("X,Y,-60.00,60.00")
    assert mesh.shape == (21, 21) and mesh.params["xspacing"] == 6.0  # default: 21 nodes across
    gx, gy = np.meshgrid(mesh.x, mesh.y)
    np.testing.assert_array_equal(mesh.has_value, gx ** 2 + gy ** 2 < 45.0 ** 2)
    assert read_rrf_heightmap(tmp_path / "a.csv").params["radius"] == 45.0
    ext = write_rrf_heightmap(tmp_path / "b.csv", comp, spacing=12.0, extrapolate=True)
    assert ext.has_value.all()
    # default extents: nodes centred in the region, even when the spacing does not divide it
    big = Compensation(z=comp.fitters["z"], region=Region((0.0, 0.0), 127.49))
    c40 = write_rrf_heightmap(tmp_path / "d.csv", big, spacing=40.0)
    np.testing.assert_allclose(c40.x, np.arange(-120.0, 121.0, 40.0))
    d21 = write_rrf_heightmap(tmp_path / "e.csv", big)
    assert d21.shape == (21, 21) and d21.params["xspacing"] == 12.74
    np.testing.assert_allclose([d21.x[0], d21.x[-1], d21.y[10]], [-127.4, 127.4, 0.0], atol=1e-9)
    fz = comp.fitters["z"]
    rect = write_rrf_heightmap(tmp_path / "c.csv", fz, x_range=(0, 20), y_range=(-5, 5), spacing=(5, 2.5))
    assert rect.shape == (5, 5) and rect.has_value.all()
    np.testing.assert_allclose(rect.values.ravel(), np.round(fz.predict(rect.points), 3))


def test_rrf_write_from_an_error_map_uses_the_lattice(tmp_path):
    grid = CircularGrid(60.0, 5.0)
    emap = z_map(grid, z_true(grid.points))
    mesh = write_rrf_heightmap(tmp_path / "h.csv", emap)
    assert mesh.params["xspacing"] == 10.0  # 25 x 25 > 441 at 5 mm; 13 x 13 at 10 mm
    on = mesh.has_value
    np.testing.assert_allclose(mesh.values[on], np.round(z_true(mesh.points)[on.ravel()], 3), atol=1e-12)


@pytest.mark.parametrize("kwargs,match", [
    ({"spacing": 1.0}, "RepRapFirmware takes at most 41 per row"),
    ({"spacing": 0.04}, "below RepRapFirmware's minimum"),
    ({"spacing": 200.0}, "at least 2 per axis"),
    ({"radius": 0.5}, "radius must be a number >= 1"),
    ({"x_range": (5, 1), "y_range": (0, 1)}, "x_range must be two finite numbers"),
    ({"x_range": (100, 200), "y_range": (100, 200), "spacing": 20.0}, "no node of the mesh has a value"),
])
def test_rrf_write_bad_arguments(tmp_path, comp, kwargs, match):
    with pytest.raises(ValueError, match=match):
        write_rrf_heightmap(tmp_path / "x.csv", comp, **kwargs)
    assert not (tmp_path / "x.csv").exists()


def test_writers_refuse_sources_without_z(tmp_path, comp):
    grid = CircularGrid(20.0, 5.0)
    xmap = z_map(grid, np.zeros(grid.size))
    xmap.direction = "x"
    for writer in (write_rrf_heightmap, write_klipper_mesh):
        with pytest.raises(ValueError, match="x-y corrections go through G-code"):
            writer(tmp_path / "o", xmap)
        with pytest.raises(ValueError, match="no z map"):
            writer(tmp_path / "o", Compensation(x=comp.fitters["z"], region=comp.region))
        with pytest.raises(ValueError, match="bare Fitter has no extent"):
            writer(tmp_path / "o", comp.fitters["z"])
        with pytest.raises(ValueError, match="not fitted"):
            writer(tmp_path / "o", PolynomialFitter(3))
        with pytest.raises(TypeError, match="source must be"):
            writer(tmp_path / "o", {"z": 1})


# -- Klipper reading ----------------------------------------------------------------------------


def test_klipper_profiles_from_a_whole_printer_cfg(tmp_path):
    p = write(tmp_path, KLIPPER_CFG, "printer.cfg")
    assert klipper_profiles(p) == ["default", "other"]
    m = read_klipper_mesh(p)  # two profiles: 'default' is taken
    assert m.profile == "default" and m.shape == (3, 3)
    np.testing.assert_allclose(m.values, np.arange(1, 10).reshape(3, 3) / 100)
    np.testing.assert_array_equal(m.x, [-10, 0, 10])
    assert m.params["config"] == {"mesh_radius": "20", "round_probe_count": "5"}
    o = read_firmware_mesh(p, profile="other")
    assert o.shape == (3, 4) and o.params["mesh_y_pps"] == 0 and o.values[0, 0] == -0.1
    np.testing.assert_array_equal(o.y, [0, 10, 20])
    with pytest.raises(FirmwareMapError, match="no bed mesh profile 'nope'; the file has: default, other") as ei:
        read_klipper_mesh(p, "nope")
    assert ei.value.field == "profile"


def test_klipper_bare_block_and_profile_choice(tmp_path):
    other = KLIPPER_CFG[KLIPPER_CFG.index("#*# [bed_mesh other]"):]
    bare = "\n".join(ln[4:] for ln in other.splitlines())  # the block pasted without the SAVE_CONFIG prefix
    assert bare.startswith("[bed_mesh other]\nversion = 1\npoints =\n\t-0.1")
    m = read_klipper_mesh(write(tmp_path, bare))  # the only profile
    assert m.profile == "other" and m.values[0, 0] == -0.1 and m.shape == (3, 4)
    two = write(tmp_path, KLIPPER_CFG.replace("[bed_mesh default]", "[bed_mesh first]"), "two.cfg")
    with pytest.raises(FirmwareMapError, match="2 bed mesh profiles .first, other. and none is 'default'"):
        read_klipper_mesh(two)
    dup = write(tmp_path, KLIPPER_CFG.replace("[bed_mesh other]", "[bed_mesh default]"), "dup.cfg")
    with pytest.raises(FirmwareMapError, match="appears twice"):
        read_klipper_mesh(dup)
    with pytest.raises(FirmwareMapError, match="no Klipper bed mesh profile"):
        read_klipper_mesh(write(tmp_path, "[printer]\nkinematics: delta\n", "p.cfg"))
    with pytest.raises(FirmwareMapError, match="profile= applies to Klipper"):
        read_firmware_mesh(write(tmp_path, RRF_V2, "h.csv"), profile="default")


@pytest.mark.parametrize("old,new,field,match", [
    ("#*# x_count = 3\n", "", "x_count", "has no 'x_count' option"),
    ("#*# version = 1\n#*# points =\n#*# \t0.010000", "#*# version = 2\n#*# points =\n#*# \t0.010000",
     "version", "profile version 2"),
    ("#*# x_count = 3\n", "#*# x_count = 3.5\n", "x_count", "must be a whole number"),
    ("#*# x_count = 3\n", "#*# x_count = 4\n", "points", "row 1 of 3 has 3 values but x_count = 4"),
    ("#*# y_count = 3\n", "#*# y_count = 4\n", "points", "points has 3 rows but y_count = 4"),
    ("0.050000, 0.060000", "0.050000, x.06", None, "points row 2, column 3: 'x.06' is not a number"),
    ("#*# algo = lagrange\n#*# tension = 0.2\n#*# min_x = -10.0", "#*# algo = spline\n#*# tension = 0.2\n"
     "#*# min_x = -10.0", "algo", "unknown algo 'spline'"),
    ("#*# max_x = 10.0", "#*# max_x = -20.0", "max_x", "is not above min_x"),
    ("#*# mesh_x_pps = 2", "#*# mesh_x_pps = -1", "mesh_x_pps", "must be >= 0"),
])
def test_klipper_bad_profiles_name_the_field_and_line(tmp_path, old, new, field, match):
    assert old in KLIPPER_CFG
    text = KLIPPER_CFG.replace(old, new, 1)
    p = write(tmp_path, text, "printer.cfg")
    with pytest.raises(FirmwareMapError, match=match) as ei:
        read_klipper_mesh(p, "default")
    assert ei.value.field == field and ei.value.line is not None and str(p) in str(ei.value)
    assert f"line {ei.value.line}" in str(ei.value)


def test_klipper_round_bed_padding_is_detected_and_masked(tmp_path):
    # A 5 x 5 round bed of radius 20 at 10 mm: Klipper probes 13 points and pads the rows.
    x = np.linspace(-20, 20, 5)
    gx, gy = np.meshgrid(x, x)
    inside = np.hypot(gx, gy) <= 20 + 1e-9
    z = np.round(0.001 * gx + 0.002 * gy + 0.0001 * gx * gy, 6)
    pad = z.copy()
    for j in range(5):
        k = np.flatnonzero(inside[j])
        pad[j, :k[0]] = z[j, k[0]]
        pad[j, k[-1] + 1:] = z[j, k[-1]]
    rows = "\n".join("\t" + ", ".join(f"{v:.6f}" for v in r) for r in pad)
    block = (f"[bed_mesh default]\nversion = 1\npoints =\n{rows}\nx_count = 5\ny_count = 5\nmesh_x_pps = 2\n"
             "mesh_y_pps = 2\nalgo = lagrange\ntension = 0.2\nmin_x = -20.0\nmax_x = 20.0\nmin_y = -20.0\n"
             "max_y = 20.0\n")
    p = write(tmp_path, block, "round.cfg")
    m = read_klipper_mesh(p)
    np.testing.assert_array_equal(m.measured, inside)
    assert m.params["round_bed"] and m.params["radius"] == pytest.approx(20.0)
    e = load_firmware_map(p)
    assert e.usable.sum() == 13 and (e.flags[~inside.ravel()] == "padded").all()
    assert np.isnan(e.deviation[~inside.ravel()]).all() and (e.count[~inside.ravel()] == 0).all()
    assert e.meta["firmware_value"][0] == pad[0, 0]
    assert CircularGrid.from_dict(e.meta["grid"]).size == 13
    # the same pattern with one padded value changed is not Klipper's padding: all measured
    bad = write(tmp_path, block.replace(f"{pad[0, 0]:.6f}", "0.123456", 1), "bad.cfg")
    assert read_klipper_mesh(bad).measured.all() and not read_klipper_mesh(bad).params["round_bed"]
    assert read_klipper_mesh(p, round_bed=False).measured.all()
    zeros = "\n".join(["\t0.0, 0.0, 0.0, 0.0, 0.0"] * 5)
    flat = write(tmp_path, block.replace("points =\n" + rows, "points =\n" + zeros), "flat.cfg")
    assert read_klipper_mesh(flat).measured.all() and (read_klipper_mesh(flat).values == 0).all()
    forced = read_klipper_mesh(bad, round_bed=True)
    np.testing.assert_array_equal(forced.measured, inside)


# -- Klipper writing ----------------------------------------------------------------------------


def test_klipper_round_trip_from_a_compensation(tmp_path, comp):
    out = tmp_path / "pkmcal_mesh.cfg"
    mesh = write_klipper_mesh(out, comp, x_count=13)
    text = out.read_text()
    assert text.startswith("# pkmcal z compensation mesh for Klipper")
    assert "printer.cfg" in text.splitlines()[3] and "BED_MESH_PROFILE LOAD=pkmcal" in text
    assert "[bed_mesh pkmcal]" in text and "algo = bicubic" in text and "mesh_x_pps = 2" in text
    back = read_klipper_mesh(out, "pkmcal")
    np.testing.assert_array_equal(back.values, mesh.values)
    gx, gy = np.meshgrid(back.x, back.y)
    inside = np.hypot(gx, gy) <= 60 + 1e-9
    truth = comp.fitters["z"].predict(back.points).reshape(13, 13)
    assert np.abs(back.values[inside] - truth[inside]).max() <= 5e-7
    # outside the region: Klipper-style padding, recognised as such on reading
    np.testing.assert_array_equal(back.measured, inside)
    assert back.params["round_bed"]
    f = fitter_from_mesh(out)
    assert isinstance(f, KlipperMeshFitter) and f.algo_ == "bicubic" and f.pps_ == (2, 2)
    np.testing.assert_allclose(f.predict(back.points), back.values.ravel(), atol=1e-12)


def test_klipper_write_options(tmp_path, comp):
    m = write_klipper_mesh(tmp_path / "a.cfg", comp, profile="fine_mesh", x_count=5, y_count=4,
                           extrapolate=True, mesh_pps=0, save_config_prefix=True)
    lines = (tmp_path / "a.cfg").read_text().splitlines()
    body = [ln for ln in lines if not ln.startswith("# ")]
    assert body and all(ln.startswith("#*# ") for ln in body) and "#*# [bed_mesh fine_mesh]" in body
    # pps 0 is Klipper's direct lookup; the stored algo is one every Klipper version knows
    assert m.shape == (4, 5) and m.measured.all() and m.params["algo"] == "bicubic"
    assert "#*# mesh_x_pps = 0" in body and isinstance(fitter_from_mesh(m), KlipperMeshFitter)
    assert fitter_from_mesh(m).algo_ == "direct"
    small = write_klipper_mesh(tmp_path / "s.cfg", comp, x_count=3, y_count=5, mesh_pps=0)
    assert small.params["algo"] == "lagrange"
    r = write_klipper_mesh(tmp_path / "b.cfg", comp.fitters["z"], x_range=(-30, 30), y_range=(-30, 30),
                           x_count=7, radius=30.0, algo="bicubic", tension=0.5)
    gx, gy = np.meshgrid(r.x, r.y)
    np.testing.assert_array_equal(r.measured, np.hypot(gx, gy) <= 30 + 1e-9)
    assert r.params["tension"] == 0.5
    grid = CircularGrid(60.0, 5.0)
    e = write_klipper_mesh(tmp_path / "c.cfg", z_map(grid, z_true(grid.points)))
    assert e.shape == (25, 25)  # the map's 5 mm lattice, every other node (at most 41 per axis)
    on = e.measured.ravel()
    np.testing.assert_allclose(e.values.ravel()[on], np.round(z_true(e.points[on]), 6), atol=1e-12)


@pytest.mark.parametrize("kwargs,match", [
    ({"x_count": 2}, "whole number >= 3"),
    ({"x_count": 9, "algo": "lagrange"}, "at most 6 nodes per axis"),
    ({"x_count": 3, "y_count": 9, "algo": "bicubic"}, "refuses bicubic"),
    ({"algo": "direct"}, "algo must be 'lagrange' or 'bicubic'"),
    ({"profile": "bad]name"}, "profile must be a non-empty name"),
    ({"profile": ""}, "profile must be a non-empty name"),
    ({"profile": "two words"}, "takes one word"),
    ({"mesh_pps": (1, -2)}, "mesh_pps"),
    ({"radius": -3.0}, "radius must be a positive number"),
])
def test_klipper_write_bad_arguments(tmp_path, comp, kwargs, match):
    with pytest.raises(ValueError, match=match):
        write_klipper_mesh(tmp_path / "x.cfg", comp, **kwargs)
    assert not (tmp_path / "x.cfg").exists()


# -- the real CC0 maps ---------------------------------------------------------------------------


def run_count(row):
    """Distinct probed values in a padded row: the runs of copies at both ends count once."""
    a, b = 0, len(row) - 1
    while a < b and row[a + 1] == row[0]:
        a += 1
    while b > a and row[b - 1] == row[-1]:
        b -= 1
    return b - a + 1


def test_every_real_map_reads_with_its_padding_masked():
    names = realmaps.list_real_maps()
    assert len(names) == 8 and len(set(names)) == 8
    for name in names:
        e = realmaps.load_real_map(name)
        mesh = read_klipper_mesh(realmaps.real_map_path(name))
        ny, nx = mesh.shape
        assert e.direction == "z" and e.points.shape == (nx * ny, 3) and e.meta["real_map"] == name
        # an independent count of the probed points: the row structure of Klipper's padding
        expect = sum(run_count(r) for r in mesh.values)
        assert e.usable.sum() == expect, name
        assert mesh.params["round_bed"], name
        for j in range(ny):  # every masked node is a copy of its row's end value
            keep = np.flatnonzero(mesh.measured[j])
            assert (mesh.values[j, :keep[0]] == mesh.values[j, keep[0]]).all()
            assert (mesh.values[j, keep[-1] + 1:] == mesh.values[j, keep[-1]]).all()
        dev = e.deviation[e.usable]
        assert np.isfinite(dev).all() and np.abs(dev).max() < 0.5
        assert np.isnan(e.deviation[~e.usable]).all()
    counts = {n: int(realmaps.load_real_map(n).usable.sum()) for n in names}
    assert counts["flsun-v400_fzechert_default_613f830"] == 377
    assert counts["flsun-v400_fzechert_default_7f90929"] == 197
    assert counts["flsun-sr_cupsster_bed_mesh_60_2505a43"] == 81


def test_real_map_errors(monkeypatch, tmp_path):
    with pytest.raises(FileNotFoundError, match="no real map 'nope'.*flsun-sr_cupsster_default_2505a43"):
        realmaps.load_real_map("nope")
    monkeypatch.setattr(realmaps, "REAL_MAPS_DIR", tmp_path / "absent")
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "absent")):
        realmaps.list_real_maps()


# -- CLI ----------------------------------------------------------------------------------------


def test_cli_export_and_import(tmp_path, comp, capsys):
    comp.save(tmp_path / "cal.json")
    assert main(["firmware", "export", "--map", str(tmp_path / "cal.json"), "--format", "rrf",
                 "-o", str(tmp_path / "heightmap.csv"), "--spacing", "10"]) == 0
    out = capsys.readouterr().out
    assert "13 x 13 nodes" in out and "G29 S1" in out
    assert read_rrf_heightmap(tmp_path / "heightmap.csv").params["xspacing"] == 10.0
    assert main(["firmware", "export", "--map", str(tmp_path / "cal.json"), "--format", "klipper",
                 "-o", str(tmp_path / "mesh.cfg"), "--count", "9", "--profile", "cal"]) == 0
    assert "BED_MESH_PROFILE LOAD=cal" in capsys.readouterr().out
    assert klipper_profiles(tmp_path / "mesh.cfg") == ["cal"]
    assert main(["firmware", "import", str(tmp_path / "mesh.cfg"), "-o", str(tmp_path / "m.csv")]) == 0
    assert "9 x 9 nodes" in capsys.readouterr().out
    e = ErrorMap.load(tmp_path / "m.csv")
    ref = load_firmware_map(tmp_path / "mesh.cfg")
    np.testing.assert_array_equal(e.usable, ref.usable)
    np.testing.assert_allclose(e.deviation[e.usable], ref.deviation[ref.usable])
    assert set(e.flags) == {"", "padded"}
    side = json.loads((tmp_path / "m.csv.json").read_text())
    assert side["meta"]["format"] == "klipper" and side["meta"]["profile"] == "cal"
    real = realmaps.real_map_path("flsun-sr_danorder_default_337b126")
    assert main(["firmware", "import", str(real), "--profile", "default", "-o", str(tmp_path / "r.csv")]) == 0
    assert ErrorMap.load(tmp_path / "r.csv").usable.sum() == 49


def test_cli_errors_exit_2_with_the_reason(tmp_path, comp, capsys):
    comp.save(tmp_path / "cal.json")
    assert main(["firmware", "export", "--map", str(tmp_path / "cal.json"), "--format", "rrf",
                 "-o", str(tmp_path / "h.csv"), "--count", "9"]) == 2
    assert "--count" in capsys.readouterr().err
    assert main(["firmware", "export", "--map", str(tmp_path / "cal.json"), "--format", "klipper",
                 "-o", str(tmp_path / "h.cfg"), "--spacing", "9"]) == 2
    assert "--spacing" in capsys.readouterr().err
    real = realmaps.real_map_path("flsun-sr_cupsster_default_2505a43")
    assert main(["firmware", "import", str(real), "--profile", "nope", "-o", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert "no bed mesh profile 'nope'" in err and "default" in err and str(real) in err
    assert main(["firmware", "export", "--map", str(tmp_path / "missing.json"), "--format", "rrf",
                 "-o", str(tmp_path / "h.csv")]) == 2
    assert "missing.json" in capsys.readouterr().err


# -- sizes, inconsistent maps and broken sources (issue 12) ------------------------------------------

RRF_HEAD = "RepRapFirmware height map file v2 generated at 2024-05-01 10:00\n"
RRF_LABELS = ("xmin,xmax,ymin,ymax,radius,spacing,xnum,ynum",
              "xmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum",
              "axis0,axis1,min0,max0,min1,max1,radius,spacing0,spacing1,num0,num1")


def rrf_text(version, xmin, xmax, ymin, ymax, sx, sy, nx, ny, rows=None):
    params = {0: f"{xmin},{xmax},{ymin},{ymax},-1,{sx},{nx},{ny}",
              1: f"{xmin},{xmax},{ymin},{ymax},-1,{sx},{sy},{nx},{ny}",
              2: f"X,Y,{xmin},{xmax},{ymin},{ymax},-1,{sx},{sy},{nx},{ny}"}[version]
    if rows is None:
        rows = [",".join(["0.100"] * int(min(nx, 50)))] * int(min(ny, 50))
    return RRF_HEAD + RRF_LABELS[version] + "\n" + params + "\n" + "\n".join(rows) + "\n"


def peak_mib(fn, *args, **kwargs):
    """Largest memory allocated [MiB] while ``fn`` runs, and the exception it raised."""
    tracemalloc.start()
    try:
        fn(*args, **kwargs)
        exc = None
    except Exception as e:  # noqa: BLE001 - returned to the test
        exc = e
    peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    return peak, exc


@pytest.mark.parametrize("nx,ny,match", [(10 ** 6, 10 ** 6, "more than pkmcal reads"),
                                         (10 ** 8, 3, "more than pkmcal reads"),
                                         (3, 10 ** 8, "more than pkmcal reads"),
                                         (1001, 1001, "more than pkmcal reads"),
                                         (3, 5000, "ends after 3 of 5000 rows")])
def test_rrf_declared_size_is_checked_before_anything_is_allocated(tmp_path, nx, ny, match):
    text = rrf_text(1, 0, 10 * (nx - 1), 0, 10 * (ny - 1), 10, 10, nx, ny, rows=["0.1,0.2,0.3"] * 3)
    p = write(tmp_path, text, "heightmap.csv")
    peak, exc = peak_mib(read_rrf_heightmap, p)
    assert isinstance(exc, FirmwareMapError) and match in str(exc) and exc.line == (3 if "more" in match else 6)
    assert peak < 20


@pytest.mark.parametrize("version", [0, 1, 2])
@pytest.mark.parametrize("params,field", [
    ((0, 200, 0, 20, 10, 10, 3, 3), "max0"),         # the example of the issue: xmax far beyond xnum
    ((0, 15, 0, 20, 10, 10, 3, 3), "max0"),          # short of the last node
    ((0, 20, 0, 200, 10, 10, 3, 3), "max1"),
    ((0, 20, 0, 5, 10, 10, 3, 3), "max1"),
    ((20, 0, 0, 20, 10, 10, 3, 3), "max0"),          # min above max
    ((0, 20, 0, 20, 6, 10, 3, 3), "max0")])          # RRF would count 4 nodes with this spacing
def test_rrf_inconsistent_extent_is_refused_naming_the_field(tmp_path, version, params, field):
    xmin, xmax, ymin, ymax, sx, sy, nx, ny = params
    if version == 0:
        sy = sx
        if field == "max1" and params[5] != params[4]:
            return
    text = rrf_text(version, xmin, xmax, ymin, ymax, sx, sy, nx, ny, rows=["0.1,0.2,0.3"] * 3)
    name = {0: {"max0": "xmax", "max1": "ymax"}, 1: {"max0": "xmax", "max1": "ymax"},
            2: {"max0": "max0", "max1": "max1"}}[version][field]
    with pytest.raises(FirmwareMapError, match="RepRapFirmware counts the nodes") as ei:
        read_rrf_heightmap(write(tmp_path, text, "heightmap.csv"))
    assert ei.value.field == name and ei.value.line == 3 and f"fix {name}" in str(ei.value)


def test_rrf_extent_beyond_the_last_node_within_a_spacing_is_read_as_rrf_does(tmp_path):
    # RRF counts int((max - min) / spacing) + 1 nodes: a max between two nodes is consistent.
    text = rrf_text(1, 0, 25, 0, 20, 10, 10, 3, 3, rows=["0.1,0.2,0.3"] * 3)
    assert read_rrf_heightmap(write(tmp_path, text, "heightmap.csv")).shape == (3, 3)


@pytest.mark.parametrize("nx,ny", [(10 ** 12, 3), (3, 10 ** 12), (2000, 2000)])
def test_klipper_declared_size_is_checked_before_anything_is_allocated(tmp_path, nx, ny):
    text = KLIPPER_CFG.replace("#*# x_count = 3", f"#*# x_count = {nx}").replace("#*# y_count = 3",
                                                                                 f"#*# y_count = {ny}")
    p = write(tmp_path, text, "printer.cfg")
    peak, exc = peak_mib(read_klipper_mesh, p, "default")
    assert isinstance(exc, FirmwareMapError) and exc.field in ("x_count", "points") and peak < 20


@pytest.mark.parametrize("kwargs,match", [({"x_count": 100_000}, "at most"), ({"y_count": 10 ** 9}, "at most"),
                                          ({"x_count": MAX_AXIS_NODES + 1}, "at most")])
def test_klipper_export_counts_are_bounded_before_allocating(tmp_path, comp, kwargs, match):
    peak, exc = peak_mib(write_klipper_mesh, tmp_path / "m.cfg", comp, **kwargs)
    assert isinstance(exc, ValueError) and match in str(exc) and peak < 20
    assert not (tmp_path / "m.cfg").exists()


@pytest.mark.parametrize("max_points", [0, -1, 3, 2.5, MAX_MESH_NODES + 1, True])
def test_rrf_export_max_points_is_checked(tmp_path, comp, max_points):
    with pytest.raises(ValueError, match="max_points"):
        write_rrf_heightmap(tmp_path / "h.csv", comp, max_points=max_points)


@pytest.mark.parametrize("argv,match", [(["--format", "rrf", "--max-points", "0"], "--max-points"),
                                        (["--format", "rrf", "--max-points", "-5"], "--max-points"),
                                        (["--format", "klipper", "--count", "100000"], "--count"),
                                        (["--format", "klipper", "--count", "2"], "--count")])
def test_cli_export_sizes_are_checked_not_replaced(tmp_path, comp, capsys, argv, match):
    comp.save(tmp_path / "cal.json")
    assert main(["firmware", "export", "--map", str(tmp_path / "cal.json"), "-o", str(tmp_path / "out"), *argv]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err and not (tmp_path / "out").exists()


@pytest.mark.parametrize("writer", [write_rrf_heightmap, write_klipper_mesh])
def test_writers_refuse_a_folder(tmp_path, comp, writer):
    with pytest.raises(OutputPathError, match="existing folder"):
        writer(tmp_path, comp)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")      # numpy's, from evaluating inf coefficients
@pytest.mark.parametrize("writer", [write_rrf_heightmap, write_klipper_mesh])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_broken_compensation_is_named_as_such(tmp_path, comp, writer, bad):
    d = comp.to_dict()
    d["fitters"]["z"]["coefficients"][1] = bad
    broken = Compensation.from_dict(d)
    with pytest.raises(ValueError, match="NaN or infinite coefficients") as ei:
        writer(tmp_path / "m.out", broken)
    assert "no node of the mesh has a value" not in str(ei.value)
    assert not (tmp_path / "m.out").exists()


def test_cli_a_broken_compensation_names_its_file(tmp_path, comp, capsys):
    d = comp.to_dict()
    d["fitters"]["z"]["coefficients"][0] = float("nan")
    (tmp_path / "bad.json").write_text(json.dumps(d))
    for fmt in ("rrf", "klipper"):
        assert main(["firmware", "export", "--map", str(tmp_path / "bad.json"), "--format", fmt,
                     "-o", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert "bad.json" in err and "NaN or infinite" in err and not (tmp_path / "out").exists()


@pytest.mark.parametrize("text", [
    rrf_text(1, 0, 20, 0, 20, 10, 10, 3, 3, rows=["0,0,0"] * 3),                  # every node unprobed
    rrf_text(1, 0, 20, 0, 20, 10, 10, 3, 3, rows=["      0,      0,      0"] * 3),  # as RRF writes them
    rrf_text(2, -20, 20, -20, 20, 20, 20, 3, 3, rows=["0,0,0"] * 3)])
def test_cli_import_of_a_map_without_measurements_writes_nothing(tmp_path, capsys, text):
    p = write(tmp_path, text, "heightmap.csv")
    before = p.read_bytes()
    assert main(["firmware", "import", str(p), "-o", str(tmp_path / "z.csv")]) == 2
    err = capsys.readouterr().err
    assert "none of the 3 x 3 nodes" in err and str(p) in err and "zero-size" not in err
    assert not (tmp_path / "z.csv").exists() and not (tmp_path / "z.csv.json").exists()
    assert p.read_bytes() == before


def test_rrf_export_from_a_fine_error_map_finds_its_spacing_quickly(tmp_path):
    """The node spacing search starts where a row can first fit: a fine lattice gives the same map."""
    grid = CircularGrid(60.0, 0.5)
    emap = z_map(grid, z_true(grid.points[:, :2]))
    mesh = write_rrf_heightmap(tmp_path / "h.csv", emap)
    assert mesh.shape[1] <= 41 and mesh.params["xspacing"] >= 3.0
