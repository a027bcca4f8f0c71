"""The real-time loop's tick on the full stack (issue 7): p50/p99 of the controller's work per
250 Hz tick (CAN poll, estimator, supervisor 1 in 5, computed torque, safety, allocation and
commands out; not the mock and not the vision pipeline, which on hardware runs in its own
thread), deadline overruns (tick > 4 ms), and the full-stack real-time factor; the
truth-state loop in the same run is the baseline.

    .venv/bin/python benchmarks/bench_loop.py [--seconds 60] [--scenario default]
"""

from __future__ import annotations

import argparse

from testbed.config import default_config
from testbed.scenario import load_scenario
from testbed.sim import RunOptions, run_mission


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--scenario", default="default")
    a = ap.parse_args()
    cfg = default_config()
    scen = load_scenario(a.scenario, cfg)
    rows = {}
    for name, opts in (("full stack (bus, camera, vision, EKF)", RunOptions(seed=1, max_time=a.seconds)),
                       ("truth state, direct calls (baseline)", RunOptions(seed=1, io="truth", estimator="truth",
                                                                            max_time=a.seconds))):
        r = run_mission(cfg, scen, opts)
        rows[name] = r
        tm = r["timing"]
        print(f"{name:40s} tick p50 {tm['p50_s'] * 1e3:6.3f} ms  p99 {tm['p99_s'] * 1e3:6.3f} ms  "
              f"max {tm['max_s'] * 1e3:6.2f} ms  overruns {tm['overruns_total']} of {tm['count']}  "
              f"real-time factor {r['realtime_factor']:.2f}x")
    full, base = rows.values()
    print(f"ratio full/baseline: tick p99 {full['timing']['p99_s'] / base['timing']['p99_s']:.2f}, "
          f"real-time factor {full['realtime_factor'] / base['realtime_factor']:.3f}")


if __name__ == "__main__":
    main()
