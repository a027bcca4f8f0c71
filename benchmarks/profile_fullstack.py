"""A flame graph of a full-stack mission (py-spy), of today's code or of an earlier revision.

    .venv/bin/python benchmarks/profile_fullstack.py [--rev REV] [--scenario default] [--max-time 30]
                                                     [--out benchmarks/profiles]

Runs `testbed sim --no-telemetry --no-record` under `py-spy record` (sampling, so the code
runs unchanged; 200 samples/s of the one thread that matters) and writes into `--out`:

- `fullstack-REV.svg`, the flame graph (open it in a browser: click to zoom);
- `fullstack-REV.txt`, the same samples as text: the share of the run under each function
  below `Runtime._loop` (to a depth of 5) and the functions with the most self time.

`--rev` stages that revision whole (benchmarks/baseline.py) and profiles it instead of today's
code, so a before and an after can be made in one sitting. The shares are of all samples,
start-up (imports, the model's build) included.
"""

from __future__ import annotations

import argparse
import collections
import re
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default=None, help="profile this git revision instead of today's code")
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--max-time", type=float, default=30.0)
    ap.add_argument("--rate", type=int, default=200, help="samples per second")
    ap.add_argument("--out", type=Path, default=HERE / "profiles")
    a = ap.parse_args()
    spy = shutil.which("py-spy", path=str(Path(sys.executable).parent)) or shutil.which("py-spy")
    if spy is None:
        sys.exit("profile_fullstack: py-spy is not installed (pip install py-spy)")
    staged = stage_revision(a.rev) if a.rev else None
    name = f"fullstack-{revision(a.rev) if a.rev else revision('HEAD')}"
    a.out.mkdir(parents=True, exist_ok=True)
    sim = command_at(staged, "sim", "--scenario", a.scenario, "--max-time", f"{a.max_time:g}",
                     "--no-telemetry", "--no-record")
    try:
        with tempfile.TemporaryDirectory(prefix="testbed-profile-") as tmp:
            raw = Path(tmp, "raw.txt")
            for fmt, path in (("flamegraph", a.out / f"{name}.svg"), ("raw", raw)):
                subprocess.run([spy, "record", "-r", str(a.rate), "-f", fmt, "-o", str(path), "--", *sim],
                               env=environment_at(staged), cwd=tmp, stdout=subprocess.DEVNULL, check=False)
            (a.out / f"{name}.txt").write_text(
                f"# testbed sim --scenario {a.scenario} --max-time {a.max_time:g} --no-telemetry --no-record, "
                f"py-spy at {a.rate} Hz\n" + summary(raw))
    finally:
        if staged is not None:
            shutil.rmtree(staged, ignore_errors=True)
    print(f"wrote {a.out / name}.svg and .txt")


if __name__ == "__main__":
    main()
