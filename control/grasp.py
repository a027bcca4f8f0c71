"""The grasp configuration: inverse kinematics of both arms for gripping mode (a).

Gripping mode (a) of Fig. 2: both end-effectors approach along one direction
n_o. With the heading aligned (n_R = n_o, so C_B is parallel to the object's
frame) the end-effectors must sit at E1 = (x_ref − s/2, d), E2 = (x_ref + s/2, d)
in C_B (s: the spacing of the gripping points), so that one translation along
n_o brings both to their points at the same time. Each gripper's axis is its
link 2, which must point along n_o within the capture angle.

Choice among the IK branches: for every reach d (a grid around the exact
solution with both links 2 parallel to n_o) and both elbow branches of each
arm we keep the candidates that satisfy C2 (via the injected admissibility
test), keep the gripper within `angle_tolerance` of n_o, and keep every member
except the end-effector tips out of the object's swept path (the band the rod
sweeps in C_B during the approach). Among those we take the largest clearance
(safety first: it is what the boundary layer of requirement (a) protects),
breaking near-ties (within 5 mm) by the smaller arm's manipulability
|det J| = l1 l2 |sin θ2| — a well-conditioned arm holds the rod stiffly and can
correct a residual error without large joint motions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from shapely.geometry import LineString, Polygon

from testbed.model import RobotParams


@dataclass(frozen=True)
class GraspConfig:
    joints: np.ndarray  # (θ1, θ2, θ1', θ2')
    ee_body: np.ndarray  # (2, 2) end-effectors in C_B
    x_ref: float  # C_B x of the reference point (midway between the end-effectors)
    reach: float  # d: C_B y of the end-effectors
    gripper_angle_error: tuple[float, float]  # link 2 direction vs e_y, rad
    clearance: float  # of the arms (tips excepted) to the swept band, m
    manipulability: tuple[float, float]


def two_link_ik(root: np.ndarray, target: np.ndarray, l1: float, l2: float,
                elbow: int) -> tuple[float, float] | None:
    """(θ1, θ2) putting the tip of a two-link arm rooted at `root` on `target`.

    elbow = +1 or -1 picks the sign of θ2; None when out of reach.
    """
    r = np.asarray(target, float) - np.asarray(root, float)
    d2 = float(r @ r)
    c2 = (d2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if not -1.0 <= c2 <= 1.0:
        return None
    t2 = elbow * math.acos(c2)
    t1 = math.atan2(r[1], r[0]) - math.atan2(l2 * math.sin(t2), l1 + l2 * math.cos(t2))
    return math.remainder(t1, 2 * math.pi), t2


def _exact_reference(p: RobotParams, s: float) -> float | None:
    """x_ref for which both links 2 are exactly parallel to e_y (mode (a))."""

    def reach_gap(x: float) -> float:
        a = p.l1**2 - (x - s / 2) ** 2
        b = p.l1p**2 - (x + s / 2 - p.w) ** 2
        return (p.l2 + math.sqrt(max(a, 0.0))) - (p.l2p + math.sqrt(max(b, 0.0)))

    lo = max(s / 2 - p.l1, p.w - s / 2 - p.l1p) + 1e-9
    hi = min(s / 2 + p.l1, p.w - s / 2 + p.l1p) - 1e-9
    if lo >= hi:
        return None
    xs = np.linspace(lo, hi, 64)
    g = [reach_gap(x) for x in xs]
    roots = [brentq(reach_gap, xs[i], xs[i + 1]) for i in range(len(xs) - 1) if g[i] * g[i + 1] <= 0]
    if not roots:
        return None
    return min(roots, key=lambda x: abs(x - p.w / 2))


def grasp_configuration(
    p: RobotParams,
    spacing: float,
    object_length: float,
    admissible: Callable[[np.ndarray], bool],
    link_radius: float,
    layer: float,
    angle_tolerance: float,
    tip_length: float,
) -> GraspConfig | None:
    """Best grasp configuration for gripping points `spacing` apart, or None.

    `admissible(joints)` is the C2 / self-collision test; `tip_length` is the
    length of each link 2 at its end allowed inside the swept band (the
    gripper); `layer` the clearance boundary layer.
    """
    x_ref = _exact_reference(p, spacing)
    if x_ref is None:
        return None
    d0 = p.l2 + math.sqrt(p.l1**2 - (x_ref - spacing / 2) ** 2)
    best: tuple[float, float, GraspConfig] | None = None
    for dd in np.linspace(-0.03, 0.03, 13):
        d = d0 + dd
        e1 = np.array([x_ref - spacing / 2, d])
        e2 = np.array([x_ref + spacing / 2, d])
        band = Polygon([(x_ref - object_length / 2, d), (x_ref + object_length / 2, d),
                        (x_ref + object_length / 2, d + 2.0), (x_ref - object_length / 2, d + 2.0)])
        for b1 in (1, -1):
            s1 = two_link_ik(np.zeros(2), e1, p.l1, p.l2, b1)
            for b2 in (1, -1):
                s2 = two_link_ik(np.array([p.w, 0.0]), e2, p.l1p, p.l2p, b2)
                if s1 is None or s2 is None:
                    continue
                joints = np.array([s1[0], s1[1], s2[0], s2[1]])
                err = (abs(math.remainder(s1[0] + s1[1] - math.pi / 2, 2 * math.pi)),
                       abs(math.remainder(s2[0] + s2[1] - math.pi / 2, 2 * math.pi)))
                if max(err) > angle_tolerance or not admissible(joints):
                    continue
                clear = _band_clearance(p, joints, band, link_radius, tip_length)
                if clear < layer:
                    continue
                manip = (p.l1 * p.l2 * abs(math.sin(s1[1])), p.l1p * p.l2p * abs(math.sin(s2[1])))
                cand = GraspConfig(joints, np.array([e1, e2]), x_ref, d, err, clear, manip)
                key = (round(min(clear, 0.10) / 0.005), min(manip))
                if best is None or key > best[:2]:
                    best = (*key, cand)
    return None if best is None else best[2]


def _band_clearance(p: RobotParams, joints: np.ndarray, band: Polygon, radius: float,
                    tip_length: float) -> float:
    """Distance from both arms (tips of `tip_length` excepted) to the swept band."""
    t1, t2, t1p, t2p = joints
    out = math.inf
    for root, l1, l2, a, b in ((np.zeros(2), p.l1, p.l2, t1, t2), (np.array([p.w, 0.0]), p.l1p, p.l2p, t1p, t2p)):
        elbow = root + l1 * np.array([math.cos(a), math.sin(a)])
        u2 = np.array([math.cos(a + b), math.sin(a + b)])
        tip_start = elbow + (l2 - tip_length) * u2
        arm = LineString([root, elbow, tip_start])
        out = min(out, arm.distance(band) - radius)
    return out
