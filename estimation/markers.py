"""Fiducial-marker detection with tracking between frames.

`MarkerDetector` finds markers with `cv2.aruco.ArucoDetector` (the configured
dictionary). A full detection of a 1280×1024 frame costs most of a frame
period on one core, so it runs only on acquisition (nothing tracked). A
tracked marker is then followed without a detector pass: its last corners
moved on by their last image velocity are refined on its outer edges
(`marker_edges.edge_fit`, a few thousand sub-pixel samples) and its data bits
read at the refined corners must be its own id's (within the detector's
error-correction budget). Only a marker that fails that (it moved more than
its edges' reach, something covers it, it left the image) is searched for with
the detector in a box round its prediction, widened by a margin; markers lost
or never seen are searched in one tile of a rolling grid over the whole frame
per frame: every part of the image is re-searched every `tiles` frames at a
bounded cost per frame. Nothing in the tracked path passes over the whole
frame (a colour frame excepted: it is converted to grey first).

Corners are in OpenCV's pixel convention ((0, 0) the centre of the top-left
pixel) and order (the printed marker's top-left, top-right, bottom-right,
bottom-left: clockwise in the image).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from testbed.estimation.marker_edges import cell_centres, edge_fit, read_bits, refine_edges

__all__ = ["MarkerDetection", "MarkerDetector", "detector_parameters", "dictionary_by_name", "refine_edges"]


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
        self._dictionary = dictionary_
        self._n_ids = len(dictionary_.bytesList)  # (each read of bytesList converts the whole table)
        self._codes: dict[int, np.ndarray] = {}
        self._cell_weights = cell_centres(self.cells)
        # A followed marker's bits may differ from its code in as many cells as the detector
        # itself would correct (its error-correction rate of the dictionary's budget).
        self.max_bit_errors = int(self._roi_params.errorCorrectionRate * dictionary_.maxCorrectionBits)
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
        self.searched_frames = 0  # tracked frames where some marker was searched with the detector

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
        """The markers of one frame: the tracked ones followed, the rest searched in boxes and a
        rolling tile; the full frame only when nothing is tracked."""
        gray = _to_gray(image)
        self._count += 1
        followed: list[MarkerDetection] = []
        if not (self.track and self._tracks):
            self.full_frames += 1
            found = self.detect_region(gray)
        else:
            self.tracked_frames += 1
            if self.edges:
                followed = self._follow(gray)
            missing = self._missing()
            done = {d.id for d in followed}
            found = []
            self.searched_frames += bool(missing or set(self._tracks) - done)
            # The tile is searched on its own (not merged): merging it with a
            # tracked box would make one large region and cost more than both.
            for box, side, ids in self._boxes(gray.shape, set(self._tracks) - done):
                got = self.detect_region(gray, box, side)
                if not ids <= {d.id for d in got}:
                    # One threshold window can miss a marker (a cell pattern that
                    # thresholds badly at that scale): search again with OpenCV's three.
                    got = self.detect_region(gray, box, side, windows=(3, 23))
                found.extend(got)
            if missing:
                found.extend(self.detect_region(gray, self._next_tile(gray.shape)))
            found = [d for d in found if d.id not in done]
        found = self._unique(found)
        if self.edges and found:
            px, _, clear = refine_edges(gray, np.array([f.corners for f in found]), self.cells, self.camera)
            found = [MarkerDetection(f.id, p, not c) for f, p, c in zip(found, px, clear, strict=True)]
        found = followed + found
        if self.track:
            self._update(found)
        return found

    # -- tracking -------------------------------------------------------------
    def _code(self, marker_id: int) -> np.ndarray:
        """The data bits (n²,) of a marker id, True = paper (the dictionary's own bits)."""
        code = self._codes.get(marker_id)
        if code is None:
            bits = cv2.aruco.Dictionary.getBitsFromByteList(
                self._dictionary.bytesList[marker_id:marker_id + 1], self._dictionary.markerSize)
            code = self._codes[marker_id] = bits.ravel().astype(bool)
        return code

    def _follow(self, gray: np.ndarray) -> list[MarkerDetection]:
        """The markers tracked in the last frame, found again from their predicted corners alone:
        edges located (and clear of anything over them) and the id's own bits read there."""
        live = [(i, tr) for i, tr in self._tracks.items() if tr.misses == 0 and i < self._n_ids]
        if not live:
            return []
        pred = np.array([tr.corners + tr.velocity * (self._count - tr.last) for _, tr in live])
        fit = edge_fit(gray, pred, self.cells, self.camera)
        keep = np.flatnonzero(fit.clear)
        if len(keep) == 0:
            return []
        bits = read_bits(fit.patches, keep, fit.corners[keep], 0.5 * (fit.ink + fit.paper)[keep],
                         self._cell_weights)
        code = np.array([self._code(live[k][0]) for k in keep])
        good = keep[(bits != code).sum(axis=1) <= self.max_bit_errors]
        return [MarkerDetection(live[k][0], fit.corners[k]) for k in good]

    def _boxes(self, shape: tuple[int, ...], which: set[int] | None = None
               ) -> list[tuple[tuple[int, int, int, int], float, set[int]]]:
        """Search boxes round the predicted markers (those in `which`, default all; overlapping
        boxes merged), each with the side (px) of the smallest marker predicted in it and the
        ids expected there."""
        h, w = shape[:2]
        boxes, perims, ids = [], [], []
        for i, tr in self._tracks.items():
            if which is not None and i not in which:
                continue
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
