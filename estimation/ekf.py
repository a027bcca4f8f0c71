"""The mission EKF: encoders, gyro and (late) vision fused into the robot and object state.

A plain object stepped with explicit times and inputs, no I/O and no ground truth. Per
control tick: `predict(t)` to the tick time, then `update_joints` / `update_gyro` with that
tick's measurements; vision observations go to `update_vision` whenever they arrive,
stamped with their capture time, and are fused at that time. The commands actually
applied go in through `apply_valve_command` and `set_joint_torques` (or the measured
torques of `update_joints`); `set_grasped` and `set_object_contact` say what the grippers do.

`MissionEKF` is the facade over the pieces, a module each: the filter core (ekf_core),
the late-measurement history (ekf_history), gating and health (ekf_gating),
initialization (ekf_init), the measurement update (ekf_fuse) and one aiding source per
sensor (ekf_aid_sources). The derivations are in estimation/README.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from testbed.config import TestbedConfig
from testbed.messages import (
    GripPointsObservation,
    GyroMeasurement,
    JointMeasurement,
    PoseObservation,
    RobotState,
    ValveCommand,
)
from testbed.model import RobotParams
from testbed.model.frames import wrap

from .ekf_aid_sources import AidSource, BaseVisionUpdate, EncoderUpdate, GyroUpdate, ObjectVisionUpdate
from .ekf_core import FilterCore
from .ekf_fuse import Measurement, MeasurementFusion
from .ekf_gating import SENSORS, EkfHealth, Supervision
from .ekf_history import DelayHistory
from .ekf_init import Initializer, InitialState, PriorSigmas
from .ekf_models import OBJ, OBJD, QD, TH0, Q
from .ekf_tuning import EkfTuning


class MissionEKF:
    """Base, arms, gyro bias, table tilt and the object, from encoders, gyro and vision.

    The pieces (`core`, `history`, `supervision`, `initializer`, the aiding sources) and
    `fuse` / `start` are what the pieces use of each other; callers use the methods below.
    """

    def __init__(self, cfg: TestbedConfig, params: RobotParams | None = None,
                 tuning: EkfTuning | None = None):
        self.cfg = cfg
        self.params = params or RobotParams.from_config(cfg)
        self.tuning = tn = tuning or EkfTuning()
        self.core = FilterCore(cfg, self.params, tn)
        self.history = DelayHistory(tn)
        self.supervision = Supervision(tn)
        self.encoders = EncoderUpdate(cfg, tn)
        self.gyro = GyroUpdate(cfg)
        self.base_vision = BaseVisionUpdate(tn)
        self.object_vision = ObjectVisionUpdate(cfg, tn)
        self.aid_sources: dict[str, AidSource] = {
            s.sensor: s for s in (self.encoders, self.gyro, self.base_vision, self.object_vision)}
        sigmas = PriorSigmas(self.encoders.sigma, self.encoders.sigma_rate, self.core.bias_sigma)
        self.initializer = Initializer(cfg, tn, sigmas)
        self._fusion = MeasurementFusion(tn)
        self.reset()

    # -- lifecycle ------------------------------------------------------------
    def reset(self) -> None:
        """Back to uninitialized; the next consistent fix initializes again (valve commands
        applied so far are kept)."""
        self.core.reset()
        self.history.clear()
        self.supervision.reset()
        self.initializer.reset()
        self.object_vision.reset()
        self._t_now = -math.inf  # latest tick time asked for
        self.initialized = False

    def start(self, s: InitialState | None) -> None:
        """Initialize from the initial state of a consistent fix (None: no fix yet)."""
        if s is None:
            return
        self.core.start(s.t, s.x, s.P)
        self.initialized = True
        self.history.clear()
        self.supervision.initialized_at(s.t)
        if self._t_now > s.t:
            self.predict(self._t_now)

    @property
    def t(self) -> float:
        """Time of the estimate (−inf until initialized)."""
        return self.core.t

    @property
    def diverged(self) -> bool:
        return self.supervision.diverged

    @property
    def reason(self) -> str | None:
        """Why the filter diverged (None while it has not)."""
        return self.supervision.reason

    @property
    def grasped(self) -> bool:
        return self.core.grasp is not None

    @property
    def object_reacquired(self) -> int:
        """Times the free rod's estimate was restarted from vision."""
        return self.object_vision.reacquired

    # -- inputs ---------------------------------------------------------------
    def apply_valve_command(self, cmd: ValveCommand) -> None:
        """The valve on-times actually sent for the PWM period starting at cmd.t."""
        self.core.valves.command(cmd)

    def set_joint_torques(self, t: float, tau: np.ndarray) -> None:
        """Joint torques applied from t on (held), N m. `update_joints` replaces them with the
        drives' measured torques."""
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (4,) or not np.all(np.isfinite(tau)):
            raise ValueError(f"set_joint_torques: tau must be 4 finite numbers, got {tau!r}")
        if t > self.core.t and self.initialized:
            self.predict(t)
        self.core.tau = tau.copy()

    def set_object_contact(self, possible: bool) -> None:
        """Grippers around the free rod (True): it may be nudged, its process noise is larger."""
        self.core.object_contact = bool(possible)

    def set_grasped(self, t: float, grasped: bool) -> None:
        """The grippers hold the rod (True: composite from now on) or let it go (False).

        Ignored before initialization (the fix sees the rod where it is, held or not).
        """
        if not self.initialized:
            return
        if t > self.core.t:
            self.predict(t)
        if grasped and not self.grasped:
            self.history.A = self.core.hold() @ self.history.A
        elif not grasped and self.grasped:
            self.core.release()

    # -- prediction -----------------------------------------------------------
    def predict(self, t: float) -> None:
        """Propagate the estimate to time t (a tick time). Earlier times are ignored."""
        if not math.isfinite(t):
            raise ValueError(f"predict: t must be finite, got {t!r}")
        self._t_now = max(self._t_now, t)
        core, hist = self.core, self.history
        if not self.initialized or t <= core.t:
            return
        # A record every tuning.record_period: a late measurement is fused at the record
        # nearest its capture time, extrapolated over the few ms left by the velocities.
        push = hist.due(core.t)
        if push:
            hist.push(core.t, core.kf.x, core.kf.P, t)
        A = core.propagate(t)
        hist.A = A if push else A @ hist.A
        self.supervision.check_covariance(core.kf.x, core.kf.P)

    # -- measurements ---------------------------------------------------------
    def update_joints(self, m: JointMeasurement) -> bool:
        """Encoders (angles, rates) of the valid joints; their torques become the input."""
        return self.encoders.update(self, m)

    def update_gyro(self, m: GyroMeasurement) -> bool:
        return self.gyro.update(self, m)

    def update_vision(self, obs: PoseObservation | GripPointsObservation
                      | Sequence[PoseObservation | GripPointsObservation]) -> bool | list[bool]:
        """Vision observation(s), fused at their capture time obs.t. True where fused.

        Pass a frame's observations together (VisionResult.observations) to fuse them in one
        correction; a GripPointsObservation of a frame whose object pose is also given is the
        same fit and is skipped.
        """
        if isinstance(obs, PoseObservation | GripPointsObservation):
            return self._vision([obs])[0]
        if not isinstance(obs, list | tuple):
            raise TypeError(f"update_vision: expected a PoseObservation or "
                            f"GripPointsObservation (or a list of them), got {type(obs).__name__}")
        return self._vision(list(obs))

    def _vision(self, observations: list) -> list[bool]:
        """The measurements of a frame, fused per capture time, one correction each."""
        out = [False] * len(observations)
        groups: dict[float, list[tuple[int, Measurement]]] = {}
        for i, obs in enumerate(observations):
            item = self._vision_measurement(obs)
            if item is not None:
                groups.setdefault(float(obs.t), []).append((i, item))
        for t, members in groups.items():
            for (i, _), ok in zip(members, self.fuse(t, [m[1] for m in members]), strict=True):
                out[i] = ok
        self.object_vision.after_frame(self)
        return out

    def _vision_measurement(self, obs) -> Measurement | None:
        """The measurement of one observation (None: not fused, e.g. before initialization)."""
        if isinstance(obs, GripPointsObservation):
            return self.object_vision.points_measurement(self, obs)
        if not isinstance(obs, PoseObservation):
            raise TypeError(f"update_vision: expected a PoseObservation or "
                            f"GripPointsObservation, got {type(obs).__name__}")
        if obs.body == "object":
            return self.object_vision.pose_measurement(self, obs)
        if obs.body != "base":
            raise ValueError(f"update_vision: PoseObservation.body must be 'base' or 'object', "
                             f"got {obs.body!r}")
        return self.base_vision.measurement(self, obs)

    def fuse(self, t: float, items: list[Measurement]) -> list[bool]:
        """Fuse measurements captured at t as one correction (the aiding sources' entry)."""
        return self._fusion.fuse(self, t, items)

    # -- outputs --------------------------------------------------------------
    def state(self, t: float | None = None) -> RobotState:
        """The estimate as a RobotState (source "ekf"), extrapolated at constant velocity to t
        (t None: the estimate's own time). The filter itself is not advanced."""
        x = self.core.kf.x
        dt = 0.0 if t is None or not self.initialized else t - self.core.t
        q = x[Q] + x[QD] * dt
        q[TH0] = wrap(q[TH0])
        op = x[OBJ] + x[OBJD] * dt
        op[2] = wrap(op[2])
        return RobotState(t=self.core.t if t is None else t, q=q, qd=x[QD].copy(), object_pose=op,
                          object_vel=x[OBJD].copy(), grasped=self.grasped, source="ekf")

    def covariance(self) -> np.ndarray:
        return self.core.kf.P.copy()

    def std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.core.kf.P), 0.0, None))

    @property
    def x(self) -> np.ndarray:
        return self.core.kf.x.copy()

    def health(self) -> EkfHealth:
        return self.supervision.report(self.core.t, self.initialized, self.object_reacquired)


__all__ = ["EkfHealth", "EkfTuning", "MissionEKF", "SENSORS"]
