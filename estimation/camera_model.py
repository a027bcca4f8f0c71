"""The camera model the vision pipeline measures with, from the config or calibration files.

The geometry itself (projection, plane homography, back-projection) is
`testbed.model.camera_geometry.CameraGeometry`, shared with the mock camera;
this module decides *which* camera: cfg.camera's nominal numbers, or the
files `testbed calibrate intrinsics` / `testbed calibrate table` wrote
(cfg.camera.intrinsics_file / extrinsics_file, relative to the config file).

Intrinsics JSON: {"camera_matrix": 3×3, "dist_coeffs": [k1, k2, p1, p2, k3, ...],
"image_size": [width, height], "rms_px": float, ...}.
Extrinsics JSON: {"R_table_to_camera": 3×3, "t_table_to_camera": [3],
"camera_position": [x, y, z] (table frame), "yaw_deg": float, "rms_px": float, ...}.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from testbed.model.camera_geometry import CameraGeometry

CameraModel = CameraGeometry  # the pipeline's name for it

# The pipeline's per-frame points (edge points, corners) are undistorted with a fixed count of
# iterations (`CameraGeometry.normalize(px, UNDISTORT_ITERATIONS)`), without OpenCV's
# re-projection test after each: the fixed-point iteration gains ×6 per step at the image
# corners of a k1 = -0.1 lens and ×40 or more inside, so 12 leave < 2e-8 px anywhere on the
# default camera (1e-11 px on its inner 80 %) at half the cost of iterating to 1e-12.
UNDISTORT_ITERATIONS = 12


def plane_jacobian(camera: CameraGeometry, xy: np.ndarray, height: np.ndarray) -> np.ndarray:
    """d pixel / d (x, y) (N, 2, 2) of table points xy (N, 2) on the planes z = height (N,),
    analytic: a point p is p_c = R p + t in the camera, so ∂pixel/∂p = ∂pixel/∂t R, and
    OpenCV's projection returns ∂pixel/∂t (columns 3-5 of its Jacobian)."""
    p = np.column_stack((np.asarray(xy, float).reshape(-1, 2), height)).reshape(-1, 1, 3)
    _, jac = cv2.projectPoints(p, camera.rvec, camera.t, camera.K, camera.dist)
    return (jac[:, 3:6] @ camera.R[:, :2]).reshape(-1, 2, 2)


class CalibrationFileError(Exception):
    """A calibration file that cannot be used; the message names the file and the key."""


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as e:
        raise CalibrationFileError(f"{path}: cannot read: {e.strerror}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CalibrationFileError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise CalibrationFileError(f"{path}: expected a JSON object")
    return data


def _array(data: dict, key: str, shape: tuple[int, ...] | None, path: Path) -> np.ndarray:
    if key not in data:
        raise CalibrationFileError(f"{path}: {key}: missing")
    try:
        a = np.asarray(data[key], dtype=float)
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{path}: {key}: not numbers") from None
    if shape is not None and a.shape != shape:
        raise CalibrationFileError(f"{path}: {key}: expected shape {list(shape)}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise CalibrationFileError(f"{path}: {key}: not finite")
    return a


def read_intrinsics(path: str | Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(K, dist, (width, height)) from an intrinsics JSON file."""
    path = Path(path)
    data = _read_json(path)
    K = _array(data, "camera_matrix", (3, 3), path)
    dist = _array(data, "dist_coeffs", None, path).ravel()
    if dist.size not in (4, 5, 8, 12, 14):
        raise CalibrationFileError(f"{path}: dist_coeffs: expected 4, 5, 8, 12 or 14 numbers, got {dist.size}")
    size = _array(data, "image_size", (2,), path)
    return K, dist, (int(size[0]), int(size[1]))


def write_intrinsics(path: str | Path, K: np.ndarray, dist: np.ndarray, image_size: tuple[int, int],
                     rms_px: float, **extra) -> None:
    doc = {"camera_matrix": np.asarray(K, float).tolist(),
           "dist_coeffs": np.asarray(dist, float).ravel().tolist(),
           "image_size": [int(image_size[0]), int(image_size[1])], "rms_px": float(rms_px), **extra}
    Path(path).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")


def read_extrinsics(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) table→camera from an extrinsics JSON file."""
    path = Path(path)
    data = _read_json(path)
    R = _array(data, "R_table_to_camera", (3, 3), path)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise CalibrationFileError(f"{path}: R_table_to_camera: not a rotation matrix")
    t = _array(data, "t_table_to_camera", (3,), path)
    return R, t


def write_extrinsics(path: str | Path, R: np.ndarray, t: np.ndarray, rms_px: float, **extra) -> None:
    R = np.asarray(R, float)
    t = np.asarray(t, float).ravel()
    C = -R.T @ t
    # Yaw of image x (camera x axis) in the table frame: the config's yaw_deg.
    yaw = math.degrees(math.atan2(R[0, 1], R[0, 0]))
    doc = {"R_table_to_camera": R.tolist(), "t_table_to_camera": t.tolist(),
           "camera_position": C.tolist(), "yaw_deg": yaw, "rms_px": float(rms_px), **extra}
    Path(path).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")


def camera_model(cfg, config_dir: str | Path | None = None) -> CameraGeometry:
    """The camera of `cfg`: cfg.camera, with the calibration files it names applied.

    Relative file names are taken from `config_dir` (the config file's folder;
    the working directory when None).
    """
    cam = cfg.camera
    model = CameraGeometry.from_config(cam)
    base = Path(config_dir) if config_dir is not None else Path.cwd()
    if cam.intrinsics_file:
        K, dist, size = read_intrinsics(base / cam.intrinsics_file)
        model = model.replace(K=K, dist=dist, size=size)
    if cam.extrinsics_file:
        R, t = read_extrinsics(base / cam.extrinsics_file)
        model = model.replace(R=R, t=t)
    return model
