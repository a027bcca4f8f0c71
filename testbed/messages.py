"""Typed records that cross subsystem boundaries (docs/architecture.md §5), each time-stamped.

`t` is always the time the quantity was *measured* (or commanded) on the run's
clock, in seconds, never the time it arrived. Arrays are numpy, SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np


# -- measurements ---------------------------------------------------------------
@dataclass(frozen=True)
class JointMeasurement:
    """Joint angles, rates and torques of all four joints (θ1, θ2, θ1', θ2')."""

    t: float
    position: np.ndarray  # rad, (4,)
    velocity: np.ndarray  # rad/s, (4,)
    torque: np.ndarray  # N m, (4,)
    valid: np.ndarray = field(default_factory=lambda: np.ones(4, dtype=bool))


@dataclass(frozen=True)
class GyroMeasurement:
    t: float
    rate: float  # rad/s about z
    temperature: float = 25.0
    counter: int = 0
    status: int = 0  # bit 0 self-test failed, bit 1 rate saturated (the DBC's IMU_RATE)

    @property
    def usable(self) -> bool:
        """A sample to use: the IMU flags nothing and the rate is a number."""
        return self.status == 0 and math.isfinite(self.rate)


@dataclass(frozen=True)
class ValveState:
    """Valve board status: supply pressure and which valves are actually open."""

    t: float
    supply_pressure: float  # Pa
    open_mask: int
    counter: int = 0
    watchdog_tripped: bool = False


@dataclass(frozen=True)
class GripperState:
    t: float
    closed: tuple[bool, bool]
    holding: tuple[bool, bool]


@dataclass(frozen=True)
class PoseObservation:
    """A rigid-body pose in the table frame from vision, with its covariance."""

    t: float  # capture time
    body: str  # "base" or "object"
    pose: np.ndarray  # (x, y, θ)
    cov: np.ndarray  # 3×3
    n_markers: int = 0


@dataclass(frozen=True)
class GripPointsObservation:
    """The object's two gripping points and approach direction n_o, from vision."""

    t: float
    points: np.ndarray  # (2, 2), table frame
    approach: np.ndarray  # (2,), unit
    cov: np.ndarray  # 4×4 covariance of the two points (x1, y1, x2, y2)


# -- state ----------------------------------------------------------------------
@dataclass(frozen=True)
class RobotState:
    """What the controller believes: from the EKF, or from the mock's truth."""

    t: float
    q: np.ndarray  # (7,) docs/architecture.md §3
    qd: np.ndarray  # (7,)
    object_pose: np.ndarray  # (3,) rod centre and long-axis angle
    object_vel: np.ndarray  # (3,)
    grasped: bool = False
    source: str = "truth"  # "truth" or "ekf"


# -- commands -------------------------------------------------------------------
class JointMode(Enum):
    TORQUE = "cst"  # cyclic synchronous torque
    POSITION = "csp"  # cyclic synchronous position (with torque feed-forward)
    HOLD = "hold"  # quick stop / hold position


@dataclass(frozen=True)
class JointCommand:
    t: float
    mode: JointMode
    torque: np.ndarray  # N m, (4,), the feed-forward in CSP
    position: np.ndarray | None = None  # rad, (4,), in CSP


@dataclass(frozen=True)
class BaseWrench:
    """Desired control force (body components, at the centroid) and torque."""

    t: float
    force: np.ndarray  # (2,) N, body frame
    torque: float  # N m


@dataclass(frozen=True)
class ValveCommand:
    """On-times of every valve for the PWM period that starts at `t`."""

    t: float
    on_times: np.ndarray  # s, (n_valves,)
    period: float


@dataclass(frozen=True)
class GripperCommand:
    t: float
    close: tuple[bool, bool]


# -- events ---------------------------------------------------------------------
@dataclass(frozen=True)
class Event:
    t: float
    kind: str  # "phase", "safety", "fault", "contact", "grasp", "info", ...
    reason: str
    detail: dict = field(default_factory=dict)
