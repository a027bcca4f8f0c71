"""Runtime checks of the paper's requirements (a)-(c) before harm.

(a) collision-free before the grasp: the clearances of (i) robot-object,
    (ii) arm-arm and (iii) second link/joint-base stay above the boundary
    layer (or, where a step starts closer than the layer — a retreat out of
    Cases 2-4 — never fall more than a small tolerance below where it began);
    during the final approach the end-effector tips are excepted;
(b) final approach: ‖Δp_i‖ strictly decreasing (within the state's noise
    floor), relative speed bounded, and at most the contact-speed limit once
    within the gripping range; ‖Δn‖ held within ε_n;
(c) the check uses the state estimate only (on-board data).

A violation returns a typed reason; the supervisor aborts on it. The same
findings reach the safety stage, which trips on them on its own: the last
clearances (`last_clearance`, kept up to date by `watch` after an abort before
the grasp, so a stopping base stays watched) and `approach_monotone`.
"""

from __future__ import annotations

import math

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.phases import Phase, Reason
from testbed.messages import RobotState
from testbed.model import DualArmModel, RobotParams, wrap
from testbed.model.geometry import RobotGeometry


class RequirementsMonitor:
    """`check` each supervisor tick before the grasp. A step's clearance floor is the layer,
    or, for a step that starts closer (a retreat out of Cases 2-4), where it starts; either
    less `start_slack` (the estimate's noise and the tracking of a straight line)."""

    def __init__(self, cfg: TestbedConfig, geom: RobotGeometry, noise_floor: float = 2e-4,
                 start_slack: float = 0.003):
        self.cfg = cfg
        self.geom = geom
        self.model = DualArmModel(RobotParams.from_config(cfg))
        self.layer = cfg.control.boundary_layer
        self.noise_floor = noise_floor
        self.start_slack = start_slack
        self.eps_n = math.radians(cfg.control.heading_tolerance_deg)
        self.v_contact = cfg.limits.approach_speed
        self._step = ""
        self._floor = 0.0
        self._best: np.ndarray | None = None
        self._start: np.ndarray | None = None
        self.min_clearance = math.inf
        self.last_clearance: tuple[float, object] | None = None  # (t, Clearances) of the last check
        # Requirement (b) as last checked: None outside the approach's monotone window, True
        # while it holds, False once it failed (a growing ‖Δp‖ or ‖Δn‖ beyond 2 ε_n).
        self.approach_monotone: bool | None = None
        self._exclude_tips = False

    def step_floor(self, start_clearance: float) -> float:
        """The clearance floor (m) of a step that starts `start_clearance` (m) clear."""
        return max(min(self.layer, start_clearance) - self.start_slack, 0.001)

    @property
    def floor(self) -> float:
        """The clearance floor of the current step (m): the layer, or less where a step
        started closer (see `check`)."""
        return self._floor if self._floor > 0 else self.layer

    def begin_approach(self, t: float, state: RobotState) -> None:
        """Start of P2. The monotone window [t', t1] of (b) opens once the
        closing is under way (‖Δp‖ 1 mm below its start): before that the base
        is still picking up the speed of a drifting object."""
        self._start = self.grip_errors(state)
        self._best = None
        self.approach_monotone = None

    def grip_errors(self, state: RobotState) -> np.ndarray:
        """‖Δp_i‖: each end-effector to its gripping point (arm 1 takes the one
        with the smaller coordinate along e_x)."""
        ee = self.model.end_effectors(state.q)
        g = self.geom.grip_points(state.object_pose)
        ex = np.array([math.cos(state.q[4]), math.sin(state.q[4])])
        if (g[1] - g[0]) @ ex < 0:
            g = g[::-1]
        return np.linalg.norm(ee - g, axis=1)

    def heading_error(self, state: RobotState) -> float:
        """‖Δn‖: the base heading n_R against the rod's approach direction (rad)."""
        n_o = self.geom.approach_direction(state.object_pose)
        return abs(wrap(state.q[4] + math.pi / 2 - math.atan2(n_o[1], n_o[0])))

    def relative_speeds(self, state: RobotState) -> np.ndarray:
        out = np.zeros(2)
        ov = np.asarray(state.object_vel, float)
        g = self.geom.grip_points(state.object_pose)
        for arm in (0, 1):
            v_ee = self.model.end_effector_jacobian(state.q, arm) @ state.qd
            r = g[arm] - state.object_pose[:2]
            v_g = ov[:2] + ov[2] * np.array([-r[1], r[0]])
            out[arm] = np.linalg.norm(v_ee - v_g)
        return out

    def check(self, t: float, phase: Phase, step: str, state: RobotState) -> tuple[Reason, str] | None:
        """None, or (Reason, detail) for the first violated requirement."""
        if phase not in (Phase.P1_ALIGNMENT, Phase.P2_ACQUISITION):
            return None
        approach = step == "approach"
        self._exclude_tips = approach
        c = self.watch(t, state)
        if step != self._step:
            self._step = step
            self._floor = self.step_floor(c.min)
        if c.min < self._floor:
            return Reason.CLEARANCE, (f"{step}: clearance {c.min * 1e3:.1f} mm below "
                                 f"{self._floor * 1e3:.1f} mm ({c.closest})")
        if approach and self._start is not None:
            err = self.grip_errors(state)
            if self._best is None:
                if np.all(err < self._start - 0.001):
                    self._best = err
                    self.approach_monotone = True
                return None
            if np.any(err > self._best + self.noise_floor):
                i = int(np.argmax(err - self._best))
                self.approach_monotone = False
                return Reason.NON_MONOTONE, (f"end-effector {i + 1}: ‖Δp‖ grew from {self._best[i] * 1e3:.2f} "
                                        f"to {err[i] * 1e3:.2f} mm")
            self._best = np.minimum(self._best, err)
            v = self.relative_speeds(state)
            near = err < 0.01
            if np.any(v[near] > self.v_contact):
                return Reason.SPEED_BOUND, f"relative speed {v.max() * 1e3:.1f} mm/s within the gripping range"
            dn = self.heading_error(state)
            if dn > 2 * self.eps_n:
                self.approach_monotone = False
                return Reason.NON_MONOTONE, f"heading error ‖Δn‖ = {math.degrees(dn):.2f}° during the approach"
        return None

    def watch(self, t: float, state: RobotState):
        """The clearances of requirement (a) now (tips excepted as in the last step checked),
        kept as `last_clearance`: also after an abort before the grasp, for the safety stage."""
        c = self.geom.clearances(state.q, state.object_pose, 0.0, exclude_tips=self._exclude_tips)
        self.last_clearance = (t, c)
        self.min_clearance = min(self.min_clearance, c.min)
        return c
