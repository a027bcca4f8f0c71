"""Pulse modulation: per-period mean thrusts to valve on-times, sigma-delta.

A solenoid valve is on or off. Each PWM period (cfg.thrusters.pwm_period) the
valve board opens valve i at the period start for a commanded on-time c_i, a
multiple of the timer resolution, either 0 or at least min_on_time (shorter
pulses are not repeatable). The thrust the allocator asks for is a mean over
the period, so the impulse wanted from valve i is J_i = t_i T.

Sigma-delta: what a period cannot deliver (the sub-quantum rounding, or a
whole pulse below the minimum on-time) is carried in an accumulator to the
next period, so a small mean thrust becomes an occasional minimum pulse with
the right average impulse instead of nothing. The accumulator is bounded:
after a normal pulse it holds at most half a quantum (F res / 2) either way;
after a skipped pulse less than one minimum pulse's impulse.

At saturation (the wanted on-time exceeds the period) the valve fires for the
whole period and NOTHING is carried: the allocator already bounds each thrust
by F_i, so an excess means a force shortfall (a weak valve, falling supply
pressure) or a large carried remainder, and delivering it in later periods
would release stale impulse after the controller has stopped asking for it,
the windup an integrator shows under actuator saturation. The base loop sees
the shortfall in the state and corrects it, which is the right place.

Valve delays: a pulse commanded [t0, t0 + c] is physically open over
[t0 + open_delay, t0 + c + close_delay], so its effective on-time is
c - open_delay + close_delay and the commanded time is corrected by
open_delay - close_delay. A pulse that fills its period and is followed by
another keeps the valve open across the boundary (the board never closes
it), so the continuing pulse has no delay offset: its effective time is c.
"""

from __future__ import annotations

import numpy as np

from testbed.config import TestbedConfig
from testbed.messages import ValveCommand


class SigmaDeltaModulator:
    """Turns mean thrusts (N, valve order of cfg.thrusters.valve) into ValveCommands."""

    def __init__(self, cfg: TestbedConfig):
        th = cfg.thrusters
        self.period = th.pwm_period
        self.resolution = th.resolution
        self.min_on_time = th.min_on_time
        self.open_delay = th.open_delay
        self.close_delay = th.close_delay
        self.names: tuple[str, ...] = tuple(v.name for v in th.valve)
        self._nominal = np.array([v.force for v in th.valve], dtype=float)
        # Timer ticks per period: on-times are whole ticks, computed in integers
        # so they are exact multiples of the resolution.
        self._ticks = int(round(self.period / self.resolution))
        self._min_ticks = int(np.ceil(self.min_on_time / self.resolution - 1e-9))
        self._offset = self.open_delay - self.close_delay  # commanded - effective, fresh pulse
        self.reset()

    def reset(self) -> None:
        """Forget carried impulse and open-valve continuity (after a safety trip, a restart)."""
        n = len(self._nominal)
        self._acc = np.zeros(n)  # N s not yet delivered (negative: delivered in advance)
        self._open_at_end = np.zeros(n, dtype=bool)  # last pulse filled its period
        self._next_t: float | None = None  # start of the period that would continue the last

    @property
    def remainder(self) -> np.ndarray:
        """Carried impulse per valve in N s."""
        return self._acc.copy()

    def remainder_bound(
        self, force_scale: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) bounds in N s the remainder always stays within."""
        F = self._forces(force_scale)
        lo = -F * self.resolution / 2.0
        # A skipped pulse: commanded time below the minimum, fresh or continuing.
        hi = F * (self._min_ticks * self.resolution - min(self._offset, 0.0) - self.resolution / 2)
        return lo, np.maximum(hi, F * self.resolution / 2.0)

    def _forces(self, force_scale: np.ndarray | None) -> np.ndarray:
        n = len(self._nominal)
        if force_scale is None:
            return self._nominal
        s = np.asarray(force_scale, dtype=float)
        if s.shape != (n,) or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"force_scale must be {n} finite numbers >= 0, got {force_scale!r}")
        return self._nominal * s

    def update(self, t_start: float, thrusts: np.ndarray,
               force_scale: np.ndarray | None = None) -> ValveCommand:
        """On-times for the period starting at `t_start` from the mean `thrusts` (N).

        `force_scale` (per valve, actual / nominal force, e.g. supply pressure
        over nominal) sets the force each valve really gives, so the on-time
        delivers the wanted impulse. Thrusts are clipped to [0, F_i].
        """
        n = len(self._nominal)
        t = np.asarray(thrusts, dtype=float)
        if t.shape != (n,) or not np.all(np.isfinite(t)):
            raise ValueError(f"thrusts must be {n} finite numbers in N (one per valve), "
                             f"got {thrusts!r}")
        if not np.isfinite(t_start):
            raise ValueError(f"t_start must be a finite time in s, got {t_start!r}")
        F = self._forces(force_scale)
        T, res = self.period, self.resolution
        # Continuity only if this period directly follows the last one.
        contiguous = self._next_t is not None and abs(t_start - self._next_t) < 0.5 * res
        cont = self._open_at_end & contiguous
        offset = np.where(cont, 0.0, self._offset)

        impulse = self._acc + np.clip(t, 0.0, F) * T
        live = F > 1e-6 * self._nominal  # a valve at a millionth of its force is dead
        eff = np.divide(impulse, F, out=np.zeros(n), where=live)
        eff = np.clip(eff, -T, 2.0 * T)  # beyond these it is 0 or saturated anyway; ints stay finite
        ticks = np.floor((eff + offset) / res + 0.5).astype(np.int64)  # round half up
        full = live & (ticks >= self._ticks)
        fire = live & (ticks >= self._min_ticks) & ~full
        ticks = np.where(full, self._ticks, np.where(fire, ticks, 0))
        on = ticks * res
        delivered = np.where(ticks > 0, F * (on - offset), 0.0)
        acc = impulse - delivered
        acc[full | ~live] = 0.0  # saturation carries nothing (module docstring)
        lo, hi = self.remainder_bound(force_scale)
        self._acc = np.clip(acc, lo, hi)  # only bites if the force scale just changed
        self._open_at_end = full
        self._next_t = t_start + T
        return ValveCommand(t=t_start, on_times=on, period=T)
