"""The machine's own wake-up latency, as cyclictest measures it: the floor under any loop's overruns.

    .venv/bin/python benchmarks/latency_probe.py [--minutes 60] [--period-ms 1] [--cpu 1]
                                                 [--rt-priority 20] [--out FILE]

A thread that does nothing but sleep to absolute deadlines every `--period-ms` (SCHED_FIFO at
`--rt-priority`, pinned to `--cpu`) and records how late it wakes. A loop whose work is zero
still misses a 4 ms deadline whenever the machine wakes it more than 4 ms late. So the count of
wake-ups later than the joint tick (4 ms) is the number of overruns this machine imposes on the
controller, whatever its code does. On a virtual machine the hypervisor's steal time (the
`steal` column of /proc/stat, reported here) is one source. Run it beside the soak, on the
other core.

Prints the lateness p50 / p99 / p99.9 / max and the counts over 1 ms and over the tick; writes
`--out` (default benchmarks/latency_probe.json). Exit 0.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
from testbed.config import default_config  # noqa: E402
from testbed.loop.realtime import request_realtime  # noqa: E402


def steal_jiffies() -> int | None:
    """The machine's steal time so far (USER_HZ ticks, the 8th value of /proc/stat's cpu line)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8])
    except (OSError, IndexError, ValueError):
        return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--period-ms", type=float, default=1.0)
    ap.add_argument("--cpu", type=int, default=None, help="pin to this CPU (default: leave the affinity)")
    ap.add_argument("--rt-priority", type=int, default=20)
    ap.add_argument("--out", type=Path, default=HERE / "latency_probe.json")
    a = ap.parse_args()
    if a.cpu is not None:
        os.sched_setaffinity(0, {a.cpu})
    grant = request_realtime(a.rt_priority)
    tick = 1.0 / default_config().rates.joint_loop
    period_ns = int(a.period_ms * 1e6)
    n = int(a.minutes * 60e3 / a.period_ms)
    late = np.empty(n, np.int64)
    steal0, wall0 = steal_jiffies(), time.monotonic()
    deadline = time.monotonic_ns() + period_ns
    for i in range(n):
        left = deadline - time.monotonic_ns()
        if left > 0:
            time.sleep(left * 1e-9)
        late[i] = time.monotonic_ns() - deadline
        deadline += period_ns
        if late[i] > period_ns:  # do not try to catch up with a burst: the next deadline from now
            deadline = time.monotonic_ns() + period_ns
    steal1, wall = steal_jiffies(), time.monotonic() - wall0
    ms = late / 1e6
    doc = {"minutes": a.minutes, "period_ms": a.period_ms, "cpu": a.cpu, "scheduler": grant.describe(),
           "wakeups": n, "wall_s": wall,
           "late_ms": {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                       "p99_9": float(np.percentile(ms, 99.9)), "max": float(ms.max())},
           "over_1ms": int((ms > 1.0).sum()), "over_tick": int((ms > tick * 1e3).sum()), "tick_ms": tick * 1e3,
           "steal_s": None if steal0 is None or steal1 is None else (steal1 - steal0) / os.sysconf("SC_CLK_TCK")}
    print(f"latency probe: {n} wake-ups every {a.period_ms:g} ms over {wall:.0f} s ({grant.describe()}, "
          f"cpu {a.cpu if a.cpu is not None else 'any'})")
    lm = doc["late_ms"]
    print(f"  late p50 {lm['p50']:.3f} / p99 {lm['p99']:.3f} / p99.9 {lm['p99_9']:.3f} / max {lm['max']:.2f} ms")
    print(f"  later than 1 ms: {doc['over_1ms']}; later than the {tick * 1e3:g} ms tick: {doc['over_tick']}; "
          f"machine steal time {doc['steal_s'] if doc['steal_s'] is not None else '—'} s")
    a.out.write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
