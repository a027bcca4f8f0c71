"""Imports every module that registers sub-commands on `app`."""

from testbed.cli import bridge, bus, camera, ctl, dashboard, devices, faults, montecarlo, replay, run, sim, vision  # noqa: F401
