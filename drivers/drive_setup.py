"""What start-up writes to each drive and checks on it: the plan, and its checks against the
drive's dictionary before the bus is touched.

`drive_plan(...)` lists, for one `[[drives]]` entry, every SDO access start-up makes after
its reads (device type, supported modes, statusword, 0x6076): the PDO mapping, the
standard writes (heartbeats, cycle, units, drive-side safety, homing parameters, mode),
the entry's extra `sdo` writes (after the standard ones; `skip` removes standard ones),
then the read-backs that must give what was written, and the unit and homing checks. Each
step names where its value comes from, so `testbed drives configure --dry-run` prints the
plan and `cia402.JointDrives.start` executes the same list.

`plan_problems(plan, dictionary)` checks every write against the dictionary: the object
exists, is writable, and the value fits its data type and the dictionary's limits. Start-up
refuses to begin when any drive's plan has a problem, naming the drive, the object, the
file and the reason, before it sends anything.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from canopen import objectdictionary as odm

from testbed.canproto import od
from testbed.canproto.od import Mode
from testbed.canproto.units import DriveScaling, velocity_unit_code, velocity_unit_name
from testbed.config import DriveConfig, TestbedConfig

#: PDO mapping the master writes: (PDO number 1-4, [(index, subindex, bits), ...]).
#: RPDO1 is sent every cycle, RPDO2 only in CSP. TPDOs are sent on every SYNC.
PDO_LAYOUT: dict[str, dict[int, list[tuple[int, int, int]]]] = {
    "rpdo": {
        1: [(od.CONTROLWORD, 0, 16), (od.MODES_OF_OPERATION, 0, 8), (od.TARGET_TORQUE, 0, 16)],
        2: [(od.TARGET_POSITION, 0, 32), (od.TORQUE_OFFSET, 0, 16)],
    },
    "tpdo": {
        1: [(od.STATUSWORD, 0, 16), (od.POSITION_ACTUAL, 0, 32), (od.TORQUE_ACTUAL, 0, 16)],
        2: [(od.VELOCITY_ACTUAL, 0, 32), (od.MODES_DISPLAY, 0, 8), (od.ERROR_CODE, 0, 16)],
    },
}
SYNC_TRANSMISSION = 1  # TPDO on every SYNC, RPDO applied at the next SYNC

WRITE, CHECK, RATIO, HOMED = "write", "check", "ratio", "homed"
INCREMENTAL = ("drive", "manual")  # homing modes of an incremental encoder


@dataclass(frozen=True)
class SdoStep:
    """One SDO access of start-up: a write; a read that must equal `value` (CHECK); a
    ratio whose subindices 1 and 2 must be equal (RATIO); the homing-attained check (HOMED:
    statusword bits 12/13 in homing mode). An `optional` check is dropped, with a note,
    when the dictionary lacks its object."""

    kind: str  # WRITE, CHECK, RATIO, HOMED
    index: int
    sub: int
    value: int
    source: str  # where the value comes from: a config key, "PDO mapping", ...
    optional: bool = False

    @property
    def where(self) -> str:
        return f"0x{self.index:04X}:{self.sub:02X}"


@dataclass
class DrivePlan:
    """Start-up of one drive, after its reads; see the module docstring."""

    joint: str
    node_id: int
    key: str  # the drive's entry in the config: "drives[1]"
    source: str  # the dictionary's file, or "built-in dictionary"
    scaling: DriveScaling
    steps: list[SdoStep] = field(default_factory=list)
    skipped: list[SdoStep] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what the plan could not check

    @property
    def writes(self) -> list[SdoStep]:
        return [s for s in self.steps if s.kind == WRITE]

    def name(self, dic: odm.ObjectDictionary, step: SdoStep) -> str:
        var = find_variable(dic, step.index, step.sub)
        return var.name if var is not None else "?"


def find_variable(dic: odm.ObjectDictionary, index: int, sub: int) -> odm.ODVariable | None:
    """The dictionary's variable at index:sub, or None (arrays: only the subindices it lists)."""
    if index not in dic:
        return None
    obj = dic[index]
    if isinstance(obj, odm.ODVariable):
        return obj if sub == 0 else None
    return obj.subindices.get(sub)


def _skipped(d: DriveConfig, index: int, sub: int) -> bool:
    return any(s == index if isinstance(s, int) else tuple(s) == (index, sub) for s in d.skip)


def default_position_limits(cfg: TestbedConfig, joint: str) -> tuple[float, float]:
    """The drive-side position limits (rad) of a joint: its range, widened by the margin.

    θ1, θ1': link 1 stays off the base (0 ≤ θ1 ≤ π when the base corners are farther than
    the joint housing, `geometry.link1_bound`); θ2, θ2': the links never fold back
    (|θ2| ≤ π − ε̄). The safety stage trips inside these; the drive stops at them.
    """
    from testbed.model.geometry import link1_bound  # noqa: PLC0415 - shapely only when needed

    margin = math.radians(cfg.drive_safety.limit_margin_deg)
    if joint in ("theta2", "theta2p"):
        lim = math.pi - math.radians(cfg.limits.angle_margin_deg)
        return -lim - margin, lim + margin
    (x0, x1), rj = cfg.base.x_range, cfg.base.joint_radius
    xj = 0.0 if joint == "theta1" else cfg.robot.w
    lo = link1_bound(x1 - xj, rj)
    hi = math.pi - link1_bound(xj - x0, rj)
    return lo - margin, hi + margin


def homing_window(cfg: TestbedConfig, d: DriveConfig) -> tuple[float, float]:
    """Where an absolute encoder must find its joint (rad): homing.window, else the drive's
    position limits (configured, or the joint's range)."""
    return d.homing.window or d.position_limits or default_position_limits(cfg, d.joint)


def drive_plan(cfg: TestbedConfig, d: DriveConfig, source: str, scaling: DriveScaling, *,
               mode: Mode, homing_offset: float | None = None) -> DrivePlan:
    """Every SDO step start-up takes on drive `d` once its reads are done (module docstring).

    `scaling` carries the rated torque the drive reported (0x6076); `homing_offset` (rad)
    overrides `homing.offset` (`testbed home JOINT --at DEG`)."""
    key = f"drives[{[x.joint for x in cfg.drives].index(d.joint)}]"
    plan = DrivePlan(d.joint, d.node_id, key, source, scaling)
    for step in _pdo_steps(d.node_id):
        plan.steps.append(step)
    standard = _standard_writes(cfg, d, key, scaling, mode, homing_offset)
    for step in standard:
        (plan.skipped if _skipped(d, step.index, step.sub) else plan.steps).append(step)
    extra = [SdoStep(WRITE, index, sub, value, f"{key}.sdo") for index, sub, value in d.sdo]
    plan.steps += extra
    # Read back every write but the PDO mapping (the drive honours it or aborts the write).
    written: dict[tuple[int, int], SdoStep] = {}
    for step in plan.steps:
        if step.kind == WRITE and step.source != "PDO mapping":
            written[(step.index, step.sub)] = step
    plan.steps += [SdoStep(CHECK, s.index, s.sub, s.value, f"read back ({s.source})") for s in written.values()]
    plan.steps += _unit_checks(d, key)
    if d.homing.mode in INCREMENTAL:
        # Homed? The statusword in homing mode (bit 12 attained, bit 13 error), then the mode again.
        plan.steps += [SdoStep(WRITE, od.MODES_OF_OPERATION, 0, int(Mode.HOMING), "homing status"),
                       SdoStep(HOMED, od.STATUSWORD, 0, od.SW_HOMING_ATTAINED, f"{key}.homing.mode"),
                       SdoStep(WRITE, od.MODES_OF_OPERATION, 0, int(mode), "homing status")]
    return plan


def _pdo_steps(node_id: int) -> list[SdoStep]:
    """CiA 301 order per PDO: COB-ID invalid, transmission type, count 0, entries, count, COB-ID."""
    out: list[SdoStep] = []
    src = "PDO mapping"
    for kind, com, mp, bases in (("tpdo", od.TPDO_COM, od.TPDO_MAP, od.TPDO_BASE),
                                 ("rpdo", od.RPDO_COM, od.RPDO_MAP, od.RPDO_BASE)):
        for n in range(1, od.N_PDO + 1):
            cob = bases[n - 1] + node_id
            entries = PDO_LAYOUT[kind].get(n, [])
            out.append(SdoStep(WRITE, com + n - 1, 1, od.PDO_NOT_VALID | cob, src))
            if entries:
                out.append(SdoStep(WRITE, com + n - 1, 2, SYNC_TRANSMISSION, src))
            out.append(SdoStep(WRITE, mp + n - 1, 0, 0, src))
            if entries:
                out += [SdoStep(WRITE, mp + n - 1, k, od.mapping_entry(*e), src)
                        for k, e in enumerate(entries, start=1)]
                out.append(SdoStep(WRITE, mp + n - 1, 0, len(entries), src))
                out.append(SdoStep(WRITE, com + n - 1, 1, cob, src))
    return out


def _standard_writes(cfg: TestbedConfig, d: DriveConfig, key: str, sc: DriveScaling, mode: Mode,
                     homing_offset: float | None) -> list[SdoStep]:
    dt, ds = cfg.drive_timing, cfg.drive_safety
    cycle = 1.0 / cfg.rates.joint_loop
    lo, hi = d.position_limits or default_position_limits(cfg, d.joint)
    cmin, cmax = sc.counts_span(lo, hi)
    w = [
        (od.PRODUCER_HEARTBEAT, 0, int(round(dt.heartbeat_period * 1000)), "drive_timing.heartbeat_period"),
        (od.CONSUMER_HEARTBEAT, 1, (od.MASTER_NODE_ID << 16) | int(round(dt.heartbeat_consumer * 1000)),
         "drive_timing.heartbeat_consumer"),
        (od.COMM_CYCLE_PERIOD, 0, int(round(cycle * 1e6)), "rates.joint_loop"),
        (od.INTERPOLATION_PERIOD, 1, int(round(cycle * 1000)), "rates.joint_loop"),
        (od.INTERPOLATION_PERIOD, 2, -3, "rates.joint_loop"),
        (od.POLARITY, 0, 0, f"{key}.polarity (applied by the master)"),
        (od.MAX_TORQUE, 0, sc.max_torque_permille, f"{key}.max_torque / rated torque"),
        (od.ABORT_CONNECTION_OPTION, 0, od.ABORT_CONNECTION_CODES[ds.on_master_loss],
         "drive_safety.on_master_loss"),
        (od.QUICK_STOP_OPTION, 0, ds.quick_stop_option, "drive_safety.quick_stop_option"),
        (od.SHUTDOWN_OPTION, 0, ds.shutdown_option, "drive_safety.shutdown_option"),
        (od.DISABLE_OPERATION_OPTION, 0, ds.disable_option, "drive_safety.disable_option"),
        (od.FAULT_REACTION_OPTION, 0, ds.fault_reaction, "drive_safety.fault_reaction"),
        (od.QUICK_STOP_DECELERATION, 0, sc.acceleration(ds.quick_stop_deceleration),
         "drive_safety.quick_stop_deceleration"),
        (od.MAX_MOTOR_SPEED, 0, sc.speed(ds.max_speed), "drive_safety.max_speed"),
        (od.SOFTWARE_POSITION_LIMIT, 1, cmin, f"{key}.position_limits" if d.position_limits else "joint range"),
        (od.SOFTWARE_POSITION_LIMIT, 2, cmax, f"{key}.position_limits" if d.position_limits else "joint range"),
        (od.FOLLOWING_ERROR_WINDOW, 0, int(round(ds.following_error * sc.counts_per_rad)),
         "drive_safety.following_error"),
        (od.FOLLOWING_ERROR_TIMEOUT, 0, int(round(ds.following_error_timeout * 1000)),
         "drive_safety.following_error_timeout"),
    ]
    h = d.homing
    if h.mode in INCREMENTAL:
        offset = h.offset if homing_offset is None else homing_offset
        method = h.method if h.mode == "drive" else od.HOMING_ON_CURRENT_POSITION
        w += [(od.HOMING_METHOD, 0, method, f"{key}.homing.method" if h.mode == "drive" else "manual zero"),
              (od.HOMING_SPEEDS, 1, sc.speed(h.speeds[0]), f"{key}.homing.speeds"),
              (od.HOMING_SPEEDS, 2, sc.speed(h.speeds[1]), f"{key}.homing.speeds"),
              (od.HOMING_ACCELERATION, 0, sc.acceleration(h.acceleration), f"{key}.homing.acceleration"),
              (od.HOME_OFFSET, 0, sc.counts(offset), f"{key}.homing.offset")]
    w.append((od.MODES_OF_OPERATION, 0, int(mode), "the loop's mode (CST)" if mode is Mode.CST else "mode"))
    return [SdoStep(WRITE, index, sub, value, src) for index, sub, value, src in w]


def _unit_checks(d: DriveConfig, key: str) -> list[SdoStep]:
    """Objects the master never writes but must agree with: the velocity unit, and no
    position scaling by the drive itself (gear 0x6091, feed 0x6092 at 1:1: the master
    applies gear_ratio). Dropped with a note when the dictionary lacks them."""
    out = []
    code = velocity_unit_code(d)
    if code is not None:
        out.append(SdoStep(CHECK, od.SI_UNIT_VELOCITY, 0, code,
                           f"{key}.velocity_unit = {velocity_unit_name(code)}", optional=True))
    out += [SdoStep(RATIO, index, 1, 1, f"1:1 {what} (the master applies {key}.gear_ratio)", optional=True)
            for index, what in ((od.GEAR_RATIO, "gear ratio"), (od.FEED_CONSTANT, "feed constant"))]
    return out


_RANGES = {
    odm.BOOLEAN: (0, 1), odm.UNSIGNED8: (0, 0xFF), odm.UNSIGNED16: (0, 0xFFFF),
    odm.UNSIGNED32: (0, 0xFFFF_FFFF), odm.INTEGER8: (-0x80, 0x7F), odm.INTEGER16: (-0x8000, 0x7FFF),
    odm.INTEGER32: (-0x8000_0000, 0x7FFF_FFFF),
}


def step_problem(dic: odm.ObjectDictionary, step: SdoStep) -> str | None:
    """Why `step` cannot be made on a drive with dictionary `dic` (None: it can)."""
    var = find_variable(dic, step.index, step.sub)
    if var is None or (step.kind == RATIO and find_variable(dic, step.index, 2) is None):
        return "not in the dictionary"
    if step.kind == WRITE:
        if not var.writable:
            return f"{var.name} is {var.access_type} (read-only)"
        rng = _RANGES.get(var.data_type)
        if rng is None:
            return f"{var.name}: data type 0x{var.data_type:04X} is not an integer"
        lo, hi = rng
        if var.min is not None:
            lo = max(lo, var.min)
        if var.max is not None:
            hi = min(hi, var.max)
        if not lo <= step.value <= hi:
            return f"{var.name}: value {step.value} outside [{lo}, {hi}]"
    elif not var.readable:
        return f"{var.name} cannot be read"
    return None


def plan_problems(plan: DrivePlan, dic: odm.ObjectDictionary) -> list[str]:
    """One line per step the drive cannot take, naming the drive, the object, the file and the
    reason; optional checks on objects the dictionary lacks move to `plan.notes`."""
    out: list[str] = []
    keep: list[SdoStep] = []
    refused: set[tuple[int, int]] = set()
    for step in plan.steps:
        why = step_problem(dic, step)
        if why == "not in the dictionary" and step.optional:
            plan.notes.append(f"{step.where} is not in {plan.source}: not checked ({step.source})")
            continue
        keep.append(step)
        if why is None or (step.kind == CHECK and (step.index, step.sub) in refused):
            continue  # a write already refused is not read back either
        if step.kind == WRITE:
            refused.add((step.index, step.sub))
        hint = ""
        if why == "not in the dictionary" and step.kind == WRITE and ".sdo" not in step.source:
            hint = f"; if the drive has no such object, add 0x{step.index:04X} to {plan.key}.skip"
        out.append(f"drive {plan.joint} (node {plan.node_id}): {step.kind} {step.where} "
                   f"({step.source}): {why} in {plan.source}{hint}")
    plan.steps = keep
    return out
