"""Kinematics and dynamics of the planar dual-arm robot, derived (not transcribed).

Coordinates (docs/architecture.md §3): q = (θ1, θ2, θ1', θ2', θ0, X0, Y0), where (X0, Y0) is
O in the table frame. The model is Lagrangian: every body's centroid is

    c_b(q) = (X0, Y0) + Σ_{k ∈ b} r_k u(a_k·q + α_k),   u(φ) = (cos φ, sin φ),

a sum of "terms" k whose angle φ_k is linear in q. With that structure the
mass matrix and the velocity-product terms have closed forms:

    M = m_T EᵀE + Σ_b I_b g_b g_bᵀ + Eᵀ G + Gᵀ E + Aᵀ (W ∘ cos(φ_k − φ_l)) A
    bias = −Eᵀ Σ_k w_k φ̇_k² u_k − Aᵀ (W ∘ sin(φ_k − φ_l)) φ̇²

(A: rows a_k; W_kl = m_b r_k r_l for terms of one body b; E selects X0, Y0;
G = Σ_k w_k u'_k a_kᵀ with w_k = m_b r_k). They are checked against MuJoCo and
against conservation of momentum and energy in tests/unit/test_model_conservation.py.

The paper's body-referenced form (23)-(24), H q̈_p + V = u with
q_p = (θ1, θ2, θ1', θ2', θ0, x0, y0) and (x0, y0) the body components of O,
follows from the change of coordinates (X0, Y0) = R(θ0)(x0, y0):
q̇ = T q̇_p, q̈ = T q̈_p + Ṫ q̇_p and Q(u) = B u give H = B⁻¹ M T and
V = B⁻¹ (M Ṫ q̇_p + bias). (A-32) then holds as
diag(I4, Q) H diag(I4, P) = diag(I5, Rᵀ) M with P = T⁻¹: the paper's
"manipulator mass-inertia matrix" is M with its force rows in body components.
"""

from __future__ import annotations

import math

import numpy as np

from testbed.model.frames import rot as _rot
from testbed.model.frames import unit as _u
from testbed.model.params import RobotParams

# Indices into q.
TH1, TH2, TH1P, TH2P, TH0, X0, Y0 = range(7)
N = 7
_J = np.array([[0.0, -1.0], [1.0, 0.0]])  # d/dθ R(θ) = R(θ) J


def _e(*idx: int) -> np.ndarray:
    v = np.zeros(N)
    for i in idx:
        v[i] = 1.0
    return v


class DualArmModel:
    """Mass matrix, bias, generalized forces, forward dynamics, kinematics."""

    BODIES = ("base", "link1", "link2", "link1p", "link2p")

    def __init__(self, params: RobotParams):
        p = self.params = params
        r_co = math.hypot(p.x_co, p.y_co)
        a_co = math.atan2(p.y_co, p.x_co)
        g_base, g1, g2 = _e(TH0), _e(TH0, TH1), _e(TH0, TH1, TH2)
        g1p, g2p = _e(TH0, TH1P), _e(TH0, TH1P, TH2P)
        # (body, r_k, α_k, a_k) for every term of every centroid.
        terms = [
            (0, r_co, a_co, g_base),
            (1, p.lc1, 0.0, g1),
            (2, p.l1, 0.0, g1), (2, p.lc2, 0.0, g2),
            (3, p.w, 0.0, g_base), (3, p.lc1p, 0.0, g1p),
            (4, p.w, 0.0, g_base), (4, p.l1p, 0.0, g1p), (4, p.lc2p, 0.0, g2p),
        ]
        masses = np.array([p.m0, p.m1, p.m2, p.m1p, p.m2p])
        inertias = np.array([p.I0, p.I1, p.I2, p.I1p, p.I2p])
        body = np.array([t[0] for t in terms])
        r = np.array([t[1] for t in terms])
        self._alpha = np.array([t[2] for t in terms])
        self._A = np.array([t[3] for t in terms])  # (K, 7)
        self._w = masses[body] * r  # w_k = m_b r_k
        same = body[:, None] == body[None, :]
        self._W = np.where(same, masses[body][:, None] * np.outer(r, r), 0.0)
        m_tot = masses.sum()
        const = np.zeros((N, N))
        const[X0, X0] = const[Y0, Y0] = m_tot
        for g, inertia in zip((g_base, g1, g2, g1p, g2p), inertias, strict=True):
            const += inertia * np.outer(g, g)
        self._M_const = const
        self.total_mass = float(m_tot)
        self._masses, self._inertias = masses, inertias
        self._body_rows = [np.flatnonzero(body == b) for b in range(5)]
        self._ang = np.array([g_base, g1, g2, g1p, g2p])  # absolute angle = ang @ q
        self._pair_form(body)

    def _pair_form(self, body: np.ndarray) -> None:
        """M and bias as fixed linear maps of a few trigonometric terms.

        W_kl is non-zero only for two terms of one body, and cos(φ_k − φ_k) = 1, sin = 0, so
        Aᵀ (W ∘ cos(φ_k − φ_l)) A is constant but for the 5 pairs k < l of one body (links 2,
        1', 2'), each adding cos(φ_k − φ_l) W_kl (a_k a_lᵀ + a_l a_kᵀ); Eᵀ G + Gᵀ E adds
        w_k (u'_k a_kᵀ + a_k u'_kᵀ) per term. So M = M₀ + [cos Δ_p, sin φ_k, cos φ_k] · T,
        one product, and likewise the bias: the pair (k, l) gives
        −W_kl sin(φ_l − φ_k) (a_k φ̇_l² − a_l φ̇_k²), and −Eᵀ Σ w_k φ̇_k² u_k.
        """
        A, W, w = self._A, self._W, self._w
        K = len(w)
        pk, pl = np.array([(k, l) for k in range(K) for l in range(k + 1, K) if body[k] == body[l]]).T
        ex, ey = _e(X0), _e(Y0)
        M0 = self._M_const + np.einsum("k,ki,kj->ij", np.diag(W), A, A)
        rows = [W[k, l] * (np.outer(A[k], A[l]) + np.outer(A[l], A[k])) for k, l in zip(pk, pl, strict=True)]
        rows += [-w[k] * (np.outer(ex, A[k]) + np.outer(A[k], ex)) for k in range(K)]  # × sin φ_k
        rows += [w[k] * (np.outer(ey, A[k]) + np.outer(A[k], ey)) for k in range(K)]  # × cos φ_k
        self._M0 = M0.ravel()
        self._TM = np.array([r.ravel() for r in rows])  # (P + 2K, 49)
        # cs = (cos φ, sin φ): cos Δ = c_k c_l + s_k s_l, sin(φ_l − φ_k) = c_k s_l − s_k c_l
        # from the products cs[gk] * cs[gl] of one gather each.
        self._gk = np.concatenate((pk, pk + K, pk, pk + K))
        self._gl = np.concatenate((pl, pl + K, pl + K, pl))
        self._pk, self._pl, self._np = pk, pl, len(pk)
        wp = W[pk, pl]
        self._TB = np.vstack((-wp[:, None] * A[pk], wp[:, None] * A[pl],
                              -w[:, None] * ex, -w[:, None] * ey))  # (2P + 2K, 7)

    # -- dynamics -------------------------------------------------------------
    def _trig(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi = self._A @ q + self._alpha
        return np.cos(phi), np.sin(phi)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Symmetric positive-definite M(q), 7×7, coordinates of docs/architecture.md §3."""
        c, s = self._trig(np.asarray(q, dtype=float))
        return self._mass(c, s, self._pairs(c, s)[0])

    def bias(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis and centrifugal terms: M q̈ + bias = Q(u)."""
        c, s = self._trig(np.asarray(q, dtype=float))
        return self._bias(c, s, self._pairs(c, s)[1], np.asarray(qd, dtype=float))

    def mass_and_bias(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M(q), bias(q, q̇)) with the terms' sines and cosines evaluated once, the same
        bits as `mass_matrix` and `bias`."""
        c, s = self._trig(np.asarray(q, dtype=float))
        cos_d, sin_d = self._pairs(c, s)
        return self._mass(c, s, cos_d), self._bias(c, s, sin_d, np.asarray(qd, dtype=float))

    def _pairs(self, c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """cos(φ_k − φ_l) and sin(φ_l − φ_k) of the pairs (see `_pair_form`)."""
        cs = np.concatenate((c, s))
        prod = cs[self._gk] * cs[self._gl]
        n = self._np
        return prod[:n] + prod[n:2 * n], prod[2 * n:3 * n] - prod[3 * n:]

    def _mass(self, c: np.ndarray, s: np.ndarray, cos_d: np.ndarray) -> np.ndarray:
        return (self._M0 + np.concatenate((cos_d, s, c)) @ self._TM).reshape(N, N)

    def _bias(self, c: np.ndarray, s: np.ndarray, sin_d: np.ndarray, qd: np.ndarray) -> np.ndarray:
        phid2 = (self._A @ qd) ** 2
        return np.concatenate((sin_d * phid2[self._pl], sin_d * phid2[self._pk], c * phid2,
                               s * phid2)) @ self._TB

    def force_map(self, q: np.ndarray) -> np.ndarray:
        """B(q) with Q = B u for u = (τ1, τ2, τ1', τ2', τc, fcx, fcy).

        Joint torques are conjugate to the relative joint angles; the base
        force acts at the centroid in body components, so it also gives the
        moment r_0,co × f about O on θ0.
        """
        p = self.params
        B = np.eye(N)
        B[TH0, X0] = -p.y_co
        B[TH0, Y0] = p.x_co
        c0, s0 = math.cos(q[TH0]), math.sin(q[TH0])
        B[X0:, X0:] = ((c0, -s0), (s0, c0))
        return B

    def force_map_inverse(self, q: np.ndarray) -> np.ndarray:
        """B(q)⁻¹ in closed form: u = B⁻¹ Q (the base block [[1, kᵀ], [0, R]] inverts
        to [[1, −kᵀRᵀ], [0, Rᵀ]] with k = (−y_co, x_co))."""
        p = self.params
        c0, s0 = math.cos(q[TH0]), math.sin(q[TH0])
        Bi = np.eye(N)
        Bi[X0:, X0:] = ((c0, s0), (-s0, c0))
        kx, ky = -p.y_co, p.x_co
        Bi[TH0, X0] = -(c0 * kx - s0 * ky)  # −(R k)ᵀ
        Bi[TH0, Y0] = -(s0 * kx + c0 * ky)
        return Bi

    def generalized_force(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.force_map(q) @ np.asarray(u, dtype=float)

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, u: np.ndarray) -> np.ndarray:
        """q̈ = M⁻¹ (Q(u) − bias)."""
        M = self.mass_matrix(q)
        return np.linalg.solve(M, self.generalized_force(q, u) - self.bias(q, qd))

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Generalized forces M q̈ + bias needed for a given acceleration."""
        return self.mass_matrix(q) @ np.asarray(qdd, dtype=float) + self.bias(q, qd)

    # -- the paper's body-referenced form (23)-(24) ---------------------------
    def to_paper(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q_p, q̇_p): the same state with O in body components (x0, y0)."""
        q, qd = np.asarray(q, float), np.asarray(qd, float)
        R = _rot(q[TH0])
        xb = R.T @ q[X0:]
        xbd = R.T @ qd[X0:] - qd[TH0] * (_J @ xb)
        return np.concatenate((q[:X0], xb)), np.concatenate((qd[:X0], xbd))

    def paper_velocity_map(self, q: np.ndarray) -> np.ndarray:
        """T(q) with q̇ = T q̇_p (its inverse is the paper's P block of (A-33))."""
        R = _rot(q[TH0])
        xb = R.T @ np.asarray(q, float)[X0:]
        T = np.eye(N)
        T[X0:, TH0] = R @ _J @ xb
        T[X0:, X0:] = R
        return T

    def paper_form(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, V) of (23): H q̈_p + V = u, with u of docs/architecture.md §3 (forces in body axes)."""
        q, qd = np.asarray(q, float), np.asarray(qd, float)
        _, qpd = self.to_paper(q, qd)
        M, b = self.mass_matrix(q), self.bias(q, qd)
        T = self.paper_velocity_map(q)
        R = _rot(q[TH0])
        tdot = np.zeros(N)
        tdot[X0:] = R @ (-qpd[TH0] ** 2 * (R.T @ q[X0:]) + 2.0 * qpd[TH0] * (_J @ qpd[X0:]))
        Binv = np.linalg.inv(self.force_map(q))
        return Binv @ M @ T, Binv @ (M @ tdot + b)

    def paper_accel_to_q(self, q: np.ndarray, qd: np.ndarray, qpdd: np.ndarray) -> np.ndarray:
        """q̈ from the paper's q̈_p (q̈ = T q̈_p + Ṫ q̇_p)."""
        q, qd = np.asarray(q, float), np.asarray(qd, float)
        _, qpd = self.to_paper(q, qd)
        R = _rot(q[TH0])
        out = self.paper_velocity_map(q) @ qpdd
        out[X0:] += R @ (-qpd[TH0] ** 2 * (R.T @ q[X0:]) + 2.0 * qpd[TH0] * (_J @ qpd[X0:]))
        return out

    # -- momentum and energy (for conservation checks and the EKF) ------------
    def centroids(self, q: np.ndarray) -> np.ndarray:
        """Centroids of (base, link1, link2, link1', link2') in the table frame, (5, 2)."""
        q = np.asarray(q, float)
        c, s = self._trig(q)
        out = np.tile(q[X0:], (5, 1))
        for b, rows in enumerate(self._body_rows):
            out[b, 0] += self._w[rows] @ c[rows] / self._masses[b]
            out[b, 1] += self._w[rows] @ s[rows] / self._masses[b]
        return out

    def kinetic_energy(self, q: np.ndarray, qd: np.ndarray) -> float:
        qd = np.asarray(qd, float)
        return 0.5 * float(qd @ self.mass_matrix(q) @ qd)

    def momentum(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, float]:
        """Total linear momentum and angular momentum about the table origin.

        Linear momentum is the X0/Y0 rows of M q̇ (their coordinates are pure
        translations); angular momentum sums m (r × v) + I ω over bodies.
        """
        q, qd = np.asarray(q, float), np.asarray(qd, float)
        h = self.mass_matrix(q) @ qd
        c, s = self._trig(q)
        phid = self._A @ qd
        cents = self.centroids(q)
        L = 0.0
        for b, rows in enumerate(self._body_rows):
            v = qd[X0:] + np.array([-(self._w[rows] * phid[rows]) @ s[rows],
                                    (self._w[rows] * phid[rows]) @ c[rows]]) / self._masses[b]
            m = self._masses[b]
            L += m * (cents[b, 0] * v[1] - cents[b, 1] * v[0]) + self._inertias[b] * (self._ang[b] @ qd)
        return h[X0:].copy(), float(L)

    # -- kinematics -----------------------------------------------------------
    def joint_points(self, q: np.ndarray) -> np.ndarray:
        """Table-frame points (O, elbow 1, end-effector 1, O', elbow 1', end-effector 2), (6, 2)."""
        p = self.params
        q = np.asarray(q, float)
        t0 = q[TH0]
        a1, a12 = t0 + q[TH1], t0 + q[TH1] + q[TH2]
        b1, b12 = t0 + q[TH1P], t0 + q[TH1P] + q[TH2P]
        O = q[X0:]
        Op = O + p.w * _u(t0)
        P1 = O + p.l1 * _u(a1)
        P1p = Op + p.l1p * _u(b1)
        return np.array([O, P1, P1 + p.l2 * _u(a12), Op, P1p, P1p + p.l2p * _u(b12)])

    def end_effectors(self, q: np.ndarray) -> np.ndarray:
        """(2, 2): end-effector of arm 1 and arm 2 (tips of links 2 and 2')."""
        return self.joint_points(q)[[2, 5]]

    def link_segments(self, q: np.ndarray) -> np.ndarray:
        """(4, 2, 2): links 1, 2, 1', 2' as (start, end) points."""
        P = self.joint_points(q)
        return np.array([[P[0], P[1]], [P[1], P[2]], [P[3], P[4]], [P[4], P[5]]])

    def end_effector_jacobian(self, q: np.ndarray, arm: int) -> np.ndarray:
        """2×7 Jacobian of end-effector `arm` (0 or 1) with respect to q."""
        p = self.params
        q = np.asarray(q, float)
        J = np.zeros((2, N))
        J[:, X0:] = np.eye(2)
        t0 = q[TH0]
        if arm == 0:
            i1, i2, l1, l2, base = TH1, TH2, p.l1, p.l2, 0.0
        else:
            i1, i2, l1, l2, base = TH1P, TH2P, p.l1p, p.l2p, p.w
        a1, a12 = t0 + q[i1], t0 + q[i1] + q[i2]
        d1, d12 = l1 * _du(a1), l2 * _du(a12)
        J[:, i1] = d1 + d12
        J[:, i2] = d12
        J[:, TH0] = base * _du(t0) + d1 + d12
        return J

    def arm_jacobian(self, q: np.ndarray, arm: int) -> np.ndarray:
        """2×2 Jacobian of an end-effector in C_B with respect to its own joints."""
        J = self.end_effector_jacobian(q, arm)
        cols = (TH1, TH2) if arm == 0 else (TH1P, TH2P)
        return _rot(q[TH0]).T @ J[:, cols]


def _du(a: float) -> np.ndarray:
    return np.array([-math.sin(a), math.cos(a)])
