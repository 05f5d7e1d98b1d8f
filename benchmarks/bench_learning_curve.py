"""How few points does the best scheme need to match the paper's cubic on 2053? One JSON line.

paper_like is calibrated on circular grids of 20, 15, 10, 7.5 and 5 mm (129 to
2053 points), 6 cycles each (3 forward, 3 reverse): z by the simulated indicator
procedure, x-y by the direct measurement model (the machine really moves; true
spot + 0.003 mm vision noise instead of the images, see pkmcal.studies.truth).
Every scheme and the oracle are verified against the simulator's truth on the
2.5 mm grid (8161 points). The reference is the paper's protocol: the cubic on
the 5 mm grid. Target (issue 6): the smallest grid on which the best scheme
matches that reference in x, y and z uses at most a quarter of the points
(<= 513); the simulated session time saved (z + x-y scans, all cycles; image
processing not included) is reported.
Usage: python benchmarks/bench_learning_curve.py [--cycles N] [--machine NAME]
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

from pkmcal.studies.compare import MACHINE_SCHEMES, available_schemes  # noqa: E402
from pkmcal.studies.study import learning_curve  # noqa: E402

SPACINGS = (20.0, 15.0, 10.0, 7.5, 5.0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--machine", default="paper_like")
    ap.add_argument("--cycles", type=int, default=6)
    ap.add_argument("--verify-spacing", type=float, default=2.5)
    args = ap.parse_args()
    schemes = available_schemes(MACHINE_SCHEMES)
    t = time.perf_counter()
    lc = learning_curve(args.machine, schemes, SPACINGS, cycles=args.cycles, measurement="direct",
                        verify_spacing=args.verify_spacing)
    wall = time.perf_counter() - t
    fitted = lc[lc["scheme"] != "oracle"]
    ref = fitted[(fitted["scheme"] == "cubic") & (fitted["spacing"] == 5.0)].set_index("direction")["mean_abs"]
    dirs = list(ref.index)
    curve, found = [], None
    for s in sorted(set(lc["spacing"]), reverse=True):
        g = fitted[fitted["spacing"] == s]
        best = {d: g[g["direction"] == d].sort_values("mean_abs").iloc[0] for d in dirs}
        entry = {"spacing_mm": s, "points": int(g["n_points"].iloc[0]),
                 "session_min": round(float(g["z_session_s"].iloc[0] + g["xy_session_s"].iloc[0]) / 60, 1),
                 "best": {d: {"scheme": b["scheme"], "mean_abs_mm": round(float(b["mean_abs"]), 5)}
                          for d, b in best.items()},
                 "mean_abs_mm": {d: {r.scheme: (round(float(r.mean_abs), 5) if r.mean_abs == r.mean_abs else None)
                                     for r in g[g["direction"] == d].itertuples()} for d in dirs},
                 "errors": {f"{r.scheme}/{r.direction}": r.error for r in g.itertuples() if r.error},
                 "oracle_mm": {d: round(float(lc[(lc["spacing"] == s) & (lc["scheme"] == "oracle")
                                                 & (lc["direction"] == d)]["mean_abs"].iloc[0]), 5) for d in dirs}}
        entry["matches_reference"] = all(best[d]["mean_abs"] <= ref[d] for d in dirs)
        curve.append(entry)
        if entry["matches_reference"] and found is None:
            found = entry
    full = next(e for e in curve if e["spacing_mm"] == 5.0)
    out = {"benchmark": "learning_curve", "machine": args.machine, "cycles": args.cycles, "xy_measurement": "direct",
           "verify_spacing_mm": args.verify_spacing, "schemes": schemes,
           "reference": {"scheme": "cubic", "spacing_mm": 5.0, "points": full["points"],
                         "mean_abs_mm": {d: round(float(v), 5) for d, v in ref.items()},
                         "session_min": full["session_min"]},
           "curve": curve, "wall_s": round(wall, 1)}
    if found is not None:
        out.update({"smallest_matching": {"spacing_mm": found["spacing_mm"], "points": found["points"],
                                          "best": found["best"], "session_min": found["session_min"]},
                    "points_fraction": round(found["points"] / full["points"], 3),
                    "session_saved_min": round(full["session_min"] - found["session_min"], 1),
                    "session_saved_fraction": round(1 - found["session_min"] / full["session_min"], 3)})
    out["target_points"] = 513
    out["pass"] = bool(found is not None and found["points"] <= 513)
    print(json.dumps(out, allow_nan=False))


if __name__ == "__main__":
    main()
