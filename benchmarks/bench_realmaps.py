"""Schemes on the bundled real bed meshes (data/heightmaps, CC0), on the headline protocol; one JSON line.

Every map (8 Klipper profiles of FLSUN delta printers; the padding from each
file's own mesh_radius where it describes the profile) is scored the same way
for every scheme (pkmcal.studies.evaluate.held_out_grid): fitted on the coarse
sub-grid of twice its spacing counted from the centre node, scored on the other
measured points inside the fitted points' hull, the same points for every
scheme (the JSON checks it); the rim outside the hull is scored apart
(extrapolation, not in the headline). Per scheme: the mean absolute error
[mm] on every map and its median over the maps (and over the maps every scheme
could fit). Beside it the noise floor of the repeat maps of one machine
(pkmcal.studies.realmaps.noise_floor: plane + bowl removed between sessions)
and each scheme's median ratio to it.

The honest floor (``honest_floor``): the bare floor above is only the held-out
reading's own noise. Per map, ``pkmcal.studies.realmaps.scheme_floor`` gives
each scheme's own floor: its score, on the same split, on synthetic readings
made of the machine's probe noise (sigma of its repeat maps) and the map's
probing-direction term (``direction_term``: the part of the readings that flips
sign from one probed row to the next, fitted on the whole map; the fitted rows
were all probed in one direction, the scored rows between them in the other).
So the training noise a prediction carries and the direction term are in it;
the bed's own shape is not. Each scheme's median ratio to it, per machine and
over the maps. ``floor_noise_only_mm`` is the same without the direction term.
``residual_repeat`` correlates the best scheme's held-out errors between the
repeat maps of a machine on their common scored nodes: errors that repeat from
session to session are the bed (or the probe's systematic part), not noise.

A scheme chosen per map by k-fold on the fitted points only
(``pkmcal.studies.evaluate.training_cv_choice``; the held-out points never seen),
scored on the headline's held-out points beside the fixed schemes: ``cv_choice``.

Target (issue 15): the best scheme's median at least 20 % below both firmware
schemes (mesh_rrf, mesh_klipper: what RepRapFirmware and Klipper do with the
same probe points), or, the floor measured, the best scheme within 1.1 x the floor
(``pass_floor``: the bare floor's median ratio over the maps; ``pass_honest_floor``:
the honest floor, the best scheme's median ratio within 1.1 on every machine;
``pass``: the reduction or the honest floor). ``reduction_at_floor_vs_firmware``:
what a scheme at the lowest floor of the map would gain over each firmware
scheme there, the most any scheme could.

Baselines in the same process: the firmware schemes (accuracy); leave-one-out
on the maps of at most 121 points (the fill of a missing node, the old
protocol: its scores and its time per map, beside the headline's). Times are
wall times of this process with one BLAS thread; the projection to the issue's
59 maps is the median time per map times 59, labelled as a projection.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from pkmcal.studies.compare import MAP_SCHEMES, available_schemes, run_compare  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from pkmcal.studies.evaluate import held_out_grid, leave_one_out, pooled, rim_rows, training_cv_choice  # noqa: E402
from pkmcal.studies.realmaps import (REAL_MAPS_DIR, direction_term, floor_table, list_real_maps,  # noqa: E402
                                     load_real_map, machine_of, noise_floor, scheme_floor)

LOO_MAX = 121
FIRMWARE = ("mesh_rrf", "mesh_klipper")
ISSUE_MAPS = 59
FLOOR_DRAWS = 8


def _r(v, n=5):
    return round(float(v), n) if np.isfinite(v) else None


def main():
    schemes = available_schemes(MAP_SCHEMES)
    maps = [(n, load_real_map(n)) for n in list_real_maps()]
    per_map, frames, walls, loo_frames, loo_walls, residuals = {}, [], {}, [], {}, {}
    for name, emap in maps:
        t = time.perf_counter()
        f, residuals[name] = held_out_grid(emap, schemes, source=name, return_residuals=True)
        walls[name] = time.perf_counter() - t
        frames.append(f)
        p = pooled(f)
        per_map[name] = {"measured": int(emap.usable.sum()), "padding": emap.meta.get("padding"),
                         "n_train": int(p["n_train"].max()), "n_test": int(p["n_test"].max()),
                         "n_rim": int(rim_rows(f)["n_test"].max()) if len(rim_rows(f)) else 0,
                         # among the schemes that could be fitted (a failed fit scores no point)
                         "same_points_every_scheme": bool(p[p["n_test"] > 0]["test_points"].nunique() == 1),
                         "mean_abs_mm": {r.scheme: _r(r.mean_abs) for r in p.itertuples()},
                         "wall_s": round(walls[name], 3)}
        if emap.usable.sum() <= LOO_MAX:
            t = time.perf_counter()
            loo_frames.append(leave_one_out(emap, schemes, source=name))
            loo_walls[name] = time.perf_counter() - t
    frame = pd.concat(frames, ignore_index=True)
    head = pooled(frame)
    med = head.groupby("scheme")["mean_abs"].median().dropna().sort_values()
    fitted_by_all = head.groupby("source")["mean_abs"].apply(lambda v: bool(np.isfinite(v).all()))
    common = head[head["source"].isin(fitted_by_all[fitted_by_all].index)]
    med_common = common.groupby("scheme")["mean_abs"].median().sort_values()
    best = str(med.index[0])
    reduction = {s: round(1 - float(med[best]) / float(med[s]), 3) for s in FIRMWARE if s in med}
    wide = head.pivot_table(index="source", columns="scheme", values="mean_abs")
    below_klipper = int((wide[best] < wide["mesh_klipper"]).sum()) if "mesh_klipper" in wide else None
    rim = rim_rows(frame).groupby("scheme")["mean_abs"].median().sort_values()

    floor = noise_floor(maps)
    ft = floor_table(frame, floor).set_index("scheme")
    best_ratio_scheme = str(ft["median_ratio"].idxmin()) if len(ft) else None
    best_ratio = float(ft["median_ratio"].min()) if len(ft) else float("nan")

    honest = _honest_floor(maps, schemes, floor, head)
    cv = _cv_choice(maps, schemes, wide)
    repeat = _residual_repeat(maps, floor, residuals, best)

    loo = pooled(pd.concat(loo_frames, ignore_index=True)) if loo_frames else None
    loo_med = loo.groupby("scheme")["mean_abs"].median().sort_values() if loo is not None else pd.Series(dtype=float)

    # the whole command on the folder (figures of the maps off; the scheme-bar figure drawn), same process
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        run_compare(os.path.join(tmp, "cmp"), maps=str(REAL_MAPS_DIR), schemes=schemes, residual_figures=0)
        command_s = time.perf_counter() - t
    per = np.array(list(walls.values()))
    ok_reduction = len(reduction) == len(FIRMWARE) and all(r >= 0.2 for r in reduction.values())
    ok_floor = bool(np.isfinite(best_ratio) and best_ratio <= 1.1)
    ok_honest = bool(honest["every_machine_within_target"])
    print(json.dumps({
        "benchmark": "realmaps", "protocol": "held-out: centred sub-grid of twice the spacing fitted, the other "
        "measured points inside its hull scored, the same points for every scheme; rim apart",
        "maps": len(maps), "maps_note": "the 8 bundled CC0 maps (data/heightmaps); the issue's 47-59 maps are "
        "not in the repository", "schemes": schemes,
        "median_mean_abs_mm": {k: _r(v) for k, v in med.items()},
        "maps_scored": {k: int(v) for k, v in head.groupby("scheme")["mean_abs"].count().items()},
        "median_mean_abs_mm_maps_every_scheme_fitted": {k: _r(v) for k, v in med_common.items()},
        "best_scheme": best, "reduction_vs_firmware": reduction, "target_reduction": 0.2,
        "best_below_mesh_klipper_on_maps": f"{below_klipper} of {len(wide)}",
        "same_points_every_scheme": all(m["same_points_every_scheme"] for m in per_map.values()),
        "rim_median_mean_abs_mm": {k: _r(v) for k, v in rim.items()},
        "noise_floor": {"removed": floor["removed"],
                        "machines": {m: {"sigma_mm": _r(v["sigma_mm"]), "floor_mean_abs_mm": _r(v["floor_mean_abs_mm"]),
                                         "pair": v["pair"], "maps": len(v["maps"])}
                                     for m, v in floor["machines"].items()},
                        "pairs": [{"a": p["a"], "b": p["b"], "n": p["n"], "sigma_mm": _r(p["sigma_mm"]),
                                   "sigma_plane_only_mm": _r(p["sigma_plane_mm"])} for p in floor["pairs"]],
                        "median_ratio_to_floor": {s: round(float(r), 3) for s, r in ft["median_ratio"].items()},
                        "maps_with_floor": int(ft["maps"].max()) if len(ft) else 0},
        "best_ratio_scheme": best_ratio_scheme, "best_ratio_to_floor": _r(best_ratio, 3), "target_ratio": 1.1,
        "honest_floor": honest, "best_ratio_to_honest_floor": honest["best_ratio"],
        "best_honest_ratio_scheme": honest["best_scheme"], "cv_choice": cv, "residual_repeat": repeat,
        "loo_fill_of_a_missing_node": {"maps": sorted(loo_walls),
                                       "median_mean_abs_mm": {k: _r(v) for k, v in loo_med.items()},
                                       "median_s_per_map": round(float(np.median(list(loo_walls.values()))), 3)
                                       if loo_walls else None},
        "per_map": per_map,
        "time": {"median_s_per_map": round(float(np.median(per)), 3), "max_s_per_map": round(float(per.max()), 3),
                 "all_maps_s": round(float(per.sum()), 2), "compare_command_folder_s": round(command_s, 2),
                 "projection_59_maps_s": round(float(np.median(per)) * ISSUE_MAPS, 1),
                 "projection_note": "a projection: the median time per bundled map x 59, one process, one BLAS "
                                    "thread; the 59 maps were not run", "load_1min": round(os.getloadavg()[0], 1),
                 "cpus": os.cpu_count()},
        "pass_reduction": bool(ok_reduction), "pass_floor": ok_floor, "pass_honest_floor": ok_honest,
        "pass": bool(ok_reduction or ok_honest)}))


def _honest_floor(maps, schemes, floor, head) -> dict:
    """Per map the direction term and each scheme's own floor; per machine and overall the median ratios."""
    score = head.pivot_table(index="source", columns="scheme", values="mean_abs")
    per_map, rows = {}, []
    for name, emap in maps:
        d = direction_term(emap)
        entry = {"direction_offset_mm": _r(d["offset_mm"]), "direction_offset_se_mm": _r(d["offset_se_mm"]),
                 "direction_slope_mm_per_m": _r(d["slope_mm_per_m"], 4),
                 "direction_slope_se_mm_per_m": _r(d["slope_se_mm_per_m"], 4),
                 "direction_rms_mm": _r(d["rms_mm"]), "machine": machine_of(name)}
        mach = floor["machines"].get(machine_of(name))
        if mach is not None:
            sigma = mach["sigma_mm"]
            noise = scheme_floor(emap, schemes, sigma, draws=FLOOR_DRAWS, seed=0).set_index("scheme")
            full = scheme_floor(emap, schemes, sigma, term=d["term_mm"], draws=FLOOR_DRAWS, seed=0).set_index("scheme")
            entry.update(sigma_mm=_r(sigma), bare_floor_mm=_r(mach["floor_mean_abs_mm"]),
                         floor_noise_only_mm={s: _r(v) for s, v in noise["floor_mean_abs_mm"].items()},
                         floor_mm={s: _r(v) for s, v in full["floor_mean_abs_mm"].items()},
                         ratio={s: _r(score.loc[name, s] / full.loc[s, "floor_mean_abs_mm"], 3)
                                for s in schemes if np.isfinite(score.loc[name, s])})
            # what a scheme at its floor would gain over each firmware scheme on this map
            lowest = float(full["floor_mean_abs_mm"].min())
            entry["reduction_at_floor_vs_firmware"] = {f: round(1 - lowest / float(score.loc[name, f]), 3)
                                                       for f in FIRMWARE if f in score.columns}
            rows += [{"source": name, "machine": entry["machine"], "scheme": s,
                      "ratio": float(score.loc[name, s] / full.loc[s, "floor_mean_abs_mm"]),
                      **{f"at_floor_vs_{f}": entry["reduction_at_floor_vs_firmware"][f]
                         for f in entry["reduction_at_floor_vs_firmware"]}}
                     for s in schemes if np.isfinite(score.loc[name, s])]
        per_map[name] = entry
    out = {"definition": "each scheme's mean abs on the same split of synthetic readings: the machine's probe "
                         "noise (sigma of its tightest repeat pair) plus the map's probing-direction term, "
                         f"{FLOOR_DRAWS} draws; ratio = the scheme's held-out mean abs / that floor",
           "per_map": per_map, "machines": {}, "median_ratio": {}, "best_scheme": None, "best_ratio": None,
           "every_machine_within_target": False}
    if not rows:
        return out
    r = pd.DataFrame(rows)
    within = []
    for mach, g in r.groupby("machine"):
        m = g.groupby("scheme")["ratio"].median().sort_values()
        per = g.drop_duplicates("source")
        out["machines"][mach] = {"maps": int(g["source"].nunique()), "best_scheme": str(m.index[0]),
                                 "best_ratio": round(float(m.iloc[0]), 3),
                                 "median_ratio": {s: round(float(v), 3) for s, v in m.items()},
                                 "median_reduction_at_floor_vs_firmware": {
                                     f: round(float(per[f"at_floor_vs_{f}"].median()), 3) for f in FIRMWARE
                                     if f"at_floor_vs_{f}" in per}}
        within.append(float(m.iloc[0]) <= 1.1)
    med = r.groupby("scheme")["ratio"].median().sort_values()
    out["median_ratio"] = {s: round(float(v), 3) for s, v in med.items()}
    # unrounded: the target is judged on the value, and on every machine (the median over the maps alone leans
    # to whichever machine has more of them)
    out["best_scheme"], out["best_ratio"] = str(med.index[0]), round(float(med.iloc[0]), 4)
    out["best_ratio_unrounded_within_target"] = bool(float(med.iloc[0]) <= 1.1)
    out["every_machine_within_target"] = bool(within) and all(within)
    return out


def _cv_choice(maps, schemes, wide) -> dict:
    """The scheme k-fold on each map's fitted points picks, and its held-out score beside the firmware's."""
    chosen, scored = {}, {}
    for name, emap in maps:
        c = training_cv_choice(emap, schemes)
        chosen[name] = c["scheme"]
        scored[name] = float(wide.loc[name, c["scheme"]]) if c["scheme"] is not None else float("nan")
    med = float(np.nanmedian(list(scored.values())))
    return {"rule": "per map the lowest pooled 5-fold mean abs on the fitted points only (seed 0)",
            "chosen": chosen, "mean_abs_mm": {k: _r(v) for k, v in scored.items()}, "median_mean_abs_mm": _r(med),
            "reduction_vs_firmware": {s: round(1 - med / float(wide[s].median()), 3) for s in FIRMWARE if s in wide}}


def _residual_repeat(maps, floor, residuals, scheme) -> list:
    """Correlation of one scheme's held-out errors between the repeat maps of a machine (common scored nodes)."""
    by_name = dict(maps)
    out = []
    for p in floor["pairs"]:
        a, b = by_name[p["a"]], by_name[p["b"]]
        ra, rb = residuals[p["a"]][scheme], residuals[p["b"]][scheme]
        ia, ib = np.flatnonzero(np.isfinite(ra)), np.flatnonzero(np.isfinite(rb))
        if ia.size == 0 or ib.size == 0:
            continue
        dist, j = cKDTree(b.points[ib, :2]).query(a.points[ia, :2])
        m = dist <= 0.05
        if m.sum() < 10:
            continue
        x, y = ra[ia[m]], rb[ib[j[m]]]
        out.append({"a": p["a"], "b": p["b"], "scheme": scheme, "n": int(m.sum()),
                    "correlation": round(float(np.corrcoef(x, y)[0, 1]), 3),
                    "rms_a_mm": _r(np.sqrt(np.mean(x ** 2))), "rms_b_mm": _r(np.sqrt(np.mean(y ** 2))),
                    "rms_difference_mm": _r(np.sqrt(np.mean((x - y) ** 2)))})
    return out


if __name__ == "__main__":
    main()
