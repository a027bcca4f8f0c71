"""Computed-torque control laws for the elementary maneuvers (paper §4.2).

Every elementary maneuver (rotation in place, straight-line translation, arm
repositioning with the base held, joint locking) is one reference `Setpoint`
for all seven coordinates; the law turns it into u = (τ1, τ2, τ1', τ2', τc,
fcx, fcy) by computed torque on the model,

    q̈_des = q̈_ref + Kp e + Kd ė (+ Ki ∫e on the base),   u = B⁻¹ (M q̈_des + bias),

which is the paper's (29)-(30) when the reference is a pure rotation: with the
joints and the centroid held, q̈_des = e_θ0 (Kp Δθ0 + Kr Δθ̇0) and the rows of
B⁻¹ M give h_i5 (Kp Δθ0 + Kr Δθ̇0) and B⁻¹ bias gives V_i
(tests/unit/test_control_laws.py checks this against `DualArmModel.paper_form`).
The base reference is for its centroid (the point a rotation in place keeps
still, and the one thrust acts on) rather than O.

Gains come from stated bandwidths: base loops place a triple pole at −ω
((s + ω)³: Kp = 3ω², Kd = 3ω, Ki = ω³), the integral rejecting the constant
disturbance of the table tilt; joint loops likewise ((s + ω_j)³), their integral overcoming the joints'
Coulomb friction so a locked joint holds its angle to a fraction of a degree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from testbed.model import DualArmModel, RobotParams, rot, wrap
from testbed.model.dynamics import TH0, X0

_J = np.array([[0.0, -1.0], [1.0, 0.0]])


@dataclass(frozen=True)
class Setpoint:
    """Reference for all coordinates at one instant (table frame, SI)."""

    joints: np.ndarray  # (4,) rad
    joints_rate: np.ndarray = field(default_factory=lambda: np.zeros(4))
    joints_acc: np.ndarray = field(default_factory=lambda: np.zeros(4))
    centroid: np.ndarray = field(default_factory=lambda: np.zeros(2))  # base centroid, table frame
    centroid_vel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    centroid_acc: np.ndarray = field(default_factory=lambda: np.zeros(2))
    theta0: float = 0.0
    theta0_rate: float = 0.0
    theta0_acc: float = 0.0


@dataclass(frozen=True)
class Gains:
    kp_t: float
    kd_t: float
    ki_t: float
    kp_r: float
    kd_r: float
    ki_r: float
    kp_j: float
    kd_j: float
    ki_j: float = 0.0

    @classmethod
    def from_bandwidths(cls, translation: float, rotation: float, joint: float,
                        damping: float = 1.0) -> Gains:
        wt, wr, wj = translation, rotation, joint
        return cls(kp_t=3 * wt**2, kd_t=3 * wt, ki_t=wt**3,
                   kp_r=3 * wr**2, kd_r=3 * wr, ki_r=wr**3,
                   kp_j=3 * wj**2, kd_j=3 * wj, ki_j=wj**3)


@dataclass(frozen=True)
class Payload:
    """A body rigidly held by the base (the grasped rod with the joints locked)."""

    mass: float
    inertia: float
    r_body: np.ndarray  # its centroid in C_B


class ComputedTorqueLaw:
    """u from a Setpoint and the state; stepped with explicit times, no I/O."""

    def __init__(self, params: RobotParams, gains: Gains, integral_limit: float = 0.05,
                 joint_deadband: float = 3e-4):
        self.model = DualArmModel(params)
        self.params = params
        self.gains = gains
        self.c_body = np.array([params.x_co, params.y_co])
        self.payload: Payload | None = None
        self.integral_limit = integral_limit
        self.joint_deadband = joint_deadband
        self._int_p = np.zeros(2)
        self._int_th = 0.0
        self._int_j = np.zeros(4)
        self._M: np.ndarray | None = None
        self._b = np.zeros(7)
        self._Binv = np.eye(7)
        self._qdd_base = np.zeros(3)

    def reset_integrators(self) -> None:
        """Zero the integrals: at each new maneuver (a new reference) and at the grasp (new
        dynamics), so what was learned for the last one is not released into the next."""
        self._int_p[:] = 0.0
        self._int_th = 0.0
        self._int_j[:] = 0.0

    @property
    def integrals(self) -> np.ndarray:
        """(∫e_x, ∫e_y, ∫e_θ0, ∫e_θ1, ∫e_θ2, ∫e_θ1', ∫e_θ2'), a copy."""
        return np.concatenate((self._int_p, [self._int_th], self._int_j))

    def centroid(self, q: np.ndarray) -> np.ndarray:
        return q[X0:] + rot(q[TH0]) @ self.c_body

    def centroid_velocity(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return qd[X0:] + qd[TH0] * (rot(q[TH0]) @ _J @ self.c_body)

    def joint_acceleration(self, qj: np.ndarray, qjd: np.ndarray, ref: np.ndarray, ref_rate: np.ndarray,
                           ref_acc: np.ndarray) -> np.ndarray:
        g = self.gains
        return ref_acc + g.kp_j * (ref - qj) + g.kd_j * (ref_rate - qjd) + g.ki_j * self._int_j

    def desired_acceleration(self, q: np.ndarray, qd: np.ndarray, sp: Setpoint) -> np.ndarray:
        g = self.gains
        qdd = np.zeros(7)
        qdd[:4] = self.joint_acceleration(q[:4], qd[:4], sp.joints, sp.joints_rate, sp.joints_acc)
        e_th = wrap(sp.theta0 - q[TH0])
        a0 = sp.theta0_acc + g.kp_r * e_th + g.kd_r * (sp.theta0_rate - qd[TH0]) + g.ki_r * self._int_th
        e_p = sp.centroid - self.centroid(q)
        e_v = sp.centroid_vel - self.centroid_velocity(q, qd)
        ac = sp.centroid_acc + g.kp_t * e_p + g.kd_t * e_v + g.ki_t * self._int_p
        qdd[TH0] = a0
        # c = O + R c_b  =>  c̈ = Ö + θ̈0 R J c_b − θ̇0² R c_b
        R = rot(q[TH0])
        qdd[X0:] = ac - a0 * (R @ _J @ self.c_body) + qd[TH0] ** 2 * (R @ self.c_body)
        return qdd

    def integrate(self, q: np.ndarray, sp: Setpoint, dt: float) -> None:
        """Advance the base integrators by dt (call once per base-control tick)."""
        lim = self.integral_limit
        self._int_p = np.clip(self._int_p + dt * (sp.centroid - self.centroid(q)), -lim, lim)
        self._int_th = float(np.clip(self._int_th + dt * wrap(sp.theta0 - q[TH0]), -lim, lim))
        # The joint integral only works outside a small deadband: inside it a
        # joint stuck on its Coulomb friction is where it should be, and
        # integrating on would wind up and break it loose again (hunting).
        e_j = sp.joints - q[:4]
        e_j = np.where(np.abs(e_j) > self.joint_deadband, e_j, 0.0)
        self._int_j = np.clip(self._int_j + dt * e_j, -lim, lim)

    def update_model(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Evaluate M, bias and B⁻¹ at the state (with the payload, if any).

        The composition layer calls this at the supervisor rate and `command`
        at the joint rate: the configuration moves little in 20 ms, the
        feedback terms are what must be fresh.
        """
        q = np.asarray(q, float)
        qd = np.asarray(qd, float)
        M = self.model.mass_matrix(q)
        b = self.model.bias(q, qd)
        if self.payload is not None:
            Mp, bp = self._payload_terms(q, qd)
            M = M + Mp
            b = b + bp
        self._M, self._b = M, b
        self._Binv = self.model.force_map_inverse(q)

    def command(self, q: np.ndarray, qd: np.ndarray, sp: Setpoint, fresh: bool = True) -> np.ndarray:
        """u = B⁻¹ (M q̈_des + bias): (τ1, τ2, τ1', τ2', τc, fcx, fcy).

        fresh=False reuses the model terms of the last `update_model`.
        """
        q = np.asarray(q, float)
        qd = np.asarray(qd, float)
        if fresh or self._M is None:
            self.update_model(q, qd)
        qdd = self.desired_acceleration(q, qd, sp)
        self._qdd_base = qdd[4:].copy()
        u = self._Binv @ (self._M @ qdd + self._b)
        # The base wrench sees the joints' *reference* accelerations, not their
        # feedback corrections: those are for the fast joint loop to realise,
        # and a joint held back by friction does not push on the base as the
        # correction predicts — feeding it to the thrusters would excite the
        # slow base loop (seen as a base oscillation with joint stick-slip).
        qdd_b = qdd.copy()
        qdd_b[:4] = sp.joints_acc
        u[4:] = (self._Binv @ (self._M @ qdd_b + self._b))[4:]
        return u

    def joint_torques(self, qj: np.ndarray, qjd: np.ndarray, sp: Setpoint, dt: float) -> np.ndarray:
        """Joint torques at the joint-loop rate between two `command` calls.

        The joint reference is carried forward from the last setpoint by its
        rate and acceleration (dt after it); the model terms and the base's
        desired acceleration are those of the last `command`. Since B's joint
        block is the identity, τ = M_jj q̈_j + M_jb q̈_b + bias_j.
        """
        ref = sp.joints + dt * sp.joints_rate + 0.5 * dt * dt * sp.joints_acc
        rate = sp.joints_rate + dt * sp.joints_acc
        qdd_j = self.joint_acceleration(qj, qjd, ref, rate, sp.joints_acc)
        M = self._M
        return M[:4, :4] @ qdd_j + M[:4, 4:] @ self._qdd_base + self._b[:4]

    def _payload_terms(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mass-matrix and bias terms of a body fixed in C_B at r_body."""
        p = self.payload
        R = rot(q[TH0])
        Jp = np.zeros((2, 7))
        Jp[:, TH0] = R @ _J @ p.r_body
        Jp[:, X0:] = np.eye(2)
        M = p.mass * Jp.T @ Jp
        M[TH0, TH0] += p.inertia
        b = p.mass * Jp.T @ (-(qd[TH0] ** 2) * (R @ p.r_body))
        return M, b

