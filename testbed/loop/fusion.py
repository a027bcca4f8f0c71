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
from testbed.model.dynamics import TH0, X0, Y0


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

        Asked once per camera frame: the links' and grippers' segments from the joint angles
        in scalar math (DualArmModel.joint_points' expressions), the markers' distances to
        all of them in one broadcast (a few numpy calls, not a pass through the geometry's
        general routines)."""
        if not self.ekf.initialized or not len(self._rod_markers):
            return False
        st = self.ekf.state()
        q, (ox, oy, oth) = st.q.tolist(), st.object_pose.tolist()
        p = self.model.params
        X, Y, t0 = q[X0], q[Y0], q[TH0]
        a1, b1 = t0 + q[0], t0 + q[2]
        a12, b12 = a1 + q[1], b1 + q[3]
        c1, s1, c12, s12 = math.cos(a1), math.sin(a1), math.cos(a12), math.sin(a12)
        d1, e1, d12, e12 = math.cos(b1), math.sin(b1), math.cos(b12), math.sin(b12)
        e1x, e1y = X + p.l1 * c1, Y + p.l1 * s1
        t1x, t1y = e1x + p.l2 * c12, e1y + p.l2 * s12
        ox2, oy2 = X + p.w * math.cos(t0), Y + p.w * math.sin(t0)
        e2x, e2y = ox2 + p.l1p * d1, oy2 + p.l1p * e1
        t2x, t2y = e2x + p.l2p * d12, e2y + p.l2p * e12
        g = self._gripper
        # links 1, 2, 1', 2', then the grippers on from the tips along links 2 and 2'.
        a = np.array(((X, Y), (e1x, e1y), (ox2, oy2), (e2x, e2y), (t1x, t1y), (t2x, t2y)))
        b = np.array(((e1x, e1y), (t1x, t1y), (e2x, e2y), (t2x, t2y),
                      (t1x + g * c12, t1y + g * s12), (t2x + g * d12, t2y + g * e12)))
        c, s = math.cos(oth), math.sin(oth)
        pts = self._rod_markers @ np.array(((c, s), (-s, c))) + (ox, oy)
        d = b - a
        r = pts[:, None, :] - a  # (markers, segments, 2)
        u = np.clip((r * d).sum(axis=2) / (d * d).sum(axis=1), 0.0, 1.0)
        gap = r - u[..., None] * d
        return bool((gap * gap).sum(axis=2).min() < self._near_arms ** 2)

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
