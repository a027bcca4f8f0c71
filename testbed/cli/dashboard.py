"""`testbed dashboard`: the live web view (testbed.ui.dashboard), registered on the app when imported.

Exit codes: 0 after Ctrl-C (or SIGTERM), 2 bad usage: a bad endpoint or configuration, an
HTTP port that is taken, or a --host off loopback without the lab config (one line, no
traceback).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

import typer

from testbed.cli.ctl import ENDPOINT_FORM, parse_endpoint
from testbed.cli.main import app, err_console, fail, load_or_fail
from testbed.cli.stop_signals import stop_on_signals


@app.command("dashboard")
def dashboard_cmd(
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", help=f"endpoint of the testbed node, {ENDPOINT_FORM} (repeatable); the "
                          "config's zenoh endpoints when omitted. The dashboard connects, it never listens")] = None,
    port: Annotated[int, typer.Option("--port", help="HTTP port of the page")] = 8080,
    host: Annotated[str, typer.Option(
        "--host", help="HTTP address to bind (loopback by default); any other needs the lab config "
                       "(--lab or a zenoh.acl_file) or --insecure-listen")] = "127.0.0.1",
    config: Annotated[Path | None, typer.Option(
        "--config", help="testbed TOML (geometry, robot name, zenoh section; a zenoh.acl_file "
                         "makes the page ask for a login)")] = None,
    robot: Annotated[str | None, typer.Option("--robot", help="robot name in the keys (testbed/<robot>/...); "
                                                              "the config's when omitted")] = None,
    lab: Annotated[bool, typer.Option("--lab", help="the node uses the lab zenoh config (login, ACL)")] = False,
    insecure_listen: Annotated[bool, typer.Option(
        "--insecure-listen", help="serve off loopback without the lab config: anyone who reaches the "
                                  "port can command the robot (a closed lab network only)")] = False,
) -> None:
    """Serve a live web view of a running testbed (or a `testbed replay --realtime`) from its telemetry."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.ui.dashboard import Dashboard, DashboardError

    if not 0 <= port <= 65535:
        fail(f"--port {port}: must be in 0..65535")
    if robot is not None and not re.fullmatch(r"[A-Za-z0-9_-]+", robot):
        fail(f"--robot {robot!r}: a robot name is letters, digits, '_' and '-'")
    try:
        cfg = load_or_fail(config)
    except typer.Exit:  # the problems are printed; bad usage is 2 here, as for the port
        raise typer.Exit(2) from None
    try:
        endpoints = [parse_endpoint(ep) for ep in connect] if connect else None
    except ValueError as e:
        fail(f"--connect: {e}")
    with stop_on_signals() as stop:
        try:
            dash = Dashboard(cfg, endpoints, host=host, port=port, robot=robot, lab=lab,
                             insecure_listen=insecure_listen).start()
        except DashboardError as e:
            fail(str(e))
        try:
            if dash.listen_warning is not None:
                err_console.print(dash.listen_warning, highlight=False, markup=False, soft_wrap=True)
            typer.echo(f"dashboard: {dash.url} (zenoh: {dash.connection}; Ctrl-C to stop)")
            stop.wait()  # the signal handler sets it (no polling: nothing else ends the wait)
        finally:
            dash.close()
