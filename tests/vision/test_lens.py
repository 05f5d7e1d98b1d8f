"""Tests of pkmcal.vision.lens: comparing lens models over the image, the distortion field."""

import numpy as np
import pytest

from pkmcal.vision.intrinsics import Intrinsics
from pkmcal.vision.lens import (INTRINSICS_PARAMETERS, distortion_field, intrinsics_table, pixel_lattice,
                                undistortion_difference)

W, H = 700, 875
K = [[2000.0, 0.0, 351.0], [0.0, 2001.0, 436.0], [0.0, 0.0, 1.0]]


def lens(k1=-0.3, k2=0.1, k3=0.0):
    return Intrinsics(K, [k1, k2, 1e-4, -2e-4, k3], W, H)


def test_pixel_lattice_is_mgrid_row_by_row():
    pix, shape = pixel_lattice(W, H, 5)
    ys, xs = np.mgrid[0:H:5, 0:W:5]
    assert shape == xs.shape == (175, 140)
    np.testing.assert_array_equal(pix, np.column_stack([xs.ravel(), ys.ravel()]).astype(float))
    pix, shape = pixel_lattice(W, H, 60, start=20)
    assert pix[0].tolist() == [20.0, 20.0] and pix[1].tolist() == [80.0, 20.0]
    assert pix[:, 0].max() < W and pix[:, 1].max() < H and shape == (15, 12)


@pytest.mark.parametrize("kw, match", [({"step": 0}, "step"), ({"step": 2.5}, "step"), ({"width": -1}, "width"),
                                       ({"start": -3}, "start"), ({"height": True}, "height")])
def test_pixel_lattice_refuses_bad_sizes(kw, match):
    args = {"width": W, "height": H, "step": 5, **kw}
    with pytest.raises(ValueError, match=match):
        pixel_lattice(**args)


def test_undistortion_difference():
    a = lens()
    assert np.all(undistortion_difference(a, a) == 0)
    pinhole = Intrinsics(K, np.zeros(5), W, H)      # undistorts nothing: the difference is a's own correction
    d = undistortion_difference(a, pinhole, step=25)
    pix, shape = pixel_lattice(W, H, 25)
    np.testing.assert_allclose(d, np.hypot(*(a.undistort_points(pix) - pix).T).reshape(shape), atol=1e-9)
    assert d.shape == shape
    centre = d[round(436 / 25), round(351 / 25)]
    assert d[0, 0] > 10 * centre and d[-1, -1] > 10 * centre     # the distortion grows towards the corners
    # symmetric in its arguments, and k2 against k3 makes a difference only far from the centre
    b = lens(k2=0.0, k3=0.5)
    np.testing.assert_allclose(undistortion_difference(a, b, step=25), undistortion_difference(b, a, step=25))
    assert undistortion_difference(a, b, step=25, width=350, height=400).shape == pixel_lattice(350, 400, 25)[1]


def test_distortion_field_is_barrel_and_inverts():
    a = lens()
    pix, shift = distortion_field(a)
    assert pix.shape == shift.shape == (15 * 12, 2)
    np.testing.assert_allclose(a.undistort_points(pix + shift), pix, atol=1e-6)
    rel = pix - [a.cx, a.cy]
    far = np.hypot(*rel.T) > 100
    assert np.all(np.sum(shift[far] * rel[far], axis=1) < 0)          # k1 < 0: towards the centre
    pix, shift = distortion_field(a, step=351, start=0)                # (0, 0), (351, 0), (0, 351), ...
    assert pix.tolist()[:2] == [[0.0, 0.0], [351.0, 0.0]]


def test_intrinsics_table():
    a, b = lens(), lens(k3=0.2)
    t = intrinsics_table({"a": a, "b": b})
    assert list(t.index) == list(INTRINSICS_PARAMETERS) and list(t.columns) == ["a", "b"]
    assert t.loc["fx", "a"] == 2000.0 and t.loc["cy", "b"] == 436.0
    np.testing.assert_array_equal(t["b"].to_numpy()[4:], b.dist)
    with pytest.raises(ValueError, match="'four'"):
        intrinsics_table({"four": Intrinsics(K, [-0.3, 0.1, 0.0, 0.0], W, H)})
