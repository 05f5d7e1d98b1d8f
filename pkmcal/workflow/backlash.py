"""Backlash from an x-y session: each reading's carriage directions, and the lost motion fitted from them.

The x-y scan stops at every grid point once per cycle, forward and reverse (the paper's 3 + 3);
the session's records are the path, in order. The commands the controller got are the grid
points through the compensation that was active during the scan (the z calibration, which the
session names by its hash in ``identity.compensation``); their inverse kinematics gives each
carriage's direction at every reading (:func:`pkmcal.fitting.backlash.carriage_directions`:
the first stop after homing is approached from above). The processed readings
(``xy_results.csv``) are put in the machine frame by the same unwrapping and rigid datum as the
error maps (:func:`pkmcal.workflow.xyprocess.xy_error_maps`), and
:func:`pkmcal.fitting.backlash.fit_backlash` fits the lost motion from their direction-split
differences.

A z session cannot give it: the z scan feeds down onto the table at every point, so its carriages
always arrive from above (its map is at directions (-1, -1, -1), which the correction keeps).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from pkmcal.fitting.backlash import (HOW_TO_MEASURE, Backlash, BacklashError, BacklashFit, carriage_directions,
                                     fit_backlash, position_jacobian)
from pkmcal.kinematics import DeltaGeometry, carriages_from_position
from pkmcal.errormap import ErrorMap
from pkmcal.session import Session
from pkmcal.workflow.procedures import session_grid
from pkmcal.workflow.xyprocess import load_xy_results, xy_error_maps
from pkmcal.workspace import CircularGrid

__all__ = ["reading_directions", "identify_backlash", "session_backlash", "session_geometry", "mid_backlash_maps"]


def reading_directions(results: pd.DataFrame, grid: CircularGrid, geometry: DeltaGeometry, *,
                       compensation=None) -> tuple[np.ndarray, np.ndarray]:
    """The commands and each carriage's direction at every reading of an x-y results table.

    Parameters
    ----------
    results : DataFrame
        One row per stop, in the order of the path (``cycle``, ``seq``), with ``point``: the
        table of :func:`pkmcal.workflow.xyprocess.process_xy_session` (or the direct model's).
    grid : CircularGrid
    geometry : DeltaGeometry
        The controller's geometry.
    compensation : Compensation, optional
        The compensation the scan ran with (the z calibration): the commands are its commands
        for the grid points.

    Returns
    -------
    commands : (N, 3) ndarray [mm]
    directions : (N, 3) ndarray of +1 / -1
    """
    pts = grid.points[results["point"].to_numpy(int)]
    if compensation is not None:
        cmds = np.asarray(compensation.command_from_physical(pts, extrapolate=True), dtype=float)
    else:
        cmds = pts.copy()
    return cmds, carriage_directions(geometry, cmds, start=None, start_directions=(-1.0, -1.0, -1.0))


def identify_backlash(results: pd.DataFrame, grid: CircularGrid, geometry: DeltaGeometry, *, compensation=None,
                      square: float = 10.0, board_scale=(1.0, 1.0), height_slope: bool = False,
                      meta: dict | None = None) -> tuple[Backlash, BacklashFit, pd.DataFrame]:
    """Each carriage's lost motion from an x-y results table.

    Parameters
    ----------
    results : DataFrame
        The processed readings in path order (:func:`reading_directions`).
    grid : CircularGrid
    geometry : DeltaGeometry
        The controller's geometry.
    compensation : Compensation, optional
        Active during the scan (the z calibration).
    square, board_scale : as :func:`pkmcal.workflow.xyprocess.xy_error_maps`.
    height_slope : bool
        Fit b_i linearly in the carriage height too.
    meta : dict, optional
        Added to the Backlash's ``meta``.

    Returns
    -------
    (Backlash, BacklashFit, DataFrame)
        The estimate (checked: negative or > 1 mm refused naming the carriage), the fit, and the
        per-reading table: ``point, cycle, seq, machine_x, machine_y, flag``, the commands
        ``cmd_x, cmd_y, cmd_z`` and the directions ``dir_a, dir_b, dir_c``.

    Raises
    ------
    BacklashError
        The readings do not approach the points from both sides (no reverse cycles), or an
        estimate is out of range.
    """
    r = results.sort_values(["cycle", "seq"], kind="stable").reset_index(drop=True)
    if r["direction"].astype(str).nunique() < 2 and r["cycle"].nunique() < 2:
        raise BacklashError("the backlash cannot be identified from a session with one cycle and no reverse "
                            "cycle: every grid point was approached once, from one side; " + HOW_TO_MEASURE)
    cmds, dirs = reading_directions(r, grid, geometry, compensation=compensation)
    with tempfile.TemporaryDirectory(prefix="pkmcal-backlash-") as tmp:
        table_path = Path(tmp) / "positions.csv"
        xy_error_maps(r, grid, square=square, board_scale=board_scale, positions_path=table_path)
        table = pd.read_csv(table_path, keep_default_na=False, na_values={"machine_x": [""], "machine_y": [""]})
    phys = table[["machine_x", "machine_y"]].to_numpy(float)
    good = (table["flag"].astype(str) == "").to_numpy() & np.isfinite(phys).all(axis=1)
    q = carriages_from_position(geometry, cmds)
    J = position_jacobian(geometry, q)[:, :2, :]
    point = r["point"].to_numpy(int)
    fit = fit_backlash(point[good], phys[good], dirs[good], J[good], carriages=q[good], height_slope=height_slope)
    m = {"reverse_cycles": int((r["direction"].astype(str) == "reverse").groupby(r["cycle"]).any().sum()),
         "cycles": int(r["cycle"].nunique())}
    m.update(meta or {})
    out = pd.DataFrame({"point": point, "cycle": r["cycle"], "seq": r["seq"], "machine_x": phys[:, 0],
                        "machine_y": phys[:, 1], "flag": table["flag"].astype(str),
                        "cmd_x": cmds[:, 0], "cmd_y": cmds[:, 1], "cmd_z": cmds[:, 2],
                        "dir_a": dirs[:, 0], "dir_b": dirs[:, 1], "dir_c": dirs[:, 2]})
    return fit.backlash(geometry, meta=m), fit, out


def session_geometry(session: Session) -> DeltaGeometry | None:
    """The controller's geometry a simulated session was measured with (its fingerprint's
    ``machine_spec.nominal``), or None (a real rig: the geometry is the user's to give)."""
    spec = session.metadata.get("fingerprint", {}).get("machine_spec")
    nominal = spec.get("nominal") if isinstance(spec, dict) else None
    if not isinstance(nominal, dict):
        return None
    return DeltaGeometry(**nominal)


def _identity_hash(comp) -> str:
    # The same hash as the scan wrote (pkmcal.workflow.procedures: identity.compensation.sha256).
    text = json.dumps(comp.to_dict(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def session_backlash(session_path, *, compensation=None, geometry: DeltaGeometry | None = None,
                     square: float = 10.0, board_scale=(1.0, 1.0), height_slope: bool = False,
                     ignore_compensation: bool = False) -> tuple[Backlash, BacklashFit, pd.DataFrame]:
    """:func:`identify_backlash` of a processed x-y session folder.

    Parameters
    ----------
    session_path : path
        The x-y session (processed: ``xy_results.csv``).
    compensation : Compensation, optional
        The compensation the scan ran with; required when the session names one
        (``identity.compensation``), and checked against its hash.
    geometry : DeltaGeometry, optional
        The controller's geometry; default the simulated session's nominal one.
    ignore_compensation : bool
        Take the grid points as the commands although the session ran through a compensation
        (its corrections change the directions only where a carriage barely moves).

    Raises
    ------
    BacklashError
        No reverse cycles, a compensation missing or another than the session's, or no geometry.
    """
    path = Path(session_path)
    session = Session.load(path)
    if session.metadata.get("kind") != "xy" and session.metadata.get("identity", {}).get("procedure") != "xy-scan":
        raise BacklashError(f"{path}: not an x-y session (kind {session.metadata.get('kind')!r}): the backlash is "
                            "identified from the x-y scan's forward and reverse cycles. A z session feeds down "
                            "onto the table at every point, so its carriages always arrive from above; "
                            + HOW_TO_MEASURE)
    ident = session.metadata.get("identity", {})
    if ident.get("directions") not in (None, "blocks", "alternate") or int(ident.get("cycles", 2)) < 2:
        raise BacklashError(f"{path}: the backlash cannot be identified from this session: it has "
                            f"{ident.get('cycles')} cycle(s) with directions {ident.get('directions')!r}, so no "
                            "point was approached from both sides; " + HOW_TO_MEASURE)
    named = ident.get("compensation")
    if named is not None and not ignore_compensation:
        if compensation is None:
            raise BacklashError(f"{path}: the scan ran through the compensation {named.get('name')!r} "
                                f"(metadata.json, identity.compensation): give the same compensation file "
                                "(pkmcal backlash --compensation FILE, compensation= in Python; pkmcal demo writes "
                                "it as xy_scan_z_compensation.json), because the commands the machine got decide "
                                "the carriages' directions, or take the grid points as the commands "
                                "(--ignore-compensation, ignore_compensation=True)")
        if named.get("sha256") and _identity_hash(compensation) != named["sha256"]:
            raise BacklashError(f"{path}: the compensation given is not the one the scan ran with (its sha256 "
                                f"differs from identity.compensation.sha256 = {named['sha256'][:12]}...); give the "
                                f"compensation file the x-y scan was run with ({named.get('name')!r}; pkmcal demo "
                                "writes it as xy_scan_z_compensation.json)")
    if ignore_compensation:
        compensation = None
    geometry = geometry if geometry is not None else session_geometry(session)
    if geometry is None:
        raise BacklashError(f"{path}: the session does not say the controller's geometry (a real rig): give it "
                            "(delta radius, rod lengths, tower angles as the firmware holds them)")
    results = load_xy_results(path)
    return identify_backlash(results, session_grid(session), geometry, compensation=compensation, square=square,
                             board_scale=board_scale, height_slope=height_slope,
                             meta={"session": str(path), "compensation": named})


def mid_backlash_maps(emap_x: ErrorMap, emap_y: ErrorMap, readings: pd.DataFrame,
                      backlash: Backlash) -> tuple[ErrorMap, ErrorMap]:
    """The x and y error maps moved to the mid-backlash position at every point.

    A point's mean over the cycles is at mid-backlash only where each carriage arrived as often
    from above as from below. Where a carriage turns on the path (the row ends, the top of its
    travel along a row), the forward and the reverse pass both arrive from one side, and the mean
    holds J(q) diag(d) b / 2 of the take-up. With the identified ``backlash`` that part is taken out of
    every reading, so the maps (and the compensation fitted from them) are at mid-backlash
    everywhere, as :mod:`pkmcal.backlash` assumes.

    Parameters
    ----------
    emap_x, emap_y : ErrorMap
        The maps of :func:`pkmcal.workflow.xyprocess.xy_error_maps` (one per axis).
    readings : DataFrame
        The per-reading table of :func:`identify_backlash` (``point``, ``flag``, ``cmd_*``, ``dir_*``).
    backlash : Backlash

    Returns
    -------
    (ErrorMap x, ErrorMap y)
        Copies with ``deviation`` and ``physical`` moved; ``meta["mid_backlash"]`` records the
        backlash used and the largest shift [mm].
    """
    g = backlash.geometry
    cmds = readings[["cmd_x", "cmd_y", "cmd_z"]].to_numpy(float)
    dirs = readings[["dir_a", "dir_b", "dir_c"]].to_numpy(float)
    good = (readings["flag"].astype(str) == "").to_numpy()
    q = carriages_from_position(g, cmds)
    J = position_jacobian(g, q)[:, :2, :]
    offset = -0.5 * np.einsum("nki,ni->nk", J, dirs * backlash.at(q))        # reading - mid [mm]
    point = readings["point"].to_numpy(int)
    n = len(emap_x.points)
    count = np.bincount(point[good], minlength=n).astype(float)
    shift = np.zeros((n, 2))
    for k in range(2):
        shift[:, k] = np.bincount(point[good], weights=offset[good, k], minlength=n) / np.maximum(count, 1.0)
    out = []
    for k, m in enumerate((emap_x, emap_y)):
        physical = None if m.physical is None else m.physical.copy()
        if physical is not None:
            physical[:, k] -= shift[:, k]
        meta = dict(m.meta, mid_backlash={"values": backlash.values.tolist(),
                                          "largest_shift_mm": float(np.abs(shift[:, k]).max())})
        out.append(dataclasses.replace(m, deviation=m.deviation + shift[:, k], physical=physical, meta=meta))
    return out[0], out[1]
