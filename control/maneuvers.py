"""Elementary maneuvers: rotation in place, straight-line translation, joint moves, holds.

The paper builds every phase from maneuvers that control at most two
variables at a time (§4, §5); each maneuver here is a reference generator for
the computed-torque law (control/laws.py): it holds every coordinate it does
not move (joints locked, heading held, centroid held) and moves the others
along a `RestToRest` profile, so paths are straight lines in the table frame
(translations) or pure rotations about the base centroid.

A maneuver is stepped with explicit times: `setpoint(t, state)` and
`finished(t, state)`. Completion needs the profile ended *and* the state
settled within tolerances, so the next maneuver starts from where the plan
assumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from testbed.control.laws import Setpoint
from testbed.control.profiles import Approach, RestToRest
from testbed.messages import RobotState
from testbed.model import rot, wrap


@dataclass(frozen=True)
class Tolerances:
    position: float = 0.002  # m, centroid
    speed: float = 0.002  # m/s
    angle: float = math.radians(0.1)
    rate: float = math.radians(0.2)
    joint: float = math.radians(0.2)
    joint_rate: float = math.radians(1.0)


@dataclass
class Pose:
    """Where the base and joints are meant to be (table frame)."""

    centroid: np.ndarray
    theta0: float
    joints: np.ndarray

    def copy(self) -> Pose:
        return Pose(self.centroid.copy(), self.theta0, self.joints.copy())


@dataclass
class Maneuver:
    """Base class: hold `start` (every variable locked)."""

    name: str
    start: Pose
    t0: float
    tol: Tolerances = field(default_factory=Tolerances)
    timeout: float = 60.0

    @property
    def duration(self) -> float:
        return 0.0

    def end_pose(self) -> Pose:
        return self.start

    def setpoint(self, t: float, state: RobotState | None = None) -> Setpoint:
        p = self.start
        return Setpoint(joints=p.joints, centroid=p.centroid, theta0=p.theta0)

    def settled(self, state: RobotState, centroid: np.ndarray, centroid_vel: np.ndarray) -> bool:
        goal = self.end_pose()
        tol = self.tol
        return bool(
            np.linalg.norm(centroid - goal.centroid) < tol.position
            and np.linalg.norm(centroid_vel) < tol.speed
            and abs(wrap(state.q[4] - goal.theta0)) < tol.angle
            and abs(state.qd[4]) < tol.rate
            and np.max(np.abs(state.q[:4] - goal.joints)) < tol.joint
            and np.max(np.abs(state.qd[:4])) < tol.joint_rate
        )

    def profile_done(self, t: float) -> bool:
        return t - self.t0 >= self.duration

    def timed_out(self, t: float) -> bool:
        return t - self.t0 > self.duration + self.timeout


@dataclass
class Hold(Maneuver):
    """Lock everything for at least `dwell` seconds."""

    dwell: float = 0.0

    @property
    def duration(self) -> float:
        return self.dwell


@dataclass
class Translate(Maneuver):
    """Straight-line translation of the centroid, heading and joints held."""

    goal: np.ndarray = field(default_factory=lambda: np.zeros(2))
    v_max: float = 0.05
    a_max: float = 0.01

    def __post_init__(self) -> None:
        d = self.goal - self.start.centroid
        self._len = float(np.linalg.norm(d))
        self._dir = d / self._len if self._len > 0 else np.zeros(2)
        self._prof = RestToRest(self._len, self.v_max, self.a_max)

    @property
    def direction(self) -> np.ndarray:
        return self._dir

    @property
    def duration(self) -> float:
        return self._prof.duration

    def end_pose(self) -> Pose:
        return Pose(self.goal.copy(), self.start.theta0, self.start.joints.copy())

    def setpoint(self, t: float, state: RobotState | None = None) -> Setpoint:
        s = self._prof.at(t - self.t0)
        p = self.start
        return Setpoint(joints=p.joints, centroid=p.centroid + s.s * self._dir,
                        centroid_vel=s.v * self._dir, centroid_acc=s.a * self._dir, theta0=p.theta0)


@dataclass
class Rotate(Maneuver):
    """Rotation in place about the base centroid, joints and centroid held ((25)-(30))."""

    goal_theta: float = 0.0
    rate_max: float = 0.2
    acc_max: float = 0.05

    def __post_init__(self) -> None:
        self._delta = wrap(self.goal_theta - self.start.theta0)
        self._prof = RestToRest(abs(self._delta), self.rate_max, self.acc_max)

    @property
    def duration(self) -> float:
        return self._prof.duration

    def end_pose(self) -> Pose:
        return Pose(self.start.centroid.copy(), self.start.theta0 + self._delta, self.start.joints.copy())

    def setpoint(self, t: float, state: RobotState | None = None) -> Setpoint:
        s = self._prof.at(t - self.t0)
        sign = 1.0 if self._delta >= 0 else -1.0
        p = self.start
        return Setpoint(joints=p.joints, centroid=p.centroid, theta0=p.theta0 + sign * s.s,
                        theta0_rate=sign * s.v, theta0_acc=sign * s.a)


@dataclass
class JointMove(Maneuver):
    """Arm repositioning with the base held: a straight line in joint space."""

    goal_joints: np.ndarray = field(default_factory=lambda: np.zeros(4))
    rate_max: float = 0.5
    acc_max: float = 0.5

    def __post_init__(self) -> None:
        d = self.goal_joints - self.start.joints
        self._len = float(np.max(np.abs(d)))
        self._dir = d / self._len if self._len > 0 else np.zeros(4)
        self._prof = RestToRest(self._len, self.rate_max, self.acc_max)

    @property
    def duration(self) -> float:
        return self._prof.duration

    def end_pose(self) -> Pose:
        return Pose(self.start.centroid.copy(), self.start.theta0, self.goal_joints.copy())

    def joints_at(self, t: float) -> np.ndarray:
        return self.start.joints + self._prof.at(t - self.t0).s * self._dir

    def setpoint(self, t: float, state: RobotState | None = None) -> Setpoint:
        s = self._prof.at(t - self.t0)
        p = self.start
        return Setpoint(joints=p.joints + s.s * self._dir, joints_rate=s.v * self._dir,
                        joints_acc=s.a * self._dir, centroid=p.centroid, theta0=p.theta0)


@dataclass
class ApproachObject(Maneuver):
    """P2: straight-line approach along n_o, joints locked, monotone to contact.

    The reference is kept relative to the object's current estimate: the goal
    centroid (where both end-effectors sit on their gripping points) is
    recomputed every tick from the estimated gripping points, and the base is
    placed `remaining(t)` behind it along n_o, where remaining(t) decreases
    strictly (profile `Approach`, creep speed > 0 until contact). A drifting
    object (table tilt) is thereby tracked without leaving the straight line.
    """

    goal_fn: object = None  # Callable[[RobotState], tuple[np.ndarray, float, np.ndarray]]
    distance: float = 0.0
    v_cruise: float = 0.02
    v_end: float = 0.003
    a_max: float = 0.005
    creep: float = 0.01

    def __post_init__(self) -> None:
        self._prof = Approach(self.distance, self.v_cruise, self.v_end, self.a_max, self.creep)
        self._offset: tuple[np.ndarray, float] | None = None
        self._goal: Pose | None = None

    @property
    def duration(self) -> float:
        return self._prof.duration

    def end_pose(self) -> Pose:
        """The contact pose as last tracked (both end-effectors on their gripping points);
        the start until the first setpoint. The approach ends on contact, not on settling, so
        this is what the maneuver is heading for (telemetry's goal), not a settle target."""
        return self._goal if self._goal is not None else self.start

    def setpoint(self, t: float, state: RobotState | None = None) -> Setpoint:
        goal_c, goal_th, n_o, goal_vel = self.goal_fn(state)
        self._goal = Pose(np.asarray(goal_c, float).copy(), float(goal_th), self.start.joints)
        s = self._prof.at(t - self.t0)
        back = self.distance - s.s
        if self._offset is None:
            # Where the base actually starts, relative to the line: the residual
            # (the object drifted during the alignment) is taken out in
            # proportion to progress, so the path stays a straight line in the
            # object's frame and the reference never jumps.
            self._offset = (self.start.centroid - (goal_c - back * n_o), wrap(self.start.theta0 - goal_th))
        frac = 1.0 - s.s / self.distance if self.distance > 0 else 0.0
        off_c, off_th = self._offset
        rate = s.v / self.distance if self.distance > 0 else 0.0
        return Setpoint(joints=self.start.joints, centroid=goal_c - back * n_o + frac * off_c,
                        centroid_vel=goal_vel + s.v * n_o - rate * off_c, centroid_acc=s.a * n_o,
                        theta0=goal_th + frac * off_th, theta0_rate=-rate * off_th)


def centroid_of(q: np.ndarray, c_body: np.ndarray) -> np.ndarray:
    return q[5:7] + rot(q[4]) @ c_body
