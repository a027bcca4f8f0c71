"""Imports every module that registers sub-commands on `app`."""

from testbed.cli import bridge, camera, ctl, dashboard, devices, faults, montecarlo, replay, run, sim, vision  # noqa: F401
