"""Typed configuration of one testbed: one TOML file, validated with pydantic v2.

`load_config(path)` returns a `TestbedConfig` or raises `ConfigError`, whose
`problems` name the file, the key path and what was expected, one per problem
(`robot.arm1.l1: must be > robot.arm1.l2 (C1)`). The embedded default testbed
of docs/architecture.md §4 is `default_config()`.

Validation runs in two stages: pydantic checks shape, types and ranges; then
`_rule_problems` checks what spans several keys (C1, mounting, rates), so a
file with several cross-key problems reports all of them at once.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Vec2 = tuple[float, float]
JOINT_NAMES = ("theta1", "theta2", "theta1p", "theta2p")
VALVE_CMD_UNIT = 0.001  # s: VALVE_CMD's on-time unit (testbed/canproto/testbed.dbc)
VALVE_CMD_MAX_ON = 0.100  # s: the largest on-time VALVE_CMD's ON_TIME_k fields carry


class _Section(BaseModel):
    # Unknown keys are errors: a typo in a lab's file must not silently fall
    # back to a default.
    model_config = ConfigDict(extra="forbid", frozen=True)


class ArmConfig(_Section):
    l1: Pos
    l2: Pos
    lc1: Pos
    lc2: Pos
    m1: Pos
    m2: Pos
    I1: Pos
    I2: Pos


class RobotConfig(_Section):
    name: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    m0: Pos
    I0: Pos
    centroid: Vec2
    w: Pos
    arm1: ArmConfig
    arm2: ArmConfig


class BaseShapeConfig(_Section):
    x_range: Vec2
    y_range: Vec2
    link_radius: Pos
    joint_radius: Pos


class ValveConfig(_Section):
    name: str
    position: Vec2
    direction: Vec2
    force: Pos


class ThrustersConfig(_Section):
    pwm_period: Pos
    resolution: Pos
    min_on_time: NonNeg
    open_delay: NonNeg
    close_delay: NonNeg
    supply_pressure: Pos
    isp: Pos
    valve: list[ValveConfig] = Field(min_length=3)


class CanConfig(_Section):
    interface: str
    channel: str
    bitrate: Annotated[int, Field(gt=0)]
    # Extra keyword arguments of the python-can interface, passed to can.Bus as they are
    # (docs/bring-up.md, the bus section): e.g. host, port and tcp_tune of socketcand, or
    # { fd = true, data_bitrate = 2000000, sjw = 1, receive_own_messages = false }.
    options: dict[str, str | int | float | bool] = {}
    # whose receive times stamp the frames: the adapter's (mapped onto the run clock) or the host's
    timestamps: Literal["adapter", "host"] = "adapter"


class HomingConfig(_Section):
    # absolute: the encoder knows the joint angle at power-on (checked against window); drive:
    # CiA 402 homing mode 6 with method, speeds, acceleration and offset; manual: homing on the
    # current position (method 37) with the joint held at a known angle (offset, or
    # `testbed home JOINT --at DEG`).
    mode: Literal["absolute", "drive", "manual"] = "absolute"

    # absolute: the angle range the encoder must report at start-up (default: the drive's
    # software position limits, 0x607D).
    window: tuple[float, float] | None = None

    method: Annotated[int, Field(ge=-128, le=127)] = 37  # 0x6098 (mode drive)
    speeds: tuple[Pos, Pos] = (0.1, 0.02)  # 0x6099: switch search, zero search
    acceleration: Pos = 1.0  # 0x609A
    offset: float = 0.0  # 0x607C: the joint angle the drive's position means right after homing
    timeout: Pos = 30.0  # testbed home gives up after this


class DriveConfig(_Section):
    joint: Literal["theta1", "theta2", "theta1p", "theta2p"]
    node_id: Annotated[int, Field(ge=1, le=127)]
    gear_ratio: Pos
    encoder_counts: Annotated[int, Field(gt=0)]
    rated_torque: Pos | None = None
    max_torque: Pos
    friction: NonNeg = 0.0

    # Joint torque per motor torque: the gear ratio times its efficiency (default gear_ratio);
    # the rated torque at the joint is the drive's 0x6076 times this.
    torque_constant: Pos | None = None

    polarity: Literal[1, -1] = 1  # -1: the drive's positive direction turns the joint negative
    position_offset: float = 0.0  # the joint angle at which the drive reports position 0

    # How the drive reports velocity (0x606C, checked against its 0x60A9): a unit name, or
    # drive units per encoder count/s.
    velocity_unit: Literal["counts/s", "rpm", "0.1rpm", "0.01rpm", "0.001rpm"] | Pos = "counts/s"

    # The drive's software position limits (0x607D); default: the joint's range widened by
    # drive_safety.limit_margin_deg.
    position_limits: tuple[float, float] | None = None

    # The drive's device description (EDS or DCF), relative to this file; default: the
    # built-in dictionary of testbed/canproto/od.py.
    eds: str | None = None

    # Extra start-up writes [index, subindex, value], after the standard ones.
    sdo: list[tuple[int, int, int]] = []

    # Standard start-up writes to leave out: an index, or [index, subindex].
    skip: list[int | tuple[int, int]] = []

    homing: HomingConfig = HomingConfig()

    # The mock drive that stands in for this one in simulation (mocksim DRIVE_PROFILES).
    mock_profile: str = "builtin"


class DriveSafetyConfig(_Section):
    on_master_loss: Literal["quick_stop", "disable", "fault", "none"] = "quick_stop"
    quick_stop_option: Annotated[int, Field(ge=-32768, le=32767)] = 6
    shutdown_option: Annotated[int, Field(ge=-32768, le=32767)] = 1
    disable_option: Annotated[int, Field(ge=-32768, le=32767)] = 1
    fault_reaction: Annotated[int, Field(ge=-32768, le=32767)] = 2
    quick_stop_deceleration: Pos = 20.0
    max_speed: Pos = 3.0
    following_error: Pos = 0.05
    following_error_timeout: Pos = 0.02
    limit_margin_deg: NonNeg = 3.0


class DriveTimingConfig(_Section):
    heartbeat_period: Pos
    heartbeat_consumer: Pos


class ImuConfig(_Section):
    rate: Pos
    noise_density_deg: NonNeg
    bias_instability_deg_h: NonNeg
    can_id: Annotated[int, Field(ge=0, le=0x7FF)]


class GrippersConfig(_Section):
    close_time: Pos
    length: Pos
    capture_tolerance: Pos
    capture_tolerance_angle_deg: Pos


class CameraConfig(_Section):
    width: Annotated[int, Field(gt=0)]
    height: Annotated[int, Field(gt=0)]
    fps: Pos
    fx: Pos
    fy: Pos
    cx: float
    cy: float
    dist: list[float] = Field(min_length=4, max_length=14)
    height_above_table: Pos
    position: Vec2
    yaw_deg: float
    latency: NonNeg
    exposure: NonNeg

    gain: float | None = None  # the backend's unit: dB on GenICam, the driver's raw value on V4L2
    fourcc: str | None = Field(None, pattern=r"^[0-9A-Za-z ]{4}$")  # V4L2/UVC pixel format, e.g. MJPG
    buffers: Annotated[int, Field(ge=1, le=64)] | None = None  # driver buffers (V4L2 queue, GenTL buffers)
    pixel_format: str | None = None  # GenICam PixelFormat, e.g. Mono8
    trigger: str = Field("off", pattern=r"^[A-Za-z0-9_]+$")  # off (free run), or a GenICam TriggerSource: Line0
    genicam_cti: str | None = None  # the GenTL producer (.cti) of the genicam backend

    pixel_noise: NonNeg
    drop_rate: Annotated[float, Field(ge=0, lt=1)]
    # Optional calibration files (`testbed calibrate ...`), relative to this file.
    intrinsics_file: str | None = None
    extrinsics_file: str | None = None


class MarkerConfig(_Section):
    id: Annotated[int, Field(ge=0)]
    body: Literal["base", "object", "table"]
    position: Vec2
    size: Pos
    height: NonNeg


class MarkersConfig(_Section):
    dictionary: str
    marker: list[MarkerConfig] = Field(min_length=1)


class ObjectConfig(_Section):
    length: Pos
    width: Pos
    mass: Pos
    inertia: Pos
    gripping_points: tuple[Vec2, Vec2]
    approach: Vec2


class TableConfig(_Section):
    size: tuple[Pos, Pos]
    keep_out: NonNeg


class RatesConfig(_Section):
    joint_loop: Pos
    estimator: Pos
    supervisor: Pos
    valves: Pos
    telemetry_state: Pos
    telemetry_health: Pos
    physics: Pos


class LimitsConfig(_Section):
    base_speed: Pos
    base_rate_deg: Pos
    approach_speed: Pos
    joint_speed_deg: Pos
    angle_margin_deg: Pos


class ControlConfig(_Section):
    boundary_layer: NonNeg
    eps_A: Pos
    translation_bandwidth: Pos
    rotation_bandwidth: Pos
    joint_bandwidth: Pos
    damping: Pos
    approach_standoff: Pos
    grasp_tolerance: Pos
    heading_tolerance_deg: Pos


class SafetyConfig(_Section):
    stale_joints_cycles: Annotated[int, Field(ge=1)]
    stale_gyro: Pos
    stale_vision: Pos
    overrun_budget: Annotated[int, Field(ge=0)]


class ZenohConfig(_Section):
    mode: Literal["peer", "client", "router"]
    listen: list[str]
    connect: list[str]
    multicast_scouting: Literal[False] = False
    # With the lab config: user/password authentication and ACL file.
    user: str | None = None
    password: str | None = None
    acl_file: str | None = None
    # The serving node's accounts (one user:password per line, mode 600, out of the repo).
    users_file: str | None = None


class ClusterConfig(_Section):
    """The SLURM cluster of `--cluster slurm` campaigns (dask-jobqueue's SLURMCluster)."""

    jobs: Annotated[int, Field(ge=1)] = 2
    cores: Annotated[int, Field(ge=1)] = 2
    processes: Annotated[int, Field(ge=1)] = 2  # cores / processes threads each: = cores suits missions (GIL-bound)
    memory: Annotated[str, Field(pattern=r"^[0-9]+(\.[0-9]+)? ?[KMGT]i?B$")] = "4GiB"
    walltime: Annotated[str, Field(pattern=r"^([0-9]+-)?[0-9]+:[0-5][0-9]:[0-5][0-9]$")] = "04:00:00"
    job_extra_directives: list[str] = []
    job_script_prologue: list[str] = []

    queue: str | None = None  # partition (sbatch -p); the site's default when absent
    account: str | None = None  # account charged (sbatch -A); the user's default when absent
    python: str | None = None  # the nodes' python; the campaign's own interpreter path when absent
    interface: str | None = None  # network interface of the scheduler and workers, e.g. ib0
    local_directory: str | None = None  # the workers' scratch space, e.g. /scratch
    log_directory: str | None = None  # where the jobs' output files go; the working folder when absent


class TestbedConfig(_Section):
    robot: RobotConfig
    base: BaseShapeConfig
    thrusters: ThrustersConfig
    can: CanConfig
    drives: list[DriveConfig] = Field(min_length=4, max_length=4)
    drive_timing: DriveTimingConfig
    drive_safety: DriveSafetyConfig = DriveSafetyConfig()
    imu: ImuConfig
    grippers: GrippersConfig
    camera: CameraConfig
    markers: MarkersConfig
    object: ObjectConfig
    table: TableConfig
    rates: RatesConfig
    limits: LimitsConfig
    control: ControlConfig
    safety: SafetyConfig
    zenoh: ZenohConfig
    cluster: ClusterConfig = ClusterConfig()

    def drive_for(self, joint: str) -> DriveConfig:
        return next(d for d in self.drives if d.joint == joint)

    def markers_on(self, body: str) -> list[MarkerConfig]:
        return [m for m in self.markers.marker if m.body == body]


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


def pydantic_problems(err: ValidationError) -> list[Problem]:
    problems = []
    for e in err.errors(include_url=False):
        kind = e["type"]
        if kind == "missing":
            msg = "missing (required key)"
        elif kind == "extra_forbidden":
            msg = "unknown key"
        elif kind == "greater_than":
            msg = f"must be > {e['ctx']['gt']:g} (got {e['input']!r})"
        elif kind == "greater_than_equal":
            msg = f"must be >= {e['ctx']['ge']:g} (got {e['input']!r})"
        else:
            msg = f"{e['msg']} (got {e['input']!r})" if "input" in e else e["msg"]
        problems.append(Problem(_key(e["loc"]), msg))
    return problems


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


def _rule_problems(cfg: TestbedConfig) -> list[Problem]:
    """Constraints that span several keys: the paper's C1, mounting, rates."""
    p: list[Problem] = _c1_problems(cfg.robot.model_dump())
    r = cfg.robot
    b = cfg.base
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
    mids = [m.id for m in cfg.markers.marker]
    if len(set(mids)) != len(mids):
        p.append(Problem("markers.marker", f"marker ids must be distinct, got {mids}"))
    import cv2.aruco  # noqa: PLC0415 - only to check the name; cheap after first import

    if not hasattr(cv2.aruco, cfg.markers.dictionary):
        p.append(Problem("markers.dictionary", f"unknown OpenCV dictionary {cfg.markers.dictionary!r}"))
    if len(cfg.markers_on("base")) < 2:
        p.append(Problem("markers.marker", "need at least 2 markers on the base"))
    o = cfg.object
    an = math.hypot(*o.approach)
    if abs(an - 1.0) > 1e-6:
        p.append(Problem("object.approach", f"must be a unit vector, |n| = {an:g}"))
    if not 0.5 * cfg.rates.joint_loop >= cfg.rates.supervisor:
        p.append(Problem("rates.supervisor", "must be at most half of rates.joint_loop"))
    if abs(cfg.rates.joint_loop / cfg.rates.supervisor - round(cfg.rates.joint_loop / cfg.rates.supervisor)) > 1e-9:
        p.append(Problem("rates.supervisor", "rates.joint_loop must be a whole multiple of it"))
    if abs(cfg.rates.physics / cfg.rates.joint_loop - round(cfg.rates.physics / cfg.rates.joint_loop)) > 1e-9:
        p.append(Problem("rates.physics", "must be a whole multiple of rates.joint_loop"))
    c = cfg.cluster
    if c.cores % c.processes:
        p.append(Problem("cluster.processes", "must divide cluster.cores (each worker process gets "
                                              "cores / processes threads)"))
    return p


def parse_config(data: dict, source: str = "<config>", base_dir: str | Path | None = None) -> TestbedConfig:
    """Validate a parsed TOML document; raise ConfigError naming every problem.

    A drive's relative `eds` path is taken from `base_dir` (the config file's folder) and
    made absolute, so the config means the same file wherever it is used from."""
    try:
        cfg = TestbedConfig.model_validate(data)
    except ValidationError as err:
        problems = pydantic_problems(err)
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
