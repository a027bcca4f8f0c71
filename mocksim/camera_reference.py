"""The mock camera's reference renderer: the former full-frame method, kept to test and time the fast one.

Sub-frames over the exposure (enough that a point moves < 0.2 px between
two) drawn with 16 supersamples per marker pixel (a rotated 4×4 grid, exact
samples through the lens) and averaged, the PSF over the bounding box of
everything that moves, float Gaussian noise over the whole frame from the
camera's generator. It draws the same scene (the same layers, the same
painter's order) as `MockCamera.render_image`, 15-30× slower.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np

from testbed.mocksim.camera_bodies import SUB, Patch, Polygon
from testbed.mocksim.camera_prints import INK, PAPER, QUIET_CELLS

if TYPE_CHECKING:  # the camera holds the scene this draws
    from testbed.mocksim.camera import MockCamera

SUPERSAMPLE = 4  # samples per pixel along each axis (on a rotated grid)


def rotated_grid(n: int) -> np.ndarray:
    """n² sub-pixel offsets in (-0.5, 0.5)², on a grid rotated by atan(1/2).

    A rotated grid does not alias with axis-aligned edges, so the coverage of
    a straight edge is unbiased for every orientation (an aligned n×n grid
    quantizes edge positions to 1/n px when the edge is parallel to it).
    """
    g = (np.arange(n) + 0.5) / n - 0.5
    u, v = np.meshgrid(g, g)
    a = math.atan2(1.0, 2.0)
    c, s = math.cos(a), math.sin(a)
    pu, pv = c * u - s * v, s * u + c * v
    # Fold back into the pixel (a torus) so the samples stay uniform over it.
    return np.column_stack(((pu.ravel() + 0.5) % 1.0 - 0.5, (pv.ravel() + 0.5) % 1.0 - 0.5))


_OFFSETS = rotated_grid(SUPERSAMPLE).astype(np.float32)


def render_reference(cam: MockCamera, q: np.ndarray, obj: np.ndarray, qd: np.ndarray, ov: np.ndarray
                     ) -> np.ndarray:
    """The 8-bit image of the scene by the former full-frame method."""
    poses = [(q, obj)]
    travel = max(layer.travel for layer in cam.bodies.layers(q, obj, qd, ov))
    k = int(min(9, max(1, math.ceil(travel / 0.2) + 1))) if travel > 0 else 1
    if k > 1:
        s = (np.arange(k) / (k - 1) - 0.5) * cam.exposure
        poses = [(q + qd * si, obj + ov * si) for si in s]
    scenes = [cam.bodies.layers(qq, oo) for qq, oo in poses]
    img = cam.background.copy()
    w, h = cam.geometry.size
    pad = 3 + int(math.ceil(3 * cam.psf_sigma))
    lo = np.min([la.lo for sc in scenes for la in sc], axis=0)
    hi = np.max([la.hi for sc in scenes for la in sc], axis=0)
    x0, y0 = np.floor(lo).astype(int) - pad
    x1, y1 = np.ceil(hi).astype(int) + pad + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 > x0 and y1 > y0:
        acc = np.zeros((y1 - y0, x1 - x0), np.float32)
        for sc in scenes:
            roi = cam.sharp[y0:y1, x0:x1].copy()
            for item in (it for layer in sc for it in layer.items):
                if isinstance(item, Polygon):
                    _fill_pixels(roi, (x0, y0), item.px, item.value)
                elif item.id not in cam.hidden:
                    _supersample_patch(cam, roi, (x0, y0), item)
            acc += roi
        img[y0:y1, x0:x1] = cam.psf(acc / len(scenes))
    if cam.noise_sigma > 0:
        img += cam.rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cam.noise_sigma)
    np.maximum(img, 0.0, out=img)
    return cv2.convertScaleAbs(img)  # rounds and saturates to 0..255


def _fill_pixels(roi: np.ndarray, off: tuple[int, int], px: np.ndarray, value: float) -> None:
    """A polygon (image pixels) over a float box at `off`: anti-aliased coverage, then blended."""
    mask = np.zeros(roi.shape, np.uint8)
    cv2.fillPoly(mask, [np.rint((px - off) * (1 << SUB)).astype(np.int32)], 255, cv2.LINE_AA, SUB)
    a = mask.astype(np.float32) / 255.0
    roi *= 1.0 - a
    roi += a * np.float32(value)


def _texture_coords(cam: MockCamera, patch: Patch, gbox: tuple[int, int, int, int]
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Marker cell coordinates (col, row) of the pixel centres of `gbox` and one pixel beyond."""
    gx0, gy0, gx1, gy1 = gbox
    n = cam.norm[max(gy0 - 1, 0):gy1 + 1, max(gx0 - 1, 0):gx1 + 1].astype(np.float64)
    Hinv = np.linalg.inv(cam.geometry.plane_homography(patch.height))
    hx = Hinv[0, 0] * n[..., 0] + Hinv[0, 1] * n[..., 1] + Hinv[0, 2]
    hy = Hinv[1, 0] * n[..., 0] + Hinv[1, 1] * n[..., 1] + Hinv[1, 2]
    hw = Hinv[2, 0] * n[..., 0] + Hinv[2, 1] * n[..., 1] + Hinv[2, 2]
    cth, sth = math.cos(patch.pose[2]), math.sin(patch.pose[2])
    dx, dy = hx / hw - patch.pose[0], hy / hw - patch.pose[1]
    col = ((cth * dx + sth * dy) / patch.size + 0.5) * cam.cells
    row = ((sth * dx - cth * dy) / patch.size + 0.5) * cam.cells
    return col, row


def _supersample_patch(cam: MockCamera, img: np.ndarray, off: tuple[int, int], patch: Patch) -> None:
    """A marker over `img` (a box at `off`), each pixel the mean of 16 exact samples through the lens."""
    cells = cam.cells
    texture = cam.textures[patch.id]
    px = patch.px - off
    hgt, wid = img.shape
    x0, y0 = np.floor(px.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, wid), min(y1, hgt)
    if x1 <= x0 or y1 <= y0:
        return
    gx0, gy0 = x0 + off[0], y0 + off[1]
    col, row = _texture_coords(cam, patch, (gx0, gy0, x1 + off[0], y1 + off[1]))
    # Within a pixel the mapping is affine to well below 1e-4 px: samples
    # off the centre use the centre's value plus the local derivatives.
    cu, cv = np.gradient(col, axis=1), np.gradient(col, axis=0)
    ru, rv = np.gradient(row, axis=1), np.gradient(row, axis=0)
    sl = (slice(gy0 - max(gy0 - 1, 0), gy0 - max(gy0 - 1, 0) + (y1 - y0)),
          slice(gx0 - max(gx0 - 1, 0), gx0 - max(gx0 - 1, 0) + (x1 - x0)))
    col, row, cu, cv, ru, rv = (a[sl].astype(np.float32) for a in (col, row, cu, cv, ru, rv))
    o = _OFFSETS
    sc = col[None] + o[:, 0, None, None] * cu[None] + o[:, 1, None, None] * cv[None]
    sr = row[None] + o[:, 0, None, None] * ru[None] + o[:, 1, None, None] * rv[None]
    lim = np.float32(cells / 2 + QUIET_CELLS)
    mid = np.float32(cells / 2)
    inside = (np.abs(sc - mid) <= lim) & (np.abs(sr - mid) <= lim)
    in_code = (sc >= 0) & (sc < cells) & (sr >= 0) & (sr < cells)
    ci = np.clip(sc.astype(np.int32), 0, cells - 1)
    ri = np.clip(sr.astype(np.int32), 0, cells - 1)
    val = np.where(in_code, texture[ri, ci], np.float32(1.0)) * np.float32(PAPER - INK) + np.float32(INK)
    cov = inside.mean(axis=0, dtype=np.float32)
    paint = np.where(inside, val, np.float32(0.0)).sum(axis=0) / np.float32(len(o))
    region = img[y0:y1, x0:x1]
    region *= 1.0 - cov
    region += paint
