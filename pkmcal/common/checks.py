"""Input checks: a value, the name of its field and where it came from.

Every checker takes the value, the name of the field as the user wrote it (``"timeout"``,
``"max_correction"``) and, optionally, where the value came from (a file and section, a device,
a function), and returns the value converted to a float (:func:`whole`: an int;
:func:`finite_vector`: a tuple of floats). A bad value
raises a ValueError (or the subclass given as ``error``) whose message names the place, the field
and the value, and says what is expected, so that the user knows what to fix:

>>> positive("2.5", "timeout", unit="s")
2.5
>>> positive(0, "timeout", "rig.toml, section [machine]", unit="s")
Traceback (most recent call last):
...
ValueError: rig.toml, section [machine]: timeout must be a positive number [s], got 0
>>> non_negative(-1, "settle", unit="s", hint="a dwell after each stop")
Traceback (most recent call last):
...
ValueError: settle must be a non-negative number [s] (a dwell after each stop), got -1
>>> whole(12.0, "cycles", minimum=1)
12
>>> whole(9, "decimals", minimum=2, maximum=8)
Traceback (most recent call last):
...
ValueError: decimals must be a whole number from 2 to 8, got 9
>>> finite(float("inf"), "z_min", unit="mm")
Traceback (most recent call last):
...
ValueError: z_min must be a finite number [mm], got inf

A value is converted with ``float()`` (so ``"2.5"`` and numpy scalars are accepted) and must be
finite: NaN and infinity are refused. With ``strict=True`` no conversion is made, as for a field
read from a TOML or JSON file, where a string or ``true`` in place of a number is a mistake: the
value must be a real number already (int, float or a numpy number, not a bool or a string), and
for :func:`whole` an integer (not ``64.0``).

``minimum`` and ``maximum`` are inclusive bounds; the message names them
(``"a positive number <= 1"``, ``"a whole number >= 16"``, ``"a finite number from 0 to 6"``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from numbers import Integral, Real

import numpy as np

__all__ = ["positive", "non_negative", "finite", "whole", "finite_vector"]


def positive(value, name: str, where: str | None = None, *, unit: str | None = None, hint: str | None = None,
             maximum: float | None = None, strict: bool = False,
             error: Callable[[str], Exception] = ValueError) -> float:
    """``value`` as a float, checked to be a finite number > 0.

    Parameters
    ----------
    value : float, int, str or numpy scalar
        The value as given.
    name : str
        The field's name, as the user knows it (``"timeout"``, ``"field 'radius'"``).
    where : str, optional
        Where the value came from (``"rig.toml, section [machine]"``, ``"Digimatic indicator"``);
        the message starts with it.
    unit : str, optional
        The field's unit, shown in brackets (``"mm"``, ``"s"``).
    hint : str, optional
        What the value means, shown in parentheses (``"the scan's resolution, e.g. 1200"``).
    maximum : float, optional
        Largest value allowed (inclusive), in ``unit``.
    strict : bool
        Take only a real number as it is (no bool, no string): for fields read from a file.
    error : callable
        Builds the exception from its message: ValueError or a subclass of it.

    Returns
    -------
    float

    Raises
    ------
    ValueError
        (or ``error``) ``"<where>: <name> must be a positive number [<unit>] (<hint>), got <value!r>"``.

    Examples
    --------
    >>> positive(0.5, "darkness", maximum=1)
    0.5
    >>> positive(True, "travel", "Digimatic indicator", unit="mm", strict=True)
    Traceback (most recent call last):
    ...
    ValueError: Digimatic indicator: travel must be a positive number [mm], got True
    """
    v = _number(value, strict)
    if v > 0 and (maximum is None or v <= maximum):
        return v
    raise error(_message(value, name, where, "a positive number" + _bounds(None, maximum), unit, hint))


def non_negative(value, name: str, where: str | None = None, *, unit: str | None = None,
                 hint: str | None = None, maximum: float | None = None, strict: bool = False,
                 error: Callable[[str], Exception] = ValueError) -> float:
    """``value`` as a float, checked to be a finite number >= 0.

    Parameters and errors as :func:`positive`; the message says "a non-negative number".

    Examples
    --------
    >>> non_negative(0, "settle", unit="s")
    0.0
    """
    v = _number(value, strict)
    if v >= 0 and (maximum is None or v <= maximum):
        return v
    raise error(_message(value, name, where, "a non-negative number" + _bounds(None, maximum), unit, hint))


def finite(value, name: str, where: str | None = None, *, unit: str | None = None, hint: str | None = None,
           minimum: float | None = None, maximum: float | None = None, strict: bool = False,
           error: Callable[[str], Exception] = ValueError) -> float:
    """``value`` as a float, checked to be a finite number (within ``minimum``..``maximum`` if given).

    Parameters and errors as :func:`positive`, with ``minimum``, the smallest value allowed
    (inclusive); the message says "a finite number", followed by the bounds.

    Examples
    --------
    >>> finite("-2", "z_min", unit="mm")
    -2.0
    >>> finite(0.001, "tolerance", unit="mm", minimum=0.002, hint="twice the output resolution")
    Traceback (most recent call last):
    ...
    ValueError: tolerance must be a finite number >= 0.002 [mm] (twice the output resolution), got 0.001
    """
    v = _number(value, strict)
    if math.isfinite(v) and (minimum is None or v >= minimum) and (maximum is None or v <= maximum):
        return v
    raise error(_message(value, name, where, "a finite number" + _bounds(minimum, maximum), unit, hint))


def whole(value, name: str, where: str | None = None, *, unit: str | None = None, hint: str | None = None,
          minimum: int | None = None, maximum: int | None = None, strict: bool = False,
          error: Callable[[str], Exception] = ValueError) -> int:
    """``value`` as an int, checked to be a whole number (within ``minimum``..``maximum`` if given).

    A count, an index or a number of decimals. An integer, or a float with no fractional part
    (``6.0``), is accepted; a bool or a string never is, and with ``strict=True`` a float is not
    either. Parameters and errors otherwise as :func:`finite`; the message says "a whole number",
    followed by the bounds.

    Returns
    -------
    int

    Examples
    --------
    >>> whole(1200, "dpi", minimum=1)
    1200
    >>> whole(2.5, "cycles", minimum=1)
    Traceback (most recent call last):
    ...
    ValueError: cycles must be a whole number >= 1, got 2.5
    >>> whole(64.0, "field 'width'", "rig.toml, section [camera]", unit="px", strict=True)
    Traceback (most recent call last):
    ...
    ValueError: rig.toml, section [camera]: field 'width' must be a whole number [px], got 64.0
    """
    n = None
    if isinstance(value, (bool, np.bool_, str, bytes)):
        pass
    elif isinstance(value, Integral):
        n = int(value)
    elif not strict:
        v = _number(value, False)
        if math.isfinite(v) and v.is_integer():
            n = int(v)
    if n is not None and (minimum is None or n >= minimum) and (maximum is None or n <= maximum):
        return n
    raise error(_message(value, name, where, "a whole number" + _bounds(minimum, maximum), unit, hint))


def finite_vector(value, name: str, where: str | None = None, *, size: int, unit: str | None = None,
                  hint: str | None = None, broadcast: bool = False,
                  error: Callable[[str], Exception] = ValueError) -> tuple[float, ...]:
    """``value`` as a tuple of ``size`` floats, checked to be finite: a point, an offset, a pair of scales.

    Parameters
    ----------
    value : sequence of numbers, (size,) array, or a number if ``broadcast``
        The value as given.
    name, where, unit, hint, error
        As for :func:`positive`; ``hint`` names the components (``"x, y, z"``).
    size : int
        How many numbers.
    broadcast : bool
        A single number stands for all ``size`` of them (one rod length for the three towers).

    Returns
    -------
    (size,) tuple of float

    Raises
    ------
    ValueError
        (or ``error``) ``"<where>: <name> must be <size> finite numbers [<unit>] (<hint>), got <value!r>"``
        (with ``broadcast``: ``"a finite number or <size> finite numbers"``).

    Examples
    --------
    >>> finite_vector([1, 2.5], "laser_offset", size=2, unit="mm")
    (1.0, 2.5)
    >>> finite_vector(350, "rod_length", size=3, broadcast=True)
    (350.0, 350.0, 350.0)
    >>> finite_vector((0.0, float("nan")), "region center", size=2, unit="mm", hint="x, y")
    Traceback (most recent call last):
    ...
    ValueError: region center must be 2 finite numbers [mm] (x, y), got (0.0, nan)
    """
    try:
        a = np.asarray(value, dtype=float)
        if broadcast:
            a = np.broadcast_to(a, (size,))
    except (TypeError, ValueError):
        a = None
    if a is not None and a.shape == (size,) and np.isfinite(a).all():
        return tuple(float(v) for v in a)
    expected = f"a finite number or {size} finite numbers" if broadcast else f"{size} finite numbers"
    raise error(_message(value, name, where, expected, unit, hint))


def _number(value, strict: bool) -> float:
    """``value`` as a float; NaN if it is not a number, or not finite (then no comparison holds)."""
    if strict and (isinstance(value, (bool, np.bool_)) or not isinstance(value, Real)):
        return math.nan
    try:
        v = float(value)
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def _bounds(minimum, maximum) -> str:
    def show(b):
        return str(b) if isinstance(b, Integral) else format(b, "g")

    if minimum is not None and maximum is not None:
        return f" from {show(minimum)} to {show(maximum)}"
    if minimum is not None:
        return f" >= {show(minimum)}"
    if maximum is not None:
        return f" <= {show(maximum)}"
    return ""


def _message(value, name, where, expected: str, unit, hint) -> str:
    return (f"{where + ': ' if where else ''}{name} must be {expected}{f' [{unit}]' if unit else ''}"
            f"{f' ({hint})' if hint else ''}, got {value!r}")
