"""Volumetric calibration of the 3-D paper_like twin; one JSON line.

Protocol (issue 11), every scheme on the same measured planes and the same verification runs:

- measurement: 3 planes (0 mm: the table; 100 and 200 mm: a 12 mm plate on gauge-block stacks of 88
  and 188 mm, placed by the simulated operator against the stops, with its height, tilt and
  re-placement errors), a 10 mm grid on each (513 points), 2 cycles; z by the simulated indicator
  along the z scan's path, x-y by the direct measurement model of pkmcal.studies.truth (the laser
  spot's true board position plus 3 um of localisation noise: not the image pipeline, which
  benchmarks/bench_vision.py measures), one x-y datum (the lowest plane's) and absolute z;
- schemes: the per-plane blend (linear, cubic), the carriage-space scheme (with each plane's set-up errors
  fitted, its default), the same with its smoothing chosen by leaving each plane out ("carriage-cv"), the
  same with the common z field's prior size estimated from the data ("carriage-ml"), the
  hybrid (geometry from all planes plus blended residuals), the single-plane calibration of the lowest plane (the paper's
  method), the single-plane oracle (the exact inverse of the lowest plane as a 2-D compensation: the
  best any single-plane calibration can do) and the 3-D oracle (the noise floor);
- verification by ground truth (pkmcal.studies.volumetric.verify_heights): the x-y path of the laser
  spot and the z path of the indicator, at every height from 0 to 200 mm in steps of 25, on a 10 mm
  lattice shifted by (5, 5) mm (every verification point lies between calibration points; radius
  120.4 mm so that it stays in the calibrated circle), one cycle, the x-y datum fixed at 0 mm;
- 2 planes (0 and 200 mm): the same verification;
- 220 mm (20 mm above the top plane): refused by default, then with extrapolation allowed;
- the carriage scheme with the common z field's prior given (0.002 to 0.03 mm), and carriage against
  carriage-ml on strong_bumps and warped_frame (large z frame terms: where the prior costs);
- a machine with geometric errors only (paper_like's geometry plus carriage-scale errors, nothing
  else): the multi-plane identification's rod lengths and carriage scales against the truth;
- a working tool 32 mm beside the laser's axis (a laser-engraving head) against the laser, with the
  laser's calibration, before and after the compensation is told the tool's offset;
- 4 planes at uneven spacing (0, 70, 130, 200 mm), beyond the issue's protocol: what a spacing that
  no single rail wavelength aliases gives (docs/volumetric.md, the carriage-space scheme);
- the 3 planes, and the 4 uneven ones, again with ideal plates (no height, tilt, flatness or re-placement
  error), a diagnostic: the rig's share of what the carriage schemes leave in z;
- the median of 3 runs of fit plus compensation of 10^6 targets per scheme, beside the single-plane
  fit plus compensation in the same process, with one BLAS thread (OPENBLAS_NUM_THREADS=1 unless set:
  on the shared machine OpenBLAS's threads slow the small products of the fits about tenfold).

Targets: x and y <= 0.03 mm mean and z <= 0.006 mm mean at every height; the best scheme within 1.3x the
3-D oracle (3 planes); the carriage or hybrid scheme within 1.5x (2 planes); extrapolated to 220 mm
within 2x; fit plus compensation of 10^6 points <= 1 s.

Usage: python benchmarks/bench_volumetric.py [--quick | --speed] (--quick: 20 mm grids, heights every 50 mm,
a look in a few minutes; the targets are for the full run; --speed: the 3 planes' measurement and the speed
figures only)
"""

import argparse
import dataclasses
import json
import os
import statistics
import time

# One BLAS thread: on a shared, loaded machine OpenBLAS's own threads make the fits' small matrix
# products about 10x slower (measured); every candidate runs with the same setting.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from pkmcal.compensation import Compensation
from pkmcal.drivers import open_sim_rig
from pkmcal.drivers.sim import SimPlaneOperator
from pkmcal.fitting.identify import identify_geometry, parameter_estimates
from pkmcal.sim.errors import ErrorField
from pkmcal.sim.oracle import OracleCompensation
from pkmcal.sim.plate import PlateTolerances
from pkmcal.sim.towers import RodPairs, TowerTerms
from pkmcal.sim.world import SimWorld
from pkmcal.studies.truth import direct_planes
from pkmcal.studies.volumetric import (fit_volumetric, plane_setups, ratio_to_oracle, single_plane_oracle,
                                       verify_heights)
from pkmcal.volumetric import OutsideVolumeError
from pkmcal.volumetric.blend import fit_plane, plane_region
from pkmcal.volumetric.carriage import fit_carriage
from pkmcal.workspace import CircularGrid

MACHINE = "paper_like"
SCHEMES = ("blend-linear", "blend-cubic", "carriage", "carriage-cv", "carriage-ml", "hybrid3d")
SPEED_SCHEMES = ("blend-linear", "blend-cubic", "carriage", "carriage-ml", "hybrid3d")
OTHER_MACHINES = ("strong_bumps", "warped_frame")
FIELD_PRIORS = (0.002, 0.005, 0.01, 0.03)


def _r(v, n=4):
    return None if v is None or not np.isfinite(v) else round(float(v), n)


def summarise(table, schemes, heights):
    """Per scheme and direction: the mean abs at each height, the worst height, the worst ratio to the oracle."""
    t = ratio_to_oracle(table)
    out = {}
    for name in [*schemes, "oracle"]:
        r = t[(t["scheme"] == name) & (t["stage"] == "after")]
        if r.empty:
            continue
        out[name] = {}
        for d in "xyz":
            rd = r[r["direction"] == d].set_index("height")
            out[name][d] = {"mean_abs_mm": {f"{h:g}": _r(rd.loc[h, "mean_abs"]) for h in heights if h in rd.index},
                            "worst_mean_abs_mm": _r(rd["mean_abs"].max()),
                            "worst_max_abs_mm": _r(rd["max_abs"].max()),
                            "worst_ratio_to_oracle": _r(rd["ratio_to_oracle"].max(), 3)}
    before = t[t["stage"] == "before"]
    out["before"] = {d: {"mean_abs_mm": {f"{h:g}": _r(v) for h, v in
                                         before[before["direction"] == d].set_index("height")["mean_abs"].items()}}
                     for d in "xyz"}
    return out


def best_of(summary, candidates):
    """The candidate with the smallest worst ratio to the oracle over x, y and z."""
    ok = [c for c in candidates if c in summary]
    return min(ok, key=lambda c: max(summary[c][d]["worst_ratio_to_oracle"] or np.inf for d in "xyz"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--speed", action="store_true", help="only the fit plus compensation of 10^6 targets")
    args = ap.parse_args()
    spacing = 20.0 if args.quick else 10.0
    heights = list(range(0, 201, 50 if args.quick else 25))
    t_start = time.perf_counter()
    rig = open_sim_rig(MACHINE)
    spec = rig.world.spec
    R = spec.workspace_radius
    grid = CircularGrid(R, spacing)
    # The lattice shifted by half a spacing in x and y: every point between calibration points; its circle
    # shrunk by the shift so that it stays in the calibrated one.
    vgrid = dict(radius=round(R - spacing / np.sqrt(2) - 0.01, 2), spacing=spacing)
    out = {"benchmark": "volumetric", "machine": MACHINE, "grid_points_per_plane": grid.size, "cycles": 2,
           "verify": {"heights_mm": heights, "lattice_mm": spacing, "shift_mm": [spacing / 2, spacing / 2],
                      "radius_mm": vgrid["radius"]}}

    # ---- 3 planes
    t = time.perf_counter()
    planes3 = direct_planes(rig, plane_setups([0, 100, 200]), grid, cycles=2)
    out["measure_wall_s"] = round(time.perf_counter() - t, 1)
    if args.speed:
        _finish_speed(out, planes3, spec, R, t_start)
        return
    out["sim_measurement_h"] = round(sum(m.meta.get("measurement_time_s", 0.0) for p in planes3
                                         for m in p.maps.values()) / 3600, 2)
    comps3 = fit_volumetric(planes3, spec.nominal, schemes=SCHEMES)
    comps3["single-plane-oracle"] = single_plane_oracle(rig, R)
    comps3["oracle"] = "oracle"
    t = time.perf_counter()
    tab3 = _verify(rig, comps3, vgrid, heights)
    out["verify_wall_s"] = round(time.perf_counter() - t, 1)
    s3 = summarise(tab3, list(comps3), heights)
    best = best_of(s3, SCHEMES)
    out["planes_3"] = {"heights_mm": [0, 100, 200], "schemes": s3, "best_scheme": best,
                       "best_scheme_note": "picked by ground truth among the schemes of this run (one seeded "
                                           "verification), which favours it by that run's noise; a user picks "
                                           "without ground truth",
                       "carriage_plane_errors": comps3["carriage"].fit.plane_errors,
                       "carriage_cv_scores": [{"smoothing": r["smoothing"], "score": _r(r["score"], 2),
                                               "per_plane": [_r(p["score"], 2) for p in r["per_plane"]]}
                                              for r in comps3["carriage-cv"].fit.smoothing_cv],
                       "carriage_ml_field_sigma_z_mm": _r(comps3["carriage-ml"].fit.field_sigma_z, 5)}
    worst = {d: s3[best][d]["worst_mean_abs_mm"] for d in "xyz"}
    out["targets_3_planes"] = {
        "best_worst_mean_abs_mm": worst,
        "xy_le_0.03": bool(worst["x"] <= 0.03 and worst["y"] <= 0.03), "z_le_0.006": bool(worst["z"] <= 0.006),
        "best_worst_ratio": {d: s3[best][d]["worst_ratio_to_oracle"] for d in "xyz"},
        "within_1.3x_oracle": bool(all(s3[best][d]["worst_ratio_to_oracle"] <= 1.3 for d in "xyz"))}

    # ---- 20 mm above the top plane
    above = CircularGrid(vgrid["radius"], spacing, z=220.0, center=(spacing / 2, spacing / 2))
    try:
        comps3[best].command_from_physical(above.points)
        refused = False
    except OutsideVolumeError:
        refused = True
    tab_ex = _verify(rig, {best: comps3[best], "oracle": "oracle"}, vgrid, [220.0], extrapolate=True, before=False)
    s_ex = summarise(tab_ex, [best], [220.0])
    out["above_top_plane"] = {"height_mm": 220.0, "refused_by_default": refused, "scheme": best,
                              "mean_abs_mm": {d: s_ex[best][d]["worst_mean_abs_mm"] for d in "xyz"},
                              "oracle_mean_abs_mm": {d: s_ex["oracle"][d]["worst_mean_abs_mm"] for d in "xyz"},
                              "ratio_to_oracle": {d: s_ex[best][d]["worst_ratio_to_oracle"] for d in "xyz"},
                              "within_2x_oracle": bool(all(s_ex[best][d]["worst_ratio_to_oracle"] <= 2.0
                                                           for d in "xyz"))}

    # ---- 2 planes
    planes2 = [p for p in planes3 if p.height in (0.0, 200.0)]
    comps2 = fit_volumetric(planes2, spec.nominal, schemes=("blend-linear", "carriage", "hybrid3d"),
                            single_plane=False)
    comps2["oracle"] = "oracle"
    tab2 = _verify(rig, comps2, vgrid, heights, before=False)
    s2 = summarise(tab2, list(comps2), heights)
    best2 = best_of(s2, ("carriage", "hybrid3d"))
    out["planes_2"] = {"heights_mm": [0, 200], "schemes": s2, "best_of_carriage_hybrid": best2,
                       "worst_ratio": {d: s2[best2][d]["worst_ratio_to_oracle"] for d in "xyz"},
                       "within_1.5x_oracle": bool(all(s2[best2][d]["worst_ratio_to_oracle"] <= 1.5 for d in "xyz"))}

    # ---- 4 planes at uneven spacing (beyond the protocol): what a plane spacing that no single
    # rail wavelength aliases gives, at 4/3 of the scans
    planes4 = direct_planes(rig, plane_setups([0, 70, 130, 200]), grid, cycles=2)
    comps4 = fit_volumetric(planes4, spec.nominal, schemes=("carriage", "carriage-cv", "carriage-ml", "blend-linear"),
                            single_plane=False)
    comps4["oracle"] = "oracle"
    tab4 = _verify(rig, comps4, vgrid, heights, before=False)
    s4 = summarise(tab4, list(comps4), heights)
    out["planes_4"] = {"heights_mm": [0, 70, 130, 200], "schemes": s4,
                       "note": "not the issue's protocol: 4 planes at uneven spacing, 4/3 of its scans"}

    # ---- the common z field's prior (carriage scheme, 3 planes): the size given, against free and "ml"
    sweep = {f"{v:g}": fit_carriage(planes3, spec.nominal, field_sigma_z=v) for v in FIELD_PRIORS}
    sweep["oracle"] = "oracle"
    s_sw = summarise(_verify(rig, sweep, vgrid, heights, before=False), list(sweep), heights)
    out["field_prior_sweep"] = {
        "note": "carriage scheme, 3 planes, field_sigma_z given [mm]; free (None) and ml are planes_3's carriage "
                "and carriage-ml; paper_like's own z frame terms are 0.0015-0.003 mm bumps and waves",
        "worst_ratio_to_oracle": {k: {d: s_sw[k][d]["worst_ratio_to_oracle"] for d in "xyz"}
                                  for k in sweep if k != "oracle"}}

    # ---- the same protocol on the other presets: what the z field's prior costs where the frame's z terms
    # are large (strong_bumps: 0.025-0.05 mm bumps; warped_frame: 0.03-0.15 mm)
    out["other_machines"] = {m: _other_machine(m, spacing, heights) for m in OTHER_MACHINES}

    # ---- geometric errors only: rods and carriage scales from several planes
    out["identification"] = _identification(spec, spacing)

    # ---- the working tool against the laser
    out["tool"] = _tool_ratio(spec, planes3, vgrid)

    # ---- the rig's share of what is left in z: the same protocol with ideal plates
    out["ideal_plates"] = {"note": "the plates without set-up errors (the grade-0 blocks' own length errors only); "
                                   "a diagnostic, not the issue's protocol",
                           **{"planes_" + "_".join(f"{h:g}" for h in hs): _ideal_plates(rig, grid, vgrid, heights, hs)
                              for hs in ([0, 100, 200], [0, 70, 130, 200])}}

    # ---- speed: fit + compensation of 10^6 targets
    _finish_speed(out, planes3, spec, R, t_start)


def _ideal_plates(rig, grid, vgrid, heights, plane_heights):
    # The plate placed without height, tilt, wedge, flatness or re-placement error (the grade-0 blocks' own
    # length errors only, ISO 3650's +-0.3 um per block of up to 100 mm): how much of the carriage schemes'
    # excess over the oracle the rig's tolerances make, and how much the machine's own terms.
    spec = rig.world.spec
    tol = PlateTolerances(grade="0", wringing=0.0, contact=0.0, temperature=0.0, micrometer=0.0, parallelism=0.0,
                          flatness=0.0, placement_shift=0.0, placement_rotation=0.0)
    ideal = SimPlaneOperator(rig.world, tol, rng=np.random.default_rng(spec.seed + 5))
    planes = direct_planes(rig, plane_setups(plane_heights), grid, cycles=2, operator=ideal)
    comps = fit_volumetric(planes, spec.nominal, schemes=("carriage", "carriage-ml"), single_plane=False)
    comps["oracle"] = "oracle"
    s = summarise(_verify(rig, comps, vgrid, heights, before=False), list(comps), heights)
    return {k: {"worst_mean_abs_mm": {d: s[k][d]["worst_mean_abs_mm"] for d in "xyz"},
                "worst_ratio_to_oracle": {d: s[k][d]["worst_ratio_to_oracle"] for d in "xyz"}}
            for k in ("carriage", "carriage-ml")}


def _other_machine(name, spacing, heights):
    rig = open_sim_rig(name)
    spec = rig.world.spec
    R = spec.workspace_radius
    vgrid = dict(radius=round(R - spacing / np.sqrt(2) - 0.01, 2), spacing=spacing)
    planes = direct_planes(rig, plane_setups([0, 100, 200]), CircularGrid(R, spacing), cycles=2)
    comps = fit_volumetric(planes, spec.nominal, schemes=("carriage", "carriage-ml"), single_plane=False)
    comps["oracle"] = "oracle"
    s = summarise(_verify(rig, comps, vgrid, heights, before=False), list(comps), heights)
    return {k: {"worst_mean_abs_mm": {d: s[k][d]["worst_mean_abs_mm"] for d in "xyz"},
                "worst_ratio_to_oracle": {d: s[k][d]["worst_ratio_to_oracle"] for d in "xyz"},
                **({"field_sigma_z_mm": _r(comps[k].fit.field_sigma_z, 5)} if k == "carriage-ml" else {})}
            for k in ("carriage", "carriage-ml")}


def _finish_speed(out, planes3, spec, R, t_start):
    out["speed"] = _speed(planes3, spec, R)
    # Wall time on the shared machine depends on what else runs (the load is printed); the CPU time of the
    # process (one BLAS thread, numpy single-threaded) is the figure that does not, and the target's check.
    out["speed"]["le_1s_wall"] = {k: v["median_s"] <= 1.0 for k, v in out["speed"].items() if isinstance(v, dict)}
    out["speed"]["le_1s_cpu"] = {k: v["median_cpu_s"] <= 1.0 for k, v in out["speed"].items()
                                 if isinstance(v, dict) and "median_cpu_s" in v}
    out["wall_total_s"] = round(time.perf_counter() - t_start, 1)
    out["OPENBLAS_NUM_THREADS"] = os.environ.get("OPENBLAS_NUM_THREADS")
    out["load_average_1min"] = round(os.getloadavg()[0], 1)
    print(json.dumps(out))


def _verify(rig, comps, vgrid, heights, *, extrapolate=False, before=True):
    # The shifted lattice, at each height (verify_heights builds it from radius and spacing about the centre;
    # the centre shift is applied through a wrapper grid factory).
    return verify_heights(rig, comps, vgrid["radius"], vgrid["spacing"], heights, extrapolate=extrapolate,
                          before=before, center=(vgrid["spacing"] / 2, vgrid["spacing"] / 2))


def _identification(spec, spacing):
    """Rod lengths and carriage scales of a machine with geometric errors only, from 1 and from 3 planes."""
    true = spec.true.replace(carriage_scale=(1.0015, 0.9988, 1.0007))
    geo = spec.replace(name="paper_like_geometric", true=true, errors=ErrorField(), towers=TowerTerms(),
                       rods=RodPairs())
    rig = open_sim_rig(geo)
    grid = CircularGrid(geo.workspace_radius, 2 * spacing)
    planes = direct_planes(rig, plane_setups([0, 100, 200]), grid, cycles=1)
    res = {}
    for label, ps in (("1_plane", planes[:1]), ("3_planes", planes)):
        r = identify_geometry(ps, geo.nominal)
        est = parameter_estimates(r, reference=true).set_index("parameter")
        rows = {}
        for name in est.index:
            if name.startswith("rod_length") or name.startswith("carriage_scale"):
                e = est.loc[name]
                rows[name] = {"error": _r(e["error"], 7), "std": _r(e["std"], 7),
                              "error_in_std": _r(e["error_in_std"], 2)}
        res[label] = rows
    return {"machine": "paper_like geometry + carriage scales (1.0015, 0.9988, 1.0007), nothing else",
            "grid_mm": 2 * spacing, "parameters": res}


def _tool_ratio(spec, planes, vgrid):
    """x, y and z error of a working tool off the tool axis over the laser's, calibrated with the laser's maps.

    The twin as measured, with a laser-engraving head 32 mm beside the tool axis as its working tool: the
    effector's small rotation (unequal rods in each pair) moves it differently from the laser spot. Static
    ground truth (no backlash or noise): each compensation's commands at the verification targets at 0, 100
    and 200 mm, and where the exact map puts each tool; a translation datum per tool at 0 mm.
    """
    work = (32.0, 0.0, 0.0)
    variant = spec.replace(tools=dataclasses.replace(spec.tools, work=work))
    world = SimWorld(variant)
    t = variant.tools
    tools = {"laser": t.laser, "indicator": t.indicator, "work": t.work}
    c = vgrid["spacing"] / 2
    targets = np.concatenate([CircularGrid(vgrid["radius"], vgrid["spacing"], z=h, center=(c, c)).points
                              for h in (0.0, 100.0, 200.0)])
    at0 = targets[:, 2] == 0.0

    def error(commands, tool):
        p = OracleCompensation(world, directions=(0.0, 0.0, 0.0), tool=tool).physical_from_command(commands)
        e = p - targets
        return np.abs(e - e[at0].mean(axis=0)).mean(axis=0)

    out = {"work_tool_mm": list(work), "laser_mm": list(map(float, t.laser)),
           "effector_center_mm": list(map(float, t.effector_center)), "heights_mm": [0.0, 100.0, 200.0],
           "scheme": "carriage"}
    for rot in (True, False):
        comp = fit_carriage(planes, variant.nominal, tools=tools, effector_center=t.effector_center, tool="laser",
                            rotation=rot)
        cmd_laser = comp.command_from_physical(targets)
        e_l = error(cmd_laser, "laser")
        e_b = error(cmd_laser, "work")
        e_a = error(comp.with_tool("work").command_from_physical(targets), "work")
        out["rotation_fitted" if rot else "rotation_not_fitted"] = {
            "laser_mean_abs_mm": [_r(v) for v in e_l], "work_before_mean_abs_mm": [_r(v) for v in e_b],
            "work_after_mean_abs_mm": [_r(v) for v in e_a],
            "ratio_before_xyz": [_r(b / a, 3) for a, b in zip(e_l, e_b)],
            "ratio_after_xyz": [_r(b / a, 3) for a, b in zip(e_l, e_a)]}
    return out


def _speed(planes, spec, R):
    rng = np.random.default_rng(0)
    n = 10 ** 6
    r = R * np.sqrt(rng.random(n))
    a = 2 * np.pi * rng.random(n)
    targets = np.column_stack([r * np.cos(a), r * np.sin(a), 200.0 * rng.random(n)])
    out = {"targets": n}

    def run(fn):
        times, cpu = [], []
        for _ in range(3):
            t, c = time.perf_counter(), time.process_time()
            fn()
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        return {"median_s": round(statistics.median(times), 3), "runs_s": [round(x, 3) for x in times],
                "median_cpu_s": round(statistics.median(cpu), 3)}

    low = planes[0]

    def single():
        c = Compensation(**fit_plane(low, "bicubic"), region=plane_region(low))
        c.command_from_physical(np.column_stack([targets[:, :2], np.zeros(n)]), extrapolate=True)

    out["single-plane (baseline)"] = run(single)
    for name in SPEED_SCHEMES:
        def f(name=name):
            comp = fit_volumetric(planes, spec.nominal, schemes=(name,), single_plane=False)[name]
            comp.command_from_physical(targets)
        out[name] = run(f)
    return out


if __name__ == "__main__":
    main()
