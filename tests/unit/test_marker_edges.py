"""The edge fit's pixel sampling and its image borders, on synthetic images."""

from __future__ import annotations

import cv2
import numpy as np

from testbed.estimation.marker_edges import Patches, edge_fit


def _bilinear(gray: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The textbook bilinear interpolation in float64 (the reference)."""
    g = gray.astype(float)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    top = g[y0, x0] * (1 - fx) + g[y0, x0 + 1] * fx
    bottom = g[y0 + 1, x0] * (1 - fx) + g[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def test_patches_sample_exactly_bilinear_at_any_sub_pixel_point():
    # cv2.remap on an 8-bit image gives whole grey levels (and OpenCV 4 rounds the weights to
    # 1/32 px, on float images too); on the float32 patches it must be the exact interpolation,
    # to the float32 coordinates' rounding (~1e-5 px, times gradients of up to 255 per px).
    rng = np.random.default_rng(4)
    gray = rng.integers(0, 256, (300, 400)).astype(np.uint8)
    lo = np.array([[10.0, 20.0], [200.5, 150.2], [350.0, 5.0]])
    hi = lo + [[60.0, 40.0], [80.0, 100.0], [45.0, 30.0]]
    p = Patches(gray, lo, hi)
    pts = [rng.uniform(lo[k], hi[k], (500, 2)) for k in range(3)]
    x = np.array([q[:, 0] - p.offset[k].real for k, q in enumerate(pts)], np.float32)  # (3, 500)
    y = np.array([q[:, 1] - p.offset[k].imag for k, q in enumerate(pts)], np.float32)
    got = p.sample(x, y)
    want = np.array([_bilinear(gray, q[:, 0], q[:, 1]) for q in pts])
    assert got.shape == (3, 500)
    assert np.abs(got - want).max() < 0.01
    u8 = cv2.remap(gray, pts[0][:, 0].astype(np.float32)[None], pts[0][:, 1].astype(np.float32)[None],
                   cv2.INTER_LINEAR)
    assert np.abs(u8[0] - want[0]).max() > 0.4  # what the float patches avoid


def _square(size: int, centre: tuple[float, float], side: float) -> np.ndarray:
    """A black square (a marker's border) on white paper: each pixel's exact area inside it."""
    p = np.arange(size)

    def cover(c: float) -> np.ndarray:
        return np.clip(np.minimum(p + 0.5, c + side / 2) - np.maximum(p - 0.5, c - side / 2), 0, 1)

    return np.rint(255 - 200 * np.outer(cover(centre[1]), cover(centre[0]))).astype(np.uint8)


def test_edges_locate_a_square_and_a_marker_off_the_image_is_not_measured():
    gray = _square(120, (60.3, 58.7), 40.0)
    h = 20.0
    truth = np.array([[60.3 - h, 58.7 - h], [60.3 + h, 58.7 - h], [60.3 + h, 58.7 + h], [60.3 - h, 58.7 + h]])
    guess = truth + [[0.4, -0.3], [-0.2, 0.5], [0.3, 0.3], [-0.4, -0.2]]
    far = truth + [95.0, 0.0]  # its right edge's profiles run off the image
    f = edge_fit(gray, np.array([guess, far]), 8)
    assert f.ok.tolist() == [True, False] and f.clear.tolist() == [True, False]
    assert np.abs(f.corners[0] - truth).max() < 0.02
    assert np.array_equal(f.corners[1], far)  # not moved where not measured
    assert abs(f.ink[0] - 55) < 1 and abs(f.paper[0] - 255) < 1
