"""Tests of pkmcal.common.checks: the value back as a float, or a message naming the place, field and value."""

import re

import numpy as np
import pytest

from pkmcal.board import board_layout
from pkmcal.common.checks import finite, finite_vector, non_negative, positive, whole
from pkmcal.drivers.controller import GcodeController
from pkmcal.drivers.digimatic import DigimaticIndicator
from pkmcal.drivers.safety import Envelope, check_compensation
from pkmcal.export.gcode import compensate_lines
from pkmcal.kinematics import DeltaGeometry
from pkmcal.sim.world import SimWorld
from pkmcal.vision.engraved import ScanError, detect_marks
from pkmcal.workspace import CircularGrid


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


def test_strict_takes_only_a_real_number_as_it_is():
    assert positive(np.float32(0.5), "travel", strict=True) == 0.5
    assert positive(3, "travel", strict=True) == 3.0
    for bad in (True, np.bool_(True), "2.5", None, b"1"):
        with pytest.raises(ValueError, match=rf"^travel must be a positive number, got {re.escape(repr(bad))}$"):
            positive(bad, "travel", strict=True)
    with pytest.raises(ValueError, match=r"^field 'z' must be a finite number, got '1'$"):
        finite("1", "field 'z'", strict=True)


def test_maximum_is_inclusive_and_named():
    assert positive(1, "darkness", maximum=1) == 1.0
    assert non_negative(0, "value", maximum=1) == 0.0
    with pytest.raises(ValueError, match=r"^darkness must be a positive number <= 1, got 1.5$"):
        positive(1.5, "darkness", maximum=1)
    with pytest.raises(ValueError, match=r"^value must be a non-negative number <= 1, got 2$"):
        non_negative(2, "value", maximum=1)


@pytest.mark.parametrize("value, expected", [(-3, -3.0), ("0.25", 0.25), (np.float64(1e9), 1e9)])
def test_finite_returns_the_float(value, expected):
    out = finite(value, "z_min")
    assert out == expected and type(out) is float


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, "low", None])
def test_finite_refuses_what_is_not_a_finite_number(value):
    with pytest.raises(ValueError, match=rf"^z_min must be a finite number \[mm\], got {re.escape(repr(value))}$"):
        finite(value, "z_min", unit="mm")


def test_finite_bounds():
    assert finite(0.002, "tolerance", minimum=0.002) == 0.002
    with pytest.raises(ValueError, match=r"^tolerance must be a finite number >= 0.002 \[mm\] \(twice the "
                                         r"output resolution\), got 0.001$"):
        finite(0.001, "tolerance", unit="mm", hint="twice the output resolution", minimum=0.002)
    with pytest.raises(ValueError, match=r"^x must be a finite number from -1 to 1, got 1.5$"):
        finite(1.5, "x", minimum=-1, maximum=1)
    with pytest.raises(ValueError, match=r"^x must be a finite number <= 0.5, got 1$"):
        finite(1, "x", maximum=0.5)


@pytest.mark.parametrize("value, expected", [(6, 6), (6.0, 6), (np.int64(7), 7), (np.float32(2.0), 2), (0, 0)])
def test_whole_returns_the_int(value, expected):
    out = whole(value, "cycles")
    assert out == expected and type(out) is int


@pytest.mark.parametrize("value", [2.5, True, False, np.bool_(True), "6", None, np.nan, np.inf, [1]])
def test_whole_refuses_what_is_not_a_whole_number(value):
    with pytest.raises(ValueError, match=rf"^cycles must be a whole number, got {re.escape(repr(value))}$"):
        whole(value, "cycles")


def test_whole_bounds_and_strict():
    assert whole(2, "decimals", minimum=2, maximum=8) == 2 and whole(8, "decimals", minimum=2, maximum=8) == 8
    with pytest.raises(ValueError, match=r"^decimals must be a whole number from 2 to 8, got 9$"):
        whole(9, "decimals", minimum=2, maximum=8)
    with pytest.raises(ValueError, match=r"^camera width must be a whole number >= 16 \[px\], got 8$"):
        whole(8, "camera width", unit="px", minimum=16)
    with pytest.raises(ValueError, match=r"^n must be a whole number <= 3, got 4$"):
        whole(4, "n", maximum=3)
    assert whole(np.int32(64), "field 'width'", strict=True) == 64
    with pytest.raises(ValueError, match=r"^f.toml: field 'width' must be a whole number, got 64.0$"):
        whole(64.0, "field 'width'", "f.toml", strict=True)


def test_finite_vector_returns_a_tuple_of_floats():
    out = finite_vector(np.array([1, 2], dtype=np.int64), "laser_offset", size=2)
    assert out == (1.0, 2.0) and all(type(v) is float for v in out)
    assert finite_vector([350.0], "rod_length", size=3, broadcast=True) == (350.0,) * 3
    assert finite_vector((1, 2, 3), "rod_length", size=3, broadcast=True) == (1.0, 2.0, 3.0)


@pytest.mark.parametrize("value", [(1.0,), (1.0, 2.0, 3.0), (0.0, np.inf), ("a", 1), None, 5.0, [[1.0, 2.0]]])
def test_finite_vector_refuses_a_wrong_size_or_a_non_finite_number(value):
    with pytest.raises(ValueError, match=rf"^home: center must be 2 finite numbers \[mm\] \(x, y\), "
                                         rf"got {re.escape(repr(value))}$"):
        finite_vector(value, "center", "home", size=2, unit="mm", hint="x, y")


def test_finite_vector_broadcast_says_a_single_number_will_do():
    with pytest.raises(ValueError, match=r"^rod_length must be a finite number or 3 finite numbers, got \(1.0, 2.0\)$"):
        finite_vector((1.0, 2.0), "rod_length", size=3, broadcast=True)


def test_the_users_raise_through_it():
    with pytest.raises(ScanError, match=r"dpi must be a positive number \(the scan's resolution"):
        detect_marks(np.full((50, 50), 230, np.uint8), -300)
    with pytest.raises(ValueError, match=r"max_correction must be a positive number \[mm\], got 0"):
        check_compensation(None, [[0.0, 0.0, 0.0]], max_correction=0)
    with pytest.raises(ValueError, match=r"envelope radius must be a positive number \[mm\], got -1.0"):
        Envelope(-1, 0, 10)
    with pytest.raises(ValueError, match=r"timeout must be a positive number \[s\], got 0"):
        GcodeController(None, envelope=Envelope(100, 0, 10), timeout=0, connect=False)


class _Identity:
    def command_from_physical(self, targets, *, extrapolate=False):
        return np.asarray(targets, dtype=float)


def test_more_users_raise_through_it():
    with pytest.raises(ValueError, match=r"^DeltaGeometry.rod_length of tower B must be a positive number \[mm\], "
                                         r"got 0.0$"):
        DeltaGeometry(rod_length=(350.0, 0.0, 350.0))
    with pytest.raises(ValueError, match=r"^grid spacing must be a positive number \[mm\], got nan$"):
        CircularGrid(100.0, np.nan)
    with pytest.raises(ValueError, match=r"^SimWorld.wait: seconds must be a non-negative number \[s\]"):
        SimWorld().wait(-1.0)
    with pytest.raises(ValueError, match=r"^chunk_lines must be a whole number >= 1 \(lines compensated together\), "
                                         r"got 0$"):
        list(compensate_lines(["G1 X0 Y0 Z10"], _Identity(), chunk_lines=0))
    with pytest.raises(ValueError, match=r"^decimals must be a whole number from 0 to 6 \(of the coordinates sent\), "
                                         r"got 7$"):
        GcodeController(None, envelope=Envelope(100, 0, 10), decimals=7, connect=False)
    with pytest.raises(ValueError, match=r"^Digimatic indicator: 'travel' must be a positive number \[mm\], got '12.7'$"):
        DigimaticIndicator(None, travel="12.7")
    with pytest.raises(ValueError, match=r"^square side must be a positive number \[mm\], got True$"):
        board_layout(True)
