"""Telemetry over zenoh (DESIGN §6): key tree, JSON payloads and their schemas, the
session, a publisher that never blocks the control loop, liveliness, and the
`config` / `status` / `cmd/*` queryables.

Threading: nothing here runs Python in a zenoh callback. Queries land in bounded
ring channels inside zenoh and are answered by `Telemetry.poll()`, which the runtime
calls once per supervisor tick from its own loop; so command handlers run in the
loop's thread, between ticks, and an e-stop is acted on within one tick.
"""

from __future__ import annotations

import json
import math
import socket
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np
import zenoh

from testbed.config import TestbedConfig, ZenohConfig
from testbed.json_payload import encode, finite_list
from testbed.messages import (
    BaseWrench,
    Event,
    GripperCommand,
    GripperState,
    GripPointsObservation,
    GyroMeasurement,
    JointCommand,
    JointMeasurement,
    PoseObservation,
    RobotState,
    ValveCommand,
    ValveState,
)
from testbed.telemetry.commands import COMMANDS, CommandReply, Handler, dispatch

# -- key tree -------------------------------------------------------------------
# Published topics (relative to testbed/<robot>/) and the schemas each may carry.
TOPICS: dict[str, tuple[str, ...]] = {
    "state": ("testbed.state",),
    "truth": ("testbed.state",),
    "measurements/joints": ("testbed.joints",),
    "measurements/gyro": ("testbed.gyro",),
    "measurements/valves": ("testbed.valves",),
    "measurements/grippers": ("testbed.grippers",),
    "vision/observations": ("testbed.pose_observation", "testbed.grip_points_observation"),
    "control/phase": ("testbed.phase",),
    "control/setpoint": ("testbed.setpoint",),
    "control/commands": ("testbed.commands",),
    "control/errors": ("testbed.errors",),
    "health": ("testbed.health",),
    "safety": ("testbed.safety",),
    "events": ("testbed.event",),
}
# status is declared last: declarations reach a peer in order over its link, so a client
# that gets a status reply can already reach every cmd/* queryable (its readiness signal).
QUERYABLES = tuple(f"cmd/{c}" for c in COMMANDS) + ("config", "status")
ON_CHANGE = "change"  # rate of a topic published only when its content changes
EVERY = "every"  # rate of a topic published on every occurrence (events, observations)


def key(robot: str, rel: str) -> str:
    """Full key of a topic, queryable or liveliness token: testbed/<robot>/<rel>."""
    return f"testbed/{robot}/{rel}"


def alive_key(robot: str, node: str) -> str:
    return key(robot, f"alive/{node}")


def topic_rates(cfg: TestbedConfig) -> dict[str, float | str]:
    """Publication rate of every topic: Hz, ON_CHANGE or EVERY (the recording keeps all)."""
    state = cfg.rates.telemetry_state
    rates: dict[str, float | str] = {k: state for k in TOPICS}
    rates.update({"health": cfg.rates.telemetry_health, "control/phase": ON_CHANGE,
                  "safety": ON_CHANGE, "events": EVERY, "vision/observations": EVERY})
    return rates


# -- schemas --------------------------------------------------------------------
def _schema_dir():
    return resources.files("testbed") / "data" / "schemas"


@cache
def schema_names() -> tuple[str, ...]:
    """Every payload schema shipped in testbed/data/schemas ("testbed.state", ...)."""
    return tuple(sorted(f"testbed.{p.name[:-5]}" for p in _schema_dir().iterdir()
                        if p.name.endswith(".json")))


@cache
def schema_text(name: str) -> str:
    """The JSON Schema of payload `name` ("testbed.state"), as shipped."""
    if name not in schema_names():
        raise KeyError(f"no schema {name!r} (known: {', '.join(schema_names())})")
    return (_schema_dir() / f"{name.removeprefix('testbed.')}.json").read_text(encoding="utf-8")


def load_schema(name: str) -> dict:
    return json.loads(schema_text(name))


# -- payloads -------------------------------------------------------------------
def _f(x: float) -> float | None:
    """A JSON number; NaN and infinities (not JSON) become null."""
    x = float(x)
    return x if math.isfinite(x) else None


def _b(a: Iterable[bool]) -> list[bool]:
    return [bool(x) for x in a]


def _s(x: object) -> str:
    return x.value if isinstance(x, Enum) else str(x)


def _head(schema: str, t: float) -> dict:
    return {"schema": schema, "t": float(t)}


def state_payload(s: RobotState) -> dict:
    """`state` (and `truth` in the mock) from a RobotState."""
    return _head("testbed.state", s.t) | {
        "source": s.source, "q": finite_list(s.q), "qd": finite_list(s.qd), "object_pose": finite_list(s.object_pose),
        "object_vel": finite_list(s.object_vel), "grasped": bool(s.grasped)}


def joints_payload(m: JointMeasurement) -> dict:
    return _head("testbed.joints", m.t) | {
        "position": finite_list(m.position), "velocity": finite_list(m.velocity), "torque": finite_list(m.torque),
        "valid": _b(m.valid)}


def gyro_payload(m: GyroMeasurement) -> dict:
    return _head("testbed.gyro", m.t) | {
        "rate": _f(m.rate), "temperature": _f(m.temperature), "counter": int(m.counter),
        "status": int(m.status)}


def valves_payload(m: ValveState) -> dict:
    return _head("testbed.valves", m.t) | {
        "supply_pressure": _f(m.supply_pressure), "open_mask": int(m.open_mask),
        "counter": int(m.counter), "watchdog_tripped": bool(m.watchdog_tripped)}


def grippers_payload(m: GripperState) -> dict:
    return _head("testbed.grippers", m.t) | {"closed": _b(m.closed), "holding": _b(m.holding)}


def pose_observation_payload(o: PoseObservation) -> dict:
    return _head("testbed.pose_observation", o.t) | {
        "body": o.body, "pose": finite_list(o.pose), "cov": finite_list(o.cov), "n_markers": int(o.n_markers)}


def grip_points_payload(o: GripPointsObservation) -> dict:
    return _head("testbed.grip_points_observation", o.t) | {
        "points": finite_list(o.points), "approach": finite_list(o.approach), "cov": finite_list(o.cov)}


def observation_payload(o: PoseObservation | GripPointsObservation) -> dict:
    """Either vision record, for `vision/observations`."""
    return pose_observation_payload(o) if isinstance(o, PoseObservation) else grip_points_payload(o)


def phase_payload(t: float, phase: object, step: str = "", reason: object = "") -> dict:
    """`control/phase`: phase and step names (Enums give their value)."""
    return _head("testbed.phase", t) | {"phase": _s(phase), "step": str(step), "reason": _s(reason)}


def setpoint_payload(t: float, sp, maneuver=None) -> dict:
    """`control/setpoint` from a testbed.control.laws.Setpoint (duck-typed), with the
    maneuver under way (a testbed.control.maneuvers.Maneuver: start and end poses) if given."""
    out = _head("testbed.setpoint", t) | {
        "joints": finite_list(sp.joints), "joints_rate": finite_list(sp.joints_rate),
        "centroid": finite_list(sp.centroid), "centroid_vel": finite_list(sp.centroid_vel),
        "theta0": _f(sp.theta0), "theta0_rate": _f(sp.theta0_rate)}
    if maneuver is not None:
        a, b = maneuver.start, maneuver.end_pose()
        out["maneuver"] = {"name": str(maneuver.name), "start": finite_list([*a.centroid, a.theta0]),
                           "goal": finite_list([*b.centroid, b.theta0])}
    return out


def commands_payload(t: float, joints: JointCommand | None = None, wrench: BaseWrench | None = None,
                     valves: ValveCommand | None = None, grippers: GripperCommand | None = None) -> dict:
    """`control/commands`: what was sent this tick; parts not sent are null."""
    return _head("testbed.commands", t) | {
        "joint_mode": joints.mode.value if joints else None,
        "joint_torque": finite_list(joints.torque) if joints else None,
        "joint_position": finite_list(joints.position) if joints and joints.position is not None else None,
        "base_force": finite_list(wrench.force) if wrench else None,
        "base_torque": _f(wrench.torque) if wrench else None,
        "valve_on_times": finite_list(valves.on_times) if valves else None,
        "valve_period": _f(valves.period) if valves else None,
        "grippers_close": _b(grippers.close) if grippers else None}


def errors_payload(t: float, errors: Mapping[str, float]) -> dict:
    """`control/errors`: named tracking errors in SI units (e.g. "centroid_m": 0.002)."""
    return _head("testbed.errors", t) | {"errors": {str(k): _f(v) for k, v in errors.items()}}


def health_payload(t: float, node: str, status: Literal["ok", "degraded", "fault"], *,
                   loop_period_s: float, loop_max_s: float, overruns: int,
                   telemetry_dropped: int = 0,
                   checks: Mapping[str, bool | float | str | None] | None = None) -> dict:
    def check(v):
        return _f(v) if isinstance(v, float) else v
    return _head("testbed.health", t) | {
        "node": node, "status": status,
        "loop": {"period_s": _f(loop_period_s), "max_s": _f(loop_max_s), "overruns": int(overruns)},
        "telemetry_dropped": int(telemetry_dropped),
        "checks": {str(k): check(v) for k, v in (checks or {}).items()}}


def safety_payload(status) -> dict:
    """`safety` from a testbed.loop.safety.SafetyStatus (duck-typed): the stage's state, the latched
    trips, and the stop of the base as actuated and as the estimate shows it (null before one)."""
    stop, rest = status.stop, status.rest
    return _head("testbed.safety", status.t) | {
        "state": _s(status.state), "active": [_s(r) for r in status.active], "braking": bool(status.braking),
        "limited": [str(x) for x in status.limited],
        "stop": None if stop is None else {k: _f(v) if isinstance(v, float) else v
                                           for k, v in stop.as_dict().items()},
        "rest": None if rest is None else {k: _f(v) if isinstance(v, float) else v
                                           for k, v in rest.as_dict().items()}}


def event_payload(e: Event) -> dict:
    return _head("testbed.event", e.t) | {"kind": e.kind, "reason": _s(e.reason),
                                           "detail": json.loads(encode(e.detail))}


def status_payload(t: float, robot: str, node: str, state: str, phase: object = "",
                   detail: Mapping | None = None) -> dict:
    """Reply of the `status` queryable."""
    return _head("testbed.status", t) | {"robot": robot, "node": node, "state": state,
                                          "phase": _s(phase), "detail": dict(detail or {})}


def config_payload(t: float, cfg: TestbedConfig) -> dict:
    """Reply of the `config` queryable: the validated configuration."""
    return _head("testbed.config", t) | {"robot": cfg.robot.name, "config": cfg.model_dump(mode="json")}


def can_frame_payload(t: float, arbitration_id: int, data: bytes, *, is_extended: bool = False,
                      bus: str = "can0", is_rx: bool = True, is_error: bool = False) -> dict:
    """A raw CAN frame (recording channel `can/frames`); `is_error` only when it is one."""
    data = bytes(data)
    return _head("testbed.can_frame", t) | {
        "bus": bus, "id": int(arbitration_id), "is_extended": bool(is_extended), "dlc": len(data),
        "data": data.hex(), "is_rx": bool(is_rx)} | ({"is_error": True} if is_error else {})


def vision_result_payload(res, t_arrival: float) -> dict:
    """A frame's testbed.estimation.vision.VisionResult as handed to the estimator at
    `t_arrival` (recording channel `vision/results`: replay feeds it back then)."""
    return _head("testbed.vision_result", res.t) | {
        "t_arrival": float(t_arrival), "frame": int(res.frame), "source": str(res.source),
        "reason": res.reason or "", "observations": [observation_payload(o) for o in res.observations]}


# -- payloads back to records (replay, remote vision) -----------------------------
def _a(x: list | None) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in x] if x and not isinstance(x[0], list)
                    else [[np.nan if v is None else v for v in r] for r in (x or [])], dtype=float)


def _ff(x: float | None) -> float:
    return math.nan if x is None else float(x)


def record_from_payload(p: Mapping) -> object:
    """The testbed.messages record a payload was built from (exact floats: JSON keeps
    the shortest repr, which round-trips); KeyError for payloads with no record."""
    schema, t = p["schema"], float(p["t"])
    if schema == "testbed.state":
        return RobotState(t, _a(p["q"]), _a(p["qd"]), _a(p["object_pose"]), _a(p["object_vel"]),
                          bool(p["grasped"]), p["source"])
    if schema == "testbed.joints":
        return JointMeasurement(t, _a(p["position"]), _a(p["velocity"]), _a(p["torque"]),
                                np.array(p["valid"], dtype=bool))
    if schema == "testbed.gyro":
        return GyroMeasurement(t, _ff(p["rate"]), _ff(p["temperature"]), int(p["counter"]), int(p["status"]))
    if schema == "testbed.valves":
        return ValveState(t, _ff(p["supply_pressure"]), int(p["open_mask"]), int(p["counter"]),
                          bool(p["watchdog_tripped"]))
    if schema == "testbed.grippers":
        return GripperState(t, tuple(p["closed"]), tuple(p["holding"]))
    if schema == "testbed.pose_observation":
        return PoseObservation(t, p["body"], _a(p["pose"]), _a(p["cov"]), int(p["n_markers"]))
    if schema == "testbed.grip_points_observation":
        return GripPointsObservation(t, _a(p["points"]), _a(p["approach"]), _a(p["cov"]))
    if schema == "testbed.event":
        return Event(t, p["kind"], p["reason"], dict(p["detail"]))
    if schema == "testbed.vision_result":
        from testbed.estimation.vision import VisionResult
        return VisionResult(int(p["frame"]), t, p["source"], [],
                            [record_from_payload(o) for o in p["observations"]], p["reason"] or None)
    raise KeyError(f"no record type for payload schema {schema!r}")


class Inbox:
    """A subscription whose samples wait in a bounded ring inside zenoh (oldest dropped,
    zenoh never blocked, no Python callback) until the loop drains them: e.g. the
    runtime taking `vision/observations` from a vision node on another machine.
    """

    def __init__(self, session: zenoh.Session, robot: str, rel: str, capacity: int = 64):
        self._sub = session.declare_subscriber(key(robot, rel), zenoh.handlers.RingChannel(capacity))
        self.malformed = 0

    def drain(self, max_items: int = 1000) -> list:
        """Records received since the last call (decoded; malformed samples counted, skipped)."""
        out = []
        while len(out) < max_items:
            sample = self._sub.try_recv()
            if sample is None:
                break
            try:
                out.append(record_from_payload(json.loads(sample.payload.to_bytes())))
            except (ValueError, KeyError, TypeError, IndexError):
                self.malformed += 1
        return out

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass


# -- rate limiting --------------------------------------------------------------
class RateLimiter:
    """Admits samples at most `rate_hz` per second of *run* time (the payload's t),
    on a fixed grid so a 50 Hz topic on a 250 Hz loop takes every 5th tick.

    Deterministic (no wall clock): the same run publishes the same samples.
    """

    def __init__(self, rate_hz: float):
        if not rate_hz > 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate_hz}")
        self.period = 1.0 / rate_hz
        self._next: float | None = None

    def would_admit(self, t: float) -> bool:
        # tick times are sums of floats: allow a hair of slack on the grid
        return self._next is None or t >= self._next - 1e-6 * self.period

    def admit(self, t: float) -> bool:
        eps = 1e-6 * self.period
        if not self.would_admit(t):
            return False
        nxt = (self._next if self._next is not None else t) + self.period
        # after a gap (or a clock jump) restart the grid from now instead of bursting
        self._next = nxt if nxt > t + eps else t + self.period
        return True


class ChangeFilter:
    """Admits a sample only when its content (all but `t`) differs from the last one."""

    def __init__(self):
        self._last: object = None

    def admit(self, payload: Mapping) -> bool:
        content = {k: v for k, v in payload.items() if k != "t"}
        if content == self._last:
            return False
        self._last = content
        return True


# -- session --------------------------------------------------------------------
LAB_CONFIG = "zenoh_lab.json5"
DROP_WAIT_US = 100  # µs


def lab_config_path() -> Path:
    """The shipped "lab" zenoh config (user/password authentication and ACL)."""
    return Path(str(resources.files("testbed") / "data" / LAB_CONFIG))


def free_port() -> int:
    """A TCP port on 127.0.0.1 free right now (for tests and Monte Carlo workers)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def zenoh_config(zc: ZenohConfig, *, listen: list[str] | None = None, connect: list[str] | None = None,
                 mode: str | None = None, users_file: str | Path | None = None) -> zenoh.Config:
    """A zenoh.Config from the [zenoh] section: mode and endpoints (arguments override
    them), multicast scouting always off, and with `acl_file` (a json5 such as the lab
    config) as the base; `user`/`password` authenticate this session, `users_file` (a
    `user:password` per line; the argument, else the section's) makes it check the
    sessions that connect to it.
    """
    if zc.acl_file:
        try:
            text = Path(zc.acl_file).read_text(encoding="utf-8")
        except OSError as e:
            raise ValueError(f"zenoh.acl_file: cannot read {zc.acl_file}: {e.strerror}") from None
        try:
            conf = zenoh.Config.from_json5(text)
        except zenoh.ZError as e:
            raise ValueError(f"zenoh.acl_file: {zc.acl_file} is not a valid zenoh config: {e}") from None
    else:
        conf = zenoh.Config()
    mode = mode or zc.mode
    conf.insert_json5("mode", json.dumps(mode))
    # never scout by multicast: it would reach every host on the LAN (DESIGN §8)
    conf.insert_json5("scouting/multicast/enabled", "false")
    # a DROP put waits this long for room in a full queue before dropping (zenoh's
    # defaults, 1 ms and 50 ms for fragmented samples, would eat a 4 ms tick)
    conf.insert_json5("transport/link/tx/queue/congestion_control/drop",
                      json.dumps({"wait_before_drop": DROP_WAIT_US,
                                  "max_wait_before_drop_fragments": 4 * DROP_WAIT_US}))
    conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen if listen is None else listen)
                                                     if mode != "client" else []))
    conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect if connect is None else connect)))
    if zc.user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(zc.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(zc.password or ""))
    users_file = users_file if users_file is not None else zc.users_file
    if users_file is not None:
        # zenoh reads it only when the session opens, with an error that does not name it
        try:
            Path(users_file).read_bytes()
        except OSError as e:
            raise ValueError(f"zenoh.users_file: cannot read {users_file}: {e.strerror}") from None
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users_file)))
    return conf


def _taken(listen: list[str]) -> list[str]:
    """The tcp listen endpoints whose port someone else already holds."""
    taken = []
    for ep in listen:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.split("#")[0].rpartition(":")
        if proto != "tcp" or not port.isdigit():
            continue
        with socket.socket(socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET) as s:
            try:
                s.bind((host.strip("[]"), int(port)))
            except OSError:
                taken.append(ep)
    return taken


def open_session(zc: ZenohConfig, *, on_port_taken: Literal["join", "no-listen"] = "join",
                 listen: list[str] | None = None, connect: list[str] | None = None,
                 users_file: str | Path | None = None,
                 log: Callable[[str], None] | None = None) -> zenoh.Session:
    """Open a zenoh session from the [zenoh] section; the caller must close it.

    If a listen port is taken (another run holds it), says so in one line and goes
    on without that listener: "join" connects to the holder instead (so dashboards on
    that port still see this run), "no-listen" keeps only the configured `connect`.
    """
    listen = list(zc.listen if listen is None else listen)
    connect = list(zc.connect if connect is None else connect)
    try:
        return zenoh.open(zenoh_config(zc, listen=listen, connect=connect, users_file=users_file))
    except zenoh.ZError as e:
        if "in use" not in str(e) or zc.mode == "client":
            raise
    taken = _taken(listen) or listen
    keep = [ep for ep in listen if ep not in taken]
    if on_port_taken == "join":
        connect = connect + [ep for ep in taken if ep not in connect]
        how = f"connecting to {', '.join(taken)} instead"
    else:
        how = "going on without it" + (f", connecting to {', '.join(connect)}" if connect else "")
    (log or _stderr)(f"zenoh: listen endpoint {', '.join(taken)} is taken (another run?); {how}")
    return zenoh.open(zenoh_config(zc, listen=keep, connect=connect, users_file=users_file))


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


# -- telemetry node -------------------------------------------------------------
@dataclass
class PublishStats:
    sent: int = 0
    skipped: int = 0  # held back by the rate limiter or unchanged
    failed: int = 0  # zenoh refused the put (session closing)
    per_topic: dict[str, int] = field(default_factory=dict)


class Telemetry:
    """One node's telemetry: publishers for TOPICS, its liveliness token, and (after
    `serve`) the config/status/cmd queryables answered by `poll`.

    Publishing never blocks: congestion control DROP (a slow subscriber loses samples,
    the loop never waits) and express (no batching delay). The node does not own the
    session; close it after `close()`.
    """

    def __init__(self, session: zenoh.Session, cfg: TestbedConfig, node: str = "runtime",
                 rates: Mapping[str, float | str] | None = None):
        self.session = session
        self.cfg = cfg
        self.robot = cfg.robot.name
        self.node = node
        self.stats = PublishStats()
        self._limits: dict[str, RateLimiter | ChangeFilter | None] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}
        for rel, rate in (rates or topic_rates(cfg)).items():
            if rel not in TOPICS:
                raise KeyError(f"unknown telemetry topic {rel!r} (known: {', '.join(TOPICS)})")
            self._limits[rel] = (ChangeFilter() if rate == ON_CHANGE else None if rate == EVERY
                                 else RateLimiter(float(rate)))
            self._pubs[rel] = session.declare_publisher(
                key(self.robot, rel), encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP, express=True,
                priority=zenoh.Priority.INTERACTIVE_HIGH if rel in ("events", "control/phase")
                else zenoh.Priority.DATA)
        self._token = session.liveliness().declare_token(alive_key(self.robot, node))
        self._queryables: dict[str, zenoh.Queryable] = {}
        self._handlers: Mapping[str, Handler] = {}
        self._status: Callable[[], dict] | None = None
        self._clock: Callable[[], float] = lambda: 0.0
        self._closed = False

    def due(self, rel: str, t: float) -> bool:
        """Whether a rate-limited topic would take a sample at t (build it only then)."""
        lim = self._limits[rel]
        return not isinstance(lim, RateLimiter) or lim.would_admit(t)

    def publish(self, rel: str, payload: Mapping) -> bool:
        """Publish `payload` on testbed/<robot>/<rel> if its rate allows; True if sent."""
        lim = self._limits[rel]
        if (isinstance(lim, RateLimiter) and not lim.admit(payload["t"])) or (
                isinstance(lim, ChangeFilter) and not lim.admit(payload)):
            self.stats.skipped += 1
            return False
        try:
            self._pubs[rel].put(encode(payload))
        except zenoh.ZError:
            self.stats.failed += 1
            return False
        self.stats.sent += 1
        self.stats.per_topic[rel] = self.stats.per_topic.get(rel, 0) + 1
        return True

    # -- queryables --
    def serve(self, handlers: Mapping[str, Handler], status: Callable[[], dict],
              clock: Callable[[], float], capacity: int = 32) -> None:
        """Declare config, status and cmd/* queryables; `handlers` maps command names
        (start, abort, estop, target, fault_reset) to the runtime's callables, `status` gives the
        status payload (see status_payload), `clock` the run time for replies.
        Queries wait in ring channels of `capacity` (a flood drops the oldest, never
        blocks zenoh) until `poll`.
        """
        self._handlers, self._status, self._clock = handlers, status, clock
        for rel in QUERYABLES:
            self._queryables[rel] = self.session.declare_queryable(
                key(self.robot, rel), zenoh.handlers.RingChannel(capacity), complete=True)

    def poll(self, max_queries: int = 64) -> int:
        """Answer pending queries now, in the caller's thread; returns how many."""
        n = 0
        for rel, q in self._queryables.items():
            while n < max_queries:
                query = q.try_recv()
                if query is None:
                    break
                with query:
                    self._reply(rel, query)
                n += 1
        return n

    def _reply(self, rel: str, query: zenoh.Query) -> None:
        try:
            body = encode(self._answer(rel, query))
        except Exception as e:  # a status provider's bug must not stop the control loop
            body, err = None, f"{rel} failed: {type(e).__name__}: {e}"
        try:
            if body is not None:
                query.reply(key(self.robot, rel), body, encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                query.reply_err(err.encode())
        except zenoh.ZError:  # the querier is gone or the session is closing
            self.stats.failed += 1

    def _answer(self, rel: str, query: zenoh.Query) -> dict:
        t = self._clock()
        if rel == "config":
            return config_payload(t, self.cfg)
        if rel == "status":
            return self._status() if self._status else status_payload(t, self.robot, self.node, "unknown")
        payload = query.payload.to_bytes() if query.payload is not None else None
        return dispatch(rel.removeprefix("cmd/"), payload, self._handlers, self.cfg.table).payload(t)

    def close(self) -> None:
        """Undeclare everything this node declared (the session stays open); idempotent."""
        if self._closed:
            return
        self._closed = True
        for entity in [*self._queryables.values(), *self._pubs.values(), self._token]:
            try:
                entity.undeclare()
            except zenoh.ZError:  # the session was closed first
                pass
        self._queryables.clear()


# -- client side ----------------------------------------------------------------
def send_command(session: zenoh.Session, robot: str, command: str, payload: Mapping | None = None,
                 timeout: float = 2.0) -> CommandReply:
    """Query cmd/<command> and return the node's reply; no reply (nobody serving, or
    not allowed by the ACL) is a refusal saying so.
    """
    body = encode(payload) if payload is not None else b""
    for r in session.get(key(robot, f"cmd/{command}"), payload=body, timeout=timeout):
        if r.ok is not None:
            try:
                d = json.loads(r.ok.payload.to_bytes())
                return CommandReply(str(d["command"]), bool(d["accepted"]), str(d["reason"]))
            except (ValueError, KeyError, TypeError):
                return CommandReply(command, False, "malformed reply from the node")
        return CommandReply(command, False, f"error reply: {r.err.payload.to_string()}")
    return CommandReply(command, False, f"no reply from testbed/{robot}/cmd/{command} within "
                                        f"{timeout:g} s (no node serving it, or not authorized)")


def query_json(session: zenoh.Session, robot: str, rel: str, timeout: float = 2.0) -> dict | None:
    """The first JSON reply of a get on testbed/<robot>/<rel> (config, status), or None."""
    for r in session.get(key(robot, rel), timeout=timeout):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    return None
