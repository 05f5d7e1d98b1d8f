"""The delta's geometry identified from all planes together, plus a modeless residual: kind ``"hybrid3d"``.

The kinematic model of :mod:`pkmcal.fitting.identify` (rod lengths, carriage scales, tower radius,
angles, tilts, endstops, and one datum) is identified from the maps of every plane at once, each
point at its own height. Several heights separate what one plane cannot: a carriage scale error
moves a carriage in proportion to its height, a rod length error does not, and a tower's tilt leans
the tool in proportion to the height. The model's deviation M(r) = c - r, the command c that brings
the tool to the target r, holds at every height, between the planes and beyond them.

What the model does not hold (frame and rail bumps, waves, the towers' own errors) is left on each
plane as a residual, the map minus the model's value as the map measures it, fitted with a 2-D
scheme in the form of eq. 11 and blended in z as the per-plane scheme is (:mod:`pkmcal.volumetric.blend`):

.. math::

    \\mathbf c(\\mathbf r) = \\mathbf r + \\mathbf M(\\mathbf r)
        + \\sum_k w_k(z)\\, \\mathbf R_k, \\qquad
    R_{k,x}, R_{k,y} \\text{ at the target's } (x, y), \\quad
    R_{k,z} \\text{ at the command's } (c_x, c_y).

Evaluating the model means solving the forward kinematics by fixed-point iteration, several
passes over every target; instead the sum is tabulated once, at fit time, on a lattice of the
calibrated circle (the maps' spacing, or a divisor of it not above 10 mm) on planes every
``model_step`` mm (20 by default) between the lowest and the highest plane, each an eq. 11
compensation (x and y of the target, z of the commanded x-y, bicubic) blended linearly in z. On
``paper_like``'s geometry this tabulation is within a few micrometres of the model's exact inverse
(1e-4 mm at most, at the rim), and the compensation costs what the per-plane blend costs.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from pkmcal.compensation import CompensationFileError
from pkmcal.fitting import make_fitter
from pkmcal.fitting.base import json_float
from pkmcal.fitting.identify import DeltaModel, IdentificationResult, identify_geometry
from pkmcal.kinematics import DeltaGeometry, UnreachableError
from pkmcal.volumetric.base import PlaneMaps, Volume, VolumetricCompensation, check_planes, register_volumetric
from pkmcal.volumetric.blend import (BLENDS, DEFAULT_SCHEME, PlaneBlend, blend_weights, check_modeless_scheme,
                                     fit_plane, plane_lattice, volume_of)

__all__ = ["MODEL_STEP", "Hybrid3DCompensation", "fit_hybrid3d", "identification_summary"]

MODEL_STEP = 20.0
"""Largest height step [mm] of the planes the model plus residual is tabulated on."""

_DIRECTIONS = ("x", "y", "z")
_TABLE_SPACING = 10.0  # [mm] coarsest lattice of the tabulation
_FILL_NODES = 2.5      # lattice nodes tabulated beyond the calibrated circle (the bicubic edge cells)


def identification_summary(result: IdentificationResult) -> dict:
    """Plain data of an identification for the compensation file: free families, estimates, 1-sigma
    uncertainties (None where not separable), the combinations held, rms residuals [mm]."""
    return {"free": list(result.free), "params": {k: float(v) for k, v in result.params.items()},
            "std": {k: json_float(v) for k, v in result.std.items()},
            "unidentifiable": [str(d) for d in result.unidentifiable],
            "rms": {k: float(v) for k, v in result.rms.items()},
            "condition_number": json_float(result.condition_number),
            "n_points": {k: int(v) for k, v in result.n_points.items()}}


@register_volumetric("hybrid3d")
class Hybrid3DCompensation(VolumetricCompensation):
    """The identified delta model plus a per-plane residual blended in z (see the module docstring).

    Parameters
    ----------
    model : DeltaModel
        The identified model (nominal, geometry, datum).
    table : PlaneBlend
        The model plus the residual tabulated on planes every ``model_step`` mm: what the
        compensation evaluates.
    volume : Volume
    planes : list of dict
        :meth:`PlaneMaps.describe` of the measured planes.
    meta : dict, optional
    residual : PlaneBlend or None
        The residual fitters of the measured planes and their blend (None: the model alone).
    identification : dict, optional
        :func:`identification_summary` of the identification.

    Attributes
    ----------
    model, table, residual, identification
    """

    def __init__(self, model: DeltaModel, table: PlaneBlend, volume: Volume, planes: Sequence[dict] = (),
                 meta: dict | None = None, *, residual: PlaneBlend | None = None, identification: dict | None = None):
        super().__init__(volume, planes, meta)
        if not isinstance(model, DeltaModel):
            raise TypeError(f"model must be a DeltaModel, got {type(model).__name__}")
        for name, pb in (("table", table), ("residual", residual)):
            if pb is not None and not isinstance(pb, PlaneBlend):
                raise TypeError(f"{name} must be a PlaneBlend, got {type(pb).__name__}")
        self.model = model
        self.table = table
        self.residual = residual
        self.identification = dict(identification or {})

    def __repr__(self) -> str:
        res = "none" if self.residual is None else f"{self.meta.get('residual_scheme')}, {self.residual.blend}"
        return (f"Hybrid3DCompensation(heights={self.heights}, residual={res}, "
                f"directions={''.join(self.table.directions)!r}, volume={self.volume})")

    def deviation_inside(self, targets: np.ndarray) -> np.ndarray:
        t = np.asarray(targets, dtype=float)
        return self.table.compensate(t) - t

    def model_deviation(self, targets) -> np.ndarray:
        """(N, 3) the identified model's exact deviation at (N, 3) targets [mm], without the residual
        (slow: the model's forward kinematics solved by fixed-point iteration)."""
        return self.model.deviation(np.atleast_2d(np.asarray(targets, dtype=float)))

    def state(self) -> dict:
        return {"model": self.model.to_dict(), "table": self.table.to_dict(),
                "residual": None if self.residual is None else self.residual.to_dict(),
                "identification": self.identification}

    @classmethod
    def from_state(cls, state: dict, volume: Volume, planes: list, meta: dict, source: str) -> "Hybrid3DCompensation":
        for key in ("model", "table"):
            if key not in state:
                raise CompensationFileError(source, f"missing field {key!r}", f"state.{key}")
        try:
            model = DeltaModel.from_dict(state["model"], "the delta model")
        except (TypeError, ValueError) as exc:
            raise CompensationFileError(source, str(exc), "state.model") from None
        table = PlaneBlend.from_dict(state["table"], source, "state.table")
        residual = state.get("residual")
        residual = None if residual is None else PlaneBlend.from_dict(residual, source, "state.residual")
        ident = state.get("identification") or {}
        if not isinstance(ident, dict):
            raise CompensationFileError(source, f"must be an object, got {type(ident).__name__}",
                                        "state.identification")
        return cls(model, table, volume, planes, meta, residual=residual, identification=ident)


def _table_heights(heights: np.ndarray, step: float) -> np.ndarray:
    """The measured heights and, between each pair, equal steps of at most ``step`` mm."""
    out = [heights[0]]
    for a, b in zip(heights, heights[1:]):
        n = max(1, math.ceil((b - a) / step - 1e-9))
        out += list(a + (b - a) * np.arange(1, n + 1) / n)
    return np.array(out)


def _reachable(model: DeltaModel, nodes: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lattice nodes the model can reach at height z (those beyond the machine's reach dropped), and
    the model's deviation (K, 3) at them as targets and its z deviation (K,) at them as commanded x-y."""
    keep = np.ones(len(nodes), bool)
    for _ in range(5):
        try:
            dev = model.deviation(np.column_stack([nodes[keep], np.full(int(keep.sum()), z)]))
            z_dev = model.z_deviation(nodes[keep], z)
            return keep, dev, z_dev
        except UnreachableError as exc:
            idx = np.flatnonzero(keep)[exc.indices]
            keep[idx] = False
    raise ValueError(f"the identified model cannot reach the lattice about the calibrated circle at z = {z:g} mm; "
                     "check the nominal geometry and the maps")


def fit_hybrid3d(planes: Sequence[PlaneMaps], nominal: DeltaGeometry, residual: str | None = DEFAULT_SCHEME,
                 blend: str = "linear", *, free="full", identified: IdentificationResult | None = None,
                 xy_height: str = "physical", residual_options: dict | None = None,
                 identify_options: dict | None = None, model_step: float = MODEL_STEP,
                 z_range: tuple[float, float] | None = None, meta: dict | None = None) -> Hybrid3DCompensation:
    """Identify the geometry from all planes, fit the residual of each plane, and blend it in z.

    Parameters
    ----------
    planes : sequence of PlaneMaps
        Two or more planes at different heights, each with the same directions' maps.
    nominal : DeltaGeometry
        The controller's geometry (what the machine was commanded with).
    residual : str or None
        2-D scheme of the residual (a modeless scheme of :func:`pkmcal.fitting.make_fitter`); None
        compensates with the model alone.
    blend : {"linear", "cubic"}
        Blend of the residual in z (:func:`pkmcal.volumetric.blend.blend_weights`).
    free : str or iterable of str
        Free parameter families or a preset (:data:`pkmcal.fitting.identify.PRESETS`); default the
        full geometric model.
    identified : IdentificationResult, optional
        An identification already made from these planes (then ``free``, ``xy_height`` and
        ``identify_options`` are not used for it).
    xy_height : {"physical", "commanded"}
        How the x-y maps were scanned (:func:`pkmcal.fitting.identify.identify_geometry`).
    residual_options : dict, optional
        Keywords of the residual scheme.
    identify_options : dict, optional
        Further keywords of :func:`~pkmcal.fitting.identify.identify_geometry` (``loss``, ``weights``, ...).
    model_step : float
        Largest height step [mm] of the tabulation (module docstring).
    z_range : (lo, hi), optional
        The machine's z range [mm]: planes outside it are refused.
    meta : dict, optional

    Returns
    -------
    Hybrid3DCompensation
        Its ``identification`` holds the estimates and 1-sigma uncertainties
        (:func:`identification_summary`; :func:`pkmcal.fitting.identify.parameter_estimates` gives them
        as a table from the :class:`~pkmcal.fitting.identify.IdentificationResult`).

    Raises
    ------
    ValueError
        As :func:`~pkmcal.volumetric.check_planes`, an unknown scheme or blend, an identification
        made with another nominal geometry, or points out of the model's reach.
    """
    planes = list(planes)
    dirs = "".join(d for d in _DIRECTIONS if any(isinstance(p, PlaneMaps) and getattr(p, d) is not None
                                                 for p in planes))
    planes = check_planes(planes, minimum=2, directions=dirs, z_range=z_range)
    if not isinstance(nominal, DeltaGeometry):
        raise TypeError(f"nominal must be a DeltaGeometry (the controller's geometry), got {type(nominal).__name__}")
    if blend not in BLENDS:
        raise ValueError(f"unknown blend {blend!r}; use one of {', '.join(BLENDS)}")
    heights = np.array([p.height for p in planes])
    blend_weights(heights, [], blend)
    step = float(model_step)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"model_step must be a positive number of mm, got {model_step!r}")
    if residual is not None:
        check_modeless_scheme(residual)
        make_fitter(residual, **dict(residual_options or {}))      # bad options fail before the identification
    if identified is None:
        identified = identify_geometry(planes, nominal, free=free, xy_height=xy_height, **dict(identify_options or {}))
    elif not isinstance(identified, IdentificationResult):
        raise TypeError(f"identified must be an IdentificationResult, got {type(identified).__name__}")
    elif identified.nominal != nominal:
        raise ValueError("identified was made with another nominal geometry than nominal=; pass the same one")
    model = identified.model

    res_blend = None
    if residual is not None:
        def xy_known(phys_xy, h):
            return model.xy_measured(phys_xy, h, xy_height)

        def z_known(cmd_xy, h):
            return h - model.physical_from_command(np.column_stack([cmd_xy, np.full(len(cmd_xy), h)]))[:, 2]

        fitted = [fit_plane(p, residual, options=residual_options, xy_known=xy_known, z_known=z_known)
                  for p in planes]
        res_blend = PlaneBlend(heights, fitted, blend)

    volume = volume_of(planes)
    spacing, origin = plane_lattice(planes[0])
    # The model part is smooth but large (millimetres): a finer lattice than a coarse map's keeps
    # its tabulation within micrometres; on the maps' own lattice the residual is reproduced exactly.
    spacing = spacing / math.ceil(spacing / _TABLE_SPACING - 1e-9)
    reg = volume.region
    n = int(math.ceil(reg.radius / spacing + _FILL_NODES))
    i0 = np.round((np.asarray(reg.center) - np.asarray(origin)) / spacing)
    ii, jj = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    nodes = np.asarray(origin) + (np.column_stack([ii.ravel(), jj.ravel()]) + i0) * spacing
    nodes = nodes[np.hypot(nodes[:, 0] - reg.center[0], nodes[:, 1] - reg.center[1])
                  <= reg.radius + _FILL_NODES * spacing + 1e-9]
    xy_dirs = [d for d in "xy" if d in dirs]
    table_fitters = []
    for z in _table_heights(heights, step):
        keep, dev, z_dev = _reachable(model, nodes, float(z))
        nd = nodes[keep]
        zz = np.full(len(nd), float(z))
        w = None if res_blend is None else res_blend.weights(zz)
        one = {d: None for d in _DIRECTIONS}
        if xy_dirs:
            vals = dev[:, :2]
            if res_blend is not None:
                vals = vals + res_blend.values("xy", nd, w)
            for d in xy_dirs:
                one[d] = make_fitter("bicubic", spacing=spacing, origin=origin).fit(nd, vals[:, "xy".index(d)])
        if "z" in dirs:
            vals = z_dev
            if res_blend is not None:
                vals = vals + res_blend.values("z", nd, w)[:, 0]
            one["z"] = make_fitter("bicubic", spacing=spacing, origin=origin).fit(nd, vals)
        table_fitters.append(one)
    table = PlaneBlend(_table_heights(heights, step), table_fitters, "linear")
    info = {**dict(meta or {}), "residual_scheme": residual, "blend": blend, "model_step": step,
            "xy_height": xy_height}
    if residual_options:
        info["residual_options"] = dict(residual_options)
    return Hybrid3DCompensation(model, table, volume, [p.describe() for p in planes], info, residual=res_blend,
                                identification=identification_summary(identified))
