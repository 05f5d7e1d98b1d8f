"""The laser spot's coarse search (compiled for issue 14's speed) against a known spot.

Synthetic laser images of every size the search downscales differently (coarse steps 2 to 8):
a Gaussian spot at a known sub-pixel position, alone (the brightest pixel stands out: the fast
search) or dim on a black square beside brighter white squares (the top-hat search over the
downscaled image); both must find it and the fit must put it where it is. A spot cut by the image
edge must be refused, a blank image must say no spot was found.
"""

import numpy as np
import pytest

from pkmcal.vision.corners import DetectionFailure
from pkmcal.vision.spot import locate_spot_weighted


def laser_image(shape, centre, peak, sigma=4.0, board=None, seed=0):
    """(H, W) uint8: noise, optionally a board under room light, and a Gaussian spot [DN]."""
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.full(shape, 6.0)
    if board is not None:
        square, white = board
        img += white * (((xx // square) + (yy // square)) % 2 == 0)
    img += peak * np.exp(-0.5 * ((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / sigma ** 2)
    img += rng.normal(0.0, 1.0, shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("shape", [(180, 200), (270, 300), (360, 420), (875, 700), (701, 566)])
def test_a_bright_spot_is_found_where_it_is(shape):
    centre = (shape[1] * 0.43 + 0.37, shape[0] * 0.58 - 0.21)
    s = locate_spot_weighted(laser_image(shape, centre, peak=180.0))
    assert s.method == "gauss" and np.hypot(*(s.center_px - centre)) < 0.05


@pytest.mark.parametrize("shape", [(180, 200), (270, 300), (875, 700)])
def test_a_dim_spot_beside_brighter_white_squares_is_found(shape):
    square = 60
    # The centre of a black square (i + j odd), the spot dimmer than the white squares around it.
    centre = (2.5 * square + 0.3, 1.5 * square - 0.4)
    img = laser_image(shape, centre, peak=25.0, sigma=3.0, board=(square, 40.0), seed=1)
    assert img.max() > 40 and img[int(centre[1]), int(centre[0])] < 40
    s = locate_spot_weighted(img)
    assert np.hypot(*(s.center_px - centre)) < 0.2, s.center_px


def test_a_spot_cut_by_the_edge_and_no_spot_are_refused():
    with pytest.raises(DetectionFailure) as info:
        locate_spot_weighted(laser_image((300, 400), (396.0, 150.0), peak=180.0))
    assert info.value.reason == "spot_outside_view"
    with pytest.raises(DetectionFailure) as info:
        locate_spot_weighted(laser_image((300, 400), (-100.0, -100.0), peak=0.0))
    assert info.value.reason == "spot_not_found"
