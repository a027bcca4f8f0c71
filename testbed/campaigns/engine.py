"""Where a campaign's missions run: this machine's process pool, or a Dask cluster.

Both campaign kinds (`testbed montecarlo`, `testbed faults`) hand their jobs to an engine and
take the results back one at a time as they finish, in any order, so the progress bar moves
and a Monte Carlo line is on disk as soon as its mission ends (resume works the same on
every engine).

- `LocalPool`: a `multiprocessing` pool of `workers` processes (one: this process).
- `DaskEngine`: a Dask distributed client, on a running scheduler (`--scheduler
  tcp://HOST:8786`, workers started by hand with `dask worker`) or on a SLURM cluster that
  dask-jobqueue starts from the `[cluster]` section (`--cluster slurm`). Each mission is one
  task; the scheduler re-runs the tasks of a worker that is lost (up to its
  `distributed.scheduler.allowed-failures`), so a dead node costs time, not missions.

Every result comes back with its `Provenance`: the code revision that ran it and the worker.
The revision is checked on the worker, in the task: a worker whose code is not the
campaign's fails the task with both revisions named, and the campaign stops there (the
finished runs are kept) rather than mixing two versions of the controller in one set of
figures.
"""

from __future__ import annotations

import multiprocessing
import os
import re
import socket
import subprocess
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache, partial
from pathlib import Path
from typing import Any, Protocol

from testbed.config import ClusterConfig

CLUSTERS = ("slurm",)
SCHEDULER_RE = re.compile(r"^(tcp|tls|ucx|inproc)://[^\s/]+(:\d+)?$")
CONNECT_TIMEOUT_S = 30.0  # s a client waits for the scheduler before the campaign gives up


class EngineError(Exception):
    """An engine that cannot run the campaign: bad address, no dask, another revision, a lost task."""


class RevisionError(EngineError):
    """A worker whose code is not the campaign's."""


@dataclass(frozen=True)
class Provenance:
    """Who ran one result: the code revision and the worker (a Dask address, or host/pid)."""

    revision: str
    worker: str


@cache
def code_revision() -> str:
    """The code this process runs: `git describe --always --dirty` of the source tree it was
    imported from (`-dirty`: uncommitted changes), else the installed package's version.

    Cached: a process keeps the code it imported, whatever the tree does afterwards."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=here,
                             capture_output=True, text=True, timeout=10, check=False)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    from importlib.metadata import PackageNotFoundError, version  # noqa: PLC0415

    try:
        return f"testbed {version('testbed')}"
    except PackageNotFoundError:
        return "unknown"


def worker_name() -> str:
    """This process as a worker: its Dask address inside a Dask worker, else host/pid."""
    try:
        from distributed import get_worker  # noqa: PLC0415

        return str(get_worker().address)
    except (ImportError, ValueError):  # no dask, or not inside a Dask task
        return f"{socket.gethostname()}/{os.getpid()}"


def run_checked(runner: Callable[[Any], Any], revision: str, job: Any) -> tuple[Any, Provenance]:
    """One job on a worker, refused when the worker's code is not the campaign's `revision`."""
    here = code_revision()
    if here != revision:
        raise RevisionError(f"worker {worker_name()} runs revision {here}, the campaign revision {revision}: "
                            f"install {revision} there (or run the campaign from {here})")
    return runner(job), Provenance(here, worker_name())


class Engine(Protocol):
    def imap(self, runner: Callable[[Any], Any], jobs: list) -> Iterator[tuple[Any, Provenance]]:
        """Each job's (result, provenance), as they finish."""
        ...


@dataclass(frozen=True)
class LocalPool:
    """This machine: `workers` processes (1: in this process)."""

    workers: int = 2

    def imap(self, runner: Callable[[Any], Any], jobs: list) -> Iterator[tuple[Any, Provenance]]:
        task = partial(run_checked, runner, code_revision())
        if self.workers == 1 or len(jobs) <= 1:
            yield from map(task, jobs)
            return
        # forkserver, not fork: the campaign may run in a process that already has threads
        # (zenoh, OpenCV, MuJoCo in an xdist worker or the dashboard); a forked child would
        # inherit their locks held and their threads gone. The server forks clean workers.
        ctx = multiprocessing.get_context("forkserver")
        with ctx.Pool(min(self.workers, len(jobs))) as pool:
            yield from pool.imap_unordered(task, jobs)


class DaskEngine:
    """A Dask distributed client: one task per job, results as they complete."""

    def __init__(self, client: Any, where: str):
        self.client, self.where = client, where

    def imap(self, runner: Callable[[Any], Any], jobs: list) -> Iterator[tuple[Any, Provenance]]:
        from distributed import as_completed  # noqa: PLC0415

        revision = code_revision()
        # pure=False: two jobs never share a key, a re-run campaign never reuses an old result.
        futures = {self.client.submit(run_checked, runner, revision, job, pure=False): job for job in jobs}
        try:
            for fut in as_completed(futures, loop=self.client.loop):
                yield _result(fut, futures[fut], self.where)
        finally:
            self.client.cancel(list(futures))


def _result(fut: Any, job: Any, where: str) -> tuple[Any, Provenance]:
    from distributed import KilledWorker  # noqa: PLC0415

    try:
        return fut.result()
    except RevisionError as e:
        raise RevisionError(f"{where}: {e}") from None
    except KilledWorker:
        raise EngineError(f"{where}: job {job} was running on every worker that died while it ran, "
                          "up to the scheduler's allowed failures (distributed.scheduler.allowed-failures): "
                          "it may kill its worker (memory, a crash); see the workers' logs") from None
    except Exception as e:  # noqa: BLE001  e.g. a worker without the testbed package: named, one line
        raise EngineError(f"{where}: job {job} failed on the worker: {type(e).__name__}: {e}") from None


def check_scheduler(address: str) -> None:
    if not SCHEDULER_RE.match(address):
        raise EngineError(f"--scheduler {address!r}: expected a Dask scheduler address such as tcp://HOST:8786")


def _need_dask(option: str) -> None:
    try:
        import distributed  # noqa: F401, PLC0415
    except ImportError:
        raise EngineError(f"{option} needs Dask distributed: pip install 'testbed[campaigns]'") from None


def slurm_options(cluster: ClusterConfig) -> dict:
    """dask-jobqueue's SLURMCluster arguments from the `[cluster]` section (None: its default)."""
    opts = {"cores": cluster.cores, "memory": cluster.memory, "processes": cluster.processes,
            "walltime": cluster.walltime, "queue": cluster.queue, "account": cluster.account,
            "job_extra_directives": list(cluster.job_extra_directives),
            "job_script_prologue": list(cluster.job_script_prologue), "python": cluster.python,
            "interface": cluster.interface, "local_directory": cluster.local_directory,
            "log_directory": cluster.log_directory, "job_name": "testbed-campaign",
            # No dashboard pages on the cluster's scheduler, and its HTTP server (health only
            # then) on the scheduler's own interface: dask's default ":8787" is every interface.
            "scheduler_options": {"dashboard": False, "dashboard_address": None}}
    return {k: v for k, v in opts.items() if v is not None}


def open_slurm(cluster: ClusterConfig) -> Any:
    """A SLURMCluster from `[cluster]` (its scheduler runs in this process), not yet scaled."""
    _need_dask("--cluster slurm")
    try:
        from dask_jobqueue import SLURMCluster  # noqa: PLC0415
    except ImportError:
        raise EngineError("--cluster slurm needs dask-jobqueue: pip install 'testbed[campaigns]'") from None
    return SLURMCluster(**slurm_options(cluster))


@contextmanager
def open_engine(*, workers: int = 2, scheduler: str | None = None, cluster: str | None = None,
                cluster_config: ClusterConfig | None = None) -> Iterator[Engine]:
    """The engine the campaign's options ask for; `EngineError` when it cannot be had."""
    if workers < 1:
        raise EngineError(f"--workers {workers}: need at least one")
    if scheduler is not None and cluster is not None:
        raise EngineError("choose one of --scheduler or --cluster")
    if cluster is not None and cluster not in CLUSTERS:
        raise EngineError(f"--cluster {cluster!r}: expected one of {', '.join(CLUSTERS)}")
    if scheduler is None and cluster is None:
        yield LocalPool(workers)
        return
    if scheduler is not None:
        check_scheduler(scheduler)
        _need_dask("--scheduler")
    from distributed import Client  # noqa: PLC0415

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise EngineError(f"--scheduler {scheduler}: cannot connect: {e}") from None
        with client:
            yield DaskEngine(client, f"scheduler {scheduler}")
        return
    cfg = cluster_config or ClusterConfig()
    with open_slurm(cfg) as slurm:
        slurm.scale(jobs=cfg.jobs)
        with Client(slurm, set_as_default=False) as client:
            yield DaskEngine(client, f"SLURM cluster {slurm.scheduler_address}")
