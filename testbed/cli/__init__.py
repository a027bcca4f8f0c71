"""The `testbed` command line: one typer app, sub-commands in modules of this package."""

from testbed.cli.main import app, main

__all__ = ["app", "main"]
