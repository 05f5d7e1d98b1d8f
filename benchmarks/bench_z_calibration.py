"""z calibration of paper_like on the paper's full protocol; one JSON line.

5 mm grid (2053 points), 6 cycles (3 forward, 3 reverse), then verification on
the 2.5 mm grid (8161 points) once per scheme and once with the oracle.
Targets (issue 2): cubic mean abs dz after <= 0.01 mm (paper 0.005); best scheme
<= 1.3 x the oracle; the scan plus one verification under 60 s of wall time;
the simulated time per cycle is printed beside the paper's 61 min.
Usage: python benchmarks/bench_z_calibration.py [--spacing MM --cycles N] (smaller runs for a quick look)
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from pkmcal.workflow.calibration import load_z_map, table2_rows, verify_z, z_compensation
from pkmcal.drivers import open_sim_rig
from pkmcal.workflow.procedures import run_z_scan
from pkmcal.sim import OracleCompensation
from pkmcal.workspace import PAPER_RADIUS, CircularGrid

SCHEMES = ("cubic", "bicubic", "bilinear")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spacing", type=float, default=5.0)
    ap.add_argument("--cycles", type=int, default=6)
    args = ap.parse_args()
    grid = CircularGrid(PAPER_RADIUS, args.spacing)
    fine = CircularGrid(PAPER_RADIUS, args.spacing / 2)
    rig = open_sim_rig("paper_like")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        run_z_scan(rig, tmp / "z", grid, cycles=args.cycles, directions="blocks", progress=False)
        emap = load_z_map(tmp / "z")
        t_scan = time.perf_counter() - t
        before = table2_rows(emap, "before", "none")
        comps = {name: z_compensation(emap, name) for name in SCHEMES}
        comps["oracle"] = OracleCompensation(rig.world)
        results, walls = {}, {}
        for name, comp in comps.items():
            t = time.perf_counter()
            after = verify_z(rig, comp, fine, tmp / f"v_{name}", progress=False)
            walls[name] = time.perf_counter() - t
            results[name] = table2_rows(after, "after", name)
    oracle = results["oracle"]["mean_abs"]
    schemes = {n: {"mean_abs_mm": round(r["mean_abs"], 5), "max_abs_mm": round(r["max_abs"], 5),
                   "ratio_to_oracle": round(r["mean_abs"] / oracle, 3)} for n, r in results.items()}
    best = min((n for n in results if n != "oracle"), key=lambda n: results[n]["mean_abs"])
    per_cycle_min = emap.meta["measurement_time_s"] / args.cycles / 60
    session_wall = t_scan + walls["cubic"]
    print(json.dumps({
        "benchmark": "z_calibration", "machine": "paper_like", "grid_points": grid.size, "cycles": args.cycles,
        "verify_points": fine.size,
        "before": {"mean_abs_mm": round(before["mean_abs"], 4), "max_abs_mm": round(before["max_abs"], 4),
                   "paper": [0.778, 2.008]},
        "after": schemes, "paper_after_mean_abs_mm": 0.005, "best_scheme": best,
        "best_ratio_to_oracle": schemes[best]["ratio_to_oracle"],
        "session_wall_s": round(session_wall, 1), "scan_wall_s": round(t_scan, 1),
        "verify_wall_s": round(walls["cubic"], 1),
        "sim_minutes_per_cycle": round(per_cycle_min, 1), "paper_minutes_per_cycle": 61,
        "pass": bool(schemes["cubic"]["mean_abs_mm"] <= 0.01 and schemes[best]["ratio_to_oracle"] <= 1.3
                     and session_wall < 60),
    }))


if __name__ == "__main__":
    main()
