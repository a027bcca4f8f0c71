"""The safety supervisor of DESIGN §7: a stage between control and actuation.

It only REMOVES or LIMITS actuation, never adds any (the one exception is the
bounded braking burn of the safe state, which only opposes the estimated
motion). A plain object stepped with explicit times and inputs, so the same
code runs live, in the mock and in replay.

Per step it checks every trip condition on the inputs; a trip is latched with
a typed `TripReason` until `reset(t)` succeeds, which it does only once every
latched cause is gone and the safe state has been reached. While tripped the
output is the safe state:

- valves closed (zero on-times, sent at once: `send_valves_now`), or, when the
  estimate is trusted and the base is moving, a braking burn: a wrench
  opposing the estimated centroid velocity and base rate, bounded in
  magnitude (`brake_force`: the force the thrusters guarantee in every
  direction, derated; `brake_torque`) and in duration (`brake_time_factor` ×
  the nominal stopping time, at most `max_brake_time`), then zero; no burn
  for the reasons in `NO_BRAKE_REASONS`;
- joints holding position (`JointMode.HOLD` at the positions of the trip
  time; `quick_stop` on a drive fault or a lost heartbeat);
- grippers unchanged: the last allowed gripper command is repeated, so a
  holding gripper is never opened.

While armed it limits without tripping: joint torques clamped to the drives'
`max_torque`; near the base speed (rate) limit the accelerating component of
the wrench (and every valve that accelerates) is removed.

Thresholds (cfg): stale joints > `safety.stale_joints_cycles` joint-loop
periods, gyro > `safety.stale_gyro`, vision > `safety.stale_vision`;
overruns in a row > `safety.overrun_budget`; speed > `limits.base_speed`,
rate > `limits.base_rate_deg`; geofence: any robot point (base corners,
joints, end-effectors, and the rod once grasped) beyond the table half-size
minus `table.keep_out` minus the stopping distance v² / (2 a_max), with
a_max = (guaranteed thruster force × `thrust_margin`) / total mass; C2 joint
bounds (RobotGeometry.c2_bounds, exact check arm_admissible); clearance below
the boundary layer before the grasp; a non-monotone approach; the estimate
untrusted while the base moves or base actuation is proposed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.allocation import ThrusterAllocator
from testbed.messages import (
    BaseWrench,
    Event,
    GripperCommand,
    JointCommand,
    JointMode,
    RobotState,
    ValveCommand,
)
from testbed.model import DualArmModel, RobotParams, rot
from testbed.model.geometry import RobotGeometry

# Timestamps on a virtual clock built from k * period differ from the exact
# multiple by an ulp or so; an age exactly at its limit must not trip.
_TIME_EPS = 1e-9


class TripReason(StrEnum):
    """Why the safety supervisor tripped; the value is the event's `reason`."""

    ESTOP_OPERATOR = "estop_operator"
    ESTOP_HARDWARE = "estop_hardware"
    STALE_JOINTS = "stale_joints"
    STALE_GYRO = "stale_gyro"
    STALE_VISION = "stale_vision"
    DRIVE_FAULT = "drive_fault"
    HEARTBEAT_LOST = "heartbeat_lost"
    BUS_OFF = "bus_off"
    OVERRUN = "overrun"
    GEOFENCE = "geofence"
    SPEED_LIMIT = "speed_limit"
    JOINT_LIMIT = "joint_limit"
    CLEARANCE = "clearance"
    NON_MONOTONE = "non_monotone"
    ESTIMATOR = "estimator"
    VALVE_STUCK = "valve_stuck"


# Reasons under which a braking burn is not attempted: the valves may be
# unpowered (hardware e-stop) or unreachable (bus-off), or the velocity to
# oppose is not known well enough (estimator, stale gyro or vision), or the
# loop cannot time a burn (overrun storm). Valves close instead.
NO_BRAKE_REASONS = frozenset({
    TripReason.ESTOP_HARDWARE, TripReason.BUS_OFF, TripReason.ESTIMATOR,
    TripReason.STALE_GYRO, TripReason.STALE_VISION, TripReason.OVERRUN, TripReason.VALVE_STUCK,
})
QUICK_STOP_REASONS = frozenset({TripReason.DRIVE_FAULT, TripReason.HEARTBEAT_LOST})


class SafetyState(StrEnum):
    DISARMED = "disarmed"  # before arm(): safe-state output, no checks
    ARMED = "armed"  # proposals pass unchanged
    LIMITING = "limiting"  # armed, but something was clamped or removed this step
    TRIPPED = "tripped"  # latched: safe-state output until reset()


@dataclass(frozen=True)
class SafetyInputs:
    """What the safety supervisor looks at, each step. Times on the run's clock (s).

    Sensor times are those of the LATEST measurement received (its capture
    time), with its validity; the supervisor remembers the last valid one, so an
    invalid sample does not refresh the data.
    """

    t_joints: float | None = None
    joints_valid: bool = True
    t_gyro: float | None = None
    gyro_valid: bool = True
    t_vision: float | None = None
    vision_valid: bool = True
    drive_faults: dict[str, str] = field(default_factory=dict)  # joint -> what (str(DriveFault))
    heartbeat_lost: tuple[str, ...] = ()  # joints (nodes) whose heartbeat is lost
    bus_off: bool = False
    # Valves the board reports open with no command opening them: nothing here can close
    # them (no supply shut-off on the board), so every other valve closes and the drives hold.
    valves_stuck: tuple[str, ...] = ()
    error_passive: bool = False  # reported, not a trip
    estop_operator: bool = False  # operator command (cmd/estop), latched by the caller until released
    estop_hardware: bool = False  # the e-stop chain frame says pressed
    estop_hardware_stale: bool = False  # no e-stop frame for too long: treated as pressed
    overruns_in_row: int = 0
    overruns_total: int = 0
    state: RobotState | None = None  # the estimate
    estimate_trusted: bool = False  # EKF initialized and not diverged
    phase: str = ""
    grasped: bool = False
    clearance: float | None = None  # m, min clearance before the grasp (monitor), None: n/a
    boundary_layer: float | None = None  # m, None: cfg.control.boundary_layer
    approach_monotone: bool | None = None  # None: not in the final approach


@dataclass(frozen=True)
class ProposedActuation:
    """What control proposes this step; None for what it does not command now."""

    joints: JointCommand | None = None
    wrench: BaseWrench | None = None
    valves: ValveCommand | None = None
    gripper: GripperCommand | None = None


@dataclass(frozen=True)
class SafetyOutput:
    """The actuation actually allowed. None: send nothing new for that actuator."""

    t: float
    state: SafetyState
    joints: JointCommand | None
    wrench: BaseWrench | None
    valves: ValveCommand | None
    gripper: GripperCommand | None
    quick_stop: bool = False  # call the drives' latched quick stop now
    send_valves_now: bool = False  # send `valves` at once, off the PWM schedule
    braking: bool = False
    limited: tuple[str, ...] = ()  # what was clamped or removed this step (while armed)
    events: list[Event] = field(default_factory=list)  # a "safety" event per NEW trip


@dataclass
class TripRecord:
    """One trip, for telemetry and the fault matrix (detection to safe state)."""

    reason: TripReason
    t_detect: float
    detail: dict
    t_safe: float | None = None  # first output of the full safe state (valves closed, joints hold)
    braking: bool = False  # a braking burn preceded the closed valves
    t_cleared: float | None = None  # reset time

    @property
    def time_to_safe(self) -> float | None:
        return None if self.t_safe is None else self.t_safe - self.t_detect


@dataclass(frozen=True)
class SafetyStatus:
    t: float
    state: SafetyState
    active: tuple[TripReason, ...]  # latched reasons, in detection order
    t_trip: float | None  # first detection of the current latched episode
    t_safe: float | None  # safe state reached in this episode (None: not yet)
    braking: bool
    blocking: tuple[TripReason, ...]  # latched causes still present (reset would fail)
    limited: tuple[str, ...]
    error_passive: bool
    trips_total: int


@dataclass
class _Brake:
    t0: float
    t_end: float  # hard bound of the burn
    v0: np.ndarray  # centroid velocity at the start (table frame)
    w0: float


class SafetySupervisor:
    """DESIGN §7 safety stage. `step(t, inputs, proposed) -> SafetyOutput`.

    Starts DISARMED (safe-state output); `arm(t)` arms it once no trip
    condition holds. `thrust_margin` derates the thrusters' force for the
    stopping distance and braking (the valves scatter ±10 %); `speed_soft`
    is the fraction of the speed/rate limit from which accelerating commands
    are removed (the trip is at the limit itself); braking ends when the
    centroid speed is ≤ `stop_speed` and the rate ≤ `stop_rate`, or at
    `brake_time_factor` × the nominal stopping time, at most `max_brake_time`.
    """

    def __init__(self, cfg: TestbedConfig, params: RobotParams | None = None, *,
                 geometry: RobotGeometry | None = None, thrust_margin: float = 0.9,
                 speed_soft: float = 0.9, stop_speed: float = 0.002,
                 stop_rate: float = math.radians(0.2), brake_time_factor: float = 1.5,
                 max_brake_time: float = 6.0):
        self.cfg = cfg
        self.params = params or RobotParams.from_config(cfg)
        self.geom = geometry or RobotGeometry(cfg, self.params)
        self.model = DualArmModel(self.params)
        s, lim = cfg.safety, cfg.limits
        self.joint_period = 1.0 / cfg.rates.joint_loop
        self.stale_limits = {
            "joints": s.stale_joints_cycles * self.joint_period,
            "gyro": s.stale_gyro,
            "vision": s.stale_vision,
        }
        self.overrun_budget = s.overrun_budget
        self.speed_limit = lim.base_speed
        self.rate_limit = math.radians(lim.base_rate_deg)
        self.speed_soft = speed_soft
        self.stop_speed, self.stop_rate = stop_speed, stop_rate
        self.brake_time_factor, self.max_brake_time = brake_time_factor, max_brake_time
        self.max_torque = np.array([d.max_torque for d in cfg.drives], float)
        self.c_body = np.array([self.params.x_co, self.params.y_co])
        # Thruster capability (body frame at the centroid): braking torque a
        # quarter of the pure-torque maximum, and the force guaranteed in EVERY
        # direction together with it.
        alloc = ThrusterAllocator(cfg, (self.params.x_co, self.params.y_co))
        self.valve_wrench = alloc.effectiveness  # (3, n): unit thrust -> (fx, fy, τ)
        self.n_valves = self.valve_wrench.shape[1]
        self.pwm_period = cfg.thrusters.pwm_period
        self.min_on_time = cfg.thrusters.min_on_time
        self.brake_torque = 0.25 * alloc.max_wrench().torque * thrust_margin
        self.brake_force = alloc.isotropic_force(self.brake_torque / thrust_margin) * thrust_margin
        half = 0.5 * np.array(cfg.table.size, float)
        self.fence = half - cfg.table.keep_out  # |x|, |y| limits before the stopping distance
        self.c2 = self.geom.c2_bounds(0.0)
        self.layer_default = cfg.control.boundary_layer
        # state
        self.state = SafetyState.DISARMED
        self.active: dict[TripReason, TripRecord] = {}
        self.history: list[TripRecord] = []
        self._last_valid: dict[str, float | None] = {"joints": None, "gyro": None, "vision": None}
        self._inputs = SafetyInputs()
        self._t = -math.inf
        self._t_trip: float | None = None
        self._t_safe: float | None = None
        self._brake: _Brake | None = None
        self._hold: np.ndarray | None = None
        self._gripper: tuple[bool, bool] | None = None
        self._limited: tuple[str, ...] = ()
        self._moving = False  # last trusted estimate showed base motion

    # -- derived quantities ---------------------------------------------------
    def total_mass(self, grasped: bool) -> float:
        return self.params.total_mass + (self.cfg.object.mass if grasped else 0.0)

    def brake_accel(self, grasped: bool = False) -> float:
        """a_max of the stopping distance: the braking force / total mass (m/s²)."""
        return self.brake_force / self.total_mass(grasped)

    def stopping_distance(self, speed: float, grasped: bool = False) -> float:
        return speed * speed / (2.0 * self.brake_accel(grasped))

    def centroid_velocity(self, state: RobotState) -> np.ndarray:
        """Table-frame velocity of the base centroid: Ȯ + θ̇0 k × R(θ0) c."""
        r = rot(float(state.q[4])) @ self.c_body
        w = float(state.qd[4])
        return np.asarray(state.qd[5:7], float) + w * np.array([-r[1], r[0]])

    def robot_points(self, state: RobotState) -> np.ndarray:
        """Points that must stay inside the fence: base corners, joints and
        end-effectors, and the rod's corners once grasped."""
        pts = [self.geom.base_vertices(state.q), self.model.joint_points(state.q)]
        if state.grasped:
            pts.append(self.geom.object_vertices(state.object_pose))
        return np.vstack(pts)

    def arms_admissible(self, q: np.ndarray) -> bool:
        """C2: inside the closed-form bounds (cheap, conservative), or else the exact
        test: |θ2|, |θ2'| < π − ε̄ and no link 2 / elbow meets the base, nor a link-1
        centre line outside its housing. The exact part is RobotGeometry.arm_admissible
        evaluated on the vectorised clearances (about 60 µs instead of 360 µs of
        shapely; tests check they agree)."""
        q = np.asarray(q, float)
        if self.c2.contains(q[:4]):
            return True
        lim = math.pi - self.geom.angle_margin
        if not (abs(math.remainder(q[1], 2 * math.pi)) < lim
                and abs(math.remainder(q[3], 2 * math.pi)) < lim):
            return False
        return min(self.geom.self_clearances(q, 0.0)[1]) > 0.0

    # -- trip conditions --------------------------------------------------------
    def sensor_ages(self, t: float) -> dict[str, float]:
        """Age (s) of the last valid joints, gyro and vision sample as the stale checks see
        them (inf: none yet); a flagged or invalid sample does not make a sensor younger."""
        return {k: (math.inf if v is None else t - v) for k, v in self._last_valid.items()}

    def _conditions(self, t: float, inp: SafetyInputs, moving_cmd: bool) -> dict[TripReason, dict]:
        """Every trip condition that holds now, with its detail."""
        out: dict[TripReason, dict] = {}
        if inp.estop_operator:
            out[TripReason.ESTOP_OPERATOR] = {"source": "operator"}
        if inp.estop_hardware or inp.estop_hardware_stale:
            out[TripReason.ESTOP_HARDWARE] = {"pressed": inp.estop_hardware,
                                             "stale": inp.estop_hardware_stale}
        ages = self.sensor_ages(t)
        for name, reason in (("joints", TripReason.STALE_JOINTS), ("gyro", TripReason.STALE_GYRO),
                             ("vision", TripReason.STALE_VISION)):
            if ages[name] > self.stale_limits[name] + _TIME_EPS:
                age = ages[name]
                d = {"sensor": name, "age_s": age if math.isfinite(age) else None,
                     "never_seen": not math.isfinite(age), "limit_s": self.stale_limits[name]}
                if name == "joints" and math.isfinite(age):
                    d["cycles"] = age / self.joint_period
                out[reason] = d
        if inp.drive_faults:
            out[TripReason.DRIVE_FAULT] = {"faults": dict(inp.drive_faults)}
        if inp.heartbeat_lost:
            out[TripReason.HEARTBEAT_LOST] = {"nodes": list(inp.heartbeat_lost)}
        if inp.bus_off:
            out[TripReason.BUS_OFF] = {"error_passive": inp.error_passive}
        if inp.valves_stuck:
            out[TripReason.VALVE_STUCK] = {"valves": list(inp.valves_stuck)}
        if inp.overruns_in_row > self.overrun_budget:
            out[TripReason.OVERRUN] = {"in_row": inp.overruns_in_row, "total": inp.overruns_total,
                                       "budget": self.overrun_budget}
        st = inp.state
        if not inp.estimate_trusted:
            if moving_cmd or self._moving:
                out[TripReason.ESTIMATOR] = {"trusted": False, "proposed_actuation": moving_cmd,
                                             "was_moving": self._moving}
        elif st is not None:
            out.update(self._state_conditions(st, inp))
        if not inp.grasped and inp.clearance is not None:
            layer = self.layer_default if inp.boundary_layer is None else inp.boundary_layer
            if inp.clearance < layer:
                out[TripReason.CLEARANCE] = {"clearance_m": inp.clearance, "layer_m": layer,
                                             "phase": inp.phase}
        if inp.approach_monotone is False:
            out[TripReason.NON_MONOTONE] = {"phase": inp.phase}
        return out

    def _state_conditions(self, st: RobotState, inp: SafetyInputs) -> dict[TripReason, dict]:
        out: dict[TripReason, dict] = {}
        v = self.centroid_velocity(st)
        speed, rate = float(np.hypot(*v)), float(st.qd[4])
        grasped = inp.grasped or st.grasped
        if speed > self.speed_limit or abs(rate) > self.rate_limit:
            out[TripReason.SPEED_LIMIT] = {"speed_mps": speed, "rate_rad_s": rate,
                                           "speed_limit_mps": self.speed_limit,
                                           "rate_limit_rad_s": self.rate_limit}
        d_stop = self.stopping_distance(speed, grasped)
        lim = self.fence - d_stop
        pts = self.robot_points(replace(st, grasped=grasped))
        excess = np.abs(pts) - lim
        if np.any(excess > 0.0):
            i = int(np.argmax(excess.max(axis=1)))
            out[TripReason.GEOFENCE] = {"point": pts[i].tolist(), "limit_m": lim.tolist(),
                                        "stopping_distance_m": d_stop, "speed_mps": speed,
                                        "excess_m": float(excess.max())}
        q = np.asarray(st.q, float)
        if not self.arms_admissible(q):
            out[TripReason.JOINT_LIMIT] = {"joints_rad": q[:4].tolist(),
                                           "problems": self.c2.problems(q[:4])}
        return out

    # -- the step -----------------------------------------------------------------
    def step(self, t: float, inputs: SafetyInputs, proposed: ProposedActuation) -> SafetyOutput:
        self._t = t
        self._inputs = inputs
        self._note_sensors(inputs)
        st = inputs.state
        trusted = inputs.estimate_trusted and st is not None
        if self.state is SafetyState.DISARMED:
            self._update_moving(inputs)
            return self._safe_output(t, inputs, proposed, [], first=False)
        conds = self._conditions(t, inputs, self._actuation_proposed(proposed))
        self._update_moving(inputs)
        events = []
        new = [r for r in conds if r not in self.active]
        first = bool(new) and not self.active
        for r in new:
            rec = TripRecord(r, t, conds[r])
            self.active[r] = rec
            self.history.append(rec)
            events.append(Event(t, "safety", r, {"reason": r.value, **conds[r]}))
        if new:
            if first:
                self._t_trip, self._t_safe = t, None
                self._hold = None if st is None else np.asarray(st.q[:4], float).copy()
                if trusted:
                    self._start_brake(t, inputs)
            if self._brake is not None and any(r in NO_BRAKE_REASONS for r in new):
                self._brake = None
            self.state = SafetyState.TRIPPED
        if self.state is SafetyState.TRIPPED:
            out = self._safe_output(t, inputs, proposed, events, first=bool(new),
                                    quick=any(r in QUICK_STOP_REASONS for r in new))
            return out
        return self._limit(t, inputs, proposed)

    def _note_sensors(self, inp: SafetyInputs) -> None:
        for name, tm, ok in (("joints", inp.t_joints, inp.joints_valid),
                             ("gyro", inp.t_gyro, inp.gyro_valid),
                             ("vision", inp.t_vision, inp.vision_valid)):
            last = self._last_valid[name]
            if tm is not None and ok and (last is None or tm > last):
                self._last_valid[name] = tm

    def _update_moving(self, inp: SafetyInputs) -> None:
        if inp.estimate_trusted and inp.state is not None:
            v = self.centroid_velocity(inp.state)
            self._moving = bool(np.hypot(*v) > self.stop_speed
                                or abs(inp.state.qd[4]) > self.stop_rate)

    @staticmethod
    def _actuation_proposed(p: ProposedActuation) -> bool:
        """Base actuation proposed (it needs a trusted estimate)."""
        w = p.wrench
        if w is not None and (np.any(np.asarray(w.force) != 0.0) or w.torque != 0.0):
            return True
        return p.valves is not None and bool(np.any(np.asarray(p.valves.on_times) > 0.0))

    # -- safe state -----------------------------------------------------------------
    def _start_brake(self, t: float, inp: SafetyInputs) -> None:
        st = inp.state
        assert st is not None
        v = self.centroid_velocity(st)
        speed, w = float(np.hypot(*v)), float(st.qd[4])
        if any(r in NO_BRAKE_REASONS for r in self.active):
            return
        if speed <= self.stop_speed and abs(w) <= self.stop_rate:
            return
        grasped = inp.grasped or st.grasped
        t_lin = speed / self.brake_accel(grasped)
        # M[θ0, θ0] is the inertia about O with the arms: at least that about
        # the centroid, so the time bound is conservative.
        t_rot = abs(w) * float(self.model.mass_matrix(np.asarray(st.q, float))[4, 4]) / self.brake_torque
        dur = min(self.max_brake_time, self.brake_time_factor * max(t_lin, t_rot))
        self._brake = _Brake(t, t + dur, v.copy(), w)

    def _brake_wrench(self, t: float, inp: SafetyInputs) -> BaseWrench | None:
        """The braking wrench now (body frame at the centroid), or None when the burn is over."""
        b = self._brake
        st = inp.state
        if b is None:
            return None
        if t >= b.t_end or st is None or not inp.estimate_trusted:
            self._brake = None
            return None
        v = self.centroid_velocity(st)
        w = float(st.qd[4])
        speed = float(np.hypot(*v))
        # Stop at rest, and never push past it (a reversal means rest was crossed).
        lin = speed > self.stop_speed and float(v @ b.v0) > 0.0
        ang = abs(w) > self.stop_rate and w * b.w0 > 0.0
        if not lin and not ang:
            self._brake = None
            return None
        f = np.zeros(2)
        if lin:
            v_body = rot(float(st.q[4])).T @ v
            f = -self.brake_force * v_body / speed
        tau = -math.copysign(self.brake_torque, w) if ang else 0.0
        return BaseWrench(t, f, tau)

    def _zero_valves(self, t: float) -> ValveCommand:
        return ValveCommand(t, np.zeros(self.n_valves), self.pwm_period)

    def _hold_command(self, t: float, inp: SafetyInputs) -> JointCommand:
        if self._hold is None and inp.state is not None:
            self._hold = np.asarray(inp.state.q[:4], float).copy()
        pos = None if self._hold is None else self._hold.copy()
        return JointCommand(t, JointMode.HOLD, np.zeros(4), pos)

    def _safe_output(self, t: float, inp: SafetyInputs, proposed: ProposedActuation,
                     events: list[Event], first: bool, quick: bool = False) -> SafetyOutput:
        was_braking = self._brake is not None
        wrench = self._brake_wrench(t, inp)
        braking = wrench is not None
        if not braking:
            wrench = BaseWrench(t, np.zeros(2), 0.0)
        # Close at once on the trip (the PWM period under way may hold accelerating
        # pulses; a burn's valves follow at the next valve slot) and when a burn
        # ends; otherwise answer proposed valve commands only.
        send_now = first or (was_braking and not braking) or self.state is SafetyState.DISARMED
        if proposed.valves is not None and not (first and not braking):
            valves = self._safe_valves(inp, proposed.valves)
        else:
            valves = self._zero_valves(t) if send_now else None
        gripper = None if self._gripper is None else GripperCommand(t, self._gripper)
        if self.state is SafetyState.TRIPPED:
            for rec in self.active.values():
                rec.braking = rec.braking or braking or was_braking
                if not braking and rec.t_safe is None:
                    rec.t_safe = t
            if not braking and self._t_safe is None:
                self._t_safe = t
        self._limited = ()
        return SafetyOutput(t, self.state, self._hold_command(t, inp), wrench, valves, gripper,
                            quick_stop=quick, send_valves_now=send_now, braking=braking,
                            events=events)

    def _motion(self, inp: SafetyInputs) -> tuple[np.ndarray, float, float] | None:
        """(centroid velocity in body components, its norm, base rate), from a trusted estimate."""
        st = inp.state
        if st is None or not inp.estimate_trusted:
            return None
        v = self.centroid_velocity(st)
        return rot(float(st.q[4])).T @ v, float(np.hypot(*v)), float(st.qd[4])

    def _accelerating_valves(self, v_body: np.ndarray | None, w: float | None) -> np.ndarray:
        """Mask of the valves whose thrust adds to the body velocity (or to the rate)."""
        B = self.valve_wrench
        mask = np.zeros(self.n_valves, bool)
        if v_body is not None:
            mask |= (B[:2].T @ v_body) > 1e-12
        if w is not None:
            mask |= B[2] * w > 1e-12
        return mask

    def _safe_valves(self, inp: SafetyInputs, cmd: ValveCommand) -> ValveCommand:
        """Tripped or disarmed: zero on-times, or during the burn only the valves that
        push against a motion still being braked and add to none (a sideways valve
        would start a new motion), each ending by the burn's time bound."""
        on = np.zeros(self.n_valves)
        m = self._motion(inp)
        if self._brake is not None and m is not None:
            v_body, speed, w = m
            B = self.valve_wrench
            opposes = np.zeros(self.n_valves, bool)
            if speed > self.stop_speed:
                opposes |= (B[:2].T @ v_body) < -1e-12
            if abs(w) > self.stop_rate:
                opposes |= B[2] * w < -1e-12
            keep = opposes & ~self._accelerating_valves(v_body, w)
            on = np.where(keep, np.asarray(cmd.on_times, float), 0.0)
            on = np.minimum(on, max(0.0, self._brake.t_end - cmd.t))
            on[on < self.min_on_time] = 0.0
        return ValveCommand(cmd.t, on, cmd.period)

    def _armed_valves(self, inp: SafetyInputs, cmd: ValveCommand) -> tuple[ValveCommand, bool]:
        """Armed: near the speed (rate) limit, remove every valve that accelerates."""
        m = self._motion(inp)
        if m is None:
            return cmd, False
        v_body, speed, w = m
        over_v, over_w = self._over_soft(speed, w)
        if not (over_v or over_w):
            return cmd, False
        on = np.asarray(cmd.on_times, float).copy()
        mask = self._accelerating_valves(v_body if over_v else None, w if over_w else None) & (on > 0)
        if not np.any(mask):
            return cmd, False
        on[mask] = 0.0
        return ValveCommand(cmd.t, on, cmd.period), True

    def _over_soft(self, speed: float, w: float) -> tuple[bool, bool]:
        return (speed > 0.0 and speed >= self.speed_soft * self.speed_limit,
                w != 0.0 and abs(w) >= self.speed_soft * self.rate_limit)

    def filter_valves(self, t: float, cmd: ValveCommand) -> ValveCommand:
        """The valve stage alone (after allocation and modulation of `step`'s wrench),
        on the inputs of the last `step`: zeros or the burn's valves when tripped or
        disarmed, accelerating valves removed near the speed limit when armed."""
        if self.state in (SafetyState.TRIPPED, SafetyState.DISARMED):
            return self._safe_valves(self._inputs, cmd)
        out, limited = self._armed_valves(self._inputs, cmd)
        if limited and "valves" not in self._limited:
            self._limited = (*self._limited, "valves")
            self.state = SafetyState.LIMITING
        return out

    # -- limits while armed -----------------------------------------------------------
    def _limit(self, t: float, inp: SafetyInputs, p: ProposedActuation) -> SafetyOutput:
        limited: list[str] = []
        joints = p.joints
        if joints is not None:
            tau = np.asarray(joints.torque, float)
            clipped = np.clip(tau, -self.max_torque, self.max_torque)
            if np.any(clipped != tau):
                limited.append("joint_torque")
                joints = replace(joints, torque=clipped)
        wrench, valves = p.wrench, p.valves
        m = self._motion(inp)
        if wrench is not None and m is not None:
            v_body, speed, w = m
            over_v, over_w = self._over_soft(speed, w)
            f, tau = np.asarray(wrench.force, float), float(wrench.torque)
            if over_v:
                u = v_body / speed
                along = float(f @ u)
                if along > 0.0:  # remove the accelerating component only
                    f = f - along * u
                    limited.append("base_speed")
            if over_w and tau * w > 0.0:
                tau = 0.0
                limited.append("base_rate")
            wrench = BaseWrench(wrench.t, f, tau)
        if valves is not None:
            valves, lim_v = self._armed_valves(inp, valves)
            if lim_v:
                limited.append("valves")
        if p.gripper is not None:
            self._gripper = tuple(bool(c) for c in p.gripper.close)  # type: ignore[assignment]
        self._limited = tuple(limited)
        self.state = SafetyState.LIMITING if limited else SafetyState.ARMED
        return SafetyOutput(t, self.state, joints, wrench, valves, p.gripper,
                            limited=self._limited)

    # -- arming, reset, status ----------------------------------------------------------
    def blocking(self) -> tuple[TripReason, ...]:
        """Latched causes still present on the last inputs (plus any new one)."""
        conds = self._conditions(self._t, self._inputs, False)
        return tuple(r for r in conds)

    def reset(self, t: float) -> bool:
        """Clear the latched trips, if every cause is gone on the last inputs and the
        safe state was reached (no burn in progress). Also arms from DISARMED."""
        if self._brake is not None:
            return False
        if self._conditions(max(t, self._t), self._inputs, False):
            return False
        for rec in self.active.values():
            rec.t_cleared = t
        self.active.clear()
        self._t_trip = self._t_safe = None
        self._hold = None
        self.state = SafetyState.ARMED
        return True

    def arm(self, t: float) -> bool:
        """Leave DISARMED (start-up) once no trip condition holds; same rule as reset."""
        return self.reset(t)

    def disarm(self, t: float) -> None:
        """Back to the safe-state output without a trip (orderly shutdown)."""
        self._brake = None
        self.state = SafetyState.DISARMED

    @property
    def braking(self) -> bool:
        """A braking burn is under way (the safe state is not reached yet)."""
        return self._brake is not None

    def status(self) -> SafetyStatus:
        blocking = tuple(r for r in self.blocking() if r in self.active) if self.active else ()
        return SafetyStatus(self._t, self.state, tuple(self.active), self._t_trip, self._t_safe,
                            self._brake is not None, blocking, self._limited,
                            self._inputs.error_passive, len(self.history))
