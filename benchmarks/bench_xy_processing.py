"""Processing one 2053-point x-y cycle from the PNG files on disk; one JSON line.

Scans one cycle of the paper's 5 mm grid on paper_like (images to a temporary
folder, ~1 GB), then processes every image pair (corners, homography, laser
spot) with a process pool over all cores. Beside it, in the same process: the
same work on one core for a subset, and the paper's Table I (23 min a cycle).
Target (issue 3): the whole cycle in at most 20 s on this 2-core machine.
Usage: python benchmarks/bench_xy_processing.py [--spacing MM]
"""

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from pkmcal.drivers import open_sim_rig
from pkmcal.workflow.procedures import run_xy_scan
from pkmcal.session import Session
from pkmcal.workspace import PAPER_RADIUS, CircularGrid
from pkmcal.workflow.xyprocess import process_pair, process_xy_session


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spacing", type=float, default=5.0)
    args = ap.parse_args()
    grid = CircularGrid(PAPER_RADIUS, args.spacing)
    rig = open_sim_rig("paper_like")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "xy"
        t = time.perf_counter()
        run_xy_scan(rig, path, grid, cycles=1, progress=False)
        t_scan = time.perf_counter() - t
        size_mb = sum(f.stat().st_size for f in path.rglob("*.png")) / 1e6
        t = time.perf_counter()
        res = process_xy_session(path, progress=False)
        t_all = time.perf_counter() - t
        rows = Session.load(path).records().to_dict("records")[:200]
        opts = {"square": 10.0, "detector": "opencv", "locator": "weighted", "image_axes": "x+y-",
                "expected_shape": (875, 700), "intrinsics": None}
        t = time.perf_counter()
        for r in rows:
            process_pair(str(path), r, opts)
        per_pair_1core = (time.perf_counter() - t) / len(rows)
    flagged = int((res["flag"] != "").sum())
    print(json.dumps({
        "benchmark": "xy_processing", "pairs": len(res), "cores": os.cpu_count(), "png_mb": round(size_mb),
        "scan_wall_s": round(t_scan, 1), "process_wall_s_all_cores": round(t_all, 2),
        "per_pair_ms_one_core_incl_png_decode": round(per_pair_1core * 1000, 2),
        "one_core_extrapolated_s": round(per_pair_1core * len(res), 1),
        "speedup_all_cores": round(per_pair_1core * len(res) / t_all, 2),
        "flagged_pairs": flagged, "paper_min_per_cycle": 23.0, "target_s": 20.0,
        "pass": bool(t_all <= 20.0 and len(res) == grid.size),
    }))


if __name__ == "__main__":
    main()
