"""The safety stage's vocabulary: why it trips, its states, what it reads and allows each
step, and the records of its trips and stops (docs/architecture.md §7)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from testbed.loop.rest import RestFigures
from testbed.messages import BaseWrench, Event, GripperCommand, JointCommand, RobotState, ValveCommand

# Timestamps on a virtual clock built from k * period differ from the exact
# multiple by an ulp or so; an age exactly at its limit must not trip.
TIME_EPS = 1e-9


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
