"""An earlier revision's code imported beside today's: the benchmarks' baseline, same run.

`import_at(rev, folder, module)` copies the `.py` files of a repository folder as they were
at git revision `rev` into a temporary package and imports `module` from it. Relative
imports inside the folder resolve to the old copies; absolute ones (`testbed.config`,
`testbed.model`, ...) to today's code, so only the folder's own code is the old one; with
`package` (the folder's import name, e.g. "testbed.estimation") its absolute imports of its
own modules resolve to the old copies too.

`stage_revision(rev)` stages a whole revision instead, for the benchmarks that run an old
revision's CLI beside today's (bench_revision.py, profile_fullstack.py).
"""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
_made: dict[tuple[str, str, str | None], str] = {}


def import_at(rev: str, folder: str, module: str, package: str | None = None) -> types.ModuleType:
    """`folder/module.py` as of git revision `rev` (its folder's files at that revision).

    Raises RuntimeError naming the revision when git cannot give it (no repository, an
    unknown revision)."""
    key = (rev, folder, package)
    pkg = _made.get(key)
    if pkg is None:
        try:
            names = subprocess.run(["git", "ls-tree", "--name-only", f"{rev}:{folder}"], cwd=ROOT,
                                   capture_output=True, text=True, check=True).stdout.split()
        except (OSError, subprocess.CalledProcessError) as e:
            raise RuntimeError(f"baseline: git has no {folder}/ at revision {rev!r} in {ROOT}: "
                               f"{getattr(e, 'stderr', '') or e}".strip()) from None
        pkg = f"baseline_{folder.replace('/', '_')}_{len(_made)}"
        where = Path(tempfile.mkdtemp(prefix="testbed-baseline-")) / pkg
        where.mkdir()
        (where / "__init__.py").write_text("")
        for name in names:
            if name.endswith(".py") and name != "__init__.py":
                src = subprocess.run(["git", "show", f"{rev}:{folder}/{name}"], cwd=ROOT,
                                     capture_output=True, check=True).stdout
                if package:  # `testbed.x.mod` and `from testbed.x import mod` alike
                    src = src.replace(f"{package}.".encode(), f"{pkg}.".encode())
                    src = src.replace(f"from {package} import".encode(), f"from {pkg} import".encode())
                (where / name).write_bytes(src)
        sys.path.insert(0, str(where.parent))
        _made[key] = pkg
    return importlib.import_module(f"{pkg}.{module}")


def revision(rev: str) -> str:
    """The short hash of `rev` (for the printed table), or `rev` itself if git cannot say."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return rev


# The subsystem folders pyproject's package-dir maps into the `testbed` package.
SUBSYSTEMS = ("drivers", "estimation", "control", "mocksim")


def stage_revision(rev: str) -> Path:
    """The whole code of git revision `rev` in its installed layout (`testbed/` with the
    subsystem folders inside, as pyproject's package-dir maps them), in a temporary folder:
    `command_at(folder, ...)` runs its CLI. Raises RuntimeError naming the revision when git
    cannot give it."""
    where = Path(tempfile.mkdtemp(prefix=f"testbed-{rev}-"))
    src = where / "src"
    src.mkdir()
    try:
        archive = subprocess.run(["git", "archive", rev], cwd=ROOT, capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    except (OSError, subprocess.CalledProcessError) as e:
        raise RuntimeError(f"baseline: git cannot give revision {rev!r} in {ROOT}: "
                           f"{getattr(e, 'stderr', b'').decode(errors='replace') or e}".strip()) from None
    shutil.copytree(src / "testbed", where / "testbed")
    for name in SUBSYSTEMS:
        shutil.copytree(src / name, where / "testbed" / name)
    return where


def command_at(staged: Path | None, *args: str) -> list[str]:
    """The command line of `testbed ARGS...` on a staged revision's code (None: today's),
    with this interpreter and its installed libraries. `-S` keeps the site folder's editable
    finder, which maps `testbed` to today's checkout, out; the libraries come from PYTHONPATH
    (`environment_at`)."""
    run = "import sys; from testbed.cli.main import main; sys.argv[0] = 'testbed'; main()"
    if staged is None:
        return [sys.executable, "-c", run, *args]
    return [sys.executable, "-S", "-c", run, *args]


def environment_at(staged: Path | None) -> dict[str, str]:
    """The environment for `command_at(staged, ...)`: the staged code first, then this
    interpreter's site-packages."""
    env = dict(os.environ)
    if staged is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(staged), sysconfig.get_paths()["purelib"]])
    return env
