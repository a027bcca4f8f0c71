"""Campaigns on a Dask cluster (testbed.campaigns.engine): a LocalCluster of separate worker
processes, scheduler and workers on 127.0.0.1, no dashboard, gives the same result lines as
the local pool for the same seeds; a worker killed mid-campaign loses no mission; a worker on
another code revision is refused naming both; the SLURM job script follows [cluster]."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import pytest
from rich.console import Console
from typer.testing import CliRunner

import testbed.campaigns.engine as engine
import testbed.campaigns.fault_matrix as fm
import testbed.campaigns.montecarlo as mc
from testbed.campaigns.fault_matrix import SEED
from testbed.cli import faults, montecarlo  # noqa: F401  registers the commands
from testbed.cli.main import app
from testbed.config import ClusterConfig, default_config

distributed = pytest.importorskip("distributed")

RUNNER = CliRunner()
QUIET = Console(file=open("/dev/null", "w"))  # noqa: SIM115  the progress bar, not under test
# Four truth-mode missions, cases 1-4, cut at 2 s of simulated time: short, and still each one a
# mission of its own (scenario, imperfections, model error drawn from its seed).
CAMPAIGN = mc.Campaign(n=4, mode="truth", max_time=2.0)
# What depends on the machine running a mission, not on the mission.
VOLATILE = {"wall_time_s", "realtime_factor", "timing", "worker"}


def lines(out) -> dict[int, dict]:
    """The campaign's result lines by seed, without what depends on the machine."""
    runs = [json.loads(x) for x in (out / mc.RESULTS).read_text().splitlines()]
    assert len(runs) == len({r["seed"] for r in runs}), "a seed written twice"
    return {r["seed"]: {k: v for k, v in r.items() if k not in VOLATILE} for r in runs}


def canned_row(job: fm.Job) -> fm.Row:
    """A fault-matrix row without its mission (the engine is under test, not the row)."""
    return fm.Row(job.kind, job.phase, None, 0.0, note=f"ran with seed {job.seed}")


class KillAfterFirst:
    """The Dask engine, with the worker holding the most missions killed (SIGKILL, as a node
    that dies) once the first result is in."""

    def __init__(self, inner: engine.DaskEngine):
        self.inner, self.killed, self.lost = inner, None, []

    def imap(self, runner, jobs):
        results = self.inner.imap(runner, jobs)
        yield next(results)
        client = self.inner.client
        busy = {w: keys for w, keys in client.processing().items() if keys}
        self.killed = max(busy, key=lambda w: len(busy[w]))
        self.lost = list(busy[self.killed])
        pid = client.run(os.getpid, workers=[self.killed])[self.killed]
        os.kill(pid, signal.SIGKILL)
        yield from results


def test_a_campaign_on_a_dask_cluster(tmp_path, monkeypatch):
    """One cluster for every check (a cluster and the pool's reference cost most of the time):
    the same lines as the local pool, a killed worker's missions re-run, another revision refused."""
    runs = mc.run_campaign(CAMPAIGN, tmp_path / "pool", workers=2, console=QUIET)
    assert [r["seed"] for r in runs] == [0, 1, 2, 3]
    assert {r["kind"] for r in runs} == {1, 2, 3, 4} and {r["outcome"] for r in runs} == {"timeout"}
    reference = lines(tmp_path / "pool")
    here = engine.code_revision()
    assert {r["revision"] for r in reference.values()} == {here}
    # Its HTTP server on loopback and a free port: dask's 8787 may be another cluster's (or the
    # SLURM test's, on the other xdist worker), and None would still try 8787 first.
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False}) as cluster:
        address = cluster.scheduler_address
        # Through the command line: the lines of the pool, each from a worker of the cluster.
        out = tmp_path / "dask"
        r = RUNNER.invoke(app, ["montecarlo", "--n", "4", "--truth", "--max-time", "2", "--out", str(out),
                                "--scheduler", address])
        assert r.exit_code == 1, r.output  # 2 s missions do not place: the acceptance fails, the campaign ran
        assert lines(out) == reference
        runs = [json.loads(x) for x in (out / mc.RESULTS).read_text().splitlines()]
        assert {x["worker"] for x in runs} <= set(cluster.scheduler_info["workers"])
        assert all(x["worker"].startswith("tcp://127.0.0.1:") for x in runs)

        # A worker killed after the first result: every mission comes back, the same.
        with distributed.Client(address, set_as_default=False) as client:
            kill = KillAfterFirst(engine.DaskEngine(client, "test cluster"))
            runs = mc.run_campaign(CAMPAIGN, tmp_path / "kill", console=QUIET, engine=kill)
        assert kill.killed is not None and kill.lost, "no worker held a mission when one was killed"
        assert [r["seed"] for r in runs] == [0, 1, 2, 3]
        assert lines(tmp_path / "kill") == reference
        after_kill = [json.loads(x) for x in (tmp_path / "kill" / mc.RESULTS).read_text().splitlines()][1:]
        assert len(after_kill) == 3 and all(r["worker"] != kill.killed for r in after_kill)

        # The fault matrix on the same engine: every row back, in its order, stamped.
        with distributed.Client(address, set_as_default=False) as client:
            rows = fm.run_matrix(["estop", "imu_silent"], ["alignment", "task"], tmp_path / "faults",
                                 console=QUIET, runner=canned_row, engine=engine.DaskEngine(client, "test"))
        assert [(x.kind, x.phase) for x in rows] == [("estop", "alignment"), ("estop", "task"),
                                                      ("imu_silent", "alignment"), ("imu_silent", "task")]
        assert {x.revision for x in rows} == {here} and all(x.worker.startswith("tcp://127.0.0.1:") for x in rows)
        assert all(x.note == f"ran with seed {SEED}" for x in rows)

        # The campaign's side believes it runs other code; the workers check against it and refuse.
        monkeypatch.setattr(engine, "code_revision", lambda: "v0.0-other")
        out = tmp_path / "other"
        r = RUNNER.invoke(app, ["montecarlo", "--n", "2", "--truth", "--max-time", "1", "--out", str(out),
                                "--scheduler", address])
        text = " ".join(r.output.split())
        assert r.exit_code == 2, r.output
        assert f"scheduler {address}: worker tcp://127.0.0.1:" in text
        assert f"runs revision {here}, the campaign revision v0.0-other" in text
        assert "--resume continues" in text and "Traceback" not in r.output
        assert (out / mc.RESULTS).read_text() == ""


def test_engine_options_are_checked_in_one_line(tmp_path):
    for cmd in (["montecarlo", "--n", "2", "--truth"], ["faults", "--kinds", "estop", "--phases", "alignment"]):
        for args, message in (
                (["--scheduler", "127.0.0.1:8786"], "--scheduler '127.0.0.1:8786': expected a Dask scheduler "
                                                    "address such as tcp://HOST:8786"),
                (["--cluster", "pbs"], "--cluster 'pbs': expected one of slurm"),
                (["--cluster", "slurm", "--scheduler", "tcp://127.0.0.1:8786"],
                 "choose one of --scheduler or --cluster")):
            r = RUNNER.invoke(app, [*cmd, *args, "--out", str(tmp_path / "x")])
            assert r.exit_code == 2, (cmd, args, r.output)
            assert message in " ".join(r.output.split()), (cmd, args, r.output)
            assert "Traceback" not in r.output


def test_without_dask_the_options_say_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed raises ImportError
    for cmd in (["montecarlo", "--n", "2", "--truth"], ["faults", "--kinds", "estop", "--phases", "alignment"]):
        r = RUNNER.invoke(app, [*cmd, "--scheduler", "tcp://127.0.0.1:8786", "--out", str(tmp_path / "x")])
        assert r.exit_code == 2, r.output
        assert "--scheduler needs Dask distributed: pip install 'testbed[campaigns]'" in " ".join(r.output.split())
    assert not (tmp_path / "x" / mc.RESULTS).exists()


def test_a_summary_names_the_revisions_behind_its_figures():
    runs = [{"seed": s, "outcome": "timeout", "revision": rev} for s, rev in enumerate(("abc", "abc", "def"))]
    assert mc.summarize(runs, mc.Campaign(n=3))["revisions"] == {"abc": 2, "def": 1}


def test_faults_repeats_its_engine_option():
    assert fm.command_line(["estop"], ["task"], Path("runs/f"), 2, None, scheduler="tcp://lab-1:8786") == (
        "testbed faults --phases task --kinds estop --scheduler tcp://lab-1:8786 --out runs/f")
    assert fm.command_line(["estop"], ["task"], Path("runs/f"), 2, None, cluster="slurm") == (
        "testbed faults --phases task --kinds estop --cluster slurm --out runs/f")


def test_the_slurm_job_follows_the_cluster_section():
    psutil = pytest.importorskip("psutil")  # with distributed (the campaigns extra)
    cfg = ClusterConfig(jobs=3, cores=4, processes=4, memory="8GiB", walltime="1-00:00:00", queue="compute",
                        account="lab", job_extra_directives=["--qos=normal"],
                        job_script_prologue=["source /opt/testbed/.venv/bin/activate"],
                        python="/opt/testbed/.venv/bin/python", interface="lo")
    assert default_config().cluster == ClusterConfig()
    with engine.open_slurm(cfg) as slurm:  # its scheduler on lo: 127.0.0.1; no job submitted
        script = slurm.job_script()
        address = slurm.scheduler_address
        listening = {c.laddr.ip for c in psutil.Process().net_connections("tcp") if c.status == psutil.CONN_LISTEN}
    assert address.startswith("tcp://127.0.0.1:")
    assert listening == {"127.0.0.1"}, listening  # its HTTP server too (dask's default: every interface)
    head = [x for x in script.splitlines() if x.startswith("#SBATCH")]
    assert head == ["#SBATCH -J testbed-campaign", "#SBATCH -p compute", "#SBATCH -A lab", "#SBATCH -n 1",
                    "#SBATCH --cpus-per-task=4", "#SBATCH --mem=8G", "#SBATCH -t 1-00:00:00",
                    "#SBATCH --qos=normal"]
    body = script.splitlines()
    start = body.index("source /opt/testbed/.venv/bin/activate")
    worker = body[start + 1]
    assert worker.startswith(f"/opt/testbed/.venv/bin/python -m distributed.cli.dask_worker {address} ")
    assert "--nworkers 4" in worker and "--nthreads 1" in worker and "--interface lo" in worker
