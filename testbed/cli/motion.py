"""`testbed home` and `testbed jog`: the bring-up commands that move a joint (homing, or a
torque or an angle while a deadman is held). The options and errors are those of
`testbed drives` (testbed.cli.drives): one line and a non-zero exit, 1 when the command ran
and found a problem (a failed homing, a faulted drive).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import typer

from testbed.cli.drives import CAN_LOG, CONFIG, JSON, MOCK, bench_or_fail, joint_name, start_bench
from testbed.cli.main import app, console, err_console, fail, load_or_fail, write_json
from testbed.config import JOINT_NAMES


# -- home -----------------------------------------------------------------------------------------
@app.command("home")
def home(joint: str = typer.Argument(None, help="the joint (default: every incremental axis)"),
         at: float = typer.Option(None, "--at", help="manual zero: the joint's angle now, deg "
                                                     "(default homing.offset)"),
         config: Path = CONFIG, json_path: Path = JSON, mock: bool = MOCK, can_log: Path = CAN_LOG):
    """Home the incremental axes with their configured method (CiA 402 homing mode 6), or check an
    absolute encoder against its window."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.drivers import bringup
    from testbed.drivers.drive_setup import INCREMENTAL, homing_window

    cfg = load_or_fail(config)
    joints = [joint_name(joint)] if joint is not None else [d.joint for d in cfg.drives]
    incremental = [j for j in joints if cfg.drive_for(j).homing.mode in INCREMENTAL]
    if at is not None and len(incremental) != 1:
        fail("--at names one joint's angle: give the JOINT (an incremental axis)")
    offsets = {j: math.radians(at) for j in incremental} if at is not None else None
    bench = bench_or_fail(cfg, mock, can_log)
    start_bench(bench, require_homed=False, homing_offsets=offsets, enable=bool(incremental))
    out = []
    if incremental and not bringup.wait_enabled(bench.io):
        bench.close()
        fail("the drives did not enable within 1 s", code=1)
    results = {r.joint: r for r in bringup.home(bench.io, incremental)}
    m = bringup.fresh_sample(bench.io)
    bench.close()
    ok = True
    for j in joints:
        d = cfg.drive_for(j)
        k = JOINT_NAMES.index(j)
        if j in results:
            r = results[j]
            method = d.homing.method if d.homing.mode == "drive" else 37
            line = f"{j} (node {d.node_id}): homing {r.state} (method {method}), now at {math.degrees(r.angle):.3f}°"
            ok &= r.state == "done"
            out.append({"joint": j, "mode": d.homing.mode, "state": r.state, "angle_deg": math.degrees(r.angle),
                        "detail": r.detail})
        else:
            q = float(m.joints.position[k])
            lo, hi = homing_window(cfg, d)
            inside = lo <= q <= hi
            ok &= inside
            line = (f"{j} (node {d.node_id}): absolute encoder at {math.degrees(q):.3f}°, "
                    + ("inside" if inside else "OUTSIDE") + f" its window [{math.degrees(lo):.1f}°, "
                    f"{math.degrees(hi):.1f}°]")
            out.append({"joint": j, "mode": "absolute", "state": "inside" if inside else "outside",
                        "angle_deg": math.degrees(q)})
        console.print(line + (f": {results[j].detail}" if j in results and results[j].detail else ""),
                      highlight=False, markup=False, soft_wrap=True)
    write_json(json_path, {"joints": out})
    if not ok:
        raise typer.Exit(1)


# -- jog ------------------------------------------------------------------------------------------
@app.command("jog")
def jog(joint: str = typer.Argument(..., help="the joint to move"),
        torque: float = typer.Option(None, "--torque", help="N m at the joint, while the deadman is held"),
        position: float = typer.Option(None, "--position", help="deg to move by (CSP), while the deadman "
                                                                 "is held"),
        speed: float = typer.Option(10.0, "--speed", help="deg/s of a --position move"),
        for_s: float = typer.Option(None, "--for", help="s: the command stops after this (a deadman "
                                                        "without a terminal)"),
        config: Path = CONFIG, json_path: Path = JSON, mock: bool = MOCK, can_log: Path = CAN_LOG):
    """Move one joint by a torque or an angle, only while the deadman is held (the space bar, in a
    terminal) and at most --for seconds; the motion stops when either stops. Soft limits from the
    config, the drive-side limits (0x607D, 0x6080, 0x6072) active."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.drivers import bringup

    joint_name(joint)
    if (torque is None) == (position is None):
        fail("give --torque NM or --position DEG (one of them)")
    interactive = sys.stdin.isatty()
    if not interactive and for_s is None:
        fail("jog needs a deadman: run it in a terminal (hold the space bar) or give --for SECONDS")
    if speed <= 0:
        fail(f"--speed {speed}: must be > 0")
    cfg = load_or_fail(config)
    bench = bench_or_fail(cfg, mock, can_log, realtime=interactive or for_s is None, mock_homed=True)
    start_bench(bench, require_homed=position is not None)
    if not bringup.wait_enabled(bench.io):
        bench.close()
        fail("the drives did not enable within 1 s", code=1)
    t0 = bench.io.now()
    deadman = _deadman(interactive, t0, for_s)
    try:
        res = bringup.jog(bench.io, joint, deadman, torque=torque,
                          position=None if position is None else math.radians(position),
                          speed=math.radians(speed))
    finally:
        getattr(deadman, "close", lambda: None)()
        bench.close()
    lat = res.stop_latency
    console.print(f"{joint}: {res.reason}; moved {math.degrees(res.moved):+.3f}° (from {math.degrees(res.start):.3f}° "
                  f"to {math.degrees(res.end):.3f}°)"
                  + (f"; at rest {lat * 1e3:.0f} ms after the {'deadman' if res.reason == 'deadman' else 'stop'}"
                     if lat is not None else ""), highlight=False, soft_wrap=True)
    write_json(json_path, res.as_dict())
    if res.reason == "fault":
        raise typer.Exit(1)


def _deadman(interactive: bool, t0: float, for_s: float | None):
    # imported when the command runs: off the CLI's start-up path
    from testbed.drivers.bringup import ScriptedDeadman

    until = ScriptedDeadman(t0 + for_s if for_s is not None else math.inf)
    if not interactive:
        return until
    # imported when the command runs: off the CLI's start-up path
    from testbed.cli.keys import KeyDeadman

    err_console.print("hold the space bar to move; let go to stop", highlight=False)
    return KeyDeadman(until)
