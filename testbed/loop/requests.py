"""What others ask of a running loop: the operator's commands (start, abort, e-stop, target,
drive fault reset) and the process's stop (Ctrl-C, SIGTERM), and the loop's state they are
judged against.

A request is judged when it is made (`Reply`: accepted, and why) and queued; the loop takes
the queue between ticks and applies what it holds at the next tick (`Runtime.request_*`).
The queue is a `queue.SimpleQueue`, whose `put` is safe from any thread and from a signal
handler that interrupts the loop's own thread.
"""

from __future__ import annotations

import math
import queue
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

import numpy as np

from testbed.messages import Event


class RuntimeState(Enum):
    """Where a run is: starting (bus, drives, estimator, arming) → waiting (armed, for the
    operator's start) → running → stopping (the mission over: braking, settling) → ended."""

    STARTING = "starting"
    WAITING = "waiting"
    RUNNING = "running"
    STOPPING = "stopping"
    ENDED = "ended"


HOLDING = (RuntimeState.WAITING, RuntimeState.STOPPING)  # the drives hold, nothing moves: resets allowed
BEFORE_START = (RuntimeState.STARTING, RuntimeState.WAITING)  # the target may still change


class Reply(NamedTuple):
    """A request's answer when it is made: accepted (queued for the next tick) or refused, and why."""

    accepted: bool
    why: str


@dataclass(frozen=True)
class Request:
    """One queued request: `kind` (estop, abort, start, stop, target, fault_reset) and its value."""

    kind: str
    value: object = None


class RequestQueue:
    """Requests made between ticks (any thread, a signal handler), in order."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[Request] = queue.SimpleQueue()

    def put(self, kind: str, value: object = None) -> None:
        self._q.put(Request(kind, value))

    def take(self) -> list[Request]:
        """Everything queued so far, oldest first."""
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out


class RequestDesk:
    """The Runtime's side of the requests: each judged against the run's state when made,
    queued, and applied by the loop (`_apply_requests`) between ticks. The Runtime gives it
    `state`, `io`, `safety`, `ctl`, `resets` and `events`."""

    def _init_requests(self) -> None:
        self.state = RuntimeState.STARTING  # the status queryable reports it
        self._requests = RequestQueue()
        self._start_asked = False  # a start was accepted (judged at once, applied at the next tick)
        self._started = False
        self._estop = False  # operator e-stop, latched
        self._abort: str | None = None
        self._stop: str | None = None  # Ctrl-C / SIGTERM: "sigint" / "sigterm"

    def _operator(self, what: str, detail: Mapping | None) -> None:
        """The operator's accepted command as an event (sent with the tick's other events)."""
        self.events.append(Event(self.io.now(), "operator", what, dict(detail or {})))

    def request_estop(self, detail: Mapping | None = None) -> Reply:
        """cmd/estop: latched; the safety stage trips at the next tick, whatever the state."""
        self._requests.put("estop")
        self._operator("estop", detail)
        return Reply(True, "e-stop latched: valves closed, drives holding")

    def request_abort(self, note: str | None = None, detail: Mapping | None = None) -> Reply:
        """cmd/abort: the mission aborted at the next tick (safe state, then the stop)."""
        if self.state in (RuntimeState.ENDED, RuntimeState.STOPPING):
            return Reply(False, f"the mission has {self.state.value}")
        self._requests.put("abort", note or "operator")
        self._operator("abort", detail)
        return Reply(True, "aborting: safe state, then stop")

    def request_start(self, detail: Mapping | None = None) -> Reply:
        """cmd/start: the mission of a run armed and waiting starts at the next tick."""
        if self.state is not RuntimeState.WAITING or self._start_asked:
            state = ("starting the mission" if self._start_asked and self.state is RuntimeState.WAITING
                     else self.state.value)
            return Reply(False, f"not waiting for a start (runtime is {state})")
        if self.safety.active:
            return Reply(False, "safety tripped: " + ", ".join(r.value for r in self.safety.active))
        self._start_asked = True
        self._requests.put("start")
        self._operator("start", detail)
        return Reply(True, "mission starting")

    def request_set_target(self, target, detail: Mapping | None = None) -> Reply:
        """cmd/target: where the rod goes (x, y, θ), before the mission starts."""
        if self.state not in BEFORE_START:
            return Reply(False, f"the target is set before the start (runtime is {self.state.value})")
        target = np.asarray(target, float)
        self._requests.put("target", target)
        self._operator("target", detail)
        x, y, th = target
        return Reply(True, f"target set to x {x:.3f} m, y {y:.3f} m, θ {math.degrees(th):.1f}°")

    def request_fault_reset(self, joint: str | None = None, detail: Mapping | None = None) -> Reply:
        """cmd/fault_reset: reset a latched drive fault (CiA 402 transition 15) while the run
        holds (waiting for its start, or stopped after the mission with no burn under way).
        The outcome is an event at the next ticks: `drive` `fault_reset` (cleared), or
        `fault_reset_failed` naming the drive and its EMCY."""
        reply = self.resets.judge(self.state, self.safety.braking, joint)
        if reply.accepted:
            self._requests.put("fault_reset", joint or "")
            self._operator("fault_reset", detail)
        return reply

    def request_stop(self, why: str) -> None:
        """The process is asked to end ("sigterm", "sigint"): the mission's orderly stop."""
        self._requests.put("stop", why)

    def _apply_requests(self) -> None:
        for r in self._requests.take():
            if r.kind == "estop":
                self._estop = True
            elif r.kind == "abort":
                self._abort = r.value
            elif r.kind == "start":
                self._started = True
            elif r.kind == "stop":
                self._stop = r.value
            elif r.kind == "target":
                self.ctl.supervisor.target = r.value
            elif r.kind == "fault_reset":
                self.resets.requested = r.value

    @property
    def estop_latched(self) -> bool:
        return self._estop


__all__ = ["BEFORE_START", "HOLDING", "Reply", "Request", "RequestDesk", "RequestQueue", "RuntimeState"]
