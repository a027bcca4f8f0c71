"""`testbed run`: a mission on the physical testbed (real bus, real camera), same loop as `testbed sim`."""

from __future__ import annotations

import json
import signal
from dataclasses import asdict
from pathlib import Path

import typer

from testbed.cli.main import (
    INSECURE_LISTEN_HELP,
    app,
    check_can_log,
    check_node_listen,
    console,
    err_console,
    fail,
    load_or_fail,
    write_json,
)
from testbed.cli.progress import MissionProgress, progress_mode


def _known(n: int | None) -> str:
    return "?" if n is None else str(n)


@app.command("run")
def run(
    config: Path = typer.Option(..., "--config", "-c", help="the lab's testbed TOML (bus, drives, camera)"),
    camera: str = typer.Option(..., "--camera", help="camera: device index, /dev/videoN, a GStreamer pipeline "
                                                     "(with '!'), a video file / image folder to replay, or "
                                                     "'remote' (observations from `testbed vision --publish`)"),
    target: tuple[float, float, float] = typer.Option(..., "--target", help="where to place the rod: X Y THETA "
                                                                            "(m, m, rad, table frame)"),
    can_log: Path = typer.Option(None, "--can-log", help="log every CAN frame (.log, .blf, .asc)"),
    json_path: Path = typer.Option(None, "--json", help="write the result JSON here"),
    max_time: float = typer.Option(900.0, "--max-time", help="seconds before 'timeout'"),
    record: Path = typer.Option(None, "--record", help="the run's MCAP (default runs/<time>-hardware.mcap)"),
    no_record: bool = typer.Option(False, "--no-record", help="write no recording"),
    telemetry: bool = typer.Option(True, "--telemetry/--no-telemetry", help="publish on zenoh, serve cmd/*"),
    wait_start: bool = typer.Option(True, "--wait-start/--no-wait-start",
                                    help="armed, then wait for an operator's `testbed ctl start`"),
    start_timeout: float = typer.Option(None, "--start-timeout", help="seconds to wait for the start, then "
                                                                      "aborted (default 600)"),
    reset_faults: bool = typer.Option(False, "--reset-faults",
                                      help="a drive found in FAULT at start-up is reset once (else start-up "
                                           "stops, naming it and its error code)"),
    rt_priority: int = typer.Option(0, "--rt-priority",
                                    help="run the loop under SCHED_FIFO at this priority (1-99; needs "
                                         "CAP_SYS_NICE or `ulimit -r`); 0: the normal scheduler"),
    insecure_listen: bool = typer.Option(False, "--insecure-listen", help=INSECURE_LISTEN_HELP),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress while it runs, only the summary"),
) -> None:
    """Run the mission on the physical testbed: start-up, alignment, acquisition, task, shutdown."""
    # imported when the command runs: off the CLI's start-up path
    import can

    from testbed.backends import backend_for
    from testbed.canproto.od import DictionaryError
    from testbed.cli.sim import check_recording_path, check_start_timeout, default_recording_path
    from testbed.drivers.cameras import CameraError, refused_lines
    from testbed.estimation.camera_model import CalibrationFileError
    from testbed.json_payload import plain
    from testbed.loop.fusion import FusedState, SensorFusion
    from testbed.loop.realtime import request_realtime
    from testbed.loop.runtime import START_TIMEOUT, Runtime, build_controller
    from testbed.loop.safety import SafetySupervisor
    from testbed.model import RobotParams
    from testbed.model.geometry import RobotGeometry
    from testbed.recording.mcap_file import open_run_recording
    from testbed.recording.run_tap import RunTap
    from testbed.telemetry.keys import EVERY, TOPICS
    from testbed.telemetry.publisher import Telemetry
    from testbed.telemetry.robot_claim import RobotTaken, open_as_robot

    cfg = load_or_fail(config)
    check_start_timeout(start_timeout)
    # endpoints and users file before any bus, device or session is opened
    insecure = check_node_listen(cfg.zenoh, None, insecure_listen) if telemetry or camera == "remote" else False
    check_can_log(can_log)
    try:
        grant = request_realtime(rt_priority)
    except ValueError as e:
        fail(f"--rt-priority: {e}", code=2)
    if rt_priority > 0 and not grant.granted:
        err_console.print(f"warning: {grant.describe()}: overruns are likely on a busy machine",
                          highlight=False, markup=False)
    log = None if no_record else (record or default_recording_path("hardware"))
    if log is not None:
        check_recording_path(Path(log))
    session = None
    if telemetry or camera == "remote":
        try:
            session = open_as_robot(cfg.zenoh, cfg.robot.name, port_hint=f"zenoh.listen in {config}")
        except RobotTaken as e:
            fail(f"{config}: {e}")
        except Exception as e:  # noqa: BLE001 - zenoh's errors are one line
            fail(f"{config}: zenoh: {e}")
    try:
        io = backend_for("hardware")(cfg, camera, can_log=str(can_log) if can_log else None, session=session,
                                     config_dir=str(config.parent), reset_faults=reset_faults)
    except CalibrationFileError as e:
        fail(f"{config}: camera calibration: {e}")
    except DictionaryError as e:
        fail(f"{config}: drives: {e}")
    except (can.CanError, OSError, ValueError, ImportError) as e:
        fail(f"{config}: can: cannot open interface {cfg.can.interface!r} channel {cfg.can.channel!r}: {e}")
    except CameraError as e:
        fail(f"--camera {camera}: {e}")
    for line in refused_lines(getattr(io.vision, "source", None)):  # once, at start-up
        err_console.print(f"warning: {line}", highlight=False, markup=False, soft_wrap=True)
    params = RobotParams.from_config(cfg)
    geom = RobotGeometry(cfg)
    # what a replay needs to rebuild this run's controller (testbed.recording.replay.load_run)
    rec = open_run_recording(log, config_toml=config.read_text(), scenario="hardware", seed=None,
                             extra={"source": "hardware", "target_json": json.dumps(list(target)),
                                    "options_json": json.dumps({"max_time": max_time, "wait_for_start": wait_start,
                                                                "start_timeout": start_timeout or START_TIMEOUT,
                                                                "settle_after_end": 1.0}),
                                    "controller_params_json": json.dumps(plain(asdict(params)))}) if log else None
    tap = RunTap(cfg, telemetry=Telemetry(session, cfg, rates={k: EVERY for k in TOPICS}) if telemetry else None,
                 recorder=rec, insecure_listen=insecure)
    if rec is not None:
        io.nodes.bus.add_listener(tap.can_listener(io.clock))
    loop_io = tap.wrap(io)
    progress = MissionProgress(console, progress_mode(console, quiet), limit_s=max_time)
    runtime = Runtime(cfg, loop_io, FusedState(SensorFusion(cfg, params), loop_io),
                      build_controller(cfg, params, target, geom), SafetySupervisor(cfg, params, geometry=geom),
                      measured_overruns_trip=True, observers=[tap, progress], wait_for_start=wait_start,
                      start_timeout=start_timeout or START_TIMEOUT)
    tap.bind(runtime)
    progress.bind(runtime)

    def on_sigterm(signum, frame) -> None:  # orderly shutdown from the loop, not from here
        runtime.stop_requested = "sigterm"

    old = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        with progress:
            end = runtime.run(max_time)
    finally:
        signal.signal(signal.SIGTERM, old)
        io.close()
    res = {"outcome": end.outcome, "reason": end.reason, "t_end": end.t_end, "timing": end.timing,
           "late_ticks": io.late, "safety_trips": end.trips, "stop": end.stop, "rest": end.rest,
           "estimator": "ekf", "io": "hardware",
           "scheduler": grant.describe(),
           "log": str(log) if log else None}
    tap.finish(end, res)
    tap.close()
    if session is not None:
        session.close()
    for e in end.events:
        if e.kind == "safety" and e.reason == "startup":
            err_console.print(f"start-up: {e.detail.get('error')}", highlight=False, markup=False)
    console.print(f"{end.outcome}: {end.reason} (tick p99 {end.timing.get('p99_s', 0) * 1e3:.2f} ms, "
                  f"{end.timing.get('overruns_total', 0)} overruns, {_known(end.timing.get('overruns_cpu'))} of them "
                  f"the code's own (CPU time over budget), {io.late} late ticks)")
    write_json(json_path, res)
    if end.outcome != "placed":
        raise typer.Exit(3)
