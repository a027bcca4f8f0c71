"""Imports every module that registers sub-commands on `app`."""

from testbed.cli import sim  # noqa: F401
