"""Time stamps from another clock (a camera's, a CAN adapter's) onto the run's clock.

A device stamps each frame on its own clock; the frame reaches us some
transfer time later. The offset run − device is taken as the smallest
(arrival − stamp) seen over the last `window` seconds: the fastest frame is
taken to have arrived at once, the device's own spacing of its frames is
kept, and a slow drift between the two clocks (crystals differ by tens of
ppm) is followed as the window moves on. A sliding-window minimum (a
monotonic deque) keeps each frame O(1).
"""

from __future__ import annotations

import math
from collections import deque


class StampMap:
    """`map(arrival, stamp)`: the stamp on the run's clock (see the module docstring)."""

    def __init__(self, window: float = 10.0):
        self.window = window
        self._mins: deque[tuple[float, float]] = deque()  # (arrival, offset), offsets increasing

    def map(self, arrival: float, stamp: float) -> float:
        off = arrival - stamp
        while self._mins and self._mins[-1][1] >= off:
            self._mins.pop()
        self._mins.append((arrival, off))
        while self._mins[0][0] < arrival - self.window:
            self._mins.popleft()
        return stamp + self._mins[0][1]

    @property
    def offset(self) -> float | None:
        return self._mins[0][1] if self._mins else None


def usable(stamp: float | None) -> bool:
    return stamp is not None and stamp > 0 and math.isfinite(stamp)
