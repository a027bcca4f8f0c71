"""Conservation laws: with u = 0 the free-floating robot keeps its momentum and energy.

Two independent integrations: the project's DualArmModel under RK4 (written
here), and MuJoCo stepping the mock's MJCF (zero tilt, zero drag, no
friction), each for 10 s from random states: 1e-8 relative.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from testbed.mocksim import mjcf
from testbed.mocksim.imperfections import Imperfections

TOL = 1e-8
DURATION = 10.0


def _relative_drift(model, q0, qd0, q1, qd1) -> tuple[float, float, float]:
    P0, L0 = model.momentum(q0, qd0)
    P1, L1 = model.momentum(q1, qd1)
    E0, E1 = model.kinetic_energy(q0, qd0), model.kinetic_energy(q1, qd1)
    return (float(np.linalg.norm(P1 - P0) / np.linalg.norm(P0)), abs(L1 - L0) / abs(L0),
            abs(E1 - E0) / E0)


def _rk4_model(model, q, qd, h, n):
    u = np.zeros(7)

    def f(x):
        return np.concatenate((x[7:], model.forward_dynamics(x[:7], x[7:], u)))

    x = np.concatenate((q, qd))
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x[:7], x[7:]


def _random_state(rng):
    q = np.concatenate((rng.uniform(-math.pi, math.pi, 5), rng.uniform(-1.0, 1.0, 2)))
    qd = np.concatenate((rng.uniform(-1.0, 1.0, 5), rng.uniform(-0.2, 0.2, 2)))
    return q, qd


@pytest.mark.parametrize("seed", [1, 2])
def test_model_keeps_momentum_and_energy_over_10s(model, seed):
    q0, qd0 = _random_state(np.random.default_rng(seed))
    h = 2e-3  # RK4's error is O(h^4): ~1e-12 relative here
    q1, qd1 = _rk4_model(model, q0, qd0, h, round(DURATION / h))
    dP, dL, dE = _relative_drift(model, q0, qd0, q1, qd1)
    assert dP < TOL, f"linear momentum drifted {dP:.2e}"
    assert dL < TOL, f"angular momentum drifted {dL:.2e}"
    assert dE < TOL, f"kinetic energy drifted {dE:.2e}"


def _mujoco_momentum(m, d) -> tuple[np.ndarray, float]:
    """The robot tree's linear and angular momentum (about the table origin), by MuJoCo itself."""
    mujoco.mj_forward(m, d)
    mujoco.mj_subtreeVel(m, d)
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
    mass = m.body_subtreemass[base]
    P = mass * d.subtree_linvel[base, :2]
    c = d.subtree_com[base, :2]
    L = d.subtree_angmom[base, 2] + c[0] * P[1] - c[1] * P[0]
    return P, float(L)


@pytest.mark.parametrize("seed", [3, 4])
def test_mujoco_mock_keeps_momentum_over_10s(cfg, model, seed):
    """The mock's engine, zero tilt and drag: no contact occurs from these states
    (arms spread forward, slow), so nothing but the integrator acts."""
    rng = np.random.default_rng(seed)
    m = mjcf.build_model(cfg, Imperfections.none())
    d = mujoco.MjData(m)
    q0 = np.array([rng.uniform(1.3, 1.7), rng.uniform(-0.3, 0.3), rng.uniform(1.4, 1.8),
                   rng.uniform(-0.3, 0.3), rng.uniform(-math.pi, math.pi), 0.0, 0.0])
    qd0 = np.concatenate((rng.uniform(-0.05, 0.05, 4), [rng.uniform(-0.3, 0.3)],
                          rng.uniform(-0.02, 0.02, 2)))
    mjcf.set_state(m, d, q0, qd0, np.array([1.5, 1.2, 0.0]), np.zeros(3))
    P0, L0 = _mujoco_momentum(m, d)
    E0 = model.kinetic_energy(q0, qd0)
    touched = 0
    for _ in range(round(DURATION / m.opt.timestep) // 100):
        mujoco.mj_step(m, d, 100)
        touched += int(np.any(d.contact.dist < 0)) if d.ncon else 0
    assert touched == 0
    P1, L1 = _mujoco_momentum(m, d)
    q1, qd1 = mjcf.robot_q(d)
    dP = float(np.linalg.norm(P1 - P0) / np.linalg.norm(P0))
    dL = abs(L1 - L0) / abs(L0)
    dE = abs(model.kinetic_energy(q1, qd1) - E0) / E0
    assert dP < TOL, f"linear momentum drifted {dP:.2e}"
    assert dL < TOL, f"angular momentum drifted {dL:.2e}"
    assert dE < TOL, f"kinetic energy drifted {dE:.2e}"
    # MuJoCo's momentum is the model's momentum of the same state.
    Pm, Lm = model.momentum(q1, qd1)
    np.testing.assert_allclose(P1, Pm, rtol=1e-12, atol=1e-15)
    assert L1 == pytest.approx(Lm, rel=1e-12)
