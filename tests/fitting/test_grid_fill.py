"""The grid fitters' fill of unmeasured nodes, computed once per node mask (pkmcal.fitting.grid._fill_operator)
against the fill computed directly from the values, as it was before it was cached."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pkmcal.fitting import BicubicGridFitter, BilinearGridFitter
from pkmcal.fitting.grid import _fill_operator


def _direct_fill(measured, nodes, ni, nj, reach):
    """The fill written out from the values (16-neighbour local quadratic within ``reach`` nodes,
    inverse-distance weights of 4 nearest beyond)."""
    grid_i, grid_j = np.divmod(np.arange(ni * nj), nj)
    known = np.column_stack([grid_i[measured], grid_j[measured]]).astype(float)
    query = np.column_stack([grid_i[~measured], grid_j[~measured]]).astype(float)
    out = np.empty(len(query))
    known_vals = nodes[measured]
    dist, nn = cKDTree(known).query(query, k=min(16, len(known)))
    near = dist[:, 0] <= reach + 1e-9
    for q in np.flatnonzero(near):
        dx, dy = known[nn[q], 0] - query[q, 0], known[nn[q], 1] - query[q, 1]
        A = np.column_stack([np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy])
        out[q] = np.linalg.lstsq(A, known_vals[nn[q]], rcond=None)[0][0]
    src = np.concatenate([known, query[near]])
    src_vals = np.concatenate([known_vals, out[near]])
    for q in np.flatnonzero(~near):
        d, idx = cKDTree(src).query(query[q], k=4)
        out[q] = np.sum(src_vals[idx] / d) / np.sum(1.0 / d)
    return out


def _disc(radius, spacing, rng, missing=0.0):
    g = np.array([[x, y] for x in np.arange(-radius, radius + 1e-9, spacing)
                  for y in np.arange(-radius, radius + 1e-9, spacing) if x * x + y * y <= radius ** 2 + 1e-9])
    return g[rng.random(len(g)) >= missing]


@pytest.mark.parametrize("cls", [BicubicGridFitter, BilinearGridFitter])
@pytest.mark.parametrize("radius, missing", [(60.0, 0.0), (60.0, 0.3), (120.0, 0.1), (30.0, 0.0)])
def test_cached_fill_equals_the_direct_fill(cls, radius, missing):
    rng = np.random.default_rng(int(radius) + int(100 * missing))
    pts = _disc(radius, 10.0, rng, missing)
    for trial in range(2):          # the second fit on the same mask is served the cached operator
        vals = rng.normal(size=len(pts)) + 0.002 * pts[:, 0] ** 2 / radius
        f = cls(spacing=10.0).fit(pts, vals)
        ni, nj = f.nodes_.shape
        measured = f.measured_.ravel()
        want = _direct_fill(measured, f.nodes_.ravel(), ni, nj, cls._fill_reach)
        np.testing.assert_allclose(f.nodes_.ravel()[~measured], want, rtol=0, atol=1e-10)


def test_fill_of_a_line_of_nodes_degrades_gracefully():
    """Measured nodes on two lines only: the local systems are rank deficient; the fill stays finite."""
    pts = np.array([[x, y] for x in np.arange(0.0, 91.0, 10.0) for y in (0.0, 10.0)])
    f = BicubicGridFitter(spacing=10.0).fit(pts, pts[:, 0] / 90.0)
    assert np.isfinite(f.nodes_).all()
    np.testing.assert_allclose(f.predict(pts), pts[:, 0] / 90.0, atol=1e-9)


def test_operator_is_per_mask_and_read_only():
    m1 = np.zeros(36, bool)
    m1[[7, 8, 9, 10, 13, 14, 15, 16, 19, 20, 21, 22]] = True
    m2 = m1.copy()
    m2[[25, 26, 27, 28]] = True
    a = _fill_operator(m1.tobytes(), 6, 6, 3.0)
    b = _fill_operator(m2.tobytes(), 6, 6, 3.0)
    assert len(a.near) == 24 and len(b.near) == 20
    assert _fill_operator(m1.tobytes(), 6, 6, 3.0) is a
    with pytest.raises(ValueError):
        a.near_weights[0, 0] = 1.0
