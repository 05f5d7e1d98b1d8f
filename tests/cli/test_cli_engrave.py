"""``pkmcal engrave gcode`` and ``pkmcal engrave process``: the engraving verification for a real machine,
exercised end to end on the simulator: the written G-code file runs on the simulated machine
(pkmcal.export.gcode.run_gcode), the simulated scanner scans the sheet, the CLI processes the scan."""

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from pkmcal.cli import main
from pkmcal.compensation import Compensation, Region
from pkmcal.drivers import open_sim_rig
from pkmcal.fitting import PolynomialFitter
from pkmcal.export.gcode import run_gcode
from pkmcal.sim.engrave import SheetSpec, burn_marks
from pkmcal.sim.scanner import ScannerSpec, scan_sheet

SHEET = SheetSpec(size=(120.0, 100.0), offset=(1.5, -1.0), rotation=0.4)
SCANNER = ScannerSpec(dpi=300, area=(100.0, 120.0))
JOB = ["--radius", "45", "--sheet", "120", "100", "--margin", "5"]


def _scan_of(job_file, seed=3):
    rig = open_sim_rig("paper_like", seed=seed)
    run_gcode(rig.machine, job_file.read_text().splitlines())
    marks = burn_marks(rig.world.burns, SHEET, rng=np.random.default_rng(0))
    image, _ = scan_sheet(SHEET, marks, SCANNER, np.random.default_rng(1))
    return image


@pytest.fixture(scope="module")
def jobs(tmp_path_factory):
    out = tmp_path_factory.mktemp("engrave")
    g = np.stack(np.meshgrid(np.linspace(-60, 60, 13), np.linspace(-60, 60, 13)), -1).reshape(-1, 2)
    comp = Compensation(x=PolynomialFitter(degree=1).fit(g, 0.2 + 1e-3 * g[:, 0]),
                        y=PolynomialFitter(degree=1).fit(g, -0.1 + 2e-3 * g[:, 1]), region=Region((0, 0), 60.0))
    comp.save(out / "cal.json")
    assert main(["engrave", "gcode", "-o", str(out / "jobs"), "--map", str(out / "cal.json"), *JOB]) == 0
    return out


def test_gcode_writes_both_jobs_and_the_job_file(jobs, capsys):
    d = jobs / "jobs"
    job = json.loads((d / "engraving_job.json").read_text())
    assert job["points"] == 401 and job["spacing"] == 4.0 and job["map"].endswith("cal.json")
    plain = (d / "engraving_uncompensated.gcode").read_text()
    comp = (d / "engraving_compensated.gcode").read_text()
    assert "compensated: no" in plain and "compensated: yes" in comp
    assert plain.count("G4 P") == comp.count("G4 P") == 401 + 3


def test_process_a_scan_of_the_engraved_job(jobs, capsys):
    d = jobs / "jobs"
    cv2.imwrite(str(jobs / "before.png"), _scan_of(d / "engraving_uncompensated.gcode"))
    capsys.readouterr()
    assert main(["engrave", "process", str(jobs / "before.png"), "--dpi", "300", "--job",
                 str(d / "engraving_job.json"), "-o", str(jobs / "res")]) == 0
    assert "401 points found (0 missing, 0 extra)" in capsys.readouterr().out
    rows = pd.read_csv(jobs / "res" / "engraving_before_table2.csv")
    assert rows["setup"].tolist() == ["engraving", "engraving"] and (rows["stage"] == "before").all()
    assert (rows["mean_abs"] > 0.1).all()          # paper_like, uncompensated: a few tenths of a mm here
    assert (jobs / "res" / "figure_8.png").is_file() and (jobs / "res" / "engraving_before_x.csv").is_file()


def test_upside_down_scan_is_refused_then_accepted_with_rotate(jobs, capsys):
    d = jobs / "jobs"
    cv2.imwrite(str(jobs / "turned.png"), np.rot90(_scan_of(d / "engraving_uncompensated.gcode"), 2))
    args = ["engrave", "process", str(jobs / "turned.png"), "--dpi", "300", "--job", str(d / "engraving_job.json"),
            "-o", str(jobs / "res_turned")]
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "upside down" in err and "turned.png" in err and "--rotate 180" in err
    assert not (jobs / "res_turned").exists()
    assert main(args + ["--rotate", "180"]) == 0


def test_wrong_dpi_and_missing_job_file_are_explained(jobs, capsys):
    d = jobs / "jobs"
    if not (jobs / "before.png").exists():
        cv2.imwrite(str(jobs / "before.png"), _scan_of(d / "engraving_uncompensated.gcode"))
    capsys.readouterr()
    assert main(["engrave", "process", str(jobs / "before.png"), "--dpi", "1200", "--job",
                 str(d / "engraving_job.json"), "-o", str(jobs / "res_dpi")]) == 2
    assert "dpi" in capsys.readouterr().err
    assert main(["engrave", "process", str(jobs / "before.png"), "--dpi", "300", "--job",
                 str(jobs / "nope.json"), "-o", str(jobs / "res2")]) == 2
    assert "engrave gcode" in capsys.readouterr().err
