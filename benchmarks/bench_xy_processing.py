"""Processing one 2053-point x-y cycle from the PNG files on disk; one JSON line.

Scans one cycle of the paper's 5 mm grid on paper_like (images to a temporary
folder, ~1.2 GB), then processes every image pair (corners, homography, laser
spot) with a process pool over all cores. Beside it, in the same process: the
same work on one core for a subset of 200 pairs (CPU time per pair,
``time.thread_time``, PNG decoding included), current and baseline in turn on
each pair: the baseline is the code before issue 14's speed work (OpenCV's
``cv2.imdecode`` and the frozen copy ``benchmarks/baseline_vision``); the PNG
decoding of a pair alone (``read_image`` against ``cv2.imdecode``, on the same
files, which the scan wrote with ``encode_png``), and the same decoding of the
pair written as OpenCV writes it (``cv2.imencode``, Huffman-only, as the scan
did before); and the paper's Table I (23 min a cycle).
Target (issue 14): the whole cycle in at most 10 s on this 2-core machine.
Usage: python benchmarks/bench_xy_processing.py [--spacing MM]
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pkmcal.common.images import decode_grey_png
from pkmcal.drivers import open_sim_rig
from pkmcal.workflow.procedures import run_xy_scan
from pkmcal.session import Session
from pkmcal.workspace import PAPER_RADIUS, CircularGrid
from pkmcal.workflow.xyprocess import process_pair, process_xy_session

sys.path.insert(0, str(Path(__file__).resolve().parent))
import baseline_vision.corners as base_corners  # noqa: E402
import baseline_vision.measure as base_measure  # noqa: E402

TARGET_S = 10.0


def baseline_pair(root, row, opts):
    """One pair the way it was processed before issue 14's speed work: cv2.imdecode, the frozen measure_point."""
    imgs = [cv2.imdecode(np.fromfile(Path(root) / row[k], dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            for k in ("laser_png", "led_png")]
    o = {k: v for k, v in opts.items() if k != "intrinsics"}
    try:
        base_measure.measure_point(imgs[0], imgs[1], **o)
    except base_corners.DetectionFailure:
        pass


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spacing", type=float, default=5.0)
    args = ap.parse_args()
    grid = CircularGrid(PAPER_RADIUS, args.spacing)
    rig = open_sim_rig("paper_like")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "xy"
        t = time.perf_counter()
        run_xy_scan(rig, path, grid, cycles=1, progress=False)
        t_scan = time.perf_counter() - t
        size_mb = sum(f.stat().st_size for f in path.rglob("*.png")) / 1e6
        load_before = os.getloadavg()[0]
        t = time.perf_counter()
        res = process_xy_session(path, progress=False)
        t_all = time.perf_counter() - t
        rows = Session.load(path).records().to_dict("records")[:200]
        opts = {"square": 10.0, "detector": "opencv", "locator": "weighted", "image_axes": "x+y-",
                "expected_shape": (875, 700), "intrinsics": None}
        cur, base = [], []
        dec = {"fast_decoder_encode_png_file": [], "cv2_imdecode_encode_png_file": [],
               "fast_decoder_opencv_written": [], "cv2_imdecode_opencv_written": []}
        cv_flags = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
        new_bytes = old_bytes = 0

        def cpu(key, fn, items):
            t = time.thread_time()
            out = [fn(b) for b in items]
            dec[key].append(time.thread_time() - t)
            return out

        for r in rows:
            t = time.thread_time()
            process_pair(str(path), r, opts)
            cur.append(time.thread_time() - t)
            t = time.thread_time()
            baseline_pair(str(path), r, opts)
            base.append(time.thread_time() - t)
            # The pair's two files decoded from their bytes, and the same pixels as OpenCV writes
            # them (its adaptive filters: the scan's format before issue 14).
            new = [(path / r[k]).read_bytes() for k in ("laser_png", "led_png")]
            imgs = cpu("fast_decoder_encode_png_file", decode_grey_png, new)
            cpu("cv2_imdecode_encode_png_file", lambda b: cv2.imdecode(np.frombuffer(b, np.uint8), -1), new)
            old = [cv2.imencode(".png", im, cv_flags)[1].tobytes() for im in imgs]
            cpu("fast_decoder_opencv_written", decode_grey_png, old)
            cpu("cv2_imdecode_opencv_written", lambda b: cv2.imdecode(np.frombuffer(b, np.uint8), -1), old)
            new_bytes += sum(map(len, new))
            old_bytes += sum(map(len, old))
        per_pair_1core = float(np.median(cur))
        per_pair_base = float(np.median(base))
    flagged = int((res["flag"] != "").sum())
    print(json.dumps({
        "benchmark": "xy_processing", "pairs": len(res), "cores": os.cpu_count(), "png_mb": round(size_mb),
        "scan_wall_s": round(t_scan, 1), "process_wall_s_all_cores": round(t_all, 2),
        "load_avg_1min_before_processing": round(load_before, 1), "load_avg_1min_after": round(os.getloadavg()[0], 1),
        "per_pair_cpu_ms_one_core_incl_png_decode": round(per_pair_1core * 1000, 2),
        "baseline_per_pair_cpu_ms_one_core": round(per_pair_base * 1000, 2),
        "speedup_per_pair_vs_baseline": round(per_pair_base / per_pair_1core, 2),
        "png_decode_cpu_ms_per_pair": {k: round(float(np.median(v)) * 1000, 2) for k, v in dec.items()},
        "png_kb_per_stop": {"encode_png": round(new_bytes / len(rows) / 1e3, 1),
                            "cv2_imencode_huffman": round(old_bytes / len(rows) / 1e3, 1)},
        "workers": os.cpu_count(),
        "baseline": "cv2.imdecode + frozen copy benchmarks/baseline_vision (pkmcal 37b1cce)",
        "one_core_extrapolated_s": round(per_pair_1core * len(res), 1),
        "speedup_all_cores": round(per_pair_1core * len(res) / t_all, 2),
        "flagged_pairs": flagged, "paper_min_per_cycle": 23.0, "target_s": TARGET_S,
        "pass": bool(t_all <= TARGET_S and len(res) == grid.size),
    }))


if __name__ == "__main__":
    main()
