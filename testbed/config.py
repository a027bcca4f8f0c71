"""Typed configuration of one testbed: one TOML file, validated with pydantic v2.

`load_config(path)` returns a `TestbedConfig` or raises `ConfigError`, whose
`problems` name the file, the key path and what was expected, one per problem
(`robot.arm1.l1: must be > robot.arm1.l2 (C1)`). The embedded default testbed
of docs/architecture.md §4 is `default_config()`.

Validation runs in two stages: pydantic checks shape, types and ranges (the sections
of testbed/config_schema.py); then the rules below (`RULES`, one function per idea:
C1, the base and its mounting, the thrusters and VALVE_CMD, the drives, the markers,
the object, the rates, the tuning, the cluster) check what spans several keys, so a
file with several cross-key problems reports all of them at once.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import annotated_types as at
from pydantic import BaseModel, ValidationError

from testbed.config_schema import (
    JOINT_NAMES,
    VALVE_CMD_MAX_ON,
    VALVE_CMD_UNIT,
    ApproachTuning,
    ArmConfig,
    BaseShapeConfig,
    CameraConfig,
    CanConfig,
    CarryTuning,
    ClusterConfig,
    ControlConfig,
    DriftTuning,
    DriveConfig,
    DriveSafetyConfig,
    DriveTimingConfig,
    GripHoldTuning,
    GrippersConfig,
    HomingConfig,
    ImuConfig,
    LimitsConfig,
    MarkerConfig,
    MarkersConfig,
    ObjectConfig,
    RatesConfig,
    RobotConfig,
    SafetyConfig,
    TableConfig,
    TestbedConfig,
    ThrustersConfig,
    ValveConfig,
    ZenohConfig,
)

__all__ = [
    "JOINT_NAMES", "VALVE_CMD_MAX_ON", "VALVE_CMD_UNIT", "ApproachTuning", "ArmConfig", "BaseShapeConfig",
    "CameraConfig", "CanConfig", "CarryTuning", "ClusterConfig", "ConfigError", "ControlConfig", "DriftTuning",
    "DriveConfig", "DriveSafetyConfig", "DriveTimingConfig", "GripHoldTuning", "GrippersConfig", "HomingConfig",
    "ImuConfig", "LimitsConfig", "MarkerConfig", "MarkersConfig", "ObjectConfig", "Problem", "RatesConfig",
    "RobotConfig", "SafetyConfig", "TableConfig", "TestbedConfig", "ThrustersConfig", "ValveConfig",
    "ZenohConfig", "default_config", "default_toml_text", "load_config", "parse_config", "pydantic_problems",
    "read_toml", "with_overrides",
]



@dataclass(frozen=True)
class Problem:
    """One thing wrong with a configuration: where and what was expected."""

    key: str
    message: str

    def render(self, source: str) -> str:
        return f"{source}: {self.key}: {self.message}" if self.key else f"{source}: {self.message}"


class ConfigError(Exception):
    """A configuration that cannot be used; `problems` lists every reason."""

    def __init__(self, source: str, problems: list[Problem]):
        self.source = source
        self.problems = problems
        super().__init__("\n".join(p.render(source) for p in problems))


def _key(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


_BOUNDS = {"greater_than": ("gt", ">"), "greater_than_equal": ("ge", ">="),
           "less_than": ("lt", "<"), "less_than_equal": ("le", "<=")}


def pydantic_problems(err: ValidationError, model: type[BaseModel] | None = None) -> list[Problem]:
    """One Problem per pydantic error. With the `model` validated, a value outside a range
    bounded on both sides names the whole range: `must be in (0, 1] (got 1.5)`."""
    problems = []
    for e in err.errors(include_url=False):
        kind = e["type"]
        if kind == "missing":
            msg = "missing (required key)"
        elif kind == "extra_forbidden":
            msg = "unknown key"
        elif kind in _BOUNDS:
            span = _range_text(model, e["loc"]) if model is not None else None
            name, op = _BOUNDS[kind]
            msg = f"must be in {span} (got {e['input']!r})" if span else \
                f"must be {op} {e['ctx'][name]:g} (got {e['input']!r})"
        else:
            msg = f"{e['msg']} (got {e['input']!r})" if "input" in e else e["msg"]
        problems.append(Problem(_key(e["loc"]), msg))
    return problems


def _range_text(model: type[BaseModel], loc: tuple[int | str, ...]) -> str | None:
    """The range of the field at `loc` when bounded below and above (`(0, 1]`), else None."""
    field = None
    for part in loc:
        if isinstance(part, int):
            continue
        if not (isinstance(model, type) and issubclass(model, BaseModel)) or part not in model.model_fields:
            return None
        field = model.model_fields[part]
        model = next((a for a in (field.annotation, *getattr(field.annotation, "__args__", ()))
                      if isinstance(a, type) and issubclass(a, BaseModel)), None)
    if field is None:
        return None
    lo = next((m for m in field.metadata if isinstance(m, at.Gt | at.Ge)), None)
    hi = next((m for m in field.metadata if isinstance(m, at.Lt | at.Le)), None)
    if lo is None or hi is None:
        return None
    left = f"({lo.gt:g}" if isinstance(lo, at.Gt) else f"[{lo.ge:g}"
    right = f"{hi.lt:g})" if isinstance(hi, at.Lt) else f"{hi.le:g}]"
    return f"{left}, {right}"


def _c1_problems(robot: dict) -> list[Problem]:
    """The paper's C1 (l1 > l2, l1 + l2 < w) and centroids inside the links.

    Works on the raw `[robot]` table too, so a file with type errors elsewhere
    still hears about its link lengths in the same run.
    """
    p: list[Problem] = []

    def num(d: object, k: str) -> float | None:
        v = d.get(k) if isinstance(d, dict) else None
        return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None

    w = num(robot, "w")
    for arm in ("arm1", "arm2"):
        a = robot.get(arm) if isinstance(robot, dict) else None
        k = f"robot.{arm}"
        l1, l2, lc1, lc2 = (num(a, n) for n in ("l1", "l2", "lc1", "lc2"))
        if l1 is not None and l2 is not None:
            if not l1 > l2:
                p.append(Problem(f"{k}.l1", f"must be > {k}.l2 (C1), got {l1:g} <= {l2:g}"))
            if w is not None and not l1 + l2 < w:
                p.append(Problem(f"{k}.l1", f"{k}.l1 + {k}.l2 must be < robot.w (C1), got {l1 + l2:g} >= {w:g}"))
        if lc1 is not None and l1 is not None and not lc1 < l1:
            p.append(Problem(f"{k}.lc1", f"must be < {k}.l1 (centroid inside the link)"))
        if lc2 is not None and l2 is not None and not lc2 <= l2:
            p.append(Problem(f"{k}.lc2", f"must be <= {k}.l2 (centroid inside the link)"))
    return p


def _base_problems(cfg: TestbedConfig) -> list[Problem]:
    """The base rectangle, and the arms' roots O, O' and the centroid on it."""
    p: list[Problem] = []
    r, b = cfg.robot, cfg.base
    if not b.x_range[0] < b.x_range[1]:
        p.append(Problem("base.x_range", "must be [min, max] with min < max"))
    if not b.y_range[0] < b.y_range[1]:
        p.append(Problem("base.y_range", "must be [min, max] with min < max"))
    for name, x in (("O", 0.0), ("O'", r.w)):
        if not (b.x_range[0] <= x <= b.x_range[1] and b.y_range[0] <= 0.0 <= b.y_range[1]):
            p.append(Problem("base", f"joint {name} at ({x:g}, 0) must lie on the base"))
    if not abs(b.y_range[1]) < 1e-12:
        p.append(Problem("base.y_range", "the front edge (max) must be at y = 0, where O and O' sit"))
    cx, cy = r.centroid
    if not (b.x_range[0] < cx < b.x_range[1] and b.y_range[0] < cy < b.y_range[1]):
        p.append(Problem("robot.centroid", "must lie inside the base rectangle"))
    return p


def _thruster_problems(cfg: TestbedConfig) -> list[Problem]:
    """The PWM timing as VALVE_CMD carries it, the valves' directions, the valve rate."""
    p: list[Problem] = []
    t = cfg.thrusters
    if t.min_on_time > t.pwm_period:
        p.append(Problem("thrusters.min_on_time", "must be <= thrusters.pwm_period"))
    if t.resolution > t.pwm_period:
        p.append(Problem("thrusters.resolution", "must be <= thrusters.pwm_period"))
    # VALVE_CMD (testbed/canproto/testbed.dbc) carries each on-time in whole milliseconds, 0-100 ms.
    if t.pwm_period > VALVE_CMD_MAX_ON + 1e-12:
        p.append(Problem("thrusters.pwm_period", f"{t.pwm_period * 1e3:g} ms is longer than VALVE_CMD can carry: "
                                                 "on-times are 7-bit milliseconds, at most 100 ms"))
    if abs(t.resolution / VALVE_CMD_UNIT - round(t.resolution / VALVE_CMD_UNIT)) > 1e-6:
        p.append(Problem("thrusters.resolution", f"{t.resolution * 1e3:g} ms is not a whole number of "
                                                 "milliseconds (VALVE_CMD's on-time unit)"))
    if abs(t.pwm_period / t.resolution - round(t.pwm_period / t.resolution)) > 1e-6:
        p.append(Problem("thrusters.pwm_period", "must be a whole multiple of thrusters.resolution"))
    for i, v in enumerate(t.valve):
        n = math.hypot(*v.direction)
        if abs(n - 1.0) > 1e-6:
            p.append(Problem(f"thrusters.valve[{i}].direction", f"must be a unit vector, |d| = {n:g}"))
    if abs(cfg.rates.valves * t.pwm_period - 1.0) > 1e-9:
        p.append(Problem("rates.valves", "must be 1 / thrusters.pwm_period"))
    return p


def _drive_problems(cfg: TestbedConfig) -> list[Problem]:
    """One drive per joint on distinct nodes; each drive's torques, ranges and SDO writes."""
    p: list[Problem] = []
    joints = [d.joint for d in cfg.drives]
    if sorted(joints) != sorted(JOINT_NAMES):
        p.append(Problem("drives", f"need one drive per joint {JOINT_NAMES}, got {joints}"))
    ids = [d.node_id for d in cfg.drives]
    if len(set(ids)) != len(ids):
        p.append(Problem("drives", f"node ids must be distinct, got {ids}"))
    for i, d in enumerate(cfg.drives):
        if d.rated_torque is not None and d.max_torque < d.rated_torque:
            p.append(Problem(f"drives[{i}].max_torque", "must be >= rated_torque"))
        for name, pair in (("position_limits", d.position_limits), ("homing.window", d.homing.window)):
            if pair is not None and not pair[0] < pair[1]:
                p.append(Problem(f"drives[{i}].{name}", "must be [min, max] with min < max"))
        for k, (index, sub, _) in enumerate(d.sdo):
            if not (0x1000 <= index <= 0xFFFF and 0 <= sub <= 0xFF):
                p.append(Problem(f"drives[{i}].sdo[{k}]", "index must be 0x1000-0xFFFF, subindex 0-255"))
    return p


def _marker_problems(cfg: TestbedConfig) -> list[Problem]:
    """Distinct marker ids, a dictionary OpenCV knows, two markers on the base at least."""
    p: list[Problem] = []
    mids = [m.id for m in cfg.markers.marker]
    if len(set(mids)) != len(mids):
        p.append(Problem("markers.marker", f"marker ids must be distinct, got {mids}"))
    import cv2.aruco  # noqa: PLC0415 - only to check the name; cheap after first import

    if not hasattr(cv2.aruco, cfg.markers.dictionary):
        p.append(Problem("markers.dictionary", f"unknown OpenCV dictionary {cfg.markers.dictionary!r}"))
    if len(cfg.markers_on("base")) < 2:
        p.append(Problem("markers.marker", "need at least 2 markers on the base"))
    return p


def _object_problems(cfg: TestbedConfig) -> list[Problem]:
    an = math.hypot(*cfg.object.approach)
    if abs(an - 1.0) > 1e-6:
        return [Problem("object.approach", f"must be a unit vector, |n| = {an:g}")]
    return []


def _rate_problems(cfg: TestbedConfig) -> list[Problem]:
    """The supervisor and the physics on whole multiples of the joint loop."""
    p: list[Problem] = []
    if not 0.5 * cfg.rates.joint_loop >= cfg.rates.supervisor:
        p.append(Problem("rates.supervisor", "must be at most half of rates.joint_loop"))
    if abs(cfg.rates.joint_loop / cfg.rates.supervisor - round(cfg.rates.joint_loop / cfg.rates.supervisor)) > 1e-9:
        p.append(Problem("rates.supervisor", "rates.joint_loop must be a whole multiple of it"))
    if abs(cfg.rates.physics / cfg.rates.joint_loop - round(cfg.rates.physics / cfg.rates.joint_loop)) > 1e-9:
        p.append(Problem("rates.physics", "must be a whole multiple of rates.joint_loop"))
    return p


def _tuning_problems(cfg: TestbedConfig) -> list[Problem]:
    """The supervisor's and the safety stage's tuning against the limits it works within."""
    p: list[Problem] = []
    c, s, lim = cfg.control, cfg.safety, cfg.limits
    if not c.approach.contact_trigger <= c.grasp_tolerance:
        p.append(Problem("control.approach.contact_trigger", f"must be <= control.grasp_tolerance, got "
                                                             f"{c.approach.contact_trigger:g} > {c.grasp_tolerance:g}"))
    if not s.stop_speed < lim.base_speed:
        p.append(Problem("safety.stop_speed", f"must be < limits.base_speed, got {s.stop_speed:g} >= "
                                              f"{lim.base_speed:g}"))
    if not s.stop_rate_deg < lim.base_rate_deg:
        p.append(Problem("safety.stop_rate_deg", f"must be < limits.base_rate_deg, got {s.stop_rate_deg:g} >= "
                                                 f"{lim.base_rate_deg:g}"))
    return p


def _cluster_problems(cfg: TestbedConfig) -> list[Problem]:
    c = cfg.cluster
    if c.cores % c.processes:
        return [Problem("cluster.processes", "must divide cluster.cores (each worker process gets "
                                             "cores / processes threads)")]
    return []


# The rules across keys, in the order their problems are reported.
RULES: tuple[Callable[[TestbedConfig], list[Problem]], ...] = (
    lambda cfg: _c1_problems(cfg.robot.model_dump()), _base_problems, _thruster_problems, _drive_problems,
    _marker_problems, _object_problems, _rate_problems, _tuning_problems, _cluster_problems,
)


def _rule_problems(cfg: TestbedConfig) -> list[Problem]:
    """Constraints that span several keys: every rule of `RULES`, all at once."""
    return [x for rule in RULES for x in rule(cfg)]


def parse_config(data: dict, source: str = "<config>", base_dir: str | Path | None = None) -> TestbedConfig:
    """Validate a parsed TOML document; raise ConfigError naming every problem.

    A drive's relative `eds` path is taken from `base_dir` (the config file's folder) and
    made absolute, so the config means the same file wherever it is used from."""
    try:
        cfg = TestbedConfig.model_validate(data)
    except ValidationError as err:
        problems = pydantic_problems(err, TestbedConfig)
        seen = {x.key for x in problems}
        robot = data.get("robot") if isinstance(data, dict) else None
        if isinstance(robot, dict):
            problems += [x for x in _c1_problems(robot) if x.key not in seen]
        raise ConfigError(source, problems) from None
    cfg = _resolve_eds(cfg, Path(base_dir) if base_dir is not None else Path.cwd())
    problems = _rule_problems(cfg)
    problems += [Problem(f"drives[{i}].eds", f"no such file: {d.eds}")
                 for i, d in enumerate(cfg.drives) if d.eds is not None and not Path(d.eds).is_file()]
    if problems:
        raise ConfigError(source, problems)
    return cfg


def _resolve_eds(cfg: TestbedConfig, base: Path) -> TestbedConfig:
    if not any(d.eds is not None and not Path(d.eds).is_absolute() for d in cfg.drives):
        return cfg
    drives = [d.model_copy(update={"eds": str((base / d.eds).resolve())})
              if d.eds is not None and not Path(d.eds).is_absolute() else d for d in cfg.drives]
    return cfg.model_copy(update={"drives": drives})


def read_toml(path: str | Path) -> dict:
    """Read a TOML file; a missing file or a syntax error becomes a ConfigError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(str(path), [Problem("", f"cannot read: {e.strerror}")]) from None
    except UnicodeDecodeError:
        raise ConfigError(str(path), [Problem("", "not UTF-8 text")]) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(path), [Problem("", f"TOML syntax error: {e}")]) from None


def load_config(path: str | Path | None = None) -> TestbedConfig:
    """The testbed described by `path`, or the embedded default when None."""
    if path is None:
        return default_config()
    return parse_config(read_toml(path), str(path), Path(path).parent)


def default_toml_text() -> str:
    return resources.files("testbed").joinpath("data/default.toml").read_text(encoding="utf-8")


@lru_cache(maxsize=1)
def default_config() -> TestbedConfig:
    return parse_config(tomllib.loads(default_toml_text()), "testbed/data/default.toml")


def with_overrides(cfg: TestbedConfig, **sections: dict) -> TestbedConfig:
    """A copy of `cfg` with some keys changed and everything re-validated.

    `with_overrides(cfg, robot={"m0": 15.0})` merges into the section, so tests
    and Monte Carlo build variants without a second copy of the defaults.
    """
    data = cfg.model_dump()
    for name, patch in sections.items():
        data[name] = _merge(data[name], patch)
    return parse_config(data, "<overrides>")


def _merge(base, patch):
    if isinstance(base, dict) and isinstance(patch, dict):
        out = dict(base)
        for k, v in patch.items():
            out[k] = _merge(base[k], v) if k in base else v
        return out
    return patch
