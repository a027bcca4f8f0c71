"""Deadline monitoring and fixed-rate scheduling of the real-time loop.

Nothing here reads a clock by itself: `TickTimer` takes a clock callable
(seconds), `sleep_until` takes `now_ns` and `sleep` callables (on hardware
`time.monotonic_ns` and `time.sleep`; in tests and in simulation fakes), so
the same code is deterministic under the virtual clock.

- `TickHistogram`: fixed log-spaced bins (1 µs to 10 s, 20 per decade, plus
  under/overflow), so the memory and the cost of `add` do not grow with the
  run; percentiles are the upper edge of the bin holding the rank (an upper
  bound within one bin, 12 %), capped at the exact maximum.
- `TickTimer(period, budget)`: times each tick, counts overruns (tick time >
  budget) in a row and in total; the safety supervisor trips when the count
  in a row exceeds `cfg.safety.overrun_budget`. With a `cpu_clock` (the loop
  thread's CPU time, `time.thread_time`) it also counts the overruns whose own
  CPU time was over the budget: the code's work. In the others the thread was
  not running for part of the tick: descheduled (another task, an interrupt, the
  hypervisor's steal), waiting for the GIL held by another thread of this
  process (the CAN notifier, the vision thread), or blocked in a system call or
  a page fault. Faster code does not remove those.
- `FixedRateScheduler(rates, base_rate)`: which tasks are due at tick k; every
  rate must divide the base rate exactly.
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from testbed.config import ConfigError, Problem, TestbedConfig

Clock = Callable[[], float]
# Durations are differences of clock readings: one exactly at the budget must
# not count as an overrun because of the subtraction's rounding.
_EPS = 1e-12


# -- histogram ------------------------------------------------------------------
@dataclass(frozen=True)
class TickStats:
    count: int
    mean: float  # s
    p50: float  # s
    p99: float  # s
    max: float  # s
    overruns_total: int = 0
    overruns_max_in_row: int = 0
    overruns_cpu: int | None = None  # of overruns_total, those with CPU time > budget; None: not timed

    def as_dict(self) -> dict:
        return {"count": self.count, "mean_s": self.mean, "p50_s": self.p50, "p99_s": self.p99,
                "max_s": self.max, "overruns_total": self.overruns_total,
                "overruns_max_in_row": self.overruns_max_in_row, "overruns_cpu": self.overruns_cpu}


class TickHistogram:
    """Counts of durations in fixed log-spaced bins; bin i (1..n) covers
    [edges[i-1], edges[i]); bin 0 is below `lo`, bin n+1 at or above `hi`."""

    def __init__(self, lo: float = 1e-6, hi: float = 10.0, bins_per_decade: int = 20):
        if not 0 < lo < hi:
            raise ValueError(f"TickHistogram: need 0 < lo < hi, got lo={lo!r}, hi={hi!r}")
        if bins_per_decade < 1:
            raise ValueError(f"TickHistogram: bins_per_decade must be >= 1, got {bins_per_decade!r}")
        n = int(math.ceil(round(math.log10(hi / lo) * bins_per_decade, 9)))
        self.edges = lo * 10.0 ** (np.arange(n + 1) / bins_per_decade)
        self._edges = self.edges.tolist()
        self.counts = np.zeros(n + 2, dtype=np.int64)
        self.count = 0
        self.total = 0.0
        self.max = 0.0
        self.min = math.inf

    def add(self, dt: float) -> None:
        # bisect on a list is np.searchsorted(side="right")'s bin (NaN last too) at a tenth
        # of the cost: several histograms take a sample every tick
        i = bisect.bisect_right(self._edges, dt)
        self.counts[i] += 1
        self.count += 1
        self.total += dt
        self.max = max(self.max, dt)
        self.min = min(self.min, dt)

    def percentile(self, p: float) -> float:
        """Upper bound of the p-th percentile (0 < p ≤ 100): the upper edge of the bin
        holding the sample of rank ceil(p/100 · n), at most the maximum seen."""
        if not 0 < p <= 100:
            raise ValueError(f"percentile: p must be in (0, 100], got {p!r}")
        if self.count == 0:
            return math.nan
        rank = max(1, math.ceil(p / 100.0 * self.count - 1e-9))
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        upper = self.edges[i] if i < len(self.edges) else math.inf
        return float(min(upper, self.max))

    def stats(self) -> TickStats:
        if self.count == 0:
            return TickStats(0, math.nan, math.nan, math.nan, math.nan)
        return TickStats(self.count, self.total / self.count, self.percentile(50.0),
                         self.percentile(99.0), self.max)


# -- tick timer -----------------------------------------------------------------
class TickTimer:
    """Times the work of each tick of a loop of `period` s against `budget` s
    (default: the period). `start(t)` / `stop(t)` with explicit times, or
    `with timer:` reading the injected `clock` (seconds). `cpu_clock` (seconds of
    the loop thread's CPU time) is read at the same two points when given."""

    def __init__(self, period: float, budget: float | None = None, clock: Clock | None = None,
                 histogram: TickHistogram | None = None, cpu_clock: Clock | None = None):
        if not period > 0:
            raise ValueError(f"TickTimer: period must be > 0 s, got {period!r}")
        budget = period if budget is None else budget
        if not budget > 0:
            raise ValueError(f"TickTimer: budget must be > 0 s, got {budget!r}")
        self.period, self.budget, self.clock, self.cpu_clock = period, budget, clock, cpu_clock
        self.histogram = histogram or TickHistogram()
        self.overruns_in_row = 0
        self.overruns_total = 0
        self.overruns_max_in_row = 0
        self.overruns_cpu = 0
        self.cpu_timed = False  # some tick had its CPU time: overruns_cpu means something
        self.last: float | None = None
        self.last_cpu: float | None = None
        self._t0: float | None = None
        self._c0: float | None = None

    def _now(self, t: float | None, what: str) -> float:
        if t is not None:
            return t
        if self.clock is None:
            raise ValueError(f"TickTimer.{what}: no time given and no clock injected")
        return self.clock()

    def _cpu(self, t_cpu: float | None) -> float | None:
        return t_cpu if t_cpu is not None else self.cpu_clock() if self.cpu_clock is not None else None

    def start(self, t_wall: float | None = None, t_cpu: float | None = None) -> None:
        self._t0 = self._now(t_wall, "start")
        self._c0 = self._cpu(t_cpu)

    def stop(self, t_wall: float | None = None, t_cpu: float | None = None) -> float:
        """End the tick; returns its duration (s) and counts an overrun if > budget."""
        if self._t0 is None:
            raise RuntimeError("TickTimer.stop() without start()")
        dt = self._now(t_wall, "stop") - self._t0
        c1 = self._cpu(t_cpu)
        cpu = c1 - self._c0 if c1 is not None and self._c0 is not None else None
        self._t0 = self._c0 = None
        self.record(dt, cpu)
        return dt

    def record(self, dt: float, cpu: float | None = None) -> bool:
        """Account one tick of duration dt (and CPU time cpu, if timed); True if it overran."""
        self.last, self.last_cpu = dt, cpu
        self.histogram.add(dt)
        over = dt > self.budget + _EPS
        if cpu is not None:
            self.cpu_timed = True
        if over:
            self.overruns_in_row += 1
            self.overruns_total += 1
            self.overruns_max_in_row = max(self.overruns_max_in_row, self.overruns_in_row)
            self.overruns_cpu += int(cpu is not None and cpu > self.budget + _EPS)
        else:
            self.overruns_in_row = 0
        return over

    def __enter__(self) -> TickTimer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stats(self) -> TickStats:
        s = self.histogram.stats()
        return TickStats(s.count, s.mean, s.p50, s.p99, s.max, self.overruns_total,
                         self.overruns_max_in_row,
                         self.overruns_cpu if self.cpu_timed or self.cpu_clock is not None else None)


# -- scheduling ------------------------------------------------------------------
class FixedRateScheduler:
    """Tasks at rates that divide the base (tick) rate; task `name` runs at ticks
    k ≡ 0 (mod base_rate / rate). Deterministic, no sleeping."""

    def __init__(self, rates: Mapping[str, float], base_rate: float):
        if not base_rate > 0 or not math.isfinite(base_rate):
            raise ValueError(f"FixedRateScheduler: base rate must be > 0 Hz, got {base_rate!r}")
        self.base_rate = float(base_rate)
        self.divisors: dict[str, int] = {}
        bad = []
        for name, rate in rates.items():
            if not (rate > 0 and math.isfinite(rate)):
                bad.append(f"{name} = {rate!r} Hz must be > 0")
                continue
            ratio = base_rate / rate
            n = round(ratio)
            if n < 1 or abs(ratio - n) > 1e-9 * ratio:
                bad.append(f"{name} = {rate:g} Hz is not an integer divisor of the base rate "
                           f"{base_rate:g} Hz ({base_rate:g}/{rate:g} = {ratio:.6g})")
                continue
            self.divisors[name] = int(n)
        if bad:
            raise ValueError("FixedRateScheduler: " + "; ".join(bad))

    @classmethod
    def from_config(cls, cfg: TestbedConfig) -> FixedRateScheduler:
        """joint loop (the base), estimator, supervisor, valves, telemetry from cfg.rates."""
        r = cfg.rates
        rates = {"joint_loop": r.joint_loop, "estimator": r.estimator, "supervisor": r.supervisor,
                 "valves": r.valves, "telemetry_state": r.telemetry_state,
                 "telemetry_health": r.telemetry_health}
        try:
            return cls(rates, r.joint_loop)
        except ValueError as e:
            raise ConfigError("<config>", [Problem("rates", str(e).removeprefix(
                "FixedRateScheduler: "))]) from None

    @property
    def period(self) -> float:
        return 1.0 / self.base_rate

    def time_of(self, k: int) -> float:
        """Time of tick k (s), computed as k / base_rate (no accumulated rounding)."""
        return k / self.base_rate

    def due(self, k: int) -> list[str]:
        """Tasks due at tick k, in the order the rates were given."""
        return [name for name, n in self.divisors.items() if k % n == 0]

    def is_due(self, name: str, k: int) -> bool:
        try:
            return k % self.divisors[name] == 0
        except KeyError:
            raise KeyError(f"FixedRateScheduler: no task {name!r} (have {sorted(self.divisors)})") from None


# -- hardware pacing ---------------------------------------------------------------
def sleep_until(deadline_ns: int, now_ns: Callable[[], int] = time.monotonic_ns,
                sleep: Callable[[float], None] = time.sleep, spin_ns: int = 200_000) -> int:
    """Wait until `now_ns() >= deadline_ns`; returns the lateness (ns, ≥ 0).

    Sleeps for all but the last `spin_ns`, then polls, since an OS sleep can
    overshoot by a scheduler quantum. Pass fakes for `now_ns` and `sleep` in tests.
    """
    while True:
        left = deadline_ns - now_ns()
        if left <= 0:
            return -left
        if left > spin_ns:
            sleep((left - spin_ns) * 1e-9)


def monotonic_clock(now_ns: Callable[[], int] = time.monotonic_ns) -> Clock:
    """A seconds clock for `TickTimer` from a nanosecond counter (hardware: monotonic_ns)."""
    return lambda: now_ns() * 1e-9
