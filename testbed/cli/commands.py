"""Imports every module that registers sub-commands on `app`."""

from testbed.cli import run, sim, vision  # noqa: F401
