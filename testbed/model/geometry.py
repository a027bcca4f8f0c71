"""Planar geometry of the robot and the object: members, clearances, hull, Γ, C2.

Members (paper §3, requirement (a)): the base rectangle Σ_B (from
`base.x_range/y_range` in C_B: O at (0, 0), O' at (w, 0), front edge y = 0,
the base below it), the four links as segments with half-width
`base.link_radius` (capsules), and the joints O, elbow, O', elbow' as discs
of `base.joint_radius`. The end-effector is the tip of link 2; its last
`grippers.length` metres are the jaw, the only part allowed to meet the rod
(`exclude_tips=True` during the final approach).

Boundary layer (paper §3(a): "enclose each member by a boundary layer"): every
function takes `layer` (m), the thickness added around every ROBOT member
(the base too, not the object). So a robot-object clearance with a layer is
the raw gap minus `layer`, and a robot-robot one (arm-arm, link-base) the raw
gap minus `2 layer`. Clearances are 0 exactly on contact or overlap.

Distances are computed in vectorised numpy on the exact shapes
(testbed.model.distances: one batch per clearance set, see
benchmarks/bench_model.py: a full clearance set in well under 200 µs).
shapely is used where a set is needed (parts, hull, domains, Γ, exact
intersection tests). The hull and its labels are testbed.model.hull, Γ
testbed.model.swept_region, C2 testbed.model.joint_bounds; `RobotGeometry`
puts them together for one testbed's configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from testbed.config import TestbedConfig
from testbed.model.distances import (
    MEMBERS,
    Shape,
    inside_convex,
    member_batch,
    point_segment_distance,
    segment_distance,
    shape_distance,
)
from testbed.model.dynamics import DualArmModel
from testbed.model.frames import body_to_table, rot
from testbed.model.hull import EdgeKind, Hull, HullEdge, hull_domains, label_hull
from testbed.model.joint_bounds import JointBounds, c2_bounds, elbow_bound, link1_bound, paper_c2_angles
from testbed.model.params import RobotParams
from testbed.model.swept_region import Disc, swept_radius

# The robot's geometry, whichever module holds each piece.
__all__ = ["PART_NAMES", "Clearances", "Disc", "EdgeKind", "Hull", "HullEdge", "JointBounds", "Pose",
           "RobotGeometry", "Shape", "elbow_bound", "inside_convex", "link1_bound", "paper_c2_angles",
           "point_segment_distance", "segment_distance", "shape_distance"]

Pose = tuple[float, float, float] | np.ndarray

PART_NAMES = ("base", "link1", "link2", "link1p", "link2p", "joint1", "joint2", "joint1p", "joint2p")


@dataclass(frozen=True)
class Clearances:
    """Clearances (m) between the members, each grown by the boundary layer.

    `robot_object`: any robot member vs the rod (`closest` names the member);
    `arm_arm`: any member of arm 1 vs any of arm 2; `link_base`: per arm, link 2
    and the elbow vs the base (0 too if link 1's centre line outside its joint
    housing enters the base); `min`: the smallest of all.
    """

    robot_object: float
    arm_arm: float
    link_base: tuple[float, float]
    closest: str
    min: float


class RobotGeometry:
    """Members, clearances, hull, swept region Γ and joint-angle set C2 of one testbed."""

    def __init__(self, cfg: TestbedConfig, params: RobotParams | None = None):
        self.cfg = cfg
        self.params = p = params or RobotParams.from_config(cfg)
        self.model = DualArmModel(p)
        b = cfg.base
        self.link_radius = float(b.link_radius)
        self.joint_radius = float(b.joint_radius)
        self.tip_length = float(getattr(cfg.grippers, "length", 0.05))
        (x0, x1), (y0, y1) = b.x_range, b.y_range
        self.base_body = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)  # CCW
        self.centroid_body = np.array([p.x_co, p.y_co])
        o = cfg.object
        hl, hw = 0.5 * o.length, 0.5 * o.width
        self.object_body = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]], float)
        self.grip_body = np.array(o.gripping_points, float)
        self.approach_body = np.array(o.approach, float)
        self.angle_margin = math.radians(cfg.limits.angle_margin_deg)

    # -- frames ---------------------------------------------------------------
    @staticmethod
    def _pose(q: np.ndarray) -> np.ndarray:
        return np.array([q[5], q[6], q[4]])

    def base_vertices(self, q) -> np.ndarray:
        return body_to_table(self._pose(np.asarray(q, float)), self.base_body)

    def centroid(self, q) -> np.ndarray:
        return body_to_table(self._pose(np.asarray(q, float)), self.centroid_body)

    def object_vertices(self, pose: Pose) -> np.ndarray:
        """Rod corners in the table frame, CCW."""
        return body_to_table(pose, self.object_body)

    def object_polygon(self, pose: Pose) -> Polygon:
        return Polygon(self.object_vertices(pose))

    def grip_points(self, pose: Pose) -> np.ndarray:
        """(2, 2) gripping points in the table frame."""
        return body_to_table(pose, self.grip_body)

    def approach_direction(self, pose: Pose) -> np.ndarray:
        """n_o: the unit vector the end-effectors move along to reach the points."""
        return rot(pose[2]) @ self.approach_body

    # -- members as shapes ----------------------------------------------------
    def _points(self, q: np.ndarray) -> np.ndarray:
        """Table-frame points used by the members, (10, 2):
        0-5 joint_points (O, elbow, EE, O', elbow', EE'), 6-7 link-2 ends short of
        the jaws (the tip of length `tip_length` excluded), 8-9 link-1 centre-line
        starts outside the joint housings."""
        p = self.params
        t0, X, Y = float(q[4]), float(q[5]), float(q[6])
        a1, a12 = t0 + q[0], t0 + q[0] + q[1]
        b1, b12 = t0 + q[2], t0 + q[2] + q[3]
        c0, s0 = math.cos(t0), math.sin(t0)
        c1, s1, c12, s12 = math.cos(a1), math.sin(a1), math.cos(a12), math.sin(a12)
        d1, e1, d12, e12 = math.cos(b1), math.sin(b1), math.cos(b12), math.sin(b12)
        ox, oy = X + p.w * c0, Y + p.w * s0
        ex, ey = X + p.l1 * c1, Y + p.l1 * s1
        fx, fy = ox + p.l1p * d1, oy + p.l1p * e1
        tip, tipp, rho, rhop = self.tip_length, self.tip_length, self.joint_radius, self.joint_radius
        tip, tipp = min(tip, p.l2), min(tipp, p.l2p)
        rho, rhop = min(rho, p.l1), min(rhop, p.l1p)
        return np.array([
            (X, Y), (ex, ey), (ex + p.l2 * c12, ey + p.l2 * s12),
            (ox, oy), (fx, fy), (fx + p.l2p * d12, fy + p.l2p * e12),
            (ex + (p.l2 - tip) * c12, ey + (p.l2 - tip) * s12),
            (fx + (p.l2p - tipp) * d12, fy + (p.l2p - tipp) * e12),
            (X + rho * c1, Y + rho * s1), (ox + rhop * d1, oy + rhop * e1),
        ])

    def shapes(self, q, layer: float = 0.0, exclude_tips: bool = False) -> dict[str, Shape]:
        """Every robot member as an exact rounded convex shape (table frame)."""
        q = np.asarray(q, float)
        P = self._points(q)
        rl, rj = self.link_radius + layer, self.joint_radius + layer
        e1, e2 = (6, 7) if exclude_tips else (2, 5)
        return {
            "base": Shape(self.base_vertices(q), layer),
            "link1": Shape(P[[0, 1]], rl), "link2": Shape(P[[1, e1]], rl),
            "link1p": Shape(P[[3, 4]], rl), "link2p": Shape(P[[4, e2]], rl),
            "joint1": Shape(P[[0]], rj), "joint2": Shape(P[[1]], rj),
            "joint1p": Shape(P[[3]], rj), "joint2p": Shape(P[[4]], rj),
        }

    def parts(self, q, layer: float = 0.0, exclude_tips: bool = False) -> dict[str, shapely.Geometry]:
        """The members as shapely geometries (polygons; arcs approximated inside by 32 segments per quarter)."""
        out = {}
        for name, s in self.shapes(q, layer, exclude_tips).items():
            core = s.core
            g = Polygon(core) if len(core) >= 3 else (Point(core[0]) if len(core) == 1 else LineString(core))
            out[name] = g.buffer(s.radius, quad_segs=32, join_style="round") if s.radius > 0 else g
        return out

    def robot_union(self, q, layer: float = 0.0) -> shapely.Geometry:
        return shapely.union_all(list(self.parts(q, layer).values()))

    # -- clearances (vectorised, testbed.model.distances) ---------------------
    def _table_points(self, q: np.ndarray, verts: np.ndarray) -> np.ndarray:
        R = rot(q[4])
        B = self.base_body @ R.T + q[5:7]
        return np.vstack((self._points(q), B, verts))

    def _polygon_gaps(self, P: np.ndarray, d: list[float], n: int, layer: float,
                      exclude_tips: bool) -> list[float]:
        """Gaps of the 9 members (order `MEMBERS`) to the convex polygon P[14:14+n]."""
        e1, e2 = (6, 7) if exclude_tips else (2, 5)
        verts = P[14:14 + n]
        i0, i1, i2, i3, i4, i5, *corners = inside_convex(P[[0, 1, e1, 3, 4, e2, 10, 11, 12, 13]], verts).tolist()
        base_hit = any(corners) or bool(inside_convex(verts, P[10:14]).any())
        hit = (i0 or i1, i1 or i2, i3 or i4, i4 or i5, i0, i1, i3, i4, base_hit)
        rl, rj = self.link_radius + layer, self.joint_radius + layer
        rad = (rl, rl, rl, rl, rj, rj, rj, rj, layer)
        return [0.0 if h else max(0.0, x - r) for h, x, r in zip(hit, d[:9], rad, strict=True)]

    def polygon_clearance(self, q, verts: np.ndarray, layer: float = 0.0,
                          exclude_tips: bool = False) -> tuple[float, str]:
        """(gap, member): the robot (grown by `layer`) vs a convex polygon (verts CCW)."""
        q = np.asarray(q, float)
        verts = np.asarray(verts, float)
        P = self._table_points(q, verts)
        d = member_batch(len(verts), exclude_tips, False)(P).tolist()
        g = self._polygon_gaps(P, d, len(verts), layer, exclude_tips)
        k = min(range(9), key=g.__getitem__)
        return g[k], MEMBERS[k]

    def clearances(self, q, obj_pose: Pose, layer: float = 0.0, exclude_tips: bool = False) -> Clearances:
        """All clearances of requirement (a), every robot member grown by `layer`."""
        q = np.asarray(q, float)
        verts = self.object_vertices(obj_pose)
        P = self._table_points(q, verts)
        d = member_batch(4, exclude_tips, True)(P).tolist()
        g = self._polygon_gaps(P, d, 4, layer, exclude_tips)
        k = min(range(9), key=g.__getitem__)
        aa, lb = self._self_gaps(P, d, layer)
        return Clearances(g[k], aa, lb, MEMBERS[k], min(g[k], aa, lb[0], lb[1]))

    def _self_gaps(self, P: np.ndarray, d: list[float], layer: float) -> tuple[float, tuple[float, float]]:
        rl, rj = self.link_radius, self.joint_radius
        aa = max(0.0, min(d[9] - 2 * rl, d[10] - rl - rj, d[11] - 2 * rj) - 2.0 * layer)
        ins = inside_convex(P[[1, 2, 8, 4, 5, 9]], P[10:14]).tolist()
        lb = []
        for i in (0, 3):
            dl2, del_, dl1 = d[12 + i], d[13 + i], d[14 + i]
            if ins[i] or ins[i + 2] or dl1 <= 1e-12:
                # Link 1 is rooted on the base (see c2_bounds): only its centre line
                # outside the housing entering the base counts, as a contact.
                lb.append(0.0)
                continue
            if ins[i + 1]:
                dl2 = 0.0
            # Link 2 and the elbow carry their radius and two layers (theirs and the base's).
            lb.append(max(0.0, min(dl2 - rl, del_ - rj) - 2.0 * layer))
        return aa, (lb[0], lb[1])

    def self_clearances(self, q, layer: float = 0.0) -> tuple[float, tuple[float, float]]:
        """(arm_arm, link_base) of `clearances` without an object."""
        q = np.asarray(q, float)
        P = self._table_points(q, self.object_body)  # any 4-gon: the self groups ignore it
        return self._self_gaps(P, member_batch(4, False, True)(P).tolist(), layer)

    # -- predicates (i)-(iii) of requirement (a) ------------------------------
    def robot_object_collision(self, q, obj_pose: Pose, layer: float = 0.0,
                               exclude_tips: bool = False) -> bool:
        """(i): some robot member (grown by `layer`) meets the rod."""
        return self.polygon_clearance(q, self.object_vertices(obj_pose), layer, exclude_tips)[0] <= 0.0

    def arm_arm_collision(self, q, layer: float = 0.0) -> bool:
        """(ii): a member of arm 1 meets a member of arm 2 (both grown by `layer`)."""
        return self.self_clearances(q, layer)[0] <= 0.0

    def link_base_collision(self, q, layer: float = 0.0) -> bool:
        """(iii): a second link or elbow joint (grown by `layer`) meets the base (grown by
        `layer`), or a first link's centre line outside its housing enters the base."""
        return min(self.self_clearances(q, layer)[1]) <= 0.0

    # -- convex hull co(Σ_R) --------------------------------------------------
    def skeleton(self, q) -> tuple[Polygon, tuple[LineString, LineString]]:
        """The Fig. 3 robot: base rectangle and the two arms as polylines O-elbow-EE.

        O and O' are vertices of the base ring (front edge), so the arms meet the
        base exactly and `domains` splits co(Σ_R) at them.
        """
        q = np.asarray(q, float)
        P = self.model.joint_points(q)
        B = self.base_vertices(q)
        ring = np.vstack((B[:3], P[3], P[0], B[3]))  # rear-left, rear-right, front-right, O', O, front-left
        return Polygon(ring), (LineString(P[:3]), LineString(P[3:]))

    def convex_hull(self, q) -> Hull:
        """co(Σ_R) with its edges labelled (testbed.model.hull)."""
        q = np.asarray(q, float)
        return label_hull(self.base_vertices(q), self.model.joint_points(q))

    def domains(self, q, hull: Hull | None = None) -> list[Polygon]:
        """The closed domains D of co(Σ_R) outside the Fig. 3 robot (paper Case 3)."""
        hull = hull or self.convex_hull(q)
        base, (a1, a2) = self.skeleton(q)
        return hull_domains(hull, base, a1, a2)

    # -- swept region Γ(r_co) -------------------------------------------------
    def swept_region(self, q, layer: float = 0.0) -> Disc:
        """Γ(r_co): a disc about the base centroid containing the robot for every
        admissible angle set Ω with the centroid fixed (testbed.model.swept_region)."""
        cen = self.centroid(q)
        return Disc((float(cen[0]), float(cen[1])), self.swept_radius(layer))

    def swept_radius(self, layer: float = 0.0) -> float:
        """Radius of Γ about the base centroid (see `swept_region`)."""
        return swept_radius(self.params, self.centroid_body, self.base_body, self.link_radius, self.joint_radius,
                            layer)

    def locked_radius(self, q, layer: float = 0.0) -> float:
        """Farthest point of the robot from the base centroid for these joints (exact):
        the disc a rotation in place with locked joints sweeps."""
        q = np.asarray(q, float)
        c = self.centroid(q)
        P = self._table_points(q, np.empty((0, 2)))
        r = [float(np.max(np.linalg.norm(P[10:14] - c, axis=1))) + layer]
        r.append(float(np.max(np.linalg.norm(P[[0, 1, 3, 4]] - c, axis=1))) + self.joint_radius + layer)
        r.append(float(np.max(np.linalg.norm(P[[2, 5]] - c, axis=1))) + self.link_radius + layer)
        return max(r)

    # -- C2: admissible joint angles ------------------------------------------
    def c2_bounds(self, layer: float = 0.0) -> JointBounds:
        """θ1 (θ1') ranges for which no θ2 can bring link 2 or the elbow into the base
        (testbed.model.joint_bounds, where the bounds are derived)."""
        return c2_bounds(self.params, self.cfg.base.x_range, self.link_radius, self.joint_radius,
                         self.angle_margin, layer)

    def arm_admissible(self, q, layer: float = 0.0) -> bool:
        """Exact C2 check of the actual parts (shapely): |θ2| < π − ε̄ and no link 2 /
        elbow (grown by `layer`) meets the base (grown by `layer`), and no link-1
        centre line outside its housing meets the base, for both arms."""
        q = np.asarray(q, float)
        lim = math.pi - self.angle_margin
        if not (abs(math.remainder(q[1], 2 * math.pi)) < lim and abs(math.remainder(q[3], 2 * math.pi)) < lim):
            return False
        parts = self.parts(q, layer)
        base = parts["base"]
        P = self._points(q)
        for link2, elbow, l1 in (("link2", "joint2", (8, 1)), ("link2p", "joint2p", (9, 4))):
            if base.intersects(parts[link2]) or base.intersects(parts[elbow]):
                return False
            if Polygon(self.base_vertices(q)).intersects(LineString(P[list(l1)])):
                return False
        return True
