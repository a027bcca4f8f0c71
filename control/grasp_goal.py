"""Where the plan goes: the grasp configuration for the rod as it lies, the heading with
n_R = n_o, the centroid at which both end-effectors sit on their gripping points, and the
pre-approach point in front of them (§4.1)."""

from __future__ import annotations

import math

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.grasp import GraspConfig, grasp_configuration
from testbed.messages import RobotState
from testbed.model import RobotParams, rot
from testbed.model.geometry import RobotGeometry


class GraspGoal:
    """The grasp configuration (`config`, chosen once by `choose`) and the goals from it."""

    def __init__(self, cfg: TestbedConfig, params: RobotParams, geometry: RobotGeometry, track_margin: float):
        self.cfg = cfg
        self.params = params
        self.geom = geometry
        self.layer = cfg.control.boundary_layer
        self.track_margin = track_margin
        self.angle_tolerance = math.radians(cfg.control.grasp_angle_tolerance_deg)
        self.c_body = np.array([params.x_co, params.y_co])
        self.config: GraspConfig | None = None

    def configuration(self, state: RobotState) -> GraspConfig | None:
        cfg = self.cfg
        return grasp_configuration(
            self.params, self._grip_spacing(state), cfg.object.length, self.admissible,
            cfg.base.link_radius, self.layer, self.angle_tolerance, cfg.grippers.length)

    def admissible(self, joints: np.ndarray) -> bool:
        """C2, and the arms (ii) the monitor's floor plus the tracking margin apart: the
        approach is checked against the layer with the arms in this configuration."""
        q = np.concatenate((joints, [0.0, 0.0, 0.0]))
        return (self.geom.arm_admissible(q, self.layer)
                and self.geom.self_clearances(q)[0] >= self.layer + self.track_margin)

    def _grip_spacing(self, state: RobotState) -> float:
        g = self.geom.grip_points(state.object_pose)
        return float(np.linalg.norm(g[1] - g[0]))

    def aligned_theta(self, state: RobotState) -> float:
        n_o = self.geom.approach_direction(state.object_pose)
        # e_y = (−sin θ0, cos θ0) = n_o
        return math.atan2(n_o[1], n_o[0]) - math.pi / 2

    def goal(self, state: RobotState) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
        """Centroid and heading at which both end-effectors sit on their gripping points.

        Returns (centroid, θ0, n_o, velocity of that goal point).
        """
        g = self.geom.grip_points(state.object_pose)
        n_o = self.geom.approach_direction(state.object_pose)
        th = math.atan2(n_o[1], n_o[0]) - math.pi / 2
        R = rot(th)
        ex = R[:, 0]
        g1, g2 = (g[0], g[1]) if (g[1] - g[0]) @ ex > 0 else (g[1], g[0])
        e = self.config.ee_body
        # Least-squares O from both points (they are s apart in both frames).
        O = 0.5 * ((g1 - R @ e[0]) + (g2 - R @ e[1]))
        c = O + R @ self.c_body
        ov = np.asarray(state.object_vel, float)
        r = c - np.asarray(state.object_pose[:2], float)
        vel = ov[:2] + ov[2] * np.array([-r[1], r[0]])
        return c, th, n_o, vel

    def pre_approach(self, state: RobotState) -> tuple[np.ndarray, float]:
        """Centroid of the pre-approach point and the approach length.

        Far enough back along n_o that Γ lies wholly on the robot's side of the
        gripping face, ε_A clear: there the arm preset is collision-free and the
        lateral translation cannot meet the object.
        """
        c_goal, th, n_o, _ = self.goal(state)
        g = self.geom.grip_points(state.object_pose)
        radius = self.geom.swept_radius(self.layer)
        face = float(np.min(g @ n_o))
        back = radius + self.cfg.control.eps_A - (face - c_goal @ n_o)
        # Extra standoff: the approach starts with some run-up.
        back = max(back, 0.0) + self.cfg.control.approach_standoff
        return c_goal - back * n_o, back
