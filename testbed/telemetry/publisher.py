"""A node's telemetry over zenoh: publishers that never block the control loop, rate limits
on the run's clock, its liveliness token, and the `config` / `status` / `cmd/*` queryables.

Threading: nothing here runs Python in a zenoh callback. Queries land in bounded
ring channels inside zenoh and are answered by `Telemetry.poll()`, which the runtime
calls once per supervisor tick from its own loop; so command handlers run in the
loop's thread, between ticks, and an e-stop is acted on within one tick.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import zenoh

from testbed.config import TestbedConfig
from testbed.json_payload import encode
from testbed.telemetry.commands import Handler, dispatch
from testbed.telemetry.keys import EVERY, ON_CHANGE, QUERYABLES, REFRESH, TOPICS, alive_key, key, topic_rates
from testbed.telemetry.payloads import config_payload, status_payload


class RateLimiter:
    """Admits samples at most `rate_hz` per second of *run* time (the payload's t),
    on a fixed grid so a 50 Hz topic on a 250 Hz loop takes every 5th tick.

    Deterministic (no wall clock): the same run publishes the same samples.
    """

    def __init__(self, rate_hz: float):
        if not rate_hz > 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate_hz}")
        self.period = 1.0 / rate_hz
        self._next: float | None = None

    def would_admit(self, t: float) -> bool:
        # tick times are sums of floats: allow a hair of slack on the grid
        return self._next is None or t >= self._next - 1e-6 * self.period

    def admit(self, t: float) -> bool:
        eps = 1e-6 * self.period
        if not self.would_admit(t):
            return False
        nxt = (self._next if self._next is not None else t) + self.period
        # after a gap (or a clock jump) restart the grid from now instead of bursting
        self._next = nxt if nxt > t + eps else t + self.period
        return True


class ChangeFilter:
    """Admits a sample only when its content (all but `t`) differs from the last one, or,
    with `refresh`, when the last admitted one is `refresh` seconds old."""

    def __init__(self, refresh: float | None = None):
        self.refresh = refresh
        self._last: object = None
        self._t_last = -math.inf

    def admit(self, payload: Mapping) -> bool:
        content = {k: v for k, v in payload.items() if k != "t"}
        if content == self._last and not (self.refresh is not None and payload["t"] - self._t_last >= self.refresh):
            return False
        self._last, self._t_last = content, payload["t"]
        return True


def limiter_for(rel: str, rate: float | str) -> RateLimiter | ChangeFilter | None:
    """The filter a topic's samples pass (None: every one). A topic published on change is
    repeated every REFRESH[rel] seconds where one is set, so a viewer that joins late (or
    whose first sample was lost while its subscription was still on its way) learns it."""
    if rate == ON_CHANGE:
        return ChangeFilter(REFRESH.get(rel))
    return None if rate == EVERY else RateLimiter(float(rate))


@dataclass
class PublishStats:
    sent: int = 0
    skipped: int = 0  # held back by the rate limiter or unchanged
    failed: int = 0  # zenoh refused the put (session closing)
    per_topic: dict[str, int] = field(default_factory=dict)


class Telemetry:
    """One node's telemetry: publishers for TOPICS, its liveliness token, and (after
    `serve`) the config/status/cmd queryables answered by `poll`.

    Publishing never blocks: congestion control DROP (a slow subscriber loses samples,
    the loop never waits) and express (no batching delay). The node does not own the
    session; close it after `close()`.
    """

    def __init__(self, session: zenoh.Session, cfg: TestbedConfig, node: str = "runtime",
                 rates: Mapping[str, float | str] | None = None):
        self.session = session
        self.cfg = cfg
        self.robot = cfg.robot.name
        self.node = node
        self.stats = PublishStats()
        self._limits: dict[str, RateLimiter | ChangeFilter | None] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}
        for rel, rate in (rates or topic_rates(cfg)).items():
            if rel not in TOPICS:
                raise KeyError(f"unknown telemetry topic {rel!r} (known: {', '.join(TOPICS)})")
            self._limits[rel] = limiter_for(rel, rate)
            self._pubs[rel] = session.declare_publisher(
                key(self.robot, rel), encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP, express=True,
                priority=zenoh.Priority.INTERACTIVE_HIGH if rel in ("events", "control/phase")
                else zenoh.Priority.DATA)
        self._token = session.liveliness().declare_token(alive_key(self.robot, node))
        self._queryables: dict[str, zenoh.Queryable] = {}
        self._handlers: Mapping[str, Handler] = {}
        self._status: Callable[[], dict] | None = None
        self._clock: Callable[[], float] = lambda: 0.0
        self._closed = False

    def due(self, rel: str, t: float) -> bool:
        """Whether a rate-limited topic would take a sample at t (build it only then)."""
        lim = self._limits[rel]
        return not isinstance(lim, RateLimiter) or lim.would_admit(t)

    def publish(self, rel: str, payload: Mapping) -> bool:
        """Publish `payload` on testbed/<robot>/<rel> if its rate allows; True if sent."""
        lim = self._limits[rel]
        if (isinstance(lim, RateLimiter) and not lim.admit(payload["t"])) or (
                isinstance(lim, ChangeFilter) and not lim.admit(payload)):
            self.stats.skipped += 1
            return False
        try:
            self._pubs[rel].put(encode(payload))
        except zenoh.ZError:
            self.stats.failed += 1
            return False
        self.stats.sent += 1
        self.stats.per_topic[rel] = self.stats.per_topic.get(rel, 0) + 1
        return True

    # -- queryables --
    def serve(self, handlers: Mapping[str, Handler], status: Callable[[], dict],
              clock: Callable[[], float], capacity: int = 32) -> None:
        """Declare config, status and cmd/* queryables; `handlers` maps command names
        (start, abort, estop, target, fault_reset) to the runtime's callables, `status` gives the
        status payload (see status_payload), `clock` the run time for replies.
        Queries wait in ring channels of `capacity` (a flood drops the oldest, never
        blocks zenoh) until `poll`.
        """
        self._handlers, self._status, self._clock = handlers, status, clock
        for rel in QUERYABLES:
            self._queryables[rel] = self.session.declare_queryable(
                key(self.robot, rel), zenoh.handlers.RingChannel(capacity), complete=True)

    def poll(self, max_queries: int = 64) -> int:
        """Answer pending queries now, in the caller's thread; returns how many."""
        n = 0
        for rel, q in self._queryables.items():
            while n < max_queries:
                query = q.try_recv()
                if query is None:
                    break
                with query:
                    self._reply(rel, query)
                n += 1
        return n

    def _reply(self, rel: str, query: zenoh.Query) -> None:
        try:
            body = encode(self._answer(rel, query))
        except Exception as e:  # a status provider's bug must not stop the control loop
            body, err = None, f"{rel} failed: {type(e).__name__}: {e}"
        try:
            if body is not None:
                query.reply(key(self.robot, rel), body, encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                query.reply_err(err.encode())
        except zenoh.ZError:  # the querier is gone or the session is closing
            self.stats.failed += 1

    def _answer(self, rel: str, query: zenoh.Query) -> dict:
        t = self._clock()
        if rel == "config":
            return config_payload(t, self.cfg)
        if rel == "status":
            return self._status() if self._status else status_payload(t, self.robot, self.node, "unknown")
        payload = query.payload.to_bytes() if query.payload is not None else None
        return dispatch(rel.removeprefix("cmd/"), payload, self._handlers, self.cfg.table).payload(t)

    def close(self) -> None:
        """Undeclare everything this node declared (the session stays open); idempotent."""
        if self._closed:
            return
        self._closed = True
        for entity in [*self._queryables.values(), *self._pubs.values(), self._token]:
            try:
                entity.undeclare()
            except zenoh.ZError:  # the session was closed first
                pass
        self._queryables.clear()
