"""A held key as the jog's deadman, from a terminal in cbreak mode.

A held key arrives as the terminal's auto-repeat: one press, a pause (the repeat delay,
250-600 ms), then a press every 30-40 ms. The deadman counts as held once two presses came
within the repeat delay (so a single tap moves nothing) and for as long as presses keep
coming within `gap`; letting go is seen `gap` after the last repeat. `gap` (60 ms) sits
above the repeat interval and keeps the stop within the jog's 100 ms.
"""

from __future__ import annotations

import os
import select
import sys
import termios
import time
import tty

from testbed.drivers.bringup import Deadman


class KeyDeadman:
    """Alive while `key` is held in this terminal (and while `also` is alive)."""

    def __init__(self, also: Deadman, key: str = " ", gap: float = 0.06, repeat_delay: float = 0.7,
                 clock=time.monotonic):
        self.also, self.key, self.gap, self.repeat_delay, self.clock = also, key, gap, repeat_delay, clock
        self._fd = sys.stdin.fileno()
        self._saved = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)
        self._presses: list[float] = []
        self._held = False

    def _read(self) -> None:
        while select.select([self._fd], [], [], 0)[0]:
            chunk = os.read(self._fd, 64).decode(errors="ignore")
            if not chunk:
                return
            now = self.clock()
            self._presses += [now] * chunk.count(self.key)
        self._presses = self._presses[-2:]

    def alive(self, t: float) -> bool:
        self._read()
        now = self.clock()
        p = self._presses
        if not p or now - p[-1] > (self.gap if self._held else self.repeat_delay):
            self._held = False
        elif len(p) == 2 and p[1] - p[0] <= self.repeat_delay:
            self._held = True
        return self._held and self.also.alive(t)

    def close(self) -> None:
        termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
