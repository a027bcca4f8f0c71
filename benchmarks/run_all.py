"""Every benchmark in one run, one table.

    .venv/bin/python benchmarks/run_all.py [--quick] [--only NAME,...] [--out benchmarks/results.json]

Runs, in this process, the measuring functions of benchmarks/bench_*.py (model, allocation,
EKF tick, supervisor tick and the loop, vision against the full-frame detector, camera
rendering, mock real-time factor, CAN driver, telemetry, recording and replay) and prints
one table: each row a figure, the baseline measured in the same run, and their ratio
(always figure / baseline: for µs and ms lower is better, for fps and real-time factors
higher is better). The `target` column quotes the issue's target where it names one.

- default: the settings the issues name (the scripts' own defaults: e.g. 10 min of loop
  time for the overrun count, a 3-minute mission for replay). On this 2-core machine the
  full stack runs near 1× real time, so the default takes ~20 min (mostly those two).
- `--quick`: each benchmark on its smallest setting (the whole table in a few minutes):
  fewer calls, short missions (max_time 15 s), one image size.

A benchmark that fails is reported in the table (and results.json) and the others still run.
Writes `--out` (default benchmarks/results.json): figures, baselines, ratios, settings, and
the machine (nproc, CPU model, python version, date, git revision).

`revision` runs today's full stack beside an earlier revision's (bench_revision.py: the
revision the speed work started from, staged whole), one core each, in the same minute.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from testbed.recording.mcap_file import git_revision

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # the bench_* modules import each other by their plain names
    sys.path.insert(0, str(HERE))

console = Console()
if not console.is_terminal:  # a log or a pipe: wide enough for the table's rows on one line each
    console.width = 200


@dataclass
class Row:
    """One line of the table: a figure and its baseline measured in the same run."""

    bench: str
    figure: str
    value: float
    unit: str
    baseline: str
    baseline_value: float
    target: str = ""

    @property
    def ratio(self) -> float:
        if not self.baseline_value or not math.isfinite(self.baseline_value):
            return math.nan
        return self.value / self.baseline_value


# -- settings ------------------------------------------------------------------------------
# The default settings are the scripts' own defaults (the figures the issues name).
DEFAULT = {
    "model": {"n": 5000},
    "allocation": {"n": 3000},
    "ekf": {"seconds": 20.0, "seed": 1},
    "loop": {"minutes": 10.0, "max_time": None},
    "vision": {"frames": 300, "sizes": ["1280x1024", "2048x1536"]},
    "render": {"frames": 200, "reference_frames": 40, "sizes": ["1280x1024", "2048x1536"]},
    "mock": {"seconds": 5.0, "repeats": 3},
    "can": {"seconds": 10.0, "repeats": 3},
    "telemetry": {"ticks": 5000, "repeats": 3, "samples": 2000},
    "replay": {"minutes": 3.0, "speed": 50.0},
    "revision": {"rev": "acd252a", "max_time": 60.0},
}
QUICK = {
    "model": {"n": 500},
    "allocation": {"n": 300},
    "ekf": {"seconds": 3.0, "seed": 1},
    "loop": {"minutes": 0.25, "max_time": 15.0},  # one full-stack mission, capped at 15 s
    "vision": {"frames": 60, "sizes": ["1280x1024"]},
    "render": {"frames": 40, "reference_frames": 10, "sizes": ["1280x1024"]},
    "mock": {"seconds": 1.0, "repeats": 1},
    "can": {"seconds": 2.0, "repeats": 1},
    "telemetry": {"ticks": 1000, "repeats": 1, "samples": 300},
    "replay": {"minutes": 0.25, "speed": 50.0},
    "revision": {"rev": "acd252a", "max_time": 60.0},  # the two runs side by side: ~1 min
}


def _size(s: str) -> tuple[int, int]:
    w, h = (int(v) for v in s.lower().split("x"))
    return w, h


def _progress(line: str) -> None:
    console.print(f"    [dim]{line}[/dim]", highlight=False)


# -- the benchmarks ----------------------------------------------------------------------------
def bench_model(s: dict) -> list[Row]:
    import bench_model

    m = bench_model.measure(s["n"])
    (_, mm, _, t_np), (_, b, _, _), _, (_, c, _, t_shp), (_, p, _, _), _ = m["rows"]
    numpy = "numpy 7×7 @ 7×7 @ 7"
    return [Row("model", "mass_matrix", mm, "µs", numpy, t_np),
            Row("model", "bias", b, "µs", numpy, t_np),
            Row("model", "mass_matrix + bias", mm + b, "µs", "2 × " + numpy, 2 * t_np, "≤ 30 µs"),
            Row("model", "clearances (full set)", c, "µs", "naive shapely, same set", t_shp, "≤ 200 µs"),
            Row("model", "polygon_clearance (robot-rod)", p, "µs", "naive shapely, full set", t_shp)]


def bench_allocation(s: dict) -> list[Row]:
    import bench_allocation

    m = bench_allocation.measure(s["n"])
    lp = "linprog HiGHS min-gas"
    return [Row("allocation", "allocate, feasible wrench", m["us_feas"], "µs", lp, m["us_lp"], "≪ 20 ms"),
            Row("allocation", "allocate, saturated request", m["us_sat"], "µs", lp, m["us_lp"], "≪ 20 ms")]


def bench_ekf(s: dict) -> list[Row]:
    import bench_ekf

    from testbed.config import default_config

    cfg = default_config()
    ekf_t, vis_t, _ = bench_ekf.time_ekf(cfg, bench_ekf.record(cfg, s["seed"], s["seconds"]))
    base = bench_ekf.time_baseline(len(ekf_t))
    p = np.percentile
    kf = "filterpy KF 23×8"
    return [Row("EKF tick", "tick p50 (predict+joints+gyro+vision)", p(ekf_t, 50), "µs", kf + " p50", p(base, 50)),
            Row("EKF tick", "tick p99", p(ekf_t, 99), "µs", kf + " p99", p(base, 99), "≤ 500 µs"),
            Row("EKF tick", "tick with a late frame, p99", p(vis_t, 99), "µs", kf + " p99", p(base, 99))]


def bench_loop(s: dict) -> list[Row]:
    import bench_loop

    from testbed.config import default_config

    m = bench_loop.measure(s["minutes"], s["max_time"],
                           on_run=lambda name, r: _progress(f"{name}: {r.outcome}, {r.sim_time_s:.1f} s "
                                                            f"simulated, RTF {r.realtime_factor:.2f}×"))
    first, base = m["runs"][0][1], m["baseline"]
    ft, bt = first.timing, base.timing
    truth = "truth-state loop"
    stage = "estimator+control+safety"
    n = len(m["runs"])
    wall = sum(r.wall_time_s for _, r in m["runs"])
    budget_ms = 1e3 / default_config().rates.joint_loop  # the tick budget is the period
    return [
        Row("supervisor tick", f"{stage} p50", ft["stages"][stage]["p50_s"] * 1e3, "ms", truth,
            bt["stages"][stage]["p50_s"] * 1e3),
        Row("supervisor tick", f"{stage} p99", ft["stages"][stage]["p99_s"] * 1e3, "ms", truth,
            bt["stages"][stage]["p99_s"] * 1e3, "≤ 1 ms"),
        Row("supervisor tick", "control stage (supervisor 1 in 5) p99", ft["stages"]["control"]["p99_s"] * 1e3,
            "ms", truth, bt["stages"]["control"]["p99_s"] * 1e3),
        Row("supervisor tick", "whole tick p99", ft["p99_s"] * 1e3, "ms", truth, bt["p99_s"] * 1e3),
        Row("supervisor tick", f"overruns (tick > {budget_ms:g} ms), {n} mission(s), {m['loop_s'] / 60:.1f} min",
            m["overruns"], "ticks", truth, bt["overruns_total"], "0 over 10 min"),
        Row("supervisor tick", "full-stack real-time factor", m["loop_s"] / wall, "×", truth,
            base.realtime_factor, "≥ 10×"),
    ]


def _one_thread(fn: Callable[[], list[Row]]) -> list[Row]:
    """The vision and render figures are one-core figures (cv2.setNumThreads(1)), as alone."""
    import cv2

    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return fn()
    finally:
        cv2.setNumThreads(n)


def bench_vision(s: dict) -> list[Row]:
    import bench_vision

    def run() -> list[Row]:
        rows = []
        for size in s["sizes"]:
            r = bench_vision.run(*_size(size), s["frames"])
            t, b = r["track"], r["baseline"]
            first = size == "1280x1024"
            full = "full-frame detectMarkers"
            rows += [Row("vision", f"tracking fps {size}", t["fps"], "fps", full, b["fps"],
                         "≥ 120 fps, ≥ 5×" if first else ""),
                     Row("vision", f"tracking latency p50 {size}", t["p50"], "ms", full, b["p50"]),
                     Row("vision", f"tracking latency p99 {size}", t["p99"], "ms", full, b["p99"]),
                     Row("vision", f"base position error RMS {size}", t["base_mm"], "mm", full + " + same fits",
                         b["base_mm"], "no worse" if first else "")]
        return rows

    return _one_thread(run)


def bench_render(s: dict) -> list[Row]:
    import bench_render

    def run() -> list[Row]:
        rows = []
        for size in s["sizes"]:
            r = bench_render.run(*_size(size), s["frames"], min(s["reference_frames"], s["frames"]))
            rows.append(Row("render", f"mock camera frame p50 {size}", r["fast_p50"], "ms",
                            "former full-frame renderer", r["ref_p50"], "≤ 4 ms" if size == "1280x1024" else ""))
        return rows

    return _one_thread(run)


def bench_mock(s: dict) -> list[Row]:
    import bench_mock

    from testbed.mocksim.imperfections import Imperfections

    sec, rep = s["seconds"], s["repeats"]
    base = bench_mock.bare(sec, rep)
    bare = "bare mj_step RK4"
    return [Row("mock", "MockPlant ideal, joints + valves", bench_mock.plant_rtf(sec, rep, Imperfections.none(), True),
                "× real time", bare, base),
            Row("mock", "MockPlant all imperfections", bench_mock.plant_rtf(sec, rep, None, True),
                "× real time", bare, base, "≥ 500×")]


def bench_can(s: dict) -> list[Row]:
    import bench_can

    from testbed.canproto.od import Mode

    rows = []
    for mode in (Mode.CST, Mode.CSP):
        runs: dict[str, list[dict]] = {c: [] for c in bench_can.CHANNELS}
        for _ in range(s["repeats"]):  # the two channels alternate: both see the same load
            for c in bench_can.CHANNELS:
                runs[c].append(bench_can.run_path(s["seconds"], mode, c))
        best = {c: min(rs, key=lambda r: r["total_us"]) for c, rs in runs.items()}
        lo, vi = best["lockstep"], best["virtual"]
        rows.append(Row("CAN", f"CAN path per 250 Hz tick (master + mock), {mode.name}", lo["total_us"], "µs",
                        "python-can stock virtual bus, same frames", vi["total_us"], "of a 4000 µs cycle"))
        rows.append(Row("CAN", f"master per tick, {mode.name}", lo["driver_us"], "µs",
                        "python-can stock virtual bus", vi["driver_us"]))
        if mode is Mode.CST:
            rows.append(Row("CAN", "bus load at 1 Mbit/s, CST", 100 * lo["load"], "%",
                            "analytic schedule (worst-case stuffing)", 100 * bench_can.analytic_load()))
    return rows


def bench_telemetry(s: dict) -> list[Row]:
    import bench_telemetry

    pub, base = bench_telemetry.bench_publish(s["ticks"], s["repeats"])
    lat, lbase = bench_telemetry.bench_latency(s["samples"])
    rec, rbase, _ = bench_telemetry.bench_recording(s["ticks"], s["repeats"])
    pct = bench_telemetry.pct
    tcp = "raw loopback TCP, same bytes"
    return [Row("telemetry", "publish per tick", pub, "µs", "same work, no zenoh", base),
            Row("telemetry", "latency to a subscriber p50", pct(lat, 50), "µs", tcp + " p50", pct(lbase, 50)),
            Row("telemetry", "latency to a subscriber p99", pct(lat, 99), "µs", tcp + " p99", pct(lbase, 99)),
            Row("telemetry", "MCAP recording per tick", rec, "µs", "same encoding, no file", rbase)]


def bench_replay(s: dict) -> list[Row]:
    import bench_replay

    m = bench_replay.measure(s["minutes"], s["speed"], log=_progress)
    res, rep, rp = m["res"], m["rep"], m["rp"]
    run_t = res.sim_time_s
    speed = s["speed"]
    return [
        Row("replay", "closed-loop replay speed", rep.sim_time_s / rep.wall_time_s, "× real time",
            "the recorded run's speed", run_t / m["wall_rec"], f"identical: {rep.identical}"),
        Row("replay", f"republish at {speed:g}×, paced wall", rp["wall_s"], "s", f"ideal run time / {speed:g}",
            run_t / speed, f"≤ 4 s + start-up ({m['scan']:.2f} s)" if s["minutes"] == 3 else ""),
        Row("replay", "recorded run, process CPU", m["cpu_rec"], "s", "same run, not recorded", m["cpu_0"]),
    ]


def bench_revision(s: dict) -> list[Row]:
    import bench_revision

    m = bench_revision.measure(s["rev"], "default", s["max_time"])
    today, before = m["today"], m["before"]
    _progress(f"today {today['realtime_factor']:.2f}×, {m['revision']} {before['realtime_factor']:.2f}× "
              f"({today['sim_s']:.1f} s simulated each, side by side, one core each)")
    what = f"default mission {s['max_time']:g} s, one core"
    return [
        Row("full stack", f"real-time factor, {what}", today["realtime_factor"], "×",
            f"revision {m['revision']}, same minute", before["realtime_factor"], "≥ 5× (goal 10×)"),
        Row("full stack", f"process CPU, {what}", today["cpu_s"], "s", f"revision {m['revision']}, same minute",
            before["cpu_s"]),
    ]


BENCHES: dict[str, Callable[[dict], list[Row]]] = {
    "model": bench_model, "allocation": bench_allocation, "ekf": bench_ekf, "loop": bench_loop,
    "vision": bench_vision, "render": bench_render, "mock": bench_mock, "can": bench_can,
    "telemetry": bench_telemetry, "replay": bench_replay, "revision": bench_revision,
}


# -- report ------------------------------------------------------------------------------------
def machine() -> dict:
    try:
        nproc = len(os.sched_getaffinity(0))  # what `nproc` prints
    except AttributeError:
        nproc = os.cpu_count()
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"nproc": nproc, "cpu_model": cpu, "python": platform.python_version(),
            "platform": platform.platform(), "date": datetime.now(UTC).isoformat(timespec="seconds"),
            "git_revision": git_revision(HERE), "loadavg": list(os.getloadavg())}


def _fmt(v: float) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    a = abs(v)
    if a >= 100 or isinstance(v, int):
        return f"{v:,.0f}"
    return f"{v:.1f}" if a >= 10 else f"{v:.2f}" if a >= 1 else f"{v:.3g}"


def table(rows: list[Row], errors: dict[str, str], title: str) -> Table:
    t = Table(title=title, show_lines=False, title_justify="left")
    for name, kw in (("benchmark", {}), ("figure", {}), ("value", {"justify": "right"}), ("unit", {}),
                     ("baseline (same run)", {}), ("baseline", {"justify": "right"}),
                     ("ratio", {"justify": "right"}), ("target", {})):
        t.add_column(name, **kw)
    last = None
    for r in rows:
        if last is not None and r.bench != last:
            t.add_section()
        last = r.bench
        t.add_row(r.bench, r.figure, _fmt(r.value), r.unit, r.baseline, _fmt(r.baseline_value),
                  "—" if math.isnan(r.ratio) else f"{r.ratio:.3g}", r.target)
    for name, msg in errors.items():
        t.add_section()
        t.add_row(name, "[red]FAILED[/red]", "", "", msg, "", "", "")
    return t


def _plain(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="each benchmark on its smallest setting (a few minutes)")
    ap.add_argument("--only", default="", help=f"comma-separated subset of: {', '.join(BENCHES)}")
    ap.add_argument("--out", type=Path, default=HERE / "results.json", help="results file (JSON)")
    a = ap.parse_args()
    names = [n.strip() for n in a.only.split(",") if n.strip()] or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        console.print(f"[red]--only: unknown benchmark(s) {', '.join(unknown)}; have {', '.join(BENCHES)}[/red]")
        return 2
    settings = QUICK if a.quick else DEFAULT
    mode = "quick" if a.quick else "default"
    rows: list[Row] = []
    errors: dict[str, str] = {}
    durations: dict[str, float] = {}
    t_all = time.perf_counter()
    for name in names:
        console.print(f"[bold]{name}[/bold] {settings[name]} ...", highlight=False)
        t0 = time.perf_counter()
        try:
            rows += BENCHES[name](settings[name])
        except Exception as e:  # noqa: BLE001 - one failing benchmark must not lose the others' figures
            errors[name] = f"{type(e).__name__}: {e}"
            console.print(f"[red]{name} failed:[/red] {errors[name]}", highlight=False)
            console.print(traceback.format_exc(), style="dim", highlight=False)
        durations[name] = time.perf_counter() - t0
        console.print(f"    [dim]{durations[name]:.1f} s[/dim]")
    total = time.perf_counter() - t_all
    mach = machine()
    title = (f"testbed benchmarks ({mode}, {total / 60:.1f} min) · {mach['nproc']} × {mach['cpu_model']} · "
             f"Python {mach['python']} · {mach['git_revision'][:10]} · ratio = value / baseline")
    console.print(table(rows, errors, title))
    doc = {"mode": mode, "settings": {n: settings[n] for n in names}, "machine": mach,
           "duration_s": total, "durations_s": durations,
           "rows": [asdict(r) | {"value": _plain(r.value), "baseline_value": _plain(r.baseline_value),
                                 "ratio": _plain(r.ratio)} for r in rows],
           "errors": errors}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
    console.print(f"written {a.out}")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
