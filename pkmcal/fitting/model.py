"""Model-based fitters: the identified delta geometry as a deviation map, alone or with a residual scheme.

:class:`ModelFitter` (scheme "model") explains one direction's deviations by the
kinematic model of :mod:`pkmcal.fitting.identify`: fitting identifies the machine's
geometry from those data (or takes a joint identification from all maps), and
predicting evaluates the identified model's exact inverse. :class:`HybridFitter`
(scheme "hybrid") fits the model first and a modeless scheme to what the model
leaves (the non-geometric errors), and predicts their sum.

What the points mean follows the callers in :mod:`pkmcal.workflow.calibration`:

- direction "z": commanded x-y (``fit_map`` fits the z map there, and eq. 11
  evaluates Δz at the compensated x-y);
- directions "x" and "y": physical x-y targets, values command - target
  (``fit_xy`` and the Compensation's x and y).

Two kinds of model values (``exact_inverse``): the exact inverse at the working
plane (for z, the command height c_z at commanded x-y that brings the tool to
height ``z``; for x and y, the command c that brings the tool to the target
(x, y, ``z``), minus the target), and the value an uncompensated map of the
direction measures (for z, ``z`` minus the height reached at commanded
(x, y, ``z``)). They differ by how the height responds to the command and by
the tilt coupling of x-y to height, a few micrometres on a typical machine,
which maps of one plane do not determine; fitters identified from maps predict
the measured kind unless asked for the inverse.
"""

from __future__ import annotations

import json

import numpy as np
from scipy.spatial import cKDTree

from pkmcal.fitting import registry
from pkmcal.fitting.base import Fitter, as_points, check_fit_inputs, check_scheme, json_float, require_field
from pkmcal.fitting.grid import GridFitter
from pkmcal.fitting.identify import (DeltaModel, IdentificationResult, Observation, datum_names, geometry_from_dict,
                                     identify_observations, parameter_basis, resolve_free)
from pkmcal.fitting.lattice import infer_spacing, lattice_indices
from pkmcal.fitting.scattered import CloughTocherFitter
from pkmcal.kinematics import DeltaGeometry

__all__ = ["ModelFitter", "HybridFitter"]

_DIRECTIONS = ("x", "y", "z")


def _json_safe(obj):
    """Floats that JSON accepts (inf/NaN -> None), recursively."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return json_float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


class ModelFitter(Fitter):
    """The identified kinematic model of the delta as one direction's deviation map.

    Parameters
    ----------
    geometry : DeltaGeometry or dict
        The controller's nominal geometry (the one the machine was commanded
        with). May be omitted when ``identified`` is an IdentificationResult.
    direction : {"z", "x", "y"}
        Which deviation component this fitter gives.
    z : float
        Working height [mm]: the commanded height of the measured plane, and
        the height the predictions compensate for.
    free : str or iterable of str
        Free parameter families or a preset (see :data:`pkmcal.fitting.identify.PRESETS`).
    identified : IdentificationResult, DeltaModel, DeltaGeometry or None
        A geometry identified jointly from several maps
        (:func:`pkmcal.fitting.identify.identify_geometry`); then the fitter is ready at
        once and :meth:`fit` only records how well the model matches the data.
        A bare DeltaGeometry is taken with a zero datum.
    exact_inverse : bool or None
        What :meth:`predict` gives. True: the identified model's exact inverse
        at height ``z`` (the exact compensation if the model is right, including
        how the tool's height responds to the command and how tilted towers
        couple x-y to height). False: the deviation as an uncompensated map of
        this direction measures it (:meth:`measured`), like the modeless
        schemes. None: True when ``identified`` is a DeltaGeometry or
        DeltaModel (taken as the complete truth), False for an identification
        from maps: maps of one plane cannot tell a carriage scale error from
        rod length errors, which respond differently to a height change, and on
        a machine with non-geometric errors a poorly fixed combination can make
        the inverse's height response wrong by a percent of the deviation.
    xy_height : {"physical", "commanded"}
        For x and y: whether the x-y map was scanned with the z compensation
        active (the tool at height ``z``, the paper's protocol) or without.
    loss, f_scale, null_tol, std_tol
        Passed to the identification (see :func:`pkmcal.fitting.identify.identify_geometry`).

    Attributes
    ----------
    model_ : DeltaModel
        The identified model (nominal, geometry, datum).
    identification_ : IdentificationResult or None
        The identification made by :meth:`fit` (not stored by :meth:`to_dict`).
    result_ : dict
        ``rms_residual`` and ``max_residual`` of the model at the data [mm],
        ``n_points``, and from an own identification ``condition_number``,
        ``unidentifiable`` (texts) and ``params``.
    """

    name = "model"

    def __init__(self, geometry=None, direction: str = "z", z: float = 0.0, free="full", identified=None, *,
                 exact_inverse: bool | None = None, xy_height: str = "physical", loss: str = "linear",
                 f_scale: float = 3.0, null_tol: float = 1e-6, std_tol: float = 1.0):
        if direction not in _DIRECTIONS:
            raise ValueError(f"direction must be 'x', 'y' or 'z', got {direction!r}")
        if not np.isfinite(z):
            raise ValueError(f"z must be a finite height [mm], got {z!r}")
        if geometry is None and isinstance(identified, IdentificationResult):
            geometry = identified.nominal
        if geometry is None:
            raise ValueError("scheme 'model' needs geometry=<the controller's nominal DeltaGeometry> "
                             "(e.g. load_machine_spec(...).nominal, or the firmware's delta settings)")
        self.geometry = geometry_from_dict(geometry, "geometry")
        self.direction = direction
        self.z = float(z)
        if xy_height not in ("physical", "commanded"):
            raise ValueError(f"xy_height must be 'physical' (x-y scanned with z compensation) or 'commanded', "
                             f"got {xy_height!r}")
        if exact_inverse is not None and not isinstance(exact_inverse, bool):
            raise ValueError(f"exact_inverse must be True, False or None (automatic), got {exact_inverse!r}")
        if loss not in ("linear", "soft_l1", "huber", "cauchy", "arctan"):
            raise ValueError(f"unknown loss {loss!r}; use 'linear', 'soft_l1', 'huber', 'cauchy' or 'arctan'")
        self.free = resolve_free(free)
        self.xy_height = xy_height
        self.exact_inverse = exact_inverse
        self.options = {"loss": loss, "f_scale": float(f_scale), "null_tol": float(null_tol),
                        "std_tol": float(std_tol)}
        self.identification_: IdentificationResult | None = None
        self.model_: DeltaModel | None = None
        self.joint = identified is not None
        self.result_: dict | None = None
        if identified is not None:
            self.model_ = self._model_from(identified)
            if self.exact_inverse is None:
                # Maps of one plane never pin down how the height responds to
                # the command (carriage scales against rods), so only a geometry
                # given as complete gets the exact inverse by default.
                self.exact_inverse = not isinstance(identified, IdentificationResult)

    def _model_from(self, identified) -> DeltaModel:
        if isinstance(identified, IdentificationResult):
            if identified.nominal != self.geometry:
                raise ValueError("identified was made with another nominal geometry than geometry=; "
                                 "pass the same nominal, or leave geometry out")
            return identified.model
        if isinstance(identified, DeltaModel):
            return DeltaModel(self.geometry, identified.geometry, identified.datum)
        if isinstance(identified, DeltaGeometry):
            return DeltaModel(self.geometry, identified)
        raise TypeError(f"identified must be an IdentificationResult, DeltaModel or DeltaGeometry, "
                        f"got {type(identified).__name__}")

    @property
    def is_fitted(self) -> bool:
        return self.model_ is not None

    def __repr__(self) -> str:
        state = "fitted" if self.is_fitted else "not fitted"
        return (f"ModelFitter(direction={self.direction!r}, z={self.z}, free={list(self.free)}, "
                f"joint={self.joint}, exact_inverse={self.exact_inverse}) [{state}]")

    def _n_unknowns(self) -> int:
        B, _ = parameter_basis(self.geometry, self.free, [self.direction])
        return B.shape[1] + len(datum_names([self.direction]))

    def _observation(self, pts: np.ndarray, vals: np.ndarray) -> Observation:
        if self.direction == "z":
            cmd = np.column_stack([pts, np.full(len(pts), self.z)])
            return Observation("z", "forward", cmd, vals)
        return Observation(self.direction, "inverse", pts, vals, self.z, self.xy_height)

    def fit(self, points, values) -> "ModelFitter":
        """Identify the geometry from this direction's deviations (or, if built
        with ``identified``, record how well that model matches them).

        Parameters
        ----------
        points : (N, 2) array_like
            Commanded x-y (direction z) or physical x-y targets (x, y) [mm].
        values : (N,) array_like
            Deviation [mm].

        Returns
        -------
        self
        """
        need = 1 if self.joint else self._n_unknowns() + 1
        pts, vals = check_fit_inputs(points, values, need, f"the delta model ({need - 1} parameters)")
        if not self.joint:
            res = identify_observations([self._observation(pts, vals)], self.geometry, free=self.free,
                                        weights=None, z_plane=self.z, **self.options)
            self.identification_ = res
            self.model_ = res.model
            if self.exact_inverse is None:
                self.exact_inverse = False
        resid = self.measured(pts) - vals
        self.result_ = {"rms_residual": float(np.sqrt(np.mean(resid ** 2))),
                        "max_residual": float(np.max(np.abs(resid))), "n_points": int(len(vals)),
                        "joint": self.joint}
        if self.identification_ is not None:
            r = self.identification_
            self.result_.update({"condition_number": r.condition_number,
                                 "unidentifiable": [str(d) for d in r.unidentifiable],
                                 "params": dict(r.params)})
        return self

    def measured(self, points) -> np.ndarray:
        """(M,) the deviation as an uncompensated map of this direction measures it [mm].

        z: z - (height the tool reaches at commanded (x, y, z)); x, y: command
        minus target, the tool at height ``z`` (``xy_height="physical"``: the
        same as :meth:`predict`) or the command at height ``z`` ("commanded").
        """
        self._check_fitted()
        pts = as_points(points)
        out = np.full(len(pts), np.nan)
        ok = np.isfinite(pts).all(axis=1)
        p = pts[ok]
        if self.direction == "z":
            cmd = np.column_stack([p, np.full(len(p), self.z)])
            out[ok] = self.z - self.model_.physical_from_command(cmd)[:, 2]
        else:
            out[ok] = self.model_.xy_measured(p, self.z, self.xy_height)[:, "xy".index(self.direction)]
        return out

    def predict(self, points) -> np.ndarray:
        """The identified model's deviation (the correction to add to a command).

        With ``exact_inverse`` the model's exact inverse at height ``z``,
        otherwise :meth:`measured` (what the map itself holds).

        Parameters
        ----------
        points : (M, 2) array_like
            Commanded x-y (z) or physical x-y targets (x, y) [mm].

        Returns
        -------
        values : (M,) ndarray
            Deviation [mm]; NaN for rows with non-finite coordinates.

        Raises
        ------
        NotFittedError
        pkmcal.kinematics.UnreachableError
            A point the machine cannot reach (named in the message).
        """
        self._check_fitted()
        if not self.exact_inverse:
            return self.measured(points)
        pts = as_points(points)
        out = np.full(len(pts), np.nan)
        ok = np.isfinite(pts).all(axis=1)
        p = pts[ok]
        if self.direction == "z":
            out[ok] = self.model_.z_deviation(p, self.z)
        else:
            t = np.column_stack([p, np.full(len(p), self.z)])
            out[ok] = self.model_.deviation(t)[:, "xy".index(self.direction)]
        return out

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "direction": self.direction, "z": self.z, "free": list(self.free),
             "xy_height": self.xy_height, "exact_inverse": self.exact_inverse, "options": dict(self.options),
             "joint": self.joint, "nominal": self.geometry.to_dict(), "identified": None, "result": None}
        if self.is_fitted:
            d["identified"] = {"geometry": self.model_.geometry.to_dict(), "datum": dict(self.model_.datum)}
            d["result"] = _json_safe(self.result_) if self.result_ is not None else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelFitter":
        where = check_scheme(d, cls.name, "model fitter")
        nominal = geometry_from_dict(require_field(d, "nominal", where), f"{where}, field 'nominal'")
        f = cls(geometry=nominal, direction=d.get("direction", "z"), z=d.get("z", 0.0), free=d.get("free", "full"),
                exact_inverse=d.get("exact_inverse"), xy_height=d.get("xy_height", "physical"),
                **dict(d.get("options") or {}))
        ident = d.get("identified")
        if ident is None:
            return f
        g = geometry_from_dict(require_field(ident, "geometry", f"{where}, field 'identified'"),
                                f"{where}, field 'identified.geometry'")
        f.model_ = DeltaModel(nominal, g, ident.get("datum"))
        f.joint = bool(d.get("joint", False))
        r = d.get("result")
        f.result_ = dict(r) if r is not None else None
        if f.result_ and f.result_.get("condition_number", 0.0) is None:
            f.result_["condition_number"] = float("inf")
        return f


class HybridFitter(Fitter):
    """The kinematic model plus a modeless scheme fitted to what it leaves.

    Parameters
    ----------
    geometry, direction, z, free, identified
        As for :class:`ModelFitter`.
    residual : str
        Scheme of the residual (any name of :mod:`pkmcal.fitting.registry` but
        those of kind "model"), e.g. "bicubic", "rbf", "cubic", "poly5".
    residual_options : dict, optional
        Keyword arguments of the residual scheme (JSON-serialisable).
    **model_options
        ``exact_inverse``, ``xy_height``, ``loss``, ``f_scale``, ``null_tol``,
        ``std_tol`` of the model.

    Notes
    -----
    The residual is the data minus the model's value *as measured*
    (:meth:`ModelFitter.measured`) and the prediction is the model's exact
    inverse plus the residual, so the model also corrects the coupling of the
    x-y deviation to the compensated height. Lattice schemes ("bilinear",
    "bicubic", firmware meshes) fitted to x-y data, whose points are physical
    positions off the lattice, get the residual resampled onto a lattice of the
    data's typical spacing by Clough-Tocher interpolation (inside the points'
    convex hull).

    Attributes
    ----------
    model : ModelFitter
    residual_fitter_ : Fitter
    result_ : dict
        ``rms_residual`` / ``max_residual`` of the sum at the data, and
        ``model_rms``: rms of the model alone [mm]; ``resampled``: whether the
        residual was resampled onto a lattice.
    """

    name = "hybrid"

    def __init__(self, geometry=None, direction: str = "z", z: float = 0.0, residual: str = "bicubic",
                 free="full", identified=None, residual_options: dict | None = None, **model_options):
        if registry.scheme(residual, "residual scheme").kind == "model":
            raise ValueError(f"residual scheme {residual!r} would model the geometry twice; use a modeless "
                             "scheme such as 'bicubic', 'rbf' or 'cubic'")
        if residual_options is not None and not isinstance(residual_options, dict):
            raise ValueError(f"residual_options must be a dict of keyword arguments, got {residual_options!r}")
        self.model = ModelFitter(geometry, direction, z, free, identified, **model_options)
        self.residual = residual
        self.residual_options = dict(residual_options or {})
        # Fail now on bad residual options, not after the identification.
        self._make_residual()
        self.residual_fitter_: Fitter | None = None
        self.result_: dict | None = None

    @property
    def direction(self) -> str:
        return self.model.direction

    def _make_residual(self) -> Fitter:
        return registry.make(self.residual, **self.residual_options)

    @property
    def is_fitted(self) -> bool:
        return self.residual_fitter_ is not None and self.model.is_fitted

    def __repr__(self) -> str:
        state = "fitted" if self.is_fitted else "not fitted"
        return f"HybridFitter(direction={self.direction!r}, residual={self.residual!r}) [{state}]"

    def fit(self, points, values) -> "HybridFitter":
        """Fit the model, then the residual scheme to data minus model.

        Parameters
        ----------
        points : (N, 2) array_like
            As for :meth:`ModelFitter.fit` [mm].
        values : (N,) array_like
            Deviation [mm].

        Returns
        -------
        self
        """
        pts, vals = check_fit_inputs(points, values, 1, "the hybrid scheme")
        self.model.fit(pts, vals)
        resid = vals - self.model.measured(pts)
        fitter = self._make_residual()
        resampled = False
        if isinstance(fitter, GridFitter) and not _on_lattice(fitter, pts):
            pts_r, resid_r = _resample_to_lattice(fitter, pts, resid)
            fitter.fit(pts_r, resid_r)
            resampled = True
        else:
            fitter.fit(pts, resid)
        self.residual_fitter_ = fitter
        total = self.model.measured(pts) + fitter.predict(pts) - vals
        self.result_ = {"rms_residual": float(np.sqrt(np.mean(total ** 2))),
                        "max_residual": float(np.max(np.abs(total))),
                        "model_rms": float(np.sqrt(np.mean(resid ** 2))), "n_points": int(len(vals)),
                        "resampled": resampled}
        return self

    def predict(self, points) -> np.ndarray:
        """Model deviation plus residual, (M,) [mm] at (M, 2) points."""
        self._check_fitted()
        pts = as_points(points)
        return self.model.predict(pts) + self.residual_fitter_.predict(pts)

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "residual_scheme": self.residual, "residual_options": dict(self.residual_options),
             "model": self.model.to_dict(), "residual": None, "result": None}
        try:
            json.dumps(d["residual_options"], allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"hybrid fitter: residual_options are not JSON-serialisable ({exc})") from None
        if self.is_fitted:
            d["residual"] = self.residual_fitter_.to_dict()
            d["result"] = _json_safe(self.result_)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "HybridFitter":
        where = check_scheme(d, cls.name, "hybrid fitter")
        model = ModelFitter.from_dict(require_field(d, "model", where))
        f = cls(geometry=model.geometry, direction=model.direction, z=model.z, free=model.free,
                residual=require_field(d, "residual_scheme", where), residual_options=d.get("residual_options"),
                xy_height=model.xy_height, exact_inverse=model.exact_inverse, **model.options)
        f.model = model
        if d.get("residual") is None:
            return f
        if not model.is_fitted:
            raise ValueError(f"{where}: field 'residual' is set but the model part has no identified geometry")
        try:
            f.residual_fitter_ = registry.from_dict(d["residual"])
        except ValueError as exc:
            raise ValueError(f"{where}, field 'residual': {exc}") from None
        f.result_ = dict(d.get("result") or {})
        return f


def _on_lattice(fitter, pts: np.ndarray) -> bool:
    try:
        spacing = fitter.spacing if fitter.spacing is not None else infer_spacing(pts)
    except ValueError:
        return False
    return bool(lattice_indices(pts, spacing, fitter.origin)[1].all())


def _resample_to_lattice(fitter, pts: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lattice nodes inside the points' convex hull and the Clough-Tocher residual there."""
    if fitter.spacing is not None:
        h = fitter.spacing
    else:
        d, _ = cKDTree(pts).query(pts, k=2)
        h = float(np.median(d[:, 1]))
        if not h > 0:
            raise ValueError("cannot resample the residual onto a lattice: the points coincide")
        fitter.spacing = h
    ct = CloughTocherFitter(fill="nan").fit(pts, values)
    o = np.asarray(fitter.origin)
    lo = np.floor((pts.min(axis=0) - o) / h).astype(int)
    hi = np.ceil((pts.max(axis=0) - o) / h).astype(int)
    i, j = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    nodes = o + np.column_stack([i.ravel(), j.ravel()]) * h
    v = ct.predict(nodes)
    keep = np.isfinite(v)
    return nodes[keep], v[keep]
