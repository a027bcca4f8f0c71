"""A Monte Carlo campaign for people: the summary as a rich table, the PNG plots."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from testbed.campaigns.acceptance import (
    GRASP_HEADING_LIMIT_DEG,
    GRASP_LIMIT_M,
    LIMITS,
    PLACED_MIN_PCT,
    PLACEMENT_ANGLE_LIMIT_DEG,
    PLACEMENT_LIMIT_M,
    failure_reasons,
)
from testbed.campaigns.statistics import samples


def _fmt(v: float | None, digits: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def summary_table(summary: dict) -> Table:
    """The summary as a rich table (the same figures as summary.json)."""
    c = summary["campaign"]
    t = Table(title=f"{c['mode']} Monte Carlo: {summary['n']} of {summary['requested']} missions "
                    f"(random:{c['seed0']}..{c['seed0'] + c['n'] - 1}), model error ±{c['model_error']:.0%}")
    for col in ("figure", "p50", "p99", "max / min", "limit"):
        t.add_column(col)
    t.add_row("cases", ", ".join(f"{k} {v}" for k, v in summary["cases"].items()), "", "", "")
    t.add_row("outcomes", ", ".join(f"{k} {v}" for k, v in summary["outcomes"].items()), "", "", "")
    t.add_row("placed", f"{summary['placed']}/{summary['n']} = {summary['placed_pct']:.1f} %", "", "",
              f"≥ {PLACED_MIN_PCT:g} %")
    t.add_row("collisions / table violations", f"{summary['collisions']} / {summary['table_violations']}",
              "", "", "0 / 0")
    for lim in LIMITS:
        v = summary[lim.summary_key]
        t.add_row(escape(f"{lim.short} [{lim.unit}]"), _fmt(v["p50"]), _fmt(v["p99"]), _fmt(v["max"]),
                  f"p99 ≤ {lim.shown:g}")
    mc = summary["min_clearance_mm"]
    t.add_row(escape("min clearance [mm]"), "", f"p1 {_fmt(mc['p1'], 1)}", f"min {_fmt(mc['min'], 1)}", "")
    for label, key in (("gas used [N s]", "gas_Ns"), ("mission time [s]", "sim_time_s"),
                       ("wall time per run [s]", "wall_time_s")):
        t.add_row(escape(label), _fmt(summary[key]["p50"], 2), _fmt(summary[key]["p99"], 2), "", "")
    acc = summary["acceptance"]
    t.add_row("acceptance", Text("passed", style="green") if acc["passed"]
              else Text.assemble(("FAILED", "red"), ": " + ", ".join(acc["failed"])),
              "", "", "")
    t.add_row("failed runs", str(len(summary["failures"])), "", "", "")
    revisions = summary.get("revisions") or {}
    if len(revisions) > 1:
        t.add_row("[yellow]code revisions[/]", ", ".join(f"{k} {v}" for k, v in revisions.items()), "", "", "one")
    return t



def write_plots(results: list[dict], out: Path, boundary_layer_m: float | None = None) -> list[Path]:
    """PNG histograms (limits drawn) and the outcome bar chart; the files written."""
    from matplotlib.figure import Figure  # noqa: PLC0415  Agg canvas, no pyplot (as testbed.recording.report)

    s = samples(results)
    panels = {
        "grasp.png": [("grasp position error (worse end-effector)", "mm", np.array(s["grasp_m"]) * 1e3,
                       GRASP_LIMIT_M * 1e3),
                      ("grasp heading error", "°", s["grasp_heading_deg"], GRASP_HEADING_LIMIT_DEG)],
        "placement.png": [("placement position error", "mm", np.array(s["placement_m"]) * 1e3,
                           PLACEMENT_LIMIT_M * 1e3),
                          ("placement orientation error", "°", s["placement_deg"], PLACEMENT_ANGLE_LIMIT_DEG)],
        "clearance.png": [("minimum clearance before the grasp", "mm", np.array(s["clearance_m"]) * 1e3,
                           None if boundary_layer_m is None else boundary_layer_m * 1e3)],
        "gas.png": [("gas used", "N s", s["gas_Ns"], None)],
        "durations.png": [("mission time (simulated)", "s", s["sim_time_s"], None),
                          ("wall time per run", "s", s["wall_time_s"], None)],
    }
    written = []
    for fname, specs in panels.items():
        fig = Figure(figsize=(5.0 * len(specs), 3.6), dpi=100, layout="constrained")
        for i, (title, unit, values, limit) in enumerate(specs):
            ax = fig.add_subplot(1, len(specs), i + 1)
            _hist(ax, np.asarray(values, float), title, unit, limit)
        written.append(_save(fig, out / fname))
    fig = Figure(figsize=(6.0, 3.6), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    counts = Counter(str(r.get("outcome")) for r in results)
    failed = sum(bool(failure_reasons(r)) for r in results)
    labels, values = [*counts.keys(), "failed (any limit)"], [*counts.values(), failed]
    bars = ax.bar(labels, values, color=["#4caf50" if k == "placed" else "#e57373" for k in counts] + ["#9e9e9e"])
    ax.bar_label(bars)
    ax.set_ylabel("runs")
    ax.set_title(f"outcomes of {len(results)} runs")
    written.append(_save(fig, out / "outcomes.png"))
    return written


def _hist(ax, v: np.ndarray, title: str, unit: str, limit: float | None) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(unit)
    ax.set_ylabel("runs")
    if v.size:
        ax.hist(v, bins=min(30, max(5, v.size // 4)), color="#64b5f6", edgecolor="white")
        ax.set_xlim(left=min(0.0, float(v.min())))  # errors, gas and times from zero: the limit in scale
    else:
        ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes)
    if limit is not None:
        ax.axvline(limit, color="#d32f2f", linestyle="--", label=f"limit {limit:g} {unit}")
        ax.legend(fontsize=8)


def _save(fig, path: Path) -> Path:
    fig.savefig(path)
    return path
