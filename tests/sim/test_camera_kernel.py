"""The simulated camera's compiled checkerboard (pkmcal.sim.camera._checker) against the numpy steps it
replaced, bit for bit: every simulated image, and so every vision figure, is unchanged by it."""

import numpy as np
import pytest

from pkmcal.sim import camera as C


def _square_wave(t, k, tmp):
    """The numpy version (in place): the +-1 square wave of the phase t, box-filtered."""
    np.floor(t, out=tmp)
    t -= tmp
    t -= 0.5
    np.abs(t, out=t)
    t *= -k
    t += 0.25 * k
    np.minimum(t, 1.0, out=t)
    np.maximum(t, -1.0, out=t)
    return t


def _numpy_checker(tu, tv, ku, kv, white, black):
    tu, tv = tu.copy(), tv.copy()
    tmp = np.empty_like(tu)
    _square_wave(tu, ku, tmp)
    _square_wave(tv, kv, tmp)
    tu *= tv
    tu *= 0.5 * (white - black)
    tu += 0.5 * (white + black)
    return tu


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_checker_equals_the_numpy_steps_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    shape = (37, 53)
    # phases of a few periods and of far from the origin (float32 loses the fraction there)
    tu = (rng.uniform(-3, 3, shape) * (10.0 ** rng.integers(0, 4, shape))).astype(np.float32)
    tv = rng.uniform(-40, 40, shape).astype(np.float32)
    tu[0, :4] = [0.25, 0.75, 0.5, np.float32(1e7)]       # square centres, an edge, a huge phase
    ku = np.float64(4.0 * 10.0 / rng.uniform(0.05, 0.5))    # slopes as _reflectance gives them (float64)
    kv = np.float64(4.0 * 10.0 / rng.uniform(0.05, 0.5))
    white, black = 0.85, 0.08
    want = _numpy_checker(tu, tv, ku, kv, white, black)
    got = tu.copy()
    C._checker(got.reshape(-1), tv.reshape(-1), -ku, 0.25 * ku, -kv, 0.25 * kv,
               np.float32(0.5 * (white - black)), np.float32(0.5 * (white + black)))
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, want)
    assert got.min() >= np.float32(black) and got.max() <= np.float32(white)
