"""The compiled bicubic B-spline evaluation (pkmcal.fitting._bspline) against scipy's."""

import numpy as np
import pytest
from scipy.interpolate import NdBSpline, RectBivariateSpline

from pkmcal.fitting import make_fitter
from pkmcal.fitting._bspline import bicubic_eval
from pkmcal.fitting.grid import predict_stacked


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
