"""Recording and replay of a full-stack mock mission: size, cost, replay speeds.

    .venv/bin/python benchmarks/bench_replay.py [--minutes 3] [--speed 50] [--keep FILE]

Runs the default scenario (full stack: mock devices on the CAN bus, rendered camera, vision,
EKF) for `--minutes` of run time (max_time; the mission may end earlier), twice: once
recording its MCAP, once not (the baseline); then replays the recording. Prints one table:

- file size (MB) and MB per minute of run time;
- recording cost per 250 Hz tick: (wall of the recorded run − wall of the baseline run) /
  ticks, in µs and as a ratio of the two walls; the same with process CPU time, which other
  load on the machine inflates less; and the time spent inside the tap and the recorder,
  timed in the recorded run (wall and thread CPU time; the timers add ~1 µs a call, ~20 calls a tick);
- closed-loop replay (`testbed.recording.replay.replay`): wall time, speed (run time / wall) and its
  ratio to the original run's wall;
- `republish` at `--speed` to a subscriber session on loopback: the time to open and scan the
  file (start-up), the paced wall time against the ideal run_time / speed (the issue's target:
  ≤ 4 s plus start-up for a 3-minute run at 50×), and messages received / sent.
No asserts: the figures are for the report.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

from testbed.config import default_config
from testbed.mission.result import MissionResult
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.recording import run_tap
from testbed.recording.mcap_file import read_recording
from testbed.recording.replay import replay, republish
from testbed.telemetry.keys import key
from testbed.telemetry.session import free_port, loopback, open_session

WAIT = 10.0  # s, bound of the subscriber's connection and of the last samples' arrival


def timed_run(cfg, scen, max_time: float, record: str | None) -> tuple[MissionResult, float, float]:
    """(result, wall s, process CPU s) of one mission."""
    w0, c0 = time.perf_counter(), time.process_time()
    res = run_mission(cfg, scen, RunOptions(seed=scen.seed or 0, max_time=max_time, record=record))
    return res, time.perf_counter() - w0, time.process_time() - c0


# The tap's entry points (none calls another), timed during the recorded run: the recording's
# cost measured inside the run, which other load on the machine blurs less than the
# difference of two runs' walls.
TAP_METHODS = ((run_tap.RunTap, ("on_measurements", "on_vision_result", "on_tick_end", "on_supervisor",
                                 "finish")),
               (run_tap._CanTap, ("on_message_received",)))


@contextmanager
def timing_the_tap():
    """Yields [wall s, thread CPU s] spent in the tap's entry points while the block runs."""
    spent = [0.0, 0.0]
    saved = []

    def timed(f):
        def wrapper(*args, **kwargs):
            w0, c0 = time.perf_counter(), time.thread_time()
            try:
                return f(*args, **kwargs)
            finally:
                spent[0] += time.perf_counter() - w0
                spent[1] += time.thread_time() - c0
        return wrapper

    for cls, names in TAP_METHODS:
        for n in names:
            saved.append((cls, n, getattr(cls, n)))
            setattr(cls, n, timed(getattr(cls, n)))
    try:
        yield spent
    finally:
        for cls, n, f in saved:
            setattr(cls, n, f)


def timed_republish(cfg, path: Path, speed: float) -> dict:
    """Republish to a subscriber on another loopback session; counts what arrived."""
    robot = cfg.robot.name
    port = free_port()
    node = cfg.zenoh.model_copy(update={"listen": [loopback(port)], "connect": []})
    viewer = cfg.zenoh.model_copy(update={"listen": [], "connect": [loopback(port)]})
    pub, sub = open_session(node, log=lambda line: None), open_session(viewer, log=lambda line: None)
    got = [0]
    probe = threading.Event()

    def on_sample(s) -> None:
        if str(s.key_expr).endswith("/probe"):
            probe.set()
        else:
            got[0] += 1

    try:
        subscriber = sub.declare_subscriber(key(robot, "**"), on_sample)
        deadline = time.monotonic() + WAIT
        while not probe.is_set() and time.monotonic() < deadline:  # connected, subscription known
            pub.put(key(robot, "probe"), b"{}")
            probe.wait(0.02)
        t0 = time.perf_counter()
        doc = republish(path, pub, speed)
        total = time.perf_counter() - t0
        deadline = time.monotonic() + WAIT
        while got[0] < doc["messages"] and time.monotonic() < deadline:
            threading.Event().wait(0.01)
        subscriber.undeclare()
    finally:
        pub.close()
        sub.close()
    return doc | {"total_s": total, "received": got[0]}


def measure(minutes: float = 3.0, speed: float = 50.0, keep: Path | None = None,
            log: Callable[[str], None] = lambda line: print(line, flush=True)) -> dict:
    """The recorded and the baseline run, the file, the closed-loop replay and the republish."""
    cfg = default_config()
    scen = load_scenario("default", cfg)
    max_time = 60.0 * minutes
    with tempfile.TemporaryDirectory() as tmp:
        path = keep if keep is not None else Path(tmp) / "bench_replay.mcap"
        log(f"mission 'default', {minutes:g} min of run time: recorded run ...")
        with timing_the_tap() as spent:
            res, wall_rec, cpu_rec = timed_run(cfg, scen, max_time, str(path))
        log("baseline run (no recording) ...")
        res0, wall_0, cpu_0 = timed_run(cfg, scen, max_time, None)
        size = os.path.getsize(path)

        w0 = time.perf_counter()
        rec = read_recording(path)
        scan = time.perf_counter() - w0
        ticks = rec.counts.get("control/commands", 0)
        n_msgs = sum(rec.counts.values())
        log("closed-loop replay ...")
        rep = replay(path)
        log(f"republish at {speed:g}× ...")
        rp = timed_republish(cfg, path, speed)
    return {"cfg": cfg, "res": res, "wall_rec": wall_rec, "cpu_rec": cpu_rec, "spent": spent, "res0": res0,
            "wall_0": wall_0, "cpu_0": cpu_0, "size": size, "scan": scan, "ticks": ticks, "n_msgs": n_msgs,
            "rep": rep, "rp": rp}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=3.0, help="run time of the mission (max_time), minutes")
    ap.add_argument("--speed", type=float, default=50.0, help="republishing speed (× real time)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the recording here (.mcap)")
    a = ap.parse_args()
    m = measure(a.minutes, a.speed, a.keep)
    cfg, res, res0, rep, rp, spent = m["cfg"], m["res"], m["res0"], m["rep"], m["rp"], m["spent"]
    wall_rec, cpu_rec, wall_0, cpu_0 = m["wall_rec"], m["cpu_rec"], m["wall_0"], m["cpu_0"]
    size, scan, ticks, n_msgs = m["size"], m["scan"], m["ticks"], m["n_msgs"]

    run_t = res.sim_time_s
    minutes = run_t / 60.0
    ideal = run_t / a.speed
    rows = [
        ("mission", f"{res.outcome} — {res.reason}; {run_t:.1f} s of run time, {ticks} ticks, "
                    f"{n_msgs} messages (baseline run: {res0.outcome}, {res0.sim_time_s:.1f} s)"),
        ("file size", f"{size / 1e6:.2f} MB = {size / 1e6 / minutes:.2f} MB per minute of run time"),
        ("run wall: recorded / baseline", f"{wall_rec:.2f} s / {wall_0:.2f} s (ratio {wall_rec / wall_0:.3f})"),
        ("recording cost per tick (wall)", f"{(wall_rec - wall_0) / ticks * 1e6:.1f} µs "
                                           f"(of a {1e6 / cfg.rates.joint_loop:.0f} µs tick period)"),
        ("run CPU: recorded / baseline", f"{cpu_rec:.2f} s / {cpu_0:.2f} s (ratio {cpu_rec / cpu_0:.3f})"),
        ("recording cost per tick (CPU)", f"{(cpu_rec - cpu_0) / ticks * 1e6:.1f} µs"),
        ("recording cost per tick (in the tap)", f"{spent[0] / ticks * 1e6:.1f} µs wall, {spent[1] / ticks * 1e6:.1f} "
                                                 f"µs CPU = {spent[1] / cpu_rec:.1%} of the run's CPU (tap + "
                                                 "recorder, timed inside the recorded run)"),
        ("closed-loop replay", f"{rep.wall_time_s:.2f} s wall, {rep.sim_time_s / rep.wall_time_s:.1f}× real time; "
                               f"{rep.wall_time_s / wall_rec:.3f} of the recorded run's wall; "
                               f"identical: {rep.identical} ({rep.differing_ticks} differing ticks)"),
        ("open + scan the file (start-up)", f"{scan:.3f} s ({n_msgs / scan / 1e3:.0f} k messages/s)"),
        (f"republish at {a.speed:g}×", f"{rp['wall_s']:.2f} s paced (ideal {ideal:.2f} s, ratio "
                                       f"{rp['wall_s'] / ideal:.2f}); {rp['total_s']:.2f} s with start-up; "
                                       f"{rp['messages'] / rp['wall_s'] / 1e3:.1f} k messages/s"),
        ("republish: received / sent", f"{rp['received']} / {rp['messages']} messages on {rp['topics']} topics"),
    ]
    if a.minutes == 3 and a.speed == 50:
        rows.append(("issue target (3 min at 50×)", f"≤ 4 s + start-up: {rp['wall_s']:.2f} s + {scan:.2f} s"))
    width = max(len(r[0]) for r in rows)
    print()
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


if __name__ == "__main__":
    main()
