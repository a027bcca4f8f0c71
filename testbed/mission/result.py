"""The result of a run as typed records: `MissionResult` (`testbed sim`, scored on the mock's
truth) and `HardwareResult` (`testbed run`, what the run measured); `to_json()` gives the
result JSON of docs/architecture.md §6, key for key and in its order.

The nested records of the contract (phases, grasp, placement, estimation error, safety trips,
operator commands, injected faults, estimator health) are dataclasses too. The records that
other stages own keep their own dictionaries: `timing` (`TickStats.as_dict` and the stages),
`stop` (`StopRecord.as_dict` with the estimate's `rest_estimate`), `rest` (`RestFigures.as_dict`
on the mock's truth, with `contacts`), `can` (the master's bus report) and
`estimation_consistency` (NEES means and sample counts).

Code reads a result by its fields. The JSON document is built by `to_json()`, once, where it
leaves the run: the `--json` file, the recording's `result` metadata, a campaign's result line.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any


class _Record:
    """A dataclass whose JSON is its fields in order, nested records as their own JSON."""

    _omit_if_none: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if v is None and f.name in self._omit_if_none:
                continue
            out[f.name] = _json(v)
        return out


def _json(v: Any) -> Any:
    if isinstance(v, _Record):
        return v.to_json()
    if isinstance(v, list):
        return [_json(x) for x in v]
    return v


@dataclass(frozen=True)
class PhaseSpan(_Record):
    name: str
    t_start: float
    t_end: float | None  # None: the phase the run ended in, before the scorer closed it


@dataclass(frozen=True)
class GraspRecord(_Record):
    """The grasp on the mock's truth: requirement (b) of the paper."""

    t: float
    position_error_m: list[float]  # each end-effector to its gripping point
    heading_error_rad: float
    contact_speed_mps: list[float]
    monotone: bool  # the final approach strictly closing (within 10 µm of PWM ripple)
    max_error_increase_m: float

    @classmethod
    def from_score(cls, d: Mapping) -> GraspRecord:
        return cls(**d)


@dataclass(frozen=True)
class PlacementRecord(_Record):
    t: float
    position_error_m: float
    orientation_error_rad: float

    @classmethod
    def from_score(cls, d: Mapping) -> PlacementRecord:
        return cls(**d)


@dataclass(frozen=True)
class EstimationError(_Record):
    """RMS of the estimate against the mock's truth over the supervisor ticks."""

    base_position_rms_m: float | None
    base_attitude_rms_rad: float | None
    grip_points_rms_m: float | None  # during the final approach


@dataclass(frozen=True)
class SafetyTrip(_Record):
    reason: str  # TripReason value
    t_detect: float
    t_safe: float | None
    time_to_safe_s: float | None
    braking: bool
    detail: dict


@dataclass(frozen=True)
class OperatorCommand(_Record):
    """An operator's command as it acted: its time, its name and its detail (note, target, joint)."""

    t: float
    command: str
    detail: dict = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"t": self.t, "command": self.command} | dict(self.detail)


@dataclass(frozen=True)
class InjectedFault(_Record):
    t: float
    kind: str
    injected: bool | None  # True: started, False: ended


@dataclass(frozen=True)
class EstimatorHealth(_Record):
    diverged: bool
    reason: str | None
    accepted: dict
    rejected: dict
    nis_mean: dict
    nis_dof: dict
    object_reacquired: int
    frames_without_observation: dict


@dataclass
class MissionResult(_Record):
    """A mission on the mock, scored from its ground truth (docs/architecture.md §6)."""

    success: bool
    outcome: str  # placed / aborted / infeasible / timeout
    reason: str
    seed: int
    scenario: str
    phases: list[PhaseSpan]
    grasp: GraspRecord | None
    placement: PlacementRecord | None
    min_clearance_m: float | None  # before the grasp
    collisions: int
    table_violations: int
    fuel_Ns: float
    sim_time_s: float
    wall_time_s: float
    realtime_factor: float | None
    log: str | None  # the run's MCAP
    estimator: str  # "ekf" / "truth"
    io: str  # "bus" / "truth"
    can_log: str | None
    estimation_error: EstimationError | None  # the EKF's only
    timing: dict
    safety_trips: list[SafetyTrip]
    stop: dict | None
    rest: dict | None = None
    operator_commands: list[OperatorCommand] = field(default_factory=list)
    estimator_health: EstimatorHealth | None = None  # with the EKF only (absent from the JSON otherwise)
    estimation_consistency: dict | None = None  # with the EKF only
    faults: list[InjectedFault] = field(default_factory=list)
    can: dict | None = None  # the master's bus report and the mock's babbled frames (None: no bus)

    _omit_if_none = ("estimator_health", "estimation_consistency")


@dataclass
class HardwareResult(_Record):
    """A run on the physical testbed (`testbed run --json`): what it measured."""

    outcome: str  # placed / aborted / infeasible / timeout, or dry_run
    reason: str
    t_end: float | None
    timing: dict
    late_ticks: int
    safety_trips: list[SafetyTrip]
    stop: dict | None
    rest: dict | None  # on the estimate
    estimator: str
    io: str
    scheduler: str
    log: str | None
    mission: dict | None = None  # a dry run: the mission's own end {outcome, reason}
    dry_run: dict | None = None  # a dry run: mode, base_actuated, burns_asked

    _omit_if_none = ("mission", "dry_run")


def trips_from(trips: list[dict]) -> list[SafetyTrip]:
    """The loop's trip dictionaries (RunEnd.trips) as records."""
    return [SafetyTrip(**t) for t in trips]


__all__ = ["EstimationError", "EstimatorHealth", "GraspRecord", "HardwareResult", "InjectedFault", "MissionResult",
           "OperatorCommand", "PhaseSpan", "PlacementRecord", "SafetyTrip", "trips_from"]
