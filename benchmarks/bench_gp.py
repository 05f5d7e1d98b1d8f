"""The Gaussian process against rbf and cubic, and how honest its error bars are; one JSON line.

Simulated machines (paper_like, strong_bumps, warped_frame): the true deviation
of each (x, y, z; its deterministic error, read from the simulator's oracle)
plus the reading noise of a measurement (z: the machine's repeatability; x, y:
that and the camera's localisation noise, :data:`pkmcal.studies.truth.VISION_SIGMA`)
on the 10 mm grid (509 points), scored against the truth on the 5 mm grid
points that are not on the 10 mm grid and lie inside its hull. The 2-sigma
coverage is the share of those points where |prediction - truth| < 2 σ,
σ = ``predict_std`` (the posterior std of the function).

Real maps (data/heightmaps, :mod:`pkmcal.studies.realmaps`): the headline
protocol's split (:func:`pkmcal.studies.evaluate.held_out_split`: fit the even
sub-grid, score the other measured points inside its hull). The truth is not
known there, only a new reading of it, so the coverage is against the reading:
|prediction - measured| < 2 σ with σ = ``predict_std(include_noise=True)``;
``by_lattice_parity`` splits it by where a scored node lies relative to the
fitted sub-grid (on a fitted row, or on a row the fit never saw), since a printer probes row by row and a row the fit
never saw can be noisier than the ones it saw (no fit on those can know).

The probe-row noise term (``row_noise="auto"``: white noise, or a term per
probe row, or per row and column, chosen by the restricted likelihood of the
fitted points, less one per extra variance): ``real_maps_row_noise`` on the real
maps (the mesh's rows are lines of constant y), ``simulated_row_noise`` on the
simulated machines' 10 mm grids (white noise by construction: the likelihood
should keep "none"). ``real_maps_direction_removed`` is a diagnostic, not a
score: every reading less the map's probing-direction term
(:func:`pkmcal.studies.realmaps.direction_term`, estimated from the whole map,
both directions), then the same fit and coverage; it shows what the error bars
miss on the rows probed the other way from the fitted ones.

Per case: the held-out mean absolute error of gp, rbf and cubic [mm], the gp's
coverage, its kernel and hyper-parameters. Then the medians over the cases, and
the time of one gp fit on the 5 mm grid (2053 points, paper_like z), of the
posterior mean and of the std on the 2.5 mm grid (8161 points): median of 3,
one BLAS thread, beside the rbf fit timed in the same process. The target
(issue 15): coverage near 0.95 on both kinds of data.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import Delaunay  # noqa: E402

from pkmcal.fitting import make_fitter  # noqa: E402
from pkmcal.sim import OracleCompensation, SimWorld  # noqa: E402
from pkmcal.studies.evaluate import held_out_split, map_lattice  # noqa: E402
from pkmcal.studies.realmaps import direction_term, list_real_maps, load_real_map  # noqa: E402
from pkmcal.studies.truth import VISION_SIGMA  # noqa: E402
from pkmcal.workspace import PAPER_RADIUS, CircularGrid  # noqa: E402

MACHINES = ("paper_like", "strong_bumps", "warped_frame")
OTHERS = ("rbf", "cubic")
REPEATS = 3


def _case(train_xy, train_v, test_xy, test_truth, include_noise: bool, groups=None, row_noise="none",
          others=True) -> dict:
    gp = make_fitter("gp", row_noise=row_noise).fit(train_xy, train_v)
    pred = gp.predict(test_xy)
    err = pred - test_truth
    sigma = gp.predict_std(test_xy, include_noise=include_noise)
    inside = np.abs(err) < 2.0 * sigma
    by_group = {k: {"n": int(m.sum()), "coverage_2sigma": round(float(np.mean(inside[m])), 4),
                    "rms_error_mm": round(float(np.sqrt(np.mean(err[m] ** 2))), 5)}
                for k, m in (groups or {}).items() if m.any()}
    row = {"n_train": int(len(train_xy)), "n_test": int(len(test_xy)),
           "gp_mae": float(np.mean(np.abs(err))),
           **{f"{o}_mae": float(np.mean(np.abs(make_fitter(o).fit(train_xy, train_v).predict(test_xy) - test_truth)))
              for o in (OTHERS if others else ())},
           "coverage_2sigma": float(np.mean(np.abs(err) < 2.0 * sigma)),
           "coverage_1sigma": float(np.mean(np.abs(err) < sigma)),
           "kernel": gp.kernel_, "mean_degree": gp.mean_degree_,
           "length_scale_mm": gp.length_scale_, "signal_std_mm": gp.signal_std_, "noise_std_mm": gp.noise_std_,
           "row_noise": gp.row_noise_, "row_std_mm": gp.row_std_, "column_std_mm": gp.column_std_}
    row = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()}
    return {**row, "by_lattice_parity": by_group} if groups else row


def simulated(row_noise="none") -> dict:
    rng = np.random.default_rng(0)
    grid, fine = CircularGrid(PAPER_RADIUS, 10.0), CircularGrid(PAPER_RADIUS, 5.0)
    xy, fxy = grid.points[:, :2], fine.points[:, :2]
    on_grid = (np.abs(fxy / 10.0 - np.round(fxy / 10.0)) < 1e-6).all(axis=1)
    test = ~on_grid & (Delaunay(xy).find_simplex(fxy) >= 0)
    out = {}
    for name in MACHINES:
        world = SimWorld(name)
        oracle = OracleCompensation(world)
        truth, truth_fine = oracle.deviation(grid.points), oracle.deviation(fine.points)
        rep = float(world.spec.repeatability)
        for k, d in enumerate("xyz"):
            sigma = rep if d == "z" else float(np.hypot(rep, VISION_SIGMA))
            meas = truth[:, k] + rng.normal(0.0, sigma, grid.size)
            out[f"{name}/{d}"] = {**_case(xy, meas, fxy[test], truth_fine[test, k], include_noise=False,
                                          row_noise=row_noise, others=row_noise == "none"),
                                  "reading_noise_mm": round(sigma, 6)}
    return out


def real(row_noise="none", direction_removed=False) -> dict:
    out = {}
    for name in list_real_maps():
        emap = load_real_map(name)
        split = held_out_split(emap)
        xy, v = emap.points[:, :2], emap.deviation
        if direction_removed:
            v = v - direction_term(emap)["term_mm"]
        tr, te = split["train"], split["test"]
        # Where a held-out node lies relative to the fitted sub-grid (every other node; i along x, j along y,
        # a row is one j): a firmware probes row by row, so a row the fit never saw may be noisier than the
        # fitted ones.
        ij = np.asarray(map_lattice(emap)[0])
        off = (ij[te] - ij[tr[0]]) % 2 == 1
        groups = {"fitted_row": off[:, 0] & ~off[:, 1], "unfitted_row_fitted_column": ~off[:, 0] & off[:, 1],
                  "unfitted_row_and_column": off[:, 0] & off[:, 1]}
        out[name] = _case(xy[tr], v[tr], xy[te], v[te], include_noise=True, groups=groups, row_noise=row_noise)
    return out


def timing() -> dict:
    world = SimWorld("paper_like")
    grid, fine = CircularGrid(PAPER_RADIUS, 5.0), CircularGrid(PAPER_RADIUS, 2.5)
    dev = OracleCompensation(world).deviation(grid.points)[:, 2]
    dev = dev + np.random.default_rng(1).normal(0.0, float(world.spec.repeatability), grid.size)
    xy, fxy = grid.points[:, :2], fine.points[:, :2]
    t = {"gp_fit": [], "gp_predict": [], "gp_std": [], "rbf_fit": []}
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        gp = make_fitter("gp").fit(xy, dev)
        t1 = time.perf_counter()
        gp.predict(fxy)
        t2 = time.perf_counter()
        gp.predict_std(fxy)
        t3 = time.perf_counter()
        make_fitter("rbf").fit(xy, dev)
        t4 = time.perf_counter()
        for k, v in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            t[k].append(v)
    med = {f"{k}_s": round(statistics.median(v), 3) for k, v in t.items()}
    return {"fit_points": grid.size, "predict_points": fine.size, "threads": 1, "repeats": REPEATS, **med,
            "gp_fit_x_rbf_fit": round(med["gp_fit_s"] / med["rbf_fit_s"], 1) if med["rbf_fit_s"] else None,
            "load_average": [round(x, 1) for x in os.getloadavg()]}


def _summary(cases: dict) -> dict:
    rows = list(cases.values())
    med = {f"median_{k}": round(statistics.median(r[k] for r in rows), 6)
           for k in ("gp_mae", *(f"{o}_mae" for o in OTHERS), "coverage_2sigma") if k in rows[0]}
    groups = {}
    for r in rows:
        for g, v in r.get("by_lattice_parity", {}).items():
            n, c = groups.get(g, (0, 0.0))
            groups[g] = (n + v["n"], c + v["n"] * v["coverage_2sigma"])
    if groups:
        med["pooled_coverage_2sigma_by_lattice_parity"] = {g: round(c / n, 4) for g, (n, c) in groups.items()}
    return {**med, "pooled_coverage_2sigma": round(sum(r["coverage_2sigma"] * r["n_test"] for r in rows)
                                                   / sum(r["n_test"] for r in rows), 4),
            **({"gp_best_of_3": sum(r["gp_mae"] <= min(r[f"{o}_mae"] for o in OTHERS) for r in rows)}
               if f"{OTHERS[0]}_mae" in rows[0] else {}),
            "cases": len(rows), "kernels": {k: sum(r["kernel"] == k for r in rows)
                                            for k in sorted({r["kernel"] for r in rows})},
            "row_noise": {k: sum(r["row_noise"] == k for r in rows) for k in sorted({r["row_noise"] for r in rows})}}


def main():
    sim, maps = simulated(), real()
    sim_rows, maps_rows = simulated("auto"), real("auto")
    maps_dir = real("auto", direction_removed=True)
    s_sim, s_real = _summary(sim), _summary(maps)
    s_real_rows = _summary(maps_rows)
    ok = all(0.9 <= s["pooled_coverage_2sigma"] <= 0.99 for s in (s_sim, s_real))
    ok_rows = all(0.9 <= s["pooled_coverage_2sigma"] <= 0.99 for s in (_summary(sim_rows), s_real_rows))
    print(json.dumps({"benchmark": "gp", "simulated": {"summary": s_sim, "cases": sim},
                      "real_maps": {"summary": s_real, "cases": maps},
                      "simulated_row_noise": {"row_noise": "auto", "summary": _summary(sim_rows), "cases": sim_rows},
                      "real_maps_row_noise": {"row_noise": "auto", "summary": s_real_rows, "cases": maps_rows},
                      "real_maps_direction_removed": {
                          "note": "diagnostic, not a score: readings less the probing-direction term estimated from "
                                  "the whole map (both directions; pkmcal.studies.realmaps.direction_term), then "
                                  "the same fit (row_noise='auto') and coverage", "summary": _summary(maps_dir),
                          "cases": maps_dir},
                      "timing": timing(),
                      "target": "pooled 2-sigma coverage within 0.90-0.99 on the simulated machines and on the real maps",
                      "pass": ok, "pass_row_noise": ok_rows}))


if __name__ == "__main__":
    main()
