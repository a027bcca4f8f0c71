"""Computed-torque laws: equal to the paper's (29)-(30) for a rotation, robust to model error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.control.laws import ComputedTorqueLaw, Gains, Setpoint
from testbed.control.profiles import Approach, RestToRest
from testbed.model import DualArmModel, RobotParams, rot


def _law(params: RobotParams) -> ComputedTorqueLaw:
    return ComputedTorqueLaw(params, Gains.from_bandwidths(0.6, 0.8, 8.0))


def test_rotation_law_is_29_30(params):
    """Joints and centroid held, heading error only: u = V + h_·5 (Kp Δθ0 + Kr Δθ̇0)."""
    law = _law(params)
    g = law.gains
    rng = np.random.default_rng(3)
    c_b = np.array([params.x_co, params.y_co])
    for _ in range(50):
        joints = rng.uniform(0.3, 2.8, 4) * np.array([1, 0.3, 1, -0.3])
        th0, th0d = rng.uniform(-math.pi, math.pi), rng.uniform(-0.3, 0.3)
        # Inertial origin at the centroid: holding the paper's (x0, y0) is a rotation in place.
        O = -rot(th0) @ c_b
        q = np.concatenate((joints, [th0], O))
        qd = np.zeros(7)
        qd[4] = th0d
        qd[5:] = th0d * (rot(th0) @ np.array([[0, -1], [1, 0]]) @ (-c_b))
        sp = Setpoint(joints=joints, centroid=np.zeros(2), theta0=th0 + 0.1, theta0_rate=0.0)
        u = law.command(q, qd, sp)
        H, V = law.model.paper_form(q, qd)
        a = g.kp_r * 0.1 + g.kd_r * (0.0 - th0d)
        np.testing.assert_allclose(u, V + H[:, 4] * a, rtol=1e-9, atol=1e-9)


def _simulate(plant: DualArmModel, law: ComputedTorqueLaw, q, sp_fn, t_end, dt=0.004, n_model=5):
    qd = np.zeros(7)
    t = 0.0
    k = 0
    while t < t_end:
        sp = sp_fn(t)
        if k % n_model == 0:
            law.update_model(q, qd)
            law.integrate(q, sp, dt * n_model)
        u = law.command(q, qd, sp, fresh=False)
        # RK2 on the true plant with u held over the step
        a1 = plant.forward_dynamics(q, qd, u)
        qm, qdm = q + 0.5 * dt * qd, qd + 0.5 * dt * a1
        a2 = plant.forward_dynamics(qm, qdm, u)
        q, qd = q + dt * qdm, qd + dt * a2
        t += dt
        k += 1
    return q, qd


@pytest.mark.parametrize("mass,inertia", [(1.1, 0.9), (0.9, 1.1), (1.1, 1.1), (0.9, 0.9)])
def test_rotation_in_place_robust_to_10_percent_model_error(params, mass, inertia):
    plant = DualArmModel(params)
    law = _law(params.scaled(mass=mass, inertia=inertia))
    joints = np.radians([62.3, 27.7, 117.7, -27.7])
    q0 = np.concatenate((joints, [0.0, 0.0, 0.0]))
    c0 = law.centroid(q0)
    prof = RestToRest(math.radians(90), math.radians(16), 0.04)

    def sp(t):
        s = prof.at(t)
        return Setpoint(joints=joints, centroid=c0, theta0=s.s, theta0_rate=s.v, theta0_acc=s.a)

    q, qd = _simulate(plant, law, q0, sp, prof.duration + 8.0)
    assert abs(q[4] - math.radians(90)) < math.radians(0.05)
    assert np.linalg.norm(law.centroid(q) - c0) < 1e-3
    assert np.max(np.abs(q[:4] - joints)) < math.radians(0.1)


def test_arm_reposition_holds_the_base(params):
    """Arm repositioning with the base held: reactions compensated through the coupling terms."""
    plant = DualArmModel(params)
    law = _law(params.scaled(mass=1.1, inertia=0.9))
    j0 = np.radians([90.0, 0.0, 90.0, 0.0])
    j1 = np.radians([62.3, 27.7, 117.7, -27.7])
    q0 = np.concatenate((j0, [0.3, 0.1, -0.2]))
    c0 = law.centroid(q0)
    prof = RestToRest(float(np.max(np.abs(j1 - j0))), 0.4, 0.4)
    d = (j1 - j0) / np.max(np.abs(j1 - j0))
    worst = [0.0, 0.0]

    def sp(t):
        s = prof.at(t)
        return Setpoint(joints=j0 + s.s * d, joints_rate=s.v * d, joints_acc=s.a * d, centroid=c0, theta0=0.3)

    q, _ = _simulate(plant, law, q0, sp, prof.duration + 3.0)
    assert np.max(np.abs(q[:4] - j1)) < math.radians(0.1)
    assert np.linalg.norm(law.centroid(q) - c0) < 2e-4 and abs(q[4] - 0.3) < math.radians(0.02)
    del worst


def test_rest_to_rest_bounds_and_monotone():
    p = RestToRest(1.3, 0.08, 0.01)
    ts = np.linspace(-1, p.duration + 1, 20001)
    s = np.array([p.at(t).s for t in ts])
    v = np.array([p.at(t).v for t in ts])
    a = np.array([p.at(t).a for t in ts])
    assert s[0] == 0 and s[-1] == pytest.approx(1.3, abs=1e-12)
    assert np.all(np.diff(s) >= -1e-15) and v.max() <= 0.08 + 1e-12 and np.abs(a).max() <= 0.01 + 1e-12
    # velocity is the derivative of position, acceleration continuous
    np.testing.assert_allclose(np.gradient(s, ts)[5:-5], v[5:-5], atol=2e-5)
    assert np.abs(np.diff(a)).max() < 1e-4
    short = RestToRest(0.01, 0.08, 0.01)
    assert max(short.at(t).v for t in np.linspace(0, short.duration, 1001)) < 0.08


def test_approach_strictly_monotone_ends_at_creep_speed():
    p = Approach(0.25, 0.02, 0.003, 0.004)
    ts = np.linspace(0, p.duration * (1 - 1e-9), 5001)
    s = np.array([p.at(t).s for t in ts])
    v = np.array([p.at(t).v for t in ts])
    assert np.all(np.diff(s) > 0) and v.min() >= 0.003 - 1e-12 and v.max() <= 0.02 + 1e-12
    assert p.at(p.duration - 1e-9).v == pytest.approx(0.003, abs=1e-6)
    assert p.at(p.duration - 1e-9).s == pytest.approx(0.25, abs=1e-6)
