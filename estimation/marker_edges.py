"""Sub-pixel marker corners from the marker's outer edges, and its bits read at known corners.

Both sample the grey image at sub-pixel points laid out on the marker (profiles
across its four outer edges; the centres of its data cells), so they cost a
few array passes over a few thousand points per frame, whatever the image
size: this is what lets a tracked marker be measured without a detector pass
over its region (`markers.MarkerDetector`).

Edge location (`refine_edges`): OpenCV's corner refinement (cornerSubPix)
looks at a few pixels round each corner and is biased by ~0.1-0.4 px on
markers of a few pixels per cell (the inner edges of the one-cell black
border fall inside its window). Here every outer edge is located along its
middle 60 % from intensity profiles across it: the edge position is where a
step with the same area would be (d* = a - ∫ n(d) dd over [-a, a], n the
profile normalized between ink and paper), which is unbiased for any
symmetric blur and linear in the noise. The profiles are re-centred on the
edge a few times, the edge points undistorted (lines stay lines), a line
fitted to each edge and adjacent lines intersected; the corners are
distorted back into image pixels.

Sampling (`Patches`): the pixels round the markers of a frame (each marker's
corners' box widened by the profiles' reach) are copied once into one small
float32 image, and every pass samples all profiles of all markers with one
`cv2.remap` on it: bilinear in float arithmetic on a float image (on the 8-bit
image it would round the values to whole grey levels; OpenCV ≥ 5 interpolates
float images exactly, where 4.x rounded the weights to 1/32 px), one call in
place of a dozen array operations per pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from testbed.estimation.camera_model import UNDISTORT_ITERATIONS

_PROFILES = 12  # profiles across each edge
_SAMPLES = 17  # samples along each profile, over ±0.6 cell
_ITERATIONS = 3  # re-centring passes of the profiles on the edge
_REACH = 0.6  # half-length of a profile, in cells (less than the one-cell border)
# A profile end this far (fraction of the edge's contrast) from its edge's ink or paper level
# means something else lies there; the noise is ~2 % of the contrast at the default camera.
_INTRUSION = 0.25
_MIN_CONTRAST = 10.0  # grey levels between an edge's ink and paper
_GRID = (_SAMPLES - 1) // 2  # sample steps per reach a
_ACROSS = np.linspace(-1.0, 1.0, _SAMPLES)[:, None]  # (m, 1) across an edge, in reaches
# A profile's samples (m,) to its inner end (the mean of its first two), its outer end (its
# last two) and its trapezoid sum on equal steps (Σ v - (v_first + v_last) / 2): one product.
_ENDS = np.zeros((_SAMPLES, 3), np.float32)
_ENDS[:2, 0] = _ENDS[-2:, 1] = 0.5
_ENDS[:, 2] = 1.0
_ENDS[[0, -1], 2] = 0.5
_ALONG = np.linspace(0.2, 0.8, _PROFILES)[:, None]  # (k, 1) along each edge
_NEXT = np.array([1, 2, 3, 0])  # corner i's edge runs to corner i+1
_PREV = np.array([3, 0, 1, 2])
_EDGE = 1.001  # points stay this far (px) inside the far border: their right neighbour exists


class Patches:
    """The pixels round M markers (boxes lo..hi (M, 2) of the image, clipped to it) stacked in one
    float32 image; points are sampled there by `sample`, bilinear, with one `cv2.remap`."""

    def __init__(self, gray: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        h, w = gray.shape[:2]
        boxes, rows = [], [0]
        for lx, ly, hx, hy in np.column_stack((lo, hi)).tolist():
            if not math.isfinite(lx + ly + hx + hy):
                lx = ly = hx = hy = 0.0
            x0, y0 = min(max(math.floor(lx), 0), w - 1), min(max(math.floor(ly), 0), h - 1)
            x1, y1 = max(min(math.ceil(hx) + 2, w), x0 + 1), max(min(math.ceil(hy) + 2, h), y0 + 1)
            boxes.append((x0, y0, x1, y1))
            rows.append(rows[-1] + y1 - y0)
        self.image = np.zeros((rows[-1], max(b[2] - b[0] for b in boxes)), np.float32)
        for (x0, y0, x1, y1), r in zip(boxes, rows, strict=False):
            self.image[r:r + y1 - y0, :x1 - x0] = gray[y0:y1, x0:x1]
        # An image point x + i y of marker k is at (x - x0) + i (y - y0 + rows[k]) in the stack.
        self.offset = np.array([complex(b[0], b[1] - r) for b, r in zip(boxes, rows, strict=False)])

    def sample(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Grey values (float32) at stack points x, y (float32 arrays of one 2-D shape)."""
        return cv2.remap(self.image, x, y, cv2.INTER_LINEAR)


@dataclass(frozen=True)
class EdgeFit:
    """What `edge_fit` found for M markers."""

    corners: np.ndarray  # (M, 4, 2) refined corners (the input corners where not ok)
    ok: np.ndarray  # (M,) the edges were located and the corners moved plausibly
    clear: np.ndarray  # (M,) ok, and no profile crosses anything but ink and paper
    ink: np.ndarray  # (M,) grey level of the black border
    paper: np.ndarray  # (M,) grey level of the quiet zone
    patches: Patches | None = None  # the pixels sampled (for `read_bits` at the new corners)


@dataclass(frozen=True)
class _Profiles:
    """Where the profiles of M markers' E = 4 M edges lie, points as complex numbers x + i y."""

    corners: np.ndarray  # (M, 4, 2)
    base: np.ndarray  # (E, k) points on each edge the profiles cross (image pixels)
    normal: np.ndarray  # (E, 1) outward unit normal of each edge
    reach: np.ndarray  # (M,) half-length a of a profile (px)
    cell: np.ndarray  # (M,) cell size (px)
    ok: np.ndarray  # (M,) sides long enough to refine


def _profiles(c: np.ndarray, cells: int) -> _Profiles:
    z = c.view(complex)[..., 0]  # (M, 4)
    e = z[:, _NEXT] - z
    side = np.abs(e)
    cell = side.sum(axis=1) / (4 * cells)
    normal = -1j * e / np.maximum(side, 1e-9)  # the edge direction turned by -90°
    mid = z + 0.5 * e - 0.25 * z.sum(axis=1, keepdims=True)
    normal *= np.where((mid * normal.conj()).real < 0, -1.0, 1.0)  # outward
    base = z.reshape(-1, 1) + _ALONG.T * e.reshape(-1, 1)
    return _Profiles(c, base, normal.reshape(-1, 1), np.maximum(_REACH * cell, 1.0), cell,
                     side.min(axis=1) >= 4)


def _edge_in_window(ends: np.ndarray, centre: np.ndarray, a: np.ndarray, step: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge offsets (E, k) from windows [centre - a, centre + a] across the edges: the
    step-equivalent position centre + a - ∫ n, n the samples normalized between the edge's ink
    (its windows' inner ends) and paper (outer ends), ∫ on the samples' step (E, 1). `ends`
    (3, E, k) is each window's `_ENDS` (inner end, outer end, trapezoid sum of the raw
    samples). Also the edges' ink and contrast (E, 1)."""
    levels = np.add.reduce(ends[:2], axis=2, keepdims=True) * (1.0 / _PROFILES)  # (2, E, 1)
    ink, contrast = levels[0], levels[1] - levels[0]
    # centre + a - step (T - (m - 1) ink) / contrast, as centre + β - α T per edge.
    alpha = step / np.where(contrast > 0, contrast, 1.0)
    beta = a + (_SAMPLES - 1) * alpha * ink
    return np.minimum(np.maximum(centre + beta - alpha * ends[2], -a), a), ink, contrast


def _centre(gray: np.ndarray, pr: _Profiles) -> tuple:
    """Each profile's edge offset along its normal (E, k); its samples' means at the inner
    and the outer end of its window (E, k); the edges' ink and contrast (E, 1); which
    markers were measurable (M,); and the patches sampled. Each pass samples the profiles over
    [s - a, s + a] round the last offset s (re-centred on the edge) and locates the edge there,
    all profiles of all markers in one `Patches.sample`."""
    M, (E, k) = len(pr.corners), pr.base.shape
    h, w = gray.shape
    # Every sample lies within 2a of its edge (|s| <= a).
    pad = 2 * pr.reach[:, None] + 1
    lo, hi = np.minimum.reduce(pr.corners, axis=1) - pad, np.maximum.reduce(pr.corners, axis=1) + pad
    fits = bool(lo.min() >= 0 and (hi <= [w - _EDGE, h - _EDGE]).all())
    patches = Patches(gray, lo, hi)
    off = patches.offset.repeat(4)[:, None]  # (E, 1)
    a = pr.reach.repeat(4)[:, None].astype(np.float32)  # (E, 1)
    # Sample j of profile (e, i) at base + s normal + a t_j normal, x and y apart as float32:
    # (m, E k), the profiles last.
    base = pr.base - off
    bx, by = base.real.astype(np.float32), base.imag.astype(np.float32)
    nx, ny = pr.normal.real.astype(np.float32), pr.normal.imag.astype(np.float32)
    across = _ACROSS * (a * pr.normal).T.repeat(k, axis=1)
    ax, ay = across.real.astype(np.float32), across.imag.astype(np.float32)
    shift = np.zeros((E, k), np.float32)
    on = np.ones(M, bool)
    contrast = np.full((E, 1), np.inf, np.float32)
    step = a / _GRID
    for _ in range(_ITERATIONS):
        x, y = (bx + shift * nx).reshape(1, -1) + ax, (by + shift * ny).reshape(1, -1) + ay
        if not fits:
            # Points off the image: clipped onto it, and their markers not measured.
            o = off.repeat(k, axis=1).reshape(1, -1)
            xi, yi = x + o.real, y + o.imag
            xc, yc = np.clip(xi, 0.0, w - _EDGE), np.clip(yi, 0.0, h - _EDGE)
            on &= ((xc == xi) & (yc == yi)).reshape(_SAMPLES, M, -1).all(axis=(0, 2))
            x, y = (xc - o.real).astype(np.float32), (yc - o.imag).astype(np.float32)
        ends = (_ENDS.T @ patches.sample(x, y)).reshape(3, E, k)
        shift, ink, con = _edge_in_window(ends, shift, a, step)
        contrast = np.minimum(contrast, con)
    ok = pr.ok & on & (contrast.reshape(M, 4) >= _MIN_CONTRAST).all(axis=1)
    return shift, ends[0], ends[1], ink, np.where(con > 0, con, 1.0), ok, patches


def _intersect(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (M, 4) where the lines fitted to consecutive edges' points (M, 4, k) meet, and
    whether every pair of lines crossed (M,). Points as complex numbers x + i y."""
    # Total least squares line per edge: centroid and principal direction, the angle of the
    # scatter's major axis ½ arg Σ r² (Σ r² = Sxx - Syy + 2i Sxy), as a unit complex u.
    cen = z.sum(axis=2) / _PROFILES  # (M, 4)
    r = z - cen[..., None]
    u = np.sqrt((r * r).sum(axis=2))
    u /= np.where(u == 0, 1.0, np.abs(u))
    # Corner i ends edge i-1 and starts edge i: cen_i + s u_i = cen_j + t u_j, solved with the
    # cross product a × b = Im(conj(a) b).
    v = u[:, _PREV].conj()
    det = (v * u).imag
    crossed = np.abs(det) > 1e-6
    s = (v * (cen[:, _PREV] - cen)).imag / np.where(crossed, det, 1.0)
    return cen + s * u, crossed.all(axis=1)


def edge_fit(gray: np.ndarray, corners: np.ndarray, cells: int, camera=None) -> EdgeFit:
    """Corners of markers (M, 4, 2) re-located from their four outer edges, with the border's
    levels (see the module's docstring); all markers of a frame in one array pass.

    `camera` (a CameraGeometry) undistorts the edge points before the lines are fitted;
    without it the lines are fitted in image pixels.
    """
    c = np.array(corners, float).reshape(-1, 4, 2)
    M = len(c)
    if M == 0:
        z = np.zeros(0, bool)
        return EdgeFit(c, z, z, np.zeros(0), np.zeros(0))
    pr = _profiles(c, cells)
    shift, inner, outer, ink, scale, ok, patches = _centre(gray, pr)
    # Each profile's own ends against its edge's levels (quiet zone and border intact).
    clear = (((outer - ink) > (1.0 - _INTRUSION) * scale) & ((inner - ink) < _INTRUSION * scale))
    clear = clear.reshape(M, -1).all(axis=1)
    edge = (pr.base + shift * pr.normal).reshape(M, 4, -1)  # (M, 4, k)
    if camera is not None:
        und = camera.normalize(np.stack((edge.real, edge.imag), axis=-1).reshape(-1, 2), UNDISTORT_ITERATIONS)
        edge = und.view(complex).reshape(edge.shape)
    out, crossed = _intersect(edge)
    out = np.stack((out.real, out.imag), axis=-1)
    px = camera.project_normalized(out.reshape(-1, 2)).reshape(M, 4, 2) if camera is not None else out
    dev = px - c
    moved = np.sqrt((dev * dev).sum(axis=2).max(axis=1))
    ok &= crossed & np.isfinite(px).all(axis=(1, 2)) & (moved <= np.maximum(2.0, 0.8 * pr.cell))
    ink_m = 0.25 * ink.reshape(M, 4).sum(axis=1)
    return EdgeFit(np.where(ok[:, None, None], px, c), ok, clear & ok, ink_m,
                   ink_m + 0.25 * scale.reshape(M, 4).sum(axis=1), patches)


def refine_edges(gray: np.ndarray, corners: np.ndarray, cells: int, camera=None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners of markers (M, 4, 2) re-located from their four outer edges.

    Returns (corners (M, 4, 2), ok (M,), clear (M,)); where ok is False the
    input corners are returned unchanged (and `clear` is False: OpenCV's own
    corners are off by 0.1-0.4 px). `clear` is also False where some profile
    does not run from ink to paper like the rest of its edge (an arm or
    another body over the edge or the quiet zone beside it): such a marker is
    still detected, but its edge positions are pulled by up to a pixel (0.3-1 mm
    on the rod's markers during the grasp), so it must not be fused.
    """
    f = edge_fit(gray, corners, cells, camera)
    return f.corners, f.ok, f.clear


def cell_centres(cells: int) -> np.ndarray:
    """Weights (n², 4) that give the centres of a marker's n × n data cells (row by row, as the
    dictionary's bits) from its four corners: bilinear in the corners, exact for a marker seen
    square on (the overhead camera) up to the lens's distortion over one marker."""
    n = cells - 2
    v, u = np.meshgrid((np.arange(n) + 1.5) / cells, (np.arange(n) + 1.5) / cells, indexing="ij")
    u, v = u.ravel(), v.ravel()
    return np.column_stack(((1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v))  # TL, TR, BR, BL


def read_bits(patches: Patches, which: np.ndarray, corners: np.ndarray, threshold: np.ndarray,
              weights: np.ndarray) -> np.ndarray:
    """The data bits (K, n²) of markers `which` (K,) of `patches` with these corners (K, 4, 2),
    True where a cell is paper: each cell read at its centre (`weights` from `cell_centres`)
    against its marker's `threshold` (K,), the middle of its ink and paper. The cells lie inside
    the corners, so within the marker's patch when the corners moved less than the reach."""
    pts = weights @ corners  # (K, n², 2)
    off = patches.offset[which][:, None]
    x, y = (pts[..., 0] - off.real).astype(np.float32), (pts[..., 1] - off.imag).astype(np.float32)
    return patches.sample(x, y) > threshold[:, None]
