"""The mock plant's ground truth, read out for tests and result metrics (never for the
controller)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from testbed.messages import RobotState


@dataclass(frozen=True)
class Truth:
    """Ground truth for tests and result metrics only (never for the controller)."""

    t: float
    q: np.ndarray  # (7,) docs/architecture.md §3; θ0 wrapped to (-π, π], joint angles as they are
    qd: np.ndarray  # (7,)
    object_pose: np.ndarray  # (3,) rod centre and long-axis angle (wrapped)
    object_vel: np.ndarray  # (3,)
    grasped: tuple[bool, bool]
    gas_used_kg: float
    impulse_Ns: float  # total thruster impulse (= fuel_Ns of the result JSON)
    contacts: int  # collision events so far (allowed gripper contacts excluded)
    table_violations: int = 0

    def robot_state(self) -> RobotState:
        """The truth as the state record the controller takes (estimator "truth")."""
        return RobotState(t=self.t, q=self.q, qd=self.qd, object_pose=self.object_pose,
                          object_vel=self.object_vel, grasped=all(self.grasped), source="truth")
