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


class ClearanceFloor:
    """Whether a clearance set can be skipped: only its minimum over the run is scored.

    Every member is fixed by points on the base, the links and the rod, and a gap between
    two members (0 on contact, the layer-free distance else, their minimum too) changes by
    at most twice the farthest any of those points moved. From the last pose where the set
    was computed, the points moved at most |ΔO| + max(R_b |Δθ0|, l1 |Δ(θ0+θ1)| +
    l2 |Δ(θ0+θ1+θ2)|, w |Δθ0| + l1' |Δ(θ0+θ1')| + l2' |Δ(θ0+θ1'+θ2')|) on the robot (R_b:
    the base's farthest corner from O) and |Δc| + R_o |Δθ| on the rod; while the last value
    less twice that stays above the minimum so far, this tick cannot lower the minimum."""

    def __init__(self, geom: RobotGeometry):
        p = geom.params
        self.l1, self.l2, self.l1p, self.l2p, self.w = p.l1, p.l2, p.l1p, p.l2p, p.w
        self.r_base = float(np.hypot(*geom.base_body.T).max())
        self.r_object = float(np.hypot(*geom.object_body.T).max())
        self._last: tuple[np.ndarray, np.ndarray, bool, float] | None = None

    def computed(self, q: np.ndarray, obj: np.ndarray, exclude_tips: bool, value: float) -> None:
        self._last = (np.array(q, float), np.array(obj, float), exclude_tips, value)

    def above(self, q: np.ndarray, obj: np.ndarray, exclude_tips: bool, floor: float) -> bool:
        """True: the clearance now is surely above `floor` (no new minimum)."""
        if self._last is None or self._last[2] != exclude_tips or not math.isfinite(floor):
            return False
        q0, o0, _, value = self._last
        d = [float(x) for x in np.abs(np.asarray(q, float) - q0)]
        a1, a12 = abs(q[4] + q[0] - q0[4] - q0[0]), abs(q[4] + q[0] + q[1] - q0[4] - q0[0] - q0[1])
        b1, b12 = abs(q[4] + q[2] - q0[4] - q0[2]), abs(q[4] + q[2] + q[3] - q0[4] - q0[2] - q0[3])
        robot = math.hypot(d[5], d[6]) + max(self.r_base * d[4], self.l1 * a1 + self.l2 * a12,
                                              self.w * d[4] + self.l1p * b1 + self.l2p * b12)
        rod = math.hypot(obj[0] - o0[0], obj[1] - o0[1]) + self.r_object * abs(obj[2] - o0[2])
        return value - 2.0 * max(robot, rod) - 1e-9 > floor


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
        self._floor = ClearanceFloor(self.geom)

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
        if clearances is not None:
            self.min_clearance = min(self.min_clearance, clearances.min)
        elif not self._floor.above(truth.q, truth.object_pose, approaching, self.min_clearance):
            c = self.geom.clearances(truth.q, truth.object_pose, 0.0, exclude_tips=approaching)
            self._floor.computed(truth.q, truth.object_pose, approaching, c.min)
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
