"""The one registry of fitting schemes: names, their keyword arguments, construction and storage.

Every caller that takes a scheme name (:func:`pkmcal.fitting.make_fitter`,
:mod:`pkmcal.workflow.calibration`, :mod:`pkmcal.studies.evaluate`, the studies,
a stored :class:`~pkmcal.compensation.Compensation`) resolves it here, by one rule:

- a registered name (:data:`SCHEMES`), e.g. ``"cubic"``, ``"bicubic"``, ``"rbf"``;
- a *numbered* name: a registered family followed by a whole number, e.g.
  ``"poly5"`` for the ``"poly"`` family with ``degree=5`` (:func:`resolve`).

Each scheme has a *kind*, which says what it must be told about the map it fits
(:func:`scheme_kwargs`):

- ``"scattered"``: nothing (polynomials, RBF, Clough-Tocher, GP, firmware meshes);
- ``"lattice"``: optionally the measurement lattice (``spacing``, ``origin``), and its
  data must lie on that lattice (the grid interpolators);
- ``"model"``: the controller's nominal ``geometry``, the ``direction`` fitted and the
  working height ``z`` (the kinematic model and the hybrid).

This module imports no other module of :mod:`pkmcal.fitting` (not even
:mod:`pkmcal.fitting.base`), so that any of them may use it (the hybrid scheme
builds its residual scheme by name, a stored fitter is rebuilt by its scheme
name): the schemes are registered by :mod:`pkmcal.fitting`, which imports them
all, so the registry is full whenever ``pkmcal.fitting`` (or anything in it)
has been imported.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["KINDS", "MODEL_FIELDS", "LATTICE_FIELDS", "Scheme", "SCHEMES", "register", "scheme", "resolve",
           "schemes_of_kind", "scheme_kwargs", "make", "from_dict"]

KINDS = ("scattered", "lattice", "model")
"""What a scheme must be told about the map it fits; see the module docstring."""
MODEL_FIELDS = ("geometry", "direction", "z")
"""Keywords that a scheme of kind ``"model"`` takes from the map it fits."""
LATTICE_FIELDS = ("spacing", "origin")
"""Keywords that a scheme of kind ``"lattice"`` takes from the measurement lattice."""


@dataclass(frozen=True)
class Scheme:
    """One registered fitting scheme.

    Attributes
    ----------
    name : str
        The registered name (a key of :data:`SCHEMES`).
    factory : callable
        ``factory(**kwargs)`` returns a new, unfitted :class:`~pkmcal.fitting.base.Fitter`.
    from_dict : callable
        ``from_dict(d)`` rebuilds a fitter from its :meth:`~pkmcal.fitting.base.Fitter.to_dict`.
    kind : {"scattered", "lattice", "model"}
        See :data:`KINDS`.
    numbered : str or None
        The keyword that a number after the name sets (``"degree"`` for ``"poly"``:
        ``"poly5"`` is ``poly`` with ``degree=5``), or None.
    """

    name: str
    factory: Callable[..., Any]
    from_dict: Callable[[dict], Any]
    kind: str = "scattered"
    numbered: str | None = None


_REGISTRY: dict[str, Scheme] = {}

SCHEMES: dict[str, Callable[..., Any]] = {}
"""Registered name -> factory of every scheme (filled by :func:`register`; read it, do not write it)."""


def register(name: str, factory: Callable[..., Any], from_dict: Callable[[dict], Any], *,
             kind: str = "scattered", numbered: str | None = None) -> Scheme:
    """Register a fitting scheme under ``name``.

    Parameters
    ----------
    name : str
        A new scheme name: letters, digits and underscores, not ending in a digit
        (a trailing number is a numbered name, see :func:`resolve`).
    factory, from_dict, kind, numbered
        See :class:`Scheme`.

    Returns
    -------
    Scheme

    Raises
    ------
    ValueError
        The name is taken or malformed, or ``kind`` is unknown.
    """
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*[A-Za-z_]|[A-Za-z_]", name):
        raise ValueError(f"scheme name {name!r} must be letters, digits and underscores and not end in a digit")
    if name in _REGISTRY:
        raise ValueError(f"fitting scheme {name!r} is registered already (by {_REGISTRY[name].factory!r}); "
                         "choose another name")
    if kind not in KINDS:
        raise ValueError(f"scheme {name!r}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    entry = Scheme(name, factory, from_dict, kind, numbered)
    _REGISTRY[name] = entry
    SCHEMES[name] = factory
    return entry


def _known() -> str:
    numbered = [f"'{s.name}N' for {s.name} with {s.numbered}=N" for s in _REGISTRY.values() if s.numbered]
    text = f"known schemes: {', '.join(sorted(_REGISTRY))}"
    return text + (f" (and {', '.join(numbered)})" if numbered else "")


def resolve(name: str, what: str = "fitting scheme") -> tuple[str, dict]:
    """The registered name and the keywords that a scheme name itself sets.

    Parameters
    ----------
    name : str
        A registered name, or a numbered family name such as ``"poly5"``.
    what : str
        What the name is, for the error message (e.g. ``"residual scheme"``).

    Returns
    -------
    (str, dict)
        ``("poly", {"degree": 5})`` for ``"poly5"``; ``(name, {})`` for a registered name.

    Raises
    ------
    ValueError
        Not a string, or an unknown name (the message lists the known ones).

    Examples
    --------
    >>> import pkmcal.fitting
    >>> resolve("poly5")
    ('poly', {'degree': 5})
    >>> resolve("bicubic")
    ('bicubic', {})
    """
    if not isinstance(name, str):
        raise ValueError(f"unknown {what} {name!r} (a scheme name is a string); {_known()}")
    if name in _REGISTRY:
        return name, {}
    m = re.fullmatch(r"(.*?)(\d+)", name)
    if m and m.group(1) in _REGISTRY and _REGISTRY[m.group(1)].numbered:
        return m.group(1), {_REGISTRY[m.group(1)].numbered: int(m.group(2))}
    raise ValueError(f"unknown {what} {name!r}; {_known()}")


def scheme(name: str, what: str = "fitting scheme") -> Scheme:
    """The :class:`Scheme` of a scheme name (numbered names resolved, see :func:`resolve`)."""
    return _REGISTRY[resolve(name, what)[0]]


def schemes_of_kind(kind: str) -> tuple[str, ...]:
    """The registered names of one kind (:data:`KINDS`), in registration order."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    return tuple(n for n, s in _REGISTRY.items() if s.kind == kind)


def scheme_kwargs(name: str, geometry=None, direction: str | None = None, z: float = 0.0, *,
                  lattice: tuple[float, tuple[float, float]] | None = None) -> dict:
    """The keywords a scheme needs to fit one direction's map, from what is known about the map.

    Each argument is passed on only to the schemes that take it (by their kind),
    so a caller can give the same context for every scheme.

    Parameters
    ----------
    name : str
        Scheme name (see :func:`resolve`).
    geometry : DeltaGeometry, optional
        The controller's nominal geometry; required by the ``"model"`` schemes,
        which identify the true geometry from the map.
    direction : {"x", "y", "z"}, optional
        Which deviation is fitted; required by the ``"model"`` schemes.
    z : float
        Height of the measured plane [mm] (``"model"`` schemes).
    lattice : (spacing, (x0, y0)), optional
        The measurement lattice [mm]; passed to the ``"lattice"`` schemes as
        ``spacing`` and ``origin``, so that maps whose lattice does not contain
        (0, 0) can be fitted.

    Returns
    -------
    dict
        Keywords for :func:`make` (without those the name itself sets, e.g. the
        degree of ``"polyN"``: :func:`make` adds them).

    Raises
    ------
    ValueError
        Unknown name, or a ``"model"`` scheme without geometry or direction.

    Examples
    --------
    >>> import pkmcal.fitting
    >>> scheme_kwargs("bicubic", lattice=(5.0, (1.0, 2.0)))
    {'spacing': 5.0, 'origin': (1.0, 2.0)}
    >>> scheme_kwargs("cubic", lattice=(5.0, (1.0, 2.0)))
    {}
    """
    s = scheme(name)
    kw: dict = {}
    if s.kind == "model":
        if geometry is None or direction not in ("x", "y", "z"):
            raise ValueError(f"scheme {name!r} fits the delta's kinematic model: it needs geometry=<the controller's "
                             "nominal DeltaGeometry> (e.g. the machine spec's nominal geometry) and "
                             f"direction='x'|'y'|'z' (got geometry={geometry!r}, direction={direction!r})")
        kw.update(geometry=geometry, direction=direction, z=float(z))
    if lattice is not None and s.kind == "lattice":
        kw.update(spacing=float(lattice[0]), origin=tuple(float(v) for v in lattice[1]))
    return kw


def make(name: str, **kwargs) -> Any:
    """A new, unfitted fitter of the named scheme.

    Parameters
    ----------
    name : str
        A registered name or a numbered one (``"poly5"``, see :func:`resolve`).
    **kwargs
        Passed to the scheme's constructor (e.g. ``degree``, ``ridge``, ``spacing``,
        ``geometry``; :func:`scheme_kwargs` gives those a map's context calls for).

    Raises
    ------
    ValueError
        Unknown name (the message lists the known ones), a keyword that
        contradicts the name (``make("poly5", degree=3)``), or the constructor's
        own errors.
    """
    base, own = resolve(name)
    for k, v in own.items():
        if k in kwargs and kwargs[k] != v:
            raise ValueError(f"scheme {name!r} has {k}={v}, but {k}={kwargs[k]!r} was passed; use scheme "
                             f"{base + str(kwargs[k])!r} or {base!r} with {k}={kwargs[k]!r}")
    return _REGISTRY[base].factory(**{**kwargs, **own})


def from_dict(d: dict) -> Any:
    """Rebuild a fitter from :meth:`~pkmcal.fitting.base.Fitter.to_dict` output, dispatching on ``d["scheme"]``.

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
    return scheme(d["scheme"]).from_dict(d)
