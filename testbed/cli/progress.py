"""Live progress of a run for the CLI, printed by an observer of the loop (the loop never prints).

On a terminal: one rich live line (phase and step, run time, real-time factor, ETA, trips) with
each phase change and safety trip printed above it as it happens. Off a terminal (a pipe, a
file, CI): one plain line per phase change, per safety trip and per 10 % of the run. Quiet:
nothing. The summary the command prints at the end is its own.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from rich.console import Console
from rich.live import Live
from rich.text import Text

if TYPE_CHECKING:
    from testbed.control.supervisor import Supervisor, SupervisorStatus
    from testbed.loop.runtime import Runtime
    from testbed.messages import RobotState

MODES = ("live", "plain", "quiet")
REFRESH_S = 0.25  # wall time between redraws of the live line


def progress_mode(console: Console, quiet: bool) -> str:
    """live on a terminal, plain lines off one, quiet when asked."""
    if quiet:
        return "quiet"
    return "live" if console.is_terminal else "plain"


def _clock(seconds: float) -> str:
    s = max(0, round(seconds))
    return f"{s // 60}:{s % 60:02d}" if s < 3600 else f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class MissionProgress:
    """A Runtime observer showing how far a run is (see the module docstring).

    The percentages are of the run's expected end when it is known (`expect`: a replay's
    recording ends there), which also gives the ETA, else of `limit_s`, the longest the run may
    take from its first supervisor tick (the time limit). `bind(runtime)` lets it see the
    safety stage's trips; `close()` ends the live line before the summary is printed.
    """

    def __init__(self, console: Console, mode: str, *, limit_s: float | None = None,
                 wall: Callable[[], float] = time.perf_counter):
        if mode not in MODES:
            raise ValueError(f"progress mode {mode!r}: expected one of {', '.join(MODES)}")
        self.console, self.mode, self.wall = console, mode, wall
        self.limit_s = limit_s
        self._t_end: float | None = None  # the expected end, run clock
        self._runtime: Runtime | None = None
        self._live: Live | None = None
        self._t0: float | None = None
        self._w0 = 0.0
        self._drawn = -math.inf  # wall time of the last redraw
        self._phase: str | None = None
        self._step = ""
        self._t = 0.0
        self._tenths = 0  # 10 % marks printed
        self._trips = 0  # safety trips printed

    # -- how long the run is expected to be -------------------------------------------------
    def expect(self, t_end: float) -> None:
        """The run's expected end on the run clock (a replay: the recording's last tick)."""
        self._t_end = t_end

    def bind(self, runtime: Runtime) -> None:
        self._runtime = runtime

    # -- the observer -----------------------------------------------------------------------
    def on_supervisor(self, t: float, state: RobotState, status: SupervisorStatus, sup: Supervisor) -> None:
        if self.mode == "quiet":
            return
        if self._t0 is None:
            self._start(t)
        self._t = t
        self._step = status.step
        for e in status.events:  # every transition, also two within one tick (alignment → abort)
            to = e.detail.get("to", status.phase.value) if e.kind == "phase" else None
            if to is not None and to != self._phase:  # not task → task (grasped, released)
                self._phase = to
                self._say(e.t, f"phase {to} ({e.reason})")
        if status.phase.value != self._phase:  # a transition without its event
            self._phase = status.phase.value
            self._say(t, f"phase {self._phase}")
        self._new_trips()
        frac = self.fraction(t)
        if frac is not None:
            while self._tenths < min(10, math.floor(frac * 10 + 1e-9)):
                self._tenths += 1
                if self.mode == "plain":
                    self._print(self._tenth_line(t))
        if self._live is not None and self.wall() - self._drawn >= REFRESH_S:
            self._redraw()

    def close(self) -> None:
        """Stop the live line (the final summary follows in the console's normal flow)."""
        if self._live is not None:
            self._new_trips()
            self._live.stop()
            self._live = None

    def __enter__(self) -> MissionProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- figures ----------------------------------------------------------------------------
    def fraction(self, t: float) -> float | None:
        """How far the run is, 0..1, against its expected end or its bound (None: neither known)."""
        if self._t0 is None:
            return None
        end = self._end()
        if end is None or end <= self._t0:
            return None
        return min(1.0, max(0.0, (t - self._t0) / (end - self._t0)))

    def realtime_factor(self, t: float) -> float | None:
        if self._t0 is None:
            return None
        dw = self.wall() - self._w0
        return (t - self._t0) / dw if dw > 0 and t > self._t0 else None

    def eta_s(self, t: float) -> float | None:
        """Wall seconds to the expected end at the real-time factor so far (None: not expected)."""
        rtf, end = self.realtime_factor(t), self._end()
        if self._t_end is None or rtf is None or end is None:
            return None
        return max(0.0, end - t) / rtf

    def line(self, t: float) -> str:
        """The live line's text."""
        rtf, eta = self.realtime_factor(t), self.eta_s(t)
        parts = [f"{self._phase or 'starting'}" + (f" · {self._step}" if self._step else ""),
                 f"t {t:7.2f} s", "real time ×" + ("—" if rtf is None else f"{rtf:.1f}")]
        if eta is not None:
            parts.append(f"ETA {_clock(eta)}")
        elif self.limit_s is not None:
            parts.append(f"limit {self.limit_s:g} s")
        parts.append(f"trips {self._trips}")
        return "  ".join(parts)

    # -- output -----------------------------------------------------------------------------
    def _end(self) -> float | None:
        if self._t_end is not None:
            return self._t_end
        return None if self.limit_s is None or self._t0 is None else self._t0 + self.limit_s

    def _start(self, t: float) -> None:
        self._t0, self._w0 = t, self.wall()
        if self.mode == "live":
            self._live = Live(Text(self.line(t)), console=self.console, auto_refresh=False, transient=True)
            self._live.start()

    def _redraw(self) -> None:
        self._drawn = self.wall()
        self._live.update(Text(self.line(self._t)), refresh=True)

    def _new_trips(self) -> None:
        history = self._runtime.safety.history if self._runtime is not None else []
        for rec in history[self._trips:]:
            self._trips += 1
            self._say(rec.t_detect, f"safety trip: {rec.reason.value}")

    def _tenth_line(self, t: float) -> str:
        rtf = self.realtime_factor(t)
        of = "of the expected run" if self._t_end is not None else f"of the {self.limit_s:g} s limit"
        eta = self.eta_s(t)
        return (f"{t:8.2f} s  {self._tenths * 10:3d} % {of}, real time ×" + ("—" if rtf is None else f"{rtf:.1f}")
                + ("" if eta is None else f", ETA {_clock(eta)}"))

    def _say(self, t: float, what: str) -> None:
        """A phase change or a trip: a line of its own in either mode."""
        self._print(f"{t:8.2f} s  {what}")
        if self._live is not None:
            self._redraw()

    def _print(self, text: str) -> None:
        _print(self.console, text)


class RunsProgress:
    """Progress of a campaign of runs (the fault matrix's rows): each finished run's line as it
    finishes, in either mode; off a terminal also a line per 10 % of the runs (on one, the
    campaign's progress bar shows the count and the ETA)."""

    def __init__(self, console: Console, mode: str, total: int, what: str = "runs",
                 wall: Callable[[], float] = time.perf_counter):
        if mode not in MODES:
            raise ValueError(f"progress mode {mode!r}: expected one of {', '.join(MODES)}")
        self.console, self.mode, self.total, self.what, self.wall = console, mode, total, what, wall
        self.done = 0
        self._w0 = wall()
        self._tenths = 0

    def finished(self, line: str) -> None:
        """One run is over; `line` says which and how it went."""
        self.done += 1
        if self.mode == "quiet":
            return
        _print(self.console, f"{self.done:3d}/{self.total}  {line}")
        if self.mode != "plain" or self.total <= 0:
            return
        tenths = math.floor(10 * self.done / self.total + 1e-9)
        if tenths > self._tenths:  # a 10 % mark passed (a run may be more than 10 % of a small campaign)
            self._tenths = tenths
            spent = self.wall() - self._w0
            left = spent / self.done * (self.total - self.done)
            _print(self.console, f"{100 * self.done / self.total:3.0f} % of the {self.total} {self.what}, "
                                 f"{_clock(spent)} spent" + (f", ETA {_clock(left)}" if self.done < self.total else ""))


def _print(console: Console, text: str) -> None:
    console.print(text, markup=False, highlight=False, emoji=False, soft_wrap=True)
