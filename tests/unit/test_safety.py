"""Safety supervisor (docs/architecture.md §7): trips at their exact thresholds, latching
and reset, the safe state (valves closed or a bounded braking burn, joints holding,
grippers unchanged), limits that clamp without tripping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.config import with_overrides
from testbed.loop.safety import (
    ProposedActuation,
    SafetyInputs,
    SafetyState,
    SafetySupervisor,
    TripReason,
)
from testbed.messages import BaseWrench, GripperCommand, JointCommand, JointMode, RobotState, ValveCommand
from testbed.model import rot

Q0 = np.array([math.pi / 2, 0.3, math.pi / 2, -0.3, 0.0, 0.0, 0.0])
D = 1e-6  # the step across each threshold
T = 10.0  # the test time


@pytest.fixture
def make(cfg, geom):
    """An ARMED supervisor (armed at t = T - 1 on clean inputs)."""
    def _make(**kw) -> SafetySupervisor:
        s = SafetySupervisor(cfg, geometry=geom, **kw)
        t0 = T - 1.0
        s.step(t0, inputs(t0), ProposedActuation())
        assert s.arm(t0), s.blocking()
        return s
    return _make


def state(q=Q0, vc=(0.0, 0.0), w=0.0, sup: SafetySupervisor | None = None, grasped=False, t=T):
    """A RobotState with the base CENTROID moving at vc (table frame) and rate w."""
    q = np.asarray(q, float).copy()
    qd = np.zeros(7)
    qd[4] = w
    c = np.array([0.25, -0.20]) if sup is None else sup.c_body
    r = rot(q[4]) @ c
    qd[5:7] = np.asarray(vc, float) - w * np.array([-r[1], r[0]])
    return RobotState(t, q, qd, np.array([0.0, 1.0, 0.0]), np.zeros(3), grasped=grasped, source="ekf")


def inputs(t=T, **kw) -> SafetyInputs:
    base = dict(t_joints=t, t_gyro=t, t_vision=t, estimate_trusted=True, state=state(t=t))
    base.update(kw)
    return SafetyInputs(**base)


def wrench(f=(0.0, 0.0), tau=0.0, t=T):
    return ProposedActuation(wrench=BaseWrench(t, np.asarray(f, float), tau))


def reasons(out) -> list[TripReason]:
    return [e.reason for e in out.events]


# -- every trip at its exact threshold -------------------------------------------
def _speed_state(v, sup):
    return state(vc=(v, 0.0), sup=sup)


def _rate_state(w, sup):
    return state(w=w, sup=sup)


THRESHOLDS = [
    # reason, build inputs from (value) — value = threshold - D (no trip), + D (trip)
    (TripReason.STALE_JOINTS, lambda s, x: inputs(t_joints=T - x), lambda s: 3 / 250.0),
    (TripReason.STALE_GYRO, lambda s, x: inputs(t_gyro=T - x), lambda s: 0.020),
    (TripReason.STALE_VISION, lambda s, x: inputs(t_vision=T - x), lambda s: 0.250),
    (TripReason.SPEED_LIMIT, lambda s, x: inputs(state=_speed_state(x, s)), lambda s: 0.10),
    (TripReason.SPEED_LIMIT, lambda s, x: inputs(state=_rate_state(x, s)), lambda s: math.radians(20)),
    (TripReason.CLEARANCE, lambda s, x: inputs(clearance=2 * 0.02 - x), lambda s: 0.02),
]


@pytest.mark.parametrize("reason, build, threshold", THRESHOLDS,
                         ids=[f"{r.value}-{i}" for i, (r, _, _) in enumerate(THRESHOLDS)])
def test_trip_exactly_above_threshold(make, reason, build, threshold):
    for x, trips in ((threshold(None) - D, False), (threshold(None) + D, True)):
        s = make()
        out = s.step(T, build(s, x), ProposedActuation())
        assert (reason in reasons(out)) is trips, (x, reasons(out))
        assert (out.state is SafetyState.TRIPPED) is trips


def test_stale_joints_exact_multiple_of_cycles_does_not_trip(make):
    """On the virtual clock t = k/250: an age of exactly 3 cycles is not stale, 4 is."""
    s = make()
    k = 2500
    assert not s.step(k / 250, inputs(k / 250, t_joints=(k - 3) / 250), ProposedActuation()).events
    out = s.step((k + 1) / 250, inputs((k + 1) / 250, t_joints=(k - 3) / 250), ProposedActuation())
    assert reasons(out) == [TripReason.STALE_JOINTS]
    assert out.events[0].detail["cycles"] == pytest.approx(4.0)


def test_invalid_sample_does_not_refresh(make):
    s = make()
    s.step(T, inputs(t_gyro=T), ProposedActuation())
    out = s.step(T + 0.021, inputs(T + 0.021, t_gyro=T + 0.021, gyro_valid=False), ProposedActuation())
    assert reasons(out) == [TripReason.STALE_GYRO]
    assert out.events[0].detail["age_s"] == pytest.approx(0.021)
    # the health topic's ages are the same: the flagged sample did not make the gyro younger
    ages = s.sensor_ages(T + 0.021)
    assert ages["gyro"] == pytest.approx(0.021) and ages["joints"] == pytest.approx(0.0)


def test_overrun_budget(make, cfg):
    b = cfg.safety.overrun_budget
    s = make()
    assert not s.step(T, inputs(overruns_in_row=b, overruns_total=50), ProposedActuation()).events
    out = s.step(T + 0.004, inputs(T + 0.004, overruns_in_row=b + 1, overruns_total=51),
                 ProposedActuation())
    assert reasons(out) == [TripReason.OVERRUN]
    assert out.events[0].detail == {"reason": "overrun", "in_row": b + 1, "total": 51, "budget": b}


def test_geofence_includes_stopping_distance(make):
    v = 0.05
    for dx, trips in ((-D, False), (D, True)):
        s = make()
        a = s.brake_accel()
        assert a == pytest.approx(0.9 * 0.5 / 17.0)  # guaranteed 0.5 N × margin 0.9 / 17 kg
        d_stop = v * v / (2 * a)
        st = state(vc=(v, 0.0), sup=s)
        x_max = s.envelope.robot_points(st)[:, 0].max()
        q = Q0.copy()
        q[5] = (1.9 - d_stop) - x_max + dx  # table half-length 2.0 - keep-out 0.1
        out = s.step(T, inputs(state=state(q, vc=(v, 0.0), sup=s)), ProposedActuation())
        assert (TripReason.GEOFENCE in reasons(out)) is trips
        if trips:
            d = out.events[0].detail
            assert d["stopping_distance_m"] == pytest.approx(d_stop)
            assert d["excess_m"] == pytest.approx(D, abs=1e-9)


def test_geofence_counts_the_grasped_rod(make):
    s = make()
    q = Q0.copy()
    q[6] = 1.4 - 0.7  # the rod (centre y = 1) reaches 1.04, the robot about 0.5
    st = state(q, sup=s)
    ok = RobotState(T, st.q, st.qd, np.array([0.0, 0.7 + 0.68, 0.0]), np.zeros(3))
    assert not s.step(T, inputs(state=ok), ProposedActuation()).events
    held = RobotState(T, st.q, st.qd, np.array([0.0, 0.7 + 0.68, 0.0]), np.zeros(3), grasped=True)
    out = s.step(T, inputs(state=held, grasped=True), ProposedActuation())
    assert reasons(out) == [TripReason.GEOFENCE]


def test_joint_limit_c2(make, cfg):
    lim = math.pi - math.radians(cfg.limits.angle_margin_deg)  # C2 (4): |θ2| < π − ε̄
    for th2, trips in ((lim - D, False), (lim + D, True)):
        s = make()
        q = Q0.copy()
        q[1] = th2
        out = s.step(T, inputs(state=state(q)), ProposedActuation())
        assert (reasons(out) == [TripReason.JOINT_LIMIT]) is trips, reasons(out)
    s = make()
    q = Q0.copy()
    q[0] = -math.pi / 2  # arm 1 through the base
    out = s.step(T, inputs(state=state(q)), ProposedActuation())
    assert reasons(out) == [TripReason.JOINT_LIMIT]
    assert "outside C2" in out.events[0].detail["problems"][0]


def test_clearance_only_before_grasp(make):
    s = make()
    assert not s.step(T, inputs(clearance=0.0, grasped=True), ProposedActuation()).events
    assert not s.step(T, inputs(clearance=0.005, boundary_layer=0.005), ProposedActuation()).events
    out = s.step(T, inputs(clearance=0.004, boundary_layer=0.005, phase="P2"), ProposedActuation())
    assert reasons(out) == [TripReason.CLEARANCE]
    assert out.events[0].detail == {"reason": "clearance", "clearance_m": 0.004, "layer_m": 0.005,
                                    "phase": "P2"}


def test_non_monotone(make):
    s = make()
    for verdict in (None, True):
        assert not s.step(T, inputs(approach_monotone=verdict), ProposedActuation()).events
    assert reasons(s.step(T, inputs(approach_monotone=False), ProposedActuation())) == [
        TripReason.NON_MONOTONE]


def test_estimator_untrusted_while_moving(make):
    s = make()  # at rest, nothing proposed: an untrusted estimate alone is no trip
    assert not s.step(T, inputs(estimate_trusted=False), ProposedActuation()).events
    out = s.step(T, inputs(estimate_trusted=False), wrench((0.1, 0.0)))
    assert reasons(out) == [TripReason.ESTIMATOR]
    assert not out.braking  # no burn on an untrusted estimate
    s = make()
    s.step(T, inputs(state=state(vc=(0.01, 0.0), sup=s)), ProposedActuation())
    out = s.step(T + 0.02, inputs(T + 0.02, estimate_trusted=False), ProposedActuation())
    assert reasons(out) == [TripReason.ESTIMATOR]
    assert out.events[0].detail["was_moving"] is True


@pytest.mark.parametrize("kw, reason", [
    ({"estop_operator": True}, TripReason.ESTOP_OPERATOR),
    ({"estop_hardware": True}, TripReason.ESTOP_HARDWARE),
    ({"estop_hardware_stale": True}, TripReason.ESTOP_HARDWARE),
    ({"drive_faults": {"theta2": "theta2 (node 2) emcy 0x2310: overcurrent"}}, TripReason.DRIVE_FAULT),
    ({"heartbeat_lost": ("theta1p",)}, TripReason.HEARTBEAT_LOST),
    ({"bus_off": True}, TripReason.BUS_OFF),
])
def test_flag_trips(make, kw, reason):
    s = make()
    assert not s.step(T, inputs(error_passive=True), ProposedActuation()).events  # not a trip
    out = s.step(T + 0.004, inputs(T + 0.004, **kw), ProposedActuation())
    assert reasons(out) == [reason]
    ev = out.events[0]
    assert ev.kind == "safety" and isinstance(ev.reason, TripReason) and ev.reason == reason.value
    assert ev.t == T + 0.004
    assert out.quick_stop is (reason in (TripReason.DRIVE_FAULT, TripReason.HEARTBEAT_LOST))
    if reason is TripReason.DRIVE_FAULT:
        assert ev.detail["faults"] == {"theta2": "theta2 (node 2) emcy 0x2310: overcurrent"}


# -- the safe state -------------------------------------------------------------
def test_estop_acted_on_in_the_same_tick(make, cfg):
    s = make()
    prop = ProposedActuation(
        joints=JointCommand(T, JointMode.TORQUE, np.array([1.0, -1.0, 0.5, 0.0])),
        valves=ValveCommand(T, np.full(8, 0.05), 0.1),
        gripper=GripperCommand(T, (False, False)))
    s.step(T - 0.004, inputs(T - 0.004), ProposedActuation(gripper=GripperCommand(T, (True, True))))
    out = s.step(T, inputs(estop_operator=True), prop)
    assert out.state is SafetyState.TRIPPED and reasons(out) == [TripReason.ESTOP_OPERATOR]
    assert out.send_valves_now and np.all(out.valves.on_times == 0.0)
    assert out.valves.on_times.shape == (len(cfg.thrusters.valve),) and out.valves.t == T
    assert out.joints.mode is JointMode.HOLD and np.all(out.joints.torque == 0.0)
    np.testing.assert_array_equal(out.joints.position, Q0[:4])
    assert out.gripper.close == (True, True)  # a holding gripper is never opened
    assert not out.braking and np.all(out.wrench.force == 0.0) and out.wrench.torque == 0.0
    rec = s.history[0]
    assert (rec.reason, rec.t_detect, rec.t_safe, rec.time_to_safe) == (
        TripReason.ESTOP_OPERATOR, T, T, 0.0)


def test_latched_until_reset_when_cause_gone(make):
    s = make()
    s.step(T, inputs(estop_operator=True), ProposedActuation())
    out = s.step(T + 0.02, inputs(T + 0.02, estop_operator=True), wrench((0.2, 0.0)))
    assert not out.events  # one event per trip, not per tick
    assert not s.reset(T + 0.03)  # still pressed
    assert s.status().blocking == (TripReason.ESTOP_OPERATOR,)
    out = s.step(T + 0.04, inputs(T + 0.04), wrench((0.2, 0.0)))
    assert out.state is SafetyState.TRIPPED and np.all(out.wrench.force == 0.0)  # latched
    assert s.status().blocking == ()
    assert s.reset(T + 0.05)
    assert s.history[0].t_cleared == T + 0.05
    out = s.step(T + 0.06, inputs(T + 0.06), wrench((0.2, 0.0)))
    assert out.state is SafetyState.ARMED
    np.testing.assert_array_equal(out.wrench.force, [0.2, 0.0])


def test_reset_needs_fresh_data(make):
    s = make()
    s.step(T, inputs(t_vision=T - 0.3), ProposedActuation())
    assert not s.reset(T)
    s.step(T + 0.02, inputs(T + 0.02), ProposedActuation())
    assert s.reset(T + 0.02)


def test_second_trip_while_tripped_has_its_own_event(make):
    s = make()
    s.step(T, inputs(estop_operator=True), ProposedActuation())
    out = s.step(T + 0.004, inputs(T + 0.004, estop_operator=True, bus_off=True), ProposedActuation())
    assert reasons(out) == [TripReason.BUS_OFF]
    st = s.status()
    assert st.active == (TripReason.ESTOP_OPERATOR, TripReason.BUS_OFF) and st.t_trip == T


def test_disarmed_until_armed(cfg, geom):
    s = SafetySupervisor(cfg, geometry=geom)
    out = s.step(T, inputs(t_gyro=None), wrench((0.3, 0.0)))
    assert out.state is SafetyState.DISARMED and not out.events
    assert np.all(out.valves.on_times == 0.0) and out.joints.mode is JointMode.HOLD
    assert not s.arm(T)  # gyro never seen
    s.step(T + 0.004, inputs(T + 0.004), ProposedActuation())
    assert s.arm(T + 0.004) and s.status().state is SafetyState.ARMED


# -- braking burn ---------------------------------------------------------------
def test_braking_burn_opposes_velocity_bounded_then_zero(make):
    s = make()
    q = Q0.copy()
    q[4] = 0.7  # body frame rotated: the burn must be in body components
    v0 = np.array([0.06, -0.03])
    out = s.step(T, inputs(state=state(q, vc=v0, sup=s), estop_operator=True), wrench((0.3, 0.0)))
    assert out.braking and out.state is SafetyState.TRIPPED
    f_table = rot(0.7) @ out.wrench.force
    assert np.linalg.norm(out.wrench.force) == pytest.approx(s.envelope.brake_force)
    np.testing.assert_allclose(f_table / np.linalg.norm(f_table), -v0 / np.linalg.norm(v0), atol=1e-12)
    assert s.history[0].t_safe is None  # not safe until the burn ends
    assert not s.history[0].braking  # planned, not yet actuated
    s.on_valves_sent(s.filter_valves(T, ValveCommand(T, np.full(8, 0.09), 0.1)))
    assert s.history[0].braking and s.stop.pulses == 1
    # Integrate the base under the burn: the speed falls, the burn stops at rest.
    m = s.envelope.total_mass(False)
    v, t, dt = v0.copy(), T, 0.02
    n = 0
    while out.braking:
        v = v + rot(0.7) @ out.wrench.force / m * dt
        t += dt
        n += 1
        out = s.step(t, inputs(t, state=state(q, vc=v, sup=s), estop_operator=True), ProposedActuation())
        assert n < 1000
    # Full force down to the speed one valve period of it removes (a T), then what stops the
    # base within a period (m v / T): an exponential with time constant T to the burn's floor.
    a, T_pwm = s.envelope.brake_force / m, s.envelope.pwm_period
    t_nominal = (np.linalg.norm(v0) - a * T_pwm) / a + T_pwm * math.log(a * T_pwm / s.brake.brake_speed)
    assert t - T == pytest.approx(t_nominal, abs=2 * dt)
    assert s.brake.brake_speed < s.stop_speed and np.linalg.norm(v) <= s.brake.brake_speed
    assert out.send_valves_now and np.all(out.valves.on_times == 0.0) and np.all(out.wrench.force == 0)
    # the pulse sent at T (90 ms) ended long before: the safe state is the burn's end
    assert s.history[0].t_safe == t and s.status().t_safe == t and s.stop.t_safe == t


def test_the_safe_state_waits_for_the_last_pulse_sent(make):
    """What was sent, not what was planned: a pulse still on keeps the safe state away."""
    s = make()
    st = state(vc=(0.003, 0.0), sup=s)
    s.step(T, inputs(state=st, estop_operator=True), ProposedActuation())
    s.on_valves_sent(s.filter_valves(T, ValveCommand(T, np.full(8, 0.05), 0.1)))
    assert s.braking and s.stop.braking
    rest = state(vc=(0.0, 0.0), sup=s)
    out = s.step(T + 0.02, inputs(T + 0.02, state=rest, estop_operator=True), ProposedActuation())
    assert not out.braking and out.send_valves_now  # the burn is over, its pulse (to T + 50 ms) is not
    assert s.stop.t_safe is None
    s.on_valves_sent(out.valves)  # the zeros the runtime sends at once close them
    assert s.stop.t_safe == T + 0.02 and s.history[0].t_safe == T + 0.02


def test_braking_is_time_bounded(make):
    """An estimate that never slows (e.g. a stuck valve) cannot keep the burn going."""
    s = make()
    v0 = (0.08, 0.0)
    out = s.step(T, inputs(state=state(vc=v0, sup=s), estop_operator=True), ProposedActuation())
    t_end = T + 1.5 * 0.08 / s.brake_accel()
    t = T
    while out.braking:
        assert not s.reset(t)  # no reset during the burn
        t = round(t + 0.02, 9)
        out = s.step(t, inputs(t, state=state(vc=v0, sup=s)), ProposedActuation())
    assert t_end <= t < t_end + 0.02 + 1e-9
    assert np.all(out.valves.on_times == 0.0) and out.send_valves_now


def test_a_stop_control_proposes_is_the_same_stop_without_a_trip(make):
    """The mission ended (an abort of the supervisor or the operator, or done): the same burn,
    the same safe state, no trip event; the rest watch on the estimate says when it is over."""
    s = make()
    moving = state(vc=(0.0, 0.02), sup=s)
    out = s.step(T, inputs(state=moving), ProposedActuation(stop="operator_abort"))
    assert out.state is SafetyState.STOPPING and out.braking and out.send_valves_now and not out.events
    assert s.history == [] and (s.stop.cause, s.stop.tripped, s.stop.burn) == ("operator_abort", False, True)
    assert out.joints.mode is JointMode.HOLD
    t = T
    while out.braking:
        t = round(t + 0.02, 9)
        out = s.step(t, inputs(t, state=state(vc=(0.0, 0.0), sup=s)), ProposedActuation(stop="operator_abort"))
    assert s.stop.t_safe == t and s.status().stop is s.stop
    for k in range(1, 8):  # at rest on the estimate once its 0.1 s window has settled
        s.step(t + 0.02 * k, inputs(t + 0.02 * k, state=state(sup=s)), ProposedActuation(stop="operator_abort"))
    rest = s.status().rest
    assert rest.reached and t <= rest.t_s <= t + 0.1 and rest.cause == "operator_abort"
    assert s.reset(t + 0.14) and s.state is SafetyState.ARMED and s.stop is None


def test_a_base_pushed_during_the_stop_is_braked_again_within_the_stops_budget(make):
    """A stop that found the base at rest, then a push: the motion gets a burn, whose bound
    follows the motion at its fastest; all the burns of the stop last at most max_brake_time."""
    s = make()
    out = s.step(T, inputs(estop_operator=True), ProposedActuation())
    assert not out.braking and not s.stop.burn  # at rest: nothing to brake
    for k in range(1, 6):
        s.step(T + 0.02 * k, inputs(T + 0.02 * k, estop_operator=True), ProposedActuation())
    assert s.rest.at_rest_since is not None
    t, v, burning = T + 0.1, 0.0, 0.0
    while t < T + 20.0:
        t = round(t + 0.02, 9)
        v = min(v + 0.002, 0.06)  # pushed on: faster and faster, then a steady 60 mm/s
        out = s.step(t, inputs(t, state=state(vc=(v, 0.0), sup=s), estop_operator=True), ProposedActuation())
        burning += 0.02 * out.braking
    assert s.stop.burn and not s.braking
    # longer than the bound the first instant's 2 mm/s gave (1.5 × 0.08 s), never past the budget
    assert 1.5 * 0.06 / s.brake_accel() <= burning <= s.max_brake_time + 0.02


def test_no_burn_on_bus_off_and_burn_cut_by_it(make):
    for kw in ({"bus_off": True}, {"estop_hardware": True}):
        s = make()
        out = s.step(T, inputs(state=state(vc=(0.05, 0.0), sup=s), **kw), ProposedActuation())
        assert not out.braking and np.all(out.valves.on_times == 0.0) and out.send_valves_now
    s = make()
    assert s.step(T, inputs(state=state(vc=(0.05, 0.0), sup=s), estop_operator=True),
                  ProposedActuation()).braking
    out = s.step(T + 0.02, inputs(T + 0.02, state=state(vc=(0.05, 0.0), sup=s), bus_off=True),
                 ProposedActuation())
    assert reasons(out) == [TripReason.BUS_OFF] and not out.braking
    assert np.all(out.valves.on_times == 0.0) and out.send_valves_now


def test_burn_valves_keep_only_opposing_ones(make, cfg):
    s = make()
    st = state(vc=(0.05, 0.0), sup=s)  # θ0 = 0: body = table; moving +e_x
    valves = ValveCommand(T, np.full(8, 0.05), 0.1)
    out = s.step(T, inputs(state=st, estop_operator=True), ProposedActuation(valves=valves))
    dirs = np.array([v.direction for v in cfg.thrusters.valve])
    kept = out.valves.on_times > 0
    assert out.braking and kept.any()
    assert np.all(dirs[kept, 0] < 0)  # only the −e_x valves push
    assert np.all(out.valves.on_times <= 0.05)


# -- limits (no trip) ------------------------------------------------------------
def test_joint_torque_clamped_without_trip(make):
    s = make()
    cmd = JointCommand(T, JointMode.POSITION, np.array([12.0, -11.0, 3.0, 10.0]), Q0[:4])
    out = s.step(T, inputs(), ProposedActuation(joints=cmd))
    assert out.state is SafetyState.LIMITING and not out.events and out.limited == ("joint_torque",)
    np.testing.assert_array_equal(out.joints.torque, [10.0, -10.0, 3.0, 10.0])
    assert out.joints.mode is JointMode.POSITION
    np.testing.assert_array_equal(out.joints.position, Q0[:4])
    out = s.step(T + 0.004, inputs(T + 0.004), ProposedActuation(joints=cmd))
    assert s.status().active == ()


def test_speed_growth_removed_near_limit(make):
    s = make()
    q = Q0.copy()
    q[4] = 0.5
    v = 0.095  # ≥ 0.9 × 0.1 m/s, below the trip
    vdir = np.array([math.cos(1.0), math.sin(1.0)])
    st = state(q, vc=v * vdir, sup=s)
    u_body = rot(0.5).T @ vdir
    perp = np.array([-u_body[1], u_body[0]])
    f = 0.3 * u_body + 0.1 * perp  # accelerating + sideways
    out = s.step(T, inputs(state=st), wrench(f))
    assert out.state is SafetyState.LIMITING and not out.events
    np.testing.assert_allclose(out.wrench.force, 0.1 * perp, atol=1e-12)
    out = s.step(T, inputs(state=st), wrench(-0.3 * u_body))  # braking is left alone
    assert out.state is SafetyState.ARMED
    np.testing.assert_allclose(out.wrench.force, -0.3 * u_body)
    slow = state(q, vc=0.08 * vdir, sup=s)
    out = s.step(T, inputs(state=slow), wrench(f))
    np.testing.assert_allclose(out.wrench.force, f)


def test_rate_growth_and_accelerating_valves_removed(make, cfg):
    s = make()
    w = 0.95 * math.radians(20)
    st = state(w=w, sup=s)
    out = s.step(T, inputs(state=st), wrench((0.0, 0.0), 0.05))
    assert out.wrench.torque == 0.0 and out.limited == ("base_rate",)
    assert s.step(T, inputs(state=st), wrench((0.0, 0.0), -0.05)).wrench.torque == -0.05
    on = np.full(8, 0.03)
    out = s.step(T, inputs(state=st), ProposedActuation(valves=ValveCommand(T, on, 0.1)))
    assert not out.events and out.limited == ("valves",)
    tau = s.envelope.valve_wrench[2]
    np.testing.assert_array_equal(out.valves.on_times, np.where(tau > 1e-12, 0.0, 0.03))


def test_status_for_telemetry(make):
    s = make()
    st = s.status()
    assert (st.state, st.active, st.t_trip, st.braking) == (SafetyState.ARMED, (), None, False)
    s.step(T, inputs(heartbeat_lost=("theta1",), error_passive=True), ProposedActuation())
    st = s.status()
    assert st.state == "tripped" and st.active == (TripReason.HEARTBEAT_LOST,)
    assert st.t_trip == T and st.t_safe == T and st.error_passive and st.trips_total == 1


def test_filter_valves_is_the_valve_stage_of_the_last_step(make):
    s = make()
    st = state(vc=(0.095, 0.0), sup=s)  # near the limit, moving +e_x (θ0 = 0)
    s.step(T, inputs(state=st), wrench((0.0, 0.0)))
    cmd = ValveCommand(T, np.full(8, 0.03), 0.1)
    out = s.filter_valves(T, cmd)
    pushes_x = s.envelope.valve_wrench[0]
    np.testing.assert_array_equal(out.on_times, np.where(pushes_x > 0, 0.0, 0.03))
    assert s.status().state is SafetyState.LIMITING and "valves" in s.status().limited
    # the trip tick of a burn replaces the period under way at once with the burn's valves
    trip = s.step(T + 0.02, inputs(T + 0.02, state=st, estop_operator=True), wrench((0.1, 0.0)))
    assert trip.braking and trip.send_valves_now and trip.valves is None
    burn = s.filter_valves(T + 0.02, ValveCommand(T + 0.02, np.full(8, 0.03), 0.1))
    np.testing.assert_array_equal(burn.on_times, np.where(pushes_x < 0, 0.03, 0.0))
    s2 = make()
    s2.step(T, inputs(bus_off=True), ProposedActuation())
    assert np.all(s2.filter_valves(T, cmd).on_times == 0.0)


def test_joint_limit_check_agrees_with_exact_c2(make, geom):
    """The supervisor's fast C2 test equals RobotGeometry.arm_admissible (shapely)."""
    s = make()
    rng = np.random.default_rng(7)
    n_out = 0
    for _ in range(300):
        q = np.r_[rng.uniform(-math.pi, math.pi, 4), rng.uniform(-3, 3), rng.uniform(-1, 1, 2)]
        exact = geom.arm_admissible(q)
        assert s.envelope.arms_admissible(q) is exact, q
        n_out += not exact
    assert 50 < n_out < 250  # both sides sampled


def test_the_burn_follows_the_safety_sections_tuning(cfg, geom):
    """[safety] sets the rest threshold a burn starts above, and the braking force: a base at
    3 mm/s is braked with stop_speed 2 mm/s, not with 4 mm/s; half the thrust margin halves the
    burn's force on a fast base."""
    def tripped(vc, **safety):
        s = SafetySupervisor(with_overrides(cfg, safety=safety), geometry=geom)
        s.step(T - 1.0, inputs(T - 1.0), ProposedActuation())
        assert s.arm(T - 1.0)
        return s, s.step(T, inputs(state=state(vc=vc, sup=s), estop_operator=True), ProposedActuation())

    assert tripped((0.003, 0.0))[1].braking
    s, out = tripped((0.003, 0.0), stop_speed=0.004)
    assert not out.braking and not s.stop.burn
    full = np.linalg.norm(tripped((0.06, 0.0))[1].wrench.force)
    half = np.linalg.norm(tripped((0.06, 0.0), thrust_margin=0.45)[1].wrench.force)
    assert half == pytest.approx(0.5 * full, rel=1e-9) and full == pytest.approx(0.45, abs=0.005)  # bring-up.md


def test_reach_disks_hold_every_fence_point(make):
    """The geofence skips building the robot's points when its reach disks are inside the
    fence: on random poses (arms in any configuration, the rod held or not), every point is
    inside whenever the disks say so, and near the fence the disks do not say so."""
    s = make()
    env = s.envelope
    rng = np.random.default_rng(3)
    said_inside = 0
    for _ in range(3000):
        q = np.r_[rng.uniform(-math.pi, math.pi, 5), rng.uniform(-1.5, 1.5, 2)]
        grasped = bool(rng.integers(2))
        obj = np.r_[q[5:7] + rng.uniform(-0.8, 0.8, 2), rng.uniform(-math.pi, math.pi)]
        st = RobotState(T, q, np.zeros(7), obj, np.zeros(3), grasped=grasped)
        lim = env.fence - rng.uniform(0.0, 0.3)
        if env.surely_inside(st, grasped, lim):
            said_inside += 1
            assert (np.abs(env.robot_points(st)) < lim).all()
    assert said_inside > 300
    q = Q0.copy()
    q[5] = env.fence[0] - 0.3  # a point within the reach of the fence
    assert not env.surely_inside(state(q, sup=s), False, env.fence)
