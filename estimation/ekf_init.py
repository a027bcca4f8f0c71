"""The EKF's initialization: the first consistent vision fix.

A fix is a base and an object observation of the same frame, with sane covariances and a
valid joint measurement close to it. It initializes the filter only with a previous fix
within `tuning.init_window` that agrees with it within the speed limits (one bad frame
cannot initialize the filter); the velocities come from the two fixes.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from testbed.config import TestbedConfig
from testbed.messages import JointMeasurement, PoseObservation
from testbed.model.frames import wrap

from .ekf_models import BASE_POSE, BIAS, JOINT_RATES, JOINTS, NX, OBJ, OBJD, TH0D, X0D, Y0D
from .ekf_tuning import EkfTuning

_BASE_RATES = [X0D, Y0D, TH0D]


@dataclass
class Fix:
    t: float
    base: PoseObservation | None = None
    obj: tuple[np.ndarray, np.ndarray] | None = None  # pose, cov


@dataclass(frozen=True)
class InitialState:
    t: float
    x: np.ndarray
    P: np.ndarray


@dataclass(frozen=True)
class PriorSigmas:
    """The per-sample noise the initial covariance starts from."""

    joint: np.ndarray  # rad, encoder angle (quantization)
    joint_rate: np.ndarray  # rad/s
    gyro_bias: float  # rad/s


class Initializer:
    """Collects fixes and joint samples until a consistent pair of fixes gives x and P."""

    def __init__(self, cfg: TestbedConfig, tuning: EkfTuning, sigmas: PriorSigmas):
        self.tuning = tuning
        self._sig = sigmas
        self._v_max = float(cfg.limits.base_speed)
        self._w_max = math.radians(cfg.limits.base_rate_deg)
        self.reset()

    def reset(self) -> None:
        self._fixes: dict[float, Fix] = {}
        self._prev: Fix | None = None
        self._joints: deque[JointMeasurement] = deque(maxlen=128)

    def add_joints(self, m: JointMeasurement) -> None:
        """A valid joint sample (initialization picks the one nearest the fix)."""
        self._joints.append(m)

    def add_base(self, obs: PoseObservation) -> InitialState | None:
        """A base pose observation; the initial state when it completes a consistent fix."""
        self._fix(obs.t).base = obs
        return self._try(obs.t)

    def add_object(self, t: float, pose: np.ndarray, cov: np.ndarray) -> InitialState | None:
        """An object pose (its covariance with the vision floor); as `add_base`."""
        self._fix(t).obj = (pose, cov)
        return self._try(t)

    def _fix(self, t: float) -> Fix:
        for k, f in self._fixes.items():
            if abs(k - t) < 1e-6:
                return f
        f = self._fixes[t] = Fix(t)
        return f

    def _fix_ok(self, f: Fix) -> bool:
        tn = self.tuning
        for cov in (np.asarray(f.base.cov, float), f.obj[1]):
            if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
                return False
            ev = np.linalg.eigvalsh(0.5 * (cov + cov.T))
            if ev.min() <= 0:
                return False
            d = np.diag(cov)
            if max(d[0], d[1]) > tn.init_max_position_std ** 2 or d[2] > tn.init_max_angle_std ** 2:
                return False
        return bool(np.all(np.isfinite(f.base.pose)) and np.all(np.isfinite(f.obj[0])))

    def _try(self, t: float) -> InitialState | None:
        f = self._fix(t)
        # Forget fixes that can no longer pair up.
        for k in [k for k in self._fixes if k < t - self.tuning.init_window]:
            del self._fixes[k]
        if f.base is None or f.obj is None:
            return None
        del self._fixes[min(self._fixes, key=lambda k: abs(k - t))]
        if not self._fix_ok(f):
            return None
        prev, self._prev = self._prev, f
        j = min(self._joints, key=lambda m: abs(m.t - f.t), default=None)
        if prev is None or j is None or abs(j.t - f.t) > self.tuning.init_joint_age:
            return None
        dt = f.t - prev.t
        if not 1e-4 < dt <= self.tuning.init_window:
            return None
        return self._from_pair(f, prev, dt, j)

    def _from_pair(self, f: Fix, prev: Fix, dt: float, j: JointMeasurement) -> InitialState | None:
        """The initial state from two fixes dt apart, if both bodies moved no more than the
        speed limits allow (plus 6 σ)."""
        pb, cb = np.asarray(f.base.pose, float), np.asarray(f.base.cov, float)
        pb0, cb0 = np.asarray(prev.base.pose, float), np.asarray(prev.base.cov, float)
        po, co = f.obj
        po0, co0 = prev.obj
        db = pb - pb0
        db[2] = wrap(db[2])
        do = po - po0
        do[2] = wrap(do[2])
        for dpose, c1, c2 in ((db, cb, cb0), (do, co, co0)):
            sig = np.sqrt(np.diag(c1) + np.diag(c2))
            if (math.hypot(dpose[0], dpose[1]) > self._v_max * dt + 6 * max(sig[0], sig[1])
                    or abs(dpose[2]) > self._w_max * dt + 6 * sig[2]):
                return None
        s = self._initial_state(f, db / dt, (cb + cb0) / dt ** 2, do / dt, (co + co0) / dt ** 2, j)
        self._fixes.clear()
        self._joints.clear()
        return s

    def _initial_state(self, f: Fix, vb, cvb, vo, cvo, j: JointMeasurement) -> InitialState:
        tn, sig = self.tuning, self._sig
        x = np.zeros(NX)
        P = np.zeros((NX, NX))
        dtj = f.t - j.t
        x[JOINTS] = np.asarray(j.position, float) + np.asarray(j.velocity, float) * dtj
        x[JOINT_RATES] = j.velocity
        # The joints accelerate up to ~tn.init_joint_accel between the sample and the fix.
        acc = tn.init_joint_accel
        P[JOINTS, JOINTS] = np.diag(sig.joint ** 2 + (0.5 * acc * dtj * dtj) ** 2)
        P[JOINT_RATES, JOINT_RATES] = np.diag(sig.joint_rate ** 2 + (acc * dtj) ** 2)
        x[BASE_POSE] = f.base.pose
        P[np.ix_(BASE_POSE, BASE_POSE)] = f.base.cov
        x[_BASE_RATES] = vb
        # Speed may have changed between the fixes: add a margin of the limits' 5 %.
        P[np.ix_(_BASE_RATES, _BASE_RATES)] = cvb + np.diag(
            [(0.05 * self._v_max) ** 2] * 2 + [(0.05 * self._w_max) ** 2]) * 0.01
        x[OBJ] = f.obj[0]
        P[OBJ, OBJ] = f.obj[1]
        x[OBJD] = vo
        P[OBJD, OBJD] = cvo + np.diag([(0.05 * self._v_max) ** 2] * 2
                                      + [(0.05 * self._w_max) ** 2]) * 0.01
        P[BIAS, BIAS] = sig.gyro_bias ** 2
        P[15, 15] = P[16, 16] = tn.init_dist_sigma ** 2
        return InitialState(f.t, x, 0.5 * (P + P.T))
