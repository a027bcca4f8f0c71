"""The phase supervisor: the paper's three-phase strategy as an explicit state machine.

P1 alignment (§4.1): retreat along a collision-free straight line when Γ(r_co)
meets the object (Cases 1-4, control/retreat.py); rotate in place so that
n_R = n_o; translate (straight lines) to the pre-approach point, in front of
the object with the reference point of the base lined up with the midpoint of
the gripping points; preset the arm joints to the grasp configuration
(control/grasp.py) with the base held.
P2 acquisition: joints locked, straight-line approach along n_o, monotone,
contact speed below the limit.
P3 task: grasp, lock the joints, rotate and translate the composite to the
target, settle, release, back away along a straight line.
HOLD (operator pause), ABORT (with a reason; everything held) and DONE.

Each step is built lazily from the state at the moment it starts, so a
drifting object is planned against where it is, not where it was: the
alignment rotation and the arm preset are re-checked against the rod's drift
(backing off first when it closes in). Every path the plan accepts keeps the
requirements monitor's clearance floor for that step plus a tracking margin,
checked exactly (see `_clear_along`), so a planned path cannot be aborted by
the monitor for a clearance the planner accepted; arm-arm clearance
(requirement (a)(ii)) is checked for the grasp configuration and along the
preset. Every
transition is an `Event` with a typed `Reason`. The supervisor is a plain
object stepped with explicit times and inputs; it never reads ground truth —
the state it gets is whatever the composition layer feeds it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Point
from shapely.ops import nearest_points

from testbed.config import TestbedConfig
from testbed.control.grasp import GraspConfig, grasp_configuration
from testbed.control.laws import Payload, Setpoint
from testbed.control.maneuvers import (
    ApproachObject,
    Hold,
    JointMove,
    Maneuver,
    Pose,
    Rotate,
    Tolerances,
    Translate,
)
from testbed.control.monitor import RequirementsMonitor
from testbed.control.phases import Phase, Reason
from testbed.control.retreat import plan_retreat
from testbed.messages import Event, GripperState, RobotState
from testbed.model import RobotParams, rot, table_to_body, unit, wrap
from testbed.model.geometry import Disc, RobotGeometry


@dataclass
class Step:
    """A named step of the plan; `build` makes its maneuver from the live state."""

    phase: Phase
    name: str
    build: Callable[[float, RobotState], Maneuver]
    grippers: tuple[bool, bool] | None = None  # command issued when the step starts
    wait_grippers: str | None = None  # "holding" / "open": also wait for the grippers


@dataclass
class SupervisorStatus:
    phase: Phase
    step: str
    outcome: str | None  # placed / aborted / infeasible, once ended
    reason: str
    grippers: tuple[bool, bool]
    events: list[Event] = field(default_factory=list)


class Supervisor:
    """Picks the phase and the maneuver; exposes the setpoint for the control law."""

    def __init__(self, cfg: TestbedConfig, params: RobotParams, target_pose: np.ndarray,
                 geometry: RobotGeometry | None = None):
        self.cfg = cfg
        self.params = params
        self.geom = geometry or RobotGeometry(cfg)
        self.target = np.asarray(target_pose, float)
        self.c_body = np.array([params.x_co, params.y_co])
        lim, ctl = cfg.limits, cfg.control
        self.layer = ctl.boundary_layer
        self.v_max = 0.8 * lim.base_speed
        self.rate_max = 0.8 * math.radians(lim.base_rate_deg)
        # Accelerations at about a third of what the thrusters can give, so the
        # feedback keeps authority for disturbances and model error.
        f_max = 2 * max(v.force for v in cfg.thrusters.valve)
        m_tot = params.total_mass + cfg.object.mass
        self.a_max = f_max / m_tot / 3.0
        self.alpha_max = 0.04
        self.joint_rate = math.radians(lim.joint_speed_deg) * 0.5
        self.monitor = RequirementsMonitor(cfg, self.geom)
        # What a planned path keeps above the monitor's floor: the tracking of the executed
        # path (half the monitor's slack below the step's start).
        self.track_margin = 0.5 * self.monitor.start_slack
        self.phase = Phase.INIT
        self.step_name = "init"
        self.outcome: str | None = None
        self.reason = ""
        self.grippers = (False, False)
        self.grasp_cfg: GraspConfig | None = None
        self.payload: Payload | None = None
        self._pending: list[Event] = []
        self._steps: list[Step] = []
        self._current: Step | None = None
        self._maneuver: Maneuver | None = None
        self._resume_phase: Phase | None = None
        self._grasp_obj_body: np.ndarray | None = None  # rod pose in C_B at grasp
        self._hold_pose: Pose | None = None  # where HOLD / ABORT / DONE keep the robot

    # -- public API -----------------------------------------------------------
    @property
    def maneuver(self) -> Maneuver | None:
        """The elementary maneuver under way (None between steps and after the end)."""
        return self._maneuver

    def start(self, t: float, state: RobotState) -> None:
        if self.phase is not Phase.INIT:
            return
        self._transition(t, Phase.P1_ALIGNMENT, Reason.START, "alignment")
        self._plan_alignment(t, state)

    def abort(self, t: float, reason: Reason | str = Reason.OPERATOR_ABORT, detail: str = "") -> None:
        """End the mission now. `reason` is a Reason, or the typed reason of a stage outside
        control (a safety trip: "drive_fault", "estop_operator", ...), which becomes the
        mission's reason as it is."""
        if self.phase in (Phase.DONE, Phase.ABORT):
            return
        self.outcome = "infeasible" if reason in (Reason.INFEASIBLE, Reason.NO_GRASP_CONFIGURATION,
                                                  Reason.NO_SAFE_PATH) else "aborted"
        text = reason.value if isinstance(reason, Reason) else str(reason)
        self._transition(t, Phase.ABORT, reason, detail or text)
        self._steps.clear()
        self._current = None

    def hold(self, t: float) -> None:
        if self.phase in (Phase.DONE, Phase.ABORT, Phase.HOLD, Phase.INIT):
            return
        self._resume_phase = self.phase
        self._transition(t, Phase.HOLD, Reason.OPERATOR_HOLD, "hold")

    def resume(self, t: float, state: RobotState) -> None:
        if self.phase is not Phase.HOLD or self._resume_phase is None:
            return
        self._transition(t, self._resume_phase, Reason.RESUME, "resume")
        if self._current is not None:  # rebuild the interrupted step from here
            self._maneuver = self._current.build(t, state)

    def status(self) -> SupervisorStatus:
        return SupervisorStatus(self.phase, self.step_name, self.outcome, self.reason, self.grippers)

    def setpoint(self, t: float, state: RobotState) -> Setpoint:
        """Reference for the control law at time t (called at the joint-loop rate)."""
        if self._maneuver is None or self.phase in (Phase.HOLD, Phase.ABORT, Phase.DONE):
            if self._hold_pose is None:
                self._hold_pose = self._pose_now(state)
            p = self._hold_pose
            return Setpoint(joints=p.joints, centroid=p.centroid, theta0=p.theta0)
        return self._maneuver.setpoint(t, state)

    @property
    def before_grasp(self) -> bool:
        """No grasp planned yet: the rod is free, requirement (a) applies (also on hold or
        after an abort, while the base stops)."""
        return self._grasp_obj_body is None

    def step(self, t: float, state: RobotState, grippers: GripperState | None = None) -> SupervisorStatus:
        """One supervisor tick: monitor requirements (a)-(c), advance the plan."""
        if self.phase in (Phase.INIT, Phase.HOLD, Phase.ABORT, Phase.DONE):
            if self.phase in (Phase.HOLD, Phase.ABORT) and self.before_grasp:
                self.monitor.watch(t, state)  # the base may still be moving toward the rod
            return self._status_with_events()
        self._hold_pose = None
        verdict = self.monitor.check(t, self.phase, self.step_name, state)
        if verdict is not None:
            self.abort(t, verdict[0], verdict[1])
            return self._status_with_events()
        m = self._maneuver
        if m is None:
            self._next_step(t, state)
            return self._status_with_events()
        if self.step_name == "approach":
            self._check_contact(t, state)
            return self._status_with_events()
        if m.timed_out(t):
            self.abort(t, Reason.TIMEOUT, f"{self.step_name} did not settle within {m.timeout:g} s")
            return self._status_with_events()
        cen = state.q[5:7] + rot(state.q[4]) @ self.c_body
        cen_v = state.qd[5:7] + state.qd[4] * (rot(state.q[4]) @ np.array([-self.c_body[1], self.c_body[0]]))
        if m.profile_done(t) and m.settled(state, cen, cen_v) and self._grippers_ready(grippers):
            self._next_step(t, state)
        return self._status_with_events()

    # -- planning -------------------------------------------------------------
    def _pose_now(self, state: RobotState) -> Pose:
        q = state.q
        return Pose(q[5:7] + rot(q[4]) @ self.c_body, float(q[4]), q[:4].copy())

    def _plan_alignment(self, t: float, state: RobotState) -> None:
        cfg = self.cfg
        plan = plan_retreat(self.geom, state.q, state.object_pose, cfg.control.eps_A, self.layer)
        self._event(t, "plan", f"retreat case {plan.case}: {plan.reason}",
                    {"case": plan.case, "direction": list(map(float, plan.direction)),
                     "distance": float(plan.distance), "feasible": plan.feasible})
        if not plan.feasible:
            self.abort(t, Reason.INFEASIBLE, plan.reason)
            return
        grasp = self._grasp_configuration(state)
        if grasp is None:
            self.abort(t, Reason.NO_GRASP_CONFIGURATION, "no grasp configuration inside C2")
            return
        self.grasp_cfg = grasp
        steps: list[Step] = []
        for i, js in enumerate(plan.joint_targets):
            steps.append(Step(Phase.P1_ALIGNMENT, f"retreat_joints_{i}", self._joint_move_builder(np.asarray(js))))
        if plan.distance > 0.0:
            d = np.asarray(plan.direction, float) * float(plan.distance)
            steps.append(Step(Phase.P1_ALIGNMENT, "retreat",
                              lambda t0, s, d=d: self._translate(t0, s, "retreat", self._pose_now(s).centroid + d)))
        steps.append(Step(Phase.P1_ALIGNMENT, "rotate", self._build_align_rotation))
        steps.append(Step(Phase.P1_ALIGNMENT, "translate", self._build_pre_approach_path))
        steps.append(Step(Phase.P1_ALIGNMENT, "preset", self._build_preset))
        steps.append(Step(Phase.P2_ACQUISITION, "approach", self._build_approach))
        self._steps = steps

    def _grasp_configuration(self, state: RobotState) -> GraspConfig | None:
        cfg = self.cfg
        return grasp_configuration(
            self.params, self._grip_spacing(state), cfg.object.length, self._grasp_admissible,
            cfg.base.link_radius, self.layer, math.radians(1.0), cfg.grippers.length)

    def _grasp_admissible(self, joints: np.ndarray) -> bool:
        """C2, and the arms (ii) the monitor's floor plus the tracking margin apart: the
        approach is checked against the layer with the arms in this configuration."""
        q = np.concatenate((joints, [0.0, 0.0, 0.0]))
        return (self.geom.arm_admissible(q, self.layer)
                and self.geom.self_clearances(q)[0] >= self.layer + self.track_margin)

    def _grip_spacing(self, state: RobotState) -> float:
        g = self.geom.grip_points(state.object_pose)
        return float(np.linalg.norm(g[1] - g[0]))

    def _aligned_theta(self, state: RobotState) -> float:
        n_o = self.geom.approach_direction(state.object_pose)
        # e_y = (−sin θ0, cos θ0) = n_o
        return math.atan2(n_o[1], n_o[0]) - math.pi / 2

    def _goal(self, state: RobotState) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
        """Centroid and heading at which both end-effectors sit on their gripping points.

        Returns (centroid, θ0, n_o, velocity of that goal point).
        """
        g = self.geom.grip_points(state.object_pose)
        n_o = self.geom.approach_direction(state.object_pose)
        th = math.atan2(n_o[1], n_o[0]) - math.pi / 2
        R = rot(th)
        ex = R[:, 0]
        g1, g2 = (g[0], g[1]) if (g[1] - g[0]) @ ex > 0 else (g[1], g[0])
        e = self.grasp_cfg.ee_body
        # Least-squares O from both points (they are s apart in both frames).
        O = 0.5 * ((g1 - R @ e[0]) + (g2 - R @ e[1]))
        c = O + R @ self.c_body
        ov = np.asarray(state.object_vel, float)
        r = c - np.asarray(state.object_pose[:2], float)
        vel = ov[:2] + ov[2] * np.array([-r[1], r[0]])
        return c, th, n_o, vel

    def _translate(self, t0: float, state: RobotState, name: str, goal: np.ndarray,
                   start: Pose | None = None) -> Translate:
        start = start or self._pose_now(state)
        return Translate(name, start, t0, goal=np.asarray(goal, float), v_max=self.v_max, a_max=self.a_max)

    def _joint_move_builder(self, goal: np.ndarray) -> Callable[[float, RobotState], Maneuver]:
        def build(t0: float, state: RobotState) -> Maneuver:
            return JointMove("joints", self._pose_now(state), t0, goal_joints=np.asarray(goal, float),
                             rate_max=self.joint_rate, acc_max=self.joint_rate)
        return build

    def _build_preset(self, t0: float, state: RobotState) -> Maneuver:
        """Arm preset (base held) where Γ is ε_A clear of the rod. A rod that
        drifted closer since the plan first sends the robot straight back along
        −n_o by the shortfall; the preset follows from there."""
        disc = self.geom.swept_region(state.q, self.layer)
        dist = disc.distance(self.geom.object_polygon(state.object_pose))
        gap = dist - self.cfg.control.eps_A
        n_o = self.geom.approach_direction(state.object_pose)
        closing = max(0.0, -float(np.asarray(state.object_vel[:2]) @ n_o))  # rod drifting toward us
        preset = self._preset(t0, state)
        need = closing * preset.duration  # what the rod covers while the arms move
        if gap < need - 0.002:
            # back by the shortfall plus what the rod covers during this move (~10 s)
            back = self._pose_now(state).centroid + (gap - need - closing * 10.0 - 0.01) * n_o
            if self._footprint_on_table(state.q, back):
                self._steps.insert(0, Step(Phase.P1_ALIGNMENT, "preset", self._build_preset))
                return self._translate(t0, state, "standoff", back)
            # No room to back off. The preset goes ahead while Γ, with its boundary layer, stays
            # clear of the rod for the whole move (requirement (a)); only ε_A's margin is spent.
            if dist - need < 0.002:
                self.abort(t0, Reason.NO_SAFE_PATH, "the rod drifts into Γ during the arm preset and the "
                                                    "table leaves no room to back off")
                return Hold("abort", self._pose_now(state), t0)
        if not self._joint_path_clear(state.q, self.grasp_cfg.joints):
            self.abort(t0, Reason.NO_SAFE_PATH, "the arm preset's straight line in joint space brings the "
                                                "arms closer to each other or to the base than the layer")
            return Hold("abort", self._pose_now(state), t0)
        return preset

    def _joint_path_clear(self, q: np.ndarray, goal: np.ndarray) -> bool:
        """(ii) arm-arm and (iii) link-base along a JointMove from q's joints to `goal` (base
        held), at the monitor's floor for the move plus the tracking margin. Robot-object is
        Γ's: the preset starts with Γ clear of the rod."""
        q = np.asarray(q, float).copy()
        j0 = q[:4].copy()
        d = np.asarray(goal, float) - j0
        length = float(np.max(np.abs(d)))
        if length == 0.0:
            return True
        u = d / length  # JointMove's direction: the largest joint step is the path parameter
        p = self.params
        # How fast any point moves per unit of the parameter: a joint turns every member out
        # to the arm's tip (link 1 moves link 2 too); two arms' points approach at both speeds.
        lip = (p.l1 + p.l2) * abs(u[0]) + p.l2 * abs(u[1]) + (p.l1p + p.l2p) * abs(u[2]) + p.l2p * abs(u[3])

        def clearance(s: float) -> float:
            q[:4] = j0 + s * u
            aa, lb = self.geom.self_clearances(q)
            return min(aa, *lb)

        return self._clear_along(clearance, length, lip)

    def _clear_along(self, clearance: Callable[[float], float], length: float, lipschitz: float) -> bool:
        """Whether `clearance(s)`, s in [0, length], stays at or above the monitor's floor for
        a step starting at `clearance(0)`, plus the tracking margin. Exact, not sampled: a
        clearance that changes at most `lipschitz` per unit of s cannot fall below the floor
        within (c − floor) / lipschitz of a point c clear, so the march steps by that."""
        c = clearance(0.0)
        floor = self.monitor.step_floor(c) + self.track_margin
        s, eps = 0.0, 1e-4  # m: closer to the floor than this cannot be certified
        while True:
            if c < floor + eps:
                return False
            if s >= length:
                return True
            s = min(length, s + (c - floor) / lipschitz)
            c = clearance(s)

    def _preset(self, t0: float, state: RobotState) -> Maneuver:
        """The arm preset from the present joints to the grasp configuration's."""
        return self._joint_move_builder(self.grasp_cfg.joints)(t0, state)

    def _build_align_rotation(self, t0: float, state: RobotState) -> Maneuver:
        """The rotation in place to n_R = n_o, re-checked against the rod as the preset is: the
        disc the locked robot sweeps, with its layer, must stay ε_A clear of the rod for the
        rotation's duration at the rod's closing speed. A rod that drifted closer since the
        retreat first sends the robot straight away from it by the shortfall."""
        start = self._pose_now(state)
        rotate = Rotate("rotate", start, t0, goal_theta=self._aligned_theta(state),
                        rate_max=self.rate_max, acc_max=self.alpha_max)
        rod = self.geom.object_polygon(state.object_pose)
        disc = Disc((float(start.centroid[0]), float(start.centroid[1])),
                    self.geom.locked_radius(state.q, self.layer))
        dist = disc.distance(rod)
        near = np.array(nearest_points(rod, Point(*start.centroid))[0].coords[0])
        away = (start.centroid - near) / max(float(np.linalg.norm(start.centroid - near)), 1e-9)
        closing = max(0.0, float(np.asarray(state.object_vel[:2]) @ away))  # rod drifting toward us
        need = closing * rotate.duration
        gap = dist - self.cfg.control.eps_A
        if gap >= need - 0.002:
            return rotate
        back = start.centroid + (need - gap + closing * 10.0 + 0.01) * away
        if self._footprint_on_table(state.q, back):
            self._steps.insert(0, Step(Phase.P1_ALIGNMENT, "rotate", self._build_align_rotation))
            return self._translate(t0, state, "standoff", back)
        if dist - need < 0.002:
            self.abort(t0, Reason.NO_SAFE_PATH, "the rod drifts into the disc the alignment rotation sweeps "
                                                "and the table leaves no room to back off")
            return Hold("abort", start, t0)
        return rotate

    def _pre_approach(self, state: RobotState) -> tuple[np.ndarray, float]:
        """Centroid of the pre-approach point and the approach length.

        Far enough back along n_o that Γ lies wholly on the robot's side of the
        gripping face, ε_A clear: there the arm preset is collision-free and the
        lateral translation cannot meet the object.
        """
        c_goal, th, n_o, _ = self._goal(state)
        g = self.geom.grip_points(state.object_pose)
        radius = self.geom.swept_radius(self.layer)
        face = float(np.min(g @ n_o))
        back = radius + self.cfg.control.eps_A - (face - c_goal @ n_o)
        # Extra standoff: the approach starts with some run-up.
        back = max(back, 0.0) + self.cfg.control.approach_standoff
        return c_goal - back * n_o, back

    def alignment_legs(self, state: RobotState) -> list[np.ndarray] | None:
        """Straight legs (heading held, joints locked) to the pre-approach point, or None.

        Tried in order: along n_o then lateral; lateral then along; and, when the
        robot is on the far side of the rod, a detour: sideways clear of the
        rod's band, along past it, and back. The first whose sampled sweep keeps
        the boundary layer and whose legs stay on the table is used.
        """
        c_pre, _ = self._pre_approach(state)
        n_o = self.geom.approach_direction(state.object_pose)
        lat = np.array([n_o[1], -n_o[0]])
        c = self._pose_now(state).centroid
        candidates = [[c + ((c_pre - c) @ n_o) * n_o, c_pre], [c + ((c_pre - c) @ lat) * lat, c_pre]]
        mid = np.mean(self.geom.grip_points(state.object_pose), axis=0)
        # Sideways far enough that the robot's own lateral extent (locked joints,
        # present heading) clears the rod's band along n_o by the layer and ε_A.
        q = state.q
        pts = np.vstack((self.geom.base_vertices(q), self.geom.model.joint_points(q))) - c
        lat_ext = pts @ lat
        clear = 0.5 * self.cfg.object.length + self.layer + self.cfg.control.eps_A + self.geom.joint_radius
        for side in sorted((1.0, -1.0), key=lambda sd: -sd * ((c - mid) @ lat)):
            offset = clear - lat_ext.min() if side > 0 else -clear - lat_ext.max()
            p1 = c + (offset - (c - mid) @ lat) * lat
            p2 = p1 + ((c_pre - p1) @ n_o) * n_o
            candidates.append([p1, p2, c_pre])
        for legs in candidates:
            pts = [c, *legs]
            # Translations keep the heading, so the footprint (not the rotation
            # disc) must stay on the table; the table's allowed area is convex,
            # so checking the corners of the path is enough.
            if all(self._footprint_on_table(state.q, p) for p in pts) and self._path_clear(state, pts):
                return legs
        return None

    def alignment_feasible(self, q_after_retreat: np.ndarray, object_pose: np.ndarray) -> bool:
        """Whether P1 finds its straight-line legs after the retreat and the alignment
        rotation (for scenario draws: a feasible scenario is one the plan can fly)."""
        st = RobotState(t=0.0, q=np.asarray(q_after_retreat, float), qd=np.zeros(7),
                        object_pose=np.asarray(object_pose, float), object_vel=np.zeros(3))
        if self.grasp_cfg is None:
            self.grasp_cfg = self._grasp_configuration(st)
            if self.grasp_cfg is None:
                return False
        q = st.q.copy()
        c = q[5:7] + rot(q[4]) @ self.c_body
        q[4] = self._aligned_theta(st)
        q[5:7] = c - rot(q[4]) @ self.c_body
        return self.alignment_legs(RobotState(0.0, q, st.qd, st.object_pose, st.object_vel)) is not None

    def _build_pre_approach_path(self, t0: float, state: RobotState) -> Maneuver:
        start = self._pose_now(state)
        legs = self.alignment_legs(state)
        if legs is None:
            self.abort(t0, Reason.NO_SAFE_PATH, "no collision-free straight-line path to the pre-approach point")
            return Hold("abort", start, t0)
        for i, goal in enumerate(legs[1:-1]):
            self._steps.insert(i, Step(Phase.P1_ALIGNMENT, f"translate_{i + 2}",
                                       lambda t1, s, g=goal: self._translate(t1, s, "translate", g)))
        # Every candidate has two legs or more; the last aims at where the pre-approach point
        # is by then.
        self._steps.insert(len(legs) - 2, Step(Phase.P1_ALIGNMENT, f"translate_{len(legs)}", self._build_last_leg))
        return self._translate(t0, state, "translate", legs[0], start)

    def _build_last_leg(self, t0: float, state: RobotState) -> Maneuver:
        """The leg onto the pre-approach point, led by the rod's drift over the leg and the
        preset: on its air bearing the rod keeps moving (a table tilt of 5 µrad brings it to
        4 mm/s within a long alignment), and a robot that stops where the point was when the
        leg began finds Γ inside ε_A of the rod (9 cm closer after a 23 s leg in one random scenario).
        Led as far as the table allows, and not at all where the led path is not clear."""
        c_pre = self._pre_approach(state)[0]
        vel = self._goal(state)[3]
        preset = self._preset(t0, state).duration
        goal = c_pre
        for _ in range(2):  # the lead changes the leg's length, so its duration: once more
            goal = c_pre + vel * (self._translate(t0, state, "translate", goal).duration + preset)
        lead = goal - c_pre
        lo, hi = 0.0, 1.0
        if not self._footprint_on_table(state.q, goal):
            for _ in range(10):  # the largest fraction of the lead that keeps the robot on the table
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if self._footprint_on_table(state.q, c_pre + mid * lead) else (lo, mid)
            goal = c_pre + lo * lead
        led = bool(np.any(goal != c_pre))  # an unled goal's path is the one planned
        if led and not self._path_clear(state, [self._pose_now(state).centroid, goal]):
            goal = c_pre
        return self._translate(t0, state, "translate", goal)

    def _path_clear(self, state: RobotState, points: list[np.ndarray]) -> bool:
        """Every leg (a translation, heading and joints held) keeps the monitor's floor for
        that step plus the tracking margin (`_clear_along`: a translation moves every point
        by the distance covered, so the clearance changes at most 1 m per m)."""
        q = state.q.copy()
        for a, b in zip(points[:-1], points[1:], strict=False):
            length = float(np.linalg.norm(b - a))
            u = (b - a) / length if length > 0 else np.zeros(2)

            def clearance(s: float, a=a, u=u) -> float:
                q[5:7] = a + s * u - rot(q[4]) @ self.c_body
                return self.geom.clearances(q, state.object_pose, 0.0).min

            if not self._clear_along(clearance, length, 1.0):
                return False
        return True

    def _build_approach(self, t0: float, state: RobotState) -> Maneuver:
        c_goal, _, n_o, _ = self._goal(state)
        start = self._pose_now(state)
        dist = float((c_goal - start.centroid) @ n_o)
        self.monitor.begin_approach(t0, state)
        return ApproachObject("approach", start, t0, goal_fn=self._goal, distance=max(dist, 0.0),
                              v_cruise=min(0.02, self.v_max), v_end=0.6 * self.cfg.limits.approach_speed,
                              a_max=0.5 * self.a_max, creep=0.012)

    def _check_contact(self, t: float, state: RobotState) -> None:
        m = self._maneuver
        err = self.monitor.grip_errors(state)
        trigger = min(0.0015, self.cfg.control.grasp_tolerance)
        if max(err) <= trigger or (m.profile_done(t) and max(err) <= self.cfg.control.grasp_tolerance):
            self._event(t, "grasp", f"contact: errors {err[0] * 1e3:.2f}, {err[1] * 1e3:.2f} mm",
                        {"errors_m": [float(e) for e in err]})
            self._transition(t, Phase.P3_TASK, Reason.CONTACT, "grasp")
            self._plan_task(t, state)
            self._next_step(t, state)
        elif m.timed_out(t):
            self.abort(t, Reason.TIMEOUT, "approach did not reach the gripping points")

    def _plan_task(self, t: float, state: RobotState) -> None:
        obj = np.asarray(state.object_pose, float)
        q = state.q
        self._grasp_obj_body = np.concatenate((table_to_body((q[5], q[6], q[4]), obj[:2]),
                                               [wrap(obj[2] - q[4])]))
        o = self.cfg.object
        self.payload = Payload(o.mass, o.inertia, self._grasp_obj_body[:2].copy())
        close_time = self.cfg.grippers.close_time
        # While the grippers close or open the step waits on them, not on a tight
        # settle: the closed chain through the rod shifts the locked joints by a
        # fraction of a degree when it forms and when it is released.
        loose = Tolerances(position=0.005, speed=0.005, angle=math.radians(0.5), rate=math.radians(1.0),
                           joint=math.radians(2.0), joint_rate=math.radians(10.0))

        def gripper_hold(name: str) -> Callable[[float, RobotState], Maneuver]:
            return lambda t0, s: Hold(name, self._pose_now(s), t0, tol=loose, dwell=close_time, timeout=5.0)

        steps = [Step(Phase.P3_TASK, "grasp", gripper_hold("grasp"), grippers=(True, True), wait_grippers="holding")]
        steps += self._carry_steps(state)
        steps.append(Step(Phase.P3_TASK, "release", gripper_hold("release"), grippers=(False, False),
                          wait_grippers="open"))
        steps.append(Step(Phase.P3_TASK, "back_away", self._build_back_away))
        self._steps = steps

    def _carry_steps(self, state: RobotState) -> list[Step]:
        """Rotate and translate the composite; the order keeps it on the table."""
        ob = self._grasp_obj_body
        th_goal = wrap(self.target[2] - ob[2])
        R = rot(th_goal)
        O_goal = self.target[:2] - R @ ob[:2]
        c_goal = O_goal + R @ self.c_body
        c_now = self._pose_now(state).centroid
        reach = self._composite_radius()
        order = "rotate_first"
        if not self._disc_on_table(c_now, reach) and self._disc_on_table(c_goal, reach):
            order = "translate_first"
        tol = Tolerances(position=0.001, speed=0.001, angle=math.radians(0.05))

        def rotate(t0: float, s: RobotState) -> Maneuver:
            m = Rotate("carry_rotate", self._pose_now(s), t0, goal_theta=th_goal,
                       rate_max=self.rate_max * 0.5, acc_max=self.alpha_max * 0.5)
            m.tol = tol
            return m

        def translate(t0: float, s: RobotState) -> Maneuver:
            # Rotation in place keeps the centroid, so either order ends at
            # (c_goal, th_goal): the rod on the target.
            m = self._translate(t0, s, "carry_translate", c_goal)
            m.tol = tol
            return m

        steps = [Step(Phase.P3_TASK, "carry_rotate", rotate), Step(Phase.P3_TASK, "carry_translate", translate)]
        return steps if order == "rotate_first" else steps[::-1]

    def _composite_radius(self) -> float:
        ob = self._grasp_obj_body
        o = self.cfg.object
        rod = np.hypot(o.length / 2, o.width / 2) + np.linalg.norm(ob[:2] - self.c_body)
        return max(self.geom.swept_radius(0.0), rod)

    def _footprint_on_table(self, q: np.ndarray, centroid: np.ndarray) -> bool:
        """The robot (locked joints, present heading) with its centroid at `centroid`
        stays inside the table minus the keep-out margin."""
        q = q.copy()
        q[5:7] = centroid - rot(q[4]) @ self.c_body
        pts = np.vstack((self.geom.base_vertices(q), self.geom.model.joint_points(q)))
        keep = self.cfg.table.keep_out + self.geom.joint_radius
        hx, hy = self.cfg.table.size[0] / 2 - keep, self.cfg.table.size[1] / 2 - keep
        return bool(np.all(np.abs(pts[:, 0]) <= hx) and np.all(np.abs(pts[:, 1]) <= hy))

    def _disc_on_table(self, c: np.ndarray, r: float) -> bool:
        keep = self.cfg.table.keep_out
        hx, hy = self.cfg.table.size[0] / 2 - keep, self.cfg.table.size[1] / 2 - keep
        return bool(abs(c[0]) + r <= hx and abs(c[1]) + r <= hy)

    def _build_back_away(self, t0: float, state: RobotState) -> Maneuver:
        start = self._pose_now(state)
        n_r = unit(start.theta0 + math.pi / 2)
        return self._translate(t0, state, "back_away", start.centroid - 0.20 * n_r, start)

    # -- plan execution -------------------------------------------------------
    def _grippers_ready(self, g: GripperState | None) -> bool:
        if self._current is None or self._current.wait_grippers is None:
            return True
        if g is None:
            return False
        if self._current.wait_grippers == "holding":
            return all(g.holding)
        return not any(g.closed)

    def _next_step(self, t: float, state: RobotState) -> None:
        prev = self._current
        if prev is not None and prev.wait_grippers == "holding":
            self._event(t, "grasp", "both grippers holding", {})
            self._transition(t, Phase.P3_TASK, Reason.GRASPED, "grasped")
        if prev is not None and prev.name == "release":
            self._transition(t, Phase.P3_TASK, Reason.PLACED, "released")
        if self.phase is Phase.ABORT:
            return
        if not self._steps:
            self._current = self._maneuver = None
            self.outcome = "placed"
            self._transition(t, Phase.DONE, Reason.BACKED_AWAY, "done")
            return
        step = self._steps.pop(0)
        self._current = step
        if step.phase is not self.phase:
            reason = Reason.ALIGNED if step.phase is Phase.P2_ACQUISITION else Reason.STEP_DONE
            self._transition(t, step.phase, reason, step.name)
        if step.grippers is not None:
            self.grippers = step.grippers
        self._maneuver = step.build(t, state)
        if self.phase is Phase.ABORT:  # the builder found no safe way
            self._maneuver = None
            return
        self.step_name = step.name
        self._event(t, "step", step.name, {"phase": step.phase.value, "duration_s": float(self._maneuver.duration)})
        if step.name == "release":
            self.payload = None

    def _transition(self, t: float, phase: Phase, reason: Reason | str, detail: str) -> None:
        old = self.phase
        self.phase = phase
        self.reason = reason.value if isinstance(reason, Reason) else str(reason)
        self._event(t, "phase", self.reason, {"from": old.value, "to": phase.value, "detail": detail})

    def _event(self, t: float, kind: str, reason: str, detail: dict) -> None:
        self._pending.append(Event(t, kind, reason, detail))

    def _status_with_events(self) -> SupervisorStatus:
        """Status with every event since the last tick (also those of start/abort)."""
        s = self.status()
        s.events, self._pending = self._pending, []
        return s
