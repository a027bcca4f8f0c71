"""The loop's real-time scheduling and the mock's pacing (testbed/loop/realtime.py), on fake clocks."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from testbed.cli.main import app
from testbed.loop.realtime import PacedIO, RealtimeGrant, request_realtime


class LockstepIO:
    """The part of a lockstep io PacedIO uses: now(), advance(), and one attribute."""

    name = "lockstep"

    def __init__(self, clock):
        self.t, self.clock = 0.0, clock

    def now(self) -> float:
        return self.t

    def advance(self, t_next: float) -> None:
        self.clock.ns += 1_000_000  # the step costs 1 ms of wall time
        self.t = t_next


class FakeWall:
    """A wall clock that advances 10 µs per read (the final spin of sleep_until reads it)."""

    def __init__(self):
        self.ns, self.slept = 0, []

    def __call__(self) -> int:
        self.ns += 10_000
        return self.ns

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.ns += int(round(s * 1e9))


def test_paced_io_holds_the_run_to_its_real_time_factor():
    wall = FakeWall()
    io = LockstepIO(wall)
    paced = PacedIO(io, pace=2.0, wall_ns=wall, sleep=wall.sleep)
    assert paced.name == "lockstep"  # everything else is the io's own
    for k in range(1, 6):
        paced.advance(k * 0.004)  # 4 ms ticks at 2x real time: 2 ms of wall each
    assert io.t == pytest.approx(0.020)
    # each tick's 1 ms of work, then a sleep to its 2 ms deadline (less the final spin)
    assert 10_000_000 <= wall.ns < 10_000_000 + 200_000
    assert len(wall.slept) == 5 and all(0.0006 < s < 0.001 for s in wall.slept)


def test_paced_io_never_sleeps_when_the_run_is_behind():
    wall = FakeWall()
    io = LockstepIO(wall)
    paced = PacedIO(io, pace=1000.0, wall_ns=wall, sleep=wall.sleep)  # 4 ms ticks in 4 µs: unreachable
    for k in range(1, 4):
        paced.advance(k * 0.004)
    assert wall.slept == [] and wall.ns < 3_100_000


def test_pace_must_be_positive():
    with pytest.raises(ValueError, match=r"pace 0: expected a real-time factor > 0"):
        PacedIO(object(), 0)


def test_no_priority_asked_leaves_the_scheduler_alone():
    before = os.sched_getscheduler(0)
    g = request_realtime(0)
    assert os.sched_getscheduler(0) == before
    assert g.requested == 0 and g.describe() == "normal scheduler (no real-time priority requested)"


def test_a_priority_outside_sched_fifo_is_refused_by_name():
    with pytest.raises(ValueError, match=r"real-time priority 120: SCHED_FIFO takes 1\.\.99"):
        request_realtime(120)


def test_a_refused_grant_says_why():
    g = RealtimeGrant(40, "SCHED_OTHER", 0, "Operation not permitted; needs CAP_SYS_NICE or `ulimit -r 40`")
    assert not g.granted
    assert g.describe() == ("normal scheduler: SCHED_FIFO 40 refused (Operation not permitted; needs "
                            "CAP_SYS_NICE or `ulimit -r 40`)")
    assert RealtimeGrant(40, "SCHED_FIFO", 40).describe() == "SCHED_FIFO priority 40"


def test_run_refuses_a_bad_priority_before_touching_the_bus(tmp_path):
    import testbed
    from testbed.cli import run as _run  # noqa: F401  registers `testbed run`

    cfg = tmp_path / "lab.toml"
    cfg.write_bytes((Path(testbed.__file__).parent / "data" / "default.toml").read_bytes())
    r = CliRunner().invoke(app, ["run", "-c", str(cfg), "--camera", "0", "--target", "0", "0", "0",
                                 "--rt-priority", "150", "--no-record", "--no-telemetry"])
    assert r.exit_code == 2, r.output
    assert "--rt-priority: real-time priority 150: SCHED_FIFO takes 1..99" in r.output
