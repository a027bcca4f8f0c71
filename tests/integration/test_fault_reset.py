"""The operator's drive fault reset (`cmd/fault_reset`, `testbed ctl fault-reset`) in the real
loop: the mock's drives on the CAN bus, a run that waits for its start (truth mode, short)."""

from __future__ import annotations

import numpy as np

from testbed.backends.mock import BusIO, TruthSource
from testbed.loop.runtime import RunEnd, Runtime, build_controller
from testbed.loop.safety import SafetySupervisor, TripReason
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, make_plant
from testbed.model import RobotParams
from testbed.model.geometry import RobotGeometry


def _waiting_run(cfg, script: dict[float, object]) -> tuple[Runtime, list[str], RunEnd]:
    """A run that waits for its start; `script` maps run times to actions on the runtime (each
    called once, between ticks, as the operator's commands are); returns the runtime after the
    run, the replies of the actions that returned one, and how the run ended."""
    scen = load_scenario("default", cfg)
    plant = make_plant(cfg, scen, RunOptions(seed=1, io="bus", estimator="truth"))
    io = BusIO(cfg, plant, seed=1)
    params = RobotParams.from_config(cfg)
    geom = RobotGeometry(cfg)
    rt = Runtime(cfg, io, TruthSource(io), build_controller(cfg, params, np.asarray(scen.target_pose), geom),
                 SafetySupervisor(cfg, params, geometry=geom), wait_for_start=True)
    todo = sorted(script.items(), key=lambda x: x[0])
    replies: list[str] = []
    advance = io.advance

    def scripted(t_next: float) -> None:
        while todo and io.now() >= todo[0][0]:
            out = todo.pop(0)[1](rt)
            if out is not None:
                replies.append(out)
        advance(t_next)

    io.advance = scripted
    try:
        end = rt.run(max_time=5.0)
    finally:
        io.close()
    return rt, replies, end


def _fault(persistent: bool):
    return lambda rt: rt.io.mock.faults.drive_fault("theta2", 0x2310, persistent=persistent)


def _reset(rt: Runtime) -> str:
    ok, why = rt.request_fault_reset()
    return f"{'accepted' if ok else 'refused'}: {why}"


def _start(rt: Runtime) -> str:
    reply = rt.request_start()
    return "start accepted" if reply.accepted else f"start refused: {reply.why}"


def test_a_drive_fault_while_waiting_is_reset_and_the_mission_can_start(cfg):
    rt, replies, end = _waiting_run(cfg, {0.5: _fault(False), 0.7: _reset, 1.0: _start,
                                     1.6: lambda rt: rt.request_stop("sigterm")})
    fault = "theta2 (node 2) emcy 0x2310: continuous over-current"
    assert replies == [f"accepted: resetting {fault}", "start accepted"]
    drive = [e for e in rt.events if e.kind == "drive"]
    assert [(e.reason, e.detail) for e in drive] == [
        ("fault_reset", {"drive": "theta2 (node 2)", "cleared": "0x2310: continuous over-current"})]
    assert [e.reason for e in rt.events if e.kind == "safety"][-1] == "reset"
    assert TripReason.DRIVE_FAULT in [r.reason for r in rt.safety.history]
    # the mission ran (its start came after the reset), then the operator's stop ended it
    assert (end.outcome, end.reason) == ("aborted", "operator_abort") and end.t_end > 1.5


def test_a_reset_that_leaves_the_drive_in_fault_is_an_event_naming_it_and_its_emcy(cfg):
    rt, replies, end = _waiting_run(cfg, {0.5: _fault(True), 0.7: _reset, 1.0: _start,
                                     1.2: lambda rt: rt.request_stop("sigterm")})
    assert replies[1] == "start refused: safety tripped: drive_fault, stale_joints"
    (e,) = [e for e in rt.events if e.kind == "drive"]
    assert (e.reason, e.detail) == ("fault_reset_failed", {
        "drive": "theta2 (node 2)", "emcy": "0x2310: continuous over-current",
        "fault": "theta2 (node 2) emcy 0x2310: continuous over-current"})
    assert TripReason.DRIVE_FAULT in rt.safety.active  # still latched: the run never started
    assert (end.outcome, end.reason) == ("aborted", "startup")


def test_a_fault_reset_is_refused_unless_the_run_holds(cfg):
    rt, replies, _ = _waiting_run(cfg, {0.3: _reset, 0.5: _start, 0.7: _reset,
                                0.9: lambda rt: rt.request_stop("sigterm")})
    assert replies == ["refused: no drive fault latched", "start accepted",
                       "refused: a fault reset only while the run holds (runtime is running)"]
