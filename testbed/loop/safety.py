"""The safety supervisor of docs/architecture.md §7: a stage between control and actuation.

It only REMOVES or LIMITS actuation, never adds any (the one exception is the
bounded braking burn of the safe state, which only opposes the estimated
motion). A plain object stepped with explicit times and inputs, so the same
code runs live, in the mock and in replay.

Per step it checks every trip condition on the inputs; a trip is latched with
a typed `TripReason` until `reset(t)` succeeds, which it does only once every
latched cause is gone and the safe state has been reached.

It owns the one stop path of the base. A stop begins at the first trip, or
when control proposes one (`ProposedActuation.stop`: the mission ended, by an
abort of the supervisor or the operator, or done); either way the output is
the safe state until `reset`:

- valves closed (zero on-times, sent at once: `send_valves_now`), or, when the
  estimate is trusted and the base is moving, a braking burn: a wrench
  opposing the estimated centroid velocity and base rate, bounded in
  magnitude (`brake_force`: the force the thrusters guarantee in every
  direction, derated; `brake_torque`; less in the last valve period, so the
  burn does not push past rest) and in duration (`brake_time_factor` × the
  nominal stopping time, at most `max_brake_time`), then zero. The runtime
  allocates and modulates the burn's wrench like any other and sends it
  through `filter_valves`, whatever the mission's phase. No burn for the
  reasons in `NO_BRAKE_REASONS`;
- joints holding position (`JointMode.HOLD` at the positions of the stop's
  start; `quick_stop` on a drive fault or a lost heartbeat);
- grippers unchanged: the last allowed gripper command is repeated, so a
  holding gripper is never opened.

What a stop reports is what was actuated: the runtime hands every valve
command it sent to `on_valves_sent`; `braking` means a valve command with an
on-time went out after the trip, and the safe state (`t_safe`) is reached when
no burn is under way and every pulse sent has ended. `rest` (a
`testbed.loop.rest.RestWatch` on the estimate) says when the base came to rest.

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
from testbed.loop.rest import RestFigures, RestWatch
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
    STOPPING = "stopping"  # a stop control proposed (the mission ended): the safe state, no trip


# The states whose output is the safe state (valves closed or the burn, joints holding).
SAFE_STATES = frozenset({SafetyState.DISARMED, SafetyState.TRIPPED, SafetyState.STOPPING})


@dataclass(frozen=True)
class SafetyInputs:
    """What the safety supervisor looks at, each step. Times on the run's clock (s).

    Sensor times are those of the LATEST measurement received (its capture
    time), with its validity; the supervisor remembers the last valid one, so an
    invalid sample does not refresh the data. The vision time is that of the last
    frame that gave an observation (a frame without one is not a sample).
    """

    t_joints: float | None = None
    joints_valid: bool = True  # every joint in the sample valid (drive enabled, fresh TPDOs)
    t_gyro: float | None = None
    gyro_valid: bool = True  # the IMU flags nothing (STATUS = 0)
    t_vision: float | None = None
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
    approach_monotone: bool | None = None  # None: not in the final approach (monitor)


@dataclass(frozen=True)
class ProposedActuation:
    """What control proposes this step; None for what it does not command now.

    `stop`: the mission has ended (its reason: an abort's, or "backed_away"); the safety
    stage brings the base to rest the way it does after a trip."""

    joints: JointCommand | None = None
    wrench: BaseWrench | None = None
    valves: ValveCommand | None = None
    gripper: GripperCommand | None = None
    stop: str | None = None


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
    """One trip, for telemetry and the fault matrix (detection to safe state), from what
    was actuated."""

    reason: TripReason
    t_detect: float
    detail: dict
    t_safe: float | None = None  # no burn under way and every valve pulse sent has ended
    braking: bool = False  # a valve command with an on-time > 0 was sent after the detection
    t_cleared: float | None = None  # reset time

    @property
    def time_to_safe(self) -> float | None:
        return None if self.t_safe is None else self.t_safe - self.t_detect


@dataclass
class StopRecord:
    """One stop of the base, from its start (the first trip, or the stop control proposed)
    to the safe state, from the valve commands sent (`on_valves_sent`)."""

    cause: str  # the first trip's reason, or the mission's end reason
    t_start: float
    tripped: bool  # begun by a trip (else by control's stop)
    burn: bool = False  # a braking burn was started (planned)
    braking: bool = False  # a valve command with an on-time > 0 was sent after t_start
    pulses: int = 0  # valve commands sent after t_start with an on-time > 0
    on_time_s: float = 0.0  # their on-times, summed over the valves
    t_safe: float | None = None  # no burn under way and every pulse sent has ended

    def as_dict(self) -> dict:
        return {"cause": self.cause, "t_start_s": self.t_start, "tripped": self.tripped,
                "burn_planned": self.burn, "braking": self.braking, "pulses": self.pulses,
                "valve_on_time_s": self.on_time_s, "t_safe_s": self.t_safe,
                "time_to_safe_s": None if self.t_safe is None else self.t_safe - self.t_start}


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
    stop: StopRecord | None = None  # the stop under way or done (None: none since the last reset)
    rest: RestFigures | None = None  # that stop as the estimate shows it


@dataclass
class _Brake:
    """A burn under way: which motions it brakes, each in the direction it had when its
    braking began (a motion reversed has crossed rest), and the burn's time bound."""

    t0: float
    t_end: float  # the burn's bound now (extended while the motion needs it, up to t_cap)
    t_cap: float  # what is left of the stop's burn budget, as an end time
    v_dir: np.ndarray | None  # centroid velocity being braked (table frame), None: not braked
    w_sign: float  # sign of the base rate being braked, 0: not braked
    peak: float = 0.0  # the longest nominal stopping time seen during the burn (s)

    @property
    def active(self) -> bool:
        return self.v_dir is not None or self.w_sign != 0.0


class SafetySupervisor:
    """docs/architecture.md §7 safety stage. `step(t, inputs, proposed) -> SafetyOutput`.

    Starts DISARMED (safe-state output); `arm(t)` arms it once no trip
    condition holds. `thrust_margin` derates the thrusters' force for the
    stopping distance and braking (the valves scatter ±10 %); `speed_soft`
    is the fraction of the speed/rate limit from which accelerating commands
    are removed (the trip is at the limit itself). The base is at rest with
    its centroid speed ≤ `stop_speed` and its rate ≤ `stop_rate`; a burn
    starts only above them and brakes each motion to `brake_floor` × its
    threshold (a burn that stopped at the threshold would leave the base
    drifting just at it, in and out of rest), or to a reversal, or until
    `brake_time_factor` × the nominal stopping time of the motion (from the
    latest step that needs longer). A base that moves again during a stop
    (pushed) gets another burn; all the burns of one stop together last at
    most `max_brake_time`.
    """

    def __init__(self, cfg: TestbedConfig, params: RobotParams | None = None, *,
                 geometry: RobotGeometry | None = None, thrust_margin: float = 0.9,
                 speed_soft: float = 0.9, stop_speed: float = 0.002,
                 stop_rate: float = math.radians(0.2), brake_floor: float = 0.25,
                 brake_time_factor: float = 1.5, max_brake_time: float = 6.0):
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
        self.brake_speed, self.brake_rate = brake_floor * stop_speed, brake_floor * stop_rate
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
        self.stop: StopRecord | None = None  # the stop since the last reset
        self.stops: list[StopRecord] = []
        self.rest = RestWatch(stop_speed, stop_rate)  # that stop on the estimate
        self._open_until = -math.inf  # end of the longest pulse of the last valve command sent
        self._burn_left = max_brake_time  # of the stop's burn budget (s)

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
        if self.state is SafetyState.DISARMED:
            self._update_moving(inputs)
            return self._safe_output(t, inputs, proposed, [], first=False, was_braking=False)
        was_braking = self._brake is not None
        began = False
        if proposed.stop is not None and self.stop is None:
            self.state = SafetyState.STOPPING
            self._begin_stop(t, inputs, proposed.stop, tripped=False)
            began = True
        conds = self._conditions(t, inputs, self._actuation_proposed(proposed))
        self._update_moving(inputs)
        events = []
        new = [r for r in conds if r not in self.active]
        for r in new:
            rec = TripRecord(r, t, conds[r])
            self.active[r] = rec
            self.history.append(rec)
            events.append(Event(t, "safety", r, {"reason": r.value, **conds[r]}))
        if new:
            self.state = SafetyState.TRIPPED
            if self.stop is None:
                self._begin_stop(t, inputs, new[0].value, tripped=True)
                began = True
            elif any(r in NO_BRAKE_REASONS for r in new):
                self._end_burn(t)
        if self.state in (SafetyState.TRIPPED, SafetyState.STOPPING):
            if self._brake is None and not began and self.rest.at_rest_since is None:
                self._try_brake(t, inputs)  # moving again (pushed, or a trip on a base at rest)
            out = self._safe_output(t, inputs, proposed, events, first=began, was_braking=was_braking,
                                    quick=any(r in QUICK_STOP_REASONS for r in new))
            self._watch_rest(t, inputs)
            return out
        return self._limit(t, inputs, proposed)

    def _begin_stop(self, t: float, inp: SafetyInputs, cause: str, tripped: bool) -> None:
        """The stop's start: joints held where they are, a burn if one may be tried."""
        self.stop = StopRecord(cause, t, tripped)
        self.stops.append(self.stop)
        self._burn_left = self.max_brake_time
        self._t_trip, self._t_safe = t, None
        st = inp.state
        self._hold = None if st is None else np.asarray(st.q[:4], float).copy()
        self._try_brake(t, inp)
        self.rest = RestWatch(self.stop_speed, self.stop_rate)
        trusted = inp.estimate_trusted and st is not None
        self.rest.start(t, cause, self._centroid(st) if trusted else None)

    def _try_brake(self, t: float, inp: SafetyInputs) -> None:
        if inp.estimate_trusted and inp.state is not None:
            self._start_brake(t, inp)
        if self.stop is not None:
            self.stop.burn = self.stop.burn or self._brake is not None

    def _centroid(self, st: RobotState) -> np.ndarray:
        return np.asarray(st.q[5:7], float) + rot(float(st.q[4])) @ self.c_body

    def _watch_rest(self, t: float, inp: SafetyInputs) -> None:
        """The stop on the estimate: at rest once no burn is under way, every pulse sent has
        ended and the estimate shows the speed and rate below the stop thresholds."""
        st = inp.state
        if st is None or not inp.estimate_trusted:
            return
        v = self.centroid_velocity(st)
        quiet = self._brake is None and t >= self._open_until - _TIME_EPS
        self.rest.sample(t, self._centroid(st), float(np.hypot(*v)), float(st.qd[4]), quiet,
                         None if inp.grasped or st.grasped else inp.clearance)

    def on_valves_sent(self, cmd: ValveCommand) -> None:
        """A valve command as it went out (after `filter_valves`, or the zeros of a close):
        what `braking` and the safe state of a stop are measured on."""
        on = np.asarray(cmd.on_times, float)
        longest = float(on.max()) if on.size else 0.0
        # a command replaces the one before it from its start (the board restarts its period)
        self._open_until = cmd.t + longest
        stop = self.stop
        if stop is None or cmd.t < stop.t_start - _TIME_EPS:
            return
        if longest > 0.0:
            stop.braking = True
            stop.pulses += 1
            stop.on_time_s += float(on.sum())
            for rec in self.active.values():
                if cmd.t >= rec.t_detect - _TIME_EPS:
                    rec.braking = True
        self._note_safe(cmd.t)

    def _note_safe(self, t: float) -> None:
        """The safe state is reached at t when no burn is under way and no pulse sent is on."""
        if self.stop is None or self._brake is not None or t < self._open_until - _TIME_EPS:
            return
        if self.stop.t_safe is None:
            self.stop.t_safe = t
        if self._t_safe is None:
            self._t_safe = t
        for rec in self.active.values():
            if rec.t_safe is None:
                rec.t_safe = t

    def _note_sensors(self, inp: SafetyInputs) -> None:
        for name, tm, ok in (("joints", inp.t_joints, inp.joints_valid),
                             ("gyro", inp.t_gyro, inp.gyro_valid),
                             ("vision", inp.t_vision, True)):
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
        if any(r in NO_BRAKE_REASONS for r in self.active) or self._burn_left <= 0.0:
            return
        if speed <= self.stop_speed and abs(w) <= self.stop_rate:
            return
        b = _Brake(t, t, t + self._burn_left, None, 0.0)
        self._brake = b
        self._update_brake(b, v, w)
        self._extend_bound(b, t, inp)

    def _extend_bound(self, b: _Brake, t: float, inp: SafetyInputs) -> None:
        """The burn's bound: `brake_time_factor` × the nominal stopping time of the motion at its
        fastest, from then: a base still pushed needs longer than its speed at the start said,
        while one the burn does not slow (a wrong estimate, a valve that does not deliver) gets
        no more than its start allowed. Never past the stop's burn budget (`max_brake_time` in
        all, per stop)."""
        st = inp.state
        v = self.centroid_velocity(st)
        grasped = inp.grasped or st.grasped
        t_lin = float(np.hypot(*v)) / self.brake_accel(grasped)
        # M[θ0, θ0] is the inertia about O with the arms: at least that about
        # the centroid, so the time bound is conservative.
        t_rot = abs(float(st.qd[4])) * float(self.model.mass_matrix(np.asarray(st.q, float))[4, 4]) \
            / self.brake_torque
        nominal = max(t_lin, t_rot)
        if nominal > b.peak:
            b.peak = nominal
            b.t_end = min(b.t_cap, max(b.t_end, t + self.brake_time_factor * nominal))

    def _end_burn(self, t: float) -> None:
        if self._brake is not None:
            self._burn_left = max(0.0, self._burn_left - (t - self._brake.t0))
            self._brake = None

    def _update_brake(self, b: _Brake, v: np.ndarray, w: float) -> None:
        """Which motions the burn brakes now. A motion above its stop threshold is braked, to
        `brake_floor` × the threshold or to its reversal; the thrust scatter of a burn on one
        motion can start the other (two valves of a pair 10 % apart turn the base), which is
        then braked in its turn."""
        speed = float(np.hypot(*v))
        if b.v_dir is not None and (speed <= self.brake_speed or float(v @ b.v_dir) <= 0.0):
            b.v_dir = None
        elif b.v_dir is None and speed > self.stop_speed:
            b.v_dir = v / speed
        if b.w_sign != 0.0 and (abs(w) <= self.brake_rate or w * b.w_sign <= 0.0):
            b.w_sign = 0.0
        elif b.w_sign == 0.0 and abs(w) > self.stop_rate:
            b.w_sign = math.copysign(1.0, w)

    def _brake_wrench(self, t: float, inp: SafetyInputs) -> BaseWrench | None:
        """The braking wrench now (body frame at the centroid), or None when the burn is over.

        Bounded by `brake_force` and `brake_torque`, and by what stops the motion within one
        valve period (m v / T, I0 |ω| / T): a mean force held for a whole period would
        otherwise push the base past rest in the burn's last period."""
        b = self._brake
        st = inp.state
        if b is None:
            return None
        if st is None or not inp.estimate_trusted:
            self._end_burn(t)
            return None
        v = self.centroid_velocity(st)
        w = float(st.qd[4])
        speed = float(np.hypot(*v))
        self._update_brake(b, v, w)
        if b.active:
            self._extend_bound(b, t, inp)
        if not b.active or t >= b.t_end:
            self._end_burn(t)
            return None
        f = np.zeros(2)
        if b.v_dir is not None:
            v_body = rot(float(st.q[4])).T @ v
            grasped = inp.grasped or st.grasped
            mag = min(self.brake_force, self.total_mass(grasped) * speed / self.pwm_period)
            f = -mag * v_body / speed
        # I0 (the base alone about its centroid) is the least inertia the rate can have.
        tau = -b.w_sign * min(self.brake_torque, self.params.I0 * abs(w) / self.pwm_period)
        return BaseWrench(t, f, tau)

    def _zero_valves(self, t: float) -> ValveCommand:
        return ValveCommand(t, np.zeros(self.n_valves), self.pwm_period)

    def _hold_command(self, t: float, inp: SafetyInputs) -> JointCommand:
        if self._hold is None and inp.state is not None:
            self._hold = np.asarray(inp.state.q[:4], float).copy()
        pos = None if self._hold is None else self._hold.copy()
        return JointCommand(t, JointMode.HOLD, np.zeros(4), pos)

    def _safe_output(self, t: float, inp: SafetyInputs, proposed: ProposedActuation,
                     events: list[Event], first: bool, was_braking: bool,
                     quick: bool = False) -> SafetyOutput:
        wrench = self._brake_wrench(t, inp)
        braking = wrench is not None
        if not braking:
            wrench = BaseWrench(t, np.zeros(2), 0.0)
        # At the stop's start the period under way may hold accelerating pulses: the valves
        # close at once, or the burn's first command replaces them at once (the runtime
        # allocates `wrench` now); when a burn ends, the valves close at once.
        send_now = first or (was_braking and not braking) or self.state is SafetyState.DISARMED
        if proposed.valves is not None and braking:
            valves = self._safe_valves(inp, proposed.valves)
        else:
            valves = self._zero_valves(t) if send_now and not braking else None
        gripper = None if self._gripper is None else GripperCommand(t, self._gripper)
        if self.stop is not None and not braking:
            self._note_safe(t)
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
        push against a motion still being braked and add to none of those motions (a
        valve adding to one would work against the burn), each ending by the burn's time
        bound. A motion the burn does not brake (at rest) is not guarded either."""
        on = np.zeros(self.n_valves)
        m = self._motion(inp)
        b = self._brake
        if b is not None and m is not None:
            v_body, _, _ = m
            lin, ang = b.v_dir is not None, b.w_sign != 0.0
            B = self.valve_wrench
            opposes = np.zeros(self.n_valves, bool)
            if lin:
                opposes |= (B[:2].T @ v_body) < -1e-12
            if ang:
                opposes |= B[2] * b.w_sign < -1e-12
            keep = opposes & ~self._accelerating_valves(v_body if lin else None, b.w_sign if ang else None)
            on = np.where(keep, np.asarray(cmd.on_times, float), 0.0)
            on = np.minimum(on, max(0.0, b.t_end - cmd.t))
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
        on the inputs of the last `step`: zeros or the burn's valves in the safe state,
        accelerating valves removed near the speed limit when armed."""
        if self.state in SAFE_STATES:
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
        self.stop = None
        self.state = SafetyState.ARMED
        return True

    def arm(self, t: float) -> bool:
        """Leave DISARMED (start-up) once no trip condition holds; same rule as reset."""
        return self.reset(t)

    def disarm(self, t: float) -> None:
        """Back to the safe-state output without a trip (orderly shutdown)."""
        self._end_burn(t)
        self.state = SafetyState.DISARMED

    @property
    def braking(self) -> bool:
        """A braking burn is under way (the safe state is not reached yet)."""
        return self._brake is not None

    @property
    def stopping(self) -> bool:
        """A stop has begun (a trip, or control's stop) and not been reset."""
        return self.stop is not None

    def status(self) -> SafetyStatus:
        blocking = tuple(r for r in self.blocking() if r in self.active) if self.active else ()
        return SafetyStatus(self._t, self.state, tuple(self.active), self._t_trip, self._t_safe,
                            self._brake is not None, blocking, self._limited,
                            self._inputs.error_passive, len(self.history), self.stop,
                            self.rest.figures() if self.stop is not None else None)
