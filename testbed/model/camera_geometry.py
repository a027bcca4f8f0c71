"""Overhead-camera geometry shared by the vision pipeline and the mock camera.

One pinhole camera with OpenCV's distortion model, posed in the table frame.
The math lives here once: `testbed.estimation` measures with it and
`testbed.mocksim` renders with it, so a frame rendered and then measured
goes through the same projection both ways (no second copy to drift).

Camera frame (docs/architecture.md §3 conventions, chosen so the image is not mirrored):
the camera looks straight down; at yaw ψ its axes in the table frame are

    x_c = ( cos ψ,  sin ψ, 0)     image x (columns, to the right)
    y_c = ( sin ψ, -cos ψ, 0)     image y (rows, downwards)
    z_c = ( 0,      0,    -1)     optical axis, down onto the table

so at ψ = 0 the image x runs along table +x and image y along table -y: the
table seen from above, as a person standing over it sees it. A point p in the
table frame is p_c = R p + t in the camera frame (R table→camera, t = -R C
with C the optical centre). Pixels follow OpenCV's convention: (0, 0) is the
centre of the top-left pixel.

A horizontal plane z = h maps to the undistorted normalized image by the
plane homography H_h = [r1  r2  h r3 + t] (r_i the columns of R), so
back-projecting a pixel onto a marker's known plane is: undistort, then H_h⁻¹.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

# Iterative undistortion to convergence: OpenCV's default (5 iterations) leaves
# ~0.05 px at the corners of a k1 = -0.1 lens, which is 0.15 mm on the table.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)


def looking_down(position: tuple[float, float], height: float, yaw: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a camera at `position` (table x, y), `height` up, looking down, yaw ψ (rad)."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    C = np.array([position[0], position[1], height], dtype=float)
    return R, -R @ C


@dataclass(frozen=True)
class CameraGeometry:
    """Intrinsics K, distortion, pose (R, t) table→camera and image size (width, height)."""

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]

    @classmethod
    def from_config(cls, cam) -> CameraGeometry:
        """From a `CameraConfig` (cfg.camera): the straight-down mounting it describes."""
        K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
        R, t = looking_down(cam.position, cam.height_above_table, math.radians(cam.yaw_deg))
        return cls(K, np.asarray(cam.dist, float), R, t, (int(cam.width), int(cam.height)))

    def replace(self, **changes) -> CameraGeometry:
        fields = {"K": self.K, "dist": self.dist, "R": self.R, "t": self.t, "size": self.size}
        fields.update(changes)
        return CameraGeometry(**fields)

    # Derived once per camera (the geometry is immutable: `replace` makes a new one); both are
    # needed for every frame's projections and back-projections.
    @cached_property
    def center(self) -> np.ndarray:
        """Optical centre C in the table frame, (3,)."""
        return -self.R.T @ self.t

    @cached_property
    def rvec(self) -> np.ndarray:
        return cv2.Rodrigues(self.R)[0].ravel()

    # -- projection -----------------------------------------------------------
    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of table-frame points (N, 3), distortion included."""
        p = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 1, 3))
        if len(p) == 0:
            return np.zeros((0, 2))
        img, _ = cv2.projectPoints(p, self.rvec, self.t, self.K, self.dist)
        return img.reshape(-1, 2)

    def project_at(self, xy: np.ndarray, height: float | np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of table points (N, 2) on the plane z = height (a height per point or one)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        z = np.broadcast_to(np.asarray(height, float), (len(xy),))
        return self.project(np.column_stack((xy, z)))

    def project_normalized(self, xn: np.ndarray) -> np.ndarray:
        """Pixels of undistorted normalized coordinates (N, 2): distortion then K."""
        xn = np.asarray(xn, float).reshape(-1, 2)
        if len(xn) == 0:
            return np.zeros((0, 2))
        p = np.column_stack((xn, np.ones(len(xn)))).reshape(-1, 1, 3)
        img, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K, self.dist)
        return img.reshape(-1, 2)

    # -- back-projection ------------------------------------------------------
    def normalize(self, pixels: np.ndarray, iterations: int | None = None) -> np.ndarray:
        """Undistorted normalized coordinates (N, 2) of pixels (N, 2): OpenCV's fixed-point
        iteration to convergence, or a fixed count of `iterations` without its re-projection
        test after each (what a per-frame caller that knows its lens can afford)."""
        px = np.ascontiguousarray(np.asarray(pixels, float).reshape(-1, 1, 2))
        if len(px) == 0:
            return np.zeros((0, 2))
        criteria = _UNDISTORT_CRITERIA if iterations is None else (cv2.TERM_CRITERIA_COUNT, iterations, 0.0)
        return cv2.undistortPoints(px, self.K, self.dist, criteria=criteria).reshape(-1, 2)

    def plane_homography(self, height: float) -> np.ndarray:
        """H_h: table (x, y, 1) on the plane z = height → undistorted normalized (x, y, 1)."""
        return np.column_stack((self.R[:, 0], self.R[:, 1], height * self.R[:, 2] + self.t))

    def normalized_to_plane(self, xn: np.ndarray, height: float | np.ndarray) -> np.ndarray:
        """Table points (N, 2) on z = height (one, or one per point) seen at normalized coordinates.

        The ray through the optical centre C along Rᵀ (x, y, 1) meets the plane
        z = h at C + s Rᵀ (x, y, 1), s = (h - C_z) / (Rᵀ (x, y, 1))_z: the same
        map as H_h⁻¹ (`plane_homography`), with a height per point.
        """
        xn = np.asarray(xn, float).reshape(-1, 2)
        d = xn @ self.R[:2, :] + self.R[2, :]  # Rᵀ (x, y, 1) for every point, (N, 3)
        C = self.center
        s = (np.asarray(height, float) - C[2]) / d[:, 2]
        return C[:2] + s[:, None] * d[:, :2]

    def backproject(self, pixels: np.ndarray, height: float | np.ndarray) -> np.ndarray:
        """Table points (N, 2) on the plane z = height seen at pixels (N, 2)."""
        return self.normalized_to_plane(self.normalize(pixels), height)

    def pixel_jacobian(self, xy: np.ndarray, height: float | np.ndarray, step: float = 1e-4
                       ) -> np.ndarray:
        """d pixel / d (x, y) of table points on z = height, (N, 2, 2), by central differences."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        n = len(xy)
        z = np.tile(np.broadcast_to(np.asarray(height, float), (n,)), 4)
        pts = np.concatenate((xy + [step, 0.0], xy - [step, 0.0], xy + [0.0, step], xy - [0.0, step]))
        px = self.project_at(pts, z).reshape(4, n, 2)
        J = np.empty((n, 2, 2))
        J[:, :, 0] = (px[0] - px[1]) / (2 * step)
        J[:, :, 1] = (px[2] - px[3]) / (2 * step)
        return J

    def normalized_grid(self) -> np.ndarray:
        """Undistorted normalized coordinates of every pixel centre, (height, width, 2) float32."""
        w, h = self.size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        px = np.column_stack((u.ravel(), v.ravel()))
        return self.normalize(px).reshape(h, w, 2).astype(np.float32)


# -- frames -----------------------------------------------------------------------
@dataclass(frozen=True)
class Frame:
    """One camera image with the time it was taken.

    `t` is the capture time (mid-exposure) on the run's clock, never the
    arrival time; `t_available` is when the frame reaches a consumer (the
    capture time plus the transport latency) where the source knows it.
    `image` is None when the source could not decode the frame; `error` then
    says why (a corrupt file, a failed grab).
    """

    index: int
    t: float
    image: np.ndarray | None
    source: str = ""
    t_available: float | None = None
    error: str | None = None


@runtime_checkable
class FrameSource(Protocol):
    """What the vision pipeline reads frames from: a camera, a file, a folder, the mock.

    `read()` returns the newest frame not yet returned, or None when there is
    none (yet, or any more: `exhausted` tells which). Live sources keep only
    the latest frame: a slow consumer skips frames rather than falling behind.
    """

    name: str

    def read(self) -> Frame | None: ...

    @property
    def exhausted(self) -> bool: ...

    def close(self) -> None: ...
