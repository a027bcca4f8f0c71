"""`testbed replay RUN.mcap`: a recorded run through the estimator and the controller again.

Closed-loop replay (the default, PX4's replay on logs): the recording's raw CAN frames
go into the real drivers through a `ReplayBus` (the loop's I/O is the replay backend,
`testbed.backends.replay.ReplayIO`), its vision results reach the EKF at the
tick they reached it in the run, its operator commands act at the tick they acted, and
the same Runtime (drivers → EKF → supervisor → safety → allocation) runs on a virtual
clock as fast as it can, on the recorded tick times. Every tick's commands are compared
with the recorded `control/commands` payloads, byte for byte of their JSON (floats keep
their shortest repr, so equal JSON is equal float64): an unchanged build replays
identically; a changed controller shows where its commands first differ.

`republish` plays the telemetry topics back on zenoh at `speed` × real time for the
dashboards; `into_mock` sends the recorded commands into the mock testbed (real drivers,
mock devices, same seed and scenario) and compares the trajectory it gives with the
recorded estimates.

Not reproduced: an injected tick-time overrun storm (the mock's fault schedule loads
the tick, not the data) and anything the loop read from the wall clock.
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from testbed.backends import backend_for
from testbed.backends.replay import EndOfRecording
from testbed.backends.replay_bus import RecordedFrame
from testbed.config import TestbedConfig, parse_config
from testbed.loop.runtime import Observer
from testbed.messages import GripperCommand, JointCommand, JointMode, ValveCommand
from testbed.mission.assembly import RunSpec, build_runtime
from testbed.mission.scenario import Scenario, parse_scenario
from testbed.model import RobotParams
from testbed.recording.mcap_file import CAN_TOPIC, Recording, RecordingError, read_recording
from testbed.recording.run_metadata import MetadataError, RunMetadata
from testbed.recording.run_tap import VISION_RESULTS
from testbed.recording.truth_states import TRUTH_STATES, is_truth_mode, replay_refusal
from testbed.telemetry.keys import key
from testbed.telemetry.payloads import record_from_payload


class ReplayError(Exception):
    """The file cannot be replayed (not a run recording, no loop data); the message says why."""


@dataclass
class RunRecord:
    """What a replay needs from a recording, decoded."""

    path: Path
    meta: RunMetadata  # the "run" record
    cfg: TestbedConfig
    scenario: Scenario | None  # None: a run on the physical testbed
    target: np.ndarray  # (x, y, θ) where the rod was to be placed
    params: RobotParams
    frames: list[RecordedFrame]
    vision: list[tuple[float, object]]  # (arrival time, VisionResult)
    commands: list[dict]  # control/commands payloads, one per tick, in order
    operator: list[dict]  # operator events (start, abort, estop, target, fault_reset)
    result: dict | None  # the run's result JSON (None: the run did not finish writing)
    damage: str | None  # where a truncated or damaged file stopped
    states: list[tuple[float, object]] = field(default_factory=list)  # truth modes: (tick, RobotState)

    @property
    def options(self) -> dict:
        return self.meta.options


def load_run(path: str | Path) -> RunRecord:
    """Decode a run's MCAP (tolerant: a truncated file gives what it holds up to its damage)."""
    rec = read_recording(path, tolerant=True)
    try:
        meta = RunMetadata.from_record(rec.run, where=str(path))
        cfg = parse_config(tomllib.loads(meta.config_toml), source=f"{path}: run metadata config_toml")
        # a mock run has its scenario; a hardware run only its target (the world was real)
        scenario = (parse_scenario(meta.scenario_doc, cfg, source=f"{path}: scenario_json")
                    if meta.scenario_doc is not None else None)
        target = np.asarray(scenario.target_pose if scenario is not None else meta.target, float)
        params = RobotParams(**meta.controller_params)
    except MetadataError as e:
        raise ReplayError(str(e)) from None
    except (ValueError, TypeError) as e:
        raise ReplayError(f"{path}: run metadata: {e}") from None
    frames: list[RecordedFrame] = []
    vision: list[tuple[float, object]] = []
    commands: list[dict] = []
    operator: list[dict] = []
    states: list[tuple[float, object]] = []
    for m in _messages(rec, (CAN_TOPIC, VISION_RESULTS, "control/commands", "events", TRUTH_STATES)):
        d = m.data
        if m.topic == TRUTH_STATES:
            states.append((m.t, record_from_payload(d)))
        elif m.topic == CAN_TOPIC:
            try:
                f = RecordedFrame.from_payload(d)
            except ValueError as e:
                raise ReplayError(f"{path}: {e}") from None
            frames.append(replace(f, t=m.t, stamp=f.t))  # delivered at the tick the master saw it
        elif m.topic == VISION_RESULTS:
            vision.append((float(d["t_arrival"]), record_from_payload(d)))
        elif m.topic == "control/commands":
            commands.append(d)
        elif d.get("kind") == "operator":
            operator.append(d)
    if not commands:
        raise ReplayError(f"{path}: no control/commands in the recording: nothing to replay")
    result = json.loads(rec.metadata["result"]["json"]) if "result" in rec.metadata else None
    damage = f"offset {rec.damage.offset}: {rec.damage.problem}" if rec.damage else None
    return RunRecord(Path(path), meta, cfg, scenario, target, params, frames, vision, commands, operator, result,
                     damage, states)


def _messages(rec: Recording, topics):
    try:
        yield from rec.messages(topics)
    except RecordingError as e:
        raise ReplayError(str(e)) from None


@dataclass
class ReplaySummary:
    path: str
    ticks: int
    differing_ticks: int
    differences: list[dict]
    can: dict
    outcome: str
    reason: str
    recorded_outcome: str | None
    recorded_reason: str | None
    sim_time_s: float
    wall_time_s: float
    end: str  # "loop ended" / why it stopped early
    damage: str | None = None
    extra: dict = field(default_factory=dict)
    unreplayed_ticks: int = 0  # recorded ticks after the replayed loop ended (not in `ticks`)

    @property
    def identical(self) -> bool:
        return (self.differing_ticks == 0 and self.unreplayed_ticks == 0 and self.can.get("identical", False)
                and self.outcome == self.recorded_outcome and self.reason == self.recorded_reason)

    def as_dict(self) -> dict:
        return {k: v for k, v in vars(self).items()} | {"identical": self.identical}


def replay(path: str | Path, observers: Sequence[Observer] = ()) -> ReplaySummary:
    """Closed-loop replay of a recorded mock run; see the module docstring.

    `observers` also watch the loop (the CLI's progress): one with `bind(runtime)` is given the
    runtime, one with `expect(t_end)` the recording's last tick, where the replay should end."""
    wall0 = time.perf_counter()
    run = load_run(path)
    meta = run.meta
    refusal = replay_refusal(meta.options, bool(run.states))
    if refusal is not None:
        raise ReplayError(f"{path}: {refusal}")
    # the run's state source: its EKF on the recorded sensors, or the states recorded in truth mode
    asm = build_runtime(RunSpec(
        cfg=run.cfg, backend="replay", backend_args={"run": run}, target=tuple(run.target),
        estimator="measured" if is_truth_mode(meta.options) else "ekf", params=run.params,
        wait_for_start=bool(meta.option("wait_for_start")), max_time=float(meta.option("max_time")),
        settle_after_end=float(meta.option("settle_after_end")), observers=tuple(observers)))
    io, runtime = asm.io, asm.runtime
    io.runtime = runtime  # the replay compares the loop's wrench and gives it the recorded commands
    for obs in observers:
        if callable(getattr(obs, "expect", None)):
            obs.expect(float(run.commands[-1]["t"]))
    why = "loop ended"
    try:
        end = asm.run(before_close=io.finish)
        outcome, reason, t_end = end.outcome, end.reason, end.t_stop
    except EndOfRecording as e:
        why = str(e)
        sup = runtime.ctl.supervisor
        outcome, reason = sup.outcome or "incomplete", sup.reason if sup.outcome else "end of recording"
        t_end = io.now()
    rec = run.result or {}
    can_rep = io.replay_bus.report()
    can_doc = {k: getattr(can_rep, k) for k in can_rep.__dataclass_fields__} | {
        "differences": [str(d) for d in can_rep.differences]}
    return ReplaySummary(str(path), io.ticks, io.differing, io.differences, can_doc,
                        outcome, reason, rec.get("outcome"), rec.get("reason"),
                        t_end - run.commands[0]["t"], time.perf_counter() - wall0, why, run.damage,
                        unreplayed_ticks=io.unreplayed)


# -- republishing for dashboards -----------------------------------------------------------
REPLAY_ONLY = (CAN_TOPIC, VISION_RESULTS, TRUTH_STATES)  # recording channels that are not telemetry


def republish(path: str | Path, session, speed: float = 1.0, *,
              sleep: Callable[[float], None] = time.sleep, clock: Callable[[], float] = time.perf_counter) -> dict:
    """Put the recorded telemetry on zenoh (testbed/<robot>/<topic>) at `speed` × real time;
    returns counts. The keys and payloads are the live ones, so a dashboard cannot tell."""
    if not (speed > 0 and math.isfinite(speed)):
        raise ValueError(f"speed must be a positive number, got {speed}")
    rec = read_recording(path, tolerant=True)
    cfg = parse_config(tomllib.loads(rec.run["config_toml"])) if "config_toml" in rec.run else None
    robot = cfg.robot.name if cfg is not None else "dualarm"
    topics = [t for t in rec.topics if t not in REPLAY_ONLY]
    token = session.liveliness().declare_token(key(robot, "alive/replay"))
    pubs = {t: session.declare_publisher(key(robot, t)) for t in topics}
    sent, t0_log, t0_wall = 0, None, clock()
    try:
        for topic, log_ns, data in rec.raw_messages(topics):
            tl = log_ns * 1e-9
            if t0_log is None:
                t0_log = tl
            lag = (tl - t0_log) / speed - (clock() - t0_wall)
            if lag > 0.002:
                sleep(lag)
            pubs[topic].put(data)  # the recorded JSON as it was published
            sent += 1
    except RecordingError as e:
        raise ReplayError(str(e)) from None
    finally:
        for p in pubs.values():
            p.undeclare()
        token.undeclare()
    return {"messages": sent, "topics": len(topics), "wall_s": clock() - t0_wall,
            "damage": None if rec.damage is None else rec.damage.offset}


# -- recorded commands into the mock --------------------------------------------------------
def into_mock(path: str | Path) -> dict:
    """Send the recorded commands, tick by tick, through the real drivers into a mock testbed
    built like the run's (scenario, seed, imperfections); compare its trajectory with the
    recorded estimates (base position and attitude, at the recorded state samples)."""
    from testbed.mission.sim import RunOptions, make_plant  # noqa: PLC0415  the mock (MuJoCo) only for --into-mock

    run = load_run(path)
    if run.scenario is None:
        raise ReplayError(f"{path}: a run on the physical testbed: --into-mock needs the mock's scenario")
    cfg = run.cfg
    opts = RunOptions(seed=int(run.meta.option("seed")), imperfections=bool(run.meta.option("imperfections")))
    plant = make_plant(cfg, run.scenario, opts)
    io = backend_for("mock-bus")(cfg, plant, opts.seed)
    rec = read_recording(path, tolerant=True)
    est = {round(float(m.data["t"]), 6): m.data for m in _messages(rec, "state")}
    errs, angs = [], []
    try:
        io.start(io.now())
        for c in run.commands:
            t = float(c["t"])
            io.measurements(t)
            for cmd in _commands_from(c, t):
                (io.send_joint if isinstance(cmd, JointCommand) else
                 io.send_valves if isinstance(cmd, ValveCommand) else io.send_grippers)(cmd)
            s = est.get(round(t, 6))
            if s is not None:
                tr = plant.truth()
                q = np.asarray(s["q"], float)
                errs.append(math.hypot(q[5] - tr.q[5], q[6] - tr.q[6]))
                angs.append(abs(math.remainder(q[4] - tr.q[4], 2 * math.pi)))
            io.advance(t + 1.0 / cfg.rates.joint_loop)
    finally:
        io.close()
    e, a = np.asarray(errs), np.asarray(angs)
    return {"ticks": len(run.commands), "samples": int(e.size),
            "base_position_rms_m": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
            "base_position_max_m": float(e.max()) if e.size else None,
            "base_attitude_max_rad": float(a.max()) if a.size else None}


def _commands_from(c: dict, t: float) -> list:
    out: list = []
    if c.get("joint_mode") is not None:
        pos = c.get("joint_position")
        out.append(JointCommand(t, JointMode(c["joint_mode"]), np.asarray(c["joint_torque"], float),
                                None if pos is None else np.asarray(pos, float)))
    if c.get("valve_on_times") is not None:
        out.append(ValveCommand(t, np.asarray(c["valve_on_times"], float), float(c["valve_period"])))
    if c.get("grippers_close") is not None:
        out.append(GripperCommand(t, tuple(bool(x) for x in c["grippers_close"])))
    return out


__all__ = ["ReplayError", "ReplaySummary", "RunRecord", "into_mock", "load_run",
           "replay", "republish"]
