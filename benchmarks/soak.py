"""Soak of the mock: full-stack missions back to back, memory and tick time tracked.

    .venv/bin/python benchmarks/soak.py [--minutes 60] [--seed 0] [--gate measured|safety]
                                        [--rt-priority 20] [--pace 1.0] [--no-trim] [--out FILE]

Runs `random:SEED` scenarios (SEED = --seed, --seed + 1, ...) one after another in this
process, each exactly as the full-stack Monte Carlo campaign runs it (`testbed.campaigns.montecarlo.
run_one`: all mock imperfections on, the CAN bus, camera, vision and EKF, the controller's
model off by `--model-error`, the campaign's default), starting a new mission while less than `--minutes` of
wall time has passed (so the soak overruns the budget by at most one mission). After each
mission (and a gc.collect(), so cyclic garbage not yet collected is not counted as growth)
it reads the process RSS (psutil if installed, else VmRSS of /proc/self/status), then asks
glibc to return its free pages (malloc_trim(0)) and reads it again: the gate is the RSS after
the trim (`--no-trim`: before it). Why: glibc keeps the memory a large mission freed on its
free lists (its mmap threshold grows with the largest block freed, so later large numpy
arrays come from the heap), and the untrimmed RSS is that high-water mark; measured after
one default-sized mission, 70 MB of a 116 MB heap was free and the trim returned 54 MB. A
leak is memory still in use: mallinfo2's in-use bytes (heap + mmapped), also reported.

Reports: RSS after the warm-up (the first mission) and at the end, the growth after warm-up
(%), the slope of a linear fit of RSS against wall time over the missions after warm-up
(MB/hour), per mission the outcome and the measured tick p50/p99/max, the measured tick
histogram over the whole soak, and the overruns.

Two overrun counts exist in the runtime (testbed/loop/runtime.py):
- measured: the result's `timing.overruns_total` is `TickTimer`'s count of ticks whose
  measured wall time exceeded the 4 ms budget (the deadline monitor's histogram);
- safety: `Runtime._account_overrun` feeds the safety stage with the *injected* tick time
  on the mock (`tick_load`, a fault's overrun storm; the measured time counts only with
  `measured_overruns_trip`, i.e. on hardware). random:SEED scenarios inject no faults, so
  this count is 0 by construction; the soak checks that no `overrun` safety trip occurred.
Of the measured overruns, `timing.overruns_cpu` counts those whose tick also used more than
the budget of the loop thread's CPU time (time.thread_time): the code's own. In the rest the
thread was not running for part of the tick: descheduled (another task, an interrupt, the
hypervisor's steal: `benchmarks/latency_probe.py` measures that floor with no code at all),
waiting for the GIL, or blocked in a system call or a page fault.
`--gate` picks which one the exit status uses (default: measured, the stricter one).

`--results FILE` appends each mission's result line in the campaign's results.jsonl format,
so a soak's missions count towards a campaign: the runs are deterministic, the same bit for
bit as a campaign worker's (pacing and scheduling change only the wall clock).

The loop runs as it does on the testbed (testbed/loop/realtime.py): under SCHED_FIFO at
`--rt-priority` (0: the normal scheduler; a refusal is reported and the soak goes on) and
paced to at most `--pace` x real time, so that the process sleeps for its spare time, as the
hardware loop does, and is never throttled by the kernel's real-time limit. The simulated runs
are unchanged by either.

Exit status 0 if RSS growth after warm-up ≤ 5 % and zero overruns (of the gate) and no
mission raised; 1 otherwise, saying which. Writes `--out` (default benchmarks/soak.json).
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import math
import sys
import time
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

import testbed.loop.runtime
from testbed.campaigns.montecarlo import Campaign, run_one
from testbed.config import default_config
from testbed.json_payload import encode
from testbed.loop.realtime import request_realtime
from testbed.loop.timing import TickHistogram, TickTimer
from testbed.mission.sim import RunOptions

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from run_all import machine  # noqa: E402 - the same machine record as the benchmark table

GROWTH_LIMIT_PCT = 5.0
console = Console()
if not console.is_terminal:
    console.width = 160


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]


def _glibc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallinfo2.restype = _Mallinfo2  # glibc >= 2.33
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
        return libc
    except (OSError, AttributeError):
        return None


GLIBC = _glibc()


def heap_mb() -> tuple[float, float] | None:
    """glibc's (in use, free but held) MB over all arenas; None off glibc."""
    if GLIBC is None:
        return None
    m = GLIBC.mallinfo2()
    return (m.uordblks + m.hblkhd) / 2**20, m.fordblks / 2**20


def trim() -> bool:
    """Hand glibc's free pages back to the kernel (malloc_trim(0)); False off glibc."""
    if GLIBC is None:
        return False
    GLIBC.malloc_trim(0)  # its return value says only whether anything was released
    return True


def rss_mb() -> tuple[float, str]:
    """Resident set size of this process (MB) and where it was read."""
    try:
        import psutil  # not a dependency: used when installed
    except ImportError:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0, "/proc/self/status VmRSS"
        raise RuntimeError("no psutil and no VmRSS in /proc/self/status: cannot read the RSS") from None
    return psutil.Process().memory_info().rss / 2**20, "psutil"


@contextmanager
def capturing_tick_timers():
    """Yields the list of the runtime's TickTimers made while the block runs.

    run_mission returns only the tick percentiles; the soak-wide histogram needs each
    mission's bins. The subclass only records its instances; timing is unchanged."""
    made: list[TickTimer] = []

    class Captured(TickTimer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    saved = testbed.loop.runtime.TickTimer
    testbed.loop.runtime.TickTimer = Captured
    try:
        yield made
    finally:
        testbed.loop.runtime.TickTimer = saved


def merge_into(total: TickHistogram, h: TickHistogram) -> None:
    """Add h's bins to total (same default edges)."""
    total.counts += h.counts
    total.count += h.count
    total.total += h.total
    total.max = max(total.max, h.max)
    total.min = min(total.min, h.min)


def summarize(missions: list[dict], hist: TickHistogram, budget: float, gate: str) -> dict:
    """The soak's figures and verdict; `rss_mb` of each mission is the gated RSS."""
    ok = [m for m in missions if "error" not in m]
    rss = np.array([m["rss_mb"] for m in missions])
    t_h = np.array([m["t_end_s"] for m in missions]) / 3600.0
    out: dict = {"missions": len(missions), "outcomes": dict(Counter(m["outcome"] for m in missions)),
                 "exceptions": len(missions) - len(ok)}
    if len(missions) >= 1:
        out["rss_after_warmup_mb"] = float(rss[0])
        out["rss_end_mb"] = float(rss[-1])
        out["rss_max_after_warmup_mb"] = float(rss.max())
    for key in ("rss_raw_mb", "heap_in_use_mb"):  # the untrimmed RSS and glibc's live bytes, reported
        v = [m[key] for m in missions if m.get(key) is not None]
        name = key.removesuffix("_mb")
        out[f"{name}_after_warmup_mb"] = v[0] if v else None
        out[f"{name}_end_mb"] = v[-1] if v else None
        out[f"{name}_growth_pct"] = float(100.0 * (v[-1] - v[0]) / v[0]) if len(v) >= 2 else None
    if len(missions) >= 2:
        out["rss_growth_pct"] = float(100.0 * (rss[-1] - rss[0]) / rss[0])
        out["rss_max_growth_pct"] = float(100.0 * (rss.max() - rss[0]) / rss[0])
        # Over the warm-up's end and every later mission: the trend, less sensitive to the last point.
        out["rss_slope_mb_per_h"] = float(np.polyfit(t_h, rss, 1)[0])
    else:
        out["rss_growth_pct"] = out["rss_max_growth_pct"] = out["rss_slope_mb_per_h"] = None
    out["overruns_measured"] = int(sum(m["timing"]["overruns_total"] for m in ok))
    out["overruns_measured_max_in_row"] = max((m["timing"]["overruns_max_in_row"] for m in ok), default=0)
    cpu = [m["timing"].get("overruns_cpu") for m in ok]
    out["overruns_measured_cpu"] = None if any(c is None for c in cpu) else int(sum(cpu))
    out["overrun_trips_safety"] = int(sum(m["overrun_trips"] for m in ok))
    out["faults_injected"] = int(sum(m["faults"] for m in ok))
    # No fault injected: no tick_load, so the safety stage's (injected) count is 0 by construction.
    out["overruns_safety"] = 0 if out["faults_injected"] == 0 else None
    out["tick_measured"] = {
        "ticks": hist.count, "budget_s": budget,
        "mean_s": hist.total / hist.count if hist.count else None,
        **{f"p{p:g}_s".replace(".", "_"): hist.percentile(p) if hist.count else None for p in (50, 90, 99, 99.9)},
        "max_s": hist.max if hist.count else None,
        "over_budget": int(sum(m["timing"]["overruns_total"] for m in ok)),
        "bins": [[float(lo), float(hi), int(c)] for lo, hi, c in
                 zip(np.r_[0.0, hist.edges], np.r_[hist.edges, math.inf], hist.counts, strict=True) if c],
    }
    out["tick_p99_per_mission_s"] = [m["timing"]["p99_s"] for m in ok]
    failed = []
    growth = out["rss_growth_pct"]
    if growth is None:
        failed.append("fewer than 2 missions: no RSS growth after warm-up")
    elif growth > GROWTH_LIMIT_PCT:
        failed.append(f"RSS grew {growth:.2f} % after warm-up (> {GROWTH_LIMIT_PCT:g} %)")
    n_over = out["overruns_measured"] if gate == "measured" else out["overrun_trips_safety"]
    if gate == "safety" and out["overruns_safety"] is None:
        failed.append("faults were injected: the safety-counted overruns are not known")
    if n_over:
        failed.append(f"{n_over} {gate} overrun{'s' if n_over != 1 else ''}")
    if out["exceptions"]:
        failed.append(f"{out['exceptions']} mission(s) raised")
    out["gate"] = gate
    out["passed"] = not failed
    out["failed"] = failed
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="wall time to keep starting missions")
    ap.add_argument("--seed", type=int, default=0, help="first random:SEED scenario")
    ap.add_argument("--gate", choices=("measured", "safety"), default="measured",
                    help="which overrun count decides the exit status (see the module docstring)")
    ap.add_argument("--max-time", type=float, default=RunOptions.max_time,
                    help="cap of each mission's simulated time, s (default: run_mission's; lower for a smoke run)")
    ap.add_argument("--rt-priority", type=int, default=20,
                    help="SCHED_FIFO priority of the soak's process (0: the normal scheduler)")
    ap.add_argument("--pace", type=float, default=1.0,
                    help="at most this x real time (0: as fast as it goes, never sleeping)")
    ap.add_argument("--model-error", type=float, default=Campaign.model_error,
                    help="controller mass/inertia error drawn per mission within ±this (the campaign's)")
    ap.add_argument("--results", type=Path, default=None,
                    help="also append each mission's result line here (a campaign's results.jsonl format)")
    ap.add_argument("--no-trim", action="store_true",
                    help="gate on the RSS as glibc leaves it (no malloc_trim before the reading)")
    ap.add_argument("--out", type=Path, default=HERE / "soak.json")
    a = ap.parse_args()
    if not a.minutes > 0:
        console.print(f"--minutes must be > 0, got {a.minutes}")
        return 2
    if a.pace < 0:
        console.print(f"--pace must be >= 0, got {a.pace}")
        return 2
    try:
        grant = request_realtime(a.rt_priority)
    except ValueError as e:
        console.print(f"--rt-priority: {e}")
        return 2
    console.print(f"scheduler: {grant.describe()}; pace: "
                  + (f"at most {a.pace:g} x real time" if a.pace > 0 else "as fast as it goes"), highlight=False)
    cfg = default_config()
    budget = 1.0 / cfg.rates.joint_loop
    hist = TickHistogram()
    missions: list[dict] = []
    rss0, rss_source = rss_mb()
    console.print(f"soak: full-stack random:SEED missions from seed {a.seed} for {a.minutes:g} min of wall time; "
                  f"RSS from {rss_source}; start RSS {rss0:.1f} MB", highlight=False)
    t0 = time.perf_counter()
    seed = a.seed
    interrupted = False
    campaign = Campaign(n=1, mode="full-stack", model_error=a.model_error, max_time=a.max_time)
    results = open(a.results, "a", encoding="utf-8") if a.results is not None else None  # noqa: SIM115
    try:
        while time.perf_counter() - t0 < 60.0 * a.minutes:
            rec: dict = {"scenario": f"random:{seed}", "faults": 0}
            with capturing_tick_timers() as timers:
                r = run_one((campaign, seed), pace=a.pace)  # never raises: a crash is its outcome
            for tm in timers:
                merge_into(hist, tm.histogram)
            del timers
            if r["outcome"] in ("exception", "no_scenario"):
                rec |= {"outcome": "exception", "error": r["reason"]}
            else:
                rec |= {"kind": r["kind"], "faults": len(r["scenario_doc"].get("faults") or [])}
            if results is not None:
                results.write(encode(r).decode() + "\n")
                results.flush()
            if "error" not in rec:
                rec |= {"outcome": r["outcome"], "reason": r["reason"], "sim_time_s": r["sim_time_s"],
                        "wall_time_s": r["wall_time_s"], "realtime_factor": r["realtime_factor"],
                        "collisions": r["collisions"], "timing": {k: v for k, v in r["timing"].items()
                                                                  if k != "stages"},
                        "overrun_trips": sum(t["reason"] == "overrun" for t in r["safety_trips"])}
            del r
            gc.collect()
            rec["rss_raw_mb"], _ = rss_mb()
            heap = heap_mb()
            rec["heap_in_use_mb"], rec["heap_free_held_mb"] = heap if heap else (None, None)
            trimmed = not a.no_trim and trim()
            rec["rss_mb"] = rss_mb()[0] if trimmed else rec["rss_raw_mb"]
            rec["t_end_s"] = time.perf_counter() - t0
            missions.append(rec)
            tm = rec.get("timing")
            console.print(
                f"{len(missions):3d} {rec['scenario']:>10s} {rec['outcome']:>10s}  "
                + (f"sim {rec['sim_time_s']:6.1f} s  wall {rec['wall_time_s']:6.1f} s  tick p50/p99/max "
                   f"{tm['p50_s'] * 1e3:.2f}/{tm['p99_s'] * 1e3:.2f}/{tm['max_s'] * 1e3:.1f} ms  "
                   f"overruns {tm['overruns_total']} ({tm.get('overruns_cpu', '?')} CPU)" if tm
                   else rec.get("error", ""))
                + f"  RSS {rec['rss_raw_mb']:.1f} MB, trimmed {rec['rss_mb']:.1f} MB"
                + (f", heap in use {rec['heap_in_use_mb']:.1f} MB" if rec["heap_in_use_mb"] is not None else "")
                + f"  (t = {rec['t_end_s'] / 60:.1f} min)", highlight=False)
            seed += 1
    except KeyboardInterrupt:
        interrupted = True
        console.print("interrupted: reporting the missions so far")
    finally:
        if results is not None:
            results.close()

    s = summarize(missions, hist, budget, a.gate)
    th = s["tick_measured"]
    fmt = lambda v, k=1.0, f=".2f": "—" if v is None else format(v * k, f)  # noqa: E731
    t = Table(title=f"soak: {s['missions']} missions, {(time.perf_counter() - t0) / 60:.1f} min wall",
              title_justify="left")
    t.add_column("figure")
    t.add_column("value", justify="right")
    for name, value in (
        ("RSS at start / after warm-up / end", f"{rss0:.1f} / {fmt(s.get('rss_after_warmup_mb'))} / "
                                              f"{fmt(s.get('rss_end_mb'))} MB"),
        ("RSS growth after warm-up (end; max)", f"{fmt(s['rss_growth_pct'])} %; {fmt(s['rss_max_growth_pct'])} %"),
        ("RSS slope (linear fit after warm-up)", f"{fmt(s['rss_slope_mb_per_h'])} MB/h"),
        ("untrimmed RSS after warm-up / end / growth", f"{fmt(s['rss_raw_after_warmup_mb'])} / "
         f"{fmt(s['rss_raw_end_mb'])} MB / {fmt(s['rss_raw_growth_pct'])} %"),
        ("glibc heap in use after warm-up / end / growth", f"{fmt(s['heap_in_use_after_warmup_mb'])} / "
         f"{fmt(s['heap_in_use_end_mb'])} MB / {fmt(s['heap_in_use_growth_pct'])} %"),
        ("scheduler / pace", f"{grant.describe()} / " + (f"≤ {a.pace:g}x real time" if a.pace > 0 else "free")),
        ("outcomes", ", ".join(f"{k} {v}" for k, v in s["outcomes"].items()) or "—"),
        ("tick p99 per mission (measured)", ", ".join(fmt(p, 1e3) for p in s["tick_p99_per_mission_s"]) + " ms"),
        ("tick, whole soak (measured) p50 / p90 / p99 / p99.9 / max",
         " / ".join(fmt(th[k], 1e3) for k in ("p50_s", "p90_s", "p99_s", "p99_9_s", "max_s")) + " ms"),
        ("ticks / measured overruns (> 4 ms) / max in a row",
         f"{th['ticks']} / {s['overruns_measured']} / {s['overruns_measured_max_in_row']}"),
        ("of them: the code's (tick CPU time > 4 ms) / the machine's (descheduled)",
         "—" if s["overruns_measured_cpu"] is None else
         f"{s['overruns_measured_cpu']} / {s['overruns_measured'] - s['overruns_measured_cpu']}"),
        ("safety-counted overruns (injected tick time) / overrun trips",
         f"{s['overruns_safety'] if s['overruns_safety'] is not None else '—'} / {s['overrun_trips_safety']}"),
        (f"verdict (gate: {a.gate} overruns)", "PASS" if s["passed"] else "FAIL: " + "; ".join(s["failed"])),
    ):
        t.add_row(name, value)
    console.print(t)
    doc = {"settings": {"minutes": a.minutes, "first_seed": a.seed, "gate": a.gate, "max_time_s": a.max_time,
                        "model_error": a.model_error, "results": None if a.results is None else str(a.results),
                        "growth_limit_pct": GROWTH_LIMIT_PCT, "rss_source": rss_source,
                        "rss_gate": "untrimmed" if a.no_trim else "after malloc_trim(0)",
                        "interrupted": interrupted, "pace": a.pace, "rt_priority": a.rt_priority,
                        "scheduler": grant.describe(), "rt_runtime_us": grant.rt_runtime_us},
           "machine": machine(), "rss_start_mb": rss0, "wall_s": time.perf_counter() - t0,
           "summary": s, "missions": missions}
    a.out.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
    console.print(f"written {a.out}")
    return 0 if s["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
