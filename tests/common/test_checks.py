"""Tests of pkmcal.common.checks: the value back as a float, or a message naming the place, field and value."""

import numpy as np
import pytest

from pkmcal.common.checks import non_negative, positive
from pkmcal.drivers.controller import GcodeController
from pkmcal.drivers.safety import Envelope, check_compensation
from pkmcal.vision.engraved import ScanError, detect_marks


@pytest.mark.parametrize("value, expected", [(2.5, 2.5), ("2.5", 2.5), (np.float32(0.5), 0.5), (3, 3.0),
                                             (1e-300, 1e-300)])
def test_positive_returns_the_float(value, expected):
    out = positive(value, "timeout")
    assert out == expected and type(out) is float


@pytest.mark.parametrize("value", [0, -1.0, np.nan, np.inf, -np.inf, "fast", None, [1.0]])
def test_positive_refuses_and_names_the_field_and_the_value(value):
    with pytest.raises(ValueError) as info:
        positive(value, "timeout")
    assert str(info.value) == f"timeout must be a positive number, got {value!r}"


def test_the_message_names_where_the_value_came_from_its_unit_and_meaning():
    with pytest.raises(ValueError) as info:
        positive(0, "field 'radius'", "rig.toml, section [envelope]", unit="mm", hint="from the machine axis")
    assert str(info.value) == ("rig.toml, section [envelope]: field 'radius' must be a positive number [mm] "
                               "(from the machine axis), got 0")


def test_non_negative_accepts_zero():
    assert non_negative(0, "settle") == 0.0
    with pytest.raises(ValueError, match=r"^settle must be a non-negative number \[s\], got -0.5$"):
        non_negative(-0.5, "settle", unit="s")


def test_the_error_class_is_the_callers():
    class FieldError(ValueError):
        pass

    with pytest.raises(FieldError, match="dpi must be a positive number"):
        positive(-300, "dpi", error=FieldError)


def test_the_users_raise_through_it():
    with pytest.raises(ScanError, match=r"dpi must be a positive number \(the scan's resolution"):
        detect_marks(np.full((50, 50), 230, np.uint8), -300)
    with pytest.raises(ValueError, match=r"max_correction must be a positive number \[mm\], got 0"):
        check_compensation(None, [[0.0, 0.0, 0.0]], max_correction=0)
    with pytest.raises(ValueError, match=r"envelope radius must be a positive number \[mm\], got -1.0"):
        Envelope(-1, 0, 10)
    with pytest.raises(ValueError, match=r"timeout must be a positive number \[s\], got 0"):
        GcodeController(None, envelope=Envelope(100, 0, 10), timeout=0, connect=False)
