"""Generate docs/configuration.md from the pydantic models of testbed/config_schema.py.

What goes in, per key: the name, the type and range (from the model's annotations and
their pydantic constraints), the default (the literal text of testbed/data/default.toml),
the unit (`UNITS` below: the TOML's SI convention made explicit per key) and the
description (the key's comment in default.toml, the comment above the field in
config_schema.py, else `NOTES` below). The cross-key rules are read from the `Problem(...)`
calls of the rule functions (`_*_problems`) in config.py, so their messages are the
ones `testbed check-config` prints. The output depends only on those files:
running this twice gives the same bytes (tests/integration/test_docs.py checks the file is current).

    .venv/bin/python tools/gen_config_reference.py           # writes docs/configuration.md
    .venv/bin/python tools/gen_config_reference.py --check   # exit 1 if it is out of date
"""

from __future__ import annotations

import argparse
import ast
import inspect
import io
import sys
import tokenize
import tomllib
import types
import typing
from functools import cache
from pathlib import Path

import annotated_types as at
from pydantic import BaseModel

from testbed import config as config_module
from testbed.config import TestbedConfig, default_toml_text

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "configuration.md"

# Units per (model, field). SI inside (docs/architecture.md §3); `_deg` keys are degrees at the edge.
UNITS: dict[tuple[str, str], str] = {
    **{("ArmConfig", k): "m" for k in ("l1", "l2", "lc1", "lc2")},
    **{("ArmConfig", k): "kg" for k in ("m1", "m2")},
    **{("ArmConfig", k): "kg m²" for k in ("I1", "I2")},
    ("RobotConfig", "m0"): "kg", ("RobotConfig", "I0"): "kg m²", ("RobotConfig", "centroid"): "m",
    ("RobotConfig", "w"): "m",
    **{("BaseShapeConfig", k): "m" for k in ("x_range", "y_range", "link_radius", "joint_radius")},
    ("ValveConfig", "position"): "m", ("ValveConfig", "force"): "N",
    **{("ThrustersConfig", k): "s" for k in ("pwm_period", "resolution", "min_on_time", "open_delay",
                                              "close_delay", "isp")},
    ("ThrustersConfig", "supply_pressure"): "Pa",
    ("CanConfig", "bitrate"): "bit/s",
    ("DriveConfig", "encoder_counts"): "counts/rev",
    **{("DriveConfig", k): "N m" for k in ("rated_torque", "max_torque", "friction")},
    ("DriveConfig", "torque_constant"): "N m / N m", ("DriveConfig", "position_offset"): "rad",
    ("DriveConfig", "position_limits"): "rad",
    ("HomingConfig", "window"): "rad", ("HomingConfig", "speeds"): "rad/s",
    ("HomingConfig", "acceleration"): "rad/s²", ("HomingConfig", "offset"): "rad", ("HomingConfig", "timeout"): "s",
    ("DriveSafetyConfig", "quick_stop_deceleration"): "rad/s²", ("DriveSafetyConfig", "max_speed"): "rad/s",
    ("DriveSafetyConfig", "following_error"): "rad", ("DriveSafetyConfig", "following_error_timeout"): "s",
    ("DriveSafetyConfig", "limit_margin_deg"): "°",
    ("DriveTimingConfig", "heartbeat_period"): "s", ("DriveTimingConfig", "heartbeat_consumer"): "s",
    ("ImuConfig", "rate"): "Hz", ("ImuConfig", "noise_density_deg"): "°/s/√Hz",
    ("ImuConfig", "bias_instability_deg_h"): "°/h",
    ("GrippersConfig", "close_time"): "s", ("GrippersConfig", "length"): "m",
    ("GrippersConfig", "capture_tolerance"): "m", ("GrippersConfig", "capture_tolerance_angle_deg"): "°",
    **{("CameraConfig", k): "px" for k in ("width", "height", "fx", "fy", "cx", "cy")},
    ("CameraConfig", "fps"): "Hz", ("CameraConfig", "height_above_table"): "m",
    ("CameraConfig", "position"): "m", ("CameraConfig", "yaw_deg"): "°", ("CameraConfig", "latency"): "s",
    ("CameraConfig", "exposure"): "s", ("CameraConfig", "pixel_noise"): "grey levels",
    **{("MarkerConfig", k): "m" for k in ("position", "size", "height")},
    ("ObjectConfig", "length"): "m", ("ObjectConfig", "width"): "m", ("ObjectConfig", "mass"): "kg",
    ("ObjectConfig", "inertia"): "kg m²", ("ObjectConfig", "gripping_points"): "m",
    ("TableConfig", "size"): "m", ("TableConfig", "keep_out"): "m",
    **{("RatesConfig", k): "Hz" for k in ("joint_loop", "estimator", "supervisor", "valves",
                                          "telemetry_state", "telemetry_health", "physics")},
    ("LimitsConfig", "base_speed"): "m/s", ("LimitsConfig", "base_rate_deg"): "°/s",
    ("LimitsConfig", "approach_speed"): "m/s", ("LimitsConfig", "joint_speed_deg"): "°/s",
    ("LimitsConfig", "angle_margin_deg"): "°",
    **{("ControlConfig", k): "m" for k in ("boundary_layer", "eps_A", "approach_standoff",
                                           "grasp_tolerance")},
    **{("ControlConfig", k): "rad/s" for k in ("translation_bandwidth", "rotation_bandwidth",
                                               "joint_bandwidth")},
    ("ControlConfig", "heading_tolerance_deg"): "°",
    ("SafetyConfig", "stale_joints_cycles"): "joint-loop periods", ("SafetyConfig", "stale_gyro"): "s",
    ("SafetyConfig", "stale_vision"): "s", ("SafetyConfig", "overrun_budget"): "ticks",
    ("ControlConfig", "angular_accel"): "rad/s²", ("ControlConfig", "grasp_angle_tolerance_deg"): "°",
    ("ControlConfig", "back_away_distance"): "m",
    ("ApproachTuning", "cruise_speed"): "m/s", ("ApproachTuning", "creep"): "m",
    ("ApproachTuning", "contact_trigger"): "m",
    ("DriftTuning", "tolerance"): "m", ("DriftTuning", "lookahead"): "s", ("DriftTuning", "margin"): "m",
    **{(m, "position"): "m" for m in ("GripHoldTuning", "CarryTuning")},
    **{(m, "speed"): "m/s" for m in ("GripHoldTuning", "CarryTuning")},
    **{(m, "angle_deg"): "°" for m in ("GripHoldTuning", "CarryTuning")},
    ("GripHoldTuning", "rate_deg"): "°/s", ("GripHoldTuning", "joint_deg"): "°",
    ("GripHoldTuning", "joint_rate_deg"): "°/s", ("GripHoldTuning", "timeout"): "s",
    ("SafetyConfig", "stop_speed"): "m/s", ("SafetyConfig", "stop_rate_deg"): "°/s",
    ("SafetyConfig", "max_brake_time"): "s",
}

# Descriptions of the keys that neither default.toml nor config.py comments.
NOTES: dict[tuple[str, str], str] = {
    ("ArmConfig", "l1"): "link 1 length, joint 1 to joint 2",
    ("ArmConfig", "l2"): "link 2 length, joint 2 to the end-effector",
    ("ArmConfig", "lc1"): "joint 1 to the centroid of link 1",
    ("ArmConfig", "lc2"): "joint 2 to the centroid of link 2",
    ("ArmConfig", "m1"): "mass of link 1",
    ("ArmConfig", "I1"): "inertia of link 1 about its centroid",
    ("ArmConfig", "I2"): "inertia of link 2 about its centroid",
    ("RobotConfig", "name"): "robot name: the zenoh keys are testbed/<name>/...",
    ("BaseShapeConfig", "x_range"): "[min, max] of the base rectangle along e_x, in C_B",
    ("BaseShapeConfig", "y_range"): "[min, max] of the base rectangle along e_y, in C_B",
    ("ValveConfig", "name"): "valve name (telemetry, stuck-valve reports); the entry's index is its "
                             "VALVE_CMD ON_TIME_k and VALVE_STATUS OPEN_MASK bit",
    ("ValveConfig", "position"): "nozzle position in C_B",
    ("ValveConfig", "direction"): "unit direction of the force on the base, in C_B",
    ("ValveConfig", "force"): "thrust when open",
    ("CanConfig", "channel"): "python-can channel (e.g. can0)",
    ("CanConfig", "bitrate"): "CAN bitrate",
    ("DriveConfig", "joint"): "the joint this drive moves",
    ("DriveConfig", "node_id"): "CANopen node id of the drive",
    ("DriveConfig", "gear_ratio"): "motor turns per joint turn",
    ("ImuConfig", "can_id"): "11-bit CAN id of the IMU_RATE frame",
    ("CameraConfig", "width"): "image width",
    ("CameraConfig", "height"): "image height",
    ("CameraConfig", "fps"): "frame rate",
    ("CameraConfig", "fx"): "focal length along image x",
    ("CameraConfig", "fy"): "focal length along image y",
    ("CameraConfig", "cx"): "principal point, image x",
    ("CameraConfig", "cy"): "principal point, image y",
    ("MarkerConfig", "id"): "marker id in the dictionary",
    ("MarkerConfig", "body"): "what the marker is fixed to; `position` is in that body's frame",
    ("MarkerConfig", "position"): "marker centre in its body's frame (C_B, object frame or table frame)",
    ("MarkerConfig", "size"): "side of the printed marker",
    ("MarkerConfig", "height"): "height of the marker's face above the table",
    ("MarkersConfig", "dictionary"): "OpenCV ArUco dictionary name (cv2.aruco.<name>)",
    ("ObjectConfig", "length"): "rod length, along its long axis",
    ("ObjectConfig", "width"): "rod width",
    ("ObjectConfig", "mass"): "rod and puck mass",
    ("ObjectConfig", "inertia"): "about the rod centre",
    ("ObjectConfig", "gripping_points"): "the two gripping points in the object frame",
    ("ObjectConfig", "approach"): "approach direction n_o in the object frame (unit vector)",
    ("RatesConfig", "estimator"): "EKF rate",
    ("RatesConfig", "telemetry_state"): "rate of the state, measurement, setpoint and error topics",
    ("RatesConfig", "telemetry_health"): "rate of the health topic",
    ("ThrustersConfig", "pwm_period"): "valve PWM period: one VALVE_CMD frame per period",
    ("ThrustersConfig", "resolution"): "on-time resolution",
    ("ThrustersConfig", "min_on_time"): "shortest on-time the modulator commands",
    ("ThrustersConfig", "open_delay"): "valve opening delay",
    ("ThrustersConfig", "close_delay"): "valve closing delay",
    ("ImuConfig", "rate"): "IMU_RATE frame rate",
    ("ImuConfig", "noise_density_deg"): "gyro rate noise density",
    ("ImuConfig", "bias_instability_deg_h"): "gyro bias instability",
    ("GrippersConfig", "close_time"): "time a gripper takes to close",
    ("GrippersConfig", "capture_tolerance"): "position error within which a closing gripper captures its point",
    ("GrippersConfig", "capture_tolerance_angle_deg"): "heading error within which a closing gripper captures",
    ("CameraConfig", "exposure"): "exposure time",
    ("CameraConfig", "intrinsics_file"): "intrinsics JSON written by `testbed calibrate intrinsics`",
    ("CameraConfig", "extrinsics_file"): "camera pose JSON written by `testbed calibrate table`",
    ("LimitsConfig", "base_speed"): "base centroid speed limit (the safety stage trips above it)",
    ("LimitsConfig", "base_rate_deg"): "base rate limit (the safety stage trips above it)",
    ("ControlConfig", "damping"): "damping ratio of the computed-torque loops",
    ("ControlConfig", "grasp_tolerance"): "largest end-effector error at which contact counts as reached",
    ("ControlConfig", "heading_tolerance_deg"): "heading tolerance ε_n: the approach aborts when ‖Δn‖ > 2 ε_n",
    ("SafetyConfig", "stale_joints_cycles"): "joint sample age limit (trip stale_joints)",
    ("SafetyConfig", "stale_gyro"): "gyro sample age limit (trip stale_gyro)",
    ("SafetyConfig", "stale_vision"): "vision observation age limit (trip stale_vision)",
    ("ZenohConfig", "mode"): "zenoh session mode",
    ("ZenohConfig", "user"): "zenoh account of this session",
    ("ZenohConfig", "password"): "password of that account",
    ("ZenohConfig", "acl_file"): "a zenoh json5 config used as the session's base, e.g. "
                                 "testbed/data/zenoh_lab.json5",
    ("ZenohConfig", "listen"): "endpoints this node listens on",
    ("ZenohConfig", "connect"): "endpoints this node connects to",
}


# How default.toml spells the units in its comments, for the ones UNITS writes otherwise.
_ASCII_UNITS = {"kg m²": ("kg m^2",), "°/s": ("deg/s",), "°/h": ("deg/h",), "°/s/√Hz": ("deg/s/sqrt(Hz)",),
                "°": ("deg",), "rad/s²": ("rad/s^2",)}


def strip_unit(comment: str, unit: str) -> str:
    """A TOML comment without its leading unit ("kg, base" -> "base"): the unit has a column."""
    if not unit:
        return comment
    for spelling in (unit, *_ASCII_UNITS.get(unit, ())):
        if comment == spelling:
            return ""
        for sep in (", ", " "):
            if comment.startswith(spelling + sep):
                return comment[len(spelling) + len(sep):]
    return comment


# -- default.toml: literal values and comments ---------------------------------------------
def _split_comment(line: str) -> tuple[str, str]:
    """(code, comment) of one TOML line; a '#' inside a string is not a comment."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return line[:i].rstrip(), line[i + 1:].strip()
    return line.rstrip(), ""


class TomlNotes:
    """Per table path ("robot.arm1", "drives"): the literal value text and the comment of
    each key (array-of-table entries merged, first comment wins), and the table's own
    comments (above its header, on it, and between it and its first key)."""

    def __init__(self, text: str):
        self.values: dict[str, dict[str, str]] = {}  # path -> key -> literal (first entry)
        self.entries: dict[str, list[dict[str, str]]] = {}  # array path -> literal per entry
        self.comments: dict[str, dict[str, str]] = {}
        self.table_notes: dict[str, list[str]] = {}
        self.header: list[str] = []
        path, pending, in_head = "", [], True
        seen_key = False
        for raw in text.splitlines():
            code, comment = _split_comment(raw)
            stripped = code.strip()
            if not stripped:
                if comment:
                    (self.header if in_head else pending).append(comment)
                    if not in_head and not seen_key and path:
                        self._note(path, pending.pop())
                else:
                    if in_head and self.header:
                        in_head = False
                    pending = []
                continue
            in_head = False
            if stripped.startswith("["):
                array = stripped.startswith("[[")
                path = stripped.strip("[]").strip()
                for c in pending + ([comment] if comment else []):
                    self._note(path, c)
                pending, seen_key = [], False
                if array:
                    self.entries.setdefault(path, []).append({})
                continue
            key, _, value = stripped.partition("=")
            key, value = key.strip(), value.strip()
            seen_key = True
            self.values.setdefault(path, {}).setdefault(key, value)
            if path in self.entries:
                self.entries[path][-1][key] = value
            if comment:
                self.comments.setdefault(path, {}).setdefault(key, comment)
            pending = []

    def _note(self, path: str, text: str) -> None:
        notes = self.table_notes.setdefault(path, [])
        if text not in notes:
            notes.append(text)


# -- config.py: comments above the fields ------------------------------------------------------
@cache
def field_comments(cls: type[BaseModel]) -> dict[str, str]:
    """Comment lines above a field (and a field's trailing comment), per field name; a
    comment block applies to the fields that follow it up to the next blank line."""
    src = inspect.getsource(cls)
    out: dict[str, str] = {}
    block: list[str] = []
    lines = src.splitlines()
    tokens = list(tokenize.generate_tokens(io.StringIO(src).readline))
    trailing = {t.start[0]: t.string.lstrip("#").strip() for t in tokens if t.type == tokenize.COMMENT
                and lines[t.start[0] - 1].strip() and not lines[t.start[0] - 1].strip().startswith("#")}
    for n, line in enumerate(lines, start=1):
        s = line.strip()
        if not s:
            block = []
        elif s.startswith("#"):
            block.append(s.lstrip("#").strip())
        elif ":" in s and s.split(":")[0].isidentifier() and s.split(":")[0] in cls.model_fields:
            name = s.split(":")[0]
            text = " ".join(block + ([trailing[n]] if n in trailing else []))
            if text:
                out[name] = text
    return out


# -- types and constraints -----------------------------------------------------------------------
def _bounds(metadata: list) -> list[str]:
    out = []
    for m in metadata:
        if isinstance(m, at.Gt):
            out.append(f"> {m.gt:g}")
        elif isinstance(m, at.Ge):
            out.append(f"≥ {m.ge:g}")
        elif isinstance(m, at.Lt):
            out.append(f"< {m.lt:g}")
        elif isinstance(m, at.Le):
            out.append(f"≤ {m.le:g}")
        elif getattr(m, "pattern", None):
            out.append(f"matching `{m.pattern}`")
    return out


def _lengths(metadata: list) -> str:
    lo = next((m.min_length for m in metadata if isinstance(m, at.MinLen)), None)
    hi = next((m.max_length for m in metadata if isinstance(m, at.MaxLen)), None)
    if lo is not None and hi is not None:
        return f"{lo} to {hi} items" if lo != hi else f"exactly {lo} items"
    if lo is not None:
        return f"at least {lo} item" + ("s" if lo != 1 else "")
    return f"at most {hi} items" if hi is not None else ""


_BASIC = {float: "float", int: "integer", str: "string", bool: "boolean"}


def type_text(tp: object, metadata: list | None = None) -> str:
    """A reader's rendering of an annotation, with its constraints."""
    metadata = list(metadata or [])
    if typing.get_origin(tp) is typing.Annotated:
        base, *extra = typing.get_args(tp)
        for e in extra:
            metadata += list(getattr(e, "metadata", [e]))
        return type_text(base, metadata)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return "one of " + ", ".join(f"`{_toml_literal(a)}`" for a in args) if len(args) > 1 \
            else f"`{_toml_literal(args[0])}` only"
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return type_text(inner[0], metadata) + " (optional)" if len(inner) == 1 else " or ".join(
            type_text(a) for a in inner)
    if origin is tuple:
        parts = [type_text(a) for a in args]
        if len(set(parts)) == 1 and len(parts) > 1:
            return f"[{parts[0]}, {parts[0]}]" if len(parts) == 2 else f"[{parts[0]} × {len(parts)}]"
        return "[" + ", ".join(parts) + "]"
    if origin is list:
        text = f"list of {type_text(args[0])}"
        n = _lengths(metadata)
        return f"{text}, {n}" if n else text
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return "table"
    text = _BASIC.get(tp, getattr(tp, "__name__", str(tp)))  # type: ignore[arg-type]
    b = _bounds(metadata)
    return f"{text} {', '.join(b)}" if b else text


def _toml_literal(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    return str(v)


# -- rendering ---------------------------------------------------------------------------------
def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _model_of(tp: object) -> type[BaseModel] | None:
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return tp
    return None


def _list_model(tp: object) -> type[BaseModel] | None:
    if typing.get_origin(tp) is list:
        return _model_of(typing.get_args(tp)[0])
    return None


class Renderer:
    def __init__(self) -> None:
        self.toml = TomlNotes(default_toml_text())
        self.data = tomllib.loads(default_toml_text())
        self.out: list[str] = []
        self.index: list[tuple[int, str]] = []
        self.paths: dict[str, list[str]] = {}  # model name -> the table paths it describes
        self._walk(TestbedConfig, "")

    def _walk(self, cls: type[BaseModel], path: str) -> None:
        for name, f in cls.model_fields.items():
            model = _model_of(f.annotation) or _list_model(f.annotation)
            if model is not None:
                sub = f"{path}.{name}" if path else name
                self.paths.setdefault(model.__name__, []).append(sub)
                self._walk(model, sub)

    def description(self, cls: type[BaseModel], path: str, name: str) -> str:
        """The key's TOML comment (its unit left out; a sibling table of the same model
        lends its comment: robot.arm2 takes robot.arm1's), else NOTES; then config.py's."""
        toml = self.toml.comments.get(path, {}).get(name)
        for other in self.paths.get(cls.__name__, []):
            toml = toml or self.toml.comments.get(other, {}).get(name)
        text = strip_unit(toml or "", UNITS.get((cls.__name__, name), ""))
        parts = [text or NOTES.get((cls.__name__, name), "")]
        code = field_comments(cls).get(name)
        if code:
            parts.append(code)
        return "; ".join(p for p in parts if p)

    def default(self, path: str, name: str, field) -> str:
        lit = self.toml.values.get(path, {}).get(name)
        if lit is not None:
            return f"`{lit}`"
        if field.is_required():
            return "(required)"
        return "(none)" if field.default is None else f"`{_toml_literal(field.default)}`"

    def heading(self, level: int, title: str) -> None:
        self.out += [f"{'#' * level} `{title}`", ""]
        self.index.append((level, title))

    def notes(self, path: str) -> None:
        notes = self.toml.table_notes.get(path, [])
        if notes:
            self.out += [" ".join(notes), ""]

    def table(self, cls: type[BaseModel], path: str, *, with_default: bool = True) -> list[tuple[str, object]]:
        """The key table of `cls` at `path`; returns the nested tables to render after it."""
        nested: list[tuple[str, object]] = []
        head = ["key", "type and range", "default", "unit", "description"] if with_default else \
            ["key", "type and range", "unit", "description"]
        rows = []
        for name, f in cls.model_fields.items():
            if _model_of(f.annotation) or _list_model(f.annotation):
                nested.append((name, f))
                continue
            t = type_text(f.annotation, f.metadata)
            if not f.is_required() and "(optional)" not in t:
                t += f" (optional, `{_toml_literal(f.default)}` when omitted)"
            row = [f"`{name}`", t]
            if with_default:
                row.append(self.default(path, name, f))
            row += [UNITS.get((cls.__name__, name), ""), self.description(cls, path, name)]
            rows.append(row)
        if rows:
            self.out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            self.out += ["| " + " | ".join(_cell(c) for c in r) + " |" for r in rows]
            self.out.append("")
        return nested

    def entries(self, path: str, cls: type[BaseModel]) -> None:
        entries = self.toml.entries.get(path, [])
        if not entries:
            return
        keys = [k for k in cls.model_fields if any(k in e for e in entries)]  # the keys the file sets
        self.out += [f"Default entries ({len(entries)}):", ""]
        self.out += ["| " + " | ".join(f"`{k}`" for k in keys) + " |", "|" + "---|" * len(keys)]
        for e in entries:
            self.out.append("| " + " | ".join(_cell(e.get(k, "")) for k in keys) + " |")
        self.out.append("")

    def section(self, level: int, path: str, cls: type[BaseModel], array: bool = False,
                field=None) -> None:
        self.heading(level, f"[[{path}]]" if array else f"[{path}]")
        self.notes(path)
        if array and field is not None:
            n = _lengths(field.metadata)
            if n:
                self.out += [f"An array of tables, {n}.", ""]
        nested = self.table(cls, path, with_default=not array)
        if array:
            self.entries(path, cls)
        for name, f in nested:
            sub = f"{path}.{name}"
            model = _model_of(f.annotation)
            if model is not None:
                self.section(level + 1, sub, model)
            else:
                self.section(level + 1, sub, _list_model(f.annotation), array=True, field=f)

    def rules(self) -> None:
        self.out += ["## Rules across keys", "",
                     "Checked after the types and ranges above, all at once (one line each). "
                     "‹…› marks a value filled in from the file.", "",
                     "| key | message |", "|---|---|"]
        for key, msg in cross_key_rules():
            self.out.append(f"| `{_cell(key)}` | {_cell(msg)} |")
        self.out.append("")

    def render(self) -> str:
        body_start = len(self.out)
        for name, f in TestbedConfig.model_fields.items():
            model = _model_of(f.annotation)
            if model is not None:
                self.section(2, name, model)
            else:
                self.section(2, name, _list_model(f.annotation), array=True, field=f)
        body = self.out[body_start:]
        self.out = self.out[:body_start]
        self.rules()
        rules = self.out[body_start:]
        intro = [
            "# Configuration reference", "",
            "<!-- Generated by tools/gen_config_reference.py from testbed/config_schema.py, testbed/config.py and "
            "testbed/data/default.toml. Do not edit: run `.venv/bin/python tools/gen_config_reference.py`. -->",
            "",
            "One TOML file describes a testbed. `testbed sim` without `--config` uses the embedded "
            "default ([testbed/data/default.toml](../testbed/data/default.toml), the values in the "
            "*default* columns); a lab's file has the same layout and every key is required unless "
            "marked optional. From the default file's header:", "",
            *[f"> {line}" for line in self.toml.header], "",
            "Validate a file with `testbed check-config FILE`: it prints a summary, or one line per "
            "problem (`FILE: key.path: message`) and `N problem(s) in FILE`, exit 1. Unknown keys are "
            "errors (`unknown key`: a typo never falls back to a default), as are missing keys "
            "(`missing (required key)`) and values out of range (`must be > 0 (got -1.0)`). "
            "The [rules across keys](#rules-across-keys) are checked once the types are right; a file "
            "with several problems hears about all of them.", "",
            "Sections:", "",
        ]
        for level, title in self.index:
            intro.append(f"{'  ' * (level - 2)}- [`{title}`](#{slug(title)})")
        intro.append("- [Rules across keys](#rules-across-keys)")
        intro.append("")
        return "\n".join(intro + body + rules).rstrip() + "\n"


def slug(title: str) -> str:
    """GitHub's heading anchor: lower case, punctuation dropped, spaces to hyphens."""
    return "".join(c for c in title.lower() if c.isalnum() or c in " -_").replace(" ", "-")


# -- cross-key rules from config.py ---------------------------------------------------------------
def _text(node: ast.expr) -> str:
    if isinstance(node, ast.Constant):
        return str(node.value)
    if isinstance(node, ast.JoinedStr):
        return "".join(str(v.value) if isinstance(v, ast.Constant) else f"‹{ast.unparse(v.value)}›"
                       for v in node.values)
    return f"‹{ast.unparse(node)}›"


def cross_key_rules() -> list[tuple[str, str]]:
    """(key, message) of every Problem(...) in config.py's rules (its `_*_problems` functions)."""
    tree = ast.parse(inspect.getsource(config_module))
    out: list[tuple[str, str]] = []
    for fn in tree.body:
        if isinstance(fn, ast.FunctionDef) and fn.name.startswith("_") and fn.name.endswith("_problems"):
            calls = [n for n in ast.walk(fn) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
                     and n.func.id == "Problem" and len(n.args) == 2]
            for c in sorted(calls, key=lambda n: (n.lineno, n.col_offset)):
                out.append((_text(c.args[0]), _text(c.args[1])))
    return out


def render() -> str:
    """The text of docs/configuration.md."""
    return Renderer().render()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the file is not up to date")
    ap.add_argument("--out", type=Path, default=OUT, help=f"file to write (default {OUT.relative_to(ROOT)})")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        current = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
        if current != text:
            print(f"{args.out} is out of date: run .venv/bin/python tools/gen_config_reference.py",
                  file=sys.stderr)
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
