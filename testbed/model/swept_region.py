"""The swept region Γ(r_co) (paper §4): a disc about the base centroid that contains the robot
for every admissible angle set with the centroid fixed, and its radius.

Superset: a base point is at a fixed distance from the centroid under any base rotation, at
most the farthest corner; a point of arm 1 is within l1 + l2 of O (link 2 tip) plus the link
radius (or l1 plus the joint radius at the elbow), and O is at a fixed distance from the
centroid, so by the triangle inequality every arm point is within |O − c| + l1 + l2 +
max(r_link, r_joint − l2) of c; likewise arm 2 from O'. Each bound holds for all θ0, θ1, θ2,
θ1', θ2', hence for Ω_ad; `layer` grows every member.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point, Polygon

from testbed.model.params import RobotParams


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


def swept_radius(p: RobotParams, centroid_body: np.ndarray, base_body: np.ndarray, link_radius: float,
                 joint_radius: float, layer: float = 0.0) -> float:
    """Radius of Γ about the base centroid (body frame: the centroid, the base corners)."""
    c = centroid_body
    rl, rj = link_radius, joint_radius
    r_base = float(np.max(np.linalg.norm(base_body - c, axis=1)))
    r1 = float(np.linalg.norm(c)) + max(p.l1 + p.l2 + rl, p.l1 + rj, rj)
    r2 = float(np.linalg.norm(c - [p.w, 0.0])) + max(p.l1p + p.l2p + rl, p.l1p + rj, rj)
    return max(r_base, r1, r2) + layer
