"""Regenerate ``data/sample_z_session/``: a small recorded z session of the simulated machine.

The notebooks 05 (fitting and compensation) and 06 (verification) start from this
folder, so they run on their own without first measuring anything. It is a
*simulated* session: the ``paper_like`` preset (the twin tuned to the paper's
Table II), a 10 mm grid on the paper's 127.49 mm circle (509 points), 2 cycles
(forward, then reverse), default :class:`~pkmcal.procedures.ZScanSettings`.

Usage (from the repository root)::

    python scripts/make_sample_data.py            # writes data/sample_z_session/
    python scripts/make_sample_data.py --out DIR  # somewhere else

The folder is deleted and measured again. The noise streams are seeded, so the
readings are the same on every run; only the wall-clock column ``t_wall`` and the
timestamps in ``metadata.json`` record when it was made.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from pkmcal.calibration import load_z_map
from pkmcal.drivers import open_sim_rig
from pkmcal.procedures import ZScanSettings, run_z_scan
from pkmcal.workspace import PAPER_RADIUS, CircularGrid

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "data" / "sample_z_session"

MACHINE = "paper_like"
SEED = 2053          # the preset's own seed, stated so the data do not depend on the preset file's default
SPACING = 10.0       # [mm] -> 509 points on the 127.49 mm circle
CYCLES = 2
DIRECTIONS = "alternate"


def make_sample_session(out: Path) -> Path:
    """Delete ``out`` and record the sample session into it; returns ``out``."""
    out = Path(out)
    if out.exists():
        # A session folder is never overwritten by pkmcal (Session.open refuses),
        # so regenerating means removing the old recording first, on purpose.
        shutil.rmtree(out)
    rig = open_sim_rig(MACHINE, seed=SEED)
    grid = CircularGrid(PAPER_RADIUS, SPACING)
    run_z_scan(rig, out, grid, cycles=CYCLES, directions=DIRECTIONS, settings=ZScanSettings(),
               progress=False,
               info={"generated_by": "scripts/make_sample_data.py", "simulated": True, "seed": SEED})
    rig.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"session folder (default: {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    out = make_sample_session(args.out)
    emap = load_z_map(out)
    stats = emap.stats()
    size = sum(f.stat().st_size for f in out.iterdir() if f.is_file())
    print(f"wrote {out} ({size / 1024:.0f} KiB): {len(emap.points)} points x {CYCLES} cycles, "
          f"mean abs dz {stats['mean_abs']:.3f} mm, max {stats['max_abs']:.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
