"""P3 task as steps: grasp (the grippers close, the joints lock), carry the composite onto
the target (rotate and translate, in the order that keeps it on the table), release, and
back away along a straight line by `control.back_away_distance`.

While the grippers close or open the step waits on them, not on a tight settle: the closed
chain through the rod shifts the locked joints by a fraction of a degree when it forms and
when it is released (`control.grip_hold`); the carry settles tightly on the target
(`control.carry`).
"""

from __future__ import annotations

import math

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.laws import Payload
from testbed.control.maneuvers import Hold, Maneuver, Tolerances
from testbed.control.path_clearance import PathClearance
from testbed.control.phases import Phase
from testbed.control.plan_moves import PlanMoves
from testbed.control.steps import Builder, Step
from testbed.messages import RobotState
from testbed.model import rot, table_to_body, unit, wrap
from testbed.model.geometry import RobotGeometry


class TaskPlanner:
    """The steps of P3 from the grasp on; `obj_body` (the rod's pose in C_B at the grasp)
    and `payload` once `plan` ran."""

    def __init__(self, cfg: TestbedConfig, geometry: RobotGeometry, moves: PlanMoves, clearance: PathClearance):
        self.cfg = cfg
        self.geom = geometry
        self.moves = moves
        self.clearance = clearance
        self.obj_body: np.ndarray | None = None
        self.payload: Payload | None = None

    def plan(self, state: RobotState, target: np.ndarray) -> list[Step]:
        """The steps from the grasp on, for the rod as it is held now, to `target` (x, y, θ)."""
        obj = np.asarray(state.object_pose, float)
        q = state.q
        self.obj_body = np.concatenate((table_to_body((q[5], q[6], q[4]), obj[:2]), [wrap(obj[2] - q[4])]))
        o = self.cfg.object
        self.payload = Payload(o.mass, o.inertia, self.obj_body[:2].copy())
        close_time = self.cfg.grippers.close_time
        h = self.cfg.control.grip_hold
        loose = Tolerances(position=h.position, speed=h.speed, angle=math.radians(h.angle_deg),
                           rate=math.radians(h.rate_deg), joint=math.radians(h.joint_deg),
                           joint_rate=math.radians(h.joint_rate_deg))

        def gripper_hold(name: str) -> Builder:
            return lambda t0, s: Hold(name, self.moves.pose_now(s), t0, tol=loose, dwell=close_time,
                                      timeout=h.timeout)

        steps = [Step(Phase.P3_TASK, "grasp", gripper_hold("grasp"), grippers=(True, True), wait_grippers="holding")]
        steps += self._carry_steps(state, target)
        steps.append(Step(Phase.P3_TASK, "release", gripper_hold("release"), grippers=(False, False),
                          wait_grippers="open"))
        steps.append(Step(Phase.P3_TASK, "back_away", self._back_away))
        return steps

    def _carry_steps(self, state: RobotState, target: np.ndarray) -> list[Step]:
        """Rotate and translate the composite; the order keeps it on the table."""
        ob = self.obj_body
        th_goal = wrap(target[2] - ob[2])
        R = rot(th_goal)
        O_goal = target[:2] - R @ ob[:2]
        c_goal = O_goal + R @ self.moves.c_body
        c_now = self.moves.pose_now(state).centroid
        reach = self._composite_radius()
        order = "rotate_first"
        if not self.clearance.disc_on_table(c_now, reach) and self.clearance.disc_on_table(c_goal, reach):
            order = "translate_first"
        c = self.cfg.control.carry
        tol = Tolerances(position=c.position, speed=c.speed, angle=math.radians(c.angle_deg))

        def rotate(t0: float, s: RobotState) -> Maneuver:
            m = self.moves.rotate("carry_rotate", self.moves.pose_now(s), t0, th_goal, scale=c.rate_fraction)
            m.tol = tol
            return m

        def translate(t0: float, s: RobotState) -> Maneuver:
            # Rotation in place keeps the centroid, so either order ends at
            # (c_goal, th_goal): the rod on the target.
            m = self.moves.translate(t0, s, "carry_translate", c_goal)
            m.tol = tol
            return m

        steps = [Step(Phase.P3_TASK, "carry_rotate", rotate), Step(Phase.P3_TASK, "carry_translate", translate)]
        return steps if order == "rotate_first" else steps[::-1]

    def _composite_radius(self) -> float:
        ob = self.obj_body
        o = self.cfg.object
        rod = np.hypot(o.length / 2, o.width / 2) + np.linalg.norm(ob[:2] - self.moves.c_body)
        return max(self.geom.swept_radius(0.0), rod)

    def _back_away(self, t0: float, state: RobotState) -> Maneuver:
        start = self.moves.pose_now(state)
        n_r = unit(start.theta0 + math.pi / 2)
        return self.moves.translate(t0, state, "back_away", start.centroid - self.cfg.control.back_away_distance * n_r,
                                    start)
