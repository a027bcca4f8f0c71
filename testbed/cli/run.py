"""`testbed run`: a mission on the physical testbed (real bus, real camera), same loop as `testbed sim`."""

from __future__ import annotations

import json
import math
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


def dry_run_mode(camera: str | None, target: tuple | None, no_valves: bool, joints_only: bool, no_camera: bool,
                 joints: Path | None) -> str | None:
    """The dry run asked for (None: the mission), or a one-line refusal of what it cannot do."""
    if joints_only and no_camera:
        fail("--joints-only and --no-camera: give one of them (neither uses the camera)")
    if joints is not None and not joints_only:
        fail("--joints: the trajectory of --joints-only; give --joints-only with it")
    without = "--joints-only" if joints_only else "--no-camera" if no_camera else None
    if without is not None:
        if target is not None:
            fail(f"{without}: the mission needs the camera for the base and object pose and the valves for the "
                 f"base; drop --target (or run the mission with --no-valves)")
        if camera is not None:
            fail(f"--camera {camera}: {without} runs without the camera")
        return "joints_only" if joints_only else "no_camera"
    if target is None:
        fail("--target X Y THETA: the mission needs it (or a dry run without one: --joints-only, --no-camera)")
    if camera is None:
        fail("--camera: the mission needs the camera for the base and object pose (or a dry run without one: "
             "--joints-only, --no-camera)")
    return "no_valves" if no_valves else None


def load_trajectory(path: Path | None):
    """--joints-only's trajectory (the built-in one without --joints), or a one-line refusal."""
    from testbed.loop.dry_run import JointTrajectory, TrajectoryError

    try:
        return JointTrajectory.from_csv(path) if path is not None else JointTrajectory.builtin()
    except TrajectoryError as e:
        fail(f"--joints {e}")


@app.command("run")
def run(
    config: Path = typer.Option(..., "--config", "-c", help="the lab's testbed TOML (bus, drives, camera)"),
    camera: str = typer.Option(None, "--camera", help="camera: device index, /dev/videoN, a GStreamer pipeline "
                                                      "(with '!'), a video file / image folder to replay, or "
                                                      "'remote' (observations from `testbed vision --publish`)"),
    target: tuple[float, float, float] = typer.Option(None, "--target", help="where to place the rod: X Y THETA "
                                                                             "(m, m, rad, table frame)"),
    no_valves: bool = typer.Option(False, "--no-valves", help="dry run: the mission with the valve board "
                                                              "commanded closed (zero on-times all run)"),
    joints_only: bool = typer.Option(False, "--joints-only", help="dry run: no camera, no base control, valves "
                                                                  "closed; the arms follow --joints"),
    joints: Path = typer.Option(None, "--joints", help="--joints-only's trajectory: CSV t,theta1,theta2,theta1p,"
                                                       "theta2p (s, rad from the pose at start; default: each "
                                                       "joint out 5 deg and back over 10 s)"),
    no_camera: bool = typer.Option(False, "--no-camera", help="dry run: no camera, no mission; drives holding, "
                                                              "valves closed, encoders and IMU watched"),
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
    from testbed.loop.dry_run import ClosedValves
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

    dry = dry_run_mode(camera, target, no_valves, joints_only, no_camera, joints)
    cfg = load_or_fail(config)
    trajectory = load_trajectory(joints) if joints_only else None
    check_start_timeout(start_timeout)
    mission = dry in (None, "no_valves")
    if not mission:  # no mission: nothing to publish or record but the bus (--can-log)
        telemetry, no_record = False, True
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
                                     config_dir=str(config.parent), reset_faults=reset_faults,
                                     valves_closed=dry is not None)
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
    if not mission:
        _dry_loop(cfg, io, dry, trajectory, max_time, grant.describe(), json_path)
        return
    params = RobotParams.from_config(cfg)
    geom = RobotGeometry(cfg)
    # what a replay needs to rebuild this run's controller (testbed.recording.replay.load_run)
    rec = open_run_recording(log, config_toml=config.read_text(), scenario="hardware", seed=None,
                             extra={"source": "hardware", "target_json": json.dumps(list(target)),
                                    "options_json": json.dumps({"max_time": max_time, "wait_for_start": wait_start,
                                                                "start_timeout": start_timeout or START_TIMEOUT,
                                                                "settle_after_end": 1.0, "dry_run": dry}),
                                    "controller_params_json": json.dumps(plain(asdict(params)))}) if log else None
    tap = RunTap(cfg, telemetry=Telemetry(session, cfg, rates={k: EVERY for k in TOPICS}) if telemetry else None,
                 recorder=rec, insecure_listen=insecure)
    if rec is not None:
        io.nodes.bus.add_listener(tap.can_listener(io.clock))
    loop_io = tap.wrap(io)
    progress = MissionProgress(console, progress_mode(console, quiet), limit_s=max_time)
    ctl = build_controller(cfg, params, target, geom)
    if dry == "no_valves":  # the loop told zero on-times, so the estimator and safety stage know no thrust
        ctl.modulator = ClosedValves(ctl.modulator)
    runtime = Runtime(cfg, loop_io, FusedState(SensorFusion(cfg, params), loop_io),
                      ctl, SafetySupervisor(cfg, params, geometry=geom),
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
    if dry == "no_valves":
        # the mission's own end is kept apart: no air, so it placed nothing whatever it says
        res |= {"outcome": "dry_run", "reason": "no_valves", "mission": {"outcome": end.outcome, "reason": end.reason},
                "dry_run": {"mode": "no_valves", "base_actuated": False, "burns_asked": ctl.modulator.asked}}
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
    if dry == "no_valves":
        console.print(f"dry run (--no-valves): the base was never actuated (valves commanded closed all run; "
                      f"the mission asked for a burn in {ctl.modulator.asked} valve periods); the mission's own "
                      f"end: {end.outcome}: {end.reason}", highlight=False, markup=False, soft_wrap=True)
    write_json(json_path, res)
    started = not any(e.kind == "safety" and e.reason == "startup" for e in end.events)
    if dry == "no_valves" and started and not end.trips:
        return
    if end.outcome != "placed":
        raise typer.Exit(3)


def _dry_loop(cfg, io, mode: str, trajectory, max_time: float, scheduler: str, json_path: Path | None) -> None:
    """--joints-only / --no-camera: the dry loop, the drives' orderly shutdown, the summary."""
    from testbed.loop.dry_run import dry_loop

    stop: dict[str, str | None] = {"why": None}

    def on_sigterm(signum, frame) -> None:
        stop["why"] = "sigterm"

    old = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        end = dry_loop(cfg, io, mode, max_time, trajectory=trajectory, stop=lambda: stop["why"])
    except KeyboardInterrupt:
        end = None
    finally:
        signal.signal(signal.SIGTERM, old)
        io.close()
    if end is None:
        fail("interrupted (sigint): drives shut down", code=3)
    flag = "--" + mode.replace("_", "-")
    if end.reason.startswith("startup"):
        err_console.print(f"start-up: {end.reason.removeprefix('startup: ')}", highlight=False, markup=False,
                          soft_wrap=True)
        console.print(f"dry run ({flag}): aborted at start-up; the base was never actuated", highlight=False,
                      markup=False)
        write_json(json_path, {"outcome": "dry_run", "reason": end.reason, "io": "hardware", "scheduler": scheduler,
                               "dry_run": asdict(end) | {"base_actuated": False}})
        raise typer.Exit(3)
    gyro = "no IMU samples" if end.gyro_rate_hz is None else f"IMU {end.gyro_rate_hz:.1f} Hz"
    line = (f"dry run ({flag}): {end.reason} after {end.t_run:.2f} s: {end.joint_samples} of {end.ticks} ticks with "
            f"every joint's sample, {end.gyro_samples} gyro samples ({gyro}), {end.valve_commands} valve commands, "
            f"all closed; the base was never actuated")
    if end.max_tracking_error:
        line += "; largest |measured - commanded| " + ", ".join(
            f"{j} {math.degrees(e):.2f} deg" for j, e in end.max_tracking_error.items())
    console.print(line, highlight=False, markup=False, soft_wrap=True)
    write_json(json_path, {"outcome": "dry_run", "reason": end.reason, "io": "hardware", "scheduler": scheduler,
                           "late_ticks": io.late, "dry_run": asdict(end) | {"base_actuated": False},
                           "trajectory": None if trajectory is None else trajectory.source})
    if not end.completed:
        raise typer.Exit(3)
