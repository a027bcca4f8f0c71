"""`testbed replay RUN.mcap`: closed-loop replay, republishing for dashboards, or into the mock."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from testbed.cli.main import app, console, err_console, fail, load_or_fail, write_json
from testbed.cli.progress import MissionProgress, progress_mode


@app.command("replay")
def replay_cmd(
    path: Path = typer.Argument(..., help="a run's MCAP (testbed sim writes one per run)"),
    realtime: bool = typer.Option(False, "--realtime", help="republish the telemetry on zenoh in real time"),
    speed: float = typer.Option(None, "--speed", help="republish the telemetry at this many × real time"),
    into_mock: bool = typer.Option(False, "--into-mock", help="the recorded commands into the mock testbed; "
                                                              "compare its trajectory with the recorded estimates"),
    config: Path = typer.Option(None, "--config", "-c", help="testbed TOML for the zenoh section (republishing)"),
    listen: str = typer.Option(None, "--listen", help="zenoh listen endpoint when republishing"),
    json_path: Path = typer.Option(None, "--json", help="write the replay report here"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress while it replays, only the report"),
) -> None:
    """Replay a recorded run; by default through the estimator and the controller again."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.recording.mcap_file import RecordingError
    from testbed.recording.replay import ReplayError, replay, republish
    from testbed.recording.replay import into_mock as run_into_mock

    if not path.is_file():
        fail(f"{path}: no such file")
    if sum([realtime, speed is not None, into_mock]) > 1:
        fail("choose one of --realtime, --speed and --into-mock")
    try:
        if realtime or speed is not None:
            s = 1.0 if realtime else speed
            if not (s > 0 and math.isfinite(s)):
                fail(f"--speed {speed}: must be a positive number")
            # imported when the command runs: off the CLI's start-up path
            from testbed.telemetry.session import open_session

            cfg = load_or_fail(config)
            session = open_session(cfg.zenoh, listen=[listen] if listen else None)
            try:
                doc = republish(path, session, s)
            finally:
                session.close()
            console.print(f"republished {doc['messages']} messages on {doc['topics']} topics in "
                          f"{doc['wall_s']:.2f} s ({s:g}× real time)")
        elif into_mock:
            doc = run_into_mock(path)
            console.print(f"recorded commands into the mock: {doc['ticks']} ticks; base position vs the recorded "
                          f"estimate: RMS {doc['base_position_rms_m'] * 1e3:.3f} mm, max "
                          f"{doc['base_position_max_m'] * 1e3:.3f} mm; attitude max "
                          f"{math.degrees(doc['base_attitude_max_rad']):.4f}°")
        else:
            with MissionProgress(console, progress_mode(console, quiet)) as progress:
                rep = replay(path, observers=[progress])
            doc = rep.as_dict()
            _print_report(rep)
    except (ReplayError, RecordingError) as e:
        fail(str(e))
    write_json(json_path, doc)
    if not (realtime or speed is not None or into_mock) and not doc["identical"]:
        raise typer.Exit(1)


def _print_report(rep) -> None:
    console.print(f"replayed {rep.ticks} ticks ({rep.sim_time_s:.1f} s of run time) in {rep.wall_time_s:.2f} s: "
                  f"{rep.outcome} — {rep.reason} (recorded: {rep.recorded_outcome} — {rep.recorded_reason})")
    if rep.damage:
        err_console.print(f"recording damaged at {rep.damage}; replayed up to there ({rep.end})",
                          highlight=False, markup=False)
    can = rep.can
    console.print(f"CAN: {can['rx_delivered']}/{can['rx_total']} frames in, {can['tx_matched']}/{can['tx_total']} "
                  f"sent frames identical, {can['tx_differing']} differing, {can['tx_missing']} missing, "
                  f"{can['tx_extra']} extra")
    if rep.identical:
        console.print("[green]identical: every command of every tick as recorded[/]", markup=True)
        return
    if rep.unreplayed_ticks:
        console.print(f"[red]the replayed loop ended {rep.unreplayed_ticks} recorded ticks early[/]")
    if not rep.differing_ticks:
        if not rep.unreplayed_ticks:
            console.print("not identical: every replayed tick has the recorded commands, but the recording ends "
                          f"before the run's end ({rep.end}; recorded outcome: {rep.recorded_outcome})")
        return
    console.print(f"[red]{rep.differing_ticks} of {rep.ticks} replayed ticks with other commands[/]; first:",
                  markup=True)
    for d in rep.differences[:5]:
        console.print(f"  t = {d['t']:.3f} s: " + json.dumps(d["fields"])[:300], highlight=False)
