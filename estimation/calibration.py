"""Camera calibration: intrinsics from ChArUco photographs, the camera pose from the table markers.

Intrinsics: OpenCV's own ChArUco path (`CharucoDetector.detectBoard`, then
`CharucoBoard.matchImagePoints` and `calibrateCamera`; OpenCV 5 has no
calibrateCameraCharuco). The board is given as `CharucoBoard` takes it:
squares along x, then along y ("5x7"), square and marker side in metres.

Table: the fixed table markers (cfg.markers, body "table") are detected in
one or more images from the mounted camera (same pose), their corners are
matched to their table-frame positions at their heights, and `solvePnP`
(refined by Levenberg-Marquardt) gives R, t table→camera.

Both write the JSON files `estimation.camera_model` reads (and the config
points at with camera.intrinsics_file / camera.extrinsics_file).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import cv2
import numpy as np

from testbed.estimation.markers import MarkerDetector, dictionary_by_name
from testbed.estimation.vision import square_corners
from testbed.model.camera_geometry import CameraGeometry

MIN_CHARUCO_CORNERS = 6  # per image, for it to take part in the calibration


class CalibrationError(Exception):
    """Calibration impossible from the input given; the message says why."""


def parse_board(text: str) -> tuple[int, int]:
    """"5x7" → (5, 7): squares along x, then y."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise CalibrationError(f"board {text!r}: expected squares along x and y as NxM, e.g. 5x7")
    return int(m.group(1)), int(m.group(2))


def charuco_board(squares: tuple[int, int], square: float, marker: float, dictionary: str,
                  legacy: bool = False) -> cv2.aruco.CharucoBoard:
    if not 0 < marker < square:
        raise CalibrationError(f"marker side {marker:g} m must be positive and smaller than "
                               f"the square side {square:g} m")
    board = cv2.aruco.CharucoBoard(squares, square, marker, dictionary_by_name(dictionary))
    board.setLegacyPattern(legacy)
    return board


@dataclass(frozen=True)
class IntrinsicCalibration:
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    image_size: tuple[int, int]
    rms_px: float
    per_image: list[dict] = field(default_factory=list)  # name, corners, rms_px or skipped reason


def charuco_points(image: np.ndarray, board: cv2.aruco.CharucoBoard,
                   detector: cv2.aruco.CharucoDetector | None = None
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """(object points (N, 3), image points (N, 2)) of the board's chessboard corners, or None."""
    detector = detector or cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = detector.detectBoard(image)
    if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
        return None
    obj, img = board.matchImagePoints(corners, ids)
    return obj.reshape(-1, 3), img.reshape(-1, 2)


def calibrate_intrinsics(images: list[tuple[str, np.ndarray | None]], board: cv2.aruco.CharucoBoard,
                         flags: int = 0) -> IntrinsicCalibration:
    """Calibrate from (name, image) pairs; images None (undecodable) or without a board are skipped."""
    detector = cv2.aruco.CharucoDetector(board)
    obj, img, names, per = [], [], [], []
    size = None
    for name, im in images:
        if im is None:
            per.append({"image": name, "skipped": "cannot decode the image"})
            continue
        s = (im.shape[1], im.shape[0])
        if size is None:
            size = s
        elif s != size:
            per.append({"image": name, "skipped": f"size {s[0]}x{s[1]} differs from {size[0]}x{size[1]}"})
            continue
        pts = charuco_points(im, board, detector)
        if pts is None:
            per.append({"image": name, "skipped": f"fewer than {MIN_CHARUCO_CORNERS} board corners found"})
            continue
        obj.append(pts[0].astype(np.float32))
        img.append(pts[1].astype(np.float32))
        names.append(name)
        per.append({"image": name, "corners": len(pts[0])})
    if len(obj) < 3:
        raise CalibrationError(f"the board was found in {len(obj)} image(s); at least 3 views are needed")
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=flags)
    by_name = {p["image"]: p for p in per}
    for n, o, i, rv, tv in zip(names, obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, rv, tv, K, dist)
        by_name[n]["rms_px"] = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - i) ** 2, axis=1))))
    return IntrinsicCalibration(K, dist.ravel(), size, float(rms), per)


@dataclass(frozen=True)
class TableCalibration:
    R: np.ndarray  # table → camera
    t: np.ndarray
    rms_px: float
    marker_ids: list[int]
    images: int


def calibrate_table(images: list[np.ndarray], K: np.ndarray, dist: np.ndarray, cfg,
                    dictionary: str | None = None) -> TableCalibration:
    """Camera pose from the table markers seen in images taken from the mounted camera."""
    table = {m.id: m for m in cfg.markers_on("table")}
    if len(table) < 2:
        raise CalibrationError("the config lists fewer than 2 table markers (markers.marker, body \"table\")")
    if not images:
        raise CalibrationError("no images")
    h, w = images[0].shape[:2]
    cam = CameraGeometry(np.asarray(K, float), np.asarray(dist, float), np.eye(3), np.zeros(3), (w, h))
    detector = MarkerDetector(dictionary or cfg.markers.dictionary, track=False, camera=cam)
    obj, img, seen = [], [], set()
    for im in images:
        for d in detector.detect(im):
            m = table.get(d.id)
            if m is None:
                continue
            c = np.asarray(m.position) + square_corners(m.size)
            obj.append(np.column_stack((c, np.full(4, m.height))))
            img.append(d.corners)
            seen.add(d.id)
    if len(seen) < 2:
        raise CalibrationError(f"found {len(seen)} of the table markers {sorted(table)} "
                               f"(need at least 2 for an unambiguous pose)")
    O = np.concatenate(obj).astype(np.float64)
    I = np.concatenate(img).astype(np.float64)
    planar = np.ptp(O[:, 2]) < 1e-9
    method = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_ITERATIVE
    ok, rvec, tvec = cv2.solvePnP(O, I, cam.K, cam.dist, flags=method)
    if not ok:
        raise CalibrationError("solvePnP found no pose from the table markers")
    rvec, tvec = cv2.solvePnPRefineLM(O, I, cam.K, cam.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(O, rvec, tvec, cam.K, cam.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - I) ** 2, axis=1))))
    R = cv2.Rodrigues(rvec)[0]
    return TableCalibration(R, tvec.ravel(), rms, sorted(seen), len(images))
