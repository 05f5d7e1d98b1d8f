"""What the command line says when a user gives it a bad file or option (issue 12, the fuzz findings).

A missing input is named with the option that gave it (no raw ``[Errno 2]``), a library keyword is
named as the option the user typed (``--tolerance``, ``--home``, ``--dpi``), and an engraving job
file is checked field by field, naming the file and the field, before anything is written.
"""

from __future__ import annotations

import json

import pandas as pd
import pytest

from pkmcal.cli import main
from pkmcal.cli.main import option_message
from pkmcal.errormap import z_error_map
from pkmcal.workflow.calibration import z_compensation
from pkmcal.workspace import CircularGrid


@pytest.fixture(scope="module")
def comp_file(tmp_path_factory):
    grid = CircularGrid(130.0, 26.0)
    pts = grid.points
    rows = [{"phase": "datum", "point": 0, "reading": 5.0}] + \
        [{"phase": "scan", "point": i, "reading": 5.0 + 1e-4 * p[0]} for i, p in enumerate(pts)]
    emap = z_error_map(pd.DataFrame(rows), pts, meta={"grid": grid.to_dict()})
    path = tmp_path_factory.mktemp("comp") / "comp.json"
    z_compensation(emap, "cubic").save(path)
    return path


def run(capsys, argv):
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    return code, err


# ---------------------------------------------------------------- a missing input

def test_a_missing_map_is_named_with_its_option(tmp_path, capsys):
    src = tmp_path / "a.gcode"
    src.write_text("G1 X1 Y1 Z5\n")
    missing = tmp_path / "nope.json"
    for argv in (["compensate", src, "-o", tmp_path / "b.gcode", "--map", missing],
                 ["engrave", "gcode", "-o", tmp_path / "jobs", "--map", missing],
                 ["firmware", "export", "--map", missing, "--format", "rrf", "-o", tmp_path / "h.csv"]):
        code, err = run(capsys, argv)
        assert code == 2
        assert f"--map {missing}: no such file" in err and "Errno" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gcode"]


def test_a_missing_positional_input_is_named_as_the_argument(tmp_path, capsys):
    missing = tmp_path / "nope.csv"
    code, err = run(capsys, ["firmware", "import", missing, "-o", tmp_path / "m.csv"])
    assert code == 2 and f"{missing}" in err and "no such file" in err and "Errno" not in err, err


def test_a_folder_given_as_a_file_is_named(tmp_path, capsys, comp_file):
    src = tmp_path / "a.gcode"
    src.write_text("G1 X1 Y1 Z5\n")
    folder = tmp_path / "maps"
    folder.mkdir()
    for argv in (["compensate", src, "-o", tmp_path / "b.gcode", "--map", folder],
                 ["engrave", "gcode", "-o", tmp_path / "jobs", "--map", folder],
                 ["firmware", "export", "--map", folder, "--format", "rrf", "-o", tmp_path / "h.csv"]):
        code, err = run(capsys, argv)
        assert code == 2 and f"--map {folder}: a folder, not a file; give the file inside it" in err, err
        assert "Errno" not in err, err
    code, err = run(capsys, ["firmware", "import", folder, "-o", tmp_path / "m.csv"])
    assert code == 2 and f"{folder} (the file argument): a folder, not a file" in err, err
    assert err.startswith("pkmcal firmware import: error: "), err     # the whole command, as argparse names it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gcode", "maps"]


def test_a_job_without_moves_is_copied_with_a_warning(tmp_path, capsys, comp_file):
    src = tmp_path / "start.gcode"
    src.write_text("; start script\nM104 S200\n")
    out = tmp_path / "out.gcode"
    code = main(["compensate", str(src), "-o", str(out), "--map", str(comp_file)])
    err = capsys.readouterr().err
    assert code == 0 and out.exists()
    assert f"warning: {src} has no moves" in err, err
    assert "M104 S200" in out.read_text()


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    from pkmcal import __version__
    assert capsys.readouterr().out.strip() == f"pkmcal {__version__}"


# ---------------------------------------------------------------- options named as typed

def test_tolerance_and_home_are_named_as_the_options(tmp_path, capsys, comp_file):
    src = tmp_path / "a.gcode"
    src.write_text("G28\nG1 X1 Y1 Z5\n")
    code, err = run(capsys, ["compensate", src, "-o", tmp_path / "b.gcode", "--map", comp_file, "--tolerance", "0"])
    assert code == 2 and "--tolerance must be" in err, err
    code, err = run(capsys, ["compensate", src, "-o", tmp_path / "b.gcode", "--map", comp_file,
                             "--home", "0", "0", "nan"])
    assert code == 2 and "--home must be" in err and "home_position" not in err, err
    assert not (tmp_path / "b.gcode").exists()


@pytest.mark.parametrize("message, options, expected", [
    ("tolerance must be >= 0.0002, got 0", {"tolerance": "--tolerance"}, "--tolerance must be >= 0.0002, got 0"),
    ("home_position must be 3 numbers", {"home": "--home"}, "--home must be 3 numbers"),
    ("the dots are 2 mm apart: pass dpi=300, or check", {"dpi": "--dpi"},
     "the dots are 2 mm apart: pass --dpi 300, or check"),
    ("(0.1 to 1 mm at dpi=1200)", {"dpi": "--dpi"}, "(0.1 to 1 mm at --dpi 1200)"),
    ("pass rotate=180", {"rotate": "--rotate"}, "pass --rotate 180"),
    # a file's field, a coordinate, a word inside another, an option the command does not have: as they were
    ("rig.toml: field 'tolerance' must be a number", {"tolerance": "--tolerance"},
     "rig.toml: field 'tolerance' must be a number"),
    ("the move to z=5 is out of range", {"z": "--z"}, "the move to z=5 is out of range"),
    ("position_tolerance=0.005 allows it", {"tolerance": "--tolerance"}, "position_tolerance=0.005 allows it"),
    ("tolerance must be positive", {"spacing": "--spacing"}, "tolerance must be positive"),
])
def test_option_message(message, options, expected):
    assert option_message(message, options) == expected


# ---------------------------------------------------------------- engraving job files

JOB = {"spacing": 4.0, "radius": 127.49, "sheet": [297.0, 210.0], "margin": 10.0, "points": 2693, "z": 0.0,
       "map": None}


@pytest.mark.parametrize("field, value, words", [
    ("sheet", 5, ["'sheet'", "2 positive numbers"]),
    ("sheet", [297.0], ["'sheet'"]),
    ("sheet", ["297", "210"], ["'sheet'"]),
    ("spacing", "four", ["'spacing'", "'four'"]),
    ("spacing", 1e-9, ["'spacing'", "points"]),
    ("spacing", None, ["'spacing'"]),
    ("radius", -45, ["'radius'", "-45"]),
    ("radius", 2.0, ["radius"]),
    ("margin", -1, ["'margin'"]),
    ("margin", True, ["'margin'"]),
    ("points", 2.5, ["'points'"]),
    ("points", 12, ["12 grid points"]),
    ("z", "high", ["'z'"]),
    ("map", 5, ["'map'"]),
])
def test_a_bad_field_in_the_job_file_is_named_with_the_file(tmp_path, capsys, field, value, words):
    job = dict(JOB, **{field: value})
    path = tmp_path / "engraving_job.json"
    path.write_text(json.dumps(job))
    scan = tmp_path / "scan.png"
    scan.write_bytes(b"not read")
    code, err = run(capsys, ["engrave", "process", scan, "--dpi", "600", "--job", path, "-o", tmp_path / "res"])
    assert code == 2 and str(path) in err, err
    for w in words:
        assert w in err, (w, err)
    assert not (tmp_path / "res").exists()


@pytest.mark.parametrize("data", [b"\xff{}", b"[1, 2]", b"{", b""])
def test_a_job_file_that_is_not_a_json_object_is_named(tmp_path, capsys, data):
    path = tmp_path / "engraving_job.json"
    path.write_bytes(data)
    code, err = run(capsys, ["engrave", "process", tmp_path / "s.png", "--dpi", "600", "--job", path,
                             "-o", tmp_path / "res"])
    assert code == 2 and str(path) in err and "Traceback" not in err, err


def test_an_absurd_spacing_of_the_jobs_is_refused_before_the_grid_is_built(tmp_path, capsys):
    code, err = run(capsys, ["engrave", "gcode", "-o", tmp_path / "jobs", "--spacing", "1e-9"])
    assert code == 2 and "--spacing" in err and "points" in err, err
    assert not (tmp_path / "jobs").exists()
