"""The zenoh session of a testbed node: its config from the [zenoh] section (endpoints,
multicast scouting always off, the lab's authentication and ACL), opened with a fallback
when a listen port is taken; loopback endpoints for tests."""

from __future__ import annotations

import itertools
import json
import os
import socket
import sys
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Literal

import zenoh

from testbed.config import ZenohConfig

LAB_CONFIG = "zenoh_lab.json5"
DROP_WAIT_US = 100  # µs


def lab_config_path() -> Path:
    """The shipped "lab" zenoh config (user/password authentication and ACL)."""
    return Path(str(resources.files("testbed") / "data" / LAB_CONFIG))


_EPHEMERAL = Path("/proc/sys/net/ipv4/ip_local_port_range")
_PORT_FLOOR = 10000  # below the registered services most machines run
_next_port = itertools.count()


def _ephemeral_low() -> int:
    try:
        return int(_EPHEMERAL.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default range starts here


def free_port() -> int:
    """A TCP port on 127.0.0.1 free right now (for tests and Monte Carlo workers).

    Chosen below the kernel's ephemeral range: a port the kernel hands out for bind(0) is
    also what it gives the next outgoing connection, so between this call and the node's
    bind another process's client socket could take it. Each process starts at its own
    offset (from its pid) and walks the range, so parallel test workers rarely meet.
    """
    low = _ephemeral_low()
    if low - _PORT_FLOOR < 1000:  # no room below the ephemeral range here: the kernel's choice
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]
    span = low - _PORT_FLOOR
    start = os.getpid() * 7919
    for _ in range(span):
        port = _PORT_FLOOR + (start + 13 * next(_next_port)) % span
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise OSError(f"no free TCP port on 127.0.0.1 in {_PORT_FLOOR}-{low - 1}")


def loopback(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def zenoh_config(zc: ZenohConfig, *, listen: list[str] | None = None, connect: list[str] | None = None,
                 mode: str | None = None, users_file: str | Path | None = None) -> zenoh.Config:
    """A zenoh.Config from the [zenoh] section: mode and endpoints (arguments override
    them), multicast scouting always off, and with `acl_file` (a json5 such as the lab
    config) as the base; `user`/`password` authenticate this session, `users_file` (a
    `user:password` per line; the argument, else the section's) makes it check the
    sessions that connect to it.
    """
    if zc.acl_file:
        try:
            text = Path(zc.acl_file).read_text(encoding="utf-8")
        except OSError as e:
            raise ValueError(f"zenoh.acl_file: cannot read {zc.acl_file}: {e.strerror}") from None
        try:
            conf = zenoh.Config.from_json5(text)
        except zenoh.ZError as e:
            raise ValueError(f"zenoh.acl_file: {zc.acl_file} is not a valid zenoh config: {e}") from None
    else:
        conf = zenoh.Config()
    mode = mode or zc.mode
    conf.insert_json5("mode", json.dumps(mode))
    # never scout by multicast: it would reach every host on the LAN (docs/architecture.md §8)
    conf.insert_json5("scouting/multicast/enabled", "false")
    # a DROP put waits this long for room in a full queue before dropping (zenoh's
    # defaults, 1 ms and 50 ms for fragmented samples, would eat a 4 ms tick)
    conf.insert_json5("transport/link/tx/queue/congestion_control/drop",
                      json.dumps({"wait_before_drop": DROP_WAIT_US,
                                  "max_wait_before_drop_fragments": 4 * DROP_WAIT_US}))
    conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen if listen is None else listen)
                                                     if mode != "client" else []))
    conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect if connect is None else connect)))
    if zc.user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(zc.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(zc.password or ""))
    users_file = users_file if users_file is not None else zc.users_file
    if users_file is not None:
        # zenoh reads it only when the session opens, with an error that does not name it
        try:
            Path(users_file).read_bytes()
        except OSError as e:
            raise ValueError(f"zenoh.users_file: cannot read {users_file}: {e.strerror}") from None
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users_file)))
    return conf


def _taken(listen: list[str]) -> list[str]:
    """The tcp listen endpoints whose port someone else already holds."""
    taken = []
    for ep in listen:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.split("#")[0].rpartition(":")
        if proto != "tcp" or not port.isdigit():
            continue
        with socket.socket(socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET) as s:
            try:
                s.bind((host.strip("[]"), int(port)))
            except OSError:
                taken.append(ep)
    return taken


def open_session(zc: ZenohConfig, *, on_port_taken: Literal["join", "no-listen"] = "join",
                 listen: list[str] | None = None, connect: list[str] | None = None,
                 users_file: str | Path | None = None,
                 log: Callable[[str], None] | None = None) -> zenoh.Session:
    """Open a zenoh session from the [zenoh] section; the caller must close it.

    If a listen port is taken (another run holds it), says so in one line and goes
    on without that listener: "join" connects to the holder instead (so dashboards on
    that port still see this run), "no-listen" keeps only the configured `connect`.
    """
    listen = list(zc.listen if listen is None else listen)
    connect = list(zc.connect if connect is None else connect)
    try:
        return zenoh.open(zenoh_config(zc, listen=listen, connect=connect, users_file=users_file))
    except zenoh.ZError as e:
        if "in use" not in str(e) or zc.mode == "client":
            raise
    taken = _taken(listen) or listen
    keep = [ep for ep in listen if ep not in taken]
    if on_port_taken == "join":
        connect = connect + [ep for ep in taken if ep not in connect]
        how = f"connecting to {', '.join(taken)} instead"
    else:
        how = "going on without it" + (f", connecting to {', '.join(connect)}" if connect else "")
    (log or _stderr)(f"zenoh: listen endpoint {', '.join(taken)} is taken (another run?); {how}")
    return zenoh.open(zenoh_config(zc, listen=keep, connect=connect, users_file=users_file))


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)
