"""The telemetry's JSON payloads: one builder per schema from the testbed.messages records
(and the loop's status objects), and back to the records for the replay and remote vision.

Floats are plain JSON numbers (non-finite ones become null); a payload keeps the
shortest repr of each float, so the record it decodes to is exact.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from enum import Enum
from typing import Literal

import numpy as np

from testbed.config import TestbedConfig
from testbed.estimation.vision import VisionResult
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
        return VisionResult(int(p["frame"]), t, p["source"], [],
                            [record_from_payload(o) for o in p["observations"]], p["reason"] or None)
    raise KeyError(f"no record type for payload schema {schema!r}")
