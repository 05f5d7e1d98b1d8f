"""Fit + predict speed of every fitting scheme on the paper's grids, one core; one JSON line.

Data: the true z deviation of paper_like (its deterministic error, read from the
simulator) plus 2 um of noise on the 5 mm grid (2053 points); prediction on the
2.5 mm grid (8161 points). Per scheme the median of 3 runs of fit + predict, with
BLAS/OpenMP on one thread. The cubic (a 10-term least-squares fit) is the
baseline, timed in the same process. Targets: every scheme under 1 s, the
Gaussian process under 10 s. The model-based schemes get the nominal geometry.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from pkmcal.studies.evaluate import make_scheme, scheme_kwargs  # noqa: E402
from pkmcal.fitting import SCHEMES  # noqa: E402
from pkmcal.sim import OracleCompensation, SimWorld  # noqa: E402
from pkmcal.workspace import PAPER_RADIUS, CircularGrid  # noqa: E402

ORDER = ("cubic", "poly5", "bilinear", "bicubic", "rbf", "clough_tocher", "gp", "mesh_rrf", "mesh_klipper", "model",
         "hybrid")
REPEATS = 3


def main():
    world = SimWorld("paper_like")
    grid, fine = CircularGrid(PAPER_RADIUS, 5.0), CircularGrid(PAPER_RADIUS, 2.5)
    oracle = OracleCompensation(world)
    dev = oracle.deviation(grid.points)[:, 2] + np.random.default_rng(0).normal(0.0, 0.002, grid.size)
    truth_fine = oracle.deviation(fine.points)[:, 2]
    xy, xy_fine = grid.points[:, :2], fine.points[:, :2]
    names = [n for n in ORDER if (n if not n.startswith("poly") else "poly") in SCHEMES]
    out = {}
    for name in names:
        kw = scheme_kwargs(name, world.spec.nominal, "z", 0.0)
        fits, preds, err = [], [], float("nan")
        try:
            for _ in range(REPEATS):
                f = make_scheme(name, **kw)
                t0 = time.perf_counter()
                f.fit(xy, dev)
                t1 = time.perf_counter()
                p = f.predict(xy_fine)
                t2 = time.perf_counter()
                fits.append(t1 - t0)
                preds.append(t2 - t1)
            err = float(np.mean(np.abs(p - truth_fine)))
            fit_s, pred_s = statistics.median(fits), statistics.median(preds)
            total = statistics.median([a + b for a, b in zip(fits, preds)])
            limit = 10.0 if name == "gp" else 1.0
            out[name] = {"fit_s": round(fit_s, 4), "predict_s": round(pred_s, 4), "total_s": round(total, 4),
                         "limit_s": limit, "pass": total < limit, "mean_abs_vs_truth_mm": round(err, 5)}
        except Exception as exc:  # noqa: BLE001 -- a broken scheme is reported, the others still timed
            out[name] = {"error": f"{type(exc).__name__}: {exc}", "pass": False}
    base = out.get("cubic", {}).get("total_s")
    for v in out.values():
        if base and "total_s" in v:
            v["x_cubic"] = round(v["total_s"] / base, 1)
    print(json.dumps({"benchmark": "fit_speed", "fit_points": grid.size, "predict_points": fine.size,
                      "threads": 1, "repeats": REPEATS, "baseline": "cubic", "schemes": out,
                      "missing_schemes": [n for n in ORDER if n not in names],
                      "pass": bool(out) and all(v["pass"] for v in out.values())}))


if __name__ == "__main__":
    main()
