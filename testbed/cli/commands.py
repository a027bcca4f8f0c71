"""Imports every module that registers sub-commands on `app`."""

from testbed.cli import bridge, ctl, dashboard, drives, faults, montecarlo, replay, run, sim, vision  # noqa: F401
