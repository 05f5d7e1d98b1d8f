"""The common interface of the deviation fitters.

A fitter maps x-y positions [mm] to one deviation component [mm] (eq. 7 of the
paper), e.g. Δz^d(x, y). Fitters are fitted on the measured grid, evaluated
anywhere, and serialised to plain JSON-compatible dicts so that a compensation
can be stored and reloaded without the measurement data.
"""

from __future__ import annotations

import abc
import math
from typing import Any

import numpy as np

__all__ = ["Fitter", "NotFittedError", "as_points", "check_fit_inputs", "require_field", "json_float"]

_MAX_NAMED = 5
"""How many offending entries an error message lists before summarising."""


class NotFittedError(RuntimeError):
    """A fitter was asked to predict before :meth:`Fitter.fit` was called."""


def _format_points(idx: np.ndarray, points: np.ndarray) -> str:
    shown = ", ".join(f"#{int(i)} at (x={points[i, 0]:.6g}, y={points[i, 1]:.6g})" for i in idx[:_MAX_NAMED])
    if len(idx) > _MAX_NAMED:
        shown += f" and {len(idx) - _MAX_NAMED} more"
    return shown


def as_points(points, name: str = "points") -> np.ndarray:
    """Convert to a float (N, 2) array of x-y positions [mm], or raise ValueError.

    Non-finite coordinates are allowed here (predict propagates them as NaN);
    :func:`check_fit_inputs` rejects them for fitting.
    """
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric (N, 2) array of x-y positions [mm]: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2) (x, y columns [mm]), got shape {arr.shape}")
    return arr


def check_fit_inputs(points, values, n_required: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate fitting data.

    Parameters
    ----------
    points : (N, 2) array_like
        x-y positions [mm].
    values : (N,) array_like
        Deviation values [mm].
    n_required : int
        Minimum number of points the scheme needs.
    what : str
        Description of the scheme for the "too few points" message.

    Returns
    -------
    points : (N, 2) ndarray of float
    values : (N,) ndarray of float
    """
    pts = as_points(points)
    try:
        vals = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"values must be a numeric (N,) array [mm]: {exc}") from None
    if vals.ndim != 1 or vals.shape[0] != pts.shape[0]:
        raise ValueError(f"points has shape {pts.shape} and values has shape {vals.shape}; "
                         "expected points (N, 2) and values (N,) with the same N")
    bad_pts = np.flatnonzero(~np.isfinite(pts).all(axis=1))
    if bad_pts.size:
        raise ValueError(f"points contain non-finite coordinates in {bad_pts.size} row(s): "
                         f"{_format_points(bad_pts, pts)}")
    bad = np.flatnonzero(~np.isfinite(vals))
    if bad.size:
        raise ValueError(f"values contain {bad.size} non-finite entr{'y' if bad.size == 1 else 'ies'}: "
                         f"{_format_points(bad, pts)}; drop or re-measure these points before fitting")
    if pts.shape[0] < n_required:
        raise ValueError(f"too few points: {what} needs at least {n_required} points, got {pts.shape[0]}")
    return pts, vals


def require_field(d: dict, key: str, where: str) -> Any:
    """``d[key]``, or a ValueError naming the missing field and where it was expected."""
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a JSON object (dict), got {type(d).__name__}")
    if key not in d:
        raise ValueError(f"{where} is missing field {key!r}")
    return d[key]


def json_float(x: float) -> float | None:
    """A float that ``json.dumps(..., allow_nan=False)`` accepts (inf/NaN become None)."""
    x = float(x)
    return x if math.isfinite(x) else None


class Fitter(abc.ABC):
    """A scalar function of x-y fitted to one deviation component.

    Subclasses set the class attribute :attr:`name` (the scheme name) and
    implement :meth:`fit`, :meth:`predict`, :meth:`to_dict`, :meth:`from_dict`
    and :attr:`is_fitted`.
    """

    name: str = "abstract"

    @abc.abstractmethod
    def fit(self, points, values) -> "Fitter":
        """Fit to measured deviations.

        Parameters
        ----------
        points : (N, 2) array_like
            x-y positions [mm].
        values : (N,) array_like
            Deviation at each point [mm].

        Returns
        -------
        self : Fitter
        """

    @abc.abstractmethod
    def predict(self, points) -> np.ndarray:
        """Evaluate the fitted function.

        Parameters
        ----------
        points : (M, 2) array_like
            x-y positions [mm]. Rows with non-finite coordinates give NaN.

        Returns
        -------
        values : (M,) ndarray
            Deviation [mm].

        Raises
        ------
        NotFittedError
            If called before :meth:`fit`.
        """

    @abc.abstractmethod
    def to_dict(self) -> dict:
        """JSON-serialisable state, including the ``"scheme"`` key and the fitted state."""

    @classmethod
    def from_dict(cls, d: dict) -> "Fitter":
        """Rebuild a fitter from :meth:`to_dict` output.

        On the base class this dispatches on ``d["scheme"]``; subclasses rebuild
        their own schemes.
        """
        # Imported here because the registry module imports the subclasses.
        from pkmcal.fitting import fitter_from_dict
        return fitter_from_dict(d)

    @property
    @abc.abstractmethod
    def is_fitted(self) -> bool:
        """Whether :meth:`predict` can be called."""

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise NotFittedError(f"this {type(self).__name__} ({self.name!r}) is not fitted yet; "
                                 "call fit(points, values) first")

    def __call__(self, points) -> np.ndarray:
        return self.predict(points)
