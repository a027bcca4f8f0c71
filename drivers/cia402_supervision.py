"""Supervision of the drives: heartbeat consumer, EMCY, modes display, operator resets.

canopen records heartbeats but does not supervise them: `DriveSupervision.supervise`
declares a drive lost when no heartbeat came for `heartbeat_consumer` (default 0.25 s =
1.5 periods after the first missed one, i.e. within 2 heartbeat periods), and its joint
invalid. A boot-up heartbeat (NMT state 0) from a started drive is a fault (it was
reset: start-up needed). An EMCY latches its fault, its "error reset" (code 0x00xx)
clears it; a FAULT on the statusword without its EMCY (lost, e.g. during bus-off) is a
fault too; a drive whose 0x6061 is not the commanded mode for `MODE_CYCLES` enabled cycles
is one. An operator's reset is bounded: the drive must leave FAULT within `reset_timeout`,
or the fault, with its EMCY, stays latched; either way a `ResetOutcome` says so.
"""

from __future__ import annotations

from collections.abc import Callable

from canopen.emcy import EmcyError

from testbed.canproto import od
from testbed.canproto.od import State402
from testbed.drivers.cia402_drive import RemoteDrive
from testbed.drivers.cia402_records import DriveFault, ResetOutcome

MODE_CYCLES = 10  # enabled cycles with 0x6061 not the commanded mode before it is a fault
_FAULTED = (State402.FAULT, State402.FAULT_REACTION_ACTIVE)


class DriveSupervision:
    """Faults of the drives as they come, the log of them, and the operator's resets."""

    def __init__(self, heartbeat_consumer: float, reset_timeout: float):
        self.hb_consumer = heartbeat_consumer
        self.reset_timeout = reset_timeout  # s a drive has to leave FAULT after an operator's reset
        self.faults_new: list[DriveFault] = []
        self.fault_log: list[DriveFault] = []
        self.reset_outcomes: list[ResetOutcome] = []  # not yet taken (new_reset_outcomes)

    def fault(self, d: RemoteDrive, t: float, kind: str, code: int, reg: int, text: str) -> None:
        f = DriveFault(t, d.joint, d.node_id, kind, code, reg, text)
        d.fault = f
        self.faults_new.append(f)
        self.fault_log.append(f)

    def supervise(self, d: RemoteDrive, t: float) -> None:
        """This cycle's checks of one drive: its operator reset, heartbeat, mode, statusword."""
        if d.reset_watch is not None:
            self._watch_reset(d, t)
        if d.started and not d.hb_lost and t - d.hb_t > self.hb_consumer:
            d.hb_lost = True
            self.fault(d, t, "heartbeat", 0, 0, f"no heartbeat for {t - d.hb_t:.3f} s "
                                                f"(limit {self.hb_consumer:.3f} s)")
        self._check_mode(d, t)
        if d.state is State402.FAULT and d.fault is None and d.reset_phase == 0:
            # FAULT seen on the statusword without its EMCY (lost, e.g. during bus-off)
            self.fault(d, t, "statusword", d.error_code, 0,
                       od.emcy_text(d.error_code) if d.error_code else "fault on statusword")

    # -- frames (through canopen's network) ------------------------------------------------
    def heartbeat_callback(self, d: RemoteDrive) -> Callable[[int, bytearray, float], None]:
        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            state = data[0] & 0x7F
            if state == 0 and d.started:
                self.fault(d, timestamp, "bootup", 0, 0, "unexpected boot-up: drive was reset, "
                                                         "start-up needed")
                d.started = False
            d.hb_t, d.hb_state = timestamp, state
            if d.hb_lost:
                d.hb_lost = False
        return on_heartbeat

    def emcy_callback(self, d: RemoteDrive) -> Callable[[EmcyError], None]:
        def on_emcy(e: EmcyError) -> None:
            if e.code & 0xFF00 == 0:  # error reset / no error
                if d.fault is not None and d.fault.kind == "emcy":
                    d.fault = None
                return
            self.fault(d, e.timestamp, "emcy", e.code, e.register, od.emcy_text(e.code))
        return on_emcy

    def _check_mode(self, d: RemoteDrive, t: float) -> None:
        """0x6061 (TPDO2) must show the mode commanded while the drive is enabled: a drive that
        runs another mode than the one commanded is a fault (after MODE_CYCLES, a mode switch
        takes a few cycles on some drives)."""
        if d.state is not State402.OPERATION_ENABLED or d.mode_cmd is None or d.mode_display == d.mode_cmd:
            d.mode_mismatch = 0
            return
        d.mode_mismatch += 1
        if d.mode_mismatch == MODE_CYCLES and (d.fault is None or d.fault.kind != "mode"):
            self.fault(d, t, "mode", 0, 0, f"modes of operation display 0x6061 = {d.mode_display}, "
                                           f"commanded {int(d.mode_cmd)} for {MODE_CYCLES} cycles")

    # -- operator resets -----------------------------------------------------------------
    def watch_reset(self, d: RemoteDrive, t: float) -> None:
        """Start the bound on an operator's reset of `d` (its fault as it stands now)."""
        d.reset_watch = (t, d.fault)

    def _watch_reset(self, d: RemoteDrive, t: float) -> None:
        t0, fault = d.reset_watch
        if d.reset_phase == 0 and d.state not in (*_FAULTED, None):
            d.reset_watch = None
            self.reset_outcomes.append(ResetOutcome(t, d.joint, d.node_id, True, fault))
        elif t - t0 > self.reset_timeout:
            # The cause is still there: stop the edge, keep the fault (its EMCY if it came again).
            d.reset_watch = None
            d.reset_phase = 0
            if d.fault is None:
                d.fault = fault
            self.reset_outcomes.append(ResetOutcome(t, d.joint, d.node_id, False, d.fault))

    def new_reset_outcomes(self) -> list[ResetOutcome]:
        out, self.reset_outcomes = self.reset_outcomes, []
        return out

    def new_faults(self) -> list[DriveFault]:
        out, self.faults_new = self.faults_new, []
        return out
