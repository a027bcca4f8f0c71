"""The loop's own cost per 250 Hz tick on a `--truth --bus` mission (every device on CAN,
poses from the mock's truth: no camera, vision nor EKF), against a previous revision in
the same run.

    .venv/bin/python benchmarks/bench_tick.py [--baseline HEAD~1] [--scenario case1]
                                              [--max-time 40] [--repeats 3]

Each measurement is one mission in a fresh process, the current tree and the baseline
revision (`git archive` of it, staged in the installed layout: `testbed/` with the
subsystems inside) alternating, best of `repeats`. Per tick of the loop (`Runtime._loop`,
after start-up) it prints the process's CPU time (µs), the part of it in MuJoCo's stepping
(`MockPlant._physics`, the same code on both sides) and the rest (the loop, the safety
stage, the CAN master and the mock's devices, the scorer), their ratios; the start-up and
end apart (model build, bring-up over SDO, shutdown); and the mission's real-time factor
on CPU time, all of it included. Same seed and scenario on both
sides: the result lines must agree (the outcome, the ticks), so they are printed too.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SUBSYSTEMS = ("drivers", "estimation", "control", "mocksim")


def stage(rev: str, dest: Path) -> Path:
    """The installed layout of testbed at git revision `rev` under `dest` (what an
    editable install maps): `testbed/` with the subsystem folders inside."""
    src = dest / "src"
    src.mkdir(parents=True)
    archive = subprocess.run(["git", "archive", rev], cwd=ROOT, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    pkg = dest / "testbed"
    subprocess.run(["cp", "-r", str(src / "testbed"), str(pkg)], check=True)
    for name in SUBSYSTEMS:
        subprocess.run(["cp", "-r", str(src / name), str(pkg / name)], check=True)
    return dest


def _time_method(cls: type, name: str) -> list[float]:
    """Wrap `cls.name` to add its CPU time (s) into the returned one-element list."""
    inner = getattr(cls, name)
    spent = [0.0]

    def timed(self, *a, **k):
        c = time.process_time()
        try:
            return inner(self, *a, **k)
        finally:
            spent[0] += time.process_time() - c

    setattr(cls, name, timed)
    return spent


def child(scenario: str, max_time: float) -> dict:
    """One `--truth --bus` mission in this process: CPU time per tick, total and in MuJoCo."""
    # Imported here, not at the top: a staged revision's path goes in front first (main).
    from testbed.config import default_config
    from testbed.loop.runtime import Runtime
    from testbed.mission.scenario import load_scenario
    from testbed.mission.sim import RunOptions, run_mission
    from testbed.mocksim.plant import MockPlant

    spent = _time_method(MockPlant, "_physics")
    in_loop = _time_method(Runtime, "_loop")
    cfg = default_config()
    scen = load_scenario(scenario, cfg)
    opts = RunOptions(seed=scen.seed or 0, io="bus", estimator="truth", max_time=max_time)
    c0 = time.process_time()
    r = run_mission(cfg, scen, opts)
    cpu = time.process_time() - c0
    n = r.timing["count"]
    return {"ticks": n, "sim_s": r.sim_time_s, "outcome": r.outcome, "cpu_s": cpu,
            "tick_us": in_loop[0] / n * 1e6, "physics_us": spent[0] / n * 1e6,
            "rest_us": (in_loop[0] - spent[0]) / n * 1e6, "setup_s": cpu - in_loop[0],
            "rtf_cpu": r.sim_time_s / cpu}


def _run(staged: Path | None, scenario: str, max_time: float) -> dict:
    cmd = [sys.executable, __file__, "--child", scenario, str(max_time)]
    if staged is not None:
        cmd += ["--stage", str(staged)]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=tempfile.gettempdir())
    if out.returncode != 0:
        raise SystemExit(f"bench_tick: the {'baseline' if staged else 'current'} run failed: "
                         f"{out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(baseline: str = "HEAD~1", scenario: str = "case1", max_time: float = 40.0,
            repeats: int = 3) -> dict:
    """Best of `repeats` alternating runs of the current tree and `baseline`."""
    with tempfile.TemporaryDirectory(prefix="bench-tick-") as tmp:
        staged = stage(baseline, Path(tmp))
        runs: dict[str, list[dict]] = {"new": [], "base": []}
        for _ in range(repeats):
            runs["base"].append(_run(staged, scenario, max_time))
            runs["new"].append(_run(None, scenario, max_time))
    best = {k: min(v, key=lambda r: r["cpu_s"]) for k, v in runs.items()}
    return {"baseline": baseline, "scenario": scenario, "max_time": max_time, **best}


def _print(m: dict) -> None:
    b, n = m["base"], m["new"]
    print(f"--truth --bus {m['scenario']}, {m['max_time']:g} s: {n['ticks']} ticks (baseline {b['ticks']}), "
          f"outcome {n['outcome']} (baseline {b['outcome']})")
    print(f"{'µs/tick (CPU)':24s} {'baseline ' + m['baseline']:>18s} {'now':>10s} {'ratio':>8s}")
    for key, name in (("tick_us", "the loop's tick"), ("physics_us", "  MuJoCo stepping"),
                      ("rest_us", "  everything else")):
        print(f"{name:24s} {b[key]:18.1f} {n[key]:10.1f} {b[key] / n[key]:7.2f}x")
    print(f"{'start-up and end (s)':24s} {b['setup_s']:18.2f} {n['setup_s']:10.2f}")
    print(f"{'real-time factor (CPU)':24s} {b['rtf_cpu']:18.2f} {n['rtf_cpu']:10.2f} "
          f"{n['rtf_cpu'] / b['rtf_cpu']:7.2f}x")


def main() -> None:
    if "--child" in sys.argv:
        i = sys.argv.index("--child")
        if "--stage" in sys.argv:
            where = sys.argv[sys.argv.index("--stage") + 1]
            # the editable install's finder would import the working tree: drop it
            sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f)]
            sys.path.insert(0, where)
        print(json.dumps(child(sys.argv[i + 1], float(sys.argv[i + 2]))))
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", default="HEAD~1", help="git revision to compare with")
    ap.add_argument("--scenario", default="case1")
    ap.add_argument("--max-time", type=float, default=40.0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    _print(measure(a.baseline, a.scenario, a.max_time, a.repeats))


if __name__ == "__main__":
    main()
