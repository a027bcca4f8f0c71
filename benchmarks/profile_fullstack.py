"""A flame graph of a full-stack mission (py-spy), of today's code or of an earlier revision.

    .venv/bin/python benchmarks/profile_fullstack.py [--rev REV] [--scenario default] [--max-time 30]
                                                     [--out benchmarks/profiles]

Runs `testbed sim --no-telemetry --no-record` under `py-spy record` (sampling, so the code
runs unchanged; 200 samples/s of the one thread that matters) and writes into `--out`:

- `fullstack-REV.svg`, the flame graph (open it in a browser: click to zoom);
- `fullstack-REV.txt`, the same samples as text: the share of the run under each function
  below `Runtime._loop` (to a depth of 5) and the functions with the most self time.

`--native` samples the C frames too (py-spy's libunwind) and adds two tables to the text: the
loop's time by the layer it was spent in (the interpreter, numpy, OpenCV, MuJoCo, BLAS, libc)
and by room (the innermost frame of ours: camera, vision, EKF, physics, CAN, control, loop,
scoring), and what that means for the real-time factor (of one more run, without the sampler):
its bound if the numeric rooms (camera, vision, EKF, model, physics but MuJoCo's own step) cost
nothing, and how much faster they would have to be for 5x with the rest unchanged.

`--rev` stages that revision whole (benchmarks/baseline.py) and profiles it instead of today's
code, so a before and an after can be made in one sitting. The shares are of all samples,
start-up (imports, the model's build) included.
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import resource
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from baseline import command_at, environment_at, revision, stage_revision

HERE = Path(__file__).resolve().parent
ROOT_FRAME = "Runtime._loop"


def _frame(f: str) -> str:
    return re.sub(r":\d+\)$", ")", f)  # one node per function, not per line


def _samples(raw: Path) -> list[tuple[list[str], int]]:
    out = []
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if stack:
            out.append(([_frame(f) for f in stack.split(";")], int(n)))
    return out


def summary(raw: Path, depth: int = 5, min_share: float = 0.003, n_self: int = 40) -> str:
    """The text view of py-spy's raw (collapsed-stack) output: the tree under `Runtime._loop`
    and the top self times, each as a share of all samples."""
    samples = _samples(raw)
    total = sum(n for _, n in samples) or 1
    tree: dict = {}
    own: collections.Counter = collections.Counter()
    for frames, n in samples:
        own[frames[-1]] += n
        at = next((i for i, f in enumerate(frames) if f.startswith(ROOT_FRAME)), None)
        if at is None:
            continue
        node = tree
        for f in frames[at:at + depth + 1]:
            entry = node.setdefault(f, [0, {}])
            entry[0] += n
            node = entry[1]
    lines = [f"# {total} samples", f"## under {ROOT_FRAME}"]

    def walk(node: dict, indent: int) -> None:
        for name, (n, children) in sorted(node.items(), key=lambda kv: -kv[1][0]):
            if n / total >= min_share:
                lines.append(f"{'  ' * indent}{100 * n / total:5.1f} % {name}")
                walk(children, indent + 1)

    walk(tree, 0)
    lines.append("## self time")
    lines += [f"{100 * n / total:5.1f} % {name}" for name, n in own.most_common(n_self)]
    return "\n".join(lines) + "\n"


# The room of a sample: its innermost frame in one of our folders, by file.
ROOMS = (("camera", r"mocksim/camera"), ("vision", r"estimation/(vision|markers|marker_edges|camera_model)"),
         ("EKF", r"estimation/ekf|testbed/loop/fusion"), ("physics", r"mocksim/(plant|imperfections)"),
         ("CAN", r"drivers/|mocksim/(can_|cia402)|testbed/canproto|testbed/backends"),
         ("control", r"control/"), ("loop and safety", r"testbed/loop/"), ("scoring", r"testbed/mission/"),
         ("model", r"testbed/model/"))
# What compiled kernels could take to ~0 (everything but MuJoCo's own step in "physics").
NUMERIC = ("camera", "vision", "EKF", "physics", "model")
# The layer of a sample: the library its leaf frame is in (a Python frame: the interpreter).
LAYERS = (("MuJoCo", r"mujoco"), ("OpenCV", r"cv2|opencv"), ("BLAS/LAPACK", r"openblas|lapack"),
          ("numpy", r"numpy|_multiarray|umath"), ("libc/libm", r"libc\.so|libm\.so|ld-linux"))
# A native sample in the vDSO is the loop thread at a clock read (TickTimer's thread_time, 1 µs
# a call measured) when py-spy stopped it: where it waited, not what it spent. Left out.
WAITING = r"\[vdso\]"
TARGET_RTF = 5.0


def _layer(leaf: str) -> str:
    if re.search(r"\.py(:\d+)?\)$", leaf) or "<frozen" in leaf:
        return "Python interpreter"
    return next((name for name, pat in LAYERS if re.search(pat, leaf)), "other C")


def _room(frames: list[str]) -> str:
    for f in reversed(frames):
        for name, pat in ROOMS:
            if re.search(pat, f):
                return name
    return "other"


def breakdown(raw: Path, sim_s: float | None = None, cpu_s: float | None = None) -> str:
    """The loop's samples by layer and by room (a `--native` run), and what the numeric rooms
    would have to become for the real-time factor to reach TARGET_RTF with the rest unchanged.
    The factor is in CPU time, sim_s over the loop's share of cpu_s (a run's process CPU time,
    start-up included): the machine's other load does not count in it."""
    layers: collections.Counter = collections.Counter()
    rooms: collections.Counter = collections.Counter()
    mujoco = waiting = loop = busy = 0
    for frames, n in _samples(raw):
        if re.search(WAITING, frames[-1]):
            waiting += n
            continue
        busy += n
        if not any(f.startswith(ROOT_FRAME) for f in frames):
            continue
        loop += n
        layer = _layer(frames[-1])
        layers[layer] += n
        rooms[_room(frames)] += n
        mujoco += n if layer == "MuJoCo" else 0
    loop = loop or 1
    lines = [f"## the loop by layer (leaf frame's library; {waiting} samples at a clock read left out)"]
    lines += [f"{100 * n / loop:5.1f} % {name}" for name, n in layers.most_common()]
    lines.append("## the loop by room (innermost frame of ours)")
    lines += [f"{100 * n / loop:5.1f} % {name}" for name, n in rooms.most_common()]
    numeric = (sum(rooms[r] for r in NUMERIC) - mujoco) / loop
    lines.append(f"## numeric rooms ({', '.join(NUMERIC)}) but MuJoCo's step: {100 * numeric:.1f} % of the loop; "
                 f"the rest {100 * (1 - numeric):.1f} %")
    if sim_s and cpu_s:
        rtf = sim_s / (cpu_s * loop / max(busy, 1))
        lines.append(f"{sim_s:g} s simulated in {cpu_s:.1f} s of process CPU, {100 * loop / max(busy, 1):.0f} % of it "
                     f"in the loop: {rtf:.2f}x real time in CPU time")
        lines.append(f"the numeric rooms at no cost: {1 / (1 - numeric):.2f} times faster, "
                     f"at most {rtf / (1 - numeric):.2f}x")
        room_for_numeric = 1 / TARGET_RTF - (1 - numeric) / rtf  # s of CPU per simulated s left to them
        lines.append(f"{TARGET_RTF:g}x with the rest unchanged: the numeric rooms "
                     + (f"{numeric / rtf / room_for_numeric:.0f}x faster than today" if room_for_numeric > 0
                        else "cannot reach it even at no cost"))
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default=None, help="profile this git revision instead of today's code")
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--max-time", type=float, default=30.0)
    ap.add_argument("--rate", type=int, default=200, help="samples per second")
    ap.add_argument("--out", type=Path, default=HERE / "profiles")
    ap.add_argument("--native", action="store_true",
                    help="sample C frames too; add the layer and room tables (name: fullstack-REV-native)")
    a = ap.parse_args()
    spy = shutil.which("py-spy", path=str(Path(sys.executable).parent)) or shutil.which("py-spy")
    if spy is None:
        sys.exit("profile_fullstack: py-spy is not installed (pip install py-spy)")
    staged = stage_revision(a.rev) if a.rev else None
    name = f"fullstack-{revision(a.rev) if a.rev else revision('HEAD')}" + ("-native" if a.native else "")
    a.out.mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryDirectory(prefix="testbed-profile-") as tmp:
            raw, result = Path(tmp, "raw.txt"), Path(tmp, "result.json")
            sim = command_at(staged, "sim", "--scenario", a.scenario, "--max-time", f"{a.max_time:g}",
                             "--no-telemetry", "--no-record", "--json", str(result))
            spy_opts = ["-r", str(a.rate)] + (["--native"] if a.native else [])
            for fmt, path in (("flamegraph", a.out / f"{name}.svg"), ("raw", raw)):
                subprocess.run([spy, "record", *spy_opts, "-f", fmt, "-o", str(path), "--", *sim],
                               env=environment_at(staged), cwd=tmp, stdout=subprocess.DEVNULL, check=False)
            sim_s = cpu_s = None
            if a.native:  # the CPU time of a run without the sampler (which stops the process to unwind)
                before = resource.getrusage(resource.RUSAGE_CHILDREN)
                subprocess.run(sim, env=environment_at(staged), cwd=tmp, stdout=subprocess.DEVNULL, check=False)
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu_s = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
                sim_s = json.loads(result.read_text()).get("sim_time_s") if result.exists() else None
            (a.out / f"{name}.txt").write_text(
                f"# testbed sim --scenario {a.scenario} --max-time {a.max_time:g} --no-telemetry --no-record, "
                f"py-spy at {a.rate} Hz{' --native' if a.native else ''}\n"
                + (breakdown(raw, sim_s, cpu_s) if a.native else "") + summary(raw))
    finally:
        if staged is not None:
            shutil.rmtree(staged, ignore_errors=True)
    print(f"wrote {a.out / name}.svg and .txt")


if __name__ == "__main__":
    main()
