"""The compensation function of eq. 11 of the paper, and its JSON file.

Vocabulary:

- *commanded* position r^d: what is sent to the controller;
- *physical* position r^p: where the tool really goes;
- *deviation* Δr^d = f_m^-1(r^d) - r^d (eq. 7): how much the command must
  differ from a physical target for the tool to reach it.

Each direction has a :class:`~pkmcal.fitting.Fitter` of its deviation as a
function of (x, y). For a physical target r = (x, y, z) the compensated
command is (eq. 11)::

    x_c = x + Δx(x, y)
    y_c = y + Δy(x, y)
    z_c = z + Δz(x_c, y_c)

z is evaluated at the compensated x and y because the z map was measured
against commanded x-y positions. A direction without a fitter has Δ = 0.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pkmcal.common.atomic import atomic_write
from pkmcal.common.checks import finite_vector, positive
from pkmcal.fitting import Fitter, fitter_from_dict

__all__ = ["Region", "OutsideRegionError", "CompensationFileError", "Compensation",
           "FORMAT_NAME", "FORMAT_VERSION", "as_targets", "read_compensation_json",
           "write_compensation_json"]

FORMAT_NAME = "pkmcal-compensation"
FORMAT_VERSION = 1
DIRECTIONS = ("x", "y", "z")
_MAX_NAMED = 5


@dataclass(frozen=True)
class Region:
    """The calibrated region: a circle in the x-y plane.

    Parameters
    ----------
    center : (2,) floats
        Circle centre (x, y) [mm].
    radius : float
        Circle radius [mm], > 0.
    """

    center: tuple[float, float]
    radius: float

    def __post_init__(self):
        center = finite_vector(self.center, "region center", size=2, unit="mm", hint="x, y")
        radius = positive(self.radius, "region radius", unit="mm")
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "radius", radius)

    def contains(self, points_xy, tol: float = 1e-9) -> np.ndarray:
        """Whether points lie in the circle.

        Parameters
        ----------
        points_xy : (..., 2) array_like
            x-y positions [mm] (extra trailing columns, e.g. z, are not allowed).
        tol : float
            Absolute tolerance on the radius [mm], so points computed to lie on
            the circle count as inside whatever the rounding.

        Returns
        -------
        inside : (...) ndarray of bool
            False for non-finite points.
        """
        p = np.asarray(points_xy, dtype=float)
        if p.shape[-1:] != (2,):
            raise ValueError(f"points_xy must have shape (..., 2) (x, y [mm]), got shape {p.shape}")
        with np.errstate(invalid="ignore"):
            return np.hypot(p[..., 0] - self.center[0], p[..., 1] - self.center[1]) <= self.radius + tol

    def to_dict(self) -> dict:
        return {"center": list(self.center), "radius": self.radius}

    @classmethod
    def from_dict(cls, d: dict) -> "Region":
        return cls(center=tuple(d["center"]), radius=float(d["radius"]))

    def __str__(self) -> str:
        return f"circle of radius {self.radius:g} mm about ({self.center[0]:g}, {self.center[1]:g}) mm"


class OutsideRegionError(ValueError):
    """Targets lie outside the calibrated region.

    Attributes
    ----------
    indices : (K,) ndarray of int
        Rows of the targets that are outside.
    """

    def __init__(self, message: str, indices):
        super().__init__(message)
        self.indices = np.asarray(indices, dtype=np.int64)


_OTHER_FILES = {
    "pkmcal-backlash": "a backlash file (pkmcal backlash); give it with --backlash, and the compensation with --map",
    "pkmcal.intrinsics/1": "the camera's calibration (camera_intrinsics.json); the compensations are the "
                           "compensation_*.json files",
    "pkmcal-session": "a measurement session's metadata.json; fit a compensation from the session first "
                      "(notebook 05, or pkmcal demo)",
    "pkmcal-scanner-calibration": "a scanner calibration (pkmcal engrave process --scanner-calibration)",
    "pkmcal.workflow.review/1": "an image review (notebook 04)",
    "pkmcal-output": "the mark of a results folder; the compensations are the compensation_*.json files beside it",
}
"""The other files pkmcal writes, by their ``format``: what to say when one is given as a compensation."""


class CompensationFileError(ValueError):
    """A compensation file cannot be read.

    Attributes
    ----------
    path : str
        The file.
    field : str or None
        The offending field (dotted path, e.g. ``"fitters.z"``), if any.
    """

    def __init__(self, path, message: str, field: str | None = None):
        where = f"{path}" if field is None else f"{path}, field {field!r}"
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        self.field = field


def write_compensation_json(path, data: dict) -> None:
    """Write a compensation file's JSON data atomically: serialised first, so data that is not JSON (NaN,
    Infinity, a non-serialisable ``meta``) raises TypeError/ValueError naming ``path`` with the file unchanged."""
    path = Path(path)
    try:
        # allow_nan=False: NaN/Infinity are not JSON and other readers reject them.
        text = json.dumps(data, indent=1, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"cannot save compensation to {path}: not JSON-serialisable ({exc}); "
                        "the file was not changed") from exc
    atomic_write(path, text + "\n")


def read_compensation_json(path) -> object:
    """The JSON data of a compensation file (any version), or :class:`CompensationFileError` naming the file
    (not UTF-8, or not JSON with its line and column); FileNotFoundError if it does not exist."""
    path = Path(path)
    raw = path.read_bytes()
    if not raw.strip():
        raise CompensationFileError(path, "the file is empty; give a compensation file that pkmcal wrote "
                                          "(pkmcal demo, notebook 05 or 09, Compensation.save)")
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise CompensationFileError(path, f"not a text (UTF-8) file: {exc}") from None
    except json.JSONDecodeError as exc:
        raise CompensationFileError(
            path, f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None


def as_targets(targets) -> tuple[np.ndarray, bool]:
    """(N, 3) float targets [mm] and whether one (3,) target was given; raise ValueError naming the
    non-finite rows or the wrong shape."""
    try:
        t = np.asarray(targets, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"targets must be a numeric (N, 3) or (3,) array [mm]: {exc}") from None
    single = t.ndim == 1
    if single:
        t = t[None, :]
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"targets must have shape (N, 3) or (3,) (x, y, z [mm]), "
                         f"got shape {np.shape(targets)}")
    bad = np.flatnonzero(~np.isfinite(t).all(axis=1))
    if bad.size:
        shown = ", ".join(f"#{i} {t[i].tolist()}" for i in bad[:_MAX_NAMED])
        more = f" and {bad.size - _MAX_NAMED} more" if bad.size > _MAX_NAMED else ""
        raise ValueError(f"targets contain non-finite coordinates: {shown}{more}")
    return t, single


class Compensation:
    """Deviation maps of the three directions and their composition (eq. 11).

    Parameters
    ----------
    x, y, z : Fitter or None
        Fitted deviation Δx^d, Δy^d, Δz^d [mm] as functions of (x, y) [mm].
        None means no correction in that direction.
    region : Region
        Where the maps were measured; commands outside it need ``extrapolate=True``.
    meta : dict, optional
        JSON-serialisable free-form information (machine, date, data files, ...).

    Attributes
    ----------
    fitters : dict
        ``{"x": Fitter or None, "y": ..., "z": ...}``.
    region : Region
    meta : dict
    """

    def __init__(self, *, x: Fitter | None = None, y: Fitter | None = None, z: Fitter | None = None,
                 region: Region, meta: dict | None = None):
        if not isinstance(region, Region):
            raise TypeError(f"region must be a Region, got {type(region).__name__}")
        fitters = {"x": x, "y": y, "z": z}
        for k, f in fitters.items():
            if f is not None and not isinstance(f, Fitter):
                raise TypeError(f"fitter for {k} must be a pkmcal.fitting.Fitter or None, got {type(f).__name__}")
            if f is not None and not f.is_fitted:
                raise ValueError(f"fitter for {k} ({f.name!r}) is not fitted; fit it before building a Compensation")
        if meta is not None and not isinstance(meta, dict):
            raise TypeError(f"meta must be a dict or None, got {type(meta).__name__}")
        self.fitters: dict[str, Fitter | None] = fitters
        self.region = region
        self.meta: dict = dict(meta or {})

    @classmethod
    def identity(cls, region: Region) -> "Compensation":
        """A compensation that commands every target unchanged."""
        return cls(region=region)

    def __repr__(self) -> str:
        fs = ", ".join(f"{k}={'None' if f is None else f.name}" for k, f in self.fitters.items())
        return f"Compensation({fs}, region={self.region})"

    def _delta(self, direction: str, xy: np.ndarray) -> np.ndarray | float:
        f = self.fitters[direction]
        return 0.0 if f is None else f.predict(xy)

    def command_from_physical(self, targets, *, extrapolate: bool = False) -> np.ndarray:
        """The commands that bring the tool to the physical targets (eq. 11).

        Parameters
        ----------
        targets : (N, 3) or (3,) array_like
            Physical target positions (x, y, z) [mm].
        extrapolate : bool
            Allow targets outside :attr:`region` (the maps are then extrapolated).

        Returns
        -------
        commands : ndarray, same shape as ``targets``
            Commanded positions [mm].

        Raises
        ------
        OutsideRegionError
            If a target's (x, y) is outside the region and ``extrapolate`` is False.
        """
        t, single = as_targets(targets)
        if not extrapolate:
            self._check_inside(t)
        xy = t[:, :2]
        out = np.empty_like(t)
        out[:, 0] = t[:, 0] + self._delta("x", xy)
        out[:, 1] = t[:, 1] + self._delta("y", xy)
        # The z map was measured at commanded x-y, so it is looked up where the
        # x-y compensation sends the tool, not at the target (eq. 11).
        out[:, 2] = t[:, 2] + self._delta("z", out[:, :2])
        return out[0] if single else out

    def deviation(self, targets, *, extrapolate: bool = False) -> np.ndarray:
        """Command minus target, ``command_from_physical(targets) - targets``.

        Parameters
        ----------
        targets : (N, 3) or (3,) array_like
            Physical target positions [mm].
        extrapolate : bool
            As for :meth:`command_from_physical`.

        Returns
        -------
        deviation : ndarray, same shape as ``targets``
            (Δx, Δy, Δz) [mm].
        """
        t, single = as_targets(targets)
        d = self.command_from_physical(t, extrapolate=extrapolate) - t
        return d[0] if single else d

    def _check_inside(self, t: np.ndarray) -> None:
        inside = self.region.contains(t[:, :2])
        if inside.all():
            return
        bad = np.flatnonzero(~inside)
        shown = ", ".join(f"#{i} (x={t[i, 0]:.6g}, y={t[i, 1]:.6g}, z={t[i, 2]:.6g})" for i in bad[:_MAX_NAMED])
        more = f" and {bad.size - _MAX_NAMED} more" if bad.size > _MAX_NAMED else ""
        raise OutsideRegionError(
            f"{bad.size} target(s) outside the calibrated region ({self.region}): {shown}{more}; "
            "the compensation there would be extrapolated; pass extrapolate=True to allow it", bad)

    # -- persistence -------------------------------------------------------

    def to_dict(self) -> dict:
        """The JSON layout of :meth:`save`."""
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "region": self.region.to_dict(),
            "fitters": {k: (None if f is None else f.to_dict()) for k, f in self.fitters.items()},
            "meta": self.meta,
        }

    def save(self, path) -> None:
        """Write the compensation as JSON, atomically.

        The text is serialised first and written to a temporary file in the
        same directory, flushed to disk and then renamed over ``path``, so an
        existing file is either replaced completely or left untouched.

        Parameters
        ----------
        path : str or os.PathLike

        Raises
        ------
        TypeError, ValueError
            If something (typically ``meta``) is not JSON-serialisable; ``path``
            is then unchanged.
        """
        write_compensation_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "<dict>") -> "Compensation":
        """Rebuild from :meth:`to_dict` output.

        Raises
        ------
        CompensationFileError
            Naming ``source`` and the offending field.
        """
        def err(msg, field=None):
            return CompensationFileError(source, msg, field)

        if not isinstance(d, dict):
            raise err(f"top level must be a JSON object, got {type(d).__name__}")
        # What the file is, before what it lacks: another kind of file or version gets a message that says so.
        if "format" in d and d["format"] != FORMAT_NAME:
            other = _OTHER_FILES.get(d["format"]) if isinstance(d["format"], str) else None
            hint = f": it is {other}" if other else ""
            raise err(f"not a pkmcal compensation file (format {d['format']!r}, expected {FORMAT_NAME!r}){hint}",
                      "format")
        for key in ("format", "version"):
            if key not in d:
                raise err(f"missing field {key!r}", key)
        if d["version"] == 2:
            raise err("is a version 2 (volumetric) compensation, and this reads single-plane (version 1) ones: "
                      "pkmcal compensate corrects G-code with it at every height, pkmcal firmware export --height H "
                      "writes one of its planes (pkmcal.volumetric.load_compensation reads both versions)", "version")
        if d["version"] != FORMAT_VERSION:
            raise err(f"unsupported format version {d['version']!r}; this pkmcal reads version {FORMAT_VERSION} "
                      "(single plane) and 2 (volumetric): a newer pkmcal wrote it, or the file was edited",
                      "version")
        for key in ("region", "fitters"):
            if key not in d:
                raise err(f"missing field {key!r}", key)
        reg = d["region"]
        if not isinstance(reg, dict):
            raise err(f"must be an object with 'center' and 'radius', got {type(reg).__name__}", "region")
        for key in ("center", "radius"):
            if key not in reg:
                raise err(f"missing field {key!r}", f"region.{key}")
        try:
            region = Region.from_dict(reg)
        except (TypeError, ValueError) as exc:
            raise err(str(exc), "region") from None
        fd = d["fitters"]
        if not isinstance(fd, dict):
            raise err(f"must be an object with keys 'x', 'y', 'z', got {type(fd).__name__}", "fitters")
        unknown = sorted(set(fd) - set(DIRECTIONS))
        if unknown:
            raise err(f"unknown direction(s) {unknown}; expected 'x', 'y', 'z'", "fitters")
        fitters = {}
        for k in DIRECTIONS:
            if fd.get(k) is None:
                fitters[k] = None
                continue
            try:
                fitters[k] = fitter_from_dict(fd[k])
            except (TypeError, ValueError, KeyError) as exc:
                raise err(str(exc), f"fitters.{k}") from None
            if not fitters[k].is_fitted:
                raise err("fitter has no fitted state", f"fitters.{k}")
        meta = d.get("meta") or {}
        if not isinstance(meta, dict):
            raise err(f"must be an object, got {type(meta).__name__}", "meta")
        return cls(**fitters, region=region, meta=meta)

    @classmethod
    def load(cls, path) -> "Compensation":
        """Read a file written by :meth:`save`.

        Parameters
        ----------
        path : str or os.PathLike

        Raises
        ------
        FileNotFoundError
            If the file does not exist.
        CompensationFileError
            (a ValueError) if the file is not JSON (with line and column), lacks
            a field, names an unknown fitting scheme or has another format version.
        """
        path = Path(path)
        return cls.from_dict(read_compensation_json(path), source=str(path))
