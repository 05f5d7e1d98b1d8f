"""Error maps: raw session records aggregated per grid point, and Table II statistics.

For z (eq. 7 and 8): the indicator reads the spindle compression ``c`` [mm]; the
more it is pushed in, the lower the tool really is. With the datum reading
``c_0`` taken at the workspace centre (where the machine frame is set to the
table), the physical height above the table is ``z^p = z^d + c_0 - c`` and the
deviation of eq. 7, the correction to add to the command, is

.. math:: \\Delta z^d = f_{m,z}^{-1}(\\mathbf r^d) - z^d = c - c_0 .
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pkmcal.common.atomic import atomic_write

__all__ = ["ErrorMap", "z_error_map", "deviation_stats", "table2_frame", "TABLE2_COLUMNS", "SETUPS",
           "default_setup", "robust_keep"]

TABLE2_COLUMNS = ["setup", "direction", "stage", "scheme", "mean_abs", "max_abs", "points"]
"""Columns of the tidy Table II. ``setup`` is the measurement: "indicator" (z), "camera_laser" (x, y)
or "engraving" (x, y from the engraved and scanned sheet)."""

SETUPS = ("indicator", "camera_laser", "engraving")


def default_setup(direction: str) -> str:
    """The setup that measures a direction in the paper: the indicator for z, the camera-laser for x and y."""
    return "indicator" if direction == "z" else "camera_laser"


@dataclass
class ErrorMap:
    """Deviation of one direction at the grid points, aggregated over cycles.

    Attributes
    ----------
    direction : {"x", "y", "z"}
    points : (N, 3) ndarray
        Commanded grid points r^d_i [mm].
    deviation : (N,) ndarray
        Delta^d_i, mean over the accepted readings [mm]; NaN where none.
    spread : (N,) ndarray
        Standard deviation over the accepted readings [mm] (0 for one reading).
    count : (N,) ndarray of int
        Accepted readings per point.
    rejected : (N,) ndarray of int
        Readings rejected as outliers per point.
    flags : (N,) ndarray of str
        "" for a good point; "outlier" when readings were rejected; "missing"
        when no reading is left; "excluded" when a user left it out.
    meta : dict
        Provenance (session, datum, grid spacing).
    physical : (N, 3) ndarray or None
        Estimated physical positions r^p_i [mm] (x-y maps: where the spot really
        was); the inputs of a fit of f_c (physical -> command).
    """

    direction: str
    points: np.ndarray
    deviation: np.ndarray
    spread: np.ndarray
    count: np.ndarray
    rejected: np.ndarray
    flags: np.ndarray
    meta: dict = field(default_factory=dict)
    physical: np.ndarray | None = None

    @property
    def usable(self) -> np.ndarray:
        """(N,) bool: points whose deviation can be fitted."""
        return np.isfinite(self.deviation) & (self.count > 0) & (self.flags != "excluded")

    def exclude(self, indices) -> "ErrorMap":
        """A copy with the given point indices flagged "excluded" (left out of fits)."""
        flags = self.flags.copy()
        idx = np.atleast_1d(np.asarray(indices, dtype=int))
        if idx.size and (idx.min() < 0 or idx.max() >= len(flags)):
            raise IndexError(f"point index out of range 0..{len(flags) - 1}: {idx.tolist()}")
        flags[idx] = "excluded"
        return ErrorMap(self.direction, self.points, self.deviation, self.spread, self.count,
                        self.rejected, flags, dict(self.meta), self.physical)

    def stats(self) -> dict:
        """Mean and max absolute deviation over the usable points [mm]."""
        return deviation_stats(self.deviation[self.usable])

    def to_frame(self) -> pd.DataFrame:
        df = pd.DataFrame({
            "point": np.arange(len(self.points)), "x": self.points[:, 0], "y": self.points[:, 1],
            "z": self.points[:, 2], "deviation": self.deviation, "spread": self.spread,
            "count": self.count, "rejected": self.rejected, "flags": self.flags,
        })
        if self.physical is not None:
            df["physical_x"], df["physical_y"], df["physical_z"] = self.physical.T
        return df

    def save(self, path) -> None:
        """CSV with a JSON sidecar (``<path>.json``) for direction and meta; atomic."""
        path = Path(path)
        atomic_write(path, self.to_frame().to_csv(index=False, float_format="%.9g"))
        atomic_write(path.with_suffix(path.suffix + ".json"),
                      json.dumps({"direction": self.direction, "meta": self.meta}, indent=2))

    @classmethod
    def load(cls, path) -> "ErrorMap":
        path = Path(path)
        side = path.with_suffix(path.suffix + ".json")
        try:
            head = json.loads(side.read_text())
            df = pd.read_csv(path, keep_default_na=False, na_values=["", "nan", "NaN"])
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"error map file missing: {exc.filename}") from None
        missing = {"x", "y", "z", "deviation", "spread", "count", "rejected", "flags"} - set(df.columns)
        if missing:
            raise ValueError(f"{path}: not an error map, missing column(s) {sorted(missing)}")
        # An all-empty flags column is read as floats (NaN): no flag.
        raw = df["flags"].astype(object)
        flags = raw.where(raw.notna(), "").astype(str).to_numpy(dtype=object)
        phys_cols = ["physical_x", "physical_y", "physical_z"]
        physical = df[phys_cols].to_numpy(float) if set(phys_cols) <= set(df.columns) else None
        return cls(head["direction"], df[["x", "y", "z"]].to_numpy(float), df["deviation"].to_numpy(float),
                   df["spread"].to_numpy(float), df["count"].to_numpy(int), df["rejected"].to_numpy(int),
                   flags, head.get("meta", {}), physical)


def robust_keep(values: np.ndarray, k: float, floor: float) -> np.ndarray:
    """Which readings of one grid point to keep: within ``k`` robust sigmas of their median.

    Parameters
    ----------
    values : (M,) ndarray
        The readings of one point over the cycles [mm].
    k : float
        How many sigmas a reading may lie from the median.
    floor : float
        Smallest sigma [mm]: the MAD of a few nearly equal readings would otherwise reject
        a reading that is off by a micrometre.

    Returns
    -------
    (M,) ndarray of bool
        True for the readings kept; all of them when there are fewer than three (no majority).

    Examples
    --------
    >>> robust_keep(np.array([1.000, 1.001, 1.002, 1.9]), k=5.0, floor=0.004).tolist()
    [True, True, True, False]
    """
    if len(values) < 3:
        return np.ones(len(values), dtype=bool)
    med = np.median(values)
    sigma = max(1.4826 * np.median(np.abs(values - med)), floor)
    return np.abs(values - med) <= k * sigma


def z_error_map(records: pd.DataFrame, points, *, outlier_k: float = 5.0, outlier_floor: float = 0.004,
                meta: dict | None = None) -> ErrorMap:
    """Aggregate the raw z readings of a session into the Delta z^d map.

    Parameters
    ----------
    records : DataFrame
        Session records with columns phase ("datum"/"scan"), point, reading [mm].
    points : (N, 3) array_like
        The session's grid points r^d [mm] (index = ``point``).
    outlier_k : float
        A reading farther than ``outlier_k`` robust sigmas from its point's median
        is rejected (and counted in ``rejected``); needs 3 readings or more.
    outlier_floor : float
        Lower bound of the robust sigma [mm], so that quantised readings that
        agree to the last digit do not make every small difference an outlier.

    Returns
    -------
    ErrorMap
        direction "z", deviation = c - c_0 [mm].

    Raises
    ------
    ValueError
        No datum reading, or a record naming a point outside the grid.
    """
    pts = np.asarray(points, dtype=float)
    datum = records.loc[records["phase"] == "datum", "reading"].to_numpy(float)
    if datum.size == 0:
        raise ValueError("the session has no datum readings (phase 'datum'); it cannot be referenced "
                         "to the table. Re-run the z scan, which starts with the datum touches.")
    c0 = float(np.mean(datum[robust_keep(datum, outlier_k, outlier_floor)]))
    scan = records[records["phase"] == "scan"]
    idx = scan["point"].to_numpy(int)
    if idx.size and (idx.min() < 0 or idx.max() >= len(pts)):
        bad = idx[(idx < 0) | (idx >= len(pts))][0]
        raise ValueError(f"record names grid point {bad}, but the grid has {len(pts)} points (0..{len(pts) - 1})")
    n = len(pts)
    dev = np.full(n, np.nan)
    spread = np.full(n, np.nan)
    count = np.zeros(n, dtype=int)
    rejected = np.zeros(n, dtype=int)
    flags = np.full(n, "missing", dtype=object)
    readings = scan["reading"].to_numpy(float)
    order = np.argsort(idx, kind="stable")
    idx_s, read_s = idx[order], readings[order]
    starts = np.flatnonzero(np.r_[True, idx_s[1:] != idx_s[:-1]]) if idx_s.size else np.array([], int)
    ends = np.r_[starts[1:], idx_s.size]
    for s, e in zip(starts, ends):
        p = idx_s[s]
        v = read_s[s:e]
        keep = robust_keep(v, outlier_k, outlier_floor)
        good = v[keep]
        count[p] = good.size
        rejected[p] = v.size - good.size
        if good.size:
            dev[p] = good.mean() - c0
            spread[p] = good.std(ddof=1) if good.size > 1 else 0.0
            flags[p] = "outlier" if rejected[p] else ""
    m = {"datum_reading": c0, "datum_touches": int(datum.size)}
    m.update(meta or {})
    return ErrorMap("z", pts, dev, spread, count, rejected, flags, m)


def deviation_stats(values) -> dict:
    """Mean and max absolute value [mm] and the count of finite values."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean_abs": float("nan"), "max_abs": float("nan"), "points": 0}
    a = np.abs(v)
    return {"mean_abs": float(a.mean()), "max_abs": float(a.max()), "points": int(v.size)}


def table2_frame(rows) -> pd.DataFrame:
    """Table II as a tidy frame: one row per direction, stage and scheme.

    Parameters
    ----------
    rows : iterable of dict
        Each with direction, stage ("before"/"after"), scheme, mean_abs, max_abs, points, and
        optionally setup (default: :func:`default_setup` of the direction).
    """
    rows = [dict(r) for r in rows]
    for r in rows:
        if not r.get("setup"):
            r["setup"] = default_setup(r["direction"])
        if r["setup"] not in SETUPS:
            raise ValueError(f"Table II row {r}: setup must be one of {SETUPS}, got {r['setup']!r}")
    df = pd.DataFrame(rows, columns=TABLE2_COLUMNS)
    df["points"] = df["points"].astype(int)
    return df
