"""Imports every module that registers sub-commands on `app`."""

from testbed.cli import bridge, ctl, dashboard, faults, montecarlo, replay, run, sim, vision  # noqa: F401
