"""CANopen CiA 402 master for the four joint drives, on top of `canopen`.

Start-up (`JointDrives.start`) uses SDO, in PRE-OPERATIONAL: device type
check, PDO mapping (`PDO_LAYOUT`), producer heartbeat 0x1017, consumer
heartbeat 0x1016 (the drive watches the master's heartbeat), communication
cycle 0x1006, interpolation period 0x60C2, max torque 0x6072, quick-stop
option 0x605A, mode 0x6060; then NMT start. Everything after that is the
cyclic path, which never blocks and never uses SDO or `BaseNode402`
(DESIGN §8): `command()` sends the RPDOs and the SYNC, `poll()`/`update()`
read the TPDOs, heartbeats and EMCYs that arrived. The enable sequence
(shutdown → switch on → enable operation), fault reset and quick stop are
driven by the controlword of the cyclic RPDO, watching the statusword of the
cyclic TPDO, so they progress one cycle at a time. A drive found in FAULT
before it was first enabled (a fault latched from the last run, a drive
powered up faulted) gets one fault reset as the first step of its enable
sequence (CiA 402 transition 15); a fault that comes back, or any fault once
the drive has been enabled, stays latched for the operator (`reset_fault`).
An operator's reset is bounded: the drive must leave FAULT within
`reset_timeout`, or the reset has failed (the cause is still there) and the
fault, with its EMCY, stays latched; either way a `ResetOutcome` says so.

Start-up SDO without threads (determinism, DESIGN §5): the SDO client of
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
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import canopen
import numpy as np
from canopen.emcy import EmcyError

from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.drivers import od
from testbed.drivers.bus import BadFrames, CanBus, check_frame_length
from testbed.drivers.od import Mode, State402
from testbed.messages import JointCommand, JointMeasurement, JointMode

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
QUICK_STOP_HOLD = 6  # 0x605A: decelerate, then stay in QUICK STOP ACTIVE holding position


class DriveStartError(RuntimeError):
    """Start-up failed; the message names the drive, the object and the reason."""


@dataclass(frozen=True)
class DriveFault:
    """A fault of one drive: an EMCY, a lost heartbeat, an unexpected boot-up."""

    t: float
    joint: str
    node_id: int
    kind: str  # "emcy", "statusword" (FAULT without its EMCY), "heartbeat", "bootup"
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
        self.joint, self.index, self.node_id = joint, index, d.node_id
        self.scale = od.DriveScaling.from_config(d)
        self.node = canopen.RemoteNode(d.node_id, od.drive_object_dictionary(d.node_id))
        network.add_node(self.node)
        dic = self.node.object_dictionary
        self.rpdo = {n: od.pdo_struct(dic, e) for n, e in PDO_LAYOUT["rpdo"].items()}
        self.tpdo = {n: od.pdo_struct(dic, e) for n, e in PDO_LAYOUT["tpdo"].items()}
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


class JointDrives:
    """The four CiA 402 joint drives: start-up, cyclic exchange, supervision.

    `bus` is a `CanBus`; `bad` the shared counter of rejected frames.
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
        self.hold = False  # quick stop in effect this cycle
        self._qs_latched = False  # quick_stop() holds until enable()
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

    # -- start-up (SDO allowed) ------------------------------------------------------
    def start(self, t: float, mode: Mode = Mode.CST, peer: Callable[[], None] | None = None,
              enable: bool = True) -> None:
        """Configure every drive over SDO, NMT-start it and request the enable sequence.

        Raises DriveStartError naming the drive and the step that failed.
        """
        self._t = t
        self.mode = Mode(mode)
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
            for d in self.drives:
                self._configure(d)
            self.network.nmt.send_command(0x01)  # NMT start all (broadcast)
        finally:
            self.network.after_send = None
            self.bus.set_direct_handler(None)
            for d in self.drives:
                d.node.sdo.__dict__.pop("RESPONSE_TIMEOUT", None)
        for d in self.drives:
            d.started = True
            d.was_enabled = d.startup_reset = False
            d.hb_t = t  # supervision grace: the first heartbeat is due within one period
            d.hb_lost = False
        self._next_master_hb = t
        self.want_enabled = enable

    def _configure(self, d: _Drive) -> None:
        node, dt = d.node, self.cfg.drive_timing
        step = "NMT pre-operational"
        try:
            node.nmt.send_command(0x80)
            step = "read device type 0x1000"
            dev = node.sdo[od.DEVICE_TYPE].raw
            if dev & 0xFFFF != 402:
                raise DriveStartError(f"drive {d.joint} (node {d.node_id}): device type 0x{dev:08X}"
                                      f" is not a CiA 402 drive")
            for kind, maps in (("tpdo", node.tpdo), ("rpdo", node.rpdo)):
                for n in range(1, od.N_PDO + 1):
                    step = f"map {kind.upper()}{n}"
                    m = maps[n]
                    m.clear()
                    entries = PDO_LAYOUT[kind].get(n, [])
                    for index, sub, bits in entries:
                        m.add_variable(index, sub, bits)
                    m.cob_id = (od.TPDO_BASE if kind == "tpdo" else od.RPDO_BASE)[n - 1] + d.node_id
                    m.trans_type = SYNC_TRANSMISSION
                    m.enabled = bool(entries)
                    m.save()
            writes = [
                (od.PRODUCER_HEARTBEAT, None, int(round(dt.heartbeat_period * 1000))),
                (od.CONSUMER_HEARTBEAT, 1,
                 (od.MASTER_NODE_ID << 16) | int(round(dt.heartbeat_consumer * 1000))),
                (od.COMM_CYCLE_PERIOD, None, int(round(self.cycle * 1e6))),
                (od.INTERPOLATION_PERIOD, 1, int(round(self.cycle * 1000))),
                (od.INTERPOLATION_PERIOD, 2, -3),
                (od.MAX_TORQUE, None, d.scale.max_torque_permille),
                (od.RATED_TORQUE, None, int(round(d.scale.rated_torque * 1000))),
                (od.QUICK_STOP_OPTION, None, QUICK_STOP_HOLD),
                (od.MODES_OF_OPERATION, None, int(self.mode)),
            ]
            for index, sub, value in writes:
                step = f"write 0x{index:04X}" + (f":{sub:02X}" if sub is not None else "")
                var = node.sdo[index] if sub is None else node.sdo[index][sub]
                var.raw = value
        except DriveStartError:
            raise
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError, can.CanError) as e:
            raise DriveStartError(f"drive {d.joint} (node {d.node_id}): {step}: {e}") from None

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
        send = self.network.send_message
        for d in self.drives:
            if not d.started:
                continue
            cw = self._controlword(d)
            enabled = d.state is State402.OPERATION_ENABLED and not self.hold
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
        if s is State402.FAULT and self.want_enabled and not d.was_enabled and not d.startup_reset \
                and d.reset_phase == 0 and d.fault is not None:
            # Faulted before its first enable: one reset (see the module docstring).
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
        return od.CW_ENABLE_OPERATION  # SWITCHED ON -> 4, OE stays, QSA -> 16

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
        lim = int(1.5 * d.scale.max_torque_permille)

        def decode(msg: can.Message) -> bool:
            if not check_frame_length(msg, codec.size, self.bad, what):
                return False
            vals = codec.unpack(msg.data)
            if n == 1:
                sw, pos, tq = vals
                state = od.state_from_statusword(sw)
                if state is None or abs(tq) > lim:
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
