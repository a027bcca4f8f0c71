"""The EKF's aiding sources, one class per sensor: encoders, gyro, base vision, object vision.

Each turns its sample into a `Measurement` (z, R, h and H) and says what a gated-out
measurement or a persistent NIS excess of its sensor means. The encoders and the gyro
fuse their sample at once (`update(ekf, sample)`); the vision sources give the
measurement of one observation (`measurement(ekf, obs)`), because the observations of a
frame are fused together as one stacked correction (MissionEKF.update_vision).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.messages import GripPointsObservation, GyroMeasurement, JointMeasurement, PoseObservation

from . import ekf_models as em
from .ekf_fuse import Measurement
from .ekf_models import BASE_POSE, BIAS, NX, OBJ, OBJ_POSE, OBJD, TH0D
from .ekf_tuning import EkfTuning

if TYPE_CHECKING:  # the facade, for the type hints only (it imports this module)
    from .ekf import MissionEKF


class AidSource:
    """What a sensor's rejected measurements and NIS excess mean: by default, divergence."""

    sensor: str

    def on_rejected(self, ekf: MissionEKF, item: Measurement) -> None:
        ekf.supervision.check_reject_run(self.sensor)

    def on_accepted(self, ekf: MissionEKF, item: Measurement) -> None:
        pass

    def on_nis_excess(self, ekf: MissionEKF, item: Measurement, m: int) -> None:
        ekf.supervision.diverge_nis(self.sensor, m)


class EncoderUpdate(AidSource):
    """Joint angles and rates of the valid joints; their measured torques become the input."""

    sensor = "joints"

    def __init__(self, cfg: TestbedConfig, tuning: EkfTuning):
        drives = [cfg.drive_for(j) for j in JOINT_NAMES]
        quantum = np.array([2.0 * math.pi / (d.gear_ratio * d.encoder_counts) for d in drives])
        self.sigma = quantum / math.sqrt(12.0)  # uniform quantization error
        self.sigma_rate = np.hypot(quantum / math.sqrt(12.0), tuning.joint_velocity_sigma)
        self._cache: dict = {}
        self._every = self._subset(np.arange(4))

    def update(self, ekf: MissionEKF, m: JointMeasurement) -> bool:
        valid = np.asarray(m.valid, dtype=bool)
        pos = np.asarray(m.position, dtype=float)
        vel = np.asarray(m.velocity, dtype=float)
        tau = np.asarray(m.torque, dtype=float)
        if pos.shape != (4,) or vel.shape != (4,) or tau.shape != (4,) or valid.shape != (4,):
            raise ValueError(f"update_joints: position, velocity, torque and valid must have 4 "
                             f"entries, got {pos.shape}, {vel.shape}, {tau.shape}, {valid.shape}")
        ok = valid & np.isfinite(pos) & np.isfinite(vel)
        all_ok = bool(ok.all())
        if all_ok and math.isfinite(float(tau.sum())):
            ekf.core.tau = tau.copy()
        if not ekf.initialized:
            if all_ok:
                ekf.initializer.add_joints(m)
            ekf.supervision.drop(self.sensor)
            return False
        if all_ok:
            z, (R, rows, model) = np.concatenate((pos, vel)), self._every
        else:
            idx = np.flatnonzero(ok)
            if idx.size == 0:
                ekf.supervision.drop(self.sensor)
                return False
            z, (R, rows, model) = np.concatenate((pos[idx], vel[idx])), self._subset(idx)
        return ekf.fuse(m.t, [Measurement(self.sensor, z, R, model, (), rows)])[0]

    def _subset(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, Callable]:
        """R, the state rows and the model h(x, dt) of the joints idx (cached per subset)."""
        key = idx.tobytes()
        cached = self._cache.get(key)
        if cached is None:
            k = idx.size
            H0 = np.zeros((2 * k, NX))
            H0[np.arange(k), idx] = 1.0
            H0[k + np.arange(k), 7 + idx] = 1.0
            Hdt = np.zeros((2 * k, NX))
            Hdt[np.arange(k), 7 + idx] = 1.0
            R = np.diag(np.concatenate((self.sigma[idx], self.sigma_rate[idx])) ** 2)
            rows = np.concatenate((idx, 7 + idx))
            rates = 7 + idx

            def model(x, dt):
                h = x[rows]
                if dt == 0.0:
                    return h, H0
                h[:k] += x[rates] * dt
                return h, H0 + Hdt * dt

            cached = self._cache[key] = (R, rows, model)
        return cached


class GyroUpdate(AidSource):
    """The base's rate plus the gyro bias."""

    sensor = "gyro"

    def __init__(self, cfg: TestbedConfig):
        imu = cfg.imu
        # A rate noise density N (rad/s/√Hz) sampled at fs: σ = N √fs per sample.
        sigma = math.radians(imu.noise_density_deg) * math.sqrt(imu.rate)
        self._R = np.array([[sigma ** 2]])
        self._H = np.zeros((1, NX))
        self._H[0, TH0D] = self._H[0, BIAS] = 1.0

    def update(self, ekf: MissionEKF, m: GyroMeasurement) -> bool:
        if not ekf.initialized or not m.usable:
            ekf.supervision.drop(self.sensor)
            return False
        H = self._H

        def model(x, dt):
            return np.array([x[TH0D] + x[BIAS]]), H

        return ekf.fuse(m.t, [Measurement(self.sensor, np.array([m.rate]), self._R, model, ())])[0]


def pose_floors(sigma: float, angle_sigma: float) -> dict[int, np.ndarray]:
    """A pose covariance floor per marker count n = 1..8: σ²/n on x and y, σθ²/n on θ."""
    return {n: np.diag([sigma ** 2 / n] * 2 + [angle_sigma ** 2 / n]) for n in range(1, 9)}


def edge_floor(cov: np.ndarray, var: float) -> np.ndarray:
    """The view's covariance scaled so that its position variance at the markers seen is
    `var` per axis: a corner pull acts like more corner noise, so it keeps the fit's geometry
    (the heading of one marker from its own corners, the lever from the markers to the
    body's origin). The position at the markers is the position given the heading (Schur
    complement of θ). A covariance without that shape (no heading variance, not positive
    semi-definite: a remote vision node's message can hold anything) gets `var` on x and y
    alone, so the floor itself is never negative."""
    c = np.asarray(cov, float)
    per_axis = 0.0
    if c[2, 2] > 0.0 and np.linalg.eigvalsh(0.5 * (c + c.T))[0] >= -1e-9 * float(np.trace(c)):
        per_axis = 0.5 * float(np.trace(c[:2, :2] - np.outer(c[:2, 2], c[2, :2]) / c[2, 2]))
    if not (per_axis > 0.0 and math.isfinite(per_axis)):
        return np.diag([var, var, 0.0])
    return c * (var / per_axis)


def pose_model(rows: list[int]) -> Callable:
    """h(x, dt) = pose extrapolated by its velocity over dt, for a pose at state `rows`."""
    vel = np.array([r + 7 for r in rows] if rows[0] < 7 else [r + 3 for r in rows])
    rows = np.array(rows)  # an index array: faster to take than a list, the same entries
    H0 = np.zeros((3, NX))
    H0[[0, 1, 2], rows] = 1.0
    Hv = np.zeros((3, NX))
    Hv[[0, 1, 2], vel] = 1.0

    def model(x, dt):
        if dt == 0.0:
            return x[rows], H0
        return x[rows] + x[vel] * dt, H0 + Hv * dt

    return model


def _finite(*arrays) -> bool:
    # A NaN or inf anywhere makes the sum non-finite (one reduction per array).
    return all(math.isfinite(float(a.sum())) for a in arrays)


class VisionFloor:
    """The vision error floor added to a pose observation's covariance (tuning.vision_*_floor)."""

    def __init__(self, tuning: EkfTuning):
        self._floors = pose_floors(tuning.vision_marker_floor, tuning.vision_angle_floor)

    def __call__(self, n_markers: int) -> np.ndarray:
        """The floor for a pose from n markers."""
        return self._floors[min(max(int(n_markers), 1), 8)]


class BaseVisionUpdate(AidSource):
    """The base's pose (X0, Y0, θ0) from its markers; before initialization, half a fix."""

    sensor = "vision_base"

    def __init__(self, tuning: EkfTuning):
        self._floor = VisionFloor(tuning)
        self._model = pose_model(BASE_POSE)
        self._rows = np.array(BASE_POSE)

    def measurement(self, ekf: MissionEKF, obs: PoseObservation) -> Measurement | None:
        pose, cov = np.asarray(obs.pose, float), np.asarray(obs.cov, float)
        if pose.shape != (3,) or cov.shape != (3, 3) or not _finite(pose, cov):
            ekf.supervision.drop(self.sensor)
            return None
        if not ekf.initialized:
            ekf.start(ekf.initializer.add_base(obs))  # the fix takes the view's own covariance
            return None
        return Measurement(self.sensor, pose, cov + self._floor(obs.n_markers), self._model, (2,),
                           self._rows)


class ObjectVisionUpdate(AidSource):
    """The rod's pose (centre, long-axis angle) from its markers or its gripping points.

    Free, a run of gated-out views that agree with one another is a rod that moved (nudged,
    sliding): its estimate restarts there (`reacquired`). Views that disagree among
    themselves are bad views (an arm over a marker during the approach, 0.3-1 mm off): the
    estimate coasts on, and the filter is not declared diverged for them. Held, the views
    correct the base through the grasp, with the grasp's compliance.
    """

    sensor = "vision_object"

    def __init__(self, cfg: TestbedConfig, tuning: EkfTuning):
        self._floor = VisionFloor(tuning)
        self.tuning = tuning
        self._grip_body = np.asarray(cfg.object.gripping_points, float)
        self._model = pose_model(OBJ_POSE)
        self._rows = np.array(OBJ_POSE)
        self._run_length = dict(tuning.max_consecutive_rejects).get(self.sensor, 12)
        self.reset()

    def reset(self) -> None:
        self._last_t: float | None = None  # capture time of the last object pose used
        self._lost: Measurement | None = None  # the view to restart the free rod from
        self._rejects: list[Measurement] = []
        self.reacquired = 0

    def points_measurement(self, ekf: MissionEKF, obs: GripPointsObservation) -> Measurement | None:
        if self._last_t is not None and abs(obs.t - self._last_t) < 1e-9:
            # Same frame as an object pose already used: the same fit, no new information
            # (VisionPipeline sends both); not counted as dropped.
            return None
        pts, cov = np.asarray(obs.points, float), np.asarray(obs.cov, float)
        if pts.shape != (2, 2) or cov.shape != (4, 4) or not _finite(pts, cov):
            ekf.supervision.drop(self.sensor)
            return None
        pose, cov = em.pose_from_points(pts, self._grip_body, cov)
        return self._measurement(ekf, obs.t, pose, cov, 1)

    def pose_measurement(self, ekf: MissionEKF, obs: PoseObservation) -> Measurement | None:
        return self._measurement(ekf, obs.t, np.asarray(obs.pose, float), np.asarray(obs.cov, float),
                                 obs.n_markers)

    def _measurement(self, ekf: MissionEKF, t: float, pose: np.ndarray, cov: np.ndarray,
                     n_markers: int) -> Measurement | None:
        if pose.shape != (3,) or cov.shape != (3, 3) or not _finite(pose, cov):
            ekf.supervision.drop(self.sensor)
            return None
        tn = self.tuning
        floor = self._floor(n_markers)
        if ekf.core.object_contact and not ekf.grasped:
            floor = floor + edge_floor(cov, tn.arm_edge_sigma ** 2 / max(int(n_markers), 1))
        cov = cov + floor
        self._last_t = t
        if not ekf.initialized:
            ekf.start(ekf.initializer.add_object(t, pose, cov))
            return None
        if ekf.grasped:
            cov = cov + np.diag([tn.grasp_sigma ** 2] * 2 + [tn.grasp_angle_sigma ** 2])
        return Measurement(self.sensor, pose, cov, self._model, (2,), self._rows)

    def on_rejected(self, ekf: MissionEKF, item: Measurement) -> None:
        if ekf.grasped:
            super().on_rejected(ekf, item)
            return
        runs = self._rejects
        runs.append(item)
        n = self._run_length
        if len(runs) < n:
            return
        del runs[:-n]
        z = np.array([r.z for r in runs])
        sd = np.sqrt(np.max([np.diag(r.R) for r in runs], axis=0))
        spread = np.abs(z - z.mean(axis=0))
        spread[:, 2] = np.abs(np.remainder(z[:, 2] - z[-1, 2] + math.pi, 2 * math.pi) - math.pi)
        if np.all(spread <= 3.0 * sd):
            self._lost = runs[-1]  # restarted once this frame is fused
            runs.clear()

    def on_accepted(self, ekf: MissionEKF, item: Measurement) -> None:
        self._rejects.clear()

    def on_nis_excess(self, ekf: MissionEKF, item: Measurement, m: int) -> None:
        if ekf.grasped:
            super().on_nis_excess(ekf, item, m)
        else:
            self._lost = item

    def after_frame(self, ekf: MissionEKF) -> None:
        """Restart the free rod if this frame found it lost."""
        if self._lost is not None:
            self._reacquire(ekf, self._lost)
            self._lost = None

    def _reacquire(self, ekf: MissionEKF, item: Measurement) -> None:
        """The free rod's estimate disagrees with a run of its observations: the rod alone is
        lost (the base is not), so restart it from the latest observation instead of
        declaring the filter diverged; the history is cleared (its object states are stale)."""
        x, P = ekf.core.kf.x, ekf.core.kf.P
        x[OBJ] = item.z
        x[OBJD] = 0.0
        P[OBJ, :] = 0.0
        P[:, OBJ] = 0.0
        P[np.ix_(OBJ_POSE, OBJ_POSE)] = item.R
        P[20, 20] = P[21, 21] = 1e-6  # (1 mm/s)²
        P[22, 22] = math.radians(0.1) ** 2
        ekf.history.clear()
        st = ekf.supervision.stats[self.sensor]
        st.consecutive = 0
        st.nis_recent = None
        self.reacquired += 1

