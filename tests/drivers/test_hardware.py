"""Checks of a real rig: run with ``python -m pytest tests/drivers/test_hardware.py --hardware=RIGFILE``.

Skipped without ``--hardware``. They move the machine only after homing, and
only down from the homed position by a few millimetres above the centre (a
delta homes at the top of its travel), so they cannot touch the table. Keep a
hand on the machine's stop button anyway.
"""

import numpy as np
import pytest


def test_indicator_reads_a_number_in_its_range(hardware_rig):
    ind = hardware_rig.indicator
    if ind is None:
        pytest.skip("the rig has no indicator")
    values = [ind.read() for _ in range(3)]
    for v in values:
        assert np.isfinite(v), v
        assert -ind.resolution / 2 <= v <= ind.travel + ind.resolution / 2, \
            f"reading {v} mm outside the travel 0..{ind.travel} mm: zero the indicator with the spindle free"
        steps = v / ind.resolution
        assert abs(steps - round(steps)) < 1e-6, f"reading {v} is not a multiple of the resolution {ind.resolution}"
    # nothing moves between the readings: they agree to a few display steps
    assert max(values) - min(values) <= 5 * ind.resolution, values


def test_machine_homes_reports_its_position_and_moves(hardware_rig):
    m = hardware_rig.machine
    m.home()
    home = np.asarray(m.position, dtype=float)
    assert home.shape == (3,) and np.isfinite(home).all(), home
    target = np.array([0.0, 0.0, home[2] - 5.0])
    envelope = getattr(hardware_rig, "envelope", None)
    if envelope is not None and not envelope.contains(target):
        pytest.skip(f"{target} is outside the rig's envelope")
    m.move_to(target, speed=10.0)
    m.wait_until_stopped()
    np.testing.assert_allclose(m.position, target, atol=1e-3)
    query = getattr(m, "query_position", None)
    if callable(query):
        np.testing.assert_allclose(query(), target, atol=0.02)   # the firmware's own report
    m.move_to(home, speed=10.0)
    m.wait_until_stopped()


def test_outputs_switch_on_and_off(hardware_rig):
    m = hardware_rig.machine
    names = list(getattr(m, "outputs", {}) or ["laser", "leds"])
    for name in names:
        m.set_output(name, 1.0)
        m.set_output(name, 0.0)
    with pytest.raises(ValueError):
        m.set_output(names[0], 1.5)


def test_camera_grabs_a_frame_of_the_right_size(hardware_rig):
    cam = hardware_rig.camera
    if cam is None:
        pytest.skip("the rig has no camera")
    img = cam.grab()
    assert img.shape == (cam.height, cam.width) and img.dtype == np.uint8
    assert 0 < img.mean() < 255, "the frame is all black or all white: check the exposure and the lights"
