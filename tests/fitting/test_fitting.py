"""Tests of pkmcal.fitting: polynomial and lattice fitters."""

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pkmcal.fitting import (SCHEMES, BicubicGridFitter, BilinearGridFitter, Fitter, NotFittedError,
                            PolynomialFitter, fitter_from_dict, make_fitter, monomial_exponents)


def circular_lattice(radius, spacing, center=(0.0, 0.0)):
    """Lattice points center + (i, j)*spacing within radius of center, (N, 2) [mm]."""
    n = int(np.floor(radius / spacing + 1e-9))
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1))
    i, j = i.ravel(), j.ravel()
    keep = (i * i + j * j) * spacing ** 2 <= radius ** 2 * (1 + 1e-12)
    return np.column_stack([i[keep], j[keep]]) * spacing + np.asarray(center, dtype=float)


def points_in_disc(rng, n, radius, center=(0.0, 0.0), include_rim=True):
    """Random points filling a disc, plus points exactly on its rim, (M, 2) [mm]."""
    r = radius * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    pts = np.column_stack([r * np.cos(a), r * np.sin(a)])
    if include_rim:
        a = np.linspace(0, 2 * np.pi, 360, endpoint=False)
        pts = np.vstack([pts, radius * (1 - 1e-12) * np.column_stack([np.cos(a), np.sin(a)])])
    return pts + np.asarray(center, dtype=float)


def poly_eval(coefs, degree, pts):
    return sum(c * pts[:, 0] ** i * pts[:, 1] ** j for c, (i, j) in zip(coefs, monomial_exponents(degree)))


def random_poly(rng, degree, typical=0.2, radius=100.0):
    """Coefficients giving terms of size ~typical [mm] over a radius-sized region."""
    return np.array([rng.normal() * typical / radius ** (i + j) for i, j in monomial_exponents(degree)])


def bilinear_fn(a, b, c, d):
    return lambda p: a + b * p[:, 0] + c * p[:, 1] + d * p[:, 0] * p[:, 1]


def gaussian(p):
    return 0.2 * np.exp(-((p[:, 0] - 20.0) ** 2 + (p[:, 1] + 10.0) ** 2) / (2 * 60.0 ** 2))


GRID = circular_lattice(127.49, 5.0)
RNG_SEED = 20240601


# -- polynomial ------------------------------------------------------------

def test_exponents_follow_paper_order_for_cubic():
    assert monomial_exponents(3) == [(3, 0), (2, 1), (1, 2), (0, 3), (2, 0), (1, 1), (0, 2), (1, 0), (0, 1), (0, 0)]
    assert len(monomial_exponents(5)) == 21


@pytest.mark.parametrize("center", [(0.0, 0.0), (30.0, -12.5)])
def test_cubic_reproduces_exact_cubic_and_unscaled_coefficients(center):
    rng = np.random.default_rng(RNG_SEED)
    pts = circular_lattice(127.49, 5.0, center)
    coefs = random_poly(rng, 3, radius=127.49)
    vals = poly_eval(coefs, 3, pts)
    f = PolynomialFitter().fit(pts, vals)
    assert f.name == "cubic" and f.degree == 3
    np.testing.assert_allclose(f.predict(pts), vals, rtol=0, atol=1e-9)
    probe = points_in_disc(rng, 500, 127.49, center)
    np.testing.assert_allclose(f.predict(probe), poly_eval(coefs, 3, probe), rtol=0, atol=1e-9)
    unscaled = f.coefficients_unscaled()
    assert unscaled.shape == (10,)
    # Compare each coefficient by its contribution over the region: raw
    # coefficients span orders of magnitude.
    sizes = np.array([127.49 ** (i + j) for i, j in monomial_exponents(3)])
    np.testing.assert_allclose(unscaled * sizes, coefs * sizes, rtol=0, atol=1e-9)
    as_dict = f.coefficients_unscaled(as_dict=True)
    assert set(as_dict) == set(monomial_exponents(3))
    assert as_dict[(2, 1)] == pytest.approx(unscaled[1], rel=1e-12, abs=0)
    r = f.result_
    assert r["rank"] == 10 and r["n_points"] == len(pts)
    assert r["rms_residual"] < 1e-10 and np.isfinite(r["condition_number"])


def test_cubic_scaling_is_stored():
    pts = circular_lattice(50.0, 5.0, (10.0, 20.0))
    f = PolynomialFitter().fit(pts, np.zeros(len(pts)))
    np.testing.assert_allclose(f.center_, pts.mean(axis=0))
    assert f.scale_ == pytest.approx(np.max(np.hypot(*(pts - pts.mean(axis=0)).T)))


@pytest.mark.parametrize("degree", [0, 1, 2, 4, 5])
def test_other_degrees_reproduce_their_polynomials(degree):
    rng = np.random.default_rng(degree)
    coefs = random_poly(rng, degree, radius=127.49)
    f = PolynomialFitter(degree=degree).fit(GRID, poly_eval(coefs, degree, GRID))
    assert f.name == ("cubic" if degree == 3 else f"poly{degree}")
    assert f.coefficients_.shape == ((degree + 1) * (degree + 2) // 2,)
    probe = points_in_disc(rng, 300, 127.49)
    np.testing.assert_allclose(f.predict(probe), poly_eval(coefs, degree, probe), rtol=0, atol=1e-9)
    d = f.coefficients_unscaled(as_dict=True)
    for c, e in zip(coefs, monomial_exponents(degree)):
        assert d[e] * 127.49 ** sum(e) == pytest.approx(c * 127.49 ** sum(e), abs=1e-9)


def test_low_degree_cannot_fit_higher_degree_data():
    vals = 1e-4 * GRID[:, 0] ** 2
    f = PolynomialFitter(degree=1).fit(GRID, vals)
    assert f.result_["rms_residual"] > 0.1


def test_ridge_shrinks_coefficients_and_zero_ridge_is_least_squares():
    rng = np.random.default_rng(RNG_SEED)
    vals = poly_eval(random_poly(rng, 3), 3, GRID) + rng.normal(0, 0.01, len(GRID))
    norms = []
    for ridge in (0.0, 1.0, 100.0, 1e4):
        c = PolynomialFitter(ridge=ridge).fit(GRID, vals).coefficients_
        norms.append(np.linalg.norm(c[:-1]))
    assert all(a > b for a, b in zip(norms, norms[1:]))
    assert norms[-1] < 0.05 * norms[0]
    f0 = PolynomialFitter().fit(GRID, vals)
    A = f0._design(*((GRID - f0.center_) / f0.scale_).T)
    np.testing.assert_allclose(f0.coefficients_, np.linalg.lstsq(A, vals, rcond=None)[0], atol=1e-12)


def test_ridge_does_not_shrink_the_constant():
    vals = np.full(len(GRID), 0.7)
    f = PolynomialFitter(ridge=1e6).fit(GRID, vals)
    np.testing.assert_allclose(f.predict(GRID), 0.7, atol=1e-12)


def test_rank_deficient_fit_warns():
    pts = np.column_stack([np.arange(20.0), np.zeros(20)])
    with pytest.warns(RuntimeWarning, match="rank-deficient"):
        f = PolynomialFitter().fit(pts, pts[:, 0] ** 2)
    assert f.result_["rank"] < 10


@pytest.mark.parametrize("bad", [{"degree": -1}, {"degree": 2.5}, {"ridge": -1.0}, {"ridge": float("nan")}])
def test_polynomial_rejects_bad_parameters(bad):
    with pytest.raises(ValueError):
        PolynomialFitter(**bad)


# -- lattice fitters -------------------------------------------------------

@pytest.mark.parametrize("spacing,center", [(5.0, (0.0, 0.0)), (2.5, (0.0, 0.0)), (4.0, (8.0, -12.0))])
def test_bilinear_reproduces_bilinear_functions_inside_circle(spacing, center):
    rng = np.random.default_rng(RNG_SEED)
    f_true = bilinear_fn(0.1, 2e-3, -3e-3, 1e-5)
    pts = circular_lattice(127.49, spacing, center)
    f = BilinearGridFitter().fit(pts, f_true(pts))
    assert f.spacing_ == spacing and f.result_["spacing_inferred"]
    probe = points_in_disc(rng, 20000, 127.49, center)
    np.testing.assert_allclose(f.predict(probe), f_true(probe), rtol=0, atol=1e-12)


def test_bilinear_exact_on_small_grid_with_few_points():
    pts = circular_lattice(12.0, 4.0)
    f_true = bilinear_fn(-0.3, 0.01, 0.02, -0.004)
    f = BilinearGridFitter().fit(pts, f_true(pts))
    probe = points_in_disc(np.random.default_rng(1), 2000, 12.0)
    np.testing.assert_allclose(f.predict(probe), f_true(probe), rtol=0, atol=1e-12)


def test_bilinear_interpolates_between_nodes_not_smooths():
    # A bump at one node: bilinear keeps it to the 4 surrounding cells.
    vals = np.zeros(len(GRID))
    k = np.flatnonzero((GRID == [10.0, 5.0]).all(axis=1))[0]
    vals[k] = 1.0
    f = BilinearGridFitter().fit(GRID, vals)
    assert f.predict([[10.0, 5.0]])[0] == pytest.approx(1.0)
    assert f.predict([[12.5, 5.0]])[0] == pytest.approx(0.5)
    assert f.predict([[12.5, 7.5]])[0] == pytest.approx(0.25)
    assert f.predict([[15.0, 5.0], [30.0, 30.0]]) == pytest.approx([0.0, 0.0])


def test_bilinear_with_missing_points_is_still_exact():
    rng = np.random.default_rng(RNG_SEED)
    f_true = bilinear_fn(0.05, -1e-3, 4e-3, 2e-5)
    interior = np.hypot(GRID[:, 0], GRID[:, 1]) < 110
    drop = interior & (rng.uniform(size=len(GRID)) < 0.1)
    pts = GRID[~drop]
    f = BilinearGridFitter().fit(pts, f_true(pts))
    assert f.result_["n_measured_nodes"] == len(pts)
    probe = points_in_disc(rng, 5000, 127.49)
    np.testing.assert_allclose(f.predict(probe), f_true(probe), rtol=0, atol=1e-12)
    assert not f.measured_[tuple(((GRID[drop][0] / f.spacing_) - f.index_origin_).astype(int))]


def test_bicubic_reproduces_broad_gaussian():
    rng = np.random.default_rng(RNG_SEED)
    for spacing in (2.5, 5.0):
        pts = circular_lattice(127.49, spacing)
        f = BicubicGridFitter().fit(pts, gaussian(pts))
        probe = points_in_disc(rng, 20000, 127.49)
        err = np.abs(f.predict(probe) - gaussian(probe)).max()
        assert err < 5e-4  # 0.25 % of the 0.2 mm amplitude
        np.testing.assert_allclose(f.predict(pts), gaussian(pts), atol=1e-12)


def test_bicubic_with_missing_points():
    rng = np.random.default_rng(RNG_SEED)
    keep = rng.uniform(size=len(GRID)) > 0.1
    f = BicubicGridFitter().fit(GRID[keep], gaussian(GRID[keep]))
    probe = points_in_disc(rng, 5000, 127.49)
    assert np.abs(f.predict(probe) - gaussian(probe)).max() < 2e-3


def test_bicubic_beats_bilinear_on_smooth_data():
    rng = np.random.default_rng(RNG_SEED)
    probe = points_in_disc(rng, 5000, 120.0, include_rim=False)
    errs = {cls.name: np.abs(cls().fit(GRID, gaussian(GRID)).predict(probe) - gaussian(probe)).max()
            for cls in (BilinearGridFitter, BicubicGridFitter)}
    assert errs["bicubic"] < 0.2 * errs["bilinear"]


@pytest.mark.parametrize("cls", [BilinearGridFitter, BicubicGridFitter])
def test_grid_fill_stays_bounded_for_noisy_data(cls):
    # Quadratic extrapolation far from the data would blow noise up ~(distance)^2.
    rng = np.random.default_rng(RNG_SEED)
    f = cls().fit(GRID, rng.normal(0, 0.01, len(GRID)))
    assert np.abs(f.nodes_).max() < 0.5
    corner = f.predict([[200.0, 200.0], [-200.0, 150.0]])
    assert np.all(np.isfinite(corner)) and np.abs(corner).max() < 0.5


@pytest.mark.parametrize("cls", [BilinearGridFitter, BicubicGridFitter])
def test_grid_node_array_is_padded_bounding_rectangle(cls):
    f = cls().fit(GRID, gaussian(GRID))
    n = int(127.49 // 5)
    assert f.nodes_.shape == (2 * n + 3, 2 * n + 3)
    assert f.index_origin_ == (-n - 1, -n - 1)
    assert f.measured_.sum() == len(GRID)
    np.testing.assert_allclose(f.node_x[[0, -1]], [-(n + 1) * 5.0, (n + 1) * 5.0])
    np.testing.assert_allclose(f.node_y, f.node_x)


@pytest.mark.parametrize("cls", [BilinearGridFitter, BicubicGridFitter])
def test_grid_clamps_outside_node_rectangle(cls):
    f = cls().fit(GRID, bilinear_fn(0.1, 1e-3, 2e-3, 0.0)(GRID))
    edge = f.predict([[f.node_x[-1], 0.0], [0.0, f.node_y[0]]])
    far = f.predict([[1e4, 0.0], [0.0, -1e4]])
    np.testing.assert_allclose(far, edge, atol=1e-12)


@pytest.mark.parametrize("cls", [BilinearGridFitter, BicubicGridFitter])
def test_grid_nonfinite_predict_points_give_nan(cls):
    f = cls().fit(GRID, gaussian(GRID))
    out = f.predict([[0.0, 0.0], [np.nan, 1.0], [1.0, np.inf]])
    assert np.isfinite(out[0]) and np.isnan(out[1:]).all()


def test_grid_duplicates_are_averaged():
    pts = np.vstack([GRID, [[0.0, 0.0], [0.0, 0.0]]])
    vals = np.concatenate([np.zeros(len(GRID)), [0.3, 0.6]])
    f = BilinearGridFitter().fit(pts, vals)
    assert f.predict([[0.0, 0.0]])[0] == pytest.approx(0.3)  # mean of 0, 0.3, 0.6
    assert f.result_["rms_residual"] > 0


def test_grid_with_given_spacing_and_origin():
    pts = circular_lattice(40.0, 5.0, (0.5, 0.25))
    f_true = bilinear_fn(0.0, 1e-3, 1e-3, 1e-4)
    with pytest.raises(ValueError, match="pass spacing= and origin="):
        BilinearGridFitter().fit(pts, f_true(pts))
    f = BilinearGridFitter(spacing=5.0, origin=(0.5, 0.25)).fit(pts, f_true(pts))
    assert not f.result_["spacing_inferred"]
    probe = points_in_disc(np.random.default_rng(3), 1000, 40.0, (0.5, 0.25))
    np.testing.assert_allclose(f.predict(probe), f_true(probe), atol=1e-12)


def test_grid_spacing_is_inferred_with_rounding_noise():
    pts = GRID + np.random.default_rng(0).uniform(-1e-9, 1e-9, GRID.shape)
    assert BilinearGridFitter().fit(pts, gaussian(pts)).spacing_ == pytest.approx(5.0, abs=1e-8)


def test_off_lattice_point_error_names_index_and_coordinates():
    pts = GRID.copy()
    pts[7] += [1.3, 0.0]
    with pytest.raises(ValueError) as exc:
        BilinearGridFitter(spacing=5.0).fit(pts, gaussian(pts))
    msg = str(exc.value)
    assert "#7" in msg and f"x={pts[7, 0]:.6g}" in msg and f"y={pts[7, 1]:.6g}" in msg
    assert "spacing" in msg and "origin" in msg
    with pytest.raises(ValueError, match="not on the lattice.*pass spacing="):
        BicubicGridFitter().fit(pts, gaussian(pts))


@pytest.mark.parametrize("bad", [{"spacing": 0.0}, {"spacing": -1.0}, {"origin": (0.0,)}, {"origin": (np.nan, 0)}])
def test_grid_rejects_bad_parameters(bad):
    with pytest.raises(ValueError):
        BilinearGridFitter(**bad)


def test_grid_spacing_cannot_be_inferred_from_a_single_position():
    pts = np.zeros((8, 2))
    with pytest.raises(ValueError, match="pass spacing="):
        BilinearGridFitter().fit(pts, np.zeros(8))


def test_grid_needs_six_distinct_nodes():
    pts = np.array([[0, 0], [5, 0], [0, 5], [5, 5], [10, 0]], float)
    with pytest.raises(ValueError, match="at least 6"):
        BilinearGridFitter().fit(pts, np.zeros(5))
    dup = np.vstack([pts, pts])
    with pytest.raises(ValueError, match="at least 6 distinct lattice nodes.*got 5"):
        BilinearGridFitter().fit(dup, np.zeros(10))


# -- serialisation -----------------------------------------------------------

ALL_FITTERS = [
    lambda: PolynomialFitter(),
    lambda: PolynomialFitter(degree=5, ridge=0.1),
    lambda: PolynomialFitter(degree=1),
    lambda: BilinearGridFitter(),
    lambda: BicubicGridFitter(spacing=5.0),
]


@pytest.mark.parametrize("factory", ALL_FITTERS)
def test_round_trip_gives_identical_predictions(factory):
    rng = np.random.default_rng(RNG_SEED)
    vals = gaussian(GRID) + rng.normal(0, 1e-3, len(GRID))
    f = factory().fit(GRID, vals)
    probe = np.vstack([points_in_disc(rng, 2000, 127.49), rng.uniform(-200, 200, (200, 2))])
    d = f.to_dict()
    assert d["scheme"] == f.name
    text = json.dumps(d, allow_nan=False)
    for g in (fitter_from_dict(d), fitter_from_dict(json.loads(text)), type(f).from_dict(json.loads(text)),
              Fitter.from_dict(json.loads(text))):
        assert type(g) is type(f) and g.name == f.name
        np.testing.assert_array_equal(g.predict(probe), f.predict(probe))
        assert json.dumps(g.to_dict(), allow_nan=False) == text


@pytest.mark.parametrize("factory", ALL_FITTERS)
def test_round_trip_of_unfitted_fitter(factory):
    f = factory()
    g = fitter_from_dict(json.loads(json.dumps(f.to_dict())))
    assert type(g) is type(f) and not g.is_fitted
    with pytest.raises(NotFittedError):
        g.predict(GRID)


def test_from_dict_errors():
    with pytest.raises(ValueError, match="unknown fitting scheme 'spline9'.*bicubic.*bilinear.*cubic.*poly"):
        fitter_from_dict({"scheme": "spline9"})
    with pytest.raises(ValueError, match="missing field 'scheme'"):
        fitter_from_dict({"degree": 3})
    d = PolynomialFitter().fit(GRID, gaussian(GRID)).to_dict()
    d["coefficients"] = d["coefficients"][:-1]
    with pytest.raises(ValueError, match="needs 10 coefficients, got 9"):
        fitter_from_dict(d)
    d = BilinearGridFitter().fit(GRID, gaussian(GRID)).to_dict()
    del d["fitted_spacing"]
    with pytest.raises(ValueError, match="missing field 'fitted_spacing'"):
        fitter_from_dict(d)
    with pytest.raises(ValueError, match="expected scheme 'bicubic'"):
        BicubicGridFitter.from_dict({"scheme": "bilinear"})


# -- registry ------------------------------------------------------------------

def test_schemes_and_make_fitter():
    assert set(SCHEMES) >= {"cubic", "poly", "bilinear", "bicubic", "mesh_rrf", "mesh_klipper"}
    assert isinstance(make_fitter("cubic"), PolynomialFitter) and make_fitter("cubic").degree == 3
    assert make_fitter("poly", degree=4).name == "poly4"
    assert make_fitter("cubic", ridge=0.5).ridge == 0.5
    assert isinstance(make_fitter("bilinear"), BilinearGridFitter)
    assert make_fitter("bicubic", spacing=2.5).spacing == 2.5
    with pytest.raises(ValueError, match="unknown fitting scheme 'quintic'; known schemes: bicubic, bilinear, .*cubic, .*poly"):
        make_fitter("quintic")
    with pytest.raises(ValueError, match="use scheme 'poly'"):
        make_fitter("cubic", degree=4)


# -- input validation ----------------------------------------------------------

FACTORIES = [PolynomialFitter, BilinearGridFitter, BicubicGridFitter]


@pytest.mark.parametrize("cls", FACTORIES)
def test_predict_before_fit_raises(cls):
    with pytest.raises(NotFittedError, match="not fitted yet"):
        cls().predict([[0.0, 0.0]])
    assert issubclass(NotFittedError, RuntimeError)


@pytest.mark.parametrize("cls", FACTORIES)
def test_nan_value_error_names_index_and_point(cls):
    vals = gaussian(GRID)
    vals[[3, 11]] = [np.nan, np.inf]
    with pytest.raises(ValueError) as exc:
        cls().fit(GRID, vals)
    msg = str(exc.value)
    assert "non-finite" in msg and "#3" in msg and "#11" in msg
    assert f"x={GRID[3, 0]:.6g}, y={GRID[3, 1]:.6g}" in msg


def test_nan_error_lists_at_most_five():
    vals = gaussian(GRID)
    vals[:12] = np.nan
    msg = str(pytest.raises(ValueError, PolynomialFitter().fit, GRID, vals).value)
    assert "#4 " in msg and "#5 " not in msg and "and 7 more" in msg


@pytest.mark.parametrize("cls", FACTORIES)
def test_nan_points_rejected_in_fit(cls):
    pts = GRID.copy()
    pts[2, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite coordinates.*#2"):
        cls().fit(pts, gaussian(GRID))


@pytest.mark.parametrize("cls", FACTORIES)
def test_shape_mismatch_names_shapes(cls):
    with pytest.raises(ValueError, match=r"points has shape \(5, 2\) and values has shape \(4,\)"):
        cls().fit(np.zeros((5, 2)), np.zeros(4))
    with pytest.raises(ValueError, match=r"values has shape \(5, 1\)"):
        cls().fit(np.zeros((5, 2)), np.zeros((5, 1)))
    with pytest.raises(ValueError, match=r"shape \(N, 2\).*got shape \(5, 3\)"):
        cls().fit(np.zeros((5, 3)), np.zeros(5))
    f = cls().fit(GRID, gaussian(GRID))
    with pytest.raises(ValueError, match=r"got shape \(2,\)"):
        f.predict([1.0, 2.0])


def test_too_few_points_says_how_many():
    pts = GRID[:9]
    with pytest.raises(ValueError, match="degree-3 polynomial.*at least 10 points, got 9"):
        PolynomialFitter().fit(pts, np.zeros(9))
    with pytest.raises(ValueError, match="at least 21 points, got 20"):
        PolynomialFitter(degree=5).fit(GRID[:20], np.zeros(20))
    ten = GRID[np.random.default_rng(0).choice(len(GRID), 10, replace=False)]
    assert PolynomialFitter().fit(ten, gaussian(ten)).result_["rank"] == 10
    with pytest.raises(ValueError, match="at least 6 points, got 3"):
        BicubicGridFitter().fit(GRID[:3], np.zeros(3))


def test_predict_accepts_lists_and_empty():
    f = PolynomialFitter().fit(GRID, gaussian(GRID))
    assert f.predict([[0.0, 0.0]]).shape == (1,)
    assert f.predict(np.empty((0, 2))).shape == (0,)
    g = BilinearGridFitter().fit(GRID, gaussian(GRID))
    assert g.predict(np.empty((0, 2))).shape == (0,)
    assert g(np.zeros((3, 2))).shape == (3,)


# -- properties --------------------------------------------------------------

SMALL_GRID = circular_lattice(60.0, 5.0)
coef = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=30, deadline=None)
@given(st.lists(coef, min_size=10, max_size=10))
def test_property_cubic_reproduces_any_cubic(c):
    # Scale so every term is at most ~1 mm over the region.
    c = np.array(c) / np.array([60.0 ** (i + j) for i, j in monomial_exponents(3)])
    f = PolynomialFitter().fit(SMALL_GRID, poly_eval(c, 3, SMALL_GRID))
    probe = circular_lattice(60.0, 3.3)
    np.testing.assert_allclose(f.predict(probe), poly_eval(c, 3, probe), atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(coef, coef, coef, coef, st.floats(-50, 50), st.floats(-50, 50))
def test_property_bilinear_exact_anywhere_inside(a, b, c, d, px, py):
    f_true = bilinear_fn(a, b / 60, c / 60, d / 3600)
    f = BilinearGridFitter().fit(SMALL_GRID, f_true(SMALL_GRID))
    p = np.array([[px, py]])
    if np.hypot(px, py) <= 60.0:
        assert f.predict(p)[0] == pytest.approx(f_true(p)[0], abs=1e-12)


@settings(max_examples=20, deadline=None)
@given(st.sampled_from([PolynomialFitter, BilinearGridFitter, BicubicGridFitter]), st.floats(-5, 5))
def test_property_constant_offset_is_additive(cls, offset):
    base = gaussian(SMALL_GRID)
    f0 = cls().fit(SMALL_GRID, base)
    f1 = cls().fit(SMALL_GRID, base + offset)
    probe = circular_lattice(60.0, 3.7)
    np.testing.assert_allclose(f1.predict(probe) - f0.predict(probe), offset, atol=1e-9)
