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

The parts: the plan's steps in a queue (control/steps.py), each built lazily from the
state at the moment it starts (control/alignment.py for P1 and P2, control/task_plan.py
for P3), at the speeds of control/plan_moves.py, toward the goals of
control/grasp_goal.py, every path checked by control/path_clearance.py; this module
holds the phases, the transitions, HOLD/resume/ABORT and the contact. Every transition
is an `Event` with a typed `Reason`. The supervisor is a plain object stepped with
explicit times and inputs; it never reads ground truth — the state it gets is whatever
the composition layer feeds it. Its tuning is the config's `[control]`
(docs/configuration.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.alignment import AlignmentPlanner
from testbed.control.grasp import GraspConfig
from testbed.control.grasp_goal import GraspGoal
from testbed.control.laws import Payload, Setpoint
from testbed.control.maneuvers import Maneuver, Pose
from testbed.control.monitor import RequirementsMonitor
from testbed.control.path_clearance import PathClearance
from testbed.control.phases import Phase, Reason
from testbed.control.plan_moves import PlanMoves
from testbed.control.retreat import plan_retreat
from testbed.control.steps import Step, StepQueue
from testbed.control.task_plan import TaskPlanner
from testbed.messages import Event, GripperState, RobotState
from testbed.model import RobotParams, rot
from testbed.model.geometry import RobotGeometry

__all__ = ["Step", "Supervisor", "SupervisorStatus"]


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
        self.layer = cfg.control.boundary_layer
        self.monitor = RequirementsMonitor(cfg, self.geom)
        # What a planned path keeps above the monitor's floor: the tracking of the executed
        # path (a share of the monitor's slack below the step's start).
        self.track_margin = cfg.control.track_margin_share * self.monitor.start_slack
        self.moves = PlanMoves(cfg, params)
        self.clearance = PathClearance(cfg, params, self.geom, self.monitor, self.track_margin)
        self.goal = GraspGoal(cfg, params, self.geom, self.track_margin)
        self.steps = StepQueue()
        self.alignment = AlignmentPlanner(cfg, self.geom, self.moves, self.clearance, self.goal, self.monitor,
                                          self.steps, self.abort)
        self.task = TaskPlanner(cfg, self.geom, self.moves, self.clearance)
        self.phase = Phase.INIT
        self.step_name = "init"
        self.outcome: str | None = None
        self.reason = ""
        self.grippers = (False, False)
        self._pending: list[Event] = []
        self._current: Step | None = None
        self._maneuver: Maneuver | None = None
        self._resume_phase: Phase | None = None
        self._hold_pose: Pose | None = None  # where HOLD / ABORT / DONE keep the robot

    @property
    def grasp_cfg(self) -> GraspConfig | None:
        """The grasp configuration the plan chose (None before the alignment's plan)."""
        return self.goal.config

    @property
    def payload(self) -> Payload | None:
        """The rod as a payload of the control law, from the grasp to the release."""
        return self.task.payload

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
        self.steps.clear()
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
                self._hold_pose = self.moves.pose_now(state)
            p = self._hold_pose
            return Setpoint(joints=p.joints, centroid=p.centroid, theta0=p.theta0)
        return self._maneuver.setpoint(t, state)

    @property
    def before_grasp(self) -> bool:
        """No grasp planned yet: the rod is free, requirement (a) applies (also on hold or
        after an abort, while the base stops)."""
        return self.task.obj_body is None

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

    def alignment_feasible(self, q_after_retreat: np.ndarray, object_pose: np.ndarray) -> bool:
        """Whether P1 finds its straight-line legs after the retreat and the alignment
        rotation (for scenario draws: a feasible scenario is one the plan can fly)."""
        st = RobotState(t=0.0, q=np.asarray(q_after_retreat, float), qd=np.zeros(7),
                        object_pose=np.asarray(object_pose, float), object_vel=np.zeros(3))
        if self.goal.config is None:
            self.goal.config = self.goal.configuration(st)
            if self.goal.config is None:
                return False
        q = st.q.copy()
        c = q[5:7] + rot(q[4]) @ self.c_body
        q[4] = self.goal.aligned_theta(st)
        q[5:7] = c - rot(q[4]) @ self.c_body
        return self.alignment.legs(RobotState(0.0, q, st.qd, st.object_pose, st.object_vel)) is not None

    # -- planning -------------------------------------------------------------
    def _plan_alignment(self, t: float, state: RobotState) -> None:
        cfg = self.cfg
        plan = plan_retreat(self.geom, state.q, state.object_pose, cfg.control.eps_A, self.layer)
        self._event(t, "plan", f"retreat case {plan.case}: {plan.reason}",
                    {"case": plan.case, "direction": list(map(float, plan.direction)),
                     "distance": float(plan.distance), "feasible": plan.feasible})
        if not plan.feasible:
            self.abort(t, Reason.INFEASIBLE, plan.reason)
            return
        grasp = self.goal.configuration(state)
        if grasp is None:
            self.abort(t, Reason.NO_GRASP_CONFIGURATION, "no grasp configuration inside C2")
            return
        self.goal.config = grasp
        self.steps.replace(self.alignment.steps(plan))

    def _check_contact(self, t: float, state: RobotState) -> None:
        m = self._maneuver
        err = self.monitor.grip_errors(state)
        trigger = min(self.cfg.control.approach.contact_trigger, self.cfg.control.grasp_tolerance)
        if max(err) <= trigger or (m.profile_done(t) and max(err) <= self.cfg.control.grasp_tolerance):
            self._event(t, "grasp", f"contact: errors {err[0] * 1e3:.2f}, {err[1] * 1e3:.2f} mm",
                        {"errors_m": [float(e) for e in err]})
            self._transition(t, Phase.P3_TASK, Reason.CONTACT, "grasp")
            self.steps.replace(self.task.plan(state, self.target))
            self._next_step(t, state)
        elif m.timed_out(t):
            self.abort(t, Reason.TIMEOUT, "approach did not reach the gripping points")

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
        if not self.steps:
            self._current = self._maneuver = None
            self.outcome = "placed"
            self._transition(t, Phase.DONE, Reason.BACKED_AWAY, "done")
            return
        step = self.steps.pop()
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
            self.task.payload = None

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
