"""The real-time loop on the full stack: per 250 Hz tick, the estimator (bus poll and
EKF), control (supervisor 1 tick in 5, computed torque), safety and actuation (allocation,
modulation, frames out), p50/p99, with the estimator+control+safety sum; deadline overruns
(tick > 4 ms) over full missions back to back until `--minutes` of loop time; and the
full-stack real-time factor. Not timed: the mock and the vision pipeline (a thread on
hardware, run between ticks on the mock). Baseline in the same run: the truth-state loop
(direct calls, no bus, no estimator) on the first mission.

    .venv/bin/python benchmarks/bench_loop.py [--minutes 10]
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from testbed.config import default_config
from testbed.mission.result import MissionResult
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission


def _line(name: str, r: MissionResult) -> str:
    tm = r.timing
    st = tm["stages"]
    parts = "  ".join(f"{k} {v['p50_s'] * 1e3:.3f}/{v['p99_s'] * 1e3:.3f}" for k, v in st.items())
    return (f"{name:22s} {r.outcome:8s} ticks {tm['count']:6d}  tick p50/p99 {tm['p50_s'] * 1e3:.3f}/"
            f"{tm['p99_s'] * 1e3:.3f} ms  overruns {tm['overruns_total']}  RTF {r.realtime_factor:.2f}x\n"
            f"{'':22s} stages p50/p99 ms: {parts}")


def measure(minutes: float = 10.0, max_time: float | None = None,
            on_run: Callable[[str, MissionResult], None] | None = None) -> dict:
    """Full-stack missions back to back until `minutes` of loop time, then the truth-loop
    baseline on the default scenario; `max_time` (s) caps each mission (None: RunOptions')."""
    cfg = default_config()
    cap = {} if max_time is None else {"max_time": max_time}
    names = ["default"] + [f"random:{s}" for s in range(100)]
    total, overruns, ticks, runs = 0.0, 0, 0, []
    for name in names:
        scen = load_scenario(name, cfg)
        r = run_mission(cfg, scen, RunOptions(seed=scen.seed or 0, **cap))
        runs.append((name, r))
        if on_run is not None:
            on_run(name, r)
        total += r.sim_time_s
        overruns += r.timing["overruns_total"]
        ticks += r.timing["count"]
        if total >= 60 * minutes:
            break
    scen = load_scenario("default", cfg)
    base = run_mission(cfg, scen, RunOptions(seed=0, io="truth", estimator="truth", **cap))
    return {"runs": runs, "baseline": base, "loop_s": total, "overruns": overruns, "ticks": ticks}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    a = ap.parse_args()
    m = measure(a.minutes, on_run=lambda name, r: print(_line(name, r), flush=True))
    base, total = m["baseline"], m["loop_s"]
    print(_line("baseline: truth loop", base))
    f = m["runs"][0][1]
    print(f"{len(m['runs'])} full-stack missions, {total / 60:.1f} min of loop time, {m['ticks']} ticks: "
          f"{m['overruns']} overruns")
    print(f"ratio full/baseline (default mission): tick p99 {f.timing['p99_s'] / base.timing['p99_s']:.2f}, "
          f"real-time factor {f.realtime_factor / base.realtime_factor:.3f}")


if __name__ == "__main__":
    main()
