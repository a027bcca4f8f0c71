"""The mock testbed's physics: thrusters, tilt, grasp, contacts, determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from testbed.config import default_config
from testbed.mocksim import mjcf
from testbed.mocksim.imperfections import Imperfections
from testbed.mocksim.mjcf import G0
from testbed.mocksim.plant import ContactEvent, GraspEvent, MockPlant
from testbed.mocksim.thrusters import TANK_GAS_MASS
from testbed.model import DualArmModel, RobotParams, rot

CFG = default_config()
MODEL = DualArmModel(RobotParams.from_config(CFG))
IDEAL = Imperfections.none()
SPREAD = np.array([1.5, 0.2, 1.6, -0.2, 0.0, 0.0, 0.0])  # arms forward, clear of everything
FAR_OBJECT = np.array([1.4, 1.0, 0.0])
VALVE = 0  # FL_x
FORCE = CFG.thrusters.valve[VALVE].force
T = CFG.thrusters


def _ideal_plant(**kw) -> MockPlant:
    return MockPlant(CFG, imperfections=IDEAL, **kw)


def _pulse_train(plant: MockPlant, valve: int, open_for: float, t0: float = 0.0) -> None:
    """Command valve `valve` so that it is open (after its delays) for exactly `open_for` s:
    whole PWM periods back to back, the coil on for open_for + open_delay - close_delay."""
    opening, closing = plant.valve_delays()
    coil = open_for + opening[valve] - closing[valve]
    n = len(opening)
    t = t0
    while coil > 1e-12:
        on = np.zeros(n)
        on[valve] = min(coil, T.pwm_period)
        plant.step(t - plant.t)
        plant.set_valve_command(t, on)
        coil -= on[valve]
        t += T.pwm_period
    plant.step(0.05 + t - plant.t)


def _robot_com(q: np.ndarray) -> np.ndarray:
    p = MODEL.params
    m = np.array([p.m0, p.m1, p.m2, p.m1p, p.m2p])
    return m @ MODEL.centroids(q) / m.sum()


# -- conservation and the thrusters ----------------------------------------------
def test_no_input_conserves_momentum_and_energy():
    plant = _ideal_plant()
    qd0 = np.array([0.03, -0.02, -0.04, 0.05, 0.2, 0.02, -0.015])
    plant.reset(SPREAD, FAR_OBJECT, qd0)
    P0, L0 = MODEL.momentum(SPREAD, qd0)
    E0 = MODEL.kinetic_energy(SPREAD, qd0)
    plant.step(10.0)
    tr = plant.truth()
    P1, L1 = MODEL.momentum(tr.q, tr.qd)
    assert np.linalg.norm(P1 - P0) / np.linalg.norm(P0) < 1e-8
    assert abs(L1 - L0) / abs(L0) < 1e-8
    assert abs(MODEL.kinetic_energy(tr.q, tr.qd) - E0) / E0 < 1e-8
    assert plant.collision_count() == 0 and plant.t == pytest.approx(10.0, abs=1e-12)


def test_one_valve_open_for_one_second_gives_its_impulse_exactly():
    plant = _ideal_plant(tank_mass=math.inf)  # constant pressure: impulse = F · 1 s
    plant.reset(SPREAD, FAR_OBJECT)
    _pulse_train(plant, VALVE, 1.0)
    tr = plant.truth()
    assert tr.impulse_Ns == pytest.approx(FORCE * 1.0, rel=1e-9)
    # The impulse went into the robot: |ΔP| = F·1 s up to the small rotation it causes.
    P, _ = MODEL.momentum(tr.q, tr.qd)
    assert np.linalg.norm(P) == pytest.approx(FORCE, rel=2e-3)
    assert plant.valve_open_mask() == 0


@pytest.mark.parametrize("t0", [0.0123456, 0.0005])
def test_sub_step_valve_timing_is_integrated_exactly(t0):
    plant = _ideal_plant(tank_mass=math.inf)
    plant.reset(SPREAD, FAR_OBJECT)
    plant.step(0.002)
    on = np.zeros(8)
    on[3] = 0.0371  # edges at t0 + 0.0371 + 3 ms etc., mid-step
    plant.set_valve_command(plant.t + t0, on)
    plant.step(0.2)
    expected = FORCE * (0.0371 + T.close_delay - T.open_delay)
    assert plant.truth().impulse_Ns == pytest.approx(expected, rel=1e-9)


def test_short_pulse_below_the_delays_never_opens_the_valve():
    plant = _ideal_plant()
    plant.reset(SPREAD, FAR_OBJECT)
    on = np.zeros(8)
    on[2] = 0.5 * (T.open_delay - T.close_delay)
    plant.set_valve_command(0.0, on)
    plant.step(0.1)
    assert plant.truth().impulse_Ns == 0.0


def test_impulse_within_the_scatter_and_gas_law():
    imp = Imperfections.default(5, CFG).only("thrust_scale", "open_delay_scale",
                                              "close_delay_scale")
    plant = MockPlant(CFG, imperfections=imp)
    plant.reset(SPREAD, FAR_OBJECT)
    _pulse_train(plant, VALVE, 1.0)
    tr = plant.truth()
    assert 0.9 * FORCE < tr.impulse_Ns < 1.1 * FORCE
    # exactly the scattered force times the on-time, less the pressure drop (< 1e-3)
    assert tr.impulse_Ns == pytest.approx(imp.thrust_scale[VALVE] * FORCE, rel=1e-3)
    assert tr.gas_used_kg == pytest.approx(tr.impulse_Ns / (T.isp * G0), rel=1e-12)
    assert plant.supply_pressure() == pytest.approx(
        T.supply_pressure * (1 - tr.gas_used_kg / TANK_GAS_MASS), rel=1e-12)
    assert plant.supply_pressure() < T.supply_pressure


def test_valve_open_mask_follows_the_delays():
    plant = _ideal_plant()
    plant.reset(SPREAD, FAR_OBJECT)
    on = np.zeros(8)
    on[[1, 6]] = 0.020
    plant.set_valve_command(0.0, on)
    plant.step(0.003)
    assert plant.valve_open_mask() == 0  # open delay 4 ms
    plant.step(0.002)
    assert plant.valve_open_mask() == (1 << 1) | (1 << 6)
    plant.step(0.017)  # coil off at 20 ms, valve shut at 23 ms
    assert plant.valve_open_mask() == 0b01000010
    plant.step(0.002)
    assert plant.valve_open_mask() == 0


def test_stuck_open_and_stuck_closed_valves():
    plant = _ideal_plant(tank_mass=math.inf)
    plant.reset(SPREAD, FAR_OBJECT)
    plant.inject("valve_stuck_open", valve=4)
    plant.step(0.5)  # no command at all
    assert plant.valve_open_mask() == 1 << 4
    assert plant.truth().impulse_Ns == pytest.approx(0.5 * FORCE, rel=1e-12)
    plant.inject("valve_ok", valve=4)
    plant.inject("valve_stuck_closed", valve=5)
    on = np.zeros(8)
    on[5] = 0.1
    plant.set_valve_command(plant.t, on)
    plant.step(0.2)
    assert plant.truth().impulse_Ns == pytest.approx(0.5 * FORCE, rel=1e-12)
    # by name, for a while (a scenario's [[faults]] entry)
    plant.inject("valve_stuck_open", valve="RR_y", duration=0.3)
    plant.step(0.2)
    assert plant.valve_open_mask() == 1 << 7
    plant.step(0.1)
    assert plant.valve_open_mask() == 0
    assert plant.truth().impulse_Ns == pytest.approx(0.8 * FORCE, rel=1e-12)
    with pytest.raises(ValueError, match=r"inject: unknown fault 'valve_on_fire'"):
        plant.inject("valve_on_fire", valve=1)
    with pytest.raises(ValueError, match=r"valve must be an index 0\.\.7 or a name \(FL_x, "):
        plant.inject("valve_stuck_open", valve=9)
    with pytest.raises(ValueError, match=r"duration must be a number of seconds >= 0, got -1"):
        plant.inject("valve_stuck_open", valve=2, duration=-1)


# -- table tilt -------------------------------------------------------------------
def test_tilt_makes_the_free_robot_drift_as_g_sin_tilt_says():
    tilt, direction = math.asin(1e-4), 0.7
    plant = MockPlant(CFG, imperfections=replace(IDEAL, tilt=tilt, tilt_direction=direction))
    qd0 = np.array([0.02, -0.03, 0.01, 0.02, 0.05, 0.0, 0.0])  # internal motion too
    plant.reset(SPREAD, FAR_OBJECT, qd0)
    c0 = _robot_com(SPREAD)
    v0 = MODEL.momentum(SPREAD, qd0)[0] / MODEL.total_mass
    t = 5.0
    plant.step(t)
    tr = plant.truth()
    a = G0 * math.sin(tilt) * np.array([math.cos(direction), math.sin(direction)])
    expected = c0 + v0 * t + 0.5 * a * t**2
    drift = np.linalg.norm(0.5 * a * t**2)  # 12 mm
    assert np.linalg.norm(_robot_com(tr.q) - expected) < 1e-6 * drift
    # the free object slides the same way
    np.testing.assert_allclose(tr.object_pose[:2] - FAR_OBJECT[:2], 0.5 * a * t**2, rtol=1e-9)


# -- grasp ----------------------------------------------------------------------------
def _grasp_state(y_offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Robot at the origin, aligned (n_R = n_o = +y), both end-effectors on their gripping
    points with link 2 along the approach; the object `y_offset` further away."""
    p, o = MODEL.params, CFG.object
    spacing = o.gripping_points[1][0] - o.gripping_points[0][0]
    th1 = math.acos((p.w - spacing) / (2 * p.l1))
    q = np.array([th1, math.pi / 2 - th1, math.pi - th1, th1 - math.pi / 2, 0.0, 0.0, 0.0])
    tips = MODEL.end_effectors(q)
    centre = tips.mean(axis=0) - np.asarray(o.gripping_points).mean(axis=0)
    return q, np.array([centre[0], centre[1] + y_offset, 0.0])


def _object_in_link2(plant: MockPlant, arm: int) -> np.ndarray:
    pose = plant.body_pose(("link2", "link2p")[arm])
    obj = plant.truth().object_pose
    return np.array([*(rot(pose[2]).T @ (obj[:2] - pose[:2])), obj[2] - pose[2]])


def test_welded_object_moves_with_the_grippers():
    plant = _ideal_plant()
    q, obj = _grasp_state()
    plant.reset(q, obj)
    np.testing.assert_allclose(MODEL.end_effectors(q)[0],
                               plant.site_position("grip0")[:2], atol=1e-12)
    plant.set_gripper(0, True)
    plant.set_gripper(1, True)
    plant.step(CFG.grippers.close_time - 0.01)
    assert plant.gripper_state() == ((False, False), (False, False))
    plant.step(0.01)
    assert plant.gripper_state() == ((True, True), (True, True))
    grasps = [e for e in plant.events() if isinstance(e, GraspEvent)]
    assert [(g.arm, g.success, g.reason) for g in grasps] == [(0, True, "attached"),
                                                             (1, True, "attached")]
    rel0 = [_object_in_link2(plant, a) for a in (0, 1)]
    # Push the base with a stuck-open valve and wave the joints: the object follows.
    plant.inject("valve_stuck_open", valve=1)
    plant.set_joint_torques(np.array([0.05, -0.05, -0.05, 0.05]))
    plant.step(2.0)
    tr = plant.truth()
    assert np.linalg.norm(tr.object_pose[:2] - obj[:2]) > 0.01
    for a in (0, 1):
        np.testing.assert_allclose(_object_in_link2(plant, a), rel0[a], atol=2e-4)
    assert tr.grasped == (True, True) and tr.robot_state().grasped
    assert grasps[0].as_event().detail["success"] is True
    assert plant.collision_count() == 0  # grippers at their points are no collision
    # Opening releases: both y valves (force along -e_y) pull the robot back, the
    # object stays behind.
    plant.set_joint_torques(np.zeros(4))
    plant.inject("valve_stuck_open", valve=3)
    plant.set_gripper(0, False)
    plant.set_gripper(1, False)
    assert plant.gripper_state() == ((False, False), (False, False))
    assert plant.data.eq_active.tolist() == [0, 0]
    plant.step(1.0)
    for a in (0, 1):
        assert np.linalg.norm(_object_in_link2(plant, a)[:2] - rel0[a][:2]) > 0.005


def test_gripper_closed_2cm_away_does_not_attach_and_says_why():
    plant = _ideal_plant()
    q, obj = _grasp_state(y_offset=0.02)
    plant.reset(q, obj)
    plant.set_gripper(0, True)
    plant.step(0.25)
    closed, holding = plant.gripper_state()
    assert closed == (True, False) and holding == (False, False)
    (ev,) = [e for e in plant.events() if isinstance(e, GraspEvent)]
    assert (ev.arm, ev.success, ev.reason) == (0, False, "outside tolerance")
    assert ev.position_error == pytest.approx(0.02, abs=1e-6)
    assert ev.t == pytest.approx(CFG.grippers.close_time, abs=1e-12)
    plant.step(0.2)
    assert np.allclose(plant.truth().object_pose, obj)  # not carried along


# -- contacts -------------------------------------------------------------------------
def _collisions(plant: MockPlant) -> list[ContactEvent]:
    return [e for e in plant.events() if isinstance(e, ContactEvent) and e.collision]


def test_contact_recorded_when_an_arm_is_driven_into_the_base():
    plant = _ideal_plant()
    plant.reset(np.array([0.35, -0.5, 1.4, 0.0, 0.0, 0.0, 0.0]), FAR_OBJECT)
    plant.set_joint_torques(np.array([0.0, -0.5, 0.0, 0.0]))
    plant.step(1.0)
    hits = _collisions(plant)
    assert hits and hits[0].kind == "arm_base"
    assert set(hits[0].bodies) == {"link2", "base"}
    assert hits[0].depth > 0 and hits[0].t > 0
    assert plant.collision_count() == len(hits) == plant.truth().contacts
    ev = hits[0].as_event()
    assert (ev.kind, ev.reason) == ("contact", "arm_base")
    assert ev.detail["bodies"] == list(hits[0].bodies)


def test_contact_recorded_when_an_arm_is_driven_into_the_object():
    plant = _ideal_plant()
    plant.reset(np.array([math.pi / 2, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0]),
                np.array([0.25, 0.40, 0.0]))  # 35 mm right of arm 1's gripper
    assert plant.collision_count() == 0
    plant.set_joint_torques(np.array([0.0, -0.2, 0.0, 0.0]))  # link 2 swings right
    plant.step(1.0)
    hits = _collisions(plant)
    assert hits and hits[0].kind == "robot_object"
    assert "object" in hits[0].bodies
    assert np.linalg.norm(plant.truth().object_vel[:2]) > 0  # it was pushed


def test_table_keep_out_entry_counted_once():
    plant = _ideal_plant()
    x_edge = CFG.table.size[0] / 2 - CFG.table.keep_out - CFG.base.x_range[1]
    qd = np.zeros(7)
    qd[5] = 0.05  # drifting toward +x at 5 cm/s
    plant.reset(np.array([*SPREAD[:5], x_edge - 0.03, 0.0]), np.array([0.0, 1.0, 0.0]), qd)
    plant.step(0.55)
    assert plant.table_violations() == 0
    plant.step(0.1)  # the base's front edge crosses at 0.6 s
    assert plant.table_violations() == 1
    plant.step(0.1)
    assert plant.table_violations() == 1  # still out: the same entry
    plant.step(0.2)  # arm 2 (9 mm further in) follows at 0.78 s: its own entry
    assert plant.table_violations() == 2 == plant.truth().table_violations
    plant.step(2.0)  # on to the table's edge (0.1 m further): a contact with the edge wall
    edge = _collisions(plant)[0]
    assert edge.kind == "table_edge" and set(edge.bodies) == {"world", "base"}
    assert edge.t == pytest.approx(0.6 + CFG.table.keep_out / 0.05, abs=0.01)


# -- determinism and bad input ------------------------------------------------------------
def _scripted_run(seed: int) -> np.ndarray:
    plant = MockPlant(CFG, seed=seed)  # every imperfection on
    plant.reset(SPREAD, FAR_OBJECT, np.array([0.0, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0]))
    rng = np.random.default_rng(99)
    out = []
    for k in range(20):
        plant.set_joint_torques(rng.uniform(-0.2, 0.2, 4))
        plant.set_valve_command(plant.t, rng.uniform(0.0, 0.1, 8) * (rng.random(8) < 0.3))
        plant.step(0.1)
        tr = plant.truth()
        out.append(np.concatenate((tr.q, tr.qd, tr.object_pose, [tr.impulse_Ns, k])))
    return np.array(out)


def test_same_seed_same_trajectory_bit_for_bit():
    a, b = _scripted_run(11), _scripted_run(11)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, _scripted_run(12))  # another table


def test_imperfections_are_seeded_and_bounded():
    a, b = Imperfections.default(3, CFG), Imperfections.default(3, CFG)
    assert a == b and a != Imperfections.default(4, CFG)
    assert math.sin(a.tilt) <= 1e-4
    assert all(abs(c) <= 0.005 for c in a.centroid_offset)
    assert all(0.9 <= s <= 1.1 for s in a.thrust_scale) and len(a.thrust_scale) == 8
    m = MockPlant(CFG, seed=3).model
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
    np.testing.assert_allclose(m.body_ipos[base, :2],
                               np.add(CFG.robot.centroid, a.centroid_offset), atol=1e-15)
    assert np.all(m.dof_frictionloss[[3, 4, 5, 6]] == 0.02)
    assert np.all(MockPlant(CFG, imperfections=IDEAL).model.dof_frictionloss == 0.0)


def test_bad_input_is_refused_with_a_clear_message():
    plant = _ideal_plant()
    with pytest.raises(ValueError, match=r"reset: q: expected shape \(7,\), got \(6,\)"):
        plant.reset(np.zeros(6), FAR_OBJECT)
    with pytest.raises(ValueError, match=r"set_joint_torques: tau: must be finite"):
        plant.set_joint_torques(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match=r"set_valve_command: on_times must be >= 0 s"):
        plant.set_valve_command(0.0, -np.ones(8))
    with pytest.raises(ValueError, match=r"step: duration must be a finite time >= 0 s"):
        plant.step(-1.0)
    with pytest.raises(ValueError, match=r"set_gripper: arm must be 0 or 1, got 2"):
        plant.set_gripper(2, True)
    with pytest.raises(ValueError, match=r"imperfections.thrust_scale: drawn for 3 valves, the "
                                         r"config has 8"):
        MockPlant(CFG, imperfections=replace(IDEAL, thrust_scale=(1.0, 1.0, 1.0)))
    plant.set_joint_torques(np.array([50.0, -50.0, 0.0, 1.0]))  # clipped at max_torque
    plant.step(0.001)
    assert plant.data.qfrc_applied[3:7].tolist() == [10.0, -10.0, 0.0, 1.0]


def test_disturbance_overrides_name_what_is_wrong():
    imp = Imperfections.none().with_overrides(tilt_g=1e-4, tilt_direction=1.0,
                                              drag_base=[0.1, 0.01], gas_mass=True)
    assert math.sin(imp.tilt) == pytest.approx(1e-4) and imp.drag_base == (0.1, 0.01)
    with pytest.raises(ValueError, match=r"disturbances: unknown key\(s\) \['wind'\]; known: tilt"):
        Imperfections.none().with_overrides(wind=3.0)
    with pytest.raises(ValueError, match=r"disturbances.drag_base: must be a list of 2 numbers"):
        Imperfections.none().with_overrides(drag_base=[0.1])
    with pytest.raises(ValueError, match=r"disturbances.tilt_direction: must be a number"):
        Imperfections.none().with_overrides(tilt_direction="north")


@pytest.mark.parametrize(("q0", "tau", "kind"), [
    ([0.35, -0.5, 1.4, 0.0, 0.0, 0.0, 0.0], [0.0, -10.0, 0.0, 0.0], "arm_base"),  # max torque
    ([1.2, 0.3, 1.9, -0.3, 0.0, 0.0, 0.0], [-3.0, 0.0, 3.0, 0.0], "arm_arm"),
])
def test_skipping_collision_far_from_contact_changes_no_number(q0, tau, kind):
    """The plant's probe-and-skip stepping gives MuJoCo's own trajectory (collision on at
    every step), bit for bit, through repeated collisions under swinging joint torques."""
    q0, tau = np.array(q0), np.array(tau)
    obj = np.array([0.25, 0.62, 0.0])
    plant = _ideal_plant()
    plant.reset(q0, obj)
    m = mjcf.build_model(CFG, IDEAL)
    d = mujoco.MjData(m)
    mjcf.set_state(m, d, q0, np.zeros(7), obj, np.zeros(3))
    for i in range(250):
        plant.set_joint_torques(tau * math.cos(0.05 * i))
        d.qfrc_applied[mjcf.DOF_JOINTS] = tau * math.cos(0.05 * i)
        plant.step(0.004)
        mujoco.mj_step(m, d, 4)
    assert kind in [e.kind for e in _collisions(plant)]
    assert np.array_equal(plant.data.qpos, d.qpos)
    assert np.array_equal(plant.data.qvel, d.qvel)


def _open_time(coil: list[tuple[float, float]], od: float, cd: float) -> float:
    """Independent reference: total open time of a valve whose coil is on over `coil`."""
    merged: list[list[float]] = []
    for a, b in sorted(coil):
        if merged and a <= merged[-1][1] + 1e-12:
            merged[-1][1] = max(merged[-1][1], b)
        elif b > a:
            merged.append([a, b])
    opened: list[list[float]] = []
    for a, b in merged:
        lo, hi = a + od, b + cd
        if hi <= lo:
            continue
        if opened and lo <= opened[-1][1]:
            opened[-1][1] = max(opened[-1][1], hi)
        else:
            opened.append([lo, hi])
    return sum(b - a for a, b in opened)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_pwm_commands_give_exact_impulses(seed):
    rng = np.random.default_rng(seed)
    plant = MockPlant(CFG, imperfections=Imperfections.default(seed, CFG).only(
        "thrust_scale", "open_delay_scale", "close_delay_scale"), tank_mass=math.inf)
    plant.reset(SPREAD, FAR_OBJECT)
    od, cd = plant.valve_delays()
    offset = rng.uniform(0.0, 0.001)  # period starts off the 1 ms grid
    coil: list[list[tuple[float, float]]] = [[] for _ in range(8)]
    for k in range(15):
        t0 = offset + k * T.pwm_period
        on = rng.choice([0.0, 0.002, T.pwm_period], 8) * (rng.random(8) < 0.3)
        on = np.where(rng.random(8) < 0.5, rng.uniform(0.0, T.pwm_period, 8), on)
        plant.step(math.floor((t0 - plant.t) / plant.dt) * plant.dt)  # just before t0
        plant.set_valve_command(t0, on)
        for i in range(8):
            coil[i].append((t0, t0 + on[i]))
    plant.step(0.2)
    force = np.array([v.force for v in T.valve]) * np.array(plant.imperfections.thrust_scale)
    expected = sum(force[i] * _open_time(coil[i], od[i], cd[i]) for i in range(8))
    assert plant.truth().impulse_Ns == pytest.approx(expected, rel=1e-9)
