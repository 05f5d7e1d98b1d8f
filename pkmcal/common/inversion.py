"""The fixed-point inversion of a position map that is close to the identity.

A machine's forward map f (command -> where the tool goes) differs from the
identity by its error, whose gradient is far below 1 (millimetres of error over
a workspace of hundreds of millimetres). The command that reaches a target t is
then the fixed point of

.. math:: \\mathbf c \\leftarrow \\mathbf c + (\\mathbf t - f(\\mathbf c)),

a contraction with rate about the error's gradient, so each step gains two to
three digits and a few tens of steps reach rounding level. The compensation's
inverse (:class:`~pkmcal.fitting.identify.DeltaModel`), the simulator's exact
oracle (:class:`~pkmcal.sim.oracle.OracleCompensation`) and the resampling of
the grid schemes in x-y (:func:`pkmcal.workflow.calibration.fit_xy`) all solve it
with :func:`fixed_point_inverse`.

What happens when the iteration does not converge is the caller's policy, not
this function's: it returns the last iterate with each point's last residual and
a convergence flag, and never raises or warns for non-convergence.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["FixedPointResult", "fixed_point_inverse"]


@dataclass(frozen=True)
class FixedPointResult:
    """The outcome of :func:`fixed_point_inverse`.

    Attributes
    ----------
    x : (N, ...) ndarray
        The last iterate, the same shape as the targets (units of the commands, e.g. mm).
    residual : (N,) ndarray
        Per point, the largest absolute component of the last step taken,
        ``targets - forward(x_prev)`` at the iterate before ``x`` (units of the
        targets). NaN where the forward map gave NaN.
    converged : (N,) ndarray of bool
        ``residual < tol``: the points that met the stopping rule.
    iterations : int
        Number of forward-map evaluations made.
    """

    x: np.ndarray
    residual: np.ndarray
    converged: np.ndarray
    iterations: int

    @property
    def all_converged(self) -> bool:
        """Whether the stopping rule was met (every point's last step below ``tol``)."""
        return bool(self.converged.all())


def _per_point(step: np.ndarray) -> np.ndarray:
    a = np.abs(step)
    if a.ndim == 1:
        return a
    return np.max(a, axis=tuple(range(1, a.ndim)), initial=0.0)


def fixed_point_inverse(forward: Callable[[np.ndarray], np.ndarray], targets, start=None, *, tol: float,
                        max_iter: int) -> FixedPointResult:
    """Solve ``forward(x) = targets`` by the fixed-point iteration ``x <- x + (targets - forward(x))``.

    Parameters
    ----------
    forward : callable
        ``forward(x)`` -> array of the shape of ``x``: the map to invert (e.g.
        (N, 3) commands [mm] -> (N, 3) positions reached [mm]). It must be close
        to the identity (its deviation's gradient well below 1) for the
        iteration to converge. It may raise (e.g.
        :class:`~pkmcal.kinematics.UnreachableError`); the error propagates.
    targets : (N,) or (N, k) array_like
        The values to reach (e.g. physical positions [mm]); one row per point.
    start : array_like, optional
        First guess, shape of ``targets`` (default: the targets themselves). Copied.
    tol : float
        Stopping rule: the iteration stops after the first step whose largest
        absolute component over all points is below ``tol`` (units of the targets).
    max_iter : int
        Largest number of steps.

    Returns
    -------
    FixedPointResult
        The last iterate, each point's last residual and convergence flag. A
        solve that runs out of steps is *not* an error here: each caller decides
        (raise for the points far off, accept, or report).

    Examples
    --------
    >>> res = fixed_point_inverse(lambda x: x + 0.01 * np.sin(x), np.array([[0.5, 1.0]]), tol=1e-12, max_iter=50)
    >>> bool(res.all_converged), np.allclose(res.x + 0.01 * np.sin(res.x), [[0.5, 1.0]])
    (True, True)
    """
    t = np.asarray(targets, dtype=float)
    x = t.copy() if start is None else np.array(start, dtype=float)
    step = np.full(t.shape, np.inf)
    n = 0
    for n in range(1, int(max_iter) + 1):
        step = t - forward(x)
        x += step
        if np.max(np.abs(step), initial=0.0) < tol:
            break
    residual = _per_point(step)
    return FixedPointResult(x=x, residual=residual, converged=residual < tol, iterations=n)
