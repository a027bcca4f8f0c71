"""Coming to rest after a stop: the safe state's figures, as measured.

On an air-bearing table the safe state is the base at rest and clear of everything, not
"valves closed": a base left with its speed coasts on. From a stop's start (a safety trip,
or the mission's end: an abort, the back-away done) a `RestWatch` takes samples of the base
centroid, its speed and rate, whether the valves are closed, and the clearance, and says
since when the base has been at rest (speed at most `stop_speed` and rate at most `stop_rate`
with the valves closed, and staying so). Speed and rate are judged on their means over the
last `window` seconds: a gyro's white noise (0.04 °/s a sample at 200 Hz) would take a base
turning at 0.15 °/s in and out of rest at every other sample.

The same code reads two sources: the mock's truth (the result of `testbed sim`) and the
estimate (the loop's end, the result of `testbed run`, the `safety` topic).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class RestFigures:
    """How a stop ended. Times on the run's clock (s)."""

    reached: bool  # at rest at the last sample
    t_s: float | None  # since when the base has been at rest (None: not at rest)
    t_stop_s: float  # the stop's start
    speed_m_s: float | None  # centroid speed at the last sample, mean over the window (None: no sample)
    rate_deg_s: float | None  # base rate at the last sample, mean over the window
    # The farthest the centroid got from where it was at the stop's start, until it came to
    # rest: the stopping distance of a braking stop (noise in an estimate does not add up, as
    # it would in a path length; a drift below the stop speed after rest is not travel).
    travel_m: float
    min_clearance_m: float | None  # least clearance after the stop's start (None: none measured)
    cause: str  # the trip reason, or the mission's end reason

    def as_dict(self) -> dict:
        return asdict(self)


class RestWatch:
    """Samples of the base after a stop's start; `figures()` gives its RestFigures."""

    def __init__(self, stop_speed: float, stop_rate: float, window: float = 0.1):
        self.stop_speed, self.stop_rate, self.window = stop_speed, stop_rate, window
        self.t_stop: float | None = None
        self.cause = ""
        self._origin: np.ndarray | None = None
        self._recent: deque[tuple[float, float, float]] = deque()  # (t, speed, rate) in the window
        self._travel = 0.0
        self._travel_at_rest: float | None = None
        self._min_clear = math.inf
        self._speed: float | None = None
        self._rate: float | None = None
        self._t_rest: float | None = None

    @property
    def started(self) -> bool:
        return self.t_stop is not None

    @property
    def at_rest_since(self) -> float | None:
        """Since when the base has been at rest (None: not at rest, or no stop yet)."""
        return self._t_rest

    def start(self, t: float, cause: str, centroid: np.ndarray | None = None) -> None:
        """The stop begins at t; `centroid` where the base is then (None: from the first sample)."""
        self.t_stop, self.cause = t, cause
        self._origin = None if centroid is None else np.asarray(centroid, float).copy()

    def sample(self, t: float, centroid: np.ndarray, speed: float, rate: float, quiet: bool,
               clearance: float | None = None) -> None:
        """The base at t (table frame, SI); `quiet`: every valve closed."""
        if self.t_stop is None:
            return
        c = np.asarray(centroid, float)
        if self._origin is None:
            self._origin = c.copy()
        self._travel = max(self._travel, float(np.linalg.norm(c - self._origin)))
        if clearance is not None:
            self._min_clear = min(self._min_clear, float(clearance))
        recent = self._recent
        recent.append((t, float(speed), float(rate)))
        while recent[0][0] < t - self.window + 1e-9:
            recent.popleft()
        mean_speed = sum(x[1] for x in recent) / len(recent)
        mean_rate = sum(x[2] for x in recent) / len(recent)
        self._speed, self._rate = mean_speed, mean_rate
        at_rest = quiet and mean_speed <= self.stop_speed and abs(mean_rate) <= self.stop_rate
        if not at_rest:
            self._t_rest = self._travel_at_rest = None
        elif self._t_rest is None:
            self._t_rest, self._travel_at_rest = t, self._travel

    def figures(self) -> RestFigures | None:
        """The stop's figures so far; None before a stop."""
        if self.t_stop is None:
            return None
        return RestFigures(
            reached=self._t_rest is not None, t_s=self._t_rest, t_stop_s=self.t_stop,
            speed_m_s=self._speed, rate_deg_s=None if self._rate is None else math.degrees(self._rate),
            travel_m=self._travel if self._travel_at_rest is None else self._travel_at_rest,
            min_clearance_m=self._min_clear if math.isfinite(self._min_clear) else None, cause=self.cause)


__all__ = ["RestFigures", "RestWatch"]
