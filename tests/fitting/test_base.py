"""What the fitting schemes share: pkmcal.fitting.base, pkmcal.fitting.lattice and the meshes' bilinear lookup."""

import numpy as np
import pytest

from pkmcal.fitting import make_fitter
from pkmcal.fitting.base import (Fitter, NodeArrayFitter, NotFittedError, check_range, check_scheme, evaluate_finite,
                                 format_points, points_fields, residual_stats, stored_points)
from pkmcal.fitting.grid import BicubicGridFitter, BilinearGridFitter, GridFitter
from pkmcal.fitting.lattice import LATTICE_TOL, infer_spacing, lattice_indices
from pkmcal.fitting.mesh import KlipperMeshFitter, RRFMeshFitter, bilinear_lookup
from pkmcal.workspace import CircularGrid


class MeanFitter(Fitter):
    """The smallest scheme on the template: a constant, the mean of the values."""

    name = "mean"

    def __init__(self):
        self.mean_ = None
        self.seen = None

    @property
    def is_fitted(self):
        return self.mean_ is not None

    def _fit_requirements(self):
        return 2, "a mean of two"

    def _fit(self, pts, vals):
        self.mean_ = float(vals.mean())

    def _evaluate(self, pts):
        self.seen = pts
        return np.full(len(pts), self.mean_)

    def to_dict(self):
        return {"scheme": self.name, "mean": self.mean_}


def test_fit_checks_the_inputs_once_for_every_scheme():
    f = MeanFitter()
    assert f.fit([[0, 0], [1, 0], [0, 1]], [1.0, 2.0, 3.0]) is f
    assert f.mean_ == 2.0
    with pytest.raises(ValueError, match="too few points: a mean of two needs at least 2 points, got 1"):
        MeanFitter().fit([[0, 0]], [1.0])
    with pytest.raises(ValueError, match=r"values contain 1 non-finite entry: #1 at \(x=1, y=0\)"):
        MeanFitter().fit([[0, 0], [1, 0]], [1.0, np.nan])


def test_predict_masks_the_non_finite_rows_and_checks_fitted():
    with pytest.raises(NotFittedError, match=r"MeanFitter \('mean'\) is not fitted yet"):
        MeanFitter().predict([[0.0, 0.0]])
    f = MeanFitter().fit([[0, 0], [1, 0]], [1.0, 3.0])
    out = f.predict([[0.0, 0.0], [np.nan, 1.0], [np.inf, 0.0], [5.0, -np.inf], [2.0, 2.0]])
    np.testing.assert_array_equal(out, [2.0, np.nan, np.nan, np.nan, 2.0])
    assert f.seen.shape == (2, 2)
    assert f.predict(np.zeros((0, 2))).shape == (0,)
    assert f(np.zeros((1, 2))).tolist() == [2.0]


def test_repr_shows_arguments_and_state():
    assert repr(MeanFitter()) == "MeanFitter() [not fitted]"
    assert repr(MeanFitter().fit([[0, 0], [1, 0]], [1.0, 3.0])) == "MeanFitter() [fitted]"
    assert repr(make_fitter("cubic")) == "PolynomialFitter(degree=3, ridge=0.0) [not fitted]"


def test_a_scheme_without_the_steps_says_what_to_implement():
    class Bare(Fitter):
        is_fitted = True

        def to_dict(self):
            return {}

    with pytest.raises(NotImplementedError, match="Bare must implement _fit"):
        Bare().fit([[0, 0]], [0.0])
    with pytest.raises(NotImplementedError, match="Bare must implement _evaluate"):
        Bare().predict([[0, 0]])


def test_evaluate_finite_passes_the_finite_rows_only():
    calls = []

    def twice_x(p):
        calls.append(p)
        return 2 * p[:, 0]

    pts = np.array([[1.0, 0.0], [np.nan, 0.0], [3.0, 1.0]])
    np.testing.assert_array_equal(evaluate_finite(pts, twice_x), [2.0, np.nan, 6.0])
    np.testing.assert_array_equal(calls[-1], [[1.0, 0.0], [3.0, 1.0]])
    finite = np.array([[1.0, 2.0]])
    evaluate_finite(finite, twice_x)
    assert calls[-1] is finite  # no copy when every row is finite
    n = len(calls)
    assert np.isnan(evaluate_finite(np.array([[np.inf, 0.0]]), twice_x)).all() and len(calls) == n
    assert evaluate_finite(np.zeros((0, 2)), twice_x).shape == (0,) and len(calls) == n


@pytest.mark.parametrize("name, kwargs", [("cubic", {}), ("poly", {"degree": 5}), ("bilinear", {}), ("bicubic", {}),
                                          ("rbf", {}), ("clough_tocher", {}), ("gp", {"optimize": False}),
                                          ("mesh_rrf", {}), ("mesh_klipper", {})])
def test_every_scheme_gives_nan_for_non_finite_rows(name, kwargs):
    xy = CircularGrid(40.0, 5.0).points[:, :2]
    f = make_fitter(name, **kwargs).fit(xy, 1e-3 * xy[:, 0] + 2e-5 * xy[:, 1] ** 2)
    q = np.array([[3.0, -4.0], [np.inf, 3.0], [-np.inf, -np.inf], [np.nan, 0.0], [10.0, 10.0]])
    out = f.predict(q)
    assert np.isnan(out[1:4]).all()
    np.testing.assert_array_equal(out[[0, 4]], f.predict(q[[0, 4]]))


def test_format_points_names_five_then_counts():
    pts = np.column_stack([np.arange(8.0), -np.arange(8.0)])
    assert format_points(np.array([2]), pts) == "#2 at (x=2, y=-2)"
    assert format_points(np.arange(8), pts).endswith("#4 at (x=4, y=-4) and 3 more")


@pytest.mark.parametrize("bad, message", [(None, "must be a pair"), ((1.0,), "must be a pair"),
                                          (("a", 1), "must be a pair"), ((2.0, 1.0), "must be two finite numbers"),
                                          ((0.0, np.inf), "must be two finite numbers")])
def test_check_range_names_the_parameter(bad, message):
    assert check_range([-1, 2], "x_range") == (-1.0, 2.0)
    with pytest.raises(ValueError, match=f"^y_range {message}"):
        check_range(bad, "y_range")


def test_check_scheme_returns_where_and_names_a_mismatch():
    assert check_scheme({"scheme": "rbf"}, "rbf", "RBF fitter") == "RBF fitter"
    with pytest.raises(ValueError, match="RBF fitter: expected scheme 'rbf', got 'gp'"):
        check_scheme({"scheme": "gp"}, "rbf", "RBF fitter")
    with pytest.raises(ValueError, match="RBF fitter is missing field 'scheme'"):
        check_scheme({}, "rbf", "RBF fitter")


def test_stored_points_checks_shapes_and_finiteness():
    pts, vals = stored_points({"points": [[0, 1], [2, 3]], "values": [4, 5]}, "X")
    assert pts.shape == (2, 2) and vals.tolist() == [4.0, 5.0]
    with pytest.raises(ValueError, match="X is missing field 'values'"):
        stored_points({"points": [[0, 1]]}, "X")
    with pytest.raises(ValueError, match=r"X: 'points' must be \(n, 2\)"):
        stored_points({"points": [[0, 1, 2]], "values": [1]}, "X")
    with pytest.raises(ValueError, match="X: 'points' and 'values' must be finite"):
        stored_points({"points": [[0, 1]], "values": [np.nan]}, "X")
    with pytest.raises(ValueError, match="X: fields 'points' and 'values' must be numeric"):
        stored_points({"points": [["a", 1]], "values": [1]}, "X")


def test_points_fields_is_what_stored_points_reads():
    pts, vals = np.array([[0.5, -1.0], [2.0, 3.0]]), np.array([1e-3, -2e-3])
    d = points_fields(pts, vals)
    assert d == {"points": [[0.5, -1.0], [2.0, 3.0]], "values": [1e-3, -2e-3]}
    back = stored_points(d, "X")
    np.testing.assert_array_equal(back[0], pts)
    np.testing.assert_array_equal(back[1], vals)


def test_residual_stats():
    assert residual_stats(np.array([3.0, -4.0])) == {"rms_residual": pytest.approx(np.sqrt(12.5)),
                                                     "max_residual": 4.0}


def test_node_array_fitters_share_the_node_coordinates():
    for cls in (BilinearGridFitter, BicubicGridFitter, RRFMeshFitter, KlipperMeshFitter):
        assert issubclass(cls, NodeArrayFitter)
        f = cls()
        assert not f.is_fitted
        with pytest.raises(NotFittedError):
            f.node_x
    assert issubclass(BilinearGridFitter, GridFitter) and not issubclass(RRFMeshFitter, GridFitter)
    xy = CircularGrid(20.0, 5.0).points[:, :2]
    g = BilinearGridFitter().fit(xy, xy[:, 0])
    assert g.nodes_.shape == (len(g.node_x), len(g.node_y))  # grid: first axis x
    r = RRFMeshFitter().fit(xy, xy[:, 0])
    assert r.nodes_.shape == (len(r.node_y), len(r.node_x))  # firmware: rows = y
    np.testing.assert_array_equal(r.node_x, np.arange(-20.0, 21.0, 5.0))


# -- lattice ------------------------------------------------------------------------------------


def test_infer_spacing_ignores_rounding_noise():
    pts = CircularGrid(30.0, 2.5).points[:, :2] + 1e-12
    assert infer_spacing(pts) == pytest.approx(2.5)
    with pytest.raises(ValueError, match="cannot infer the lattice spacing"):
        infer_spacing(np.array([[1.0, 1.0], [1.0, 1.0]]))


def test_lattice_indices_and_tolerance():
    h = 5.0
    pts = np.array([[10.0, -5.0], [10.0 + 0.5 * LATTICE_TOL * h, 0.0], [10.0 + 2 * LATTICE_TOL * h, 0.0],
                    [3.0 + 1.0, 1.0 + 1.0]])
    ij, on = lattice_indices(pts, h, origin=(1.0, 1.0))
    assert ij.dtype == np.int64
    assert ij[0].tolist() == [2, -1] and ij[3].tolist() == [1, 0]
    assert on.tolist() == [False, False, False, False]
    ij, on = lattice_indices(pts, h)
    assert on.tolist() == [True, True, False, False]


# -- the meshes' lookup ---------------------------------------------------------------------------


def test_bilinear_lookup_interpolates_and_holds_the_edges():
    rng = np.random.default_rng(3)
    table = rng.normal(size=(4, 5))  # rows = y
    q = np.column_stack([rng.uniform(0, 40, 50), rng.uniform(-10, 20, 50)])
    out = bilinear_lookup(table, q, (0.0, -10.0), (10.0, 10.0))
    i = np.minimum((q[:, 0] // 10).astype(int), 3)
    j = np.minimum(((q[:, 1] + 10) // 10).astype(int), 2)
    t, u = q[:, 0] / 10 - i, (q[:, 1] + 10) / 10 - j
    hand = ((1 - t) * (1 - u) * table[j, i] + t * (1 - u) * table[j, i + 1] + (1 - t) * u * table[j + 1, i]
            + t * u * table[j + 1, i + 1])
    np.testing.assert_allclose(out, hand, atol=1e-14)
    corners = bilinear_lookup(table, np.array([[-50.0, -50.0], [99.0, 99.0]]), (0.0, -10.0), (10.0, 10.0))
    np.testing.assert_array_equal(corners, [table[0, 0], table[-1, -1]])


def test_klipper_direct_mesh_is_the_lookup_of_its_nodes():
    nodes = np.arange(12.0).reshape(3, 4) ** 1.5
    f = KlipperMeshFitter.from_nodes((0.0, 30.0), (-10.0, 10.0), nodes, mesh_pps=0)
    q = np.array([[5.0, -3.0], [29.0, 9.5], [-4.0, 40.0]])
    np.testing.assert_array_equal(f.predict(q), bilinear_lookup(nodes, q, (0.0, -10.0), (10.0, 10.0)))
