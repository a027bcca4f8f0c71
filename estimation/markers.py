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
    # Something lies across the marker's edges or its quiet zone (an arm passing over it):
    # its corners are biased, so the pipeline does not use it (see `refine_edges`).
    occluded: bool = False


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


def _bilinear(gray: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grey values at sub-pixel points (..., 2) and whether each point is on the image."""
    h, w = gray.shape
    x = np.clip(pts[..., 0], 0.0, w - 1.001)
    y = np.clip(pts[..., 1], 0.0, h - 1.001)
    ok = (x == pts[..., 0]) & (y == pts[..., 1])
    x0, y0 = x.astype(np.intp), y.astype(np.intp)
    fx, fy = x - x0, y - y0
    flat = gray.reshape(-1)
    i = y0 * w + x0
    g00, g01 = flat.take(i).astype(np.float32), flat.take(i + 1).astype(np.float32)
    g10, g11 = flat.take(i + w).astype(np.float32), flat.take(i + w + 1).astype(np.float32)
    top = g00 + (g01 - g00) * fx
    return top + (g10 + (g11 - g10) * fx - top) * fy, ok


_PROFILES = 12  # profiles across each edge
_SAMPLES = 17  # samples along each profile, over ±0.6 cell
_ITERATIONS = 3  # re-centring passes of the profiles on the edge
_REACH = 0.6  # half-length of a profile, in cells (less than the one-cell border)
# A profile end this far (fraction of the edge's contrast) from its edge's ink or paper level
# means something else lies there; the noise is ~2 % of the contrast at the default camera.
_INTRUSION = 0.25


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

    OpenCV's corner refinement (cornerSubPix) looks at a few pixels round each
    corner and is biased by ~0.1-0.4 px on markers of a few pixels per cell
    (the inner edges of the one-cell black border fall inside its window).
    Here every outer edge is located along its middle 60 % from intensity
    profiles across it: the edge position is where a step with the same area
    would be (d* = a - ∫ n(d) dd over [-a, a], n the profile normalized
    between ink and paper), which is unbiased for any symmetric blur and
    linear in the noise. The edge points are undistorted (lines stay lines),
    a line is fitted to each edge and adjacent lines are intersected; the
    corners are distorted back into image pixels. All markers of a frame are
    refined together (one array pass, not one per marker).
    """
    c = np.asarray(corners, float).reshape(-1, 4, 2)
    M = len(c)
    if M == 0:
        return c, np.zeros(0, bool)
    nxt = np.roll(c, -1, axis=1)
    side = np.linalg.norm(nxt - c, axis=2)  # (M, 4)
    cell = side.mean(axis=1) / cells  # (M,)
    a = np.maximum(_REACH * cell, 1.0)  # (M,)
    d = a[:, None] * np.linspace(-1.0, 1.0, _SAMPLES)  # (M, m)
    ts = np.linspace(0.2, 0.8, _PROFILES)
    tdir = (nxt - c) / np.maximum(side, 1e-9)[..., None]
    normal = np.stack((tdir[..., 1], -tdir[..., 0]), axis=-1)  # (M, 4, 2)
    mid = (c + nxt) / 2 - c.mean(axis=1, keepdims=True)
    normal *= np.where(np.sum(mid * normal, axis=-1) < 0, -1.0, 1.0)[..., None]  # outward
    base = c[:, :, None, :] + ts[None, None, :, None] * (nxt - c)[:, :, None, :]  # (M, 4, k, 2)
    shift = np.zeros((M, 4, _PROFILES))
    ok = side.min(axis=1) >= 4
    dd = np.diff(d, axis=1)[:, None, None, :]
    for _ in range(_ITERATIONS):
        off = shift[..., None] + d[:, None, None, :]  # (M, 4, k, m)
        pts = base[:, :, :, None, :] + off[..., None] * normal[:, :, None, None, :]
        v, on = _bilinear(gray, pts)
        ok &= on.all(axis=(1, 2, 3))
        ink = v[..., :2].mean(axis=(2, 3))[..., None, None]  # per edge
        paper = v[..., -2:].mean(axis=(2, 3))[..., None, None]
        contrast = paper - ink
        ok &= np.all(contrast[..., 0, 0] >= 10, axis=1)
        scale = np.where(contrast > 0, contrast, 1.0)
        n = (v - ink) / scale
        area = np.sum((n[..., 1:] + n[..., :-1]) * 0.5 * dd, axis=-1)
        shift = np.clip(shift + a[:, None, None] - area, -a[:, None, None], a[:, None, None])
    # Each profile's own ends against its edge's levels (quiet zone and border intact).
    rel_out = (v[..., -2:].mean(axis=-1) - ink[..., 0]) / scale[..., 0]
    rel_in = (v[..., :2].mean(axis=-1) - ink[..., 0]) / scale[..., 0]
    clear = np.all((rel_out > 1.0 - _INTRUSION) & (rel_in < _INTRUSION), axis=(1, 2))
    edge = base + shift[..., None] * normal[:, :, None, :]  # (M, 4, k, 2)
    und = camera.normalize(edge.reshape(-1, 2)).reshape(edge.shape) if camera is not None else edge
    # Total least squares line per edge: centroid and principal direction
    # (the angle of the scatter's major axis, ½ atan2(2 Sxy, Sxx - Syy)).
    cen = und.mean(axis=2)  # (M, 4, 2)
    r = und - cen[:, :, None, :]
    phi = 0.5 * np.arctan2(2 * np.sum(r[..., 0] * r[..., 1], axis=2),
                           np.sum(r[..., 0] ** 2 - r[..., 1] ** 2, axis=2))
    dirs = np.stack((np.cos(phi), np.sin(phi)), axis=-1)  # (M, 4, 2)
    # Corner i ends edge i-1 and starts edge i: cen_i + s dir_i = cen_j + u dir_j.
    dj, cj = np.roll(dirs, 1, axis=1), np.roll(cen, 1, axis=1)
    det = dirs[..., 0] * -dj[..., 1] + dj[..., 0] * dirs[..., 1]
    ok &= np.all(np.abs(det) > 1e-6, axis=1)
    rhs = cj - cen
    s_ = (rhs[..., 0] * -dj[..., 1] + dj[..., 0] * rhs[..., 1]) / np.where(np.abs(det) > 1e-6, det, 1.0)
    out = cen + s_[..., None] * dirs
    px = camera.project_normalized(out.reshape(-1, 2)).reshape(M, 4, 2) if camera is not None else out
    moved = np.linalg.norm(px - c, axis=2).max(axis=1)
    ok &= np.all(np.isfinite(px), axis=(1, 2)) & (moved <= np.maximum(2.0, 0.8 * cell))
    return np.where(ok[:, None, None], px, c), ok, clear & ok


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
    """Detects markers of one dictionary; tracks them between frames when `track` is on.

    With `edges` on (the default) corners come from `refine_edges` and OpenCV's
    own refinement is not needed (`refinement="none"`); with edges off use
    refinement="subpix". `camera` (a CameraGeometry) lets the edge fit
    undistort; without it edges are fitted in image pixels.
    """

    def __init__(self, dictionary: str, *, known_ids: set[int] | None = None, refinement: str = "none",
                 track: bool = True, margin_px: float = 12.0, margin_frac: float = 0.35,
                 tiles: tuple[int, int] = (6, 6), max_misses: int = 3, edges: bool = True,
                 camera=None, track_ids: set[int] | None = None,
                 parameters: cv2.aruco.DetectorParameters | None = None):
        self.dictionary_name = dictionary
        dictionary_ = dictionary_by_name(dictionary)
        self._detector = cv2.aruco.ArucoDetector(dictionary_, parameters or detector_parameters(refinement))
        self._roi_params = detector_parameters(refinement)
        self._roi_detector = cv2.aruco.ArucoDetector(dictionary_, self._roi_params)
        self._full_min_perimeter_rate = self._detector.getDetectorParameters().minMarkerPerimeterRate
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
    def detect_region(self, gray: np.ndarray, box: tuple[int, int, int, int] | None = None,
                      side: float | None = None, windows: tuple[int, int] | None = None
                      ) -> list[MarkerDetection]:
        """Markers inside box (x0, y0, x1, y1) (the whole image when None), in image pixels.

        In a box around markers of known size (`side`, px, the smallest there)
        the detector examines only candidates of at least half that perimeter
        (OpenCV's limit is relative to the image size, so in a small box it
        would take every data cell for a candidate and cost ten times more)
        and thresholds once, with a window of about a third of the side (one
        fixed window misses either the small or the large markers). Without
        `side` (a tile of the rolling search) it uses OpenCV's three windows and
        a full frame's smallest perimeter; `windows` (smallest, largest) forces them.
        """
        if box is None:
            x0 = y0 = 0
            crop = gray
            detector = self._detector
        else:
            x0, y0, x1, y1 = box
            crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
            p = self._roi_params
            if side is None:
                min_perimeter = self._full_min_perimeter_rate * max(gray.shape[:2])
                windows = windows or (3, 23)
            else:
                win = int(np.clip(round(side / 3.0), 3, 23)) | 1
                windows = windows or (win, win)
                min_perimeter = 2.0 * side
            p.adaptiveThreshWinSizeMin, p.adaptiveThreshWinSizeMax = windows
            p.minMarkerPerimeterRate = min(min_perimeter / max(crop.shape[:2]), 4.0)
            self._roi_detector.setDetectorParameters(p)
            detector = self._roi_detector
        corners, ids, _ = detector.detectMarkers(crop)
        if ids is None:
            return []
        off = np.array([x0, y0], float)
        return [MarkerDetection(int(i), c.reshape(4, 2).astype(float) + off)
                for c, i in zip(corners, ids.ravel(), strict=True)]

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
            for box, side, ids in self._boxes(gray.shape):
                got = self.detect_region(gray, box, side)
                if not ids <= {d.id for d in got}:
                    # One threshold window can miss a marker (a cell pattern that
                    # thresholds badly at that scale): search again with OpenCV's three.
                    got = self.detect_region(gray, box, side, windows=(3, 23))
                found.extend(got)
            if self._missing():
                found.extend(self.detect_region(gray, self._next_tile(gray.shape)))
        found = self._unique(found)
        if self.edges and found:
            px, _, clear = refine_edges(gray, np.array([f.corners for f in found]), self.cells, self.camera)
            found = [MarkerDetection(f.id, p, not c) for f, p, c in zip(found, px, clear, strict=True)]
        if self.track:
            self._update(found)
        return found

    # -- tracking -------------------------------------------------------------
    def _boxes(self, shape: tuple[int, ...]) -> list[tuple[tuple[int, int, int, int], float, set[int]]]:
        """Search boxes round the predicted markers (overlapping ones merged), each with the
        side (px) of the smallest marker predicted in it and the ids expected there."""
        h, w = shape[:2]
        boxes, perims, ids = [], [], []
        for i, tr in self._tracks.items():
            gap = self._count - tr.last
            c = tr.corners + tr.velocity * gap
            side = float(np.max(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
            m = (self.margin_px + self.margin_frac * side) * (1 + tr.misses)
            x0, y0 = np.floor(c.min(axis=0) - m).astype(int)
            x1, y1 = np.ceil(c.max(axis=0) + m).astype(int) + 1
            box = (max(x0, 0), max(y0, 0), min(x1, w), min(y1, h))
            if box[2] - box[0] > 8 and box[3] - box[1] > 8:
                boxes.append(box)
                perims.append(side)
                ids.append(i)
        out = []
        for box in _merge(boxes):
            inside = [k for k, b in enumerate(boxes)
                      if b[0] >= box[0] and b[1] >= box[1] and b[2] <= box[2] and b[3] <= box[3]]
            out.append((box, min((perims[k] for k in inside), default=8.0), {ids[k] for k in inside}))
        return out

    def _missing(self) -> bool:
        """Whether some marker that should be followed is not (lost, occluded or never seen)."""
        live = {i for i, t in self._tracks.items() if t.misses == 0}
        return self.track_ids is None or not set(self.track_ids) <= live

    def _next_tile(self, shape: tuple[int, ...]) -> tuple[int, int, int, int]:
        h, w = shape[:2]
        nx, ny = self.tiles
        i = self._tile % (nx * ny)
        self._tile += 1
        tx, ty = i % nx, i // nx
        # Tiles overlap by more than the largest tracked marker (or 1/40 of the
        # frame), so a marker on a seam lies wholly inside one of them.
        sides = [float(np.ptp(t.corners, axis=0).max()) for t in self._tracks.values()]
        ov = int(0.6 * max(sides + [max(w, h) / 40])) + 2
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
