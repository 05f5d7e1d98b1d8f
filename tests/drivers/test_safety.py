"""Tests of pkmcal.drivers.safety: the envelope, the correction limit, the load-time check."""

import json

import numpy as np
import pytest

from pkmcal.compensation import Compensation, Region
from pkmcal.drivers import DeviceError
from pkmcal.drivers.safety import (CorrectionError, Envelope, EnvelopeError, SafeCompensatedMachine,
                                   check_compensation, correction_size)
from pkmcal.fitting import PolynomialFitter
from pkmcal.workspace import CircularGrid

ENV = Envelope(130.0, -5.0, 300.0)


class RecordingMachine:
    def __init__(self):
        self.moves = []

    def home(self):
        pass

    def move_to(self, commanded, *, speed=None):
        self.moves.append(np.array(commanded, dtype=float))

    def wait_until_stopped(self):
        pass

    def set_output(self, name, value):
        pass

    @property
    def position(self):
        return self.moves[-1] if self.moves else np.zeros(3)


def fitted_compensation(scale=1.0, region_radius=120.0):
    """A cubic compensation of smooth deviations of about ``scale`` mm."""
    grid = CircularGrid(region_radius, 10.0)
    xy = grid.points[:, :2]
    u = xy / region_radius

    def fit(v):
        return PolynomialFitter(degree=3).fit(xy, v)

    return Compensation(x=fit(scale * 0.8 * u[:, 0] ** 2), y=fit(-scale * 0.5 * u[:, 0] * u[:, 1]),
                        z=fit(scale * 0.6 * (u[:, 1] ** 3 - 0.2)), region=Region((0.0, 0.0), region_radius))


# -- envelope --------------------------------------------------------------------------

def test_envelope_accepts_inside_and_names_the_limit_outside():
    np.testing.assert_array_equal(ENV.check([130.0, 0.0, -5.0]), [130, 0, -5])   # on the limits
    with pytest.raises(EnvelopeError, match=r"test point \(100\.000, 90\.000, 0\.000\) refused: it lies 134\.536 mm "
                                            r"from the machine axis, outside the envelope radius 130 mm"):
        ENV.check([100, 90, 0], what="test point")
    with pytest.raises(EnvelopeError, match="z -5.500 mm is below the envelope's z_min -5 mm"):
        ENV.check([0, 0, -5.5])
    with pytest.raises(EnvelopeError, match="z 300.100 mm is above the envelope's z_max 300 mm"):
        ENV.check([0, 0, 300.1])
    with pytest.raises(EnvelopeError, match="not a finite position"):
        ENV.check([0, np.inf, 0])
    with pytest.raises(EnvelopeError, match="not a position"):
        ENV.check([1, 2])
    e = None
    try:
        ENV.check([0, 0, 999])
    except EnvelopeError as exc:
        e = exc
    assert isinstance(e, DeviceError) and isinstance(e, ValueError)


def test_envelope_contains_and_round_trip():
    pts = np.array([[0, 0, 0], [131, 0, 0], [0, 0, 301], [np.nan, 0, 0], [-91, 91, 299]])
    np.testing.assert_array_equal(ENV.contains(pts), [True, False, False, False, True])
    assert Envelope.from_dict(ENV.to_dict()).to_dict() == ENV.to_dict()
    assert repr(ENV) == "Envelope(radius=130, z_min=-5, z_max=300)"


@pytest.mark.parametrize("args, words", [((0, 0, 1), "radius must be a positive"),
                                         ((np.nan, 0, 1), "radius must be a positive"),
                                         ((100, 5, 5), "z_min < z_max"),
                                         ((100, "a", 5), "must be numbers")])
def test_bad_envelope_is_refused(args, words):
    with pytest.raises(ValueError, match=words):
        Envelope(*args)


# -- the correction limit ------------------------------------------------------------------------

class Shift:
    def __init__(self, d):
        self.d = np.asarray(d, dtype=float)

    def command_from_physical(self, targets, *, extrapolate=False):
        return np.atleast_2d(np.asarray(targets, dtype=float)) + self.d


def test_safe_compensated_machine_passes_small_corrections():
    inner = RecordingMachine()
    m = SafeCompensatedMachine(inner, Shift([1.0, -2.0, 0.5]), max_correction=3.0)
    m.move_to([10, 20, 5])
    np.testing.assert_allclose(inner.moves[-1], [11, 18, 5.5])
    np.testing.assert_allclose(m.position, [10, 20, 5])


@pytest.mark.parametrize("shift, shown", [([3.0, 0.0, 0.5], "3.041 mm"), ([np.nan, 0, 0], "not finite")])
def test_safe_compensated_machine_refuses_a_large_correction(shift, shown):
    inner = RecordingMachine()
    m = SafeCompensatedMachine(inner, Shift(shift), max_correction=3.0)
    with pytest.raises(CorrectionError, match=rf"for target \(10\.000, 20\.000, 5\.000\) refused: its correction is "
                                              rf"{shown}, more than max_correction 3 mm"):
        m.move_to([10, 20, 5])
    assert inner.moves == []


def test_safe_compensated_machine_checks_its_envelope():
    inner = RecordingMachine()
    m = SafeCompensatedMachine(inner, Shift([2.0, 0, 0]), envelope=ENV)
    with pytest.raises(EnvelopeError, match=r"compensated command for target \(129\.000, 0\.000, 0\.000\)"):
        m.move_to([129, 0, 0])
    assert inner.moves == []


@pytest.mark.parametrize("bad", [0, -1, np.nan, "big"])
def test_max_correction_must_be_positive(bad):
    with pytest.raises(ValueError, match="max_correction must be a positive number"):
        SafeCompensatedMachine(RecordingMachine(), Shift([0, 0, 0]), max_correction=bad)


def test_a_real_compensation_runs_through_the_safe_machine():
    comp = fitted_compensation(scale=1.0)
    inner = RecordingMachine()
    m = SafeCompensatedMachine(inner, comp, max_correction=3.0)
    target = np.array([60.0, -30.0, 0.0])
    m.move_to(target)
    np.testing.assert_allclose(inner.moves[-1], comp.command_from_physical(target))


# -- load-time check -----------------------------------------------------------------------------

def test_check_compensation_returns_the_largest_correction():
    comp = fitted_compensation(scale=1.0)
    pts = CircularGrid(120.0, 5.0).points
    worst = check_compensation(comp, pts, max_correction=3.0, envelope=ENV)
    expected = correction_size(comp.command_from_physical(pts), pts).max()
    assert worst == pytest.approx(expected) and 0.5 < worst < 3.0


def test_check_compensation_refuses_a_corrupted_file(tmp_path):
    path = tmp_path / "comp.json"
    fitted_compensation(scale=1.0).save(path)
    d = json.loads(path.read_text())
    d["fitters"]["z"]["coefficients"] = [c * 1000.0 for c in d["fitters"]["z"]["coefficients"]]
    path.write_text(json.dumps(d))
    comp = Compensation.load(path)
    pts = CircularGrid(120.0, 10.0).points
    with pytest.raises(CorrectionError, match=rf"compensation {path} refused: \d+ of {len(pts)} checked target\(s\) "
                                              r"get a correction above max_correction 3 mm; the worst, target #\d+ "
                                              r"\(.*\), gets \d+\.\d{3} mm"):
        check_compensation(comp, pts, max_correction=3.0, source=str(path))


def test_check_compensation_with_the_envelope():
    comp = fitted_compensation(scale=2.0)
    pts = CircularGrid(120.0, 10.0).points
    with pytest.raises(EnvelopeError, match=r"command for target #\d+ .* outside\) .* refused"):
        check_compensation(comp, pts, max_correction=3.0, envelope=Envelope(120.5, -5, 300))


def test_check_compensation_input():
    with pytest.raises(ValueError, match=r"region_points must have shape \(N, 3\)"):
        check_compensation(Shift([0, 0, 0]), np.zeros((4, 2)))
