"""The GP's probe-row noise term: a synthetic bed mesh whose rows carry offsets of a known spread.

The truth: a smooth field drawn from a squared-exponential process, plus one
offset per probe row (a line of constant y, as a firmware probes a mesh), plus
white reading noise. The fit sees the coarse sub-grid (every 2nd node, as the
headline protocol), and is scored on the other nodes: on fitted rows (whose
offsets the fit saw) and on rows it never saw (offsets of their own).
"""

import numpy as np
import pytest
from scipy.linalg import cholesky
from scipy.spatial.distance import cdist

from pkmcal.fitting import GaussianProcessFitter, fitter_from_dict
from pkmcal.fitting.gp import probe_lines
from pkmcal.workspace import CircularGrid

STEP = 10.0
PTS = CircularGrid(100.0, STEP).points[:, :2]       # 317 nodes, 21 rows
IJ = np.rint(PTS / STEP).astype(int)
TRAIN = (IJ % 2 == 0).all(axis=1)                   # 89 nodes on 11 rows
ON_FITTED_ROW = IJ[:, 1] % 2 == 0
ROW_SD, NOISE = 0.008, 0.002


def _map(row_sd: float, seed: int = 3):
    rng = np.random.default_rng(seed)
    K = 0.04 ** 2 * np.exp(-0.5 * (cdist(PTS, PTS) / 45.0) ** 2) + 1e-10 * np.eye(len(PTS))
    field = cholesky(K, lower=True) @ rng.normal(size=len(PTS))
    offsets = rng.normal(0.0, row_sd, IJ[:, 1].max() - IJ[:, 1].min() + 1)
    return field, field + offsets[IJ[:, 1] - IJ[:, 1].min()] + rng.normal(0.0, NOISE, len(PTS)), offsets


SEEDS = (3, 4, 5)
"""Three maps: about 10 unseen rows each, too few offsets for one map's coverage to say much."""


@pytest.fixture(scope="module")
def maps():
    out = []
    for seed in SEEDS:
        field, readings, offsets = _map(ROW_SD, seed)
        fits = {m: GaussianProcessFitter(kernel="rbf", row_noise=m).fit(PTS[TRAIN], readings[TRAIN])
                for m in ("auto", "none")}
        out.append((field, readings, offsets, fits))
    return out


@pytest.fixture(scope="module")
def rows_map(maps):
    return maps[0]


def _inside(f, readings, where):
    test = ~TRAIN & where
    err = f.predict(PTS[test]) - readings[test]
    return np.abs(err) < 2.0 * f.predict_std(PTS[test], include_noise=True)


def _coverage(maps, model, where):
    return float(np.mean(np.concatenate([_inside(m[3][model], m[1], where) for m in maps])))


def test_the_likelihood_picks_the_row_term_and_recovers_its_spread(maps):
    for _, _, offsets, fits in maps:
        f = fits["auto"]
        assert f.row_noise_ == "rows", f.result_["row_noise_scores"]
        assert set(f.result_["row_noise_scores"]) == {"none", "rows", "rows+columns"}
        # the truth the fit could see: the offsets of the 11 fitted rows (their own spread, not the population's)
        seen = offsets[np.unique(IJ[TRAIN, 1]) - IJ[:, 1].min()]
        assert f.row_std_ == pytest.approx(np.std(seen), rel=0.35)
        assert f.noise_std_ == pytest.approx(NOISE, rel=0.5)
        assert f.column_std_ == 0.0


def test_readings_on_rows_the_fit_never_saw_are_covered_only_with_the_row_term(maps):
    for where in (ON_FITTED_ROW, ~ON_FITTED_ROW):
        assert 0.88 <= _coverage(maps, "auto", where) <= 1.0
    # white noise alone: the unseen rows' offsets fall outside its error bars
    assert _coverage(maps, "none", ~ON_FITTED_ROW) < 0.75


def test_the_row_term_is_noise_not_shape(rows_map):
    field, _, _, fits = rows_map
    f = fits["auto"]
    test = ~TRAIN
    # the function's own error bars (no noise) cover the true field, which has no row offsets
    assert np.mean(np.abs(f.predict(PTS[test]) - field[test]) < 2.0 * f.predict_std(PTS[test])) >= 0.9
    # a reading of a new run shares no offset with the fitted rows: wider bars there
    on = ~TRAIN & ON_FITTED_ROW
    same = f.predict_std(PTS[on], include_noise=True)
    new = f.predict_std(PTS[on], include_noise=True, same_run=False)
    assert np.all(new >= same - 1e-12) and np.mean(new) > 1.2 * np.mean(same)


def test_without_row_offsets_the_likelihood_keeps_white_noise():
    _, readings, _ = _map(0.0, seed=5)
    f = GaussianProcessFitter(kernel="rbf", row_noise="auto").fit(PTS[TRAIN], readings[TRAIN])
    assert f.row_noise_ == "none", f.result_["row_noise_scores"]
    assert f.row_std_ == 0.0


def test_roundtrip_keeps_the_row_term(rows_map):
    _, _, _, fits = rows_map
    f = fits["auto"]
    g = fitter_from_dict(f.to_dict())
    q = PTS[~TRAIN][:40]
    assert g.row_noise_ == "rows" and g.row_std_ == pytest.approx(f.row_std_)
    np.testing.assert_allclose(g.predict_std(q, include_noise=True), f.predict_std(q, include_noise=True), rtol=1e-9)
    np.testing.assert_allclose(g.predict(q), f.predict(q), rtol=1e-9, atol=1e-12)


def test_firmware_rounding_is_tolerated_and_off_lattice_points_refused():
    rounded = np.round(PTS * 1.0003, 2)                  # 0.01 mm node positions, a step of 10.003 mm
    ij, lines = probe_lines(rounded)
    np.testing.assert_array_equal(ij - ij.min(axis=0), IJ - IJ.min(axis=0))
    bad = PTS[TRAIN].copy()
    bad[5] += (0.0, 3.7)
    with pytest.raises(ValueError, match=r"point \d+ at \(.*\) mm lies between the lines.*row_noise='none'"):
        GaussianProcessFitter(row_noise="rows", optimize=False).fit(bad, np.zeros(len(bad)))
    with pytest.raises(ValueError, match="unknown row_noise 'row'"):
        GaussianProcessFitter(row_noise="row")
