"""Imports every module that registers sub-commands on `app`."""

from testbed.cli import ctl, replay, run, sim, vision  # noqa: F401
