"""The batched corner refinement (detect.edge_junctions, corner_sigma_px) against
per-point runs and against OpenCV's own sub-pixel patch sampling."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.frontend.detect import subpix_patches, edge_junction, edge_junctions


def _wedges(rng: np.random.Generator, n_side: int = 4, cell: int = 32, ss: int = 8
            ) -> tuple[np.ndarray, np.ndarray]:
    """An image of n_side² bright wedges (anti-aliased, blurred, noisy) and their vertices."""
    size = n_side * cell
    ys, xs = np.mgrid[0:size * ss, 0:size * ss]
    x, y = (xs + 0.5) / ss - 0.5, (ys + 0.5) / ss - 0.5
    img = np.zeros((size * ss, size * ss), np.float32)
    vertices = []
    for i in range(n_side):
        for j in range(n_side):
            c = np.array([j * cell + cell / 2, i * cell + cell / 2]) + rng.uniform(-0.5, 0.5, 2)
            a1 = rng.uniform(0.0, 2 * np.pi)
            a2 = a1 + rng.uniform(np.radians(60), np.radians(120))
            cellmask = ((x >= j * cell) & (x < (j + 1) * cell)
                        & (y >= i * cell) & (y < (i + 1) * cell))
            ang = np.mod(np.arctan2(y - c[1], x - c[0]) - a1, 2 * np.pi)
            img[cellmask & (ang < a2 - a1)] = 1.0
            vertices.append(c)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA) * 0.8 + 0.05
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + rng.normal(0, 0.01, (size, size)).astype(np.float32)
    return img.astype(np.float32), np.array(vertices)


def test_edge_junctions_batched_equals_one_point_at_a_time():
    rng = np.random.default_rng(11)
    img, c = _wedges(rng)
    start = c + rng.uniform(-0.4, 0.4, c.shape)
    # the border point (no full window) and a flat-background point must fail, alone
    # and inside the batch, without disturbing the others
    start = np.vstack([start, [2.0, 2.0], [c[0, 0] + 14.0, c[0, 1] + 14.0]])
    uv, ok = edge_junctions(img, start, half=8, band=3.0, hole=2.5)
    for k in range(len(start)):
        uv1, ok1 = edge_junction(img, start[k], half=8, band=3.0, hole=2.5)
        assert ok1 == ok[k]
        np.testing.assert_allclose(uv1, uv[k], atol=1e-9)
    assert ok[:len(c)].all() and not ok[-2:].any()
    np.testing.assert_array_equal(uv[~ok], start[~ok])          # failures keep their input
    assert np.sqrt(np.mean(np.sum((uv[:len(c)] - c) ** 2, axis=1))) < 0.2   # px


def testsubpix_patches_match_opencv_get_rect_sub_pix():
    rng = np.random.default_rng(5)
    img = rng.uniform(0.0, 1.0, (40, 50)).astype(np.float32)
    uv = np.column_stack([rng.uniform(-2.0, 52.0, 30), rng.uniform(-2.0, 42.0, 30)])
    P = subpix_patches(img, uv, 9)
    for k in range(len(uv)):
        ref = cv2.getRectSubPix(img, (9, 9), (float(uv[k, 0]), float(uv[k, 1])))
        np.testing.assert_allclose(P[k], ref, atol=1e-5)     # OpenCV samples in float32


def test_stereo_patches_and_epipolar_offset_use_the_batched_sampler():
    """stereo.patches equals OpenCV-sampled, normalised patches; epipolar_offset finds a
    known shift for many points at once (the cv2.remap version failed past 32767 rows)."""
    from pipeline.frontend.stereo import epipolar_offset, patches
    rng = np.random.default_rng(9)
    img = cv2.GaussianBlur(rng.uniform(0.0, 1.0, (120, 160)).astype(np.float32), (0, 0), 1.5)
    uv = np.column_stack([rng.uniform(20.0, 140.0, 400), rng.uniform(20.0, 100.0, 400)])
    P = patches(img, uv, 4)
    for k in range(0, 400, 40):
        ref = cv2.getRectSubPix(img, (9, 9), (float(uv[k, 0]), float(uv[k, 1]))).ravel()
        ref = (ref - ref.mean()) / np.linalg.norm(ref - ref.mean())
        np.testing.assert_allclose(P[k], ref, atol=1e-5)
    shifted = cv2.warpAffine(img, np.float32([[1, 0, 0.5], [0, 1, 0]]), (160, 120),
                             flags=cv2.INTER_LINEAR)          # right image content +0.5 px in u
    s, peak = epipolar_offset(img, shifted, uv, uv, np.tile([1.0, 0.0], (400, 1)), 4, 1.5, 0.25)
    assert np.median(np.abs(s - 0.5)) < 0.05 and np.all(peak > 0.9)
