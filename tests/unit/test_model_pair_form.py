"""The model's pair form of M and bias against the matrix form it is derived from.

`DualArmModel` evaluates M = M_const + Aᵀ (W ∘ cos(φ_k − φ_l)) A + Eᵀ G + Gᵀ E and
bias = −Aᵀ (W ∘ sin(φ_k − φ_l)) φ̇² − Eᵀ Σ w_k φ̇_k² u_k as constant maps of a few
trigonometric terms (the pairs of one body). Here both are written out in the matrix
form, from the model's own terms (A, α, W, w), for random states of the free robot and
of the composite with a grasped rod.
"""

from __future__ import annotations

import numpy as np
import pytest

from testbed.config import default_config
from testbed.estimation.ekf_models import composite_params
from testbed.model import DualArmModel, RobotParams
from testbed.model.dynamics import X0, Y0

CFG = default_config()
PARAMS = RobotParams.from_config(CFG)


def _matrix_form(m: DualArmModel, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    phi = m._A @ q + m._alpha
    c, s = np.cos(phi), np.sin(phi)
    C = np.cos(phi[:, None] - phi[None, :])
    S = np.sin(phi[None, :] - phi[:, None])  # S_lk = sin(φ_k − φ_l)
    M = m._M_const + m._A.T @ (m._W * C) @ m._A
    G = np.stack((-s * m._w, c * m._w)) @ m._A
    M[X0:, :] += G
    M[:, X0:] += G.T
    phid2 = (m._A @ qd) ** 2
    b = -(m._A.T @ ((m._W * S) @ phid2))
    b[X0] -= (m._w * phid2) @ c
    b[Y0] -= (m._w * phid2) @ s
    return M, b


@pytest.mark.parametrize("params", [PARAMS, composite_params(PARAMS, 1.2, 0.05, np.array([0.3, 0.1, 0.2]))],
                         ids=["free", "composite"])
def test_the_pair_form_is_the_matrix_form(params):
    m = DualArmModel(params)
    rng = np.random.default_rng(7)
    for _ in range(500):
        q, qd = rng.uniform(-3.2, 3.2, 7), rng.uniform(-1.5, 1.5, 7)
        M_ref, b_ref = _matrix_form(m, q, qd)
        M, b = m.mass_and_bias(q, qd)
        assert np.abs(M - M_ref).max() <= 1e-14 * np.abs(M_ref).max()
        assert np.abs(b - b_ref).max() <= 1e-13 * np.abs(b_ref).max()
        assert np.array_equal(M, M.T)
        # One evaluation of the trigonometric terms for both, the same bits as apart.
        assert np.array_equal(M, m.mass_matrix(q)) and np.array_equal(b, m.bias(q, qd))
