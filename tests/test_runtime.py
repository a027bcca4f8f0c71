"""The runtime loop (testbed.runtime): orderly stop and start-up failure, on the mock's truth
(direct calls, fast); the full stack goes through the same loop (test_fullstack, test_faults)."""

from __future__ import annotations

import numpy as np

from testbed.config import default_config
from testbed.messages import ValveCommand
from testbed.model import RobotParams
from testbed.model.geometry import RobotGeometry
from testbed.plant_io import TruthIO, TruthSource
from testbed.runtime import RunEnd, Runtime, build_controller
from testbed.safety import SafetySupervisor
from testbed.scenario import load_scenario
from testbed.sim import RunOptions, make_plant

CFG = default_config()


class _RecordingIO(TruthIO):
    def __init__(self, cfg, plant):
        super().__init__(cfg, plant)
        self.valves: list[ValveCommand] = []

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
            rt.stop_requested = "sigterm"

    rt.on_tick = stop_at_5s
    end = rt.run(max_time=60.0)
    assert (end.outcome, end.reason) == ("aborted", "operator_abort")
    assert 5.0 <= end.t_end <= 5.0 + 2 * rt.dt
    assert end.t_stop >= end.t_end + 1.0  # the settle time was observed
    assert np.all(io.valves[-1].on_times == 0.0)
    assert io._hold is not None  # the last joint command was HOLD


def _timing_with_clocks(wall_step: float, cpu_step: float) -> tuple[RunEnd, dict]:
    """A 2 s run whose wall and CPU clocks advance by a fixed step at every reading."""
    rt, _ = _runtime()
    wall, cpu = iter(np.arange(10**6) * wall_step), iter(np.arange(10**6) * cpu_step)
    rt.wall = rt.timer.clock = lambda: float(next(wall))
    rt.timer.cpu_clock = lambda: float(next(cpu))

    def stop_at_2s(t: float, phase: str) -> None:
        if t >= 2.0:
            rt.stop_requested = "sigterm"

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
    io.safety_inputs = lambda t: base(t) | {"drive_faults": {"theta2": fault}}
    end = rt.run(max_time=60.0)
    assert (end.outcome, end.reason) == ("aborted", "startup")
    assert end.events[-1].detail["error"] == ("start-up did not complete within 3 s: devices not reporting "
                                              f"(drive fault: {fault})")
