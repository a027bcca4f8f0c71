"""`testbed sim`: a mission on the mock testbed, printed as a summary and written as result JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer
from rich.table import Table

from testbed.cli.main import app, console, fail, load_or_fail


def print_summary(res: dict) -> None:
    t = Table(title=f"mission '{res['scenario']}' (seed {res['seed']}, state: {res['estimator']}, "
                    f"devices: {res.get('io', 'bus')})")
    t.add_column("item")
    t.add_column("value")
    t.add_row("outcome", f"{res['outcome']} — {res['reason']}")
    for p in res["phases"]:
        end = p["t_end"] if p["t_end"] is not None else float("nan")
        t.add_row(f"phase {p['name']}", f"{p['t_start']:7.2f} → {end:7.2f} s")
    g = res.get("grasp")
    if g:
        t.add_row("grasp error", ", ".join(f"{e * 1e3:.2f} mm" for e in g["position_error_m"])
                  + f"; heading {math.degrees(g['heading_error_rad']):.3f}°")
        t.add_row("contact speed", ", ".join(f"{v * 1e3:.2f} mm/s" for v in g["contact_speed_mps"])
                  + f"; monotone approach: {'yes' if g['monotone'] else 'NO'}")
    pl = res.get("placement")
    if pl:
        t.add_row("placement error", f"{pl['position_error_m'] * 1e3:.2f} mm, "
                                     f"{math.degrees(pl['orientation_error_rad']):.3f}°")
    mc = res.get("min_clearance_m")
    t.add_row("min clearance (before grasp)", "n/a" if mc is None else f"{mc * 1e3:.1f} mm")
    t.add_row("collisions / table violations", f"{res['collisions']} / {res['table_violations']}")
    t.add_row("gas used", f"{res['fuel_Ns']:.2f} N s")
    t.add_row("time", f"{res['sim_time_s']:.1f} s simulated in {res['wall_time_s']:.2f} s "
                      f"(real-time factor {res['realtime_factor']:.1f}×)")
    console.print(t)


@app.command("sim")
def sim(
    scenario: str = typer.Option("default", "--scenario", "-s",
                                 help="NAME (default, case1..case4), FILE or random:SEED"),
    config: Path = typer.Option(None, "--config", "-c", help="testbed TOML (embedded default when omitted)"),
    seed: int = typer.Option(None, "--seed", help="seed of the mock's imperfections (default: the scenario's)"),
    truth: bool = typer.Option(False, "--truth", help="state from the mock's truth and direct calls, no bus "
                                                      "(controller work)"),
    can_log: Path = typer.Option(None, "--can-log", help="log every CAN frame here; format by suffix: .log "
                                                         "(candump), .blf, .asc"),
    full_stack: bool = typer.Option(False, "--full-stack", help="state from the EKF on encoders, IMU and the "
                                                                "rendered camera (work in progress, issue 7)"),
    ideal: bool = typer.Option(False, "--ideal", help="switch every mock imperfection off"),
    model_error: float = typer.Option(0.0, "--model-error", help="controller mass/inertia error, e.g. 0.1 = ±10 %"),
    json_path: Path = typer.Option(None, "--json", help="write the result JSON here"),
    max_time: float = typer.Option(900.0, "--max-time", help="simulated seconds before 'timeout'"),
) -> None:
    """Run a mission on the mock testbed and print its summary."""
    from testbed.scenario import ScenarioError, load_scenario
    from testbed.sim import RunOptions, run_mission

    cfg = load_or_fail(config)
    try:
        scen = load_scenario(scenario, cfg)
    except ScenarioError as e:
        fail(str(e))
    if can_log is not None:
        if truth:
            fail("--can-log needs the bus: drop --truth")
        if can_log.suffix.lower() not in (".log", ".blf", ".asc"):
            fail(f"--can-log {can_log}: unknown log format {can_log.suffix!r}; use .log, .blf or .asc")
    if full_stack and truth:
        fail("--full-stack and --truth exclude each other")
    opts = RunOptions(seed=scen.seed if seed is None else seed, estimator="ekf" if full_stack else "truth",
                      imperfections=not ideal, model_error=model_error, max_time=max_time,
                      io="truth" if truth else "bus", can_log=str(can_log) if can_log else None)
    res = run_mission(cfg, scen, opts)
    print_summary(res)
    if json_path is not None:
        try:
            json_path.write_text(json.dumps(res, indent=2))
        except OSError as e:
            fail(f"{json_path}: cannot write: {e.strerror}")
    if res["outcome"] != "placed":
        raise typer.Exit(3)
