"""The honest floor of a real mesh: the probing-direction term and each scheme's own floor, against known truths.

Synthetic 15 x 15 meshes (10 mm) stand for a firmware's: a smooth bed, rows
probed in alternate directions (a reading term d_j (a + b x)), white noise.
"""

import math

import numpy as np
import pandas as pd
import pytest

from pkmcal.errormap import ErrorMap
from pkmcal.studies.evaluate import held_out_grid, held_out_split, map_lattice
from pkmcal.studies.realmaps import (direction_term, noise_floor, scheme_floor, scheme_floor_summary,
                                     scheme_floor_table)

N, STEP = 15, 10.0
I, J = np.meshgrid(np.arange(N), np.arange(N), indexing="xy")
XY = np.column_stack([I.ravel(), J.ravel()]) * STEP - 70.0
D = np.where(J.ravel() % 2 == 0, 1.0, -1.0)


def _map(values):
    n = len(values)
    return ErrorMap("z", np.column_stack([XY, np.zeros(n)]), np.asarray(values, float), np.zeros(n),
                    np.ones(n, dtype=int), np.zeros(n, dtype=int), np.full(n, "", dtype=object), {})


def _bed():
    x, y = XY[:, 0] / 70.0, XY[:, 1] / 70.0
    return 0.05 * (x * x + y * y) - 0.02 * x * y + 0.01 * x ** 3


@pytest.mark.parametrize("a, b", [(0.004, 0.2), (0.0, 0.0)])
def test_direction_term_recovers_the_offset_and_slope_that_flip_with_the_row(a, b):
    noise = np.random.default_rng(1).normal(0.0, 0.002, len(XY))
    emap = _map(_bed() + D * (a + b / 1000.0 * XY[:, 0]) + noise)
    t = direction_term(emap)
    assert abs(t["offset_mm"] - a) < 4 * t["offset_se_mm"]
    assert abs(t["slope_mm_per_m"] - b) < 4 * t["slope_se_mm_per_m"]
    assert t["offset_se_mm"] < 0.0005 and t["slope_se_mm_per_m"] < 0.01
    assert t["residual_rms_mm"] == pytest.approx(0.002, rel=0.2)
    assert set(np.unique(t["direction"])) == {-1, 1}


def test_without_noise_the_floor_is_the_direction_term_doubled_on_the_rows_probed_the_other_way():
    a = 0.004
    emap = _map(np.zeros(len(XY)))
    split = held_out_split(emap)
    ij = map_lattice(emap)[0]
    te, tr = split["test"], split["train"]
    other = (ij[te, 1] - ij[tr[0], 1]) % 2 == 1
    f = scheme_floor(emap, ["bilinear", "mesh_klipper", "cubic"], 0.0, term=D * a, draws=1).set_index("scheme")
    # every fitted row was probed one way (+a everywhere in the fit); the others read -a: error 2a there, 0 elsewhere
    expected = 2 * a * other.mean()
    np.testing.assert_allclose(f["floor_mean_abs_mm"], expected, rtol=1e-6)


def test_a_schemes_floor_carries_the_training_noise_beside_the_held_out_readings_own():
    sigma = 0.01
    emap = _map(np.zeros(len(XY)))
    split = held_out_split(emap)
    ij = map_lattice(emap)[0]
    te, tr = split["test"], split["train"]
    odd = (ij[te] - ij[tr[0]]) % 2 == 1
    # bilinear between the fitted nodes: weights (1/2, 1/2) on an edge, (1/4 x 4) in a cell
    lam2 = np.where(odd.all(axis=1), 0.25, 0.5)
    expected = sigma * math.sqrt(2 / math.pi) * np.mean(np.sqrt(1.0 + lam2))
    f = scheme_floor(emap, ["bilinear"], sigma, draws=20, seed=2).set_index("scheme")
    assert f.loc["bilinear", "floor_mean_abs_mm"] == pytest.approx(expected, rel=0.045)
    assert f.loc["bilinear", "floor_mean_abs_mm"] > 1.1 * sigma * math.sqrt(2 / math.pi)


def test_scheme_floor_refuses_bad_arguments():
    emap = _map(np.zeros(len(XY)))
    with pytest.raises(ValueError, match="sigma must be"):
        scheme_floor(emap, ["bilinear"], -1.0)
    with pytest.raises(ValueError, match="one value per point"):
        scheme_floor(emap, ["bilinear"], 0.01, term=np.zeros(3))
    with pytest.raises(ValueError, match="draws must be"):
        scheme_floor(emap, ["bilinear"], 0.01, draws=0)


def test_scheme_floor_table_puts_each_scheme_beside_its_own_floor():
    # Two repeat maps of one machine with a smooth bed (a cubic reproduces it): the cubic's held-out score
    # is its own floor; a third map of that machine with bed detail finer than the fitted spacing is far above.
    rng = np.random.default_rng(4)
    sigma, term = 0.004, D * (0.002 + 0.1 / 1000.0 * XY[:, 0])
    rough = 0.02 * np.sin(XY[:, 0] / 7.0) * np.cos(XY[:, 1] / 9.0)
    maps = [("a", _map(_bed() + term + rng.normal(0, sigma, len(XY)))),
            ("b", _map(_bed() + term + rng.normal(0, sigma, len(XY)))),
            ("c", _map(_bed() + rough + term + rng.normal(0, sigma, len(XY)))),
            ("other", _map(_bed() + rng.normal(0, sigma, len(XY))))]
    groups = {"a": "m1", "b": "m1", "c": "m1", "other": "m2"}
    nf = noise_floor(maps, groups)
    assert set(nf["machines"]) == {"m1"} and nf["machines"]["m1"]["sigma_mm"] == pytest.approx(sigma, rel=0.25)
    schemes = ["cubic", "bilinear"]
    frame = pd.concat([held_out_grid(m, schemes, source=n) for n, m in maps])
    t = scheme_floor_table(maps, frame, nf, draws=4)
    assert set(t["source"]) == {"a", "b", "c"} and set(t["machine"]) == {"m1"}     # "other" has no floor
    r = t.set_index(["source", "scheme"])["ratio"]
    assert 0.8 < r[("a", "cubic")] < 1.25 and 0.8 < r[("b", "cubic")] < 1.25
    assert r[("c", "cubic")] > 1.5
    assert (t["direction_slope_mm_per_m"].iloc[0] > 0.05)
    np.testing.assert_allclose(t["ratio"], t["mean_abs_mm"] / t["floor_mean_abs_mm"])
    s = scheme_floor_summary(t).set_index("scheme")
    assert s.loc["cubic", "maps"] == 3
    assert s.loc["cubic", "median_ratio m1"] == pytest.approx(np.median([r[(k, "cubic")] for k in "abc"]))
    assert scheme_floor_summary(t.iloc[:0]).empty
