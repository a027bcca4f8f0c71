"""Start-up over SDO, in PRE-OPERATIONAL: each drive's plan (`drive_setup`) checked, executed.

`SdoStartup.run` follows one plan per drive (`drive_setup.drive_plan`, printed by
`testbed drives configure --dry-run`):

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
4. NMT start (the enable sequence follows on the cyclic path).

Without threads (determinism): canopen's SDO client sends a request and then waits on its
response queue. In a lockstep simulation the mock answers only when stepped, so an
`sdo_session(peer)` takes the mock's frame-service function: after every frame the master
sends, the peer is called (the mock answers on its bus) and the master reads its bus
synchronously, so the response is already queued when the client waits for it. On
hardware (`peer=None`, notifier mode) the notifier thread hands frames straight to
canopen; the cyclic path then reads the notifier's buffer.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

import can
import canopen

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.canproto.units import DriveScaling, joint_rated_torque
from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.drivers import drive_setup as setup
from testbed.drivers.bus import CanBus
from testbed.drivers.cia402_drive import PumpedNetwork, RemoteDrive, provisional_scaling
from testbed.drivers.cia402_pdo import MasterHeartbeat
from testbed.drivers.cia402_records import DriveStartError, StartupReads
from testbed.drivers.drive_setup import DrivePlan, SdoStep

RATED_TORQUE_TOLERANCE = 0.01  # relative: 0x6076 has 1 mN m steps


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


class _StepContext:
    """Turns an SDO or bus failure into a DriveStartError naming the drive and the step."""

    def __init__(self, d: RemoteDrive, what: str):
        self.d, self.what = d, what

    def __enter__(self) -> _StepContext:
        return self

    def __exit__(self, kind, exc, tb) -> bool:
        if kind is not None and issubclass(kind, (canopen.SdoCommunicationError, canopen.SdoAbortedError,
                                                  can.CanError)):
            raise DriveStartError(f"drive {self.d.joint} (node {self.d.node_id}): {self.what}: {exc}") from None
        return False


class SdoStartup:
    """SDO sessions, reads and writes, and the start-up sequence (module docstring)."""

    def __init__(self, cfg: TestbedConfig, bus: CanBus, network: PumpedNetwork, drives: Sequence[RemoteDrive],
                 heartbeat: MasterHeartbeat, feed: Callable[[can.Message], bool],
                 routes: dict[int, Callable[[can.Message], bool]],
                 sdo_route: Callable[[str], Callable[[can.Message], bool]]):
        self.cfg, self.bus, self.network, self.drives = cfg, bus, network, drives
        self.heartbeat, self.feed, self.routes, self.sdo_route = heartbeat, feed, routes, sdo_route

    @contextmanager
    def session(self, peer: Callable[[], None] | None = None) -> Iterator[None]:
        """SDO traffic outside the cyclic path: in lockstep `peer` answers after every frame
        sent (module docstring); on a notifier bus the notifier hands frames over."""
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
        """An SDO client for any node id, configured or not (inside a `session`): the
        configured drive's own, else a temporary node with an empty dictionary."""
        known = next((d for d in self.drives if d.node_id == node_id), None)
        if known is not None:
            yield known.node.sdo
            return
        node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())
        self.network.add_node(node)
        cob = od.SDO_TX_BASE + node_id
        self.routes[cob] = self.sdo_route(f"node {node_id} SDO")
        if self.network.after_send is not None:
            node.sdo.RESPONSE_TIMEOUT = 0.0
        try:
            yield node.sdo
        finally:
            del self.routes[cob]
            del self.network[node_id]

    def read(self, d: RemoteDrive, index: int, sub: int = 0) -> int | float | str | bytes:
        """One SDO upload, decoded with the drive's dictionary (raw bytes for unknown objects)."""
        data = d.node.sdo.upload(index, sub)
        var = setup.find_variable(d.dic, index, sub)
        return var.decode_raw(data) if var is not None else bytes(data)

    def write(self, d: RemoteDrive, index: int, sub: int, value: int) -> None:
        var = setup.find_variable(d.dic, index, sub)
        if var is None:
            raise ValueError(f"drive {d.joint} (node {d.node_id}): 0x{index:04X}:{sub:02X} is not in "
                             f"{d.source}")
        d.node.sdo.download(index, sub, var.encode_raw(value))

    def plans(self, mode: Mode, homing_offsets: dict[str, float] | None = None,
              ) -> list[tuple[DrivePlan, list[str]]]:
        """Every drive's start-up plan (with its rated torque as known now) and its problems."""
        out = []
        for d in self.drives:
            plan = setup.drive_plan(self.cfg, d.cfg, d.source, d.scale, mode=mode,
                                    homing_offset=(homing_offsets or {}).get(d.joint))
            out.append((plan, setup.plan_problems(plan, d.dic)))
        return out

    def run(self, mode: Mode, peer: Callable[[], None] | None, *, reset_faults: bool, require_homed: bool,
            homing_offsets: dict[str, float] | None) -> None:
        """Steps 1-4 of the module docstring; raises DriveStartError naming the drive and step."""
        problems = [p for _, ps in self.plans(mode, homing_offsets) for p in ps]
        if problems:
            raise DriveStartError("; ".join(problems))
        with self.session(peer):
            for d in self.drives:
                self._take_reads(d, self._read_drive(d, mode, reset_faults))
            checked = self.plans(mode, homing_offsets)  # with each drive's own 0x6076 now
            problems = [p for _, ps in checked for p in ps]
            if problems:
                raise DriveStartError("; ".join(problems))
            for d, (plan, _) in zip(self.drives, checked, strict=True):
                self._configure(d, plan)
            unhomed = [d for d in self.drives if d.homed is False]
            if unhomed and require_homed:
                raise DriveStartError("; ".join(
                    f"drive {d.joint} (node {d.node_id}): not homed (incremental encoder, homing mode "
                    f"{d.cfg.homing.mode}): run `testbed home {d.joint}`" for d in unhomed))
            self.network.nmt.send_command(0x01)  # NMT start all (broadcast)

    def _step(self, d: RemoteDrive, what: str) -> _StepContext:
        """A context naming the drive and the step in any SDO failure; on a bus where time passes
        (hardware) the master's heartbeat goes on meanwhile, so that drives still watching it
        from an earlier start-up (0x1016) do not see the master lost during a long one."""
        if self.bus.threaded:
            self.heartbeat.send_if_due(self.bus.clock())
        return _StepContext(d, what)

    def _read_drive(self, d: RemoteDrive, mode: Mode, reset_faults: bool) -> StartupReads:
        with self._step(d, "NMT pre-operational"):
            d.node.nmt.send_command(0x80)
        with self._step(d, "read device type 0x1000"):
            dev = int(self.read(d, od.DEVICE_TYPE))
        if dev & 0xFFFF != 402:
            raise DriveStartError(f"drive {d.joint} (node {d.node_id}): device type 0x{dev:08X}"
                                  f" is not a CiA 402 drive")
        modes = None
        if od.SUPPORTED_MODES in d.dic:
            with self._step(d, "read supported drive modes 0x6502"):
                modes = int(self.read(d, od.SUPPORTED_MODES))
            if not modes & od.mode_bit(mode):
                raise DriveStartError(f"drive {d.joint} (node {d.node_id}): 0x6502 supported drive modes "
                                      f"0x{modes:08X} lacks mode {int(mode)} ({mode.name})")
        with self._step(d, "read statusword 0x6041"):
            sw = int(self.read(d, od.STATUSWORD))
        code = 0
        if od.state_from_statusword(sw) in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
            with self._step(d, "read error code 0x603F"):
                code = int(self.read(d, od.ERROR_CODE)) if od.ERROR_CODE in d.dic else 0
            d.startup_fault = f"0x{code:04X} {od.emcy_text(code)}"
            if not reset_faults:
                raise DriveStartError(f"drive {d.joint} (node {d.node_id}): in FAULT at start-up: error "
                                      f"{d.startup_fault} (0x603F); reset it with --reset-faults or "
                                      f"`testbed drives fault-reset`")
        rated = None
        if od.RATED_TORQUE in d.dic:
            with self._step(d, "read motor rated torque 0x6076"):
                rated = int(self.read(d, od.RATED_TORQUE))
        if d.cfg.homing.mode == "absolute":
            with self._step(d, "read position actual 0x6064"):
                counts = int(self.read(d, od.POSITION_ACTUAL))
            self._check_window(d, counts)
        return StartupReads(dev, modes, sw, code, rated)

    def _check_window(self, d: RemoteDrive, counts: int) -> None:
        """An absolute encoder must report an angle inside its window (homing.window, default the
        drive's position limits): outside it, the zero or the sign is wrong, or the encoder."""
        lo, hi = setup.homing_window(self.cfg, d.cfg)
        q = d.scale.angle(counts)
        if not lo <= q <= hi:
            raise DriveStartError(
                f"drive {d.joint} (node {d.node_id}): absolute encoder reads {math.degrees(q):.1f}° (0x6064 = "
                f"{counts}), outside its window [{math.degrees(lo):.1f}°, {math.degrees(hi):.1f}°]: check "
                f"position_offset, polarity and the encoder")

    def _take_reads(self, d: RemoteDrive, r: StartupReads) -> None:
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

    def _configure(self, d: RemoteDrive, plan: DrivePlan) -> None:
        d.plan = plan
        d.homed = None
        for step in plan.steps:
            self._execute(d, step)

    def _execute(self, d: RemoteDrive, step: SdoStep) -> None:
        name = setup.find_variable(d.dic, step.index, step.sub)
        what = f"{step.kind} {step.where}" + (f" {name.name}" if name is not None else "")
        with self._step(d, what):
            if step.kind == setup.WRITE:
                self.write(d, step.index, step.sub, step.value)
                return
            if step.kind == setup.RATIO:
                a, b = int(self.read(d, step.index, 1)), int(self.read(d, step.index, 2))
                if a != b:
                    raise DriveStartError(f"drive {d.joint} (node {d.node_id}): {what} is {a}:{b}, expected "
                                          f"1:1 ({step.source}): set it in the vendor's tool")
                return
            got = int(self.read(d, step.index, step.sub))
        if step.kind == setup.HOMED:
            d.homed = bool(got & od.SW_HOMING_ATTAINED) and not got & od.SW_HOMING_ERROR
        elif got != step.value:
            if step.source.startswith("read back ("):
                why = f"{step.source[len('read back ('):-1]} wrote {step.value}: the drive did not keep it"
            else:
                why = f"expected {step.value} (0x{step.value:X}) for {step.source}"
            raise DriveStartError(f"drive {d.joint} (node {d.node_id}): {what} reads {got} (0x{got:X}), {why}")
