"""The three verifications side by side: indicator, camera-laser and engraving (notebook 07).

The paper checks its calibration with three instruments (section 3.3, Table II):
the digital indicator (Δz^d), the camera-laser setup (Δx^d, Δy^d) and the
engraved, scanned sheet (Δx_v^d, Δy_v^d). This module holds what is computed
*across* them, one function per question:

- :func:`verify_scheme` and :class:`VerificationRuns` -- the indicator and
  camera-laser verification of a compensation, measured on a simulated rig or
  read from a run of notebook 06;
- :func:`command_checks` -- how far the compensated commands of a job reach;
- :func:`sheet_summary`, :func:`registration_table` -- what was found on each
  engraved sheet and how it was registered; :func:`mark_closeup` (in the
  window of :func:`fiducial_window`) -- the marks of a scan up close;
- :func:`camera_laser_agreement` -- whether the engraving and the camera-laser
  maps show the same machine (Figure 8 beside notebook 03's map);
- :func:`row_stripes` -- the row-parity stripes of the zig-zag path and the
  deviation in rings of radius (Figure 9);
- :func:`deviation_summary`, :func:`uniform_scale_model` -- the misprinted board:
  what a uniform scale error of the board does to Table II;
- :func:`verification_rows`, :func:`beside_paper` -- the whole of Table II, and
  each of its rows beside the paper's.

Deviations follow the camera-laser maps' convention (eq. 10), nominal minus
measured [mm]. The tables' labels are the notebook's, units in brackets.
Nothing here prints; figures are built without pyplot.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from pkmcal.errormap import ErrorMap
from pkmcal.export.table2 import PAPER_TABLE2_FULL
from pkmcal.fitting import make_fitter
from pkmcal.vision.datum import RigidTransform, fit_rigid
from pkmcal.workflow.calibration import load_verification, table2_rows, verify_xy, verify_z
from pkmcal.workflow.engraving import EngravingResult, engraving_rows
from pkmcal.workspace import PAPER_RADIUS, CircularGrid

__all__ = ["SchemeVerification", "verify_scheme", "VerificationRuns", "command_checks", "sheet_summary",
           "fiducial_window", "mark_closeup", "registration_table", "camera_laser_agreement", "row_stripes",
           "deviation_summary", "uniform_scale_model", "verification_rows", "beside_paper"]


@dataclass(frozen=True)
class SchemeVerification:
    """The indicator and camera-laser verification of one compensation (Table II's first two columns).

    Attributes
    ----------
    z : ErrorMap
        Δẑ^d on the z verification grid [mm].
    x, y : ErrorMap
        Δx̂^d, Δŷ^d on the x-y verification grid [mm].
    datum : RigidTransform
        The x-y verification's datum (board -> machine); its ``scale`` is the
        similarity scale of the board against the machine.
    """

    z: ErrorMap
    x: ErrorMap
    y: ErrorMap
    datum: RigidTransform

    @property
    def xy(self) -> tuple[ErrorMap, ErrorMap]:
        """(x, y) maps."""
        return self.x, self.y


def verify_scheme(name: str, compensation=None, *, rig=None, run_folder=None, z_grid: CircularGrid | None = None,
                  xy_grid: CircularGrid | None = None, work=None, intrinsics=None, square: float = 10.0,
                  board_scale=(1.0, 1.0)) -> SchemeVerification:
    """The indicator and camera-laser verification of one scheme, read from notebook 06 or measured.

    Parameters
    ----------
    name : str
        The scheme's name: the sessions ``<name>`` and ``xy_<name>`` of a
        notebook-06 run, or the folders ``verify_z_<name>`` and
        ``verify_xy_<name>`` written in ``work``.
    compensation : Compensation, optional
        What is verified; needed to measure (not to read).
    rig : Rig, optional
        The (simulated) rig to measure on, as notebook 06 does.
    run_folder : path, optional
        A run folder of notebook 06: read its sessions instead of measuring
        (takes precedence over ``rig``).
    z_grid, xy_grid : CircularGrid
        The verification grids (to measure).
    work : path
        Where the measured sessions go (to measure).
    intrinsics : Intrinsics, optional
        The camera calibration the x-y images are processed with.
    square : float
        The board's square side [mm].
    board_scale : (2,) floats
        The board's print scale per axis (printed / nominal), as
        :func:`pkmcal.workflow.calibration.load_xy_maps`.

    Returns
    -------
    SchemeVerification

    Raises
    ------
    ValueError
        Neither ``run_folder`` nor ``rig`` is given (a real machine is not
        moved here), or measuring lacks ``compensation``, a grid or ``work``.
    FileNotFoundError
        ``run_folder`` has no sessions of ``name`` (the message names them).
    """
    if run_folder is not None:
        z, x, y, datum = load_verification(run_folder, name, intrinsics=intrinsics, square=square,
                                           board_scale=board_scale)
        return SchemeVerification(z, x, y, datum)
    if rig is None:
        raise ValueError(f"verification of {name!r}: no run folder of notebook 06 to read and no rig to measure on; "
                         "with a real machine pass run_folder= a run folder of notebook 06 (notebook 07: set "
                         "VERIFY_06), whose sessions it reads: notebook 07 writes jobs and reads scans, it does not "
                         "move the machine")
    missing = [k for k, v in (("compensation", compensation), ("z_grid", z_grid), ("xy_grid", xy_grid),
                              ("work", work)) if v is None]
    if missing:
        raise ValueError(f"verification of {name!r} on the rig {getattr(rig, 'name', rig)!r}: pass "
                         f"{', '.join(missing)} to measure it")
    work = Path(work)
    z = verify_z(rig, compensation, z_grid, work / f"verify_z_{name}", progress=False)
    x, y, datum = verify_xy(rig, compensation, xy_grid, work / f"verify_xy_{name}", square=square,
                            board_scale=board_scale, intrinsics=intrinsics, keep_images=False, progress=False)
    return SchemeVerification(z, x, y, datum)


class VerificationRuns(Mapping):
    """Scheme name -> :class:`SchemeVerification`, each verified once, when first asked for.

    A verification run on the simulated rig takes minutes, and a notebook asks
    for the same scheme in several sections: the first ``runs[name]`` measures
    (or reads) it with :func:`verify_scheme`, later ones return the same result.
    ``name in runs`` and iterating over the names do not verify anything.

    Parameters
    ----------
    compensations : mapping of str to Compensation
        The schemes that can be verified, in order.
    **settings
        Keyword arguments of :func:`verify_scheme` (``rig``, ``run_folder``,
        ``z_grid``, ``xy_grid``, ``work``, ``intrinsics``, ``square``,
        ``board_scale``).

    Attributes
    ----------
    done : dict
        The verifications made so far.
    """

    def __init__(self, compensations: Mapping, **settings):
        self.compensations = dict(compensations)
        self.settings = settings
        self.done: dict[str, SchemeVerification] = {}

    def __getitem__(self, name: str) -> SchemeVerification:
        if name not in self.compensations:
            raise KeyError(f"no compensation named {name!r} to verify; known: {', '.join(self.compensations)}")
        if name not in self.done:
            self.done[name] = verify_scheme(name, self.compensations[name], **self.settings)
        return self.done[name]

    def __contains__(self, name) -> bool:
        return name in self.compensations

    def __iter__(self) -> Iterator[str]:
        return iter(self.compensations)

    def __len__(self) -> int:
        return len(self.compensations)

    def __repr__(self) -> str:
        return f"VerificationRuns({list(self.compensations)}, verified: {list(self.done)})"


def command_checks(compensations: Mapping, targets) -> pd.DataFrame:
    """How far each compensation's commands for a job reach, before anything moves.

    Parameters
    ----------
    compensations : mapping of str to Compensation
    targets : (N, 3) array_like
        The job's physical targets [mm] (e.g. the grid and the orientation
        marks at the engraving height).

    Returns
    -------
    DataFrame
        One column per compensation; rows: the largest command radius [mm], the
        largest and the mean correction ``|f_c(r) - r|`` (x, y and z together)
        [mm], and the z range of the commands (a string) [mm].
    """
    targets = np.asarray(targets, dtype=float)
    checks = {}
    for name, comp in compensations.items():
        cmd = comp.command_from_physical(targets)
        corr = np.linalg.norm(cmd - targets, axis=1)
        checks[name] = {"largest command radius [mm]": float(np.hypot(cmd[:, 0], cmd[:, 1]).max()),
                        "largest correction [mm]": float(corr.max()), "mean correction [mm]": float(corr.mean()),
                        "z of the commands [mm]": f"{cmd[:, 2].min():.3f} to {cmd[:, 2].max():.3f}"}
    return pd.DataFrame(checks)


def sheet_summary(results: Mapping[str, EngravingResult]) -> pd.DataFrame:
    """What was found on each engraved sheet: marks, matches, rejected blobs, times.

    Parameters
    ----------
    results : mapping of str to EngravingResult
        A label per sheet (e.g. ``"before"``, ``"after (bilinear)"``).

    Returns
    -------
    DataFrame
        One column per sheet; the machine time [min] only for simulated runs.
    """
    return pd.DataFrame({label: {"marks found": len(res.detection),
                                 "grid points matched": int((res.match.index >= 0).sum()),
                                 "missing": res.registration.n_missing, "extra": res.registration.n_extra,
                                 "dark blobs rejected (texture, fibres, edge)": res.registration.n_rejected,
                                 "scan [px]": "x".join(str(v) for v in res.detection.shape),
                                 "processing [s]": round(res.timings["process_s"], 1),
                                 **({"machine time of the job [min]": round(res.timings["machine_time_s"] / 60, 1)}
                                    if "machine_time_s" in res.timings else {})}
                         for label, res in results.items()})


def fiducial_window(result: EngravingResult, spacing: float, *, cells: float = 3.2) -> tuple[float, float, float]:
    """The square of a scan around the orientation L, for a close look at the marks.

    Parameters
    ----------
    result : EngravingResult
        A processed sheet (its detection and match give where the L is).
    spacing : float
        The grid spacing [mm].
    cells : float
        Half the window's side, in grid spacings.

    Returns
    -------
    (column, row, size) : floats
        The window's top-left corner and side [scan px], centred on the L's
        three marks.
    """
    L_px = result.detection.centers_px[result.match.fiducial_index]     # (3, 2) (column, row)
    half = cells * spacing * result.dpi / 25.4
    c0 = L_px.mean(axis=0)
    return float(c0[0] - half), float(c0[1] - half), float(2 * half)


def mark_closeup(result: EngravingResult, scan, spacing: float, window=None, *, dot_radius: float = 0.45,
                 label: str | None = None) -> tuple[Figure, pd.Series]:
    """A scan's marks up close: the corner with the L, and one grid dot at the pixel level.

    Left, the window of the scan around the L with the centre of every mark
    found (grid marks and the L told apart); right, the grid dot at the
    lower-left corner of the L's cell, its centre and a circle of its
    equivalent diameter. Drawn without pyplot.

    Parameters
    ----------
    result : EngravingResult
        The processed sheet of ``scan``.
    scan : (H, W) uint8 ndarray
        The scan at full resolution.
    spacing : float
        The grid spacing [mm].
    window : (column, row, size), optional
        The left panel's square [scan px]; default :func:`fiducial_window`.
    dot_radius : float
        Half the right panel's side [mm].
    label : str, optional
        The sheet's name, for the left panel's title.

    Returns
    -------
    figure : Figure
    mark : Series
        The dot's centre [px], diameter [mm], elongation, contrast [grey levels]
        and its (Δx_v, Δy_v) [mm]; named after its grid point.
    """
    scan = np.asarray(scan)
    det = result.detection
    points, fid = result.nominal, result.fiducials
    px_per_mm = result.dpi / 25.4
    x0, y0, size = (int(v) for v in (window if window is not None else fiducial_window(result, spacing)))
    c0, r0 = max(x0, 0), max(y0, 0)
    crop = scan[r0:y0 + size, c0:x0 + size]
    inside = ((det.centers_px[:, 0] >= x0) & (det.centers_px[:, 0] < x0 + size) &
              (det.centers_px[:, 1] >= y0) & (det.centers_px[:, 1] < y0 + size))
    is_fid = np.zeros(len(det), dtype=bool)
    is_fid[result.match.fiducial_index] = True
    j = int(np.argmin(np.linalg.norm(points - (fid[0] - 0.5 * spacing), axis=1)))
    k = int(result.match.index[j])
    if k < 0:
        raise ValueError(f"mark_closeup: grid point {j} at ({points[j, 0]:g}, {points[j, 1]:g}) mm has no mark on "
                         "this sheet; nothing to show at the pixel level")
    cx, cy = det.centers_px[k]
    r_px = int(round(dot_radius * px_per_mm))
    patch = scan[int(cy) - r_px:int(cy) + r_px + 1, int(cx) - r_px:int(cx) + r_px + 1]

    fig = Figure(figsize=(9.5, 4.6), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    a1.imshow(crop, cmap="gray", vmin=0, vmax=255, extent=(c0 - 0.5, c0 + crop.shape[1] - 0.5,
                                                           r0 + crop.shape[0] - 0.5, r0 - 0.5))
    for sel, col, lab in ((inside & ~is_fid, "tab:blue", "grid marks"), (inside & is_fid, "tab:orange",
                                                                         "orientation L")):
        a1.plot(det.centers_px[sel, 0], det.centers_px[sel, 1], "+", color=col, ms=7, mew=1.0, label=lab)
    a1.plot(cx, cy, "o", mfc="none", color="tab:red", ms=12)
    a1.set(title=f"{label + ': ' if label else ''}the corner with the L ({result.dpi:g} dpi)", xlabel="column [px]",
           ylabel="row [px]")
    a1.legend(loc="lower right", fontsize=7)
    a2.imshow(patch, cmap="gray", vmin=0, vmax=255, interpolation="nearest",
              extent=(int(cx) - r_px - 0.5, int(cx) + r_px + 0.5, int(cy) + r_px + 0.5, int(cy) - r_px - 0.5))
    a2.plot(cx, cy, "+", color="tab:red", ms=14, mew=1.5)
    a2.add_patch(Circle((cx, cy), 0.5 * det.diameter_mm[k] * px_per_mm, fill=False, color="tab:red", lw=1))
    a2.set(title=f"grid point {j}, target ({points[j, 0]:g}, {points[j, 1]:g}) mm", xlabel="column [px]")
    mark = pd.Series({"centre [px] (column, row)": f"({cx:.2f}, {cy:.2f})",
                      "diameter [mm]": round(float(det.diameter_mm[k]), 3),
                      "elongation": round(float(det.elongation[k]), 2),
                      "contrast [grey levels]": round(float(det.contrast[k]), 1),
                      "Δx_v, Δy_v of this point [mm]": f"({result.error_x.deviation[j]:.3f}, "
                                                       f"{result.error_y.deviation[j]:.3f})"},
                     name=f"grid point {j}")
    return fig, mark


def registration_table(results: Mapping[str, EngravingResult]) -> pd.DataFrame:
    """The registration of each sheet (:class:`~pkmcal.vision.engraved.RegistrationReport`) side by side.

    Returns
    -------
    DataFrame
        One column per sheet: the report's fields (``rotation_deg`` [deg],
        ``translation`` [mm] as a string, ``rms`` [mm], ``scale``, ``sx``,
        ``sy``, ``skew`` [rad], the counts) and the scales' departure from 1
        as ``"(sx - 1), (sy - 1) [%]"``.
    """
    out = {}
    for label, res in results.items():
        d = res.registration.to_dict()
        d.pop("rigid")
        d["translation"] = "({:.2f}, {:.2f})".format(*d["translation"])
        d["(sx - 1), (sy - 1) [%]"] = f"({100 * (d['sx'] - 1):+.3f}, {100 * (d['sy'] - 1):+.3f})"
        out[label] = d
    return pd.DataFrame(out)


def camera_laser_agreement(result: EngravingResult, emap_x: ErrorMap, emap_y: ErrorMap, *,
                           scheme: str = "bilinear") -> tuple[pd.DataFrame, RigidTransform]:
    """Do the engraved sheet and the camera-laser maps show the same machine?

    The camera-laser maps (Δx^d, Δy^d on their own grid) are interpolated at
    the engraving grid with ``scheme`` and compared with the sheet's
    (Δx_v^d, Δy_v^d). Each setup registers itself over its own points, so the
    two datums may differ by a rigid motion: it is fitted
    (:func:`pkmcal.vision.datum.fit_rigid`, the measured positions of the
    engraving onto those of the camera-laser maps) and taken out in the last row.

    Parameters
    ----------
    result : EngravingResult
        A sheet, usually the uncompensated one (Figure 8).
    emap_x, emap_y : ErrorMap
        The camera-laser maps of the same machine state (the x-y session).
    scheme : str
        The interpolation of the camera-laser maps.

    Returns
    -------
    table : DataFrame
        Columns ``x`` and ``y``; rows: the RMS of the engraving map and of the
        camera-laser map at the engraving points [mm], their correlation, the
        RMS of their difference [mm], and the same less the rigid datum
        offset [mm]. Only points with both values are used.
    offset : RigidTransform
        The datum offset: camera-laser positions ~ ``offset.machine_from_board``
        (engraving positions); ``rotation`` [deg], ``translation`` [mm].
    """
    ok = emap_x.usable & emap_y.usable
    p = np.asarray(result.nominal, dtype=float)
    cl = np.column_stack([make_fitter(scheme).fit(emap_x.points[ok, :2], emap_x.deviation[ok]).predict(p),
                          make_fitter(scheme).fit(emap_y.points[ok, :2], emap_y.deviation[ok]).predict(p)])
    ev = np.column_stack([result.error_x.deviation, result.error_y.deviation])
    both = np.isfinite(cl).all(axis=1) & np.isfinite(ev).all(axis=1)
    p, cl, ev = p[both], cl[both], ev[both]
    # deviation = nominal - measured, so each setup's measured positions are p - deviation
    offset = fit_rigid(p - ev, p - cl)
    diff = ev - cl
    rest = (p - cl) - offset.machine_from_board(p - ev)

    def rms(v):
        return float(np.sqrt(np.mean(v ** 2)))

    table = pd.DataFrame({d: {"RMS of the engraving map [mm]": rms(ev[:, k]),
                              "RMS of the camera-laser map there [mm]": rms(cl[:, k]),
                              "correlation": float(np.corrcoef(ev[:, k], cl[:, k])[0, 1]),
                              "RMS of the difference [mm]": rms(diff[:, k]),
                              "... less a rigid datum offset [mm]": rms(rest[:, k])}
                          for k, d in enumerate("xy")})
    return table, offset


def row_stripes(results: Mapping[str, EngravingResult], *, ring_edges=(0.0, 80.0, 110.0),
                radius: float = PAPER_RADIUS) -> pd.DataFrame:
    """The zig-zag path's row stripes in Δx_v^d, and the mean deviation in rings of radius.

    The engraving runs the rows alternately towards +x (even rows) and -x
    (:func:`pkmcal.workflow.engraving.engraving_rows`); a carriage's backlash
    flips with the direction of travel, so even and odd rows sit apart in x.

    Parameters
    ----------
    results : mapping of str to EngravingResult
        The sheets, each on its own grid (``nominal``).
    ring_edges : sequence of float
        Inner radii of the rings [mm], increasing; the last ring reaches the rim.
    radius : float
        The rim, for the last ring's label [mm].

    Returns
    -------
    DataFrame
        One column per sheet: the mean Δx_v of the even and the odd rows and
        their difference, the mean |Δx_v| with and without the row-parity
        means taken out, the even - odd difference in y [mm], and per ring
        ``"(mean |Δx_v|, mean |Δy_v|)"`` [mm] as a string.
    """
    edges = [float(e) for e in ring_edges]
    if not edges or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"row_stripes: ring_edges must be increasing radii [mm], got {ring_edges!r}")
    stripes = {}
    for label, res in results.items():
        points = np.asarray(res.nominal, dtype=float)
        _, even = engraving_rows(points)
        r = np.hypot(points[:, 0], points[:, 1])
        dx, dy = res.error_x.deviation, res.error_y.deviation
        parity = np.where(even, np.mean(dx[even]), np.mean(dx[~even]))
        s = {"mean Δx_v, even rows (+x) [mm]": dx[even].mean(), "mean Δx_v, odd rows (-x) [mm]": dx[~even].mean(),
             "even - odd [mm]": dx[even].mean() - dx[~even].mean(),
             "mean |Δx_v| [mm]": np.abs(dx).mean(), "mean |Δx_v - row-parity mean| [mm]": np.abs(dx - parity).mean(),
             "even - odd in y [mm]": dy[even].mean() - dy[~even].mean()}
        for k, lo in enumerate(edges):
            last = k == len(edges) - 1
            sel = (r >= lo) if last else (r >= lo) & (r < edges[k + 1])
            hi = radius if last else min(edges[k + 1], radius)
            s[f"mean |Δx_v|, |Δy_v|, r in [{lo:g}, {hi:g}] mm"] = (
                f"({np.abs(dx[sel]).mean():.4f}, {np.abs(dy[sel]).mean():.4f})")
        stripes[label] = s
    return pd.DataFrame(stripes)


def deviation_summary(stats_x: dict, stats_y: dict, scale: float) -> dict:
    """One column of the misprinted-board comparison: mean and max |Δx|, |Δy| [mm] and a scale.

    Parameters
    ----------
    stats_x, stats_y : dict
        :func:`pkmcal.errormap.deviation_stats` of the x and y maps
        (``ErrorMap.stats()``, or ``EngravingResult.stats()["x"]``).
    scale : float
        The scale the setup sees: the datum's similarity scale (camera-laser)
        or the sheet's ``sy`` (engraving).
    """
    return {"mean |Δx| [mm]": stats_x["mean_abs"], "mean |Δy| [mm]": stats_y["mean_abs"],
            "max |Δx| [mm]": stats_x["max_abs"], "max |Δy| [mm]": stats_y["max_abs"],
            "scale: datum similarity (camera-laser), sy (engraving)": scale}


_BAR = {"x": "x\u0304", "y": "\u0233"}       # x̄, ȳ
_HAT = {"x": "x\u0302", "y": "\u0177"}       # x̂, ŷ


def uniform_scale_model(points, *, axis: str = "y", sheet: EngravingResult | None = None,
                        paper=None) -> dict:
    """What a uniform scale error of the board does to the engraving's Table II values.

    The rigid registration cannot take out a scale, so a uniform scale error
    ε along ``axis`` leaves Δ ≈ ε (y - ȳ) on the sheet (for ``axis="y"``), and
    the mean absolute deviation is ε times the mean |y - ȳ| of the grid.

    Parameters
    ----------
    points : (N, 2) array_like
        The engraving grid [mm].
    axis : {"x", "y"}
    sheet : EngravingResult, optional
        A sheet engraved with a misprinted board: the model's prediction from
        its registered scale (``sx`` or ``sy``) beside its measured mean.
    paper : (2,) floats, optional
        Mean and max |Δ| after calibration to explain [mm]; default the
        paper's engraving "after" values for ``axis``.

    Returns
    -------
    dict
        The mean and max |y - ȳ| of the grid [mm]; with ``sheet`` its |sy - 1|
        [%], the predicted and the measured mean [mm]; the paper's mean and max
        and the uniform scale errors that would give them [%].
    """
    if axis not in _BAR:
        raise ValueError(f"uniform_scale_model: axis must be 'x' or 'y', got {axis!r}")
    k = "xy".index(axis)
    bar, hat = _BAR[axis], _HAT[axis]
    rel = np.asarray(points, dtype=float)[:, k] - np.asarray(points, dtype=float)[:, k].mean()
    mean_rel, max_rel = np.abs(rel).mean(), np.abs(rel).max()
    paper = PAPER_TABLE2_FULL[("engraving", axis, "after")] if paper is None else tuple(paper)
    model = {f"mean |{axis} - {bar}| of the grid [mm]": mean_rel, f"max |{axis} - {bar}| [mm]": max_rel}
    if sheet is not None:
        eps = abs(getattr(sheet.registration, f"s{axis}") - 1)
        model.update({f"|s{axis} - 1| of the misprinted sheet [%]": 100 * eps,
                      f"predicted mean |Δ{hat}_v| = |s{axis} - 1| · mean |{axis} - {bar}| [mm]": eps * mean_rel,
                      f"measured mean |Δ{hat}_v| [mm]": sheet.stats()[axis]["mean_abs"]})
    model.update({f"the paper's mean |Δ{hat}_v| [mm]": paper[0],
                  f"uniform {axis} scale error giving the paper's mean [%]": 100 * paper[0] / mean_rel,
                  f"the paper's max |Δ{hat}_v| [mm]": paper[1],
                  f"uniform {axis} scale error giving the paper's max [%]": 100 * paper[1] / max_rel})
    return model


def verification_rows(before_maps: Sequence[ErrorMap], before_sheet: EngravingResult | None,
                      after: Mapping[str, SchemeVerification],
                      after_sheets: Mapping[str, EngravingResult]) -> list[dict]:
    """Every row of Table II from the calibration sessions, the verifications and the sheets.

    Parameters
    ----------
    before_maps : sequence of ErrorMap
        The calibration maps (z, x, y): the indicator and camera-laser "before".
    before_sheet : EngravingResult or None
        The uncompensated sheet: the engraving "before".
    after : mapping of str to SchemeVerification
        Per scheme, in order, the indicator and camera-laser "after"
        (a :class:`VerificationRuns` verifies each here if it has not yet).
    after_sheets : mapping of str to EngravingResult
        The compensated sheets of the schemes that were engraved.

    Returns
    -------
    list of dict
        Rows for :func:`pkmcal.errormap.table2_frame`: the "before" rows, then
        per scheme its z, x, y and (if engraved) engraving x, y "after" rows.
    """
    rows = [table2_rows(m, "before", "none") for m in before_maps]
    if before_sheet is not None:
        rows += before_sheet.table2_rows("before", "none")
    for name in after:
        v = after[name]
        rows.append(table2_rows(v.z, "after", name))
        rows += [table2_rows(m, "after", name) for m in v.xy]
        if name in after_sheets:
            rows += after_sheets[name].table2_rows("after", name)
    return rows


def beside_paper(table: pd.DataFrame, paper=PAPER_TABLE2_FULL) -> pd.DataFrame:
    """Every row of a tidy Table II beside the paper's value and the ratio.

    Parameters
    ----------
    table : DataFrame
        Tidy Table II (:func:`pkmcal.errormap.table2_frame`).
    paper : dict
        (setup, direction, stage) -> (mean abs, max abs) [mm]; default the paper's.

    Returns
    -------
    DataFrame
        ``table`` with the columns ``paper mean_abs``, ``paper max_abs`` [mm] and
        ``ours / paper (mean)``, ``ours / paper (max)``. The paper's "after"
        values are its cubic's (eq. 9): on another scheme's rows the ratio
        compares that scheme with the paper's cubic.

    Raises
    ------
    KeyError
        A row's (setup, direction, stage) is not in ``paper``.
    """
    tidy = table.copy()
    tidy["paper mean_abs"] = [paper[(r.setup, r.direction, r.stage)][0] for r in tidy.itertuples()]
    tidy["paper max_abs"] = [paper[(r.setup, r.direction, r.stage)][1] for r in tidy.itertuples()]
    tidy["ours / paper (mean)"] = tidy["mean_abs"] / tidy["paper mean_abs"]
    tidy["ours / paper (max)"] = tidy["max_abs"] / tidy["paper max_abs"]
    return tidy
