"""Batch processing of an x-y session: the stored images -> spot positions -> x and y error maps.

Processing is separate from measuring: the raw session (records + PNG images)
is the record, and this step can be re-run with another detector or locator
without touching the machine. It runs in parallel over all cores through a
``concurrent.futures.Executor`` that the caller may pass in (a process pool by
default; a ``dask.distributed`` client's ``get_executor()`` works the same way).

Every image pair gives one row of the results table; a pair that cannot be
measured (no board, dark or saturated image, spot outside the view, wrong size,
corrupt PNG) is flagged with the reason and left out of the fit, and the batch
goes on. A record that names an image outside the session folder (an absolute
path, ``..``, a symbolic link out of it) is not an image problem but a damaged
session: the batch is refused before any image is opened, naming the line.
"""

from __future__ import annotations

import os
import re
import stat
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from pkmcal.common.atomic import atomic_write
from pkmcal.common.images import read_image
from pkmcal.errormap import ErrorMap, robust_keep
from pkmcal.session import OutsideSessionError, Session, record_line, session_file
from pkmcal.vision.corners import DetectionFailure
from pkmcal.vision.datum import RigidTransform, UnwrapResult, fit_rigid, unwrap_squares
from pkmcal.vision.intrinsics import Intrinsics
from pkmcal.vision.measure import measure_point
from pkmcal.workflow.procedures import SCAN_KEY
from pkmcal.workspace import CircularGrid

__all__ = ["RESULT_COLUMNS", "process_xy_session", "process_pair", "xy_error_maps", "load_xy_results"]

RESULT_COLUMNS = ["point", "cycle", "direction", "seq", "x", "y", "z", "frac_u", "frac_v", "square_white",
                  "n_corners", "reproj_rms_px", "spot_peak", "spot_saturated_px", "detector", "locator",
                  "flag", "reason"]
RESULTS_FILE = "xy_results.csv"


def process_pair(root: str, row: dict, options: dict) -> dict:
    """Measure one stored image pair; never raises for a bad image (flags it).

    Parameters
    ----------
    root : session folder; row : the session record; options : measure_point
        keyword arguments plus ``intrinsics`` (Intrinsics, its dict or None) and ``expected_shape``.

    Raises
    ------
    pkmcal.session.OutsideSessionError
        The record names an image outside the session folder (nothing is opened).
    """
    return _measure_pair(root, row, options, checked=False)


def _measure_pair(root: str, row: dict, options: dict, checked: bool) -> dict:
    """:func:`process_pair`; ``checked``: the record's image names were checked to stay inside the
    session (:func:`_check_image_names`), so they are not resolved again here."""

    out = {k: row[k] for k in ("point", "cycle", "direction", "seq", "x", "y", "z")}
    out.update({"frac_u": np.nan, "frac_v": np.nan, "square_white": "", "n_corners": 0, "reproj_rms_px": np.nan,
                "spot_peak": np.nan, "spot_saturated_px": 0, "detector": options.get("detector", ""),
                "locator": options.get("locator", ""), "flag": "", "reason": ""})
    imgs = []
    for key in ("laser_png", "led_png"):
        name = row[key]
        if not isinstance(name, str) or not name:
            out.update(flag="corrupt_image", reason=f"{key}: the record names no image")
            return out
        img = read_image(Path(root) / name if checked else session_file(root, name, column=key))
        if img is None:
            out.update(flag="corrupt_image", reason=f"{row[key]}: missing, empty or not a readable PNG")
            return out
        if img.ndim == 3 and img.shape[2] in (1, 2):
            img = img[..., 0]  # grey (+ alpha); colour (BGR[A]) goes to measure_point's grey conversion,
            # the one the camera driver applies to a colour camera's frames
        imgs.append(img)
    opts = dict(options)
    intr = opts.pop("intrinsics", None)
    if isinstance(intr, dict):
        intr = Intrinsics.from_dict(intr)
    try:
        m = measure_point(imgs[0], imgs[1], intrinsics=intr, **opts)
    except DetectionFailure as exc:
        out.update(flag=exc.reason, reason=f"{row['laser_png']}: {exc}")
        return out
    out.update(frac_u=float(m.fraction[0]), frac_v=float(m.fraction[1]), square_white=bool(m.square_is_white),
               n_corners=int(m.n_corners), reproj_rms_px=float(m.reproj_rms_px),
               spot_peak=float(m.quality.get("spot_peak", np.nan)),
               spot_saturated_px=int(m.quality.get("spot_saturated_px", 0)))
    return out


def _chunks(items, size):
    for i in range(0, len(items), size):
        yield items[i:i + size]


def _worker_options(options: dict) -> dict:
    # The intrinsics built once per batch or chunk, not once per pair (0.2 ms a pair).
    opts = dict(options)
    if isinstance(opts.get("intrinsics"), dict):
        opts["intrinsics"] = Intrinsics.from_dict(opts["intrinsics"])
    return opts


def _process_chunk(root: str, rows: list, options: dict) -> list:
    # The image names were checked by process_xy_session before any worker started.
    opts = _worker_options(options)
    return [_measure_pair(root, r, opts, checked=True) for r in rows]


#: A file name that cannot climb, be absolute or hold a separator: with a checked folder and no
#: symbolic link of its own, it stays inside the session.
_PLAIN_NAME = re.compile(r"[A-Za-z0-9_.\-]+")


def _check_image_names(session: Session, records) -> None:
    """Every image name of the records checked to stay inside the session, as ``session.file`` checks.

    ``session.file`` resolves every part of every path (some 175 us a name, 0.7 s for the 4106
    images of a 2053-point cycle, before any worker could start). The images of a session lie
    in a few folders: each folder is checked once with ``session.file``, and a plain file name
    in a checked folder is inside when the file is not itself a symbolic link (one ``lstat``);
    any other name, and every name that fails, goes to ``session.file``, which raises the
    error naming the line and the column.
    """
    folders: dict[str, bool] = {}
    for i, names in enumerate(zip(records["laser_png"], records["led_png"])):
        for column, name in zip(("laser_png", "led_png"), names):
            if not isinstance(name, str) or not name:
                continue
            parent, _, base = name.rpartition("/")
            fast = bool(parent) and base not in (".", "..") and _PLAIN_NAME.fullmatch(base) is not None
            if fast:
                if parent not in folders:
                    try:
                        session.file(parent)
                        folders[parent] = True
                    except OutsideSessionError:
                        folders[parent] = False
                fast = folders[parent]
            if fast:
                try:
                    fast = not stat.S_ISLNK(os.lstat(session.path / name).st_mode)
                except OSError:
                    pass  # a missing file cannot lead out; processing flags it
            if not fast:
                session.file(name, line=record_line(i), column=column)


def process_xy_session(session_path, *, intrinsics=None, square: float = 10.0, detector: str = "opencv",
                       locator: str = "weighted", image_axes: str = "x+y-", executor: Executor | None = None,
                       workers: int | None = None, chunk: int = 32, progress: bool = True,
                       write: bool = True) -> pd.DataFrame:
    """Process every image pair of an x-y session.

    Parameters
    ----------
    session_path : path of the x-y session folder
    intrinsics : Intrinsics or None
        Camera intrinsics; corner and spot pixels are undistorted with them.
    square : float
        The board's square side [mm] (ground truth, corrected for print scale
        if the rulers were measured).
    detector, locator : str
        ``"opencv"`` or ``"paper"``; ``"weighted"`` or ``"threshold"``.
    executor : concurrent.futures.Executor, optional
        Where the work runs; default a process pool with ``workers`` processes
        (default: all cores).
    write : bool
        Write the table into the session as ``xy_results.csv`` (atomic).

    Returns
    -------
    DataFrame
        One row per image pair, columns ``RESULT_COLUMNS``.

    Raises
    ------
    pkmcal.session.OutsideSessionError
        A record names an image outside the session folder; nothing is processed.
    pkmcal.session.DuplicateRecordError
        Two records of the session are the same stop.
    """
    session = Session.load(session_path, key=SCAN_KEY)
    records = session.records()
    _check_image_names(session, records)
    shape = (int(session.metadata["identity"]["camera"]["height"]),
             int(session.metadata["identity"]["camera"]["width"]))
    options = {"square": float(square), "detector": detector, "locator": locator, "image_axes": image_axes,
               "expected_shape": shape,
               "intrinsics": intrinsics.to_dict() if hasattr(intrinsics, "to_dict") else intrinsics}
    rows = records.to_dict("records")
    root = str(Path(session_path))
    results = []
    own = executor is None
    bar = tqdm(total=len(rows), disable=not progress, desc="x-y images", unit="pt")
    if rows:
        # The first pair here, before any worker starts: it loads the compiled kernels
        # (numba's cache) once, and worker processes forked from this one inherit them
        # instead of each loading them again (seconds on a busy machine).
        results.append(_process_chunk(root, rows[:1], options)[0])
        bar.update(1)
    rest = rows[1:]
    if own:
        n = workers or os.cpu_count() or 1
        executor = ProcessPoolExecutor(max_workers=n) if n > 1 and len(rest) > chunk else None
    try:
        if executor is None:
            opts = _worker_options(options)
            for r in rest:
                results.append(_measure_pair(root, r, opts, checked=True))
                bar.update(1)
        else:
            futures = [executor.submit(_process_chunk, root, c, options) for c in _chunks(rest, chunk)]
            for f in as_completed(futures):
                part = f.result()
                results += part
                bar.update(len(part))
        bar.close()
    finally:
        if own and executor is not None:
            executor.shutdown()
    df = pd.DataFrame(results, columns=RESULT_COLUMNS).sort_values(["cycle", "seq"]).reset_index(drop=True)
    if write:
        atomic_write(Path(session_path) / RESULTS_FILE, df.to_csv(index=False, float_format="%.9g"))
    return df


def load_xy_results(session_path) -> pd.DataFrame:
    """The results table written by :func:`process_xy_session`."""
    path = Path(session_path) / RESULTS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: process the session first (process_xy_session)")
    text_cols = ("direction", "flag", "reason", "square_white", "detector", "locator")
    na = {c: ["", "nan", "NaN"] for c in RESULT_COLUMNS if c not in text_cols}
    df = pd.read_csv(path, keep_default_na=False, na_values=na, dtype={c: str for c in text_cols})
    return df


def _unwrap_on_datum(commanded_xy: np.ndarray, frac: np.ndarray, reference_xy: np.ndarray, datum: RigidTransform,
                     square: float, scale: np.ndarray, margin: float = 0.15) -> UnwrapResult:
    """Each spot's square from where ``datum`` says it should be, for a session on a board whose frame
    is already known (another plane's: :mod:`pkmcal.workflow.planes`).

    The prediction is ``reference_xy`` (the spot's position on the lowest plane; the commanded position
    where that is missing) in the datum's board frame; the uniform part of the difference (the lean,
    up to half a square) is taken out by its circular mean over all spots, so only the change of the
    error between the planes, less the lean, must stay below half a square. Board coordinates are
    multiplied by ``scale`` (the print scale), as the datum's are.
    """
    cmd = np.asarray(commanded_xy, dtype=float)
    ref = np.where(np.isfinite(reference_xy), reference_xy, cmd)
    n = len(cmd)
    flags = np.full(n, "", dtype=object)
    ok = np.isfinite(frac).all(axis=1)
    flags[~ok] = "not measured"
    if ok.sum() < 3:
        raise ValueError(f"only {int(ok.sum())} measured point(s): the datum needs at least 3")
    pred = datum.board_from_machine(ref) / scale                      # nominal board mm
    r = (pred - frac) / square
    ang = 2 * np.pi * r[ok]
    shift = np.arctan2(np.sin(ang).mean(axis=0), np.cos(ang).mean(axis=0)) / (2 * np.pi)
    index = np.zeros((n, 2), dtype=int)
    index[ok] = np.round(r[ok] - shift).astype(int)
    board = np.full((n, 2), np.nan)
    board[ok] = (index[ok] * square + frac[ok]) * scale
    off = np.abs(r - shift - index)
    flags[ok & (off > 0.5 - margin).any(axis=1)] = "ambiguous square"
    return UnwrapResult(board, index, flags, datum)


def xy_error_maps(results: pd.DataFrame, grid: CircularGrid, *, square: float = 10.0,
                  board_scale=(1.0, 1.0), rotation_guess: float = 0.0, outlier_k: float = 5.0,
                  outlier_floor: float = 0.01, exclude=(), meta: dict | None = None,
                  positions_path=None, datum: RigidTransform | None = None,
                  reference=None) -> tuple[ErrorMap, ErrorMap, RigidTransform]:
    """The Delta x^d and Delta y^d maps (eq. 10) from a processed x-y session.

    Each measured spot is put on the board (its square from the commanded
    position, :func:`pkmcal.vision.datum.unwrap_squares`), the board frame is
    aligned to the machine frame (rigid, least squares over all points), and
    the physical position r^p = T(b) is averaged per grid point over cycles.
    The deviation is Delta r^d = r^d - r^p, the correction to add to a command.
    The maps also carry the physical positions (``ErrorMap.physical``), the
    inputs of the paper's fit of f_c (physical -> command).

    Parameters
    ----------
    square : the board's nominal square side [mm]
    board_scale : (sx, sy) print scale of the board, printed / nominal, from the
        100 mm rulers (``pkmcal board --check``): board coordinates are multiplied
        by it, so a shrunk print does not become a machine error.
    exclude : grid point indices to leave out (flagged in the image review)
    positions_path : path, optional
        Where to write the per-reading table (point, cycle, board u and v,
        machine x and y, flag), e.g. ``xy_positions.csv`` in the session.
    datum : RigidTransform, optional
        The board -> machine transform to use instead of this session's own
        rigid fit: the datum of another session of the same board, e.g. the
        lowest plane's for the planes above it (:mod:`pkmcal.workflow.planes`),
        so that a shift of the whole field (the lean) is kept, not fitted away.
        The squares are then told apart by where the datum puts them: the
        uniform shift of the field against it (the lean) may be up to half a
        square; the rest of the difference must stay below half a square less
        a margin (a spot beyond is flagged "ambiguous square").
    reference : (N, 2) array_like, optional
        With ``datum``: where each grid point's spot is expected, machine x-y
        [mm] (e.g. the lowest plane's ``ErrorMap.physical[:, :2]``); NaN rows,
        or no reference, use the commanded position.

    Returns
    -------
    (ErrorMap x, ErrorMap y, RigidTransform board -> machine)
        The transform is ``datum`` when one is given.
    """
    sx, sy = (float(v) for v in board_scale)
    if not (0.5 < sx < 2 and 0.5 < sy < 2):
        raise ValueError(f"board_scale must be the printed/nominal ratio per axis (about 1), got {board_scale}")
    pts = grid.points
    r = results.reset_index(drop=True)
    usable = (r["flag"].astype(str) == "") & np.isfinite(r["frac_u"]) & np.isfinite(r["frac_v"])
    excluded_points = set(int(p) for p in exclude)
    usable &= ~r["point"].isin(excluded_points)
    frac = np.where(usable.to_numpy()[:, None], r[["frac_u", "frac_v"]].to_numpy(float), np.nan)
    white = r["square_white"].astype(str).str.lower().isin(["true", "1"]).to_numpy()
    if datum is not None:
        ref = np.full((len(r), 2), np.nan)
        if reference is not None:
            ref_pts = np.asarray(reference, dtype=float)
            if ref_pts.shape != (len(pts), 2):
                raise ValueError(f"reference must be (N, 2) machine x-y per grid point, N = {len(pts)}; got "
                                 f"{ref_pts.shape}")
            ref = ref_pts[r["point"].to_numpy(int)]
        un = _unwrap_on_datum(r[["x", "y"]].to_numpy(float), frac, ref, datum, square, np.array([sx, sy]))
    else:
        un = unwrap_squares(r[["x", "y"]].to_numpy(float), frac, white, square, rotation_guess=rotation_guess)
        if (sx, sy) != (1.0, 1.0):
            un.board = un.board * np.array([sx, sy])
            ok_rows = (un.flags == "") & np.isfinite(un.board).all(axis=1)
            un.transform = fit_rigid(un.board[ok_rows], r[["x", "y"]].to_numpy(float)[ok_rows])
    phys = un.transform.machine_from_board(un.board)
    if positions_path is not None:
        table = pd.DataFrame({"point": r["point"], "cycle": r["cycle"], "board_u": un.board[:, 0],
                              "board_v": un.board[:, 1], "machine_x": phys[:, 0], "machine_y": phys[:, 1],
                              "square_i": un.index[:, 0], "square_j": un.index[:, 1],
                              "flag": np.where(r["flag"].astype(str) != "", r["flag"].astype(str), un.flags)})
        atomic_write(positions_path, table.to_csv(index=False, float_format="%.9g"))
    good = (un.flags == "") & np.isfinite(phys).all(axis=1)
    n = len(pts)
    dev = {a: np.full(n, np.nan) for a in "xy"}
    spread = {a: np.full(n, np.nan) for a in "xy"}
    count = np.zeros(n, dtype=int)
    rejected = np.zeros(n, dtype=int)
    flags = np.full(n, "missing", dtype=object)
    physical = np.full((n, 3), np.nan)
    pidx = r["point"].to_numpy(int)
    reasons = {}
    for i in range(len(r)):
        if not good[i] and pidx[i] not in reasons:
            reasons[pidx[i]] = r.loc[i, "flag"] or un.flags[i]
    for p in np.unique(pidx):
        rows = np.flatnonzero((pidx == p) & good)
        if rows.size == 0:
            flags[p] = "excluded" if p in excluded_points else f"missing: {reasons.get(p, 'no image')}"
            continue
        keep = robust_keep(phys[rows, 0], outlier_k, outlier_floor) & robust_keep(phys[rows, 1], outlier_k,
                                                                                       outlier_floor)
        use = rows[keep]
        count[p] = use.size
        rejected[p] = rows.size - use.size
        mean = phys[use].mean(axis=0)
        physical[p] = [mean[0], mean[1], pts[p, 2]]
        for k, a in enumerate("xy"):
            dev[a][p] = pts[p, k] - mean[k]
            spread[a][p] = phys[use, k].std(ddof=1) if use.size > 1 else 0.0
        flags[p] = "outlier" if rejected[p] else ""
    m = {"datum": un.transform.to_dict(), "grid": grid.to_dict(), "square": square, "board_scale": [sx, sy],
         "unwrap_flags": {str(k): int(v) for k, v in zip(*np.unique(un.flags[un.flags != ""], return_counts=True))}}
    m.update(meta or {})
    maps = tuple(ErrorMap(a, pts, dev[a], spread[a], count, rejected, flags.copy(), dict(m), physical.copy())
                 for a in "xy")
    return maps[0], maps[1], un.transform
