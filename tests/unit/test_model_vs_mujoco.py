"""The project's DualArmModel against an independent engine: MuJoCo on the mock's own MJCF.

Both are built from the same TestbedConfig (mocksim.mjcf reads the config, the
model reads RobotParams.from_config), with every imperfection off, so the
two must agree to rounding: mass matrix and bias on 1,000 random states
(1e-9 relative), the generalized-force map of u, and the thrusters'
wrench.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from testbed.config import JOINT_NAMES, default_config, with_overrides
from testbed.mocksim import mjcf
from testbed.mocksim.imperfections import Imperfections
from testbed.mocksim.plant import MockPlant
from testbed.model import rot

N_STATES = 1000


@pytest.fixture(scope="module")
def mj(cfg):
    m = mjcf.build_model(cfg, Imperfections.none())
    # Random states overlap the arms; contact forces are not what is compared here.
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return m, mujoco.MjData(m)


def _random_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    q = np.concatenate((rng.uniform(-math.pi, math.pi, 5), rng.uniform(-1.5, 1.5, 2)))
    qd = np.concatenate((rng.uniform(-3.0, 3.0, 5), rng.uniform(-0.5, 0.5, 2)))
    return q, qd


def _load(m, d, q, qd) -> None:
    mujoco.mj_resetData(m, d)
    # The object far away, at rest: it shares no inertia with the robot.
    mjcf.set_state(m, d, q, qd, np.array([1.5, 1.2, 0.3]), np.zeros(3))
    mujoco.mj_forward(m, d)


def test_qpos_order_is_the_explicit_index_map(mj):
    m, _ = mj
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)]
    adr = {n: int(m.jnt_qposadr[j]) for j, n in enumerate(names)}
    assert [adr[n] for n in (*JOINT_NAMES, "base_th", "base_x", "base_y")] == list(mjcf.Q_TO_QPOS)
    assert [adr[n] for n in ("object_x", "object_y", "object_th")] == list(mjcf.OBJECT_QPOS)
    assert m.nq == m.nv == 10  # all 1-dof joints: qpos and dof indices coincide


def test_mass_matrix_and_bias_agree_with_mujoco_on_1000_states(model, mj):
    m, d = mj
    assert np.all(m.opt.gravity == 0.0)
    rng = np.random.default_rng(20261212)
    full = np.zeros((m.nv, m.nv))
    worst_m = worst_b = worst_c = 0.0
    for _ in range(N_STATES):
        q, qd = _random_state(rng)
        _load(m, d, q, qd)
        mujoco.mj_fullM(m, d, full)
        M_mj = full[np.ix_(mjcf.Q_TO_QPOS, mjcf.Q_TO_QPOS)]
        b_mj = d.qfrc_bias[mjcf.Q_TO_QPOS]
        M, b = model.mass_matrix(q), model.bias(q, qd)
        worst_m = max(worst_m, np.abs(M - M_mj).max() / np.abs(M_mj).max())
        worst_b = max(worst_b, np.abs(b - b_mj).max() / np.abs(b_mj).max())
        worst_c = max(worst_c, np.abs(full[np.ix_(mjcf.Q_TO_QPOS, mjcf.OBJECT_QPOS)]).max())
    assert worst_m < 1e-9, f"mass matrix: worst relative difference {worst_m:.2e}"
    assert worst_b < 1e-9, f"bias: worst relative difference {worst_b:.2e}"
    assert worst_c == 0.0  # robot and object are separate trees


def test_generalized_force_map_gives_mujocos_accelerations(model, mj):
    """u applied the way MuJoCo sees it: joint torques on the joint dofs, the base
    force at the base centroid (xfrc_applied acts at a body's centre of mass) in
    world components R(θ0) f, and the control torque as a pure couple."""
    m, d = mj
    rng = np.random.default_rng(7)
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
    worst = 0.0
    for _ in range(200):
        q, qd = _random_state(rng)
        u = rng.uniform(-2.0, 2.0, 7)
        _load(m, d, q, qd)
        d.qfrc_applied[mjcf.DOF_JOINTS] = u[:4]
        f_world = rot(q[4]) @ u[5:]
        d.xfrc_applied[base] = (f_world[0], f_world[1], 0.0, 0.0, 0.0, u[4])
        mujoco.mj_forward(m, d)
        qdd_mj = d.qacc[mjcf.Q_TO_QPOS]
        qdd = model.forward_dynamics(q, qd, u)
        worst = max(worst, np.abs(qdd - qdd_mj).max() / np.abs(qdd_mj).max())
        d.qfrc_applied[:] = 0.0
        d.xfrc_applied[:] = 0.0
    assert worst < 1e-9, f"forward dynamics: worst relative difference {worst:.2e}"


def test_base_inertial_sits_at_the_configured_centroid(model, mj):
    m, d = mj
    _load(m, d, np.array([0.3, 0.2, 1.0, -0.4, 0.7, 0.2, -0.1]), np.zeros(7))
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
    q = d.qpos[mjcf.Q_TO_QPOS]
    np.testing.assert_allclose(d.xipos[base, :2], model.centroids(q)[0], atol=1e-15)
    # and every link's centroid where the model puts it
    for name, row in zip(mjcf.LINK_BODIES, (1, 2, 3, 4), strict=True):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        np.testing.assert_allclose(d.xipos[b, :2], model.centroids(q)[row], atol=1e-15)
    ee = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in ("ee1", "ee2")]
    np.testing.assert_allclose(d.site_xpos[ee, :2], model.end_effectors(q), atol=1e-15)


def _rk4(f, x, h):
    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def pytest_generate_tests(metafunc):
    if "valve" in metafunc.fixturenames:  # a case per valve of the default config, by name
        metafunc.parametrize("valve", [v.name for v in default_config().thrusters.valve])


def test_each_thruster_is_its_force_at_its_valve(cfg, model, valve):
    """A stuck-open valve for one physics step moves the mock as the model says the
    valve's force at its position does: u = (0, 0, 0, 0, (p - c) × F, F) in C_B."""
    plant = MockPlant(cfg, imperfections=Imperfections.none(), tank_mass=math.inf)
    q0 = np.array([1.4, 0.4, 1.8, -0.5, 0.6, 0.1, -0.2])
    qd0 = np.array([0.2, -0.1, 0.1, 0.3, 0.15, 0.02, -0.01])
    plant.reset(q0, np.array([1.2, 1.0, 0.0]), qd0)
    plant.inject("valve_stuck_open", valve=valve)
    plant.step(plant.dt)
    v = next(v for v in cfg.thrusters.valve if v.name == valve)
    force = v.force * np.asarray(v.direction)
    arm = np.asarray(v.position) - np.asarray(cfg.robot.centroid)
    u = np.array([0, 0, 0, 0, arm[0] * force[1] - arm[1] * force[0], *force])

    def f(x):
        return np.concatenate((x[7:], model.forward_dynamics(x[:7], x[7:], u)))

    x1 = _rk4(f, np.concatenate((q0, qd0)), plant.dt)
    tr = plant.truth()
    dqd_model, dqd_mock = x1[7:] - qd0, tr.qd - qd0
    rel = np.abs(dqd_model - dqd_mock).max() / np.abs(dqd_mock).max()
    assert rel < 1e-9, f"valve {valve}: velocity change differs by {rel:.2e} relative"
    assert tr.impulse_Ns == pytest.approx(v.force * plant.dt, rel=1e-12)


def test_mjcf_is_built_from_the_config_alone(cfg):
    """Every dimension comes from the config: change one and the model follows."""
    changed = with_overrides(cfg, robot={"m0": 15.5, "arm2": {"l1": 0.27}},
                             table={"size": [3.0, 2.0]})
    m = mjcf.build_model(changed)
    ix = mjcf.ModelIndex.of(m)
    assert m.body_mass[ix.body["base"]] == 15.5
    assert m.body_pos[ix.body["link2p"]][0] == 0.27
    assert m.opt.timestep == 1.0 / changed.rates.physics
    assert m.geom_size[ix.geom["table"]][:2].tolist() == [1.5, 1.0]
    # the table edges bound the table exactly
    xp = ix.geom["edge_xp"]
    assert m.geom_pos[xp][0] - m.geom_size[xp][0] == pytest.approx(1.5, abs=1e-15)
    for mk in changed.markers.marker:
        site = ix.site[f"marker{mk.id}"]
        assert m.site_pos[site].tolist() == [*mk.position, mk.height]
        body = {"table": "world", "base": "base", "object": "object"}[mk.body]
        assert m.site_bodyid[site] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    tilted = mjcf.build_model(changed, Imperfections(tilt=math.asin(1e-4), tilt_direction=0.5))
    np.testing.assert_allclose(tilted.opt.gravity,
                               [mjcf.G0 * 1e-4 * math.cos(0.5), mjcf.G0 * 1e-4 * math.sin(0.5), 0],
                               rtol=1e-12)
