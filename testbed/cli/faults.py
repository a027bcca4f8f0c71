"""`testbed faults`: the fault matrix (testbed.campaigns.fault_matrix).

Exit code 0 when every row passes, 1 when any fails (the table and matrix.json say which and
why), 2 on bad usage, 130 when interrupted.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.console import Console

from testbed.cli.main import app, console, err_console, fail, load_or_fail
from testbed.cli.progress import RunsProgress, progress_mode

if TYPE_CHECKING:
    from testbed.campaigns.fault_matrix import Row


def _choices(value: str | None, known: tuple[str, ...], option: str) -> list[str]:
    """A comma list of known names (all of them when omitted), or a one-line failure."""
    if value is None:
        return list(known)
    names = [v.strip() for v in value.split(",") if v.strip()]
    unknown = [n for n in names if n not in known]
    if not names:
        fail(f"{option} {value!r}: empty list; choose from {', '.join(known)}")
    if unknown:
        fail(f"{option} {value!r}: unknown {', '.join(map(repr, unknown))}; choose from {', '.join(known)}")
    return list(dict.fromkeys(names))


def row_line(r: Row) -> str:
    """A finished row of the matrix in one line: the fault, its trip, pass or not."""
    trip = "no trip" if not r.detected else f"trip {r.reason}" + (
        "" if r.detect_s is None else f" {r.detect_s * 1e3:.0f} ms after the injection")
    return f"{r.kind} at {r.phase}: {trip}; " + ("pass" if r.passed else "FAIL: " + "; ".join(r.problems))


@app.command("faults")
def faults(
    phases: str = typer.Option(None, "--phases", help="comma list of alignment, acquisition, task (default all)"),
    kinds: str = typer.Option(None, "--kinds", help="comma list of fault kinds (default every kind the mock "
                                                    "injects)"),
    workers: int = typer.Option(2, "--workers", help="processes running missions on this machine"),
    scheduler: str = typer.Option(None, "--scheduler", help="run on a Dask cluster: its scheduler's address, "
                                                            "tcp://HOST:8786; --out on a folder the workers "
                                                            "share (docs/campaigns.md)"),
    cluster: str = typer.Option(None, "--cluster", help="run on a cluster that dask-jobqueue starts: slurm, "
                                                        "with the config's cluster section"),
    out: Path = typer.Option(Path("runs/faults"), "--out", help="folder of the recordings and matrix.json"),
    doc: Path = typer.Option(None, "--doc", help="also write the table as markdown here "
                                                 "(docs/fault-matrix.md)"),
    seed: int = typer.Option(1, "--seed", help="seed of the missions (mock imperfections, noise)"),
    config: Path = typer.Option(None, "--config", "-c", help="testbed TOML (embedded default when omitted)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress while it runs, only the table"),
) -> None:
    """Inject every fault at each mission phase, full stack; table of detection, safe state, recording."""
    from testbed.campaigns import fault_matrix as fm  # noqa: PLC0415  keeps `testbed --help` fast
    from testbed.campaigns.engine import EngineError, open_engine  # noqa: PLC0415
    from testbed.mission.scenario import FAULT_KINDS  # noqa: PLC0415

    phase_list = _choices(phases, tuple(fm.PHASES), "--phases")
    kind_list = _choices(kinds, FAULT_KINDS, "--kinds")
    if workers < 1:
        fail(f"--workers {workers}: need at least one")
    cfg = load_or_fail(config)  # every problem of a bad config now, not once per worker
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        fail(f"--out {out}: cannot create the folder: {e.strerror}")
    command = fm.command_line(kind_list, phase_list, out, workers, doc, seed,
                              str(config) if config is not None else None, scheduler=scheduler, cluster=cluster)
    wall0 = time.perf_counter()
    mode = progress_mode(err_console, quiet)
    progress = RunsProgress(err_console, mode, len(kind_list) * len(phase_list), "rows")
    try:
        with open_engine(workers=workers, scheduler=scheduler, cluster=cluster,
                         cluster_config=cfg.cluster) as engine:
            rows = fm.run_matrix(kind_list, phase_list, out, workers=workers, seed=seed,
                                 config=str(config) if config is not None else None,
                                 console=err_console if mode == "live" else Console(stderr=True, quiet=True),
                                 engine=engine, on_row=lambda r: progress.finished(row_line(r)))
    except EngineError as e:
        fail(f"{e}; no matrix written")
    except KeyboardInterrupt:
        err_console.print("interrupted: no matrix written", highlight=False)
        raise typer.Exit(130) from None
    doc_json = fm.matrix_doc(rows, command, time.perf_counter() - wall0, seed=seed)
    _write_matrix(rows, doc_json, cfg, out, doc)
    raise typer.Exit(0 if doc_json["passed"] else 1)


def _write_matrix(rows: list[Row], doc_json: dict, cfg, out: Path, doc: Path | None) -> None:
    """The table and the failing rows on the console; matrix.json and the markdown written."""
    from testbed.campaigns import fault_matrix as fm  # noqa: PLC0415  keeps `testbed --help` fast

    console.print(fm.rich_table(rows))
    for r in rows:
        if not r.passed:
            console.print(f"FAILED {r.kind} at {r.phase}: {'; '.join(r.problems)}", highlight=False,
                          markup=False, soft_wrap=True)
    try:
        fm.write_json(doc_json, out / fm.MATRIX_JSON)
        if doc is not None:
            doc.write_text(fm.markdown(doc_json, rows, cfg), encoding="utf-8")
    except OSError as e:
        fail(f"{e.filename}: cannot write: {e.strerror}")
    console.print(f"written: {out / fm.MATRIX_JSON}" + (f", {doc}" if doc is not None else "")
                  + f" ({doc_json['wall_time_s']:.0f} s)", highlight=False, soft_wrap=True)
