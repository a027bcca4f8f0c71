"""`testbed run`: a mission on the physical testbed (real bus, real camera), same loop as `testbed sim`."""

from __future__ import annotations

import math
import signal
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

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
from testbed.cli.sim import check_start_timeout, recording_path

if TYPE_CHECKING:
    from testbed.config import TestbedConfig
    from testbed.loop.realtime import RealtimeGrant
    from testbed.loop.runtime import RunEnd
    from testbed.mission.assembly import Assembly, RunSpec

T = TypeVar("T")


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
    from testbed.loop.dry_run import JointTrajectory, TrajectoryError  # off the CLI's start-up path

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
    from testbed.mission.assembly import build_runtime, open_backend

    dry = dry_run_mode(camera, target, no_valves, joints_only, no_camera, joints)
    cfg = load_or_fail(config)
    trajectory = load_trajectory(joints) if joints_only else None
    check_start_timeout(start_timeout)
    mission = dry in (None, "no_valves")
    if not mission:  # no mission: nothing to publish or record but the bus (--can-log)
        telemetry, no_record = False, True
    spec = _hardware_spec(cfg, config, camera, target, dry, can_log=can_log, reset_faults=reset_faults,
                          max_time=max_time, wait_start=wait_start, start_timeout=start_timeout, record=record,
                          no_record=no_record, telemetry=telemetry, insecure_listen=insecure_listen)
    grant = _realtime(rt_priority)
    if not mission:
        io = _opened(spec, config, camera, lambda: open_backend(spec).io)
        _dry_loop(cfg, io, dry, trajectory, max_time, grant.describe(), json_path)
        return
    progress = MissionProgress(console, progress_mode(console, quiet), limit_s=max_time)
    run = _opened(spec, config, camera, lambda: build_runtime(replace(spec, observers=(progress,))))
    _mission(run, progress, grant.describe(), json_path)


def _hardware_spec(cfg: TestbedConfig, config: Path, camera: str | None, target: tuple | None, dry: str | None, *,
                   can_log: Path | None, reset_faults: bool, max_time: float, wait_start: bool,
                   start_timeout: float | None, record: Path | None, no_record: bool, telemetry: bool,
                   insecure_listen: bool) -> RunSpec:
    """The run on the testbed's bus and camera; the endpoints, users file and paths checked
    before any bus, device or session is opened."""
    from testbed.loop.runtime import START_TIMEOUT  # off the CLI's start-up path
    from testbed.mission.assembly import RunSpec

    insecure = check_node_listen(cfg.zenoh, None, insecure_listen) if telemetry or camera == "remote" else False
    check_can_log(can_log)
    start_timeout = start_timeout or START_TIMEOUT
    return RunSpec(
        cfg=cfg, backend="hardware", target=target, config_toml=config.read_text(),
        backend_args={"camera": camera, "can_log": str(can_log) if can_log else None,
                      "config_dir": str(config.parent), "reset_faults": reset_faults, "valves_closed": dry is not None},
        # what a replay needs to rebuild this run's controller (testbed.recording.replay.load_run)
        options_doc={"max_time": max_time, "wait_for_start": wait_start, "start_timeout": start_timeout,
                     "settle_after_end": 1.0, "dry_run": dry},
        record=recording_path(record, no_record, "hardware"), telemetry=telemetry,
        port_hint=f"zenoh.listen in {config}", insecure_listen=insecure, wait_for_start=wait_start,
        start_timeout=start_timeout, max_time=max_time, dry_run=dry, measured_overruns_trip=True)


def _realtime(rt_priority: int) -> RealtimeGrant:
    from testbed.loop.realtime import request_realtime  # off the CLI's start-up path

    try:
        grant = request_realtime(rt_priority)
    except ValueError as e:
        fail(f"--rt-priority: {e}", code=2)
    if rt_priority > 0 and not grant.granted:
        err_console.print(f"warning: {grant.describe()}: overruns are likely on a busy machine",
                          highlight=False, markup=False)
    return grant


def _opened(spec: RunSpec, config: Path, camera: str | None, opener: Callable[[], T]) -> T:
    """The backend (or the whole run) opened, or the one line that says what could not be."""
    # imported when the command runs: off the CLI's start-up path
    import can

    from testbed.canproto.od import DictionaryError
    from testbed.drivers.cameras import CameraError, refused_lines
    from testbed.estimation.camera_model import CalibrationFileError
    from testbed.mission.assembly import Assembly, SessionError
    from testbed.telemetry.robot_claim import RobotTaken

    cfg = spec.cfg
    try:
        out = opener()
    except RobotTaken as e:
        fail(f"{config}: {e}")
    except SessionError as e:
        fail(f"{config}: zenoh: {e}")
    except CalibrationFileError as e:
        fail(f"{config}: camera calibration: {e}")
    except DictionaryError as e:
        fail(f"{config}: drives: {e}")
    except (can.CanError, OSError, ValueError, ImportError) as e:
        fail(f"{config}: can: cannot open interface {cfg.can.interface!r} channel {cfg.can.channel!r}: {e}")
    except CameraError as e:
        fail(f"--camera {camera}: {e}")
    io = out.io if isinstance(out, Assembly) else out
    for line in refused_lines(getattr(io.vision, "source", None)):  # once, at start-up
        err_console.print(f"warning: {line}", highlight=False, markup=False, soft_wrap=True)
    return out


def _mission(run: Assembly, progress: MissionProgress, scheduler: str, json_path: Path | None) -> None:
    """The mission through the loop (SIGTERM: its orderly stop), its result and summary."""
    from testbed.mission.result import HardwareResult, trips_from  # off the CLI's start-up path

    spec, io, runtime = run.spec, run.io, run.runtime

    def on_sigterm(signum, frame) -> None:  # orderly shutdown from the loop, not from here
        runtime.request_stop("sigterm")

    old = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        with progress:
            end = run.run()
    finally:
        signal.signal(signal.SIGTERM, old)
    res = HardwareResult(outcome=end.outcome, reason=end.reason, t_end=end.t_end, timing=end.timing,
                         late_ticks=io.late, safety_trips=trips_from(end.trips), stop=end.stop, rest=end.rest,
                         estimator="ekf", io="hardware", scheduler=scheduler, log=spec.record)
    asked = runtime.ctl.modulator.asked if spec.dry_run == "no_valves" else 0
    if spec.dry_run == "no_valves":
        # the mission's own end is kept apart: no air, so it placed nothing whatever it says
        res = replace(res, outcome="dry_run", reason="no_valves",
                      mission={"outcome": end.outcome, "reason": end.reason},
                      dry_run={"mode": "no_valves", "base_actuated": False, "burns_asked": asked})
    doc = res.to_json()
    run.finish(end, doc)
    _summary(end, io.late, asked if spec.dry_run == "no_valves" else None)
    write_json(json_path, doc)
    started = not any(e.kind == "safety" and e.reason == "startup" for e in end.events)
    if spec.dry_run == "no_valves" and started and not end.trips:
        return
    if end.outcome != "placed":
        raise typer.Exit(3)


def _summary(end: RunEnd, late: int, burns_asked: int | None) -> None:
    for e in end.events:
        if e.kind == "safety" and e.reason == "startup":
            err_console.print(f"start-up: {e.detail.get('error')}", highlight=False, markup=False)
    tm = end.timing
    console.print(f"{end.outcome}: {end.reason} (tick p99 {tm.get('p99_s', 0) * 1e3:.2f} ms, "
                  f"{tm.get('overruns_total', 0)} overruns, {_known(tm.get('overruns_cpu'))} of them "
                  f"the code's own (CPU time over budget), {late} late ticks)")
    if burns_asked is not None:
        console.print(f"dry run (--no-valves): the base was never actuated (valves commanded closed all run; "
                      f"the mission asked for a burn in {burns_asked} valve periods); the mission's own "
                      f"end: {end.outcome}: {end.reason}", highlight=False, markup=False, soft_wrap=True)


def _dry_loop(cfg, io, mode: str, trajectory, max_time: float, scheduler: str, json_path: Path | None) -> None:
    """--joints-only / --no-camera: the dry loop, the drives' orderly shutdown, the summary."""
    from testbed.loop.dry_run import dry_loop  # off the CLI's start-up path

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
