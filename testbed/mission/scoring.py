"""Mission scoring from the mock's ground truth (result JSON of docs/architecture.md §6).

Only the composition layer and tests use this: the controller never sees
truth. `MissionScore` accumulates per supervisor tick and at the grasp and
release instants, then renders the result dictionary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from testbed.config import TestbedConfig
from testbed.messages import Event
from testbed.model import DualArmModel, RobotParams, wrap
from testbed.model.geometry import RobotGeometry


@dataclass
class PhaseSpan:
    name: str
    t_start: float
    t_end: float | None = None


@dataclass
class MissionScore:
    cfg: TestbedConfig
    geom: RobotGeometry
    model: DualArmModel = None  # type: ignore[assignment]
    phases: list[PhaseSpan] = field(default_factory=list)
    min_clearance: float = math.inf
    grasp: dict | None = None
    placement: dict | None = None
    approach_errors: list[np.ndarray] = field(default_factory=list)
    est_sq: dict = field(default_factory=lambda: {"base_pos": [], "base_att": [], "grip": []})

    def __post_init__(self) -> None:
        if self.model is None:
            self.model = DualArmModel(RobotParams.from_config(self.cfg))

    def on_events(self, events: list[Event]) -> None:
        for e in events:
            if e.kind == "phase":
                to = e.detail.get("to")
                if self.phases and self.phases[-1].name == to:
                    continue
                if self.phases and self.phases[-1].t_end is None:
                    self.phases[-1].t_end = e.t
                self.phases.append(PhaseSpan(to, e.t))

    def grip_errors(self, q: np.ndarray, obj_pose: np.ndarray) -> np.ndarray:
        ee = self.model.end_effectors(q)
        g = self.geom.grip_points(obj_pose)
        ex = np.array([math.cos(q[4]), math.sin(q[4])])
        if (g[1] - g[0]) @ ex < 0:
            g = g[::-1]
        return ee - g

    def tick(self, truth, approaching: bool, clearances=None) -> None:
        """Per supervisor tick before the grasp: clearance (tips excepted in the
        final approach) and the approach errors. `clearances`: the same figures
        already computed on this very truth state (truth mode), to reuse."""
        c = clearances or self.geom.clearances(truth.q, truth.object_pose, 0.0, exclude_tips=approaching)
        self.min_clearance = min(self.min_clearance, c.min)
        if approaching:
            self.approach_errors.append(np.linalg.norm(self.grip_errors(truth.q, truth.object_pose), axis=1))

    def on_grasp(self, truth) -> None:
        err = self.grip_errors(truth.q, truth.object_pose)
        n_o = self.geom.approach_direction(truth.object_pose)
        heading = abs(wrap(truth.q[4] + math.pi / 2 - math.atan2(n_o[1], n_o[0])))
        speeds = []
        g = self.geom.grip_points(truth.object_pose)
        ex = np.array([math.cos(truth.q[4]), math.sin(truth.q[4])])
        if (g[1] - g[0]) @ ex < 0:
            g = g[::-1]
        for arm in (0, 1):
            v_ee = self.model.end_effector_jacobian(truth.q, arm) @ truth.qd
            r = g[arm] - truth.object_pose[:2]
            v_g = truth.object_vel[:2] + truth.object_vel[2] * np.array([-r[1], r[0]])
            speeds.append(float(np.linalg.norm(v_ee - v_g)))
        e = np.array(self.approach_errors) if self.approach_errors else np.zeros((0, 2))
        # The window [t', t1] of requirement (b): from when the closing is under
        # way (both errors 1 mm below their start) to the grasp.
        if len(e):
            under_way = np.flatnonzero(np.all(e < e[0] - 0.001, axis=1))
            e = e[under_way[0]:] if len(under_way) else e[:0]
        rises = np.diff(e, axis=0) if len(e) > 1 else np.zeros((0, 2))
        max_rise = float(rises.max()) if rises.size else 0.0
        self.grasp = {
            "t": float(truth.t),
            "position_error_m": [float(v) for v in np.linalg.norm(err, axis=1)],
            "heading_error_rad": float(heading),
            "contact_speed_mps": speeds,
            # Strict decrease up to 10 µm: the thrusters' PWM ripple, far below any tolerance.
            "monotone": bool(max_rise <= 1e-5),
            "max_error_increase_m": max(max_rise, 0.0),
        }

    def on_release(self, truth, target: np.ndarray) -> None:
        pos = float(np.linalg.norm(truth.object_pose[:2] - target[:2]))
        ang = abs(wrap(truth.object_pose[2] - target[2]))
        self.placement = {"t": float(truth.t), "position_error_m": pos, "orientation_error_rad": float(ang)}

    def on_estimate(self, est_q: np.ndarray, est_obj: np.ndarray, truth, approaching: bool) -> None:
        self.est_sq["base_pos"].append(float(np.sum((est_q[5:7] - truth.q[5:7]) ** 2)))
        self.est_sq["base_att"].append(float(wrap(est_q[4] - truth.q[4]) ** 2))
        if approaching:
            g_est = self.geom.grip_points(est_obj)
            g_true = self.geom.grip_points(truth.object_pose)
            self.est_sq["grip"].append(float(np.mean(np.sum((g_est - g_true) ** 2, axis=1))))

    def estimation_error(self) -> dict:
        def rms(v: list[float]) -> float | None:
            return float(math.sqrt(np.mean(v))) if v else None

        return {"base_position_rms_m": rms(self.est_sq["base_pos"]),
                "base_attitude_rms_rad": rms(self.est_sq["base_att"]),
                "grip_points_rms_m": rms(self.est_sq["grip"])}

    def close(self, t_end: float) -> None:
        if self.phases and self.phases[-1].t_end is None:
            self.phases[-1].t_end = t_end
