"""The static scene the mock camera sees: the lens map, the table's granite and its fixed markers.

Rendered once per camera, sharp (the lens PSF is applied by the caller):
a granite texture on z = 0 (ten cosine waves of 1-25 cm wavelength seen
through the lens) and the fixed table markers' prints, sampled through the
lens map as every marker is (`camera_prints`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from testbed.mocksim.camera_prints import MarkerPrint, print_map, sample
from testbed.model.camera_geometry import CameraGeometry

TABLE_GREY = 120.0  # the table's mean grey level (8-bit)

_LENS_CACHE: dict[bytes, np.ndarray] = {}


def lens_map(geometry: CameraGeometry) -> np.ndarray:
    """Undistorted normalized coordinates of every pixel centre, (height, width, 2) float32.

    Undistorting a whole frame to convergence takes most of a second, and
    every camera with the same intrinsics shares the result (read-only), so
    it is kept for the last two lenses asked for.
    """
    key = geometry.K.tobytes() + np.asarray(geometry.dist, float).tobytes() + bytes(str(geometry.size), "ascii")
    if key not in _LENS_CACHE:
        norm = np.ascontiguousarray(geometry.normalized_grid(), np.float32)
        norm.flags.writeable = False
        if len(_LENS_CACHE) >= 2:
            _LENS_CACHE.pop(next(iter(_LENS_CACHE)))
        _LENS_CACHE[key] = norm
    return _LENS_CACHE[key]


class HomographyCache(dict):
    """H_h⁻¹ of the camera's plane homography per height h (normalized image → plane z = h)."""

    def __init__(self, geometry: CameraGeometry):
        super().__init__()
        self.geometry = geometry

    def __missing__(self, height: float) -> np.ndarray:
        self[height] = np.linalg.inv(self.geometry.plane_homography(height))
        return self[height]


def marker_box(px: np.ndarray, size: tuple[int, int], pad: int = 2) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1) of the pixels a marker's margin corners `px` (N, 2) may touch, clipped."""
    (xa, ya), (xb, yb) = px.min(axis=0).tolist(), px.max(axis=0).tolist()
    x0, y0 = max(math.floor(xa) - pad, 0), max(math.floor(ya) - pad, 0)
    x1, y1 = min(math.ceil(xb) + pad + 1, size[0]), min(math.ceil(yb) + pad + 1, size[1])
    return (y0, y1, x0, x1) if x1 > x0 and y1 > y0 else None


def render_table(geometry: CameraGeometry, norm: np.ndarray, hinv: HomographyCache, markers: list,
                 prints: dict[int, MarkerPrint], cells: int, margin_square: np.ndarray, seed: int
                 ) -> np.ndarray:
    """Sharp background (float32 grey): granite texture on z = 0 and the fixed table markers.

    `markers` are the table's marker configs; `margin_square` (4, 2) the corners of a
    marker's white margin for a unit marker size.
    """
    w, h = geometry.size
    xy = cv2.perspectiveTransform(norm, hinv[0.0])
    x, y = xy[..., 0], xy[..., 1]
    rng = np.random.default_rng(seed + 7919)
    tex = np.zeros((h, w), np.float32)
    for _ in range(10):
        k = 2 * math.pi / rng.uniform(0.01, 0.25)
        a = rng.uniform(0, 2 * math.pi)
        tex += np.cos(np.float32(k * math.cos(a)) * x + np.float32(k * math.sin(a)) * y
                      + np.float32(rng.uniform(0, 6.3)))
    img = np.float32(TABLE_GREY) + np.float32(3.0) * tex
    for m in markers:
        px = geometry.project_at(np.asarray(m.position) + margin_square * m.size, m.height)
        box = marker_box(px, (w, h))
        if box is None:
            continue
        y0, y1, x0, x1 = box
        pr = prints[m.id]
        mp = print_map(norm[y0:y1, x0:x1], hinv[m.height], (m.position[0], m.position[1], 0.0), m.size, cells, pr)
        region = img[y0:y1, x0:x1]
        region *= 1.0 - sample(pr.A, mp)
        region += sample(pr.P, mp)
    return img
