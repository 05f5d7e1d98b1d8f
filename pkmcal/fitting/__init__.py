"""Fitting schemes for the deviation maps Δx^d, Δy^d, Δz^d as functions of (x, y).

Every scheme is registered in :mod:`pkmcal.fitting.registry` (importing this
package fills it); :data:`SCHEMES` maps the names to factories:

- ``"cubic"``: :class:`PolynomialFitter` of degree 3 (the paper's eq. 9);
- ``"poly"``: :class:`PolynomialFitter` with a ``degree`` keyword; ``"polyN"`` is degree N;
- ``"bilinear"``: :class:`BilinearGridFitter` (section 4, 4 neighbouring nodes);
- ``"bicubic"``: :class:`BicubicGridFitter`.

Firmware bed meshes:

- ``"mesh_rrf"``: :class:`RRFMeshFitter` (RepRapFirmware's ``heightmap.csv``);
- ``"mesh_klipper"``: :class:`KlipperMeshFitter` (Klipper's ``bed_mesh``).

Scattered-data, Gaussian-process and model-based schemes:

- ``"rbf"``: :class:`RBFFitter` (radial basis functions, smoothing by GCV);
- ``"clough_tocher"``: :class:`CloughTocherFitter` (C1 cubic on a triangulation);
- ``"gp"``: :class:`GaussianProcessFitter` (kriging, with a predictive std);
- ``"model"``: :class:`ModelFitter` (the identified delta geometry, :mod:`pkmcal.fitting.identify`);
- ``"hybrid"``: :class:`HybridFitter` (model plus a modeless scheme on its residual).

:func:`make_fitter` and :func:`fitter_from_dict` are the registry's
:func:`~pkmcal.fitting.registry.make` and :func:`~pkmcal.fitting.registry.from_dict`.
"""

from __future__ import annotations

from pkmcal.fitting.base import Fitter, NotFittedError
from pkmcal.fitting.gp import GaussianProcessFitter
from pkmcal.fitting.grid import BicubicGridFitter, BilinearGridFitter
from pkmcal.fitting.mesh import KlipperMeshFitter, RRFMeshFitter
from pkmcal.fitting.model import HybridFitter, ModelFitter
from pkmcal.fitting.polynomial import PolynomialFitter, monomial_exponents
from pkmcal.fitting.rbf import RBFFitter
from pkmcal.fitting.registry import SCHEMES, register
from pkmcal.fitting.registry import from_dict as fitter_from_dict
from pkmcal.fitting.registry import make as make_fitter
from pkmcal.fitting.scattered import CloughTocherFitter

__all__ = ["Fitter", "NotFittedError", "PolynomialFitter", "BilinearGridFitter", "BicubicGridFitter",
           "make_fitter", "fitter_from_dict", "SCHEMES", "monomial_exponents", "RRFMeshFitter", "KlipperMeshFitter",
           "RBFFitter", "CloughTocherFitter", "GaussianProcessFitter", "ModelFitter", "HybridFitter"]


def _cubic(**kwargs) -> PolynomialFitter:
    if kwargs.get("degree", 3) != 3:
        raise ValueError(f"scheme 'cubic' is degree 3; use scheme 'poly' for degree {kwargs['degree']!r}")
    kwargs.pop("degree", None)
    return PolynomialFitter(degree=3, **kwargs)


register("cubic", _cubic, PolynomialFitter.from_dict)
register("poly", PolynomialFitter, PolynomialFitter.from_dict, numbered="degree")
register("bilinear", BilinearGridFitter, BilinearGridFitter.from_dict, kind="lattice")
register("bicubic", BicubicGridFitter, BicubicGridFitter.from_dict, kind="lattice")
register("mesh_rrf", RRFMeshFitter, RRFMeshFitter.from_dict)
register("mesh_klipper", KlipperMeshFitter, KlipperMeshFitter.from_dict)
register("rbf", RBFFitter, RBFFitter.from_dict)
register("clough_tocher", CloughTocherFitter, CloughTocherFitter.from_dict)
register("gp", GaussianProcessFitter, GaussianProcessFitter.from_dict)
register("model", ModelFitter, ModelFitter.from_dict, kind="model")
register("hybrid", HybridFitter, HybridFitter.from_dict, kind="model")
