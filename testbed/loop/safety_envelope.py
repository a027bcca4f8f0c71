"""What the base can do and where it may be, as the safety stage sees it.

The thrusters' braking capability (body frame at the centroid): a braking torque that is
`safety.brake_torque_share` of the pure-torque maximum, and the force the thrusters
guarantee in EVERY direction together with it, both derated by `safety.thrust_margin`
(the valves scatter ±10 %). From them the stopping distance v² / (2 a_max), a_max =
braking force / total mass, which the geofence subtracts from the table's half-size minus
`table.keep_out`; the points that must stay inside it; the C2 joint bounds.
"""

from __future__ import annotations

import math

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.allocation import ThrusterAllocator
from testbed.loop.safety_records import SafetyInputs
from testbed.messages import RobotState
from testbed.model import DualArmModel, RobotParams, rot
from testbed.model.geometry import RobotGeometry


class BaseEnvelope:
    """The base's braking capability, its stopping distance, the fence and C2."""

    def __init__(self, cfg: TestbedConfig, params: RobotParams, geometry: RobotGeometry):
        self.params = params
        self.geom = geometry
        self.model = DualArmModel(params)
        self.object_mass = cfg.object.mass
        self.c_body = np.array([params.x_co, params.y_co])
        alloc = ThrusterAllocator(cfg, (params.x_co, params.y_co))
        self.valve_wrench = alloc.effectiveness  # (3, n): unit thrust -> (fx, fy, τ)
        self.n_valves = self.valve_wrench.shape[1]
        self.pwm_period = cfg.thrusters.pwm_period
        self.min_on_time = cfg.thrusters.min_on_time
        margin = cfg.safety.thrust_margin
        self.brake_torque = cfg.safety.brake_torque_share * alloc.max_wrench().torque * margin
        self.brake_force = alloc.isotropic_force(self.brake_torque / margin) * margin
        half = 0.5 * np.array(cfg.table.size, float)
        self.fence = half - cfg.table.keep_out  # |x|, |y| limits before the stopping distance
        self.c2 = self.geom.c2_bounds(0.0)
        # Disks that hold every point of `robot_points`, about the middle of the base (body
        # frame) and the rod's centre: rotation keeps lengths, so a pose whose disks stay
        # inside the fence cannot have a point beyond it, and the points need not be built.
        base = self.geom.base_body
        self.reach_centre = 0.5 * (base.min(axis=0) + base.max(axis=0))
        bx, by = self.reach_centre
        shoulder2 = math.hypot(params.w - bx, by)  # O' = O + w along the base's x axis
        self.robot_reach = max(float(np.hypot(*(base - self.reach_centre).T).max()),
                               math.hypot(bx, by) + params.l1 + params.l2,
                               shoulder2 + params.l1p + params.l2p)
        self.object_reach = float(np.hypot(*self.geom.object_body.T).max())
        self._v_state: RobotState | None = None
        self._v = np.zeros(2)
        self._speed = 0.0

    def total_mass(self, grasped: bool) -> float:
        return self.params.total_mass + (self.object_mass if grasped else 0.0)

    def brake_accel(self, grasped: bool = False) -> float:
        """a_max of the stopping distance: the braking force / total mass (m/s²)."""
        return self.brake_force / self.total_mass(grasped)

    def stopping_distance(self, speed: float, grasped: bool = False) -> float:
        return speed * speed / (2.0 * self.brake_accel(grasped))

    def centroid_velocity(self, state: RobotState) -> np.ndarray:
        """Table-frame velocity of the base centroid: Ȯ + θ̇0 k × R(θ0) c. The states are
        frozen records: the last one's velocity is kept, since a step asks for it up to four
        times (the trips, the motion flag, the limits, the rest watch)."""
        if state is self._v_state:
            return self._v
        r = rot(float(state.q[4])) @ self.c_body
        w = float(state.qd[4])
        self._v = np.asarray(state.qd[5:7], float) + w * np.array([-r[1], r[0]])
        self._speed = float(np.hypot(*self._v))
        self._v_state = state
        return self._v

    def centroid_speed(self, state: RobotState) -> float:
        """|centroid_velocity(state)| (m/s), kept with it."""
        self.centroid_velocity(state)
        return self._speed

    def centroid(self, state: RobotState) -> np.ndarray:
        return np.asarray(state.q[5:7], float) + rot(float(state.q[4])) @ self.c_body

    def motion(self, inp: SafetyInputs) -> tuple[float, float] | None:
        """(centroid speed, base rate) from a trusted estimate; `body_velocity` its direction."""
        st = inp.state
        if st is None or not inp.estimate_trusted:
            return None
        return self.centroid_speed(st), float(st.qd[4])

    def body_velocity(self, state: RobotState) -> np.ndarray:
        """The centroid velocity in body components (only near the speed limit is it needed)."""
        return rot(float(state.q[4])).T @ self.centroid_velocity(state)

    def accelerating_valves(self, v_body: np.ndarray | None, w: float | None) -> np.ndarray:
        """Mask of the valves whose thrust adds to the body velocity (or to the rate)."""
        B = self.valve_wrench
        mask = np.zeros(self.n_valves, bool)
        if v_body is not None:
            mask |= (B[:2].T @ v_body) > 1e-12
        if w is not None:
            mask |= B[2] * w > 1e-12
        return mask

    def surely_inside(self, state: RobotState, grasped: bool, lim: np.ndarray) -> bool:
        """Every point of `robot_points` within ±`lim` (x, y), judged on the reach disks
        alone (a 1 µm margin over the arithmetic's rounding); False: build the points."""
        q = state.q
        th, (bx, by) = float(q[4]), self.reach_centre
        c, s = math.cos(th), math.sin(th)
        x, y = float(q[5]) + c * bx - s * by, float(q[6]) + s * bx + c * by
        r = self.robot_reach + 1e-6
        if not (abs(x) + r < lim[0] and abs(y) + r < lim[1]):
            return False
        if not grasped:
            return True
        o, r = state.object_pose, self.object_reach + 1e-6
        return abs(float(o[0])) + r < lim[0] and abs(float(o[1])) + r < lim[1]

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
