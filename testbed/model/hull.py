"""The convex hull co(Σ_R) of the Fig. 3 robot (arms as segments, base a rectangle), its edges
labelled link, base side or exit, and the domains D it encloses outside the robot (paper §4,
Case 3)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPoint, Polygon
from shapely.geometry.polygon import orient

from testbed.model.distances import point_segment_distance

_ON = 1e-9  # m: "lies on" tolerance for hull labelling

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


def label_hull(B: np.ndarray, P: np.ndarray) -> Hull:
    """co(Σ_R) of the base corners B (4, 2) and the joint points P (6, 2: O, elbow, EE, O', elbow', EE'),
    CCW, its boundary split at every robot vertex on it and each edge labelled."""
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


def hull_domains(hull: Hull, base: Polygon, a1: LineString, a2: LineString) -> list[Polygon]:
    """The closed domains D of co(Σ_R) outside the Fig. 3 robot (paper Case 3): the faces of
    the hull cut by the base ring and the arms that are not inside the base."""
    ring = hull.polygon.exterior
    # Tips on the hull boundary to rounding: snap so the arms node with it.
    a1, a2 = shapely.snap(a1, ring, 1e-9), shapely.snap(a2, ring, 1e-9)
    lines = shapely.union_all([ring, base.exterior, a1, a2])
    faces = shapely.get_parts(shapely.polygonize(shapely.get_parts(lines)))
    inner = base.buffer(-1e-9)
    return [f for f in faces if f.area > 1e-12 and not inner.contains(f.representative_point())]
