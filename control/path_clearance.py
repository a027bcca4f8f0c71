"""Whether a planned path keeps its clearances, exactly, before the plan accepts it.

Every path the plan accepts keeps the requirements monitor's clearance floor for that
step plus a tracking margin (`track_margin`: what the tracking of the executed path may
lose), so a planned path cannot be aborted by the monitor for a clearance the planner
accepted. A translation (heading and joints held) is checked against the rod, an arm move
(base held) for arm-arm (requirement (a)(ii)) and link-base (iii) clearance; and the
robot's footprint, or the disc a rotation sweeps, must stay on the table minus its
keep-out margin.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.monitor import RequirementsMonitor
from testbed.messages import RobotState
from testbed.model import RobotParams, rot
from testbed.model.geometry import RobotGeometry


class PathClearance:
    """The clearance checks of the plan's paths and the table's bounds."""

    def __init__(self, cfg: TestbedConfig, params: RobotParams, geometry: RobotGeometry,
                 monitor: RequirementsMonitor, track_margin: float):
        self.params = params
        self.geom = geometry
        self.monitor = monitor
        self.track_margin = track_margin
        self.c_body = np.array([params.x_co, params.y_co])
        self.keep_out = cfg.table.keep_out
        self.table_size = cfg.table.size

    def path_clear(self, state: RobotState, points: list[np.ndarray]) -> bool:
        """Every leg (a translation, heading and joints held) keeps the monitor's floor for
        that step plus the tracking margin (`clear_along`: a translation moves every point
        by the distance covered, so the clearance changes at most 1 m per m)."""
        q = state.q.copy()
        for a, b in zip(points[:-1], points[1:], strict=False):
            length = float(np.linalg.norm(b - a))
            u = (b - a) / length if length > 0 else np.zeros(2)

            def clearance(s: float, a=a, u=u) -> float:
                q[5:7] = a + s * u - rot(q[4]) @ self.c_body
                return self.geom.clearances(q, state.object_pose, 0.0).min

            if not self.clear_along(clearance, length, 1.0):
                return False
        return True

    def joint_path_clear(self, q: np.ndarray, goal: np.ndarray) -> bool:
        """(ii) arm-arm and (iii) link-base along a JointMove from q's joints to `goal` (base
        held), at the monitor's floor for the move plus the tracking margin. Robot-object is
        Γ's: the preset starts with Γ clear of the rod."""
        q = np.asarray(q, float).copy()
        j0 = q[:4].copy()
        d = np.asarray(goal, float) - j0
        length = float(np.max(np.abs(d)))
        if length == 0.0:
            return True
        u = d / length  # JointMove's direction: the largest joint step is the path parameter
        p = self.params
        # How fast any point moves per unit of the parameter: a joint turns every member out
        # to the arm's tip (link 1 moves link 2 too); two arms' points approach at both speeds.
        lip = (p.l1 + p.l2) * abs(u[0]) + p.l2 * abs(u[1]) + (p.l1p + p.l2p) * abs(u[2]) + p.l2p * abs(u[3])

        def clearance(s: float) -> float:
            q[:4] = j0 + s * u
            aa, lb = self.geom.self_clearances(q)
            return min(aa, *lb)

        return self.clear_along(clearance, length, lip)

    def clear_along(self, clearance: Callable[[float], float], length: float, lipschitz: float) -> bool:
        """Whether `clearance(s)`, s in [0, length], stays at or above the monitor's floor for
        a step starting at `clearance(0)`, plus the tracking margin. Exact, not sampled: a
        clearance that changes at most `lipschitz` per unit of s cannot fall below the floor
        within (c − floor) / lipschitz of a point c clear, so the march steps by that."""
        c = clearance(0.0)
        floor = self.monitor.step_floor(c) + self.track_margin
        s, eps = 0.0, 1e-4  # m: closer to the floor than this cannot be certified
        while True:
            if c < floor + eps:
                return False
            if s >= length:
                return True
            s = min(length, s + (c - floor) / lipschitz)
            c = clearance(s)

    def footprint_on_table(self, q: np.ndarray, centroid: np.ndarray) -> bool:
        """The robot (locked joints, present heading) with its centroid at `centroid`
        stays inside the table minus the keep-out margin."""
        q = q.copy()
        q[5:7] = centroid - rot(q[4]) @ self.c_body
        pts = np.vstack((self.geom.base_vertices(q), self.geom.model.joint_points(q)))
        keep = self.keep_out + self.geom.joint_radius
        hx, hy = self.table_size[0] / 2 - keep, self.table_size[1] / 2 - keep
        return bool(np.all(np.abs(pts[:, 0]) <= hx) and np.all(np.abs(pts[:, 1]) <= hy))

    def disc_on_table(self, c: np.ndarray, r: float) -> bool:
        keep = self.keep_out
        hx, hy = self.table_size[0] / 2 - keep, self.table_size[1] / 2 - keep
        return bool(abs(c[0]) + r <= hx and abs(c[1]) + r <= hy)
