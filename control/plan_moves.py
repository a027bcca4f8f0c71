"""The maneuvers the plan flies, at the speeds and accelerations `[control]` allows within
`[limits]`: straight lines at `cruise_speed_fraction` × the base speed limit, rotations at
`cruise_rate_fraction` × the rate limit and `angular_accel`, arm moves at
`joint_speed_fraction` × the joint speed limit. The linear acceleration is two valves'
force over the robot's and the rod's mass, divided by `accel_headroom`, so the feedback
keeps authority for disturbances and model error."""

from __future__ import annotations

import math

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.maneuvers import JointMove, Maneuver, Pose, Rotate, Translate
from testbed.control.steps import Builder
from testbed.messages import RobotState
from testbed.model import RobotParams, rot


class PlanMoves:
    """Makes the plan's maneuvers from the live state."""

    def __init__(self, cfg: TestbedConfig, params: RobotParams):
        lim, ctl = cfg.limits, cfg.control
        self.c_body = np.array([params.x_co, params.y_co])
        self.v_max = ctl.cruise_speed_fraction * lim.base_speed
        self.rate_max = ctl.cruise_rate_fraction * math.radians(lim.base_rate_deg)
        f_max = 2 * max(v.force for v in cfg.thrusters.valve)
        m_tot = params.total_mass + cfg.object.mass
        self.a_max = f_max / m_tot / ctl.accel_headroom
        self.alpha_max = ctl.angular_accel
        self.joint_rate = math.radians(lim.joint_speed_deg) * ctl.joint_speed_fraction

    def pose_now(self, state: RobotState) -> Pose:
        q = state.q
        return Pose(q[5:7] + rot(q[4]) @ self.c_body, float(q[4]), q[:4].copy())

    def translate(self, t0: float, state: RobotState, name: str, goal: np.ndarray,
                  start: Pose | None = None) -> Translate:
        start = start or self.pose_now(state)
        return Translate(name, start, t0, goal=np.asarray(goal, float), v_max=self.v_max, a_max=self.a_max)

    def rotate(self, name: str, start: Pose, t0: float, goal_theta: float, scale: float | None = None) -> Rotate:
        """A rotation in place; `scale`: a fraction of the plan's rate and angular acceleration."""
        if scale is None:
            return Rotate(name, start, t0, goal_theta=goal_theta, rate_max=self.rate_max, acc_max=self.alpha_max)
        return Rotate(name, start, t0, goal_theta=goal_theta, rate_max=self.rate_max * scale,
                      acc_max=self.alpha_max * scale)

    def joint_move(self, goal: np.ndarray) -> Builder:
        """A builder of the straight line in joint space to `goal`, the base held."""
        def build(t0: float, state: RobotState) -> Maneuver:
            return JointMove("joints", self.pose_now(state), t0, goal_joints=np.asarray(goal, float),
                             rate_max=self.joint_rate, acc_max=self.joint_rate)
        return build
