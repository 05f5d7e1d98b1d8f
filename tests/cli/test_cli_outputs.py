"""Every command that writes a file from an input refuses to write over that input, by any path.

The family: ``compensate``, ``firmware import``, ``firmware export``, ``engrave gcode``,
``engrave process`` (and ``board``, which reads no file, for the folder rule). For each, the
output is made the input by the same path, by a path through ``..``, by a symbolic link and by
a hard link: the command exits 2 naming both, and the input's bytes are unchanged. An
existing folder given as an output file, and a full disk, are refused with the output named.
"""

import errno
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from pkmcal.cli import main
from pkmcal.compensation import Compensation, Region
from pkmcal.export.firmware import read_firmware_mesh, write_rrf_heightmap
from pkmcal.fitting import PolynomialFitter

KLIPPER = Path(__file__).resolve().parents[2] / "data" / "heightmaps" / "flsun-sr_cupsster_default_2505a43.cfg"


def _compensation() -> Compensation:
    g = np.stack(np.meshgrid(np.linspace(-60, 60, 7), np.linspace(-60, 60, 7)), -1).reshape(-1, 2)
    fit = PolynomialFitter(degree=1).fit
    return Compensation(x=fit(g, 0.1 + 1e-3 * g[:, 0]), y=fit(g, -0.1 + 1e-3 * g[:, 1]),
                        z=fit(g, 0.05 + 1e-3 * g[:, 0]), region=Region((0.0, 0.0), 60.0))


def _inputs(d: Path) -> dict:
    """Valid input files of every kind, in folder ``d``."""
    d.mkdir(parents=True, exist_ok=True)
    comp = _compensation()
    comp.save(d / "cal.json")
    write_rrf_heightmap(d / "heightmap.csv", comp)
    shutil.copy(KLIPPER, d / "printer.cfg")
    read_firmware_mesh(d / "printer.cfg").to_error_map().save(d / "zmap.csv")
    (d / "job.gcode").write_text("G1 X0 Y0 Z1\nG1 X10 Y10\n")
    (d / "scan.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really an image")
    (d / "engraving_job.json").write_text('{"spacing": 4, "radius": 40, "sheet": [120, 100], "margin": 5}')
    return {name: d / name for name in ("cal.json", "heightmap.csv", "printer.cfg", "zmap.csv", "zmap.csv.json",
                                        "job.gcode", "scan.png", "engraving_job.json")}


# (command, the input that is overwritten, the name of the output inside the output folder or None for
# a file output, argv from (inputs, output)); the output is made to be the victim input.
CASES = {
    "firmware import rrf": ("heightmap.csv", None,
                            lambda i, o: ["firmware", "import", str(i["heightmap.csv"]), "-o", str(o)]),
    "firmware import klipper": ("printer.cfg", None,
                                lambda i, o: ["firmware", "import", str(i["printer.cfg"]), "-o", str(o)]),
    "firmware import, sidecar": ("printer.cfg", ".json",
                                 lambda i, o: ["firmware", "import", str(i["printer.cfg"]), "-o", str(o)]),
    "firmware export rrf": ("cal.json", None,
                            lambda i, o: ["firmware", "export", "--map", str(i["cal.json"]), "--format", "rrf",
                                          "-o", str(o)]),
    "firmware export klipper": ("cal.json", None,
                                lambda i, o: ["firmware", "export", "--map", str(i["cal.json"]), "--format",
                                              "klipper", "-o", str(o)]),
    "firmware export, error map sidecar": ("zmap.csv.json", None,
                                           lambda i, o: ["firmware", "export", "--map", str(i["zmap.csv"]),
                                                         "--format", "rrf", "-o", str(o)]),
    "compensate, the job": ("job.gcode", None,
                            lambda i, o: ["compensate", str(i["job.gcode"]), "-o", str(o), "--map",
                                          str(i["cal.json"])]),
    "compensate, the map": ("cal.json", None,
                            lambda i, o: ["compensate", str(i["job.gcode"]), "-o", str(o), "--map",
                                          str(i["cal.json"])]),
    "engrave gcode, the map": ("cal.json", "engraving_compensated.gcode",
                               lambda i, o: ["engrave", "gcode", "-o", str(o), "--map", str(i["cal.json"]),
                                             "--radius", "40", "--sheet", "120", "100", "--margin", "5"]),
    "engrave gcode, job file": ("cal.json", "engraving_job.json",
                                lambda i, o: ["engrave", "gcode", "-o", str(o), "--map", str(i["cal.json"]),
                                              "--radius", "40", "--sheet", "120", "100", "--margin", "5"]),
    "engrave process, the scan": ("scan.png", "figure_8.png",
                                  lambda i, o: ["engrave", "process", str(i["scan.png"]), "--dpi", "300", "--job",
                                                str(i["engraving_job.json"]), "-o", str(o)]),
    "engrave process, the job": ("engraving_job.json", "engraving_before_x.csv",
                                 lambda i, o: ["engrave", "process", str(i["scan.png"]), "--dpi", "300", "--job",
                                               str(i["engraving_job.json"]), "-o", str(o)]),
}


def _victim_output(tmp_path: Path, inputs: dict, victim: str, inner: str | None, how: str) -> Path:
    """The ``-o`` path that makes the command write over the victim input, ``how``.

    ``inner`` None: the output file is the victim; ``".json"``: the output's sidecar
    ``<output>.json`` is; a file name: the file of that name that the command writes into its
    output folder is.
    """
    if inner is None:
        out, written = tmp_path / "result", tmp_path / "result"
    elif inner == ".json":
        out, written = tmp_path / "result.csv", tmp_path / "result.csv.json"
    else:
        out = tmp_path / "out"
        out.mkdir()
        written = out / inner
    target = inputs[victim]
    if inner is None and how == "same path":
        return target
    if inner is None and how == "dotted path":
        return target.parent / "nowhere" / ".." / target.name
    if how in ("same path", "dotted path"):
        os.replace(target, written)            # the input lives where the command writes
        inputs[victim] = written
        if how == "dotted path":
            return out.parent / "nowhere" / ".." / out.name
        return out
    if how == "symbolic link":
        written.symlink_to(target)
    else:
        os.link(target, written)
    return out


@pytest.mark.parametrize("how", ["same path", "dotted path", "symbolic link", "hard link"])
@pytest.mark.parametrize("case", list(CASES))
def test_a_command_never_writes_over_its_input(tmp_path, capsys, case, how):
    victim, inner, argv = CASES[case]
    inputs = _inputs(tmp_path / "in")
    out = _victim_output(tmp_path, inputs, victim, inner, how)
    before = {k: p.read_bytes() for k, p in inputs.items()}
    assert main(argv(inputs, out)) == 2
    err = capsys.readouterr().err
    assert "is the input file" in err, err
    assert "Traceback" not in err
    for k, p in inputs.items():
        assert p.read_bytes() == before[k], k
    leftovers = [p for p in tmp_path.rglob("*.tmp")]
    assert not leftovers


FILE_OUTPUTS = {
    "compensate": lambda i, o: ["compensate", str(i["job.gcode"]), "-o", str(o), "--map", str(i["cal.json"])],
    "firmware import": lambda i, o: ["firmware", "import", str(i["heightmap.csv"]), "-o", str(o)],
    "firmware export rrf": lambda i, o: ["firmware", "export", "--map", str(i["cal.json"]), "--format", "rrf",
                                         "-o", str(o)],
    "firmware export klipper": lambda i, o: ["firmware", "export", "--map", str(i["cal.json"]), "--format",
                                             "klipper", "-o", str(o)],
    "board": lambda i, o: ["board", "--square", "20", "-o", str(o)],
}


@pytest.mark.parametrize("case", list(FILE_OUTPUTS))
def test_an_existing_folder_is_not_an_output_file(tmp_path, capsys, case):
    inputs = _inputs(tmp_path / "in")
    folder = tmp_path / "folder"
    folder.mkdir()
    assert main(FILE_OUTPUTS[case](inputs, folder)) == 2
    err = capsys.readouterr().err
    assert f"{folder}: the" in err and "is an existing folder" in err and "Traceback" not in err
    assert list(folder.iterdir()) == []


@pytest.mark.parametrize("argv", [
    ["engrave", "gcode", "--radius", "40", "--sheet", "120", "100", "--margin", "5", "-o"],
    ["engrave", "process", "scan.png", "--dpi", "300", "--job", "engraving_job.json", "-o"]])
def test_an_existing_file_is_not_an_output_folder(tmp_path, capsys, argv, monkeypatch):
    inputs = _inputs(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert main(argv + [str(inputs["job.gcode"])]) == 2
    err = capsys.readouterr().err
    assert "names an existing file" in err and str(inputs["job.gcode"]) in err


def _fill_the_disk(monkeypatch):
    """From now on every fsync fails as on a full disk (a delayed write error shows there)."""
    def fsync(fd):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "fsync", fsync)


@pytest.mark.parametrize("case", list(FILE_OUTPUTS) + ["engrave gcode"])
def test_a_full_disk_names_the_output_and_leaves_nothing(tmp_path, capsys, case, monkeypatch):
    inputs = _inputs(tmp_path / "in")
    before = {k: p.read_bytes() for k, p in inputs.items()}
    _fill_the_disk(monkeypatch)
    if case == "engrave gcode":
        out = tmp_path / "jobs"
        argv = ["engrave", "gcode", "-o", str(out), "--radius", "40", "--sheet", "120", "100", "--margin", "5"]
    else:
        out = tmp_path / "result.out"
        argv = FILE_OUTPUTS[case](inputs, out)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "No space left on device" in err and "was not written" in err, err
    assert str(inputs["job.gcode"]) not in err and "Traceback" not in err
    assert not out.exists() or (out.is_dir() and not any(out.iterdir()))
    assert not list(tmp_path.rglob("*.tmp"))
    assert {k: p.read_bytes() for k, p in inputs.items()} == before
