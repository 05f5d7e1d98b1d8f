"""Global least-squares polynomial in x and y (eq. 9 of the paper for degree 3)."""

from __future__ import annotations

import math
import re
import warnings

import numpy as np

from pkmcal.fitting.base import Fitter, json_float, require_field, residual_stats

__all__ = ["PolynomialFitter", "monomial_exponents"]


def monomial_exponents(degree: int) -> list[tuple[int, int]]:
    """Exponents (i, j) of the monomials x^i y^j of total degree <= ``degree``.

    Ordered by decreasing total degree and, within one degree, decreasing power
    of x. For degree 3 this is the paper's order of eq. 9:
    x^3, x^2 y, x y^2, y^3, x^2, x y, y^2, x, y, 1.

    Returns
    -------
    exponents : list of (int, int), length (degree + 1)(degree + 2)/2
    """
    return [(i, k - i) for k in range(degree, -1, -1) for i in range(k, -1, -1)]


class PolynomialFitter(Fitter):
    """Total-degree polynomial least-squares fit of a deviation component.

    Fitting needs at least as many points as coefficients, (degree + 1)(degree + 2)/2;
    points that do not determine them all give a RuntimeWarning.

    Parameters
    ----------
    degree : int
        Total degree (3 is the paper's full cubic, 10 coefficients).
    ridge : float
        Tikhonov weight on all coefficients except the constant one, applied
        in the scaled variables (so it is dimensionless with respect to the
        workspace size). 0 gives ordinary least squares.

    Attributes
    ----------
    center_ : (2,) ndarray
        Mean of the fitted points [mm]; the polynomial is in scaled variables
        u = (x - cx)/scale, v = (y - cy)/scale.
    scale_ : float
        Largest distance of a fitted point from ``center_`` [mm].
    coefficients_ : (n_terms,) ndarray
        Coefficients in the scaled variables, in the order of :attr:`exponents` [mm].
    result_ : dict
        ``rms_residual`` and ``max_residual`` [mm], ``rank``, ``condition_number``
        (of the least-squares system, None if infinite), ``n_points``.
    """

    name = "cubic"

    def __init__(self, degree: int = 3, ridge: float = 0.0):
        if isinstance(degree, bool) or int(degree) != degree or degree < 0:
            raise ValueError(f"degree must be a whole number >= 0, got {degree!r}")
        if not (np.isfinite(ridge) and ridge >= 0):
            raise ValueError(f"ridge must be a finite number >= 0, got {ridge!r}")
        self.degree = int(degree)
        self.ridge = float(ridge)
        self.name = "cubic" if self.degree == 3 else f"poly{self.degree}"
        self.center_: np.ndarray | None = None
        self.scale_: float | None = None
        self.coefficients_: np.ndarray | None = None
        self.result_: dict | None = None

    @property
    def exponents(self) -> list[tuple[int, int]]:
        """(i, j) of each coefficient, see :func:`monomial_exponents`."""
        return monomial_exponents(self.degree)

    @property
    def n_terms(self) -> int:
        return (self.degree + 1) * (self.degree + 2) // 2

    @property
    def is_fitted(self) -> bool:
        return self.coefficients_ is not None

    def _repr_args(self) -> str:
        return f"degree={self.degree}, ridge={self.ridge}"

    def _design(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        upow = [np.ones_like(u)]
        vpow = [np.ones_like(v)]
        for _ in range(self.degree):
            upow.append(upow[-1] * u)
            vpow.append(vpow[-1] * v)
        return np.column_stack([upow[i] * vpow[j] for i, j in self.exponents])

    def _fit_requirements(self) -> tuple[int, str]:
        return self.n_terms, f"a degree-{self.degree} polynomial ({self.n_terms} coefficients)"

    def _fit(self, pts: np.ndarray, vals: np.ndarray) -> None:
        """Least-squares fit."""
        center = pts.mean(axis=0)
        scale = float(np.max(np.hypot(pts[:, 0] - center[0], pts[:, 1] - center[1])))
        if scale == 0.0:
            # All points coincide; any positive scale keeps the maths defined and
            # the rank in result_ reports the degeneracy.
            scale = 1.0
        A = self._design((pts[:, 0] - center[0]) / scale, (pts[:, 1] - center[1]) / scale)
        if self.ridge > 0:
            # The constant (last column) is not penalised: shrinking it would bias
            # the mean deviation, which is the best-determined quantity.
            penalty = math.sqrt(self.ridge) * np.eye(self.n_terms)[:-1]
            A_sys = np.vstack([A, penalty])
            b_sys = np.concatenate([vals, np.zeros(self.n_terms - 1)])
        else:
            A_sys, b_sys = A, vals
        coef, _, rank, sv = np.linalg.lstsq(A_sys, b_sys, rcond=None)
        if rank < self.n_terms:
            warnings.warn(f"degree-{self.degree} polynomial fit is rank-deficient (rank {rank} of "
                          f"{self.n_terms}): the points do not determine all coefficients; use a lower "
                          "degree, ridge > 0, or better-spread points", RuntimeWarning, stacklevel=3)
        resid = A @ coef - vals
        cond = float(sv[0] / sv[-1]) if sv.size and sv[-1] > 0 else math.inf
        self.center_ = center
        self.scale_ = scale
        self.coefficients_ = coef
        self.result_ = {
            **residual_stats(resid),
            "rank": int(rank),
            "condition_number": cond,
            "n_points": int(pts.shape[0]),
        }

    def _evaluate(self, pts: np.ndarray) -> np.ndarray:
        u = pts[:, 0] - self.center_[0]
        u /= self.scale_
        v = pts[:, 1] - self.center_[1]
        v /= self.scale_
        return self._horner(u, v)

    def _horner(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        # Nested Horner, p = sum_i u^i A_i(v), with in-place updates: for 10^6
        # points the cost is memory traffic, and this touches the fewest arrays.
        c = dict(zip(self.exponents, self.coefficients_))
        d = self.degree
        out = np.full(u.shape, c[(d, 0)])
        tmp = np.empty_like(u)
        for i in range(d - 1, -1, -1):
            out *= u
            # A_i(v) = sum_j c[i, j] v^j, j <= d - i, by Horner in v.
            tmp.fill(c[(i, d - i)])
            for j in range(d - i - 1, -1, -1):
                tmp *= v
                tmp += c[(i, j)]
            out += tmp
        return out

    def coefficients_unscaled(self, as_dict: bool = False):
        """Coefficients of the polynomial in the original x, y [mm].

        Parameters
        ----------
        as_dict : bool
            Return ``{(i, j): coefficient of x^i y^j}`` instead of an array.

        Returns
        -------
        coefficients : (n_terms,) ndarray or dict
            In the order of :attr:`exponents`; for degree 3 this is p1..p10 of
            eq. 9 (p1 x^3, p2 x^2 y, p3 x y^2, p4 y^3, p5 x^2, p6 x y, p7 y^2,
            p8 x, p9 y, p10). Units: mm / mm^(i+j).
        """
        self._check_fitted()
        cx, cy = (float(c) for c in self.center_)
        s = self.scale_
        out = {e: 0.0 for e in self.exponents}
        # Binomial expansion of ((x - cx)/s)^i ((y - cy)/s)^j.
        for c, (i, j) in zip(self.coefficients_, self.exponents):
            f = c / s ** (i + j)
            for a in range(i + 1):
                ca = math.comb(i, a) * (-cx) ** (i - a)
                for b in range(j + 1):
                    out[(a, b)] += f * ca * math.comb(j, b) * (-cy) ** (j - b)
        if as_dict:
            return {k: float(v) for k, v in out.items()}
        return np.array([out[e] for e in self.exponents])

    def to_dict(self) -> dict:
        d = {"scheme": self.name, "degree": self.degree, "ridge": self.ridge,
             "center": None, "scale": None, "coefficients": None, "result": None}
        if self.is_fitted:
            d["center"] = [float(c) for c in self.center_]
            d["scale"] = float(self.scale_)
            d["coefficients"] = [float(c) for c in self.coefficients_]
            r = dict(self.result_)
            r["condition_number"] = json_float(r["condition_number"])
            d["result"] = r
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PolynomialFitter":
        where = "polynomial fitter"
        scheme = require_field(d, "scheme", where)
        m = re.fullmatch(r"cubic|poly(\d*)", str(scheme))
        if not m:
            raise ValueError(f"{where}: scheme {scheme!r} is not a polynomial scheme ('cubic' or 'polyN')")
        degree = require_field(d, "degree", where) if "degree" in d or scheme != "cubic" else 3
        if scheme == "cubic" and degree != 3:
            raise ValueError(f"{where}: scheme 'cubic' but degree {degree!r}")
        if m.group(1) and int(m.group(1)) != degree:
            raise ValueError(f"{where}: scheme {scheme!r} but degree {degree!r}")
        f = cls(degree=degree, ridge=d.get("ridge", 0.0))
        coef = d.get("coefficients")
        if coef is None:
            return f
        center = require_field(d, "center", where)
        scale = require_field(d, "scale", where)
        coef = np.asarray(coef, dtype=float)
        if coef.shape != (f.n_terms,):
            raise ValueError(f"{where}: degree {f.degree} needs {f.n_terms} coefficients, "
                             f"got {coef.shape[0] if coef.ndim == 1 else coef.shape}")
        center = np.asarray(center, dtype=float)
        if center.shape != (2,) or not np.isfinite(center).all():
            raise ValueError(f"{where}: field 'center' must be two finite numbers, got {d['center']!r}")
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"{where}: field 'scale' must be a positive number, got {scale!r}")
        f.center_ = center
        f.scale_ = float(scale)
        f.coefficients_ = coef
        r = dict(d.get("result") or {})
        if r.get("condition_number", 0.0) is None:
            r["condition_number"] = math.inf
        f.result_ = r
        return f
