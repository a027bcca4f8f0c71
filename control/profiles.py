"""Smooth reference profiles: bounded velocity and acceleration.

A `RestToRest` profile moves a scalar from 0 to `distance` along a trapezoidal
velocity with cosine-blended corners, so the acceleration is continuous and
bounded (no jerk spikes to excite the arms), and the velocity never changes
sign: a straight-line maneuver driven by it is strictly monotone, which the
final approach needs (requirement (b)).

`Approach` is the final-approach profile of P2: cruise, then a deceleration
that ends at a small, positive creep speed (≤ the contact-speed limit) exactly
at the end, so ‖Δp‖ decreases strictly until contact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Sample:
    s: float  # position along the profile
    v: float
    a: float


@dataclass(frozen=True)
class RestToRest:
    """0 → distance (≥ 0) at rest at both ends, |v| ≤ v_max, |a| ≤ a_max.

    The acceleration ramps as a half-cosine pulse: a(t) = a_p sin²(π t / T_a)
    style blending is replaced by the simpler a(t) = a_p (1 − cos(2π t/T_a))/2,
    whose mean over the ramp is a_p / 2; a_p = a_max.
    """

    distance: float
    v_max: float
    a_max: float

    @property
    def _ramp(self) -> tuple[float, float, float]:
        """(v_peak, ramp time, cruise time)."""
        d, vm, am = self.distance, self.v_max, self.a_max
        if d <= 0.0:
            return 0.0, 0.0, 0.0
        # A ramp to v takes T_a = 2 v / a_max (mean acceleration a_max / 2) and
        # covers v T_a / 2 = v² / a_max.
        v = min(vm, math.sqrt(d * am / 2.0))
        ta = 2.0 * v / am
        tc = (d - 2.0 * v * v / am) / v
        return v, ta, max(tc, 0.0)

    @property
    def duration(self) -> float:
        v, ta, tc = self._ramp
        return 2.0 * ta + tc

    def at(self, t: float) -> Sample:
        v, ta, tc = self._ramp
        if v == 0.0 or t <= 0.0:
            return Sample(0.0, 0.0, 0.0)
        am = self.a_max
        total = 2.0 * ta + tc
        if t >= total:
            return Sample(self.distance, 0.0, 0.0)
        w = 2.0 * math.pi / ta

        def ramp(tau: float) -> tuple[float, float, float]:
            # a = am/2 (1 - cos w tau); v = am/2 (tau - sin(w tau)/w);
            # s = am/2 (tau²/2 + (cos(w tau) - 1)/w²)
            a = 0.5 * am * (1.0 - math.cos(w * tau))
            vv = 0.5 * am * (tau - math.sin(w * tau) / w)
            s = 0.5 * am * (0.5 * tau * tau + (math.cos(w * tau) - 1.0) / (w * w))
            return s, vv, a

        if t < ta:
            s, vv, a = ramp(t)
            return Sample(s, vv, a)
        s_ramp = v * ta / 2.0
        if t < ta + tc:
            return Sample(s_ramp + v * (t - ta), v, 0.0)
        # Deceleration mirrors the acceleration ramp.
        s, vv, a = ramp(total - t)
        return Sample(self.distance - s, vv, -a)


@dataclass(frozen=True)
class Approach:
    """0 → distance: cruise, decelerate, then creep the last `creep` metres at v_end > 0.

    The velocity is ≥ v_end > 0 throughout, so the distance to go decreases
    strictly (requirement (b)); within the gripping range (the last `creep`)
    the speed is v_end, below the contact-speed limit. Past the end it holds.
    """

    distance: float
    v_cruise: float
    v_end: float
    a_max: float
    creep: float = 0.01

    @property
    def _phases(self) -> tuple[float, float, float, float, float]:
        """(v_peak, ramp time, cruise time, ramp distance, creep distance)."""
        ve, am = self.v_end, self.a_max
        creep = min(self.creep, self.distance)
        d = self.distance - creep
        vc = max(self.v_cruise, ve)
        d_ramp = (vc * vc - ve * ve) / (2.0 * am)
        if 2.0 * d_ramp > d:
            vc = math.sqrt(am * d + ve * ve)
            d_ramp = (vc * vc - ve * ve) / (2.0 * am)
        t_ramp = (vc - ve) / am
        t_cruise = (d - 2.0 * d_ramp) / vc if vc > 0 else 0.0
        return vc, t_ramp, max(t_cruise, 0.0), d_ramp, creep

    @property
    def duration(self) -> float:
        _, tr, tc, _, creep = self._phases
        return 2.0 * tr + tc + creep / self.v_end

    def at(self, t: float) -> Sample:
        vc, tr, tc, d_ramp, creep = self._phases
        ve, am = self.v_end, self.a_max
        if t <= 0.0:
            return Sample(0.0, ve, 0.0)
        if t < tr:
            return Sample(ve * t + 0.5 * am * t * t, ve + am * t, am)
        if t < tr + tc:
            return Sample(d_ramp + vc * (t - tr), vc, 0.0)
        t3 = t - tr - tc
        if t3 < tr:
            return Sample(d_ramp + vc * tc + vc * t3 - 0.5 * am * t3 * t3, vc - am * t3, -am)
        t4 = t3 - tr
        s_dec = 2.0 * d_ramp + vc * tc
        if t4 < creep / ve:
            return Sample(s_dec + ve * t4, ve, 0.0)
        return Sample(self.distance, 0.0, 0.0)
