"""The compiled bicubic B-spline evaluation (pkmcal.fitting._bspline) against scipy's."""

import numpy as np
import pytest
from scipy.interpolate import NdBSpline, RectBivariateSpline

from pkmcal.fitting import make_fitter
from pkmcal.fitting._bspline import bicubic_eval, bicubic_eval_pairs
from pkmcal.fitting.grid import predict_pairs, predict_stacked


def _splines(x, y, k, rng):
    return [RectBivariateSpline(x, y, rng.normal(size=(len(x), len(y))), kx=3, ky=3, s=0) for _ in range(k)]


def _points(x, y, n, rng, margin=0.0):
    px = rng.uniform(x[0] - margin, x[-1] + margin, n)
    py = rng.uniform(y[0] - margin, y[-1] + margin, n)
    # the ends, the knots themselves, and points beyond (the end intervals' polynomials)
    px[:6] = [x[0], x[-1], x[0], x[-1], x[2], x[-3]]
    py[:6] = [y[0], y[-1], y[-1], y[0], y[1], y[-2]]
    return px, py


@pytest.mark.parametrize("ni, nj", [(4, 4), (5, 9), (12, 7), (31, 29), (60, 4)])
@pytest.mark.parametrize("margin", [0.0, 1.5])
def test_whole_number_knots_equal_scipy(ni, nj, margin):
    """Node-unit lattices, as the bicubic grid fitter builds them: the cell lookup and the uniform basis."""
    rng = np.random.default_rng(ni * 100 + nj)
    x, y = np.arange(ni, dtype=float), np.arange(nj, dtype=float)
    sp = _splines(x, y, 3, rng)
    tx, ty = sp[0].get_knots()
    c = np.stack([s.get_coeffs().reshape(len(tx) - 4, len(ty) - 4) for s in sp], axis=-1)
    px, py = _points(x, y, 5000, rng, margin)
    want = NdBSpline((tx, ty), c, 3)(np.column_stack([px, py]))
    got = bicubic_eval(tx, ty, c, px, py)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()))
    # RectBivariateSpline.ev clamps to the knots' range (the fitters clip before they evaluate): inside it
    cx, cy = np.clip(px, x[0], x[-1]), np.clip(py, y[0], y[-1])
    np.testing.assert_allclose(bicubic_eval(tx, ty, c[:, :, 1], cx, cy), sp[1].ev(cx, cy), rtol=0, atol=1e-11)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_other_knots_equal_scipy(seed):
    """Knots that are not whole numbers (uneven lattices): bisection and the general recursion."""
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.uniform(0.3, 2.0, 11))
    y = np.cumsum(rng.uniform(0.1, 0.5, 8)) - 1.0
    sp = _splines(x, y, 2, rng)
    tx, ty = sp[0].get_knots()
    c = np.stack([s.get_coeffs().reshape(len(tx) - 4, len(ty) - 4) for s in sp], axis=-1)
    px, py = _points(x, y, 3000, rng, margin=0.5)
    want = NdBSpline((tx, ty), c, 3)(np.column_stack([px, py]))
    np.testing.assert_allclose(bicubic_eval(tx, ty, c, px, py), want, rtol=0, atol=1e-11)


def test_not_finite_points_give_nan_and_bad_shapes_are_refused():
    x = np.arange(6, dtype=float)
    (sp,) = _splines(x, x, 1, np.random.default_rng(5))
    tx, ty = sp.get_knots()
    c = sp.get_coeffs().reshape(len(tx) - 4, len(ty) - 4)
    got = bicubic_eval(tx, ty, c, np.array([1.0, np.nan, np.inf, 2.0]), np.array([1.0, 1.0, 1.0, -np.inf]))
    assert np.isfinite(got[0]) and np.isnan(got[1:]).all()
    with pytest.raises(ValueError, match="len\\(knots\\) - 4"):
        bicubic_eval(tx, ty, c[:-1], [1.0], [1.0])


def test_bicubic_fitter_and_stacked_prediction_unchanged():
    """The fitter's predictions and predict_stacked's are the spline's own (RectBivariateSpline.ev)."""
    rng = np.random.default_rng(9)
    g = np.array([[x, y] for x in np.arange(-60.0, 61.0, 10.0) for y in np.arange(-50.0, 51.0, 10.0)
                  if x * x + y * y <= 60.0 ** 2])
    fits = [make_fitter("bicubic").fit(g, np.sin(g[:, 0] / 17.0 + k) * np.cos(g[:, 1] / 23.0) + 0.01 * k)
            for k in range(3)]
    pts = rng.uniform(-70.0, 70.0, (4000, 2))
    pts[:3] = [[np.nan, 0.0], [0.0, 0.0], [1e9, 0.0]]
    for f in fits:
        ni, nj = f.nodes_.shape
        fi = np.clip((pts[:, 0] - f.origin[0]) / f.spacing_ - f.index_origin_[0], 0, ni - 1)
        fj = np.clip((pts[:, 1] - f.origin[1]) / f.spacing_ - f.index_origin_[1], 0, nj - 1)
        ok = np.isfinite(pts).all(axis=1)
        got = f.predict(pts)
        np.testing.assert_allclose(got[ok], f._spline.ev(fi[ok], fj[ok]), rtol=0, atol=1e-12)
        assert np.isnan(got[~ok]).all()
    stacked = predict_stacked(fits, pts)
    np.testing.assert_allclose(stacked, np.column_stack([f.predict(pts) for f in fits]), rtol=0, atol=1e-12,
                               equal_nan=True)


def _blend_grid(scheme, n_planes, n_dirs, rng):
    g = np.array([[x, y] for x in np.arange(-50.0, 51.0, 10.0) for y in np.arange(-40.0, 41.0, 10.0)
                  if x * x + y * y <= 50.0 ** 2])
    return [[make_fitter(scheme).fit(g, rng.normal(size=len(g)) + 0.1 * j * g[:, 0] / 50.0) for _ in range(n_dirs)]
            for j in range(n_planes)]


@pytest.mark.parametrize("scheme", ["bicubic", "bilinear"])
def test_pairs_equal_the_blend_of_every_fitter(scheme):
    """predict_pairs (the compiled pair kernel for bicubic fitters, the general route for others) equals
    (1 - t) F[k] + t F[k + 1] from each fitter's own predict, t inside and outside [0, 1]."""
    rng = np.random.default_rng(11)
    grid = _blend_grid(scheme, 4, 2, rng)
    pts = rng.uniform(-60.0, 60.0, (3000, 2))
    pts[:2] = [[np.nan, 0.0], [0.0, np.inf]]
    k = rng.integers(0, 3, len(pts))
    t = rng.uniform(-0.5, 1.5, len(pts))
    t[2] = np.nan
    own = np.stack([np.column_stack([f.predict(pts) for f in row]) for row in grid], axis=1)  # (M, P, D)
    rows = np.arange(len(pts))
    want = (1 - t)[:, None] * own[rows, k] + t[:, None] * own[rows, k + 1]
    got = predict_pairs(grid, pts, k, t)
    assert got.shape == (len(pts), 2)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, equal_nan=True)
    assert np.isnan(got[:3]).all() and np.isfinite(got[3:]).all()


def test_pair_kernel_equals_two_evaluations_and_refuses_bad_input():
    rng = np.random.default_rng(12)
    x, y = np.arange(9, dtype=float), np.arange(7, dtype=float)
    sp = _splines(x, y, 6, rng)
    tx, ty = sp[0].get_knots()
    c = np.stack([s.get_coeffs().reshape(len(tx) - 4, len(ty) - 4) for s in sp], axis=-1).reshape(
        len(tx) - 4, len(ty) - 4, 2, 3)                      # 2 quantities on 3 sets
    px, py = _points(x, y, 2000, rng, margin=1.0)
    k = rng.integers(0, 2, len(px))
    t = rng.uniform(0.0, 1.0, len(px))
    every = np.stack([bicubic_eval(tx, ty, c[:, :, :, j], px, py) for j in range(3)], axis=1)   # (N, 3, 2)
    rows = np.arange(len(px))
    want = (1 - t)[:, None] * every[rows, k] + t[:, None] * every[rows, k + 1]
    np.testing.assert_allclose(bicubic_eval_pairs(tx, ty, c, px, py, k, t), want, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="0..1"):
        bicubic_eval_pairs(tx, ty, c, px[:3], py[:3], [0, 2, 1], t[:3])
    with pytest.raises(ValueError, match="one value per point"):
        bicubic_eval_pairs(tx, ty, c, px[:3], py[:3], [0, 1], t[:3])
    with pytest.raises(ValueError, match="P >= 2"):
        bicubic_eval_pairs(tx, ty, c[:, :, :, :1], px[:3], py[:3], [0, 0, 0], t[:3])


def test_predict_pairs_refuses_bad_sets():
    grid = _blend_grid("bicubic", 2, 1, np.random.default_rng(13))
    with pytest.raises(ValueError, match="P >= 2 sets"):
        predict_pairs(grid[:1], [[0.0, 0.0]], [0], [0.5])
    with pytest.raises(ValueError, match="k must lie in 0..0"):
        predict_pairs(grid, [[0.0, 0.0]], [1], [0.5])
    unfitted = make_fitter("bicubic")
    with pytest.raises(Exception, match="not fitted"):
        predict_pairs([grid[0], [unfitted]], [[0.0, 0.0]], [0], [0.5])
