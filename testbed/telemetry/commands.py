"""Operator commands (`cmd/start`, `cmd/abort`, `cmd/estop`, `cmd/target`, `cmd/fault_reset`): parsing,
validation and replies. Pure: no zenoh, no I/O, so the same rules apply to a query
from a dashboard, the `testbed ctl` client, a replay or a test.

Every request gets a `CommandReply` (accepted or refused, with its reason); malformed
input is a refusal, never an exception. The runtime supplies one handler per command
(`Command -> CommandReply`); `dispatch` validates first, so a handler only ever sees a
well-formed command. E-stop is accepted whatever its payload (docs/architecture.md §7: safety must
not depend on the operator typing valid JSON).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from testbed.config import JOINT_NAMES, TableConfig
from testbed.model import wrap

COMMANDS = ("start", "abort", "estop", "target", "fault_reset")
MAX_PAYLOAD = 4096  # bytes: a command is a few numbers, anything larger is not one
_REASON_MAX = 200  # characters kept of an operator's free-text reason


class CommandError(ValueError):
    """A request that cannot be a valid command; the message is the refusal reason."""


@dataclass(frozen=True)
class Command:
    """A validated operator command."""

    name: str  # one of COMMANDS
    target: tuple[float, float, float] | None = None  # (x, y, θ) table frame, for "target"
    note: str = ""  # operator's free-text reason (abort, estop), informational
    joint: str | None = None  # the drive of a "fault_reset" (None: every drive in fault)


@dataclass(frozen=True)
class CommandReply:
    command: str
    accepted: bool
    reason: str

    def payload(self, t: float) -> dict:
        """The `testbed.command_reply` payload (schema in testbed/data/schemas)."""
        return {"schema": "testbed.command_reply", "t": float(t), "command": self.command,
                "accepted": self.accepted, "reason": self.reason}


Handler = Callable[[Command], CommandReply]


def accept(command: str, reason: str = "accepted") -> CommandReply:
    return CommandReply(command, True, reason)


def refuse(command: str, reason: str) -> CommandReply:
    return CommandReply(command, False, reason)


def _decode(payload: bytes | str | None) -> object:
    """The request's JSON value; an empty payload is an empty object."""
    if payload is None:
        return {}
    if isinstance(payload, bytes | bytearray | memoryview):
        if len(payload) > MAX_PAYLOAD:
            raise CommandError(f"payload of {len(payload)} bytes is larger than {MAX_PAYLOAD}")
        try:
            payload = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as e:
            raise CommandError(f"payload is not UTF-8 text (byte {e.start})") from None
    if len(payload) > MAX_PAYLOAD:
        raise CommandError(f"payload of {len(payload)} characters is larger than {MAX_PAYLOAD}")
    if not payload.strip():
        return {}
    try:
        return json.loads(payload, parse_constant=_reject_constant)
    except CommandError:
        raise
    except (ValueError, RecursionError) as e:
        raise CommandError(f"payload is not JSON: {e}") from None


def _reject_constant(name: str) -> float:
    raise CommandError(f"payload contains {name}, which is not a number")


def _object(name: str, value: object, allowed: tuple[str, ...]) -> dict:
    if not isinstance(value, dict):
        raise CommandError(f"{name} expects a JSON object, got {type(value).__name__}")
    unknown = sorted(set(value) - set(allowed))
    if unknown:
        hint = ", ".join(allowed) if allowed else "none"
        raise CommandError(f"{name}: unexpected field(s) {', '.join(unknown)} (allowed: {hint})")
    return value


def _number(name: str, key: str, value: object) -> float:
    # bool is an int in Python but `true` is not a coordinate
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CommandError(f"{name}: {key} must be a number, got {json.dumps(value)[:40]}")
    x = float(value)
    if not math.isfinite(x):
        raise CommandError(f"{name}: {key} must be finite")
    return x


def _note(name: str, obj: dict) -> str:
    note = obj.get("reason", "")
    if not isinstance(note, str):
        raise CommandError(f"{name}: reason must be a string")
    return note[:_REASON_MAX]


def parse_target(payload: bytes | str | None, table: TableConfig) -> tuple[float, float, float]:
    """(x, y, θ) from `{"x": .., "y": .., "theta": ..}`: metres and radians, table frame.

    The point must lie on the table inside the keep-out margin; θ is wrapped to (-π, π].
    """
    obj = _object("target", _decode(payload), ("x", "y", "theta"))
    missing = [k for k in ("x", "y", "theta") if k not in obj]
    if missing:
        raise CommandError(f"target: missing field(s) {', '.join(missing)} (expects x, y in m, theta in rad)")
    x, y, theta = (_number("target", k, obj[k]) for k in ("x", "y", "theta"))
    hx = table.size[0] / 2 - table.keep_out
    hy = table.size[1] / 2 - table.keep_out
    if abs(x) > hx or abs(y) > hy:
        raise CommandError(
            f"target: ({x:.3f}, {y:.3f}) m is off the table's usable area "
            f"|x| <= {hx:.3f}, |y| <= {hy:.3f} m")
    return x, y, wrap(theta)


def parse_command(name: str, payload: bytes | str | None, table: TableConfig) -> Command:
    """A validated `Command`, or `CommandError` whose message says what is wrong."""
    if name not in COMMANDS:
        raise CommandError(f"unknown command {name!r} (known: {', '.join(COMMANDS)})")
    if name == "estop":
        # Accepted whatever the payload: only a well-formed reason is kept.
        try:
            value = _decode(payload)
            note = _note(name, value) if isinstance(value, dict) else ""
        except CommandError:
            note = ""
        return Command("estop", note=note)
    if name == "target":
        return Command("target", target=parse_target(payload, table))
    if name == "fault_reset":
        obj = _object(name, _decode(payload), ("reason", "joint"))
        joint = obj.get("joint")
        if joint is not None and joint not in JOINT_NAMES:
            raise CommandError(f"fault_reset: joint must be one of {', '.join(JOINT_NAMES)}, "
                               f"got {json.dumps(joint)[:40]}")
        return Command(name, note=_note(name, obj), joint=joint)
    obj = _object(name, _decode(payload), ("reason",))
    return Command(name, note=_note(name, obj))


def dispatch(name: str, payload: bytes | str | None, handlers: Mapping[str, Handler],
             table: TableConfig) -> CommandReply:
    """Validate a request and hand it to the runtime's handler; never raises.

    Refusals: malformed payload, unknown command, no handler, a handler that raises
    (its message is the reason) or returns something that is not a `CommandReply`.
    """
    try:
        cmd = parse_command(name, payload, table)
    except CommandError as e:
        return refuse(name, str(e))
    handler = handlers.get(name)
    if handler is None:
        return refuse(name, f"{name} is not available in this node")
    try:
        reply = handler(cmd)
    except Exception as e:  # a handler bug must become a refusal, not kill the query loop
        return refuse(name, f"{name} failed: {type(e).__name__}: {e}")
    if not isinstance(reply, CommandReply):
        return refuse(name, f"{name} handler returned {type(reply).__name__}, not a CommandReply")
    return reply
