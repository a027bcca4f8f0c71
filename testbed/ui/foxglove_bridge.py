"""The zenoh telemetry (docs/architecture.md §6 key tree) republished on a Foxglove WebSocket server
(foxglove-sdk), with the shipped JSON Schemas, so Foxglove's Plot, State Transitions and
Raw Messages panels work on a live run.

Channels. One Foxglove channel per zenoh key, created the first time a valid payload
arrives on it: topic "/" + the key (e.g. "/testbed/dualarm/state"), message encoding
"json", schema = the payload's `schema` field ("testbed.state", encoding "jsonschema",
the shipped schema text). A key that carries several schemas gets one channel per
schema, the short schema name appended as a last path segment, so no channel mixes two
schemas and each name is known in advance (a Foxglove layout can refer to it):
`vision/observations` (two schemas in `TOPICS`) is always
"/testbed/dualarm/vision/observations/pose_observation" and
".../grip_points_observation"; a key outside `TOPICS` keeps the plain name for the first
schema seen on it and suffixes any other. Channel metadata `zenoh_key` names the key.

Threading: zenoh never runs Python. Samples wait in a bounded ring inside zenoh (oldest
dropped when the bridge falls behind, zenoh never blocked) and one pump thread takes them
out, checks them and logs the original bytes on the channel; the Foxglove server keeps a
bounded backlog per client (a slow client loses data, not the bridge).

Malformed payloads (not JSON, not an object, no known schema, no finite `t`) are counted
per reason and skipped. A payload that names a known schema is forwarded as it is (the
bridge does not re-validate it against the schema: the publisher builds it from the
typed record).

Read only, and only for pages it trusts. The server advertises no capability: no client
publishing, no services, no parameters, so nothing a Foxglove client sends can reach zenoh
or command the robot (commands are `testbed ctl` and the dashboard's). Its WebSocket is
behind testbed.ui.origin_gate: a browser page whose Origin is not allowed (by default only
Foxglove's web app, https://app.foxglove.dev) is refused 403, counted in `stats.refused`.

Log time: "wall" (default) stamps each message with the wall clock when the bridge got it,
so the live timeline is monotonic across runs; "run" uses the payload's `t` (the run
clock, ns), which is what a recording's log time is.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import foxglove
import zenoh

from testbed.telemetry.keys import TOPICS, key
from testbed.telemetry.schemas import schema_names, schema_text
from testbed.ui.origin_gate import OriginGate, hidden_loopback

DEFAULT_PORT = 8765
DEFAULT_CAPACITY = 1024  # samples the zenoh ring holds while the pump is busy
FOXGLOVE_APP = "https://app.foxglove.dev"  # the Foxglove web app's origin: allowed by default
LogTime = Literal["wall", "run"]

# reasons a payload is skipped (the keys of BridgeStats.malformed)
NOT_JSON = "not JSON"
NOT_OBJECT = "not a JSON object"
NO_SCHEMA = "no known schema"
NO_TIME = "no finite t"


class BridgeError(Exception):
    """The bridge cannot start (port taken, bad host); one line."""


@dataclass
class BridgeStats:
    received: int = 0  # samples taken from the ring
    forwarded: int = 0  # logged on a Foxglove channel
    malformed: dict[str, int] = field(default_factory=dict)  # reason -> samples skipped
    errors: int = 0  # logging failed (the server stopping)
    per_channel: dict[str, int] = field(default_factory=dict)  # Foxglove topic -> messages
    refused: int = 0  # WebSocket clients refused for their Origin
    last_refused: str = ""

    @property
    def skipped(self) -> int:
        return sum(self.malformed.values())


def short_schema(schema: str) -> str:
    return schema.removeprefix("testbed.")


def _bind_error(host: str, port: int, why: str) -> BridgeError:
    if "in use" in why:
        return BridgeError(f"{host}:{port} is already in use (another bridge or Foxglove server?); "
                           "choose another --port")
    return BridgeError(f"cannot serve on {host}:{port}: {why}")


def start_server(host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 context: foxglove.Context | None = None, name: str = "testbed") -> foxglove.WebSocketServer:
    """A Foxglove WebSocket server on host:port (0: any free port) advertising no capability
    (no client publish, services or parameters: read only); BridgeError in one line if the
    port is taken or the host cannot be bound."""
    try:
        return foxglove.start_server(name=name, host=host, port=port, context=context, capabilities=[],
                                     services=None, server_listener=None)
    except RuntimeError as e:
        raise _bind_error(host, port, str(e).removeprefix("FoxgloveError: ")) from None


def _start_hidden(context: foxglove.Context, name: str) -> tuple[foxglove.WebSocketServer, str]:
    """The server behind the gate and its host: a random loopback address (127.0.0.1 if
    that cannot be bound)."""
    host = hidden_loopback()
    try:
        return start_server(host, 0, context=context, name=name), host
    except BridgeError:
        return start_server("127.0.0.1", 0, context=context, name=name), "127.0.0.1"


class FoxgloveBridge:
    """Foxglove server for testbed/<robot>/**: `FoxgloveBridge(robot, port=...)` starts the
    server (so a taken port fails before anything else), `subscribe(session)` starts
    republishing what that zenoh session receives. Close it (or use `with`); the session
    stays the caller's.
    """

    def __init__(self, robot: str, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 capacity: int = DEFAULT_CAPACITY, log_time: LogTime = "wall",
                 on_channel: Callable[[str, str], None] | None = None,
                 allowed_origins: tuple[str, ...] = (FOXGLOVE_APP,),
                 on_refused: Callable[[str], None] | None = None):
        if log_time not in ("wall", "run"):
            raise ValueError(f"log_time must be 'wall' or 'run', got {log_time!r}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.robot = robot
        self.capacity = capacity
        self.log_time = log_time
        self.on_channel = on_channel  # called (topic, schema) from the pump thread
        self.stats = BridgeStats()
        # a context of its own: this bridge's channels go to this server only
        self.context = foxglove.Context()
        self.server, inner = _start_hidden(self.context, f"testbed {robot}")
        self._on_refused = on_refused
        try:
            self.gate = OriginGate(host, port, (inner, self.server.port), allowed_origins, on_refused=self._refused)
        except OSError as e:
            self.server.stop()
            raise _bind_error(host, port, "address already in use" if e.errno == 98 else str(e.strerror)) from None
        self.host = host
        self._prefix = key(robot, "")
        self._known = set(schema_names())
        self._channels: dict[tuple[str, str], foxglove.Channel] = {}
        self._first_schema: dict[str, str] = {}  # key outside TOPICS -> schema with the plain name
        self._sub: zenoh.Subscriber | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # channels: created by the pump, read by `channels`
        self._closed = False

    @property
    def port(self) -> int:
        """The port clients connect to (the gate's)."""
        return self.gate.port

    def _refused(self, why: str) -> None:
        self.stats.refused += 1
        self.stats.last_refused = why
        if self._on_refused is not None:
            self._on_refused(why)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def subscribe(self, session: zenoh.Session) -> None:
        """Start republishing testbed/<robot>/** as received by `session`."""
        if self._sub is not None:
            raise RuntimeError("the bridge is already subscribed")
        self._sub = session.declare_subscriber(key(self.robot, "**"), zenoh.handlers.RingChannel(self.capacity))
        self._thread = threading.Thread(target=self._pump, args=(self._sub.handler,),
                                        name="foxglove-bridge", daemon=True)
        self._thread.start()

    def channels(self) -> dict[str, str]:
        """Foxglove topic -> schema name of every channel created so far."""
        with self._lock:
            return {ch.topic(): s for (_, s), ch in self._channels.items()}

    def topic_for(self, zkey: str, schema: str) -> str:
        """The Foxglove topic of payloads with `schema` on zenoh key `zkey` (see the module doc)."""
        rel = zkey.removeprefix(self._prefix)
        if len(TOPICS.get(rel, ())) > 1:
            return f"/{zkey}/{short_schema(schema)}"
        if rel not in TOPICS:
            first = self._first_schema.setdefault(zkey, schema)
            if first != schema:
                return f"/{zkey}/{short_schema(schema)}"
        return f"/{zkey}"

    # -- pump thread ------------------------------------------------------------------
    def _pump(self, handler) -> None:
        while True:
            try:
                sample = handler.recv()  # blocks without the GIL; ends when undeclared
            except zenoh.ZError:
                return
            self.stats.received += 1
            try:
                self.forward(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # noqa: BLE001 - one bad sample (or a stopping server) must not end the pump
                self.stats.errors += 1

    def _skip(self, reason: str) -> None:
        self.stats.malformed[reason] = self.stats.malformed.get(reason, 0) + 1

    def forward(self, zkey: str, data: bytes) -> bool:
        """Log one zenoh sample on its channel (created on first sight); False if skipped."""
        try:
            p = json.loads(data)
        except (ValueError, UnicodeDecodeError):
            self._skip(NOT_JSON)
            return False
        if not isinstance(p, dict):
            self._skip(NOT_OBJECT)
            return False
        schema = p.get("schema")
        if not isinstance(schema, str) or schema not in self._known:
            self._skip(NO_SCHEMA)
            return False
        t = p.get("t")
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            self._skip(NO_TIME)
            return False
        ch = self._channels.get((zkey, schema))
        if ch is None:
            ch = self._open_channel(zkey, schema)
        ns = time.time_ns() if self.log_time == "wall" else max(0, round(t * 1e9))
        ch.log(data, log_time=ns)
        self.stats.forwarded += 1
        topic = ch.topic()
        self.stats.per_channel[topic] = self.stats.per_channel.get(topic, 0) + 1
        return True

    def _open_channel(self, zkey: str, schema: str) -> foxglove.Channel:
        topic = self.topic_for(zkey, schema)
        ch = foxglove.Channel(topic, message_encoding="json",
                              schema=foxglove.Schema(name=schema, encoding="jsonschema",
                                                     data=schema_text(schema).encode()),
                              context=self.context, metadata={"zenoh_key": zkey})
        with self._lock:
            self._channels[(zkey, schema)] = ch
        if self.on_channel is not None:
            self.on_channel(topic, schema)
        return ch

    # -- life cycle -------------------------------------------------------------------
    def close(self) -> None:
        """Stop the pump, unadvertise the channels and stop the server; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._sub is not None:
            try:
                self._sub.undeclare()  # the pump's recv ends: "channel is empty and closed"
            except zenoh.ZError:  # the session was closed first
                pass
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            for ch in self._channels.values():
                ch.close()
        self.gate.close()
        self.server.stop()

    def __enter__(self) -> FoxgloveBridge:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["BridgeError", "BridgeStats", "FoxgloveBridge", "start_server", "DEFAULT_PORT"]
