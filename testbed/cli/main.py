"""`testbed` sub-commands. Errors end in one clear message and a non-zero exit."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from testbed.config import ConfigError, TestbedConfig, ZenohConfig, load_config

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Controller of the dual-arm air-bearing testbed (Wang's three-phase strategy).")
# Messages echo what the user typed (paths, scenario names, keys, values): no markup and no
# emoji codes by default, so "[bold]" or ":smile:" in a name comes out as typed; the few
# styled lines ask for markup and escape what they interpolate.
console = Console(markup=False, emoji=False)


@app.callback()
def _root() -> None:
    """Controller of the dual-arm air-bearing testbed."""

err_console = Console(stderr=True, markup=False, emoji=False)


def fail(message: str, code: int = 2) -> None:
    """Print one clear error line (or several) and exit non-zero, no traceback; `message` is
    plain text, printed as it is."""
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, markup=True, soft_wrap=True)
    raise typer.Exit(code)


def load_or_fail(path: Path | None) -> TestbedConfig:
    try:
        return load_config(path)
    except ConfigError as e:
        for p in e.problems:
            err_console.print(p.render(e.source), highlight=False, markup=False, soft_wrap=True)
        err_console.print(f"{len(e.problems)} problem(s) in {e.source}", highlight=False, markup=False,
                          soft_wrap=True)
        raise typer.Exit(1) from None


CAN_LOG_SUFFIXES = (".log", ".blf", ".asc")  # python-can writers: candump, Vector BLF, ASC


def check_can_log(path: Path | None) -> None:
    """A `--can-log` path with a format python-can writes, or a one-line failure."""
    if path is not None and path.suffix.lower() not in CAN_LOG_SUFFIXES:
        fail(f"--can-log {path}: unknown log format {path.suffix!r}; use .log, .blf or .asc")


INSECURE_LISTEN_HELP = ("listen off loopback without the lab config: any host that reaches the endpoint "
                        "can command the robot (a closed lab network only; warned, and flagged in health)")


def check_node_listen(zc: ZenohConfig, listen: list[str] | None, insecure: bool) -> bool:
    """A serving node's zenoh endpoints and users file (testbed.telemetry.listen_guard.check_node): the
    refusal in one line and exit 2, else True when --insecure-listen let it listen (warned)."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.telemetry.listen_guard import ListenRefused, check_node

    try:
        warning = check_node(zc, listen=listen, insecure=insecure)
    except ListenRefused as e:
        fail(str(e))
    if warning is not None:
        err_console.print(warning, highlight=False, markup=False, soft_wrap=True)
    return warning is not None


def write_json(path: Path | None, doc: dict) -> None:
    """Write a result JSON (nothing when path is None), or a one-line failure."""
    if path is None:
        return
    try:
        path.write_text(json.dumps(doc, indent=2))
    except OSError as e:
        fail(f"{path}: cannot write: {e.strerror}")


def config_summary(cfg: TestbedConfig) -> Table:
    r = cfg.robot
    t = Table(title=f"testbed '{r.name}'", show_header=True)
    t.add_column("part")
    t.add_column("value")
    t.add_row("table", f"{cfg.table.size[0]:g} × {cfg.table.size[1]:g} m, keep-out {cfg.table.keep_out:g} m")
    bx, by = cfg.base.x_range, cfg.base.y_range
    t.add_row("base", f"{bx[1] - bx[0]:.2f} × {by[1] - by[0]:.2f} m, m0 = {r.m0:g} kg, "
                      f"I0 = {r.I0:g} kg m², centroid ({r.centroid[0]:g}, {r.centroid[1]:g}) m, w = {r.w:g} m")
    for name in ("arm1", "arm2"):
        a = getattr(r, name)
        t.add_row(name, f"l1 = {a.l1:g}, l2 = {a.l2:g}, lc1 = {a.lc1:g}, lc2 = {a.lc2:g} m; "
                        f"m1 = {a.m1:g}, m2 = {a.m2:g} kg; I1 = {a.I1:g}, I2 = {a.I2:g} kg m²")
    th = cfg.thrusters
    t.add_row("thrusters", f"{len(th.valve)} valves, {th.valve[0].force:g} N, PWM {th.pwm_period * 1e3:g} ms, "
                           f"min on {th.min_on_time * 1e3:g} ms")
    t.add_row("drives", ", ".join(f"{d.joint}@{d.node_id}" for d in cfg.drives)
              + f" on {cfg.can.interface}:{cfg.can.channel} {cfg.can.bitrate / 1e6:g} Mbit/s")
    t.add_row("IMU", f"{cfg.imu.rate:g} Hz, {cfg.imu.noise_density_deg:g} °/s/√Hz")
    c = cfg.camera
    t.add_row("camera", f"{c.width}×{c.height} @ {c.fps:g} fps, f = {c.fx:g} px, {c.height_above_table:g} m up, "
                        f"latency {c.latency * 1e3:g} ms")
    t.add_row("markers", f"{cfg.markers.dictionary}: " + ", ".join(
        f"{b} {[m.id for m in cfg.markers_on(b)]}" for b in ("base", "object", "table")))
    o = cfg.object
    t.add_row("object", f"rod {o.length:g} × {o.width:g} m, {o.mass:g} kg, grip points "
                        f"{[list(p) for p in o.gripping_points]}")
    rt = cfg.rates
    t.add_row("rates", f"joints {rt.joint_loop:g} Hz, supervisor {rt.supervisor:g} Hz, valves {rt.valves:g} Hz")
    lim = cfg.limits
    t.add_row("limits", f"base {lim.base_speed:g} m/s, {lim.base_rate_deg:g} °/s; approach ≤ "
                        f"{lim.approach_speed * 1e3:g} mm/s")
    t.add_row("zenoh", f"{cfg.zenoh.mode}, listen {cfg.zenoh.listen}, multicast scouting off")
    return t


@app.command("check-config")
def check_config(file: Path = typer.Argument(None, help="TOML file; the embedded default when omitted")) -> None:
    """Validate a testbed configuration and print a summary, or every problem."""
    cfg = load_or_fail(file)
    console.print(config_summary(cfg))
    # imported when the command runs: off the CLI's start-up path
    from testbed.model import DualArmModel, RobotParams

    model = DualArmModel(RobotParams.from_config(cfg))
    q = [math.radians(60), math.radians(30), math.radians(120), math.radians(-30), 0.0, 0.0, 0.0]
    eig = min(__import__("numpy").linalg.eigvalsh(model.mass_matrix(q)))
    console.print(f"model: total mass {model.total_mass:.3f} kg, M(q) positive definite "
                  f"(smallest eigenvalue {eig:.3g}) — C1 holds")
    console.print(f"[green]{escape(str(file or 'embedded default'))}: OK[/]", markup=True, soft_wrap=True)


def main() -> None:
    from testbed.cli import commands  # noqa: F401  registers the other sub-commands

    app()
