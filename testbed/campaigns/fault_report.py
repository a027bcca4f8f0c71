"""The fault matrix for people: its rows as a rich table and as docs/fault-matrix.md."""

from __future__ import annotations

import json
from collections.abc import Iterable

from rich.table import Table
from rich.text import Text

from testbed.campaigns.fault_expectations import AFTER, SCENARIO, demand_on_time, expectations
from testbed.campaigns.fault_rows import Row
from testbed.config import TestbedConfig


def _ms(v: float | None) -> str:
    return "—" if v is None else f"{v * 1e3:.0f} ms"


def _mm(v: float | None) -> str:
    return "—" if v is None else f"{v * 1e3:.0f} mm"


def _rest_cells(r: Row) -> list[str]:
    """came to rest, travel after trip, min clearance after trip."""
    if r.rest_reached is None:
        return ["—", "—", "—"]
    if r.rest_reached:
        came = f"yes, {r.rest_s:.2f} s" if r.rest_s is not None else "yes"
    else:
        speed = "" if r.rest_speed_m_s is None else f" ({r.rest_speed_m_s * 1e3:.0f} mm/s)"
        came = ("NO" if r.burn_allowed else "no, no burn") + speed
    clear = "— (rod held)" if r.clearance_after_m is None else _mm(r.clearance_after_m)
    if r.contacts_after:
        clear += f", {r.contacts_after} CONTACT(S)"
    return [came, _mm(r.travel_m), clear]


def _cells(r: Row) -> list[str]:
    """fault, phase, injected, detected, reason, safe, came to rest, travel, clearance after,
    outcome, recording, result."""
    if r.refused is not None:
        det = f"{'yes' if r.detected else 'NO'}, refused {r.refused} frames"
    elif not r.detected:
        det = "no"
    elif r.t_demand is not None and r.t_inject is not None and r.detect_s is not None:
        latent = r.t_demand - r.t_inject
        det = (f"yes, {_ms(r.detect_s)}: {latent:.2f} s latent, then {_ms(r.detect_s - latent)} "
               f"after the first demand (≤ {_ms(r.detect_bound_s)})")
    else:
        det = f"yes, {_ms(r.detect_s)} (≤ {_ms(r.detect_bound_s)})"
    if r.expected_reason is None:
        reason = "none (rides through)" if r.reason is None else r.reason
        safe = "rode through" if r.safe else "NO"
    else:
        reason = "—" if r.reason is None else r.reason + ("" if r.reason_ok else f" (expected {r.expected_reason})")
        safe = "—" if r.safe_s is None else f"{'yes' if r.safe else 'NO'}, {_ms(r.safe_s)}" + (
            " braking" if r.braking else "")
    outcome = "exception" if r.exception else f"{r.outcome} ({r.run_reason})"
    return [r.kind, r.phase, "—" if r.t_inject is None else f"{r.t_inject:.2f} s", det, reason, safe,
            *_rest_cells(r), outcome, "ok" if r.recording_ok else "NO", "pass" if r.passed else "FAIL"]


HEADERS = ["fault", "phase", "injected at", "detected (after injection)", "trip reason", "safe state",
           "came to rest", "travel after trip", "min clearance after trip", "outcome (reason)", "recording",
           "row"]


def rich_table(rows: Iterable[Row]) -> Table:
    rows = list(rows)
    t = Table(title=f"fault matrix: {sum(r.passed for r in rows)} of {len(rows)} rows pass")
    for i, h in enumerate(HEADERS):
        t.add_column(h, no_wrap=i < 2)
    for r in rows:
        cells = _cells(r)
        cells[-1] = Text("pass", style="green") if r.passed else Text("FAIL", style="bold red")
        t.add_row(*cells)
    return t


def markdown(doc: dict, rows: Iterable[Row], cfg: TestbedConfig) -> str:
    """docs/fault-matrix.md: the table, when and how it was made, what each row expects."""
    rows = list(rows)
    n_pass = sum(r.passed for r in rows)
    lines = [
        "# Fault matrix",
        "",
        "Written by `testbed faults --doc`; do not edit by hand.",
        "",
        f"- date: {doc['date']}",
        f"- git revision: `{doc['git_revision']}`",
        f"- command: `{doc['command']}`",
        f"- wall time: {doc['wall_time_s']:.0f} s; result: {n_pass} of {len(rows)} rows pass",
        "",
        f"Each row runs the `{SCENARIO}` mission full stack (EKF state, devices on the CAN bus, rendered "
        f"camera, mock imperfections on, seed {doc['seed']}) with one fault injected "
        + ", ".join(f"{a:g} s into {p}" for p, a in AFTER.items())
        + ", recorded to `<out>/<fault>-<phase>.mcap`. A row passes when the fault is detected "
        "within its bound with the expected trip reason, the safe state is reached (at once, or "
        "after a bounded braking burn: `braking` means valve pulses went out after the trip), the "
        "base comes to rest where the reason allows a burn, nothing touches after the trip, the run "
        "ends aborted with that reason without contact, the recording reads back complete with the "
        "run's result, and nothing raised. *Came to rest* (since, after the detection), *travel "
        "after trip* (the farthest the base centroid got from where it was at the trip, until rest) "
        "and *min clearance after trip* (to the rod, before the grasp) are the mock's truth; the run "
        "goes on until the estimate shows the base at rest for 1 s, at most 10 s after the trip. "
        "Where no burn may be tried (`no, no burn`: the valves close at once) the base coasts on at "
        "the speed it had. A fault to ride through passes when nothing trips, the mission goes on "
        "and every malformed frame the mock sent was refused and counted by the master.",
        "",
        "| " + " | ".join(HEADERS) + " |",
        "| " + " | ".join("---" for _ in HEADERS) + " |",
    ]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in _cells(r)) + " |" for r in rows]
    failing = [r for r in rows if not r.passed]
    if failing:
        lines += ["", "## Failing rows", ""]
        lines += [f"- {r.kind} at {r.phase}: {'; '.join(r.problems)}" for r in failing]
    lines += _expectation_lines(rows, cfg)
    return "\n".join(lines) + "\n"


def _expectation_lines(rows: list[Row], cfg: TestbedConfig) -> list[str]:
    """The document's table of what each fault of `rows` is injected as and must cause."""
    exp = expectations(cfg)
    lines = ["", "## What each fault is and must cause", "",
             "| fault | injected as (params) | first trip (and abort) reason | detection bound |",
             "| --- | --- | --- | --- |"]
    for kind in dict.fromkeys(r.kind for r in rows):
        e = exp[kind]
        by_phase = {ph: e.params_at(ph) for ph in dict.fromkeys(r.phase for r in rows if r.kind == kind)}
        shown = sorted({json.dumps(v, sort_keys=True) for v in by_phase.values()})
        if len(shown) <= 1:
            params = ", ".join(f"{k} = {v}" for k, v in e.params_at(next(iter(by_phase))).items())
        else:
            params = "; ".join(f"{ph}: " + ", ".join(f"{k} = {v}" for k, v in pv.items())
                               for ph, pv in by_phase.items())
        bound = _ms(e.detect_bound_s) + (" after the first demand" if e.on_demand else "")
        if e.reason is None:
            bound = "every frame refused and counted"
        lines.append(f"| {kind} | {e.injected_as}{f' ({params})' if params else ''} | "
                     f"{e.reason or 'none: ride through'} | {bound} |")
    notes = {e.note for k, e in exp.items() if e.note and k in {r.kind for r in rows}}
    if notes:
        lines += [""] + [f"Known gap: {n}." for n in sorted(notes)]
    if any(exp[k].on_demand for k in {r.kind for r in rows}):
        lines += ["", "A valve that stays closed is latent: until the mission commands it open it has no "
                  "effect, so nothing can show it. Its detection is timed from its first demand, the "
                  "first valve command after the injection that opens it for longer than "
                  f"{demand_on_time(cfg) * 1e3:.0f} ms (the open delay and the watch's slack at both "
                  "ends: shorter, it is never due open when a VALVE_STATUS frame looks)."]
    return lines
