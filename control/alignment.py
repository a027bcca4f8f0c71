"""P1 alignment and the P2 approach as steps (§4.1): the retreat's joint moves and straight
line (control/retreat.py), the rotation in place to n_R = n_o, the straight legs to the
pre-approach point, the arm preset to the grasp configuration with the base held, and the
straight-line approach along n_o.

The rod drifts on its own air bearing, so the rotation and the preset are re-checked
against it when they start: the disc (or Γ) they sweep, with its boundary layer, must stay
ε_A clear of the rod for the move's duration at the rod's closing speed, short by at most
`control.drift.tolerance`. A rod that closed in further first sends the robot straight
away by the shortfall, plus what the rod closes in `control.drift.lookahead` seconds and
`control.drift.margin`; where the table leaves no room to back off, the move goes ahead
only while the layer itself stays clear (requirement (a)), else the plan aborts.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from shapely.geometry import Point
from shapely.ops import nearest_points

from testbed.config import TestbedConfig
from testbed.control.grasp_goal import GraspGoal
from testbed.control.maneuvers import ApproachObject, Hold, Maneuver
from testbed.control.monitor import RequirementsMonitor
from testbed.control.path_clearance import PathClearance
from testbed.control.phases import Phase, Reason
from testbed.control.plan_moves import PlanMoves
from testbed.control.retreat import RetreatPlan
from testbed.control.steps import Step, StepQueue
from testbed.messages import RobotState
from testbed.model.geometry import Disc, RobotGeometry

Abort = Callable[[float, Reason, str], None]


class AlignmentPlanner:
    """The steps of P1 and P2 and their builders; a builder that finds no safe way calls
    `abort` and returns a Hold."""

    def __init__(self, cfg: TestbedConfig, geometry: RobotGeometry, moves: PlanMoves, clearance: PathClearance,
                 goal: GraspGoal, monitor: RequirementsMonitor, queue: StepQueue, abort: Abort):
        self.cfg = cfg
        self.geom = geometry
        self.moves = moves
        self.clearance = clearance
        self.goal = goal
        self.monitor = monitor
        self.queue = queue
        self.abort = abort
        self.layer = cfg.control.boundary_layer
        self.eps_A = cfg.control.eps_A
        self.drift = cfg.control.drift
        self.approach_tuning = cfg.control.approach

    def steps(self, plan: RetreatPlan) -> list[Step]:
        """P1 after the retreat `plan`, then P2's approach."""
        steps: list[Step] = []
        for i, js in enumerate(plan.joint_targets):
            steps.append(Step(Phase.P1_ALIGNMENT, f"retreat_joints_{i}", self.moves.joint_move(np.asarray(js))))
        if plan.distance > 0.0:
            d = np.asarray(plan.direction, float) * float(plan.distance)
            steps.append(Step(Phase.P1_ALIGNMENT, "retreat", lambda t0, s, d=d: self.moves.translate(
                t0, s, "retreat", self.moves.pose_now(s).centroid + d)))
        steps.append(Step(Phase.P1_ALIGNMENT, "rotate", self.rotation))
        steps.append(Step(Phase.P1_ALIGNMENT, "translate", self.pre_approach_path))
        steps.append(Step(Phase.P1_ALIGNMENT, "preset", self.preset))
        steps.append(Step(Phase.P2_ACQUISITION, "approach", self.approach))
        return steps

    # -- the straight legs to the pre-approach point ----------------------------------------
    def legs(self, state: RobotState) -> list[np.ndarray] | None:
        """Straight legs (heading held, joints locked) to the pre-approach point, or None.

        Tried in order: along n_o then lateral; lateral then along; and, when the
        robot is on the far side of the rod, a detour: sideways clear of the
        rod's band, along past it, and back. The first whose sampled sweep keeps
        the boundary layer and whose legs stay on the table is used.
        """
        c_pre, _ = self.goal.pre_approach(state)
        n_o = self.geom.approach_direction(state.object_pose)
        lat = np.array([n_o[1], -n_o[0]])
        c = self.moves.pose_now(state).centroid
        candidates = [[c + ((c_pre - c) @ n_o) * n_o, c_pre], [c + ((c_pre - c) @ lat) * lat, c_pre]]
        mid = np.mean(self.geom.grip_points(state.object_pose), axis=0)
        # Sideways far enough that the robot's own lateral extent (locked joints,
        # present heading) clears the rod's band along n_o by the layer and ε_A.
        q = state.q
        pts = np.vstack((self.geom.base_vertices(q), self.geom.model.joint_points(q))) - c
        lat_ext = pts @ lat
        clear = 0.5 * self.cfg.object.length + self.layer + self.eps_A + self.geom.joint_radius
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
            if all(self.clearance.footprint_on_table(state.q, p) for p in pts) and \
                    self.clearance.path_clear(state, pts):
                return legs
        return None

    def pre_approach_path(self, t0: float, state: RobotState) -> Maneuver:
        start = self.moves.pose_now(state)
        legs = self.legs(state)
        if legs is None:
            self.abort(t0, Reason.NO_SAFE_PATH, "no collision-free straight-line path to the pre-approach point")
            return Hold("abort", start, t0)
        for i, goal in enumerate(legs[1:-1]):
            self.queue.insert(i, Step(Phase.P1_ALIGNMENT, f"translate_{i + 2}",
                                      lambda t1, s, g=goal: self.moves.translate(t1, s, "translate", g)))
        # Every candidate has two legs or more; the last aims at where the pre-approach point
        # is by then.
        self.queue.insert(len(legs) - 2, Step(Phase.P1_ALIGNMENT, f"translate_{len(legs)}", self.last_leg))
        return self.moves.translate(t0, state, "translate", legs[0], start)

    def last_leg(self, t0: float, state: RobotState) -> Maneuver:
        """The leg onto the pre-approach point, led by the rod's drift over the leg and the
        preset: on its air bearing the rod keeps moving (a table tilt of 5 µrad brings it to
        4 mm/s within a long alignment), and a robot that stops where the point was when the
        leg began finds Γ inside ε_A of the rod (9 cm closer after a 23 s leg in one random scenario).
        Led as far as the table allows, and not at all where the led path is not clear."""
        c_pre = self.goal.pre_approach(state)[0]
        vel = self.goal.goal(state)[3]
        preset = self.preset_move(t0, state).duration
        goal = c_pre
        for _ in range(2):  # the lead changes the leg's length, so its duration: once more
            goal = c_pre + vel * (self.moves.translate(t0, state, "translate", goal).duration + preset)
        lead = goal - c_pre
        lo, hi = 0.0, 1.0
        on_table = self.clearance.footprint_on_table
        if not on_table(state.q, goal):
            for _ in range(10):  # the largest fraction of the lead that keeps the robot on the table
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if on_table(state.q, c_pre + mid * lead) else (lo, mid)
            goal = c_pre + lo * lead
        led = bool(np.any(goal != c_pre))  # an unled goal's path is the one planned
        if led and not self.clearance.path_clear(state, [self.moves.pose_now(state).centroid, goal]):
            goal = c_pre
        return self.moves.translate(t0, state, "translate", goal)

    # -- the moves re-checked against the rod's drift ---------------------------------------
    def rotation(self, t0: float, state: RobotState) -> Maneuver:
        """The rotation in place to n_R = n_o: the disc the locked robot sweeps, with its
        layer, against the rod closing in (the module's docstring)."""
        start = self.moves.pose_now(state)
        rotate = self.moves.rotate("rotate", start, t0, self.goal.aligned_theta(state))
        rod = self.geom.object_polygon(state.object_pose)
        disc = Disc((float(start.centroid[0]), float(start.centroid[1])),
                    self.geom.locked_radius(state.q, self.layer))
        dist = disc.distance(rod)
        near = np.array(nearest_points(rod, Point(*start.centroid))[0].coords[0])
        away = (start.centroid - near) / max(float(np.linalg.norm(start.centroid - near)), 1e-9)
        closing = max(0.0, float(np.asarray(state.object_vel[:2]) @ away))  # rod drifting toward us
        need = closing * rotate.duration
        gap = dist - self.eps_A
        dr = self.drift
        if gap >= need - dr.tolerance:
            return rotate
        back = start.centroid + (need - gap + closing * dr.lookahead + dr.margin) * away
        first = self._back_off(t0, state, back, Step(Phase.P1_ALIGNMENT, "rotate", self.rotation), dist - need,
                               "the disc the alignment rotation sweeps")
        return rotate if first is None else first

    def preset_move(self, t0: float, state: RobotState) -> Maneuver:
        """The arm preset from the present joints to the grasp configuration's."""
        return self.moves.joint_move(self.goal.config.joints)(t0, state)

    def preset(self, t0: float, state: RobotState) -> Maneuver:
        """Arm preset (base held) where Γ is ε_A clear of the rod, against the rod closing in
        (the module's docstring), and along a joint path that keeps the arms apart."""
        disc = self.geom.swept_region(state.q, self.layer)
        dist = disc.distance(self.geom.object_polygon(state.object_pose))
        gap = dist - self.eps_A
        n_o = self.geom.approach_direction(state.object_pose)
        closing = max(0.0, -float(np.asarray(state.object_vel[:2]) @ n_o))  # rod drifting toward us
        preset = self.preset_move(t0, state)
        need = closing * preset.duration  # what the rod covers while the arms move
        dr = self.drift
        if gap < need - dr.tolerance:
            # back by the shortfall plus what the rod covers during this move (lookahead)
            back = self.moves.pose_now(state).centroid + (gap - need - closing * dr.lookahead - dr.margin) * n_o
            first = self._back_off(t0, state, back, Step(Phase.P1_ALIGNMENT, "preset", self.preset), dist - need,
                                   "Γ during the arm preset")
            if first is not None:
                return first
        if not self.clearance.joint_path_clear(state.q, self.goal.config.joints):
            self.abort(t0, Reason.NO_SAFE_PATH, "the arm preset's straight line in joint space brings the "
                                                "arms closer to each other or to the base than the layer")
            return Hold("abort", self.moves.pose_now(state), t0)
        return preset

    def _back_off(self, t0: float, state: RobotState, back: np.ndarray, again: Step, room: float,
                  swept: str) -> Maneuver | None:
        """A move the rod closes in on: a standoff to `back` first, then the move `again`. With no
        room on the table to back off, the move goes ahead (None) while what it sweeps, with its
        boundary layer, stays clear of the rod for the whole move (`room`, requirement (a)):
        only ε_A's margin is spent; else the plan aborts (a Hold)."""
        if self.clearance.footprint_on_table(state.q, back):
            self.queue.insert(0, again)
            return self.moves.translate(t0, state, "standoff", back)
        if room < self.drift.tolerance:
            self.abort(t0, Reason.NO_SAFE_PATH, f"the rod drifts into {swept} and the table leaves no room to back off")
            return Hold("abort", self.moves.pose_now(state), t0)
        return None

    # -- P2 ---------------------------------------------------------------------------------
    def approach(self, t0: float, state: RobotState) -> Maneuver:
        c_goal, _, n_o, _ = self.goal.goal(state)
        start = self.moves.pose_now(state)
        dist = float((c_goal - start.centroid) @ n_o)
        self.monitor.begin_approach(t0, state)
        a = self.approach_tuning
        return ApproachObject("approach", start, t0, goal_fn=self.goal.goal, distance=max(dist, 0.0),
                              v_cruise=min(a.cruise_speed, self.moves.v_max),
                              v_end=a.end_fraction * self.cfg.limits.approach_speed,
                              a_max=a.accel_fraction * self.moves.a_max, creep=a.creep)
