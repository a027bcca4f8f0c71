"""CANopen CiA 402 master for the four joint drives, on top of `canopen`.

`JointDrives` is the one object the rest of the testbed uses; it puts together the
master's services, one module each, as canopen cuts its own by protocol service:

- `cia402_sdo`: start-up over SDO in PRE-OPERATIONAL (each drive's plan from
  `drive_setup` checked against its dictionary, then executed and read back), the SDO
  sessions of the bring-up tools and of the shutdown;
- `cia402_state`: the CiA 402 state machine as the master drives it (the enable sequence,
  quick stop, fault reset, homing, the orderly shutdown), one controlword per cycle;
- `cia402_pdo`: the cyclic path, which never blocks and never uses SDO or `BaseNode402`:
  RPDOs and SYNC out, TPDOs decoded into the joint sample, the master's heartbeat;
- `cia402_supervision`: heartbeat consumer, EMCY, modes display, the operator's resets;
- `cia402_drive` (the master's view of one drive) and `cia402_records` (what it reports).

Per cycle: `command()` sends the RPDOs and the SYNC, `poll()`/`update()` read the TPDOs,
heartbeats and EMCYs that arrived and supervise. The orderly shutdown is `begin_shutdown()`
(quick stop, then disable voltage, carried out by `command()`) and `finish_shutdown()` (NMT
pre-operational, the drives' heartbeat consumer off over SDO).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import can
import canopen
import numpy as np

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.drivers.bus import BadFrames, CanBus, check_frame_length
from testbed.drivers.cia402_drive import PumpedNetwork, RemoteDrive
from testbed.drivers.cia402_pdo import MasterHeartbeat, PdoExchange, tpdo_decoder
from testbed.drivers.cia402_records import DriveFault, DriveHealth, DriveStartError, ResetOutcome
from testbed.drivers.cia402_sdo import SdoStartup, dry_run_plans
from testbed.drivers.cia402_state import DriveStateMachine
from testbed.drivers.cia402_supervision import DriveSupervision
from testbed.drivers.drive_setup import PDO_LAYOUT, SYNC_TRANSMISSION, DrivePlan
from testbed.messages import JointCommand, JointMeasurement

__all__ = ["PDO_LAYOUT", "SYNC_TRANSMISSION", "DriveFault", "DriveHealth", "DriveStartError",
           "JointDrives", "ResetOutcome", "dry_run_plans"]


class JointDrives:
    """The four CiA 402 joint drives: start-up, cyclic exchange, supervision, shutdown.

    `bus` is a `CanBus`; `bad` the shared counter of rejected frames. Raises
    `od.DictionaryError` (a ValueError) when a drive's device description cannot be used.
    """

    def __init__(self, cfg: TestbedConfig, bus: CanBus, bad: BadFrames | None = None,
                 reset_timeout: float = 0.1):
        self.cfg = cfg
        self.bus = bus
        self.bad = bad if bad is not None else BadFrames()
        self.network = PumpedNetwork(bus)
        self.drives = [RemoteDrive(j, i, cfg, self.network) for i, j in enumerate(JOINT_NAMES)]
        self.cycle = 1.0 / cfg.rates.joint_loop
        self.supervision = DriveSupervision(cfg.drive_timing.heartbeat_consumer, reset_timeout)
        self.state = DriveStateMachine(self.drives, self.supervision.fault)
        self.heartbeat = MasterHeartbeat(self.network, cfg.drive_timing.heartbeat_period)
        self.pdo = PdoExchange(self.drives, self.network, self.state, self.heartbeat,
                               cfg.safety.stale_joints_cycles * self.cycle)
        self._t = 0.0
        self._routes: dict[int, Callable[[can.Message], bool]] = {}
        self.sdo = SdoStartup(cfg, bus, self.network, self.drives, self.heartbeat, self.feed, self._routes,
                              lambda what: self._len_route(8, what))
        for d in self.drives:
            for n, cob in d.tpdo_id.items():
                self._routes[cob] = tpdo_decoder(d, n, self.bad)
            self._routes[od.HEARTBEAT_BASE + d.node_id] = self._len_route(1, f"{d.joint} heartbeat")
            self._routes[od.EMCY_BASE + d.node_id] = self._len_route(8, f"{d.joint} EMCY")
            self._routes[od.SDO_TX_BASE + d.node_id] = self._len_route(8, f"{d.joint} SDO")
            self.network.subscribe(od.HEARTBEAT_BASE + d.node_id, self.supervision.heartbeat_callback(d))
            d.node.emcy.add_callback(self.supervision.emcy_callback(d))

    # -- SDO (start-up, bring-up tools, shutdown) ------------------------------------------
    def sdo_session(self, peer: Callable[[], None] | None = None):
        """SDO traffic outside the cyclic path (`SdoStartup.session`)."""
        return self.sdo.session(peer)

    @contextmanager
    def probe(self, node_id: int) -> Iterator[canopen.sdo.SdoClient]:
        """An SDO client for any node id, configured or not (inside an `sdo_session`)."""
        with self.sdo.probe(node_id) as client:
            yield client

    def sdo_read(self, d: RemoteDrive, index: int, sub: int = 0) -> int | float | str | bytes:
        return self.sdo.read(d, index, sub)

    def sdo_write(self, d: RemoteDrive, index: int, sub: int, value: int) -> None:
        self.sdo.write(d, index, sub, value)

    def drive(self, joint: str | int) -> RemoteDrive:
        if isinstance(joint, int):
            return self.drives[joint]
        for d in self.drives:
            if d.joint == joint:
                return d
        raise KeyError(f"no drive {joint!r}; the joints are {', '.join(JOINT_NAMES)}")

    def plans(self, mode: Mode = Mode.CST, homing_offsets: dict[str, float] | None = None,
              ) -> list[tuple[DrivePlan, list[str]]]:
        """Every drive's start-up plan (with its rated torque as known now) and its problems."""
        return self.sdo.plans(mode, homing_offsets)

    def start(self, t: float, mode: Mode = Mode.CST, peer: Callable[[], None] | None = None,
              enable: bool = True, *, reset_faults: bool = False, require_homed: bool = True,
              homing_offsets: dict[str, float] | None = None) -> None:
        """Configure every drive over SDO, NMT-start it and request the enable sequence.

        `reset_faults`: a drive found in FAULT is reset once (else start-up stops, naming
        it); `require_homed`: an unhomed incremental axis stops start-up (`testbed home`
        starts without). Raises DriveStartError naming the drive and the step that failed.
        """
        self._t = t
        self.pdo.mode = Mode(mode)
        self.state.reset_faults = reset_faults
        self.state.stopping = None
        self.sdo.run(self.pdo.mode, peer, reset_faults=reset_faults, require_homed=require_homed,
                     homing_offsets=homing_offsets)
        for d in self.drives:
            d.started = True
            d.was_enabled = d.startup_reset = False
            d.hb_t = t  # supervision grace: the first heartbeat is due within one period
            d.hb_lost = False
            d.homing = 0
        self.heartbeat.next_due = t
        self.state.want_enabled = enable

    # -- commands (cyclic path, non-blocking) ----------------------------------------------
    def enable(self) -> None:
        """Request the enable sequence (and release a latched quick stop)."""
        self.state.enable()

    def disable(self) -> None:
        self.state.want_enabled = False

    def quick_stop(self) -> None:
        """Every drive to QUICK STOP ACTIVE (holds position, 0x605A = 6) until `enable()`."""
        self.state.qs_latched = True

    def fault_reset(self, joint: str | None = None) -> None:
        """Reset the fault of one drive (or all): 0x0000 then the 0x0080 rising edge."""
        self.state.fault_reset(joint)

    def reset_fault(self, t: float, joint: str | None = None) -> tuple[str, ...]:
        """The operator's fault reset (CiA 402 transition 15) of `joint`, or of every drive in
        FAULT or with a latched fault; returns the joints being reset. Each ends in a
        `ResetOutcome` within `reset_timeout` (see `new_reset_outcomes`): a drive still in
        FAULT then keeps its fault latched, never a silent retry."""
        out = []
        for d in self.drives:
            if (joint is None or d.joint == joint) and (d.fault is not None or d.state is State402.FAULT):
                self.supervision.watch_reset(d, t)
                self.state.fault_reset(d.joint)
                out.append(d.joint)
        return tuple(out)

    def new_reset_outcomes(self) -> list[ResetOutcome]:
        return self.supervision.new_reset_outcomes()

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

    def command(self, cmd: JointCommand) -> None:
        """Send the RPDOs for `cmd`, then the SYNC that applies them (at time `cmd.t`)."""
        self._t = cmd.t
        self.pdo.command(cmd)

    # -- orderly shutdown -------------------------------------------------------------------
    def begin_shutdown(self) -> None:
        """Quick stop every drive, then disable voltage (`command()` carries it out, one step
        per cycle); `shutdown_pending` is False when the drives are down."""
        self.state.begin_shutdown()

    @property
    def shutdown_pending(self) -> bool:
        return self.state.shutdown_pending

    def finish_shutdown(self, peer: Callable[[], None] | None = None) -> None:
        """NMT pre-operational to every drive (PDOs stop), then each drive's heartbeat consumer
        off (0x1016:01 = 0 over SDO), so that the master going silent leaves no fault behind.
        A drive that does not answer is noted in `shutdown_log`, never raised."""
        st = self.state
        if st.stopping is None:
            return
        self.network.nmt.send_command(0x80)  # enter pre-operational, broadcast
        st.shutdown_log.append("NMT pre-operational")
        try:
            with self.sdo_session(peer):
                for d in self.drives:
                    if not d.started:
                        continue
                    try:
                        self.sdo_write(d, od.CONSUMER_HEARTBEAT, 1, 0)
                    except (canopen.SdoCommunicationError, canopen.SdoAbortedError, can.CanError,
                            ValueError) as e:
                        st.shutdown_log.append(f"{d.joint}: consumer heartbeat off: {e}")
        except ValueError as e:  # no peer on a lockstep bus
            st.shutdown_log.append(f"consumer heartbeat off: {e}")
        for d in self.drives:
            d.started = False
        st.want_enabled = False
        st.stopping = "done"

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

    def poll(self, t: float) -> JointMeasurement:
        """Read the bus (lockstep) and return the latest measurement (standalone use)."""
        for msg in self.bus.receive():
            if not self.feed(msg):
                self.bad.add("unknown_id", msg)
        return self.update(t)

    def update(self, t: float) -> JointMeasurement:
        """Supervise heartbeats and return the latest joint sample with validity."""
        self._t = t
        for d in self.drives:
            self.supervision.supervise(d, t)
        m = self.pdo.sample(t)
        if self.state.shutdown_pending:
            self.state.shutdown_progress()
        return m

    # -- status ---------------------------------------------------------------------------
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
        return self.supervision.new_faults()

    def health(self, t: float | None = None) -> DriveHealth:
        t = self._t if t is None else t
        return DriveHealth(
            states=[d.state.value if d.state is not None else "?" for d in self.drives],
            nmt=[canopen.nmt.NMT_STATES.get(d.hb_state, "?") if d.hb_state is not None else "?"
                 for d in self.drives],
            heartbeat_age=[t - d.hb_t for d in self.drives],
            heartbeat_lost=[d.hb_lost for d in self.drives],
            sample_age=[t - d.t_sample for d in self.drives],
            missed_tpdo=[d.missed for d in self.drives],
            active_faults=[d.fault for d in self.drives],
            fault_log=list(self.supervision.fault_log),
            syncs=self.pdo.syncs,
        )

    @property
    def enabled(self) -> np.ndarray:
        return np.array([d.state is State402.OPERATION_ENABLED for d in self.drives])

    @property
    def last_sync_t(self) -> float | None:
        """When the last SYNC went out (None: none yet)."""
        return self.pdo.sync_t

    # what the bring-up tools and the tests read of the services
    mode = property(lambda self: self.pdo.mode)
    syncs = property(lambda self: self.pdo.syncs)
    startup_resets = property(lambda self: self.state.startup_resets)
    shutdown_log = property(lambda self: self.state.shutdown_log)
    fault_log = property(lambda self: self.supervision.fault_log)
    reset_timeout = property(lambda self: self.supervision.reset_timeout)
