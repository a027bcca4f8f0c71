"""`testbed run`: a mission on the physical testbed (real bus, real camera), same loop as `testbed sim`."""

from __future__ import annotations

import signal
from pathlib import Path

import typer

from testbed.cli.main import app, check_can_log, console, fail, load_or_fail, write_json


@app.command("run")
def run(
    config: Path = typer.Option(..., "--config", "-c", help="the lab's testbed TOML (bus, drives, camera)"),
    camera: str = typer.Option(..., "--camera", help="camera: device index, /dev/videoN, a GStreamer pipeline "
                                                     "(with '!'), or a video file / image folder to replay"),
    target: tuple[float, float, float] = typer.Option(..., "--target", help="where to place the rod: X Y THETA "
                                                                            "(m, m, rad, table frame)"),
    can_log: Path = typer.Option(None, "--can-log", help="log every CAN frame (.log, .blf, .asc)"),
    json_path: Path = typer.Option(None, "--json", help="write the result JSON here"),
    max_time: float = typer.Option(900.0, "--max-time", help="seconds before 'timeout'"),
) -> None:
    """Run the mission on the physical testbed: start-up, alignment, acquisition, task, shutdown."""
    import can

    from testbed.drivers.camera import CameraError
    from testbed.fusion import FusedState, SensorFusion
    from testbed.hardware import HardwareIO
    from testbed.model import RobotParams
    from testbed.model.geometry import RobotGeometry
    from testbed.runtime import Runtime, build_controller
    from testbed.safety import SafetySupervisor

    cfg = load_or_fail(config)
    check_can_log(can_log)
    try:
        io = HardwareIO(cfg, camera, can_log=str(can_log) if can_log else None)
    except (can.CanError, OSError, ValueError, ImportError) as e:
        fail(f"{config}: can: cannot open interface {cfg.can.interface!r} channel {cfg.can.channel!r}: {e}")
    except CameraError as e:
        fail(f"--camera {camera}: {e}")
    params = RobotParams.from_config(cfg)
    geom = RobotGeometry(cfg)
    runtime = Runtime(cfg, io, FusedState(SensorFusion(cfg, params), io), build_controller(cfg, params, target, geom),
                      SafetySupervisor(cfg, params, geometry=geom), measured_overruns_trip=True)

    def on_sigterm(signum, frame) -> None:  # orderly shutdown from the loop, not from here
        runtime.stop_requested = "sigterm"

    old = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        end = runtime.run(max_time)
    finally:
        signal.signal(signal.SIGTERM, old)
        io.close()
    res = {"outcome": end.outcome, "reason": end.reason, "t_end": end.t_end, "timing": end.timing,
           "late_ticks": io.late, "safety_trips": end.trips, "estimator": "ekf", "io": "hardware"}
    console.print(f"{end.outcome}: {end.reason} (tick p99 {end.timing.get('p99_s', 0) * 1e3:.2f} ms, "
                  f"{end.timing.get('overruns_total', 0)} overruns, {io.late} late ticks)")
    write_json(json_path, res)
    if end.outcome != "placed":
        raise typer.Exit(3)
