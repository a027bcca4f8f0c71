"""CANopen CiA 402 master for the four joint drives, on top of `canopen`.

Start-up (`JointDrives.start`) uses SDO, in PRE-OPERATIONAL, and follows one plan per
drive (`drive_setup.drive_plan`, printed by `testbed drives configure --dry-run`):

1. before anything is sent, every drive's plan is checked against its dictionary (the
   vendor's EDS, or the built-in one): a write to an object the drive lacks, a read-only
   object or a value out of range stops start-up naming the drive, the object and the file;
2. per drive: NMT pre-operational; read the device type (402), the supported modes
   (0x6502), the statusword (a drive in FAULT is named with its error code and reset only
   when asked: `reset_faults`), the motor rated torque 0x6076 (never written: it is the
   base of every per-mille torque value);
3. per drive: PDO mapping, the standard writes (heartbeats, cycle, drive-side safety:
   0x6007, 0x605A-0x605E, 0x6085, 0x6072, 0x6080, 0x607D, 0x6065/0x6066; homing
   parameters), the config's extra writes, then every write read back, the velocity unit
   and the homing state checked: a mismatch or an unhomed incremental axis stops start-up
   naming it;
4. NMT start, then the enable sequence on the cyclic path.

Everything after that is the cyclic path, which never blocks and never uses SDO or
`BaseNode402`: `command()` sends the RPDOs and the SYNC, `poll()`/`update()`
read the TPDOs, heartbeats and EMCYs that arrived. The enable sequence (shutdown → switch
on → enable operation), fault reset, quick stop, homing (mode 6, controlword bit 4,
statusword bits 12/13) and the orderly shutdown (quick stop, disable voltage, NMT
pre-operational, the drives' heartbeat consumer off) are driven by the controlword of the
cyclic RPDO, watching the statusword of the cyclic TPDO, one cycle at a time. With
`reset_faults`, a drive found in FAULT at start-up gets one fault reset (CiA 402
transition 15) as the first step of its enable sequence; a fault that comes back, or any
fault once the drive has been enabled, stays latched for the operator (`reset_fault`).
An operator's reset is bounded: the drive must leave FAULT within `reset_timeout`, or the
reset has failed (the cause is still there) and the fault, with its EMCY, stays latched;
either way a `ResetOutcome` says so.

Start-up SDO without threads (determinism): the SDO client of
`canopen` sends a request and then waits on its response queue. In a
lockstep simulation the mock answers only when stepped, so `start(peer=...)`
takes the mock's frame-service function: after every frame the master sends
during start-up, the peer is called (the mock answers on the virtual bus)
and the master reads its bus synchronously, so the response is already
queued when the client waits for it. On hardware (`peer=None`, notifier
mode) the notifier thread hands frames straight to `canopen` during
start-up; the cyclic path then reads the notifier's buffer.

The library records heartbeats but does not supervise them: `update()`
declares a drive lost when no heartbeat came for `heartbeat_consumer`
(default 0.25 s = 1.5 periods after the first missed one, i.e. within 2
heartbeat periods), and its joint invalid.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import can
import canopen
import numpy as np
from canopen.emcy import EmcyError

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.canproto.units import DriveScaling, joint_rated_torque
from testbed.config import JOINT_NAMES, DriveConfig, TestbedConfig
from testbed.drivers import drive_setup as setup
from testbed.drivers.bus import BadFrames, CanBus, check_frame_length
from testbed.drivers.drive_setup import PDO_LAYOUT, SYNC_TRANSMISSION, DrivePlan, SdoStep
from testbed.messages import JointCommand, JointMeasurement, JointMode

__all__ = ["PDO_LAYOUT", "SYNC_TRANSMISSION", "DriveFault", "DriveHealth", "DriveStartError",
           "JointDrives"]

QUICK_STOP_HOLD = 6  # 0x605A: decelerate, then stay in QUICK STOP ACTIVE holding position
RATED_TORQUE_TOLERANCE = 0.01  # relative: 0x6076 has 1 mN m steps
MODE_CYCLES = 10  # enabled cycles with 0x6061 not the commanded mode before it is a fault
SHUTDOWN_CYCLES = 25  # per shutdown step, at most (0.1 s at 250 Hz): a drive that does not follow is named
_STOPPED = (State402.SWITCH_ON_DISABLED, State402.FAULT, State402.NOT_READY, None)


class DriveStartError(RuntimeError):
    """Start-up failed; the message names the drive, the object and the reason."""


@dataclass(frozen=True)
class DriveFault:
    """A fault of one drive: an EMCY, a lost heartbeat, an unexpected boot-up."""

    t: float
    joint: str
    node_id: int
    kind: str  # "emcy", "statusword" (FAULT without its EMCY), "heartbeat", "bootup", "homing", "mode"
    code: int  # EMCY error code (0 for the non-EMCY kinds)
    register: int
    text: str

    def __str__(self) -> str:
        return f"{self.joint} (node {self.node_id}) {self.kind} 0x{self.code:04X}: {self.text}"


@dataclass(frozen=True)
class ResetOutcome:
    """How an operator's fault reset of one drive ended (`JointDrives.reset_fault`)."""

    t: float
    joint: str
    node_id: int
    cleared: bool  # the drive left FAULT (transition 15)
    fault: DriveFault | None  # the fault that was reset, or the one still latched

    def __str__(self) -> str:
        what = "cleared" if self.cleared else "still in FAULT"
        return f"{self.joint} (node {self.node_id}): fault reset {what}" + (
            "" if self.fault is None else f" ({self.fault})")


@dataclass
class DriveHealth:
    """Snapshot of the four drives, in q order."""

    states: list[str]  # CiA 402 state names ("?" before the first statusword)
    nmt: list[str]
    heartbeat_age: list[float]  # s since the last heartbeat (inf: never)
    heartbeat_lost: list[bool]
    sample_age: list[float]  # s since the last complete TPDO sample
    missed_tpdo: list[int]  # TPDOs not received before the next SYNC
    active_faults: list[DriveFault | None]
    fault_log: list[DriveFault] = field(default_factory=list)
    syncs: int = 0

    @property
    def all_enabled(self) -> bool:
        return all(s == State402.OPERATION_ENABLED for s in self.states)


class _PumpedNetwork(canopen.Network):
    """A canopen Network that sends through `CanBus` and can pump a lockstep peer."""

    def __init__(self, bus: CanBus):
        super().__init__(None)
        self.canbus = bus
        self.after_send: Callable[[], None] | None = None

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self.canbus.send(can.Message(arbitration_id=can_id, data=bytes(data),
                                     is_extended_id=can_id > 0x7FF, is_remote_frame=remote))
        if self.after_send is not None:
            self.after_send()


class _Drive:
    """The master's view of one drive: its canopen node, PDO codecs, latest sample."""

    def __init__(self, joint: str, index: int, cfg: TestbedConfig, network: _PumpedNetwork):
        d = cfg.drive_for(joint)
        self.cfg = d
        self.joint, self.index, self.node_id = joint, index, d.node_id
        dic, self.source = od.dictionary_for(d)
        self.node = canopen.RemoteNode(d.node_id, dic)
        network.add_node(self.node)
        self.dic = dic
        self.scale = provisional_scaling(d, dic)
        try:
            self.rpdo = {n: od.pdo_struct(dic, e) for n, e in PDO_LAYOUT["rpdo"].items()}
            self.tpdo = {n: od.pdo_struct(dic, e) for n, e in PDO_LAYOUT["tpdo"].items()}
        except ValueError as e:
            raise od.DictionaryError(f"drive {joint} (node {d.node_id}): {self.source}: {e}") from None
        self.rpdo_id = {n: od.RPDO_BASE[n - 1] + d.node_id for n in self.rpdo}
        self.tpdo_id = {n: od.TPDO_BASE[n - 1] + d.node_id for n in self.tpdo}
        # latest values (drive units) and when they were sampled
        self.statusword: int | None = None
        self.state: State402 | None = None
        self.position = 0
        self.velocity = 0
        self.torque = 0
        self.mode_display = 0
        self.error_code = 0
        self.t_tpdo = {n: -math.inf for n in self.tpdo}
        self.missed = 0
        self.hb_t = -math.inf
        self.hb_state: int | None = None
        self.hb_lost = False
        self.fault: DriveFault | None = None
        self.reset_phase = 0  # fault reset: 1 = send 0x0000, 2 = send the 0x0080 edge
        self.reset_watch: tuple[float, DriveFault | None] | None = None  # operator's: (t, fault)
        self.started = False
        self.was_enabled = False  # reached OPERATION ENABLED since start()
        self.startup_reset = False  # its one start-up fault reset is used
        self.startup_fault: str | None = None  # found in FAULT at start-up (0x603F), with --reset-faults
        self.homed: bool | None = None  # incremental axes: homing attained (None: absolute)
        self.homing = 0  # 1 requested, 2 bit 4 low, 3 bit 4 high (running)
        self.mode_cmd: Mode | None = None  # the mode the last RPDO1 carried
        self.mode_mismatch = 0  # enabled cycles whose 0x6061 was not that mode
        self.plan: DrivePlan | None = None


def provisional_scaling(d: DriveConfig, dic) -> DriveScaling:
    """A drive's units until start-up reads its 0x6076: the config's rated torque, else the
    description's default 0x6076, else (not known at all) the max torque as a stand-in."""
    rated = d.rated_torque
    if rated is None and od.RATED_TORQUE in dic and dic[od.RATED_TORQUE].default:
        rated = joint_rated_torque(int(dic[od.RATED_TORQUE].default), d)
    return DriveScaling.from_config(d, rated if rated is not None else d.max_torque)


def dry_run_plans(cfg: TestbedConfig, mode: Mode = Mode.CST) -> list[tuple[DrivePlan, object, list[str]]]:
    """Every drive's start-up plan, its dictionary and its problems, without a bus: what
    `testbed drives configure --dry-run` prints (0x6076 from the config or the description).
    Raises od.DictionaryError for a description that cannot be read."""
    out = []
    for j in JOINT_NAMES:
        d = cfg.drive_for(j)
        dic, source = od.dictionary_for(d)
        plan = setup.drive_plan(cfg, d, source, provisional_scaling(d, dic), mode=mode)
        out.append((plan, dic, setup.plan_problems(plan, dic)))
    return out


@dataclass(frozen=True)
class StartupReads:
    """What start-up read from one drive before writing anything."""

    device_type: int
    supported_modes: int | None
    statusword: int
    error_code: int
    motor_rated_torque: int | None  # 0x6076, mN m at the motor


class _StepContext:
    """Turns an SDO or bus failure into a DriveStartError naming the drive and the step."""

    def __init__(self, d: _Drive, what: str):
        self.d, self.what = d, what

    def __enter__(self) -> _StepContext:
        return self

    def __exit__(self, kind, exc, tb) -> bool:
        if kind is not None and issubclass(kind, (canopen.SdoCommunicationError, canopen.SdoAbortedError,
                                                  can.CanError)):
            raise DriveStartError(f"drive {self.d.joint} (node {self.d.node_id}): {self.what}: {exc}") from None
        return False


class JointDrives:
    """The four CiA 402 joint drives: start-up, cyclic exchange, supervision, shutdown.

    `bus` is a `CanBus`; `bad` the shared counter of rejected frames. Raises
    `od.DictionaryError` (a ValueError) when a drive's device description cannot be used.
    """

    def __init__(self, cfg: TestbedConfig, bus: CanBus, bad: BadFrames | None = None,
                 reset_timeout: float = 0.1):
        self.cfg = cfg
        self.reset_timeout = reset_timeout  # s a drive has to leave FAULT after an operator's reset
        self.reset_outcomes: list[ResetOutcome] = []  # not yet taken (new_reset_outcomes)
        self.bus = bus
        self.bad = bad if bad is not None else BadFrames()
        self.network = _PumpedNetwork(bus)
        self.drives = [_Drive(j, i, cfg, self.network) for i, j in enumerate(JOINT_NAMES)]
        self.cycle = 1.0 / cfg.rates.joint_loop
        self.hb_period = cfg.drive_timing.heartbeat_period
        self.hb_consumer = cfg.drive_timing.heartbeat_consumer
        self.stale = cfg.safety.stale_joints_cycles * self.cycle
        self.mode = Mode.CST
        self.want_enabled = False
        self.reset_faults = False
        self.hold = False  # quick stop in effect this cycle
        self._qs_latched = False  # quick_stop() holds until enable()
        self.stopping: str | None = None  # orderly shutdown: "quick_stop", "disable", "done"
        self._stop_cycles = 0
        self.shutdown_log: list[str] = []  # what the shutdown did, per step (and who did not follow)
        self.faults_new: list[DriveFault] = []
        self.fault_log: list[DriveFault] = []
        self.startup_resets: list[DriveFault] = []  # the faults start-up reset (also in fault_log)
        self.syncs = 0
        self._sync_t: float | None = None
        self._next_master_hb = -math.inf
        self._t = 0.0
        self._routes: dict[int, Callable[[can.Message], bool]] = {}
        for d in self.drives:
            for n, cob in d.tpdo_id.items():
                self._routes[cob] = self._tpdo_route(d, n)
            self._routes[od.HEARTBEAT_BASE + d.node_id] = self._len_route(1, f"{d.joint} heartbeat")
            self._routes[od.EMCY_BASE + d.node_id] = self._len_route(8, f"{d.joint} EMCY")
            self._routes[od.SDO_TX_BASE + d.node_id] = self._len_route(8, f"{d.joint} SDO")
            self.network.subscribe(od.HEARTBEAT_BASE + d.node_id, self._hb_callback(d))
            d.node.emcy.add_callback(self._emcy_callback(d))

    # -- SDO sessions (start-up, bring-up tools, shutdown) -----------------------------
    @contextmanager
    def sdo_session(self, peer: Callable[[], None] | None = None) -> Iterator[None]:
        """SDO traffic outside the cyclic path: in lockstep `peer` answers after every frame
        sent (see the module docstring); on a notifier bus the notifier hands frames over."""
        if peer is None and not self.bus.threaded:
            raise ValueError("start-up on a lockstep bus needs a peer to answer the SDO "
                             "requests (e.g. MockCanNetwork.service), or a notifier bus")
        if peer is not None:
            def pump() -> None:
                peer()
                for msg in self.bus.receive():
                    self.feed(msg)
            self.network.after_send = pump
            # The answer is queued before the client waits, or it never comes: do not
            # wait on the wall clock for it.
            for d in self.drives:
                d.node.sdo.RESPONSE_TIMEOUT = 0.0
        else:
            self.bus.set_direct_handler(self.feed)
        try:
            yield
        finally:
            self.network.after_send = None
            self.bus.set_direct_handler(None)
            for d in self.drives:
                d.node.sdo.__dict__.pop("RESPONSE_TIMEOUT", None)

    @contextmanager
    def probe(self, node_id: int) -> Iterator[canopen.sdo.SdoClient]:
        """An SDO client for any node id, configured or not (inside an `sdo_session`): the
        configured drive's own, else a temporary node with an empty dictionary."""
        known = next((d for d in self.drives if d.node_id == node_id), None)
        if known is not None:
            yield known.node.sdo
            return
        node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())
        self.network.add_node(node)
        cob = od.SDO_TX_BASE + node_id
        self._routes[cob] = self._len_route(8, f"node {node_id} SDO")
        if self.network.after_send is not None:
            node.sdo.RESPONSE_TIMEOUT = 0.0
        try:
            yield node.sdo
        finally:
            del self._routes[cob]
            del self.network[node_id]

    def drive(self, joint: str | int) -> _Drive:
        if isinstance(joint, int):
            return self.drives[joint]
        for d in self.drives:
            if d.joint == joint:
                return d
        raise KeyError(f"no drive {joint!r}; the joints are {', '.join(JOINT_NAMES)}")

    def sdo_read(self, d: _Drive, index: int, sub: int = 0) -> int | float | str | bytes:
        """One SDO upload, decoded with the drive's dictionary (raw bytes for unknown objects)."""
        data = d.node.sdo.upload(index, sub)
        var = setup.find_variable(d.dic, index, sub)
        return var.decode_raw(data) if var is not None else bytes(data)

    def sdo_write(self, d: _Drive, index: int, sub: int, value: int) -> None:
        var = setup.find_variable(d.dic, index, sub)
        if var is None:
            raise ValueError(f"drive {d.joint} (node {d.node_id}): 0x{index:04X}:{sub:02X} is not in "
                             f"{d.source}")
        d.node.sdo.download(index, sub, var.encode_raw(value))

    # -- start-up (SDO allowed) ------------------------------------------------------
    def plans(self, mode: Mode = Mode.CST, homing_offsets: dict[str, float] | None = None,
              ) -> list[tuple[DrivePlan, list[str]]]:
        """Every drive's start-up plan (with its rated torque as known now) and its problems."""
        out = []
        for d in self.drives:
            plan = setup.drive_plan(self.cfg, d.cfg, d.source, d.scale, mode=mode,
                                    homing_offset=(homing_offsets or {}).get(d.joint))
            out.append((plan, setup.plan_problems(plan, d.dic)))
        return out

    def start(self, t: float, mode: Mode = Mode.CST, peer: Callable[[], None] | None = None,
              enable: bool = True, *, reset_faults: bool = False, require_homed: bool = True,
              homing_offsets: dict[str, float] | None = None) -> None:
        """Configure every drive over SDO, NMT-start it and request the enable sequence.

        `reset_faults`: a drive found in FAULT is reset once (else start-up stops, naming
        it); `require_homed`: an unhomed incremental axis stops start-up (`testbed home`
        starts without). Raises DriveStartError naming the drive and the step that failed.
        """
        self._t = t
        self.mode = Mode(mode)
        self.reset_faults = reset_faults
        self.stopping = None
        problems = [p for _, ps in self.plans(self.mode, homing_offsets) for p in ps]
        if problems:
            raise DriveStartError("; ".join(problems))
        with self.sdo_session(peer):
            for d in self.drives:
                self._take_reads(d, self._read_drive(d))
            checked = self.plans(self.mode, homing_offsets)  # with each drive's own 0x6076 now
            problems = [p for _, ps in checked for p in ps]
            if problems:
                raise DriveStartError("; ".join(problems))
            plans = [plan for plan, _ in checked]
            for d, plan in zip(self.drives, plans, strict=True):
                self._configure(d, plan)
            unhomed = [d for d in self.drives if d.homed is False]
            if unhomed and require_homed:
                raise DriveStartError("; ".join(
                    f"drive {d.joint} (node {d.node_id}): not homed (incremental encoder, homing mode "
                    f"{d.cfg.homing.mode}): run `testbed home {d.joint}`" for d in unhomed))
            self.network.nmt.send_command(0x01)  # NMT start all (broadcast)
        for d in self.drives:
            d.started = True
            d.was_enabled = d.startup_reset = False
            d.hb_t = t  # supervision grace: the first heartbeat is due within one period
            d.hb_lost = False
            d.homing = 0
        self._next_master_hb = t
        self.want_enabled = enable

    def _step(self, d: _Drive, what: str):
        """A context naming the drive and the step in any SDO failure; on a bus where time passes
        (hardware) the master's heartbeat goes on meanwhile, so that drives still watching it
        from an earlier start-up (0x1016) do not see the master lost during a long one."""
        if self.bus.threaded:
            now = self.bus.clock()
            if now >= self._next_master_hb:
                self.network.send_message(od.HEARTBEAT_BASE + od.MASTER_NODE_ID, bytes([0x05]))
                self._next_master_hb = now + self.hb_period
        return _StepContext(d, what)

    def _read_drive(self, d: _Drive) -> StartupReads:
        with self._step(d, "NMT pre-operational"):
            d.node.nmt.send_command(0x80)
        with self._step(d, "read device type 0x1000"):
            dev = int(self.sdo_read(d, od.DEVICE_TYPE))
        if dev & 0xFFFF != 402:
            raise DriveStartError(f"drive {d.joint} (node {d.node_id}): device type 0x{dev:08X}"
                                  f" is not a CiA 402 drive")
        modes = None
        if od.SUPPORTED_MODES in d.dic:
            with self._step(d, "read supported drive modes 0x6502"):
                modes = int(self.sdo_read(d, od.SUPPORTED_MODES))
            if not modes & od.mode_bit(self.mode):
                raise DriveStartError(f"drive {d.joint} (node {d.node_id}): 0x6502 supported drive modes "
                                      f"0x{modes:08X} lacks mode {int(self.mode)} ({self.mode.name})")
        with self._step(d, "read statusword 0x6041"):
            sw = int(self.sdo_read(d, od.STATUSWORD))
        code = 0
        if od.state_from_statusword(sw) in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
            with self._step(d, "read error code 0x603F"):
                code = int(self.sdo_read(d, od.ERROR_CODE)) if od.ERROR_CODE in d.dic else 0
            d.startup_fault = f"0x{code:04X} {od.emcy_text(code)}"
            if not self.reset_faults:
                raise DriveStartError(f"drive {d.joint} (node {d.node_id}): in FAULT at start-up: error "
                                      f"{d.startup_fault} (0x603F); reset it with --reset-faults or "
                                      f"`testbed drives fault-reset`")
        rated = None
        if od.RATED_TORQUE in d.dic:
            with self._step(d, "read motor rated torque 0x6076"):
                rated = int(self.sdo_read(d, od.RATED_TORQUE))
        if d.cfg.homing.mode == "absolute":
            with self._step(d, "read position actual 0x6064"):
                counts = int(self.sdo_read(d, od.POSITION_ACTUAL))
            self._check_window(d, counts)
        return StartupReads(dev, modes, sw, code, rated)

    def _check_window(self, d: _Drive, counts: int) -> None:
        """An absolute encoder must report an angle inside its window (homing.window, default the
        drive's position limits): outside it, the zero or the sign is wrong, or the encoder."""
        lo, hi = setup.homing_window(self.cfg, d.cfg)
        q = d.scale.angle(counts)
        if not lo <= q <= hi:
            raise DriveStartError(
                f"drive {d.joint} (node {d.node_id}): absolute encoder reads {math.degrees(q):.1f}° (0x6064 = "
                f"{counts}), outside its window [{math.degrees(lo):.1f}°, {math.degrees(hi):.1f}°]: check "
                f"position_offset, polarity and the encoder")

    def _take_reads(self, d: _Drive, r: StartupReads) -> None:
        """The drive's scaling from its own 0x6076 (the config's rated_torque is a check)."""
        c = d.cfg
        extra = next((v for i, s, v in c.sdo if (i, s) == (od.RATED_TORQUE, 0)), None)
        mnm = extra if extra is not None else r.motor_rated_torque
        if mnm is None or mnm <= 0:
            if c.rated_torque is None:
                raise DriveStartError(f"drive {d.joint} (node {d.node_id}): 0x6076 motor rated torque is "
                                      f"{'not in ' + d.source if mnm is None else mnm}: give rated_torque")
            rated = c.rated_torque
        else:
            rated = joint_rated_torque(mnm, c)
            if c.rated_torque is not None:
                if abs(rated - c.rated_torque) > RATED_TORQUE_TOLERANCE * c.rated_torque:
                    k = c.torque_constant if c.torque_constant is not None else c.gear_ratio
                    raise DriveStartError(
                        f"drive {d.joint} (node {d.node_id}): 0x6076 motor rated torque {mnm} mN m x "
                        f"torque constant {k:g} = {rated:g} N m at the joint, the config's rated_torque "
                        f"is {c.rated_torque:g} N m")
                rated = c.rated_torque
        d.scale = DriveScaling.from_config(c, rated)

    def _configure(self, d: _Drive, plan: DrivePlan) -> None:
        d.plan = plan
        d.homed = None
        for step in plan.steps:
            self._execute(d, step)

    def _execute(self, d: _Drive, step: SdoStep) -> None:
        name = setup.find_variable(d.dic, step.index, step.sub)
        what = f"{step.kind} {step.where}" + (f" {name.name}" if name is not None else "")
        with self._step(d, what):
            if step.kind == setup.WRITE:
                self.sdo_write(d, step.index, step.sub, step.value)
                return
            if step.kind == setup.RATIO:
                a, b = int(self.sdo_read(d, step.index, 1)), int(self.sdo_read(d, step.index, 2))
                if a != b:
                    raise DriveStartError(f"drive {d.joint} (node {d.node_id}): {what} is {a}:{b}, expected "
                                          f"1:1 ({step.source}): set it in the vendor's tool")
                return
            got = int(self.sdo_read(d, step.index, step.sub))
        if step.kind == setup.HOMED:
            d.homed = bool(got & od.SW_HOMING_ATTAINED) and not got & od.SW_HOMING_ERROR
        elif got != step.value:
            if step.source.startswith("read back ("):
                why = f"{step.source[len('read back ('):-1]} wrote {step.value}: the drive did not keep it"
            else:
                why = f"expected {step.value} (0x{step.value:X}) for {step.source}"
            raise DriveStartError(f"drive {d.joint} (node {d.node_id}): {what} reads {got} (0x{got:X}), {why}")

    # -- commands (cyclic path, non-blocking) ----------------------------------------------
    def enable(self) -> None:
        """Request the enable sequence (and release a latched quick stop)."""
        self.want_enabled = True
        self._qs_latched = False

    def disable(self) -> None:
        self.want_enabled = False

    def quick_stop(self) -> None:
        """Every drive to QUICK STOP ACTIVE (holds position, 0x605A = 6) until `enable()`."""
        self._qs_latched = True

    def fault_reset(self, joint: str | None = None) -> None:
        """Reset the fault of one drive (or all): 0x0000 then the 0x0080 rising edge."""
        for d in self.drives:
            if joint is None or d.joint == joint:
                d.reset_phase = 1
                d.fault = None

    def home(self, joint: str) -> None:
        """Run the drive's homing method (mode 6, controlword bit 4) once it is enabled;
        `homing_state(joint)` tells when it is done."""
        d = self.drive(joint)
        d.homing = 1
        d.homed = False

    def homing_state(self, joint: str) -> str:
        """"idle", "running", "done" (statusword: homing attained, target reached) or "error"."""
        d = self.drive(joint)
        if d.homing:
            return "running"
        if d.fault is not None and d.fault.kind == "homing":
            return "error"
        return "done" if d.homed else "idle"

    # -- orderly shutdown -------------------------------------------------------------------
    def begin_shutdown(self) -> None:
        """Quick stop every drive, then disable voltage (`command()` carries it out, one step
        per cycle); `shutdown_pending` is False when the drives are down."""
        if any(d.started for d in self.drives):
            self.stopping = "quick_stop"
            self._stop_cycles = 0
            self.shutdown_log = []

    @property
    def last_sync_t(self) -> float | None:
        """When the last SYNC went out (None: none yet)."""
        return self._sync_t

    @property
    def shutdown_pending(self) -> bool:
        return self.stopping in ("quick_stop", "disable")

    def _shutdown_progress(self) -> None:
        """After each cycle's statuswords: the next shutdown step when every drive followed
        (or, naming the ones that did not, after SHUTDOWN_CYCLES)."""
        self._stop_cycles += 1
        live = [d for d in self.drives if d.started and not d.hb_lost]
        if self.stopping == "quick_stop":
            done = [d for d in live if d.state in (State402.QUICK_STOP_ACTIVE, *_STOPPED)]
            nxt = "disable"
        else:
            done = [d for d in live if d.state in _STOPPED]
            nxt = "done"
        if len(done) < len(live) and self._stop_cycles < SHUTDOWN_CYCLES:
            return
        late = [f"{d.joint} ({d.state.value if d.state else '?'})" for d in live if d not in done]
        self.shutdown_log.append(f"{self.stopping}: {len(done)} of {len(live)} drives followed"
                                 + (f"; not: {', '.join(late)}" if late else ""))
        self.stopping, self._stop_cycles = nxt, 0
        if nxt == "done":
            self.want_enabled = False

    def finish_shutdown(self, peer: Callable[[], None] | None = None) -> None:
        """NMT pre-operational to every drive (PDOs stop), then each drive's heartbeat consumer
        off (0x1016:01 = 0 over SDO), so that the master going silent leaves no fault behind.
        A drive that does not answer is noted in `shutdown_log`, never raised."""
        if self.stopping is None:
            return
        self.network.nmt.send_command(0x80)  # enter pre-operational, broadcast
        self.shutdown_log.append("NMT pre-operational")
        try:
            with self.sdo_session(peer):
                for d in self.drives:
                    if not d.started:
                        continue
                    try:
                        self.sdo_write(d, od.CONSUMER_HEARTBEAT, 1, 0)
                    except (canopen.SdoCommunicationError, canopen.SdoAbortedError, can.CanError,
                            ValueError) as e:
                        self.shutdown_log.append(f"{d.joint}: consumer heartbeat off: {e}")
        except ValueError as e:  # no peer on a lockstep bus
            self.shutdown_log.append(f"consumer heartbeat off: {e}")
        for d in self.drives:
            d.started = False
        self.want_enabled = False
        self.stopping = "done"

    def reset_fault(self, t: float, joint: str | None = None) -> tuple[str, ...]:
        """The operator's fault reset (CiA 402 transition 15) of `joint`, or of every drive in
        FAULT or with a latched fault; returns the joints being reset. Each ends in a
        `ResetOutcome` within `reset_timeout` (see `new_reset_outcomes`): a drive still in
        FAULT then keeps its fault latched, never a silent retry."""
        out = []
        for d in self.drives:
            if (joint is None or d.joint == joint) and (d.fault is not None or d.state is State402.FAULT):
                d.reset_watch = (t, d.fault)
                self.fault_reset(d.joint)
                out.append(d.joint)
        return tuple(out)

    def new_reset_outcomes(self) -> list[ResetOutcome]:
        out, self.reset_outcomes = self.reset_outcomes, []
        return out

    def _watch_reset(self, d: _Drive, t: float) -> None:
        t0, fault = d.reset_watch
        if d.reset_phase == 0 and d.state not in (State402.FAULT, State402.FAULT_REACTION_ACTIVE, None):
            d.reset_watch = None
            self.reset_outcomes.append(ResetOutcome(t, d.joint, d.node_id, True, fault))
        elif t - t0 > self.reset_timeout:
            # The cause is still there: stop the edge, keep the fault (its EMCY if it came again).
            d.reset_watch = None
            d.reset_phase = 0
            if d.fault is None:
                d.fault = fault
            self.reset_outcomes.append(ResetOutcome(t, d.joint, d.node_id, False, d.fault))

    def command(self, cmd: JointCommand) -> None:
        """Send the RPDOs for `cmd`, then the SYNC that applies them (at time `cmd.t`)."""
        t = cmd.t
        self._t = t
        self._close_sync_window()
        # HOLD holds for as long as it is commanded; quick_stop() until enable().
        self.hold = self._qs_latched or cmd.mode is JointMode.HOLD
        if cmd.mode is JointMode.POSITION:
            mode = Mode.CSP
        elif cmd.mode is JointMode.TORQUE:
            mode = Mode.CST
        else:
            mode = self.mode
        self.mode = mode
        torque = np.asarray(cmd.torque, dtype=float)
        pos = None if cmd.position is None else np.asarray(cmd.position, dtype=float)
        for name, arr in (("torque", torque), ("position", pos)):
            if arr is not None and arr.shape != (4,):
                raise ValueError(f"JointCommand.{name}: expected 4 values (θ1, θ2, θ1', θ2'), "
                                 f"got shape {arr.shape}")
        if self.stopping in ("quick_stop", "disable"):
            self.hold = True
        send = self.network.send_message
        for d in self.drives:
            if not d.started:
                continue
            cw = self._controlword(d)
            enabled = d.state is State402.OPERATION_ENABLED and not self.hold
            if d.homing:  # the drive's own homing method: mode 6, no torque from here
                send(d.rpdo_id[1], d.rpdo[1].pack(cw, int(Mode.HOMING), 0))
                d.mode_cmd = Mode.HOMING
                continue
            d.mode_cmd = mode
            tq = d.scale.permille(_finite(torque[d.index])) if enabled else 0
            if mode is Mode.CSP:
                # Until enabled, the target follows the actual position: no jump on enable.
                target = d.scale.counts(_finite(pos[d.index])) if (enabled and pos is not None) \
                    else d.position
                send(d.rpdo_id[1], d.rpdo[1].pack(cw, int(mode), 0))
                send(d.rpdo_id[2], d.rpdo[2].pack(target, tq))
            else:
                send(d.rpdo_id[1], d.rpdo[1].pack(cw, int(mode), tq))
        self.network.sync.transmit()
        self.syncs += 1
        self._sync_t = t
        if t >= self._next_master_hb:
            send(od.HEARTBEAT_BASE + od.MASTER_NODE_ID, bytes([0x05]))
            self._next_master_hb = t + self.hb_period

    def _controlword(self, d: _Drive) -> int:
        s = d.state
        d.was_enabled |= s is State402.OPERATION_ENABLED
        if self.stopping == "quick_stop":
            return od.CW_DISABLE_VOLTAGE if s in (State402.FAULT, State402.FAULT_REACTION_ACTIVE) \
                else od.CW_QUICK_STOP
        if self.stopping in ("disable", "done"):
            return od.CW_DISABLE_VOLTAGE
        if s is State402.FAULT and self.want_enabled and self.reset_faults and not d.was_enabled \
                and not d.startup_reset and d.reset_phase == 0 and d.fault is not None:
            # Faulted before its first enable, and asked to: one reset (see the module docstring).
            d.startup_reset = True
            self.startup_resets.append(d.fault)
            self.fault_reset(d.joint)
        if d.reset_phase == 1:
            d.reset_phase = 2
            return od.CW_DISABLE_VOLTAGE
        if d.reset_phase == 2:
            if s is State402.FAULT:
                return od.CW_FAULT_RESET
            d.reset_phase = 0
        if s is None or s in (State402.NOT_READY, State402.FAULT_REACTION_ACTIVE, State402.FAULT):
            return od.CW_DISABLE_VOLTAGE
        if not self.want_enabled:
            return od.CW_SHUTDOWN if s is not State402.SWITCH_ON_DISABLED else od.CW_DISABLE_VOLTAGE
        if self.hold:
            if s in (State402.OPERATION_ENABLED, State402.QUICK_STOP_ACTIVE):
                return od.CW_QUICK_STOP
        if s is State402.SWITCH_ON_DISABLED:
            return od.CW_SHUTDOWN
        if s is State402.READY_TO_SWITCH_ON:
            return od.CW_SWITCH_ON
        if d.homing and s is State402.OPERATION_ENABLED:
            return self._homing_controlword(d)
        return od.CW_ENABLE_OPERATION  # SWITCHED ON -> 4, OE stays, QSA -> 16

    def _homing_controlword(self, d: _Drive) -> int:
        """Bit 4 low until the drive shows mode 6, then high (the rising edge starts the
        method) until the statusword says attained and target reached, or homing error."""
        sw = d.statusword or 0
        if d.homing == 1 or d.mode_display != Mode.HOMING:
            d.homing = 2 if d.mode_display == Mode.HOMING else 1
            return od.CW_ENABLE_OPERATION
        if d.homing == 2:
            d.homing = 3
            return od.CW_ENABLE_OPERATION | od.CW_HOMING_START
        if sw & od.SW_HOMING_ERROR:
            d.homing, d.homed = 0, False
            self._fault(d, self._t, "homing", 0, 0, f"homing error (method {d.cfg.homing.method}, "
                                                    f"statusword 0x{sw:04X})")
            return od.CW_ENABLE_OPERATION
        if sw & od.SW_HOMING_ATTAINED and sw & od.SW_TARGET_REACHED:
            d.homing, d.homed = 0, True
            return od.CW_ENABLE_OPERATION
        return od.CW_ENABLE_OPERATION | od.CW_HOMING_START

    def _close_sync_window(self) -> None:
        """Count the TPDOs that did not answer the previous SYNC before this one."""
        if self._sync_t is None:
            return
        for d in self.drives:
            if not d.started or d.hb_lost:
                continue
            for tt in d.t_tpdo.values():
                if tt < self._sync_t:
                    d.missed += 1

    # -- receiving ------------------------------------------------------------------------
    def feed(self, msg: can.Message) -> bool:
        """Route one received frame; False if it does not belong to the drives."""
        route = self._routes.get(msg.arbitration_id)
        if route is None:
            return False
        if msg.is_remote_frame:
            self.bad.add("remote_frame", msg, "remote frame on a drive COB-ID")
            return True
        if route(msg):
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        return True

    def _len_route(self, n: int, what: str) -> Callable[[can.Message], bool]:
        def check(msg: can.Message) -> bool:
            return check_frame_length(msg, n, self.bad, what)
        return check

    def _tpdo_route(self, d: _Drive, n: int) -> Callable[[can.Message], bool]:
        codec = d.tpdo[n]
        what = f"{d.joint} TPDO{n}"

        def decode(msg: can.Message) -> bool:
            if not check_frame_length(msg, codec.size, self.bad, what):
                return False
            vals = codec.unpack(msg.data)
            if n == 1:
                sw, pos, tq = vals
                state = od.state_from_statusword(sw)
                if state is None or abs(tq) > 1.5 * d.scale.max_torque_permille:
                    self.bad.add("out_of_range", msg, f"{what}: statusword 0x{sw:04X}, "
                                                      f"torque {tq} per-mille")
                    return False
                d.statusword, d.state, d.position, d.torque = sw, state, pos, tq
            else:
                d.velocity, d.mode_display, d.error_code = vals
            d.t_tpdo[n] = msg.timestamp
            return False  # decoded here: canopen's PdoMap would only copy the bytes again
        return decode

    def _hb_callback(self, d: _Drive) -> Callable[[int, bytearray, float], None]:
        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            state = data[0] & 0x7F
            if state == 0 and d.started:
                self._fault(d, timestamp, "bootup", 0, 0, "unexpected boot-up: drive was reset, "
                                                          "start-up needed")
                d.started = False
            d.hb_t, d.hb_state = timestamp, state
            if d.hb_lost:
                d.hb_lost = False
        return on_heartbeat

    def _emcy_callback(self, d: _Drive) -> Callable[[EmcyError], None]:
        def on_emcy(e: EmcyError) -> None:
            if e.code & 0xFF00 == 0:  # error reset / no error
                if d.fault is not None and d.fault.kind == "emcy":
                    d.fault = None
                return
            self._fault(d, e.timestamp, "emcy", e.code, e.register, od.emcy_text(e.code))
        return on_emcy

    def _check_mode(self, d: _Drive, t: float) -> None:
        """0x6061 (TPDO2) must show the mode commanded while the drive is enabled: a drive that
        runs another mode than the one commanded is a fault (after MODE_CYCLES, a mode switch
        takes a few cycles on some drives)."""
        if d.state is not State402.OPERATION_ENABLED or d.mode_cmd is None or d.mode_display == d.mode_cmd:
            d.mode_mismatch = 0
            return
        d.mode_mismatch += 1
        if d.mode_mismatch == MODE_CYCLES and (d.fault is None or d.fault.kind != "mode"):
            self._fault(d, t, "mode", 0, 0, f"modes of operation display 0x6061 = {d.mode_display}, "
                                            f"commanded {int(d.mode_cmd)} for {MODE_CYCLES} cycles")

    def _fault(self, d: _Drive, t: float, kind: str, code: int, reg: int, text: str) -> None:
        f = DriveFault(t, d.joint, d.node_id, kind, code, reg, text)
        d.fault = f
        self.faults_new.append(f)
        self.fault_log.append(f)

    def poll(self, t: float) -> JointMeasurement:
        """Read the bus (lockstep) and return the latest measurement (standalone use)."""
        for msg in self.bus.receive():
            if not self.feed(msg):
                self.bad.add("unknown_id", msg)
        return self.update(t)

    def update(self, t: float) -> JointMeasurement:
        """Supervise heartbeats and return the latest joint sample with validity."""
        self._t = t
        pos = np.zeros(4)
        vel = np.zeros(4)
        tq = np.zeros(4)
        valid = np.zeros(4, dtype=bool)
        t_sample = -math.inf
        for d in self.drives:
            i = d.index
            if d.reset_watch is not None:
                self._watch_reset(d, t)
            if d.started and not d.hb_lost and t - d.hb_t > self.hb_consumer:
                d.hb_lost = True
                self._fault(d, t, "heartbeat", 0, 0, f"no heartbeat for {t - d.hb_t:.3f} s "
                                                     f"(limit {self.hb_consumer:.3f} s)")
            self._check_mode(d, t)
            if d.state is State402.FAULT and d.fault is None and d.reset_phase == 0:
                # FAULT seen on the statusword without its EMCY (lost, e.g. during bus-off)
                self._fault(d, t, "statusword", d.error_code, 0,
                            od.emcy_text(d.error_code) if d.error_code else "fault on statusword")
            pos[i] = d.scale.angle(d.position)
            vel[i] = d.scale.rate(d.velocity)
            tq[i] = d.scale.torque(d.torque)
            ts = min(d.t_tpdo.values())
            valid[i] = (d.started and not d.hb_lost and d.state is not None
                        and d.state not in (State402.FAULT, State402.FAULT_REACTION_ACTIVE)
                        and t - ts <= self.stale)
            if valid[i]:
                t_sample = max(t_sample, ts)
        if not np.isfinite(t_sample):
            t_sample = t
        if self.stopping in ("quick_stop", "disable"):
            self._shutdown_progress()
        return JointMeasurement(t=t_sample, position=pos, velocity=vel, torque=tq, valid=valid)

    @property
    def cob_ids(self) -> dict[int, str]:
        """Every COB-ID the drives and the master use on the bus, with what it is."""
        ids = {od.NMT_ID: "NMT", od.SYNC_ID: "SYNC",
               od.HEARTBEAT_BASE + od.MASTER_NODE_ID: "master heartbeat"}
        for d in self.drives:
            n = d.node_id
            for base, what in ((od.EMCY_BASE, "EMCY"), (od.SDO_TX_BASE, "SDO tx"),
                               (od.SDO_RX_BASE, "SDO rx"), (od.HEARTBEAT_BASE, "heartbeat")):
                ids[base + n] = f"{d.joint} {what}"
            for k in range(od.N_PDO):
                ids[od.TPDO_BASE[k] + n] = f"{d.joint} TPDO{k + 1}"
                ids[od.RPDO_BASE[k] + n] = f"{d.joint} RPDO{k + 1}"
        return ids

    def new_faults(self) -> list[DriveFault]:
        """Faults since the last call (for events); `health()` keeps the active ones."""
        out, self.faults_new = self.faults_new, []
        return out

    def health(self, t: float | None = None) -> DriveHealth:
        t = self._t if t is None else t
        return DriveHealth(
            states=[d.state.value if d.state is not None else "?" for d in self.drives],
            nmt=[canopen.nmt.NMT_STATES.get(d.hb_state, "?") if d.hb_state is not None else "?"
                 for d in self.drives],
            heartbeat_age=[t - d.hb_t for d in self.drives],
            heartbeat_lost=[d.hb_lost for d in self.drives],
            sample_age=[t - min(d.t_tpdo.values()) for d in self.drives],
            missed_tpdo=[d.missed for d in self.drives],
            active_faults=[d.fault for d in self.drives],
            fault_log=list(self.fault_log),
            syncs=self.syncs,
        )

    @property
    def enabled(self) -> np.ndarray:
        return np.array([d.state is State402.OPERATION_ENABLED for d in self.drives])


def _finite(x: float) -> float:
    return float(x) if math.isfinite(x) else 0.0
