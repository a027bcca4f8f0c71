"""Progress while a run goes: plain lines off a terminal, a live line on one, nothing with --quiet.

A real short mission piped through `testbed sim` (the infeasible case 4: it starts, aborts at
once with a clearance trip and settles for 1 s, the --max-time limit the percentages are of);
the observer itself fed supervisor ticks by hand for a whole mission's phases, the ETA and the
terminal's live line (rich's Console on a StringIO, forced to be a terminal).
"""

from __future__ import annotations

import re
import subprocess
import sys
from io import StringIO
from types import SimpleNamespace

import numpy as np
from rich.console import Console

from testbed.cli.progress import MissionProgress, RunsProgress, progress_mode
from testbed.control.phases import Phase
from testbed.control.supervisor import SupervisorStatus
from testbed.loop.safety import TripReason, TripRecord
from testbed.messages import Event

LINE = re.compile(r"^ +(\d+\.\d\d) s  (.*)$")


def _sim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "testbed.cli", "sim", "--truth", "--no-record", "--no-telemetry",
                           *args], capture_output=True, text=True, timeout=120)


def test_piped_sim_prints_each_phase_change_the_trip_and_each_tenth_in_order():
    p = _sim("--scenario", "case4_infeasible", "--max-time", "1")
    assert p.returncode == 3, p.stderr  # infeasible: not placed
    assert "Traceback" not in p.stderr
    progress = [m.groups() for m in map(LINE.match, p.stdout.splitlines()) if m]
    said = [what for _, what in progress]
    assert said[:3] == ["phase alignment (start)", "phase abort (infeasible)", "safety trip: clearance"]
    tenths = [w for w in said[3:]]
    assert [int(w.split("%")[0]) for w in tenths] == list(range(10, 101, 10))
    assert all(" % of the 1 s limit, real time ×" in w for w in tenths)
    times = [float(t) for t, _ in progress[3:]]
    assert times == sorted(times) and times[0] >= 0.1 - 1e-9 and times[-1] >= 1.0 - 1e-9
    # then the summary table, once, and no live-line control codes in a pipe
    assert p.stdout.count("mission 'case4_infeasible'") == 1
    assert "\x1b[" not in p.stdout


def test_quiet_prints_only_the_summary():
    p = _sim("--scenario", "case4_infeasible", "--max-time", "1", "--quiet")
    assert p.returncode == 3, p.stderr
    assert not any(LINE.match(line) for line in p.stdout.splitlines())
    assert "mission 'case4_infeasible'" in p.stdout


def _status(phase: Phase, step: str, events=()) -> SupervisorStatus:
    return SupervisorStatus(phase, step, None, "", (False, False), list(events))


def _phase(t: float, old: Phase, new: Phase, reason: str) -> Event:
    return Event(t, "phase", reason, {"from": old.value, "to": new.value})


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _mission(progress: MissionProgress, clock: Clock, runtime) -> None:
    """20 s of run time at 4x real time: alignment, acquisition, task (contact, then a grasp,
    which is no phase change), a trip at 12.5 s, abort."""
    plan = {0.0: (Phase.P1_ALIGNMENT, "rotate", [_phase(0.0, Phase.INIT, Phase.P1_ALIGNMENT, "start")]),
            8.0: (Phase.P2_ACQUISITION, "approach", [_phase(8.0, Phase.P1_ALIGNMENT, Phase.P2_ACQUISITION,
                                                                "aligned")]),
            10.0: (Phase.P3_TASK, "close", [_phase(10.0, Phase.P2_ACQUISITION, Phase.P3_TASK, "contact_reached")]),
            10.5: (Phase.P3_TASK, "carry", [_phase(10.5, Phase.P3_TASK, Phase.P3_TASK, "grasped")]),
            12.6: (Phase.ABORT, "carry", [_phase(12.6, Phase.P3_TASK, Phase.ABORT, "stale_gyro")])}
    phase, step = Phase.INIT, "init"
    state = np.zeros(7)
    for k in range(0, 1001):  # the supervisor's 50 Hz
        t = round(k * 0.02, 6)
        events = []
        if t in plan:
            phase, step, events = plan[t]
        if t == 12.5:
            runtime.safety.history.append(TripRecord(TripReason.STALE_GYRO, 12.5, {}))
        clock.now = 100.0 + t / 4.0
        progress.on_supervisor(t, state, _status(phase, step, events), None)
    progress.close()


def test_plain_lines_phase_by_phase_with_tenths_of_the_expected_end_and_the_eta():
    out, clock = StringIO(), Clock()
    runtime = SimpleNamespace(safety=SimpleNamespace(history=[]))
    progress = MissionProgress(Console(file=out, width=200), "plain", limit_s=900.0, wall=clock)
    progress.bind(runtime)
    progress.expect(20.0)  # a replay: the recording ends at 20 s
    _mission(progress, clock, runtime)
    lines = out.getvalue().splitlines()
    said = [LINE.match(line).group(2) for line in lines]
    assert [w for w in said if "%" not in w] == ["phase alignment (start)", "phase acquisition (aligned)",
                                                 "phase task (contact_reached)", "safety trip: stale_gyro",
                                                 "phase abort (stale_gyro)"]
    tenths = [w for w in said if "%" in w]
    assert [int(w.split("%")[0]) for w in tenths] == list(range(10, 101, 10))
    assert tenths[0] == " 10 % of the expected run, real time ×4.0, ETA 0:04"  # 18 s of run at 4x
    assert tenths[-1] == "100 % of the expected run, real time ×4.0, ETA 0:00"
    assert lines[0].startswith("    0.00 s") and "   12.50 s  safety trip: stale_gyro" in lines


def test_the_terminal_gets_a_live_line_and_the_same_phase_lines():
    out, clock = StringIO(), Clock()
    runtime = SimpleNamespace(safety=SimpleNamespace(history=[]))
    console = Console(file=out, force_terminal=True, width=120)
    assert progress_mode(console, quiet=False) == "live" and progress_mode(console, quiet=True) == "quiet"
    progress = MissionProgress(console, "live", limit_s=60.0, wall=clock)
    progress.bind(runtime)
    _mission(progress, clock, runtime)
    text = out.getvalue()
    assert "\x1b[" in text  # the line redrawn in place
    for said in ("phase alignment (start)", "phase acquisition (aligned)", "phase task (contact_reached)",
                 "safety trip: stale_gyro", "phase abort (stale_gyro)"):
        assert text.count(said) == 1, said
    assert "alignment · rotate  t " in text and "acquisition · approach  t " in text
    assert "real time ×4.0  limit 60 s  trips 1" in text
    assert "%" not in text  # the percentages are for logs; the live line has the figures
    assert "grasped" not in text
    assert progress.line(20.0).startswith("abort · carry  t   20.00 s  real time ×4.0  limit 60 s  trips 1")


def test_quiet_observer_prints_nothing():
    out = StringIO()
    progress = MissionProgress(Console(file=out, force_terminal=True), "quiet", limit_s=10.0)
    progress.on_supervisor(0.0, None, _status(Phase.P1_ALIGNMENT, "rotate",
                                              [_phase(0.0, Phase.INIT, Phase.P1_ALIGNMENT, "start")]), None)
    progress.close()
    assert out.getvalue() == ""


def test_runs_progress_one_line_per_run_and_per_tenth_off_a_terminal():
    out, clock = StringIO(), Clock()
    progress = RunsProgress(Console(file=out, width=200), "plain", 4, "rows", wall=clock)
    for i in range(4):
        clock.now += 30.0
        progress.finished(f"row {i}: pass")
    lines = out.getvalue().splitlines()
    assert lines == ["  1/4  row 0: pass", " 25 % of the 4 rows, 0:30 spent, ETA 1:30",
                     "  2/4  row 1: pass", " 50 % of the 4 rows, 1:00 spent, ETA 1:00",
                     "  3/4  row 2: pass", " 75 % of the 4 rows, 1:30 spent, ETA 0:30",
                     "  4/4  row 3: pass", "100 % of the 4 rows, 2:00 spent"]
    out = StringIO()
    many = RunsProgress(Console(file=out, width=200), "plain", 30, "rows", wall=clock)
    for i in range(30):
        many.finished(f"row {i}")
    assert [line for line in out.getvalue().splitlines() if "%" in line][:2] == [
        " 10 % of the 30 rows, 0:00 spent, ETA 0:00", " 20 % of the 30 rows, 0:00 spent, ETA 0:00"]
    assert sum("%" in line for line in out.getvalue().splitlines()) == 10
