"""Ctrl-C and SIGTERM as a stop event for the commands that serve until stopped (`testbed
dashboard`, `testbed foxglove-bridge`)."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event that Ctrl-C or SIGTERM sets, for the block's time (the handlers are given back).

    Entered before a server starts: its threads can serve the first requests before the
    command's thread reaches its wait (a busy machine), and a Ctrl-C then is an orderly stop
    too, not a KeyboardInterrupt out of the command. A second Ctrl-C raises KeyboardInterrupt,
    to get out of a start-up that hangs."""
    stop = threading.Event()

    def on_signal(*_: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
