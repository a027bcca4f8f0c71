"""Sensor fusion wiring (testbed.loop.fusion): which vision results reach the EKF."""

from __future__ import annotations

import numpy as np

from testbed.config import default_config
from testbed.estimation.vision import VisionResult
from testbed.loop.fusion import SensorFusion
from testbed.messages import PoseObservation, RobotState

CFG = default_config()


class _Ekf:
    """Records what is fused; its state is the one given."""

    initialized = True

    def __init__(self, fusion: SensorFusion, q: np.ndarray, obj: np.ndarray):
        self.params = fusion.ekf.params
        self._state = RobotState(0.0, q, np.zeros(7), obj, np.zeros(3), False, "test")
        self.fused: list = []
        self.contact: bool | None = None

    def state(self, t=None) -> RobotState:
        return self._state

    def set_object_contact(self, possible: bool) -> None:
        self.contact = possible

    def update_vision(self, obs) -> list[bool]:
        self.fused.append(list(obs))
        return [True] * len(obs)


def _frame() -> VisionResult:
    cov = np.eye(3) * 1e-8
    obs = [PoseObservation(0.0, "base", np.zeros(3), cov, 4), PoseObservation(0.0, "object", np.zeros(3), cov, 2)]
    return VisionResult(0, 0.0, "test", [], obs)


def _fusion_with_arm_tip_at(distance: float) -> tuple[SensorFusion, _Ekf]:
    f = SensorFusion(CFG)
    q = np.array([1.2, -0.8, 1.9, 0.8, 0.3, 0.1, -0.2])
    tip = f.model.end_effectors(q)[0]
    marker = np.asarray(CFG.markers_on("object")[0].position, float)
    # The rod placed so that its first marker is `distance` beyond arm 1's gripper tip.
    seg = f.model.link_segments(q)[1]
    u = (seg[1] - seg[0]) / np.linalg.norm(seg[1] - seg[0])
    centre = tip + u * (CFG.grippers.length + distance) - marker
    ekf = _Ekf(f, q, np.array([*centre, 0.0]))
    f.ekf = ekf
    return f, ekf


def test_the_rod_is_fused_in_contact_while_an_arm_is_over_its_marker():
    f, ekf = _fusion_with_arm_tip_at(0.01)
    assert f.arms_over_rod()
    f.on_result(_frame())
    # Still fused (a rod carried blind through the approach drifts), the EKF told of the
    # contact: its process noise and the arm-edge floor on the rod's views.
    assert [o.body for o in ekf.fused[-1]] == ["base", "object"]
    assert ekf.contact is True
    assert not f.counters.frames_without_observation


def test_the_rod_is_fused_when_the_arms_are_clear_of_its_markers():
    f, ekf = _fusion_with_arm_tip_at(0.30)
    assert not f.arms_over_rod()
    f.on_result(_frame())
    assert [o.body for o in ekf.fused[-1]] == ["base", "object"]
    assert ekf.contact is False
