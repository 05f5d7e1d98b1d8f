"""Engraving vs camera-laser verification after a full x-y + z calibration of paper_like; one JSON line.

Protocol (the demo's "default", as pkmcal.studies.demo builds it): z scan on a 10 mm
grid, 2 cycles (alternate), bilinear z compensation active during the x-y
scan on a 10 mm grid, 2 cycles; camera intrinsics from 15 simulated views;
x-y processing; the eq. 11 compensation with the bilinear scheme; then both
verifications of the compensated machine: camera-laser (verify_xy, 5 mm grid,
1 cycle) and engraving (4 mm grid, 1200 dpi scan, scanner calibrated with the
simulated reference dot grid). The machine's uncompensated engraving is
compared with the x-y scan's own "before" maps as well.

Twice: with a correctly printed board, the two verifications must agree
(mean |dx|, |dy| within 0.02 mm, the camera's means taken over the points of
the engraving's region); with a board printed 3 % short in y and no
board_scale correction, the engraving must show the print-scale error
(y scale off by about 3 %, large mean |dy|) while the camera-laser
verification, measuring with the same wrong board, does not. About 15 to 25
minutes on 2 shared cores.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pkmcal.workflow.calibration import load_xy_maps, load_z_map, verify_xy, xyz_compensation, z_compensation
from pkmcal.drivers import open_sim_rig
from pkmcal.workflow.engraving import engraving_grid, verify_by_engraving
from pkmcal.errormap import deviation_stats
from pkmcal.workflow.procedures import run_xy_scan, run_z_scan
from pkmcal.sim.camera import BoardSpec
from pkmcal.drivers.sim import camera_for_world
from pkmcal.vision.intrinsics import calibrate_camera
from pkmcal.sim.camera import render_calibration_views
from pkmcal.workspace import CircularGrid

SCHEME = "bilinear"


def _stats(ex, ey, region=None):
    out = {}
    for a, m in (("x", ex), ("y", ey)):
        ok = m.usable.copy()
        if region is not None:
            ok &= region(m.points[:, :2])
        s = deviation_stats(m.deviation[ok])
        out[a] = {"mean_abs_mm": round(s["mean_abs"], 4), "max_abs_mm": round(s["max_abs"], 4), "points": s["points"]}
    return out


def _calibrate(rig, tmp: Path, tag: str, zmap, args, intr, square):
    grid = CircularGrid(rig.workspace_radius, args.spacing)
    fine = CircularGrid(rig.workspace_radius, args.verify_spacing)
    t = time.perf_counter()
    run_xy_scan(rig, tmp / f"xy_{tag}", grid, cycles=args.cycles, directions="alternate",
                z_compensation=z_compensation(zmap, SCHEME), progress=False)
    ex, ey, datum = load_xy_maps(tmp / f"xy_{tag}", square=square, intrinsics=intr, reprocess=True, progress=False)
    comp = xyz_compensation(ex, ey, zmap, SCHEME)
    t_cal = time.perf_counter() - t
    t = time.perf_counter()
    vx, vy, _ = verify_xy(rig, comp, fine, tmp / f"verify_{tag}", square=square, intrinsics=intr, keep_images=False,
                          progress=False)
    t_cam = time.perf_counter() - t
    t = time.perf_counter()
    eng = verify_by_engraving(rig, comp, dpi=args.dpi, seed=args.seed)
    t_eng = time.perf_counter() - t
    return {"before": (ex, ey), "datum": datum, "camera": (vx, vy), "engraving": eng,
            "wall_s": {"xy_calibration": round(t_cal, 1), "camera_verification": round(t_cam, 1),
                       "engraving_verification": round(t_eng, 1)}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spacing", type=float, default=10.0)
    ap.add_argument("--cycles", type=int, default=2)
    ap.add_argument("--verify-spacing", type=float, default=5.0)
    ap.add_argument("--dpi", type=int, default=1200)
    ap.add_argument("--seed", type=int, default=8)
    args = ap.parse_args()
    t0 = time.perf_counter()
    rig = open_sim_rig("paper_like")
    square = float(rig.camera.board.square)
    intr = calibrate_camera(render_calibration_views(rig.camera.spec, 15, (9, 6), 3.0, np.random.default_rng(1)),
                            (9, 6), 3.0, flags=cv2.CALIB_FIX_K3)
    eng_pts = engraving_grid(4.0, rig.workspace_radius)
    ylim = float(np.abs(eng_pts[:, 1]).max()) + 1e-9

    def in_sheet(xy):
        return np.abs(xy[:, 1]) <= ylim

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        zgrid = CircularGrid(rig.workspace_radius, args.spacing)
        run_z_scan(rig, tmp / "z", zgrid, cycles=args.cycles, directions="alternate", progress=False)
        zmap = load_z_map(tmp / "z")
        eng_before = verify_by_engraving(rig, None, dpi=args.dpi, seed=args.seed)
        good = _calibrate(rig, tmp, "good_board", zmap, args, intr, square)
        rig.camera = camera_for_world(rig.world, board=BoardSpec(print_scale=(1.0, 0.97)), seed=11)
        short = _calibrate(rig, tmp, "short_board", zmap, args, intr, square)

    def report(r):
        cam_all = _stats(*r["camera"])
        cam = _stats(*r["camera"], region=in_sheet)
        eng = r["engraving"]
        es = {a: {"mean_abs_mm": round(s["mean_abs"], 4), "max_abs_mm": round(s["max_abs"], 4), "points": s["points"]}
              for a, s in eng.stats().items()}
        reg = eng.registration
        return {"camera_laser": cam, "camera_laser_full_circle": cam_all, "engraving": es,
                "engraving_registration": {"sx": round(reg.sx, 5), "sy": round(reg.sy, 5), "skew": round(reg.skew, 6),
                                           "rotation_deg": round(reg.rotation_deg, 4), "rms_mm": round(reg.rms, 4)},
                "camera_datum_scale": round(r["datum"].scale, 5),
                "diff_mean_abs_mm": {a: round(es[a]["mean_abs_mm"] - cam[a]["mean_abs_mm"], 4) for a in "xy"},
                "wall_s": r["wall_s"]}

    g, s = report(good), report(short)
    before_cam = _stats(*good["before"], region=in_sheet)
    before_eng = {a: round(v["mean_abs"], 4) for a, v in eng_before.stats().items()}
    agree = all(abs(g["diff_mean_abs_mm"][a]) <= 0.02 for a in "xy")
    sy = s["engraving_registration"]["sy"]
    shows = (abs(sy - 0.97) < 0.005 or abs(sy - 1.03) < 0.005) and s["engraving"]["y"]["mean_abs_mm"] > 0.5
    camera_blind = s["camera_laser"]["y"]["mean_abs_mm"] < 0.2 and \
        abs(s["camera_laser"]["y"]["mean_abs_mm"] - g["camera_laser"]["y"]["mean_abs_mm"]) < 0.05
    out = {"benchmark": "engraving_agreement", "machine": "paper_like",
           "protocol": {"z": f"{args.spacing:g} mm grid, {args.cycles} cycles", "xy": f"{args.spacing:g} mm grid, "
                        f"{args.cycles} cycles, z compensation ({SCHEME}) on", "scheme": SCHEME,
                        "camera_verification": f"{args.verify_spacing:g} mm grid, 1 cycle",
                        "engraving": f"4 mm grid ({len(eng_pts)} points), {args.dpi} dpi, scanner calibrated",
                        "camera_means_over": f"|y| <= {ylim:.0f} mm (the engraving's sheet)"},
           "before": {"camera_laser_mean_abs_mm": {a: before_cam[a]["mean_abs_mm"] for a in "xy"},
                      "engraving_mean_abs_mm": before_eng, "paper_engraving": {"x": 0.673, "y": 0.598},
                      "paper_camera_laser": {"x": 0.665, "y": 0.644}},
           "good_board": g, "board_3pct_short_in_y": s,
           "paper_after_engraving_mean_abs_mm": {"x": 0.143, "y": 0.276},
           "targets": {"good_board_diff_mean_abs_mm": 0.02, "short_board_engraving_sy": "0.97 or 1.03 (+-0.005)",
                       "short_board_engraving_mean_abs_y_mm": "> 0.5", "short_board_camera_mean_abs_y_mm": "< 0.2"},
           "checks": {"good_board_agree": bool(agree), "short_board_engraving_shows_scale": bool(shows),
                      "short_board_camera_does_not": bool(camera_blind)},
           "wall_total_s": round(time.perf_counter() - t0, 1)}
    out["pass"] = bool(agree and shows and camera_blind)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
