"""A Monte Carlo campaign's limits: per run (a run beyond any is a failure, `failure_reasons`)
and over the campaign (`criteria`: the placed rate, no contact, the p99 of each per-run limit).

Each per-run limit is one `Limit`: the figure it bounds, read from the run's grasp or
placement record, in the unit its bound is given in; the failure reason, the summary's
criterion and the summary table's row are all made from it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

GRASP_LIMIT_M = 3e-3
GRASP_HEADING_LIMIT_DEG = 0.5
PLACEMENT_LIMIT_M = 5e-3
PLACEMENT_ANGLE_LIMIT_DEG = 1.0
PLACED_MIN_PCT = 99.0


def grasp_error_m(r: dict) -> float | None:
    """The worse of the two end-effectors' grasp position errors (m), None without a grasp."""
    g = r.get("grasp")
    return None if not g else float(max(g["position_error_m"]))


@dataclass(frozen=True)
class Limit:
    """One per-run limit: `value(run)` ≤ `bound` (both in the bound's unit) for a run with the record."""

    record: str  # the result's record it reads: "grasp" or "placement"
    reason: str  # the figure in a failure reason
    short: str  # in the criterion ("<short> p99") and the summary table ("<short> [unit]")
    summary_key: str  # the figure's percentiles in summary.json
    bound: float
    value: Callable[[dict], float]
    scale: float  # to the unit shown
    unit: str  # shown: "mm", "°"
    digits: int  # decimals of the value in a failure reason

    @property
    def shown(self) -> float:
        """The bound in the unit shown."""
        return self.bound * self.scale

    def exceeded(self, r: dict) -> str | None:
        """The failure reason when run `r` is beyond the bound, else None."""
        v = self.value(r)
        if not v > self.bound:
            return None
        sp = " " if self.unit.isalpha() else ""  # 2.00 mm, 0.500°
        return f"{self.reason} {v * self.scale:.{self.digits}f}{sp}{self.unit} > {self.shown:g}{sp}{self.unit}"


LIMITS = (
    Limit("grasp", "grasp error", "grasp error", "grasp_error_mm", GRASP_LIMIT_M, grasp_error_m, 1e3, "mm", 2),
    Limit("grasp", "grasp heading error", "grasp heading", "grasp_heading_deg", GRASP_HEADING_LIMIT_DEG,
          lambda r: math.degrees(r["grasp"]["heading_error_rad"]), 1.0, "°", 3),
    Limit("placement", "placement error", "placement error", "placement_error_mm", PLACEMENT_LIMIT_M,
          lambda r: r["placement"]["position_error_m"], 1e3, "mm", 2),
    Limit("placement", "placement angle error", "placement angle", "placement_angle_deg", PLACEMENT_ANGLE_LIMIT_DEG,
          lambda r: math.degrees(r["placement"]["orientation_error_rad"]), 1.0, "°", 3),
)


def failure_reasons(r: dict) -> list[str]:
    """Why a run counts as failed (the campaign's limits); empty for a good run. `r` is the
    run's result line (results.jsonl), as every function here reads it."""
    why = []
    if r.get("outcome") != "placed":
        why.append(f"outcome {r.get('outcome')}: {r.get('reason')}")
    for record in ("grasp", "placement"):
        if r.get(record):
            why += [m for lim in LIMITS if lim.record == record and (m := lim.exceeded(r))]
        elif r.get("outcome") == "placed":
            why.append(f"placed without a {record} record")
    if r.get("collisions", 0):
        why.append(f"{r['collisions']} collision(s)")
    if r.get("table_violations", 0):
        why.append(f"{r['table_violations']} table violation(s)")
    return why


def criterion(name: str, value: float | None, limit: float, unit: str, at_least: bool = False) -> dict:
    ok = value is not None and (value >= limit if at_least else value <= limit)
    return {"name": name, "value": value, "limit": limit, "unit": unit, "rule": ">=" if at_least else "<=",
            "passed": bool(ok)}


def criteria(summary: dict, requested: int) -> list[dict]:
    """The campaign's acceptance criteria from its summary's figures (`requested` runs asked for)."""
    crit = [
        criterion("placed", summary["placed_pct"], PLACED_MIN_PCT, "%", at_least=True),
        criterion("collisions", summary["collisions"], 0, ""),
        criterion("table violations", summary["table_violations"], 0, ""),
    ] + [criterion(f"{lim.short} p99", summary[lim.summary_key]["p99"], lim.shown, lim.unit) for lim in LIMITS]
    if summary["n"] < requested:  # an incomplete campaign cannot show the acceptance
        crit.insert(0, criterion("runs completed", summary["n"], requested, "", at_least=True))
    return crit


def exit_code(summary: dict) -> int:
    """0 when the campaign's acceptance holds, 1 otherwise."""
    return 0 if summary["acceptance"]["passed"] else 1
