"""What the CiA 402 master reports: its start-up error, drive faults, reset outcomes, health."""

from __future__ import annotations

from dataclasses import dataclass, field

from testbed.canproto.od import State402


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


@dataclass(frozen=True)
class StartupReads:
    """What start-up read from one drive before writing anything."""

    device_type: int
    supported_modes: int | None
    statusword: int
    error_code: int
    motor_rated_torque: int | None  # 0x6076, mN m at the motor
