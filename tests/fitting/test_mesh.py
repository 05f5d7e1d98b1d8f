"""Firmware-style mesh fitters (pkmcal.fitting.mesh): RRF's and Klipper's interpolation."""

import json

import numpy as np
import pytest

from pkmcal.compensation import Compensation
from pkmcal.errormap import ErrorMap
from pkmcal.fitting import (SCHEMES, KlipperMeshFitter, NotFittedError, RRFMeshFitter, fitter_from_dict,
                            make_fitter)
from pkmcal.fitting.mesh import klipper_algorithm, klipper_pad, klipper_upsample_matrix, rrf_plane_fill
from pkmcal.workspace import CircularGrid


def lattice(xs, ys):
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


@pytest.fixture
def rng():
    return np.random.default_rng(20240601)


def plane(p):
    return 0.02 + 1.5e-3 * p[:, 0] - 0.8e-3 * p[:, 1]


# -- registry -----------------------------------------------------------------------------------


def test_schemes_are_registered_and_rebuilt_by_name():
    assert SCHEMES["mesh_rrf"] is RRFMeshFitter and SCHEMES["mesh_klipper"] is KlipperMeshFitter
    assert isinstance(make_fitter("mesh_rrf", spacing=5.0), RRFMeshFitter)
    assert isinstance(make_fitter("mesh_klipper", x_count=5), KlipperMeshFitter)
    assert isinstance(fitter_from_dict(RRFMeshFitter().to_dict()), RRFMeshFitter)
    assert isinstance(fitter_from_dict(KlipperMeshFitter().to_dict()), KlipperMeshFitter)


# -- RepRapFirmware -----------------------------------------------------------------------------


def test_rrf_exact_at_nodes_and_bilinear_between(rng):
    xs, ys = np.arange(-20.0, 21.0, 10.0), np.arange(-10.0, 31.0, 10.0)
    pts = lattice(xs, ys)
    vals = rng.normal(0, 0.1, len(pts))
    f = RRFMeshFitter(edge_epsilon=0.0).fit(pts, vals)
    assert f.nodes_.shape == (len(ys), len(xs)) and f.probed_.all()
    np.testing.assert_allclose(f.predict(pts), vals, atol=1e-15)
    z = vals.reshape(len(ys), len(xs))
    q = np.column_stack([rng.uniform(-20, 20, 200), rng.uniform(-10, 30, 200)])
    i = np.minimum(((q[:, 0] + 20) // 10).astype(int), 3)
    j = np.minimum(((q[:, 1] + 10) // 10).astype(int), 3)
    t, u = (q[:, 0] - xs[i]) / 10, (q[:, 1] - ys[j]) / 10
    hand = ((1 - t) * (1 - u) * z[j, i] + t * (1 - u) * z[j, i + 1] + (1 - t) * u * z[j + 1, i]
            + t * u * z[j + 1, i + 1])
    np.testing.assert_allclose(f.predict(q), hand, atol=1e-14)


def test_rrf_clamps_outside_with_the_firmware_edge_inset(rng):
    xs = ys = np.arange(0.0, 31.0, 10.0)
    pts = lattice(xs, ys)
    vals = rng.normal(0, 0.1, len(pts))
    f = RRFMeshFitter().fit(pts, vals)
    z = vals.reshape(4, 4)
    # below the first node: held at the edge
    np.testing.assert_allclose(f.predict([[-50.0, 0.0], [-1.0, -7.0]]), [z[0, 0], z[0, 0]], atol=1e-15)
    np.testing.assert_allclose(f.predict([[-5.0, 15.0]]), f.predict([[0.0, 15.0]]), atol=1e-15)
    # beyond the last node: read 0.01 mm inside it, as RRF does
    t = 1 - 0.01 / 10
    expect = (1 - t) * z[0, 2] + t * z[0, 3]
    np.testing.assert_allclose(f.predict([[100.0, 0.0], [30.0, 0.0]]), [expect, expect], atol=1e-15)
    assert f.predict([[np.nan, 1.0]])[0] != f.predict([[np.nan, 1.0]])[0]  # NaN


def test_rrf_unprobed_nodes_take_the_least_squares_plane():
    grid = CircularGrid(50.0, 10.0)
    pts = grid.points[:, :2]
    f = RRFMeshFitter().fit(pts, plane(pts))
    assert f.probed_.sum() == grid.size and (~f.probed_).sum() == 121 - grid.size
    gx, gy = np.meshgrid(f.node_x, f.node_y)
    np.testing.assert_allclose(f.nodes_, plane(np.column_stack([gx.ravel(), gy.ravel()])).reshape(11, 11),
                               atol=1e-15)
    q = np.random.default_rng(3).uniform(-49, 49, (300, 2))
    np.testing.assert_allclose(f.predict(q), plane(q), atol=1e-14)


def test_rrf_plane_fill_is_the_least_squares_plane_of_the_probed_nodes(rng):
    xs, ys = np.arange(4.0), np.arange(3.0)
    z = rng.normal(size=(3, 4))
    has = np.ones((3, 4), bool)
    has[0, 0] = has[2, 3] = False
    out = rrf_plane_fill(xs, ys, z, has)
    gx, gy = np.meshgrid(xs, ys)
    A = np.column_stack([np.ones(has.sum()), gx[has], gy[has]])
    c = np.linalg.lstsq(A, z[has], rcond=None)[0]
    np.testing.assert_allclose(out[~has], c[0] + c[1] * gx[~has] + c[2] * gy[~has], atol=1e-12)
    np.testing.assert_array_equal(out[has], z[has])
    with pytest.raises(ValueError, match="one line"):
        line = np.zeros((3, 4), bool)
        line[1] = True
        rrf_plane_fill(xs, ys, z, line)


def test_rrf_radius_and_nearest_point_tolerance(rng):
    xs = ys = np.arange(-30.0, 31.0, 10.0)
    pts = lattice(xs, ys)
    jitter = rng.uniform(-2.0, 2.0, pts.shape)  # < half a spacing (5 mm) in distance
    vals = rng.normal(0, 0.05, len(pts))
    f = RRFMeshFitter(spacing=10.0, x_range=(-30, 30), y_range=(-30, 30), edge_epsilon=0.0).fit(pts + jitter, vals)
    assert f.probed_.all()
    np.testing.assert_allclose(f.nodes_.ravel(), vals)
    far = pts + np.where(np.arange(len(pts))[:, None] % 2 == 0, 6.0, 0.0)  # every other point 8.5 mm off
    g = RRFMeshFitter(spacing=10.0, x_range=(-30, 30), y_range=(-30, 30)).fit(far, vals)
    assert g.probed_.sum() == (np.arange(len(pts)) % 2 == 1).sum()
    r = RRFMeshFitter(spacing=10.0, radius=25.0).fit(pts, vals)
    gx, gy = np.meshgrid(r.node_x, r.node_y)
    np.testing.assert_array_equal(r.probed_, gx ** 2 + gy ** 2 < 25.0 ** 2)


def test_rrf_bad_inputs_raise():
    with pytest.raises(ValueError, match="spacing"):
        RRFMeshFitter(spacing=-1)
    with pytest.raises(ValueError, match="tolerance"):
        RRFMeshFitter(tolerance=2)
    with pytest.raises(ValueError, match="x_range"):
        RRFMeshFitter(x_range=(5, 1))
    with pytest.raises(ValueError, match="edge_epsilon"):
        RRFMeshFitter(edge_epsilon=-0.1)
    with pytest.raises(NotFittedError):
        RRFMeshFitter().predict([[0.0, 0.0]])
    with pytest.raises(ValueError, match="at least 2 nodes"):
        RRFMeshFitter(spacing=100.0).fit([[0, 0], [1, 0], [0, 1]], [0.0, 0.1, 0.2])
    with pytest.raises(ValueError, match="one line"):
        RRFMeshFitter(spacing=1.0, x_range=(0, 2), y_range=(0, 2)).fit([[0, 0], [1, 0], [2, 0]], [0.0, 0.1, 0.2])
    with pytest.raises(ValueError, match="expected scheme"):
        RRFMeshFitter.from_dict({"scheme": "mesh_klipper"})


# -- Klipper ------------------------------------------------------------------------------------


def test_klipper_lagrange_upsampling_matches_a_hand_computation():
    z = np.array([[0.1, 0.3, -0.2], [0.0, 0.2, 0.4], [-0.1, 0.5, 0.1]])  # rows = y
    f = KlipperMeshFitter.from_nodes((0.0, 20.0), (0.0, 10.0), z, mesh_pps=(1, 1), algo="lagrange")
    assert f.mesh_.shape == (5, 5)
    w = np.array([0.375, 0.75, -0.125])  # quadratic through nodes 0, 1, 2 at 0.5
    row_mid = w @ z[0]
    assert f.mesh_[0, 1] == pytest.approx(row_mid, abs=1e-15)
    assert f.mesh_[0, 3] == pytest.approx(w[::-1] @ z[0], abs=1e-15)
    col_mid = w @ z[:, 0]
    assert f.mesh_[1, 0] == pytest.approx(col_mid, abs=1e-15)
    # the y pass runs over the x-upsampled rows (separable)
    rows = np.array([w @ r for r in z])
    assert f.mesh_[1, 1] == pytest.approx(w @ rows, abs=1e-15)
    # lookup at the point of mesh_[0, 1] (x = 5 mm, y = 0) and halfway to mesh_[0, 2]
    assert f.predict([[5.0, 0.0]])[0] == pytest.approx(row_mid, abs=1e-15)
    assert f.predict([[7.5, 0.0]])[0] == pytest.approx(0.5 * (row_mid + z[0, 1]), abs=1e-15)


def test_klipper_bicubic_upsampling_matches_a_hand_computation():
    z = np.array([[0.0, 0.4, 0.1, -0.3, 0.2]] * 4)
    T = 0.2
    f = KlipperMeshFitter.from_nodes((0.0, 40.0), (0.0, 30.0), z, mesh_pps=(1, 0), algo="bicubic", tension=T)
    assert f.mesh_.shape == (4, 9)
    p = z[0]
    h00, h01, h10, h11 = 0.5, 0.5, 0.125, -0.125  # Hermite basis at t = 1/2

    def seg(p0, p1, p2, p3):
        return h00 * p1 + h01 * p2 + h10 * T * (p2 - p0) + h11 * T * (p3 - p1)

    np.testing.assert_allclose(f.mesh_[0, 1], seg(p[0], p[0], p[1], p[2]), atol=1e-15)  # first: end doubled
    np.testing.assert_allclose(f.mesh_[0, 3], seg(p[0], p[1], p[2], p[3]), atol=1e-15)
    np.testing.assert_allclose(f.mesh_[0, 5], seg(p[1], p[2], p[3], p[4]), atol=1e-15)
    np.testing.assert_allclose(f.mesh_[0, 7], seg(p[2], p[3], p[4], p[4]), atol=1e-15)  # last: end doubled
    np.testing.assert_array_equal(f.mesh_[:, ::2], z)
    # tension 0.5 is Catmull-Rom: linear data are reproduced, Klipper's default 0.2 is not
    lin = np.tile(np.arange(5.0), (4, 1))
    cr = KlipperMeshFitter.from_nodes((0.0, 4.0), (0.0, 3.0), lin, mesh_pps=(3, 0), algo="bicubic", tension=0.5)
    np.testing.assert_allclose(cr.mesh_[0, 4:13], np.arange(4, 13) / 4, atol=1e-14)
    kd = KlipperMeshFitter.from_nodes((0.0, 4.0), (0.0, 3.0), lin, mesh_pps=(3, 0), algo="bicubic", tension=0.2)
    assert np.abs(kd.mesh_[0, 4:13] - np.arange(4, 13) / 4).max() > 1e-3


def test_klipper_upsample_matrix_rows_and_direct():
    for algo in ("lagrange", "bicubic"):
        U = klipper_upsample_matrix(5, 2, algo, 0.2)
        assert U.shape == (13, 5)
        np.testing.assert_allclose(U.sum(axis=1), 1.0, atol=1e-14)  # constants reproduced
        np.testing.assert_array_equal(U[::3], np.eye(5))
    np.testing.assert_array_equal(klipper_upsample_matrix(4, 3, "direct", 0.2), np.eye(4))


def test_klipper_exact_at_nodes_bilinear_in_the_mesh_and_clamped_outside(rng):
    xs, ys = np.linspace(-40, 40, 9), np.linspace(-30, 30, 7)
    pts = lattice(xs, ys)
    vals = rng.normal(0, 0.1, len(pts))
    for algo in ("bicubic", "direct"):
        f = KlipperMeshFitter(9, 7, mesh_pps=(2, 2), algo=algo).fit(pts, vals)
        np.testing.assert_allclose(f.predict(pts), vals, atol=1e-14)
    f = KlipperMeshFitter(9, 7, mesh_pps=(2, 1)).fit(pts, vals)
    assert f.algo_ == "bicubic" and f.mesh_.shape == (13, 25)
    m = f.mesh_
    mx, my = np.linspace(-40, 40, 25), np.linspace(-30, 30, 13)
    q = np.column_stack([rng.uniform(-40, 40, 100), rng.uniform(-30, 30, 100)])
    i = np.minimum(np.floor((q[:, 0] + 40) / (80 / 24)).astype(int), 23)
    j = np.minimum(np.floor((q[:, 1] + 30) / 5).astype(int), 11)
    t, u = (q[:, 0] - mx[i]) / (80 / 24), (q[:, 1] - my[j]) / 5
    hand = (1 - u) * ((1 - t) * m[j, i] + t * m[j, i + 1]) + u * ((1 - t) * m[j + 1, i] + t * m[j + 1, i + 1])
    np.testing.assert_allclose(f.predict(q), hand, atol=1e-14)
    # outside: edge values held (index and fraction clamped)
    np.testing.assert_allclose(f.predict([[-100.0, 12.0], [100.0, -3.0], [7.0, 99.0]]),
                               f.predict([[-40.0, 12.0], [40.0, -3.0], [7.0, 30.0]]), atol=1e-15)
    np.testing.assert_allclose(f.predict([[-90.0, -90.0], [90.0, 90.0]]), [m[0, 0], m[-1, -1]], atol=1e-15)


def test_klipper_algorithm_rules():
    assert klipper_algorithm(None, 5, 5, (2, 2)) == "lagrange"
    assert klipper_algorithm(None, 7, 5, (2, 2)) == "bicubic"
    assert klipper_algorithm("bicubic", 3, 5, (2, 2)) == "lagrange"
    assert klipper_algorithm("bicubic", 9, 9, (0, 0)) == "direct"
    with pytest.raises(ValueError, match="at most 6"):
        klipper_algorithm("lagrange", 7, 5, (2, 2))
    with pytest.raises(ValueError, match="refuses bicubic"):
        klipper_algorithm("bicubic", 3, 7, (2, 2))
    with pytest.raises(ValueError, match="at most 6"):
        KlipperMeshFitter(7, 7, algo="lagrange")
    with pytest.raises(ValueError, match="unknown Klipper"):
        KlipperMeshFitter(algo="spline")
    with pytest.raises(ValueError, match=">= 3"):
        KlipperMeshFitter(2)
    with pytest.raises(ValueError, match="mesh_pps"):
        KlipperMeshFitter(mesh_pps=(-1, 2))
    with pytest.raises(NotFittedError):
        KlipperMeshFitter().predict([[0.0, 0.0]])
    with pytest.raises(ValueError, match="expected scheme"):
        KlipperMeshFitter.from_dict({"scheme": "mesh_rrf"})


def test_klipper_from_a_circular_grid_pads_rows_like_a_round_bed():
    grid = CircularGrid(50.0, 10.0)
    pts = grid.points[:, :2]
    vals = 0.01 * pts[:, 0] + 0.002 * pts[:, 1] ** 2 / 50
    f = KlipperMeshFitter().fit(pts, vals)
    assert f.nodes_.shape == (11, 11) and f.probed_.sum() == grid.size
    np.testing.assert_allclose(f.predict(pts), vals, atol=1e-14)
    for j in range(11):
        keep = np.flatnonzero(f.probed_[j])
        assert (f.nodes_[j, :keep[0]] == f.nodes_[j, keep[0]]).all()
        assert (f.nodes_[j, keep[-1] + 1:] == f.nodes_[j, keep[-1]]).all()
    r = KlipperMeshFitter(radius=30.0).fit(pts, vals)
    gx, gy = np.meshgrid(r.node_x, r.node_y)
    np.testing.assert_array_equal(r.probed_, np.hypot(gx, gy) <= 30.0)


def test_klipper_pad_interior_holes_and_empty_rows():
    z = np.array([[1.0, 0, 3.0, 0], [0, 0, 0, 0], [2.0, 0, 0, 8.0]])
    pr = np.array([[1, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 1]], bool)
    out = klipper_pad(z, pr)
    np.testing.assert_allclose(out[0], [1, 2, 3, 3])
    np.testing.assert_allclose(out[2], [2, 4, 6, 8])
    np.testing.assert_allclose(out[1], (out[0] + out[2]) / 2)
    with pytest.raises(ValueError, match="no mesh node"):
        klipper_pad(z, np.zeros_like(pr))


# -- serialisation and use as a compensation ----------------------------------------------------


@pytest.mark.parametrize("scheme,kw", [("mesh_rrf", {}), ("mesh_rrf", {"radius": 40.0, "spacing": 10.0}),
                                       ("mesh_klipper", {}), ("mesh_klipper", {"x_count": 5, "algo": "lagrange"})])
def test_json_round_trip_predicts_the_same(scheme, kw, rng):
    grid = CircularGrid(50.0, 10.0)
    pts = grid.points[:, :2]
    vals = rng.normal(0, 0.05, len(pts))
    f = make_fitter(scheme, **kw).fit(pts, vals)
    g = fitter_from_dict(json.loads(json.dumps(f.to_dict(), allow_nan=False)))
    q = rng.uniform(-60, 60, (400, 2))
    np.testing.assert_array_equal(g.predict(q), f.predict(q))
    assert g.result_ == f.result_


def test_mesh_fitter_in_a_saved_compensation(tmp_path, rng):
    grid = CircularGrid(50.0, 10.0)
    n = grid.size
    emap = ErrorMap("z", grid.points, plane(grid.points), np.zeros(n), np.ones(n, int), np.zeros(n, int),
                    np.full(n, "", dtype=object), {"grid": grid.to_dict()})
    from pkmcal.workflow.calibration import z_compensation
    comp = z_compensation(emap, "mesh_klipper")
    comp.save(tmp_path / "c.json")
    back = Compensation.load(tmp_path / "c.json")
    t = np.column_stack([rng.uniform(-30, 30, (50, 2)), np.zeros(50)])
    np.testing.assert_array_equal(back.command_from_physical(t), comp.command_from_physical(t))
    assert isinstance(back.fitters["z"], KlipperMeshFitter)


def test_firmware_meshes_from_disk_evaluated_through_fitter_from_mesh_equal_their_nodes(tmp_path):
    from pkmcal.export.firmware import fitter_from_mesh, read_firmware_mesh
    from pkmcal.studies.realmaps import list_real_maps, real_map_path

    for name in list_real_maps():
        mesh = read_firmware_mesh(real_map_path(name))
        f = fitter_from_mesh(real_map_path(name))
        assert isinstance(f, KlipperMeshFitter)
        # Klipper uses the stored points as they are, padded ones included
        np.testing.assert_allclose(f.predict(mesh.points), mesh.values.ravel(), atol=1e-12, err_msg=name)
    text = ("RepRapFirmware height map file v2 generated at 2024-05-01 10:00\n"
            "xmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum\n"
            "-20.00,20.00,-10.00,10.00,-1.00,20.00,10.00,3,3\n"
            "  0.100,  0.020,      0\n"
            " -0.050,  0.000,  0.030\n"
            "  0.010,  0.040,  0.060\n")
    (tmp_path / "heightmap.csv").write_text(text)
    mesh = read_firmware_mesh(tmp_path / "heightmap.csv")
    f = fitter_from_mesh(mesh, edge_epsilon=0.0)
    assert isinstance(f, RRFMeshFitter)
    have = mesh.has_value.ravel()
    np.testing.assert_allclose(f.predict(mesh.points)[have], mesh.values.ravel()[have], atol=1e-15)
    # the unprobed corner is RRF's least-squares plane through the other 8
    assert f.predict([[20.0, -10.0]])[0] == pytest.approx(
        rrf_plane_fill(mesh.x, mesh.y, mesh.values, mesh.has_value)[0, 2], abs=1e-15)
