"""The mock overhead camera: renders each frame from ground-truth poses.

What it draws and how, by module:

- `camera_scene`: the static scene (the table's granite and its fixed
  markers through the lens), rendered once at construction;
- `camera_bodies`: the moving bodies at one pose (object, arm 1, arm 2, base:
  painter's order by height) as layers of polygons and marker patches, every
  point placed by one matrix product (`camera_points`) and through the lens in
  one projection;
- `camera_prints`: the marker and board prints and their sampling through the
  lens map (perspective-correct, distortion included);
- `camera_layers`: the fast path's drawing: each layer drawn sharp over the
  scene inside its own box, then that box through the lens PSF and the
  layer's motion blur (`camera_motion`);
- `camera_noise`: the sensor: a pre-noised background picked per frame, fresh
  noise in every measured box, rounding to 8 bits (mono8); frames are
  read-only (one let go is reused for a later frame);
- `camera_reference`: the former full-frame renderer, the reference the fast
  path is tested and benchmarked against (benchmarks/bench_render.py).

Frames are dropped at random with cfg.camera.drop_rate (seeded); every frame
carries its capture time (mid-exposure) and its availability time (capture
+ cfg.camera.latency). Same seed, same calls → the same frames bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from testbed.config import TestbedConfig
from testbed.mocksim.camera_bodies import BASE_TOP, OBJECT_TOP, BodyScene
from testbed.mocksim.camera_layers import LayerPainter
from testbed.mocksim.camera_noise import SensorNoise
from testbed.mocksim.camera_prints import QUIET_CELLS, BoardPrint, MarkerPrint
from testbed.mocksim.camera_reference import render_reference
from testbed.mocksim.camera_scene import HomographyCache, lens_map, marker_box, render_table
from testbed.model import body_to_table
from testbed.model.camera_geometry import CameraGeometry, Frame

__all__ = ["BoardPrint", "MockCamera", "random_scene"]


class MockCamera:
    """Renders frames of the testbed from poses; also a `FrameSource`.

    `render(t, q, object_pose, qd=None, object_vel=None)` draws the scene at
    capture time t (the exposure's mid-point) and returns the Frame, or None
    when the frame is dropped. As a FrameSource, `read()` gives the newest
    rendered frame not yet read (once its latency has elapsed on `clock`,
    when a clock is given).
    """

    def __init__(self, cfg: TestbedConfig, seed: int = 0, *, arm_height: float = 0.12,
                 clock: Callable[[], float] | None = None, noise: bool = True,
                 blur: bool = True, drops: bool = True, psf_sigma: float = 0.6, name: str = "mock"):
        self.cfg = cfg
        self.name = name
        self.geometry = g = CameraGeometry.from_config(cfg.camera)
        self.arm_height = float(arm_height)
        self.noise_sigma = cfg.camera.pixel_noise if noise else 0.0
        self.exposure = cfg.camera.exposure if blur else 0.0
        self.drop_rate = cfg.camera.drop_rate if drops else 0.0
        self.latency = cfg.camera.latency
        self._clock = clock
        self.rng = np.random.default_rng(seed)
        self._index = 0
        self._pending: Frame | None = None
        self.dropped = 0
        # Fault injection: markers covered (their ids; the body's face shows instead) and a dark
        # camera (lens capped, lights off: every pixel black).
        self.hidden: set[int] = set()
        self.dark = False
        # The lens' point-spread function (Gaussian, px): a real image is never
        # sharper than this, and sub-pixel edge location relies on it being smooth.
        self.psf_sigma = float(psf_sigma)
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.markers.dictionary))
        self.cells = dictionary.markerSize + 2  # data bits plus a one-cell black border
        bits = {m.id: cv2.aruco.generateImageMarker(dictionary, m.id, self.cells, borderBits=1)
                for m in cfg.markers.marker}
        self.textures = {i: b.astype(np.float32) / 255.0 for i, b in bits.items()}  # reference path
        self.bodies = BodyScene(cfg, g, self.cells, arm_height, self.exposure)
        self.norm = lens_map(g)
        self._hinv = HomographyCache(g)
        self._prints = self._make_prints(bits)
        half = 0.5 + QUIET_CELLS / self.cells
        square = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
        table = cfg.markers_on("table")
        self.sharp = render_table(g, self.norm, self._hinv, table, self._prints, self.cells, square, seed)
        self.background = self.psf(self.sharp)
        self._painter = LayerPainter(self.sharp, self.norm, self._hinv, self._prints, self.cells, self.psf_sigma)
        # The fixed markers are measured every frame: their boxes get fresh noise.
        pad = 3 + int(math.ceil(3 * self.psf_sigma))
        fresh = [marker_box(g.project_at(np.asarray(m.position) + square * m.size, m.height), g.size, pad)
                 for m in table]
        self._sensor = SensorNoise(self.background, self.noise_sigma, seed, [b for b in fresh if b])

    def _make_prints(self, bits: dict[int, np.ndarray]) -> dict[int, MarkerPrint]:
        """Each marker's print for its pixel size; laid over its body's top when it lies inside it."""
        g = self.geometry
        focal = (g.K[0, 0] + g.K[1, 1]) / 2
        faces = {"base": BASE_TOP, "object": OBJECT_TOP}
        top = {"base": self.bodies.base_top, "object": self.bodies.object_top}
        prints = {}
        for m in self.cfg.markers.marker:
            cell_px = focal * m.size / self.cells / (g.center[2] - m.height)
            pr = MarkerPrint.make(bits[m.id], cell_px)
            if m.body in faces and m.height == top[m.body]:
                (xa, ya), (xb, yb) = self.bodies.tops[m.body][0], self.bodies.tops[m.body][2]
                half = pr.rim_m(m.size, self.cells)
                (mx, my) = m.position
                if xa <= mx - half and mx + half <= xb and ya <= my - half and my + half <= yb:
                    pr = MarkerPrint.make(bits[m.id], cell_px, faces[m.body])
            prints[m.id] = pr
        return prints

    # -- FrameSource ----------------------------------------------------------
    def read(self) -> Frame | None:
        f = self._pending
        if f is None:
            return None
        if self._clock is not None and f.t_available is not None and self._clock() < f.t_available:
            return None
        self._pending = None
        return f

    @property
    def exhausted(self) -> bool:
        return False

    def close(self) -> None:
        self._pending = None

    # -- the camera-backend interface (testbed.drivers.cameras.base.Camera) ---------
    backend = "mock"
    settings: list = []  # nothing is asked of it: it renders cfg.camera's size, rate and exposure

    def start(self) -> MockCamera:
        return self

    def info(self) -> dict:
        c = self.cfg.camera
        return {"backend": self.backend, "device": self.name, "size": list(self.geometry.size), "fps": c.fps,
                "exposure_s": self.exposure, "latency_s": self.latency, "pixel_noise": self.noise_sigma,
                "drop_rate": self.drop_rate, "modes": [f"{c.width}x{c.height} Mono8 @ {c.fps:g} fps"]}

    # -- the calibration board -----------------------------------------------------
    def render_board(self, board: BoardPrint, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The 8-bit image of a printed board at pose (R, t) board → camera, over the empty table.

        The board's frame is OpenCV's CharucoBoard's (x right, y down the print, origin at
        its top-left square's corner). Each pixel's undistorted normalized coordinates (the
        lens map) go through the inverse of the board's plane homography [r1 r2 t] into the
        print, sampled bilinearly; then the lens PSF, noise and rounding as for every frame.
        """
        H = np.column_stack((R[:, 0], R[:, 1], np.asarray(t, float)))
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * board.margin_m
        corners += [[0, 0], [board.size_m[0], 0], board.size_m, [0, board.size_m[1]]]
        hom = (H @ np.column_stack((corners, np.ones(4))).T).T
        px = self.geometry.project_normalized(hom[:, :2] / hom[:, 2:])
        box = marker_box(px, self.geometry.size, 3 + int(math.ceil(3 * self.psf_sigma)))
        if box is None:
            return self._sensor.frame([], self.rng)
        y0, y1, x0, x1 = box
        # board metres → print texels (texel i's centre at (i + 0.5) / k - margin)
        k = board.texels_per_m
        to_print = np.array([[k, 0.0, k * board.margin_m - 0.5], [0.0, k, k * board.margin_m - 0.5],
                             [0.0, 0.0, 1.0]])
        m = cv2.perspectiveTransform(self.norm[y0:y1, x0:x1], to_print @ np.linalg.inv(H))
        P = cv2.remap(board.P, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        A = cv2.remap(board.A, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        value = self.background[y0:y1, x0:x1] * (1.0 - self.psf(A)) + self.psf(P)
        return self._sensor.frame([(box, value)], self.rng)

    # -- rendering ------------------------------------------------------------
    def render(self, t: float, q: np.ndarray, object_pose: np.ndarray, qd: np.ndarray | None = None,
               object_vel: np.ndarray | None = None) -> Frame | None:
        """The frame captured at t (mid-exposure) of robot q (7,) and object pose (x, y, θ).

        A dropped frame (None) still uses its index, so a consumer sees the gap.
        """
        index = self._index
        self._index += 1
        if self.drop_rate > 0 and self.rng.random() < self.drop_rate:
            self.dropped += 1
            return None
        if self.dark:
            image = np.zeros(self.geometry.size[::-1], np.uint8)
        else:
            image = self.render_image(q, object_pose, qd, object_vel)
        frame = Frame(index, float(t), image, self.name, float(t) + self.latency)
        self._pending = frame
        return frame

    def render_image(self, q: np.ndarray, object_pose: np.ndarray, qd: np.ndarray | None = None,
                     object_vel: np.ndarray | None = None) -> np.ndarray:
        """The 8-bit grey image of the scene (noise and blur as configured), no drop."""
        layers = self.bodies.layers(*_state(q, object_pose, qd, object_vel))
        return self._sensor.frame(self._painter.paint(layers, self.hidden), self.rng)

    def render_reference(self, q: np.ndarray, object_pose: np.ndarray, qd: np.ndarray | None = None,
                         object_vel: np.ndarray | None = None) -> np.ndarray:
        """The same image by the former full-frame method (`camera_reference`), for tests and benchmarks."""
        return render_reference(self, *_state(q, object_pose, qd, object_vel))

    def psf(self, img: np.ndarray) -> np.ndarray:
        """`img` (float32) through the lens' PSF."""
        if self.psf_sigma <= 0:
            return img
        return cv2.GaussianBlur(img, (0, 0), self.psf_sigma, borderType=cv2.BORDER_REPLICATE)


def _state(q, object_pose, qd, object_vel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    q = np.asarray(q, float)
    obj = np.asarray(object_pose, float)
    qd = np.zeros(7) if qd is None else np.asarray(qd, float)
    ov = np.zeros(3) if object_vel is None else np.asarray(object_vel, float)
    return q, obj, qd, ov


def random_scene(cfg: TestbedConfig, rng: np.random.Generator, clearance: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A random scene for vision tests and benchmarks: (q, qd, object pose, object velocity).

    The base anywhere in view at any heading, joints in their usual ranges,
    velocities up to cfg.limits, and the object at least `clearance` from the
    base centre so no arm passes over it (occlusion is tested on purpose, not
    by chance).
    """
    lim = cfg.limits
    q = np.array([*rng.uniform([0.3, -1.2, 1.8, 0.3], [1.3, -0.3, 2.8, 1.2]), rng.uniform(-math.pi, math.pi),
                  *rng.uniform([-1.2, -0.8], [1.2, 0.8])])
    centre = body_to_table((q[5], q[6], q[4]), [np.mean(cfg.base.x_range), np.mean(cfg.base.y_range)])
    while True:
        obj = np.array([*rng.uniform([-1.5, -1.1], [1.5, 1.1]), rng.uniform(-math.pi, math.pi)])
        if np.linalg.norm(obj[:2] - centre) > clearance:
            break
    w_j, w_b = math.radians(lim.joint_speed_deg), math.radians(lim.base_rate_deg)
    qd = np.array([*rng.uniform(-w_j, w_j, 4), rng.uniform(-w_b, w_b),
                   *rng.uniform(-1, 1, 2) * lim.base_speed / math.sqrt(2)])
    ov = np.array([*rng.uniform(-1, 1, 2) * lim.base_speed / math.sqrt(2), rng.uniform(-w_b, w_b)])
    return q, qd, obj, ov
