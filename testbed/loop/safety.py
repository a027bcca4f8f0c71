"""The safety supervisor of docs/architecture.md §7: a stage between control and actuation.

It only REMOVES or LIMITS actuation, never adds any (the one exception is the
bounded braking burn of the safe state, which only opposes the estimated
motion). A plain object stepped with explicit times and inputs, so the same
code runs live, in the mock and in replay.

Per step it checks every trip condition on the inputs (`safety_trips.TripConditions`);
a trip is latched with a typed `TripReason` until `reset(t)` succeeds, which it does only
once every latched cause is gone and the safe state has been reached.

It owns the one stop path of the base. A stop begins at the first trip, or
when control proposes one (`ProposedActuation.stop`: the mission ended, by an
abort of the supervisor or the operator, or done); either way the output is
the safe state until `reset`:

- valves closed (zero on-times, sent at once: `send_valves_now`), or, when the
  estimate is trusted and the base is moving, a braking burn (`safety_brake.BrakePlanner`,
  bounded by `safety_envelope.BaseEnvelope`'s braking force and torque). The runtime
  allocates and modulates the burn's wrench like any other and sends it through
  `filter_valves`, whatever the mission's phase. No burn for the reasons in
  `NO_BRAKE_REASONS`;
- joints holding position (`JointMode.HOLD` at the positions of the stop's
  start; `quick_stop` on a drive fault or a lost heartbeat);
- grippers unchanged: the last allowed gripper command is repeated, so a
  holding gripper is never opened.

What a stop reports is what was actuated: the runtime hands every valve
command it sent to `on_valves_sent`; `braking` means a valve command with an
on-time went out after the trip, and the safe state (`t_safe`) is reached when
no burn is under way and every pulse sent has ended. `rest` (a
`testbed.loop.rest.RestWatch` on the estimate) says when the base came to rest.

While armed it limits without tripping (`safety_limits.ArmedLimits`). Its tuning is
the config's `[safety]` (docs/configuration.md).
"""

from __future__ import annotations

import math

import numpy as np

from testbed.config import TestbedConfig
from testbed.loop.rest import RestWatch
from testbed.loop.safety_brake import BrakePlanner
from testbed.loop.safety_envelope import BaseEnvelope
from testbed.loop.safety_limits import ArmedLimits
from testbed.loop.safety_records import (
    NO_BRAKE_REASONS,
    QUICK_STOP_REASONS,
    SAFE_STATES,
    TIME_EPS,
    ProposedActuation,
    SafetyInputs,
    SafetyOutput,
    SafetyState,
    SafetyStatus,
    StopRecord,
    TripReason,
    TripRecord,
)
from testbed.loop.safety_trips import TripConditions
from testbed.messages import BaseWrench, Event, GripperCommand, JointCommand, JointMode, ValveCommand
from testbed.model import RobotParams
from testbed.model.geometry import RobotGeometry

__all__ = [
    "NO_BRAKE_REASONS", "QUICK_STOP_REASONS", "SAFE_STATES", "ProposedActuation", "SafetyInputs", "SafetyOutput",
    "SafetyState", "SafetyStatus", "SafetySupervisor", "StopRecord", "TripReason", "TripRecord",
]


class SafetySupervisor:
    """docs/architecture.md §7 safety stage. `step(t, inputs, proposed) -> SafetyOutput`.

    Starts DISARMED (safe-state output); `arm(t)` arms it once no trip condition holds.
    The parts: `envelope` (what the base can do, where it may be), `trips` (the
    conditions), `brake` (the burns of a stop), `limits` (while armed).
    """

    def __init__(self, cfg: TestbedConfig, params: RobotParams | None = None, *,
                 geometry: RobotGeometry | None = None):
        self.cfg = cfg
        self.params = params or RobotParams.from_config(cfg)
        self.geom = geometry or RobotGeometry(cfg, self.params)
        self.envelope = BaseEnvelope(cfg, self.params, self.geom)
        self.trips = TripConditions(cfg, self.envelope)
        self.brake = BrakePlanner(cfg, self.envelope)
        self.limits = ArmedLimits(cfg, self.envelope)
        self.c_body = self.envelope.c_body
        self.stop_speed, self.stop_rate = self.brake.stop_speed, self.brake.stop_rate
        self.brake_time_factor, self.max_brake_time = self.brake.brake_time_factor, self.brake.max_brake_time
        self.state = SafetyState.DISARMED
        self.active: dict[TripReason, TripRecord] = {}
        self.history: list[TripRecord] = []
        self._inputs = SafetyInputs()
        self._t = -math.inf
        self._t_trip: float | None = None
        self._t_safe: float | None = None
        self._hold: np.ndarray | None = None
        self._gripper: tuple[bool, bool] | None = None
        self._limited: tuple[str, ...] = ()
        self.stop: StopRecord | None = None  # the stop since the last reset
        self.stops: list[StopRecord] = []
        self.rest = RestWatch(self.stop_speed, self.stop_rate)  # that stop on the estimate
        self._open_until = -math.inf  # end of the longest pulse of the last valve command sent

    def brake_accel(self, grasped: bool = False) -> float:
        """a_max of the stopping distance: the braking force / total mass (m/s²)."""
        return self.envelope.brake_accel(grasped)

    def sensor_ages(self, t: float) -> dict[str, float]:
        return self.trips.sensor_ages(t)

    # -- the step -----------------------------------------------------------------
    def step(self, t: float, inputs: SafetyInputs, proposed: ProposedActuation) -> SafetyOutput:
        self._t = t
        self._inputs = inputs
        self.trips.note_sensors(inputs)
        if self.state is SafetyState.DISARMED:
            self.trips.note_motion(inputs)
            return self._safe_output(t, inputs, proposed, [], first=False, was_braking=False)
        was_braking = self.brake.burn is not None
        began = False
        if proposed.stop is not None and self.stop is None:
            self.state = SafetyState.STOPPING
            self._begin_stop(t, inputs, proposed.stop, tripped=False)
            began = True
        conds = self.trips.holding(t, inputs, _actuation_proposed(proposed))
        self.trips.note_motion(inputs)
        events = []
        new = [r for r in conds if r not in self.active]
        for r in new:
            rec = TripRecord(r, t, conds[r])
            self.active[r] = rec
            self.history.append(rec)
            events.append(Event(t, "safety", r, {"reason": r.value, **conds[r]}))
        if new:
            self.state = SafetyState.TRIPPED
            if self.stop is None:
                self._begin_stop(t, inputs, new[0].value, tripped=True)
                began = True
            elif any(r in NO_BRAKE_REASONS for r in new):
                self.brake.end(t)
        if self.state in (SafetyState.TRIPPED, SafetyState.STOPPING):
            if self.brake.burn is None and not began and self.rest.at_rest_since is None:
                self._try_brake(t, inputs)  # moving again (pushed, or a trip on a base at rest)
            out = self._safe_output(t, inputs, proposed, events, first=began, was_braking=was_braking,
                                    quick=any(r in QUICK_STOP_REASONS for r in new))
            self._watch_rest(t, inputs)
            return out
        return self._limit(t, inputs, proposed)

    # -- the stop -------------------------------------------------------------------
    def _begin_stop(self, t: float, inp: SafetyInputs, cause: str, tripped: bool) -> None:
        """The stop's start: joints held where they are, a burn if one may be tried."""
        self.stop = StopRecord(cause, t, tripped)
        self.stops.append(self.stop)
        self.brake.new_stop()
        self._t_trip, self._t_safe = t, None
        st = inp.state
        self._hold = None if st is None else np.asarray(st.q[:4], float).copy()
        self._try_brake(t, inp)
        self.rest = RestWatch(self.stop_speed, self.stop_rate)
        trusted = inp.estimate_trusted and st is not None
        self.rest.start(t, cause, self.envelope.centroid(st) if trusted else None)

    def _try_brake(self, t: float, inp: SafetyInputs) -> None:
        if inp.estimate_trusted and inp.state is not None and not any(r in NO_BRAKE_REASONS for r in self.active):
            self.brake.start(t, inp)
        if self.stop is not None:
            self.stop.burn = self.stop.burn or self.brake.burn is not None

    def _watch_rest(self, t: float, inp: SafetyInputs) -> None:
        """The stop on the estimate: at rest once no burn is under way, every pulse sent has
        ended and the estimate shows the speed and rate below the stop thresholds."""
        st = inp.state
        if st is None or not inp.estimate_trusted:
            return
        quiet = self.brake.burn is None and t >= self._open_until - TIME_EPS
        self.rest.sample(t, self.envelope.centroid(st), self.envelope.centroid_speed(st), float(st.qd[4]), quiet,
                         None if inp.grasped or st.grasped else inp.clearance)

    def on_valves_sent(self, cmd: ValveCommand) -> None:
        """A valve command as it went out (after `filter_valves`, or the zeros of a close):
        what `braking` and the safe state of a stop are measured on."""
        on = np.asarray(cmd.on_times, float)
        longest = float(on.max()) if on.size else 0.0
        # a command replaces the one before it from its start (the board restarts its period)
        self._open_until = cmd.t + longest
        stop = self.stop
        if stop is None or cmd.t < stop.t_start - TIME_EPS:
            return
        if longest > 0.0:
            stop.braking = True
            stop.pulses += 1
            stop.on_time_s += float(on.sum())
            for rec in self.active.values():
                if cmd.t >= rec.t_detect - TIME_EPS:
                    rec.braking = True
        self._note_safe(cmd.t)

    def _note_safe(self, t: float) -> None:
        """The safe state is reached at t when no burn is under way and no pulse sent is on."""
        if self.stop is None or self.brake.burn is not None or t < self._open_until - TIME_EPS:
            return
        if self.stop.t_safe is None:
            self.stop.t_safe = t
        if self._t_safe is None:
            self._t_safe = t
        for rec in self.active.values():
            if rec.t_safe is None:
                rec.t_safe = t

    # -- the output -----------------------------------------------------------------
    def _hold_command(self, t: float, inp: SafetyInputs) -> JointCommand:
        if self._hold is None and inp.state is not None:
            self._hold = np.asarray(inp.state.q[:4], float).copy()
        pos = None if self._hold is None else self._hold.copy()
        return JointCommand(t, JointMode.HOLD, np.zeros(4), pos)

    def _safe_output(self, t: float, inp: SafetyInputs, proposed: ProposedActuation,
                     events: list[Event], first: bool, was_braking: bool,
                     quick: bool = False) -> SafetyOutput:
        wrench = self.brake.wrench(t, inp)
        braking = wrench is not None
        if not braking:
            wrench = BaseWrench(t, np.zeros(2), 0.0)
        # At the stop's start the period under way may hold accelerating pulses: the valves
        # close at once, or the burn's first command replaces them at once (the runtime
        # allocates `wrench` now); when a burn ends, the valves close at once.
        send_now = first or (was_braking and not braking) or self.state is SafetyState.DISARMED
        if proposed.valves is not None and braking:
            valves = self.brake.valves(inp, proposed.valves)
        else:
            valves = ValveCommand(t, np.zeros(self.envelope.n_valves), self.envelope.pwm_period) \
                if send_now and not braking else None
        gripper = None if self._gripper is None else GripperCommand(t, self._gripper)
        if self.stop is not None and not braking:
            self._note_safe(t)
        self._limited = ()
        return SafetyOutput(t, self.state, self._hold_command(t, inp), wrench, valves, gripper,
                            quick_stop=quick, send_valves_now=send_now, braking=braking,
                            events=events)

    def filter_valves(self, t: float, cmd: ValveCommand) -> ValveCommand:
        """The valve stage alone (after allocation and modulation of `step`'s wrench),
        on the inputs of the last `step`: zeros or the burn's valves in the safe state,
        accelerating valves removed near the speed limit when armed."""
        if self.state in SAFE_STATES:
            return self.brake.valves(self._inputs, cmd)
        out, limited = self.limits.valves(self._inputs, cmd)
        if limited and "valves" not in self._limited:
            self._limited = (*self._limited, "valves")
            self.state = SafetyState.LIMITING
        return out

    def _limit(self, t: float, inp: SafetyInputs, p: ProposedActuation) -> SafetyOutput:
        joints, wrench, valves, limited = self.limits.apply(inp, p)
        if p.gripper is not None:
            self._gripper = tuple(bool(c) for c in p.gripper.close)  # type: ignore[assignment]
        self._limited = tuple(limited)
        self.state = SafetyState.LIMITING if limited else SafetyState.ARMED
        return SafetyOutput(t, self.state, joints, wrench, valves, p.gripper,
                            limited=self._limited)

    # -- the latch: arming, reset, status ---------------------------------------------
    def blocking(self) -> tuple[TripReason, ...]:
        """Latched causes still present on the last inputs (plus any new one)."""
        conds = self.trips.holding(self._t, self._inputs, False)
        return tuple(r for r in conds)

    def reset(self, t: float) -> bool:
        """Clear the latched trips, if every cause is gone on the last inputs and the
        safe state was reached (no burn in progress). Also arms from DISARMED."""
        if self.brake.burn is not None:
            return False
        if self.trips.holding(max(t, self._t), self._inputs, False):
            return False
        for rec in self.active.values():
            rec.t_cleared = t
        self.active.clear()
        self._t_trip = self._t_safe = None
        self._hold = None
        self.stop = None
        self.state = SafetyState.ARMED
        return True

    def arm(self, t: float) -> bool:
        """Leave DISARMED (start-up) once no trip condition holds; same rule as reset."""
        return self.reset(t)

    def disarm(self, t: float) -> None:
        """Back to the safe-state output without a trip (orderly shutdown)."""
        self.brake.end(t)
        self.state = SafetyState.DISARMED

    @property
    def braking(self) -> bool:
        """A braking burn is under way (the safe state is not reached yet)."""
        return self.brake.burn is not None

    @property
    def stopping(self) -> bool:
        """A stop has begun (a trip, or control's stop) and not been reset."""
        return self.stop is not None

    def status(self) -> SafetyStatus:
        blocking = tuple(r for r in self.blocking() if r in self.active) if self.active else ()
        return SafetyStatus(self._t, self.state, tuple(self.active), self._t_trip, self._t_safe,
                            self.brake.burn is not None, blocking, self._limited,
                            self._inputs.error_passive, len(self.history), self.stop,
                            self.rest.figures() if self.stop is not None else None)


def _actuation_proposed(p: ProposedActuation) -> bool:
    """Base actuation proposed (it needs a trusted estimate)."""
    w = p.wrench
    if w is not None and (w.torque != 0.0 or (np.asarray(w.force) != 0.0).any()):
        return True
    return p.valves is not None and bool((np.asarray(p.valves.on_times) > 0.0).any())
