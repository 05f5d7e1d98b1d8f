"""From a session on disk to a Compensation, and verification: the z workflow.

Each function is one arrow of the data flow (session -> error map -> fit ->
compensation -> verification) and can be called on its own from data on disk.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .compensation import Compensation, Region
from .errormap import ErrorMap, deviation_stats, z_error_map
from .fitting import Fitter, make_fitter
from .procedures import ZScanSettings, run_z_scan, session_grid
from .session import Session
from .workspace import CircularGrid

__all__ = ["load_z_map", "fit_map", "z_compensation", "region_of", "verify_z", "table2_rows"]


def load_z_map(session_path, **kwargs) -> ErrorMap:
    """Read a z session folder and aggregate it into the Delta z^d error map.

    Keyword arguments go to :func:`pkmcal.errormap.z_error_map`.
    """
    session = Session.load(session_path)
    grid = session_grid(session)
    meta = {"session": str(Path(session_path)), "grid": grid.to_dict(),
            "kind": session.metadata.get("kind"),
            "measurement_time_s": session.metadata.get("info", {}).get("measurement_time_s")}
    return z_error_map(session.records(), grid.points, meta=meta, **kwargs)


def fit_map(emap: ErrorMap, scheme: str | Fitter = "cubic", **kwargs) -> Fitter:
    """Fit the inverse map f_m^-1 of one direction as a deviation Delta^d(x, y).

    The paper fits the commanded position as a function of the position
    (eq. 9); fitting the deviation is the same least-squares problem (the
    identity is in every scheme's span) and better conditioned.

    Parameters
    ----------
    emap : ErrorMap
        Only its usable points are fitted (missing and excluded ones are left out).
    scheme : str or Fitter
        A scheme name (``"cubic"``, ``"bilinear"``, ``"bicubic"``, ``"poly"``) or
        an unfitted Fitter.
    """
    fitter = make_fitter(scheme, **kwargs) if isinstance(scheme, str) else scheme
    ok = emap.usable
    if not ok.any():
        raise ValueError(f"the {emap.direction} error map has no usable point to fit")
    return fitter.fit(emap.points[ok, :2], emap.deviation[ok])


def region_of(emap_or_grid) -> Region:
    """The calibrated region: the circle of the grid the map was measured on."""
    if isinstance(emap_or_grid, CircularGrid):
        g = emap_or_grid
    else:
        g = CircularGrid.from_dict(emap_or_grid.meta["grid"]) if "grid" in emap_or_grid.meta else None
        if g is None:
            xy = emap_or_grid.points[:, :2]
            return Region(center=(0.0, 0.0), radius=float(np.max(np.linalg.norm(xy, axis=1))))
    return Region(center=tuple(g.center), radius=float(g.radius))


def z_compensation(emap: ErrorMap, scheme: str | Fitter = "cubic", **kwargs) -> Compensation:
    """A Compensation whose z direction is fitted to ``emap`` (x and y identity)."""
    fitter = fit_map(emap, scheme, **kwargs)
    return Compensation(z=fitter, region=region_of(emap),
                        meta={"z_scheme": fitter.name, "z_session": emap.meta.get("session")})


def verify_z(rig, compensation, grid: CircularGrid, session_path, *, cycles: int = 1,
             settings: ZScanSettings | None = None, resume: bool = False, progress: bool = True) -> ErrorMap:
    """Re-measure z on ``grid`` with ``compensation`` applied (the paper's section 3.3).

    Returns the verification error map, Delta-hat z^d (Figure 7, Table II "after").
    ``compensation=None`` measures the machine as it is.
    """
    run_z_scan(rig, session_path, grid, cycles=cycles, directions="alternate", settings=settings,
               compensation=compensation, resume=resume, progress=progress, kind="z-verification")
    return load_z_map(session_path)


def table2_rows(emap: ErrorMap, stage: str, scheme: str) -> dict:
    """One Table II row (direction, stage, scheme, mean_abs, max_abs, points)."""
    return {"direction": emap.direction, "stage": stage, "scheme": scheme,
            **deviation_stats(emap.deviation[emap.usable])}
