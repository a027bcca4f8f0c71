"""Full-stack missions on `random:SEED` for SEED in 0..N-1, on both cores, with every mock imperfection
and ±10 % model error.

    .venv/bin/python benchmarks/montecarlo_fullstack.py [--n 20] [--workers 2] [--out DIR] [--resume]
    .venv/bin/python benchmarks/montecarlo_fullstack.py --summarize DIR

A thin wrapper of `testbed montecarlo --full-stack` (testbed.campaigns.montecarlo): the same campaign,
outputs and table, plus the estimator's consistency against its χ² intervals.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console
from scipy.stats import chi2

from testbed.campaigns.montecarlo import RESULTS, Campaign, finish, read_results, run_campaign, summary_table


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--model-error", type=float, default=0.1)
    ap.add_argument("--out", default="runs/montecarlo-full-stack", help="output folder")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--summarize", default=None, help="only summarize the results.jsonl of an earlier DIR")
    a = ap.parse_args()
    out = Path(a.summarize or a.out)
    campaign = Campaign(n=a.n, mode="full-stack", model_error=a.model_error)
    if a.summarize:
        results = sorted(read_results(out / RESULTS), key=lambda r: r["seed"])
        campaign = Campaign(n=len(results), mode="full-stack", seed0=results[0]["seed"] if results else 0,
                            model_error=a.model_error)
    else:
        results = run_campaign(campaign, out, resume=a.resume, workers=a.workers)
    summary = finish(results, campaign, out)
    c = Console()
    c.print(summary_table(summary))
    est = summary.get("estimation")
    if not est:
        return
    n = len(results)
    c.print(f"estimation error RMS, worst run: base {est['worst_base_position_rms_mm']:.3f} mm, "
            f"{est['worst_base_attitude_rms_deg']:.4f}°; grip points during the approach "
            f"{est['worst_grip_points_rms_mm']:.3f} mm; diverged runs {est['diverged_runs']}")
    # The widest interval: each run's time-averaged NEES counted as one χ²(dof) sample, so the
    # 95 % interval of their mean over N runs is χ²(dof·N)/N at 2.5 % and 97.5 %. A run holds more
    # than one independent sample (how many, its ticks' correlation decides), so the true
    # interval is narrower: a mean outside this one is inconsistent for certain, one inside may not be.
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    c.print(f"NEES mean over {n} runs (3 dof, 95 % interval {lo:.2f}-{hi:.2f}): base pose "
            f"{est['base_pose_nees_mean']:.2f}, object pose (until the grasp) {est['object_pose_nees_mean']:.2f}")
    dof = est["nis_dof"] or {}
    c.print("NIS mean over runs: " + ", ".join(
        f"{k} {v:.2f}" + (f" (dof {dof[k]:.3g}, interval {chi2.ppf(0.025, dof[k] * n) / n:.2f}-"
                          f"{chi2.ppf(0.975, dof[k] * n) / n:.2f})" if k in dof else "")
        for k, v in est["nis_mean"].items()))


if __name__ == "__main__":
    main()
