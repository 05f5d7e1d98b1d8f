"""The compiled kernels of the local corner detector against their references (issue 14, speed).

The corner detector's hot steps run as numba kernels written with plain loops. Each test here pits
one against ground truth (a known homography, a board of known square size, known directions) or
against the numpy / OpenCV code it replaced, which is kept here as the reference; the detector's
behaviour on whole views is tested in test_vision.py and test_corner_defects.py.
"""

import cv2
import numpy as np
import pytest

from pkmcal.vision.corners import (
    _candidates_kernel,
    _fit_h,
    _label_lattice,
    _median,
    _two_directions,
    detect_corners_opencv,
    parse_image_axes,
    square_size_estimate,
)


def board(shape, square, angle_deg=20.0, origin=(7.0, 3.0), blur=1.2, seed=0):
    """A chessboard image (H, W) uint8 with squares of ``square`` px, turned by ``angle_deg``,
    dark 40 and light 210 DN, blurred and a little noisy."""
    a = np.radians(angle_deg)
    yy, xx = np.mgrid[0:shape[0] * 2, 0:shape[1] * 2] / 2.0 - 0.25
    u = ((xx - origin[0]) * np.cos(a) + (yy - origin[1]) * np.sin(a)) / square
    v = (-(xx - origin[0]) * np.sin(a) + (yy - origin[1]) * np.cos(a)) / square
    img = np.where((np.floor(u) + np.floor(v)) % 2 == 0, 210.0, 40.0)
    img = cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), blur)
    img += np.random.default_rng(seed).normal(0, 2.0, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def apply_h(H, p):
    p = np.asarray(p, float).reshape(-1, 2)
    q = p @ H[:2, :2].T + H[:2, 2]
    return q / (p @ H[2, :2] + H[2, 2])[:, None]


H_TRUE = np.array([[52.0, 6.0, 101.0], [-4.0, 47.0, 83.0], [2e-3, -1.5e-3, 1.0]])


def test_median_is_numpys_for_odd_and_even_lengths_ties_and_infinities():
    rng = np.random.default_rng(1)
    for n in range(1, 41):
        a = rng.integers(0, 6, n).astype(float)          # many ties
        if n % 7 == 0:
            a[rng.integers(0, n)] = np.inf
        before = a.copy()
        assert _median(a) == np.median(a), a
        assert np.array_equal(a, before)                  # the input is left as it was
        b = rng.normal(size=n)
        assert _median(b) == np.median(b)


def test_the_homography_fit_recovers_a_known_homography():
    I, J = np.meshgrid(np.arange(5), np.arange(4))
    labels = np.stack([I.ravel(), J.ravel()], axis=1)
    for lab in (labels, labels[[0, 4, 15, 19]]):         # 20 points, and the 4-point case
        H = _fit_h(lab, apply_h(H_TRUE, lab))
        assert H is not None
        assert np.allclose(H, H_TRUE, rtol=1e-10, atol=1e-12)


def reference_dlt(labels, px):
    """The normalised DLT as it was before the speed work: LAPACK's SVD of the full system."""
    def norm(p):
        c = p.mean(axis=0)
        k = np.sqrt(2.0) / max(np.sqrt(((p - c) ** 2).sum(axis=1).mean()), 1e-12)
        return np.array([[k, 0, -k * c[0]], [0, k, -k * c[1]], [0, 0, 1.0]])
    Ts, Td = norm(labels), norm(px)
    a = labels * Ts[0, 0] + Ts[:2, 2]
    b = px * Td[0, 0] + Td[:2, 2]
    A = np.zeros((2 * len(a), 9))
    A[0::2, 0:2], A[0::2, 2] = a, 1.0
    A[1::2, 3:5], A[1::2, 5] = a, 1.0
    A[0::2, 6:9] = -b[:, :1] * np.column_stack([a, np.ones(len(a))])
    A[1::2, 6:9] = -b[:, 1:] * np.column_stack([a, np.ones(len(a))])
    Hn = np.linalg.svd(A)[2][8].reshape(3, 3)
    H = np.linalg.inv(Td) @ Hn @ Ts
    return H / H[2, 2]


def test_the_homography_fit_is_the_least_squares_dlt_on_noisy_corners():
    rng = np.random.default_rng(3)
    I, J = np.meshgrid(np.arange(6), np.arange(5))
    labels = np.stack([I.ravel(), J.ravel()], axis=1).astype(float)
    for _ in range(5):
        px = apply_h(H_TRUE, labels) + rng.normal(0, 0.3, (len(labels), 2))
        H = _fit_h(labels, px)
        assert np.allclose(H, reference_dlt(labels, px), rtol=1e-9, atol=1e-12)


def test_the_homography_fit_refuses_sets_that_do_not_determine_one():
    line = np.array([[0, 0], [1, 0], [2, 0], [3, 0], [4, 0]])
    assert _fit_h(line, apply_h(H_TRUE, line)) is None
    three_on_a_line = np.array([[0, 0], [1, 0], [2, 0], [0, 1]])
    assert _fit_h(three_on_a_line, apply_h(H_TRUE, three_on_a_line)) is None


def reference_square_size(gray, tiles=3):
    """square_size_estimate as it was before the speed work (OpenCV Sobel pair, numpy tiles)."""
    k = int(max(2, min(8, min(gray.shape) // 150)))
    sm = np.ascontiguousarray(gray[::k, ::k], dtype=np.float32)
    g = cv2.magnitude(cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
    th, tw = sm.shape[0] // tiles, sm.shape[1] // tiles
    t = sm[:th * tiles, :tw * tiles].reshape(tiles, th, tiles, tw)
    gt = g[:th * tiles, :tw * tiles].reshape(tiles, th, tiles, tw)
    contrast = 2.0 * t.std(axis=(1, 3))
    grad = gt.mean(axis=(1, 3))
    keep = (contrast >= 0.5 * contrast.max()) & (contrast >= 8.0)
    return float((2.0 * contrast[keep] / np.maximum(grad[keep], 1e-9)).min() * k) if keep.any() else None


@pytest.mark.parametrize("shape, square", [((875, 700), 160.0), ((480, 640), 45.0), ((301, 317), 24.0)])
def test_square_size_estimate_is_the_reference_and_near_the_truth(shape, square):
    img = board(shape, square)
    s = square_size_estimate(img)
    assert s == pytest.approx(reference_square_size(img), rel=1e-5)
    # a scale chooser (about 12 coarse px a square): a quarter off at most on a board filling the view
    assert s == pytest.approx(square, rel=0.25)
    assert square_size_estimate(np.full(shape, 128, np.uint8)) is None


def reference_candidates(f, ixx, iyy, ixy, contrast, step):
    """The coarse search's candidates as numpy found them before the speed work, without the ring test."""
    resp = (ixy * ixy - ixx * iyy) / (16.0 * contrast * contrast)
    peak = cv2.dilate(resp, np.ones((5, 5), np.uint8))
    cand = (resp >= peak) & (resp > 0.004) & (resp > 0.1 * max(float(resp.max()), 1e-12))
    cand[:1, :] = cand[-1:, :] = False
    cand[:, :1] = cand[:, -1:] = False
    ys, xs = np.nonzero(cand)
    r0 = resp[ys, xs]
    dx = 0.5 * (resp[ys, xs - 1] - resp[ys, xs + 1]) / np.minimum(resp[ys, xs - 1] + resp[ys, xs + 1] - 2 * r0, -1e-12)
    dy = 0.5 * (resp[ys - 1, xs] - resp[ys + 1, xs]) / np.minimum(resp[ys - 1, xs] + resp[ys + 1, xs] - 2 * r0, -1e-12)
    cs = np.stack([xs + np.clip(dx, -0.5, 0.5), ys + np.clip(dy, -0.5, 0.5)], axis=1)
    return (cs + 0.5) * step - 0.5


@pytest.mark.parametrize("step", [2, 5, 8])
def test_the_saddle_candidates_are_numpys_to_the_bit(step):
    img = board((875, 700), 150.0, angle_deg=-12.0, blur=1.5, seed=step)
    hs, ws = img.shape[0] // step, img.shape[1] // step
    small = cv2.resize(img[:hs * step, :ws * step], (ws, hs), interpolation=cv2.INTER_LINEAR)
    f = cv2.GaussianBlur(small.astype(np.float32), (0, 0), 1.0)
    ixx, iyy, ixy = (cv2.Sobel(f, cv2.CV_32F, dx, dy, ksize=3) for dx, dy in ((2, 0), (0, 2), (1, 1)))
    contrast = 170.0
    # the kernel also applies the X-junction ring test: what it keeps is numpy's saddles, some left out
    pts, n_saddles, _, _ = _candidates_kernel(f, ixx, iyy, ixy, np.float32(16.0 * contrast * contrast), contrast, step)
    ref = reference_candidates(f, ixx, iyy, ixy, contrast, step)
    assert n_saddles == len(ref) > 0
    kept = [int(np.flatnonzero((ref == p).all(axis=1))[0]) for p in pts]      # each is exactly one of numpy's
    assert kept == sorted(kept) and len(pts) >= 4


def test_two_directions_finds_both_directions_of_a_sheared_lattice():
    rng = np.random.default_rng(5)
    a = np.concatenate([np.radians(12.0) + rng.normal(0, 0.01, 40), np.radians(71.0) + rng.normal(0, 0.01, 30),
                        np.radians(12.0 + 180.0) + rng.normal(0, 0.01, 10)])        # mod pi: the same direction
    d = np.sort(np.degrees(np.mod(_two_directions(a), np.pi)))
    assert d == pytest.approx([12.0, 71.0], abs=0.5)
    assert _two_directions(np.radians(30.0) + rng.normal(0, 0.01, 50)) is None


def test_of_two_candidates_on_one_label_the_better_fitting_is_kept():
    I, J = np.meshgrid(np.arange(5), np.arange(4))
    labels = np.stack([I.ravel(), J.ravel()], axis=1)
    px = apply_h(H_TRUE, labels)
    extra = px[7] + [0.9, -0.6]                         # a second candidate on label (2, 1), 1.1 px off
    pts = np.concatenate([px[:7], [extra], px[7:]])
    axes = parse_image_axes("x+y+")
    idx, lab, H, _ = _label_lattice(pts, axes, reproj_tol=2.0)
    assert 7 not in idx and len(idx) == len(labels)
    assert np.array_equal(lab, labels - labels.min(axis=0))


def test_a_rendered_view_is_labelled_and_located_as_its_truth():
    img = board((480, 640), 60.0, angle_deg=8.0, blur=1.0, seed=2)
    found = detect_corners_opencv(img, image_axes="x+y+")
    a = np.radians(8.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    uv = (found.image_px - [7.0, 3.0]) @ R / 60.0       # board coordinates of the corners [squares]
    assert np.abs(uv - np.rint(uv)).max() < 0.02         # each on a true corner, to 1.2 px / 60
    assert len(np.unique(np.rint(uv) - found.labels, axis=0)) == 1      # one shift: every label right
    assert found.quality["n_missing"] == 0 and len(found) == found.quality["n_expected"]
