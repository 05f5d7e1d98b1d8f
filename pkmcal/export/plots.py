"""Publication figures of measured deviations (the paper's Figures 6 and 7).

For every grid point of the circular workspace base the paper plots the
deviation of each direction (eq. 7: compensated command minus desired
position, ``Δx^d``, ``Δy^d``, ``Δz^d``).  Instead of point-like data the
results are "presented with linear interpolation for better visibility", i.e.
as a piecewise-linear surface on a triangulation of the grid points.  Here the
samples are drawn by default through a smooth display interpolant masked to
the workspace circle (:func:`display_grid`, :func:`display_mesh_polar`), so a
coarse grid shows neither triangle facets nor its polygonal hull;
``display="triangles"`` gives the paper's triangulation.  Figure 6
shows the measurements before calibration together with the fitted
interpolation functions in gray (shifted, ``f_c(r) - r``, so they are simply
the fitted deviations); Figure 7 shows the deviations after calibration,
``Δr̂^d``.

All functions here draw onto a given :class:`~matplotlib.axes.Axes` or return
a :class:`matplotlib.figure.Figure` built without :mod:`matplotlib.pyplot`, so
they work with any backend (Agg, headless, notebooks) and never touch global
state, print, or show windows.  :func:`save_figure` writes byte-for-byte
reproducible PDF and PNG files.

Examples
--------
>>> import numpy as np
>>> from pkmcal.export.plots import figure_6, save_figure
>>> g = np.arange(-120.0, 121.0, 10.0)
>>> xy = np.array([(x, y) for y in g for x in g if x * x + y * y <= 127.49 ** 2])
>>> dev = {"z": 0.01 * xy[:, 0] + 1e-4 * xy[:, 0] * xy[:, 1]}
>>> fig = figure_6(xy, dev, {"z": 0.01 * xy[:, 0]})
>>> len([ax for ax in fig.axes if ax.get_label().startswith("panel:")])
2
"""

from __future__ import annotations

import contextlib
import os
import pathlib
from collections.abc import Mapping
from typing import Any

import matplotlib as mpl
import matplotlib.axes
import matplotlib.colors
import matplotlib.ticker
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from matplotlib.text import Annotation
from matplotlib.transforms import Bbox
from matplotlib.tri import CubicTriInterpolator, Triangulation
from scipy.spatial import cKDTree

from pkmcal.common.atomic import atomic_open
from pkmcal.common.checks import finite, positive

__all__ = [
    "PUBLICATION_RC",
    "DIRECTIONS",
    "publication_style",
    "save_figure",
    "add_note",
    "display_grid",
    "display_mesh_polar",
    "plot_deviation_map",
    "plot_deviation_surface",
    "plot_fitted_surface",
    "plot_histogram",
    "figure_deviation",
    "figure_error_vs_height",
    "figure_6",
    "figure_7",
    "figure_7_backlash",
    "figure_8",
    "figure_9",
]

DIRECTIONS = ("x", "y", "z")
"""Directions in panel order."""

_HASHSALT = "pkmcal"
_CREATOR = "pkmcal"

PUBLICATION_RC: dict[str, Any] = {
    # fonts: the sans font matplotlib ships, 8-9 pt
    "font.family": "sans-serif",
    "font.sans-serif": ["DejaVu Sans"],
    "mathtext.fontset": "dejavusans",
    "font.size": 8.0,
    "axes.titlesize": 9.0,
    "axes.labelsize": 8.0,
    "xtick.labelsize": 8.0,
    "ytick.labelsize": 8.0,
    "legend.fontsize": 8.0,
    "figure.titlesize": 9.0,
    "figure.titleweight": "bold",
    # thin lines
    "axes.linewidth": 0.6,
    "lines.linewidth": 1.0,
    "patch.linewidth": 0.6,
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "xtick.minor.width": 0.4,
    "ytick.minor.width": 0.4,
    "xtick.major.size": 2.5,
    "ytick.major.size": 2.5,
    "xtick.minor.size": 1.5,
    "ytick.minor.size": 1.5,
    "xtick.direction": "out",
    "ytick.direction": "out",
    "axes.grid": False,
    "grid.linewidth": 0.4,
    "grid.color": "0.85",
    "axes.titlepad": 4.0,
    "axes.labelpad": 2.0,
    "legend.frameon": False,
    # output: embedded TrueType fonts, reproducible SVG ids, 300 dpi, tight bbox
    "pdf.fonttype": 42,
    "ps.fonttype": 42,
    "svg.fonttype": "path",
    "svg.hashsalt": _HASHSALT,
    "savefig.dpi": 300,
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.02,
    "savefig.format": "pdf",
}
"""rcParams applied by :func:`publication_style`."""


def publication_style(**overrides: Any) -> contextlib.AbstractContextManager:
    """Context manager with the publication style (:data:`PUBLICATION_RC`).

    Build figures inside the ``with`` block: matplotlib reads most style
    parameters (fonts, line widths) when an artist is created, not when the
    figure is saved.

    Parameters
    ----------
    **overrides
        Extra rcParams that take precedence over :data:`PUBLICATION_RC`; use
        dotted names through a dict, e.g. ``publication_style(**{"font.size": 7})``.

    Returns
    -------
    contextlib.AbstractContextManager
        A :func:`matplotlib.rc_context`; usable as a ``with`` statement or as a
        decorator.  Global rcParams are restored on exit.

    Examples
    --------
    >>> from matplotlib.figure import Figure
    >>> with publication_style():
    ...     fig = Figure(figsize=(3.3, 2.5))
    ...     ax = fig.add_subplot()
    """
    return mpl.rc_context({**PUBLICATION_RC, **overrides})


# ----------------------------------------------------------------------------
# saving
# ----------------------------------------------------------------------------

_KNOWN_SUFFIXES = {".pdf", ".png", ".svg", ".eps", ".ps"}


def _metadata(fmt: str) -> dict[str, Any] | None:
    """Metadata without timestamps or version strings, per format."""
    if fmt == "pdf":
        return {"Creator": _CREATOR, "Producer": _CREATOR,
                "CreationDate": None, "ModDate": None}
    if fmt == "png":
        return {"Software": _CREATOR}
    if fmt == "svg":
        return {"Creator": _CREATOR, "Date": None}
    if fmt in ("ps", "eps"):
        return {"Creator": _CREATOR}
    return None


def _atomic_savefig(fig: Figure, path: pathlib.Path, fmt: str, **kwargs: Any) -> None:
    """Render ``fig`` to a temporary file next to ``path``, then rename it."""
    with atomic_open(path) as fh:
        fig.savefig(fh, format=fmt, **kwargs)


def save_figure(fig: Figure, path_stem: str | os.PathLike, *,
                formats: tuple[str, ...] = ("pdf", "png"), dpi: float = 300,
                bbox_inches: str | None = "tight", pad_inches: float = 0.02,
                transparent: bool = False) -> list[pathlib.Path]:
    """Write ``fig`` as ``<stem>.pdf`` and ``<stem>.png``, reproducibly.

    The PDF is vector with its fonts embedded as TrueType (``pdf.fonttype``
    42); the PNG is rendered at ``dpi`` (300 by default) and records that
    resolution.  Timestamps and the matplotlib version are stripped from the
    metadata and the SVG hash salt is fixed, so saving the same figure again
    (or an identically built one, with the same matplotlib and fonts) gives the
    same bytes.  Each file is first written to a temporary file in the target
    folder and then renamed over the target, so a failure never leaves a
    partial file; missing parent folders are created.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        Figure to save (need not be created through pyplot).
    path_stem : str or os.PathLike
        Output path without suffix, e.g. ``"out/figure_6"``.  A known figure
        suffix (``.pdf``, ``.png``, ``.svg``, ``.eps``, ``.ps``) is stripped;
        any other dot in the name is kept (``"fig.v2"`` -> ``fig.v2.pdf``).
    formats : tuple of str, optional
        Formats to write, in order.  Default ``("pdf", "png")``.
    dpi : float, optional
        Resolution of raster output (and of rasterised artists in the PDF)
        [dots per inch].  Default 300.
    bbox_inches : str or None, optional
        ``"tight"`` (default) crops to the drawn artists; ``None`` keeps the
        figure size.
    pad_inches : float, optional
        Padding around a tight bounding box [in].
    transparent : bool, optional
        Transparent background.

    Returns
    -------
    list of pathlib.Path
        The written files, in the order of ``formats``.

    Raises
    ------
    ValueError
        If ``formats`` is empty or holds a format the canvas cannot write.
    
    Notes
    -----
    Constrained layout is iterative and, between draws, moves the axes by
    floating-point round-off, which would change the bytes from one save to
    the next.  Before writing, the figure's layout engine is therefore run
    until the axes stop moving, every axes position is rounded to 1e-9 of the
    figure size (invisible: ~1e-6 px at 300 dpi) and the engine is switched
    off while saving, then restored.  The rounded positions stay on ``fig``.
    """
    if not formats:
        raise ValueError("save_figure needs at least one format, e.g. formats=('pdf', 'png')")
    supported = fig.canvas.get_supported_filetypes()
    fmts = [str(f).lower().lstrip(".") for f in formats]
    bad = [f for f in fmts if f not in supported]
    if bad:
        raise ValueError(f"unsupported figure format(s) {bad}; choose from {sorted(supported)}")
    stem = pathlib.Path(path_stem)
    if stem.suffix.lower() in _KNOWN_SUFFIXES:
        stem = stem.with_suffix("")
    if not stem.name:
        raise ValueError(f"path_stem {os.fspath(path_stem)!r} has no file name")
    written: list[pathlib.Path] = []
    # Only settings that affect the bytes at save time; the style of the
    # artists was fixed when they were created.
    rc = {"svg.hashsalt": _HASHSALT, "pdf.fonttype": 42, "ps.fonttype": 42,
          "pdf.compression": 6}
    with mpl.rc_context(rc), _frozen_layout(fig):
        for fmt in fmts:
            path = stem.with_name(f"{stem.name}.{fmt}")
            _atomic_savefig(fig, path, fmt, dpi=dpi, metadata=_metadata(fmt),
                            bbox_inches=bbox_inches, pad_inches=pad_inches,
                            transparent=transparent)
            written.append(path)
    return written


def _axes_positions(fig: Figure) -> np.ndarray:
    """Original positions of all axes (also in subfigures), (n_axes, 4) figure fractions."""
    pos = [ax.get_position(original=True).bounds for ax in fig.findobj(mpl.axes.Axes)]
    return np.asarray(pos, dtype=float).reshape(-1, 4)


def _set_axes_positions(fig: Figure, positions: np.ndarray) -> None:
    """Move every axes (order of :func:`_axes_positions`) to ``positions``, keeping each in the layout."""
    for ax, bounds in zip(fig.findobj(mpl.axes.Axes), positions):
        in_layout = ax.get_in_layout()
        ax.set_position(bounds.tolist(), which="both")
        ax.set_in_layout(in_layout)  # set_position() takes the axes out of layout


_LAYOUT_DECIMALS = 9  # figure-fraction rounding of a settled layout (~1e-6 px at 300 dpi)


@contextlib.contextmanager
def _frozen_layout(fig: Figure, max_iter: int = 20, tol: float = 1e-12):
    """Settle the figure's layout engine, snap the axes to it, and switch it off.

    Constrained layout is iterative: every draw moves the axes a little
    towards its solution (and near the solution it wanders at the level of
    floating-point round-off), so two ``savefig`` calls of the same figure
    would place the axes differently in the last digits and give different
    bytes.  Here the figure is drawn (without rendering) until the axes stop
    moving, their positions are rounded to ``_LAYOUT_DECIMALS`` decimals of
    the figure size, and the layout engine is switched off while saving, so
    the output no longer depends on how often the figure was drawn before.
    The engine is restored on exit (the rounded positions stay).
    """
    engine = fig.get_layout_engine()
    if engine is not None and type(engine).__name__ != "PlaceHolderLayoutEngine":
        # Constrained layout converges linearly (each draw takes about 3/4 off the distance to its
        # solution on a 3-D figure: 19 draws to 1e-12), so after every two moves the positions jump to
        # the limit of the sequence (Aitken's extrapolation, per coordinate: Steffensen's method), and
        # the next draw starts from there. Figure 6 settles in 7 draws instead of 19 (0.7-0.9 s each on
        # the shared 2-core machine, 2026-12-21) at the same positions to 3e-13.
        history = [_axes_positions(fig)]
        for _ in range(max_iter):
            fig.draw_without_rendering()
            after = _axes_positions(fig)
            before = history[-1]
            if after.shape != before.shape:
                history = [after]
                continue
            if np.all(np.abs(after - before) <= tol):
                break
            history.append(after)
            if len(history) >= 3:
                p0, p1, p2 = history[-3:]
                d1, d2 = p1 - p0, p2 - p1
                den = d2 - d1
                ok = (np.abs(den) > 1e-15) & (np.abs(d2) < np.abs(d1))
                if ok.any():
                    limit = p2.copy()
                    limit[ok] = p2[ok] - d2[ok] ** 2 / den[ok]
                    _set_axes_positions(fig, limit)
                    history = [limit]
        fig.set_layout_engine("none")
    else:
        engine = None
    # Snap every axes to a rounded position (also without a layout engine:
    # tight-bbox saving sets and restores positions, which may leave
    # round-off behind).
    for ax in fig.findobj(mpl.axes.Axes):
        in_layout = ax.get_in_layout()
        bounds = np.round(np.asarray(ax.get_position(original=True).bounds), _LAYOUT_DECIMALS)
        ax.set_position(bounds.tolist(), which="both")
        ax.set_in_layout(in_layout)  # set_position() takes the axes out of layout
    try:
        yield
    finally:
        if engine is not None:
            fig.set_layout_engine(engine)


# ----------------------------------------------------------------------------
# data preparation
# ----------------------------------------------------------------------------

def _clean(points_xy: Any, values: Any, name: str = "values") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate shapes and drop non-finite rows.

    Returns ``(xy_kept, values_kept, keep_mask)``.
    """
    xy = np.asarray(points_xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"points_xy must have shape (N, 2) [mm], got {xy.shape}")
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or v.shape[0] != xy.shape[0]:
        raise ValueError(f"{name} must have shape (N,) = ({xy.shape[0]},) to match points_xy, got {v.shape}")
    keep = np.isfinite(v) & np.all(np.isfinite(xy), axis=1)
    return xy[keep], v[keep], keep


def _triangulate(xy: np.ndarray, *, max_edge: float | None = None, what: str = "values") -> Triangulation:
    """Delaunay triangulation of the finite points, with a clear error if impossible."""
    n = xy.shape[0]
    if n < 3:
        raise ValueError(f"need at least 3 points with finite {what} to interpolate a deviation map, "
                         f"got {n} (NaN values are dropped)")
    try:
        tri = Triangulation(xy[:, 0], xy[:, 1])
    except (RuntimeError, ValueError) as exc:  # qhull: collinear / degenerate input
        raise ValueError(f"cannot triangulate the {n} points with finite {what}: they are collinear or "
                         f"degenerate ({exc})") from None
    if tri.triangles.shape[0] == 0:
        raise ValueError(f"cannot triangulate the {n} points with finite {what}: they are collinear")
    if max_edge is not None:
        positive(max_edge, "max_edge", unit="mm", hint="the longest triangle edge drawn")
        t = tri.triangles
        p = xy[t]  # (T, 3, 2)
        edges = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).max(axis=1)
        mask = edges > max_edge
        if mask.all():
            raise ValueError(f"max_edge={max_edge} mm masks every triangle; use a larger value")
        tri.set_mask(mask)
    return tri


def _symmetric_limit(values: np.ndarray, vmax: float | None) -> float:
    """Half-width of colour limits symmetric about 0."""
    if vmax is None:
        vmax = float(np.max(np.abs(values))) if values.size else 0.0
    else:
        vmax = abs(finite(vmax, "vmax", hint="the colour limit"))
    return vmax if vmax > 0 else 1e-3


def _workspace_circle(xy: np.ndarray, center: Any, radius: float | None) -> tuple[tuple[float, float], float]:
    if center is None:
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        c = (float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2)
    else:
        c = (float(center[0]), float(center[1]))
    if radius is None:
        r = float(np.max(np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1])))
    else:
        r = positive(radius, "radius", unit="mm", hint="of the workspace circle")
    return c, r


def _direction_title(d: str, *, calibrated: bool, subscript: str = "") -> str:
    """The panel symbol, e.g. ``Δx̂_v^d``; the unit is on the colour bar (or the z axis), not here."""
    sym = rf"\hat {d}" if calibrated else d
    sub = f"_{{{subscript}}}" if subscript else ""
    return rf"$\Delta {sym}{sub}^d$"


# ----------------------------------------------------------------------------
# display interpolation
# ----------------------------------------------------------------------------

class _DisplayInterpolant:
    """Smooth display values from scattered samples, for drawing only (statistics use the samples).

    Inside the triangulation of the finite samples: the Clough-Tocher (C1, piecewise cubic)
    interpolant of :class:`matplotlib.tri.CubicTriInterpolator`, which passes through every
    sample and shows no triangle facets.  In the rim between the outermost samples and the
    workspace circle (the grid's convex hull is a polygon inside the circle): the first-order
    Taylor continuation from the nearest point ``q`` of the hull, ``v(q) + grad v(q) . (p - q)``
    (continuous along the hull, unlike a nearest-sample fill), but only when the
    samples reach the circle all round (every point of it within one grid spacing of a
    sample); samples covering part of the circle (an engraved sheet, a rectangular bed mesh)
    are shown over their hull only.  Holes (triangles masked by ``max_edge``) stay NaN.
    """

    def __init__(self, xy: np.ndarray, v: np.ndarray, *, max_edge: float | None, what: str):
        self.tri = _triangulate(xy, max_edge=max_edge, what=what)
        full = Triangulation(xy[:, 0], xy[:, 1])  # unmasked: inside the hull or not
        self.hull = full.get_trifinder()
        # the hull's boundary: triangle edges without a neighbour
        t, nb = full.triangles, full.neighbors
        edge = [(t[i, j], t[i, (j + 1) % 3]) for i, j in zip(*np.nonzero(nb == -1))]
        self.hull_edges = (xy[[e[0] for e in edge]], xy[[e[1] for e in edge]])
        self.interp = CubicTriInterpolator(self.tri, v, kind="geom")
        self.xy = xy
        self.tree = cKDTree(xy)
        d, _ = self.tree.query(xy, k=2)
        self.spacing = float(np.median(d[:, 1]))  # the grid spacing: median nearest-neighbour distance
        self.rim = 0.0

    def reach(self, center: tuple[float, float], radius: float) -> None:
        """Continue into the rim if the samples reach the circle all round (within one spacing).

        A circular grid clipped to the circle leaves at most ~0.7 spacing between the circle
        and the nearest grid point.
        """
        t = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
        gap = self.tree.query(np.column_stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)]))[0]
        self.rim = self.spacing if gap.max() <= self.spacing else 0.0

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = np.ma.filled(self.interp(x, y).astype(float), np.nan)
        outside = np.isnan(z) & (self.hull(x, y) == -1)
        if outside.any() and self.rim > 0:
            p = np.column_stack([x[outside], y[outside]])
            q, dist = self._nearest_on_hull(p)
            # evaluate a hair inside the hull, where the interpolant is defined
            q = q + 1e-7 * (self.xy.mean(axis=0) - q)
            zq = np.ma.filled(self.interp(q[:, 0], q[:, 1]).astype(float), np.nan)
            gq = np.column_stack([np.ma.filled(g.astype(float), np.nan) for g in self.interp.gradient(q[:, 0], q[:, 1])])
            ext = zq + np.einsum("ij,ij->i", gq, p - q)
            z[outside] = np.where(dist <= self.rim, ext, np.nan)
        return z

    def _nearest_on_hull(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest point of the samples' convex hull boundary to each of ``p`` (M, 2), and its distance."""
        a, b = self.hull_edges  # (E, 2) each
        ab = b - a
        t = np.einsum("mej,ej->me", p[:, None, :] - a[None], ab) / np.einsum("ej,ej->e", ab, ab)
        q = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]  # (M, E, 2)
        d = np.linalg.norm(p[:, None, :] - q, axis=2)
        k = np.argmin(d, axis=1)
        m = np.arange(len(p))
        return q[m, k], d[m, k]


def display_grid(points_xy, values, *, center=None, radius: float | None = None, resolution: int = 241,
                 max_edge: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Values of a deviation map on a regular display grid, NaN outside the workspace circle.

    For drawing a map without the triangle facets and the polygonal outline that a
    piecewise-linear surface over a coarse grid shows.  Inside the triangulation of the finite
    samples the values are the Clough-Tocher interpolant (C1, piecewise cubic, through every
    sample); between the outermost samples and the circle, the nearest point of the samples'
    hull continued to first order along the interpolant's gradient there, if the samples reach the circle all round (every point of
    it within one grid spacing, the median nearest-neighbour distance, of a sample: a grid of
    the workspace); otherwise (an engraved sheet, a rectangular bed mesh) only the samples'
    hull is drawn.  Triangles masked by ``max_edge`` (holes left by NaN samples) stay NaN.
    The display values are for the eye: statistics are taken from the samples.

    Parameters
    ----------
    points_xy : (N, 2) array_like
        Sample positions (x, y) [mm].
    values : (N,) array_like
        Value at each sample [any unit]; NaN samples are dropped.
    center : (2,) array_like, optional
        Centre of the workspace circle [mm]; default the centre of the samples' bounding box.
    radius : float, optional
        Radius of the workspace circle [mm]; default the largest distance of a sample from
        ``center``.
    resolution : int, optional
        Display pixels across the circle's diameter (default 241).
    max_edge : float, optional
        Mask triangles with an edge longer than this [mm].

    Returns
    -------
    xs : (resolution,) numpy.ndarray
        Pixel centres along x [mm].
    ys : (resolution,) numpy.ndarray
        Pixel centres along y [mm].
    values : (resolution, resolution) numpy.ndarray
        Display values, row ``i`` at ``ys[i]`` [unit of ``values``]; NaN outside the circle,
        in holes, and outside the samples' hull when they do not reach the circle.

    Raises
    ------
    ValueError
        On bad shapes, fewer than 3 finite (or only collinear) samples, or ``resolution < 2``.

    Examples
    --------
    >>> import numpy as np
    >>> g = np.arange(-120.0, 121.0, 20.0)
    >>> xy = np.array([(x, y) for y in g for x in g if x * x + y * y <= 127.49 ** 2])
    >>> xs, ys, v = display_grid(xy, 0.01 * xy[:, 0], center=(0, 0), radius=127.49, resolution=101)
    >>> v.shape, bool(np.isnan(v[0, 0])), round(float(v[50, 75]), 3)   # corner outside; x = 63.7 mm
    ((101, 101), True, 0.637)
    """
    xy, v, _ = _clean(points_xy, values)
    n = int(resolution)
    if n < 2:
        raise ValueError(f"resolution must be at least 2 display pixels across, got {resolution}")
    f = _DisplayInterpolant(xy, v, max_edge=max_edge, what="values")
    (cx, cy), r = _workspace_circle(xy, center, radius)
    f.reach((cx, cy), r)
    xs = np.linspace(cx - r, cx + r, n)
    ys = np.linspace(cy - r, cy + r, n)
    gx, gy = np.meshgrid(xs, ys)
    inside = np.hypot(gx - cx, gy - cy) <= r
    out = np.full(gx.shape, np.nan)
    out[inside] = f(gx[inside], gy[inside])
    return xs, ys, out


def display_mesh_polar(points_xy, values, *, center=None, radius: float | None = None, rings: int = 30,
                       spokes: int = 120, max_edge: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Values of a deviation map on a polar mesh filling the workspace circle, for 3-D surfaces.

    The same display values as :func:`display_grid` (Clough-Tocher inside the samples,
    first-order continuation into the rim), on rings and spokes, so that a surface drawn from
    it ends on the circle and shows no triangle facets.

    Parameters
    ----------
    points_xy : (N, 2) array_like
        Sample positions (x, y) [mm].
    values : (N,) array_like
        Value at each sample; NaN samples are dropped.
    center, radius : optional
        The workspace circle [mm], as in :func:`display_grid`.
    rings, spokes : int, optional
        Mesh lines from the centre to the circle (``rings + 1`` radii) and around it.
    max_edge : float, optional
        Mask triangles with an edge longer than this [mm].

    Returns
    -------
    x, y, values : (spokes + 1, rings + 1) numpy.ndarray
        Mesh node positions [mm] and display values (NaN in holes), for
        :meth:`~mpl_toolkits.mplot3d.axes3d.Axes3D.plot_surface`.
    """
    xy, v, _ = _clean(points_xy, values)
    if int(rings) < 1 or int(spokes) < 3:
        raise ValueError(f"need rings >= 1 and spokes >= 3 for a polar display mesh, got {rings}, {spokes}")
    f = _DisplayInterpolant(xy, v, max_edge=max_edge, what="values")
    (cx, cy), r = _workspace_circle(xy, center, radius)
    f.reach((cx, cy), r)
    rr, tt = np.meshgrid(np.linspace(0.0, r, int(rings) + 1), np.linspace(0.0, 2 * np.pi, int(spokes) + 1))
    # the outermost ring a hair inside the circle, so round-off does not put it outside
    rr = np.minimum(rr, r * (1 - 1e-9))
    x, y = cx + rr * np.cos(tt), cy + rr * np.sin(tt)
    return x, y, f(x.ravel(), y.ravel()).reshape(x.shape)


def add_note(fig: Figure, text: str, *, fontsize: float = 6.0, color: str = "0.35", gap: float = 0.04) -> Any:
    """A footnote just below the figure's axes, centred.

    A note placed at the bottom edge of a figure whose fixed-aspect map panels do not fill its
    height leaves a blank band between the panels and the note.  This note is anchored, at
    every draw, to the bottom of the lowest axes (tick labels, axis labels and colour bars
    included), ``gap`` inches below it, wherever the layout engine puts the axes; a tight
    bounding box (:func:`save_figure`) then ends just below it.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.
    text : str
        The note, one or more lines.
    fontsize : float, optional
        [pt]
    color : str, optional
        Text colour.
    gap : float, optional
        Space between the lowest axes and the note [in].

    Returns
    -------
    matplotlib.text.Annotation
        The note (``fig.artists`` holds it).
    """
    def below_the_axes(renderer):
        boxes = [ax.get_tightbbox(renderer) for ax in fig.axes if ax.get_visible()]
        boxes = [b for b in boxes if b is not None and b.height > 0]
        bottom = min((b.y0 for b in boxes), default=fig.bbox.y0)
        return Bbox.from_extents(fig.bbox.x0, bottom, fig.bbox.x1, bottom + 1.0)  # display units

    note = Annotation(text, xy=(0.5, 0.0), xycoords=below_the_axes, xytext=(0.0, -72.0 * gap),
                      textcoords="offset points", ha="center", va="top", fontsize=fontsize, color=color)
    fig.add_artist(note)
    return note


# ----------------------------------------------------------------------------
# panels
# ----------------------------------------------------------------------------

def plot_deviation_map(ax, points_xy, values, *, title: str | None = None, cmap: str = "RdBu_r",
                       vmax: float | None = None, colorbar: bool = True, unit: str = "mm",
                       center=None, radius: float | None = None, max_edge: float | None = None,
                       display: str = "grid", resolution: int = 241, shading: str = "gouraud"):
    """Deviation over the workspace base as an interpolated colour map inside the workspace circle.

    By default (``display="grid"``) the samples are interpolated onto a regular display
    grid masked to the workspace circle (:func:`display_grid`: Clough-Tocher inside the
    samples, no triangle facets, the map reaching the circle instead of stopping at the
    grid's polygonal hull) and drawn as an image clipped to the circle.
    ``display="triangles"`` draws the Delaunay triangulation of the samples with
    :meth:`~matplotlib.axes.Axes.tripcolor` instead (Gouraud shading: linear inside each
    triangle, as the paper's figures).  Colour limits are symmetric about 0, the aspect is
    equal and the circle is outlined.  The unit goes on the colour bar only: give a
    ``title`` without it.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        2-D axes to draw on.
    points_xy : (N, 2) array_like
        Grid point positions (x, y) [mm].
    values : (N,) array_like
        Deviation at each point, e.g. ``Δz^d`` [mm].  NaN values (and points
        with non-finite coordinates) are dropped.
    title : str, optional
        Axes title (mathtext allowed, e.g. ``r"$\\Delta z^d$"``); the unit is on the colour bar.
    cmap : str or matplotlib.colors.Colormap, optional
        Diverging colour map; default ``"RdBu_r"``.
    vmax : float, optional
        Colour limits are ``(-vmax, vmax)`` [unit]; default the largest
        absolute finite value (``1e-3`` if all values are zero).
    colorbar : bool, optional
        Add a colour bar labelled ``[unit]`` next to ``ax``.
    unit : str, optional
        Unit of ``values`` for the colour bar label; default ``"mm"``.
    center : (2,) array_like, optional
        Centre of the workspace outline [mm]; default the centre of the
        points' bounding box.
    radius : float, optional
        Radius of the workspace outline [mm]; default the largest distance of
        a point from ``center``.
    max_edge : float, optional
        Mask triangles with an edge longer than this [mm], so holes left by
        dropped (NaN) points are not bridged.  Default: no masking.
    display : {"grid", "triangles"}, optional
        A smooth display grid masked to the circle (default) or the triangulation itself.
    resolution : int, optional
        Display pixels across the circle (``display="grid"``); default 241.
    shading : {"gouraud", "flat"}, optional
        With ``display="triangles"``: ``"gouraud"`` (default) interpolates linearly between points.

    Returns
    -------
    matplotlib.image.AxesImage or matplotlib.collections.Collection
        The mappable (for a shared colour bar, ``.norm``, ``.get_clim()``); for
        ``display="grid"`` its array is the display grid (NaN outside the circle).

    Raises
    ------
    ValueError
        On bad shapes, or fewer than 3 finite (or only collinear) points.
    """
    if display not in ("grid", "triangles"):
        raise ValueError(f"display must be 'grid' or 'triangles', got {display!r}")
    xy, v, _ = _clean(points_xy, values)
    lim = _symmetric_limit(v, vmax)
    lw = mpl.rcParams["axes.linewidth"]
    if display == "grid":
        xs, ys, grid = display_grid(xy, v, center=center, radius=radius, resolution=resolution,
                                    max_edge=max_edge)
        (cx, cy), r = _workspace_circle(xy, center, radius)
        half = 0.5 * (xs[1] - xs[0])
        mappable = ax.imshow(grid, origin="lower", extent=(xs[0] - half, xs[-1] + half, ys[0] - half, ys[-1] + half),
                             cmap=cmap, vmin=-lim, vmax=lim, interpolation="bilinear")
        # the pixels' staircase at the circle is hidden by clipping to the circle itself
        mappable.set_clip_path(Circle((cx, cy), r, transform=ax.transData))
    else:
        tri = _triangulate(xy, max_edge=max_edge)
        mappable = ax.tripcolor(tri, v, shading=shading, cmap=cmap, vmin=-lim, vmax=lim,
                                rasterized=False)
        (cx, cy), r = _workspace_circle(xy, center, radius)
    ax.add_patch(Circle((cx, cy), r, fill=False, edgecolor="0.25", linewidth=lw, zorder=3))
    pad = 0.04 * r
    ax.set_xlim(cx - r - pad, cx + r + pad)
    ax.set_ylim(cy - r - pad, cy + r + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    if title is not None:
        ax.set_title(title)
    if colorbar:
        cb = ax.figure.colorbar(mappable, ax=ax, shrink=1.0, pad=0.03, aspect=22)
        cb.set_label(f"[{unit}]")
        cb.outline.set_linewidth(lw)
        cb.ax.tick_params(width=lw)
    return mappable


def _check_3d(ax3d) -> None:
    if not hasattr(ax3d, "plot_trisurf"):
        raise TypeError("ax3d must be a 3-D axes, e.g. fig.add_subplot(projection='3d')")


def _style_3d(ax3d, *, title: str | None, zlabel: str | None) -> None:
    ax3d.set_xlabel("x [mm]", labelpad=-5)
    ax3d.set_ylabel("y [mm]", labelpad=-3)
    if zlabel is not None:
        ax3d.set_zlabel(zlabel, labelpad=0)
    ax3d.tick_params(axis="x", which="major", pad=-3)
    ax3d.tick_params(axis="y", which="major", pad=-2)
    ax3d.tick_params(axis="z", which="major", pad=1)
    ax3d.zaxis.set_major_locator(mpl.ticker.MaxNLocator(4))
    ax3d.xaxis.set_major_locator(mpl.ticker.MaxNLocator(3))
    ax3d.yaxis.set_major_locator(mpl.ticker.MaxNLocator(3))
    for axis in (ax3d.xaxis, ax3d.yaxis, ax3d.zaxis):
        axis.pane.set_facecolor((1, 1, 1, 0))
        axis.pane.set_edgecolor("0.6")
    ax3d.view_init(elev=28, azim=-55)
    ax3d.set_box_aspect((4, 4, 2.6), zoom=1.08)
    if title is not None:
        ax3d.set_title(title)


def plot_deviation_surface(ax3d, points_xy, values, *, fitted=None, title: str | None = None,
                           zlabel: str | None = r"$\Delta z^d$ [mm]", cmap: str = "RdBu_r",
                           vmax: float | None = None, max_edge: float | None = None,
                           fit_color: str = "0.55", fit_alpha: float = 0.45, center=None,
                           radius: float | None = None, display: str = "mesh"):
    """Deviation as a 3-D surface over the workspace circle, optionally with the fit in gray.

    By default (``display="mesh"``) the surface is drawn on a polar mesh that fills the
    workspace circle (:func:`display_mesh_polar`: Clough-Tocher through the samples, no
    triangle facets); ``display="triangles"`` draws the samples' triangulation, linear in
    each triangle.

    Parameters
    ----------
    ax3d : mpl_toolkits.mplot3d.axes3d.Axes3D
        3-D axes (``fig.add_subplot(projection="3d")``).
    points_xy : (N, 2) array_like
        Grid point positions (x, y) [mm].
    values : (N,) array_like
        Measured deviation at each point [mm]; NaN values are dropped.
    fitted : (N,) array_like, optional
        Fitted interpolation function at the same points, shifted as
        ``f_c(r) - r`` (i.e. the fitted deviation) [mm]; drawn as a gray,
        semi-transparent surface over the data as in the paper's Figure 6.
        NaN values are dropped.
    title : str, optional
        Axes title.
    zlabel : str, optional
        z-axis label; default ``r"$\\Delta z^d$ [mm]"``.  ``None`` for none.
    cmap : str or matplotlib.colors.Colormap, optional
        Colour map of the data surface, limits symmetric about 0.
    vmax : float, optional
        Colour limits ``(-vmax, vmax)`` [mm]; default the largest absolute value.
    max_edge : float, optional
        Mask triangles with an edge longer than this [mm].
    fit_color, fit_alpha : optional
        Colour and opacity of the fitted surface.
    center, radius : optional
        The workspace circle [mm], as in :func:`plot_deviation_map`.
    display : {"mesh", "triangles"}, optional
        A smooth polar mesh filling the circle (default) or the triangulation itself.

    Returns
    -------
    mpl_toolkits.mplot3d.art3d.Poly3DCollection
        The colour-mapped data surface (a mappable for a colour bar).

    Raises
    ------
    TypeError
        If ``ax3d`` is not a 3-D axes.
    ValueError
        On bad shapes, or fewer than 3 finite (or only collinear) points.
    """
    _check_3d(ax3d)
    xy, v, _ = _clean(points_xy, values)
    lim = _symmetric_limit(v, vmax)
    _triangulate(xy, what="values")  # a clear error for too few or collinear points, before the circle
    circle = _workspace_circle(xy, center, radius)
    surf, zd = _surface(ax3d, xy, v, display=display, circle=circle, max_edge=max_edge,
                        cmap=cmap, vmin=-lim, vmax=lim, shade=False)
    zs = [v, zd]
    if fitted is not None:
        fxy, fv, _ = _clean(points_xy, fitted, name="fitted")
        _, zf = _surface(ax3d, fxy, fv, display=display, circle=circle, max_edge=max_edge,
                         what="fitted values", color=fit_color, alpha=fit_alpha, shade=True)
        zs += [fv, zf]
    _set_zlim(ax3d, np.concatenate(zs))
    _style_3d(ax3d, title=title, zlabel=zlabel)
    return surf


def plot_fitted_surface(ax3d, points_xy, fitted, *, title: str | None = None,
                        zlabel: str | None = r"$\Delta z^d$ [mm]", zlim=None,
                        max_edge: float | None = None, color: str = "0.55", alpha: float = 1.0,
                        center=None, radius: float | None = None, display: str = "mesh"):
    """Fitted interpolation function alone, as a gray surface (Figure 6, gray panels).

    Drawn on a polar mesh filling the workspace circle (``display="mesh"``, default) or
    on the samples' triangulation (``display="triangles"``), see
    :func:`plot_deviation_surface`.

    Parameters
    ----------
    ax3d : mpl_toolkits.mplot3d.axes3d.Axes3D
        3-D axes.
    points_xy : (N, 2) array_like
        Grid point positions (x, y) [mm].
    fitted : (N,) array_like
        Fitted deviation ``f_c(r) - r`` at each point [mm]; NaN dropped.
    title, zlabel : str, optional
        Axes title and z label.
    zlim : (2,) floats, optional
        z limits [mm], e.g. those of the data panel beside it.
    max_edge : float, optional
        Mask triangles with an edge longer than this [mm].
    color, alpha : optional
        Mid gray of the surface, shaded darker (low) to lighter (high) by
        height, and its opacity.
    center, radius : optional
        The workspace circle [mm], as in :func:`plot_deviation_map`.
    display : {"mesh", "triangles"}, optional
        A smooth polar mesh filling the circle (default) or the triangulation itself.

    Returns
    -------
    mpl_toolkits.mplot3d.art3d.Poly3DCollection
        The surface.
    """
    _check_3d(ax3d)
    xy, v, _ = _clean(points_xy, fitted, name="fitted")
    # Lighting normals are computed in data units, where a deviation surface
    # (tenths of a mm over a 250 mm base) is almost flat; shade by height with
    # a gray ramp instead, so the shape reads as in the paper's gray plots.
    base = np.asarray(mpl.colors.to_rgb(color))
    ramp = mpl.colors.LinearSegmentedColormap.from_list(
        "pkmcal_gray", [np.clip(base * 0.6, 0, 1), np.clip(base + (1 - base) * 0.55, 0, 1)])
    _triangulate(xy, what="fitted values")  # a clear error for too few or collinear points, before the circle
    surf, zd = _surface(ax3d, xy, v, display=display, circle=_workspace_circle(xy, center, radius),
                        max_edge=max_edge, what="fitted values", cmap=ramp, alpha=alpha, shade=False)
    if zlim is None:
        _set_zlim(ax3d, np.concatenate([v, zd]))
    else:
        ax3d.set_zlim(*zlim)
    _style_3d(ax3d, title=title, zlabel=zlabel)
    return surf


def _surface(ax3d, xy: np.ndarray, v: np.ndarray, *, display: str, circle, max_edge: float | None,
             what: str = "values", **style: Any):
    """One surface, on the polar display mesh or the triangulation; returns it and its drawn z values."""
    if display not in ("mesh", "triangles"):
        raise ValueError(f"display must be 'mesh' or 'triangles', got {display!r}")
    if display == "triangles":
        tri = _triangulate(xy, max_edge=max_edge, what=what)
        return ax3d.plot_trisurf(tri, v, linewidth=0, antialiased=False, **style), v
    (cx, cy), r = circle
    x, y, z = display_mesh_polar(xy, v, center=(cx, cy), radius=r, max_edge=max_edge)
    surf = ax3d.plot_surface(x, y, z, rstride=1, cstride=1, linewidth=0, antialiased=False, **style)
    return surf, z[np.isfinite(z)]


def _set_zlim(ax3d, z: np.ndarray) -> None:
    lo, hi = float(np.min(z)), float(np.max(z))
    span = hi - lo
    pad = 0.05 * span if span > 0 else max(abs(hi), 1e-3) * 0.5
    ax3d.set_zlim(lo - pad, hi + pad)


def plot_histogram(ax, values_by_label: Mapping[str, Any], *, unit: str = "mm", bins: int = 40,
                   logx: bool = False, density: bool = False, colors=None):
    """Histograms of absolute deviations, one outline per label.

    For comparing calibration schemes (or directions) after calibration.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        Axes to draw on.
    values_by_label : mapping of str to (N,) array_like
        Deviations [unit] per label (legend entry); the absolute value is
        histogrammed, NaN dropped.  Arrays may differ in length.
    unit : str, optional
        Unit for the x label; default ``"mm"``.
    bins : int, optional
        Number of bins, shared by all labels.
    logx : bool, optional
        Logarithmic x axis with logarithmically spaced bins (zeros, which
        cannot be shown, are left out of the histogram).
    density : bool, optional
        Normalise each histogram to unit area instead of counts.
    colors : sequence of colours, optional
        One per label; default the property cycle.

    Returns
    -------
    numpy.ndarray
        The shared bin edges [unit], shape ``(bins + 1,)``.

    Raises
    ------
    ValueError
        If no label has a finite value (a positive one with ``logx``).
    """
    if not values_by_label:
        raise ValueError("values_by_label is empty")
    data = {}
    for label, vals in values_by_label.items():
        a = np.abs(np.asarray(vals, dtype=float).ravel())
        a = a[np.isfinite(a)]
        if logx:
            a = a[a > 0]
        data[str(label)] = a
    allv = np.concatenate(list(data.values()))
    if allv.size == 0:
        raise ValueError("no finite" + (" positive" if logx else "") + " deviations to histogram")
    lo, hi = float(allv.min()), float(allv.max())
    if logx:
        if hi <= lo:
            lo, hi = lo / 2, hi * 2
        edges = np.geomspace(lo, hi, int(bins) + 1)
        ax.set_xscale("log")
    else:
        if hi <= 0:
            hi = 1e-3
        edges = np.linspace(0.0, hi, int(bins) + 1)
    for i, (label, a) in enumerate(data.items()):
        kw = {} if colors is None else {"color": colors[i]}
        ax.hist(a, bins=edges, histtype="step", density=density, label=f"{label} (n={a.size})",
                linewidth=mpl.rcParams["lines.linewidth"], **kw)
    ax.set_xlabel(f"absolute deviation [{unit}]")
    ax.set_ylabel("density [1/" + unit + "]" if density else "count")
    ax.legend()
    return edges


# ----------------------------------------------------------------------------
# figures
# ----------------------------------------------------------------------------

def _ordered(values_by_direction: Mapping[str, Any], what: str) -> list[str]:
    keys = [str(k) for k in values_by_direction]
    bad = [k for k in keys if k not in DIRECTIONS]
    if bad:
        raise ValueError(f"{what} keys must be among {DIRECTIONS}, got {bad}")
    return [d for d in DIRECTIONS if d in keys]


def figure_deviation(points_xy, values_by_direction: Mapping[str, Any], *,
                     fitted_by_direction: Mapping[str, Any] | None = None, title: str | None = None,
                     kind: str = "map", calibrated: bool = False, unit: str = "mm",
                     radius: float | None = None, center=None, max_edge: float | None = None,
                     panel_size: tuple[float, float] | None = None, style: bool = True,
                     subscript: str = "", note: str | None = None, display: str | None = None) -> Figure:
    """One panel per direction of the measured deviations, optionally with fits.

    The top row holds one panel per direction given, in x, y, z order.  If
    fitted values are given, a second row holds per fitted direction the fit
    residual ``Δ^d - (f_c(r) - r)`` as a map (``kind="map"``) or the fitted
    function as a gray surface beside the data (``kind="surface"``, same z
    limits as the data panel above it).  Panel titles name the quantity; its
    unit is written once per panel, on the colour bar of a map and on the z
    axis of a surface.

    Parameters
    ----------
    points_xy : (N, 2) array_like, or mapping of {"x", "y", "z"} to (N_d, 2) array_like
        Grid point positions (x, y) [mm], shared by all directions, or one array per
        direction when the directions were measured on different grids.
    values_by_direction : mapping of {"x", "y", "z"} to (N,) array_like
        Deviations ``Δx^d``, ``Δy^d``, ``Δz^d`` [unit]; NaN values are dropped
        per direction.
    fitted_by_direction : mapping of {"x", "y", "z"} to (N,) array_like, optional
        Fitted deviations ``f_c(r) - r`` [unit]; keys must also be in
        ``values_by_direction``.
    title : str, optional
        Figure suptitle.
    kind : {"map", "surface"}, optional
        2-D colour maps (default) or 3-D surfaces.
    calibrated : bool, optional
        Title panels as after calibration, ``Δx̂^d`` (hatted), instead of ``Δx^d``.
    unit : str, optional
        Unit of the values; default ``"mm"``.
    radius, center : optional
        Workspace circle outline for maps [mm]; see :func:`plot_deviation_map`.
    max_edge : float, optional
        Mask triangles with an edge longer than this [mm].
    panel_size : (2,) floats, optional
        Width and height of one panel [in]; default (2.45, 2.25) for maps and
        (2.45, 2.05) for surfaces.
    style : bool, optional
        Build the figure inside :func:`publication_style` (default True).
    subscript : str, optional
        Subscript of the panel symbols, e.g. ``"v"`` for the engraving verification
        (``Δx_v^d``, Figures 8 and 9).
    note : str, optional
        A footnote under the panels (:func:`add_note`), e.g. the frame the deviations are in.
    display : {None, "triangles"}, optional
        ``None`` (default): the smooth display interpolant filling the workspace circle
        (``"grid"`` for maps, ``"mesh"`` for surfaces); ``"triangles"``: the samples'
        triangulation, linear in each triangle, as the paper draws it.

    Returns
    -------
    matplotlib.figure.Figure
        A pyplot-free figure.  Panel axes are labelled ``"panel:<d>"`` (data)
        and ``"panel:<d>:fit"`` (residual / fitted surface), see
        ``ax.get_label()``; maps also have one colour-bar axes each, surfaces a z label
        with the unit.

    Raises
    ------
    ValueError
        On an unknown ``kind`` or direction, a fitted direction without data,
        no directions, or a direction with fewer than 3 finite points.
    """
    if kind not in ("map", "surface"):
        raise ValueError(f"kind must be 'map' or 'surface', got {kind!r}")
    if display not in (None, "triangles"):
        raise ValueError(f"display must be None (smooth, filling the circle) or 'triangles', got {display!r}")
    how = {"display": display or ("grid" if kind == "map" else "mesh")}
    if not values_by_direction:
        raise ValueError("values_by_direction is empty; give at least one of 'x', 'y', 'z'")
    dirs = _ordered(values_by_direction, "values_by_direction")
    fitted = dict(fitted_by_direction or {})
    fdirs = _ordered(fitted, "fitted_by_direction")
    missing = [d for d in fdirs if d not in dirs]
    if missing:
        raise ValueError(f"fitted_by_direction has directions without measured values: {missing}")
    if isinstance(points_xy, Mapping):
        absent = [d for d in dirs if d not in points_xy]
        if absent:
            raise ValueError(f"points_xy is given per direction but has no points for {absent}")
        xy_of = {d: np.asarray(points_xy[d], dtype=float) for d in dirs}
    else:
        shared = np.asarray(points_xy, dtype=float)
        xy_of = {d: shared for d in dirs}
    vals = {d: values_by_direction[d] for d in dirs}
    ncols, nrows = len(dirs), 2 if fdirs else 1
    if panel_size is None:
        panel_size = (2.45, 2.25) if kind == "map" else (2.45, 2.05)
    height = panel_size[1] * nrows + (0.3 if title else 0.0)
    ctx = publication_style() if style else contextlib.nullcontext()
    with ctx:
        # "compressed" packs fixed-aspect map panels and sizes their colour bars
        fig = Figure(figsize=(panel_size[0] * ncols, height),
                     layout="compressed" if kind == "map" else "constrained")
        if kind == "surface":
            # constrained layout does not see a 3-D axes' x label, which then ran into the
            # title of the panel below it
            fig.get_layout_engine().set(hspace=0.12)
        sub = {"projection": "3d"} if kind == "surface" else {}
        for j, d in enumerate(dirs):
            xy = xy_of[d]
            ax = fig.add_subplot(nrows, ncols, j + 1, label=f"panel:{d}", **sub)
            ttl = _direction_title(d, calibrated=calibrated, subscript=subscript)
            if kind == "map":
                plot_deviation_map(ax, xy, vals[d], title=ttl, unit=unit, radius=radius,
                                   center=center, max_edge=max_edge, **how)
            else:
                # colour is height here, read on the z axis with its unit: no colour bar (its
                # label and the z label collided, and the unit would be written twice)
                plot_deviation_surface(ax, xy, vals[d], title=ttl, zlabel=f"[{unit}]",
                                       max_edge=max_edge, radius=radius, center=center, **how)
            if d not in fdirs:
                continue
            fax = fig.add_subplot(nrows, ncols, ncols + j + 1, label=f"panel:{d}:fit", **sub)
            if kind == "map":
                _clean(xy, vals[d])  # validate shapes before computing the residual
                f = np.asarray(fitted[d], dtype=float)
                if f.shape != (xy.shape[0],):
                    raise ValueError(f"fitted_by_direction[{d!r}] must have shape ({xy.shape[0]},), "
                                     f"got {f.shape}")
                resid = np.asarray(vals[d], dtype=float) - f
                sym = (rf"\hat {d}" if calibrated else d) + (f"_{{{subscript}}}" if subscript else "")
                plot_deviation_map(fax, xy, resid, unit=unit, radius=radius, center=center,
                                   max_edge=max_edge, title=rf"$\Delta {sym}^d$ $-$ fit", **how)
            else:
                plot_fitted_surface(fax, xy, fitted[d], zlabel=f"[{unit}]", zlim=ax.get_zlim(),
                                    max_edge=max_edge, radius=radius, center=center, **how,
                                    title=rf"fit $f_{{c,{d}}}(\mathbf{{r}})-{d}$")
        if title:
            fig.suptitle(title)
        if note:
            add_note(fig, note)
    return fig


def figure_6(points_xy, deviations: Mapping[str, Any], fitted: Mapping[str, Any], *,
             kind: str = "surface", **kwargs: Any) -> Figure:
    """The paper's Figure 6: measurement before calibration and fitted functions.

    Parameters
    ----------
    points_xy : (N, 2) array_like
        Grid point positions [mm].
    deviations : mapping of {"x", "y", "z"} to (N,) array_like
        Measured deviations before calibration ``Δ^d`` [mm].
    fitted : mapping of {"x", "y", "z"} to (N,) array_like
        Fitted deviations ``f_c(r) - r`` [mm] (drawn in gray for surfaces).
    kind : {"surface", "map"}, optional
        3-D surfaces as in the paper (default) or 2-D maps with residuals.
    **kwargs
        Passed to :func:`figure_deviation`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    kwargs.setdefault("title", "Measurement before calibration and fitted functions")
    return figure_deviation(points_xy, deviations, fitted_by_direction=fitted, kind=kind,
                            calibrated=False, **kwargs)


def figure_7(points_xy, deviations: Mapping[str, Any], *, kind: str = "surface",
             **kwargs: Any) -> Figure:
    """The paper's Figure 7: measurement after calibration, ``Δr̂^d``.

    Parameters
    ----------
    points_xy : (N, 2) array_like
        Grid point positions [mm].
    deviations : mapping of {"x", "y", "z"} to (N,) array_like
        Deviations after compensation [mm].
    kind : {"surface", "map"}, optional
        3-D surfaces as in the paper (default) or 2-D maps.
    **kwargs
        Passed to :func:`figure_deviation`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    kwargs.setdefault("title", "Measurement after calibration")
    return figure_deviation(points_xy, deviations, kind=kind, calibrated=True, **kwargs)


def figure_8(points_xy, deviations: Mapping[str, Any], **kwargs: Any) -> Figure:
    """The paper's Figure 8: engraving verification before calibration, ``Δx_v^d``, ``Δy_v^d``.

    Parameters
    ----------
    points_xy : (N, 2) array_like
        Nominal engraved grid points [mm] (machine frame).
    deviations : mapping of {"x", "y"} to (N,) array_like
        Deviation of each engraved point, nominal minus found after registration [mm]
        (:func:`pkmcal.workflow.engraving.engraving_error_maps`); NaN for points not found.
    **kwargs
        Passed to :func:`figure_deviation` (``kind="surface"`` for the paper's 3-D style).

    Returns
    -------
    matplotlib.figure.Figure
    """
    kwargs.setdefault("title", "Engraving verification before calibration")
    kwargs.setdefault("kind", "map")
    return figure_deviation(points_xy, deviations, calibrated=False, subscript="v", **kwargs)


def figure_9(points_xy, deviations: Mapping[str, Any], **kwargs: Any) -> Figure:
    """The paper's Figure 9: engraving verification after calibration, ``Δx̂_v^d``, ``Δŷ_v^d``.

    Parameters as :func:`figure_8`, for the sheet engraved with compensation.
    """
    kwargs.setdefault("title", "Engraving verification after calibration")
    kwargs.setdefault("kind", "map")
    return figure_deviation(points_xy, deviations, calibrated=True, subscript="v", **kwargs)


def figure_error_vs_height(table, *, directions=("x", "y", "z"), schemes=None, single_plane: str | None = "single-plane",
                           planes=None, unit_scale: float = 1000.0) -> Figure:
    """Mean and max absolute error against height, per scheme, before and after (volumetric calibration).

    One column of panels per direction, the mean in the top row and the max in the bottom row, one line
    per scheme; "before" (uncompensated) dashed grey, the oracle dotted, the single-plane calibration
    (the calibration plane's correction applied at every height) in its own colour beside the volumetric
    schemes. The measured planes' heights are marked with vertical lines.

    Parameters
    ----------
    table : pandas.DataFrame
        Tidy Table II rows with a ``height`` column [mm] (``setup, direction, stage, scheme, height,
        mean_abs, max_abs``), as :func:`pkmcal.studies.volumetric.verify_heights` returns.
    directions : sequence of {"x", "y", "z"}
        Panels, left to right (those absent from the table are skipped).
    schemes : sequence of str, optional
        The "after" schemes to draw, in legend order; default all in the table.
    single_plane : str or None
        The name of the single-plane scheme, drawn in black so it stands apart.
    planes : sequence of float, optional
        Heights of the measured planes [mm], marked with vertical lines.
    unit_scale : float
        Factor from mm to the plotted unit (1000: micrometres).

    Returns
    -------
    Figure

    Raises
    ------
    ValueError
        The table has no ``height`` column or no rows of the directions asked for.
    """
    need = {"direction", "stage", "scheme", "height", "mean_abs", "max_abs"}
    missing = need - set(table.columns)
    if missing:
        raise ValueError(f"figure_error_vs_height needs the columns {sorted(need)}; missing {sorted(missing)}")
    dirs = [d for d in directions if (table["direction"] == d).any()]
    if not dirs:
        raise ValueError(f"the table has no rows of the directions {list(directions)}")
    after = table[table["stage"] == "after"]
    names = list(schemes) if schemes is not None else list(dict.fromkeys(after["scheme"]))
    unit = "um" if unit_scale == 1000.0 else "mm" if unit_scale == 1.0 else f"mm x {unit_scale:g}"
    fig = Figure(figsize=(3.2 * len(dirs), 5.2), layout="constrained")
    axes = fig.subplots(2, len(dirs), squeeze=False, sharex=True)
    colors = mpl.rcParams["axes.prop_cycle"].by_key().get("color", ["C0", "C1", "C2", "C3", "C4"])
    for j, d in enumerate(dirs):
        for i, (col, what) in enumerate((("mean_abs", "mean"), ("max_abs", "max"))):
            ax = axes[i, j]
            ax.set_label(f"panel:{d}:{what}")
            before = table[(table["direction"] == d) & (table["stage"] == "before")].sort_values("height")
            if len(before):
                ax.plot(before["height"], unit_scale * before[col], ls="--", color="0.6", marker=".",
                        label="before")
            k = 0
            for name in names:
                r = after[(after["direction"] == d) & (after["scheme"] == name)].sort_values("height")
                if not len(r):
                    continue
                if name == "oracle":
                    style = dict(ls=":", color="0.3", marker="")
                elif name == single_plane:
                    style = dict(ls="-", color="k", marker="s", ms=3)
                else:
                    style = dict(ls="-", color=colors[k % len(colors)], marker="o", ms=3)
                    k += 1
                ax.plot(r["height"], unit_scale * r[col], label=name, **style)
            for h in planes or ():
                ax.axvline(float(h), color="0.85", lw=0.8, zorder=0)
            ax.set_yscale("log")
            if i == 0:
                ax.set_title(f"{d}")
            if i == 1:
                ax.set_xlabel("height above the calibration plane [mm]")
            if j == 0:
                ax.set_ylabel(f"{what} abs. error [{unit}]")
    axes[0, -1].legend(fontsize="small", loc="best")
    return fig


def figure_7_backlash(points_xy, without: Mapping[str, Any], with_take_up: Mapping[str, Any], *,
                      directions=("x", "y"), vmax: float | None = None, unit: str = "mm",
                      title: str = "Measurement after calibration, without and with the backlash take-up") -> Figure:
    """Figure 7's after-maps without and with each carriage's backlash take-up (:mod:`pkmcal.backlash`).

    One row per case, one column per direction, on one colour scale, so that the backlash scatter
    (the mid-backlash floor) and what remains with the take-up read side by side.

    Parameters
    ----------
    points_xy : (N, 2) array_like
        Grid point positions [mm].
    without, with_take_up : mapping of direction to (N,) array_like
        Deviations after compensation [mm], without and with the take-up.
    directions : sequence of {"x", "y", "z"}
        The columns.
    vmax : float, optional
        Colour limits (-vmax, vmax) [unit]; default the largest absolute value of both cases.
    unit, title : str

    Returns
    -------
    matplotlib.figure.Figure
    """
    dirs = list(directions)
    cases = (("without take-up", without), ("with take-up", with_take_up))
    if vmax is None:
        vals = np.concatenate([np.abs(np.asarray(c[d], dtype=float)).ravel() for _, c in cases for d in dirs])
        vals = vals[np.isfinite(vals)]
        vmax = float(vals.max()) if vals.size else 1.0
    fig = Figure(figsize=(3.3 * len(dirs), 6.2), layout="constrained")
    axes = fig.subplots(2, len(dirs), squeeze=False)
    for i, (label, case) in enumerate(cases):
        for j, d in enumerate(dirs):
            v = np.asarray(case[d], dtype=float)
            plot_deviation_map(axes[i, j], points_xy, v, vmax=vmax, unit=unit,
                               title=rf"$\Delta {d}^d$, {label} (mean {np.nanmean(np.abs(v)):.4f})")
    fig.suptitle(title)
    return fig
