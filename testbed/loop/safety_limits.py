"""What the safety stage limits while armed, without tripping (docs/architecture.md §7):
joint torques clamped to the drives' `max_torque`; from `safety.soft_limit` × the speed
(rate) limit on, the accelerating component of the wrench and every valve that accelerates
removed (the trip is at the limit itself)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from testbed.config import TestbedConfig
from testbed.loop.safety_envelope import BaseEnvelope
from testbed.loop.safety_records import ProposedActuation, SafetyInputs
from testbed.messages import BaseWrench, JointCommand, ValveCommand


class ArmedLimits:
    """`apply(inputs, proposed)`: the proposal with what exceeds a limit removed, and the
    names of what was (joint_torque, base_speed, base_rate, valves)."""

    def __init__(self, cfg: TestbedConfig, envelope: BaseEnvelope):
        self.env = envelope
        self.soft = cfg.safety.soft_limit
        self.speed_limit = cfg.limits.base_speed
        self.rate_limit = math.radians(cfg.limits.base_rate_deg)
        self.max_torque = np.array([d.max_torque for d in cfg.drives], float)
        self._neg_max_torque = -self.max_torque

    def over_soft(self, speed: float, w: float) -> tuple[bool, bool]:
        return (speed > 0.0 and speed >= self.soft * self.speed_limit,
                w != 0.0 and abs(w) >= self.soft * self.rate_limit)

    def valves(self, inp: SafetyInputs, cmd: ValveCommand) -> tuple[ValveCommand, bool]:
        """Near the speed (rate) limit, remove every valve that accelerates."""
        m = self.env.motion(inp)
        if m is None:
            return cmd, False
        speed, w = m
        over_v, over_w = self.over_soft(speed, w)
        if not (over_v or over_w):
            return cmd, False
        on = np.asarray(cmd.on_times, float).copy()
        v_body = self.env.body_velocity(inp.state) if over_v else None
        mask = self.env.accelerating_valves(v_body, w if over_w else None) & (on > 0)
        if not np.any(mask):
            return cmd, False
        on[mask] = 0.0
        return ValveCommand(cmd.t, on, cmd.period), True

    def apply(self, inp: SafetyInputs, p: ProposedActuation
              ) -> tuple[JointCommand | None, BaseWrench | None, ValveCommand | None, list[str]]:
        limited: list[str] = []
        joints = p.joints
        if joints is not None:
            tau = np.asarray(joints.torque, float)
            # minimum/maximum: np.clip's values (NaN kept) without its dispatch per tick
            clipped = np.minimum(np.maximum(tau, self._neg_max_torque), self.max_torque)
            if (clipped != tau).any():
                limited.append("joint_torque")
                joints = replace(joints, torque=clipped)
        wrench, valves = p.wrench, p.valves
        m = self.env.motion(inp)
        if wrench is not None and m is not None:
            speed, w = m
            over_v, over_w = self.over_soft(speed, w)
            f, tau = np.asarray(wrench.force, float), float(wrench.torque)
            if over_v:
                u = self.env.body_velocity(inp.state) / speed
                along = float(f @ u)
                if along > 0.0:  # remove the accelerating component only
                    f = f - along * u
                    limited.append("base_speed")
            if over_w and tau * w > 0.0:
                tau = 0.0
                limited.append("base_rate")
            wrench = BaseWrench(wrench.t, f, tau)
        if valves is not None:
            valves, lim_v = self.valves(inp, valves)
            if lim_v:
                limited.append("valves")
        return joints, wrench, valves, limited
