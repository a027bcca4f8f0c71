"""The braking burn of a stop: when one starts, what it brakes, its wrench, its time bound and
the valves it may open (docs/architecture.md §7).

The base is at rest with its centroid speed ≤ `safety.stop_speed` and its rate ≤
`safety.stop_rate_deg`. A burn starts only above them, on a trusted estimate, and brakes
each motion to `safety.brake_floor` × its threshold (a burn that stopped at the threshold
would leave the base drifting just at it, in and out of rest), or to a reversal, or until
`safety.brake_time_factor` × the nominal stopping time of the motion (from the latest step
that needs longer). A base that moves again during a stop (pushed) gets another burn; all
the burns of one stop together last at most `safety.max_brake_time`. The wrench opposes
the estimated centroid velocity and base rate, bounded by the envelope's braking force and
torque and by what stops the motion within one valve period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from testbed.config import TestbedConfig
from testbed.loop.safety_envelope import BaseEnvelope
from testbed.loop.safety_records import SafetyInputs
from testbed.messages import BaseWrench, ValveCommand
from testbed.model import rot


@dataclass
class Burn:
    """A burn under way: which motions it brakes, each in the direction it had when its
    braking began (a motion reversed has crossed rest), and the burn's time bound."""

    t0: float
    t_end: float  # the burn's bound now (extended while the motion needs it, up to t_cap)
    t_cap: float  # what is left of the stop's burn budget, as an end time
    v_dir: np.ndarray | None  # centroid velocity being braked (table frame), None: not braked
    w_sign: float  # sign of the base rate being braked, 0: not braked
    peak: float = 0.0  # the longest nominal stopping time seen during the burn (s)

    @property
    def active(self) -> bool:
        return self.v_dir is not None or self.w_sign != 0.0


class BrakePlanner:
    """The burns of one stop at a time: `new_stop()` at a stop's start, `start(t, inputs)`
    when a burn may be tried, `wrench(t, inputs)` every step, `valves(inputs, cmd)` on the
    valve commands, `end(t)`."""

    def __init__(self, cfg: TestbedConfig, envelope: BaseEnvelope):
        s = cfg.safety
        self.env = envelope
        self.stop_speed, self.stop_rate = s.stop_speed, math.radians(s.stop_rate_deg)
        self.brake_speed, self.brake_rate = s.brake_floor * self.stop_speed, s.brake_floor * self.stop_rate
        self.brake_time_factor, self.max_brake_time = s.brake_time_factor, s.max_brake_time
        self.burn: Burn | None = None
        self.budget = self.max_brake_time  # what is left of the stop's burn budget (s)

    def new_stop(self) -> None:
        self.budget = self.max_brake_time

    def start(self, t: float, inp: SafetyInputs) -> None:
        """A burn, if the base moves above the rest thresholds and the stop's budget is left
        (the caller checks that the estimate is trusted and that the trips allow a burn)."""
        st = inp.state
        assert st is not None
        v = self.env.centroid_velocity(st)
        speed, w = float(np.hypot(*v)), float(st.qd[4])
        if self.budget <= 0.0:
            return
        if speed <= self.stop_speed and abs(w) <= self.stop_rate:
            return
        b = Burn(t, t, t + self.budget, None, 0.0)
        self.burn = b
        self._update(b, v, w)
        self._extend_bound(b, t, inp)

    def end(self, t: float) -> None:
        if self.burn is not None:
            self.budget = max(0.0, self.budget - (t - self.burn.t0))
            self.burn = None

    def _extend_bound(self, b: Burn, t: float, inp: SafetyInputs) -> None:
        """The burn's bound: `brake_time_factor` × the nominal stopping time of the motion at its
        fastest, from then: a base still pushed needs longer than its speed at the start said,
        while one the burn does not slow (a wrong estimate, a valve that does not deliver) gets
        no more than its start allowed. Never past the stop's burn budget (`max_brake_time` in
        all, per stop)."""
        st = inp.state
        env = self.env
        v = env.centroid_velocity(st)
        grasped = inp.grasped or st.grasped
        t_lin = float(np.hypot(*v)) / env.brake_accel(grasped)
        # M[θ0, θ0] is the inertia about O with the arms: at least that about
        # the centroid, so the time bound is conservative.
        t_rot = abs(float(st.qd[4])) * float(env.model.mass_matrix(np.asarray(st.q, float))[4, 4]) \
            / env.brake_torque
        nominal = max(t_lin, t_rot)
        if nominal > b.peak:
            b.peak = nominal
            b.t_end = min(b.t_cap, max(b.t_end, t + self.brake_time_factor * nominal))

    def _update(self, b: Burn, v: np.ndarray, w: float) -> None:
        """Which motions the burn brakes now. A motion above its stop threshold is braked, to
        `brake_floor` × the threshold or to its reversal; the thrust scatter of a burn on one
        motion can start the other (two valves of a pair 10 % apart turn the base), which is
        then braked in its turn."""
        speed = float(np.hypot(*v))
        if b.v_dir is not None and (speed <= self.brake_speed or float(v @ b.v_dir) <= 0.0):
            b.v_dir = None
        elif b.v_dir is None and speed > self.stop_speed:
            b.v_dir = v / speed
        if b.w_sign != 0.0 and (abs(w) <= self.brake_rate or w * b.w_sign <= 0.0):
            b.w_sign = 0.0
        elif b.w_sign == 0.0 and abs(w) > self.stop_rate:
            b.w_sign = math.copysign(1.0, w)

    def wrench(self, t: float, inp: SafetyInputs) -> BaseWrench | None:
        """The braking wrench now (body frame at the centroid), or None when the burn is over.

        Bounded by `brake_force` and `brake_torque`, and by what stops the motion within one
        valve period (m v / T, I0 |ω| / T): a mean force held for a whole period would
        otherwise push the base past rest in the burn's last period."""
        b = self.burn
        st = inp.state
        if b is None:
            return None
        if st is None or not inp.estimate_trusted:
            self.end(t)
            return None
        env = self.env
        v = env.centroid_velocity(st)
        w = float(st.qd[4])
        speed = float(np.hypot(*v))
        self._update(b, v, w)
        if b.active:
            self._extend_bound(b, t, inp)
        if not b.active or t >= b.t_end:
            self.end(t)
            return None
        f = np.zeros(2)
        if b.v_dir is not None:
            v_body = rot(float(st.q[4])).T @ v
            grasped = inp.grasped or st.grasped
            mag = min(env.brake_force, env.total_mass(grasped) * speed / env.pwm_period)
            f = -mag * v_body / speed
        # I0 (the base alone about its centroid) is the least inertia the rate can have.
        tau = -b.w_sign * min(env.brake_torque, env.params.I0 * abs(w) / env.pwm_period)
        return BaseWrench(t, f, tau)

    def valves(self, inp: SafetyInputs, cmd: ValveCommand) -> ValveCommand:
        """In the safe state: zero on-times, or during the burn only the valves that push
        against a motion still being braked and add to none of those motions (a valve adding
        to one would work against the burn), each ending by the burn's time bound. A motion
        the burn does not brake (at rest) is not guarded either."""
        env = self.env
        on = np.zeros(env.n_valves)
        m = env.motion(inp)
        b = self.burn
        if b is not None and m is not None:
            v_body = env.body_velocity(inp.state)
            lin, ang = b.v_dir is not None, b.w_sign != 0.0
            B = env.valve_wrench
            opposes = np.zeros(env.n_valves, bool)
            if lin:
                opposes |= (B[:2].T @ v_body) < -1e-12
            if ang:
                opposes |= B[2] * b.w_sign < -1e-12
            keep = opposes & ~env.accelerating_valves(v_body if lin else None, b.w_sign if ang else None)
            on = np.where(keep, np.asarray(cmd.on_times, float), 0.0)
            on = np.minimum(on, max(0.0, b.t_end - cmd.t))
            on[on < env.min_on_time] = 0.0
        return ValveCommand(cmd.t, on, cmd.period)
