"""Firmware bed meshes as fitting schemes: what RepRapFirmware and Klipper do with a z map.

A printer firmware corrects z with a *mesh*: a rectangular array of node
values z_ij [mm] that it adds to every commanded z, interpolated at the
commanded x-y. The two fitters here reproduce that interpolation, so a
firmware's own map (read with :mod:`pkmcal.export.firmware`) can be evaluated as a
compensation, and so the error of "what the firmware would make of our
measurements" can be compared with the other schemes on the same data. Both
follow the :class:`~pkmcal.fitting.Fitter` interface: they are fitted to Δz^d [mm]
at measured points in any layout (a circular grid is fine), and ``predict`` gives
the z [mm] the firmware adds at a commanded x-y.

Fitting from measurements (scattered points, e.g. a circular grid): every
mesh node takes the value of the nearest measured point closer than
``tolerance`` x the node spacing (half a spacing by default; a point exactly
halfway between two nodes belongs to neither); a node with no such point is
*unprobed*, as a firmware would leave it, and is then filled the
way that firmware fills it.

RepRapFirmware (:class:`RRFMeshFitter`, scheme ``"mesh_rrf"``), after RRF 3.x
``Movement/BedProbing/Grid.cpp``:

- nodes at ``min + i * spacing``, ``i = 0 .. int((max - min) / spacing)``;
  with a probing radius R (``M557 R``) only nodes with x^2 + y^2 < R^2 (about
  the origin) are probed;
- unprobed nodes are filled with the least-squares plane through all probed
  nodes (``HeightMap::ExtrapolateMissing``); interpolation is then always
  bilinear over the 4 nodes of the cell. (RRF 1.x/2.x instead interpolated
  over the available corners of a cell; that is not reproduced.)
- outside the mesh the position is clamped to ``[min, last - 0.01 mm]`` on each
  axis (``GetInterpolatedHeightError``): edge values are held. The 0.01 mm
  inset means the last row and column of nodes are read 0.01 mm inside them;
  ``edge_epsilon=0`` removes it.
- RRF computes in single precision; this is double precision (differences
  ~1e-7 mm).

Klipper (:class:`KlipperMeshFitter`, scheme ``"mesh_klipper"``), after the
documented behaviour of ``klippy/extras/bed_mesh.py`` (``ZMesh``), written
from its description, not copied:

- a probed x_count x y_count node array spanning [min_x, max_x] x
  [min_y, max_y];
- upsampled by ``mesh_pps`` points per segment (``(count - 1) * pps + count``
  points per axis), first along x in the probed rows, then along y in every
  column: ``"lagrange"`` is the polynomial through all nodes of the row or
  column, ``"bicubic"`` is a cardinal (Catmull-Rom-type) spline with tangent
  ``tension * (p[k+1] - p[k-1])`` and the end nodes doubled, ``"direct"``
  (or pps 0) uses the nodes as they are;
- the upsampled array is interpolated bilinearly, with the cell index and the
  cell fraction clamped, so outside the mesh the edge values are held;
- Klipper's configuration rules: lagrange takes at most 6 nodes per axis, bicubic
  needs at least 4 (with fewer on one axis and at most 6 on the other Klipper
  switches to lagrange), pps 0 on both axes means direct; at least 3 nodes per axis.
- Klipper's round beds probe only inside ``mesh_radius`` and fill the rest of
  each row with copies of the row's end values. Fitting from data does the
  same with the unprobed nodes: nodes beyond a row's probed span copy its end
  value, holes between probed nodes of a row are interpolated linearly along
  the row (Klipper never leaves such holes), and rows with no probed node copy
  the nearest row that has one.
- Klipper's fade (``fade_start``/``fade_end``) scales the correction down with
  height; these fitters give the full correction (z below ``fade_start``).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from pkmcal.fitting.base import (Fitter, NodeArrayFitter, check_range, check_scheme, json_float, require_field,
                                 residual_stats)
from pkmcal.fitting.lattice import infer_spacing

__all__ = ["RRFMeshFitter", "KlipperMeshFitter", "klipper_upsample_matrix", "klipper_algorithm", "bilinear_lookup"]

RRF_EDGE_EPSILON = 0.01
"""RRF clamps positions to ``last node - 0.01 mm`` on each axis [mm]."""

KLIPPER_ALGOS = ("lagrange", "bicubic", "direct")


# -- shared helpers -------------------------------------------------------------------------------


def _pair(value, name: str, *, positive: bool = True) -> tuple[float, float] | None:
    """A scalar or a pair of numbers as a float pair (or None)."""
    if value is None:
        return None
    arr = np.atleast_1d(np.asarray(value, dtype=float)) if not isinstance(value, str) else None
    if arr is None or arr.ndim != 1 or arr.size not in (1, 2) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a number or a pair of numbers [mm], got {value!r}")
    if arr.size == 1:
        arr = np.repeat(arr, 2)
    if positive and (arr <= 0).any():
        raise ValueError(f"{name} must be positive [mm], got {value!r}")
    return float(arr[0]), float(arr[1])


def _range(value, name: str) -> tuple[float, float] | None:
    """A mesh extent (min, max) [mm] as :func:`~pkmcal.fitting.base.check_range` checks it, or None."""
    return None if value is None else check_range(value, name)


def _check_tolerance(tolerance) -> float:
    if not (np.isfinite(tolerance) and 0 < tolerance <= 1):
        raise ValueError(f"tolerance must be in (0, 1] (a fraction of the node spacing), got {tolerance!r}")
    return float(tolerance)


def _check_radius(radius) -> float | None:
    if radius is None:
        return None
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive number [mm] or None (rectangular mesh), got {radius!r}")
    return float(radius)


def nodes_from_data(pts: np.ndarray, vals: np.ndarray, xs: np.ndarray, ys: np.ndarray,
                    reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Node values taken from the nearest measured point.

    Parameters
    ----------
    pts : (N, 2) ndarray
        Measured x-y positions [mm]; repeated positions are averaged first.
    vals : (N,) ndarray
        Measured values [mm].
    xs, ys : (nx,), (ny,) ndarray
        Node coordinates [mm].
    reach : float
        A node takes a point closer than this [mm] (strictly: a point exactly
        halfway between two nodes of a mesh twice as coarse as the data is
        not used for either).

    Returns
    -------
    values : (ny, nx) ndarray
        Node values [mm], NaN where no point is closer than ``reach``.
    probed : (ny, nx) ndarray of bool
    """
    uniq, inv = np.unique(pts, axis=0, return_inverse=True)
    inv = np.asarray(inv).ravel()
    mean = np.bincount(inv, weights=vals) / np.bincount(inv)
    gx, gy = np.meshgrid(xs, ys)
    d, idx = cKDTree(uniq).query(np.column_stack([gx.ravel(), gy.ravel()]))
    ok = d < reach * (1 - 1e-9)
    out = np.full(d.shape, np.nan)
    out[ok] = mean[idx[ok]]
    return out.reshape(gy.shape), ok.reshape(gy.shape)


def _node_count(lo: float, hi: float, step: float) -> int:
    """RRF's ``int((max - min) / spacing) + 1``, robust to the rounding of exact multiples."""
    return int(math.floor((hi - lo) / step + 1e-9)) + 1


def _as_values(values, shape_name: str, where: str) -> np.ndarray:
    try:
        z = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {shape_name} must be a rectangular array of numbers: {exc}") from None
    if z.ndim != 2:
        raise ValueError(f"{where}: {shape_name} must be a 2-D array (rows = y, columns = x), got shape {z.shape}")
    return z


def _residual_summary(fitter: Fitter, pts: np.ndarray, vals: np.ndarray) -> dict:
    return {**residual_stats(fitter.predict(pts) - vals), "n_points": int(pts.shape[0])}


def bilinear_lookup(table: np.ndarray, points: np.ndarray, start, step) -> np.ndarray:
    """Bilinear interpolation in a rectangular node table, the cell index and fraction clamped.

    This is Klipper's ``ZMesh.calc_z`` (and its arithmetic, in double
    precision): outside the table the edge values are held. RepRapFirmware's
    lookup is the same after clamping the position (:class:`RRFMeshFitter`).

    Parameters
    ----------
    table : (ny, nx) ndarray
        Node values [mm], at least 2 x 2; ``table[j, i]`` sits at
        ``(start[0] + i * step[0], start[1] + j * step[1])`` (rows = y).
    points : (M, 2) ndarray
        Finite x-y positions [mm].
    start : (float, float)
        Position of ``table[0, 0]`` (x, y) [mm].
    step : (float, float)
        Node spacing (x, y) [mm], positive.

    Returns
    -------
    (M,) ndarray
        Interpolated values [mm].

    Examples
    --------
    >>> table = np.array([[0.0, 1.0], [2.0, 3.0]])
    >>> bilinear_lookup(table, np.array([[5.0, 5.0], [-1.0, 20.0]]), (0.0, 0.0), (10.0, 10.0)).tolist()
    [1.5, 2.0]
    """
    ny, nx = table.shape
    cells = []
    for c, lo, dist, cnt in ((0, start[0], step[0], nx), (1, start[1], step[1], ny)):
        v = points[:, c]
        i = np.clip(np.floor((v - lo) / dist).astype(np.int64), 0, cnt - 2)
        t = np.clip((v - (lo + dist * i)) / dist, 0.0, 1.0)
        cells.append((i, t))
    (i, t), (j, u) = cells
    z0 = (1 - t) * table[j, i] + t * table[j, i + 1]
    z1 = (1 - t) * table[j + 1, i] + t * table[j + 1, i + 1]
    return (1 - u) * z0 + u * z1


def _nan_list(a: np.ndarray) -> list:
    return [[json_float(v) if np.isfinite(v) else None for v in row] for row in a]


# -- RepRapFirmware -------------------------------------------------------------------------------


def rrf_plane_fill(xs: np.ndarray, ys: np.ndarray, values: np.ndarray, has_value: np.ndarray) -> np.ndarray:
    """Fill the nodes without a value with the least-squares plane through the others.

    This is RepRapFirmware's ``HeightMap::ExtrapolateMissing``.

    Parameters
    ----------
    xs, ys : (nx,), (ny,) ndarray
        Node coordinates [mm].
    values : (ny, nx) ndarray
        Node values [mm]; entries where ``has_value`` is False are ignored.
    has_value : (ny, nx) ndarray of bool

    Returns
    -------
    (ny, nx) ndarray
        ``values`` with the other nodes set to the plane [mm].

    Raises
    ------
    ValueError
        If nodes need filling and the nodes with a value do not span a plane
        (fewer than 3, or all on one line).
    """
    out = np.array(values, dtype=float)
    if has_value.all():
        return out
    gx, gy = np.meshgrid(xs, ys)
    px, py, pz = gx[has_value], gy[has_value], out[has_value]
    if pz.size < 3:
        raise ValueError(f"the mesh has {pz.size} probed node(s); filling the unprobed nodes with RRF's "
                         "least-squares plane needs at least 3 not on one line")
    cx, cy, cz = px.mean(), py.mean(), pz.mean()
    rx, ry, rz = px - cx, py - cy, pz - cz
    sxx, sxy, syy = (rx * rx).sum(), (rx * ry).sum(), (ry * ry).sum()
    det = sxx * syy - sxy * sxy
    if not det > 1e-12 * max(sxx * syy, np.finfo(float).tiny):
        raise ValueError("the probed nodes of the mesh all lie on one line; RRF cannot fill the unprobed "
                         "nodes with a plane through them (probe at least 3 nodes not on one line)")
    sxz, syz = (rx * rz).sum(), (ry * rz).sum()
    bx = (sxz * syy - syz * sxy) / det
    by = (syz * sxx - sxz * sxy) / det
    miss = ~has_value
    out[miss] = cz + bx * (gx[miss] - cx) + by * (gy[miss] - cy)
    return out


class RRFMeshFitter(NodeArrayFitter):
    """RepRapFirmware's height map: bilinear on a rectangular mesh, unprobed nodes from a plane.

    See the module docstring for the firmware behaviour reproduced.

    Parameters
    ----------
    spacing : float, (float, float) or None
        Node spacing (x, y) [mm] (``M557 S``); None infers it from the data as
        the smallest positive coordinate difference (the measurement lattice).
    x_range, y_range : (float, float) or None
        Mesh extent (min, max) [mm] (``M557 X Y``); None takes the data's
        bounds. Nodes are at ``min + i * spacing`` up to ``max``.
    radius : float or None
        Probing radius about the origin [mm] (``M557 R``, round beds): nodes
        with x^2 + y^2 >= radius^2 are never probed. None: rectangular mesh.
    tolerance : float
        A node takes the nearest measured point closer than ``tolerance`` x the
        smaller spacing; 0.5 = half a spacing.
    edge_epsilon : float
        RRF's inset of the clamp at the last node [mm] (0.01 in the firmware).

    Attributes
    ----------
    nodes_ : (ny, nx) ndarray
        Node values the firmware interpolates [mm], unprobed ones filled;
        ``nodes_[j, i]`` sits at ``(node_x[i], node_y[j])`` (rows = y, as in
        ``heightmap.csv``).
    probed_ : (ny, nx) ndarray of bool
        Nodes that hold a value (False: filled from the plane).
    x_min_, y_min_ : float
        First node [mm].
    spacing_ : (float, float)
        Spacing used [mm].
    result_ : dict
        ``rms_residual``, ``max_residual`` [mm] at the data, ``n_points``,
        ``n_nodes``, ``n_probed_nodes``, ``spacing``.
    """

    name = "mesh_rrf"

    def __init__(self, spacing=None, *, x_range=None, y_range=None, radius=None, tolerance: float = 0.5,
                 edge_epsilon: float = RRF_EDGE_EPSILON):
        self.spacing = _pair(spacing, "spacing")
        self.x_range = _range(x_range, "x_range")
        self.y_range = _range(y_range, "y_range")
        self.radius = _check_radius(radius)
        self.tolerance = _check_tolerance(tolerance)
        if not (np.isfinite(edge_epsilon) and edge_epsilon >= 0):
            raise ValueError(f"edge_epsilon must be a number >= 0 [mm], got {edge_epsilon!r}")
        self.edge_epsilon = float(edge_epsilon)
        self.nodes_: np.ndarray | None = None
        self.probed_: np.ndarray | None = None
        self.values_: np.ndarray | None = None
        self.x_min_: float | None = None
        self.y_min_: float | None = None
        self.spacing_: tuple[float, float] | None = None
        self.result_: dict | None = None

    def _repr_args(self) -> str:
        return f"spacing={self.spacing}, radius={self.radius}"

    def _fitted_summary(self) -> str:
        return f"fitted, {self.nodes_.shape[1]}x{self.nodes_.shape[0]} nodes, {int(self.probed_.sum())} probed"

    def _node_coordinates(self, axis: int) -> np.ndarray:
        # nodes_[j, i]: rows are y, as in heightmap.csv.
        start = (self.x_min_, self.y_min_)[axis]
        return start + np.arange(self.nodes_.shape[1 - axis]) * self.spacing_[axis]

    def _fit_requirements(self) -> tuple[int, str]:
        return 3, "an RRF mesh"

    def _fit(self, pts: np.ndarray, vals: np.ndarray) -> None:
        """Take node values from the measured points and fill the rest like RRF.

        Raises a ValueError for a mesh with fewer than 2 nodes on an axis, or
        fewer than 3 probed nodes not on one line.
        """
        spacing = self.spacing
        if spacing is None:
            s = infer_spacing(pts)
            spacing = (s, s)
        xr = self.x_range or (float(pts[:, 0].min()), float(pts[:, 0].max()))
        yr = self.y_range or (float(pts[:, 1].min()), float(pts[:, 1].max()))
        nx, ny = _node_count(*xr, spacing[0]), _node_count(*yr, spacing[1])
        if nx < 2 or ny < 2:
            raise ValueError(f"an RRF mesh needs at least 2 nodes per axis; x range {xr} and y range {yr} [mm] "
                             f"with spacing {spacing} mm give {nx} x {ny}; pass a smaller spacing")
        xs = xr[0] + np.arange(nx) * spacing[0]
        ys = yr[0] + np.arange(ny) * spacing[1]
        z, probed = nodes_from_data(pts, vals, xs, ys, self.tolerance * min(spacing))
        if self.radius is not None:
            gx, gy = np.meshgrid(xs, ys)
            probed &= gx ** 2 + gy ** 2 < self.radius ** 2
            z[~probed] = np.nan
        self._set_nodes(xr[0], yr[0], spacing, z, probed)
        self.result_ = {**_residual_summary(self, pts, vals), "n_nodes": int(nx * ny),
                        "n_probed_nodes": int(probed.sum()), "spacing": list(spacing)}

    @classmethod
    def from_nodes(cls, x_min: float, y_min: float, spacing, values, has_value=None, *, radius=None,
                   edge_epsilon: float = RRF_EDGE_EPSILON) -> "RRFMeshFitter":
        """A fitted mesh from node values, as RRF loads a ``heightmap.csv``.

        Parameters
        ----------
        x_min, y_min : float
            First node [mm].
        spacing : float or (float, float)
            Node spacing (x, y) [mm].
        values : (ny, nx) array_like
            Node values [mm] (rows = y); NaN where the node was not probed.
        has_value : (ny, nx) array_like of bool, optional
            Which nodes hold a value; default: the finite entries of ``values``.
        radius : float, optional
            The map's probing radius (kept for information).
        edge_epsilon : float
            As in the constructor.
        """
        sp = _pair(spacing, "spacing")
        z = _as_values(values, "values", "RRF mesh")
        if min(z.shape) < 2:
            raise ValueError(f"RRF mesh: needs at least 2 nodes per axis, got {z.shape[1]} x {z.shape[0]}")
        hv = np.isfinite(z) if has_value is None else np.asarray(has_value, dtype=bool)
        if hv.shape != z.shape:
            raise ValueError(f"RRF mesh: has_value has shape {hv.shape} but values has {z.shape}")
        if not np.isfinite(z[hv]).all():
            raise ValueError("RRF mesh: a node marked as probed has a non-finite value")
        f = cls(spacing=sp, radius=radius, edge_epsilon=edge_epsilon)
        f._set_nodes(float(x_min), float(y_min), sp, np.where(hv, z, np.nan), hv)
        f.result_ = {"n_nodes": int(z.size), "n_probed_nodes": int(hv.sum()), "spacing": list(sp)}
        return f

    def _set_nodes(self, x_min, y_min, spacing, values, probed) -> None:
        xs = x_min + np.arange(values.shape[1]) * spacing[0]
        ys = y_min + np.arange(values.shape[0]) * spacing[1]
        self.nodes_ = rrf_plane_fill(xs, ys, values, probed)
        self.values_ = np.where(probed, values, np.nan)
        self.probed_ = probed.copy()
        self.x_min_, self.y_min_ = float(x_min), float(y_min)
        self.spacing_ = (float(spacing[0]), float(spacing[1]))

    def _evaluate(self, pts: np.ndarray) -> np.ndarray:
        """RRF's ``GetInterpolatedHeightError``: clamp to [first node, last node - edge_epsilon], then bilinear."""
        start = (self.x_min_, self.y_min_)
        clamped = np.empty_like(pts)
        for c, cnt in ((0, self.nodes_.shape[1]), (1, self.nodes_.shape[0])):
            last = start[c] + (cnt - 1) * self.spacing_[c]
            clamped[:, c] = np.clip(pts[:, c], start[c], last - self.edge_epsilon)
        return bilinear_lookup(self.nodes_, clamped, start, self.spacing_)

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "spacing": None if self.spacing is None else list(self.spacing),
             "x_range": None if self.x_range is None else list(self.x_range),
             "y_range": None if self.y_range is None else list(self.y_range),
             "radius": self.radius, "tolerance": self.tolerance, "edge_epsilon": self.edge_epsilon,
             "x_min": None, "y_min": None, "fitted_spacing": None, "values": None, "result": None}
        if self.is_fitted:
            d["x_min"], d["y_min"] = self.x_min_, self.y_min_
            d["fitted_spacing"] = list(self.spacing_)
            d["values"] = _nan_list(self.values_)
            d["result"] = dict(self.result_)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RRFMeshFitter":
        where = check_scheme(d, cls.name, "RRF mesh fitter")
        f = cls(spacing=d.get("spacing"), x_range=d.get("x_range"), y_range=d.get("y_range"),
                radius=d.get("radius"), tolerance=d.get("tolerance", 0.5),
                edge_epsilon=d.get("edge_epsilon", RRF_EDGE_EPSILON))
        if d.get("values") is None:
            return f
        for key in ("x_min", "y_min", "fitted_spacing"):
            require_field(d, key, where)
        vals = [[np.nan if v is None else v for v in row] for row in d["values"]]
        fitted = cls.from_nodes(d["x_min"], d["y_min"], d["fitted_spacing"], vals,
                                edge_epsilon=f.edge_epsilon)
        f._set_nodes(fitted.x_min_, fitted.y_min_, fitted.spacing_, fitted.values_, fitted.probed_)
        f.result_ = dict(d.get("result") or {})
        return f


# -- Klipper --------------------------------------------------------------------------------------


def klipper_algorithm(algo: str | None, x_count: int, y_count: int, mesh_pps) -> str:
    """The interpolation Klipper uses for a mesh, applying its configuration rules.

    Parameters
    ----------
    algo : {"lagrange", "bicubic", "direct"} or None
        Requested algorithm; None picks ``"lagrange"`` for meshes of at most 6
        nodes per axis and ``"bicubic"`` otherwise.
    x_count, y_count : int
        Nodes per axis.
    mesh_pps : (int, int)
        Points per segment along x and y.

    Returns
    -------
    str

    Raises
    ------
    ValueError
        For a combination Klipper refuses (lagrange with more than 6 nodes on
        an axis; bicubic with fewer than 4 on one axis and more than 6 on the other).
    """
    if algo is not None and algo not in KLIPPER_ALGOS:
        raise ValueError(f"unknown Klipper mesh algorithm {algo!r}; choose one of {', '.join(KLIPPER_ALGOS)}")
    lo, hi = min(x_count, y_count), max(x_count, y_count)
    if max(mesh_pps) == 0 or algo == "direct":
        return "direct"
    if algo is None:
        algo = "lagrange" if hi <= 6 else "bicubic"
    if algo == "lagrange" and hi > 6:
        raise ValueError(f"Klipper's lagrange interpolation takes at most 6 nodes per axis (it oscillates "
                         f"beyond), this mesh has {x_count} x {y_count}; use algo='bicubic'")
    if algo == "bicubic" and lo < 4:
        if hi > 6:
            raise ValueError(f"Klipper refuses bicubic interpolation with {lo} nodes on one axis and {hi} on the "
                             "other (fewer than 4 with more than 6); use at least 4 nodes per axis")
        algo = "lagrange"
    return algo


def klipper_upsample_matrix(n: int, pps: int, algo: str, tension: float) -> np.ndarray:
    """The linear map from n nodes along one axis to Klipper's upsampled points.

    Parameters
    ----------
    n : int
        Nodes along the axis (>= 3 for bicubic).
    pps : int
        Points inserted per segment.
    algo : {"lagrange", "bicubic", "direct"}
    tension : float
        Bicubic tangent factor: the tangent at node k is
        ``tension * (p[k+1] - p[k-1])`` (per segment).

    Returns
    -------
    U : ((n - 1) * (pps + 1) + 1, n) ndarray
        Upsampled values = ``U @ node_values``; the rows at multiples of
        ``pps + 1`` pick the nodes unchanged.
    """
    if algo == "direct":
        pps = 0
    mult = pps + 1
    m = (n - 1) * mult + 1
    U = np.zeros((m, n))
    nodes_idx = np.arange(n, dtype=float)
    last = m - 1 - mult
    for k in range(m):
        if k % mult == 0:
            U[k, k // mult] = 1.0
            continue
        if algo == "lagrange":
            u = k / mult
            for i in range(n):
                others = np.delete(nodes_idx, i)
                U[k, i] = np.prod((u - others) / (i - others))
            continue
        if k < mult:
            i0, i1, i2, i3, t = 0, 0, 1, 2, k / mult
        elif k > last:
            i0, i1, i2, i3, t = n - 3, n - 2, n - 1, n - 1, (k - last) / mult
        else:
            b = k // mult
            i0, i1, i2, i3, t = b - 1, b, b + 1, b + 2, (k - b * mult) / mult
        t2, t3 = t * t, t * t * t
        h00, h01 = 2 * t3 - 3 * t2 + 1, -2 * t3 + 3 * t2
        h10, h11 = t3 - 2 * t2 + t, t3 - t2
        U[k, i1] += h00
        U[k, i2] += h01
        U[k, i2] += h10 * tension
        U[k, i0] -= h10 * tension
        U[k, i3] += h11 * tension
        U[k, i1] -= h11 * tension
    return U


def klipper_pad(values: np.ndarray, probed: np.ndarray) -> np.ndarray:
    """Fill unprobed nodes the way Klipper fills a round bed's rows.

    Nodes before (after) a row's first (last) probed node copy that node;
    holes between probed nodes of a row are interpolated linearly along the
    row; a row without probed nodes copies the nearest row that has some (the
    mean of the two nearest if they are equally far).

    Parameters
    ----------
    values : (ny, nx) ndarray
        Node values [mm] (only read where ``probed``).
    probed : (ny, nx) ndarray of bool

    Returns
    -------
    (ny, nx) ndarray
        Every node finite [mm].

    Raises
    ------
    ValueError
        If no node is probed.
    """
    if not probed.any():
        raise ValueError("no mesh node has a measured point within the tolerance; check the mesh ranges "
                         "against the data, or pass a larger tolerance")
    out = np.array(values, dtype=float)
    cols = np.arange(out.shape[1])
    has_row = probed.any(axis=1)
    for j in np.flatnonzero(has_row):
        p = np.flatnonzero(probed[j])
        # np.interp holds the end values beyond the first and last probed node: Klipper's padding.
        out[j] = np.interp(cols, p, out[j, p])
    rows = np.flatnonzero(has_row)
    for j in np.flatnonzero(~has_row):
        d = np.abs(rows - j)
        near = rows[d == d.min()]
        out[j] = out[near].mean(axis=0)
    return out


class KlipperMeshFitter(NodeArrayFitter):
    """Klipper's bed mesh: nodes upsampled by ``mesh_pps``, bilinear lookup, edges held.

    See the module docstring for the firmware behaviour reproduced.

    Parameters
    ----------
    x_count, y_count : int or None
        Nodes per axis (``probe_count``); None derives them from the data's
        lattice spacing over the mesh ranges. ``y_count`` defaults to ``x_count``.
    x_range, y_range : (float, float) or None
        Mesh extent (min, max) [mm] (``mesh_min``/``mesh_max``); None takes the
        data's bounds.
    mesh_pps : int or (int, int)
        Points interpolated per segment along x and y (Klipper's default 2, 2).
    algo : {"lagrange", "bicubic", "direct"} or None
        Interpolation of the upsampling (None: Klipper's choice for the size,
        see :func:`klipper_algorithm`).
    tension : float
        Bicubic tension (Klipper's ``bicubic_tension``, default 0.2).
    radius : float or None
        Round bed (``mesh_radius``): nodes farther than this from the mesh
        centre are not probed but padded. None: every node may be probed.
    tolerance : float
        A node takes the nearest measured point closer than ``tolerance`` x the
        smaller node spacing.

    Attributes
    ----------
    nodes_ : (ny, nx) ndarray
        The node values Klipper stores (``points``), padded ones included [mm];
        rows = y.
    probed_ : (ny, nx) ndarray of bool
        Nodes that hold a measured value (False: padded).
    mesh_ : (my, mx) ndarray
        The upsampled mesh Klipper interpolates bilinearly [mm].
    x_min_, x_max_, y_min_, y_max_ : float
        Mesh extent [mm].
    algo_ : str
        Algorithm used after Klipper's rules.
    pps_ : (int, int)
    result_ : dict
    """

    name = "mesh_klipper"

    def __init__(self, x_count: int | None = None, y_count: int | None = None, *, x_range=None, y_range=None,
                 mesh_pps=(2, 2), algo: str | None = None, tension: float = 0.2, radius=None,
                 tolerance: float = 0.5):
        for nm, c in (("x_count", x_count), ("y_count", y_count)):
            if c is not None and (isinstance(c, bool) or int(c) != c or c < 3):
                raise ValueError(f"{nm} must be a whole number >= 3 (Klipper's minimum probe count) or None, "
                                 f"got {c!r}")
        self.x_count = None if x_count is None else int(x_count)
        self.y_count = None if y_count is None else int(y_count)
        pps = np.atleast_1d(np.asarray(mesh_pps))
        if (pps.ndim != 1 or pps.size not in (1, 2) or not np.all(np.mod(pps, 1) == 0) or (pps < 0).any()):
            raise ValueError(f"mesh_pps must be a whole number >= 0 or a pair of them, got {mesh_pps!r}")
        pps = np.repeat(pps, 2) if pps.size == 1 else pps
        self.mesh_pps = (int(pps[0]), int(pps[1]))
        if algo is not None and algo not in KLIPPER_ALGOS:
            raise ValueError(f"unknown Klipper mesh algorithm {algo!r}; choose one of {', '.join(KLIPPER_ALGOS)}")
        self.algo = algo
        if not np.isfinite(tension):
            raise ValueError(f"tension must be a finite number, got {tension!r}")
        self.tension = float(tension)
        self.x_range = _range(x_range, "x_range")
        self.y_range = _range(y_range, "y_range")
        self.radius = _check_radius(radius)
        self.tolerance = _check_tolerance(tolerance)
        if self.x_count is not None and self.y_count is not None:
            klipper_algorithm(algo, self.x_count, self.y_count, self.mesh_pps)
        self.nodes_: np.ndarray | None = None
        self.probed_: np.ndarray | None = None
        self.mesh_: np.ndarray | None = None
        self.x_min_ = self.x_max_ = self.y_min_ = self.y_max_ = None
        self.algo_: str | None = None
        self.pps_: tuple[int, int] | None = None
        self.result_: dict | None = None

    def _repr_args(self) -> str:
        return f"x_count={self.x_count}, y_count={self.y_count}, algo={self.algo}"

    def _fitted_summary(self) -> str:
        return f"fitted, {self.nodes_.shape[1]}x{self.nodes_.shape[0]} nodes, {self.algo_}, pps {self.pps_}"

    def _node_coordinates(self, axis: int) -> np.ndarray:
        # nodes_[j, i]: rows are y, as in Klipper's profile; _set_mesh sets nodes_ and mesh_ together.
        lo, hi = ((self.x_min_, self.x_max_), (self.y_min_, self.y_max_))[axis]
        return np.linspace(lo, hi, self.nodes_.shape[1 - axis])

    def _fit_requirements(self) -> tuple[int, str]:
        return 3, "a Klipper mesh"

    def _fit(self, pts: np.ndarray, vals: np.ndarray) -> None:
        """Take node values from the measured points, pad the rest, upsample.

        Raises a ValueError for fewer than 3 nodes per axis, a node array
        Klipper's rules refuse, or no node near the data.
        """
        xr = self.x_range or (float(pts[:, 0].min()), float(pts[:, 0].max()))
        yr = self.y_range or (float(pts[:, 1].min()), float(pts[:, 1].max()))
        nx, ny = self.x_count, self.y_count if self.y_count is not None else self.x_count
        if nx is None:
            s = infer_spacing(pts)
            nx = int(round((xr[1] - xr[0]) / s)) + 1
            ny = int(round((yr[1] - yr[0]) / s)) + 1 if self.y_count is None else self.y_count
            if nx < 3 or ny < 3:
                raise ValueError(f"the data span {xr} x {yr} mm at spacing {s:.6g} mm gives {nx} x {ny} nodes; "
                                 "Klipper needs at least 3 per axis: pass x_count and y_count")
        algo = klipper_algorithm(self.algo, nx, ny, self.mesh_pps)
        xs, ys = np.linspace(*xr, nx), np.linspace(*yr, ny)
        spacing = min((xr[1] - xr[0]) / (nx - 1), (yr[1] - yr[0]) / (ny - 1))
        z, probed = nodes_from_data(pts, vals, xs, ys, self.tolerance * spacing)
        if self.radius is not None:
            gx, gy = np.meshgrid(xs - 0.5 * (xr[0] + xr[1]), ys - 0.5 * (yr[0] + yr[1]))
            probed &= np.hypot(gx, gy) <= self.radius * (1 + 1e-9)
        nodes = klipper_pad(z, probed)
        self._set_mesh(xr, yr, nodes, probed, algo, self.mesh_pps, self.tension)
        self.result_ = {**_residual_summary(self, pts, vals), "n_nodes": int(nx * ny),
                        "n_probed_nodes": int(probed.sum()), "algo": algo}

    @classmethod
    def from_nodes(cls, x_range, y_range, nodes, *, mesh_pps=(2, 2), algo: str = "lagrange", tension: float = 0.2,
                   probed=None) -> "KlipperMeshFitter":
        """A fitted mesh from a stored profile, as Klipper's ``BED_MESH_PROFILE LOAD`` builds it.

        No configuration rule is applied (Klipper does not re-check a stored
        profile); only the structure is checked.

        Parameters
        ----------
        x_range, y_range : (float, float)
            ``(min_x, max_x)``, ``(min_y, max_y)`` [mm].
        nodes : (y_count, x_count) array_like
            The profile's ``points`` [mm], rows = y, padded nodes included.
        mesh_pps : (int, int)
        algo : {"lagrange", "bicubic", "direct"}
        tension : float
        probed : (y_count, x_count) array_like of bool, optional
            Which nodes are measurements (information only; default all).
        """
        z = _as_values(nodes, "nodes", "Klipper mesh")
        if min(z.shape) < 2 or (algo == "bicubic" and min(z.shape) < 3):
            raise ValueError(f"Klipper mesh: {z.shape[1]} x {z.shape[0]} nodes is too few for {algo!r}")
        if not np.isfinite(z).all():
            raise ValueError("Klipper mesh: node values must all be finite")
        f = cls(mesh_pps=mesh_pps, algo=algo, tension=tension, x_range=x_range, y_range=y_range)
        pr = np.ones(z.shape, bool) if probed is None else np.asarray(probed, dtype=bool)
        if pr.shape != z.shape:
            raise ValueError(f"Klipper mesh: probed has shape {pr.shape} but nodes has {z.shape}")
        f._set_mesh(f.x_range, f.y_range, z, pr, "direct" if max(f.mesh_pps) == 0 else algo, f.mesh_pps,
                    f.tension)
        f.result_ = {"n_nodes": int(z.size), "n_probed_nodes": int(pr.sum()), "algo": f.algo_}
        return f

    def _set_mesh(self, xr, yr, nodes, probed, algo, pps, tension) -> None:
        ny, nx = nodes.shape
        ux = klipper_upsample_matrix(nx, pps[0], algo, tension)
        uy = klipper_upsample_matrix(ny, pps[1], algo, tension)
        self.mesh_ = uy @ nodes @ ux.T
        self.nodes_ = np.array(nodes, dtype=float)
        self.probed_ = np.array(probed, dtype=bool)
        self.x_min_, self.x_max_ = float(xr[0]), float(xr[1])
        self.y_min_, self.y_max_ = float(yr[0]), float(yr[1])
        self.algo_ = algo
        self.pps_ = (0, 0) if algo == "direct" else (int(pps[0]), int(pps[1]))

    def _evaluate(self, pts: np.ndarray) -> np.ndarray:
        """Klipper's ``calc_z``: bilinear in the upsampled mesh, index and fraction clamped."""
        my, mx = self.mesh_.shape
        step = ((self.x_max_ - self.x_min_) / (mx - 1), (self.y_max_ - self.y_min_) / (my - 1))
        return bilinear_lookup(self.mesh_, pts, (self.x_min_, self.y_min_), step)

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "x_count": self.x_count, "y_count": self.y_count,
             "x_range": None if self.x_range is None else list(self.x_range),
             "y_range": None if self.y_range is None else list(self.y_range),
             "mesh_pps": list(self.mesh_pps), "algo": self.algo, "tension": self.tension, "radius": self.radius,
             "tolerance": self.tolerance, "fitted": None, "result": None}
        if self.is_fitted:
            d["fitted"] = {"min_x": self.x_min_, "max_x": self.x_max_, "min_y": self.y_min_,
                           "max_y": self.y_max_, "algo": self.algo_, "mesh_pps": list(self.pps_),
                           "nodes": self.nodes_.tolist(), "probed": self.probed_.tolist()}
            d["result"] = dict(self.result_)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "KlipperMeshFitter":
        where = check_scheme(d, cls.name, "Klipper mesh fitter")
        f = cls(x_count=d.get("x_count"), y_count=d.get("y_count"), x_range=d.get("x_range"),
                y_range=d.get("y_range"), mesh_pps=d.get("mesh_pps", (2, 2)), algo=d.get("algo"),
                tension=d.get("tension", 0.2), radius=d.get("radius"), tolerance=d.get("tolerance", 0.5))
        fit = d.get("fitted")
        if fit is None:
            return f
        for key in ("min_x", "max_x", "min_y", "max_y", "algo", "mesh_pps", "nodes"):
            require_field(fit, key, f"{where} field 'fitted'")
        built = cls.from_nodes((fit["min_x"], fit["max_x"]), (fit["min_y"], fit["max_y"]), fit["nodes"],
                               mesh_pps=fit["mesh_pps"], algo=fit["algo"], tension=f.tension,
                               probed=fit.get("probed"))
        f._set_mesh((built.x_min_, built.x_max_), (built.y_min_, built.y_max_), built.nodes_, built.probed_,
                    built.algo_, built.pps_, f.tension)
        f.result_ = dict(d.get("result") or {})
        return f
