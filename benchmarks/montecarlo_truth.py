"""Monte Carlo of truth-state missions on `random:SEED` scenarios.

    .venv/bin/python benchmarks/montecarlo_truth.py --n 200 [--workers 2] [--model-error 0.1] [--out DIR]

A thin wrapper of `testbed montecarlo --truth` (testbed.campaigns.montecarlo): the same campaign,
outputs and table, plus the real-time factor against a baseline measured in the same
run (the mock's physics stepped alone for the same simulated time, no controller).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from rich.console import Console

from testbed.campaigns.montecarlo import Campaign, finish, run_campaign, summary_table


def _physics_baseline(sim_time: float) -> float:
    """Wall seconds for the bare mock physics over `sim_time` simulated seconds."""
    from testbed.config import default_config
    from testbed.mission.scenario import load_scenario
    from testbed.mocksim.imperfections import Imperfections
    from testbed.mocksim.plant import MockPlant

    cfg = default_config()
    scen = load_scenario("default", cfg)
    plant = MockPlant(cfg, seed=0, imperfections=Imperfections.none())
    plant.reset(scen.q0(), np.asarray(scen.object_pose, float))
    t0 = time.perf_counter()
    while plant.t < sim_time:
        plant.step(0.004)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--start", type=int, default=0, help="first seed")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--model-error", type=float, default=0.1)
    ap.add_argument("--out", default="runs/montecarlo-truth", help="output folder (results.jsonl, summary, plots)")
    ap.add_argument("--resume", action="store_true")
    a = ap.parse_args()
    campaign = Campaign(n=a.n, mode="truth", seed0=a.start, model_error=a.model_error)
    t0 = time.perf_counter()
    results = run_campaign(campaign, Path(a.out), resume=a.resume, workers=a.workers)
    wall = time.perf_counter() - t0
    summary = finish(results, campaign, Path(a.out))
    c = Console()
    c.print(summary_table(summary))
    rtf = [r["realtime_factor"] for r in results if r.get("realtime_factor")]
    base = 60.0 / _physics_baseline(60.0)
    c.print(f"real-time factor per mission (one core): p50 {np.percentile(rtf, 50):.1f}×, min {min(rtf):.1f}×; "
            f"physics alone {base:.0f}× → ratio {np.percentile(rtf, 50) / base:.3f}; campaign wall time "
            f"{wall:.1f} s on {a.workers} workers")


if __name__ == "__main__":
    main()
