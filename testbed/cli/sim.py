"""`testbed sim`: a mission on the mock testbed, printed as a summary and written as result JSON."""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.table import Table

from testbed.cli.main import (
    INSECURE_LISTEN_HELP,
    app,
    check_can_log,
    check_node_listen,
    console,
    fail,
    load_or_fail,
    write_json,
)
from testbed.cli.progress import MissionProgress, progress_mode

if TYPE_CHECKING:
    from testbed.mission.result import MissionResult


def print_summary(res: MissionResult) -> None:
    t = Table(title=f"mission '{res.scenario}' (seed {res.seed}, state: {res.estimator}, devices: {res.io})")
    t.add_column("item")
    t.add_column("value")
    t.add_row("outcome", f"{res.outcome} — {res.reason}")
    for p in res.phases:
        end = p.t_end if p.t_end is not None else float("nan")
        t.add_row(f"phase {p.name}", f"{p.t_start:7.2f} → {end:7.2f} s")
    g = res.grasp
    if g is not None:
        t.add_row("grasp error", ", ".join(f"{e * 1e3:.2f} mm" for e in g.position_error_m)
                  + f"; heading {math.degrees(g.heading_error_rad):.3f}°")
        t.add_row("contact speed", ", ".join(f"{v * 1e3:.2f} mm/s" for v in g.contact_speed_mps)
                  + f"; monotone approach: {'yes' if g.monotone else 'NO'}")
    pl = res.placement
    if pl is not None:
        t.add_row("placement error", f"{pl.position_error_m * 1e3:.2f} mm, "
                                     f"{math.degrees(pl.orientation_error_rad):.3f}°")
    mc = res.min_clearance_m
    t.add_row("min clearance (before grasp)", "n/a" if mc is None else f"{mc * 1e3:.1f} mm")
    t.add_row("collisions / table violations", f"{res.collisions} / {res.table_violations}")
    t.add_row("gas used", f"{res.fuel_Ns:.2f} N s")
    e = res.estimation_error
    if e is not None:
        # None: no supervisor tick was scored (a run that ended before its first), or no final approach.
        def mm(x: float | None) -> str:
            return "n/a" if x is None else f"{x * 1e3:.3f} mm"

        att = e.base_attitude_rms_rad
        t.add_row("estimation error (RMS)", f"base {mm(e.base_position_rms_m)}, "
                                            + ("n/a" if att is None else f"{math.degrees(att):.4f}°")
                                            + f"; grip points {mm(e.grip_points_rms_m)}")
    for trip in res.safety_trips:
        tts = trip.time_to_safe_s
        t.add_row("safety trip", f"{trip.reason} at {trip.t_detect:.3f} s, safe "
                                 + ("not reached" if tts is None else f"{tts * 1e3:.0f} ms later")
                                 + (" (braking)" if trip.braking else ""))
    rest = res.rest
    if rest:
        speed = rest["speed_m_s"] or 0.0
        t.add_row("stop of the base", f"{rest['cause']}: " + (
            f"at rest {rest['t_s'] - rest['t_stop_s']:.2f} s later" if rest["reached"]
            else f"NOT at rest ({speed * 1e3:.1f} mm/s at the end)") + f", travel {rest['travel_m'] * 1e3:.1f} mm")
    tm = res.timing
    if tm and tm.get("count"):
        t.add_row("controller tick", f"p50 {tm['p50_s'] * 1e3:.2f} ms, p99 {tm['p99_s'] * 1e3:.2f} ms, "
                                     f"max {tm['max_s'] * 1e3:.2f} ms")
    if res.log:
        t.add_row("recording", f"{res.log} (testbed replay / report)")
    t.add_row("time", f"{res.sim_time_s:.1f} s simulated in {res.wall_time_s:.2f} s "
                      f"(real-time factor {res.realtime_factor:.1f}×)")
    console.print(t)


def default_recording_path(scenario: str) -> Path:
    """runs/<UTC time>-<scenario>.mcap in the working directory."""
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{stamp}-{scenario.replace(':', '-').replace('/', '_')}.mcap"


def check_start_timeout(seconds: float | None) -> None:
    if seconds is not None and not (seconds > 0 and math.isfinite(seconds)):
        fail(f"--start-timeout {seconds:g}: must be a number of seconds > 0")


def check_recording_path(path: Path) -> None:
    if path.suffix != ".mcap":
        fail(f"recording {str(path)!r}: the file name must end in .mcap")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        fail(f"recording {str(path)!r}: cannot create its folder: {e.strerror}")


def recording_path(record: Path | None, no_record: bool, name: str) -> str | None:
    """The run's MCAP: --record, or runs/<time>-<name>.mcap; None with --no-record."""
    log = None if no_record else str(record if record is not None else default_recording_path(name))
    if log is not None:
        check_recording_path(Path(log))
    return log


@app.command("sim")
def sim(
    scenario: str = typer.Option("default", "--scenario", "-s",
                                 help="NAME (default, case1..case4), FILE or random:SEED"),
    config: Path = typer.Option(None, "--config", "-c", help="testbed TOML (embedded default when omitted)"),
    seed: int = typer.Option(None, "--seed", help="seed of the mock's imperfections (default: the scenario's)"),
    truth: bool = typer.Option(False, "--truth", help="state from the mock's truth, by direct calls (controller "
                                                      "work; with --bus through the CAN devices)"),
    bus: bool = typer.Option(False, "--bus", help="with --truth: the devices on the CAN bus, poses from truth"),
    can_log: Path = typer.Option(None, "--can-log", help="log every CAN frame here; format by suffix: .log "
                                                         "(candump), .blf, .asc"),
    ideal: bool = typer.Option(False, "--ideal", help="switch every mock imperfection off"),
    model_error: float = typer.Option(0.0, "--model-error", help="controller mass/inertia error, e.g. 0.1 = ±10 %"),
    json_path: Path = typer.Option(None, "--json", help="write the result JSON here"),
    max_time: float = typer.Option(900.0, "--max-time", help="simulated seconds before 'timeout'"),
    record: Path = typer.Option(None, "--record", help="the run's MCAP (default runs/<time>-<scenario>.mcap)"),
    no_record: bool = typer.Option(False, "--no-record", help="write no recording"),
    telemetry: bool = typer.Option(True, "--telemetry/--no-telemetry",
                                   help="publish on zenoh and serve config/status/cmd/* "
                                        "(the config's \\[zenoh] section)"),
    listen: str = typer.Option(None, "--listen", help="zenoh listen endpoint, e.g. tcp/127.0.0.1:7448 "
                                                      "(overrides the config's)"),
    wait_start: bool = typer.Option(False, "--wait-start", help="armed, then wait for `testbed ctl start`"),
    start_timeout: float = typer.Option(None, "--start-timeout", help="with --wait-start: seconds to wait for "
                                                                      "the start, then aborted (default 600)"),
    insecure_listen: bool = typer.Option(False, "--insecure-listen", help=INSECURE_LISTEN_HELP),
    vision: str = typer.Option("local", "--vision", help="local, or remote: the rendered frames to a "
                                                         "`testbed vision --source zenoh --publish` node"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress while it runs, only the summary"),
) -> None:
    """Run a mission on the mock testbed and print its summary."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.mission.scenario import ScenarioError, load_scenario
    from testbed.mission.sim import RunOptions, run_mission

    cfg = load_or_fail(config)
    try:
        scen = load_scenario(scenario, cfg)
    except ScenarioError as e:
        fail(str(e))
    _refuse_contradictions(scen.name, bool(scen.faults), truth=truth, bus=bus, can_log=can_log, vision=vision,
                           start_timeout=start_timeout, record=record, no_record=no_record, listen=listen)
    insecure = check_node_listen(cfg.zenoh, [listen] if listen else None, insecure_listen) \
        if telemetry or vision == "remote" else False
    log = recording_path(record, no_record, scen.name)
    opts = RunOptions(seed=scen.seed if seed is None else seed, estimator="truth" if truth else "ekf",
                      imperfections=not ideal, model_error=model_error, max_time=max_time,
                      io="truth" if truth and not bus else "bus", can_log=str(can_log) if can_log else None,
                      record=log, telemetry=telemetry, wait_for_start=wait_start,
                      zenoh_listen=(listen,) if listen else None, vision=vision, insecure_listen=insecure,
                      **({} if start_timeout is None else {"start_timeout": start_timeout}))
    try:
        with MissionProgress(console, progress_mode(console, quiet), limit_s=max_time) as progress:
            res = run_mission(cfg, scen, opts, observers=[progress])
    except (ValueError, OSError) as e:  # zenoh endpoint, recording file
        fail(str(e))
    print_summary(res)
    write_json(json_path, res.to_json())
    if res.outcome != "placed":
        raise typer.Exit(3)


def _refuse_contradictions(name: str, has_faults: bool, *, truth: bool, bus: bool, can_log: Path | None,
                           vision: str, start_timeout: float | None, record: Path | None, no_record: bool,
                           listen: str | None) -> None:
    """One line and exit 2 for options that cannot go together (before anything is opened)."""
    if bus and not truth:
        fail("--bus goes with --truth (the full stack always runs on the bus)")
    if can_log is not None and truth and not bus:
        fail("--can-log needs the bus: drop --truth or add --bus")
    check_can_log(can_log)
    if has_faults and truth and not bus:
        fail(f"scenario {name!r} injects device faults: they need the bus (drop --truth or add --bus)")
    if vision not in ("local", "remote"):
        fail(f"--vision {vision!r}: expected local or remote")
    if vision == "remote" and truth:
        fail("--vision remote needs the full stack (drop --truth)")
    check_start_timeout(start_timeout)
    if record is not None and no_record:
        fail("--record and --no-record contradict each other")
    if listen is not None and not listen.startswith("tcp/"):
        fail(f"--listen {listen!r}: expected a zenoh endpoint such as tcp/127.0.0.1:7448")
