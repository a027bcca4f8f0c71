"""Fiducial-marker detection with region-of-interest tracking.

`MarkerDetector` wraps `cv2.aruco.ArucoDetector` (the configured dictionary,
sub-pixel corner refinement). A full detection of a 1280×1024 frame costs
most of a frame period on one core, so after the first one the detector only
looks where the markers are predicted to be (their last corners moved on by
their last image velocity, widened by a margin) and, for markers that were
lost or never seen, scans one tile of a rolling grid over the whole frame per
frame: every part of the image is re-searched every `tiles` frames at a
bounded cost per frame. When nothing is tracked it falls back to a full-frame
detection.

Corners are in OpenCV's pixel convention ((0, 0) the centre of the top-left
pixel) and order (the printed marker's top-left, top-right, bottom-right,
bottom-left: clockwise in the image).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class MarkerDetection:
    id: int
    corners: np.ndarray  # (4, 2) pixels, OpenCV order


def dictionary_by_name(name: str) -> cv2.aruco.Dictionary:
    """The predefined OpenCV dictionary `name` (e.g. "DICT_APRILTAG_36h11"); ValueError if unknown."""
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        raise ValueError(f"unknown marker dictionary {name!r} (expected an OpenCV name like DICT_6X6_250)")
    return cv2.aruco.getPredefinedDictionary(code)


def detector_parameters(refinement: str = "subpix", window: int | None = None
                        ) -> cv2.aruco.DetectorParameters:
    """Detector parameters with the corner refinement the pipeline needs for sub-mm poses.

    `window` fixes the adaptive-threshold window (px) to one size: in a small
    region around a marker whose scale is known, one threshold pass is enough
    and costs a fifth of OpenCV's default three (3, 13, 23).
    """
    p = cv2.aruco.DetectorParameters()
    if window is not None:
        p.adaptiveThreshWinSizeMin = p.adaptiveThreshWinSizeMax = window
    p.cornerRefinementMethod = {"none": cv2.aruco.CORNER_REFINE_NONE,
                                "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                                "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
                                "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG}[refinement]
    # Markers a few pixels per cell: a refinement window up to ~a cell, converged tightly.
    p.cornerRefinementWinSize = 3
    p.cornerRefinementMaxIterations = 50
    p.cornerRefinementMinAccuracy = 0.005
    return p


def _bilinear(gray: np.ndarray, pts: np.ndarray) -> np.ndarray | None:
    """Grey values at sub-pixel points (..., 2) (float64), None if any falls off the image."""
    x, y = pts[..., 0], pts[..., 1]
    x0, y0 = np.floor(x).astype(np.intp), np.floor(y).astype(np.intp)
    h, w = gray.shape
    if x0.min() < 0 or y0.min() < 0 or x0.max() >= w - 1 or y0.max() >= h - 1:
        return None
    fx, fy = x - x0, y - y0
    g00, g01 = gray[y0, x0].astype(np.float64), gray[y0, x0 + 1].astype(np.float64)
    g10, g11 = gray[y0 + 1, x0].astype(np.float64), gray[y0 + 1, x0 + 1].astype(np.float64)
    return (g00 * (1 - fx) + g01 * fx) * (1 - fy) + (g10 * (1 - fx) + g11 * fx) * fy


def refine_edges(gray: np.ndarray, corners: np.ndarray, cells: int, camera=None) -> np.ndarray | None:
    """Corners re-located from the marker's four outer edges, or None where that fails.

    OpenCV's corner refinement (cornerSubPix) looks at a few pixels round each
    corner and is biased by ~0.1-0.4 px on markers of a few pixels per cell
    (the inner edges of the one-cell black border fall inside its window).
    Here every outer edge is located along its middle 60 % from intensity
    profiles across it: the edge position is where a step with the same area
    would be (d* = a - ∫ n(d) dd over [-a, a], n the profile normalized
    between ink and paper), which is unbiased for any symmetric blur and
    linear in the noise. The edge points are undistorted (lines stay lines),
    a line is fitted to each edge and adjacent lines are intersected; the
    corners are distorted back into image pixels.
    """
    c = np.asarray(corners, float)
    nxt = np.roll(c, -1, axis=0)
    side = np.linalg.norm(nxt - c, axis=1)
    if side.min() < 4:
        return None
    cell = float(side.mean()) / cells
    a = max(0.6 * cell, 1.0)
    d = np.linspace(-a, a, max(int(round(2 * a / 0.4)), 4) + 1)
    k = int(np.clip(side.mean() / 2.0, 6, 24))
    ts = np.linspace(0.2, 0.8, k)
    tdir = (nxt - c) / side[:, None]
    normal = np.column_stack((tdir[:, 1], -tdir[:, 0]))
    mid = (c + nxt) / 2 - c.mean(axis=0)
    normal *= np.where(np.sum(mid * normal, axis=1) < 0, -1.0, 1.0)[:, None]  # outward
    base = c[:, None, :] + ts[None, :, None] * (nxt - c)[:, None, :]  # (4, k, 2)
    shift = np.zeros((4, k))
    for _ in range(2):
        off = shift[..., None] + d  # (4, k, m)
        pts = base[:, :, None, :] + off[..., None] * normal[:, None, None, :]
        v = _bilinear(gray, pts)
        if v is None:
            return None
        ink = v[:, :, :2].mean(axis=(1, 2))[:, None, None]
        paper = v[:, :, -2:].mean(axis=(1, 2))[:, None, None]
        if np.any(paper - ink < 10):
            return None
        n = (v - ink) / (paper - ink)
        area = np.sum((n[..., 1:] + n[..., :-1]) * 0.5 * np.diff(d), axis=-1)
        shift = shift + np.clip(a - area, -a, a)
    edge = base + shift[..., None] * normal[:, None, :]  # (4, k, 2)
    flat = edge.reshape(-1, 2)
    und = camera.normalize(flat) if camera is not None else flat
    und = und.reshape(4, k, 2)
    # Total least squares line per edge: centroid and principal direction
    # (the angle of the scatter's major axis, ½ atan2(2 Sxy, Sxx - Syy)).
    cen = und.mean(axis=1)
    r = und - cen[:, None, :]
    phi = 0.5 * np.arctan2(2 * np.sum(r[..., 0] * r[..., 1], axis=1),
                           np.sum(r[..., 0] ** 2 - r[..., 1] ** 2, axis=1))
    dirs = np.column_stack((np.cos(phi), np.sin(phi)))
    out = np.empty((4, 2))
    for i in range(4):
        j = (i - 1) % 4  # corner i ends edge i-1 and starts edge i
        A = np.column_stack((dirs[i], -dirs[j]))
        if abs(np.linalg.det(A)) < 1e-9:
            return None
        s_ = np.linalg.solve(A, cen[j] - cen[i])
        out[i] = cen[i] + s_[0] * dirs[i]
    px = camera.project_normalized(out) if camera is not None else out
    if not np.all(np.isfinite(px)) or np.max(np.linalg.norm(px - c, axis=1)) > max(2.0, 0.8 * cell):
        return None
    return px


def _to_gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return image


@dataclass
class _Track:
    corners: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((4, 2)))
    last: int = 0
    misses: int = 0


class MarkerDetector:
    """Detects markers of one dictionary; tracks them between frames when `track` is on."""

    def __init__(self, dictionary: str, *, known_ids: set[int] | None = None, refinement: str = "subpix",
                 track: bool = True, margin_px: float = 12.0, margin_frac: float = 0.35,
                 tiles: tuple[int, int] = (6, 6), max_misses: int = 3, edges: bool = True,
                 camera=None, roi_window: int = 13, track_ids: set[int] | None = None, parameters: cv2.aruco.DetectorParameters | None = None):
        self.dictionary_name = dictionary
        dictionary_ = dictionary_by_name(dictionary)
        self._detector = cv2.aruco.ArucoDetector(dictionary_, parameters or detector_parameters(refinement))
        self._roi_detector = cv2.aruco.ArucoDetector(dictionary_, detector_parameters(refinement, roi_window))
        self.cells = dictionary_.markerSize + 2
        self.edges = edges
        self.camera = camera
        self.known_ids = known_ids
        # Markers followed frame to frame (default: every known id); others are
        # still found in full frames and tiles.
        self.track_ids = track_ids if track_ids is not None else known_ids
        self.track = track
        self.margin_px, self.margin_frac = margin_px, margin_frac
        self.tiles = tiles
        self.max_misses = max_misses
        self._tracks: dict[int, _Track] = {}
        self._tile = 0
        self._count = 0
        self.full_frames = 0
        self.tracked_frames = 0

    def reset(self) -> None:
        self._tracks.clear()

    # -- detection ------------------------------------------------------------
    def detect_region(self, gray: np.ndarray, box: tuple[int, int, int, int] | None = None
                      ) -> list[MarkerDetection]:
        """Markers inside box (x0, y0, x1, y1) (the whole image when None), in image pixels."""
        if box is None:
            x0 = y0 = 0
            crop = gray
        else:
            x0, y0, x1, y1 = box
            crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
        detector = self._detector if box is None else self._roi_detector
        corners, ids, _ = detector.detectMarkers(crop)
        if ids is None:
            return []
        off = np.array([x0, y0], float)
        out = []
        for c, i in zip(corners, ids.ravel(), strict=True):
            px = c.reshape(4, 2).astype(float) + off
            if self.edges:
                refined = refine_edges(gray, px, self.cells, self.camera)
                px = refined if refined is not None else px
            out.append(MarkerDetection(int(i), px))
        return out

    def detect(self, image: np.ndarray) -> list[MarkerDetection]:
        """The markers of one frame: tracked regions and a rolling tile, or the full frame."""
        gray = _to_gray(image)
        self._count += 1
        if not (self.track and self._tracks):
            self.full_frames += 1
            found = self.detect_region(gray)
        else:
            self.tracked_frames += 1
            found = []
            # The tile is searched on its own (not merged): merging it with a
            # tracked box would make one large region and cost more than both.
            for box in _merge(self._boxes(gray.shape)) + [self._next_tile(gray.shape)]:
                found.extend(self.detect_region(gray, box))
        found = self._unique(found)
        if self.track:
            self._update(found)
        return found

    # -- tracking -------------------------------------------------------------
    def _boxes(self, shape: tuple[int, ...]) -> list[tuple[int, int, int, int]]:
        h, w = shape[:2]
        boxes = []
        for tr in self._tracks.values():
            gap = self._count - tr.last
            c = tr.corners + tr.velocity * gap
            side = float(np.max(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
            m = (self.margin_px + self.margin_frac * side) * (1 + tr.misses)
            x0, y0 = np.floor(c.min(axis=0) - m).astype(int)
            x1, y1 = np.ceil(c.max(axis=0) + m).astype(int) + 1
            box = (max(x0, 0), max(y0, 0), min(x1, w), min(y1, h))
            if box[2] - box[0] > 8 and box[3] - box[1] > 8:
                boxes.append(box)
        return boxes

    def _next_tile(self, shape: tuple[int, ...]) -> tuple[int, int, int, int]:
        h, w = shape[:2]
        nx, ny = self.tiles
        i = self._tile % (nx * ny)
        self._tile += 1
        tx, ty = i % nx, i // nx
        # Tiles overlap by the largest tracked marker (or 1/12 of the frame), so
        # a marker on a seam lies wholly inside one of them.
        sides = [float(np.ptp(t.corners, axis=0).max()) for t in self._tracks.values()]
        ov = int(1.2 * max(sides + [max(w, h) / 40]))
        x0, x1 = tx * w // nx - ov, (tx + 1) * w // nx + ov
        y0, y1 = ty * h // ny - ov, (ty + 1) * h // ny + ov
        return max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)

    def _unique(self, found: list[MarkerDetection]) -> list[MarkerDetection]:
        """One detection per id (an id seen twice in overlapping regions is the same marker)."""
        out: dict[int, MarkerDetection] = {}
        for d in found:
            if d.id not in out:
                out[d.id] = d
        return list(out.values())

    def _update(self, found: list[MarkerDetection]) -> None:
        seen = set()
        for d in found:
            if self.track_ids is not None and d.id not in self.track_ids:
                continue
            seen.add(d.id)
            tr = self._tracks.get(d.id)
            if tr is None or tr.misses > 0:
                self._tracks[d.id] = _Track(d.corners, last=self._count)
            else:
                gap = max(self._count - tr.last, 1)
                self._tracks[d.id] = _Track(d.corners, (d.corners - tr.corners) / gap, self._count)
        for i in list(self._tracks):
            if i not in seen:
                tr = self._tracks[i]
                tr.misses += 1
                if tr.misses > self.max_misses:
                    del self._tracks[i]


def _merge(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Overlapping boxes merged into their bounding boxes (each region is searched once)."""
    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    out[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out
