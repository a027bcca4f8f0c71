"""A scenario as records: `Scenario` (the initial state, the target, disturbances, faults),
`Fault`, the file's schema, the kinds of fault and their parameters."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from testbed.config import (
    ConfigError,
)

BUILTINS = ("default", "case1", "case2", "case3", "case4", "case4_infeasible")
ROOM_MARGIN = 0.15  # m kept from the keep-out margin by every foreseeable swept region
NOMINAL_REACH = 0.35  # m, C_B y of the end-effectors in a nominal grasp (for the room check)
BACK_AWAY = 0.20  # m the robot backs away from the placed rod (P3)

# Faults of the testbed's devices, bus and computer: the fault matrix runs every one.
FAULT_KINDS = ("estop", "drive_fault", "drive_silent", "imu_silent", "imu_self_test", "camera_dark",
               "markers_occluded",
               "bus_off", "valve_stuck_open", "valve_stuck_closed", "valve_board_ignore", "frame_drop",
               "frame_corrupt", "babble", "overrun_storm")
# Disturbances of the plant itself, injected the same way (`[[faults]]`): a situation forced
# on the mission (a push toward the rod), not a device that fails.
DISTURBANCE_KINDS = ("base_push",)
INJECTED_KINDS = FAULT_KINDS + DISTURBANCE_KINDS
# Parameters each fault kind accepts (all optional; `duration` (s) for every kind: absent =
# until the end of the run). Types: "joint" a JOINT_NAMES entry or a drive node id,
# "valve" a thrusters.valve name, "ids" a list of CAN ids (frames) or marker ids (markers),
# "force" [fx, fy] N in the base's frame.
FAULT_PARAMS: dict[str, dict[str, str]] = {
    "estop": {},
    "drive_fault": {"joint": "joint", "code": "int", "persistent": "bool"},
    "drive_silent": {"joint": "joint"},
    "imu_silent": {},
    "imu_self_test": {},
    "camera_dark": {},
    "markers_occluded": {"ids": "ids"},
    "bus_off": {},
    "valve_stuck_open": {"valve": "valve"},
    "valve_stuck_closed": {"valve": "valve"},
    "valve_board_ignore": {},
    "frame_drop": {"ids": "ids", "count": "int", "probability": "probability"},
    "frame_corrupt": {"how": "corruption", "ids": "ids", "count": "int", "probability": "probability"},
    "babble": {"load": "load"},
    "overrun_storm": {"count": "int", "extra": "seconds"},
    "base_push": {"force": "force"},
}
CORRUPTIONS = ("truncate", "extend", "id", "range")
PHASES = ("P1", "P2", "P3")

Vec3 = tuple[float, float, float]
ParamValue = bool | int | float | str | list[int]


class ScenarioError(ConfigError):
    """An unusable scenario; `problems` name the scenario key of each reason."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Robot(_Section):
    pose: Vec3
    joints: tuple[float, float, float, float]


class _Pose(_Section):
    pose: Vec3


class _Fault(_Section):
    kind: Literal[INJECTED_KINDS]  # type: ignore[valid-type]
    t: Annotated[float, Field(ge=0)] | None = None
    phase: Literal[PHASES] | None = None  # type: ignore[valid-type]
    after: Annotated[float, Field(ge=0)] = 0.0
    params: dict[str, ParamValue] = {}


class ScenarioFile(_Section):
    name: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.:-]+$")
    seed: Annotated[int, Field(ge=0)] = 0
    robot: _Robot
    object: _Pose
    target: _Pose
    disturbances: dict[str, Any] = {}
    faults: list[_Fault] = []


@dataclass(frozen=True)
class Fault:
    """One injected fault: at time `t`, or `after` seconds into `phase`."""

    kind: str
    t: float | None = None
    phase: str | None = None
    after: float = 0.0
    params: dict[str, ParamValue] = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    """The initial state and the task of one mission (poses in the table frame)."""

    name: str
    robot_pose: Vec3
    joints: tuple[float, float, float, float]
    object_pose: Vec3
    target_pose: Vec3
    disturbances: dict[str, Any] = field(default_factory=dict)  # Imperfections overrides
    faults: tuple[Fault, ...] = ()
    seed: int = 0
    kind: int | None = None  # the §4.1 case a built-in or random scenario was made as

    def q0(self) -> np.ndarray:
        """Initial q = (θ1, θ2, θ1', θ2', θ0, X0, Y0) (docs/architecture.md §3)."""
        X, Y, th0 = self.robot_pose
        return np.array([*self.joints, th0, X, Y], float)

    def to_dict(self) -> dict:
        """The scenario as its TOML/JSON document (loads back to an equal scenario)."""
        d: dict[str, Any] = {"name": self.name, "seed": self.seed,
                             "robot": {"pose": list(self.robot_pose), "joints": list(self.joints)},
                             "object": {"pose": list(self.object_pose)},
                             "target": {"pose": list(self.target_pose)}}
        if self.disturbances:
            d["disturbances"] = dict(self.disturbances)
        if self.faults:
            d["faults"] = [{k: v for k, v in vars(f).items() if v is not None} for f in self.faults]
        return d
