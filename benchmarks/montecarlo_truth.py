"""Monte Carlo of truth-state missions on `random:SEED` scenarios (issue 4 benchmark).

    .venv/bin/python benchmarks/montecarlo_truth.py --n 200 [--workers 2] [--model-error 0.1]

Runs on both cores, with a progress bar; prints the success rate, the
distributions of grasp and placement errors, clearance and gas, and the
real-time factor against a baseline measured in the same run (the mock's
physics stepped alone for the same simulated time, no controller).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from multiprocessing import Pool

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table


def _one(args: tuple[int, float, bool]) -> dict:
    seed, model_error, imperfections = args
    from testbed.config import default_config
    from testbed.scenario import load_scenario
    from testbed.sim import RunOptions, run_mission

    cfg = default_config()
    scen = load_scenario(f"random:{seed}", cfg)
    try:
        return run_mission(cfg, scen, RunOptions(seed=seed, io="truth", estimator="truth", imperfections=imperfections,
                                                 model_error=model_error))
    except Exception as e:  # a crash is a failure to report, not a reason to lose the run
        return {"seed": seed, "outcome": "exception", "reason": repr(e), "success": False}


def _physics_baseline(sim_time: float) -> float:
    """Wall seconds for the bare mock physics over `sim_time` simulated seconds."""
    from testbed.config import default_config
    from testbed.mocksim.imperfections import Imperfections
    from testbed.mocksim.plant import MockPlant
    from testbed.scenario import load_scenario

    cfg = default_config()
    scen = load_scenario("default", cfg)
    plant = MockPlant(cfg, seed=0, imperfections=Imperfections.none())
    plant.reset(scen.q0(), np.asarray(scen.object_pose, float))
    t0 = time.perf_counter()
    while plant.t < sim_time:
        plant.step(0.004)
    return time.perf_counter() - t0


def pct(v: list[float], p: float) -> float:
    return float(np.percentile(v, p)) if v else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--model-error", type=float, default=0.1)
    ap.add_argument("--ideal", action="store_true", help="mock imperfections off")
    ap.add_argument("--out", default=None, help="write all results as JSON lines")
    a = ap.parse_args()
    jobs = [(s, a.model_error, not a.ideal) for s in range(a.start, a.start + a.n)]
    results = []
    t0 = time.perf_counter()
    with Pool(a.workers) as pool, Progress() as prog:
        task = prog.add_task("missions", total=len(jobs))
        for r in pool.imap_unordered(_one, jobs):
            results.append(r)
            prog.advance(task)
    wall = time.perf_counter() - t0
    results.sort(key=lambda r: r["seed"])
    if a.out:
        with open(a.out, "w") as f:
            for r in results:
                f.write(json.dumps(r) + "\n")
    ok = [r for r in results if r.get("success")]
    grasp = [e for r in ok for e in r["grasp"]["position_error_m"]]
    head = [math.degrees(r["grasp"]["heading_error_rad"]) for r in ok]
    speed = [v for r in ok for v in r["grasp"]["contact_speed_mps"]]
    place = [r["placement"]["position_error_m"] for r in ok]
    place_a = [math.degrees(r["placement"]["orientation_error_rad"]) for r in ok]
    clear = [r["min_clearance_m"] for r in ok if r.get("min_clearance_m") is not None]
    fuel = [r["fuel_Ns"] for r in ok]
    rtf = [r["realtime_factor"] for r in results if r.get("realtime_factor")]
    sim_t = [r["sim_time_s"] for r in results if r.get("sim_time_s")]
    collisions = sum(r.get("collisions", 0) for r in results)
    table = sum(r.get("table_violations", 0) for r in results)
    c = Console()
    t = Table(title=f"truth-state Monte Carlo: {len(results)} missions, model error ±{a.model_error:.0%}")
    t.add_column("figure")
    t.add_column("p50")
    t.add_column("p99")
    t.add_column("max")
    t.add_row("placed", f"{len(ok)}/{len(results)} = {100 * len(ok) / max(len(results), 1):.1f} %", "", "")
    t.add_row("collisions / table violations", f"{collisions} / {table}", "", "")
    for name, v, scale, unit in (("grasp error", grasp, 1e3, "mm"), ("heading error", head, 1, "°"),
                                 ("contact speed", speed, 1e3, "mm/s"), ("placement error", place, 1e3, "mm"),
                                 ("placement angle", place_a, 1, "°"), ("min clearance", clear, 1e3, "mm"),
                                 ("gas", fuel, 1, "N s"), ("mission time", sim_t, 1, "s")):
        t.add_row(f"{name} [{unit}]", f"{pct(v, 50) * scale:.3f}", f"{pct(v, 99) * scale:.3f}",
                  f"{(max(v) if v else float('nan')) * scale:.3f}")
    base = _physics_baseline(60.0)
    t.add_row("real-time factor (per mission, one core)", f"{pct(rtf, 50):.1f}×", f"min {min(rtf or [0]):.1f}×",
              f"physics alone {60.0 / base:.0f}× → ratio {pct(rtf, 50) / (60.0 / base):.3f}")
    t.add_row("wall time", f"{wall:.1f} s on {a.workers} workers", "", "")
    c.print(t)
    for r in results:
        if not r.get("success"):
            c.print(f"FAILED seed {r['seed']}: {r['outcome']} — {r['reason']}")


if __name__ == "__main__":
    main()
