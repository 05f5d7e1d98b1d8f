"""From a session on disk to a Compensation, and verification: the z workflow.

Each function is one arrow of the data flow (session -> error map -> fit ->
compensation -> verification) and can be called on its own from data on disk.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pkmcal.compensation import Compensation, Region
from pkmcal.errormap import ErrorMap, default_setup, deviation_stats, z_error_map
from pkmcal.fitting import Fitter, make_fitter
from pkmcal.fitting.grid import GridFitter
from pkmcal.workflow.procedures import ZScanSettings, run_z_scan, session_grid
from pkmcal.session import Session
from pkmcal.workspace import CircularGrid

__all__ = ["load_z_map", "fit_map", "z_compensation", "region_of", "verify_z", "table2_rows", "fit_xy", "load_verification",
           "xyz_compensation", "load_xy_maps", "verify_xy"]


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


# Schemes that model the machine: they are told which direction they fit and at which height.
_MODEL_SCHEMES = ("model", "hybrid")


def _scheme_kwargs(scheme, direction: str, emap: ErrorMap, kwargs: dict) -> dict:
    if scheme not in _MODEL_SCHEMES:
        return kwargs
    if "geometry" not in kwargs:
        raise ValueError(f"scheme {scheme!r} identifies the machine's geometry: pass geometry=<the controller's "
                         "nominal DeltaGeometry> (e.g. the machine spec's nominal geometry)")
    out = {"direction": direction, **kwargs}
    out.setdefault("z", float(np.nanmean(emap.points[:, 2])))
    return out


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
    fitter = (make_fitter(scheme, **_scheme_kwargs(scheme, emap.direction, emap, kwargs))
              if isinstance(scheme, str) else scheme)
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


def table2_rows(emap: ErrorMap, stage: str, scheme: str, setup: str | None = None) -> dict:
    """One Table II row (setup, direction, stage, scheme, mean_abs, max_abs, points).

    ``setup`` defaults to the indicator for z and the camera-laser setup for x and y;
    pass ``"engraving"`` for maps from an engraved sheet.
    """
    return {"setup": setup or default_setup(emap.direction), "direction": emap.direction, "stage": stage,
            "scheme": scheme,
            **deviation_stats(emap.deviation[emap.usable])}


def fit_xy(emap_x: ErrorMap, emap_y: ErrorMap, scheme: str = "cubic", *, iterations: int = 30,
           **kwargs) -> tuple[Fitter, Fitter]:
    """Fit the inverse map f_c in x and y: physical target -> Delta x^d, Delta y^d.

    Scattered schemes (the polynomials, as in the paper) are fitted by least
    squares directly on the measured physical positions r^p_i with values
    r^d_i - r^p_i. Grid schemes need their data on the lattice, which the
    physical positions are not: they interpolate the *forward* error
    e(r^d) = r^p - r^d on the commanded lattice, invert it at every lattice node
    t by the fixed-point iteration r <- t - e(r) (it converges because the
    error's gradient is far below 1), and interpolate the inverse deviation
    r - t on the lattice.

    Returns
    -------
    (Fitter for Delta x, Fitter for Delta y)
    """
    if emap_x.physical is None:
        raise ValueError("the x-y error maps carry no physical positions; build them with xy_error_maps")
    ok = emap_x.usable & emap_y.usable
    if not ok.any():
        raise ValueError("the x-y error maps have no usable point to fit")
    cmd = emap_x.points[ok, :2]
    phys = emap_x.physical[ok, :2]
    dev = np.column_stack([emap_x.deviation[ok], emap_y.deviation[ok]])
    kx = _scheme_kwargs(scheme, "x", emap_x, kwargs)
    ky = _scheme_kwargs(scheme, "y", emap_y, kwargs)
    probe = make_fitter(scheme, **kx)
    if not isinstance(probe, GridFitter):
        fx = probe.fit(phys, dev[:, 0])
        fy = make_fitter(scheme, **ky).fit(phys, dev[:, 1])
        return fx, fy
    ex = probe.fit(cmd, -dev[:, 0])
    ey = make_fitter(scheme, **kwargs).fit(cmd, -dev[:, 1])
    r = cmd.copy()
    for _ in range(iterations):
        nxt = cmd - np.column_stack([ex.predict(r), ey.predict(r)])
        step = np.max(np.abs(nxt - r))
        r = nxt
        if step < 1e-9:
            break
    inv = r - cmd
    fx = make_fitter(scheme, **kwargs).fit(cmd, inv[:, 0])
    fy = make_fitter(scheme, **kwargs).fit(cmd, inv[:, 1])
    return fx, fy


def xyz_compensation(emap_x: ErrorMap, emap_y: ErrorMap, emap_z: ErrorMap | None, xy_scheme: str = "cubic",
                     z_scheme: str | None = None, **kwargs) -> Compensation:
    """The full compensation of eq. 11: x and y fitted to the x-y maps, z to the z map.

    ``z_scheme`` defaults to ``xy_scheme``. The region is the x-y grid's circle.
    """
    fx, fy = fit_xy(emap_x, emap_y, xy_scheme, **kwargs)
    zs = z_scheme or xy_scheme
    fz = fit_map(emap_z, zs, **(kwargs if zs in _MODEL_SCHEMES else {})) if emap_z is not None else None
    meta = {"x_scheme": fx.name, "y_scheme": fy.name, "z_scheme": fz.name if fz is not None else None,
            "xy_session": emap_x.meta.get("session"),
            "z_session": emap_z.meta.get("session") if emap_z is not None else None}
    return Compensation(x=fx, y=fy, z=fz, region=region_of(emap_x), meta=meta)


def load_xy_maps(session_path, *, square: float = 10.0, board_scale=(1.0, 1.0), intrinsics=None,
                 detector: str = "opencv", locator: str = "weighted", image_axes: str = "x+y-",
                 reprocess: bool = False, executor=None, exclude=(), progress: bool = True, positions_path=None):
    """Process (or re-read) an x-y session and build its Delta x^d and Delta y^d maps.

    The image processing results are kept in the session (``xy_results.csv``);
    they are reused unless ``reprocess=True``. ``exclude`` lists grid points
    the user flagged in the image review: they are left out of the maps.
    ``board_scale`` is the print scale per axis from the board's rulers.
    ``positions_path`` (e.g. ``<session>/xy_positions.csv``) receives the
    absolute board and machine position of every reading; by default nothing
    is written, so reading a recorded session never changes it.

    Returns
    -------
    (ErrorMap x, ErrorMap y, RigidTransform board -> machine)
    """
    from pkmcal.workflow.xyprocess import RESULTS_FILE, load_xy_results, process_xy_session, xy_error_maps

    session = Session.load(session_path)
    grid = session_grid(session)
    if reprocess or not (Path(session_path) / RESULTS_FILE).is_file():
        results = process_xy_session(session_path, intrinsics=intrinsics, square=square, detector=detector,
                                     locator=locator, image_axes=image_axes, executor=executor,
                                     progress=progress)
    else:
        results = load_xy_results(session_path)
    meta = {"session": str(Path(session_path)), "kind": session.metadata.get("kind"),
            "measurement_time_s": session.metadata.get("info", {}).get("measurement_time_s"),
            "detector": detector, "locator": locator}
    return xy_error_maps(results, grid, square=square, board_scale=board_scale, exclude=exclude, meta=meta,
                         positions_path=positions_path)


def load_verification(run_folder, scheme: str, *, intrinsics=None, square: float = 10.0,
                      board_scale=(1.0, 1.0)) -> tuple[ErrorMap, ErrorMap, ErrorMap, object]:
    """The verification maps of one scheme recorded in a run folder of notebook 06.

    Notebook 06 writes one z session ``<scheme>`` and one x-y session ``xy_<scheme>`` per
    scheme into its run folder; this reads them back without touching the machine.

    Returns
    -------
    (z ErrorMap, x ErrorMap, y ErrorMap, RigidTransform of the x-y datum)

    Raises
    ------
    FileNotFoundError
        A session of the scheme is missing (the message names it).
    """
    folder = Path(run_folder)
    zs, xs = folder / scheme, folder / f"xy_{scheme}"
    for s in (zs, xs):
        if not s.is_dir():
            raise FileNotFoundError(f"{s} not found: {folder} must be a run folder of notebook 06 that verified the "
                                    f"scheme {scheme!r} (sessions '{scheme}' and 'xy_{scheme}')")
    ex, ey, datum = load_xy_maps(xs, intrinsics=intrinsics, square=square, board_scale=board_scale,
                                 reprocess=False, progress=False)
    return load_z_map(zs), ex, ey, datum


def verify_xy(rig, compensation, grid: CircularGrid, session_path, *, cycles: int = 1, square: float = 10.0,
              board_scale=(1.0, 1.0), intrinsics=None, detector: str = "opencv", locator: str = "weighted", image_axes: str = "x+y-",
              keep_images: bool = True, executor=None, resume: bool = False, progress: bool = True):
    """Re-measure x and y on ``grid`` with ``compensation`` applied and process the images.

    ``keep_images=False`` deletes the PNG files once they are processed (the
    records and the results table stay): a 2.5 mm verification grid is 8161
    image pairs, about 5 GB.

    Returns
    -------
    (ErrorMap x, ErrorMap y, RigidTransform)
    """
    import shutil

    from pkmcal.workflow.procedures import run_xy_scan

    run_xy_scan(rig, session_path, grid, cycles=cycles, directions="alternate", compensation=compensation,
                resume=resume, progress=progress, kind="xy-verification")
    maps = load_xy_maps(session_path, square=square, board_scale=board_scale, intrinsics=intrinsics,
                        detector=detector, locator=locator, image_axes=image_axes, reprocess=True,
                        executor=executor, progress=progress,
                        positions_path=Path(session_path) / "xy_positions.csv")
    if not keep_images:
        shutil.rmtree(Path(session_path) / "images", ignore_errors=True)
    return maps
