"""The full stack against an earlier revision of the code, side by side in the same minute.

    .venv/bin/python benchmarks/bench_revision.py [--rev acd252a] [--scenario default] [--max-time 60]

Stages revision `--rev` whole (benchmarks/baseline.py `stage_revision`) and runs
`testbed sim --no-telemetry --no-record` of it and of today's code at the same time, each
pinned to a core of its own, so both see the same machine at the same moment; prints for
each the simulated time, the wall time, the CPU time and the real-time factor, and the
ratios. On a 2-core machine nothing else should run meanwhile: the figures are one-core
figures only while each run has its core.

`measure(...)` is run_all.py's row "full-stack RTF against an earlier revision".
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from baseline import command_at, environment_at, revision, stage_revision

# The revision the speed work of the performance issue started from.
START = "acd252a"


@dataclass
class Run:
    """One `testbed sim` run: what it simulated and what it cost."""

    code: str
    outcome: str
    sim_s: float
    wall_s: float
    cpu_s: float  # user + system CPU of the process

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s


def _start(staged: Path | None, args: list[str], out: Path, cpu: int | None) -> subprocess.Popen:
    cmd = command_at(staged, "sim", *args, "--no-telemetry", "--no-record", "--json", str(out))
    pin = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    # cwd: out's folder, since `python -c` puts the working folder first on sys.path and a
    # checkout's own testbed/ there would shadow the code meant to run
    return subprocess.Popen(cmd, env=environment_at(staged), cwd=out.parent, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=pin)


def _finish(proc: subprocess.Popen, code: str, out: Path) -> Run:
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read() if proc.stderr else ""
    if proc.returncode not in (0, 3) or not out.exists():  # 3: not placed (a mission capped by --max-time)
        raise RuntimeError(f"testbed sim of {code} exited {proc.returncode}: {err.strip()[-400:]}")
    doc = json.loads(out.read_text())
    return Run(code, doc["outcome"], doc["sim_time_s"], doc["wall_time_s"], usage.ru_utime + usage.ru_stime)


def measure(rev: str = START, scenario: str = "default", max_time: float = 60.0) -> dict:
    """Today's code and `rev`'s on the same mission at the same time, one core each."""
    staged = stage_revision(rev)
    cpus = sorted(os.sched_getaffinity(0))
    pins = (cpus[0], cpus[1]) if len(cpus) >= 2 else (None, None)
    args = ["--scenario", scenario, "--max-time", f"{max_time:g}"]
    try:
        with tempfile.TemporaryDirectory(prefix="testbed-bench-revision-") as tmp:
            t0 = time.perf_counter()
            now = _start(None, args, Path(tmp, "now.json"), pins[0])
            then = _start(staged, args, Path(tmp, "then.json"), pins[1])
            runs = [_finish(now, "today", Path(tmp, "now.json")),
                    _finish(then, revision(rev), Path(tmp, "then.json"))]
            wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(staged, ignore_errors=True)
    today, before = runs
    return {"scenario": scenario, "max_time_s": max_time, "revision": revision(rev), "wall_s": wall,
            "today": asdict(today) | {"realtime_factor": today.realtime_factor},
            "before": asdict(before) | {"realtime_factor": before.realtime_factor},
            "rtf_ratio": today.realtime_factor / before.realtime_factor,
            "cpu_ratio": today.cpu_s / before.cpu_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default=START, help=f"the earlier revision (default {START})")
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--max-time", type=float, default=60.0, help="simulated seconds at most (default 60)")
    a = ap.parse_args()
    m = measure(a.rev, a.scenario, a.max_time)
    for key in ("today", "before"):
        r = m[key]
        print(f"{r['code']:>8s}: {r['outcome']:8s} {r['sim_s']:6.1f} s simulated in {r['wall_s']:6.1f} s wall, "
              f"{r['cpu_s']:6.1f} s CPU: {r['realtime_factor']:.2f}× real time")
    print(f"ratio today / {m['revision']}: real-time factor ×{m['rtf_ratio']:.2f}, CPU ×{m['cpu_ratio']:.2f}")


if __name__ == "__main__":
    main()
