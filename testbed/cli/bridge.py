"""`testbed foxglove-bridge` (the zenoh telemetry on a Foxglove WebSocket server) and
`testbed report RUN.mcap` (a PNG report of a recorded run). Registered on
`testbed.cli.main.app` when imported. Errors are one line, exit 2, never a traceback; so is
a --host off loopback without the lab config (testbed.telemetry.listen_guard).
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Annotated

import typer
import zenoh

from testbed.cli.ctl import ConnectOpt, PasswordOpt, UserOpt, client_zenoh
from testbed.cli.main import app, fail, load_or_fail
from testbed.cli.stop_signals import stop_on_signals

RETRY_S = 0.5  # s between attempts to reach the node


def _say(line: str) -> None:
    typer.echo(line)  # plain: rich would wrap long lines


@app.command("foxglove-bridge")
def foxglove_bridge_cmd(
    connect: ConnectOpt = None,
    port: Annotated[int, typer.Option("--port", min=0, max=65535,
                                      help="port of the Foxglove WebSocket server (0: any free port)")] = 8765,
    host: Annotated[str, typer.Option(
        "--host", help="address the Foxglove server binds to (loopback by default); any other needs the lab "
                       "config (a zenoh.acl_file and an account) or --insecure-listen")] = "127.0.0.1",
    config: Annotated[Path | None, typer.Option(
        "--config", "-c", help="testbed TOML (robot name, zenoh section); the embedded default when omitted")] = None,
    log_time: Annotated[str, typer.Option(
        "--log-time", help="message time in Foxglove: 'wall' (when received: monotonic across runs) "
                           "or 'run' (the payload's run clock t)")] = "wall",
    duration: Annotated[float | None, typer.Option(
        "--duration", help="stop after this many seconds (default: until Ctrl-C)")] = None,
    user: UserOpt = None,
    password: PasswordOpt = None,
    allow_origin: Annotated[list[str] | None, typer.Option(
        "--allow-origin", help="a web origin whose pages may connect (repeatable); Foxglove's web app "
                               "(https://app.foxglove.dev) and clients sending no Origin are allowed")] = None,
    insecure_listen: Annotated[bool, typer.Option(
        "--insecure-listen", help="serve off loopback without the lab config: anyone who reaches the "
                                  "port reads the telemetry (a closed lab network only)")] = False,
) -> None:
    """Republish testbed/<robot>/** on a Foxglove WebSocket server, with the telemetry's JSON schemas."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.ui.foxglove_bridge import FOXGLOVE_APP, BridgeError, FoxgloveBridge

    cfg, zc = _bridge_client(config, connect, user, password, host, log_time, duration, insecure_listen)
    robot = cfg.robot.name
    origins = (FOXGLOVE_APP, *(o.rstrip("/") for o in allow_origin or ()))
    where = ", ".join(zc.connect)
    end = time.monotonic() + duration if duration is not None else math.inf
    with stop_on_signals() as stop:  # Ctrl-C or SIGTERM; else the duration ends the wait
        try:  # the server first: a taken port fails before waiting for any node
            bridge = FoxgloveBridge(robot, host=host, port=port, log_time=log_time,  # type: ignore[arg-type]
                                    on_channel=lambda topic, schema: _say(f"channel {topic} ({schema})"),
                                    allowed_origins=origins,
                                    on_refused=lambda why: _say(f"refused a WebSocket client: {why}"))
        except BridgeError as e:
            fail(f"--port {port}: {e}")
        session = None
        try:
            _say(f"Foxglove WebSocket server on {bridge.url} (Foxglove: Open connection → Foxglove WebSocket)")
            session = _wait_for_node(zc, where, end, duration, stop)
            if session is not None:
                bridge.subscribe(session)
                _say(f"republishing testbed/{robot}/** from {where} (client session, multicast scouting off); "
                     "Ctrl-C to stop")
                stop.wait(None if duration is None else max(0.0, end - time.monotonic()))
        finally:
            bridge.close()
            if session is not None:
                session.close()
    _say(_stopped_line(bridge.stats))


def _bridge_client(config: Path | None, connect: list[str] | None, user: str | None, password: str | None,
                   host: str, log_time: str, duration: float | None, insecure_listen: bool):
    """The options checked, the config loaded, the zenoh client settings, the listen check passed
    (its warning said); (cfg, client settings). Bad input fails here, exit 2."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.telemetry.listen_guard import ListenRefused, acl_enabled, check_http

    if log_time not in ("wall", "run"):
        fail(f"--log-time {log_time!r}: must be 'wall' or 'run'")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        fail(f"--duration {duration:g}: must be a positive number of seconds")
    try:
        cfg = load_or_fail(config)
    except typer.Exit:  # the problems are printed; exit 2 like every other bad input here
        raise typer.Exit(2) from None
    try:
        zc = client_zenoh(cfg.zenoh, connect, user, password)
    except ValueError as e:
        fail(str(e))
    try:  # the lab config: the node checks this bridge's account; the bridge never commands
        warning = check_http("--host", host, lab=acl_enabled(cfg.zenoh.acl_file) and zc.user is not None,
                             insecure=insecure_listen,
                             safe="--config with a zenoh.acl_file and an account (--user, --password)",
                             risk="anyone on the network could read the telemetry without an account")
    except ListenRefused as e:
        fail(str(e))
    if warning is not None:
        _say(warning)
    return cfg, zc


def _wait_for_node(zc, where: str, end: float, duration: float | None, stop: threading.Event):
    """A zenoh session to the node, retried every RETRY_S until `end`; fails (exit 1) past it.
    None when `stop` is set first (Ctrl-C while waiting)."""
    from testbed.telemetry.session import open_session  # off the CLI's start-up path

    waited = False
    while time.monotonic() < end:
        if stop.is_set():
            return None
        try:
            return open_session(zc)
        except zenoh.ZError:
            if not waited:
                _say(f"waiting for a testbed node at {where} ...")
                waited = True
            stop.wait(min(RETRY_S, max(0.0, end - time.monotonic())))
        except ValueError as e:
            fail(str(e))
    fail(f"no testbed node reached at {where} within --duration {duration:g} s", code=1)


def _stopped_line(st) -> str:
    """The closing line: what was forwarded, skipped and refused (`FoxgloveBridge.stats`)."""
    skipped = ", ".join(f"{n} {why}" for why, n in sorted(st.malformed.items()))
    return (f"bridge stopped: {st.forwarded} messages on {len(st.per_channel)} channels"
            + (f"; skipped {st.skipped} malformed ({skipped})" if st.skipped else "")
            + (f"; refused {st.refused} WebSocket client(s) for their Origin" if st.refused else ""))


@app.command("report")
def report_cmd(
    path: Annotated[Path, typer.Argument(help="a run's MCAP (testbed sim --record writes one)")],
    out: Annotated[Path | None, typer.Option(
        "--out", "-o", help="PNG to write (default: RUN.png beside the file)")] = None,
) -> None:
    """A PNG report of a recorded run: top-down trajectory, errors over time with phases, gas used."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.recording.mcap_file import RecordingError
    from testbed.recording.report import ReportError, make_report

    if not path.exists():
        fail(f"{path}: no such file")
    if not path.is_file():
        fail(f"{path}: not a file")
    try:
        s = make_report(path, out)
    except (RecordingError, ReportError) as e:
        fail(str(e))
    n = s.samples
    _say(f"wrote {s.out} ({s.size_px[0]}×{s.size_px[1]} px): {s.t_end:.2f} s, {n['state']} state, "
         f"{n['truth']} truth, {n['control/errors']} error samples; phases: {', '.join(s.phases) or 'none'}")
    for note in s.notes:
        _say(f"note: {note}")
    if s.truncated is not None:
        _say(f"warning: the recording is truncated at byte {s.truncated.offset} ({s.truncated.problem}); "
             f"reported up to t = {s.t_end:.2f} s")
