"""The real-time loop: one loop for the physical testbed and the mock.

Per tick of the joint loop (cfg.rates.joint_loop, 250 Hz), docs/architecture.md §5:

    measurements in (SYNC → TPDOs, gyro, valve board, grippers, e-stop)
    → estimator: predict to the tick time, fuse them (vision in the past)
    → supervisor and base control (50 Hz): phase, maneuver, setpoint, wrench
    → joint torques (computed torque, every tick)
    → safety supervisor: may only remove or limit actuation (docs/architecture.md §7)
    → allocation and modulation of the wrench (valve slots, 10 Hz)
    → commands out (RPDOs + SYNC, valve frame, grippers) → observers.

The loop owns no clock of its own: `io.advance(t_next)` is where time passes
(on the mock, the plant steps in lockstep on the virtual clock; on hardware,
the loop sleeps until the next deadline on the monotonic clock). Tick work
is timed with `wall` (perf_counter by default) into a `TickTimer`: the
histogram and overrun counts are the deadline monitor. `cpu` (the loop
thread's CPU time) splits the overruns: those whose CPU time was over the
budget are the code's; in the others the thread was not running (descheduled,
waiting for the GIL, blocked in a system call). On the mock the wall
time of a tick is reported but does not trip safety (a shared CI machine's
wall time is not the controller's); `tick_load` injects the tick times of a
fault (the overrun storm), which do. On hardware the measured ones do.

Orderly start-up: bus up and drives enabled (`io.start`), then every device
reporting and the estimator initialized from its first consistent vision
fix, then the safety stage armed, then the supervisor starts.

The end of a mission (done, a trip, an abort of the supervisor or the
operator, Ctrl-C, SIGTERM) is one stop path, the safety stage's: control
proposes the stop (`ProposedActuation.stop`), the safety stage brakes the
base through allocation, modulation and its valve filter whatever the phase
(or closes the valves at once for the reasons where a burn must not be
tried), and the loop runs on until the estimate shows the base at rest for
the settle time, or `rest_timeout` after the stop began (a second Ctrl-C
during the stop ends it at once). Then the orderly shutdown (also on an
exception): valves closed (sent at once), drives holding position, then
`io.close()` by the caller (logs closed).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.phases import Phase, Reason
from testbed.control.supervisor import Supervisor
from testbed.json_payload import plain
from testbed.loop.actuation import Actuation
from testbed.loop.controller import Controller, build_controller
from testbed.loop.drive_resets import DriveResets
from testbed.loop.interfaces import DeviceInputs, LoopIO, MeasuredState, Observer, StateSource
from testbed.loop.requests import RequestDesk, RuntimeState
from testbed.loop.safety import ProposedActuation, SafetyInputs, SafetySupervisor
from testbed.loop.timing import FixedRateScheduler, TickHistogram, TickTimer
from testbed.messages import BaseWrench, Event, GripperCommand, JointCommand, JointMode, RobotState

# The parts of a tick timed on their own (the deadline monitor times the whole tick).
STAGES = ("estimator", "control", "safety", "actuation", "estimator+control+safety")
# s of wall time a run armed and waiting for the operator's start holds before it ends: a
# forgotten run does not stay armed (drives enabled, valves live) for ever.
START_TIMEOUT = 600.0


@dataclass
class RunEnd:
    """How the loop ended; the result JSON is built from this and the observers."""

    outcome: str  # placed / aborted / infeasible / timeout
    reason: str
    t_end: float | None  # mission end (DONE / ABORT), None: timeout
    t_stop: float  # the loop stopped (after the settle time)
    timing: dict  # TickStats.as_dict() of the controller's tick
    trips: list[dict] = field(default_factory=list)  # safety trips: reason, detect, safe, detail
    events: list[Event] = field(default_factory=list)
    stop: dict | None = None  # the stop of the base, as actuated (StopRecord.as_dict)
    rest: dict | None = None  # how it ended on the estimate (RestFigures.as_dict)


class StartupError(RuntimeError):
    """Start-up did not complete (devices silent, no vision fix, safety not armable)."""


class StartTimeout(StartupError):
    """Armed, but no operator's start came within the run's start timeout."""


class Runtime(RequestDesk):
    """The fixed-rate loop: drivers → estimator → supervisor → safety → actuation.

    Others ask, the loop acts: `request_start`, `request_abort`, `request_estop`,
    `request_set_target`, `request_fault_reset` (the operator's commands) and `request_stop`
    (Ctrl-C, SIGTERM) are judged at once and applied at the next tick, from any thread."""

    def __init__(self, cfg: TestbedConfig, io: LoopIO, source: StateSource, ctl: Controller,
                 safety: SafetySupervisor, *, observers: list | None = None,
                 wall: Callable[[], float] = time.perf_counter, cpu: Callable[[], float] | None = time.thread_time,
                 measured_overruns_trip: bool = False,
                 tick_load: Callable[[float], float] | None = None,
                 on_tick: Callable[[float, str], None] | None = None, startup_timeout: float = 3.0,
                 wait_for_start: bool = False, start_timeout: float = START_TIMEOUT,
                 sleep: Callable[[float], None] = time.sleep):
        self.cfg, self.io, self.source, self.ctl, self.safety = cfg, io, source, ctl, safety
        self.observers = list(observers or [])
        self.sched = FixedRateScheduler.from_config(cfg)
        self.dt = self.sched.period
        self.timer = TickTimer(self.dt, clock=wall, cpu_clock=cpu)
        self.wall = wall
        self.measured_overruns_trip = measured_overruns_trip
        self.tick_load = tick_load
        self.on_tick = on_tick  # (t, phase name) each tick: the mock's fault schedule
        self.startup_timeout = startup_timeout
        self.wait_for_start = wait_for_start  # armed, then wait for an operator's cmd/start
        if not start_timeout > 0:
            raise ValueError(f"start timeout must be > 0 s, got {start_timeout}")
        # on the wall clock: the operator's time, whatever pace the run's clock keeps
        self.start_timeout = start_timeout
        self.sleep = sleep  # the wait's pause: `wall` and `sleep` go together (inject both)
        self._init_requests()
        self.resets = DriveResets(io)
        self.actuation = Actuation(cfg, io, source, ctl, safety)
        self.events: list[Event] = []
        self._overruns_in_row = 0
        self._overruns_total = 0
        self._grippers_cmd: tuple[bool, bool] = (False, False)
        self._wrench = BaseWrench(0.0, np.zeros(2), 0.0)
        self._u = np.zeros(7)
        self._observe: tuple | None = None
        self._stop_told = False  # observers told of the stop (on_stop)
        self.stages = {name: TickHistogram() for name in STAGES}

    # -- start-up ---------------------------------------------------------------------------
    def start_up(self) -> float:
        """Bus, drives, devices, estimator, safety armed; returns the time the mission starts."""
        io, t0 = self.io, self.io.now()
        try:
            io.start(t0)
        except Exception as e:  # noqa: BLE001 - a drive that does not answer, a bus that fails: named
            raise StartupError(f"bus and drives: {e}") from None
        while True:
            self._apply_requests()
            t = io.now()
            self.source.sense(t)
            dev = io.safety_inputs(t)
            self.safety.step(t, self._safety_inputs(t, None, dev), ProposedActuation())
            if io.ready(t) and self.source.ready and self.safety.arm(t):
                return self._wait_for_start(t) if self.wait_for_start else t
            if t - t0 > self.startup_timeout:
                raise StartupError(f"start-up did not complete within {self.startup_timeout:g} s: "
                                   f"{self._startup_blocker(t, dev)}")
            io.send_joint(JointCommand(t, JointMode.TORQUE, np.zeros(4)))
            io.advance(t + self.dt)

    def _startup_blocker(self, t: float, dev: DeviceInputs) -> str:
        if not self.io.ready(t):
            faults = "; ".join(dev.drive_faults.values())  # a drive in FAULT: which and why
            return "devices not reporting" + (f" (drive fault: {faults})" if faults else "")
        if not self.source.ready:
            return "no consistent vision fix (estimator not initialized)"
        return "safety not armable: " + ", ".join(r.value for r in self.safety.blocking())

    def _wait_for_start(self, t: float) -> float:
        """Armed and holding until an operator's start (or abort, e-stop, stop request), at
        most `start_timeout` s of the wall clock."""
        self.state = RuntimeState.WAITING
        io = self.io
        wall0, t0 = self.wall(), t
        while not self._started:
            if self._estop or self._abort or self._stop:
                what = "e-stop" if self._estop else "abort" if self._abort else "stop request"
                raise StartupError(f"{what} while waiting for the operator's start")
            if self.wall() - wall0 > self.start_timeout:
                raise StartTimeout(f"no operator's start within {self.start_timeout:g} s of waiting armed "
                                   f"(--start-timeout); the run ends without moving")
            io.send_joint(JointCommand(t, JointMode.TORQUE, np.zeros(4)))
            io.advance(t + self.dt)
            self._apply_requests()
            t = io.now()
            self.source.sense(t)
            out = self.safety.step(t, self._safety_inputs(t, None), ProposedActuation())
            self.events.extend(out.events)  # a trip while waiting is an event like any other
            self.resets.step(t, self.state, self.events)
            if self.resets.rearm_wanted and self.safety.reset(t):
                self.resets.rearm_wanted = False
                self.events.append(Event(t, "safety", "reset", {"after": "drive fault reset"}))
            # Waiting is the operator's time: a lockstep mock would simulate it as fast as it
            # can (a whole core for nothing). Hardware is never ahead (io.advance slept).
            ahead = (t - t0) - (self.wall() - wall0)
            if ahead > 0:
                self.sleep(ahead)
        return t

    @property
    def wrench(self) -> BaseWrench:
        """The base wrench the controller wants (before the safety stage)."""
        return self._wrench

    @property
    def setpoint(self):
        return self._sp

    def health_checks(self, t: float) -> dict:
        """The devices and the estimator as the health topic shows them (1 Hz: not in the tick)."""
        return health_checks(self.io, self.source, self.safety, t)

    # -- the loop ---------------------------------------------------------------------------
    def run(self, max_time: float, settle_after_end: float = 1.0, rest_timeout: float = 10.0) -> RunEnd:
        """The mission, then its stop: until the base has been at rest (on the estimate) for
        `settle_after_end`, or `rest_timeout` after the stop began."""
        try:
            t_start = self.start_up()
        except StartupError as e:
            self.actuation.shutdown(self.io.now(), self.events)
            self.state = RuntimeState.ENDED
            return RunEnd("aborted", "start_timeout" if isinstance(e, StartTimeout) else "startup", None,
                          self.io.now(), self.timing(),
                          events=[Event(self.io.now(), "safety", "startup", {"error": str(e)})])
        sup = self.ctl.supervisor
        state = self.source.sense(t_start)
        sup.start(t_start, state)
        self._sp = sup.setpoint(t_start, state)
        self._t_sp = t_start
        self.state = RuntimeState.RUNNING
        self._end_t: float | None = None
        self._k = 0
        while True:
            try:
                t = self._loop(t_start, max_time, settle_after_end, rest_timeout)
                break
            except KeyboardInterrupt:
                if self._stop is None and self._end_t is None:
                    # The first Ctrl-C is SIGTERM's orderly stop: the base brought to rest.
                    self._stop = "sigint"
                    continue
                self.actuation.shutdown(self.io.now(), self.events)  # a second one, or during the stop: at once
                sup.abort(self.io.now(), Reason.OPERATOR_ABORT, "sigint")
                return self._end(self._end_t, self.io.now())
            except BaseException:  # a bug: leave the testbed safe, then re-raise
                self.actuation.shutdown(self.io.now(), self.events)
                raise
        self.actuation.shutdown(t, self.events)
        return self._end(self._end_t, t)

    def _loop(self, t_start: float, max_time: float, settle: float, rest_timeout: float) -> float:
        """Tick until the mission and its stop are over (or `max_time` without an end); returns
        the last tick's time. Resumable: its progress is in `_k` and `_end_t`."""
        sup = self.ctl.supervisor
        while True:
            t = self.io.now()
            self.timer.start()
            self._tick(self._k, t)
            dt_tick = self.timer.stop()
            self._account_overrun(t, dt_tick)
            self._tell_observers(t)
            if sup.phase in (Phase.DONE, Phase.ABORT) and self._end_t is None:
                self._end_t = t
                self.state = RuntimeState.STOPPING
            if self._end_t is not None and self._stopped(t, self._end_t, settle, rest_timeout):
                return t
            if t - t_start >= max_time and self._end_t is None:
                return t
            self._apply_requests()  # a stop asked during the tick (a signal) ends the mission here
            if self._stop and self._end_t is None:
                sup.abort(t, Reason.OPERATOR_ABORT, self._stop)
            self._k += 1
            self.io.advance(t + self.dt)

    def _tell_observers(self, t: float) -> None:
        """After the timed tick: a copy of the supervisor tick, and the start of a stop."""
        sup = self.ctl.supervisor
        stop = self.safety.stop
        if stop is not None and not self._stop_told:
            self._stop_told = True
            for obs in self.observers:
                on_stop = getattr(obs, "on_stop", None)  # optional in Observer
                if on_stop is not None:
                    on_stop(t, stop)
        if self._observe is not None:  # a copy for scoring, after the timed tick
            for obs in self.observers:
                obs.on_supervisor(*self._observe, sup)
            self._observe = None

    def _stopped(self, t: float, end_t: float, settle: float, rest_timeout: float) -> bool:
        """The mission over: the base at rest on the estimate (no burn, valves closed) for the
        settle time, or the stop's bounded time has passed (an estimate that cannot show rest)."""
        stop = self.safety.stop
        t0 = stop.t_start if stop is not None else end_t
        if t - t0 >= rest_timeout - 1e-9:
            return True
        rest = self.safety.rest.at_rest_since
        return (t >= end_t + settle - 1e-9 and not self.safety.braking and rest is not None
                and t - rest >= settle - 1e-9)

    def _end(self, end_t: float | None, t: float) -> RunEnd:
        self.state = RuntimeState.ENDED
        sup = self.ctl.supervisor
        trips = [{"reason": r.reason.value, "t_detect": r.t_detect, "t_safe": r.t_safe,
                  "time_to_safe_s": r.time_to_safe, "braking": r.braking,
                  "detail": plain(r.detail)} for r in self.safety.history]
        stop = self.safety.stops[-1] if self.safety.stops else None
        rest = self.safety.rest.figures()
        return RunEnd(sup.outcome or "timeout", sup.reason if sup.outcome else "timeout", end_t, t,
                      self.timing(), trips, self.events, None if stop is None else stop.as_dict(),
                      None if rest is None else rest.as_dict())

    def timing(self) -> dict:
        """The tick's TickStats and each stage's p50 / p99 / max (s)."""
        out = self.timer.stats().as_dict()
        out["stages"] = {name: {"p50_s": s.p50, "p99_s": s.p99, "max_s": s.max}
                         for name, h in self.stages.items() if (s := h.stats()).count}
        return out

    def _tick(self, k: int, t: float) -> None:
        self._apply_requests()
        sup = self.ctl.supervisor
        w0 = self.wall()
        state = self.source.sense(t)
        w1 = self.wall()
        if self.on_tick is not None:
            self.on_tick(t, sup.phase.value)
        if self._abort and sup.phase not in (Phase.DONE, Phase.ABORT):
            sup.abort(t, Reason.OPERATOR_ABORT, self._abort)
        gripper, tau = self._control(k, t, state)
        ending = sup.phase in (Phase.DONE, Phase.ABORT)
        proposed = ProposedActuation(
            joints=JointCommand(t, JointMode.TORQUE, np.asarray(tau, float)),
            wrench=BaseWrench(t, np.zeros(2), 0.0) if ending else self._wrench,
            gripper=gripper, stop=sup.reason if ending else None)
        w2 = self.wall()
        out = self.safety.step(t, self._safety_inputs(t, state), proposed)
        w3 = self.wall()
        self.actuation.act(t, out, self._wrench, self.sched.is_due("valves", k), self.events)
        self.resets.step(t, self.state, self.events)
        st = self.stages
        st["estimator"].add(w1 - w0)  # the bus poll and the EKF
        st["control"].add(w2 - w1)
        st["safety"].add(w3 - w2)
        st["actuation"].add(self.wall() - w3)
        st["estimator+control+safety"].add(w3 - w0)

    def _control(self, k: int, t: float, state: RobotState) -> tuple[GripperCommand | None, np.ndarray]:
        """The supervisor and the base law at their rate (50 Hz), the joint torques every tick."""
        ctl, sup = self.ctl, self.ctl.supervisor
        if not self.sched.is_due("supervisor", k):
            return None, ctl.law.joint_torques(state.q[:4], state.qd[:4], self._sp, t - self._t_sp)
        gripper = None
        status = sup.step(t, state, self.io.grippers(t))
        ctl.law.payload = sup.payload
        if any(e.kind == "step" or (e.kind == "grasp" and e.reason == "both grippers holding")
               for e in status.events):
            # A new maneuver (or the rod now held) is a new reference and new dynamics:
            # what the integrators learned for the last one would be released into it.
            ctl.law.reset_integrators()
        self._sp, self._t_sp = sup.setpoint(t, state), t
        self._u = ctl.law.command(state.q, state.qd, self._sp)
        ctl.law.integrate(state.q, self._sp, self.dt * self.sched.divisors["supervisor"])
        self._wrench = BaseWrench(t, self._u[5:7].copy(), float(self._u[4]))
        for e in status.events:
            if e.kind == "grasp" and e.reason == "both grippers holding":
                self.source.on_grasp(t, True)
            if e.kind == "phase" and e.reason == "placed":
                self.source.on_grasp(t, False)
        self.events.extend(status.events)
        if self.observers:
            self._observe = (t, state, status)
        if status.grippers != self._grippers_cmd:
            self._grippers_cmd = status.grippers
            gripper = GripperCommand(t, status.grippers)
        return gripper, self._u[:4]

    def _account_overrun(self, t: float, measured: float) -> None:
        """Overruns as the safety stage counts them: the measured tick on hardware, the
        injected tick time of a fault on the mock (the histogram keeps the measured one)."""
        load = self.tick_load(t) if self.tick_load is not None else 0.0
        tick = max(measured, load) if self.measured_overruns_trip else load
        over = tick > self.timer.budget
        self._overruns_in_row = self._overruns_in_row + 1 if over else 0
        self._overruns_total += int(over)

    def _safety_inputs(self, t: float, state: RobotState | None, dev: DeviceInputs | None = None) -> SafetyInputs:
        return safety_inputs(self.ctl.supervisor, self.source, self.io.safety_inputs(t) if dev is None else dev,
                             state, estop_operator=self._estop, overruns=(self._overruns_in_row,
                                                                         self._overruns_total))


def safety_inputs(sup: Supervisor, source: StateSource, dev: DeviceInputs, state: RobotState | None, *,
                  estop_operator: bool, overruns: tuple[int, int]) -> SafetyInputs:
    """What the safety stage looks at this tick: the devices, the estimate, the mission's
    phase and its requirements monitor, the operator's e-stop and the tick overruns."""
    mon = sup.monitor
    last = mon.last_clearance
    # Before the grasp, in the mission or after its end (an abort, a hold: the monitor keeps
    # measuring), the clearance reaches the safety stage.
    before_grasp = sup.before_grasp and last is not None
    return SafetyInputs(
        t_joints=dev.t_joints, joints_valid=dev.joints_valid, t_gyro=dev.t_gyro, gyro_valid=dev.gyro_valid,
        t_vision=source.t_vision(), drive_faults=dev.drive_faults, heartbeat_lost=dev.heartbeat_lost,
        bus_off=dev.bus_off, valves_stuck=dev.valves_stuck, error_passive=dev.error_passive,
        estop_operator=estop_operator, estop_hardware=dev.estop_hardware,
        estop_hardware_stale=dev.estop_hardware_stale,
        overruns_in_row=overruns[0], overruns_total=overruns[1],
        state=state, estimate_trusted=source.trusted,
        phase=sup.phase.value, grasped=bool(state.grasped) if state is not None else False,
        # The requirements monitor owns the clearance floor of each step (a retreat starts
        # closer than the layer); the safety stage trips on the same floor.
        clearance=last[1].min if before_grasp else None,
        boundary_layer=mon.floor if before_grasp else None,
        approach_monotone=mon.approach_monotone)


def health_checks(io: LoopIO, source: StateSource, safety: SafetySupervisor, t: float) -> dict:
    """The devices and the estimator as the health topic shows them, plus the backend's own
    checks (the bus, the drives)."""
    dev = io.safety_inputs(t)
    t_vision = source.t_vision()
    out = {"safety": safety.state.value, "estimate_trusted": bool(source.trusted),
           "bus_off": bool(dev.bus_off), "estop_hardware": bool(dev.estop_hardware),
           "drive_faults": ", ".join(dev.drive_faults) or None,
           "heartbeat_lost": ", ".join(dev.heartbeat_lost) or None,
           **{f"{k}_age_s": a if math.isfinite(a) else None
              for k, a in safety.sensor_ages(t).items() if k in ("joints", "gyro")},
           "vision_age_s": None if t_vision is None else t - t_vision}
    out.update({k: v if isinstance(v, (bool, int, float, str)) or v is None else str(v)
                for k, v in io.health().items()})
    return out

__all__ = ["START_TIMEOUT", "Controller", "DeviceInputs", "LoopIO", "MeasuredState", "Observer", "RunEnd",
           "Runtime", "RuntimeState", "StartTimeout", "StartupError", "StateSource", "build_controller"]
