"""The loop's process on a real-time scheduler, and the mock paced to the wall clock.

A 250 Hz loop has a 4 ms budget per tick, and its own work takes about 1 ms (p99 about 2 ms).
On a shared machine, under the default time-sharing scheduler, the OS can preempt the loop for
a whole scheduler slice whenever another process wants the core, and those preemptions are
most of the measured overruns. `request_realtime` puts the process under SCHED_FIFO (the
PREEMPT_RT practice, as a flight stack's rate loop is run). Nothing of normal priority then
takes the core from it. It needs CAP_SYS_NICE or an rtprio limit (`ulimit -r`). When that is
refused, the run goes on under the normal scheduler, and the grant says why.

Linux throttles real-time tasks that never sleep (`kernel.sched_rt_runtime_us`, 950 ms of
every second by default). The hardware loop sleeps to each deadline, so it is never
throttled. A mock run in lockstep never sleeps, so it would be stopped for 50 ms once a
second. `PacedIO` keeps such a run at most `pace` times real time. The simulated time does
not change (the run stays bit-identical), and the process sleeps for its spare time.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

from testbed.loop.interfaces import IOWrapper
from testbed.loop.timing import sleep_until

RT_RUNTIME = "/proc/sys/kernel/sched_rt_runtime_us"


@dataclass(frozen=True)
class RealtimeGrant:
    """What the OS granted: the policy in force, its priority, and why not, when refused."""

    requested: int  # SCHED_FIFO priority asked for (0: none asked)
    policy: str  # "SCHED_FIFO" or "SCHED_OTHER" (what the process runs under now)
    priority: int
    refused: str | None = None  # the OS's answer when SCHED_FIFO was not granted
    rt_runtime_us: int | None = None  # kernel.sched_rt_runtime_us (-1: never throttled)

    @property
    def granted(self) -> bool:
        return self.policy == "SCHED_FIFO"

    def describe(self) -> str:
        if self.requested <= 0:
            return "normal scheduler (no real-time priority requested)"
        if self.granted:
            return f"SCHED_FIFO priority {self.priority}"
        return f"normal scheduler: SCHED_FIFO {self.requested} refused ({self.refused})"


def request_realtime(priority: int) -> RealtimeGrant:
    """Run this process under SCHED_FIFO at `priority` (1-99; 0 or less: leave it as it is)."""
    rt_runtime = _read_int(RT_RUNTIME)
    if priority <= 0:
        return RealtimeGrant(0, _policy(), os.sched_getparam(0).sched_priority, rt_runtime_us=rt_runtime)
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise ValueError(f"real-time priority {priority}: SCHED_FIFO takes {lo}..{hi}")
    refused = None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as e:
        refused = f"{e.strerror}; needs CAP_SYS_NICE or `ulimit -r {priority}`"
    return RealtimeGrant(priority, _policy(), os.sched_getparam(0).sched_priority, refused, rt_runtime)


def _policy() -> str:
    return "SCHED_FIFO" if os.sched_getscheduler(0) == os.SCHED_FIFO else "SCHED_OTHER"


def _read_int(path: str) -> int | None:
    try:
        with open(path, encoding="ascii") as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return None


class PacedIO(IOWrapper):
    """A lockstep io paced to at most `pace` x real time: after each `advance`, sleep until
    the wall clock has caught up with the simulated time. Everything else is the io's own."""

    def __init__(self, io, pace: float, wall_ns=time.monotonic_ns, sleep=time.sleep):
        if not pace > 0:
            raise ValueError(f"pace {pace!r}: expected a real-time factor > 0")
        super().__init__(io)
        self._pace = pace
        self._wall_ns, self._sleep = wall_ns, sleep
        self._origin: tuple[float, int] | None = None  # (simulated s, wall ns) at the first advance

    def advance(self, t_next: float) -> None:
        if self._origin is None:
            self._origin = (self._io.now(), self._wall_ns())
        self._io.advance(t_next)
        t0, w0 = self._origin
        sleep_until(w0 + int((t_next - t0) / self._pace * 1e9), self._wall_ns, self._sleep)
