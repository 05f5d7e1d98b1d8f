"""Tests for pkmcal.export.plots (headless, Agg, no pyplot)."""

from __future__ import annotations

import os
import sys

import matplotlib as mpl
import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image

from pkmcal.export import plots
from pkmcal.export.plots import (
    figure_6,
    figure_7,
    figure_deviation,
    plot_deviation_map,
    plot_deviation_surface,
    plot_fitted_surface,
    plot_histogram,
    publication_style,
    save_figure,
)

RADIUS = 127.49
SPACING = 10.0


@pytest.fixture(scope="module")
def grid():
    """Centred square lattice clipped to the paper's workspace circle, (N, 2) [mm]."""
    n = int(RADIUS // SPACING)
    g = np.arange(-n, n + 1) * SPACING
    xx, yy = np.meshgrid(g, g)
    xy = np.column_stack([xx.ravel(), yy.ravel()])
    return xy[np.hypot(xy[:, 0], xy[:, 1]) <= RADIUS]


@pytest.fixture(scope="module")
def deviations(grid):
    x, y = grid.T
    return {
        "x": 0.01 * x + 1e-4 * x * y,
        "y": -0.004 * y + 2e-5 * x * x,
        "z": 0.02 + 1e-5 * (x * x + y * y) - 0.001 * x,
    }


@pytest.fixture(scope="module")
def fitted(grid, deviations):
    x, _ = grid.T
    return {d: v + 0.002 * np.sin(x / 20.0) for d, v in deviations.items()}


def _panels(fig):
    return [ax for ax in fig.axes if ax.get_label().startswith("panel:")]


def _map_figure(grid, deviations):
    with publication_style():
        fig = Figure(figsize=(3.3, 2.8), layout="constrained")
        ax = fig.add_subplot()
        plot_deviation_map(ax, grid, deviations["x"], title=r"$\Delta x^d$")
    return fig


# ----------------------------------------------------------------------------
# grid sanity (the synthetic data the other tests rely on)
# ----------------------------------------------------------------------------

def test_grid_is_clipped_lattice(grid):
    assert grid.shape[1] == 2
    assert np.all(np.hypot(grid[:, 0], grid[:, 1]) <= RADIUS)
    assert np.allclose(np.mod(grid, SPACING), 0.0)
    assert [0.0, 0.0] in grid.tolist()


# ----------------------------------------------------------------------------
# style
# ----------------------------------------------------------------------------

def test_publication_style_sets_and_restores_rcparams():
    before = dict(mpl.rcParams)
    with publication_style():
        assert mpl.rcParams["pdf.fonttype"] == 42
        assert mpl.rcParams["ps.fonttype"] == 42
        assert mpl.rcParams["font.sans-serif"][0] == "DejaVu Sans"
        assert 8 <= mpl.rcParams["font.size"] <= 9
        assert mpl.rcParams["savefig.dpi"] == 300
        assert mpl.rcParams["savefig.bbox"] == "tight"
        assert mpl.rcParams["svg.hashsalt"]
    assert dict(mpl.rcParams) == before


def test_publication_style_overrides():
    with publication_style(**{"font.size": 7.0}):
        assert mpl.rcParams["font.size"] == 7.0


def test_module_does_not_import_pyplot():
    # pyplot may already be loaded by another test module; check the source instead
    src = open(plots.__file__, encoding="utf-8").read()
    assert "import matplotlib.pyplot" not in src and "from matplotlib import pyplot" not in src
    assert "print(" not in src and ".show(" not in src


# ----------------------------------------------------------------------------
# save_figure
# ----------------------------------------------------------------------------

def test_save_figure_writes_pdf_and_png(tmp_path, grid, deviations):
    fig = _map_figure(grid, deviations)
    paths = save_figure(fig, tmp_path / "sub" / "dir" / "fig")
    assert paths == [tmp_path / "sub" / "dir" / "fig.pdf", tmp_path / "sub" / "dir" / "fig.png"]
    pdf = paths[0].read_bytes()
    assert pdf.startswith(b"%PDF")
    assert b"/FontFile2" in pdf  # TrueType embedded
    assert b"/Type3" not in pdf
    assert b"/CreationDate" not in pdf and b"/ModDate" not in pdf
    assert b"Matplotlib" not in pdf and b"matplotlib" not in pdf
    with Image.open(paths[1]) as im:
        assert im.format == "PNG"
        dpi = im.info["dpi"]
        assert dpi == pytest.approx((300, 300), abs=0.01)
        assert "Matplotlib" not in str(im.info.get("Software", ""))
        w, _ = im.size
    # 3.3 in wide at 300 dpi, tight bbox can only shrink it a little
    assert 0.6 * 3.3 * 300 < w <= 3.3 * 300 + 2
    # no temporary files left behind
    assert sorted(p.name for p in paths[0].parent.iterdir()) == ["fig.pdf", "fig.png"]


def test_save_figure_same_bytes_twice(tmp_path, grid, deviations):
    fig = _map_figure(grid, deviations)
    a = save_figure(fig, tmp_path / "a")
    b = save_figure(fig, tmp_path / "b")
    for pa, pb in zip(a, b):
        assert pa.read_bytes() == pb.read_bytes(), pa.suffix


def test_save_figure_same_bytes_for_separately_built_figures(tmp_path, grid, deviations):
    a = save_figure(_map_figure(grid, deviations), tmp_path / "a")
    b = save_figure(_map_figure(grid, deviations), tmp_path / "b")
    for pa, pb in zip(a, b):
        assert pa.read_bytes() == pb.read_bytes(), pa.suffix


def test_save_figure_reproducible_for_constrained_3d_figure(tmp_path):
    # constrained layout of 3-D panels wanders in the last digits between draws;
    # repeated saves must still give identical bytes. A 25 mm lattice: the layout
    # behaves as on the 10 mm one (same panels, same convergence), and each draw
    # of the surfaces costs a sixth.
    g = np.arange(-5, 6) * 25.0
    xx, yy = np.meshgrid(g, g)
    coarse = np.column_stack([xx.ravel(), yy.ravel()])
    coarse = coarse[np.hypot(coarse[:, 0], coarse[:, 1]) <= RADIUS]
    x, y = coarse.T
    dev = {"x": 0.01 * x + 1e-4 * x * y, "y": -0.004 * y + 2e-5 * x * x, "z": 0.02 + 1e-5 * (x * x + y * y)}
    fit = {d: v + 0.002 * np.sin(x / 20.0) for d, v in dev.items()}
    # The second save starts from the first one's settled, rounded layout: it must give the same bytes.
    # (A separately built figure starts from the same state as the first save; the 2-D test
    # test_save_figure_same_bytes_for_separately_built_figures covers that case.)
    fig = figure_6(coarse, dev, fit, kind="surface")
    runs = [save_figure(fig, tmp_path / f"r{i}") for i in range(2)]
    for k in range(2):
        assert runs[1][k].read_bytes() == runs[0][k].read_bytes(), runs[1][k].name
    # the layout engine is restored afterwards
    assert fig.get_layout_engine().__class__.__name__ == "ConstrainedLayoutEngine"


def test_layout_settles_by_extrapolation_to_the_plain_iterations_positions(monkeypatch):
    """The settle jumps to the limit of the layout's iteration (Steffensen): fewer draws, same positions."""
    g = np.arange(-5, 6) * 25.0
    xx, yy = np.meshgrid(g, g)
    coarse = np.column_stack([xx.ravel(), yy.ravel()])
    coarse = coarse[np.hypot(coarse[:, 0], coarse[:, 1]) <= RADIUS]
    dev = {"x": 0.01 * coarse[:, 0], "y": -0.004 * coarse[:, 1], "z": 1e-5 * (coarse ** 2).sum(axis=1)}
    # the plain iteration, drawn until the axes stop moving (the settle before the extrapolation)
    plain = figure_6(coarse, dev, dev, kind="surface")
    before = plots._axes_positions(plain)
    for n_plain in range(1, 41):
        plain.draw_without_rendering()
        after = plots._axes_positions(plain)
        if np.abs(after - before).max() <= 1e-12:
            break
        before = after
    fig = figure_6(coarse, dev, dev, kind="surface")
    draws = []
    original = Figure.draw_without_rendering
    monkeypatch.setattr(Figure, "draw_without_rendering", lambda self: (draws.append(1), original(self))[1])
    with plots._frozen_layout(fig):
        pass
    assert len(draws) <= n_plain // 2, (len(draws), n_plain)
    # the same positions, to the settle's rounding
    np.testing.assert_allclose(plots._axes_positions(fig), np.round(after, plots._LAYOUT_DECIMALS), atol=2e-9)


def test_save_figure_suffix_handling(tmp_path, grid, deviations):
    fig = _map_figure(grid, deviations)
    assert save_figure(fig, tmp_path / "f.png") == [tmp_path / "f.pdf", tmp_path / "f.png"]
    assert save_figure(fig, tmp_path / "f.v2", formats=("png",)) == [tmp_path / "f.v2.png"]


def test_save_figure_rejects_bad_formats(tmp_path, grid, deviations):
    fig = _map_figure(grid, deviations)
    with pytest.raises(ValueError, match="unsupported"):
        save_figure(fig, tmp_path / "f", formats=("nope",))
    with pytest.raises(ValueError, match="at least one format"):
        save_figure(fig, tmp_path / "f", formats=())
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX permission bits")
def test_save_figure_file_mode_honours_umask(tmp_path, grid, deviations):
    old = os.umask(0o022)
    try:
        (p,) = save_figure(_map_figure(grid, deviations), tmp_path / "m", formats=("png",))
    finally:
        os.umask(old)
    assert (p.stat().st_mode & 0o777) == 0o644


def test_save_figure_failure_leaves_old_file_and_no_temp(tmp_path, grid, deviations, monkeypatch):
    fig = _map_figure(grid, deviations)
    (pdf, png) = save_figure(fig, tmp_path / "f")
    old_pdf, old_png = pdf.read_bytes(), png.read_bytes()

    real = Figure.savefig

    def broken(self, fname, *args, **kwargs):
        if kwargs.get("format") == "png":
            fname.write(b"\x89PNG half written")
            raise RuntimeError("disk full")
        return real(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        save_figure(fig, tmp_path / "f")
    assert png.read_bytes() == old_png
    assert pdf.read_bytes() == old_pdf  # rewritten with the same bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.pdf", "f.png"]


# ----------------------------------------------------------------------------
# plot_deviation_map
# ----------------------------------------------------------------------------

def test_map_colour_limits_symmetric(grid, deviations):
    fig = Figure()
    ax = fig.add_subplot()
    v = deviations["z"]  # mostly positive: limits must still be symmetric
    m = plot_deviation_map(ax, grid, v)
    lo, hi = m.get_clim()
    assert lo == pytest.approx(-hi)
    assert hi == pytest.approx(np.max(np.abs(v)))
    assert ax.get_xlabel() == "x [mm]" and ax.get_ylabel() == "y [mm]"
    assert ax.get_aspect() == 1.0
    assert len(fig.axes) == 2  # map + colour bar


def test_map_explicit_vmax_and_no_colorbar(grid, deviations):
    fig = Figure()
    ax = fig.add_subplot()
    m = plot_deviation_map(ax, grid, deviations["x"], vmax=-0.5, colorbar=False, title="t")
    assert m.get_clim() == (-0.5, 0.5)
    assert len(fig.axes) == 1
    assert ax.get_title() == "t"


def test_map_all_zero_values_get_finite_limits(grid):
    ax = Figure().add_subplot()
    lo, hi = plot_deviation_map(ax, grid, np.zeros(len(grid)), colorbar=False).get_clim()
    assert lo == -hi and hi > 0


def test_map_draws_workspace_circle(grid, deviations):
    ax = Figure().add_subplot()
    plot_deviation_map(ax, grid, deviations["x"], colorbar=False, radius=RADIUS)
    circles = [p for p in ax.patches if isinstance(p, mpl.patches.Circle)]
    assert len(circles) == 1
    assert circles[0].get_radius() == pytest.approx(RADIUS)
    assert circles[0].center == pytest.approx((0.0, 0.0))


def test_map_drops_nan(grid, deviations):
    v = deviations["x"].copy()
    v[::7] = np.nan
    ax = Figure().add_subplot()
    m = plot_deviation_map(ax, grid, v, colorbar=False, display="triangles")
    assert len(m.get_array()) == np.isfinite(v).sum()
    assert np.all(np.isfinite(m.get_array()))


@pytest.mark.parametrize("n", [0, 1, 2])
def test_map_too_few_points_raises(n):
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])[:n]
    ax = Figure().add_subplot()
    with pytest.raises(ValueError, match="at least 3 points"):
        plot_deviation_map(ax, xy.reshape(n, 2), np.zeros(n))


def test_map_too_few_finite_points_raises():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    ax = Figure().add_subplot()
    with pytest.raises(ValueError, match="at least 3 points"):
        plot_deviation_map(ax, xy, np.array([1.0, np.nan, np.nan, 2.0]))


def test_map_collinear_points_raise():
    xy = np.column_stack([np.arange(5.0), np.zeros(5)])
    ax = Figure().add_subplot()
    with pytest.raises(ValueError, match="collinear"):
        plot_deviation_map(ax, xy, np.arange(5.0))


def test_map_shape_mismatch_raises(grid):
    ax = Figure().add_subplot()
    with pytest.raises(ValueError, match=r"\(N,\)"):
        plot_deviation_map(ax, grid, np.zeros(len(grid) - 1))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        plot_deviation_map(ax, grid[:, :1], np.zeros(len(grid)))


def test_map_max_edge_masks_bridging_triangles(grid, deviations):
    ax = Figure().add_subplot()
    m = plot_deviation_map(ax, grid, deviations["x"], colorbar=False, max_edge=1.5 * SPACING, display="triangles")
    tri = m._triangulation
    assert tri.mask is not None and 0 < (~tri.mask).sum()
    p = np.column_stack([tri.x, tri.y])[tri.get_masked_triangles()]  # (T, 3, 2)
    edges = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2)
    assert edges.max() <= 1.5 * SPACING


# ----------------------------------------------------------------------------
# surfaces and histogram
# ----------------------------------------------------------------------------

def test_surface_with_fitted_adds_gray_transparent_surface(grid, deviations, fitted):
    ax = Figure().add_subplot(projection="3d")
    surf = plot_deviation_surface(ax, grid, deviations["z"], fitted=fitted["z"])
    assert len(ax.collections) == 2
    assert surf is ax.collections[0]
    lo, hi = surf.get_clim()
    assert lo == pytest.approx(-hi)
    gray = ax.collections[1]
    rgba = gray.get_facecolor()
    assert np.allclose(rgba[:, 0], rgba[:, 1]) and np.allclose(rgba[:, 1], rgba[:, 2])
    assert np.all(rgba[:, 3] < 1.0)


def test_surface_without_fit_and_with_nan(grid, deviations):
    v = deviations["z"].copy()
    v[:5] = np.nan
    ax = Figure().add_subplot(projection="3d")
    plot_deviation_surface(ax, grid, v, title="z")
    assert len(ax.collections) == 1
    assert ax.get_title() == "z"


def test_surface_needs_3d_axes(grid, deviations):
    with pytest.raises(TypeError, match="3-D"):
        plot_deviation_surface(Figure().add_subplot(), grid, deviations["z"])


def test_fitted_surface_is_gray(grid, fitted):
    ax = Figure().add_subplot(projection="3d")
    surf = plot_fitted_surface(ax, grid, fitted["z"], zlim=(-1.0, 1.0))
    rgba = surf.get_facecolor()
    assert np.allclose(rgba[:, 0], rgba[:, 1]) and np.allclose(rgba[:, 1], rgba[:, 2])
    assert ax.get_zlim() == pytest.approx((-1.0, 1.0))


def test_histogram(deviations):
    ax = Figure().add_subplot()
    v = deviations["x"].copy()
    v[0] = np.nan
    edges = plot_histogram(ax, {"A": v, "B": -2 * deviations["y"]}, bins=20)
    assert edges.shape == (21,) and edges[0] == 0.0
    assert edges[-1] == pytest.approx(max(np.nanmax(np.abs(v)), np.max(np.abs(2 * deviations["y"]))))
    assert len(ax.patches) == 2
    assert [t.get_text().split()[0] for t in ax.get_legend().get_texts()] == ["A", "B"]
    assert ax.get_xlabel().endswith("[mm]")


def test_histogram_logx(deviations):
    ax = Figure().add_subplot()
    edges = plot_histogram(ax, {"A": deviations["x"]}, logx=True, bins=10)
    assert ax.get_xscale() == "log"
    assert edges[0] > 0
    assert np.allclose(np.diff(np.log(edges)), np.log(edges[1] / edges[0]))


def test_histogram_empty_raises():
    with pytest.raises(ValueError):
        plot_histogram(Figure().add_subplot(), {"A": [np.nan]})


# ----------------------------------------------------------------------------
# figures
# ----------------------------------------------------------------------------

def test_figure_deviation_map_single_direction(grid, deviations):
    fig = figure_deviation(grid, {"z": deviations["z"]})
    assert isinstance(fig, Figure)
    assert [ax.get_label() for ax in _panels(fig)] == ["panel:z"]
    assert len(fig.axes) == 2  # + colour bar
    assert _panels(fig)[0].get_title() == r"$\Delta z^d$"  # the unit is on the colour bar


def test_figure_deviation_map_three_directions_with_fits(grid, deviations, fitted):
    fig = figure_deviation(grid, deviations, fitted_by_direction=fitted, kind="map", title="T", display="triangles")
    labels = [ax.get_label() for ax in _panels(fig)]
    assert labels == ["panel:x", "panel:x:fit", "panel:y", "panel:y:fit", "panel:z", "panel:z:fit"]
    assert len(fig.axes) == 12  # 6 panels + 6 colour bars
    assert fig.get_suptitle() == "T"
    # the fit panel shows the residual
    fit_ax = next(ax for ax in fig.axes if ax.get_label() == "panel:x:fit")
    resid = fit_ax.collections[0].get_array()
    assert np.max(np.abs(resid)) == pytest.approx(0.002, rel=0.05)


def test_figure_deviation_direction_order(grid, deviations):
    fig = figure_deviation(grid, {"z": deviations["z"], "x": deviations["x"]})
    assert [ax.get_label() for ax in _panels(fig)] == ["panel:x", "panel:z"]


def test_figure_deviation_surface_with_fits(grid, deviations, fitted):
    fig = figure_deviation(grid, deviations, fitted_by_direction={"z": fitted["z"]}, kind="surface")
    panels = _panels(fig)
    assert [ax.get_label() for ax in panels] == ["panel:x", "panel:y", "panel:z", "panel:z:fit"]
    assert all(ax.name == "3d" for ax in panels)
    assert len(fig.axes) == 4  # no colour bars: colour is height, read on the z axis
    data_ax = next(ax for ax in panels if ax.get_label() == "panel:z")
    fit_ax = next(ax for ax in panels if ax.get_label() == "panel:z:fit")
    assert fit_ax.get_zlim() == pytest.approx(data_ax.get_zlim())


@pytest.mark.parametrize("kind", ["map", "surface"])
def test_figure_deviation_with_nans(grid, deviations, fitted, kind):
    devs = {d: v.copy() for d, v in deviations.items()}
    for i, v in enumerate(devs.values()):
        v[i::11] = np.nan
    fits = {d: v.copy() for d, v in fitted.items()}
    fits["y"][::5] = np.nan
    fig = figure_deviation(grid, devs, fitted_by_direction=fits, kind=kind)
    assert len(_panels(fig)) == 6
    fig.draw_without_rendering()


def test_figure_deviation_rejects_bad_input(grid, deviations, fitted):
    with pytest.raises(ValueError, match="kind"):
        figure_deviation(grid, deviations, kind="contour")
    with pytest.raises(ValueError, match="among"):
        figure_deviation(grid, {"w": deviations["x"]})
    with pytest.raises(ValueError, match="empty"):
        figure_deviation(grid, {})
    with pytest.raises(ValueError, match="without measured"):
        figure_deviation(grid, {"x": deviations["x"]}, fitted_by_direction={"z": fitted["z"]})


def test_figure_deviation_does_not_leak_style():
    before = dict(mpl.rcParams)
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    figure_deviation(xy, {"z": np.arange(4.0)})
    assert dict(mpl.rcParams) == before


def test_figure_6_and_7(grid, deviations, fitted):
    f6 = figure_6(grid, deviations, fitted)
    assert f6.get_suptitle() == "Measurement before calibration and fitted functions"
    assert len(_panels(f6)) == 6
    f7 = figure_7(grid, deviations)
    assert f7.get_suptitle() == "Measurement after calibration"
    titles = [ax.get_title() for ax in _panels(f7)]
    assert titles == [r"$\Delta \hat x^d$", r"$\Delta \hat y^d$", r"$\Delta \hat z^d$"]
    f7m = figure_7(grid, {"z": deviations["z"]}, kind="map")
    assert len(_panels(f7m)) == 1 and _panels(f7m)[0].name == "rectilinear"


def test_figure_deviation_points_per_direction(grid, deviations):
    coarse = grid[::3]
    fig = figure_deviation({"x": grid, "y": grid, "z": coarse},
                           {"x": deviations["x"], "y": deviations["y"], "z": deviations["z"][::3]})
    assert [ax.get_label() for ax in _panels(fig)] == ["panel:x", "panel:y", "panel:z"]
    with pytest.raises(ValueError, match="no points for"):
        figure_deviation({"x": grid}, {"x": deviations["x"], "z": deviations["z"]})
    with pytest.raises(ValueError, match=r"shape \(N,\)"):
        figure_deviation({"x": grid, "z": coarse}, {"x": deviations["x"], "z": deviations["z"]})


def test_figures_8_and_9_engraving(grid, deviations):
    xy_dev = {"x": deviations["x"], "y": deviations["y"]}
    f8 = plots.figure_8(grid, xy_dev)
    f9 = plots.figure_9(grid, xy_dev)
    assert [ax.get_label() for ax in _panels(f8)] == ["panel:x", "panel:y"]
    titles8 = [ax.get_title() for ax in _panels(f8)]
    titles9 = [ax.get_title() for ax in _panels(f9)]
    assert titles8[0].startswith(r"$\Delta x_{v}^d$") and titles9[1].startswith(r"$\Delta \hat y_{v}^d$")
    assert "before" in f8._suptitle.get_text() and "after" in f9._suptitle.get_text()
    f9s = plots.figure_9(grid, xy_dev, kind="surface")
    assert len(_panels(f9s)) == 2
