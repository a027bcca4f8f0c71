"""The mock overhead camera: renders each frame from ground-truth poses.

What is drawn (painter's order by height, which is exact for horizontal
surfaces seen from above: along a ray going down the first surface hit is
the highest one it crosses):

    table (z = 0, granite texture, the fixed table markers)
    object: walls, then its top at the object markers' height, its markers
    arms: links and joint housings at `arm_height` (0.12 m by default: the
          arms hang from the base's front edge below its top and above the
          object's top, so an arm passing over an object marker hides it)
    base: walls, then its top at the base markers' height, its markers

Markers are rendered perspective-correct *through the lens*: every pixel of
a marker's box is supersampled, each sample undistorted (a precomputed
per-pixel map of undistorted normalized coordinates and its gradient) and
mapped onto the marker's plane with the plane homography of
`testbed.model.camera_geometry`, then the marker's cell is looked up. So
corners land exactly where the camera model says, distortion included.
Silhouettes are anti-aliased polygons (their edges are not measured).

Motion blur averages sub-frames over the exposure from the true velocities;
sensor noise is Gaussian in grey levels; frames are dropped at random with
cfg.camera.drop_rate (seeded); every frame carries its capture time
(mid-exposure) and its availability time (capture + cfg.camera.latency).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from testbed.config import TestbedConfig
from testbed.model import DualArmModel, RobotParams, body_to_table
from testbed.model.camera_geometry import CameraGeometry, Frame

# Grey levels of the scene (8-bit): dark ink, white paper, surfaces in between.
INK, PAPER = 25.0, 225.0
TABLE_GREY, OBJECT_TOP, OBJECT_WALL = 120.0, 165.0, 140.0
BASE_TOP, BASE_WALL, ARM_GREY, JOINT_GREY = 85.0, 65.0, 50.0, 40.0
QUIET_CELLS = 1.5  # white margin around every printed marker, in cells
SUPERSAMPLE = 4  # samples per pixel along each axis (on a rotated grid)
_SUB = 8  # fixed-point bits of polygon vertices given to cv2.fillPoly


def _rotated_grid(n: int) -> np.ndarray:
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
        self.geometry = CameraGeometry.from_config(cfg.camera)
        self.model = DualArmModel(RobotParams.from_config(cfg))
        self.arm_height = float(arm_height)
        self.noise_sigma = cfg.camera.pixel_noise if noise else 0.0
        self.exposure = cfg.camera.exposure if blur else 0.0
        self.drop_rate = cfg.camera.drop_rate if drops else 0.0
        self.latency = cfg.camera.latency
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._index = 0
        self._pending: Frame | None = None
        self.dropped = 0
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.markers.dictionary))
        self._cells = dictionary.markerSize + 2  # data bits plus a one-cell black border
        self._textures = {m.id: cv2.aruco.generateImageMarker(dictionary, m.id, self._cells, borderBits=1)
                          .astype(np.float32) / 255.0 for m in cfg.markers.marker}
        self._markers = {b: cfg.markers_on(b) for b in ("base", "object", "table")}
        self.base_top = max((m.height for m in self._markers["base"]), default=0.25)
        self.object_top = max((m.height for m in self._markers["object"]), default=0.08)
        self._offsets = _rotated_grid(SUPERSAMPLE)
        self._norm, self._du, self._dv = _lens_maps(self.geometry)
        # The lens' point-spread function (Gaussian, px): a real image is never
        # sharper than this, and sub-pixel edge location relies on it being smooth.
        self.psf_sigma = float(psf_sigma)
        self._sharp = self._render_table(seed)
        self._background = self._psf(self._sharp)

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

    # -- rendering ------------------------------------------------------------
    def render(self, t: float, q: np.ndarray, object_pose: np.ndarray, qd: np.ndarray | None = None,
               object_vel: np.ndarray | None = None) -> Frame | None:
        """The frame captured at t (mid-exposure) of robot q (7,) and object pose (x, y, θ).

        A dropped frame (None) still uses its index, so a consumer sees the gap.
        """
        index = self._index
        self._index += 1
        if self.drop_rate > 0 and self._rng.random() < self.drop_rate:
            self.dropped += 1
            return None
        image = self.render_image(q, object_pose, qd, object_vel)
        frame = Frame(index, float(t), image, self.name, float(t) + self.latency)
        self._pending = frame
        return frame

    def render_image(self, q: np.ndarray, object_pose: np.ndarray, qd: np.ndarray | None = None,
                     object_vel: np.ndarray | None = None) -> np.ndarray:
        """The 8-bit grey image of the scene (noise and blur as configured), no drop."""
        q = np.asarray(q, float)
        obj = np.asarray(object_pose, float)
        qd = np.zeros(7) if qd is None else np.asarray(qd, float)
        ov = np.zeros(3) if object_vel is None else np.asarray(object_vel, float)
        # Sub-frames spread over the exposure: enough that a marker corner moves
        # less than ~0.2 px between two of them.
        poses = [(q, obj)]
        if self.exposure > 0 and (np.any(qd) or np.any(ov)):
            a = self._outline(q, obj)
            b = self._outline(q + qd * self.exposure, obj + ov * self.exposure)
            travel = float(np.max(np.linalg.norm(a - b, axis=1)))
            k = int(min(9, max(1, math.ceil(travel / 0.2) + 1)))
            if k > 1:
                s = (np.arange(k) / (k - 1) - 0.5) * self.exposure
                poses = [(q + qd * si, obj + ov * si) for si in s]
        img = self._background.copy()
        pts = np.concatenate([self._outline(qq, oo) for qq, oo in poses])
        w, h = self.geometry.size
        pad = 3 + int(math.ceil(3 * self.psf_sigma))
        x0, y0 = np.floor(pts.min(axis=0)).astype(int) - pad
        x1, y1 = np.ceil(pts.max(axis=0)).astype(int) + pad + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 > x0 and y1 > y0:
            acc = np.zeros((y1 - y0, x1 - x0), np.float32)
            for qq, oo in poses:
                roi = self._sharp[y0:y1, x0:x1].copy()
                self._draw_scene(roi, (x0, y0), qq, oo)
                acc += roi
            img[y0:y1, x0:x1] = self._psf(acc / len(poses))
        if self.noise_sigma > 0:
            img += self._rng.standard_normal(img.shape, dtype=np.float32) * np.float32(self.noise_sigma)
        np.maximum(img, 0.0, out=img)
        return cv2.convertScaleAbs(img)  # rounds and saturates to 0..255

    def _psf(self, img: np.ndarray) -> np.ndarray:
        if self.psf_sigma <= 0:
            return img
        return cv2.GaussianBlur(img, (0, 0), self.psf_sigma, borderType=cv2.BORDER_REPLICATE)

    # -- scene ----------------------------------------------------------------
    def _base_pose(self, q: np.ndarray) -> np.ndarray:
        return np.array([q[5], q[6], q[4]])

    def _base_corners(self) -> np.ndarray:
        (xa, xb), (ya, yb) = self.cfg.base.x_range, self.cfg.base.y_range
        return np.array([[xa, ya], [xb, ya], [xb, yb], [xa, yb]])

    def _object_corners(self) -> np.ndarray:
        a, b = self.cfg.object.length / 2, self.cfg.object.width / 2
        return np.array([[-a, -b], [a, -b], [a, b], [-a, b]])

    def _outline(self, q: np.ndarray, obj: np.ndarray) -> np.ndarray:
        """Pixels bounding everything that moves: base and object boxes, arm tips."""
        base = body_to_table(self._base_pose(q), self._base_corners())
        rod = body_to_table(obj, self._object_corners())
        r = self.cfg.base.joint_radius + self.cfg.base.link_radius
        arm = self.model.joint_points(q)
        arm = np.concatenate([arm + [dx, dy] for dx in (-r, r) for dy in (-r, r)])
        g = self.geometry
        return np.concatenate((g.project_at(base, 0.0), g.project_at(base, self.base_top),
                               g.project_at(rod, 0.0), g.project_at(rod, self.object_top),
                               g.project_at(arm, self.arm_height)))

    def _draw_scene(self, roi: np.ndarray, off: tuple[int, int], q: np.ndarray, obj: np.ndarray) -> None:
        rod = body_to_table(obj, self._object_corners())
        self._fill_box(roi, off, rod, self.object_top, OBJECT_WALL, OBJECT_TOP)
        for m in self._markers["object"]:
            self._draw_marker(roi, off, m, obj)
        self._draw_arms(roi, off, q)
        base_pose = self._base_pose(q)
        base = body_to_table(base_pose, self._base_corners())
        self._fill_box(roi, off, base, self.base_top, BASE_WALL, BASE_TOP)
        for m in self._markers["base"]:
            self._draw_marker(roi, off, m, base_pose)

    def _draw_arms(self, roi: np.ndarray, off: tuple[int, int], q: np.ndarray) -> None:
        rl, rj = self.cfg.base.link_radius, self.cfg.base.joint_radius
        for a, b in self.model.link_segments(q):
            d = b - a
            n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-12) * rl
            self._fill_polygon(roi, off, np.array([a + n, b + n, b - n, a - n]), self.arm_height, ARM_GREY)
        ang = np.linspace(0, 2 * math.pi, 24, endpoint=False)
        circle = np.column_stack((np.cos(ang), np.sin(ang))) * rj
        for p in self.model.joint_points(q)[[0, 1, 3, 4]]:
            self._fill_polygon(roi, off, p + circle, self.arm_height, JOINT_GREY)

    def _fill_box(self, roi, off, corners: np.ndarray, top: float, wall: float, face: float) -> None:
        g = self.geometry
        # Walls: the hull of the top and bottom outlines (the visible sides).
        pts = np.concatenate((g.project_at(_densify(corners), 0.0), g.project_at(_densify(corners), top)))
        hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2)
        self._fill_pixels(roi, off, hull, wall)
        self._fill_polygon(roi, off, corners, top, face)

    def _fill_polygon(self, roi, off, poly: np.ndarray, height: float, value: float) -> None:
        self._fill_pixels(roi, off, self.geometry.project_at(_densify(poly), height), value)

    @staticmethod
    def _fill_pixels(roi: np.ndarray, off: tuple[int, int], px: np.ndarray, value: float) -> None:
        mask = np.zeros(roi.shape, np.uint8)
        pts = np.rint((px - off) * (1 << _SUB)).astype(np.int32)
        cv2.fillPoly(mask, [pts], 255, cv2.LINE_AA, _SUB)
        a = mask.astype(np.float32) / 255.0
        roi *= 1.0 - a
        roi += a * np.float32(value)

    def _draw_marker(self, img: np.ndarray, off: tuple[int, int], m, body_pose: np.ndarray) -> None:
        """A printed marker (with its white margin) on the plane z = m.height, supersampled."""
        c = body_to_table(body_pose, m.position)
        self._draw_patch(img, off, self._textures[m.id], (c[0], c[1], body_pose[2]), m.size, m.height)

    def _draw_patch(self, img: np.ndarray, off: tuple[int, int], texture: np.ndarray,
                    pose: tuple[float, float, float], size: float, height: float) -> None:
        cells = self._cells
        half = size / 2 * (1 + 2 * QUIET_CELLS / cells)
        sq = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
        px = self.geometry.project_at(body_to_table(pose, _densify(sq, 8)), height) - off
        hgt, wid = img.shape
        x0, y0 = np.floor(px.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, wid), min(y1, hgt)
        if x1 <= x0 or y1 <= y0:
            return
        gx0, gy0 = x0 + off[0], y0 + off[1]
        gx1, gy1 = x1 + off[0], y1 + off[1]
        # Exact mapping at the pixel centres (and one beyond, for the local
        # derivatives): normalized image → the marker's plane → its own frame.
        n = self._norm[max(gy0 - 1, 0):gy1 + 1, max(gx0 - 1, 0):gx1 + 1]
        Hinv = np.linalg.inv(self.geometry.plane_homography(height))
        hx = Hinv[0, 0] * n[..., 0] + Hinv[0, 1] * n[..., 1] + Hinv[0, 2]
        hy = Hinv[1, 0] * n[..., 0] + Hinv[1, 1] * n[..., 1] + Hinv[1, 2]
        hw = Hinv[2, 0] * n[..., 0] + Hinv[2, 1] * n[..., 1] + Hinv[2, 2]
        cth, sth = math.cos(pose[2]), math.sin(pose[2])
        dx, dy = hx / hw - pose[0], hy / hw - pose[1]
        # Cells: column along the marker's x, row downwards in the printed image,
        # which is along the body's -y (the print is read from above, unmirrored).
        col = ((cth * dx + sth * dy) / size + 0.5) * cells
        row = ((sth * dx - cth * dy) / size + 0.5) * cells
        # Within a pixel the mapping is affine to well below 1e-4 px: samples
        # off the centre use the centre's value plus the local derivatives.
        cu, cv = np.gradient(col, axis=1), np.gradient(col, axis=0)
        ru, rv = np.gradient(row, axis=1), np.gradient(row, axis=0)
        sl = (slice(gy0 - max(gy0 - 1, 0), gy0 - max(gy0 - 1, 0) + (y1 - y0)),
              slice(gx0 - max(gx0 - 1, 0), gx0 - max(gx0 - 1, 0) + (x1 - x0)))
        col, row, cu, cv, ru, rv = (a[sl].astype(np.float32) for a in (col, row, cu, cv, ru, rv))
        o = self._offsets.astype(np.float32)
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

    def _render_table(self, seed: int) -> np.ndarray:
        """Background: granite texture on z = 0 and the fixed table markers."""
        g = self.geometry
        w, h = g.size
        xy = g.normalized_to_plane(self._norm.reshape(-1, 2), 0.0).reshape(h, w, 2)
        rng = np.random.default_rng(seed + 7919)
        tex = np.zeros((h, w), np.float64)
        for _ in range(10):
            k = 2 * math.pi / rng.uniform(0.01, 0.25)
            a = rng.uniform(0, 2 * math.pi)
            tex += np.cos(k * (xy[..., 0] * math.cos(a) + xy[..., 1] * math.sin(a)) + rng.uniform(0, 6.3))
        img = (TABLE_GREY + 3.0 * tex).astype(np.float32)
        for m in self._markers["table"]:
            self._draw_patch(img, (0, 0), self._textures[m.id], (m.position[0], m.position[1], 0.0),
                             m.size, m.height)
        return img


_LENS_CACHE: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _lens_maps(geometry: CameraGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undistorted normalized coordinates of every pixel and their derivatives along u, v.

    Undistorting a whole frame to convergence takes most of a second, and
    every camera with the same intrinsics shares the result (read-only), so
    it is kept for the last two lenses asked for.
    """
    key = geometry.K.tobytes() + np.asarray(geometry.dist, float).tobytes() + bytes(str(geometry.size), "ascii")
    if key not in _LENS_CACHE:
        norm = geometry.normalized_grid().astype(np.float64)
        maps = (norm, np.gradient(norm, axis=1), np.gradient(norm, axis=0))
        for m in maps:
            m.flags.writeable = False
        if len(_LENS_CACHE) >= 2:
            _LENS_CACHE.pop(next(iter(_LENS_CACHE)))
        _LENS_CACHE[key] = maps
    return _LENS_CACHE[key]


def _densify(poly: np.ndarray, per_edge: int = 16) -> np.ndarray:
    """Points along a closed polygon's edges, so straight table edges bend with the lens."""
    poly = np.asarray(poly, float)
    s = np.arange(per_edge)[:, None] / per_edge
    return np.concatenate([a + s * (b - a) for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)])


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
