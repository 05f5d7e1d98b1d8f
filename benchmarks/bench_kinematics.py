"""Kinematics and compensation throughput on one core.

Prints one JSON line: medians over repeats of inverse + forward kinematics of
10^6 points and of compensating 10^6 targets (z cubic, x and y cubic), beside a
baseline run in the same process: a straightforward einsum/np.cross version of
the same kinematics, so the figure can be read on any machine.
Target (issue 2): each under 1 s.
"""

import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from pkmcal.compensation import Compensation, Region  # noqa: E402
from pkmcal.fitting import PolynomialFitter  # noqa: E402
from pkmcal.kinematics import DeltaGeometry  # noqa: E402
from pkmcal.sim import load_machine_spec  # noqa: E402

N = 1_000_000
REPEATS = 5


def baseline_roundtrip(geom: DeltaGeometry, r: np.ndarray) -> np.ndarray:
    """The textbook vectorised form (einsum, np.cross): the reference speed."""
    feet, u, L = geom.tower_feet, geom.tower_directions, np.array(geom.rod_length)
    d = r[:, None, :] - feet[None]
    ud = np.einsum("nkj,kj->nk", d, u)
    a = ud + np.sqrt(ud ** 2 - np.einsum("nkj,nkj->nk", d, d) + L ** 2)
    P = feet[None] + a[:, :, None] * u[None]
    P1, P2, P3 = P[:, 0], P[:, 1], P[:, 2]
    ex = (P2 - P1) / np.linalg.norm(P2 - P1, axis=1)[:, None]
    i = np.einsum("nj,nj->n", ex, P3 - P1)
    t = P3 - P1 - i[:, None] * ex
    j = np.linalg.norm(t, axis=1)
    ey = t / j[:, None]
    ez = np.cross(ex, ey)
    dd = np.linalg.norm(P2 - P1, axis=1)
    x = (L[0] ** 2 - L[1] ** 2 + dd ** 2) / (2 * dd)
    y = (L[0] ** 2 - L[2] ** 2 + i ** 2 + j ** 2) / (2 * j) - i / j * x
    z = np.sqrt(L[0] ** 2 - x ** 2 - y ** 2) * np.where(ez[:, 2] > 0, -1, 1)
    return P1 + x[:, None] * ex + y[:, None] * ey + z[:, None] * ez


def median_time(fn, repeats=REPEATS):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main():
    rng = np.random.default_rng(0)
    geom = load_machine_spec("paper_like").true
    ang = rng.uniform(0, 2 * np.pi, N)
    rad = 127.49 * np.sqrt(rng.uniform(0, 1, N))
    r = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0, 100, N)])

    def ours():
        return geom.position_from_carriages(geom.carriages_from_position(r))

    err = float(np.abs(ours() - r).max())
    t_kin = median_time(ours)
    t_base = median_time(lambda: baseline_roundtrip(geom, r))

    grid = np.column_stack([rng.uniform(-120, 120, 2000), rng.uniform(-120, 120, 2000)])
    keep = np.hypot(grid[:, 0], grid[:, 1]) < 127
    fit = lambda v: PolynomialFitter(3).fit(grid[keep], v[keep])  # noqa: E731
    comp = Compensation(x=fit(1e-3 * grid[:, 0]), y=fit(1e-3 * grid[:, 1]), z=fit(1e-5 * grid[:, 0] * grid[:, 1]),
                        region=Region((0.0, 0.0), 127.49))
    t_comp = median_time(lambda: comp.command_from_physical(r))
    print(json.dumps({
        "benchmark": "kinematics", "points": N, "repeats": REPEATS,
        "inverse_plus_forward_s": round(t_kin, 4), "baseline_einsum_s": round(t_base, 4),
        "speedup_vs_baseline": round(t_base / t_kin, 2), "roundtrip_max_error_mm": err,
        "compensate_xyz_cubic_s": round(t_comp, 4),
        "target_s": 1.0, "pass": bool(t_kin < 1.0 and t_comp < 1.0 and err < 1e-9),
    }))


if __name__ == "__main__":
    main()
