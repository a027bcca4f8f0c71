"""Zenoh helpers shared by the tests: loopback sessions and a stand-in command node.

Every session is loopback-only with multicast scouting off (testbed.telemetry.session.open_session
forces it) and is closed; waits are bounded.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from contextlib import contextmanager
from typing import TypeVar

from testbed.telemetry.client import query_json
from testbed.telemetry.commands import COMMANDS, Command, CommandReply, accept, refuse
from testbed.telemetry.payloads import status_payload
from testbed.telemetry.publisher import Telemetry
from testbed.telemetry.session import loopback, open_session

WAIT = 10.0  # s, upper bound of any wait on the network; normally milliseconds

T = TypeVar("T")


def eventually(probe: Callable[[], T | None], timeout: float = 2 * WAIT, pause: float = 0.02) -> T | None:
    """`probe()` again until it gives something (not None, not False) or `timeout` s of the
    monotonic clock have passed; then its last answer.

    The wait is bounded in time, not in tries: a zenoh `get` that no queryable matches yet
    (its declaration still on the way to this session) returns at once with no reply, so
    any count of tries can run out in a millisecond on a loaded machine. `pause` keeps the
    retries from spinning; it is a bound on the wait, never a guess at how long it takes.
    """
    deadline = time.monotonic() + timeout
    gate = threading.Event()
    while True:
        got = probe()
        if (got is not None and got is not False) or time.monotonic() >= deadline:
            return got
        gate.wait(pause)


def status_when_ready(session, robot: str, timeout: float = 2 * WAIT) -> dict | None:
    """The node's first status reply. Status is its last declared queryable, so once it
    answers, every cmd/* queryable is reachable from this session too."""
    return eventually(lambda: query_json(session, robot, "status", timeout=1.0), timeout)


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
