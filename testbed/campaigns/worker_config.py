"""The config a campaign's worker process runs its missions with, loaded once per path.

Each worker imports the stack itself and runs many missions: the TOML is parsed and
validated on the first mission that names it, not on every one.
"""

from __future__ import annotations

from functools import cache

from testbed.config import TestbedConfig, load_config


@cache
def worker_config(path: str | None) -> TestbedConfig:
    """The config at `path` (None: the default), parsed once in this process."""
    return load_config(path)
