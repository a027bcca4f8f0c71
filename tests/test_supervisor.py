"""The phase machine: explicit phases, typed transition reasons, HOLD/resume, ABORT."""

from __future__ import annotations

import numpy as np

from testbed.config import default_config
from testbed.control.phases import Phase, Reason
from testbed.control.supervisor import Supervisor
from testbed.messages import GripperState, RobotState
from testbed.model import RobotParams
from testbed.scenario import load_scenario

CFG = default_config()


def _start(name: str = "default") -> tuple[Supervisor, RobotState]:
    scen = load_scenario(name, CFG)
    sup = Supervisor(CFG, RobotParams.from_config(CFG), np.asarray(scen.target_pose))
    st = RobotState(t=0.0, q=scen.q0(), qd=np.zeros(7), object_pose=np.asarray(scen.object_pose),
                    object_vel=np.zeros(3))
    sup.start(0.0, st)
    return sup, st


def _reasons(events) -> list[str]:
    return [e.reason for e in events if e.kind == "phase"]


def test_start_plans_the_alignment_with_a_typed_reason():
    sup, st = _start("case2")
    status = sup.step(0.0, st, GripperState(0.0, (False, False), (False, False)))
    assert sup.phase is Phase.P1_ALIGNMENT
    phase_events = [e for e in status.events if e.kind == "phase"]
    assert phase_events[0].reason == Reason.START.value
    assert phase_events[0].detail == {"from": "init", "to": "alignment", "detail": "alignment"}
    plan = next(e for e in status.events if e.kind == "plan")
    assert plan.detail["case"] == 2 and plan.detail["feasible"] is True
    assert sup.step_name == "retreat"
    # every maneuver is an elementary one: the retreat is a straight line, heading held
    sp0, sp1 = sup.setpoint(0.0, st), sup.setpoint(5.0, st)
    d = sp1.centroid - sp0.centroid
    assert np.linalg.norm(d) > 0 and abs(sp1.theta0 - sp0.theta0) < 1e-12
    np.testing.assert_allclose(d / np.linalg.norm(d), plan.detail["direction"], atol=1e-9)


def test_hold_freezes_and_resume_rebuilds_the_step():
    sup, st = _start("case2")
    sup.step(0.0, st)
    sup.hold(1.0)
    assert sup.phase is Phase.HOLD
    held = sup.setpoint(1.0, st)
    assert np.allclose(sup.setpoint(9.0, st).centroid, held.centroid)
    sup.resume(2.0, st)
    status = sup.step(2.0, st)
    assert sup.phase is Phase.P1_ALIGNMENT
    assert Reason.RESUME.value in _reasons(status.events)


def test_operator_abort_ends_aborted_and_holds():
    sup, st = _start()
    sup.step(0.0, st)
    sup.abort(3.0)
    status = sup.step(3.02, st)
    assert sup.phase is Phase.ABORT and sup.outcome == "aborted"
    assert _reasons(status.events) == [Reason.OPERATOR_ABORT.value]
    sp = sup.setpoint(3.04, st)
    np.testing.assert_allclose(sp.joints, st.q[:4])
    sup.abort(4.0)  # idempotent: no second transition
    assert sup.step(4.02, st).events == []


def test_infeasible_plan_is_reported_as_infeasible():
    sup, st = _start("case4_infeasible")
    status = sup.step(0.0, st)
    assert sup.phase is Phase.ABORT and sup.outcome == "infeasible"
    assert Reason.INFEASIBLE.value in _reasons(status.events)
