"""The paper's body-referenced form (23)-(24) derived from the symmetric model."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.model import DualArmModel, RobotParams


def _states(n: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = np.concatenate((rng.uniform(-np.pi, np.pi, 5), rng.uniform(-1.5, 1.5, 2)))
        yield q, rng.normal(0, 1.0, 7), rng.normal(0, 2.0, 7)


@pytest.mark.parametrize("asymmetric", [False, True])
def test_paper_form_gives_the_same_accelerations(asymmetric):
    p = RobotParams.default()
    if asymmetric:  # arm 2 with its own parameters
        from dataclasses import replace

        p = replace(p, l1p=0.30, l2p=0.15, lc1p=0.16, lc2p=0.07, m1p=1.1, m2p=0.5, I1p=0.007, I2p=0.0015)
    m = DualArmModel(p)
    for q, qd, u in _states(200):
        H, V = m.paper_form(q, qd)
        qpdd = np.linalg.solve(H, u - V)
        np.testing.assert_allclose(m.paper_accel_to_q(q, qd, qpdd), m.forward_dynamics(q, qd, u),
                                   rtol=1e-10, atol=1e-10)


def test_structure_of_H_matches_24(model, params):
    """(24): no coupling between the arms' rows, h66 = h77 = m_T, h67 = 0."""
    for q, qd, _ in _states(50):
        H, _ = model.paper_form(q, qd)
        for i, j in ((0, 2), (0, 3), (1, 2), (1, 3), (2, 0), (3, 1), (5, 6), (6, 5)):
            assert abs(H[i, j]) < 1e-12
        assert H[5, 5] == pytest.approx(params.total_mass, rel=1e-12)
        assert H[6, 6] == pytest.approx(params.total_mass, rel=1e-12)
        # h_i5 == h_5i does not hold: H is not the mass matrix (paper, after ).
        assert not np.allclose(H, H.T)


def test_A32_relation_to_the_mass_matrix(model, params):
    """(A-32): diag(I4, Q) H diag(I4, P) = M with its force rows in body axes, P = T⁻¹."""
    Q = np.array([[1.0, -params.y_co, params.x_co], [0, 1, 0], [0, 0, 1]])
    for q, qd, _ in _states(50):
        H, _ = model.paper_form(q, qd)
        P = np.linalg.inv(model.paper_velocity_map(q))
        left = np.eye(7)
        left[4:, 4:] = Q
        c, s = np.cos(q[4]), np.sin(q[4])
        rows = np.eye(7)
        rows[5:, 5:] = [[c, s], [-s, c]]
        np.testing.assert_allclose(left @ H @ P, rows @ model.mass_matrix(q), rtol=1e-10, atol=1e-10)
        # and the P block is the paper's
        xb = np.array([[c, s], [-s, c]]) @ q[5:]
        np.testing.assert_allclose(P[5:, 4], [xb[1], -xb[0]], atol=1e-12)
        np.testing.assert_allclose(P[5:, 5:], [[c, s], [-s, c]], atol=1e-12)


def test_mass_matrix_symmetric_positive_definite(model):
    for q, _, _ in _states(100):
        M = model.mass_matrix(q)
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(M).min() > 0


def test_jacobian_matches_finite_differences(model):
    for q, _, _ in _states(20):
        for arm in (0, 1):
            J = model.end_effector_jacobian(q, arm)
            h = 1e-7
            num = np.column_stack([(model.end_effectors(q + h * e)[arm] - model.end_effectors(q - h * e)[arm]) / (2 * h)
                                   for e in np.eye(7)])
            np.testing.assert_allclose(J, num, atol=1e-7)


def test_force_map_inverse(model):
    for q, _, _ in _states(20):
        np.testing.assert_allclose(model.force_map_inverse(q) @ model.force_map(q), np.eye(7), atol=1e-14)
