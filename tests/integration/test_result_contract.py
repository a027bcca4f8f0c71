"""The result JSON's keys are the ones docs/architecture.md §6 documents, in its order: what
`testbed sim --json` writes (a short truth-mode mission through the CLI) and the typed records
it is built from (`testbed.mission.result`)."""

from __future__ import annotations

import json
import re
from dataclasses import fields, replace

from paths import REPO
from typer.testing import CliRunner

import testbed.cli.commands  # noqa: F401  registers every sub-command
from testbed.cli.main import app
from testbed.mission.result import (
    EstimationError,
    EstimatorHealth,
    GraspRecord,
    HardwareResult,
    InjectedFault,
    MissionResult,
    PlacementRecord,
    SafetyTrip,
)

EKF_ONLY = ("estimator_health", "estimation_consistency")
DRY_RUN_ONLY = ("mission", "dry_run")


def _documented(text: str) -> dict[str, list[str] | None]:
    """Backticked keys outside any bracket, in order, each with the names of the {…} or [{…}]
    that follows it (None: none documented)."""
    keys: dict[str, list[str] | None] = {}
    depth, i, last = 0, 0, None
    while i < len(text):
        c = text[i]
        if c == "`" and depth == 0:
            j = text.index("`", i + 1)
            last = text[i + 1:j]
            keys[last] = None
            i = j + 1
            continue
        if c in "([{":
            if depth == 0 and c in "[{" and last is not None:
                close = text.index("}" if "{" in text[i:i + 2] else "]", i)
                names = text[i:close].strip("[{ ").replace("\n", " ")
                keys[last] = [re.sub(r"\s*\[2\]$", "", n.strip()) for n in names.split(",")]
            depth += 1
        elif c in ")]}":
            depth -= 1
        i += 1
    return keys


def _section(start: str, end: str) -> str:
    doc = (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")
    a = doc.index(start)
    return doc[a + len(start):doc.index(end, a)]


MISSION = _documented(_section("in this order):", "Measured from the mock's ground truth"))
HARDWARE = _documented(_section("reports what it measured:", "- **Telemetry**"))


def test_testbed_sim_json_has_the_documented_keys_in_their_order(tmp_path):
    out = tmp_path / "result.json"
    r = CliRunner().invoke(app, ["sim", "--scenario", "default", "--truth", "--max-time", "1", "--no-telemetry",
                                 "--no-record", "--quiet", "--json", str(out)])
    assert r.exit_code == 3, r.output  # not placed in 1 s: a timeout
    doc = json.loads(out.read_text())
    assert list(doc) == [k for k in MISSION if k not in EKF_ONLY]
    assert (doc["outcome"], doc["estimator"], doc["io"]) == ("timeout", "truth", "truth")
    for phase in doc["phases"]:
        assert list(phase) == MISSION["phases"]


def test_the_typed_records_emit_the_documented_keys():
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    assert names(GraspRecord) == MISSION["grasp"]
    assert names(PlacementRecord) == MISSION["placement"]
    assert names(EstimationError) == MISSION["estimation_error"]
    assert names(SafetyTrip) == MISSION["safety_trips"]
    assert names(EstimatorHealth) == MISSION["estimator_health"]
    assert names(InjectedFault) == MISSION["faults"]
    assert MISSION["operator_commands"][:2] == ["t", "command"]
    assert [f.name for f in fields(MissionResult)] == list(MISSION)
    assert [f.name for f in fields(HardwareResult)] == list(HARDWARE)


def test_the_ekf_and_dry_run_keys_appear_only_when_the_run_has_them():
    res = MissionResult(success=False, outcome="timeout", reason="timeout", seed=0, scenario="default", phases=[],
                        grasp=None, placement=None, min_clearance_m=None, collisions=0, table_violations=0,
                        fuel_Ns=0.0, sim_time_s=1.0, wall_time_s=1.0, realtime_factor=1.0, log=None,
                        estimator="ekf", io="bus", can_log=None, estimation_error=None, timing={},
                        safety_trips=[], stop=None)
    assert list(res.to_json()) == [k for k in MISSION if k not in EKF_ONLY]
    health = EstimatorHealth(False, None, {}, {}, {}, {}, 0, {})
    assert list(replace(res, estimator_health=health, estimation_consistency={}).to_json()) == list(MISSION)
    hw = HardwareResult(outcome="aborted", reason="startup", t_end=None, timing={}, late_ticks=0, safety_trips=[],
                        stop=None, rest=None, estimator="ekf", io="hardware", scheduler="normal", log=None)
    assert list(hw.to_json()) == [k for k in HARDWARE if k not in DRY_RUN_ONLY]
    dry = replace(hw, outcome="dry_run", mission={"outcome": "aborted"}, dry_run={"mode": "no_valves"})
    assert list(dry.to_json()) == list(HARDWARE)


def test_the_summary_of_an_ekf_run_with_no_scored_tick_says_n_a(capsys):
    """A run that ends before the supervisor's first tick has no RMS to print: "n/a", not a crash."""
    from testbed.cli.sim import print_summary  # noqa: PLC0415  (the CLI's table, not the contract)

    res = MissionResult(success=False, outcome="aborted", reason="startup", seed=0, scenario="default", phases=[],
                        grasp=None, placement=None, min_clearance_m=None, collisions=0, table_violations=0,
                        fuel_Ns=0.0, sim_time_s=0.1, wall_time_s=0.1, realtime_factor=1.0, log=None,
                        estimator="ekf", io="bus", can_log=None, timing={}, safety_trips=[], stop=None,
                        estimation_error=EstimationError(None, None, None))
    print_summary(res)
    line = next(x for x in capsys.readouterr().out.splitlines() if "estimation error" in x)
    assert "base n/a, n/a; grip points n/a" in line, line
