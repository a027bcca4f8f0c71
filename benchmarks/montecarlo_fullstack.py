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
from scipy.stats import chi2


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
    ap.add_argument("--summarize", default=None, help="only print the summary of an earlier --out FILE")
    a = ap.parse_args()
    if a.summarize:
        with open(a.summarize) as f:
            _summary(json.load(f))
        return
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
    if a.out:
        with open(a.out, "w") as f:
            json.dump(results, f, indent=1, default=str)
    _summary(results)


def _summary(results: list[dict]) -> None:
    placed = [r for r in results if r["outcome"] == "placed"]
    print(f"placed {len(placed)}/{len(results)}; collisions {sum(r['collisions'] for r in results)}; "
          f"table violations {sum(r['table_violations'] for r in results)}")
    if placed:
        ge = [max(r["grasp"]["position_error_m"]) for r in placed]
        pe = [r["placement"]["position_error_m"] for r in placed]
        gh = [math.degrees(r["grasp"]["heading_error_rad"]) for r in placed]
        ph = [math.degrees(r["placement"]["orientation_error_rad"]) for r in placed]
        print(f"grasp error p50 {np.percentile(ge, 50) * 1e3:.2f} / max {max(ge) * 1e3:.2f} mm, heading max "
              f"{max(gh):.3f}°; placement p50 {np.percentile(pe, 50) * 1e3:.2f} / max {max(pe) * 1e3:.2f} mm, "
              f"orientation max {max(ph):.3f}°")
    ee = [r["estimation_error"] for r in results if r.get("estimation_error")]
    if ee:
        print(f"estimation error RMS, worst run: base {max(e['base_position_rms_m'] for e in ee) * 1e3:.3f} mm, "
              f"{math.degrees(max(e['base_attitude_rms_rad'] for e in ee)):.4f}°; grip points during the approach "
              f"{max(e['grip_points_rms_m'] or 0 for e in ee) * 1e3:.3f} mm")
    nb = [r["estimation_consistency"]["base_pose_nees_mean"] for r in results if r.get("estimation_consistency")]
    no = [r["estimation_consistency"]["object_pose_nees_mean"] for r in results
          if r.get("estimation_consistency") and r["estimation_consistency"]["object_pose_nees_mean"] is not None]
    nis = {k: np.mean([r["estimator_health"]["nis_mean"][k] for r in results if r.get("estimator_health")])
           for k in ("joints", "gyro", "vision_base", "vision_object")}
    # Each run's time-averaged NEES counted as one χ²(dof) sample: the 95 % interval of their
    # mean over N runs is χ²(dof·N)/N at 2.5 % and 97.5 %.
    lo, hi = chi2.ppf([0.025, 0.975], 3 * len(nb)) / len(nb)
    print(f"NEES mean over {len(nb)} runs (3 dof, 95 % interval {lo:.2f}-{hi:.2f}): base pose {np.mean(nb):.2f}, "
          f"object pose (until the grasp) {np.mean(no):.2f}")
    dof = {"joints": 8, "gyro": 1, "vision_base": 3, "vision_object": 3}
    print("NIS mean over runs: " + ", ".join(
        f"{k} {v:.2f} (dof {dof[k]}, interval {chi2.ppf(0.025, dof[k] * len(nb)) / len(nb):.2f}-"
        f"{chi2.ppf(0.975, dof[k] * len(nb)) / len(nb):.2f})" for k, v in nis.items()))
    print("not placed:", [r["name"] for r in results if r["outcome"] != "placed"])


if __name__ == "__main__":
    main()
