"""The schema of a testbed's TOML file: one pydantic model per section.

Shape, types and ranges only; what spans several keys is checked by testbed/config.py's
rules, and testbed/config.py is where a file is read (`load_config`). The tuning of the
phase supervisor and the safety stage (`[control]`, `[safety]`) has its defaults here, the
values of testbed/data/default.toml, so a lab's file may leave those keys out.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Share = Annotated[float, Field(gt=0, le=1)]  # a fraction of another key's value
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


class ApproachTuning(_Section):
    cruise_speed: Pos = 0.02
    end_fraction: Share = 0.6
    accel_fraction: Share = 0.5
    creep: Pos = 0.012
    contact_trigger: Pos = 0.0015


class DriftTuning(_Section):
    tolerance: NonNeg = 0.002
    lookahead: NonNeg = 10.0
    margin: NonNeg = 0.01


class GripHoldTuning(_Section):
    position: Pos = 0.005
    speed: Pos = 0.005
    angle_deg: Pos = 0.5
    rate_deg: Pos = 1.0
    joint_deg: Pos = 2.0
    joint_rate_deg: Pos = 10.0
    timeout: Pos = 5.0


class CarryTuning(_Section):
    rate_fraction: Share = 0.5
    position: Pos = 0.001
    speed: Pos = 0.001
    angle_deg: Pos = 0.05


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
    cruise_speed_fraction: Share = 0.8
    cruise_rate_fraction: Share = 0.8
    accel_headroom: Annotated[float, Field(ge=1)] = 3.0
    angular_accel: Pos = 0.04
    joint_speed_fraction: Share = 0.5
    track_margin_share: Annotated[float, Field(ge=0, le=1)] = 0.5
    grasp_angle_tolerance_deg: Pos = 1.0
    back_away_distance: Pos = 0.20
    approach: ApproachTuning = ApproachTuning()
    drift: DriftTuning = DriftTuning()
    grip_hold: GripHoldTuning = GripHoldTuning()
    carry: CarryTuning = CarryTuning()


class SafetyConfig(_Section):
    stale_joints_cycles: Annotated[int, Field(ge=1)]
    stale_gyro: Pos
    stale_vision: Pos
    overrun_budget: Annotated[int, Field(ge=0)]
    thrust_margin: Share = 0.9
    brake_torque_share: Share = 0.25
    soft_limit: Share = 0.9
    stop_speed: Pos = 0.002
    stop_rate_deg: Pos = 0.2
    brake_floor: Annotated[float, Field(gt=0, lt=1)] = 0.25
    brake_time_factor: Annotated[float, Field(ge=1)] = 1.5
    max_brake_time: Pos = 6.0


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

