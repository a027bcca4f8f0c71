"""A Monte Carlo campaign's figures (`summarize`: percentiles of the grasp and placement
errors, clearance, gas, times; the estimator's consistency over full-stack runs; the
failures and the acceptance), all from the runs' result lines."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import asdict

import numpy as np

from testbed.campaigns.acceptance import criteria, failure_reasons, grasp_error_m
from testbed.campaigns.campaign import Campaign


def percentiles(values: list[float], which: Iterable[str], scale: float = 1.0) -> dict[str, float | None]:
    """{p50: .., p99: .., max: .., min: ..} of values × scale (numpy's linear percentiles)."""
    v = np.asarray(values, float) * scale
    out: dict[str, float | None] = {}
    for w in which:
        if not v.size:
            out[w] = None
        elif w in ("max", "min"):
            out[w] = float(getattr(np, w)(v))
        else:
            out[w] = float(np.percentile(v, float(w[1:])))
    return out


def samples(results: list[dict]) -> dict[str, list[float]]:
    """Each figure's per-run samples, SI units (runs without the record left out)."""
    gr = [r for r in results if r.get("grasp")]
    pl = [r for r in results if r.get("placement")]
    return {
        "grasp_m": [grasp_error_m(r) for r in gr],
        "grasp_heading_deg": [math.degrees(r["grasp"]["heading_error_rad"]) for r in gr],
        "placement_m": [r["placement"]["position_error_m"] for r in pl],
        "placement_deg": [math.degrees(r["placement"]["orientation_error_rad"]) for r in pl],
        "clearance_m": [r["min_clearance_m"] for r in results if r.get("min_clearance_m") is not None],
        "gas_Ns": [r["fuel_Ns"] for r in results if r.get("fuel_Ns") is not None],
        "sim_time_s": [r["sim_time_s"] for r in results if r.get("sim_time_s") is not None],
        "wall_time_s": [r["wall_time_s"] for r in results if r.get("wall_time_s") is not None],
    }


def summarize(results: list[dict], campaign: Campaign, failure_files: dict[int, dict] | None = None) -> dict:
    """Campaign figures (mm, degrees, N s, s), the failures, and the campaign's acceptance.

    Grasp figures over the runs that grasped, placement over those that placed, clearance
    over those with a pre-grasp clearance; percentiles are numpy's (linear interpolation).
    `failure_files`: per seed, the saved scenario and its command (`write_failures`).
    """
    n = len(results)
    s = samples(results)
    outcomes = Counter(r.get("outcome") for r in results)
    placed_pct = 100.0 * outcomes.get("placed", 0) / n if n else 0.0
    summary = {
        "campaign": asdict(campaign), "n": n, "requested": campaign.n,
        "cases": {f"case{k}": sum(r.get("kind") == k for r in results) for k in (1, 2, 3, 4)},
        "outcomes": dict(sorted(outcomes.items(), key=lambda kv: str(kv[0]))),
        "placed": outcomes.get("placed", 0), "placed_pct": placed_pct,
        "collisions": sum(r.get("collisions", 0) for r in results),
        "table_violations": sum(r.get("table_violations", 0) for r in results),
        # The code behind the figures: more than one revision means a campaign resumed on other code.
        "revisions": dict(Counter(str(r.get("revision")) for r in results)),
        "grasp_error_mm": percentiles(s["grasp_m"], ("p50", "p99", "max"), 1e3),
        "grasp_heading_deg": percentiles(s["grasp_heading_deg"], ("p50", "p99", "max")),
        "placement_error_mm": percentiles(s["placement_m"], ("p50", "p99", "max"), 1e3),
        "placement_angle_deg": percentiles(s["placement_deg"], ("p50", "p99", "max")),
        "min_clearance_mm": percentiles(s["clearance_m"], ("p1", "min"), 1e3),
        "gas_Ns": percentiles(s["gas_Ns"], ("p50", "p99")),
        "sim_time_s": percentiles(s["sim_time_s"], ("p50", "p99")),
        "wall_time_s": percentiles(s["wall_time_s"], ("p50", "p99")),
    }
    est = estimation_summary(results)
    if est:
        summary["estimation"] = est
    summary["failures"] = [
        {"seed": r["seed"], "scenario": r.get("scenario"), "case": r.get("kind"), "outcome": r.get("outcome"),
         "reason": r.get("reason"), "why": failure_reasons(r)} | (failure_files or {}).get(r["seed"], {})
        for r in results if failure_reasons(r)]
    crit = criteria(summary, campaign.n)
    failed = [c["name"] for c in crit if not c["passed"]]
    summary["acceptance"] = {"passed": not failed, "failed": failed, "criteria": crit}
    return summary


def estimation_summary(results: list[dict]) -> dict | None:
    """Full-stack runs: the worst estimation error and the mean NEES/NIS over the runs."""
    ee = [r["estimation_error"] for r in results if r.get("estimation_error")]
    if not ee:
        return None
    nb = [r["estimation_consistency"]["base_pose_nees_mean"] for r in results
          if (r.get("estimation_consistency") or {}).get("base_pose_nees_mean") is not None]
    no = [r["estimation_consistency"]["object_pose_nees_mean"] for r in results
          if (r.get("estimation_consistency") or {}).get("object_pose_nees_mean") is not None]
    health = [r["estimator_health"] for r in results if r.get("estimator_health")]
    nis = {k: float(np.mean([h["nis_mean"][k] for h in health if h["nis_mean"].get(k) is not None]))
           for k in (health[0]["nis_mean"] if health else {})}
    return {"worst_base_position_rms_mm": max(e["base_position_rms_m"] for e in ee) * 1e3,
            "worst_base_attitude_rms_deg": math.degrees(max(e["base_attitude_rms_rad"] for e in ee)),
            "worst_grip_points_rms_mm": max(e.get("grip_points_rms_m") or 0.0 for e in ee) * 1e3,
            "base_pose_nees_mean": float(np.mean(nb)) if nb else None,
            "object_pose_nees_mean": float(np.mean(no)) if no else None,
            "nis_mean": nis, "nis_dof": health[0].get("nis_dof") if health else None,
            "diverged_runs": sum(bool(h.get("diverged")) for h in health)}

