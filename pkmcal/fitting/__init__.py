"""Fitting schemes for the deviation maps Δx^d, Δy^d, Δz^d as functions of (x, y).

``SCHEMES`` maps scheme names to factories:

- ``"cubic"``: :class:`PolynomialFitter` of degree 3 (the paper's eq. 9);
- ``"poly"``: :class:`PolynomialFitter` with a ``degree`` keyword;
- ``"bilinear"``: :class:`BilinearGridFitter` (section 4, 4 neighbouring nodes);
- ``"bicubic"``: :class:`BicubicGridFitter`.

Scattered-data, Gaussian-process and model-based schemes:

- ``"rbf"``: :class:`RBFFitter` (radial basis functions, smoothing by GCV);
- ``"clough_tocher"``: :class:`CloughTocherFitter` (C1 cubic on a triangulation);
- ``"gp"``: :class:`GaussianProcessFitter` (kriging, with a predictive std);
- ``"model"``: :class:`ModelFitter` (the identified delta geometry, :mod:`pkmcal.fitting.identify`);
- ``"hybrid"``: :class:`HybridFitter` (model plus a modeless scheme on its residual).
"""

from __future__ import annotations

import re
from typing import Callable

from pkmcal.fitting.base import Fitter, NotFittedError
from pkmcal.fitting.grid import BicubicGridFitter, BilinearGridFitter
from pkmcal.fitting.polynomial import PolynomialFitter, monomial_exponents

__all__ = ["Fitter", "NotFittedError", "PolynomialFitter", "BilinearGridFitter", "BicubicGridFitter",
           "make_fitter", "fitter_from_dict", "SCHEMES", "monomial_exponents"]


def _cubic(**kwargs) -> PolynomialFitter:
    if kwargs.get("degree", 3) != 3:
        raise ValueError(f"scheme 'cubic' is degree 3; use scheme 'poly' for degree {kwargs['degree']!r}")
    kwargs.pop("degree", None)
    return PolynomialFitter(degree=3, **kwargs)


SCHEMES: dict[str, Callable[..., Fitter]] = {
    "cubic": _cubic,
    "poly": PolynomialFitter,
    "bilinear": BilinearGridFitter,
    "bicubic": BicubicGridFitter,
}

# How each stored scheme name is rebuilt (fitter_from_dict); "cubic" and
# "polyN" are matched by pattern below.
_FROM_DICT: dict[str, Callable[[dict], Fitter]] = {
    "bilinear": BilinearGridFitter.from_dict,
    "bicubic": BicubicGridFitter.from_dict,
}

# --- firmware-style meshes (mesh.py) ---
from pkmcal.fitting.mesh import KlipperMeshFitter, RRFMeshFitter  # noqa: E402

SCHEMES["mesh_rrf"] = RRFMeshFitter
SCHEMES["mesh_klipper"] = KlipperMeshFitter
_FROM_DICT["mesh_rrf"] = RRFMeshFitter.from_dict
_FROM_DICT["mesh_klipper"] = KlipperMeshFitter.from_dict
__all__ += ["RRFMeshFitter", "KlipperMeshFitter"]

# --- scattered-data, Gaussian-process and model-based schemes ---
from pkmcal.fitting.gp import GaussianProcessFitter  # noqa: E402
from pkmcal.fitting.model import HybridFitter, ModelFitter  # noqa: E402
from pkmcal.fitting.rbf import RBFFitter  # noqa: E402
from pkmcal.fitting.scattered import CloughTocherFitter  # noqa: E402

SCHEMES["rbf"] = RBFFitter
SCHEMES["clough_tocher"] = CloughTocherFitter
SCHEMES["gp"] = GaussianProcessFitter
SCHEMES["model"] = ModelFitter
SCHEMES["hybrid"] = HybridFitter
_FROM_DICT["rbf"] = RBFFitter.from_dict
_FROM_DICT["clough_tocher"] = CloughTocherFitter.from_dict
_FROM_DICT["gp"] = GaussianProcessFitter.from_dict
_FROM_DICT["model"] = ModelFitter.from_dict
_FROM_DICT["hybrid"] = HybridFitter.from_dict
__all__ += ["RBFFitter", "CloughTocherFitter", "GaussianProcessFitter", "ModelFitter", "HybridFitter"]


def make_fitter(name: str, **kwargs) -> Fitter:
    """A new, unfitted fitter of the named scheme.

    Parameters
    ----------
    name : str
        A key of :data:`SCHEMES`.
    **kwargs
        Passed to the scheme's constructor (e.g. ``degree``, ``ridge``, ``spacing``).

    Raises
    ------
    ValueError
        If the name is unknown (the message lists the known names).
    """
    try:
        factory = SCHEMES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown fitting scheme {name!r}; known schemes: {', '.join(sorted(SCHEMES))}") from None
    return factory(**kwargs)


def fitter_from_dict(d: dict) -> Fitter:
    """Rebuild a fitter from :meth:`Fitter.to_dict` output, dispatching on ``d["scheme"]``.

    Raises
    ------
    ValueError
        If ``d`` is not a dict, has no ``"scheme"``, the scheme is unknown, or
        the stored state is inconsistent.
    """
    if not isinstance(d, dict):
        raise ValueError(f"a fitter must be stored as a JSON object (dict), got {type(d).__name__}")
    if "scheme" not in d:
        raise ValueError("fitter is missing field 'scheme'")
    scheme = d["scheme"]
    if isinstance(scheme, str) and re.fullmatch(r"cubic|poly\d*", scheme):
        return PolynomialFitter.from_dict(d)
    if isinstance(scheme, str) and scheme in _FROM_DICT:
        return _FROM_DICT[scheme](d)
    raise ValueError(f"unknown fitting scheme {scheme!r}; known schemes: "
                     f"{', '.join(sorted(SCHEMES))} (and 'polyN' for a degree-N polynomial)")
