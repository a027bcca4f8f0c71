"""Sensor fusion for the mission loop: the EKF behind one small interface.

`SensorFusion` owns the `MissionEKF` (a plain core, stepped with explicit
times) and is fed per tick with what the devices delivered: the drives'
joint sample, the gyro samples, the vision results that have become
available (each carrying its capture time, so the EKF fuses it in the past),
and the commands actually sent (valve on-times, joint torques). The vision
pipeline runs where the frames are (a thread on hardware, between ticks on
the mock, another machine over zenoh), so the same object serves all of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from testbed.config import TestbedConfig
from testbed.estimation.ekf import EkfHealth, MissionEKF
from testbed.estimation.vision import VisionResult
from testbed.messages import GyroMeasurement, JointMeasurement, RobotState, ValveCommand
from testbed.model import DualArmModel, RobotParams
from testbed.model.distances import point_segment_distance
from testbed.model.frames import body_to_table


@dataclass
class FusionCounters:
    frames: int = 0
    observations: int = 0
    frames_without_observation: dict[str, int] = field(default_factory=dict)
    t_last_vision: float | None = None  # capture time of the last frame that gave an observation


class SensorFusion:
    def __init__(self, cfg: TestbedConfig, params: RobotParams | None = None):
        self.cfg = cfg
        self.ekf = MissionEKF(cfg, params)
        self.model = DualArmModel(self.ekf.params)
        self.counters = FusionCounters()
        self._t_joints = -1.0
        # An arm over or beside a rod marker pulls its corners by 0.3-1 mm (the gripping
        # points are 4 cm from the rod's markers) while an arm is within a marker's
        # half-diagonal + the link's half-width + 3 cm (perspective of the arms 4 cm above the
        # markers, blur, the quiet zone) of one of its markers. The EKF is told (contact
        # process noise, the arm-edge floor on the rod's views) and keeps fusing the rod: a
        # rod carried blind through the whole final approach drifted further than that.
        ms = cfg.markers_on("object")
        self._rod_markers = np.array([m.position for m in ms], float).reshape(-1, 2)
        self._near_arms = (max((m.size for m in ms), default=0.0) * math.sqrt(0.5)
                           + cfg.base.link_radius + 0.03)
        self._gripper = float(cfg.grippers.length)

    @property
    def ready(self) -> bool:
        """Initialized from a consistent vision fix and not diverged."""
        return self.ekf.initialized and not self.ekf.diverged

    def on_joints(self, m: JointMeasurement) -> None:
        if m.t != self._t_joints:  # the drives sample once per SYNC
            self._t_joints = m.t
            self.ekf.update_joints(m)

    def on_gyro(self, samples: list[GyroMeasurement]) -> None:
        for g in samples:
            self.ekf.update_gyro(g)

    def arms_over_rod(self) -> bool:
        """An arm (links, grippers) near one of the rod's markers, on the current estimate.

        Asked once per camera frame: the model's joint points give the links, each gripper
        runs on from its link 2's tip; the markers' distances to all of them in one call."""
        if not self.ekf.initialized or not len(self._rod_markers):
            return False
        st = self.ekf.state()
        P = self.model.joint_points(st.q)  # O, elbow 1, tip 1, O', elbow 1', tip 2
        tip, d = P[[2, 5]], P[[2, 5]] - P[[1, 4]]
        grip = tip + d * (self._gripper / np.hypot(d[:, 0], d[:, 1]))[:, None]
        a = P[[0, 1, 3, 4, 2, 5]]  # links 1, 2, 1', 2', then the grippers
        b = np.concatenate((P[[1, 2, 4, 5]], grip))
        pts = body_to_table(st.object_pose, self._rod_markers)
        return bool(point_segment_distance(pts[:, None], a, b).min() < self._near_arms)

    def on_result(self, res: VisionResult) -> None:
        """Fuse a frame's vision result at the frame's capture time."""
        c = self.counters
        self.ekf.set_object_contact(self.arms_over_rod())
        c.frames += 1
        if not res.observations:
            key = res.reason or "none"
            c.frames_without_observation[key] = c.frames_without_observation.get(key, 0) + 1
            return
        c.observations += len(res.observations)
        c.t_last_vision = res.t
        self.ekf.update_vision(list(res.observations))  # one frame: one stacked correction

    def on_valves(self, cmd: ValveCommand) -> None:
        self.ekf.apply_valve_command(cmd)

    def on_joint_torques(self, t: float, tau: np.ndarray) -> None:
        self.ekf.set_joint_torques(t, tau)

    def on_grasp(self, t: float, grasped: bool) -> None:
        self.ekf.set_grasped(t, grasped)

    def predict(self, t: float) -> None:
        self.ekf.predict(t)

    def state(self, t: float) -> RobotState:
        return self.ekf.state(t)

    def health(self) -> EkfHealth:
        return self.ekf.health()


class FusedState:
    """The loop's state source on sensors: the EKF fed with what `io` delivered this tick.

    `io` gives `measurements(t)` (the CAN poll: joints, gyro samples) and
    `vision_results(t)` (the results available by t, each with its capture time).
    """

    def __init__(self, fusion: SensorFusion, io):
        self.fusion = fusion
        self.io = io

    def sense(self, t: float) -> RobotState:
        f = self.fusion
        m = self.io.measurements(t)
        f.on_joints(m.joints)
        f.on_gyro(m.gyro)
        for res in self.io.vision_results(t):
            f.on_result(res)
        f.predict(t)
        return f.state(t)

    @property
    def ready(self) -> bool:
        return self.fusion.ready

    @property
    def trusted(self) -> bool:
        return self.fusion.ready

    def t_vision(self) -> float | None:
        return self.fusion.counters.t_last_vision

    def on_valves(self, cmd: ValveCommand) -> None:
        self.fusion.on_valves(cmd)

    def on_joint_torques(self, t: float, tau: np.ndarray) -> None:
        self.fusion.on_joint_torques(t, tau)

    def on_grasp(self, t: float, grasped: bool) -> None:
        self.fusion.on_grasp(t, grasped)
