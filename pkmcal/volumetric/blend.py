"""Per-plane fits blended in z: the volumetric compensation of kind ``"blend"``.

Each plane k at height h_k is fitted as the single-plane compensation of eq. 11 is: the x and y
deviations as functions of the physical target x-y, the z deviation as a function of the commanded
(compensated) x-y, each with a 2-D scheme of :mod:`pkmcal.fitting`. Between the planes the deviations
are blended in the target's height z with weights w_k(z) that sum to one and interpolate the planes
(w_k(h_j) = δ_kj), so at a plane's own height the blend is that plane's compensation:

.. math::

    x_c = x + \\sum_k w_k(z)\\, \\Delta x_k(x, y), \\quad
    y_c = y + \\sum_k w_k(z)\\, \\Delta y_k(x, y), \\quad
    z_c = z + \\sum_k w_k(z)\\, \\Delta z_k(x_c, y_c).

``blend="linear"``: w_k are the hat functions of the heights (straight lines between neighbouring
planes); ``"cubic"``: the cardinal functions of the natural cubic spline through the planes (N >= 3).
Beyond the lowest and the highest plane (only with ``extrapolate=True``) the end segment is continued
as a straight line: the line of the end pair for ``"linear"``, the spline's end tangent for ``"cubic"``.

:class:`PlaneBlend` is the blending itself (it also carries the residual of the model-plus-residual
scheme, :mod:`pkmcal.volumetric.hybrid`); :func:`fit_plane_xy` fits quantities measured on an x-y
scan as functions of the physical target, as :func:`pkmcal.workflow.calibration.fit_xy` does.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
from scipy.interpolate import CubicSpline

from pkmcal.common.inversion import fixed_point_inverse
from pkmcal.compensation import Compensation, CompensationFileError, Region
from pkmcal.errormap import ErrorMap
from pkmcal.fitting import Fitter, fitter_from_dict, make_fitter
from pkmcal.fitting import registry
from pkmcal.fitting.grid import predict_pairs, predict_stacked
from pkmcal.fitting.lattice import infer_spacing
from pkmcal.volumetric.base import PlaneMaps, Volume, VolumetricCompensation, check_planes, register_volumetric
from pkmcal.workspace import CircularGrid

__all__ = ["BLENDS", "DEFAULT_SCHEME", "blend_weights", "PlaneBlend", "check_modeless_scheme", "fit_plane_xy",
           "fit_plane", "plane_lattice", "plane_region", "volume_of", "BlendCompensation", "fit_blend"]

BLENDS = ("linear", "cubic")
"""The blends in z: ``"linear"`` (N >= 2 planes) and ``"cubic"`` (natural cubic spline, N >= 3)."""

DEFAULT_SCHEME = "bicubic"
"""The 2-D scheme of each plane by default (the best of the registry on 10 mm maps, docs/volumetric.md)."""

_XY_INVERSE_TOL = 1e-9      # [mm] last step of the lattice schemes' inversion in x-y
_DIRECTIONS = ("x", "y", "z")
_CHUNK = 250_000            # targets evaluated at once


def blend_weights(heights, z, blend: str = "linear") -> np.ndarray:
    """The weights w_k(z) of the planes at heights ``z``.

    Parameters
    ----------
    heights : (N,) array_like
        The planes' heights [mm], strictly increasing, N >= 2 (N >= 3 for ``"cubic"``).
    z : (M,) array_like
        Heights to blend at [mm].
    blend : {"linear", "cubic"}
        Hat functions of the heights, or the cardinal functions of the natural cubic spline
        through them. Outside the heights both continue the end segment as a straight line.

    Returns
    -------
    w : (M, N) ndarray
        Rows sum to 1; ``w[m, k] = 1`` where ``z[m]`` is plane k's height.

    Examples
    --------
    >>> blend_weights([0.0, 100.0, 200.0], [50.0, 200.0, 220.0])
    array([[ 0.5,  0.5,  0. ],
           [ 0. ,  0. ,  1. ],
           [ 0. , -0.2,  1.2]])
    """
    h = np.asarray(heights, dtype=float)
    zz = np.asarray(z, dtype=float).ravel()
    n = len(h)
    if h.ndim != 1 or n < 2 or not np.isfinite(h).all() or not (np.diff(h) > 0).all():
        raise ValueError(f"heights must be two or more finite, strictly increasing heights [mm], got {h.tolist()}")
    if blend not in BLENDS:
        raise ValueError(f"unknown blend {blend!r}; use one of {', '.join(BLENDS)}")
    w = np.zeros((len(zz), n))
    if blend == "linear":
        k, t = _segments(h, zz)
        rows = np.arange(len(zz))
        w[rows, k] = 1.0 - t
        w[rows, k + 1] = t
        return w
    if n < 3:
        raise ValueError(f"blend 'cubic' needs planes at three or more heights, got {n} "
                         f"({', '.join(f'{v:g}' for v in h)} mm); use blend='linear'")
    spline = CubicSpline(h, np.eye(n), bc_type="natural")
    inside = (zz >= h[0]) & (zz <= h[-1])
    w[inside] = spline(zz[inside])
    for end, mask in ((h[0], zz < h[0]), (h[-1], zz > h[-1])):
        if mask.any():
            w[mask] = spline(end) + (zz[mask] - end)[:, None] * spline(end, 1)
    return w


def _segments(h: np.ndarray, zz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The linear blend's lower plane k (the end pair's beyond the heights) and upper weight t at heights zz."""
    k = np.clip(np.searchsorted(h, zz, side="right") - 1, 0, len(h) - 2)
    return k, (zz - h[k]) / (h[k + 1] - h[k])


class PlaneBlend:
    """2-D fitters on N planes blended in z.

    Parameters
    ----------
    heights : (N,) sequence of float
        The planes' heights [mm], strictly increasing.
    fitters : sequence of N dicts
        Per plane, ``{"x": Fitter or None, "y": ..., "z": ...}``: the x and y fitters are functions of
        the physical target x-y, the z fitter of the commanded x-y (eq. 11). A direction must have a
        fitter on every plane or on none.
    blend : {"linear", "cubic"}
        See :func:`blend_weights`.
    """

    def __init__(self, heights: Sequence[float], fitters: Sequence[dict], blend: str = "linear"):
        self.heights = np.asarray(heights, dtype=float)
        self.fitters = [{d: f.get(d) for d in _DIRECTIONS} for f in fitters]
        if len(self.fitters) != len(self.heights):
            raise ValueError(f"{len(self.heights)} heights but fitters for {len(self.fitters)} planes")
        blend_weights(self.heights, [], blend)   # checks heights and blend
        self.blend = blend
        for d in _DIRECTIONS:
            have = [f[d] is not None for f in self.fitters]
            if any(have) and not all(have):
                missing = [f"{h:g}" for h, ok in zip(self.heights, have) if not ok]
                raise ValueError(f"direction {d} has a fitter on some planes but not on those at z = "
                                 f"{', '.join(missing)} mm; give it on every plane or on none")
            for h, f in zip(self.heights, self.fitters):
                if f[d] is not None and not (isinstance(f[d], Fitter) and f[d].is_fitted):
                    raise ValueError(f"the {d} fitter of the plane at z = {h:g} mm must be a fitted "
                                     f"pkmcal.fitting.Fitter, got {f[d]!r}")
        self.directions = tuple(d for d in _DIRECTIONS if self.fitters[0][d] is not None)

    def weights(self, z) -> np.ndarray:
        """(M, N) blend weights at heights ``z`` (M,) [mm] (:func:`blend_weights`)."""
        return blend_weights(self.heights, z, self.blend)

    def values(self, directions: str, xy: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(M, len(directions)) blended deviations [mm] at (M, 2) x-y [mm] with (M, N) weights ``w``.

        Directions without fitters give 0. The planes' fitters are evaluated together where they
        share a node array (:func:`pkmcal.fitting.grid.predict_stacked`).
        """
        out = np.zeros((len(xy), len(directions)))
        have = [d for d in directions if d in self.directions]
        if not have:
            return out
        stack = [f[d] for d in have for f in self.fitters]
        v = predict_stacked(stack, xy).reshape(len(xy), len(have), len(self.fitters))
        blended = np.einsum("mdk,mk->md", v, w)
        for i, d in enumerate(have):
            out[:, directions.index(d)] = blended[:, i]
        return out

    def compensate(self, targets: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
        """(M, 3) commands of eq. 11 blended in z, for (M, 3) targets [mm].

        ``base``: (M, 3) commands to add the blend to (default the targets); the z deviation is
        looked up at the x-y of the final commands.
        """
        t = np.asarray(targets, dtype=float)
        c = t.copy() if base is None else np.array(base, dtype=float)
        if self.blend == "linear":
            # Two planes weigh at each height: only those two are evaluated (predict_pairs).
            k, u = _segments(self.heights, t[:, 2])
            xy = [d for d in "xy" if d in self.directions]
            if xy:
                v = predict_pairs([[f[d] for d in xy] for f in self.fitters], t[:, :2], k, u)
                for i, d in enumerate(xy):
                    c[:, "xy".index(d)] += v[:, i]
            if "z" in self.directions:
                c[:, 2] += predict_pairs([[f["z"]] for f in self.fitters], c[:, :2], k, u)[:, 0]
            return c
        # In chunks: the planes' values of a chunk are held at once (M x directions x planes).
        for a in range(0, len(t), _CHUNK):
            sl = slice(a, a + _CHUNK)
            w = self.weights(t[sl, 2])
            c[sl, :2] += self.values("xy", t[sl, :2], w)
            c[sl, 2] += self.values("z", c[sl, :2], w)[:, 0]
        return c

    def plane_compensation(self, k: int, region: Region, meta: dict | None = None) -> Compensation:
        """The single-plane compensation (eq. 11) of plane ``k``, from its own fitters."""
        f = self.fitters[k]
        return Compensation(x=f["x"], y=f["y"], z=f["z"], region=region,
                            meta={**dict(meta or {}), "height": float(self.heights[k])})

    def to_dict(self) -> dict:
        return {"blend": self.blend, "heights": self.heights.tolist(),
                "fitters": [{d: (None if f[d] is None else f[d].to_dict()) for d in _DIRECTIONS}
                            for f in self.fitters]}

    @classmethod
    def from_dict(cls, d, source: str, where: str = "state") -> "PlaneBlend":
        """Rebuild from :meth:`to_dict`; raise :class:`CompensationFileError` naming ``source`` and the field."""
        def err(msg, fld):
            return CompensationFileError(source, msg, f"{where}.{fld}" if fld else where)

        if not isinstance(d, dict):
            raise err(f"must be an object, got {type(d).__name__}", "")
        for key in ("blend", "heights", "fitters"):
            if key not in d:
                raise err(f"missing field {key!r}", key)
        heights = d["heights"]
        if not isinstance(heights, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                    for v in heights):
            raise err("must be a list of heights [mm]", "heights")
        fd = d["fitters"]
        if not isinstance(fd, list) or len(fd) != len(heights):
            raise err(f"must be a list of one object per plane ({len(heights)} heights)", "fitters")
        fitters = []
        for k, per in enumerate(fd):
            if not isinstance(per, dict):
                raise err(f"must be an object with keys 'x', 'y', 'z', got {type(per).__name__}", f"fitters[{k}]")
            unknown = sorted(set(per) - set(_DIRECTIONS))
            if unknown:
                raise err(f"unknown direction(s) {unknown}; expected 'x', 'y', 'z'", f"fitters[{k}]")
            one = {}
            for dd in _DIRECTIONS:
                if per.get(dd) is None:
                    one[dd] = None
                    continue
                try:
                    one[dd] = fitter_from_dict(per[dd])
                except (TypeError, ValueError, KeyError) as exc:
                    raise err(str(exc), f"fitters[{k}].{dd}") from None
                if not one[dd].is_fitted:
                    raise err("fitter has no fitted state", f"fitters[{k}].{dd}")
            fitters.append(one)
        try:
            return cls(heights, fitters, d["blend"])
        except ValueError as exc:
            raise err(str(exc), "") from None


# ------------------------------------------------------------------ fitting one plane

def _lattice_kwargs(scheme: str, emap: ErrorMap, options: dict) -> dict:
    """The scheme's keywords for a map: its grid's lattice (lattice schemes), then the caller's options."""
    grid = (emap.meta or {}).get("grid")
    lattice = None
    if isinstance(grid, dict):
        try:
            g = CircularGrid.from_dict(grid)
            lattice = (g.spacing, g.center)
        except (TypeError, ValueError, KeyError):
            lattice = None
    return {**registry.scheme_kwargs(scheme, lattice=lattice), **options}


def check_modeless_scheme(scheme: str) -> None:
    """Raise a ValueError unless ``scheme`` is a known 2-D scheme that does not model the geometry
    (the per-plane schemes; the geometry from all planes is :mod:`pkmcal.volumetric.hybrid`'s)."""
    if registry.scheme(scheme, "plane scheme").kind == "model":
        raise ValueError(f"scheme {scheme!r} models the delta's geometry from one plane; a volumetric fit of "
                         "the geometry from all planes is kind 'hybrid3d' (pkmcal.volumetric.hybrid.fit_hybrid3d); "
                         "give a modeless scheme here, e.g. 'bicubic', 'cubic', 'rbf'")


def fit_plane_xy(commanded_xy, physical_xy, values, scheme: str = DEFAULT_SCHEME, *, kwargs: dict | None = None,
                 iterations: int = 30) -> list[Fitter]:
    """Fit quantities measured on an x-y scan as functions of the physical target x-y.

    Scattered schemes are fitted at the physical positions directly. Lattice schemes need their
    data on the commanded lattice, which the physical positions are not: the forward error
    e(c) = r^p - c is interpolated on the lattice, inverted at every lattice node t by the fixed-point
    iteration c <- c + (t - (c + e(c))) (:func:`pkmcal.common.inversion.fixed_point_inverse`), and each
    quantity, interpolated on the commanded lattice, is taken at the command c(t) that reaches the
    node. For the deviation itself (values r^d - r^p) this is :func:`pkmcal.workflow.calibration.fit_xy`.

    Parameters
    ----------
    commanded_xy, physical_xy : (N, 2) array_like
        Commanded x-y of the scan and where the tool went [mm], finite.
    values : (N, K) array_like
        K quantities at the scan's points [mm] (e.g. the x and y deviations, or a residual).
    scheme : str
        A modeless 2-D scheme (:func:`pkmcal.fitting.make_fitter`).
    kwargs : dict, optional
        The scheme's keywords (e.g. ``spacing`` and ``origin`` of a lattice scheme).
    iterations : int
        Most steps of the lattice schemes' inversion (it stops at a step below 1e-9 mm).

    Returns
    -------
    list of K Fitter
        Functions of the physical target x-y [mm].
    """
    cmd = np.asarray(commanded_xy, dtype=float)
    phys = np.asarray(physical_xy, dtype=float)
    vals = np.asarray(values, dtype=float)
    if vals.ndim == 1:
        vals = vals[:, None]
    if cmd.shape != phys.shape or cmd.ndim != 2 or cmd.shape[1] != 2 or vals.shape[0] != len(cmd):
        raise ValueError(f"commanded_xy {cmd.shape}, physical_xy {phys.shape} and values {vals.shape} must be "
                         "(N, 2), (N, 2) and (N, K) with the same N")
    kw = dict(kwargs or {})
    check_modeless_scheme(scheme)
    if registry.scheme(scheme).kind != "lattice":
        return [make_fitter(scheme, **kw).fit(phys, vals[:, j]) for j in range(vals.shape[1])]
    err = phys - cmd
    ex = make_fitter(scheme, **kw).fit(cmd, err[:, 0])
    ey = make_fitter(scheme, **kw).fit(cmd, err[:, 1])
    reach = fixed_point_inverse(lambda c: c + predict_stacked([ex, ey], c), cmd, tol=_XY_INVERSE_TOL,
                                max_iter=iterations).x
    out = []
    for j in range(vals.shape[1]):
        on_commands = make_fitter(scheme, **kw).fit(cmd, vals[:, j])
        out.append(make_fitter(scheme, **kw).fit(cmd, on_commands.predict(reach)))
    return out


def _xy_scan(plane: PlaneMaps) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Usable rows, commanded and physical x-y, and the maps of a plane's x-y scan."""
    maps = {d: m for d, m in plane.maps.items() if d in "xy"}
    ok = None
    for d, m in maps.items():
        if m.physical is None:
            raise ValueError(f"plane at z = {plane.height:g} mm: its {d} map carries no physical positions "
                             "(ErrorMap.physical); x-y maps come from an x-y scan (xy_error_maps)")
        good = m.usable & np.isfinite(m.physical[:, :2]).all(axis=1)
        ok = good if ok is None else ok & good
    ref = next(iter(maps.values()))
    for d, m in maps.items():
        if m.points.shape != ref.points.shape or not np.allclose(m.points, ref.points):
            raise ValueError(f"plane at z = {plane.height:g} mm: its x and y maps are on different points; "
                             "they must come from one x-y scan")
    if not ok.any():
        raise ValueError(f"plane at z = {plane.height:g} mm: its x-y maps have no usable point to fit")
    return ok, ref.points[ok, :2], ref.physical[ok, :2], maps


def fit_plane(plane: PlaneMaps, scheme: str = DEFAULT_SCHEME, *, options: dict | None = None,
              iterations: int = 30, xy_known: Callable[[np.ndarray, float], np.ndarray] | None = None,
              z_known: Callable[[np.ndarray, float], np.ndarray] | None = None) -> dict[str, Fitter | None]:
    """The single-plane compensation's fitters (eq. 11) of one plane, or of what a known part leaves.

    Parameters
    ----------
    plane : PlaneMaps
    scheme : str
        A modeless 2-D scheme (:func:`pkmcal.fitting.make_fitter`).
    options : dict, optional
        The scheme's keywords; lattice schemes get the maps' grid spacing and centre by default.
    iterations : int
        As for :func:`fit_plane_xy`.
    xy_known : callable, optional
        ``xy_known(physical_xy, height)``: (K, 2) x and y deviations [mm] already explained at the
        scan's (K, 2) physical x-y [mm] (e.g. by a kinematic model); the fit is of the maps minus it.
    z_known : callable, optional
        ``z_known(commanded_xy, height)``: the same for the z map, (K,) [mm] at (K, 2) commanded x-y.

    Returns
    -------
    dict
        ``{"x": Fitter or None, "y": ..., "z": ...}``: x and y functions of the physical target x-y
        (:func:`fit_plane_xy`), z of the commanded x-y, each None without its map.
    """
    opts = dict(options or {})
    out: dict[str, Fitter | None] = {"x": None, "y": None, "z": None}
    check_modeless_scheme(scheme)
    if plane.x is not None or plane.y is not None:
        ok, cmd, phys, maps = _xy_scan(plane)
        dirs = list(maps)
        vals = np.column_stack([maps[d].deviation[ok] for d in dirs])
        if xy_known is not None:
            known = np.asarray(xy_known(phys, plane.height), dtype=float)
            vals = vals - known[:, ["xy".index(d) for d in dirs]]
        fitted = fit_plane_xy(cmd, phys, vals, scheme, kwargs=_lattice_kwargs(scheme, maps[dirs[0]], opts),
                              iterations=iterations)
        out.update(zip(dirs, fitted))
    if plane.z is not None:
        m = plane.z
        ok = m.usable
        if not ok.any():
            raise ValueError(f"plane at z = {plane.height:g} mm: its z map has no usable point to fit")
        vals = m.deviation[ok]
        if z_known is not None:
            vals = vals - np.asarray(z_known(m.points[ok, :2], plane.height), dtype=float)
        out["z"] = make_fitter(scheme, **_lattice_kwargs(scheme, m, opts)).fit(m.points[ok, :2], vals)
    return out


def plane_lattice(plane: PlaneMaps) -> tuple[float, tuple[float, float]]:
    """(spacing [mm], origin (x, y) [mm]) of the lattice a plane's maps were measured on: their grid's
    (``meta["grid"]``), else inferred from the points with the origin at (0, 0)."""
    for m in plane.maps.values():
        grid = (m.meta or {}).get("grid")
        try:
            g = CircularGrid.from_dict(grid)
            return float(g.spacing), (float(g.center[0]), float(g.center[1]))
        except (TypeError, ValueError, KeyError, AttributeError):
            continue
    m = next(iter(plane.maps.values()))
    return float(infer_spacing(m.points[m.usable, :2])), (0.0, 0.0)


def plane_region(plane: PlaneMaps) -> Region:
    """The x-y circle a plane's maps cover: their grid's circle (``meta["grid"]``), else the circle about
    (0, 0) through the farthest point."""
    circles = []
    for m in plane.maps.values():
        grid = (m.meta or {}).get("grid")
        try:
            g = CircularGrid.from_dict(grid)
            circles.append(Region(center=tuple(g.center), radius=float(g.radius)))
        except (TypeError, ValueError, KeyError, AttributeError):
            xy = m.points[m.usable, :2]
            circles.append(Region(center=(0.0, 0.0), radius=float(np.max(np.linalg.norm(xy, axis=1)))))
    return _common_circle(circles, f"plane at z = {plane.height:g} mm")


def _common_circle(circles: list[Region], what: str) -> Region:
    """The largest circle about the circles' mean centre inside all of them."""
    c = np.mean([r.center for r in circles], axis=0)
    radius = min(r.radius - math.hypot(r.center[0] - c[0], r.center[1] - c[1]) for r in circles)
    if not radius > 0:
        raise ValueError(f"{what}: the maps' circles do not overlap about ({c[0]:g}, {c[1]:g}) mm; measure every "
                         "plane on the same grid")
    return Region(center=(float(c[0]), float(c[1])), radius=float(radius))


def volume_of(planes: Sequence[PlaneMaps]) -> Volume:
    """The calibrated volume of planes: the x-y circle all their maps cover, from the lowest to the highest.

    Examples
    --------
    >>> from pkmcal.errormap import ErrorMap
    >>> def flat(h):
    ...     g = CircularGrid(50.0, 10.0, z=h)
    ...     n = g.size
    ...     m = ErrorMap("z", g.points, np.zeros(n), np.zeros(n), np.ones(n, int), np.zeros(n, int),
    ...                  np.full(n, "", dtype=object), {"grid": g.to_dict()})
    ...     return PlaneMaps(h, z=m)
    >>> print(volume_of([flat(0.0), flat(80.0)]))
    circle of radius 50 mm about (0, 0) mm, z from 0 to 80 mm
    """
    planes = list(planes)
    return Volume(_common_circle([plane_region(p) for p in planes], "the planes"),
                  min(p.height for p in planes), max(p.height for p in planes))


# ------------------------------------------------------------------ the compensation

@register_volumetric("blend")
class BlendCompensation(VolumetricCompensation):
    """Per-plane eq. 11 compensations blended in z (see the module docstring).

    Parameters
    ----------
    blend : PlaneBlend
        The planes' fitters and the blend.
    volume : Volume
    planes : list of dict
        :meth:`PlaneMaps.describe` of the planes.
    meta : dict, optional

    Attributes
    ----------
    blend : PlaneBlend
    scheme : str or None
        The 2-D scheme of the planes (from ``meta["scheme"]``).
    """

    def __init__(self, blend: PlaneBlend, volume: Volume, planes: Sequence[dict] = (), meta: dict | None = None):
        super().__init__(volume, planes, meta)
        if not isinstance(blend, PlaneBlend):
            raise TypeError(f"blend must be a PlaneBlend, got {type(blend).__name__}")
        self.blend = blend

    @property
    def scheme(self) -> str | None:
        return self.meta.get("scheme")

    def __repr__(self) -> str:
        return (f"BlendCompensation(blend={self.blend.blend!r}, heights={self.blend.heights.tolist()}, "
                f"directions={''.join(self.blend.directions)!r}, volume={self.volume})")

    def deviation_inside(self, targets: np.ndarray) -> np.ndarray:
        t = np.asarray(targets, dtype=float)
        return self.blend.compensate(t) - t

    def plane_compensation(self, k: int) -> Compensation:
        """The single-plane compensation of the k-th plane (lowest first), from its own fitters: the
        blend at that plane's height equals it."""
        return self.blend.plane_compensation(k, self.volume.region, self.meta)

    def state(self) -> dict:
        return self.blend.to_dict()

    @classmethod
    def from_state(cls, state: dict, volume: Volume, planes: list, meta: dict, source: str) -> "BlendCompensation":
        return cls(PlaneBlend.from_dict(state, source), volume, planes, meta)


def fit_blend(planes: Sequence[PlaneMaps], scheme: str = DEFAULT_SCHEME, blend: str = "linear", *,
              options: dict | None = None, z_range: tuple[float, float] | None = None,
              meta: dict | None = None) -> BlendCompensation:
    """Fit each plane with a 2-D scheme (eq. 11) and blend the planes in z.

    Parameters
    ----------
    planes : sequence of PlaneMaps
        Two or more planes at different heights, each with the same directions' maps.
    scheme : str
        The 2-D scheme of every plane and direction (:func:`pkmcal.fitting.make_fitter`, not a model
        scheme); default :data:`DEFAULT_SCHEME`.
    blend : {"linear", "cubic"}
        The blend in z (:func:`blend_weights`). Linear by default: on the 3-D ``paper_like`` twin the
        cubic blend through three planes was no better between them (docs/volumetric.md), and its
        weights pass more of the planes' noise.
    options : dict, optional
        The scheme's keywords (e.g. ``{"degree": 5}`` for ``"poly"``).
    z_range : (lo, hi), optional
        The machine's z range [mm]: planes outside it are refused.
    meta : dict, optional
        Free-form information kept in the file.

    Returns
    -------
    BlendCompensation

    Raises
    ------
    ValueError
        Too few planes, two at one height, a plane outside ``z_range``, a direction missing on a
        plane (:func:`~pkmcal.volumetric.check_planes`), an unknown blend or scheme, or a map that
        cannot be fitted.
    """
    planes = list(planes)
    dirs = "".join(d for d in _DIRECTIONS if any(isinstance(p, PlaneMaps) and getattr(p, d) is not None
                                                 for p in planes))
    planes = check_planes(planes, minimum=2, directions=dirs, z_range=z_range)
    if blend not in BLENDS:
        raise ValueError(f"unknown blend {blend!r}; use one of {', '.join(BLENDS)}")
    blend_weights([p.height for p in planes], [], blend)
    check_modeless_scheme(scheme)
    fitters = [fit_plane(p, scheme, options=options) for p in planes]
    pb = PlaneBlend([p.height for p in planes], fitters, blend)
    info = {**dict(meta or {}), "scheme": scheme, "blend": blend}
    if options:
        info["scheme_options"] = dict(options)
    return BlendCompensation(pb, volume_of(planes), [p.describe() for p in planes], info)
