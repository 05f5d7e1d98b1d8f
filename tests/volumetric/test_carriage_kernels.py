"""The carriage scheme's compiled lattice lookup against the numpy code it replaced."""

import numpy as np
import pytest

from pkmcal.volumetric.carriage import _R_STEP, _bilinear, _node_table


def _numpy_bilinear(table, xy):
    """The numpy version (one ``take`` per corner and component), kept as the reference."""
    x0, y0, nx, ny, nodes = table
    u = (xy[:, 0] - x0) * (1.0 / _R_STEP)
    v = (xy[:, 1] - y0) * (1.0 / _R_STEP)
    with np.errstate(invalid="ignore"):
        i = np.clip(np.nan_to_num(u, nan=0.0, posinf=1e18, neginf=-1e18).astype(np.intp), 0, nx - 1)
        j = np.clip(np.nan_to_num(v, nan=0.0, posinf=1e18, neginf=-1e18).astype(np.intp), 0, ny - 1)
    fx = np.clip(u - i, 0.0, 1.0)
    fy = np.clip(v - j, 0.0, 1.0)
    row = ny + 1
    idx = i * row + j
    out = np.empty((len(xy), len(nodes)))
    for k, t in enumerate(nodes):
        c00, c01, c10, c11 = t.take(idx), t.take(idx + 1), t.take(idx + row), t.take(idx + row + 1)
        a = c00 + fy * (c01 - c00)
        b = c10 + fy * (c11 - c10)
        out[:, k] = a + fx * (b - a)
    return out


@pytest.mark.parametrize("components", [(0, 1, 2), (0, 1)])
def test_lattice_lookup_equals_the_numpy_version(components):
    rng = np.random.default_rng(len(components))
    values = rng.normal(size=(41, 37, 3))
    table = _node_table(-20.5, -18.0, values, components=components)
    xy = rng.uniform(-40.0, 40.0, (20000, 2))          # inside, beyond every edge, and the nodes themselves
    xy[:4] = [[-20.5, -18.0], [19.5, 18.0], [0.0, 0.0], [-20.5 + 3 * _R_STEP, -18.0 + 7 * _R_STEP]]
    got = _bilinear(table, xy)
    np.testing.assert_array_equal(got, _numpy_bilinear(table, xy))
    # at a node, the node's value
    np.testing.assert_array_equal(got[0], values[0, 0, list(components)])
    np.testing.assert_array_equal(got[3], values[3, 7, list(components)])


def test_nan_gives_nan_and_infinity_the_edge():
    """As the numpy version: NaN propagates, an infinite coordinate reads the edge cell (beyond the lattice)."""
    values = np.arange(75, dtype=float).reshape(5, 5, 3)
    table = _node_table(0.0, 0.0, values)
    pts = np.array([[np.nan, 1.0], [1.0, np.inf], [-np.inf, 2.0], [1.5, 1.5]])
    got = _bilinear(table, pts)
    assert np.isnan(got[0]).all() and np.isfinite(got[1:]).all()
    np.testing.assert_array_equal(got[1], values[1, 4])
    np.testing.assert_array_equal(got[2], values[0, 2])
    np.testing.assert_array_equal(got[1:], _numpy_bilinear(table, pts)[1:])
