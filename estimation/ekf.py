"""The mission EKF: encoders, gyro and (late) vision fused into the robot and object state.

A plain object stepped with explicit times and inputs (DESIGN §5), no I/O and
no ground truth. Per control tick: `predict(t)` to the tick time, then
`update_joints` / `update_gyro` with that tick's measurements; vision
observations go to `update_vision` whenever they arrive, stamped with their
CAPTURE time, and are fused there (see "Late vision" below). The commands
actually applied go in through `apply_valve_command` and
`set_joint_torques` (or the measured torques of `update_joints`).

State (23, estimation/ekf_models.py): q and q̇ of DESIGN §3 (joints, θ0,
X0, Y0), the gyro bias, a constant base disturbance acceleration d (table
frame: the table tilt, which accelerates every body on the table alike), and
the object's pose (rod centre, long-axis angle) and velocity.

Process model (paper (14)-(19) through `DualArmModel`): q̈ = M⁻¹ (Q(u) − bias)
+ (0, …, d) (with the rod held, the closed chain locks the joints: q̈_j = 0 and
the composite's base block alone, see `_accel`), where a uniform in-plane
gravity d acts on (X0, Y0) only:
Σ m_b J_bᵀ d = M[:, X0:Y0] d, so M⁻¹ of it is d on X0, Y0 exactly. Q(u) holds
the joint torques (measured, minus the drives' configured Coulomb friction)
and the valve forces: each valve's force × its open time within the step
(ValveSchedule: on-times with the open/close delays), body-frame force at
the valve position, i.e. moment about O on θ0 and R(θ0) f on (X0, Y0). M and
bias are evaluated once per predict (about 30 µs); the step is
q⁺ = q + q̇ dt + ½ q̈ dt², q̇⁺ = q̇ + q̇̈ dt.

Jacobian: the kinematic part is exact; of ∂q̈/∂x only what matters is kept,
analytically: ∂q̈/∂d, and ∂q̈_XY/∂θ0 = J (q̈_XY − d) (the dynamics are
invariant under rotating the whole robot about O, and the bias does not
depend on Ẋ0, Ẏ0, so turning θ0 turns the translational acceleration). The
dropped terms ∂q̈/∂(joint angles, rates) scale with the torques and rates
(< 1 N m, < 1 rad/s) times estimation errors of ~1e-5 rad and ~1e-4 rad/s,
below 1e-4 m/s², which the process noise dominates.

Process noise: generalized-force noise (joint torques: friction, torque
resolution; base: air-film drag), plus thrust scatter proportional to each
open valve's force (±10 % per valve, correlated over a PWM period), mapped
through M⁻¹ to accelerations; random walks on the gyro bias (Gauss-Markov
from cfg.imu.bias_instability over its correlation time) and on d; white
acceleration on the free object (its drag).

filterpy: `filterpy.kalman.ExtendedKalmanFilter` holds x and P and does the
covariance propagation (its `predict` with F and Q set per step, the
nonlinear state prediction supplied through its documented `predict_x`
extension point). The updates are written out here because every one must
be gated on its own innovation first and also feeds the history's
transition (I − K H) and the late-measurement correction below; they use
the optimal-gain form P − K S Kᵀ = P − K (P Hᵀ)ᵀ, symmetrized (filterpy's
`update` recomputes S and a Joseph form: about 80 µs for the encoder
update against about 35 µs for the whole gated update here, gating and
history included, for gains that are optimal anyway).

Late vision (captured 20-50 ms before it arrives): fused at its capture time
by linearized re-propagation. A ring (`tuning.history`, 0.5 s) keeps, every
`tuning.record_period` (every other 250 Hz tick), the posterior state and
covariance and the error-transition A_k = Π(I − K H) F from that record to
the next (the predict Jacobians and the updates made since). A measurement
captured at t_c is fused against the record nearest t_c (its own small offset
extrapolated with the velocities):
δ = K y, ΔP = K S Kᵀ at t_c, then carried to every later record and to now
with Φ = Π A_k: x += Φ δ, P −= Φ ΔP Φᵀ (Larsen et al. 1998, "Incorporation
of time delayed measurements in a discrete-time Kalman filter"). That is the
first-order equivalent of restoring the state at t_c and re-running every
predict and update since with the stored inputs, at a fraction of the cost
(one 23×(2m+1) product per record instead of a dynamics evaluation and all
the updates again), which is what keeps a vision tick within the real-time budget
(benchmarks/bench_ekf.py). The observations of one frame are best passed
together (`update_vision(result.observations)`): each is gated on its own,
the accepted ones are fused as one stacked measurement, one pass over the
history for the frame.

Object: free, it moves at constant velocity under d. `set_grasped(t, True)`
stores its body-frame offset from the base and from then on it is the
composite's: its pose is the attached pose of the base (x_o = g(x_base), the
covariance projected accordingly every step), the dynamics use the base plus
the rod (composite_params), and an object observation corrects the base.
`set_grasped(t, False)` frees it again.

Supervision: χ² gating of every update (gate probability
`tuning.gate_probability`; rejected updates are counted and not fused), NIS
per sensor (mean and exponentially weighted), divergence (non-finite state,
covariance blow-up, a run of consecutive gating rejects of one sensor, or a
persistent NIS excess) latches `diverged` with a reason. Initialization
waits for a consistent fix: a base and an object observation of the same
frame, with sane covariances, a valid joint measurement close to it, and a
previous fix within `tuning.init_window` that agrees with it within the
speed limits (one bad frame cannot initialize the filter); the velocities
come from the two fixes.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.messages import (
    GripPointsObservation,
    GyroMeasurement,
    JointCommand,
    JointMeasurement,
    PoseObservation,
    RobotState,
    ValveCommand,
)
from testbed.model import DualArmModel, RobotParams
from testbed.model.frames import wrap

from . import ekf_models as em
from .ekf_models import (
    BASE_POSE,
    BIAS,
    DIST,
    JOINT_RATES,
    JOINTS,
    NX,
    OBJ,
    OBJ_POSE,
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

SENSORS = ("joints", "gyro", "vision_base", "vision_object")
_EYE = np.eye(NX)
_ZERO3 = np.zeros(3)


@dataclass(frozen=True)
class EkfTuning:
    """Noise levels and supervision thresholds (SI). Defaults suit the default testbed."""

    joint_torque_psd: float = 2.0e-8  # N² m² s: friction and torque-resolution error per joint
    base_force_psd: float = 4.0e-6  # N² s: air-film drag and other unmodelled base forces
    base_torque_psd: float = 1.0e-7  # N² m² s
    thrust_scatter: float = 0.10  # relative force error of a valve (mock ±10 %)
    thrust_correlation: float = 0.1  # s: a valve's force error lasts a PWM period at least
    model_uncertainty: float = 0.10  # relative error of the model's masses and inertias (±10 %)
    model_correlation: float = 0.5  # s
    disturbance_rw: float = 1.0e-9  # (m/s²)²/s random walk of d (drag varies with speed)
    # Free object: drag and tilt, and also the persistent error of its two markers (pixel
    # locking: 0.03 mm, 0.01° for seconds on a still rod). With less, 60 Hz views of a still
    # rod average that error down and the rod's NEES was 4-13 for seconds (issue 7 NEES).
    object_accel_psd: float = 1.0e-9  # (m/s²)² s
    object_alpha_psd: float = 3.0e-8  # (rad/s²)² s
    # While the jaws are around the rod the rod can be nudged by a gripper before the grasp
    # closes: the free-object noise for that time (0.5 mm, 0.1° in 2 s of coasting).
    object_contact_accel_psd: float = 1.0e-7  # (m/s²)² s
    object_contact_alpha_psd: float = 1.0e-6  # (rad/s²)² s
    gyro_bias_tau: float = 100.0  # s, correlation time of the bias instability
    joint_velocity_sigma: float = 2.0e-5  # rad/s, drive velocity (beyond quantization)
    # Compliance of the grasp (object observations while attached): the rod settles in the
    # jaws after the offset is frozen, and the grippers over the rod's ends pull its markers'
    # edges (0.2-0.7 mm on the mock); the base's own markers keep the composite's pose.
    grasp_sigma: float = 1.0e-3  # m
    grasp_angle_sigma: float = math.radians(0.2)  # rad
    # An arm beside a rod marker before the grasp (set_object_contact) pulls its corner
    # refinement: 0.25-0.45 mm on the mock with both rod markers, up to 1 mm with one. Its
    # views are kept with this floor at the markers seen (n markers: / √n) rather than
    # dropped: the final approach creeps for up to 10 s, and a rod coasting that long on its
    # air bearing drifted 2-2.5 mm from its velocity error alone (Monte Carlo random:154,
    # 3.97 mm at grasp). The floor takes the shape of the view's own covariance (see
    # `_edge_floor`): a view from one 60 mm marker has its heading from that marker's corners
    # alone, and a 1 mm pull of one edge turns it by 0.5°, 2 mm at the far gripping point
    # (random:44, aborted non-monotone at 1.5 mm from contact).
    arm_edge_sigma: float = 7.0e-4  # m
    # Vision error floor, added to every pose observation's covariance (per axis, for a pose
    # from ONE marker; n markers: / √n). The pipeline's covariance is its per-frame noise,
    # but a marker's corners also carry errors that persist from frame to frame: the
    # sub-pixel bias of a marker sliding across the pixel grid (pixel locking, ~0.05-0.1 mm
    # at 30 mm/s on the default camera) and, near the grasp, an arm's edge beside a marker
    # pulling its corner refinement (0.3 mm with 2 rod markers, up to 1 mm with 1). Fused
    # at 60 Hz as white noise they made the filter overconfident: its gate rejected good
    # frames once the base moved and most rod frames in the approach (issue 7 closed loop).
    # The attitude floor: with the base at some poses (case1) the four base markers' pose
    # is off by 0.013° RMS for seconds (5σ of the pipeline's own covariance); the gyro
    # carries the attitude between frames, so a loose floor costs little.
    vision_marker_floor: float = 2.5e-4  # m
    vision_angle_floor: float = math.radians(0.03)  # rad
    friction_rate: float = 0.01  # rad/s, smoothing of the Coulomb friction sign
    stiction_time: float = 0.02  # s: near zero speed the friction is unknown for about this long
    max_step: float = 0.005  # s, longest single propagation step
    history: float = 0.5  # s of state history for late measurements
    # s between history records: a late measurement is fused at the nearest one, its offset
    # (≤ half this) extrapolated with the velocities (accelerations of ~0.03 m/s² make that
    # < 1e-6 m); fewer records, fewer products per late correction.
    record_period: float = 0.0079
    max_gap: float = 1.0  # s: a measurement stamped further ahead of the estimate is dropped
    # s: a measurement this close to now is fused now (extrapolated by the velocities),
    # older ones at their time in the history. The gyro rate changes < 1e-4 rad/s in 5 ms.
    direct_tolerance: tuple[tuple[str, float], ...] = (
        ("joints", 5e-4), ("gyro", 5e-3), ("vision_base", 5e-4), ("vision_object", 5e-4))
    gate_probability: float = 0.9995  # χ² gate
    max_consecutive_rejects: tuple[tuple[str, int], ...] = (
        ("joints", 25), ("gyro", 40), ("vision_base", 12), ("vision_object", 12))
    nis_alpha: float = 0.02  # EWMA weight of the recent NIS
    nis_limit: float = 3.0  # recent NIS / dof above this (after nis_min_samples) diverges
    nis_min_samples: int = 100
    max_position_std: float = 0.02  # m, base position std beyond this is a blow-up
    max_attitude_std: float = math.radians(3.0)
    init_max_position_std: float = 0.002  # m, a fix this uncertain does not initialize
    init_max_angle_std: float = math.radians(0.5)
    init_window: float = 0.25  # s, two fixes this close in time make a consistent pair
    init_joint_age: float = 0.1  # s
    init_joint_accel: float = 5.0  # rad/s², bound used to age a joint sample to the fix time
    init_dist_sigma: float = 3.0e-4  # m/s², prior on d


@dataclass(frozen=True)
class EkfHealth:
    """What the supervisor and telemetry need to trust (or not) the estimate."""

    t: float
    initialized: bool
    diverged: bool
    reason: str | None
    accepted: dict[str, int]
    rejected: dict[str, int]
    dropped: dict[str, int]  # not fused for other reasons: before init, too old, duplicate
    nis_mean: dict[str, float]  # mean NIS of the accepted updates (dof: nis_dof)
    nis_recent: dict[str, float]  # EWMA of the NIS
    nis_dof: dict[str, float]  # mean measurement dimension per sensor
    last_update: dict[str, float | None]  # capture time of the last accepted update
    object_reacquired: int = 0  # times the free rod's estimate was restarted from vision


class _Core(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear state prediction supplied by the caller."""

    def predict_x(self, u=0):
        # filterpy's documented extension point: the caller computed f(x, u).
        self.x = u


@dataclass(frozen=True)
class _Item:
    """One measurement to fuse: z ≈ h(x, dt) with h, H = model(x, dt), noise R."""

    sensor: str
    z: np.ndarray
    R: np.ndarray
    model: object
    angles: tuple[int, ...]


@dataclass
class _SensorStats:
    accepted: int = 0
    rejected: int = 0
    dropped: int = 0
    consecutive: int = 0
    nis_sum: float = 0.0
    dof_sum: float = 0.0
    nis_recent: float | None = None
    last: float | None = None


@dataclass
class _Fix:
    t: float
    base: PoseObservation | None = None
    obj: tuple[np.ndarray, np.ndarray] | None = None  # pose, cov


@dataclass
class _Grasp:
    offset: np.ndarray  # (x, y, φ) of the object in C_B
    model: DualArmModel = field(repr=False)


class MissionEKF:
    """Base, arms, gyro bias, table tilt and the object, from encoders, gyro and vision."""

    def __init__(self, cfg: TestbedConfig, params: RobotParams | None = None,
                 tuning: EkfTuning | None = None):
        self.cfg = cfg
        self.params = params or RobotParams.from_config(cfg)
        self.tuning = tn = tuning or EkfTuning()
        self.model_free = DualArmModel(self.params)
        self.valves = em.ValveSchedule(cfg, keep=max(1.0, 2 * tn.history))
        self._p0 = float(cfg.thrusters.supply_pressure)
        self._pressure_scale = 1.0
        drives = [cfg.drive_for(j) for j in JOINT_NAMES]
        quantum = np.array([2.0 * math.pi / (d.gear_ratio * d.encoder_counts) for d in drives])
        self._sigma_joint = quantum / math.sqrt(12.0)  # uniform quantization error
        self._sigma_joint_rate = np.hypot(quantum / math.sqrt(12.0), tn.joint_velocity_sigma)
        self._friction = np.array([d.friction for d in drives])
        imu = cfg.imu
        # A rate noise density N (rad/s/√Hz) sampled at fs: σ = N √fs per sample.
        self._sigma_gyro = math.radians(imu.noise_density_deg) * math.sqrt(imu.rate)
        self._bias_sigma = math.radians(imu.bias_instability_deg_h) / 3600.0
        self._bias_q = 2.0 * self._bias_sigma ** 2 / tn.gyro_bias_tau  # (rad/s)²/s
        o = cfg.object
        self._grip_body = np.asarray(o.gripping_points, float)
        self._obj_mass, self._obj_inertia = float(o.mass), float(o.inertia)
        self._gate = {k: float(chi2.ppf(tn.gate_probability, k)) for k in range(1, 9)}
        self._max_rejects = dict(tn.max_consecutive_rejects)
        self._direct_tol = dict(tn.direct_tolerance)
        self._tmpl: dict = {}
        self._object_contact = False
        self._Sq = np.array([tn.joint_torque_psd] * 4
                            + [tn.base_torque_psd, tn.base_force_psd, tn.base_force_psd])
        self._Hj: dict = {}
        self._all_joints = np.arange(4)
        self._base_model = _pose_model(BASE_POSE)
        self._floors = _pose_floors(tn.vision_marker_floor, tn.vision_angle_floor)
        self._object_model = _pose_model(OBJ_POSE)
        self._cap = 1024  # records; the history is pruned by time long before (125 at 250 Hz)
        lim = cfg.limits
        self._v_max = float(lim.base_speed)
        self._w_max = math.radians(lim.base_rate_deg)
        self.reset()

    # -- lifecycle ------------------------------------------------------------
    def reset(self) -> None:
        """Back to uninitialized; the next consistent fix initializes again (valve commands
        applied so far are kept)."""
        self.core = _Core(NX, 1)
        self.core.x = np.zeros(NX)
        self.core.P = np.eye(NX)
        self.t = -math.inf  # time of the estimate (−inf until initialized)
        self._t_now = -math.inf  # latest tick time asked for
        self.initialized = False
        self.diverged = False
        self.reason: str | None = None
        # History ring (see "Late vision"): per record its time, posterior x and P, and A, the
        # error transition to the next record (the live _A_cur for the newest). Preallocated
        # and circular, so a late correction updates all later records in two batched ops.
        cap = self._cap
        self._rt = np.zeros(cap)
        self._rx = np.zeros((cap, NX))
        self._rP = np.zeros((cap, NX, NX))
        self._rA = np.zeros((cap, NX, NX))
        self._rhead = 0
        self._rlen = 0
        self._A_cur = _EYE.copy()
        self._stats = {s: _SensorStats() for s in SENSORS}
        self._tau = np.zeros(4)
        self._joint_buf: deque[JointMeasurement] = deque(maxlen=128)
        self._fixes: dict[float, _Fix] = {}
        self._prev_fix: _Fix | None = None
        self._grasp: _Grasp | None = None
        self._last_obj_t: float | None = None
        self.object_reacquired = 0
        self._lost_object: _Item | None = None
        self._object_rejects: list[_Item] = []

    @property
    def grasped(self) -> bool:
        return self._grasp is not None

    # -- inputs ---------------------------------------------------------------
    def apply_valve_command(self, cmd: ValveCommand) -> None:
        """The valve on-times actually sent for the PWM period starting at cmd.t."""
        self.valves.command(cmd)

    def set_joint_torques(self, t: float, tau: np.ndarray) -> None:
        """Joint torques applied from t on (held), N m. `update_joints` replaces them with the
        drives' measured torques."""
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (4,) or not np.all(np.isfinite(tau)):
            raise ValueError(f"set_joint_torques: tau must be 4 finite numbers, got {tau!r}")
        if t > self.t and self.initialized:
            self.predict(t)
        self._tau = tau.copy()

    def apply_joint_command(self, cmd: JointCommand) -> None:
        self.set_joint_torques(cmd.t, cmd.torque)

    def set_supply_pressure(self, pressure: float) -> None:
        """Valve board's supply pressure (Pa): the thrust scales with it."""
        if not (pressure >= 0 and math.isfinite(pressure)):
            raise ValueError(f"set_supply_pressure: pressure must be finite and >= 0 Pa, "
                             f"got {pressure!r}")
        self._pressure_scale = pressure / self._p0

    # -- prediction -----------------------------------------------------------
    def predict(self, t: float) -> None:
        """Propagate the estimate to time t (a tick time). Earlier times are ignored."""
        if not math.isfinite(t):
            raise ValueError(f"predict: t must be finite, got {t!r}")
        self._t_now = max(self._t_now, t)
        if not self.initialized or t <= self.t:
            return
        # A record every tuning.record_period: a late measurement is fused at the record
        # nearest its capture time, extrapolated over the few ms left by the velocities.
        n_rec = self._rlen
        push = not n_rec or \
            self.t - self._rt[(self._rhead + n_rec - 1) % self._cap] >= self.tuning.record_period
        if push:
            self._push_record(t)
        total = t - self.t
        n = max(1, math.ceil(total / self.tuning.max_step - 1e-9))
        A = None
        for k in range(n):
            ta = self.t + total * k / n
            tb = self.t + total * (k + 1) / n if k < n - 1 else t
            F = self._step(ta, tb)
            A = F if A is None else F @ A
        self._A_cur = A if push else A @ self._A_cur
        self.t = t
        self._check_health()

    def _accel(self, x: np.ndarray, ta: float, tb: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q̈, M⁻¹ and the thrust's generalized-force rms (7,) over [ta, tb)."""
        q, qd = x[Q], x[QD]
        model = self._grasp.model if self._grasp else self.model_free
        M = model.mass_matrix(q)
        b = model.bias(q, qd)
        dt = tb - ta
        gen = np.zeros(7)
        self._tanh_q = np.tanh(qd[:4] / self.tuning.friction_rate)
        gen[:4] = self._tau - self._friction * self._tanh_q
        open_t = self.valves.open_time(ta, tb)
        if open_t.any():
            frac = open_t * (self._pressure_scale / dt)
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
        Minv = np.linalg.inv(M)
        self._inertial = gen - b  # M q̈ without d: what an inertia error scales
        if self._grasp is None:
            a = Minv @ self._inertial
        else:
            # Held at both grippers, the rod closes a chain through the base (the composite
            # carries it at a fixed offset, so each end-effector is fixed to the base): the
            # joints cannot move, and their torques are internal to the chain. The drives'
            # squeeze against a grasp misfit (0.06-0.12 N m for a minute, Monte Carlo
            # random:28) taken as free-joint torques predicted the joints at 2°/s between
            # encoder samples, and the carry never settled. So q̈_j = 0 and the composite
            # moves as one rigid body: M_bb q̈_b = Q_b − b_b.
            a = np.zeros(7)
            a[TH0:] = np.linalg.solve(M[TH0:, TH0:], self._inertial[TH0:])
        a[X0] += x[15]
        a[Y0] += x[16]
        return a, Minv, wvar

    def _templates(self, dt: float) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
        """F and the constant part of Q for a step of dt (cached: the tick is fixed)."""
        key = (round(dt, 9), self._grasp is not None, self._object_contact)
        hit = self._tmpl.get(key)
        if hit is not None:
            return hit
        tn = self.tuning
        h2, h3 = 0.5 * dt * dt, dt ** 3 / 3.0
        F = _EYE.copy()
        F[Q, QD] = np.eye(7) * dt
        F[X0:Y0 + 1, DIST] = np.eye(2) * h2
        F[X0D:Y0D + 1, DIST] = np.eye(2) * dt
        F[OBJ, OBJD] = np.eye(3) * dt
        F[17:19, DIST] = np.eye(2) * h2
        F[20:22, DIST] = np.eye(2) * dt
        Qd = np.zeros((NX, NX))
        Qd[BIAS, BIAS] = self._bias_q * dt
        Qd[15, 15] = Qd[16, 16] = tn.disturbance_rw * dt
        if self._grasp is None:
            acc, alpha = ((tn.object_contact_accel_psd, tn.object_contact_alpha_psd) if self._object_contact
                          else (tn.object_accel_psd, tn.object_alpha_psd))
            for i, psd in ((17, acc), (18, acc), (19, alpha)):
                Qd[i, i] = psd * h3
                Qd[i, i + 3] = Qd[i + 3, i] = psd * h2
                Qd[i + 3, i + 3] = psd * dt
        if len(self._tmpl) > 8:
            self._tmpl.clear()
        hit = self._tmpl[key] = (F, Qd, (h3, h2, dt))
        return hit

    def _step(self, ta: float, tb: float) -> np.ndarray:
        """One propagation step; returns its error-transition F (23×23)."""
        tn = self.tuning
        dt = tb - ta
        x = self.core.x
        a, Minv, wvar = self._accel(x, ta, tb)
        Ft, Qt, (c3, c2, c1) = self._templates(dt)
        xn = x.copy()
        xn[Q] += x[QD] * dt + a * c2
        xn[QD] += a * dt
        d = x[DIST]
        if self._grasp is None:
            xn[OBJ] += x[OBJD] * dt
            xn[17:19] += d * c2
            xn[20:22] += d * dt
        F = Ft.copy()
        # ∂q̈_XY/∂θ0 = J (q̈_XY − d) (rotation invariance about O); ∂q̈_XY/∂d = I (template).
        gx, gy = -(a[Y0] - d[1]), a[X0] - d[0]
        F[X0, TH0], F[Y0, TH0] = c2 * gx, c2 * gy
        F[X0D, TH0], F[Y0D, TH0] = dt * gx, dt * gy
        # Process noise: generalized-force noise through M⁻¹ (white over the step), the
        # thrust scatter with its correlation time.
        Sq = self._Sq.copy()
        # Near zero speed the dry friction is anywhere in ±friction (stiction): its full range.
        sech2 = 1.0 - self._tanh_q ** 2
        Sq[:4] += self._friction ** 2 * tn.stiction_time * sech2
        Sq[TH0] += wvar[2] * tn.thrust_correlation
        Sq[X0] += max(wvar[0], wvar[1]) * tn.thrust_correlation
        Sq[Y0] = Sq[X0]
        # The model's masses and inertias are known to `model_uncertainty` (relative): the
        # generalized forces they turn into accelerations carry that error, correlated over
        # a maneuver's accelerations (model_correlation).
        if tn.model_uncertainty > 0:
            Sq += (tn.model_uncertainty * self._inertial) ** 2 * tn.model_correlation
        Qc = (Minv * Sq) @ Minv
        Qd = Qt.copy()
        Qd[Q, Q] = Qc * c3
        Qd[Q, QD] = Qd[QD, Q] = Qc * c2
        Qd[QD, QD] = Qc * c1
        core = self.core
        core.F, core.Q = F, Qd
        core.predict(u=xn)
        if self._grasp is not None:
            F = self._attach() @ F
        return F

    # -- grasp ----------------------------------------------------------------
    def _attach(self) -> np.ndarray:
        """Put the object on the base (x_o = g(x_base)) and project P; returns the projection."""
        x, P = self.core.x, self.core.P
        pose, G = em.attached_pose(x[BASE_POSE], self._grasp.offset)
        T = _EYE.copy()
        T[OBJ] = 0.0
        T[np.ix_(OBJ_POSE, BASE_POSE)] = G
        # Velocity: v_o = v_O + θ̇0 J (p_o − O), ω_o = θ̇0 (linearized in θ̇0 and the rates).
        r = pose[:2] - x[[X0, Y0]]
        w = x[TH0D]
        T[OBJD] = 0.0
        T[20, X0D] = T[21, Y0D] = T[22, TH0D] = 1.0
        T[20, TH0D], T[21, TH0D] = -r[1], r[0]
        T[20, TH0], T[21, TH0] = -w * r[0], -w * r[1]
        x[OBJ] = pose
        x[OBJD] = (x[X0D] - w * r[1], x[Y0D] + w * r[0], w)
        self.core.P = T @ P @ T.T
        return T

    def set_object_contact(self, possible: bool) -> None:
        """Grippers around the free rod (True): it may be nudged, its process noise is larger."""
        self._object_contact = bool(possible)

    def set_grasped(self, t: float, grasped: bool) -> None:
        """The grippers hold the rod (True: composite from now on) or let it go (False).

        Ignored before initialization (the fix sees the rod where it is, held or not).
        """
        if not self.initialized:
            return
        if t > self.t:
            self.predict(t)
        x = self.core.x
        if grasped and self._grasp is None:
            th = x[TH0]
            c, s = math.cos(th), math.sin(th)
            d = x[17:19] - x[[X0, Y0]]
            offset = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], x[OBJ_TH] - th])
            params = em.composite_params(self.params, self._obj_mass, self._obj_inertia, offset)
            self._grasp = _Grasp(offset, DualArmModel(params))
            self._A_cur = self._attach() @ self._A_cur
        elif not grasped and self._grasp is not None:
            self._grasp = None
            # While attached the rod was only known to the grasp's compliance; letting go
            # also nudges it: some velocity uncertainty (1 mm/s, 0.1°/s).
            P, tn = self.core.P, self.tuning
            P[17, 17] += tn.grasp_sigma ** 2
            P[18, 18] += tn.grasp_sigma ** 2
            P[19, 19] += tn.grasp_angle_sigma ** 2
            P[20, 20] += 1e-6
            P[21, 21] += 1e-6
            P[22, 22] += math.radians(0.1) ** 2

    # -- measurements ---------------------------------------------------------
    def update_joints(self, m: JointMeasurement) -> bool:
        """Encoders (angles, rates) of the valid joints; their torques become the input."""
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
            self._tau = tau.copy()
        if not self.initialized:
            if all_ok:
                self._joint_buf.append(m)  # initialization picks the one nearest the fix
            self._stats["joints"].dropped += 1
            return False
        idx = self._all_joints if all_ok else np.flatnonzero(ok)
        if idx.size == 0:
            self._stats["joints"].dropped += 1
            return False
        z = np.concatenate((pos[idx], vel[idx]))
        key = idx.tobytes()
        cached = self._Hj.get(key)
        if cached is None:
            k = idx.size
            H0 = np.zeros((2 * k, NX))
            H0[np.arange(k), idx] = 1.0
            H0[k + np.arange(k), 7 + idx] = 1.0
            Hdt = np.zeros((2 * k, NX))
            Hdt[np.arange(k), 7 + idx] = 1.0
            R = np.diag(np.concatenate((self._sigma_joint[idx], self._sigma_joint_rate[idx])) ** 2)
            rows = np.concatenate((idx, 7 + idx))
            cached = self._Hj[key] = (H0, Hdt, R, rows)
        H0, Hdt, R, rows = cached

        def model(x, dt):
            h = x[rows]
            if dt == 0.0:
                return h, H0
            h[:idx.size] += x[7 + idx] * dt
            return h, H0 + Hdt * dt

        return self._fuse("joints", m.t, z, R, model, ())

    def update_gyro(self, m: GyroMeasurement) -> bool:
        if not self.initialized:
            self._stats["gyro"].dropped += 1
            return False
        if not m.usable:
            self._stats["gyro"].dropped += 1
            return False
        H = np.zeros((1, NX))
        H[0, TH0D] = H[0, BIAS] = 1.0

        def model(x, dt):
            return np.array([x[TH0D] + x[BIAS]]), H

        return self._fuse("gyro", m.t, np.array([m.rate]), np.array([[self._sigma_gyro ** 2]]),
                          model, ())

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
        out = [False] * len(observations)
        groups: dict[float, list[tuple[int, _Item]]] = {}
        for i, obs in enumerate(observations):
            item = self._vision_item(obs)
            if item is None:
                continue
            if not self.initialized:
                continue
            groups.setdefault(float(obs.t), []).append((i, item))
        for t, members in groups.items():
            for (i, _), ok in zip(members, self._fuse_many(t, [m[1] for m in members]),
                                  strict=True):
                out[i] = ok
        if self._lost_object is not None:
            self._reacquire_object(self._lost_object)
            self._lost_object = None
        return out

    def _vision_item(self, obs) -> _Item | None:
        """The measurement of one observation (None: not fused, e.g. before initialization)."""
        if isinstance(obs, GripPointsObservation):
            if self._last_obj_t is not None and abs(obs.t - self._last_obj_t) < 1e-9:
                # Same frame as an object pose already used: the same fit, no new information
                # (VisionPipeline sends both); not counted as dropped.
                return None
            pts, cov = np.asarray(obs.points, float), np.asarray(obs.cov, float)
            if pts.shape != (2, 2) or cov.shape != (4, 4) or not _finite(pts, cov):
                self._stats["vision_object"].dropped += 1
                return None
            pose, cov = em.pose_from_points(pts, self._grip_body, cov)
            return self._object_item(obs.t, pose, cov, 1)
        if not isinstance(obs, PoseObservation):
            raise TypeError(f"update_vision: expected a PoseObservation or "
                            f"GripPointsObservation, got {type(obs).__name__}")
        pose = np.asarray(obs.pose, float)
        cov = np.asarray(obs.cov, float)
        if obs.body == "object":
            return self._object_item(obs.t, pose, cov, obs.n_markers)
        cov = cov + self._floor(obs.n_markers)
        if obs.body != "base":
            raise ValueError(f"update_vision: PoseObservation.body must be 'base' or 'object', "
                             f"got {obs.body!r}")
        if pose.shape != (3,) or cov.shape != (3, 3) or not _finite(pose, cov):
            self._stats["vision_base"].dropped += 1
            return None
        if not self.initialized:
            self._fix(obs.t).base = obs
            self._try_init(obs.t)
            return None
        return _Item("vision_base", pose, cov, self._base_model, (2,))

    def _floor(self, n_markers: int) -> np.ndarray:
        """The vision floor for a pose from n markers."""
        return self._floors[min(max(int(n_markers), 1), 8)]

    def _object_item(self, t: float, pose: np.ndarray, cov: np.ndarray, n_markers: int) -> _Item | None:
        if pose.shape != (3,) or cov.shape != (3, 3) or not _finite(pose, cov):
            self._stats["vision_object"].dropped += 1
            return None
        floor = self._floor(n_markers)
        if self._object_contact and self._grasp is None:
            floor = floor + _edge_floor(cov, self.tuning.arm_edge_sigma ** 2 / max(int(n_markers), 1))
        cov = cov + floor
        self._last_obj_t = t
        if not self.initialized:
            self._fix(t).obj = (pose, cov)
            self._try_init(t)
            return None
        if self._grasp is not None:
            cov = cov + np.diag([self.tuning.grasp_sigma ** 2] * 2 + [self.tuning.grasp_angle_sigma ** 2])
        return _Item("vision_object", pose, cov, self._object_model, (2,))

    # -- the update itself ----------------------------------------------------
    def _fuse(self, sensor: str, t: float, z: np.ndarray, R: np.ndarray, model,
              angles: tuple[int, ...]) -> bool:
        return self._fuse_many(t, [_Item(sensor, z, R, model, angles)])[0]

    def _fuse_many(self, t: float, items: list[_Item]) -> list[bool]:
        """Gate each item (its own NIS against the prior at t), then fuse the accepted ones
        together: one correction, so one pass over the history for a whole vision frame."""
        tn = self.tuning
        n = len(items)
        if not math.isfinite(t):
            for it in items:
                self._stats[it.sensor].dropped += 1
            return [False] * n
        tol = min(self._direct_tol[it.sensor] for it in items)
        if t > self.t + tol:
            if t - self.t > tn.max_gap:  # a time stamp this far ahead is not believed
                for it in items:
                    self._stats[it.sensor].dropped += 1
                return [False] * n
            self.predict(t)
        rec = None
        x, P, dt = self.core.x, self.core.P, t - self.t
        if t < self.t - tol and self._rlen:
            if t < self._rt[self._rhead] - tn.max_step:
                for it in items:
                    self._stats[it.sensor].dropped += 1  # older than the history
                return [False] * n
            rec = self._nearest_record(t)
            if rec is not None:
                sl = (self._rhead + rec) % self._cap
                x, P, dt = self._rx[sl], self._rP[sl], t - self._rt[sl]
        # One stacked H P Hᵀ for all items; each is gated on its own diagonal block
        # (its marginal innovation covariance), the accepted ones are fused together.
        hs, Hs, sizes = [], [], []
        for it in items:
            h, H = it.model(x, dt)
            hs.append(it.z - h)
            Hs.append(H)
            sizes.append(len(h))
        if n == 1:
            y, H, R = hs[0], Hs[0], items[0].R
        else:
            y, H = np.concatenate(hs), np.vstack(Hs)
            R = np.zeros((len(y), len(y)))
        k = 0
        for it, m in zip(items, sizes, strict=True):
            for a in it.angles:
                y[k + a] = wrap(y[k + a])
            if n > 1:
                R[k:k + m, k:k + m] = it.R
            k += m
        PHt = P @ H.T
        S = H @ PHt + R
        ok = [False] * n
        keep = []
        batch = None
        if n > 1 and min(sizes) == max(sizes) > 1:
            # All blocks alike (a vision frame): every marginal NIS in one batched solve.
            m = sizes[0]
            blocks = np.stack([S[i * m:(i + 1) * m, i * m:(i + 1) * m] for i in range(n)])
            try:
                batch = np.einsum("ni,ni->n", y.reshape(n, m),
                                  np.linalg.solve(blocks, y.reshape(n, m, 1))[:, :, 0])
            except np.linalg.LinAlgError:
                batch = None
        k = 0
        for i, (it, m) in enumerate(zip(items, sizes, strict=True)):
            st = self._stats[it.sensor]
            Sb, yb = S[k:k + m, k:k + m], y[k:k + m]
            k += m
            Si = None
            if batch is not None:
                nis = float(batch[i])
            elif m == 1:
                nis = float(yb[0] * yb[0] / Sb[0, 0]) if Sb[0, 0] > 0 else math.nan
            elif n == 1:  # one item: its inverse is the update's too
                try:
                    Si = np.linalg.inv(S)
                    nis = float(yb @ Si @ yb)
                except np.linalg.LinAlgError:
                    nis = math.nan
            else:
                try:
                    nis = float(yb @ np.linalg.solve(Sb, yb))
                except np.linalg.LinAlgError:
                    nis = math.nan
            if not math.isfinite(nis) or nis > self._gate[m]:
                st.rejected += 1
                st.consecutive += 1
                if it.sensor == "vision_object" and self._grasp is None:
                    self._rejected_object(it)
                elif st.consecutive >= self._max_rejects.get(it.sensor, 10 ** 9):
                    self._diverge(f"{it.sensor}: {st.consecutive} consecutive updates rejected "
                                  f"by the χ² gate")
                continue
            ok[i] = True
            keep.extend(range(k - m, k))
            st.accepted += 1
            st.consecutive = 0
            if it.sensor == "vision_object":
                self._object_rejects.clear()
            st.nis_sum += nis
            st.dof_sum += m
            st.nis_recent = nis if st.nis_recent is None else \
                st.nis_recent + tn.nis_alpha * (nis - st.nis_recent)
            st.last = t if st.last is None else max(st.last, t)
            if st.accepted >= tn.nis_min_samples and st.nis_recent > tn.nis_limit * m:
                if it.sensor == "vision_object" and self._grasp is None:
                    self._lost_object = it
                else:
                    self._diverge(f"{it.sensor}: recent NIS {st.nis_recent:.1f} exceeds "
                                  f"{tn.nis_limit:g} × its {m} dof")
        if not keep:
            return ok
        if len(keep) < len(y):
            y, H, PHt, S = y[keep], H[keep], PHt[:, keep], S[np.ix_(keep, keep)]
        if len(y) == 1:
            Si = 1.0 / S
        elif n == 1 and Si is not None:
            pass
        else:
            try:
                Si = np.linalg.inv(S)
            except np.linalg.LinAlgError:
                return [False] * n
        K = PHt @ Si
        dx = K @ y
        if rec is None:
            core = self.core
            core.x = core.x + dx
            P = core.P - K @ PHt.T  # K S Kᵀ = K (P Hᵀ)ᵀ: the optimal-gain reduction
            core.P = 0.5 * (P + P.T)
            self._A_cur = self._A_cur - K @ (H @ self._A_cur)  # (I − K H) A
            if self._grasp is not None:
                self._A_cur = self._attach() @ self._A_cur
        else:
            self._correct_from(rec, dx, K, PHt)
        # (Health is checked once per predict: an update only shrinks the covariance.)
        return ok

    def _push_record(self, t_next: float) -> None:
        """Store the current posterior as the newest record (before predicting to t_next)."""
        cap, head, n = self._cap, self._rhead, self._rlen
        if n:
            self._rA[(head + n - 1) % cap] = self._A_cur
        if n == cap:
            head, n = (head + 1) % cap, n - 1
        sl = (head + n) % cap
        self._rt[sl] = self.t
        self._rx[sl] = self.core.x
        self._rP[sl] = self.core.P
        n += 1
        limit = t_next - self.tuning.history
        while n > 1 and self._rt[head] < limit:
            head, n = (head + 1) % cap, n - 1
        self._rhead, self._rlen = head, n

    def _nearest_record(self, t: float) -> int | None:
        """Index (0 = oldest) of the history record nearest t, or None when now is nearer."""
        rt, cap, head = self._rt, self._cap, self._rhead
        nxt, nxt_j = self.t, None
        for j in range(self._rlen - 1, -1, -1):  # late data is recent: search from the end
            tj = rt[(head + j) % cap]
            if tj <= t:
                return nxt_j if nxt - t < t - tj else j
            nxt, nxt_j = tj, j
        return 0

    def _correct_from(self, j: int, dx: np.ndarray, K: np.ndarray, PHt: np.ndarray) -> None:
        """Apply a correction made at record j (δ = dx, ΔP = K (P Hᵀ)ᵀ) to it, every later
        record and now, carried by the stored transitions: δ ← A δ, ΔP ← A ΔP Aᵀ, the latter
        kept as its rank-m factors (A K, A P Hᵀ): one 23×(2m+1) product per record, then
        the records' x and P in one batched update each."""
        m = K.shape[1]
        W = np.hstack((dx[:, None], K, PHt))
        slots = (self._rhead + np.arange(j, self._rlen)) % self._cap
        Ws = np.empty((len(slots), NX, W.shape[1]))
        last = len(slots) - 1
        rA = self._rA
        for i, sl in enumerate(slots):
            Ws[i] = W
            W = (rA[sl] if i < last else self._A_cur) @ W
        self._rx[slots] += Ws[:, :, 0]
        self._rP[slots] -= Ws[:, :, 1:1 + m] @ Ws[:, :, 1 + m:].transpose(0, 2, 1)
        core = self.core
        core.x = core.x + W[:, 0]
        P = core.P - W[:, 1:1 + m] @ W[:, 1 + m:].T
        core.P = 0.5 * (P + P.T)
        if self._grasp is not None:
            self._attach()

    # -- initialization -------------------------------------------------------
    def _fix(self, t: float) -> _Fix:
        for k, f in self._fixes.items():
            if abs(k - t) < 1e-6:
                return f
        f = self._fixes[t] = _Fix(t)
        return f

    def _fix_ok(self, f: _Fix) -> bool:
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

    def _try_init(self, t: float) -> None:
        f = self._fix(t)
        # Forget fixes that can no longer pair up.
        for k in [k for k in self._fixes if k < t - self.tuning.init_window]:
            del self._fixes[k]
        if f.base is None or f.obj is None:
            return
        del self._fixes[min(self._fixes, key=lambda k: abs(k - t))]
        if not self._fix_ok(f):
            return
        prev, self._prev_fix = self._prev_fix, f
        j = min(self._joint_buf, key=lambda m: abs(m.t - f.t), default=None)
        if prev is None or j is None or abs(j.t - f.t) > self.tuning.init_joint_age:
            return
        dt = f.t - prev.t
        if not 1e-4 < dt <= self.tuning.init_window:
            return
        pb, cb = np.asarray(f.base.pose, float), np.asarray(f.base.cov, float)
        pb0, cb0 = np.asarray(prev.base.pose, float), np.asarray(prev.base.cov, float)
        po, co = f.obj
        po0, co0 = prev.obj
        db = pb - pb0
        db[2] = wrap(db[2])
        do = po - po0
        do[2] = wrap(do[2])
        # Consistent: both bodies moved no more than the speed limits allow (plus 6 σ).
        for dpose, c1, c2 in ((db, cb, cb0), (do, co, co0)):
            sig = np.sqrt(np.diag(c1) + np.diag(c2))
            if (math.hypot(dpose[0], dpose[1]) > self._v_max * dt + 6 * max(sig[0], sig[1])
                    or abs(dpose[2]) > self._w_max * dt + 6 * sig[2]):
                return
        self._initialize(f, db / dt, (cb + cb0) / dt ** 2, do / dt, (co + co0) / dt ** 2, j)

    def _initialize(self, f: _Fix, vb, cvb, vo, cvo, j: JointMeasurement) -> None:
        tn = self.tuning
        x = np.zeros(NX)
        P = np.zeros((NX, NX))
        dtj = f.t - j.t
        x[JOINTS] = np.asarray(j.position, float) + np.asarray(j.velocity, float) * dtj
        x[JOINT_RATES] = j.velocity
        # The joints accelerate up to ~tn.init_joint_accel between the sample and the fix.
        acc = tn.init_joint_accel
        P[JOINTS, JOINTS] = np.diag(self._sigma_joint ** 2 + (0.5 * acc * dtj * dtj) ** 2)
        P[JOINT_RATES, JOINT_RATES] = np.diag(self._sigma_joint_rate ** 2 + (acc * dtj) ** 2)
        x[BASE_POSE] = f.base.pose
        P[np.ix_(BASE_POSE, BASE_POSE)] = f.base.cov
        x[[X0D, Y0D, TH0D]] = vb
        # Speed may have changed between the fixes: add a margin of the limits' 5 %.
        P[np.ix_([X0D, Y0D, TH0D], [X0D, Y0D, TH0D])] = cvb + np.diag(
            [(0.05 * self._v_max) ** 2] * 2 + [(0.05 * self._w_max) ** 2]) * 0.01
        x[OBJ] = f.obj[0]
        P[OBJ, OBJ] = f.obj[1]
        x[OBJD] = vo
        P[OBJD, OBJD] = cvo + np.diag([(0.05 * self._v_max) ** 2] * 2
                                      + [(0.05 * self._w_max) ** 2]) * 0.01
        P[BIAS, BIAS] = self._bias_sigma ** 2
        P[15, 15] = P[16, 16] = tn.init_dist_sigma ** 2
        self.core.x = x
        self.core.P = 0.5 * (P + P.T)
        self.t = f.t
        self.initialized = True
        self._rhead = self._rlen = 0
        self._A_cur = _EYE.copy()
        self._fixes.clear()
        self._joint_buf.clear()
        self._stats["vision_base"].accepted += 1
        self._stats["vision_object"].accepted += 1
        self._stats["vision_base"].last = self._stats["vision_object"].last = f.t
        if self._t_now > self.t:
            self.predict(self._t_now)

    # -- supervision ----------------------------------------------------------
    def _rejected_object(self, item: _Item) -> None:
        """A gated view of the free rod. A run of them that agree with one another is a rod
        that moved (nudged, sliding): restart its estimate there. Views that disagree among
        themselves are bad views (an arm over a marker during the approach, 0.3-1 mm off):
        the estimate coasts on, and the filter is not declared diverged for them."""
        runs = self._object_rejects
        runs.append(item)
        n = self._max_rejects.get("vision_object", 12)
        if len(runs) < n:
            return
        del runs[:-n]
        z = np.array([r.z for r in runs])
        sd = np.sqrt(np.max([np.diag(r.R) for r in runs], axis=0))
        spread = np.abs(z - z.mean(axis=0))
        spread[:, 2] = np.abs(np.remainder(z[:, 2] - z[-1, 2] + math.pi, 2 * math.pi) - math.pi)
        if np.all(spread <= 3.0 * sd):
            self._lost_object = runs[-1]  # restarted once this frame is fused
            runs.clear()

    def _reacquire_object(self, item: _Item) -> None:
        """The free rod's estimate disagrees with a run of its observations: the rod alone is
        lost (the base is not), so restart it from the latest observation instead of
        declaring the filter diverged; the history is cleared (its object states are stale)."""
        x, P = self.core.x, self.core.P
        x[OBJ] = item.z
        x[OBJD] = 0.0
        P[OBJ, :] = 0.0
        P[:, OBJ] = 0.0
        P[np.ix_(OBJ_POSE, OBJ_POSE)] = item.R
        P[20, 20] = P[21, 21] = 1e-6  # (1 mm/s)²
        P[22, 22] = math.radians(0.1) ** 2
        self._rlen = 0
        self._A_cur = _EYE.copy()
        st = self._stats["vision_object"]
        st.consecutive = 0
        st.nis_recent = None
        self.object_reacquired += 1

    def _diverge(self, reason: str) -> None:
        if not self.diverged:
            self.diverged = True
            self.reason = reason

    def _check_health(self) -> None:
        if self.diverged:
            return
        P = self.core.P
        # One reduction each: a NaN or inf anywhere propagates into the sums.
        if not (math.isfinite(float(self.core.x.sum())) and math.isfinite(float(P.sum()))):
            self._diverge("numerical: non-finite state or covariance")
            return
        vx, vy, va = P[X0, X0], P[Y0, Y0], P[TH0, TH0]
        tn = self.tuning
        if min(vx, vy, va) < 0.0:
            self._diverge("numerical: negative base pose variance")
        elif max(vx, vy) > tn.max_position_std ** 2:
            pos = math.sqrt(max(vx, vy))
            self._diverge(f"covariance: base position std {pos * 1e3:.1f} mm exceeds "
                          f"{tn.max_position_std * 1e3:.1f} mm")
        elif va > tn.max_attitude_std ** 2:
            self._diverge(f"covariance: base attitude std {math.degrees(math.sqrt(va)):.2f}° "
                          f"exceeds {math.degrees(tn.max_attitude_std):.2f}°")

    # -- outputs --------------------------------------------------------------
    def state(self, t: float | None = None) -> RobotState:
        """The estimate as a RobotState (source "ekf"), extrapolated at constant velocity to t
        (t None: the estimate's own time). The filter itself is not advanced."""
        x = self.core.x
        dt = 0.0 if t is None or not self.initialized else t - self.t
        q = x[Q] + x[QD] * dt
        q[TH0] = wrap(q[TH0])
        op = x[OBJ] + x[OBJD] * dt
        op[2] = wrap(op[2])
        return RobotState(t=self.t if t is None else t, q=q, qd=x[QD].copy(), object_pose=op,
                          object_vel=x[OBJD].copy(), grasped=self.grasped, source="ekf")

    def covariance(self) -> np.ndarray:
        return self.core.P.copy()

    def std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.core.P), 0.0, None))

    @property
    def x(self) -> np.ndarray:
        return self.core.x.copy()

    def health(self) -> EkfHealth:
        st = self._stats
        return EkfHealth(
            t=self.t, initialized=self.initialized, diverged=self.diverged, reason=self.reason,
            accepted={k: v.accepted for k, v in st.items()},
            rejected={k: v.rejected for k, v in st.items()},
            dropped={k: v.dropped for k, v in st.items()},
            nis_mean={k: v.nis_sum / v.accepted if v.accepted else math.nan
                      for k, v in st.items()},
            nis_recent={k: math.nan if v.nis_recent is None else v.nis_recent
                        for k, v in st.items()},
            nis_dof={k: v.dof_sum / v.accepted if v.accepted else math.nan
                     for k, v in st.items()},
            last_update={k: v.last for k, v in st.items()}, object_reacquired=self.object_reacquired)


def _edge_floor(cov: np.ndarray, var: float) -> np.ndarray:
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


def _pose_floors(sigma: float, angle_sigma: float) -> dict[int, np.ndarray]:
    """A pose covariance floor per marker count n = 1..8: σ²/n on x and y, σθ²/n on θ."""
    return {n: np.diag([sigma ** 2 / n] * 2 + [angle_sigma ** 2 / n]) for n in range(1, 9)}


def _finite(*arrays) -> bool:
    # A NaN or inf anywhere makes the sum non-finite (one reduction per array).
    return all(math.isfinite(float(np.sum(a))) for a in arrays)


def _pose_model(rows: list[int]):
    """h(x, dt) = pose extrapolated by its velocity over dt, for a pose at state `rows`."""
    vel = [r + 7 for r in rows] if rows[0] < 7 else [r + 3 for r in rows]
    H0 = np.zeros((3, NX))
    H0[[0, 1, 2], rows] = 1.0
    Hv = np.zeros((3, NX))
    Hv[[0, 1, 2], vel] = 1.0

    def model(x, dt):
        if dt == 0.0:
            return x[rows], H0
        return x[rows] + x[vel] * dt, H0 + Hv * dt

    return model


__all__ = ["EkfHealth", "EkfTuning", "MissionEKF", "SENSORS"]
