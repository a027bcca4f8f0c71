"""A copy of every run for the zenoh telemetry and the MCAP recording (docs/architecture.md §5: "telemetry
and recorder take a copy"; §6 key tree), and the operator's commands into the loop.

The tap sits in the composition layer around the unchanged cores:

- `tap.wrap(io)` gives the loop's io with what passes through copied: the CAN poll's
  measurements, each vision result as it is handed to the estimator (with its arrival
  time: replay feeds it back then), and the commands sent in each tick;
- the tap is a runtime Observer: state, phase, setpoint, tracking errors, events and
  health at the supervisor ticks, after the timed tick;
- `tap.can_listener(clock)` is a python-can Listener for the master's CanBus: every raw
  frame in and out, stamped with the run clock when the master saw it (replay's input);
- `tap.bind(runtime)` serves the `config`, `status` and `cmd/*` queryables; queries are
  answered between ticks (`Telemetry.poll` in `advance`), so an e-stop is acted on at the
  next tick.

Both sinks get one stream: topics at their configured rates (state 50 Hz, health 1 Hz,
phase and safety on change, events and observations as they come); the recording also keeps, at the
full loop rate, `control/commands`, `vision/results` and `can/frames`, which a replay
needs. Publishing never blocks (Telemetry drops when no one keeps up); nothing here raises
into the loop: a sink that fails is counted and dropped (`sink_errors`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import can
import numpy as np

from testbed.config import TestbedConfig
from testbed.json_payload import encode
from testbed.loop.interfaces import IOWrapper
from testbed.loop.requests import Reply
from testbed.messages import Event, GripperCommand, JointCommand, RobotState, ValveCommand
from testbed.recording.mcap_file import CAN_TOPIC, Recorder
from testbed.telemetry.commands import Command, CommandReply, accept, refuse
from testbed.telemetry.keys import TOPICS, topic_rates
from testbed.telemetry.payloads import (
    can_frame_payload,
    commands_payload,
    errors_payload,
    event_payload,
    grippers_payload,
    gyro_payload,
    health_payload,
    joints_payload,
    observation_payload,
    phase_payload,
    safety_payload,
    setpoint_payload,
    state_payload,
    status_payload,
    valves_payload,
    vision_result_payload,
)
from testbed.telemetry.publisher import ChangeFilter, RateLimiter, Telemetry, limiter_for

if TYPE_CHECKING:
    from testbed.control.supervisor import Supervisor, SupervisorStatus
    from testbed.loop.runtime import Runtime

VISION_RESULTS = "vision/results"  # recording only: what the estimator was handed, and when
FULL_RATE_IN_RECORDING = ("control/commands",)


class RunTap:
    """Telemetry and recording of one run; see the module docstring."""

    def __init__(self, cfg: TestbedConfig, *, telemetry: Telemetry | None = None,
                 recorder: Recorder | None = None, truth: Callable[[], RobotState] | None = None,
                 node: str = "runtime", insecure_listen: bool = False):
        self.cfg = cfg
        self.telemetry = telemetry
        self.recorder = recorder
        self.truth = truth  # the mock's truth (published on `truth`, never fed back)
        self.node = node
        self.insecure_listen = insecure_listen  # serving off loopback without the lab config: said in health
        self._n_events = 0
        self._io: TapIO | None = None
        self.runtime: Runtime | None = None
        self.sink_errors: dict[str, int] = {}
        self._limits: dict[str, RateLimiter | ChangeFilter | None] = {
            rel: limiter_for(rel, r) for rel, r in topic_rates(cfg).items()}
        self._sent: dict[str, object] = {}
        self._t_tick: float | None = None
        self._force = np.array([v.force for v in cfg.thrusters.valve])
        self.gas_Ns = 0.0  # impulse commanded so far (on-times × thrust): "gas used"
        self._frames = 0
        self._camera_window: tuple[float, int] = (0.0, 0)
        self.camera_fps = 0.0

    # -- sinks --------------------------------------------------------------------------------
    def _due(self, rel: str, t: float) -> bool:
        lim = self._limits.get(rel)
        return not isinstance(lim, RateLimiter) or lim.would_admit(t)

    def emit(self, rel: str, payload: Mapping, *, record: bool = False) -> None:
        """Send `payload` on topic `rel` if its rate admits it (`record`: the recording
        keeps it whatever the rate)."""
        lim = self._limits.get(rel)
        admitted = not ((isinstance(lim, RateLimiter) and not lim.admit(payload["t"]))
                        or (isinstance(lim, ChangeFilter) and not lim.admit(payload)))
        if admitted and self.telemetry is not None:
            try:
                self.telemetry.publish(rel, payload)
            except Exception as e:  # noqa: BLE001 - telemetry never stops the loop
                self._sink_error("telemetry", e)
        if (admitted or record) and self.recorder is not None:
            self._record(rel, payload)

    def _record(self, rel: str, payload: Mapping, log_time: float | None = None) -> None:
        try:
            self.recorder.write(rel, payload, log_time=log_time)
        except Exception as e:  # noqa: BLE001 - a full disk ends the recording, not the run
            self._sink_error("recorder", e)
            self.recorder = None

    def _sink_error(self, sink: str, e: Exception) -> None:
        key = f"{sink}: {type(e).__name__}"
        self.sink_errors[key] = self.sink_errors.get(key, 0) + 1

    # -- the loop's io ----------------------------------------------------------------------------
    def wrap(self, io):
        """The loop's io with the tap in its path (give it to the Runtime and the state source)."""
        self._io = TapIO(io, self)
        listeners = getattr(io, "measurement_listeners", None)
        if listeners is not None:  # the CAN poll, whoever asks for it (EKF, truth-mode state)
            listeners.append(self.on_measurements)
        return self._io

    def record_source(self, source):
        """The state source with each state it gives the loop in the recording (the truth
        modes: the poses no recorded sensor saw; testbed.recording.truth_states)."""
        if self.recorder is None:
            return source
        from testbed.recording.truth_states import RecordingSource

        return RecordingSource(source, lambda rel, payload, t: self._record(rel, payload, log_time=t))

    def can_listener(self, clock: Callable[[], float], bus: str = "can0") -> can.Listener:
        return _CanTap(self, clock, bus)

    def on_measurements(self, m) -> None:
        """This tick's CAN measurements; each device's state only when it is a new one."""
        t = m.t
        self._t_tick = t
        for rel, rec, build in (("measurements/joints", m.joints, joints_payload),
                                ("measurements/valves", m.valves, valves_payload),
                                ("measurements/grippers", m.grippers, grippers_payload)):
            if rec is not None and rec.t != self._sent.get(rel) and self._due(rel, t):
                self._sent[rel] = rec.t
                self.emit(rel, build(rec))
        for g in m.gyro:
            if self._due("measurements/gyro", g.t):
                self.emit("measurements/gyro", gyro_payload(g))

    def on_vision_result(self, t_arrival: float, res) -> None:
        n0, k = self._camera_window
        if t_arrival - n0 >= 1.0:
            self.camera_fps = k / (t_arrival - n0) if k else 0.0
            self._camera_window = (t_arrival, 1)
        else:
            self._camera_window = (n0, k + 1)
        if self.recorder is not None:
            self._record(VISION_RESULTS, vision_result_payload(res, t_arrival), log_time=t_arrival)
        for o in res.observations:
            self.emit("vision/observations", observation_payload(o))

    def on_tick_end(self, t: float, sent: dict) -> None:
        """The commands of the tick at t (what went out; null parts were not sent)."""
        v: ValveCommand | None = sent.get("valves")
        if v is not None:
            self.gas_Ns += float(np.dot(np.asarray(v.on_times, float), self._force))
        if sent or self.recorder is not None:
            w = self.runtime.wrench if self.runtime is not None else None
            self.emit("control/commands", commands_payload(t, sent.get("joints"), w, v, sent.get("grippers")),
                      record=True)
        self._flush_events()
        if self.telemetry is not None:
            try:
                self.telemetry.poll()
            except Exception as e:  # noqa: BLE001
                self._sink_error("telemetry", e)

    def _flush_events(self, events: list[Event] | None = None) -> None:
        """The loop's events (supervisor, safety, operator) not sent yet, in order."""
        if events is None:
            events = self.runtime.events if self.runtime is not None else []
        for e in events[self._n_events:]:
            self.event(e)
        self._n_events = len(events)

    def finish(self, end, result: Mapping | None = None) -> None:
        """The run is over: the last tick's commands (with the shutdown's), the last events, and
        the result as the recording's "result" record."""
        if self._io is not None:
            self._io.flush()
        self._flush_events()
        if self.runtime is None or end.events is not self.runtime.events:  # start-up failed
            for e in end.events:
                self.event(e)
        if self.recorder is not None and result is not None:
            try:
                self.recorder.add_metadata("result", {"json": encode(dict(result)).decode()})
            except Exception as e:  # noqa: BLE001
                self._sink_error("recorder", e)

    def close(self) -> None:
        """Undeclare the telemetry (its session is the caller's) and close the recording; idempotent."""
        if self.telemetry is not None:
            self.telemetry.close()
            self.telemetry = None
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None

    # -- observer (supervisor ticks) -------------------------------------------------------------
    def on_supervisor(self, t: float, state: RobotState, status: SupervisorStatus, sup: Supervisor) -> None:
        self.emit("control/phase", phase_payload(t, status.phase, status.step, status.reason))
        if self._due("state", t):
            self.emit("state", state_payload(state))
        if self.truth is not None and self._due("truth", t):
            self.emit("truth", state_payload(self.truth()))
        if self._due("control/setpoint", t) and self.runtime is not None:
            self.emit("control/setpoint", setpoint_payload(t, self.runtime.setpoint, sup.maneuver))
        if self._due("control/errors", t):
            self.emit("control/errors", errors_payload(t, self.errors(state, sup)))
        if self._due("health", t):
            self.emit("health", self.health(t))
        if self.runtime is not None:
            self.emit("safety", safety_payload(self.runtime.safety.status()))

    def event(self, e: Event) -> None:
        self.emit("events", event_payload(e))

    def errors(self, state: RobotState, sup: Supervisor) -> dict[str, float]:
        """What the dashboard plots: Δp of each end-effector, Δn, base speed, clearance, gas."""
        mon = sup.monitor
        dp = mon.grip_errors(state) if not state.grasped else (math.nan, math.nan)
        last = mon.last_clearance
        return {"dp1_m": float(dp[0]), "dp2_m": float(dp[1]),
                "dn_rad": mon.heading_error(state) if not state.grasped else math.nan,
                "base_speed_mps": float(np.hypot(state.qd[5], state.qd[6])),
                "base_rate_radps": float(state.qd[4]),
                "clearance_m": float(last[1].min) if last is not None and not state.grasped else math.nan,
                "gas_Ns": self.gas_Ns}

    def health(self, t: float) -> dict:
        rt = self.runtime
        checks: dict[str, bool | float | str | None] = {"camera_fps": self.camera_fps}
        if self.insecure_listen:
            checks["insecure_listen"] = True
        status, period, worst, overruns = "ok", math.nan, math.nan, 0
        if rt is not None:
            st = rt.timer.stats()
            period, worst, overruns = st.p99, st.max, st.overruns_total
            checks.update(rt.health_checks(t))
            if rt.safety.active:
                status = "fault"
            elif overruns or self.sink_errors:
                status = "degraded"
        dropped = self.telemetry.stats.failed if self.telemetry is not None else 0
        return health_payload(t, self.node, status, loop_period_s=period, loop_max_s=worst,
                              overruns=overruns, telemetry_dropped=dropped, checks=checks)

    # -- queryables --------------------------------------------------------------------------------
    def bind(self, runtime: Runtime) -> None:
        """The runtime this tap observes; serves config/status/cmd/* if there is telemetry."""
        self.runtime = runtime
        if self.telemetry is not None:
            self.telemetry.serve({"start": self._start, "abort": self._abort, "estop": self._estop,
                                  "target": self._target, "fault_reset": self._fault_reset},
                                 self.status, runtime.io.now)

    def status(self) -> dict:
        rt = self.runtime
        t = rt.io.now() if rt is not None else 0.0
        if rt is None:
            return status_payload(t, self.cfg.robot.name, self.node, "idle")
        sup = rt.ctl.supervisor
        return status_payload(t, self.cfg.robot.name, self.node, rt.state.value, sup.phase,
                              {"step": sup.step_name, "target": [float(x) for x in sup.target],
                               "safety": rt.safety.state.value, "gas_Ns": self.gas_Ns})

    @staticmethod
    def _detail(cmd: Command) -> dict:
        """The operator event's detail: the command, its note, its target or joint."""
        detail = {"command": cmd.name, "note": cmd.note}
        if cmd.target is not None:
            detail["target"] = [float(x) for x in cmd.target]
        if cmd.name == "fault_reset" and cmd.joint is not None:
            detail["joint"] = cmd.joint
        return detail

    @staticmethod
    def _reply(what: str, reply: Reply) -> CommandReply:
        return accept(what, reply.why) if reply.accepted else refuse(what, reply.why)

    def _estop(self, cmd: Command) -> CommandReply:
        return self._reply("estop", self.runtime.request_estop(self._detail(cmd)))

    def _abort(self, cmd: Command) -> CommandReply:
        return self._reply("abort", self.runtime.request_abort(cmd.note, self._detail(cmd)))

    def _start(self, cmd: Command) -> CommandReply:
        return self._reply("start", self.runtime.request_start(self._detail(cmd)))

    def _fault_reset(self, cmd: Command) -> CommandReply:
        return self._reply("fault_reset", self.runtime.request_fault_reset(cmd.joint, self._detail(cmd)))

    def _target(self, cmd: Command) -> CommandReply:
        return self._reply("target", self.runtime.request_set_target(cmd.target, self._detail(cmd)))


class TapIO(IOWrapper):
    """The loop's io with the tap in its path; everything else is the io's own."""

    def __init__(self, io, tap: RunTap):
        super().__init__(io)
        self._tap = tap
        self._sent: dict[str, object] = {}
        self._t_sent: float | None = None  # when the tick's commands went out

    def vision_results(self, t: float) -> list:
        out = self._io.vision_results(t)
        for res in out:
            self._tap.on_vision_result(t, res)
        return out

    def send_joint(self, cmd: JointCommand) -> None:
        self._sent["joints"] = cmd
        self._t_sent = self._io.now()
        self._io.send_joint(cmd)

    def send_valves(self, cmd: ValveCommand) -> None:
        self._sent["valves"] = cmd
        self._t_sent = self._io.now()
        self._io.send_valves(cmd)

    def send_grippers(self, cmd: GripperCommand) -> None:
        self._sent["grippers"] = cmd
        self._t_sent = self._io.now()
        self._io.send_grippers(cmd)

    def flush(self) -> None:
        """The tick's commands to the tap (the loop's last tick has no advance after it), at the
        time they went out: the io's clock may have moved on since (the drives' shutdown)."""
        self._tap.on_tick_end(self._t_sent if self._t_sent is not None else self._io.now(), self._sent)
        self._sent, self._t_sent = {}, None

    def advance(self, t_next: float) -> None:
        self.flush()
        self._io.advance(t_next)


class _CanTap(can.Listener):
    """Raw frames of the master's bus into the recording (`can/frames`)."""

    def __init__(self, tap: RunTap, clock: Callable[[], float], bus: str):
        self.tap, self.clock, self.bus = tap, clock, bus

    def on_message_received(self, msg: can.Message) -> None:
        tap = self.tap
        if tap.recorder is None:
            return
        # payload t: the frame's own stamp (what the drivers read); log time: when the master
        # saw it (replay delivers it at that tick)
        t = self.clock()
        tap._record(CAN_TOPIC, can_frame_payload(msg.timestamp, msg.arbitration_id, bytes(msg.data),
                                                 is_extended=msg.is_extended_id, bus=self.bus,
                                                 is_rx=bool(msg.is_rx), is_error=bool(msg.is_error_frame)),
                    log_time=t)

    def stop(self) -> None:
        pass


__all__ = ["RunTap", "TapIO", "TOPICS", "VISION_RESULTS"]
