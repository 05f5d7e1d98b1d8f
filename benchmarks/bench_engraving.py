"""Engraving verification at the paper's resolution: a full A4 scan at 1200 dpi; one JSON line.

paper_like is engraved uncompensated with the 4 mm grid (workspace radius
127.49 mm, 10 mm sheet margin: 2693 points + 3 orientation marks; the paper's
2707 is the same grid on a 128 mm circle), the sheet is scanned by the
simulated flatbed scanner at 1200 dpi (9921 x 14031 px) and processed
(detect + match + register) three times. Targets: every grid point found and
paired with its own mark, centre error against the scan's ground truth mean
<= 0.005 mm, processing < 30 s (median of 3). Rendering and the scanner
calibration are timed separately; the error maps are also checked against the
true burn positions.
"""

import json
import time

import numpy as np

from pkmcal.drivers import open_sim_rig
from pkmcal.workflow.engraving import engrave_on_rig, engraving_fiducials, engraving_grid, process_scan
from pkmcal.sim.engrave import BurnSpec, SheetSpec, burn_marks
from pkmcal.sim.scanner import ScannerSpec, scan_reference, scan_sheet
from pkmcal.vision.datum import fit_rigid
from pkmcal.vision.engraved import calibrate_scanner

DPI = 1200


def main():
    rig = open_sim_rig("paper_like")
    sheet, scanner = SheetSpec(), ScannerSpec(dpi=DPI)
    rng = np.random.default_rng(2707)
    points = engraving_grid(4.0, rig.workspace_radius, sheet.size)
    fid = engraving_fiducials(points)
    t = time.perf_counter()
    run = engrave_on_rig(rig, points, fiducials=fid)
    burns = list(rig.world.burns)
    marks = burn_marks(burns, sheet, BurnSpec(), rng)
    wall_engrave = time.perf_counter() - t
    t = time.perf_counter()
    ref_img, ref_pts, _ = scan_reference(scanner, rng)
    t_ref_render = time.perf_counter() - t
    t = time.perf_counter()
    cal = calibrate_scanner(ref_img, ref_pts, DPI)
    t_cal = time.perf_counter() - t
    del ref_img
    t = time.perf_counter()
    image, truth = scan_sheet(sheet, marks, scanner, rng)
    t_render = time.perf_counter() - t
    times, res = [], None
    for _ in range(3):
        t = time.perf_counter()
        res = process_scan(image, DPI, points, fiducials=fid, scanner_calibration=cal)
        times.append(time.perf_counter() - t)
    # ground truth: the mark of every grid point, and the detection paired with it
    point_of_mark = run.point[marks.source]
    grid_marks = np.flatnonzero(point_of_mark >= 0)
    det_idx = res.match.index[point_of_mark[grid_marks]]
    found = det_idx >= 0
    px_mm = 25.4 / DPI
    err = np.linalg.norm(res.detection.centers_px[det_idx[found]] - truth.centers_px[grid_marks[found]], axis=1) * px_mm
    # the detection paired with a grid point must be that point's own mark (nearest true mark)
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(truth.centers_px).query(res.detection.centers_px[det_idx[found]])
    own = np.mean(nearest == grid_marks[found])
    # the maps against the true burn positions (same rigid datum)
    tcp = np.array([b["tcp"][:2] for b in burns])
    true = np.full_like(points, np.nan)
    g = run.point >= 0
    true[run.point[g]] = tcp[g]
    dev_true = points - fit_rigid(points, true).board_from_machine(true)
    dev = np.column_stack([res.error_x.deviation, res.error_y.deviation])
    map_err = np.abs(dev - dev_true)
    st = res.stats()
    out = {
        "benchmark": "engraving", "machine": "paper_like", "dpi": DPI, "image_px": list(image.shape[::-1]),
        "image_mb": round(image.nbytes / 1e6, 1), "grid_points": len(points), "paper_grid_points": 2707,
        "found": int(found.sum()), "missing": int(res.registration.n_missing), "extra": int(res.registration.n_extra),
        "paired_with_own_mark": round(float(own), 6), "rejected_blobs": int(res.registration.n_rejected),
        "center_error_mm": {"mean": round(float(err.mean()), 5), "p95": round(float(np.percentile(err, 95)), 5),
                            "max": round(float(err.max()), 5)},
        "map_error_vs_true_burns_mm": {"mean": round(float(map_err.mean()), 5),
                                       "max": round(float(map_err.max()), 5)},
        "before_calibration_mean_abs_mm": {"x": round(st["x"]["mean_abs"], 4), "y": round(st["y"]["mean_abs"], 4)},
        "before_calibration_max_abs_mm": {"x": round(st["x"]["max_abs"], 4), "y": round(st["y"]["max_abs"], 4)},
        "paper_before_mean_abs_mm": {"x": 0.673, "y": 0.598},
        "registration": {"rotation_deg": round(res.registration.rotation_deg, 4),
                         "sx": round(res.registration.sx, 6), "sy": round(res.registration.sy, 6),
                         "skew": round(res.registration.skew, 7), "rms_mm": round(res.registration.rms, 4)},
        "scanner_calibration": {"sx": round(cal.sx, 6), "sy": round(cal.sy, 6), "skew_deg": round(cal.skew, 5),
                                "true": {"sx": scanner.scale[0], "sy": scanner.scale[1], "skew_deg": scanner.skew}},
        "wall_s": {"process_median": round(float(np.median(times)), 2), "process_runs": [round(x, 2) for x in times],
                   "detect": round(res.timings["detect_s"], 2),
                   "match_register": round(res.timings["match_register_s"], 2),
                   "render_scan": round(t_render, 2), "render_reference": round(t_ref_render, 2),
                   "scanner_calibration": round(t_cal, 2), "engrave_sim": round(wall_engrave, 2)},
        "targets": {"all_found": True, "center_error_mean_mm": 0.005, "process_median_s": 30.0},
    }
    out["pass"] = bool(found.all() and res.registration.n_missing == 0 and res.registration.n_extra == 0
                       and own == 1.0 and err.mean() <= 0.005 and np.median(times) < 30.0)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
