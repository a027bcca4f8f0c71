"""The runtime loop (testbed.loop.runtime): orderly stop and start-up failure, on the mock's truth
(direct calls, fast); the full stack goes through the same loop (test_fullstack, test_faults)."""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest

from testbed.backends.mock import TruthIO, TruthSource
from testbed.config import default_config, default_toml_text
from testbed.loop.runtime import RunEnd, Runtime, RuntimeState, build_controller
from testbed.loop.safety import SafetySupervisor
from testbed.messages import JointCommand, JointMode, ValveCommand
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, make_plant
from testbed.model import RobotParams
from testbed.model.geometry import RobotGeometry

CFG = default_config()


class _RecordingIO(TruthIO):
    def __init__(self, cfg, plant):
        super().__init__(cfg, plant)
        self.valves: list[ValveCommand] = []
        self.joint_commands: list[JointCommand] = []

    def send_joint(self, cmd: JointCommand) -> None:
        self.joint_commands.append(cmd)
        super().send_joint(cmd)

    def send_valves(self, cmd: ValveCommand) -> None:
        self.valves.append(cmd)
        super().send_valves(cmd)


def _runtime(source_ready: bool = True) -> tuple[Runtime, _RecordingIO]:
    scen = load_scenario("default", CFG)
    plant = make_plant(CFG, scen, RunOptions(seed=1, io="truth", estimator="truth"))
    io = _RecordingIO(CFG, plant)
    source = TruthSource(io)
    if not source_ready:
        source.ready = False
    params = RobotParams.from_config(CFG)
    geom = RobotGeometry(CFG)
    rt = Runtime(CFG, io, source, build_controller(CFG, params, np.asarray(scen.target_pose), geom),
                 SafetySupervisor(CFG, params, geometry=geom))
    return rt, io


def test_a_stop_request_ends_the_mission_with_valves_closed_and_drives_holding():
    rt, io = _runtime()

    def stop_at_5s(t: float, phase: str) -> None:
        if t >= 5.0:
            rt.request_stop("sigterm")

    rt.on_tick = stop_at_5s
    end = rt.run(max_time=60.0)
    assert (end.outcome, end.reason) == ("aborted", "operator_abort")
    assert 5.0 <= end.t_end <= 5.0 + 2 * rt.dt
    assert end.t_stop >= end.t_end + 1.0  # the settle time was observed
    assert np.all(io.valves[-1].on_times == 0.0)
    assert io.joint_commands[-1].mode is JointMode.HOLD


def _timing_with_clocks(wall_step: float, cpu_step: float) -> tuple[RunEnd, dict]:
    """A 2 s run whose wall and CPU clocks advance by a fixed step at every reading."""
    rt, _ = _runtime()
    wall, cpu = iter(np.arange(10**6) * wall_step), iter(np.arange(10**6) * cpu_step)
    rt.wall = rt.timer.clock = lambda: float(next(wall))
    rt.timer.cpu_clock = lambda: float(next(cpu))

    def stop_at_2s(t: float, phase: str) -> None:
        if t >= 2.0:
            rt.request_stop("sigterm")

    rt.on_tick = stop_at_2s
    end = rt.run(max_time=60.0)
    return end, end.timing


def test_the_deadline_monitor_splits_overruns_by_the_loop_threads_cpu_time():
    """Every tick 9 ms of wall time (six readings 1.5 ms apart, over the 4 ms budget): with
    0.6 ms of CPU time they are the machine's, with 6 ms the code's. The mock never trips on them."""
    for cpu_step, code_share in ((6e-4, 0), (6e-3, 1)):
        end, tm = _timing_with_clocks(1.5e-3, cpu_step)
        assert end.reason == "operator_abort" and not end.trips
        assert tm["overruns_total"] == tm["count"] > 0
        assert tm["overruns_cpu"] == code_share * tm["overruns_total"]


def test_start_up_that_never_gets_a_vision_fix_ends_aborted_and_says_why():
    rt, io = _runtime(source_ready=False)
    end = rt.run(max_time=60.0)
    assert (end.outcome, end.reason) == ("aborted", "startup")
    assert end.events[-1].detail["error"] == ("start-up did not complete within 3 s: no consistent vision fix "
                                              "(estimator not initialized)")
    assert np.all(io.valves[-1].on_times == 0.0)


def test_start_up_with_a_drive_in_fault_names_the_drive_and_its_fault():
    rt, io = _runtime()
    fault = "theta2 (node 2) emcy 0x2310: continuous over-current"
    io.ready = lambda t: False  # the drive never enables
    base = io.safety_inputs
    io.safety_inputs = lambda t: replace(base(t), drive_faults={"theta2": fault})
    end = rt.run(max_time=60.0)
    assert (end.outcome, end.reason) == ("aborted", "startup")
    assert end.events[-1].detail["error"] == ("start-up did not complete within 3 s: devices not reporting "
                                              f"(drive fault: {fault})")


def _waiting_on_a_clock(start_timeout: float, wall_per_tick: float, start_at_wall: float | None = None,
                        slept: list[float] | None = None):
    """A run armed and waiting for its start, whose wall clock moves `wall_per_tick` s at each
    tick of the loop (as a run paced to real time at 1 / (wall_per_tick / dt)) and by what the
    run sleeps (each sleep appended to `slept`); the operator's start comes once the wall clock
    reaches `start_at_wall` (None: never)."""
    scen = load_scenario("default", CFG)
    plant = make_plant(CFG, scen, RunOptions(seed=1, io="truth", estimator="truth"))
    io = _RecordingIO(CFG, plant)
    params = RobotParams.from_config(CFG)
    geom = RobotGeometry(CFG)
    wall, waited = [0.0], [0]

    def sleep(s: float) -> None:
        wall[0] += s
        if slept is not None:
            slept.append(s)

    rt = Runtime(CFG, io, TruthSource(io), build_controller(CFG, params, np.asarray(scen.target_pose), geom),
                 SafetySupervisor(CFG, params, geometry=geom), wall=lambda: wall[0], cpu=None,
                 wait_for_start=True, start_timeout=start_timeout, sleep=sleep)
    advance = io.advance

    def ticking(t_next: float) -> None:
        wall[0] += wall_per_tick
        waited[0] += rt.state is RuntimeState.WAITING
        if start_at_wall is not None and wall[0] >= start_at_wall and rt.state is RuntimeState.WAITING:
            rt.request_start()
        if rt.state is RuntimeState.RUNNING and io.now() > 2.0:
            rt.request_stop("sigterm")
        advance(t_next)

    io.advance = ticking
    end = rt.run(max_time=60.0)
    return rt, io, end, waited[0]


def test_a_run_waiting_for_its_start_ends_aborted_when_the_start_timeout_expires():
    # 0.5 s of wall time per tick: the wall clock, not the run's (2 s would be 500 ticks of 4 ms),
    # is past 2 s after the 5th tick of waiting
    rt, io, end, waited = _waiting_on_a_clock(start_timeout=2.0, wall_per_tick=0.5)
    assert (end.outcome, end.reason) == ("aborted", "start_timeout")
    assert end.events[-1].detail["error"] == ("no operator's start within 2 s of waiting armed (--start-timeout); "
                                              "the run ends without moving")
    assert end.t_end is None and rt.state is RuntimeState.ENDED and waited == 5
    assert np.all(io.valves[-1].on_times == 0.0)  # never fired: the stop closed the valves


def test_a_lockstep_run_waits_for_its_start_on_the_wall_clock_not_faster():
    # The mock's lockstep takes 0.1 ms of wall time per 4 ms tick here: unpaced, 1 s of waiting
    # would be 10 000 ticks (40 s simulated). The wait sleeps the rest of each tick instead.
    slept: list[float] = []
    rt, _, end, waited = _waiting_on_a_clock(start_timeout=5.0, wall_per_tick=1e-4, start_at_wall=1.0,
                                             slept=slept)
    assert end.t_end is not None and (end.outcome, end.reason) == ("aborted", "operator_abort")
    assert abs(waited - 1.0 / rt.dt) <= 2, waited  # 250 ticks of 4 ms for 1 s of wall time
    assert sum(slept) == pytest.approx(1.0 - waited * 1e-4, abs=2 * rt.dt)
    assert max(slept) <= rt.dt  # never more than a tick at once: commands are answered between ticks


def test_a_start_within_the_start_timeout_runs_the_mission():
    rt, _, end, waited = _waiting_on_a_clock(start_timeout=2.0, wall_per_tick=0.5, start_at_wall=1.5)
    assert (end.outcome, end.reason) == ("aborted", "operator_abort")  # the stop request, 2 s in
    assert end.t_end is not None and end.t_end > 2.0 and 0 < waited < 5


def test_the_laws_integrators_start_from_zero_at_each_maneuver():
    """Each step of the plan is a new reference: the integrals start from zero there, not from
    what the last maneuver wound up (they do integrate in between)."""
    rt, _ = _runtime()
    sup, law = rt.ctl.supervisor, rt.ctl.law
    at_step: list[float] = []
    before: dict[float, np.ndarray] = {}
    step, integrate = sup.step, law.integrate

    def spy_step(t, state, grippers=None):
        status = step(t, state, grippers)
        if any(e.kind == "step" for e in status.events):
            at_step.append(t)
        return status

    def spy_integrate(q, sp, dt):
        before[rt.io.now()] = law.integrals
        integrate(q, sp, dt)

    sup.step, law.integrate = spy_step, spy_integrate

    def stop_at_16s(t: float, phase: str) -> None:
        if t >= 16.0:
            rt.request_stop("sigterm")

    rt.on_tick = stop_at_16s
    rt.run(max_time=60.0)
    assert len(at_step) >= 4  # rotate, translate, translate_2, preset of the default mission
    for t in at_step:
        assert np.all(before[t] == 0.0), (t, before[t])
    assert max(np.abs(v).max() for v in before.values()) > 1e-4


def test_the_first_ctrl_c_is_an_orderly_stop_the_second_one_closes_at_once():
    """Ctrl-C in the mission: the same stop path as SIGTERM (the base brought to rest, then the
    settle time); another Ctrl-C during that stop ends the run at once, valves closed."""
    rt, io = _runtime()
    hits: list[float] = []

    def interrupt_at(*times: float):
        pending = list(times)

        def tick(t: float, phase: str) -> None:
            if pending and t >= pending[0]:
                hits.append(pending.pop(0))
                raise KeyboardInterrupt
        return tick

    rt.on_tick = interrupt_at(6.0)
    end = rt.run(max_time=60.0)
    assert (end.outcome, end.reason) == ("aborted", "operator_abort") and len(hits) == 1
    assert end.stop["cause"] == "operator_abort" and end.stop["braking"]  # it was moving at 6 s
    assert end.rest["reached"] and end.t_stop >= end.rest["t_s"] + 1.0 - 1e-9
    rt, io = _runtime()
    hits.clear()
    rt.on_tick = interrupt_at(6.0, 6.1)
    end = rt.run(max_time=60.0)
    assert len(hits) == 2 and end.reason == "operator_abort" and end.t_stop < 6.2
    assert np.all(io.valves[-1].on_times == 0.0) and not end.rest["reached"]


def test_sim_and_run_refuse_a_start_timeout_that_is_not_a_positive_number(tmp_path):
    from typer.testing import CliRunner

    import testbed.cli.run  # noqa: F401  registers the commands
    import testbed.cli.sim  # noqa: F401
    from testbed.cli.main import app

    runner = CliRunner()
    for value in ("0", "-5", "nan"):
        r = runner.invoke(app, ["sim", "--truth", "--wait-start", "--start-timeout", value, "--no-telemetry",
                                "--no-record"])
        assert (r.exit_code, r.output) == (2, f"error: --start-timeout {float(value):g}: must be a number of "
                                              "seconds > 0\n")
    cfg = tmp_path / "lab.toml"
    cfg.write_text(default_toml_text())
    r = runner.invoke(app, ["run", "--config", str(cfg), "--camera", "0", "--target", "0", "0", "0",
                            "--start-timeout", "0", "--no-telemetry", "--no-record"])
    assert (r.exit_code, r.output) == (2, "error: --start-timeout 0: must be a number of seconds > 0\n")


def test_requests_are_judged_when_made_and_applied_at_the_next_tick():
    """The operator's commands and the process's stop: each reply says at once whether it is
    accepted and why; what is accepted acts at the next tick, whichever thread asked."""
    scen = load_scenario("default", CFG)
    plant = make_plant(CFG, scen, RunOptions(seed=1, io="truth", estimator="truth"))
    io = _RecordingIO(CFG, plant)
    params = RobotParams.from_config(CFG)
    geom = RobotGeometry(CFG)
    rt = Runtime(CFG, io, TruthSource(io), build_controller(CFG, params, np.asarray(scen.target_pose), geom),
                 SafetySupervisor(CFG, params, geometry=geom), wait_for_start=True)
    target = np.asarray(scen.target_pose, float) + [0.01, 0.0, 0.0]
    seen: dict[str, object] = {}
    advance = io.advance

    def operator(t_next: float) -> None:
        if rt.state is RuntimeState.WAITING and "target" not in seen:
            seen["target"] = rt.request_set_target(target, {"command": "target"})
            seen["target_now"] = rt.ctl.supervisor.target.copy()  # not yet: at the next tick
            seen["start"] = rt.request_start({"command": "start"})
            seen["again"] = rt.request_start()
        elif rt.state is RuntimeState.RUNNING and "late" not in seen:
            seen["late"] = rt.request_set_target(target)
            seen["applied"] = rt.ctl.supervisor.target.copy()
        elif rt.state is RuntimeState.RUNNING and io.now() > 1.0 and "stop" not in seen:
            seen["stop"] = True
            asker = threading.Thread(target=rt.request_stop, args=("sigterm",))
            asker.start()
            asker.join()
        advance(t_next)

    io.advance = operator
    end = rt.run(max_time=30.0)
    x, y, th = target
    assert seen["target"] == (True, f"target set to x {x:.3f} m, y {y:.3f} m, θ {np.degrees(th):.1f}°")
    assert np.all(seen["target_now"] == scen.target_pose) and np.all(seen["applied"] == target)
    assert seen["start"] == (True, "mission starting")
    assert seen["again"] == (False, "not waiting for a start (runtime is starting the mission)")
    assert seen["late"] == (False, "the target is set before the start (runtime is running)")
    assert (end.outcome, end.reason) == ("aborted", "operator_abort") and 1.0 < end.t_end <= 1.0 + 4 * rt.dt
    assert [(e.reason, e.detail) for e in end.events if e.kind == "operator"] == [
        ("target", {"command": "target"}), ("start", {"command": "start"})]
    assert rt.state is RuntimeState.ENDED
