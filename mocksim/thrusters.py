"""Cold-gas thrusters of the mock: valve timing, thrust and the gas supply.

A valve command is an electrical on-time within a PWM period: the coil is
energized from `t_start` for `on_time`. The valve follows its coil with
delays: it opens `open_delay` after a rising edge and closes `close_delay`
after a falling edge, so a pulse gives thrust for on_time + close_delay -
open_delay (none at all if that is ≤ 0), and back-to-back full periods keep
the valve open without a gap (no edge, no delay). A new command replaces the
rest of the old period from its start on.

Gas: the thrust scales with the supply pressure, F = F_nom · p/p0, and the mass
flow is F / (Isp g0). The tank is unregulated and isothermal, p/p0 = 1 -
m_used / TANK_GAS_MASS (a 2 L bottle at ~200 bar of nitrogen holds ~0.5 kg;
a whole mission uses tens of N s, i.e. a few percent of the pressure).

Everything here is exact in time: `next_change` gives the next valve edge so
the plant can step whole physics steps between edges, and `fractions` the
open fraction of each valve in a step that contains an edge, so the impulse
is force × effective on-time to rounding (tests/unit/test_mocksim.py).
"""

from __future__ import annotations

import math

import numpy as np

from testbed.config import TestbedConfig

from .imperfections import Imperfections

TANK_GAS_MASS = 0.5  # kg of nitrogen at full supply pressure (see module docstring)
EPS_T = 1e-12  # s; times closer than this are the same instant (float sums of 1 ms steps)
STUCK_OPEN, STUCK_CLOSED = "open", "closed"


class GasSupply:
    """The tank: pressure falls linearly with the gas mass used."""

    def __init__(self, p0: float, isp: float, tank_mass: float = TANK_GAS_MASS,
                 g0: float = 9.80665):
        self.p0, self.isp, self.g0 = p0, isp, g0
        self.tank_mass = tank_mass
        self.used = 0.0  # kg

    @property
    def ratio(self) -> float:
        """p / p0 (thrust multiplier)."""
        return max(0.0, 1.0 - self.used / self.tank_mass)

    @property
    def pressure(self) -> float:
        return self.p0 * self.ratio

    def consume(self, impulse: float) -> None:
        """Account for `impulse` N s of thrust (mass = impulse / (Isp g0))."""
        self.used += impulse / (self.isp * self.g0)


class ThrusterBank:
    """The valves: commanded coil signal, actual open intervals, stuck faults."""

    def __init__(self, cfg: TestbedConfig, imp: Imperfections, tank_mass: float = TANK_GAS_MASS):
        t = cfg.thrusters
        self.n = len(t.valve)
        self.force = np.array([v.force * imp.thrust_of(i) for i, v in enumerate(t.valve)])
        self.open_delay = [t.open_delay * imp.open_delay_of(i) for i in range(self.n)]
        self.close_delay = [t.close_delay * imp.close_delay_of(i) for i in range(self.n)]
        self.gas = GasSupply(t.supply_pressure, t.isp, tank_mass)
        self.reset()

    def reset(self) -> None:
        self._coil: list[list[list[float]]] = [[] for _ in range(self.n)]  # [on, off) per valve
        self._open: list[list[tuple[float, float]]] = [[] for _ in range(self.n)]
        self._stuck: list[str | None] = [None] * self.n
        self.gas.used = 0.0

    # -- commands -------------------------------------------------------------
    def command(self, t_start: float, on_times: np.ndarray, now: float) -> None:
        """Coil i on over [t_start, t_start + on_times[i]); replaces the old signal from t_start.

        The past cannot change: a `t_start` before `now` acts from `now`.
        """
        cut = max(t_start, now)
        for i, on in enumerate(on_times):
            coil = self._coil[i]
            kept = []
            for a, b in coil:
                if a >= cut or b + self.close_delay[i] < now - EPS_T:
                    continue  # replaced, or long over (its valve has shut)
                kept.append([a, min(b, cut)])
            end = t_start + float(on)
            if end > cut + EPS_T:
                if kept and abs(kept[-1][1] - cut) <= EPS_T:
                    kept[-1][1] = end  # still energized: no edge, no delay
                else:
                    kept.append([cut, end])
            self._coil[i] = kept
            self._rebuild(i, now)

    def stick(self, valve: int, state: str | None) -> None:
        """Force a valve open or closed (fault injection); None clears the fault."""
        self._stuck[valve] = state

    def _rebuild(self, i: int, now: float) -> None:
        od, cd = self.open_delay[i], self.close_delay[i]
        out: list[tuple[float, float]] = []
        for a, b in self._coil[i]:
            lo, hi = a + od, b + cd
            if hi <= lo:
                continue  # too short a pulse: the valve never lifts
            if out and lo <= out[-1][1]:
                out[-1] = (out[-1][0], max(out[-1][1], hi))  # no time to close in between
            else:
                out.append((lo, hi))
        self._open[i] = out
        self.prune(now)

    @property
    def idle(self) -> bool:
        """No valve is open or scheduled to open, and none is stuck open."""
        return not any(self._open) and STUCK_OPEN not in self._stuck

    def prune(self, now: float) -> None:
        """Forget what ended before `now` (keeps the interval lists short)."""
        for i in range(self.n):
            if self._open[i] and self._open[i][0][1] < now - EPS_T:
                self._open[i] = [iv for iv in self._open[i] if iv[1] >= now - EPS_T]
                cd = self.close_delay[i]
                self._coil[i] = [c for c in self._coil[i] if c[1] + cd >= now - EPS_T]

    # -- state ------------------------------------------------------------------
    def is_open(self, i: int, t: float) -> bool:
        s = self._stuck[i]
        if s is not None:
            return s == STUCK_OPEN
        return any(a <= t < b for a, b in self._open[i])

    def open_mask(self, t: float) -> int:
        return sum(1 << i for i in range(self.n) if self.is_open(i, t))

    def next_change(self, t: float) -> float:
        """The first valve edge after `t` (inf if none is scheduled)."""
        best = math.inf
        for i in range(self.n):
            if self._stuck[i] is not None:
                continue
            for a, b in self._open[i]:
                for e in (a, b):
                    if t + EPS_T < e < best:
                        best = e
        return best

    def fractions(self, t0: float, t1: float) -> np.ndarray:
        """Open fraction of each valve over [t0, t1]: exact overlap of its open intervals."""
        out = np.zeros(self.n)
        h = t1 - t0
        for i in range(self.n):
            s = self._stuck[i]
            if s is not None:
                out[i] = 1.0 if s == STUCK_OPEN else 0.0
                continue
            acc = 0.0
            for a, b in self._open[i]:
                acc += max(0.0, min(b, t1) - max(a, t0))
            out[i] = acc / h
        return out

    def states(self, t: float) -> np.ndarray:
        """1.0 for each valve open at `t`, else 0.0 (between edges the state is constant)."""
        out = np.zeros(self.n)
        for i in range(self.n):
            if (self._open[i] or self._stuck[i] is not None) and self.is_open(i, t):
                out[i] = 1.0
        return out
