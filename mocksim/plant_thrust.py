"""The valves' thrust as the mock plant's MuJoCo inputs, exact in time.

Between valve edges the actuator inputs are constant, so whole runs of physics steps go
to one `mj_step(m, d, k)` call; a step that contains an edge gets the valves' exact open
fractions (impulse = force × effective on-time). The summed body-frame force acts through
the two site actuators at O (mjcf.ACT_THRUST), its moment about O on θ0's dof.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from testbed.config import TestbedConfig

from . import mjcf
from .thrusters import ThrusterBank


class ThrustInput:
    """`apply(t, dt, k)` sets the inputs of the next run of steps and shortens it to the next
    valve edge; `account(thrust_sum, k, dt)` adds its impulse and uses its gas."""

    def __init__(self, cfg: TestbedConfig, bank: ThrusterBank, data: mujoco.MjData):
        self.bank, self.data = bank, data
        # Valve forces -> body-frame wrench about O: (fx, fy, p × d) per unit thrust.
        self._wrench = np.array([[v.direction[0], v.direction[1],
                                  v.position[0] * v.direction[1] - v.position[1] * v.direction[0]]
                                 for v in cfg.thrusters.valve]).T
        self.reset()

    def reset(self) -> None:
        self.thrusting = False  # mj_resetData zeroed ctrl and qfrc_applied
        self.impulse = 0.0  # N s so far

    def apply(self, t: float, dt: float, k: int) -> tuple[int, float]:
        """The thrust over the next (at most) k steps from t: the steps it holds for, and the
        summed valve force (N)."""
        bank, d = self.bank, self.data
        if bank.idle:
            if self.thrusting:  # all valves shut: zero wrench, once
                d.ctrl[mjcf.ACT_THRUST] = 0.0
                d.qfrc_applied[mjcf.DOF_BASE_TH] = 0.0
                self.thrusting = False
            return k, 0.0
        tb = bank.next_change(t)
        if tb < t + dt - 1e-12:
            k = 1  # an edge inside this step: its exact open fractions
            frac = bank.fractions(t, t + dt)
        else:
            if tb - t < k * dt:
                k = max(1, math.floor((tb - t) / dt + 1e-9))
            frac = bank.states(t + 0.5 * dt)
        thrust = bank.force * (bank.gas.ratio * frac)
        w = self._wrench @ thrust
        d.ctrl[mjcf.ACT_THRUST] = w[:2]
        d.qfrc_applied[mjcf.DOF_BASE_TH] = w[2]
        self.thrusting = True
        return k, float(thrust.sum())

    def account(self, thrust_sum: float, k: int, dt: float) -> None:
        impulse = thrust_sum * k * dt
        self.impulse += impulse
        self.bank.gas.consume(impulse)
