"""The EKF's filter core: the state, its covariance and time, propagated through the dynamics.

The process model, its Jacobian and its noise are derived in estimation/README.md
("Process model"); the grasped rod rides on the base ("Object").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.model import DualArmModel, RobotParams

from . import ekf_models as em
from .ekf_linalg import inverse, solve
from .ekf_models import (
    BASE_POSE,
    BIAS,
    DIST,
    NX,
    OBJ,
    OBJ_TH,
    OBJD,
    QD,
    TH0,
    TH0D,
    X0,
    X0D,
    Y0,
    Y0D,
    Q,
)
from .ekf_tuning import EkfTuning

EYE = np.eye(NX)
_ZERO3 = np.zeros(3)
_BASE_POSE = np.array(BASE_POSE)  # an index array: faster to take than the list


def _attach_template() -> np.ndarray:
    """The constant part of `FilterCore.attach`'s projection: the object's rows replaced by
    the attached pose's and velocity's dependence on the base that does not vary."""
    T = EYE.copy()
    T[OBJ] = 0.0
    T[OBJD] = 0.0
    T[17, X0] = T[18, Y0] = T[19, TH0] = 1.0  # ∂(x, y, θ)_o / ∂(X0, Y0, θ0), but its θ0 column
    T[20, X0D] = T[21, Y0D] = T[22, TH0D] = 1.0
    return T


_ATTACH = _attach_template()


@dataclass
class FilterState:
    """The estimate and its covariance (replaced, not edited in place, by the steps)."""

    x: np.ndarray
    P: np.ndarray


@dataclass(frozen=True)
class StepTemplate:
    """What a step of a given length has constant: F's template (the Jacobian but its θ0
    column), the constant part of Q, the white-acceleration coefficients [[dt³/3, dt²/2],
    [dt²/2, dt]], and the linear state prediction x⁺ = kin x + gain q̈."""

    F: np.ndarray
    Qd: np.ndarray
    coef: np.ndarray
    kin: np.ndarray
    gain: np.ndarray


@dataclass
class Grasp:
    offset: np.ndarray  # (x, y, φ) of the object in C_B
    model: DualArmModel = field(repr=False)


class FilterCore:
    """x (23, layout in ekf_models), P and their time t; `propagate(t)` through the dynamics.

    `kf` holds x and P; `propagate` steps them (P⁺ = F P Fᵀ + Q), the measurement updates
    apply their correction with `correct`.
    """

    def __init__(self, cfg: TestbedConfig, params: RobotParams, tuning: EkfTuning):
        self.params = params
        self.tuning = tn = tuning
        self.model_free = DualArmModel(params)
        self.valves = em.ValveSchedule(cfg, keep=max(1.0, 2 * tn.history))
        self._friction = np.array([cfg.drive_for(j).friction for j in JOINT_NAMES])
        self.bias_sigma = math.radians(cfg.imu.bias_instability_deg_h) / 3600.0
        self._bias_q = 2.0 * self.bias_sigma ** 2 / tn.gyro_bias_tau  # (rad/s)²/s
        self._obj_mass, self._obj_inertia = float(cfg.object.mass), float(cfg.object.inertia)
        self._Sq = np.array([tn.joint_torque_psd] * 4
                            + [tn.base_torque_psd, tn.base_force_psd, tn.base_force_psd])
        self._stiction_var = self._friction ** 2 * tn.stiction_time
        self._tmpl: dict = {}
        self.object_contact = False  # grippers around the free rod: its process noise is larger
        self.reset()

    def reset(self) -> None:
        self.kf = FilterState(np.zeros(NX), np.eye(NX))
        self.t = -math.inf  # time of the estimate (−inf until initialized)
        self.tau = np.zeros(4)  # joint torques applied, N m
        self.grasp: Grasp | None = None

    def start(self, t: float, x: np.ndarray, P: np.ndarray) -> None:
        self.kf.x = x
        self.kf.P = P
        self.t = t

    def correct(self, dx: np.ndarray, Ka: np.ndarray, Kb: np.ndarray) -> None:
        """x += dx, P −= Ka Kbᵀ (K S Kᵀ as K (P Hᵀ)ᵀ: the optimal-gain reduction), symmetrized."""
        kf = self.kf
        kf.x = kf.x + dx
        P = kf.P - Ka @ Kb.T
        P = P + P.T
        P *= 0.5
        kf.P = P

    # -- prediction -----------------------------------------------------------
    def propagate(self, t: float) -> np.ndarray:
        """Step x and P from self.t to t in steps of at most max_step; returns their
        error transition (the product of the steps' F)."""
        total = t - self.t
        n = max(1, math.ceil(total / self.tuning.max_step - 1e-9))
        A = None
        for k in range(n):
            ta = self.t + total * k / n
            tb = self.t + total * (k + 1) / n if k < n - 1 else t
            F = self._step(ta, tb)
            A = F if A is None else F @ A
        self.t = t
        return A

    def _accel(self, x: np.ndarray, ta: float, tb: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q̈, M⁻¹ and the thrust's generalized-force rms (7,) over [ta, tb)."""
        q, qd = x[Q], x[QD]
        model = self.grasp.model if self.grasp else self.model_free
        M, b = model.mass_and_bias(q, qd)
        dt = tb - ta
        gen = np.zeros(7)
        self._tanh_q = np.tanh(qd[:4] / self.tuning.friction_rate)
        gen[:4] = self.tau - self._friction * self._tanh_q
        open_t = self.valves.open_time(ta, tb)
        if open_t is not self.valves.closed and open_t.any():  # (most steps: no command open)
            frac = open_t * (1.0 / dt)
            W = self.valves.wrench
            wb = W @ frac  # mean body wrench (fx, fy, moment about O) over the step
            c, s = math.cos(q[TH0]), math.sin(q[TH0])
            gen[TH0] = wb[2]
            gen[X0] = c * wb[0] - s * wb[1]
            gen[Y0] = s * wb[0] + c * wb[1]
            # Thrust scatter: each valve's force error × its open fraction, independent valves.
            wvar = (W * W) @ (frac * self.tuning.thrust_scatter ** 2)
        else:
            wvar = _ZERO3
        Minv = inverse(M)
        self._inertial = gen - b  # M q̈ without d: what an inertia error scales
        if self.grasp is None:
            a = Minv @ self._inertial
        else:
            # Held at both grippers, the rod closes a chain through the base: the joints
            # cannot move and their torques are internal to the chain. The drives' squeeze
            # against a grasp misfit (0.06-0.12 N m for a minute) taken as free-joint torques
            # predicted the joints at 2°/s between encoder samples, and the carry never
            # settled. So q̈_j = 0 and the composite moves as one rigid body: M_bb q̈_b = Q_b − b_b.
            a = np.zeros(7)
            a[TH0:] = solve(M[TH0:, TH0:], self._inertial[TH0:])
        a[X0] += x[15]
        a[Y0] += x[16]
        return a, Minv, wvar

    def _templates(self, dt: float) -> StepTemplate:
        """The constant matrices of a step of dt (cached: the tick is fixed)."""
        key = (round(dt, 9), self.grasp is not None, self.object_contact)
        hit = self._tmpl.get(key)
        if hit is not None:
            return hit
        tn = self.tuning
        h2, h3 = 0.5 * dt * dt, dt ** 3 / 3.0
        free = self.grasp is None
        # x⁺ = Φ x + G q̈: q += q̇ dt + ½ q̈ dt², q̇ += q̈ dt; the free rod at constant
        # velocity under d (q̈ holds d on X0, Y0 already).
        kin = EYE.copy()
        kin[Q, QD] = np.eye(7) * dt
        if free:
            kin[OBJ, OBJD] = np.eye(3) * dt
            kin[17:19, DIST] = np.eye(2) * h2
            kin[20:22, DIST] = np.eye(2) * dt
        gain = np.zeros((NX, 7))
        gain[Q] = np.eye(7) * h2
        gain[QD] = np.eye(7) * dt
        F = EYE.copy()
        F[Q, QD] = np.eye(7) * dt
        F[X0:Y0 + 1, DIST] = np.eye(2) * h2
        F[X0D:Y0D + 1, DIST] = np.eye(2) * dt
        F[OBJ, OBJD] = np.eye(3) * dt
        F[17:19, DIST] = np.eye(2) * h2
        F[20:22, DIST] = np.eye(2) * dt
        Qd = np.zeros((NX, NX))
        Qd[BIAS, BIAS] = self._bias_q * dt
        Qd[15, 15] = Qd[16, 16] = tn.disturbance_rw * dt
        if free:
            acc, alpha = ((tn.object_contact_accel_psd, tn.object_contact_alpha_psd) if self.object_contact
                          else (tn.object_accel_psd, tn.object_alpha_psd))
            for i, psd in ((17, acc), (18, acc), (19, alpha)):
                Qd[i, i] = psd * h3
                Qd[i, i + 3] = Qd[i + 3, i] = psd * h2
                Qd[i + 3, i + 3] = psd * dt
        if len(self._tmpl) > 8:
            self._tmpl.clear()
        hit = self._tmpl[key] = StepTemplate(F, Qd, np.array([[h3, h2], [h2, dt]]), kin, gain)
        return hit

    def _step(self, ta: float, tb: float) -> np.ndarray:
        """One propagation step; returns its error-transition F (23×23)."""
        dt = tb - ta
        x = self.kf.x
        a, Minv, wvar = self._accel(x, ta, tb)
        tm = self._templates(dt)
        c2 = 0.5 * dt * dt
        xn = tm.kin @ x + tm.gain @ a
        d0, d1 = x[15], x[16]
        F = tm.F.copy()
        # ∂q̈_XY/∂θ0 = J (q̈_XY − d) (rotation invariance about O); ∂q̈_XY/∂d = I (template).
        gx, gy = -(a[Y0] - d1), a[X0] - d0
        F[X0, TH0], F[Y0, TH0] = c2 * gx, c2 * gy
        F[X0D, TH0], F[Y0D, TH0] = dt * gx, dt * gy
        kf = self.kf
        # The products filterpy's EKF predict makes (without its copies of the prior; the
        # filter no longer imports filterpy, whose import loads scipy.stats: 0.6 s a process).
        kf.x = xn
        P = F @ kf.P @ F.T + tm.Qd
        P[:14, :14] += self._process_noise(Minv, wvar, tm.coef)
        kf.P = P
        if self.grasp is not None:
            F = self.attach() @ F
        return F

    def _process_noise(self, Minv: np.ndarray, wvar: np.ndarray, coef: np.ndarray) -> np.ndarray:
        """Q's (q, q̇) block of a step (the step's constant part, `StepTemplate.Qd`, is zero
        there): generalized-force noise through M⁻¹ (white over the step) and the thrust
        scatter with its correlation time."""
        tn = self.tuning
        Sq = self._Sq.copy()
        # Near zero speed the dry friction is anywhere in ±friction (stiction): its full range.
        Sq[:4] += self._stiction_var * (1.0 - self._tanh_q ** 2)
        if wvar is not _ZERO3:  # valves open in this step
            Sq[TH0] += wvar[2] * tn.thrust_correlation
            Sq[X0] += max(wvar[0], wvar[1]) * tn.thrust_correlation
            Sq[Y0] = Sq[X0]
        # The model's masses and inertias are known to `model_uncertainty` (relative): the
        # generalized forces they turn into accelerations carry that error, correlated over
        # a maneuver's accelerations (model_correlation).
        if tn.model_uncertainty > 0:
            Sq += (tn.model_uncertainty * self._inertial) ** 2 * tn.model_correlation
        Qc = (Minv * Sq) @ Minv
        # [[Qc dt³/3, Qc dt²/2], [Qc dt²/2, Qc dt]] (white acceleration over the step): the
        # Kronecker product coef ⊗ Qc, one broadcast product, its (2, 7, 2, 7) layout read as 14×14.
        return (coef[:, None, :, None] * Qc[None, :, None, :]).reshape(14, 14)

    # -- grasp ----------------------------------------------------------------
    def attach(self) -> np.ndarray:
        """Put the object on the base (x_o = g(x_base)) and project P; returns the projection."""
        x, P = self.kf.x, self.kf.P
        pose, G = em.attached_pose(x[_BASE_POSE], self.grasp.offset)
        T = _ATTACH.copy()
        T[17, TH0], T[18, TH0] = G[0, 2], G[1, 2]  # the rest of G is constant (_ATTACH)
        # Velocity: v_o = v_O + θ̇0 J (p_o − O), ω_o = θ̇0 (linearized in θ̇0 and the rates).
        r = pose[:2] - x[X0:Y0 + 1]
        w = x[TH0D]
        T[20, TH0D], T[21, TH0D] = -r[1], r[0]
        T[20, TH0], T[21, TH0] = -w * r[0], -w * r[1]
        x[OBJ] = pose
        x[OBJD] = (x[X0D] - w * r[1], x[Y0D] + w * r[0], w)
        self.kf.P = T @ P @ T.T
        return T

    def hold(self) -> np.ndarray:
        """The rod held at its current offset from the base: the composite's dynamics from now
        on. Returns the projection onto the attached state (see `attach`)."""
        x = self.kf.x
        th = x[TH0]
        c, s = math.cos(th), math.sin(th)
        d = x[17:19] - x[[X0, Y0]]
        offset = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], x[OBJ_TH] - th])
        params = em.composite_params(self.params, self._obj_mass, self._obj_inertia, offset)
        self.grasp = Grasp(offset, DualArmModel(params))
        return self.attach()

    def release(self) -> None:
        """The rod free again. While attached it was only known to the grasp's compliance;
        letting go also nudges it: some velocity uncertainty (1 mm/s, 0.1°/s)."""
        self.grasp = None
        P, tn = self.kf.P, self.tuning
        P[17, 17] += tn.grasp_sigma ** 2
        P[18, 18] += tn.grasp_sigma ** 2
        P[19, 19] += tn.grasp_angle_sigma ** 2
        P[20, 20] += 1e-6
        P[21, 21] += 1e-6
        P[22, 22] += math.radians(0.1) ** 2
