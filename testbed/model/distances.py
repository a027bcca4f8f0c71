"""Exact distances between the robot's members and convex polygons, in vectorised numpy.

A disc is a point with a radius, a capsule a segment with a radius, the base and the rod
convex polygons: every clearance reduces to segment-segment distances plus point-in-convex
tests. `DistanceBatch` evaluates a fixed table of such pairs in a fixed number of numpy calls
(the clearance set runs at the control rate); `member_batch` is that table for the robot's
members against a convex polygon (and, `full`, against each other and the base).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

_EPS = 1e-15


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


class DistanceBatch:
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


# The points table of one evaluation: 0-9 robot points (RobotGeometry's member points), 10-13
# the base corners, 14.. the vertices of the convex polygon (the rod, or a swept rod).
MEMBERS = ("link1", "link2", "link1p", "link2p", "joint1", "joint2", "joint1p", "joint2p", "base")


@cache
def member_batch(n: int, exclude_tips: bool, full: bool) -> DistanceBatch:
    """The pairs of the clearance set against an n-gon: groups 0-8 the members (order MEMBERS)
    to the polygon; with `full` also arm-arm (9-11) and, per arm, link 2, the elbow and link 1's
    centre line outside the housing to the base (12-17)."""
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
    return DistanceBatch(ss, ps, 18 if full else 9)
