"""An earlier revision's code imported beside today's: the benchmarks' baseline, same run.

`import_at(rev, folder, module)` copies the `.py` files of a repository folder as they were
at git revision `rev` into a temporary package and imports `module` from it. Relative
imports inside the folder resolve to the old copies; absolute ones (`testbed.config`,
`testbed.model`, ...) to today's code, so only the folder's own code is the old one; with
`package` (the folder's import name, e.g. "testbed.estimation") its absolute imports of its
own modules resolve to the old copies too.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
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
                if package:
                    src = src.replace(f"{package}.".encode(), f"{pkg}.".encode())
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
