"""What the dashboard sends its pages: each page's bounded queue of batches (`Client`), the
server's counters (`Stats`), and the run so far that a page (re)connecting is given
(`RunMemory`, the snapshot)."""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

from testbed.ui.dashboard_view import WINDOW_S

CLIENT_QUEUE = 256  # batches waiting for one page (several seconds); then the oldest go
EVENTS_KEPT = 200
PHASES_KEPT = 500
RESTART_JUMP = 1.0  # s: a state t this far behind the last one is a new run (or a replay)


class Client:
    """One page's SSE stream: a bounded queue of encoded batches (oldest dropped)."""

    def __init__(self, maxlen: int = CLIENT_QUEUE):
        self._q: deque[bytes] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self.ready = threading.Event()
        self.dropped = 0
        self.resync = False  # batches were lost: send a snapshot before the next ones
        self.closed = False

    def put(self, chunk: bytes) -> None:
        with self._lock:
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
                self.resync = True
            self._q.append(chunk)
        self.ready.set()

    def take(self) -> tuple[list[bytes], bool]:
        with self._lock:
            out, resync = list(self._q), self.resync
            self._q.clear()
            self.resync = False
            self.ready.clear()
        return out, resync


@dataclass
class Stats:
    received: int = 0
    forwarded: int = 0
    malformed: int = 0
    last_malformed: str = ""
    per_key: dict[str, int] = field(default_factory=dict)
    batches: int = 0
    pump_errors: int = 0
    refused: int = 0  # requests refused 403 by the same-origin checks
    refused_by: dict[str, int] = field(default_factory=dict)  # Refusal.kind -> requests
    last_refused: str = ""

    def count_refused(self, kind: str, reason: str) -> None:
        """A request the same-origin checks refused (`Refusal.kind`, its reason)."""
        self.refused += 1
        self.refused_by[kind] = self.refused_by.get(kind, 0) + 1
        self.last_refused = reason

    def doc(self, clients: list[dict], connection: str, insecure_listen: bool,
            rates: Mapping[str, float] | None = None) -> dict:
        """/api/stats and the page's stats item: these counters, each page's drops, the connection."""
        doc = {"received": self.received, "forwarded": self.forwarded, "malformed": self.malformed,
               "last_malformed": self.last_malformed, "per_key": dict(self.per_key), "batches": self.batches,
               "pump_errors": self.pump_errors, "clients": clients, "connection": connection,
               "refused": self.refused, "refused_by": dict(self.refused_by), "last_refused": self.last_refused,
               "insecure_listen": insecure_listen}
        if rates is not None:
            doc["rates_hz"] = {k: round(v, 1) for k, v in rates.items()}
        return doc


class RunMemory:
    """The run so far: the latest payload of each topic, this run's phases, events and errors,
    the nodes alive, the node's status and target. A state sample far behind the last one
    starts a new run (a new mission, or a replay started over)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.alive: dict[str, bool] = {}
        self.last: dict[str, dict] = {}
        self.phases: deque[dict] = deque(maxlen=PHASES_KEPT)
        self.events: deque[dict] = deque(maxlen=EVENTS_KEPT)
        self.errors: deque[dict] = deque(maxlen=int(WINDOW_S * 50 * 2))
        self.status: dict | None = None
        self.target: list | None = None

    def set_alive(self, node: str, alive: bool) -> dict[str, bool]:
        """Record a node's liveliness; every node's, as the page's item."""
        with self._lock:
            self.alive[node] = alive
            return dict(self.alive)

    def remember(self, rel: str, p: dict) -> None:
        with self._lock:
            last = self.last.get(rel)
            if rel == "state" and last is not None and p["t"] < last["t"] - RESTART_JUMP:
                self._reset_run()  # a new run, or a replay started over
            self.last[rel] = p
            if rel == "control/phase":
                self.phases.append(p)
            elif rel == "events":
                self.events.append(p)
            elif rel == "control/errors":
                self.errors.append(p)

    def _reset_run(self) -> None:
        self.last.clear()
        self.phases.clear()
        self.events.clear()
        self.errors.clear()

    def set_status(self, st: dict, target: list | None) -> dict | None:
        """Record the node's status (and its target, when it has a valid one). Started after
        the run, `control/phase` comes only on change, so the phase so far is the status's
        until the next change: that phase item, when there was none yet, else None."""
        with self._lock:
            self.status = st
            if target is not None:
                self.target = target
            if not self.phases and isinstance(st.get("phase"), str) and st["phase"] \
                    and isinstance(st.get("t"), int | float):
                step = st["detail"].get("step", "") if isinstance(st.get("detail"), dict) else ""
                seed = {"schema": "testbed.phase", "t": float(st["t"]), "phase": st["phase"],
                        "step": str(step), "reason": "status"}
                self.phases.append(seed)
                return seed
        return None

    def snapshot(self) -> tuple[list | None, dict]:
        """(target, the run so far as the snapshot's fields), taken together."""
        with self._lock:
            return self.target, {"alive": dict(self.alive), "last": dict(self.last), "phases": list(self.phases),
                                 "events": list(self.events), "errors": list(self.errors), "status": self.status}
