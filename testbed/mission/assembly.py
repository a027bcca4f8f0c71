"""One assembly of a run for `testbed sim`, `testbed run` and `testbed replay`: a `RunSpec`
says what to run, `build_runtime(spec)` wires it (docs/architecture.md §5 "Assembly").

In order: the zenoh session (telemetry, remote vision), the backend by name from
`testbed.backends.BACKENDS`, the run tap (recording with its `RunMetadata`, telemetry), the
pacing, the state source (the EKF on the backend's sensors, or the backend's own measured
state: the mock's truth, a recording's states), the controller cores, the safety stage and the
`Runtime` with its observers. Nothing here imports the mock: a mock backend gets its plant
through `backend_args`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import tomli_w

from testbed.backends import backend_for
from testbed.backends.remote_vision import RemotePipeline
from testbed.config import TestbedConfig
from testbed.loop.dry_run import ClosedValves
from testbed.loop.fusion import FusedState, SensorFusion
from testbed.loop.realtime import PacedIO
from testbed.loop.runtime import START_TIMEOUT, Observer, RunEnd, Runtime, build_controller
from testbed.loop.safety import SafetySupervisor
from testbed.model import RobotParams
from testbed.model.geometry import RobotGeometry
from testbed.recording.run_metadata import RunMetadata, record_run
from testbed.recording.run_tap import RunTap
from testbed.telemetry.keys import EVERY, TOPICS
from testbed.telemetry.publisher import Telemetry
from testbed.telemetry.robot_claim import RobotTaken, open_as_robot
from testbed.telemetry.session import open_session

ESTIMATORS = ("ekf", "measured")  # the EKF on the sensors; the backend's own state (truth, recorded)


@dataclass(frozen=True)
class RunSpec:
    """What to run: the backend and its arguments, the estimator, the mission (target, or the
    scenario it comes from), what is recorded and published, and the run's options."""

    cfg: TestbedConfig
    backend: str  # a name of testbed.backends.BACKENDS
    target: tuple[float, float, float] | None = None  # where the rod goes (x, y, θ); None: no mission
    backend_args: Mapping[str, Any] = field(default_factory=dict)  # the backend's own (plant, camera, ...)
    estimator: str = "ekf"  # see ESTIMATORS
    params: RobotParams | None = None  # the controller's model (default: nominal from the config)
    scenario: str = "hardware"  # its name, in the recording
    scenario_doc: dict | None = None  # the mock's scenario document, in the recording
    seed: int | None = None  # the mock's seed (None: the physical testbed)
    config_toml: str | None = None  # the config as given (None: the parsed config written out)
    options_doc: Mapping[str, Any] = field(default_factory=dict)  # the run's options, in the recording
    record: str | None = None  # the run's MCAP
    telemetry: bool = False  # publish on zenoh and serve config/status/cmd/*
    vision: str = "local"  # "remote": a mock run's frames to a vision node over zenoh
    zenoh_listen: tuple[str, ...] | None = None  # overrides cfg.zenoh.listen
    port_hint: str = "zenoh.listen in the config"  # where a taken port is fixed
    insecure_listen: bool = False  # said in health
    truth: Callable[[], Any] | None = None  # the mock's truth for the `truth` topic (never fed back)
    wait_for_start: bool = False
    start_timeout: float = START_TIMEOUT
    max_time: float = 900.0
    settle_after_end: float = 1.0
    rest_timeout: float = 10.0
    dry_run: str | None = None  # "no_valves": the mission's valves commanded closed
    measured_overruns_trip: bool = False  # the physical testbed: the measured tick times trip
    pace: float = 0.0  # > 0: at most this × real time (a lockstep backend)
    fault_schedule: Callable[[Any], Any] | None = None  # io -> a schedule with tick(t, phase), tick_load(t)
    observers: Sequence[Observer] = ()  # watch the loop (before the tap); one with bind(runtime) is bound

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        if self.vision not in ("local", "remote"):
            raise ValueError(f"vision must be 'local' or 'remote', got {self.vision!r}")

    @property
    def needs_session(self) -> bool:
        return self.telemetry or self.vision == "remote" or self.backend_args.get("camera") == "remote"

    def metadata(self, params: RobotParams, io_name: str) -> RunMetadata:
        """The recording's "run" record of this run."""
        cfg_text = self.config_toml if self.config_toml is not None else tomli_w.dumps(
            self.cfg.model_dump(mode="json", exclude_none=True))
        hardware = self.scenario_doc is None
        return RunMetadata(config_toml=cfg_text, scenario=self.scenario, seed=self.seed,
                           source="hardware" if hardware else "mock", io=None if hardware else io_name,
                           scenario_doc=self.scenario_doc, target=tuple(self.target) if hardware else None,
                           options=dict(self.options_doc), controller_params=asdict(params))


@dataclass
class Assembly:
    """A run wired and ready: `run()` it, then `finish(end, result)` (or `close()`)."""

    spec: RunSpec
    runtime: Runtime
    io: Any  # the backend itself (its own extras: the mock's plant, the hardware's late ticks)
    tap: RunTap | None
    session: Any
    fusion: SensorFusion | None
    schedule: Any
    remote: RemotePipeline | None = None

    @property
    def safety(self) -> SafetySupervisor:
        return self.runtime.safety

    def run(self, before_close: Callable[[], None] | None = None) -> RunEnd:
        """The mission to its end; `before_close` runs while the backend is still open (its bus
        report, a replay's last comparison). The backend is closed whatever happens; the tap
        and the session too if the run raised."""
        s = self.spec
        try:
            end = self.runtime.run(s.max_time, s.settle_after_end, s.rest_timeout)
            if before_close is not None:
                before_close()
        except BaseException:
            self._close_sinks()
            raise
        finally:
            self.io.close()
            if self.remote is not None:
                self.remote.close()
        return end

    def finish(self, end: RunEnd, result: Mapping | None) -> None:
        """The last tick's commands, the events and the result into the tap, then the sinks closed."""
        if self.tap is not None:
            self.tap.finish(end, result)
        self._close_sinks()

    def _close_sinks(self) -> None:
        if self.tap is not None:
            self.tap.close()
        if self.session is not None:
            self.session.close()
            self.session = None


class SessionError(ValueError):
    """The run's zenoh session could not be opened (another node acting as the robot raises
    RobotTaken instead); the message is zenoh's."""


@dataclass
class Backend:
    """The backend of a run, open, with the zenoh session and remote vision it uses."""

    io: Any
    session: Any = None
    remote: RemotePipeline | None = None


def open_backend(spec: RunSpec) -> Backend:
    """The session (if the run needs one), the remote vision node, then the backend by name.
    A failure raises with nothing left open: SessionError / RobotTaken for the session, the
    backend's own errors (bus, drives, camera, calibration) for the rest."""
    session = _session(spec) if spec.needs_session else None
    try:
        remote = _remote_pipeline(spec, session)
        io = backend_for(spec.backend)(spec.cfg, **_backend_args(spec, session, remote))
    except BaseException:
        if session is not None:
            session.close()
        raise
    return Backend(io, session, remote)


def build_runtime(spec: RunSpec) -> Assembly:
    """Wire the run `spec` says; see the module docstring. A session or backend that cannot be
    opened raises (`open_backend`); nothing is left open then."""
    if spec.target is None:
        raise ValueError("a run of the mission needs its target")
    cfg = spec.cfg
    params = spec.params or RobotParams.from_config(cfg)
    geom = RobotGeometry(cfg)
    backend = open_backend(spec)
    io, session, remote = backend.io, backend.session, backend.remote
    schedule = spec.fault_schedule(io) if spec.fault_schedule is not None else None
    tap = _tap(spec, params, io, session) if (spec.record or spec.telemetry) else None
    loop_io = tap.wrap(io) if tap is not None else io
    if spec.pace > 0:
        loop_io = PacedIO(loop_io, spec.pace)
    fusion = SensorFusion(cfg, params) if spec.estimator == "ekf" else None
    if fusion is not None:
        source = FusedState(fusion, loop_io)
    else:
        source = io.measured_state()
        if tap is not None:
            source = tap.record_source(source)  # what a replay needs in place of the truth
    ctl = build_controller(cfg, params, np.asarray(spec.target, float), geom)
    if spec.dry_run == "no_valves":  # the loop told zero on-times, so the estimator and safety stage know no thrust
        ctl.modulator = ClosedValves(ctl.modulator)
    runtime = Runtime(cfg, loop_io, source, ctl, SafetySupervisor(cfg, params, geometry=geom),
                      observers=list(spec.observers) + ([tap] if tap is not None else []),
                      measured_overruns_trip=spec.measured_overruns_trip,
                      tick_load=schedule.tick_load if schedule is not None else None,
                      on_tick=schedule.tick if schedule is not None else None,
                      wait_for_start=spec.wait_for_start, start_timeout=spec.start_timeout)
    if tap is not None:
        tap.bind(runtime)
    for obs in spec.observers:
        if callable(getattr(obs, "bind", None)):  # optional: an observer that also reads the runtime
            obs.bind(runtime)
    return Assembly(spec, runtime, io, tap, session, fusion, schedule, remote)


def _session(spec: RunSpec):
    listen = list(spec.zenoh_listen) if spec.zenoh_listen is not None else None
    try:
        return open_as_robot(spec.cfg.zenoh, spec.cfg.robot.name, opener=open_session, listen=listen,
                             port_hint=spec.port_hint)
    except RobotTaken:
        raise
    except Exception as e:  # noqa: BLE001 - zenoh's errors are one line
        raise SessionError(str(e)) from e


def _remote_pipeline(spec: RunSpec, session) -> RemotePipeline | None:
    """A mock run's vision on a node in another process: its frames published, results awaited."""
    if spec.vision != "remote" or spec.estimator != "ekf":
        return None
    remote = RemotePipeline(session, spec.cfg.robot.name)
    if not remote.wait_for_node():
        remote.close()
        raise ValueError("--vision remote: no vision node (testbed vision --source zenoh --publish) "
                         f"alive under testbed/{spec.cfg.robot.name}/alive/vision within 10 s")
    return remote


def _backend_args(spec: RunSpec, session, remote: RemotePipeline | None) -> dict[str, Any]:
    args = dict(spec.backend_args)
    if remote is not None:
        args["pipeline"] = remote
    if spec.backend == "hardware":
        args["session"] = session  # --camera remote: observations over zenoh
    return args


def _tap(spec: RunSpec, params: RobotParams, io, session) -> RunTap:
    """Telemetry (on the run's session) and/or the MCAP recording with the run's metadata;
    the master's raw CAN frames into the recording."""
    rec = record_run(spec.record, spec.metadata(params, io.name)) if spec.record else None
    telemetry = (Telemetry(session, spec.cfg, node="runtime", rates={k: EVERY for k in TOPICS})
                 if spec.telemetry else None)
    tap = RunTap(spec.cfg, telemetry=telemetry, recorder=rec, truth=spec.truth, insecure_listen=spec.insecure_listen)
    nodes = getattr(io, "nodes", None)  # a backend on CAN (the mock's direct calls have no bus)
    if nodes is not None and rec is not None:
        nodes.bus.add_listener(tap.can_listener(nodes.bus.clock))
    return tap


__all__ = ["ESTIMATORS", "Assembly", "Backend", "RunSpec", "SessionError", "build_runtime", "open_backend"]
