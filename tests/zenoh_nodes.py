"""Zenoh helpers shared by the tests: loopback sessions and a stand-in command node.

Every session is loopback-only with multicast scouting off (testbed.telemetry.open_session
forces it) and is closed; waits are bounded.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from contextlib import contextmanager

from testbed.commands import COMMANDS, Command, CommandReply, accept, refuse
from testbed.telemetry import Telemetry, loopback, open_session, status_payload

WAIT = 10.0  # s, upper bound of any wait on the network; normally milliseconds


def query_timeouts(total: float = 2 * WAIT, first: float = 0.5) -> list[float]:
    """Timeouts for asking again until `total`: 0.5, 1, 2, 4, 4, ... s. A reply slower than a
    fixed timeout (a loaded machine) would miss every try; a growing one catches it."""
    out, t = [], first
    while sum(out) < total:
        out.append(t)
        t = min(2 * t, 4.0)
    return out


@contextmanager
def session(zc):
    s = open_session(zc, log=lambda line: None)
    try:
        yield s
    finally:
        s.close()


def node_cfg(cfg, port, **extra):
    """The [zenoh] section of a node listening on loopback `port`."""
    return cfg.zenoh.model_copy(update={"listen": [loopback(port)], "connect": [], **extra})


def client_cfg(cfg, port, **extra):
    """The [zenoh] section of a session connecting to loopback `port`."""
    return cfg.zenoh.model_copy(update={"listen": [], "connect": [loopback(port)], **extra})


class CommandNode:
    """A stand-in runtime: handlers record each command (start only while idle) and a
    thread answers queries with poll() every `period` s, like the supervisor tick."""

    def __init__(self, session, cfg, *, t: float = 1.0, phase: str = "", detail: Mapping | None = None,
                 estop_reason: str = "accepted", period: float = 0.002):
        self.seen: list[Command] = []
        self.state = "idle"
        self.tel = Telemetry(session, cfg, node="runtime")
        self.period = period

        def handler(cmd: Command) -> CommandReply:
            self.seen.append(cmd)
            if cmd.name == "start" and self.state != "idle":
                return refuse("start", f"cannot start while {self.state}")
            self.state = {"start": "running", "abort": "aborted", "estop": "estop"}.get(cmd.name, self.state)
            return accept(cmd.name) if cmd.name != "estop" else accept("estop", estop_reason)

        self.tel.serve({c: handler for c in COMMANDS}, clock=lambda: t,
                       status=lambda: status_payload(t, cfg.robot.name, "runtime", self.state, phase, detail))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        while not self._stop.is_set():
            self.tel.poll()
            self._stop.wait(self.period)

    def close(self):
        self._stop.set()
        self._thread.join(timeout=WAIT)
        self.tel.close()
