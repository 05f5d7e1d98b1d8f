"""The common interface of the deviation fitters.

A fitter maps x-y positions [mm] to one deviation component [mm] (eq. 7 of the
paper), e.g. Δz^d(x, y). Fitters are fitted on the measured grid, evaluated
anywhere, and serialised to plain JSON-compatible dicts so that a compensation
can be stored and reloaded without the measurement data.
"""

from __future__ import annotations

import abc
import math
from typing import Any, Callable

import numpy as np

from pkmcal.fitting import registry

__all__ = ["Fitter", "NotFittedError", "as_points", "check_fit_inputs", "require_field", "json_float",
           "format_points", "check_range", "check_scheme", "stored_points", "points_fields", "residual_stats",
           "evaluate_finite", "NodeArrayFitter"]

_MAX_NAMED = 5
"""How many offending entries an error message lists before summarising."""


class NotFittedError(RuntimeError):
    """A fitter was asked to predict before :meth:`Fitter.fit` was called."""


def format_points(idx: np.ndarray, points: np.ndarray) -> str:
    """The offending points of an error message: index and x-y, at most five, then how many more.

    Parameters
    ----------
    idx : (K,) array_like of int
        Row indices into ``points`` of the points to name.
    points : (N, 2) ndarray
        x-y positions [mm].

    Returns
    -------
    str
        E.g. ``"#3 at (x=5, y=-10), #8 at (x=0, y=0) and 4 more"``.

    Examples
    --------
    >>> format_points(np.array([1]), np.array([[0.0, 0.0], [5.0, -10.0]]))
    '#1 at (x=5, y=-10)'
    """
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
                         f"{format_points(bad_pts, pts)}")
    bad = np.flatnonzero(~np.isfinite(vals))
    if bad.size:
        raise ValueError(f"values contain {bad.size} non-finite entr{'y' if bad.size == 1 else 'ies'}: "
                         f"{format_points(bad, pts)}; drop or re-measure these points before fitting")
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


def check_range(value, name: str) -> tuple[float, float]:
    """An extent (min, max) as two finite floats with min < max, or a ValueError naming it.

    Parameters
    ----------
    value : (2,) array_like
        (min, max) [mm].
    name : str
        The parameter's name, for the message (e.g. ``"x_range"``).

    Returns
    -------
    (float, float)
        (min, max) [mm].
    """
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (min, max) [mm], got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ValueError(f"{name} must be two finite numbers with min < max [mm], got {value!r}")
    return lo, hi


def check_scheme(d: dict, name: str, where: str) -> str:
    """Raise a ValueError unless the stored fitter ``d`` has ``d["scheme"] == name``.

    Parameters
    ----------
    d : dict
        A :meth:`Fitter.to_dict` output.
    name : str
        The scheme expected.
    where : str
        What is being read, for the message (e.g. ``"RBF fitter"``).

    Returns
    -------
    str
        ``where``, for the caller's further messages
        (``where = check_scheme(d, cls.name, "RBF fitter")``).
    """
    scheme = require_field(d, "scheme", where)
    if scheme != name:
        raise ValueError(f"{where}: expected scheme {name!r}, got {scheme!r}")
    return where


def stored_points(d: dict, where: str) -> tuple[np.ndarray, np.ndarray]:
    """The fitted data a stored fitter carries: fields ``"points"`` and ``"values"``, checked.

    Parameters
    ----------
    d : dict
        A :meth:`Fitter.to_dict` output with ``"points"`` set.
    where : str
        What is being read, for the messages (e.g. ``"RBF fitter"``).

    Returns
    -------
    points : (n, 2) ndarray
        x-y positions [mm], finite.
    values : (n,) ndarray
        Values [mm], finite.

    Raises
    ------
    ValueError
        A field missing, not numeric, of the wrong shape or not finite.
    """
    try:
        pts = np.asarray(d["points"], dtype=float)
        vals = np.asarray(require_field(d, "values", where), dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: fields 'points' and 'values' must be numeric arrays: {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or vals.shape != (len(pts),):
        raise ValueError(f"{where}: 'points' must be (n, 2) and 'values' (n,), got {pts.shape} and {vals.shape}")
    if not (np.isfinite(pts).all() and np.isfinite(vals).all()):
        raise ValueError(f"{where}: 'points' and 'values' must be finite")
    return pts, vals


def points_fields(points: np.ndarray, values: np.ndarray) -> dict:
    """The fields ``"points"`` and ``"values"`` of a stored fitter, as :func:`stored_points` reads them.

    Parameters
    ----------
    points : (n, 2) ndarray
        Fitted x-y positions [mm].
    values : (n,) ndarray
        Fitted values [mm].

    Returns
    -------
    dict
        ``{"points": [[x, y], ...], "values": [...]}``, JSON-compatible.
    """
    return {"points": points.tolist(), "values": values.tolist()}


def residual_stats(residuals: np.ndarray) -> dict:
    """The residual figures of a fit's ``result_``.

    Parameters
    ----------
    residuals : (N,) ndarray
        Fitted minus measured value at each data point [mm].

    Returns
    -------
    dict
        ``rms_residual`` and ``max_residual`` (largest absolute value) [mm].
    """
    return {"rms_residual": float(np.sqrt(np.mean(residuals ** 2))),
            "max_residual": float(np.max(np.abs(residuals)))}


def evaluate_finite(points: np.ndarray, evaluate: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """``evaluate`` at the rows of ``points`` with finite coordinates, NaN at the others.

    Parameters
    ----------
    points : (M, 2) ndarray
        x-y positions [mm], as from :func:`as_points`.
    evaluate : callable
        Maps a (K, 2) ndarray of finite positions [mm] to (K,) values.

    Returns
    -------
    (M,) ndarray
        The values, NaN in the rows with a non-finite coordinate.
    """
    # The common case, every row finite, is told by one sum: it is non-finite as soon as one
    # coordinate is (or, harmlessly, when huge values overflow), and costs no temporary array;
    # a large evaluation is memory-bound, so a full isfinite mask would cost half as much again.
    with np.errstate(invalid="ignore", over="ignore"):
        total = np.add.reduce(points, axis=None)
    if len(points) and np.isfinite(total):
        return evaluate(points)
    ok = np.isfinite(points).all(axis=1)
    out = np.full(len(points), np.nan)
    if ok.any():
        out[ok] = evaluate(points[ok])
    return out


class Fitter(abc.ABC):
    """A scalar function of x-y fitted to one deviation component.

    Subclasses set the class attribute :attr:`name` (the scheme name) and
    implement :meth:`to_dict`, :meth:`from_dict`, :attr:`is_fitted` and either
    the two steps that :meth:`fit` and :meth:`predict` share out
    (``_fit_requirements``, ``_fit`` and ``_evaluate``: the inputs are then checked
    here, once for all schemes) or :meth:`fit` and :meth:`predict` themselves.
    ``__repr__`` shows ``_repr_args()`` and, once fitted, ``_fitted_summary()``.
    """

    name: str = "abstract"

    def fit(self, points, values) -> "Fitter":
        """Fit to measured deviations.

        Parameters
        ----------
        points : (N, 2) array_like
            x-y positions [mm]. The scheme's class docstring says what layout
            it needs (a lattice, distinct points, how many).
        values : (N,) array_like
            Deviation at each point [mm].

        Returns
        -------
        self : Fitter

        Raises
        ------
        ValueError
            Malformed or non-finite inputs, too few points for the scheme, or
            data the scheme cannot fit (the message says why and what to do).
        """
        n_required, what = self._fit_requirements()
        pts, vals = check_fit_inputs(points, values, n_required, what)
        self._fit(pts, vals)
        return self

    def _fit_requirements(self) -> tuple[int, str]:
        """Fewest points the scheme needs, and its description for the "too few points" message."""
        return 1, f"scheme {self.name!r}"

    def _fit(self, points: np.ndarray, values: np.ndarray) -> None:
        """Fit to checked data: (N, 2) finite x-y [mm], (N,) finite values [mm], N large enough."""
        raise NotImplementedError(f"{type(self).__name__} must implement _fit (or override fit)")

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
        self._check_fitted()
        return evaluate_finite(as_points(points), self._evaluate)

    def _evaluate(self, points: np.ndarray) -> np.ndarray:
        """The fitted function, (K,) [mm], at (K, 2) finite x-y [mm]."""
        raise NotImplementedError(f"{type(self).__name__} must implement _evaluate (or override predict)")

    @abc.abstractmethod
    def to_dict(self) -> dict:
        """JSON-serialisable state, including the ``"scheme"`` key and the fitted state."""

    @classmethod
    def from_dict(cls, d: dict) -> "Fitter":
        """Rebuild a fitter from :meth:`to_dict` output.

        On the base class this dispatches on ``d["scheme"]`` through the scheme
        registry (:func:`pkmcal.fitting.registry.from_dict`); subclasses rebuild
        their own schemes.
        """
        return registry.from_dict(d)

    @property
    @abc.abstractmethod
    def is_fitted(self) -> bool:
        """Whether :meth:`predict` can be called."""

    def __repr__(self) -> str:
        state = self._fitted_summary() if self.is_fitted else "not fitted"
        return f"{type(self).__name__}({self._repr_args()}) [{state}]"

    def _repr_args(self) -> str:
        """The constructor arguments ``__repr__`` shows, e.g. ``"degree=3, ridge=0.0"``."""
        return ""

    def _fitted_summary(self) -> str:
        """What ``__repr__`` says of a fitted instance."""
        return "fitted"

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise NotFittedError(f"this {type(self).__name__} ({self.name!r}) is not fitted yet; "
                                 "call fit(points, values) first")

    def __call__(self, points) -> np.ndarray:
        return self.predict(points)


class NodeArrayFitter(Fitter):
    """A fitter that interpolates a rectangular array of node values, ``nodes_`` [mm].

    The grid interpolators (:mod:`pkmcal.fitting.grid`; ``nodes_[i, j]``, first
    axis x) and the firmware meshes (:mod:`pkmcal.fitting.mesh`; ``nodes_[j, i]``,
    rows = y, as the firmwares store them) are such fitters. They are fitted once
    ``nodes_`` is set, and say where their nodes sit by ``_node_coordinates``.
    """

    nodes_: np.ndarray | None = None

    @property
    def is_fitted(self) -> bool:
        return self.nodes_ is not None

    @property
    def node_x(self) -> np.ndarray:
        """(nx,) x coordinates of the nodes [mm], along the x axis of ``nodes_``."""
        self._check_fitted()
        return self._node_coordinates(0)

    @property
    def node_y(self) -> np.ndarray:
        """(ny,) y coordinates of the nodes [mm], along the y axis of ``nodes_``."""
        self._check_fitted()
        return self._node_coordinates(1)

    def _node_coordinates(self, axis: int) -> np.ndarray:
        """Coordinates [mm] of the nodes along x (``axis`` 0) or y (1)."""
        raise NotImplementedError(f"{type(self).__name__} must implement _node_coordinates")
