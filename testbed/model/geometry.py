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

Distances are computed in vectorised numpy on the exact shapes (a disc is a
point with a radius, a capsule a segment with a radius, the base and the rod
convex polygons): every clearance reduces to segment-segment distances plus
point-in-convex-polygon tests, evaluated in one batch (see
benchmarks/bench_model.py: a full clearance set in well under 200 µs).
shapely is used where a set is needed (parts, hull, domains, Γ, exact
intersection tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPoint, Point, Polygon
from shapely.geometry.polygon import orient

from testbed.config import TestbedConfig
from testbed.model.dynamics import DualArmModel
from testbed.model.frames import body_to_table, rot
from testbed.model.params import RobotParams

Pose = tuple[float, float, float] | np.ndarray
_EPS = 1e-15
_ON = 1e-9  # m: "lies on" tolerance for hull labelling

PART_NAMES = ("base", "link1", "link2", "link1p", "link2p", "joint1", "joint2", "joint1p", "joint2p")


# -- exact distance primitives ------------------------------------------------
def _ps_cross(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance from p to segment [a, b], cross((b − a), (p − a))) for (N, 2) arrays."""
    d = b - a
    r = p - a
    dx, dy, rx, ry = d[:, 0], d[:, 1], r[:, 0], r[:, 1]
    t = np.clip((rx * dx + ry * dy) / np.maximum(dx * dx + dy * dy, _EPS), 0.0, 1.0)
    return np.hypot(rx - t * dx, ry - t * dy), dx * ry - dy * rx


def _ss_combine(dist: np.ndarray, cross: np.ndarray) -> np.ndarray:
    """Segment-segment distances from the 4 end-point queries of each pair, laid out
    (p1 vs s2, q1 vs s2, p2 vs s1, q2 vs s1) per pair: 0 if they cross properly,
    else the least end-point distance (the closest pair of two non-crossing
    segments always involves an end point; touching gives 0 there)."""
    d = dist.reshape(-1, 4).min(axis=1)
    c = cross.reshape(-1, 4)
    return np.where((c[:, 0] * c[:, 1] < 0.0) & (c[:, 2] * c[:, 3] < 0.0), 0.0, d)


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p to segments [a, b] (a == b is a point), broadcast over (..., 2)."""
    p, a, b = np.broadcast_arrays(np.asarray(p, float), np.asarray(a, float), np.asarray(b, float))
    shape = p.shape[:-1]
    return _ps_cross(p.reshape(-1, 2), a.reshape(-1, 2), b.reshape(-1, 2))[0].reshape(shape)


def segment_distance(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Distance between segments [p1, q1] and [p2, q2], broadcast over (..., 2)."""
    arrs = np.broadcast_arrays(*(np.asarray(x, float) for x in (p1, q1, p2, q2)))
    shape = arrs[0].shape[:-1]
    p1, q1, p2, q2 = (x.reshape(-1, 1, 2) for x in arrs)
    pts = np.concatenate((p1, q1, p2, q2), axis=1).reshape(-1, 2)
    a = np.concatenate((p2, p2, p1, p1), axis=1).reshape(-1, 2)
    b = np.concatenate((q2, q2, q1, q1), axis=1).reshape(-1, 2)
    return _ss_combine(*_ps_cross(pts, a, b)).reshape(shape)


def inside_convex(points: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Whether each point lies in the closed convex polygon `verts` (CCW), (...,) bool."""
    e = np.concatenate((verts[1:], verts[:1])) - verts  # (n, 2) edge vectors
    rel = points[..., None, :] - verts  # (..., n, 2)
    cross = e[:, 0] * rel[..., 1] - e[:, 1] * rel[..., 0]
    return (cross >= 0.0).all(axis=-1)


class _Batch:
    """Many segment-segment and point-segment distances over one table of points,
    reduced to per-group minima in a fixed number of numpy calls (the clearance
    set is evaluated at the control rate)."""

    def __init__(self, segseg: list[tuple[int, int, int, int, int]],
                 ptseg: list[tuple[int, int, int, int]], n_groups: int):
        ss = np.array(segseg, dtype=int).reshape(-1, 5)
        ps = np.array(ptseg, dtype=int).reshape(-1, 4)
        p1, q1, p2, q2 = ss[:, 0], ss[:, 1], ss[:, 2], ss[:, 3]
        self.n_ss = len(ss)
        # the 4 end-point queries of each segment pair (see _ss_combine), then the point queries
        self.ip = np.concatenate((np.stack((p1, q1, p2, q2), axis=1).ravel(), ps[:, 0]))
        self.ia = np.concatenate((np.stack((p2, p2, p1, p1), axis=1).ravel(), ps[:, 1]))
        self.ib = np.concatenate((np.stack((q2, q2, q1, q1), axis=1).ravel(), ps[:, 2]))
        groups = np.concatenate((ss[:, 4], ps[:, 3]))
        self.order = np.argsort(groups, kind="stable")
        g = groups[self.order]
        if not np.array_equal(np.unique(g), np.arange(n_groups)):
            raise ValueError("every group needs at least one pair")
        self.starts = np.searchsorted(g, np.arange(n_groups))

    def __call__(self, P: np.ndarray) -> np.ndarray:
        dist, cross = _ps_cross(P[self.ip], P[self.ia], P[self.ib])
        k = 4 * self.n_ss
        allp = np.concatenate((_ss_combine(dist[:k], cross[:k]), dist[k:]))
        return np.minimum.reduceat(allp[self.order], self.starts)


@dataclass(frozen=True)
class Shape:
    """A rounded convex shape: the points `core` (1 = disc, 2 = capsule, ≥ 3 =
    convex polygon, CCW) grown by `radius`. Every robot member and the rod are one."""

    core: np.ndarray
    radius: float = 0.0


def shape_distance(a: Shape, b: Shape) -> float:
    """Gap between two rounded convex shapes; 0 exactly on contact or overlap; symmetric."""
    d = _core_distance(np.asarray(a.core, float), np.asarray(b.core, float))
    return max(0.0, d - (a.radius + b.radius))


def _edges(core: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if len(core) <= 2:
        return core[:1], core[-1:]
    return core, np.roll(core, -1, axis=0)


def _core_distance(a: np.ndarray, b: np.ndarray) -> float:
    if len(b) >= 3 and np.any(inside_convex(a, b)):
        return 0.0
    if len(a) >= 3 and np.any(inside_convex(b, a)):
        return 0.0
    pa, qa = _edges(a)
    pb, qb = _edges(b)
    return float(segment_distance(pa[:, None], qa[:, None], pb[None], qb[None]).min())


# -- records ------------------------------------------------------------------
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


EdgeKind = Literal["link", "base", "exit"]


@dataclass(frozen=True)
class HullEdge:
    start: tuple[float, float]
    end: tuple[float, float]
    kind: EdgeKind
    member: str  # the link ("link1", ...) or base side ("base.front", ...) it lies on; "" for exits

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)

    def line(self) -> LineString:
        return LineString([self.start, self.end])


@dataclass(frozen=True)
class Hull:
    """co(Σ_R) of the Fig. 3 robot (arms as segments, base a rectangle), CCW.

    Every robot vertex lying on the boundary splits it, so each edge is wholly
    a link, wholly a base side, or an exit edge (one that lies on neither).
    """

    polygon: Polygon
    edges: tuple[HullEdge, ...]

    def exit_edges(self) -> tuple[HullEdge, ...]:
        return tuple(e for e in self.edges if e.kind == "exit")


@dataclass(frozen=True)
class Disc:
    centre: tuple[float, float]
    radius: float

    def distance(self, geom: shapely.Geometry) -> float:
        """Exact gap between the disc and a shapely geometry (0 if they meet)."""
        return max(0.0, shapely.distance(Point(self.centre), geom) - self.radius)

    def polygon(self, n: int = 64) -> Polygon:
        """A circumscribed n-gon (a superset of the disc: its apothem is the radius)."""
        r = self.radius / math.cos(math.pi / n)
        a = np.arange(n) * 2.0 * math.pi / n
        return Polygon(np.c_[self.centre[0] + r * np.cos(a), self.centre[1] + r * np.sin(a)])


@dataclass(frozen=True)
class JointBounds:
    """The admissible joint set of C2: θ1 ∈ (lo, hi), θ1' ∈ (lo', hi'), |θ2|, |θ2'| < theta2_max.

    Angles are body-referenced; θ1 is compared modulo 2π (the interval may
    extend past π when the arm can swing past the base corner).
    """

    theta1: tuple[float, float]
    theta1p: tuple[float, float]
    theta2_max: float

    @staticmethod
    def _in(a: float, lo: float, hi: float) -> bool:
        a = lo + (a - lo) % (2.0 * math.pi)
        return lo < a < hi

    def contains(self, joints) -> bool:
        t1, t2, t1p, t2p = (float(v) for v in joints[:4])
        return (self._in(t1, *self.theta1) and self._in(t1p, *self.theta1p)
                and abs(math.remainder(t2, 2 * math.pi)) < self.theta2_max
                and abs(math.remainder(t2p, 2 * math.pi)) < self.theta2_max)

    def problems(self, joints) -> list[str]:
        """Human-readable reasons why `joints` are outside this set (empty if inside)."""
        out = []
        names = (("θ1", self.theta1), ("θ1'", self.theta1p))
        for (name, (lo, hi)), v in zip(names, (joints[0], joints[2]), strict=True):
            if not self._in(float(v), lo, hi):
                out.append(f"{name} = {math.degrees(v):.1f}° outside C2 "
                           f"({math.degrees(lo):.1f}°, {math.degrees(hi):.1f}°)")
        for name, v in (("θ2", joints[1]), ("θ2'", joints[3])):
            if not abs(math.remainder(float(v), 2 * math.pi)) < self.theta2_max:
                out.append(f"|{name}| = {abs(math.degrees(v)):.1f}° must be < "
                           f"{math.degrees(self.theta2_max):.1f}° (C2 (4))")
        return out


def paper_c2_angles(l1: float, l2: float, h: float) -> tuple[float, float]:
    """The paper's closed forms (1)-(2): θ̂ = acos(l2/l1), θ̌ = 2 atan(γ/(s − l2)).

    s = (l1 + l2 + h)/2 and γ = sqrt((s−l1)(s−l2)(s−h)/s) is the inradius of
    the triangle with sides l1, l2, h, so θ̌ (half-angle formula) is that
    triangle's angle between the sides l1 and h: the link-1 angle, measured
    from a base edge, at which a reach of l2 from the elbow just touches the
    base corner at distance h from the joint along that edge. Its law-of-cosines
    form is cos θ̌ = (l1² + h² − l2²)/(2 l1 h), the "corner regime" of
    `elbow_bound`.

    Where they apply to this base (derived in `c2_bounds`, with l2 replaced by
    the effective reach R = max(l2 + link_radius, joint_radius) + 2 layer and
    h = the corner inset of the joint on that side, 0.05 m here):
      * θ̂ is the joint-at-a-corner case h = 0: the elbow may go a depth
        θ̂ below the edge line beside the base as long as l1 cos φ > l2. With an
        inset h > 0 the same regime gives cos φ = (h + R)/l1 (θ̂ is its h = 0
        limit); it holds when R < l1 − h (here: layer 0, R = 0.215 < 0.23).
      * θ̌ applies when l1 − h ≤ R ≤ sqrt(l1² − h²) (here: the default layer
        0.02, R = 0.255): the critical contact is link 2's tip on the corner.
      * Toward the long side of the base (the corner 0.55 m away, beyond
        sqrt(l1² − R²)) neither applies: the bound is the elbow height,
        sin φ = R/l1, which is θ̌ maximised over h.
    The OCR of (3) loosens the bounds by ε̄ and mixes the hats of arm 2; the
    derived, conservative form is φ_in + ε̄ < θ1 < π − φ_out − ε̄ for arm 1
    (φ_out, φ_in: the bounds above toward −e_x and +e_x) and the mirror for
    arm 2, see `c2_bounds`.
    """
    s = 0.5 * (l1 + l2 + h)
    gamma = math.sqrt(max(0.0, (s - l1) * (s - l2) * (s - h) / s))
    return math.acos(l2 / l1), 2.0 * math.atan2(gamma, s - l2)


def elbow_bound(l1: float, reach: float, d: float) -> float:
    """Smallest angle φ (from a base edge through the joint, positive away from the
    base) at which a reach `reach` from the elbow cannot touch the base on that side.

    The elbow is at l1 (cos φ, sin φ) from the joint, the base corner at (d, 0).
    Its distance to the base grows monotonically with φ on (−π/2, π/2]: the
    horizontal gap l1 cos φ − d below the edge line (beside the base), the
    distance to the corner while beyond it, the height l1 sin φ above the edge.
    Setting it to `reach` gives the three regimes (θ̂-type, θ̌-type corner,
    elbow height) of `paper_c2_angles`. inf: no angle is safe.
    """
    if reach >= l1:
        return math.inf
    if reach < l1 - d:
        return -math.acos(min(1.0, (d + reach) / l1))
    if reach < math.sqrt(max(0.0, l1 * l1 - d * d)):
        return math.acos(max(-1.0, min(1.0, (l1 * l1 + d * d - reach * reach) / (2.0 * d * l1))))
    return math.asin(reach / l1)


def link1_bound(d: float, housing: float) -> float:
    """Smallest φ at which link 1's centre line beyond the housing radius stays off the base:
    φ ≥ 0 when the corner is farther than the housing, else it may dip to −acos(d/housing)."""
    return 0.0 if d > housing else -math.acos(max(-1.0, min(1.0, d / housing)))


# -- the robot ----------------------------------------------------------------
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

    # -- clearances (vectorised) ----------------------------------------------
    # Points table per evaluation: 0-9 robot points (see _points), 10-13 base
    # corners, 14.. the vertices of the convex polygon (the rod, or a swept rod).
    _MEMBERS = ("link1", "link2", "link1p", "link2p", "joint1", "joint2", "joint1p", "joint2p", "base")

    def _batch(self, n: int, exclude_tips: bool, full: bool) -> _Batch:
        key = (n, exclude_tips, full)
        cache = self.__dict__.setdefault("_batches", {})
        if key in cache:
            return cache[key]
        e1, e2 = (6, 7) if exclude_tips else (2, 5)
        links = [(0, 1), (1, e1), (3, 4), (4, e2)]
        joints = [0, 1, 3, 4]
        poly = [(14 + i, 14 + (i + 1) % n) for i in range(n)]
        base = [(10, 11), (11, 12), (12, 13), (13, 10)]
        ss: list[tuple[int, int, int, int, int]] = []
        ps: list[tuple[int, int, int, int]] = []
        for g, (i, j) in enumerate(links):
            ss += [(i, j, a, b, g) for a, b in poly]
        for g, k in enumerate(joints):
            ps += [(k, a, b, 4 + g) for a, b in poly]
        ss += [(i, j, a, b, 8) for i, j in base for a, b in poly]
        if full:
            full_links = [(0, 1), (1, 2), (3, 4), (4, 5)]
            for i, j in full_links[:2]:
                ss += [(i, j, a, b, 9) for a, b in full_links[2:]]
                ps += [(k, i, j, 10) for k in joints[2:]]
            for i, j in full_links[2:]:
                ps += [(k, i, j, 10) for k in joints[:2]]
            ps += [(k, m, m, 11) for k in joints[:2] for m in joints[2:]]
            for arm, (el, ee, l1s) in enumerate(((1, 2, 8), (4, 5, 9))):
                g0 = 12 + 3 * arm
                ss += [(el, ee, a, b, g0) for a, b in base]
                ps += [(el, a, b, g0 + 1) for a, b in base]
                ss += [(l1s, el, a, b, g0 + 2) for a, b in base]
        batch = _Batch(ss, ps, 18 if full else 9)
        cache[key] = batch
        return batch

    def _table_points(self, q: np.ndarray, verts: np.ndarray) -> np.ndarray:
        R = rot(q[4])
        B = self.base_body @ R.T + q[5:7]
        return np.vstack((self._points(q), B, verts))

    def _polygon_gaps(self, P: np.ndarray, d: list[float], n: int, layer: float,
                      exclude_tips: bool) -> list[float]:
        """Gaps of the 9 members (order `_MEMBERS`) to the convex polygon P[14:14+n]."""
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
        d = self._batch(len(verts), exclude_tips, False)(P).tolist()
        g = self._polygon_gaps(P, d, len(verts), layer, exclude_tips)
        k = min(range(9), key=g.__getitem__)
        return g[k], self._MEMBERS[k]

    def clearances(self, q, obj_pose: Pose, layer: float = 0.0, exclude_tips: bool = False) -> Clearances:
        """All clearances of requirement (a), every robot member grown by `layer`."""
        q = np.asarray(q, float)
        verts = self.object_vertices(obj_pose)
        P = self._table_points(q, verts)
        d = self._batch(4, exclude_tips, True)(P).tolist()
        g = self._polygon_gaps(P, d, 4, layer, exclude_tips)
        k = min(range(9), key=g.__getitem__)
        aa, lb = self._self_gaps(P, d, layer)
        return Clearances(g[k], aa, lb, self._MEMBERS[k], min(g[k], aa, lb[0], lb[1]))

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
        return self._self_gaps(P, self._batch(4, False, True)(P).tolist(), layer)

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
        q = np.asarray(q, float)
        P = self.model.joint_points(q)
        B = self.base_vertices(q)
        hull = orient(MultiPoint(np.vstack((B, P))).convex_hull, 1.0)
        pieces = {
            "base.rear": (B[0], B[1]), "base.right": (B[1], B[2]),
            "base.front": (B[2], B[3]), "base.left": (B[3], B[0]),
            "link1": (P[0], P[1]), "link2": (P[1], P[2]),
            "link1p": (P[3], P[4]), "link2p": (P[4], P[5]),
        }
        ring = np.asarray(hull.exterior.coords)[:-1]
        # Split the boundary at every robot vertex lying on it, so each edge is wholly
        # one kind (e.g. an end-effector collinear with its elbow and the other arm's).
        cand = np.vstack((B, P))
        a, ab = ring, np.roll(ring, -1, axis=0) - ring
        L = np.hypot(ab[:, 0], ab[:, 1])
        rel = cand[None] - a[:, None]  # (m, 10, 2)
        t = (rel[..., 0] * ab[:, None, 0] + rel[..., 1] * ab[:, None, 1]) / (L * L)[:, None]
        off = np.abs(ab[:, None, 0] * rel[..., 1] - ab[:, None, 1] * rel[..., 0]) / L[:, None]
        on = (t > 1e-12) & (t < 1 - 1e-12) & (off < _ON)
        verts: list[np.ndarray] = []
        for i in range(len(ring)):
            verts.append(ring[i])
            idx = np.flatnonzero(on[i])
            verts.extend(cand[idx[np.argsort(t[i, idx])]])
        V = np.array(verts)
        W = np.roll(V, -1, axis=0)
        keep = np.hypot(*(W - V).T) >= _ON
        V, W = V[keep], W[keep]
        names = tuple(pieces)
        S = np.array([pieces[n][0] for n in names])
        T = np.array([pieces[n][1] for n in names])
        dv = point_segment_distance(V[:, None], S[None], T[None])
        dw = point_segment_distance(W[:, None], S[None], T[None])
        both = np.maximum(dv, dw) < _ON  # (E, 8)
        edges = []
        for k in range(len(V)):
            hit = np.flatnonzero(both[k])
            if len(hit):
                name = names[hit[0]]
                kind, member = ("base" if name.startswith("base") else "link"), name
            else:
                kind, member = "exit", ""
            edges.append(HullEdge((float(V[k, 0]), float(V[k, 1])), (float(W[k, 0]), float(W[k, 1])),
                                  kind, member))
        return Hull(hull, tuple(edges))

    def domains(self, q, hull: Hull | None = None) -> list[Polygon]:
        """The closed domains D of co(Σ_R) outside the Fig. 3 robot (paper Case 3)."""
        hull = hull or self.convex_hull(q)
        base, (a1, a2) = self.skeleton(q)
        ring = hull.polygon.exterior
        # Tips on the hull boundary to rounding: snap so the arms node with it.
        a1, a2 = shapely.snap(a1, ring, 1e-9), shapely.snap(a2, ring, 1e-9)
        lines = shapely.union_all([ring, base.exterior, a1, a2])
        faces = shapely.get_parts(shapely.polygonize(shapely.get_parts(lines)))
        inner = base.buffer(-1e-9)
        return [f for f in faces if f.area > 1e-12 and not inner.contains(f.representative_point())]

    # -- swept region Γ(r_co) -------------------------------------------------
    def swept_region(self, q, layer: float = 0.0) -> Disc:
        """Γ(r_co): a disc about the base centroid containing the robot for every
        admissible angle set Ω with the centroid fixed (radius `swept_radius`).

        Superset: a base point is at a fixed distance from the centroid under any
        base rotation, at most the farthest corner; a point of arm 1 is within
        l1 + l2 of O (link 2 tip) plus the link radius (or l1 plus the joint
        radius at the elbow), and O is at a fixed distance from the centroid, so
        by the triangle inequality every arm point is within |O − c| + l1 + l2 +
        max(r_link, r_joint − l2) of c; likewise arm 2 from O'. Each bound holds
        for all θ0, θ1, θ2, θ1', θ2', hence for Ω_ad; `layer` grows every member.
        """
        cen = self.centroid(q)
        return Disc((float(cen[0]), float(cen[1])), self.swept_radius(layer))

    def swept_radius(self, layer: float = 0.0) -> float:
        """Radius of Γ about the base centroid (see `swept_region`)."""
        p = self.params
        c = self.centroid_body
        rl, rj = self.link_radius, self.joint_radius
        r_base = float(np.max(np.linalg.norm(self.base_body - c, axis=1)))
        r1 = float(np.linalg.norm(c)) + max(p.l1 + p.l2 + rl, p.l1 + rj, rj)
        r2 = float(np.linalg.norm(c - [p.w, 0.0])) + max(p.l1p + p.l2p + rl, p.l1p + rj, rj)
        return max(r_base, r1, r2) + layer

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
        """θ1 (θ1') ranges for which NO θ2 can bring link 2 or the elbow into the base.

        Derivation (arm 1; arm 2 is the mirror): measure φ from a base edge
        through the joint, positive away from the base. Link 2 with any angle
        sweeps the disc of radius l2 + r_link about the elbow (the elbow disc has
        radius r_joint), and the base grows by the layer too, so with
        R = max(l2 + r_link, r_joint) + 2 layer nothing can touch the base iff
        dist(elbow, base) > R; `elbow_bound` solves this in closed form per side
        (the base corner on that side at distance d from the joint: 0.05 m
        toward −e_x, 0.55 m toward +e_x for arm 1). Ignoring the small
        forbidden wedge |θ2| ≥ π − ε̄ only makes the bound conservative. Link 1
        is rooted on the base (its housing overlaps the base by design, and
        (iii) of the paper concerns second links and joints), so for link 1 only
        its centre line outside the housing must stay off the base: φ ≥ 0 on a
        side whose corner is farther than the housing radius. The paper's ε̄ is
        applied inward: φ_+ + ε̄ < θ1 < π − φ_− − ε̄. Assumes the base is deeper
        than l1 (true here), so the elbow never passes below the rear edge.
        """
        p = self.params
        (x0, x1) = self.cfg.base.x_range
        eps = self.angle_margin
        rl, rj = self.link_radius, self.joint_radius

        def arm(l1: float, l2: float, xj: float) -> tuple[float, float]:
            reach = max(l2 + rl, rj) + 2.0 * layer
            lo = max(elbow_bound(l1, reach, x1 - xj), link1_bound(x1 - xj, rj))  # toward +e_x
            hi = math.pi - max(elbow_bound(l1, reach, xj - x0), link1_bound(xj - x0, rj))  # toward −e_x
            return lo + eps, hi - eps

        return JointBounds(arm(p.l1, p.l2, 0.0), arm(p.l1p, p.l2p, p.w), math.pi - eps)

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
