"""The moving bodies as the mock camera draws them at one pose: layers in painter's order.

Painter's order by height is exact for horizontal surfaces seen from above
(along a ray going down, the first surface hit is the highest one it crosses):

    object: walls, then its top at the object markers' height, its markers
    arms: links and joint housings at `arm_height` (0.12 m by default: the
          arms hang from the base's front edge below its top and above the
          object's top, so an arm passing over an object marker hides it)
    base: walls, then its top at the base markers' height, its markers

Each frame every point of every body (outlines, marker corners and centres,
the key points whose image motion gives a body's blur) is placed on the table
by one matrix product (`camera_points`) and goes through the lens in one
projection (`Projector`:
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
from testbed.mocksim.camera_points import (
    JOINTS_END,
    JOINTS_START,
    STILL_COLUMNS,
    PointTable,
    joint_points,
    link_normals,
    pose_rows,
)
from testbed.mocksim.camera_prints import QUIET_CELLS
from testbed.model import RobotParams
from testbed.model.camera_geometry import CameraGeometry

# Grey levels of the bodies (8-bit).
OBJECT_TOP, OBJECT_WALL = 165.0, 140.0
BASE_TOP, BASE_WALL, ARM_GREY, JOINT_GREY = 85.0, 65.0, 50.0, 40.0
PER_EDGE = 8  # outline points per edge
CIRCLE = 24  # joint housings: vertices of the polygon (a 24-gon is < 0.1 px off a 9 px circle)


SUB = 8  # fixed-point bits of polygon vertices given to cv2.fillPoly


@dataclass(slots=True)  # not frozen: made per frame, and a frozen init costs a call per field
class Polygon:
    px: np.ndarray  # (N, 2) outline in image pixels
    value: float  # grey level
    fixed: np.ndarray  # (N, 2) int32: px in 1/2^SUB pixels, for cv2.fillPoly


def polygon(px: np.ndarray, value: float) -> Polygon:
    return Polygon(px, value, np.rint(px * (1 << SUB)).astype(np.int32))


@dataclass(slots=True)
class Patch:
    """A printed marker with its white margin, lying on the plane z = height."""

    id: int
    pose: tuple[float, float, float]  # centre (table x, y) and the print's rotation
    size: float  # side of the black square, m
    height: float
    px: np.ndarray  # (4, 2) corners of the white margin in image pixels
    bounds: tuple[int, int, int, int]  # x0, y0, x1, y1: the pixels its print may touch (unclipped)


@dataclass(slots=True)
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
        # The usual lens (k1 only, no skew): the zero terms left out, which changes no bit
        # (they add exact zeros).
        self.radial_only = self.exact and self.k2 == self.k3 == self.p1 == self.p2 == 0 and self.K[0, 1] == 0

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
        if self.radial_only:
            return self._radial(pc)
        z = 1.0 / pc[:, 2]
        x, y = pc[:, 0] * z, pc[:, 1] * z
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2 * self.p1 * xy + self.p2 * (r2 + 2 * xx)
        yd = y * radial + self.p1 * (r2 + 2 * yy) + 2 * self.p2 * xy
        K = self.K
        return np.column_stack((K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]))

    def _radial(self, pc: np.ndarray) -> np.ndarray:
        z = 1.0 / pc[:, 2]
        x, y = pc[:, 0] * z, pc[:, 1] * z
        r2 = x * x
        r2 += y * y
        radial = r2 * self.k1
        radial += 1.0
        out = np.empty((len(z), 2))
        K = self.K
        x *= radial
        x *= K[0, 0]
        x += K[0, 2]
        out[:, 0] = x
        y *= radial
        y *= K[1, 1]
        y += K[1, 2]
        out[:, 1] = y
        return out


def densify(poly: np.ndarray, per_edge: int = PER_EDGE) -> np.ndarray:
    """Points along a closed polygon's edges, so straight table edges bend with the lens."""
    poly = np.asarray(poly, float)
    s = np.arange(per_edge)[:, None] / per_edge
    return np.concatenate([a + s * (b - a) for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)])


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
        self._outline_n = len(densify(self.tops["base"]))
        self._build(cells, cfg.base.joint_radius)

    def _build(self, cells: int, joint_radius: float) -> None:
        """The point table (`camera_points`): rows object, base, arm 1, arm 2 (drawn), the key
        points (moving), the markers' centres (not projected); and each row's height."""
        half = 0.5 + QUIET_CELLS / cells
        square = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
        table, z, ends = PointTable(), [], []
        for pose, body, top in ((0, "object", self.object_top), (1, "base", self.base_top)):
            outline = densify(self.tops[body])
            ms = self.markers[body]
            table.rigid(np.concatenate([outline, outline] + [np.asarray(m.position) + square * m.size for m in ms]),
                        pose)
            z += [np.zeros(len(outline)), np.full(len(outline), top)] + [np.full(4, m.height) for m in ms]
            ends.append(table.rows)
        self._n = (ends[0], ends[1])
        s = np.arange(PER_EDGE) / PER_EDGE  # corner weights of the densified link rectangle
        W = np.zeros((4 * PER_EDGE, 4))
        for e in range(4):
            W[e * PER_EDGE:(e + 1) * PER_EDGE, e] = 1 - s
            W[e * PER_EDGE:(e + 1) * PER_EDGE, (e + 1) % 4] = s
        ang = np.arange(CIRCLE) * (2 * math.pi / CIRCLE)
        circle = np.column_stack((np.cos(ang), np.sin(ang))) * joint_radius
        for link, (j0, j1) in ((0, (0, 1)), (2, (3, 4))):  # each arm: its two links, its two housings
            table.link(W, link), table.link(W, link + 1), table.circle(circle, j0), table.circle(circle, j1)
        z.append(np.full(table.rows - self._n[1], self.arm_height))
        self._drawn = table.rows
        for pose, cols in ((2, JOINTS_START), (4, JOINTS_END)):  # the key points of the blur
            table.rigid(self.tops["object"], pose), table.joints(cols), table.rigid(self.tops["base"], pose + 1)
            z += [np.full(4, self.object_top), np.full(6, self.arm_height), np.full(4, self.base_top)]
        self._projected = table.rows
        for pose, body in ((0, "object"), (1, "base")):
            table.rigid(np.array([m.position for m in self.markers[body]], float).reshape(-1, 2), pose)
        G, self._C = table.matrices()
        still = np.r_[0:self._drawn, self._projected:table.rows]  # a still frame: no key points
        self._G, self._G_still = G, np.ascontiguousarray(G[still][:, STILL_COLUMNS])
        self._C_still = self._C[still]
        self._centres = table.rows - self._projected  # the markers' centres: the last rows
        z = np.concatenate(z)
        self._offsets, self._offsets_still = self.project.offsets(z), self.project.offsets(z[:self._drawn])
        self._mean_keys = np.zeros((4, 14))  # each layer's mean over its key points
        for i, (k0, k1) in enumerate(((0, 4), (4, 7), (7, 10), (10, 14))):
            self._mean_keys[i, k0:k1] = 1.0 / (k1 - k0)
        n, (no, nb) = self._outline_n, self._n
        self._corner_rows = np.r_[2 * n:no, no + 2 * n:nb]  # the markers' margin corners

    def joint_points(self, q) -> np.ndarray:
        """(6, 2): O, elbow 1, end-effector 1, O', elbow 1', end-effector 2."""
        return np.array(joint_points(self._arm, list(map(float, q))))

    def layers(self, q, obj, qd=None, ov=None) -> list[Layer]:
        """The layers (object, arm 1, arm 2, base) at state (q, object pose) with velocities
        (qd, ov) over the exposure."""
        q, obj = np.asarray(q, float), np.asarray(obj, float)
        moving = qd is not None and self.exposure > 0 and bool(np.any(qd) or np.any(ov))
        ql, ol = q.tolist(), obj.tolist()
        joints = joint_points(self._arm, ql)
        rows = pose_rows(*ol) + pose_rows(ql[5], ql[6], ql[4])
        if moving:
            e = 0.5 * self.exposure
            qa, qb = (q - qd * e).tolist(), (q + qd * e).tolist()
            oa, ob = (obj - ov * e).tolist(), (obj + ov * e).tolist()
            rows += (pose_rows(*oa) + pose_rows(qa[5], qa[6], qa[4]) + pose_rows(*ob) + pose_rows(qb[5], qb[6], qb[4])
                     + joints + link_normals(joints, self.link_radius) + joint_points(self._arm, qa)
                     + joint_points(self._arm, qb))
            xy = self._G @ np.array(rows)
            xy += self._C
            px = self.project.at(xy[:self._projected], self._offsets)
        else:
            xy = self._G_still @ np.array(rows + joints + link_normals(joints, self.link_radius))
            xy += self._C_still
            px = self.project.at(xy[:self._drawn], self._offsets_still)
        centres = xy[len(xy) - self._centres:].tolist()
        return self._layers(px, centres, (ol[0], ol[1], ol[2]), (ql[5], ql[6], ql[4]), moving)

    def _layers(self, px: np.ndarray, centres: list, obj: tuple, base: tuple, moving: bool) -> list[Layer]:
        no, nb = self._n
        m, arm = 4 * PER_EDGE, 2 * (4 * PER_EDGE + CIRCLE)
        cuts = (0, no, nb, nb + arm)
        lo = np.minimum.reduceat(px[:self._drawn], cuts)[[0, 2, 3, 1]]  # object, arm 1, arm 2, base
        hi = np.maximum.reduceat(px[:self._drawn], cuts)[[0, 2, 3, 1]]
        fixed = np.rint(px[:self._drawn] * (1 << SUB)).astype(np.int32)
        arms = [[Polygon(px[s:s + m], ARM_GREY, fixed[s:s + m]),
                 Polygon(px[s + m:s + 2 * m], ARM_GREY, fixed[s + m:s + 2 * m]),
                 Polygon(px[s + 2 * m:s + 2 * m + CIRCLE], JOINT_GREY, fixed[s + 2 * m:s + 2 * m + CIRCLE]),
                 Polygon(px[s + 2 * m + CIRCLE:s + arm], JOINT_GREY, fixed[s + 2 * m + CIRCLE:s + arm])]
                for s in (nb, nb + arm)]
        obj_items, base_items = self._body_items(px, fixed, centres, obj, base)
        items = [obj_items, *arms, base_items]
        if not moving:
            return [Layer(tuple(it), lo[i], hi[i], (0.0, 0.0), 0.0) for i, it in enumerate(items)]
        keys = px[self._drawn:]
        d = keys[14:] - keys[:14]  # key points: object (4), arm 1 (3), arm 2 (3), base (4)
        motion = (self._mean_keys @ d).tolist()
        travel = np.maximum.reduceat(np.sqrt((d * d).sum(axis=1)), (0, 4, 7, 10)).tolist()
        return [Layer(tuple(it), lo[i], hi[i], (motion[i][0], motion[i][1]), travel[i])
                for i, it in enumerate(items)]

    def _body_items(self, px: np.ndarray, fixed: np.ndarray, centres: list, obj: tuple, base: tuple
                    ) -> tuple[list, list]:
        """The object's and the base's items: walls (the hull of bottom and top outlines), top,
        markers (their centres on the table `centres`, object's then base's)."""
        n, no = self._outline_n, self._n[0]
        corners = px[self._corner_rows].reshape(-1, 4, 2)
        bounds = []  # the pixels each print may touch (its rim: < 2 px), in scalar math: 6 markers
        for c in corners.tolist():
            xs, ys = [p[0] for p in c], [p[1] for p in c]
            bounds.append((math.floor(min(xs)) - 2, math.floor(min(ys)) - 2, math.ceil(max(xs)) + 3,
                           math.ceil(max(ys)) + 3))
        out, k = [], 0
        for body, pose, r0, wall, face in (("object", obj, 0, OBJECT_WALL, OBJECT_TOP),
                                           ("base", base, no, BASE_WALL, BASE_TOP)):
            hull = cv2.convexHull(px[r0:r0 + 2 * n].astype(np.float32)).reshape(-1, 2).astype(float)
            items: list = [polygon(hull, wall), Polygon(px[r0 + n:r0 + 2 * n], face, fixed[r0 + n:r0 + 2 * n])]
            for m in self.markers[body]:
                cx, cy = centres[k]
                items.append(Patch(m.id, (cx, cy, pose[2]), m.size, m.height, corners[k], bounds[k]))
                k += 1
            out.append(items)
        return out[0], out[1]
