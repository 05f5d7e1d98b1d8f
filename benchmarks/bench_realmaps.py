"""Schemes on the bundled real bed meshes (data/heightmaps, CC0): held-out error; one JSON line.

Each real map (Klipper profiles of FLSUN delta printers, round-bed padding
masked) is cross-validated: leave-one-out where it has at most 121 probed
points (the 9 x 9 and 11 x 11 meshes), otherwise the coarse sub-grid of twice
its spacing is fitted and the points in between are predicted (the 17 x 17
and 23 x 23 meshes). Per scheme the mean absolute error at the held-out
points [mm] on every map, and its median over the maps. Target (issue 6): the
best scheme's median at least 20 % lower than both firmware schemes
(mesh_rrf, mesh_klipper: what RepRapFirmware and Klipper do with the same
probe points).
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from pkmcal.studies.compare import MAP_SCHEMES, available_schemes  # noqa: E402
from pkmcal.studies.evaluate import held_out_grid, leave_one_out, pooled  # noqa: E402
from pkmcal.studies.realmaps import list_real_maps, load_real_map  # noqa: E402

LOO_MAX = 121
FIRMWARE = ("mesh_rrf", "mesh_klipper")


def main():
    schemes = available_schemes(MAP_SCHEMES)
    per_map, table, walls = {}, [], {}
    for name in list_real_maps():
        emap = load_real_map(name)
        n = int(emap.usable.sum())
        t = time.perf_counter()
        f = leave_one_out(emap, schemes, source=name) if n <= LOO_MAX else held_out_grid(emap, schemes, source=name)
        walls[name] = round(time.perf_counter() - t, 1)
        p = pooled(f)
        per_map[name] = {"points": n, "evaluation": p["evaluation"].iloc[0],
                         "mean_abs_mm": {r.scheme: (round(r.mean_abs, 5) if np.isfinite(r.mean_abs) else None)
                                         for r in p.itertuples()}}
        table.append(p)
    import pandas as pd

    all_rows = pd.concat(table, ignore_index=True)
    med = all_rows.groupby("scheme")["mean_abs"].median()
    med = med[np.isfinite(med)].sort_values()
    best = str(med.index[0])
    fw = {s: float(med[s]) for s in FIRMWARE if s in med}
    reduction = {s: round(1 - float(med[best]) / v, 3) for s, v in fw.items()}
    ok = len(fw) == len(FIRMWARE) and all(r >= 0.2 for r in reduction.values())
    print(json.dumps({"benchmark": "realmaps", "maps": len(per_map), "schemes": schemes,
                      "median_mean_abs_mm": {k: round(float(v), 5) for k, v in med.items()},
                      "best_scheme": best, "reduction_vs_firmware": reduction, "target_reduction": 0.2,
                      "per_map": per_map, "wall_s": walls, "pass": bool(ok)}))


if __name__ == "__main__":
    main()
