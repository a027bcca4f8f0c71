"""Full-stack missions (issue 7): case1-case4 and random:0..N-1 on both cores, with every mock
imperfection and ±10 % model error; a table of outcomes, grasp/placement errors, estimation
errors and wall time, and the failures' scenario names (they reproduce with `testbed sim -s`).

    .venv/bin/python benchmarks/montecarlo_fullstack.py [--random 20] [--workers 2] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import math
from multiprocessing import Pool

import numpy as np


def _one(name: str) -> dict:
    from testbed.config import default_config
    from testbed.scenario import load_scenario
    from testbed.sim import RunOptions, run_mission

    cfg = default_config()
    scen = load_scenario(name, cfg)
    r = run_mission(cfg, scen, RunOptions(seed=scen.seed or 0, model_error=0.1))
    r["name"] = name
    return r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--random", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    names = ["case1", "case2", "case3", "case4"] + [f"random:{s}" for s in range(a.random)]
    with Pool(a.workers) as pool:
        results = []
        for r in pool.imap_unordered(_one, names):
            results.append(r)
            g, p, e = r["grasp"], r["placement"], r["estimation_error"] or {}
            print(f"{r['name']:10s} {r['outcome']:9s} {r['reason']:24s} "
                  f"grasp {max(g['position_error_m']) * 1e3 if g else math.nan:5.2f} mm "
                  f"place {p['position_error_m'] * 1e3 if p else math.nan:5.2f} mm "
                  f"est base {e.get('base_position_rms_m', math.nan) * 1e3:5.3f} mm "
                  f"grip {(e.get('grip_points_rms_m') or math.nan) * 1e3:5.3f} mm "
                  f"coll {r['collisions']} table {r['table_violations']} wall {r['wall_time_s']:5.0f} s", flush=True)
    placed = [r for r in results if r["outcome"] == "placed"]
    print(f"placed {len(placed)}/{len(results)}; collisions {sum(r['collisions'] for r in results)}; "
          f"table violations {sum(r['table_violations'] for r in results)}")
    if placed:
        ge = [max(r["grasp"]["position_error_m"]) for r in placed]
        pe = [r["placement"]["position_error_m"] for r in placed]
        print(f"grasp error p50 {np.percentile(ge, 50) * 1e3:.2f} / max {max(ge) * 1e3:.2f} mm; "
              f"placement p50 {np.percentile(pe, 50) * 1e3:.2f} / max {max(pe) * 1e3:.2f} mm")
    nb = [r["estimation_consistency"]["base_pose_nees_mean"] for r in results if r.get("estimation_consistency")]
    no = [r["estimation_consistency"]["object_pose_nees_mean"] for r in results
          if r.get("estimation_consistency") and r["estimation_consistency"]["object_pose_nees_mean"] is not None]
    nis = {k: np.mean([r["estimator_health"]["nis_mean"][k] for r in results if r.get("estimator_health")])
           for k in ("joints", "gyro", "vision_base", "vision_object")}
    print(f"NEES mean over runs (3 dof): base pose {np.mean(nb):.2f}, object pose {np.mean(no):.2f}; "
          f"NIS mean: " + ", ".join(f"{k} {v:.2f}" for k, v in nis.items()) + " (dof: joints 8, gyro 1, vision 3)")
    print("not placed:", [r["name"] for r in results if r["outcome"] != "placed"])
    if a.out:
        with open(a.out, "w") as f:
            json.dump(results, f, indent=1, default=str)


if __name__ == "__main__":
    main()
