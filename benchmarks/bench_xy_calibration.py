"""x-y calibration of paper_like end to end, on the paper's full protocol; one JSON line.

z scan (5 mm, 6 cycles) and its cubic compensation; x-y scan (5 mm, 2053
points, 3 forward + 3 reverse cycles) with it active; image processing; one
compensation of eq. 11 per scheme; verification on the 2.5 mm grid (8161
points, one cycle) for each scheme and for the oracle. Targets (issue 3): the
cubic's mean abs x and y in the paper's range or better (0.087, 0.062 mm); the
best scheme at most 1.5 x the oracle per axis. About half an hour and ~7 GB of
temporary images on 2 cores; --spacing/--cycles give smaller runs.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pkmcal.workflow.calibration import (load_xy_maps, load_z_map, table2_rows, verify_xy, xyz_compensation,
                                         z_compensation)
from pkmcal.drivers import open_sim_rig
from pkmcal.workflow.procedures import run_xy_scan, run_z_scan
from pkmcal.sim import OracleCompensation
from pkmcal.vision.intrinsics import calibrate_camera
from pkmcal.sim.camera import render_calibration_views
from pkmcal.workspace import PAPER_RADIUS, CircularGrid

SCHEMES = ("cubic", "bicubic", "bilinear")
PAPER = {"x": (0.665, 2.732, 0.087, 0.706), "y": (0.644, 2.737, 0.062, 0.353)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spacing", type=float, default=5.0)
    ap.add_argument("--cycles", type=int, default=6)
    ap.add_argument("--verify-cycles", type=int, default=1)
    args = ap.parse_args()
    grid = CircularGrid(PAPER_RADIUS, args.spacing)
    fine = CircularGrid(PAPER_RADIUS, args.spacing / 2)
    rig = open_sim_rig("paper_like")
    walls = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        run_z_scan(rig, tmp / "z", grid, cycles=args.cycles, directions="blocks", progress=False)
        zmap = load_z_map(tmp / "z")
        intr = calibrate_camera(render_calibration_views(rig.camera.spec, 15, (9, 6), 3.0,
                                                         np.random.default_rng(1)), (9, 6), 3.0,
                                flags=cv2.CALIB_FIX_K3)
        run_xy_scan(rig, tmp / "xy", grid, cycles=args.cycles, directions="blocks",
                    z_compensation=z_compensation(zmap, "cubic"), progress=False)
        walls["xy_scan_s"] = time.perf_counter() - t
        t = time.perf_counter()
        ex, ey, datum = load_xy_maps(tmp / "xy", intrinsics=intr, progress=False)
        walls["xy_processing_s"] = time.perf_counter() - t
        sim_min = ex.meta["measurement_time_s"] / args.cycles / 60
        before = {"x": table2_rows(ex, "before", "none"), "y": table2_rows(ey, "before", "none")}
        comps = {s: xyz_compensation(ex, ey, zmap, s) for s in SCHEMES}
        comps["oracle"] = OracleCompensation(rig.world, directions=(0.0, 0.0, 0.0))
        after = {}
        t = time.perf_counter()
        for name, comp in comps.items():
            ax, ay, _ = verify_xy(rig, comp, fine, tmp / f"v_{name}", cycles=args.verify_cycles, intrinsics=intr,
                                  keep_images=False, progress=False)
            after[name] = {"x": table2_rows(ax, "after", name), "y": table2_rows(ay, "after", name)}
        walls["verify_s"] = time.perf_counter() - t
    out = {"benchmark": "xy_calibration", "machine": "paper_like", "grid_points": grid.size, "cycles": args.cycles,
           "verify_points": fine.size, "verify_cycles": args.verify_cycles,
           "datum": {"rotation_deg": round(datum.rotation, 4), "scale": round(datum.scale, 6)}}
    ok = True
    for a in "xy":
        oracle = after["oracle"][a]["mean_abs"]
        schemes = {n: {"mean_abs_mm": round(r[a]["mean_abs"], 4), "max_abs_mm": round(r[a]["max_abs"], 4),
                       "ratio_to_oracle": round(r[a]["mean_abs"] / oracle, 3)} for n, r in after.items()}
        best = min((n for n in after if n != "oracle"), key=lambda n: after[n][a]["mean_abs"])
        out[a] = {"before": {"mean_abs_mm": round(before[a]["mean_abs"], 4), "max_abs_mm": round(before[a]["max_abs"], 4),
                             "paper": PAPER[a][:2]},
                  "after": schemes, "paper_after_cubic": PAPER[a][2:], "best_scheme": best,
                  "best_ratio_to_oracle": schemes[best]["ratio_to_oracle"]}
        ok &= schemes["cubic"]["mean_abs_mm"] <= PAPER[a][2] and schemes[best]["ratio_to_oracle"] <= 1.5
    out.update({"sim_xy_minutes_per_cycle": round(sim_min, 1), "paper_xy_minutes_per_cycle": 58,
                "wall": {k: round(v, 1) for k, v in walls.items()}, "pass": bool(ok)})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
