"""One node per robot on a zenoh network.

A node that acts as the robot (`testbed sim`, `testbed run`, a republishing replay)
declares a liveliness token testbed/<robot>/alive/<node>. Two such nodes on one network
would both answer the robot's cmd/* and status queryables and interleave on its topics:
an e-stop would reach both, a dashboard would show either. So before serving, `testbed
sim` and `testbed run` ask the network for those tokens (a liveliness query, bounded by a
timeout: it returns as soon as every connected peer has answered) and refuse to start if
one is alive, naming where it was reached and how to keep the two apart.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

import zenoh

from testbed.config import ZenohConfig
from testbed.telemetry.keys import alive_key
from testbed.telemetry.session import open_session

# The liveliness tokens of a node that acts as the robot: the runtime's (telemetry and
# commands), the runtime's camera side (remote vision), a replay republishing a run.
# A vision node (alive/vision) serves a runtime and may share its robot name.
ROBOT_NODES = ("runtime", "camera", "replay")
CLAIM_TIMEOUT = 1.0  # s; the query ends sooner once every connected peer has answered


class RobotTaken(ValueError):
    """Another node already acts as this robot on the network; one line."""


def live_robot_nodes(session: zenoh.Session, robot: str, timeout: float = CLAIM_TIMEOUT) -> list[str]:
    """The keys of the ROBOT_NODES tokens alive for `robot` as seen from `session`."""
    found: list[str] = []
    for reply in session.liveliness().get(alive_key(robot, "*"), timeout=timeout):
        ok = reply.ok
        if ok is not None and str(ok.key_expr).rsplit("/", 1)[-1] in ROBOT_NODES:
            found.append(str(ok.key_expr))
    return sorted(set(found))


def peer_locators(session: zenoh.Session) -> list[str]:
    """Where this session reaches its peers: the far end of each of its links."""
    return sorted({str(link.dst) for link in session.info.links()})


def claim_robot(session: zenoh.Session, robot: str, *, port_hint: str,
                timeout: float = CLAIM_TIMEOUT) -> None:
    """RobotTaken (one line) if another node already acts as `robot` on the network
    `session` reaches; `port_hint` says how this command picks its listen endpoint."""
    live = live_robot_nodes(session, robot, timeout)
    if not live:
        return
    where = ", ".join(peer_locators(session)) or "this session"
    raise RobotTaken(f"robot {robot!r} already has a live node ({', '.join(live)}) reached through {where}: "
                     f"a second one would answer its commands too; stop that one, or give this one another "
                     f"port ({port_hint}) or another robot name (robot.name in the config)")


def open_as_robot(zc: ZenohConfig, robot: str, *, port_hint: str, listen: list[str] | None = None,
                  opener: Callable[..., zenoh.Session] = open_session,
                  log: Callable[[str], None] | None = None) -> zenoh.Session:
    """The session of a node that acts as `robot` (opened by `opener`, open_session's
    signature), once `claim_robot` finds no other; the caller must close it. A refusal is
    the only line: the taken-port notice of the open is printed only for a node that starts."""
    notes: list[str] = []
    session = opener(zc, listen=listen, log=notes.append)
    try:
        claim_robot(session, robot, port_hint=port_hint)
    except BaseException:
        session.close()
        raise
    for line in notes:
        (log or _stderr)(line)
    return session


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


__all__ = ["CLAIM_TIMEOUT", "ROBOT_NODES", "RobotTaken", "claim_robot", "live_robot_nodes", "open_as_robot",
           "peer_locators"]
