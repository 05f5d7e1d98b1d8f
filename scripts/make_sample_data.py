"""Regenerate the sample data in ``data/``: small recorded sessions of the simulated machine.

The notebooks start from these folders, so they run on their own without first
measuring anything. Everything is *simulated*: the ``paper_like`` preset (the
twin tuned to the paper's Table II), seeded, so the measurements are the same
on every run; only wall-clock columns (``t_wall``) and the timestamps in the
``metadata.json`` files record when they were made.

``sample_z_session/``
    z scan: 10 mm grid on the paper's 127.49 mm circle (509 points), 2 cycles
    (forward, then reverse), default :class:`~pkmcal.workflow.procedures.ZScanSettings`.
    Notebooks 05 and 06.
``camera_intrinsics.json``
    The simulated camera calibrated from 15 rendered views of a 9 x 6 (inner
    corners) chessboard with 3 mm squares and k3 fixed at 0, as notebook 01 does. Notebooks 03,
    04, 05, 06.
``sample_xy_session/``
    x-y scan: the same 10 mm grid, 2 cycles, with the cubic z compensation of
    ``sample_z_session`` active; processed with the intrinsics above
    (``xy_results.csv``), then its ``images/`` folder deleted (about 530 KB per
    point), so only ``metadata.json``, ``records.csv`` and ``xy_results.csv``
    remain. Notebooks 05 and 06 build the x-y maps from it.
``sample_xy_images/``
    A tiny x-y scan *with* its images for the image review (notebook 04): a
    10 mm grid in a 15 mm circle (9 points), 1 cycle, z compensation active,
    processed. At one stop the LED connector "comes loose" (a wrapper around
    the machine drops the LED output for that stop), so its LED image is dark
    and the review shows a flagged point with its reason.

Usage (from the repository root)::

    python scripts/make_sample_data.py                     # everything
    python scripts/make_sample_data.py --only xy xy-images # only some (the rest is read from disk)
    python scripts/make_sample_data.py --data DIR          # somewhere else than data/

Each folder is deleted and measured again.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from pkmcal.workflow.calibration import load_z_map, z_compensation
from pkmcal.drivers import open_sim_rig
from pkmcal.workflow.procedures import ZScanSettings, run_xy_scan, run_z_scan
from pkmcal.vision.intrinsics import Intrinsics, calibrate_camera
from pkmcal.sim.camera import render_calibration_views
from pkmcal.workspace import PAPER_RADIUS, CircularGrid
from pkmcal.workflow.xyprocess import load_xy_results, process_xy_session, xy_error_maps

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT / "data"

MACHINE = "paper_like"
SEED = 2053          # the preset's own seed, stated so the data do not depend on the preset file's default
SPACING = 10.0       # [mm] -> 509 points on the 127.49 mm circle
CYCLES = 2
DIRECTIONS = "alternate"

# camera calibration views (as notebook 01 and `pkmcal demo`)
CALIB_VIEWS = 15
CALIB_PATTERN = (9, 6)   # inner corners
CALIB_SQUARE = 3.0       # [mm]
# k3 fixed at 0: with this narrow lens (about 24 x 30 degrees) the views do not reach the image
# corners, and a free k3 fits the noise there (up to 11 px of error in the corners; notebook 01)
CALIB_FLAGS = cv2.CALIB_FIX_K3

# the tiny session with images
IMAGES_RADIUS = 15.0     # [mm] -> 9 points at 10 mm
IMAGES_SPACING = 10.0
IMAGES_CYCLES = 1
LED_FAULT_STOP = 7       # 1-based stop of the scan at which the LEDs stay off

INFO = {"generated_by": "scripts/make_sample_data.py", "simulated": True, "seed": SEED}
PARTS = ("z", "intrinsics", "xy", "xy-images")


class LedConnectorFault:
    """A Machine whose LED output does not switch on at one stop (a loose connector).

    Wraps another Machine and forwards everything, except that during the
    ``stop``-th move (1-based, counting ``move_to`` calls) switching the output
    ``led_output`` on is lost: the lights stay off, as with a loose plug.
    """

    def __init__(self, inner, stop: int, led_output: str = "leds"):
        self.inner = inner
        self.stop = int(stop)
        self.led_output = led_output
        self.moves = 0

    def home(self) -> None:
        self.inner.home()

    def move_to(self, commanded, *, speed=None) -> None:
        self.moves += 1
        self.inner.move_to(commanded, speed=speed)

    def wait_until_stopped(self) -> None:
        self.inner.wait_until_stopped()

    def set_output(self, name: str, value: float) -> None:
        if name == self.led_output and self.moves == self.stop and value > 0:
            self.inner.set_output(name, 0.0)
            return
        self.inner.set_output(name, value)

    @property
    def position(self):
        return self.inner.position


def _fresh(folder: Path) -> Path:
    # A session folder is never overwritten by pkmcal (Session.open refuses),
    # so regenerating means removing the old recording first, on purpose.
    if folder.exists():
        shutil.rmtree(folder)
    return folder


def make_sample_session(out: Path) -> Path:
    """Delete ``out`` and record the sample z session into it; returns ``out``."""
    out = _fresh(Path(out))
    rig = open_sim_rig(MACHINE, seed=SEED)
    grid = CircularGrid(PAPER_RADIUS, SPACING)
    run_z_scan(rig, out, grid, cycles=CYCLES, directions=DIRECTIONS, settings=ZScanSettings(),
               progress=False, info=dict(INFO))
    rig.close()
    return out


def make_intrinsics(path: Path) -> Intrinsics:
    """Calibrate the simulated camera from rendered chessboard views and save it to ``path``."""
    rig = open_sim_rig(MACHINE, seed=SEED)
    views = render_calibration_views(rig.camera.spec, n_views=CALIB_VIEWS, pattern_size=CALIB_PATTERN,
                                     square=CALIB_SQUARE, rng=np.random.default_rng(SEED))
    intr = calibrate_camera(views, pattern_size=CALIB_PATTERN, square=CALIB_SQUARE, flags=CALIB_FLAGS)
    rig.close()
    intr.save(path)
    return intr


def _z_for_xy(z_session: Path):
    """The cubic z compensation of the z session, active during the x-y scans."""
    return z_compensation(load_z_map(z_session), "cubic")


def make_xy_session(out: Path, z_session: Path, intrinsics: Intrinsics) -> Path:
    """Record, process and strip (delete images/) the sample x-y session."""
    out = _fresh(Path(out))
    rig = open_sim_rig(MACHINE, seed=SEED)
    grid = CircularGrid(PAPER_RADIUS, SPACING)
    run_xy_scan(rig, out, grid, cycles=CYCLES, directions=DIRECTIONS, z_compensation=_z_for_xy(z_session),
                progress=False, info=dict(INFO, z_session=z_session.name, images_deleted=True))
    square = float(rig.camera.board.square)
    rig.close()
    process_xy_session(out, intrinsics=intrinsics, square=square, progress=False)
    shutil.rmtree(out / "images")
    return out


def make_xy_images(out: Path, z_session: Path, intrinsics: Intrinsics) -> Path:
    """Record and process the tiny x-y session with its images and one dark LED image."""
    out = _fresh(Path(out))
    rig = open_sim_rig(MACHINE, seed=SEED)
    rig.machine = LedConnectorFault(rig.machine, LED_FAULT_STOP)
    grid = CircularGrid(IMAGES_RADIUS, IMAGES_SPACING)
    run_xy_scan(rig, out, grid, cycles=IMAGES_CYCLES, directions=DIRECTIONS,
                z_compensation=_z_for_xy(z_session), progress=False,
                info=dict(INFO, z_session=z_session.name,
                          fault=f"LED output lost at stop {LED_FAULT_STOP} (loose connector): dark LED image"))
    square = float(rig.camera.board.square)
    rig.close()
    process_xy_session(out, intrinsics=intrinsics, square=square, progress=False, workers=1)
    return out


def _size(folder: Path) -> int:
    return sum(f.stat().st_size for f in Path(folder).rglob("*") if f.is_file())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help=f"data folder (default: {DEFAULT_DATA})")
    ap.add_argument("--out", type=Path, default=None,
                    help="the z session folder (default: DATA/sample_z_session)")
    ap.add_argument("--only", nargs="+", choices=PARTS, default=list(PARTS),
                    help="regenerate only these parts; the others are read from disk")
    args = ap.parse_args(argv)
    data = args.data
    data.mkdir(parents=True, exist_ok=True)
    z_session = args.out or data / "sample_z_session"
    intr_file = data / "camera_intrinsics.json"

    if "z" in args.only:
        make_sample_session(z_session)
        emap = load_z_map(z_session)
        s = emap.stats()
        print(f"wrote {z_session} ({_size(z_session) / 1024:.0f} KiB): {len(emap.points)} points x {CYCLES} "
              f"cycles, mean abs dz {s['mean_abs']:.3f} mm, max {s['max_abs']:.3f} mm")
    if "intrinsics" in args.only:
        intr = make_intrinsics(intr_file)
        print(f"wrote {intr_file}: rms {intr.rms:.3f} px, fx {intr.fx:.1f} px, fy {intr.fy:.1f} px")
    intr = Intrinsics.load(intr_file)
    if "xy" in args.only:
        t0 = time.perf_counter()
        out = make_xy_session(data / "sample_xy_session", z_session, intr)
        # xy_error_maps, not load_xy_maps: the latter writes xy_positions.csv into the session
        ex, ey, datum = xy_error_maps(load_xy_results(out), CircularGrid(PAPER_RADIUS, SPACING))
        print(f"wrote {out} ({_size(out) / 1024:.0f} KiB, images deleted; {time.perf_counter() - t0:.0f} s): "
              f"{int(ex.usable.sum())} usable points of {len(ex.points)}, "
              f"mean abs dx {ex.stats()['mean_abs']:.3f} mm, dy {ey.stats()['mean_abs']:.3f} mm, "
              f"datum rotation {datum.rotation:.3f} deg")
    if "xy-images" in args.only:
        out = make_xy_images(data / "sample_xy_images", z_session, intr)
        res = load_xy_results(out)
        flagged = res[res["flag"] != ""]
        print(f"wrote {out} ({_size(out) / 1024:.0f} KiB): {len(res)} image pairs, flagged: "
              f"{flagged[['point', 'flag']].to_dict('records')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
