"""The moving bodies as the mock camera draws them at one pose: layers in painter's order.

Painter's order by height is exact for horizontal surfaces seen from above
(along a ray going down, the first surface hit is the highest one it crosses):

    object: walls, then its top at the object markers' height, its markers
    arms: links and joint housings at `arm_height` (0.12 m by default: the
          arms hang from the base's front edge below its top and above the
          object's top, so an arm passing over an object marker hides it)
    base: walls, then its top at the base markers' height, its markers

Each frame every point of every body (outlines, marker corners, the key
points whose image motion gives a body's blur) is placed on the table with
scalar rotations and goes through the lens in one projection (`Projector`:
the camera model's matrices and distortion, precomputed). Outlines are
densified (8 points an edge) so straight edges bend with the lens: the chord
of an edge's arc between two points is < 0.01 px off it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from testbed.config import TestbedConfig
from testbed.mocksim.camera_prints import QUIET_CELLS
from testbed.model import RobotParams
from testbed.model.camera_geometry import CameraGeometry

# Grey levels of the bodies (8-bit).
OBJECT_TOP, OBJECT_WALL = 165.0, 140.0
BASE_TOP, BASE_WALL, ARM_GREY, JOINT_GREY = 85.0, 65.0, 50.0, 40.0
PER_EDGE = 8  # outline points per edge
CIRCLE = 24  # joint housings: vertices of the polygon (a 24-gon is < 0.1 px off a 9 px circle)


SUB = 8  # fixed-point bits of polygon vertices given to cv2.fillPoly


@dataclass(frozen=True)
class Polygon:
    px: np.ndarray  # (N, 2) outline in image pixels
    value: float  # grey level
    fixed: np.ndarray  # (N, 2) int32: px in 1/2^SUB pixels, for cv2.fillPoly


def polygon(px: np.ndarray, value: float) -> Polygon:
    return Polygon(px, value, np.rint(px * (1 << SUB)).astype(np.int32))


@dataclass(frozen=True)
class Patch:
    """A printed marker with its white margin, lying on the plane z = height."""

    id: int
    pose: tuple[float, float, float]  # centre (table x, y) and the print's rotation
    size: float  # side of the black square, m
    height: float
    px: np.ndarray  # (4, 2) corners of the white margin in image pixels
    bounds: tuple[int, int, int, int]  # x0, y0, x1, y1: the pixels its print may touch (unclipped)


@dataclass(frozen=True)
class Layer:
    """One moving body's drawing (painter's order: polygons first) and where it is in the image."""

    items: tuple[Polygon | Patch, ...]
    lo: np.ndarray  # (2,) pixel bounds of everything drawn
    hi: np.ndarray
    motion: tuple[float, float]  # image displacement over the exposure, px (mean over its key points)
    travel: float  # the largest displacement of one of its key points, px


class Projector:
    """Table points (N, 3) → pixels, the camera model's `project` with its matrices kept.

    OpenCV's five-coefficient model (k1, k2, p1, p2, k3), as cv2.projectPoints
    computes it; a longer distortion vector goes through `CameraGeometry.project`.
    """

    def __init__(self, geometry: CameraGeometry):
        self.geometry = geometry
        d = np.asarray(geometry.dist, float).ravel()
        self.exact = len(d) <= 5
        self.k1, self.k2, self.p1, self.p2, self.k3 = np.pad(d, (0, max(0, 5 - len(d))))[:5]
        self.RT = np.ascontiguousarray(geometry.R.T)
        self.t = geometry.t
        self.K = geometry.K

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of table points (N, 3)."""
        if not self.exact:
            return self.geometry.project(pts)
        return self.distort(pts @ self.RT + self.t)

    def offsets(self, z: np.ndarray) -> np.ndarray:
        """The camera-frame part of points at heights z (N,) that does not depend on x, y."""
        return z[:, None] * self.RT[2] + self.t

    def at(self, xy: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Pixels of table points xy (N, 2) at the heights whose `offsets` are given."""
        if not self.exact:
            z = (offsets - self.t) @ self.RT[2] / (self.RT[2] @ self.RT[2])
            return self.geometry.project(np.column_stack((xy, z)))
        return self.distort(xy @ self.RT[:2] + offsets)

    def distort(self, pc: np.ndarray) -> np.ndarray:
        """Pixels of camera-frame points (N, 3): the pinhole, the lens' distortion, then K."""
        z = 1.0 / pc[:, 2]
        x, y = pc[:, 0] * z, pc[:, 1] * z
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2 * self.p1 * xy + self.p2 * (r2 + 2 * xx)
        yd = y * radial + self.p1 * (r2 + 2 * yy) + 2 * self.p2 * xy
        K = self.K
        return np.column_stack((K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]))


def densify(poly: np.ndarray, per_edge: int = PER_EDGE) -> np.ndarray:
    """Points along a closed polygon's edges, so straight table edges bend with the lens."""
    poly = np.asarray(poly, float)
    s = np.arange(per_edge)[:, None] / per_edge
    return np.concatenate([a + s * (b - a) for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)])


def _place(pose: tuple[float, float, float], pts: np.ndarray) -> np.ndarray:
    """Body-frame points (N, 2) at table pose (x, y, θ)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return pts @ np.array([[c, s], [-s, c]]) + (pose[0], pose[1])


class BodyScene:
    """The bodies' shapes (from the config, once) and their layers at a given state."""

    def __init__(self, cfg: TestbedConfig, geometry: CameraGeometry, cells: int, arm_height: float,
                 exposure: float):
        self.project = Projector(geometry)
        self.arm_height = float(arm_height)
        self.exposure = float(exposure)
        p = RobotParams.from_config(cfg)
        self._arm = (p.w, p.l1, p.l2, p.l1p, p.l2p)
        self.link_radius = cfg.base.link_radius
        self.markers = {b: cfg.markers_on(b) for b in ("base", "object")}
        self.base_top = max((m.height for m in self.markers["base"]), default=0.25)
        self.object_top = max((m.height for m in self.markers["object"]), default=0.08)
        (xa, xb), (ya, yb) = cfg.base.x_range, cfg.base.y_range
        a, b = cfg.object.length / 2, cfg.object.width / 2
        self.tops = {"base": np.array([[xa, ya], [xb, ya], [xb, yb], [xa, yb]]),
                     "object": np.array([[-a, -b], [a, -b], [a, b], [-a, b]])}
        half = 0.5 + QUIET_CELLS / cells
        square = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
        self._body: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for body, top in (("object", self.object_top), ("base", self.base_top)):
            outline = densify(self.tops[body])
            ms = self.markers[body]
            pts = np.concatenate([outline, outline] + [np.asarray(m.position) + square * m.size for m in ms])
            z = np.concatenate([np.zeros(len(outline)), np.full(len(outline), top)]
                               + [np.full(4, m.height) for m in ms])
            self._body[body] = (pts, z)
        self._outline_n = len(densify(self.tops["base"]))
        s = np.arange(PER_EDGE) / PER_EDGE  # corner weights of the densified link rectangle
        W = np.zeros((4 * PER_EDGE, 4))
        for e in range(4):
            W[e * PER_EDGE:(e + 1) * PER_EDGE, e] = 1 - s
            W[e * PER_EDGE:(e + 1) * PER_EDGE, (e + 1) % 4] = s
        self._link_w = W
        ang = np.arange(CIRCLE) * (2 * math.pi / CIRCLE)
        self._circle = np.column_stack((np.cos(ang), np.sin(ang))) * cfg.base.joint_radius
        n_body = len(self._body["object"][0]) + len(self._body["base"][0])
        n_arm = 4 * (4 * PER_EDGE + CIRCLE)
        self._z = np.concatenate([self._body["object"][1], self._body["base"][1], np.full(n_arm, arm_height)])
        keys = np.concatenate([np.full(4, self.object_top), np.full(6, arm_height), np.full(4, self.base_top)])
        self._z_moving = np.concatenate([self._z, keys, keys])
        self._offsets = self.project.offsets(self._z_moving)
        self._n = (len(self._body["object"][0]), n_body)
        self._mean_keys = np.zeros((4, 14))  # each layer's mean over its key points
        for i, (k0, k1) in enumerate(((0, 4), (4, 7), (7, 10), (10, 14))):
            self._mean_keys[i, k0:k1] = 1.0 / (k1 - k0)

    def joint_points(self, q) -> np.ndarray:
        """(6, 2): O, elbow 1, end-effector 1, O', elbow 1', end-effector 2 (the model's
        `joint_points`, in scalar math: this runs three times a frame)."""
        w, l1, l2, l1p, l2p = self._arm
        t0, x0, y0 = q[4], q[5], q[6]
        a1, b1 = t0 + q[0], t0 + q[2]
        a12, b12 = a1 + q[1], b1 + q[3]
        ox, oy = x0 + w * math.cos(t0), y0 + w * math.sin(t0)
        e1x, e1y = x0 + l1 * math.cos(a1), y0 + l1 * math.sin(a1)
        e2x, e2y = ox + l1p * math.cos(b1), oy + l1p * math.sin(b1)
        return np.array([[x0, y0], [e1x, e1y], [e1x + l2 * math.cos(a12), e1y + l2 * math.sin(a12)],
                         [ox, oy], [e2x, e2y], [e2x + l2p * math.cos(b12), e2y + l2p * math.sin(b12)]])

    def _arm_points(self, joints: np.ndarray) -> np.ndarray:
        """Outline points of arm 1 then arm 2: each its two links, then its two joint housings."""
        corners = []
        for i, j in ((0, 1), (1, 2), (3, 4), (4, 5)):  # the links' rectangles, scalar
            (ax, ay), (bx, by) = joints[i], joints[j]
            dx, dy = bx - ax, by - ay
            k = self.link_radius / max(math.hypot(dx, dy), 1e-12)
            nx, ny = -dy * k, dx * k
            corners.append(((ax + nx, ay + ny), (bx + nx, by + ny), (bx - nx, by - ny), (ax - nx, ay - ny)))
        links = self._link_w @ np.array(corners)  # (4 links, 4·PER_EDGE, 2)
        circles = joints[[0, 1, 3, 4], None] + self._circle
        return np.concatenate((links[0], links[1], circles[0], circles[1], links[2], links[3], circles[2], circles[3]))

    def _keys(self, q, obj) -> list[np.ndarray]:
        """The key points whose image motion is each body's blur: the tops' corners, the joints."""
        return [_place(obj, self.tops["object"]), self.joint_points(q),
                _place((q[5], q[6], q[4]), self.tops["base"])]

    def layers(self, q, obj, qd=None, ov=None) -> list[Layer]:
        """The layers (object, arm 1, arm 2, base) at state (q, object pose) with velocities
        (qd, ov) over the exposure."""
        base = (q[5], q[6], q[4])
        xy = [_place(obj, self._body["object"][0]), _place(base, self._body["base"][0]),
              self._arm_points(self.joint_points(q))]
        moving = qd is not None and self.exposure > 0 and (np.any(qd) or np.any(ov))
        if moving:
            for sgn in (-0.5, 0.5):
                xy += self._keys(q + qd * (sgn * self.exposure), obj + ov * (sgn * self.exposure))
        xy = np.concatenate(xy)
        px = self.project.at(xy, self._offsets[:len(xy)])
        no, nb = self._n
        m, arm = 4 * PER_EDGE, 2 * (4 * PER_EDGE + CIRCLE)
        starts = (0, nb, nb + arm, no)  # object, arm 1, arm 2, base
        ends = (no, nb + arm, nb + 2 * arm, nb)
        drawn = px[:nb + 2 * arm]
        lo = np.minimum.reduceat(drawn, (0, no, nb, nb + arm))[[0, 2, 3, 1]]
        hi = np.maximum.reduceat(drawn, (0, no, nb, nb + arm))[[0, 2, 3, 1]]
        fixed = np.rint(drawn * (1 << SUB)).astype(np.int32)
        arms = [[Polygon(px[s:s + m], ARM_GREY, fixed[s:s + m]),
                 Polygon(px[s + m:s + 2 * m], ARM_GREY, fixed[s + m:s + 2 * m]),
                 Polygon(px[s + 2 * m:s + 2 * m + CIRCLE], JOINT_GREY, fixed[s + 2 * m:s + 2 * m + CIRCLE]),
                 Polygon(px[s + 2 * m + CIRCLE:e], JOINT_GREY, fixed[s + 2 * m + CIRCLE:e])]
                for s, e in zip(starts[1:3], ends[1:3], strict=True)]
        items = [self._body_items("object", obj, px[:no], fixed[:no]), *arms,
                 self._body_items("base", base, px[no:nb], fixed[no:nb])]
        if not moving:
            return [Layer(tuple(it), lo[i], hi[i], (0.0, 0.0), 0.0) for i, it in enumerate(items)]
        keys = px[nb + 2 * arm:]
        d = keys[14:] - keys[:14]  # key points: object (4), arm 1 (3), arm 2 (3), base (4)
        motion = self._mean_keys @ d
        travel = np.maximum.reduceat(np.sqrt((d * d).sum(axis=1)), (0, 4, 7, 10))
        return [Layer(tuple(it), lo[i], hi[i], (float(motion[i, 0]), float(motion[i, 1])), float(travel[i]))
                for i, it in enumerate(items)]

    def _body_items(self, body: str, pose, px: np.ndarray, fixed: np.ndarray) -> list:
        n = self._outline_n
        hull = cv2.convexHull(px[:2 * n].astype(np.float32)).reshape(-1, 2).astype(float)
        wall, face = (OBJECT_WALL, OBJECT_TOP) if body == "object" else (BASE_WALL, BASE_TOP)
        items: list = [polygon(hull, wall), Polygon(px[n:2 * n], face, fixed[n:2 * n])]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        corners = px[2 * n:].reshape(-1, 4, 2)
        lo = (np.floor(corners.min(axis=1)) - 2).astype(int).tolist()  # the print's rim: < 2 px
        hi = (np.ceil(corners.max(axis=1)) + 3).astype(int).tolist()
        for i, m in enumerate(self.markers[body]):
            mx, my = m.position
            centre = (pose[0] + c * mx - s * my, pose[1] + s * mx + c * my, pose[2])
            items.append(Patch(m.id, centre, m.size, m.height, corners[i], (*lo[i], *hi[i])))
        return items
