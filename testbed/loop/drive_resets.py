"""The operator's drive fault reset (cmd/fault_reset, CiA 402 transition 15) while a run
holds: judged when asked, started at the next tick, each drive's outcome an event."""

from __future__ import annotations

from testbed.loop.interfaces import LoopIO
from testbed.loop.requests import HOLDING, Reply, RuntimeState
from testbed.messages import Event


class DriveResets:
    """Fault resets of one run's drives; `rearm_wanted` once a reset cleared while waiting."""

    def __init__(self, io: LoopIO):
        self.io = io
        self.requested: str | None = None  # a joint, "" for every drive; taken at the next tick
        self._pending: set[str] = set()
        self.rearm_wanted = False  # a drive fault was reset while waiting: re-arm once clear

    def judge(self, state: RuntimeState, braking: bool, joint: str | None) -> Reply:
        """Whether a reset of `joint` (None: every drive in fault) can start now, and why."""
        if state not in HOLDING:
            return Reply(False, f"a fault reset only while the run holds (runtime is {state.value})")
        if braking:
            return Reply(False, "the base is still braking")
        if not self.io.has_drives:
            return Reply(False, "no drives on this run's io")
        faults = self.io.safety_inputs(self.io.now()).drive_faults
        targets = [j for j in faults if joint is None or j == joint]
        if not targets:
            return Reply(False, f"no drive fault latched{'' if joint is None else f' on {joint}'}")
        return Reply(True, "resetting " + "; ".join(faults[j] for j in targets))

    def step(self, t: float, state: RuntimeState, events: list[Event]) -> None:
        """Start a requested reset; report each drive's outcome as an event."""
        if self.requested is not None:
            self._pending |= set(self.io.reset_fault(t, self.requested or None))
            self.requested = None
        if not self._pending:
            return
        for o in self.io.new_reset_outcomes():
            self._pending.discard(o.joint)
            drive = f"{o.joint} (node {o.node_id})"
            emcy = None if o.fault is None else f"0x{o.fault.code:04X}: {o.fault.text}"
            if o.cleared:
                events.append(Event(t, "drive", "fault_reset", {"drive": drive, "cleared": emcy}))
                self.rearm_wanted = state is RuntimeState.WAITING
            else:
                events.append(Event(t, "drive", "fault_reset_failed", {
                    "drive": drive, "emcy": emcy, "fault": None if o.fault is None else str(o.fault)}))


__all__ = ["DriveResets"]
