"""docs/tutorial.md as a new user runs it: every command of its `shell` blocks, in order, in a
fresh folder (cwd=tmp_path), on short missions and free loopback ports.

The commands are taken from the page, not copied here, and each must match one rule of RULES (a
command no rule knows fails the test, so the page cannot grow an untested step). A rule says how
the test shortens or confines the command (the page's "How this page is tested" table says the
same to its reader) and what must come of it. `testbed sim` gets `--truth --bus` (poses from the
mock's truth, the devices on the CAN bus: the recording replays, a drive fault acts) and 6 s of
mission time; `testbed montecarlo` 1 s per mission; `testbed sim`, `dashboard` and `ctl` a free
loopback zenoh port and HTTP port in place of 7447 and 8080. The dashboard and a run with
`--wait-start` keep running: they start in the background, and the next command that is not a
`testbed ctl` waits for the background missions to end.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from paths import REPO
from zenoh_nodes import WAIT, eventually

from testbed.telemetry.session import free_port

ROOT = REPO
TUTORIAL = ROOT / "docs" / "tutorial.md"
SIM_SHORT = "--truth --bus --max-time 6"
MC_SHORT = "--max-time 1"
RUN_TIMEOUT = 120.0  # s, bound on any one command; a short mission takes seconds
NOT_PLACED = 3  # testbed sim's exit code for a mission that did not end placed


def tutorial_commands(text: str) -> list[str]:
    """The commands of the page's ```shell blocks, in order: a line each, a trailing `\\`
    joining the next line, a here-document (`<<'EOF'`) running to its end line; whole-line
    comments left out."""
    commands: list[str] = []
    in_block = False
    lines = iter(text.splitlines())
    for line in lines:
        if line.startswith("```"):
            in_block = not in_block and line.strip() == "```shell"
            continue
        if not in_block or not line.strip() or line.lstrip().startswith("#"):
            continue
        cmd = line
        while cmd.endswith("\\"):
            cmd = cmd[:-1] + next(lines).strip()
        if m := re.search(r"<<-?\s*'?(\w+)'?", cmd):
            body = []
            for more in lines:
                body.append(more)
                if more.strip() == m.group(1):
                    break
            cmd = "\n".join([cmd, *body])
        commands.append(cmd)
    return commands


@dataclass
class Session:
    """The test's terminal: the folder, the ports, what has run and what has been shown."""

    cwd: Path
    zport: int
    hport: int
    env: dict[str, str]
    background: list[tuple[str, subprocess.Popen, Path]] = field(default_factory=list)
    dashboard: subprocess.Popen | None = None
    shown: set[str] = field(default_factory=set)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zport}"

    def run(self, cmd: str) -> subprocess.CompletedProcess:
        return subprocess.run(["bash", "-c", cmd], cwd=self.cwd, env=self.env, capture_output=True, text=True,
                              timeout=RUN_TIMEOUT)

    def start(self, cmd: str) -> tuple[subprocess.Popen, Path]:
        """The command in the background, its output to a file (a pipe nobody reads could fill)."""
        log = self.cwd / f"background-{len(self.background)}-{cmd.split()[1]}.log"
        with log.open("w") as out:
            proc = subprocess.Popen(["bash", "-c", f"exec {cmd}"], cwd=self.cwd, env=self.env, stdout=out,
                                    stderr=subprocess.STDOUT)
        return proc, log

    def finish_missions(self) -> None:
        """Wait for the background missions (bounded), and check each as a foreground one."""
        for cmd, proc, log in self.background:
            proc.wait(timeout=RUN_TIMEOUT)
            check_sim(self, cmd, subprocess.CompletedProcess(cmd, proc.returncode, log.read_text(), ""))
            if self.dashboard is not None:  # the run's telemetry reached the dashboard's subscription
                got = _get(self, "/api/stats")
                assert got is not None, "the dashboard stopped serving"
                stats = json.loads(got[1])
                assert stats["received"] > 0 and stats["malformed"] == 0, stats
                self.shown.add("dashboard received")
        self.background.clear()

    def stop_all(self) -> None:
        for proc in [p for _, p, _ in self.background] + ([self.dashboard] if self.dashboard else []):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=WAIT)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def _said(proc: subprocess.CompletedProcess) -> str:
    return f"exit {proc.returncode}\n{proc.stdout}{proc.stderr}"


def _expect(cmd: str, proc: subprocess.CompletedProcess, code: int) -> None:
    assert proc.returncode == code, f"{cmd!r}: expected exit {code}, got {_said(proc)}"


def _option(cmd: str, name: str) -> str | None:
    words = shlex.split(cmd)
    return words[words.index(name) + 1] if name in words[:-1] else None


def check_sim(s: Session, cmd: str, proc: subprocess.CompletedProcess) -> None:
    _expect(cmd, proc, NOT_PLACED)
    out = proc.stdout
    assert "phase alignment (start)" in out, out  # the progress, piped: one line per phase change
    assert re.search(r"mission '[\w-]+' \(seed \d+, state: truth, devices: bus\)", out), out
    record = _option(cmd, "--record")
    if record:
        assert (s.cwd / record).stat().st_size > 0, f"{cmd!r}: no recording at {record}"
    json_path = _option(cmd, "--json")
    res = json.loads((s.cwd / json_path).read_text()) if json_path else None
    if res is not None and res.get("faults"):
        # the safe stop: the trip in the summary, the stop and the rest in the result JSON
        trip = res["safety_trips"][0]
        assert res["outcome"] == "aborted" and res["reason"] == trip["reason"], res
        assert re.search(rf"safety trip\s+│ {trip['reason']} at [\d.]+ s, safe \d+ ms later", out), out
        assert res["stop"]["tripped"] and res["stop"]["cause"] == trip["reason"], res["stop"]
        assert res["rest"]["reached"] and res["rest"]["contacts"] == 0, res["rest"]
        assert "stop of the base" in out and "at rest" in out, out
        s.shown.add("safe stop")
    else:
        assert re.search(r"outcome\s+│ timeout", out), out  # cut at --max-time 6
        s.shown.add("live run" if "--wait-start" in cmd else "demo")


def sim(s: Session, cmd: str) -> None:
    cmd = f"{cmd} {SIM_SHORT} --listen {s.endpoint}"
    if "--wait-start" in cmd:
        s.background.append((cmd, *s.start(cmd)))
        return
    s.finish_missions()
    check_sim(s, cmd, s.run(cmd))


def _get(s: Session, path: str) -> tuple[int, str] | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{s.hport}{path}", timeout=WAIT) as r:
            return r.status, r.read().decode()
    except OSError:  # not serving yet
        return None


def dashboard(s: Session, cmd: str) -> None:
    s.dashboard, _ = s.start(f"{cmd} --port {s.hport} --connect {s.endpoint}")
    page = eventually(lambda: _get(s, "/"))
    assert page is not None, "the dashboard's page was never served"
    status, html = page
    assert status == 200 and "<title>testbed dashboard</title>" in html, html[:400]
    s.shown.add("dashboard page")


def _answered(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess | None:
    """The reply of a node past its start-up (an early status may still say `starting`)."""
    started = proc.returncode == 0 and re.search(r"^state\s+starting$", proc.stdout, re.M) is None
    return proc if started else None


def ctl(s: Session, cmd: str) -> None:
    cmd = f"{cmd} --connect {s.endpoint}"
    proc = eventually(lambda: _answered(s.run(cmd)))
    assert proc, f"{cmd!r}: no accepted reply within {2 * WAIT:g} s: {_said(s.run(cmd))}"
    if " status" in cmd:
        assert re.search(r"^state\s+(waiting|running)$", proc.stdout, re.M), proc.stdout
        assert re.search(r"^detail\.safety\s+armed$", proc.stdout, re.M), proc.stdout
        s.shown.add("ctl status")
    elif " start" in cmd:
        assert proc.stdout.startswith("start: accepted"), proc.stdout
        s.shown.add("ctl start")


def replay(s: Session, cmd: str) -> None:
    s.finish_missions()
    proc = s.run(cmd)
    _expect(cmd, proc, 0)
    assert "identical: every command of every tick as recorded" in proc.stdout, proc.stdout
    m = re.search(r"replayed (\d+) ticks", proc.stdout)
    assert m and int(m.group(1)) > 1000, proc.stdout  # 6 s at 250 Hz, less the start-up
    s.shown.add("replay")


def report(s: Session, cmd: str) -> None:
    proc = s.run(cmd)
    _expect(cmd, proc, 0)
    png = s.cwd / re.search(r"wrote (\S+\.png)", proc.stdout).group(1)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    s.shown.add("report")


def montecarlo(s: Session, cmd: str) -> None:
    s.finish_missions()
    cmd = f"{cmd} {MC_SHORT}"
    proc = s.run(cmd)
    _expect(cmd, proc, 1)  # ten missions cut at 1 s: none placed, the acceptance not met
    n = int(_option(cmd, "--n"))
    assert f"Monte Carlo: {n} of {n} missions" in proc.stdout, _said(proc)
    assert "acceptance not met" in proc.stdout, proc.stdout
    out = s.cwd / (_option(cmd, "--out") or "runs/montecarlo-truth")
    assert len((out / "results.jsonl").read_text().splitlines()) == n
    s.shown.add("campaign table")


def shell(s: Session, cmd: str) -> None:
    s.finish_missions()
    _expect(cmd, s.run(cmd), 0)


def jq(s: Session, cmd: str) -> None:
    if shutil.which("jq", path=s.env["PATH"]) is None:
        return  # the fields it shows are checked on the result JSON (check_sim)
    proc = s.run(cmd)
    _expect(cmd, proc, 0)
    assert json.loads(proc.stdout)["rest"]["reached"], proc.stdout


RULES: list[tuple[str, Callable[[Session, str], None]]] = [
    (r"source \.venv/bin/activate$", lambda s, cmd: None),
    (r"testbed sim( |$)", sim),
    (r"testbed dashboard( |$)", dashboard),
    (r"testbed ctl (status|start)( |$)", ctl),
    (r"testbed replay ", replay),
    (r"testbed report ", report),
    (r"testbed montecarlo ", montecarlo),
    (r"cat > [\w.-]+ <<'EOF'\n", shell),
    (r"jq ", jq),
]
# what the page must take a user through, each seen to work above
SHOWN = {"demo", "dashboard page", "ctl status", "ctl start", "live run", "dashboard received", "replay",
         "report", "safe stop", "campaign table"}
NEXT = ("bring-up.md", "configuration.md", "architecture.md", "campaigns.md")


def test_the_commands_are_read_from_the_shell_blocks():
    text = ("```shell\nmake demo\n# a comment\ntestbed sim \\\n  --truth\n```\n```text\nnot a command\n```\n"
            "```shell\ncat > a.toml <<'EOF'\nx = 1\nEOF\njq . a.json\n```\n")
    assert tutorial_commands(text) == ["make demo", "testbed sim --truth", "cat > a.toml <<'EOF'\nx = 1\nEOF",
                                       "jq . a.json"]


def test_the_tutorial_runs_as_written(tmp_path):
    text = TUTORIAL.read_text(encoding="utf-8")
    commands = tutorial_commands(text)
    unknown = [c for c in commands if not any(re.match(p, c.replace("make demo", "testbed sim")) for p, _ in RULES)]
    assert not unknown, f"commands of docs/tutorial.md no rule of this test runs: {unknown}"
    assert [n for n in NEXT if f"({n}" not in text] == [], "the page's where-to-go-next links"

    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "COLUMNS": "80", "NO_COLOR": "1", "MPLCONFIGDIR": str(tmp_path / ".matplotlib")}  # writes stay here
    s = Session(tmp_path, free_port(), free_port(), env)
    try:
        for cmd in commands:
            cmd = re.sub(r"^make demo$", "testbed sim --scenario default", cmd)
            next(run for p, run in RULES if re.match(p, cmd))(s, cmd)
        s.finish_missions()
    finally:
        s.stop_all()
    assert SHOWN - s.shown == set(), f"docs/tutorial.md no longer shows {sorted(SHOWN - s.shown)}"
