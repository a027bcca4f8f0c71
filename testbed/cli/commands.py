"""Imports every module that registers sub-commands on `app`."""

from testbed.cli import (  # noqa: F401
    bridge,
    bus,
    camera,
    ctl,
    dashboard,
    devices,
    drives,
    faults,
    montecarlo,
    motion,
    replay,
    run,
    sim,
    vision,
)
