"""The other end of a node's telemetry: operator commands and queries (`testbed ctl`, the
dashboard), and a subscription drained by a loop (`Inbox`: e.g. remote vision's results)."""

from __future__ import annotations

import json
from collections.abc import Mapping

import zenoh

from testbed.json_payload import encode
from testbed.telemetry.commands import CommandReply
from testbed.telemetry.keys import key
from testbed.telemetry.payloads import record_from_payload


class Inbox:
    """A subscription whose samples wait in a bounded ring inside zenoh (oldest dropped,
    zenoh never blocked, no Python callback) until the loop drains them: e.g. the
    runtime taking `vision/observations` from a vision node on another machine.
    """

    def __init__(self, session: zenoh.Session, robot: str, rel: str, capacity: int = 64):
        self._sub = session.declare_subscriber(key(robot, rel), zenoh.handlers.RingChannel(capacity))
        self.malformed = 0

    def drain(self, max_items: int = 1000) -> list:
        """Records received since the last call (decoded; malformed samples counted, skipped)."""
        out = []
        while len(out) < max_items:
            sample = self._sub.try_recv()
            if sample is None:
                break
            try:
                out.append(record_from_payload(json.loads(sample.payload.to_bytes())))
            except (ValueError, KeyError, TypeError, IndexError):
                self.malformed += 1
        return out

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass


def send_command(session: zenoh.Session, robot: str, command: str, payload: Mapping | None = None,
                 timeout: float = 2.0) -> CommandReply:
    """Query cmd/<command> and return the node's reply; no reply (nobody serving, or
    not allowed by the ACL) is a refusal saying so.
    """
    body = encode(payload) if payload is not None else b""
    for r in session.get(key(robot, f"cmd/{command}"), payload=body, timeout=timeout):
        if r.ok is not None:
            try:
                d = json.loads(r.ok.payload.to_bytes())
                return CommandReply(str(d["command"]), bool(d["accepted"]), str(d["reason"]))
            except (ValueError, KeyError, TypeError):
                return CommandReply(command, False, "malformed reply from the node")
        return CommandReply(command, False, f"error reply: {r.err.payload.to_string()}")
    return CommandReply(command, False, f"no reply from testbed/{robot}/cmd/{command} within "
                                        f"{timeout:g} s (no node serving it, or not authorized)")


def query_json(session: zenoh.Session, robot: str, rel: str, timeout: float = 2.0) -> dict | None:
    """The first JSON reply of a get on testbed/<robot>/<rel> (config, status), or None."""
    for r in session.get(key(robot, rel), timeout=timeout):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    return None
