"""The layering holds on the import graph: import-linter's contracts in pyproject.toml.

The subsystem folders live at the repository root and are mapped into `testbed` by
pyproject's package-dir; grimp walks the root package's directory only, so the installed
layout (testbed/ with drivers/, estimation/, control/, mocksim/ inside) is staged in a
temporary folder and lint-imports runs on it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from paths import REPO

ROOT = REPO
SUBSYSTEMS = ("drivers", "estimation", "control", "mocksim")


def stage_installed_layout(dest: Path) -> Path:
    """testbed/ as pip installs it, the subsystem folders inside it (sources only)."""
    pkg = dest / "testbed"
    only_sources = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "testbed", pkg, ignore=only_sources)
    for name in SUBSYSTEMS:
        shutil.copytree(ROOT / name, pkg / name, ignore=only_sources)
    return dest


def test_the_import_contracts_hold(tmp_path):
    stage = stage_installed_layout(tmp_path)
    lint = Path(sys.executable).with_name("lint-imports")
    # cwd and PYTHONPATH on the staged copy: the editable install's finder would map the
    # subsystems back to the repository, where grimp does not look
    out = subprocess.run([str(lint), str(ROOT / "pyproject.toml"), "--no-cache"],
                         cwd=stage, env={**os.environ, "PYTHONPATH": str(stage)},
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Contracts: 3 kept, 0 broken." in out.stdout, out.stdout
