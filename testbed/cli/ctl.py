"""`testbed ctl start|abort|estop|target X Y THETA|fault-reset|status`: the operator's client.

Registered on `testbed.cli.main.app` when imported. Each call opens a zenoh session
in CLIENT mode (it connects, it never listens), multicast scouting off (forced by
`testbed.telemetry.session.zenoh_config`), to explicit endpoints only, sends one query and
closes. Exit codes: 0 accepted (or status read), 1 refused, no reply, or no node to
connect to, 2 bad usage or a bad configuration. Errors are one line, never a traceback.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
import zenoh

from testbed.cli.main import app, fail, load_or_fail
from testbed.config import JOINT_NAMES, TestbedConfig, ZenohConfig
from testbed.telemetry.client import query_json, send_command
from testbed.telemetry.commands import CommandReply
from testbed.telemetry.keys import key
from testbed.telemetry.session import open_session

ctl_app = typer.Typer(no_args_is_help=True, add_completion=False,
                      help="Command a running testbed node over zenoh: start, abort, estop, target, "
                           "fault-reset, status.")
app.add_typer(ctl_app, name="ctl")

ENDPOINT_FORM = "PROTOCOL/HOST:PORT such as tcp/127.0.0.1:7447"
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
# zenoh accepts any <protocol>/<address> at configuration time and only fails, with a
# Rust source location, when it connects; so the client checks the form itself first
_ENDPOINT = re.compile(r"(?P<proto>[a-z0-9]+)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(?P<port>[0-9]+)")


def parse_endpoint(text: str) -> str:
    """A connect endpoint `tcp/HOST:PORT` (or udp, tls, quic, ws), unchanged; ValueError
    saying what is wrong otherwise."""
    m = _ENDPOINT.fullmatch(text.strip())
    if m is None:
        raise ValueError(f"{text!r} is not an endpoint; expected {ENDPOINT_FORM}")
    if m["proto"] not in _PROTOCOLS:
        raise ValueError(f"{text!r}: unknown protocol {m['proto']!r} (known: {', '.join(_PROTOCOLS)})")
    if not 1 <= int(m["port"]) <= 65535:
        raise ValueError(f"{text!r}: port {m['port']} is not in 1..65535")
    return text.strip()


def client_zenoh(zc: ZenohConfig, connect: list[str] | None = None, user: str | None = None,
                 password: str | None = None) -> ZenohConfig:
    """The [zenoh] section of an operator client: mode client with no listen endpoint,
    connecting to `connect` (else the section's connect endpoints, else where the node
    listens), `user`/`password` overriding the section's. The ACL file is dropped: access
    control is enforced by the node that serves the keys (a client applying the lab ACL
    to its own links would deny the node, which has no account of its own).
    ValueError names the endpoint or option that is wrong.
    """
    given = "--connect" if connect else "zenoh.connect" if zc.connect else "zenoh.listen"
    endpoints = list(connect or zc.connect or zc.listen)
    if not endpoints:
        raise ValueError("no endpoint to connect to: give --connect tcp/HOST:PORT or set zenoh.connect")
    try:
        endpoints = [parse_endpoint(ep) for ep in endpoints]
    except ValueError as e:
        raise ValueError(f"{given}: {e}") from None
    user = user if user is not None else zc.user
    password = password if password is not None else zc.password
    if password is not None and user is None:
        raise ValueError("a password without a user: give --user (or TESTBED_ZENOH_USER)")
    return zc.model_copy(update={"mode": "client", "listen": [], "connect": endpoints, "user": user,
                                 "password": password, "acl_file": None, "users_file": None})


# -- options shared by every sub-command --------------------------------------------
ConfigOpt = Annotated[Path | None, typer.Option(
    "--config", help="testbed TOML (robot name, zenoh section); the embedded default when omitted")]
ConnectOpt = Annotated[list[str] | None, typer.Option(
    "--connect", help="endpoint of the node, tcp/HOST:PORT (repeatable); overrides the config's "
                      "endpoints. The client connects, it never listens")]
UserOpt = Annotated[str | None, typer.Option(
    "--user", envvar="TESTBED_ZENOH_USER", help="zenoh account (lab config); overrides the config's")]
PasswordOpt = Annotated[str | None, typer.Option(
    "--password", envvar="TESTBED_ZENOH_PASSWORD", show_default=False,
    help="password of the zenoh account; overrides the config's")]
TimeoutOpt = Annotated[float, typer.Option("--timeout", help="seconds to wait for the node's reply")]
ReasonOpt = Annotated[str | None, typer.Option("--reason", help="free text kept with the command")]


@contextmanager
def _session(config: Path | None, connect: list[str] | None, user: str | None, password: str | None,
             timeout: float) -> Iterator[tuple[TestbedConfig, zenoh.Session]]:
    """The configuration and an open client session, or a one-line failure."""
    if not (math.isfinite(timeout) and timeout > 0):
        fail(f"--timeout must be a positive number of seconds, got {timeout:g}")
    try:
        cfg = load_or_fail(config)
    except typer.Exit:  # the problems are printed; 1 would read as "refused" here
        raise typer.Exit(2) from None
    try:
        zc = client_zenoh(cfg.zenoh, connect, user, password)
    except ValueError as e:
        fail(str(e))
    where = ", ".join(zc.connect)
    try:
        session = open_session(zc)
    except zenoh.ZError:
        why = "no node listening there, or the user/password was refused" if zc.user else \
            "no node listening there, or it requires a user/password"
        fail(f"cannot connect to {where} ({why})", code=1)
    except ValueError as e:
        fail(str(e))
    try:
        yield cfg, session
    finally:
        session.close()


def _say(line: str) -> None:
    # plain text: rich would wrap long lines and turn ":name:" in a reason into an emoji
    typer.echo(line)


def _report(command: str, reply: CommandReply) -> None:
    if reply.accepted:
        note = f" ({reply.reason})" if reply.reason and reply.reason != "accepted" else ""
        _say(f"{command}: accepted{note}")
        return
    _say(f"{command}: refused: {reply.reason}")
    raise typer.Exit(1)


def _command(command: str, payload: Mapping | None, config: Path | None, connect: list[str] | None,
             user: str | None, password: str | None, timeout: float) -> None:
    with _session(config, connect, user, password, timeout) as (cfg, session):
        reply = send_command(session, cfg.robot.name, command, payload, timeout)
    _report(command, reply)


def _reason(reason: str | None) -> dict | None:
    return None if reason is None else {"reason": reason}


@ctl_app.command("start")
def start(reason: ReasonOpt = None, config: ConfigOpt = None, connect: ConnectOpt = None,
          user: UserOpt = None, password: PasswordOpt = None, timeout: TimeoutOpt = 2.0) -> None:
    """Start the mission (accepted only while the node is armed and waiting for a start)."""
    _command("start", _reason(reason), config, connect, user, password, timeout)


@ctl_app.command("abort")
def abort(reason: ReasonOpt = None, config: ConfigOpt = None, connect: ConnectOpt = None,
          user: UserOpt = None, password: PasswordOpt = None, timeout: TimeoutOpt = 2.0) -> None:
    """Abort the mission: an orderly stop and retreat."""
    _command("abort", _reason(reason), config, connect, user, password, timeout)


@ctl_app.command("estop")
def estop(reason: ReasonOpt = None, config: ConfigOpt = None, connect: ConnectOpt = None,
          user: UserOpt = None, password: PasswordOpt = None, timeout: TimeoutOpt = 2.0) -> None:
    """Emergency stop: accepted in any state, acted on within one supervisor tick."""
    _command("estop", _reason(reason), config, connect, user, password, timeout)


@ctl_app.command("fault-reset")
def fault_reset(joint: Annotated[str | None, typer.Option(
                    "--joint", help=f"the drive to reset ({', '.join(JOINT_NAMES)}); default: every drive "
                                    "in fault")] = None,
                reason: ReasonOpt = None, config: ConfigOpt = None, connect: ConnectOpt = None,
                user: UserOpt = None, password: PasswordOpt = None, timeout: TimeoutOpt = 2.0) -> None:
    """Reset a latched drive fault (CiA 402 fault reset) while the run holds: waiting for its
    start, or stopped after the mission. Operators only (the lab ACL). A drive still in FAULT
    after the reset is an event `fault_reset_failed` naming the drive and its EMCY."""
    if joint is not None and joint not in JOINT_NAMES:
        fail(f"--joint {joint!r}: choose from {', '.join(JOINT_NAMES)}")
    payload = {k: v for k, v in (("joint", joint), ("reason", reason)) if v is not None}
    _command("fault_reset", payload or None, config, connect, user, password, timeout)


# negative coordinates ("-0.5") must be numbers, not unknown options
@ctl_app.command("target", context_settings={"ignore_unknown_options": True})
def target(x: Annotated[float, typer.Argument(metavar="X", help="x of the rod's target, table frame, m")],
           y: Annotated[float, typer.Argument(metavar="Y", help="y of the rod's target, table frame, m")],
           theta: Annotated[float, typer.Argument(
               metavar="THETA", help="heading of the rod's target, rad (degrees with --deg)")],
           deg: Annotated[bool, typer.Option("--deg", help="THETA is in degrees")] = False,
           config: ConfigOpt = None, connect: ConnectOpt = None, user: UserOpt = None,
           password: PasswordOpt = None, timeout: TimeoutOpt = 2.0) -> None:
    """Re-target the rod: X Y in metres, THETA in radians (SI; --deg for degrees), table frame.

    The node checks the point against its table's usable area and refuses it otherwise.
    """
    for name, v in (("X", x), ("Y", y), ("THETA", theta)):
        if not math.isfinite(v):
            fail(f"{name} must be a finite number, got {v}")
    payload = {"x": x, "y": y, "theta": math.radians(theta) if deg else theta}
    _command("target", payload, config, connect, user, password, timeout)


def _flatten(d: Mapping, prefix: str = "") -> Iterator[tuple[str, object]]:
    for k, v in d.items():
        if isinstance(v, Mapping) and v:
            yield from _flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


_STATUS_FIRST = ("robot", "node", "state", "phase", "t")


def status_lines(status: Mapping) -> list[str]:
    """The status payload as aligned `field  value` lines: the well-known fields first,
    then the others, `detail` flattened as detail.<key>; `schema` left out."""
    rest = {k: v for k, v in status.items() if k not in (*_STATUS_FIRST, "schema")}
    rows = [(k, status[k]) for k in _STATUS_FIRST if k in status] + list(_flatten(rest))
    width = max((len(k) for k, _ in rows), default=0)

    def text(k: str, v: object) -> str:
        if k == "t" and isinstance(v, int | float) and not isinstance(v, bool):
            return f"{v:.3f} s"
        return v if isinstance(v, str) else json.dumps(v)
    return [f"{k:<{width}}  {text(k, v)}" for k, v in rows]


@ctl_app.command("status")
def status(raw: Annotated[bool, typer.Option("--json", help="print the raw JSON reply")] = False,
           config: ConfigOpt = None, connect: ConnectOpt = None, user: UserOpt = None,
           password: PasswordOpt = None, timeout: TimeoutOpt = 2.0) -> None:
    """Print the node's status (robot, node, state, phase, run time, details)."""
    with _session(config, connect, user, password, timeout) as (cfg, session):
        where = key(cfg.robot.name, "status")
        try:
            reply = query_json(session, cfg.robot.name, "status", timeout)
        except ValueError:  # not JSON
            reply = ...
    if reply is None:
        _say(f"status: no reply from {where} within {timeout:g} s (no node serving it, or not authorized)")
        raise typer.Exit(1)
    if not isinstance(reply, dict):
        _say(f"status: malformed reply from {where} (not a JSON object)")
        raise typer.Exit(1)
    for line in [json.dumps(reply)] if raw else status_lines(reply):
        _say(line)
