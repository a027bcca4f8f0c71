"""Telemetry and recording cost per control tick, and loopback latency.

    .venv/bin/python benchmarks/bench_telemetry.py [--ticks 5000] [--repeats 3]

Prints, each with a baseline measured in the same run and their ratio:

- publish cost per 250 Hz tick (µs): building the payloads of a tick from
  testbed.messages records and `Telemetry.publish` on every topic (rate limits
  as configured: state and friends at 50 Hz, health 1 Hz, phase on change), with
  a subscriber session on loopback taking them; baseline: the same building,
  rate limiting and JSON encoding with no zenoh (the ratio is zenoh's share);
- end-to-end latency publish -> subscriber (another session over loopback TCP),
  p50/p99 (µs), one sample in flight at a time; baseline: the same bytes sent one
  way through a plain loopback TCP socket pair (TCP_NODELAY);
- recording cost per tick (µs): every topic at the full loop rate plus 10 raw
  CAN frames per tick into an MCAP (lz4, 32 KiB chunks); baseline: building and
  encoding the same payloads and frames, no file.
Best of `repeats` for costs, so other load on the machine inflates only the spread.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from testbed.config import default_config
from testbed.control.laws import Setpoint
from testbed.json_payload import encode
from testbed.messages import (
    BaseWrench,
    GripperState,
    GyroMeasurement,
    JointCommand,
    JointMeasurement,
    JointMode,
    RobotState,
    ValveCommand,
    ValveState,
)
from testbed.recording.mcap_file import Recorder
from testbed.telemetry.keys import EVERY, ON_CHANGE, topic_rates
from testbed.telemetry.payloads import (
    can_frame_payload,
    commands_payload,
    errors_payload,
    grippers_payload,
    gyro_payload,
    health_payload,
    joints_payload,
    phase_payload,
    setpoint_payload,
    state_payload,
    valves_payload,
)
from testbed.telemetry.publisher import ChangeFilter, RateLimiter, Telemetry
from testbed.telemetry.session import free_port, loopback, open_session

CFG = default_config()
DT = 1.0 / CFG.rates.joint_loop
RNG = np.random.default_rng(8)


def tick_payloads(k: int) -> dict[str, dict]:
    t = k * DT
    q = RNG.standard_normal(7)
    return {
        "state": state_payload(RobotState(t, q, q * 0.1, q[:3], q[3:6], source="ekf")),
        "measurements/joints": joints_payload(JointMeasurement(t, q[:4], q[:4], q[:4])),
        "measurements/gyro": gyro_payload(GyroMeasurement(t, float(q[0]))),
        "measurements/valves": valves_payload(ValveState(t, 6e5, k & 0xFF)),
        "measurements/grippers": grippers_payload(GripperState(t, (False, False), (False, False))),
        "control/phase": phase_payload(t, "alignment" if k < 1000 else "acquisition", "translate"),
        "control/setpoint": setpoint_payload(t, Setpoint(joints=q[:4])),
        "control/commands": commands_payload(t, JointCommand(t, JointMode.TORQUE, q[:4]),
                                             BaseWrench(t, q[:2], float(q[2])),
                                             ValveCommand(t, np.abs(np.r_[q, q][:8]), 0.1)),
        "control/errors": errors_payload(t, {"centroid_m": float(q[0]), "theta0_rad": float(q[1])}),
        "health": health_payload(t, "runtime", "ok", loop_period_s=DT, loop_max_s=DT, overruns=0),
    }


def bench_publish(ticks: int, repeats: int) -> tuple[float, float]:
    port = free_port()
    node = open_session(CFG.zenoh.model_copy(update={"listen": [loopback(port)]}))
    sub_s = open_session(CFG.zenoh.model_copy(update={"listen": [], "connect": [loopback(port)]}))
    try:
        sub = sub_s.declare_subscriber("testbed/**")
        best_pub, best_base = float("inf"), float("inf")
        for _ in range(repeats):
            tel = Telemetry(node, CFG, node="bench")
            t0 = time.perf_counter()
            for k in range(ticks):
                for rel, p in tick_payloads(k).items():
                    tel.publish(rel, p)
            best_pub = min(best_pub, (time.perf_counter() - t0) / ticks)
            tel.close()
            # the same work without zenoh: same rate limits, encode what they admit
            limits = {rel: ChangeFilter() if r == ON_CHANGE else RateLimiter(float(r))
                      for rel, r in topic_rates(CFG).items() if r != EVERY}
            t0 = time.perf_counter()
            for k in range(ticks):
                for rel, p in tick_payloads(k).items():
                    lim = limits[rel]
                    if lim.admit(p) if isinstance(lim, ChangeFilter) else lim.admit(p["t"]):
                        encode(p)
            best_base = min(best_base, (time.perf_counter() - t0) / ticks)
            while sub.try_recv() is not None:  # drain
                pass
        return best_pub * 1e6, best_base * 1e6
    finally:
        sub_s.close()
        node.close()


def bench_latency(n: int) -> tuple[list[float], list[float]]:
    port = free_port()
    node = open_session(CFG.zenoh.model_copy(update={"listen": [loopback(port)]}))
    sub_s = open_session(CFG.zenoh.model_copy(update={"listen": [], "connect": [loopback(port)]}))
    try:
        sub = sub_s.declare_subscriber(f"testbed/{CFG.robot.name}/state")
        tel = Telemetry(node, CFG, node="bench", rates={"state": "every"})
        data = tick_payloads(0)["state"]
        # wait (bounded) until the subscription reached the publisher
        for _ in range(500):
            tel.publish("state", data)
            if sub.try_recv() is not None:
                break
            threading.Event().wait(0.01)
        lat = []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            tel.publish("state", data)
            sub.recv()
            lat.append((time.perf_counter_ns() - t0) / 1e3)
        tel.close()
    finally:
        sub_s.close()
        node.close()
    # baseline: the same bytes through a plain loopback TCP pair (echo-less one-way)
    payload = encode(data)
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    a = socket.create_connection(srv.getsockname())
    b, _ = srv.accept()
    for s in (a, b):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    base = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        a.sendall(payload)
        got = 0
        while got < len(payload):
            got += len(b.recv(65536))
        base.append((time.perf_counter_ns() - t0) / 1e3)
    for s in (a, b, srv):
        s.close()
    return lat, base


def bench_recording(ticks: int, repeats: int) -> tuple[float, float, int]:
    best_rec, best_base, size = float("inf"), float("inf"), 0
    frames = [bytes(RNG.integers(0, 256, 8, dtype=np.uint8)) for _ in range(10)]
    with tempfile.TemporaryDirectory() as d:
        for r in range(repeats):
            path = Path(d) / f"bench{r}.mcap"
            t0 = time.perf_counter()
            with Recorder(path) as rec:
                for k in range(ticks):
                    for rel, p in tick_payloads(k).items():
                        rec.write(rel, p)
                    for i, f in enumerate(frames):
                        rec.write_can_frame(k * DT, 0x180 + i, f)
            best_rec = min(best_rec, (time.perf_counter() - t0) / ticks)
            size = path.stat().st_size
            t0 = time.perf_counter()
            for k in range(ticks):
                for p in tick_payloads(k).values():
                    encode(p)
                for i, f in enumerate(frames):
                    encode(can_frame_payload(k * DT, 0x180 + i, f))
            best_base = min(best_base, (time.perf_counter() - t0) / ticks)
    return best_rec * 1e6, best_base * 1e6, size


def pct(x: list[float], q: float) -> float:
    return float(np.percentile(x, q))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--samples", type=int, default=2000)
    a = ap.parse_args()
    budget = DT * 1e6
    pub, base = bench_publish(a.ticks, a.repeats)
    print(f"publish per tick        {pub:8.1f} µs   baseline (same, no zenoh)         {base:8.1f} µs   "
          f"ratio {pub / base:5.2f}   ({100 * pub / budget:.1f} % of the {budget:.0f} µs tick)")
    lat, lbase = bench_latency(a.samples)
    print(f"latency to subscriber   p50 {pct(lat, 50):7.1f} µs  p99 {pct(lat, 99):7.1f} µs   "
          f"baseline (raw loopback TCP) p50 {pct(lbase, 50):6.1f} µs  p99 {pct(lbase, 99):6.1f} µs   "
          f"ratio p50 {statistics.median(lat) / statistics.median(lbase):5.1f}")
    rec, rbase, size = bench_recording(a.ticks, a.repeats)
    print(f"recording per tick      {rec:8.1f} µs   baseline (same, no file)          {rbase:8.1f} µs   "
          f"ratio {rec / rbase:5.2f}   ({100 * rec / budget:.1f} % of the tick; "
          f"{size / a.ticks:.0f} B/tick on disk, lz4)")


if __name__ == "__main__":
    main()
