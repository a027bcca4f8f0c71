"""The phase machine: explicit phases, typed transition reasons, HOLD/resume, ABORT."""

from __future__ import annotations

import numpy as np
from shapely.geometry import Point

from testbed.config import default_config, with_overrides
from testbed.control.phases import Phase, Reason
from testbed.control.supervisor import Supervisor
from testbed.messages import GripperState, RobotState
from testbed.mission.scenario import load_scenario
from testbed.model import RobotParams
from testbed.telemetry.payloads import setpoint_payload

CFG = default_config()


def _start(name: str = "default", cfg=CFG) -> tuple[Supervisor, RobotState]:
    scen = load_scenario(name, cfg)
    sup = Supervisor(cfg, RobotParams.from_config(cfg), np.asarray(scen.target_pose))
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


def _drifting(st: RobotState, v: np.ndarray, q: np.ndarray | None = None,
              object_pose: np.ndarray | None = None) -> RobotState:
    return RobotState(t=0.0, q=st.q if q is None else q, qd=st.qd,
                      object_pose=st.object_pose if object_pose is None else object_pose,
                      object_vel=np.array([v[0], v[1], 0.0]))


def test_the_last_alignment_leg_leads_a_drifting_rod_as_far_as_the_table_allows():
    """A random scenario's rod drifting at 3 mm/s toward the robot. The leg onto the pre-approach
    point ends where that point will be when the leg and the arm preset are over; a drift that
    would lead it off the table is followed up to the table's keep-out, not past it."""
    sup, st = _start("default")
    n_o = sup.geom.approach_direction(st.object_pose)
    c_pre = sup.goal.pre_approach(st)[0]
    preset = sup.moves.joint_move(sup.grasp_cfg.joints)(0.0, st).duration
    v = -0.003 * n_o
    leg = sup.alignment.last_leg(0.0, _drifting(st, v))
    end = leg.setpoint(leg.duration, st).centroid
    np.testing.assert_allclose(end, c_pre + v * (leg.duration + preset), atol=1e-3)
    assert np.linalg.norm(end - c_pre) > 0.04  # 3 mm/s over 12 s of leg and 4.6 s of preset
    fast = _drifting(st, -0.08 * n_o)  # would lead the robot ~1.5 m back, past the table edge
    end = sup.alignment.last_leg(0.0, fast).setpoint(1e3, fast).centroid
    assert sup.clearance.footprint_on_table(st.q, end)
    assert not sup.clearance.footprint_on_table(st.q, end - 0.005 * n_o)


def test_the_preset_spends_eps_a_only_while_the_layer_holds_against_the_table_edge():
    """The robot backed against the table edge, Γ 30 mm from the rod (inside ε_A = 50 mm): no
    room to back off. A rod at rest cannot reach Γ during the preset, so the arms go to their
    grasp joints; a rod closing at 10 mm/s would cover 45 mm meanwhile, so the plan stops with
    no_safe_path before any arm moves."""
    sup, st = _start("default")
    n_o = sup.geom.approach_direction(st.object_pose)
    q = st.q.copy()
    c = sup.moves.pose_now(st).centroid
    lo, hi = -1.0, 0.0  # the robot slid back along -n_o to the last position on the table
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if sup.clearance.footprint_on_table(q, c + mid * n_o) else (mid, hi)
    q[5:7] += hi * n_o
    disc = sup.geom.swept_region(q, sup.layer)
    obj = np.asarray(st.object_pose, float).copy()
    obj[:2] -= (disc.distance(sup.geom.object_polygon(obj)) - 0.030) * n_o
    assert abs(disc.distance(sup.geom.object_polygon(obj)) - 0.030) < 1e-4
    still = _drifting(st, np.zeros(2), q, obj)
    m = sup.alignment.preset(0.0, still)
    assert sup.phase is not Phase.ABORT and m.name == "joints"
    np.testing.assert_allclose(m.setpoint(m.duration, still).joints, sup.grasp_cfg.joints, atol=1e-9)
    sup.alignment.preset(0.0, _drifting(st, -0.010 * n_o, q, obj))
    assert sup.phase is Phase.ABORT and sup.reason == Reason.NO_SAFE_PATH.value


def test_the_approach_reports_the_contact_pose_it_is_heading_for():
    """Telemetry's maneuver goal: the approach's end is contact with both gripping points,
    tracked with the rod, not where the approach began."""
    sup, st = _start("default")
    approach = sup.alignment.approach(0.0, st)
    assert approach.end_pose() is approach.start  # nothing tracked yet
    goal_c, goal_th, n_o, _ = sup.goal.goal(st)
    sp = approach.setpoint(approach.duration, st)
    end = approach.end_pose()
    np.testing.assert_allclose(end.centroid, goal_c, atol=1e-12)
    assert end.theta0 == goal_th
    assert np.linalg.norm(end.centroid - approach.start.centroid) > 0.01
    # at the profile's end the reference has reached the contact pose
    np.testing.assert_allclose(sp.centroid, goal_c, atol=1e-6)
    payload = setpoint_payload(0.0, sp, approach)
    np.testing.assert_allclose(payload["maneuver"]["goal"], [*goal_c, goal_th], atol=1e-12)


# -- the planner against the monitor's floor ------------------------------------------------
def test_a_path_is_held_to_the_monitors_floor_exactly_not_at_samples():
    """A leg whose clearance dips between two 1-cm samples: the dip (to 18 mm, under the floor
    of 17 mm + the 1.5 mm tracking margin) is found; a dip to 19 mm passes. The floor is the
    monitor's for a step starting there: never below what the monitor will hold the step to."""
    sup, _ = _start("default")
    floor = sup.monitor.step_floor(0.10) + sup.track_margin
    assert floor == sup.layer - sup.monitor.start_slack + sup.track_margin > sup.monitor.step_floor(0.10)

    def v_dip(bottom: float):
        return lambda s: max(0.10 - s, bottom + abs(s - 0.505))  # 1 m/m, the bottom off the 1 cm grid

    samples = np.linspace(0.0, 1.0, 101)
    assert min(v_dip(0.018)(s) for s in samples) > floor  # sampling every 1 cm misses it
    assert not sup.clearance.clear_along(v_dip(0.018), 1.0, 1.0)
    assert sup.clearance.clear_along(v_dip(0.019), 1.0, 1.0)
    # a step that starts closer than the layer is held to where it starts, less the slack
    assert sup.clearance.clear_along(lambda s: 0.012 + 0.5 * s, 0.2, 1.0)
    assert not sup.clearance.clear_along(lambda s: 0.012 - 0.5 * s, 0.2, 1.0)


def test_the_grasp_configuration_and_the_preset_keep_the_arms_apart():
    """Requirement (a)(ii) at plan time: the grasp joints leave the arms the monitor's floor
    apart, and a preset whose straight line in joint space crosses the arms is refused."""
    sup, st = _start("default")
    q = st.q.copy()
    q[:4] = sup.grasp_cfg.joints
    assert sup.geom.self_clearances(q)[0] >= sup.layer + sup.track_margin
    assert sup.clearance.joint_path_clear(st.q, sup.grasp_cfg.joints)
    folded = np.array([0.7, 0.5, 2.4, -0.5])  # both arms reach in toward each other: they cross
    q[:4] = folded
    assert sup.geom.self_clearances(q)[0] == 0.0 and sup.geom.arm_admissible(q)  # C2 alone allows it
    assert not sup.goal.admissible(folded)
    assert not sup.clearance.joint_path_clear(st.q, folded)


def test_the_alignment_rotation_backs_off_a_rod_drifting_into_its_disc():
    """The rotation re-checked as the preset is: the robot a quarter turn from aligned, the disc
    its locked rotation sweeps 55 mm from the rod (ε_A + 5 mm). A rod at rest: it rotates; a rod
    closing at 10 mm/s would cover more than the 5 mm during the turn: the robot first backs
    straight away from it (a standoff), then rotates."""
    sup, st = _start("default")
    q = st.q.copy()
    q[4] += np.pi / 2
    start = RobotState(t=0.0, q=q, qd=st.qd, object_pose=st.object_pose, object_vel=np.zeros(3))
    c = sup.moves.pose_now(start).centroid
    rod = np.asarray(st.object_pose, float).copy()
    u = (c - rod[:2]) / np.linalg.norm(c - rod[:2])
    r = sup.geom.locked_radius(q, sup.layer)
    for _ in range(3):  # the rod moved along u until its gap to the disc is ε_A + 5 mm
        gap = max(0.0, float(sup.geom.object_polygon(rod).distance(Point(*c))) - r)
        rod[:2] -= (sup.cfg.control.eps_A + 0.005 - gap) * u
    still = sup.alignment.rotation(0.0, _drifting(start, np.zeros(2), q, rod))
    assert still.name == "rotate" and still.duration > 5.0 and sup.phase is Phase.P1_ALIGNMENT
    closing = _drifting(start, 0.010 * u, q, rod)
    m = sup.alignment.rotation(0.0, closing)
    assert m.name == "standoff" and sup.steps[0].name == "rotate"
    end = m.setpoint(m.duration, closing).centroid
    gap_after = float(sup.geom.object_polygon(rod).distance(Point(*end))) - r - sup.cfg.control.eps_A
    assert gap_after > 0.010 * still.duration  # from there the turn keeps ε_A at that closing speed


def test_the_plans_speed_is_the_configs_fraction_of_the_limit():
    """[control] cruise_speed_fraction: the retreat's reference moves at most that fraction of
    limits.base_speed, and a smaller fraction makes the same retreat slower and longer."""
    peaks, durations = [], []
    for frac in (0.8, 0.25):
        cfg = with_overrides(CFG, control={"cruise_speed_fraction": frac})
        sup, st = _start("case2", cfg)
        sup.step(0.0, st)
        assert sup.step_name == "retreat"
        m = sup.maneuver
        ts = np.linspace(0.0, m.duration, 2001)
        c = np.array([sup.setpoint(t, st).centroid for t in ts])
        v = np.linalg.norm(np.diff(c, axis=0), axis=1) / np.diff(ts)
        assert v.max() <= frac * cfg.limits.base_speed * (1 + 1e-9)
        peaks.append(v.max())
        durations.append(m.duration)
    assert peaks[1] < peaks[0] and durations[1] > durations[0]
