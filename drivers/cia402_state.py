"""The CiA 402 state machine as the master drives it: one controlword per drive per cycle.

`DriveStateMachine` holds what the master wants of the drives (enabled, holding, reset,
homing, shut down) and turns it, with each drive's statusword state, into the controlword
of its cyclic RPDO (CiA 402-2 fig. 8, the transition numbers in the comments): the enable
sequence (shutdown → switch on → enable operation), quick stop, the fault reset
(0x0000, then the 0x0080 rising edge: transition 15), homing (mode 6, controlword bit 4,
statusword bits 12/13) and the orderly shutdown (quick stop, disable voltage), one step
per cycle, a drive that does not follow named after `SHUTDOWN_CYCLES`.

With `reset_faults`, a drive found in FAULT at start-up gets one fault reset as the first
step of its enable sequence; a fault that comes back, or any fault once the drive has been
enabled, stays latched for the operator.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.drivers.cia402_drive import RemoteDrive
from testbed.drivers.cia402_records import DriveFault

SHUTDOWN_CYCLES = 25  # per shutdown step, at most (0.1 s at 250 Hz): a drive that does not follow is named
_STOPPED = (State402.SWITCH_ON_DISABLED, State402.FAULT, State402.NOT_READY, None)
_NOT_OPERATIONAL = (State402.NOT_READY, State402.FAULT_REACTION_ACTIVE, State402.FAULT)
_FAULTED = (State402.FAULT, State402.FAULT_REACTION_ACTIVE)

#: records a fault of a drive: (drive, t, kind, code, register, text)
FaultSink = Callable[[RemoteDrive, float, str, int, int, str], None]


class DriveStateMachine:
    """The master's side of every drive's CiA 402 state machine (module docstring)."""

    def __init__(self, drives: Sequence[RemoteDrive], on_fault: FaultSink):
        self.drives = drives
        self.on_fault = on_fault
        self.want_enabled = False
        self.reset_faults = False
        self.hold = False  # quick stop in effect this cycle
        self.qs_latched = False  # quick_stop() holds until enable()
        self.stopping: str | None = None  # orderly shutdown: "quick_stop", "disable", "done"
        self.stop_cycles = 0
        self.shutdown_log: list[str] = []  # what the shutdown did, per step (and who did not follow)
        self.startup_resets: list[DriveFault] = []  # the faults start-up reset (also in the fault log)

    # -- what the master wants -----------------------------------------------------------
    def enable(self) -> None:
        self.want_enabled = True
        self.qs_latched = False

    def fault_reset(self, joint: str | None = None) -> None:
        """Reset the fault of one drive (or all): 0x0000 then the 0x0080 rising edge."""
        for d in self.drives:
            if joint is None or d.joint == joint:
                d.reset_phase = 1
                d.fault = None

    def begin_cycle(self, holding: bool) -> None:
        """This cycle's hold: commanded (HOLD), latched by quick_stop(), or the shutdown's."""
        self.hold = self.qs_latched or holding or self.stopping in ("quick_stop", "disable")

    # -- the controlword -----------------------------------------------------------------
    def controlword(self, d: RemoteDrive, t: float) -> int:
        s = d.state
        d.was_enabled |= s is State402.OPERATION_ENABLED
        if self.stopping == "quick_stop":
            return od.CW_DISABLE_VOLTAGE if s in _FAULTED else od.CW_QUICK_STOP
        if self.stopping in ("disable", "done"):
            return od.CW_DISABLE_VOLTAGE
        if s is State402.FAULT and self.want_enabled and self.reset_faults and not d.was_enabled \
                and not d.startup_reset and d.reset_phase == 0 and d.fault is not None:
            # Faulted before its first enable, and asked to: one reset (module docstring).
            d.startup_reset = True
            self.startup_resets.append(d.fault)
            self.fault_reset(d.joint)
        if d.reset_phase == 1:
            d.reset_phase = 2
            return od.CW_DISABLE_VOLTAGE
        if d.reset_phase == 2:
            if s is State402.FAULT:
                return od.CW_FAULT_RESET  # the rising edge: transition 15
            d.reset_phase = 0
        if s is None or s in _NOT_OPERATIONAL:
            return od.CW_DISABLE_VOLTAGE
        if not self.want_enabled:
            return od.CW_SHUTDOWN if s is not State402.SWITCH_ON_DISABLED else od.CW_DISABLE_VOLTAGE
        if self.hold and s in (State402.OPERATION_ENABLED, State402.QUICK_STOP_ACTIVE):
            return od.CW_QUICK_STOP  # transition 11
        if s is State402.SWITCH_ON_DISABLED:
            return od.CW_SHUTDOWN  # transition 2
        if s is State402.READY_TO_SWITCH_ON:
            return od.CW_SWITCH_ON  # transition 3
        if d.homing and s is State402.OPERATION_ENABLED:
            return self._homing_controlword(d, t)
        return od.CW_ENABLE_OPERATION  # SWITCHED ON -> 4, OE stays, QSA -> 16

    def _homing_controlword(self, d: RemoteDrive, t: float) -> int:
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
            self.on_fault(d, t, "homing", 0, 0, f"homing error (method {d.cfg.homing.method}, "
                                                f"statusword 0x{sw:04X})")
            return od.CW_ENABLE_OPERATION
        if sw & od.SW_HOMING_ATTAINED and sw & od.SW_TARGET_REACHED:
            d.homing, d.homed = 0, True
            return od.CW_ENABLE_OPERATION
        return od.CW_ENABLE_OPERATION | od.CW_HOMING_START

    # -- orderly shutdown ------------------------------------------------------------------
    def begin_shutdown(self) -> None:
        if any(d.started for d in self.drives):
            self.stopping = "quick_stop"
            self.stop_cycles = 0
            self.shutdown_log = []

    @property
    def shutdown_pending(self) -> bool:
        return self.stopping in ("quick_stop", "disable")

    def shutdown_progress(self) -> None:
        """After each cycle's statuswords: the next shutdown step when every drive followed
        (or, naming the ones that did not, after SHUTDOWN_CYCLES)."""
        self.stop_cycles += 1
        live = [d for d in self.drives if d.started and not d.hb_lost]
        if self.stopping == "quick_stop":
            done = [d for d in live if d.state in (State402.QUICK_STOP_ACTIVE, *_STOPPED)]
            nxt = "disable"
        else:
            done = [d for d in live if d.state in _STOPPED]
            nxt = "done"
        if len(done) < len(live) and self.stop_cycles < SHUTDOWN_CYCLES:
            return
        late = [f"{d.joint} ({d.state.value if d.state else '?'})" for d in live if d not in done]
        self.shutdown_log.append(f"{self.stopping}: {len(done)} of {len(live)} drives followed"
                                 + (f"; not: {', '.join(late)}" if late else ""))
        self.stopping, self.stop_cycles = nxt, 0
        if nxt == "done":
            self.want_enabled = False
