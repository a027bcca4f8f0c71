"""Every point of the moving bodies the mock camera draws, placed on the table by one matrix product.

The points are linear in a few quantities of the frame:

- a rigid body's point p (body frame) at pose (x, y, θ) is p_x·(c, s) + p_y·(-s, c) + (x, y),
  c = cos θ, s = sin θ;
- an arm's outline point is a weighted sum of its link's two end joints and the link's
  normal n = r·(-Δy, Δx)/|Δ| (the link's rectangle of half-width r, densified), or a joint
  plus a fixed offset (the joint housings' polygons).

So the table points of a frame are `G @ V + C`: V the frame's basis rows (three per pose,
one per joint and per link normal), G their fixed weights and C the fixed offsets, built
once from the shapes. Columns of V (moving layout; a still frame uses the first two poses,
the joints and the normals only):

    poses 0..5: object, base, then both at the exposure's start and at its end (3 rows each)
    18..23: the six joints (O, elbow 1, end-effector 1, O', elbow 1', end-effector 2)
    24..27: the four links' normals
    28..33, 34..39: the joints at the exposure's start and at its end
"""

from __future__ import annotations

import math

import numpy as np

JOINTS, NORMALS, JOINTS_START, JOINTS_END = 18, 24, 28, 34
N_COLUMNS = 40
STILL_COLUMNS = np.r_[0:6, JOINTS:JOINTS_START]
LINKS = ((0, 1), (1, 2), (3, 4), (4, 5))  # the links' end joints


class PointTable:
    """G and C, built row block by row block (`rigid`, `link`, `circle`, `joints`)."""

    def __init__(self):
        self._g: list[np.ndarray] = []
        self._c: list[np.ndarray] = []
        self.rows = 0

    def _add(self, g: np.ndarray, c: np.ndarray | None = None) -> slice:
        self._g.append(g)
        self._c.append(np.zeros((len(g), 2)) if c is None else c)
        start, self.rows = self.rows, self.rows + len(g)
        return slice(start, self.rows)

    def rigid(self, pts: np.ndarray, pose: int) -> slice:
        """Body-frame points (N, 2) placed by pose `pose`."""
        g = np.zeros((len(pts), N_COLUMNS))
        g[:, 3 * pose:3 * pose + 2] = pts
        g[:, 3 * pose + 2] = 1.0
        return self._add(g)

    def link(self, weights: np.ndarray, link: int) -> slice:
        """A link's densified rectangle: `weights` (N, 4) of its corners A + n, B + n, B - n, A - n."""
        a, b = LINKS[link]
        g = np.zeros((len(weights), N_COLUMNS))
        g[:, JOINTS + a] = weights[:, 0] + weights[:, 3]
        g[:, JOINTS + b] = weights[:, 1] + weights[:, 2]
        g[:, NORMALS + link] = weights[:, 0] + weights[:, 1] - weights[:, 2] - weights[:, 3]
        return self._add(g)

    def circle(self, offsets: np.ndarray, joint: int) -> slice:
        """A joint's housing: the joint plus `offsets` (N, 2)."""
        g = np.zeros((len(offsets), N_COLUMNS))
        g[:, JOINTS + joint] = 1.0
        return self._add(g, offsets)

    def joints(self, first_column: int) -> slice:
        """The six joints of one of the joint column blocks."""
        g = np.zeros((6, N_COLUMNS))
        g[np.arange(6), first_column + np.arange(6)] = 1.0
        return self._add(g)

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate(self._g), np.concatenate(self._c)


def pose_rows(x: float, y: float, th: float) -> list[list[float]]:
    """The three basis rows of a rigid pose."""
    c, s = math.cos(th), math.sin(th)
    return [[c, s], [-s, c], [x, y]]


def joint_points(arm: tuple[float, float, float, float, float], q: list[float]) -> list[list[float]]:
    """(6, 2) as lists: O, elbow 1, end-effector 1, O', elbow 1', end-effector 2 (the model's
    `joint_points`, in scalar math: this runs three times a frame). `arm` is (w, l1, l2, l1', l2')."""
    w, l1, l2, l1p, l2p = arm
    t0, x0, y0 = q[4], q[5], q[6]
    a1, b1 = t0 + q[0], t0 + q[2]
    a12, b12 = a1 + q[1], b1 + q[3]
    ox, oy = x0 + w * math.cos(t0), y0 + w * math.sin(t0)
    e1x, e1y = x0 + l1 * math.cos(a1), y0 + l1 * math.sin(a1)
    e2x, e2y = ox + l1p * math.cos(b1), oy + l1p * math.sin(b1)
    return [[x0, y0], [e1x, e1y], [e1x + l2 * math.cos(a12), e1y + l2 * math.sin(a12)],
            [ox, oy], [e2x, e2y], [e2x + l2p * math.cos(b12), e2y + l2p * math.sin(b12)]]


def link_normals(joints: list[list[float]], radius: float) -> list[list[float]]:
    """(4, 2) as lists: each link's normal of length `radius` (to the left of A → B)."""
    out = []
    for i, j in LINKS:
        (ax, ay), (bx, by) = joints[i], joints[j]
        dx, dy = bx - ax, by - ay
        k = radius / max(math.hypot(dx, dy), 1e-12)
        out.append([-dy * k, dx * k])
    return out
