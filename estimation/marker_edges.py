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
edge a few times (the profiles of all markers sampled in one pass each), the
edge points undistorted (lines stay lines), a line fitted to each edge and
adjacent lines intersected; the corners are distorted back into image pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from testbed.estimation.camera_model import undistort

_PROFILES = 12  # profiles across each edge
_SAMPLES = 17  # samples along each profile, over ±0.6 cell
_ITERATIONS = 3  # re-centring passes of the profiles on the edge
_REACH = 0.6  # half-length of a profile, in cells (less than the one-cell border)
# A profile end this far (fraction of the edge's contrast) from its edge's ink or paper level
# means something else lies there; the noise is ~2 % of the contrast at the default camera.
_INTRUSION = 0.25
_MIN_CONTRAST = 10.0  # grey levels between an edge's ink and paper
_GRID = (_SAMPLES - 1) // 2  # sample steps per reach a
_ACROSS = np.linspace(-1.0, 1.0, _SAMPLES, dtype=np.float32)  # (m,) across an edge, in reaches
# A profile's samples (m,) to its inner end (the mean of its first two), its outer end (its
# last two) and its trapezoid sum on equal steps (Σ v - (v_first + v_last) / 2): one product.
_ENDS = np.zeros((_SAMPLES, 3), np.float32)
_ENDS[:2, 0] = _ENDS[-2:, 1] = 0.5
_ENDS[:, 2] = 1.0
_ENDS[[0, -1], 2] = 0.5
_ALONG = np.linspace(0.2, 0.8, _PROFILES, dtype=np.float32)[:, None]  # (k, 1) along each edge
_NEXT = np.array([1, 2, 3, 0])  # corner i's edge runs to corner i+1
_PREV = np.array([3, 0, 1, 2])


def bilinear(gray: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Grey values (float32) at sub-pixel points x, y (float32 arrays of one shape, 0 <= x <=
    w - 1.001 and likewise y: the caller keeps the points on the image)."""
    w = gray.shape[1]
    flat = np.ascontiguousarray(gray).reshape(-1)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    i = (y0 * w + x0).astype(np.intp)
    # The four neighbours through views of the image shifted by 1, w and w + 1 pixels.
    g00, g01 = flat.take(i).astype(np.float32), flat[1:].take(i).astype(np.float32)
    g10, g11 = flat[w:].take(i).astype(np.float32), flat[w + 1:].take(i).astype(np.float32)
    top = g00 + (g01 - g00) * fx
    return top + (g10 + (g11 - g10) * fx - top) * fy


def _sample(gray: np.ndarray, x: np.ndarray, y: np.ndarray, fits: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Grey values at points (M, ...) and, per marker, whether all its points are on the image.

    `fits` (M,) says which markers lie well inside the image (no point can be off it);
    only when some do not are the points clipped and checked one by one.
    """
    if fits.all():
        return bilinear(gray, x, y), fits
    h, w = gray.shape
    xc, yc = np.clip(x, 0.0, w - 1.001), np.clip(y, 0.0, h - 1.001)
    on = ((xc == x) & (yc == y)).reshape(len(x), -1).all(axis=1)
    return bilinear(gray, xc, yc), on


@dataclass(frozen=True)
class EdgeFit:
    """What `edge_fit` found for M markers."""

    corners: np.ndarray  # (M, 4, 2) refined corners (the input corners where not ok)
    ok: np.ndarray  # (M,) the edges were located and the corners moved plausibly
    clear: np.ndarray  # (M,) ok, and no profile crosses anything but ink and paper
    ink: np.ndarray  # (M,) grey level of the black border
    paper: np.ndarray  # (M,) grey level of the quiet zone


@dataclass(frozen=True)
class _Profiles:
    """Where the profiles of M markers lie: start points on each edge and the outward normals."""

    corners: np.ndarray  # (M, 4, 2)
    base: np.ndarray  # (M, 4, k, 2) float32, points on each edge the profiles cross
    normal: np.ndarray  # (M, 4, 2) float32, outward unit normal of each edge
    reach: np.ndarray  # (M,) half-length a of a profile (px)
    cell: np.ndarray  # (M,) cell size (px)
    ok: np.ndarray  # (M,) sides long enough to refine


def _profiles(c: np.ndarray, cells: int) -> _Profiles:
    e = c[:, _NEXT] - c
    side = np.hypot(e[..., 0], e[..., 1])  # (M, 4)
    cell = side.sum(axis=1) / (4 * cells)
    tdir = e / np.maximum(side, 1e-9)[..., None]
    normal = np.stack((tdir[..., 1], -tdir[..., 0]), axis=-1)
    mid = c + 0.5 * e - 0.25 * c.sum(axis=1, keepdims=True)
    normal *= np.where(np.sum(mid * normal, axis=-1) < 0, -1.0, 1.0)[..., None]  # outward
    base = (c[:, :, None, :] + _ALONG * e[:, :, None, :]).astype(np.float32)
    return _Profiles(c, base, normal.astype(np.float32), np.maximum(_REACH * cell, 1.0), cell,
                     side.min(axis=1) >= 4)


def _edge_in_window(ends: np.ndarray, centre: np.ndarray, a: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Edge offsets (M, 4, k) from windows [centre - a, centre + a] across the edges: the
    step-equivalent position centre + a - ∫ n, n the samples normalized between the edge's ink
    (its windows' inner ends) and paper (outer ends). `ends` (M, 4, k, 3) is each window's
    `_ENDS` (inner end, outer end, trapezoid sum of the raw samples). Also the edges' ink and
    contrast (M, 4, 1) and whether every edge of a marker has the contrast to be located (M,)."""
    levels = ends[..., :2].sum(axis=2) / _PROFILES  # (M, 4, 2): ink, paper per edge
    ink, contrast = levels[..., 0, None], (levels[..., 1] - levels[..., 0])[..., None]
    scale = np.where(contrast > 0, contrast, 1.0)
    area = (a / _GRID) * (ends[..., 2] - (_SAMPLES - 1) * ink) / scale
    return (np.clip(centre + a - area, -a, a), ink, scale,
            (contrast[..., 0] >= _MIN_CONTRAST).all(axis=1))


def _centre(gray: np.ndarray, pr: _Profiles) -> tuple[np.ndarray, ...]:
    """Each profile's edge offset along its normal (M, 4, k); its samples' means at the inner
    and the outer end of its window (M, 4, k); the edges' ink and contrast (M, 4, 1); and which
    markers were measurable (M,). Each pass samples the profiles over [s - a, s + a] round the
    last offset s (re-centred on the edge) and locates the edge there."""
    a = pr.reach.astype(np.float32)[:, None, None]  # (M, 1, 1)
    h, w = gray.shape
    # Every sample lies within 2a of its edge (|s| <= a).
    lo, hi = pr.corners.min(axis=1) - 2 * pr.reach[:, None] - 1, pr.corners.max(axis=1) + 2 * pr.reach[:, None] + 1
    fits = (lo >= 0).all(axis=1) & (hi[:, 0] <= w - 1.001) & (hi[:, 1] <= h - 1.001)
    bx, by = pr.base[..., 0, None], pr.base[..., 1, None]  # (M, 4, k, 1)
    nx, ny = pr.normal[..., 0, None, None], pr.normal[..., 1, None, None]  # (M, 4, 1, 1)
    dx, dy = a[..., None] * _ACROSS * nx, a[..., None] * _ACROSS * ny  # (M, 4, 1, m)
    shift = np.zeros(pr.base.shape[:3], np.float32)
    ok = pr.ok
    for _ in range(_ITERATIONS):
        v, on = _sample(gray, (bx + shift[..., None] * nx) + dx, (by + shift[..., None] * ny) + dy, fits)
        ends = v @ _ENDS
        shift, ink, scale, contrasted = _edge_in_window(ends, shift, a)
        ok = ok & on & contrasted
    return shift, ends[..., 0], ends[..., 1], ink, scale, ok


def _intersect(und: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (M, 4, 2) where the lines fitted to consecutive edges' points (M, 4, k, 2) meet,
    and whether every pair of lines crossed (M,)."""
    # Total least squares line per edge: centroid and principal direction
    # (the angle of the scatter's major axis, ½ atan2(2 Sxy, Sxx - Syy)).
    cen = und.sum(axis=2) / _PROFILES  # (M, 4, 2)
    r = und - cen[:, :, None, :]
    rx, ry = r[..., 0], r[..., 1]
    phi = 0.5 * np.arctan2(2 * np.sum(rx * ry, axis=2), np.sum(rx * rx - ry * ry, axis=2))
    ux, uy = np.cos(phi), np.sin(phi)  # (M, 4)
    # Corner i ends edge i-1 and starts edge i: cen_i + s dir_i = cen_j + t dir_j.
    vx, vy = ux[:, _PREV], uy[:, _PREV]
    det = vx * uy - ux * vy
    crossed = np.abs(det) > 1e-6
    rhs = cen[:, _PREV] - cen
    s = (vx * rhs[..., 1] - vy * rhs[..., 0]) / np.where(crossed, det, 1.0)
    return cen + s[..., None] * np.stack((ux, uy), axis=-1), crossed.all(axis=1)


def edge_fit(gray: np.ndarray, corners: np.ndarray, cells: int, camera=None) -> EdgeFit:
    """Corners of markers (M, 4, 2) re-located from their four outer edges, with the border's
    levels (see the module's docstring); all markers of a frame in one array pass.

    `camera` (a CameraGeometry) undistorts the edge points before the lines are fitted;
    without it the lines are fitted in image pixels.
    """
    c = np.asarray(corners, float).reshape(-1, 4, 2)
    M = len(c)
    if M == 0:
        z = np.zeros(0, bool)
        return EdgeFit(c, z, z, np.zeros(0), np.zeros(0))
    pr = _profiles(c, cells)
    shift, inner, outer, ink, scale, ok = _centre(gray, pr)
    # Each profile's own ends against its edge's levels (quiet zone and border intact).
    rel_out = (outer - ink) / scale
    rel_in = (inner - ink) / scale
    clear = np.all((rel_out > 1.0 - _INTRUSION) & (rel_in < _INTRUSION), axis=(1, 2))
    edge = pr.base + shift[..., None] * pr.normal[:, :, None, :]  # (M, 4, k, 2)
    und = undistort(camera, edge.reshape(-1, 2)).reshape(edge.shape) if camera is not None else edge
    out, crossed = _intersect(und.astype(float))
    px = camera.project_normalized(out.reshape(-1, 2)).reshape(M, 4, 2) if camera is not None else out
    dev = px - c
    moved = np.sqrt((dev * dev).sum(axis=2).max(axis=1))
    ok &= crossed & np.isfinite(px).all(axis=(1, 2)) & (moved <= np.maximum(2.0, 0.8 * pr.cell))
    ink_m = 0.25 * ink[..., 0].sum(axis=1)
    return EdgeFit(np.where(ok[:, None, None], px, c), ok, clear & ok, ink_m, ink_m + 0.25 * scale[..., 0].sum(axis=1))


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


def read_bits(gray: np.ndarray, corners: np.ndarray, threshold: np.ndarray, weights: np.ndarray
              ) -> np.ndarray:
    """The data bits (M, n²) of markers with these corners (M, 4, 2), True where a cell is paper:
    each cell read at its centre (`weights` from `cell_centres`) against its marker's
    `threshold` (M,), the middle of its ink and paper. The cells must lie on the image."""
    pts = weights @ corners  # (M, n², 2)
    return bilinear(gray, pts[..., 0], pts[..., 1]) > threshold[:, None]
