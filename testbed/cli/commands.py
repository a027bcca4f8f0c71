"""Imports every module that registers sub-commands on `app`."""

from testbed.cli import sim, vision  # noqa: F401
