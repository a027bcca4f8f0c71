"""Deadline monitoring and fixed-rate scheduling: histogram percentiles on
known data, overrun counting, the scheduler's pattern over 1 s, hardware pacing
with injected clocks (no sleeps)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.config import ConfigError, with_overrides
from testbed.loop.timing import (
    FixedRateScheduler,
    TickHistogram,
    TickTimer,
    monotonic_clock,
    sleep_until,
)

STEP = 10 ** (1 / 20)  # width ratio of one histogram bin


def test_histogram_percentiles_on_known_data():
    h = TickHistogram()
    for _ in range(990):
        h.add(100e-6)
    for _ in range(10):
        h.add(5e-3)
    s = h.stats()
    assert s.count == 1000 and s.max == 5e-3
    assert s.mean == pytest.approx((990 * 100e-6 + 10 * 5e-3) / 1000)
    # p50 and p99 (rank 990) lie in the 100 µs bin: an upper bound within one bin
    for p in (s.p50, s.p99):
        assert 100e-6 <= p <= 100e-6 * STEP * (1 + 1e-12)
    assert h.percentile(99.1) == 5e-3  # rank 991: the slow ticks, capped at the max
    assert h.percentile(100) == 5e-3


def test_histogram_uniform_data_within_one_bin():
    h = TickHistogram()
    data = np.arange(1, 1001) * 1e-6  # 1 ... 1000 µs
    for d in data:
        h.add(float(d))
    for p in (10, 50, 90, 99):
        exact = data[math.ceil(p / 100 * len(data)) - 1]
        assert exact <= h.percentile(p) <= exact * STEP * (1 + 1e-12)
    assert h.max == 1e-3 and h.min == 1e-6


def test_histogram_under_and_overflow_and_errors():
    h = TickHistogram(lo=1e-5, hi=1e-2)
    h.add(1e-7)
    h.add(20.0)
    assert h.counts[0] == 1 and h.counts[-1] == 1
    assert h.percentile(50) == 1e-5 and h.percentile(100) == 20.0
    assert math.isnan(TickHistogram().percentile(50))
    with pytest.raises(ValueError, match=r"percentile: p must be in \(0, 100\], got 0"):
        h.percentile(0)
    with pytest.raises(ValueError, match="need 0 < lo < hi, got lo=1.0, hi=0.5"):
        TickHistogram(lo=1.0, hi=0.5)


def test_overrun_counting():
    tm = TickTimer(period=0.004, budget=0.001)
    durations = [0.0005, 0.002, 0.003, 0.0009, 0.001, 0.0011, 0.0012, 0.0013, 0.0001]
    in_row = []
    t = 0.0
    for d in durations:
        tm.start(t)
        assert tm.stop(t + d) == pytest.approx(d)
        in_row.append(tm.overruns_in_row)
        t += 0.004
    assert in_row == [0, 1, 2, 0, 0, 1, 2, 3, 0]  # exactly the budget is no overrun
    assert tm.overruns_total == 5 and tm.overruns_max_in_row == 3
    st = tm.stats()
    assert st.count == 9 and st.max == pytest.approx(0.003) and st.overruns_total == 5
    assert st.as_dict()["overruns_max_in_row"] == 3


def test_overruns_split_by_the_ticks_own_cpu_time():
    """A tick late with its CPU time within the budget was descheduled (the machine's);
    one whose CPU time is over the budget is the code's. Without a CPU clock: not known."""
    tm = TickTimer(period=0.004)
    # (wall, cpu) per tick: on time; late and busy; late but preempted; exactly at the budget
    for k, (wall, cpu) in enumerate([(0.001, 0.001), (0.006, 0.0055), (0.009, 0.0012), (0.005, 0.004)]):
        t = 0.004 * k
        tm.start(t, t_cpu=10.0 * k)
        tm.stop(t + wall, t_cpu=10.0 * k + cpu)
    st = tm.stats()
    assert (st.overruns_total, st.overruns_cpu) == (3, 1)
    assert tm.last_cpu == pytest.approx(0.004)
    assert st.as_dict()["overruns_cpu"] == 1
    plain = TickTimer(period=0.004)
    plain.start(0.0)
    plain.stop(0.006)
    assert plain.stats().overruns_total == 1 and plain.stats().overruns_cpu is None
    # the injected CPU clock is read at start and stop, like the wall clock
    wall, cpu = iter([0.0, 0.0050]), iter([2.0, 2.0045])
    tm = TickTimer(0.004, clock=lambda: next(wall), cpu_clock=lambda: next(cpu))
    with tm:
        pass
    assert tm.stats().overruns_cpu == 1 and tm.last_cpu == pytest.approx(0.0045)


def test_context_manager_reads_the_injected_clock():
    now = iter([1.0, 1.0025, 2.0, 2.0005])
    tm = TickTimer(0.004, clock=lambda: next(now))  # budget defaults to the period
    with tm:
        pass
    assert tm.last == pytest.approx(0.0025) and tm.overruns_total == 0
    with tm:
        pass
    assert tm.last == pytest.approx(0.0005)
    with pytest.raises(ValueError, match=r"TickTimer.start: no time given and no clock injected"):
        TickTimer(0.004).start()
    with pytest.raises(RuntimeError, match=r"stop\(\) without start\(\)"):
        TickTimer(0.004).stop(1.0)
    with pytest.raises(ValueError, match="period must be > 0 s, got 0"):
        TickTimer(0)


def test_monotonic_clock_from_ns():
    ns = iter([1_000_000_000, 1_004_000_000])
    clock = monotonic_clock(lambda: next(ns))
    assert clock() == 1.0 and clock() == pytest.approx(1.004)


def test_scheduler_pattern_over_one_second(cfg):
    sch = FixedRateScheduler.from_config(cfg)
    assert sch.divisors == {"joint_loop": 1, "estimator": 1, "supervisor": 5, "valves": 25,
                            "telemetry_state": 5, "telemetry_health": 250}
    runs = {name: [] for name in sch.divisors}
    for k in range(250):  # 1 s at 250 Hz
        for name in sch.due(k):
            runs[name].append(k)
    assert {n: len(v) for n, v in runs.items()} == {
        "joint_loop": 250, "estimator": 250, "supervisor": 50, "valves": 10,
        "telemetry_state": 50, "telemetry_health": 1}
    assert runs["valves"] == list(range(0, 250, 25))
    assert sch.due(0) == list(sch.divisors)  # everything on tick 0, in the given order
    assert sch.due(5) == ["joint_loop", "estimator", "supervisor", "telemetry_state"]
    assert sch.time_of(250) == 1.0 and sch.period == 0.004
    assert sch.is_due("valves", 50) and not sch.is_due("valves", 51)
    with pytest.raises(KeyError, match="no task 'camera'"):
        sch.is_due("camera", 0)


def test_scheduler_rejects_non_divisors():
    with pytest.raises(ValueError) as e:
        FixedRateScheduler({"joint": 250.0, "supervisor": 60.0, "fast": 500.0, "bad": 0.0}, 250.0)
    assert str(e.value) == (
        "FixedRateScheduler: supervisor = 60 Hz is not an integer divisor of the base rate 250 Hz "
        "(250/60 = 4.16667); fast = 500 Hz is not an integer divisor of the base rate 250 Hz "
        "(250/500 = 0.5); bad = 0.0 Hz must be > 0")


def test_scheduler_from_config_names_the_key(cfg):
    bad = with_overrides(cfg, rates={"telemetry_state": 30.0})
    with pytest.raises(ConfigError) as e:
        FixedRateScheduler.from_config(bad)
    assert e.value.problems[0].key == "rates"
    assert "telemetry_state = 30 Hz is not an integer divisor" in str(e.value)


def test_sleep_until_with_fake_clock():
    now = [0]
    slept = []

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += int(s * 1e9) + 50_000  # the OS overshoots a little

    def now_ns() -> int:
        now[0] += 1_000  # each poll costs 1 µs
        return now[0]

    late = sleep_until(4_000_000, now_ns, sleep)
    assert late >= 0 and now[0] >= 4_000_000
    assert len(slept) == 1 and slept[0] == pytest.approx((4_000_000 - 1_000 - 200_000) * 1e-9)
    assert late < 10_000  # the last 200 µs were polled, not slept
    assert sleep_until(1_000, now_ns, sleep) > 0  # already past: returns at once, late
    assert len(slept) == 1
