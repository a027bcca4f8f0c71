"""`testbed dashboard`: a local web view of a running testbed from its zenoh telemetry.

A stdlib `ThreadingHTTPServer` (no new dependency) serves the page in
testbed/ui/static (plain JS + canvas, no build step, nothing from the internet)
and pushes the telemetry to it with Server-Sent Events:

    GET  /                 the page (index.html, app.js, style.css)
    GET  /events           SSE: each event's data is a JSON array of items {"k": key, "p": payload}
    GET  /api/config       what the view draws to scale (table, base, links, rod, target, ...)
    GET  /api/stats        the server's counters (received, malformed, forwarded, clients, drops)
    GET  /api/session      {"lab", "user", "role", "can_command"} of this browser
    POST /api/login        {"user", "password"} (lab config): a zenoh session with those credentials
    POST /api/logout
    POST /api/cmd/<name>   start | abort | estop | target: the node's reply {"command", "accepted", "reason"}

The HTTP side is testbed.ui.dashboard_http; the logins testbed.ui.dashboard_logins (the roles
shown come from testbed.ui.acl_roles); the view of each sample and the payload checks
testbed.ui.dashboard_view; the pages' queues and the run so far testbed.ui.dashboard_feed.
Only the dashboard's own page commands (testbed.ui.same_origin): every request's Host must
name this server; the POSTs need the page's Origin, a JSON body and the CSRF token the
page was served with. A refusal is 403 {"error": reason}, counted in /api/stats, and never
reaches zenoh. Off loopback the server starts only with the lab config or
--insecure-listen (testbed.telemetry.listen_guard).

Threads, and why nothing stalls: zenoh delivers into bounded ring channels (the oldest
dropped, zenoh never blocked, no Python in its callbacks); one pump thread drains them,
checks each payload (malformed ones are counted and skipped), adds the geometry of every
state sample (testbed.model: the single source of truth for kinematics; the page only
draws) and hands one encoded batch to every page's bounded queue. Each page's SSE stream
is written by its own HTTP thread; a page that cannot keep up loses its oldest batches and
is resynchronised with a snapshot, so it never holds up the pump or the other pages. A
status poller asks the node for its `status` (state, target) once a second.

Lab config (the [zenoh] acl_file is set, or `lab=True`): commands go through a zenoh
session opened per login with the user's credentials; zenoh's ACL on the node decides
(a viewer's query is dropped: "no reply ... not authorized"). The role the page shows
(operator: controls; viewer: none) is read from the same ACL file, for display only.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Mapping
from http import HTTPStatus
from http.server import ThreadingHTTPServer
from importlib import resources
from pathlib import Path

import zenoh

from testbed.config import TestbedConfig
from testbed.json_payload import encode
from testbed.telemetry.client import send_command
from testbed.telemetry.commands import COMMANDS, CommandReply, refuse
from testbed.telemetry.keys import TOPICS, alive_key, key
from testbed.telemetry.listen_guard import ListenRefused, check_http
from testbed.telemetry.session import lab_config_path, open_session
from testbed.ui.acl_roles import command_role
from testbed.ui.dashboard_feed import CLIENT_QUEUE, Client, RunMemory, Stats
from testbed.ui.dashboard_http import BadRequest, DashboardHandler, DashboardServer, parse_body
from testbed.ui.dashboard_logins import NO_LOGIN, Logins
from testbed.ui.dashboard_status import StatusPoller
from testbed.ui.dashboard_view import ViewGeometry, check_payload, vector
from testbed.ui.same_origin import CSRF_HEADER, Refusal, SameOrigin

# Topics the page shows; the others are only counted (their rates are in the stats item).
FORWARDED = ("state", "truth", "control/phase", "control/setpoint", "control/errors", "health", "events")
RING = 4096  # samples waiting in zenoh for the pump (a few seconds of every topic at 10x)
COMMAND_TIMEOUT = 2.0  # s to wait for the node's reply


class DashboardError(Exception):
    """The dashboard cannot start; the message is one line saying why."""


def _access(zc, connect: list[str] | None, lab: bool | None, acl_file: str | Path | None):
    """(endpoints, lab, acl file, its text): where the node is and whether the lab config
    (an ACL file) applies; DashboardError when there is no endpoint or the ACL cannot be read."""
    endpoints = list(connect or zc.connect or zc.listen)
    if not endpoints:
        raise DashboardError("no endpoint to connect to: give --connect tcp/HOST:PORT or set zenoh.connect")
    acl_file = acl_file or zc.acl_file
    lab = bool(lab) or acl_file is not None
    if lab and acl_file is None:
        acl_file = lab_config_path()
    acl_text = ""
    if lab:
        try:
            acl_text = Path(acl_file).read_text(encoding="utf-8")
        except OSError as e:
            raise DashboardError(f"zenoh.acl_file: cannot read {acl_file}: {e.strerror}") from None
    return endpoints, lab, acl_file, acl_text


class Dashboard:
    """The server; `start()` binds and starts the threads, `close()` stops everything."""

    def __init__(self, cfg: TestbedConfig, connect: list[str] | None = None, *, host: str = "127.0.0.1",
                 port: int = 8080, robot: str | None = None, lab: bool | None = None,
                 acl_file: str | Path | None = None, data_dir: Path | None = None,
                 command_timeout: float = COMMAND_TIMEOUT, client_queue: int = CLIENT_QUEUE,
                 insecure_listen: bool = False):
        self.cfg = cfg
        self.robot = robot or cfg.robot.name
        zc = cfg.zenoh
        self.endpoints, self.lab, self.acl_file, acl_text = _access(zc, connect, lab, acl_file)
        # client mode, connecting only; the ACL is the node's business (as `testbed ctl`)
        self._zc = zc.model_copy(update={"mode": "client", "listen": [], "connect": self.endpoints,
                                         "acl_file": None, "users_file": None})
        self.logins = Logins(self._zc, self.robot, acl_text)
        self.host, self.port = host, port
        self.insecure_listen = insecure_listen
        self.listen_warning: str | None = None  # set by start() when --insecure-listen let it listen
        self.guard: SameOrigin | None = None  # the same-origin checks, once the port is known
        self.data_dir = data_dir or Path(str(resources.files("testbed.ui") / "static"))
        self.command_timeout = command_timeout
        self.client_queue = client_queue
        self.view = ViewGeometry(cfg)
        self.stats = Stats()
        self.connection = "connecting"
        self._session: zenoh.Session | None = None
        self._sub = self._live = None
        self._stop = threading.Event()
        self._status_now = threading.Event()
        self._lock = threading.Lock()  # the pages and the view session
        self._clients: set[Client] = set()
        self.memory = RunMemory()  # what a new page's snapshot holds
        self._threads: list[threading.Thread] = []
        self._http: ThreadingHTTPServer | None = None

    # -- life cycle --
    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def start(self) -> Dashboard:
        try:
            self.listen_warning = check_http(
                "--host", self.host, lab=self.lab, insecure=self.insecure_listen,
                safe="--lab or --config with a zenoh.acl_file (the lab config: login and ACL)",
                risk="anyone on the network could command the robot")
        except ListenRefused as e:
            raise DashboardError(str(e)) from None
        try:
            self._http = DashboardServer((self.host, self.port), DashboardHandler)
        except OSError as e:
            why = "the port is taken (another dashboard?); choose another with --port" \
                if e.errno == 98 else e.strerror
            raise DashboardError(f"cannot serve on {self.host}:{self.port}: {why}") from None
        self._http.dashboard = self
        self.port = self._http.server_address[1]
        self.guard = SameOrigin(self.host, self.port)
        self._connect()  # once now (a node already running is seen at once); else the pump retries
        for name, target in (("http", self._http.serve_forever), ("pump", self._pump),
                             ("status", self._poll_status)):
            th = threading.Thread(target=target, name=f"dashboard-{name}", daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def close(self) -> None:
        """Stop the threads, end the streams, close every zenoh session; idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._status_now.set()
        with self._lock:
            for c in self._clients:
                c.closed = True
                c.ready.set()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        for th in self._threads:
            th.join(timeout=5)
        self.logins.close()
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> Dashboard:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until closed (or timeout); True if closed."""
        return self._stop.wait(timeout)

    # -- zenoh --
    def _connect(self, user: str | None = None, password: str | None = None) -> bool:
        """Open the view session (client mode) and subscribe; False while nothing listens.

        With the lab config and no [zenoh] user of its own, the view session waits for the
        first login and uses its credentials."""
        zc = self._zc
        if user is not None:
            zc = zc.model_copy(update={"user": user, "password": password})
        elif self.lab and zc.user is None:
            self.connection = "log in to see the telemetry (lab config)"
            return False
        try:
            s = open_session(zc, log=lambda line: None)
        except (zenoh.ZError, ValueError):
            self.connection = (f"connecting to {', '.join(self.endpoints)} (no node listening there"
                               + (", or the user/password was refused)" if zc.user else ")"))
            return False
        sub = s.declare_subscriber(key(self.robot, "**"), zenoh.handlers.RingChannel(RING))
        live = s.liveliness().declare_subscriber(alive_key(self.robot, "**"),
                                                 zenoh.handlers.RingChannel(256), history=True)
        with self._lock:
            if self._session is not None:  # the pump and a login raced: keep the first
                s.close()
                return True
            self._sub, self._live, self._session = sub, live, s
        self.connection = f"connected to {', '.join(self.endpoints)}"
        self._status_now.set()
        return True

    def _pump(self) -> None:
        next_stats, next_try = time.monotonic() + 1.0, 0.0
        counts: dict[str, int] = {}
        while not self._stop.is_set():
            if self._session is None:
                now = time.monotonic()
                if now >= next_try:
                    next_try = now + 0.5
                    if not self._connect():
                        self._push([{"k": "connection", "p": {"text": self.connection, "ok": False}}])
                        self._stop.wait(0.1)
                        continue
                    self._push([{"k": "connection", "p": {"text": self.connection, "ok": True}}])
                else:
                    self._stop.wait(0.05)
                    continue
            try:
                items = self._drain(counts)
            except Exception as e:  # noqa: BLE001 - the pump must outlive any one bad sample
                self.stats.pump_errors += 1
                self.stats.last_malformed = f"pump: {type(e).__name__}: {e}"
                items = []
            now = time.monotonic()
            if now >= next_stats:
                items.append({"k": "stats", "p": self.stats_doc(rates={k: n / (now - next_stats + 1.0)
                                                                       for k, n in counts.items()})})
                counts = {}
                next_stats = now + 1.0
            if items:
                self._push(items)
            else:
                self._stop.wait(0.004)

    def _drain(self, counts: dict[str, int], max_items: int = 2000) -> list[dict]:
        items: list[dict] = []
        prefix = key(self.robot, "")
        while len(items) < max_items:
            sample = self._live.try_recv()
            if sample is None:
                break
            node = str(sample.key_expr).rsplit("/", 1)[-1]
            items.append({"k": "alive", "p": self.memory.set_alive(node, sample.kind == zenoh.SampleKind.PUT)})
        n = 0
        while n < max_items:
            sample = self._sub.try_recv()
            if sample is None:
                break
            n += 1
            rel = str(sample.key_expr).removeprefix(prefix)
            if rel not in TOPICS:
                continue  # a queryable's reply or an unknown key
            self.stats.received += 1
            self.stats.per_key[rel] = self.stats.per_key.get(rel, 0) + 1
            counts[rel] = counts.get(rel, 0) + 1
            if rel not in FORWARDED:
                continue
            try:
                p = json.loads(sample.payload.to_bytes())
                check_payload(rel, p)
                item = self._item(rel, p)
            except (ValueError, TypeError, KeyError, IndexError) as e:
                self.stats.malformed += 1
                self.stats.last_malformed = f"{key(self.robot, rel)}: {e}"
                continue
            items.append(item)
            self.stats.forwarded += 1
        return items

    def _item(self, rel: str, p: dict) -> dict:
        """The page's item for a checked payload; remembers what a new page needs."""
        if rel in ("state", "truth"):
            p["view"] = self.view.state_view(vector(p["q"], 7, "q"), vector(p["object_pose"], 3, "object_pose"))
        elif rel == "control/setpoint" and p.get("maneuver") is not None:
            p["view"] = {"path": self.view.planned_path(p["maneuver"], self.memory.last.get("state"))}
        self.memory.remember(rel, p)
        return {"k": rel, "p": p}

    def _push(self, items: list[dict]) -> None:
        chunk = encode({"items": items})
        self.stats.batches += 1
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.put(chunk)

    def _poll_status(self) -> None:
        StatusPoller(self.robot, lambda: self._session, self.memory, self._push, self._target_doc).run(
            self._stop, self._status_now)

    def _target_doc(self) -> dict:
        t = self.memory.target
        return {"pose": t, "rod": self.view.rod(t) if t is not None else None}

    # -- what the HTTP side asks --
    def config_doc(self) -> dict:
        return self._config(self.memory.target)

    def _config(self, target: list | None) -> dict:
        return self.view.config(self.robot, self.lab, target) | {"insecure_listen": self.listen_warning is not None}

    def stats_doc(self, rates: Mapping[str, float] | None = None) -> dict:
        with self._lock:
            clients = [{"dropped": c.dropped} for c in self._clients]
        return self.stats.doc(clients, self.connection, self.listen_warning is not None, rates)

    def snapshot(self) -> bytes:
        """Everything a page that (re)connects needs, as one batch."""
        target, run = self.memory.snapshot()
        doc = {"config": self._config(target), **run,
               "connection": {"text": self.connection, "ok": self._session is not None}}
        return encode({"items": [{"k": "snapshot", "p": doc}]})

    def add_client(self) -> Client:
        c = Client(self.client_queue)
        with self._lock:
            self._clients.add(c)
        return c

    def remove_client(self, c: Client) -> None:
        with self._lock:
            self._clients.discard(c)

    def session_doc(self, token: str | None) -> dict:
        return self.logins.session_doc(token) if self.lab else dict(NO_LOGIN)

    def login(self, user: str, password: str) -> tuple[str, dict]:
        """A zenoh session with these credentials; (token, session doc). PermissionError
        says why it failed (no node, or the credentials were refused)."""
        if not self.lab:
            raise BadRequest("this dashboard has no login (not a lab config): commands need none")
        token = self.logins.open(user, password)
        if self._session is None and self._zc.user is None:
            self._connect(user, password)
        return token, self.session_doc(token)

    def logout(self, token: str | None) -> None:
        self.logins.logout(token)

    def refused(self, r: Refusal) -> None:
        """Count a request the same-origin checks refused."""
        with self._lock:
            self.stats.count_refused(r.kind, r.reason)

    def command(self, name: str, body: bytes, token: str | None) -> tuple[int, CommandReply]:
        """Send cmd/<name> with `body` (a JSON object, checked) through this browser's
        session; (HTTP status, the node's reply or the refusal)."""
        if name not in COMMANDS:
            raise BadRequest(f"unknown command {name!r} (known: {', '.join(COMMANDS)})")
        try:
            payload = parse_body(body)
        except BadRequest:
            if name != "estop":
                raise
            payload = {}  # an e-stop is sent whatever its body (docs/architecture.md §7)
        if self.lab:
            lg = self.logins.get(token)
            if lg is None:
                return HTTPStatus.FORBIDDEN, refuse(name, "not logged in: log in as an operator to "
                                                          "command (lab config)")
            session = lg.session
        else:
            session = self._session
            if session is None:
                return HTTPStatus.SERVICE_UNAVAILABLE, refuse(name, f"not connected: {self.connection}")
        try:
            reply = send_command(session, self.robot, name, payload, self.command_timeout)
        except zenoh.ZError as e:
            reply = refuse(name, f"zenoh: {e}")
        if name == "target" and reply.accepted:
            self._status_now.set()
        return HTTPStatus.OK, reply


__all__ = ["Dashboard", "DashboardError", "FORWARDED", "ViewGeometry", "check_payload", "command_role",
           "parse_body", "CSRF_HEADER"]
