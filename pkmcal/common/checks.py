"""Input checks: a value, the name of its field and where it came from.

Every checker takes the value, the name of the field as the user wrote it (``"timeout"``,
``"max_correction"``) and, optionally, where the value came from (a file and section, a device,
a function), and returns the value converted to a float. A bad value raises a ValueError (or the
subclass given as ``error``) whose message names the place, the field and the value, and says
what is expected, so that the user knows what to fix:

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

A value is converted with ``float()`` (so ``"2.5"`` and numpy scalars are accepted) and must be
finite: NaN and infinity are refused.
"""

from __future__ import annotations

import math
from collections.abc import Callable

__all__ = ["positive", "non_negative"]


def positive(value, name: str, where: str | None = None, *, unit: str | None = None, hint: str | None = None,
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
    error : callable
        Builds the exception from its message: ValueError or a subclass of it.

    Returns
    -------
    float

    Raises
    ------
    ValueError
        (or ``error``) ``"<where>: <name> must be a positive number [<unit>] (<hint>), got <value!r>"``.
    """
    return _checked(value, name, where, unit, hint, error, "a positive number", lambda v: v > 0)


def non_negative(value, name: str, where: str | None = None, *, unit: str | None = None,
                 hint: str | None = None, error: Callable[[str], Exception] = ValueError) -> float:
    """``value`` as a float, checked to be a finite number >= 0.

    Parameters and errors as :func:`positive`; the message says "a non-negative number".
    """
    return _checked(value, name, where, unit, hint, error, "a non-negative number", lambda v: v >= 0)


def _checked(value, name, where, unit, hint, error, expected: str, ok: Callable[[float], bool]) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if math.isfinite(v) and ok(v):
        return v
    message = (f"{where + ': ' if where else ''}{name} must be {expected}{f' [{unit}]' if unit else ''}"
               f"{f' ({hint})' if hint else ''}, got {value!r}")
    raise error(message)
