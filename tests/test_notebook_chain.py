"""Notebooks 01 to 07 as one calibration (issue 13, item 7): each takes what the previous one wrote.

A temporary copy of the notebooks (with ``data/`` and ``examples/`` linked beside it, so that its
``_work/`` is its own) is run in order under nbval in smoke mode; 03 to 07 with
``INPUT = "last run"``. After each, the recordings it wrote must be the ones the next one picks up:
03's x-y session was scanned with 02's z session and processed with 01's intrinsics, 04 reviewed
03's session (its images kept, cropped in smoke mode), and 05 to 07 ran on them.

It took 240 s on 2026-12-21 (the project's shared machine, 2 cores of an AMD EPYC, load average 2.6 to
3.4) and 818 s on 2026-12-20 at load average 11 to 13, so it runs only when asked for:
``PKMCAL_NOTEBOOK_CHAIN=1 python -m pytest tests/test_notebook_chain.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pkmcal.workflow.inputs import notebook_input
from pkmcal.workflow.procedures import image_storage

ROOT = Path(__file__).resolve().parent.parent
CHAIN = ["01_camera_intrinsics", "02_z_measurement", "03_xy_measurement", "04_image_review",
         "05_fitting_and_compensation", "06_verification", "07_engraving_verification"]
LAST_RUN = CHAIN[2:]

pytestmark = pytest.mark.skipif(os.environ.get("PKMCAL_NOTEBOOK_CHAIN", "") in ("", "0"),
                                reason="runs notebooks 01 to 07 in a row (240-818 s on a shared 2-core machine); set "
                                       "PKMCAL_NOTEBOOK_CHAIN=1 to run it")


def copy_for_last_run(src: Path, dst: Path) -> None:
    """The notebook with ``INPUT = "last run"`` in its parameters cell (the line must be there once)."""
    nb = json.loads(src.read_text(encoding="utf-8"))
    first = nb["cells"][0]
    assert "parameters" in first["metadata"].get("tags", []), src.name
    lines = [line for line in first["source"] if line.startswith('INPUT = "sample"')]
    assert len(lines) == 1, f"{src.name}: no single INPUT = \"sample\" line in its parameters cell"
    first["source"] = [line.replace('INPUT = "sample"', 'INPUT = "last run"', 1) for line in first["source"]]
    dst.write_text(json.dumps(nb, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")


def run(notebook: Path) -> None:
    env = {**os.environ, "CI": "true", "OPENBLAS_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-m", "pytest", "--nbval-lax", str(notebook), "-p", "no:cacheprovider",
                          "-q", "-x"], cwd=notebook.parent, env=env, capture_output=True, text=True, timeout=1800)
    assert out.returncode == 0, f"{notebook.name} failed:\n{out.stdout[-6000:]}\n{out.stderr[-2000:]}"


def test_notebooks_01_to_07_are_one_calibration(tmp_path):
    (tmp_path / "notebooks").mkdir()
    for name in ("data", "examples"):
        (tmp_path / name).symlink_to(ROOT / name, target_is_directory=True)
    here = tmp_path / "notebooks"
    work = here / "_work"
    for name in CHAIN:
        src = ROOT / "notebooks" / f"{name}.ipynb"
        if name in LAST_RUN:
            copy_for_last_run(src, here / src.name)
        else:
            shutil.copy(src, here / src.name)

    run(here / "01_camera_intrinsics.ipynb")
    intrinsics = notebook_input("intrinsics", "last run", work)
    run(here / "02_z_measurement.ipynb")
    z = notebook_input("z", "last run", work)
    assert z.is_relative_to(work / "02_z_measurement")

    run(here / "03_xy_measurement.ipynb")
    xy = notebook_input("xy_images", "last run", work)
    assert image_storage(xy)["storage"] == "crop" and image_storage(xy)["present"]
    meta = json.loads((xy / "metadata.json").read_text())
    z_meta = json.loads((z / "metadata.json").read_text())
    # scanned in the plane and the circle of 02's z session, with its z compensation on
    assert meta["identity"]["grid"]["z"] == z_meta["identity"]["grid"]["z"]
    assert meta["identity"]["compensation"] is not None
    assert notebook_input("intrinsics", "last run", work) == intrinsics    # 03 wrote none of its own

    run(here / "04_image_review.ipynb")
    review = notebook_input("review", "last run", work, session=xy)
    assert Path(json.loads(review.read_text())["session"]).resolve() == xy.resolve()

    for name in LAST_RUN[2:]:
        run(here / f"{name}.ipynb")
    assert (work / "05_fitting_and_compensation" / "sim" / "compensation_xyz.json").is_file()
    assert any((work / "06_verification").iterdir()) and any((work / "07_engraving").iterdir())
    # nothing was read from or written into the samples
    assert not any(p.is_relative_to(ROOT / "data") for p in (intrinsics, z, xy, review))
