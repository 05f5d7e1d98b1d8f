"""Compensated G-code: throughput and along-path deviation; one JSON line.

(a) Throughput: a synthetic job of 300 000 G1 moves (short infill-like moves
and long travels, with E, F and comments) is compensated with a cubic xyz
Compensation fitted on the simulated ``paper_like`` machine (5 mm grid,
deviations of the exact inverse). Moves per minute of CPU time of this
(single-threaded) process, median of 3 runs; target >= 1e6; wall times are
printed beside it (they depend on what else runs on the machine). Baseline in
the same process: a naive per-move loop that calls ``command_from_physical``
one point at a time (same split rule), run on a subset, in moves per minute.

(b) Along-path deviation on the simulator: chords across the workspace are
compensated with the oracle (exact inverse of the true machine, extrapolate),
each written segment is sampled densely, the samples are pushed through the
true machine (``OracleCompensation.physical_from_command``: the true position
map ``world.true_position_map`` in the oracle's table frame; ground truth,
allowed in a benchmark) and their distance from the requested straight line is
measured: max must be <= tolerance (0.005 and 0.001 mm). The command-space
chord deviation of the fitted cubic compensation is reported too.

Usage: python benchmarks/bench_gcode.py [--moves N] [--runs R]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import time

import numpy as np

from pkmcal.compensation import Compensation, Region
from pkmcal.drivers import open_sim_rig
from pkmcal.fitting import make_fitter
from pkmcal.export.gcode import CompensateReport, compensate_lines, iter_moves
from pkmcal.sim import OracleCompensation
from pkmcal.workspace import PAPER_RADIUS, CircularGrid

TARGET_MOVES_PER_MIN = 1e6


def fitted_cubic(oracle) -> Compensation:
    grid = CircularGrid(PAPER_RADIUS, 5.0).points
    dev = oracle.deviation(grid)
    fits = [make_fitter("cubic").fit(grid[:, :2], dev[:, k]) for k in range(3)]
    return Compensation(x=fits[0], y=fits[1], z=fits[2], region=Region((0.0, 0.0), PAPER_RADIUS))


def synthetic_job(n: int, rng: np.random.Generator) -> list[str]:
    """n G1 moves: random walks of short extruding moves, long travels every 50 moves."""
    lines = ["; synthetic job\n", "G21\n", "G90\n", "M83\n", "G92 E0\n", "G1 X0 Y0 Z0.2 F3000\n"]
    x = y = 0.0
    z = 0.2
    for i in range(n):
        if i % 50 == 0:
            r = 115.0 * np.sqrt(rng.uniform())
            a = rng.uniform(0.0, 2 * np.pi)
            x, y = r * np.cos(a), r * np.sin(a)
            lines.append(f"G1 X{x:.3f} Y{y:.3f} F9000 ; travel\n")
            continue
        x = float(np.clip(x + rng.normal(0, 0.8), -85, 85))
        y = float(np.clip(y + rng.normal(0, 0.8), -85, 85))
        feed = " F1800" if i % 50 == 1 else ""
        lines.append(f"G1 X{x:.3f} Y{y:.3f} E{abs(rng.normal(0.03, 0.01)):.5f}{feed}\n")
        if i % 1000 == 999:
            z += 0.2
            lines.append(f";LAYER_CHANGE\nG1 Z{z:.2f} F600\nM117 layer {i // 1000}\n")
    return lines


_WORD = re.compile(r"([XYZEF])(-?\d*\.?\d*)")


def naive(lines, comp, tol: float) -> int:
    """Per move, one command_from_physical call per point; same split rule, recursive bisection."""
    pos = None
    out = []
    moves = 0

    def C(p):
        return comp.command_from_physical(p)

    def split(p0, p1, c0, c1, depth=0):
        cs = [C(p0 + t * (p1 - p0)) for t in (0.25, 0.5, 0.75)]
        u = c1 - c0
        L = np.linalg.norm(u)
        dev = max(np.linalg.norm((c - c0) - (np.dot(c - c0, u) / L ** 2) * u) if L > 1e-12 else
                  np.linalg.norm(c - c0) for c in cs)
        if dev <= tol or depth > 20:
            return [c1]
        pm = 0.5 * (p0 + p1)
        return split(p0, pm, c0, cs[1], depth + 1) + split(pm, p1, cs[1], c1, depth + 1)

    for line in lines:
        code = line.split(";")[0].strip()
        if not code.startswith("G1"):
            out.append(line)
            continue
        w = dict(_WORD.findall(code))
        new = np.array(pos if pos is not None else [0.0, 0.0, 0.0], dtype=float)
        for k, a in enumerate("XYZ"):
            if a in w:
                new[k] = float(w[a])
        if pos is None:
            pos = new
            out.append(line)
            continue
        moves += 1
        c0, c1 = C(pos), C(new)
        for c in split(pos, new, c0, c1):
            out.append(f"G1 X{c[0]:.4f} Y{c[1]:.4f} Z{c[2]:.4f}\n")
        pos = new
    return moves


def chords(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """(n, 2, 3) chords between random points on a circle, at z = 0 and z = 5 mm."""
    a = rng.uniform(0, 2 * np.pi, (n, 2))
    p = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros((n, 2))], axis=-1)
    p[n // 2:, :, 2] = 5.0
    return p


def chord_job(segs: np.ndarray) -> list[str]:
    lines = ["G90\n"]
    for p0, p1 in segs:
        lines.append(f"G0 X{p0[0]:.4f} Y{p0[1]:.4f} Z{p0[2]:.4f}\n")
        lines.append(f"G1 X{p1[0]:.4f} Y{p1[1]:.4f} Z{p1[2]:.4f} F1200\n")
    return lines


def written_segments(out_lines):
    """The written command polylines of the G1 chords, (k+1, 3) each; the G0 between them separate them."""
    polys, cur = [], None
    for m in iter_moves(out_lines):
        if m.rapid:
            cur = None
            continue
        if cur is None:
            cur = [m.start]
            polys.append(cur)
        cur.append(m.end)
    return [np.array(p) for p in polys]


def physical_deviation(oracle, polys, job_segs, per_segment: int = 40) -> np.ndarray:
    """Distances [mm] of densely sampled physical paths from the requested lines."""
    out = []
    s = (np.arange(per_segment) + 0.5) / per_segment
    for poly, (p0, p1) in zip(polys, job_segs):
        a, b = poly[:-1], poly[1:]
        cmd = (a[:, None, :] + s[None, :, None] * (b - a)[:, None, :]).reshape(-1, 3)
        cmd = np.vstack([cmd, poly])
        phys = oracle.physical_from_command(cmd)
        u = (p1 - p0) / np.linalg.norm(p1 - p0)
        w = phys - p0
        perp = w - (w @ u)[:, None] * u
        out.append(np.linalg.norm(perp, axis=1))
    return np.concatenate(out)


def command_deviation(comp, polys, job_segs, samples: int = 4000) -> float:
    """Largest distance [mm] of the ideal command curve C(p(t)) from the written polyline."""
    worst = 0.0
    t = np.linspace(0.0, 1.0, samples)
    for poly, (p0, p1) in zip(polys, job_segs):
        curve = comp.command_from_physical(p0 + t[:, None] * (p1 - p0), extrapolate=True)
        a, b = poly[:-1], poly[1:]
        d = b - a
        L2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-30)
        best = np.full(samples, np.inf)
        for k in range(len(a)):
            w = curve - a[k]
            h = np.clip(w @ d[k] / L2[k], 0.0, 1.0)
            best = np.minimum(best, np.linalg.norm(w - h[:, None] * d[k], axis=1))
        worst = max(worst, float(best.max()))
    return worst


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--moves", type=int, default=300_000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--chords", type=int, default=24)
    args = ap.parse_args()
    rng = np.random.default_rng(20240611)
    rig = open_sim_rig("paper_like")
    oracle = OracleCompensation(rig.world, directions=(0.0, 0.0, 0.0))
    cubic = fitted_cubic(oracle)

    # (a) throughput
    job = synthetic_job(args.moves, rng)
    # The rate is per CPU second of this process (one core; the machine may be
    # shared, so wall time is reported beside it).
    times, walls = [], []
    rep = None
    for _ in range(args.runs):
        rep = CompensateReport()
        t, w = time.process_time(), time.perf_counter()
        size = sum(len(line) for line in compensate_lines(job, cubic, report=rep))
        times.append(time.process_time() - t)
        walls.append(time.perf_counter() - w)
    t_med = statistics.median(times)
    rate = rep.moves / t_med * 60.0
    subset = job[: min(len(job), 6000)]
    t = time.process_time()
    n_naive = naive(subset, cubic, 0.005)
    rate_naive = n_naive / (time.process_time() - t) * 60.0

    # (b) along-path deviation with the exact inverse, and the cubic's command-space deviation
    segs = chords(rng, args.chords, 120.0)
    job_b = chord_job(segs)
    dev = {}
    for tol in (0.005, 0.001):
        rep_b = CompensateReport()
        out = list(compensate_lines(job_b, oracle, tolerance=tol, extrapolate=True, report=rep_b))
        polys = written_segments(out)
        assert len(polys) == len(segs)
        d = physical_deviation(oracle, polys, segs)
        out_c = list(compensate_lines(job_b, cubic, tolerance=tol))
        polys_c = written_segments(out_c)
        dc = command_deviation(cubic, polys_c, segs)
        dev[tol] = {"physical_max": float(d.max()), "physical_p99": float(np.percentile(d, 99)),
                    "segments_per_chord": float(np.mean([len(p) - 1 for p in polys])),
                    "estimate_max": rep_b.max_deviation,
                    "cubic_command_max": dc, "cubic_segments_per_chord": float(np.mean([len(p) - 1 for p in polys_c]))}
    ok_a = rate >= TARGET_MOVES_PER_MIN
    ok_b = all(v["physical_max"] <= tol for tol, v in dev.items())
    ok_c = all(v["cubic_command_max"] <= tol * 1.02 + 1e-4 for tol, v in dev.items())
    print(json.dumps({
        "bench": "gcode",
        "moves": rep.moves, "lines": rep.lines, "split": rep.split, "segments": rep.segments,
        "output_mb": round(size / 1e6, 2),
        "cpu_seconds_median": round(t_med, 3), "cpu_seconds_runs": [round(x, 3) for x in times],
        "wall_seconds_runs": [round(x, 3) for x in walls],
        "moves_per_min": round(rate), "target_moves_per_min": TARGET_MOVES_PER_MIN,
        "baseline_naive_moves_per_min": round(rate_naive), "speedup_vs_naive": round(rate / rate_naive, 1),
        "tolerance_0.005": {k: (round(v, 6) if isinstance(v, float) else v) for k, v in dev[0.005].items()},
        "tolerance_0.001": {k: (round(v, 6) if isinstance(v, float) else v) for k, v in dev[0.001].items()},
        "chords": len(segs), "chord_radius_mm": 120.0,
        "pass_throughput": ok_a, "pass_physical_deviation": ok_b, "pass_command_deviation": ok_c,
        "pass": bool(ok_a and ok_b and ok_c)}))


if __name__ == "__main__":
    main()
