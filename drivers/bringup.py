"""Bring-up procedures on the drives: scan, homing, jog with a deadman, monitor, orderly shutdown.

Each one works through a `CycleIO`, the loop's own view of the devices (the mock backend's
BusIO in lockstep, a bench on the lab's bus): `measurements(t)` polls the bus once per
tick, `send_joint(cmd)` sends the RPDOs and the SYNC, `advance(t_next)` lets time pass
(steps the mock, or sleeps to the deadline). So the same code runs in tests, with
`testbed ... --mock`, and on hardware, and everything it does is on the wire.

`scan` uses SDO only (no cyclic traffic): it listens for heartbeats and boot-ups for a
while, then asks every configured node (and, when asked, every other node id) for its
identity. The others run on the cyclic path of `cia402.JointDrives`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import can
import canopen
import numpy as np

from testbed.canproto import od
from testbed.canproto.od import State402
from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.drivers.canio import CanMeasurements, CanNodes
from testbed.drivers.drive_setup import default_position_limits
from testbed.messages import JointCommand, JointMode

SCAN_OBJECTS: tuple[tuple[int, int, str, str], ...] = (
    (od.DEVICE_TYPE, 0, "device_type", "u32"),
    (od.IDENTITY, 1, "vendor_id", "u32"),
    (od.IDENTITY, 2, "product_code", "u32"),
    (od.IDENTITY, 3, "revision", "u32"),
    (od.IDENTITY, 4, "serial", "u32"),
    (od.DEVICE_NAME, 0, "device_name", "str"),
    (od.SOFTWARE_VERSION, 0, "software_version", "str"),
    (od.SUPPORTED_MODES, 0, "supported_modes", "u32"),
)
NMT_NAMES = {0x00: "PRE-OPERATIONAL (boot-up)", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}


class CycleIO(Protocol):
    """What the procedures need of the loop's io (plant_io.CanLoopIO and its kin)."""

    nodes: CanNodes

    def now(self) -> float: ...
    def measurements(self, t: float) -> CanMeasurements: ...
    def send_joint(self, cmd: JointCommand) -> None: ...
    def advance(self, t_next: float) -> None: ...


def _dt(io: CycleIO) -> float:
    return 1.0 / io.nodes.cfg.rates.joint_loop


def cycle(io: CycleIO, command: Callable[[float, CanMeasurements], JointCommand]) -> CanMeasurements:
    """One joint-loop tick: poll, command, let time pass."""
    t = io.now()
    m = io.measurements(t)
    io.send_joint(command(t, m))
    io.advance(t + _dt(io))
    return m


def zero_torque(t: float, m: CanMeasurements) -> JointCommand:
    return JointCommand(t, JointMode.TORQUE, np.zeros(4))


def hold(t: float, m: CanMeasurements) -> JointCommand:
    return JointCommand(t, JointMode.HOLD, np.zeros(4))


def wait_enabled(io: CycleIO, timeout: float = 1.0) -> bool:
    """Tick with zero torque until every drive is in OPERATION ENABLED (False on timeout)."""
    t_end = io.now() + timeout
    while io.now() <= t_end:
        cycle(io, zero_torque)
        if io.nodes.drives.health(io.now()).all_enabled:
            return True
    return False


def fresh_sample(io: CycleIO, max_cycles: int = 10) -> CanMeasurements:
    """Tick with zero torque until every joint has a valid sample (TPDOs after a SYNC)."""
    m = cycle(io, zero_torque)
    for _ in range(max_cycles):
        if m.joints.valid.all():
            break
        m = cycle(io, zero_torque)
    return m


# -- scan ---------------------------------------------------------------------------------
@dataclass
class NodeReport:
    """One node id as the scan saw it."""

    node_id: int
    joint: str | None  # the configured joint at this id, if any
    heartbeat: str | None = None  # NMT state of the last heartbeat (None: none heard)
    bootup: bool = False
    identity: dict[str, int | str | None] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def answered(self) -> bool:
        return self.identity.get("device_type") is not None


@dataclass
class ScanReport:
    nodes: list[NodeReport]
    problems: list[str]  # every mismatch with the config, one line each
    error_frames: int
    listen_s: float

    def as_dict(self) -> dict:
        return {"nodes": [vars(n) | {"answered": n.answered} for n in self.nodes],
                "problems": self.problems, "error_frames": self.error_frames, "listen_s": self.listen_s}


def scan(nodes: CanNodes, wait: Callable[[float], None], *, listen: float, peer: Callable[[], None] | None,
         all_ids: bool = False, timeout: float = 0.3) -> ScanReport:
    """Heartbeats and boot-ups heard within `listen` s (`wait(s)` lets that time pass: the mock
    steps, or the caller sleeps), then the identity objects of every configured node over
    SDO (every id 1-127 with `all_ids`); mismatches with the config named."""
    cfg = nodes.cfg
    by_id = {d.node_id: d.joint for d in cfg.drives}
    heard: dict[int, NodeReport] = {}
    h0 = nodes.bus.health()
    wait(listen)
    for msg in nodes.bus.receive():
        cob = msg.arbitration_id
        if od.HEARTBEAT_BASE < cob <= od.HEARTBEAT_BASE + 0x7F and len(msg.data) == 1 \
                and cob != od.HEARTBEAT_BASE + od.MASTER_NODE_ID:
            n = cob - od.HEARTBEAT_BASE
            r = heard.setdefault(n, NodeReport(n, by_id.get(n)))
            state = msg.data[0] & 0x7F
            r.bootup |= state == 0
            r.heartbeat = NMT_NAMES.get(state, f"0x{state:02X}")
    errors = nodes.bus.health().error_frames - h0.error_frames
    ids = sorted(set(by_id) | set(heard) | (set(range(1, 128)) if all_ids else set()))
    reports = []
    drives = nodes.drives
    with drives.sdo_session(peer):
        for n in ids:
            r = heard.get(n) or NodeReport(n, by_id.get(n))
            r.identity = _identity(drives, n, timeout if n in by_id or n in heard else min(timeout, 0.05))
            if r.answered or r.heartbeat is not None or n in by_id:
                reports.append(r)
    problems = _scan_problems(cfg, reports, errors)
    return ScanReport(reports, problems, errors, listen)


def _identity(drives, node_id: int, timeout: float) -> dict[str, int | str | None]:
    out: dict[str, int | str | None] = {}
    with drives.probe(node_id) as sdo:
        if timeout and "RESPONSE_TIMEOUT" not in sdo.__dict__:
            sdo.RESPONSE_TIMEOUT = timeout
        for index, sub, key, kind in SCAN_OBJECTS:
            try:
                data = bytes(sdo.upload(index, sub))
            except canopen.SdoAbortedError:
                out[key] = None
                continue
            except (canopen.SdoCommunicationError, can.CanError):
                out[key] = None
                if key == "device_type":
                    break  # nobody at this id
                continue
            out[key] = data.decode("ascii", "replace").rstrip("\0") if kind == "str" \
                else int.from_bytes(data[:4], "little")
    return out


def _scan_problems(cfg: TestbedConfig, reports: list[NodeReport], errors: int) -> list[str]:
    out = []
    for i, d in enumerate(cfg.drives):
        r = next((x for x in reports if x.node_id == d.node_id), None)
        if r is None or not r.answered:
            out.append(f"{d.joint}: node {d.node_id} (drives[{i}].node_id) does not answer"
                       + (f" (heartbeat heard: {r.heartbeat})" if r is not None and r.heartbeat else ""))
            continue
        dev = int(r.identity["device_type"] or 0)
        if dev & 0xFFFF != 402:
            out.append(f"{d.joint}: node {d.node_id} is no CiA 402 drive (device type 0x{dev:08X})")
        if d.eds is not None:
            try:
                info = od.load_dictionary(d.eds, d.node_id).device_information
            except od.DictionaryError as e:
                out.append(str(e))
                continue
            for key, want in (("vendor_id", info.vendor_number), ("product_code", info.product_number)):
                got = r.identity.get(key)
                if want is not None and got is not None and got != want:
                    out.append(f"{d.joint}: node {d.node_id} reports {key} 0x{got:08X}, {d.eds} describes "
                               f"0x{want:08X}: another drive model")
            if info.allowed_baudrates and cfg.can.bitrate not in info.allowed_baudrates:
                out.append(f"{d.joint}: {d.eds} lists bitrates {sorted(info.allowed_baudrates)}, the config's "
                           f"can.bitrate is {cfg.can.bitrate}")
    for r in reports:
        if r.joint is None:
            what = f"device type 0x{int(r.identity['device_type']):08X}" if r.answered else \
                f"heartbeat {r.heartbeat}"
            out.append(f"node {r.node_id} is on the bus ({what}) but not in the config")
    if errors:
        out.append(f"{errors} error frames while listening: a node at another bitrate than the config's "
                   f"{cfg.can.bitrate} bit/s, or a termination fault")
    return out


# -- homing -------------------------------------------------------------------------------
@dataclass
class HomingResult:
    joint: str
    state: str  # "done", "error", "timeout"
    angle: float  # rad, the joint angle the drive reports afterwards
    detail: str = ""


def home(io: CycleIO, joints: list[str], timeout: float | None = None) -> list[HomingResult]:
    """Run each joint's homing method in turn (the drives started with require_homed=False and
    enabled); the other joints get no torque meanwhile."""
    drives = io.nodes.drives
    out = []
    for j in joints:
        d = drives.drive(j)
        limit = timeout if timeout is not None else d.cfg.homing.timeout
        drives.home(j)
        t_end = io.now() + limit
        state = "timeout"
        while io.now() <= t_end:
            m = cycle(io, zero_torque)
            s = drives.homing_state(j)
            if s in ("done", "error"):
                state = s
                break
        m = cycle(io, zero_torque)
        detail = str(d.fault) if state == "error" and d.fault is not None else ""
        out.append(HomingResult(j, state, float(m.joints.position[d.index]), detail))
    return out


# -- jog ----------------------------------------------------------------------------------
SETTLED = 1e-3  # rad: a position jog ends within this of its target


class Deadman(Protocol):
    def alive(self, t: float) -> bool:
        """True while the operator holds the deadman (key, button, command stream)."""


@dataclass
class ScriptedDeadman:
    """A deadman held until `release_at` (s on the io's clock): tests, scripted moves."""

    release_at: float = math.inf

    def alive(self, t: float) -> bool:
        return t < self.release_at


@dataclass
class JogResult:
    joint: str
    reason: str  # "done", "deadman", "limit", "fault", "timeout"
    start: float  # rad
    end: float  # rad
    t_release: float | None  # when the deadman (or the command) stopped
    t_stopped: float | None  # when the joint came to rest after it
    samples: list[tuple[float, float, float]] = field(default_factory=list)  # (t, angle, rate)

    @property
    def moved(self) -> float:
        return self.end - self.start

    @property
    def stop_latency(self) -> float | None:
        if self.t_release is None or self.t_stopped is None:
            return None
        return self.t_stopped - self.t_release

    def as_dict(self) -> dict:
        return {"joint": self.joint, "reason": self.reason, "start_deg": math.degrees(self.start),
                "end_deg": math.degrees(self.end), "moved_deg": math.degrees(self.moved),
                "t_release": self.t_release, "t_stopped": self.t_stopped, "stop_latency_s": self.stop_latency}


def soft_limits(cfg: TestbedConfig, joint: str) -> tuple[float, float]:
    """The jog's limits (rad): the drive's position limits pulled in by the drive-side margin, so
    the jog stops before the drive's own limits (0x607D) would."""
    d = cfg.drive_for(joint)
    margin = math.radians(cfg.drive_safety.limit_margin_deg)
    lo, hi = d.position_limits or default_position_limits(cfg, joint)
    return lo + margin, hi - margin


def jog(io: CycleIO, joint: str, deadman: Deadman, *, torque: float | None = None,
        position: float | None = None, speed: float = math.radians(10.0), timeout: float = 30.0,
        rest: float = 0.005) -> JogResult:
    """Move one joint while `deadman` is alive: a torque (N m, CST, no torque beyond `speed`, the
    other joints free) or a relative move (rad, CSP at `speed`, the others holding). The motion
    ends at the target (then held there until at rest), at the soft limits, on a drive fault,
    or when the deadman lets go: then a quick stop (the drives hold position). The stop
    latency runs from the tick that saw the deadman gone to the first sample in which the
    joint has stopped: its rate reversed or below `rest` rad/s. The drives must be started
    and enabled."""
    if (torque is None) == (position is None):
        raise ValueError("jog: give a torque or a position, not both")
    d = io.nodes.drives.drive(joint)
    i = d.index
    lo, hi = soft_limits(io.nodes.cfg, joint)
    t0 = io.now()
    q0 = io.measurements(t0).joints.position.copy()
    start = float(q0[i])
    target = None if position is None else float(np.clip(start + position, lo, hi))
    res = JogResult(joint, "timeout", start, start, None, None)
    law = _jog_law(i, q0, t0, torque, target, speed)
    v_release = 0.0
    while io.now() - t0 <= timeout:
        t = io.now()
        m = io.measurements(t)
        q, qd = float(m.joints.position[i]), float(m.joints.velocity[i])
        res.samples.append((t, q, qd))
        reason = _jog_reason(d, deadman, t, q, qd, lo, hi, torque, target, speed)
        if reason is not None:
            res.reason, v_release = reason, qd
            if reason != "done":
                res.t_release = t
            break
        io.send_joint(law(t, m))
        io.advance(t + _dt(io))
    if res.reason != "timeout":
        _jog_stop(io, res, law if res.reason == "done" else hold, i, v_release, target, rest)
    res.end = float(io.measurements(io.now()).joints.position[i])
    return res


def _jog_law(i: int, q0: np.ndarray, t0: float, torque: float | None, target: float | None,
             speed: float) -> Callable[[float, CanMeasurements], JointCommand]:
    """The jog's command law: joint i's torque while slower than `speed` (CST), or a ramp at
    `speed` from q0 to `target` (CSP, the others holding q0)."""
    start = float(q0[i])

    def law(t: float, m: CanMeasurements) -> JointCommand:
        if torque is not None:
            tau = np.zeros(4)
            rate = float(m.joints.velocity[i])
            tau[i] = torque if abs(rate) < speed or rate * torque < 0 else 0.0
            return JointCommand(t, JointMode.TORQUE, tau)
        s = min(1.0, speed * (t - t0) / max(abs(target - start), 1e-9))
        pos = q0.copy()
        pos[i] = start + s * (target - start)
        return JointCommand(t, JointMode.POSITION, np.zeros(4), pos)

    return law


def _jog_stop(io: CycleIO, res: JogResult, stop, i: int, v_release: float, target: float | None,
              rest: float) -> None:
    """The stop after a jog: at the target the drive keeps it (`stop` is the jog's law); otherwise
    a quick stop, the drives hold. Records when joint i has stopped (rate reversed or below
    `rest`), for at most 1 s."""
    t_end = io.now() + 1.0
    while io.now() <= t_end:
        m = cycle(io, stop)
        qd = float(m.joints.velocity[i])
        res.samples.append((io.now(), float(m.joints.position[i]), qd))
        stopped = abs(qd) < rest or qd * v_release < 0
        if stopped and res.t_stopped is None:
            res.t_stopped = io.now()
        settled = abs(qd) < rest and abs(float(m.joints.position[i]) - target) < SETTLED \
            if res.reason == "done" else True
        if res.t_stopped is not None and settled:
            break
    if res.reason == "done":
        cycle(io, hold)


def _jog_reason(d, deadman: Deadman, t: float, q: float, qd: float, lo: float, hi: float,
                torque: float | None, target: float | None, speed: float) -> str | None:
    if d.fault is not None or d.state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
        return "fault"
    if not deadman.alive(t):
        return "deadman"
    if torque is not None and ((q >= hi and torque > 0) or (q <= lo and torque < 0)):
        return "limit"
    if target is not None and abs(q - target) < 0.02 * max(speed, 1e-3):
        return "done"
    return None


# -- monitor ------------------------------------------------------------------------------
def monitor_rows(nodes: CanNodes, m: CanMeasurements) -> list[dict]:
    """One row per joint: angle, velocity, torque (joint units), statusword state, NMT, fault."""
    h = nodes.drives.health(m.t)
    out = []
    for k, j in enumerate(JOINT_NAMES):
        d = nodes.drives.drive(j)
        f = h.active_faults[k]
        out.append({"joint": j, "node_id": d.node_id, "angle_deg": math.degrees(float(m.joints.position[k])),
                    "velocity_deg_s": math.degrees(float(m.joints.velocity[k])),
                    "torque_Nm": float(m.joints.torque[k]), "state": h.states[k], "nmt": h.nmt[k],
                    "statusword": d.statusword, "valid": bool(m.joints.valid[k]),
                    "emcy": None if f is None else str(f)})
    return out


# -- orderly shutdown ---------------------------------------------------------------------
def shutdown(io: CycleIO, peer: Callable[[], None] | None = None, max_cycles: int = 60) -> list[str]:
    """Quick stop, disable voltage, NMT pre-operational, the drives' heartbeat consumer off
    (`JointDrives.begin_shutdown` / `finish_shutdown`), on the cyclic path; what happened."""
    drives = io.nodes.drives
    drives.begin_shutdown()
    if drives.last_sync_t is not None and drives.last_sync_t >= io.now():
        io.advance(io.now() + _dt(io))  # this tick's commands went out already (the loop's last)
    n = 0
    while drives.shutdown_pending and n < max_cycles:
        cycle(io, hold)
        n += 1
    drives.finish_shutdown(peer)
    return list(drives.shutdown_log)
