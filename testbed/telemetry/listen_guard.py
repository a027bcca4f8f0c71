"""Where the testbed's servers may listen without authentication.

Every command that serves something (`testbed dashboard` over HTTP, `testbed
foxglove-bridge` over WebSocket, `testbed sim` and `testbed run` over zenoh) asks here
before it binds. Loopback is the default and needs nothing: only processes on this
computer reach it. Any other address (a LAN address, a host name, the wildcard 0.0.0.0)
is refused unless the lab config is in force (user/password authentication and zenoh's
ACL, testbed/data/zenoh_lab.json5), or the operator says `--insecure-listen` for a closed
lab network, which is warned about at start and in the node's health topic. The refusal
names the option that would make it safe. docs/security.md is the threat model.

A serving node's users file holds passwords: it must be readable by its owner only
(mode 0600 or stricter) and owned by the user running the node; it is checked here
before any bus or device is touched.
"""

from __future__ import annotations

import ipaddress
import json
import os
import stat
from collections.abc import Iterable
from pathlib import Path

import zenoh

from testbed.config import ZenohConfig

INSECURE_OPTION = "--insecure-listen"
LAB_HINT = "the lab config (zenoh.acl_file and zenoh.users_file, docs/security.md)"


class ListenRefused(Exception):
    """A listen address (or a users file) that would let unauthenticated peers in; one line."""


def is_loopback(host: str) -> bool:
    """Whether `host` (an IP literal, possibly in brackets, or "localhost") is on loopback.

    Other names are not resolved: what a name resolves to can change after the check, so
    only a literal or "localhost" counts."""
    h = host.strip().strip("[]").lower()
    if h == "localhost" or h.endswith(".localhost"):
        return True
    try:
        ip = ipaddress.ip_address(h.split("%", 1)[0])
    except ValueError:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)
    return (mapped or ip).is_loopback


def endpoint_host(endpoint: str) -> str | None:
    """The host of a zenoh endpoint ("tcp/0.0.0.0:7447" -> "0.0.0.0"); None for a local
    socket (unixsock-stream/PATH), which no other computer reaches."""
    proto, _, addr = endpoint.partition("/")
    if proto.startswith("unixsock") or proto == "unixpipe" or proto == "vsock":
        return None
    addr = addr.split("?", 1)[0].split("#", 1)[0]
    host, sep, _port = addr.rpartition(":")
    return host if sep else addr


def off_loopback(endpoints: Iterable[str]) -> list[str]:
    """The zenoh endpoints that other computers could reach."""
    out = []
    for ep in endpoints:
        host = endpoint_host(ep)
        if host is not None and not is_loopback(host):
            out.append(ep)
    return out


def acl_enabled(acl_file: str | Path | None) -> bool:
    """Whether `acl_file` is a zenoh config with access_control enabled (the lab config)."""
    if acl_file is None:
        return False
    try:
        conf = zenoh.Config.from_json5(Path(acl_file).read_text(encoding="utf-8"))
        acl = json.loads(conf.get_json("access_control"))
    except (OSError, zenoh.ZError, ValueError, TypeError):
        return False
    return isinstance(acl, dict) and acl.get("enabled") is True


def decide(what: str, exposed: list[str], *, lab: bool, insecure: bool, safe: str, risk: str) -> str | None:
    """The decision for one server: None when it may listen quietly (nothing off loopback,
    or the lab config in force), a warning line when `insecure` lets it listen anyway;
    ListenRefused naming `safe` (the option that makes it safe) otherwise."""
    if not exposed or lab:
        return None
    where = ", ".join(exposed)
    if insecure:
        return (f"warning: {what} {where} is not on loopback and the lab config is not in force: "
                f"{risk} ({INSECURE_OPTION}: only on a closed lab network)")
    raise ListenRefused(f"{what} {where} is not on loopback: {risk}; give {safe}, or {INSECURE_OPTION} "
                        "on a closed lab network")


def check_http(what: str, host: str, *, lab: bool, insecure: bool, safe: str, risk: str) -> str | None:
    """`decide` for an HTTP or WebSocket server bound to `host`."""
    return decide(what, [] if is_loopback(host) else [host], lab=lab, insecure=insecure, safe=safe, risk=risk)


def check_node(zc: ZenohConfig, *, listen: list[str] | None = None, insecure: bool = False) -> str | None:
    """What a serving node (`testbed sim`, `testbed run`) may do with its zenoh endpoints.

    Its queryables take commands from whoever reaches its session: through a listen
    endpoint, or a peer it connects to. Off loopback it needs the lab config (an ACL
    file with access_control enabled and a users file); the users file, when there is
    one, must be the user's own, mode 0600. Returns the warning of `decide`."""
    if zc.users_file is not None:
        check_users_file(zc.users_file)
    endpoints = list(zc.listen if listen is None else listen) + list(zc.connect)
    lab = zc.users_file is not None and acl_enabled(zc.acl_file)
    return decide("zenoh endpoint", off_loopback(endpoints), lab=lab, insecure=insecure,
                  safe=LAB_HINT, risk="any host on the network could command the robot")


def check_users_file(path: str | Path) -> None:
    """ListenRefused unless `path` is a file of this user's, unreadable by group and others."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise ListenRefused(f"zenoh.users_file: cannot read {path}: {e.strerror}") from None
    mode = stat.S_IMODE(st.st_mode)
    if not stat.S_ISREG(st.st_mode):
        raise ListenRefused(f"zenoh.users_file: {path} is not a regular file")
    if mode & 0o077:
        raise ListenRefused(f"zenoh.users_file: {path} is mode {mode:04o} ({stat.filemode(st.st_mode)}): "
                            f"its passwords are readable by others; it must be 0600 (chmod 600 {path})")
    uid = os.geteuid()
    if st.st_uid != uid:
        raise ListenRefused(f"zenoh.users_file: {path} is owned by uid {st.st_uid}, not by this user "
                            f"(uid {uid}); it must be the node's own file, mode 0600")


__all__ = ["INSECURE_OPTION", "LAB_HINT", "ListenRefused", "acl_enabled", "check_http", "check_node",
           "check_users_file", "decide", "endpoint_host", "is_loopback", "off_loopback"]
