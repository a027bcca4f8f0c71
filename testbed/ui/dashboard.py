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

The HTTP side is testbed.ui.dashboard_http; the roles shown come from testbed.ui.acl_roles.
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
import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import ThreadingHTTPServer
from importlib import resources
from pathlib import Path

import numpy as np
import zenoh

from testbed.config import TestbedConfig
from testbed.json_payload import encode
from testbed.model.geometry import RobotGeometry
from testbed.telemetry.client import query_json, send_command
from testbed.telemetry.commands import COMMANDS, CommandReply, refuse
from testbed.telemetry.keys import TOPICS, alive_key, key
from testbed.telemetry.listen_guard import ListenRefused, check_http
from testbed.telemetry.session import lab_config_path, open_session
from testbed.ui.acl_roles import command_role
from testbed.ui.dashboard_http import BadRequest, DashboardHandler, DashboardServer, parse_body
from testbed.ui.same_origin import CSRF_HEADER, Refusal, SameOrigin

# Topics the page shows; the others are only counted (their rates are in the stats item).
FORWARDED = ("state", "truth", "control/phase", "control/setpoint", "control/errors", "health", "events")
RING = 4096  # samples waiting in zenoh for the pump (a few seconds of every topic at 10x)
CLIENT_QUEUE = 256  # batches waiting for one page (several seconds); then the oldest go
WINDOW_S = 60.0  # s of run time the page plots and the snapshot keeps
EVENTS_KEPT = 200
PHASES_KEPT = 500
MAX_LOGINS = 16
COMMAND_TIMEOUT = 2.0  # s to wait for the node's reply
RESTART_JUMP = 1.0  # s: a state t this far behind the last one is a new run (or a replay)


class DashboardError(Exception):
    """The dashboard cannot start; the message is one line saying why."""


# -- geometry: the view of a state sample ------------------------------------------------
def _vector(value: object, n: int, name: str) -> np.ndarray:
    """`n` numbers (null -> NaN, as the schemas allow) or ValueError naming the field."""
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{name} must be a list of {n} numbers")
    out = []
    for v in value:
        if v is None:
            out.append(math.nan)
        elif isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"{name} must be a list of {n} numbers")
        else:
            out.append(float(v))
    return np.array(out)


class ViewGeometry:
    """Table-frame points of everything the page draws, from the testbed's model."""

    def __init__(self, cfg: TestbedConfig):
        self.cfg = cfg
        self.geom = RobotGeometry(cfg)
        self.model = self.geom.model
        p = self.model.params
        # the gripper is the last `grippers.length` of link 2 (RobotGeometry's tip)
        self.tips = (min(self.geom.tip_length, p.l2) / p.l2, min(self.geom.tip_length, p.l2p) / p.l2p)

    def state_view(self, q: np.ndarray, object_pose: np.ndarray) -> dict | None:
        """joints (6,2: O, elbow1, EE1, O', elbow1', EE2), base outline (4,2), centroid,
        grippers (2 segments: jaw root, end-effector), rod corners (4,2); None if q is not finite."""
        if not np.all(np.isfinite(q)):
            return None
        P = self.model.joint_points(q)
        grippers = [[P[e] + (P[el] - P[e]) * f, P[e]] for (el, e), f in zip(((1, 2), (4, 5)), self.tips, strict=True)]
        view = {"joints": P.tolist(), "base": self.geom.base_vertices(q).tolist(),
                "centroid": self.geom.centroid(q).tolist(), "grippers": np.array(grippers).tolist()}
        view["rod"] = self.rod(object_pose) if np.all(np.isfinite(object_pose)) else None
        return view

    def planned_path(self, maneuver: Mapping, state: Mapping | None) -> list | None:
        """The planned straight line of the base centroid, [start, goal] (table frame).

        A maneuver whose goal tracks the object (the P2 approach reports its start as its
        end pose) ends where both end-effectors sit on their gripping points: the
        centroid moved by the mean remaining offset, from the latest estimate."""
        a = _vector(maneuver.get("start"), 3, "maneuver.start")[:2]
        b = _vector(maneuver.get("goal"), 3, "maneuver.goal")[:2]
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            return None
        if np.hypot(*(b - a)) < 1e-6 and state is not None and not state.get("grasped"):
            q = _vector(state["q"], 7, "q")
            obj = _vector(state["object_pose"], 3, "object_pose")
            if np.all(np.isfinite(q)) and np.all(np.isfinite(obj)):
                ee = self.model.joint_points(q)[[2, 5]]
                b = self.geom.centroid(q) + np.mean(self.geom.grip_points(obj) - ee, axis=0)
        return [a.tolist(), b.tolist()]

    def rod(self, pose) -> list:
        return self.geom.object_vertices(np.asarray(pose, float)).tolist()

    def config(self, robot: str, lab: bool, target: list | None) -> dict:
        """What /api/config gives the page (SI units, table frame)."""
        cfg, g = self.cfg, self.geom
        return {
            "robot": robot, "lab": lab, "window_s": WINDOW_S,
            "table": {"size": list(cfg.table.size), "keep_out": cfg.table.keep_out},
            "base": {"outline_body": g.base_body.tolist(), "centroid_body": g.centroid_body.tolist()},
            "links": {"link_radius": g.link_radius, "joint_radius": g.joint_radius},
            "gripper_length": cfg.grippers.length,
            "rod": {"length": cfg.object.length, "width": cfg.object.width,
                    "grip_points_body": [list(p) for p in cfg.object.gripping_points]},
            "boundary_layer": cfg.control.boundary_layer,
            "limits": {"base_speed": cfg.limits.base_speed, "approach_speed": cfg.limits.approach_speed},
            "rates": {"state": cfg.rates.telemetry_state, "health": cfg.rates.telemetry_health},
            "target": target, "target_rod": self.rod(target) if target is not None else None,
        }


# -- payload checks ------------------------------------------------------------------------
def check_payload(rel: str, p: object) -> None:
    """ValueError saying what is wrong with a payload on testbed/<robot>/<rel> (what the page
    relies on; the full JSON Schemas are the publishers' contract, tested there)."""
    if not isinstance(p, dict):
        raise ValueError("not a JSON object")
    if p.get("schema") not in TOPICS[rel]:
        raise ValueError(f"schema {p.get('schema')!r} is not one of {', '.join(TOPICS[rel])}")
    t = p.get("t")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        raise ValueError("t must be a finite number")
    if rel in ("state", "truth"):
        _vector(p.get("q"), 7, "q")
        _vector(p.get("object_pose"), 3, "object_pose")
    elif rel == "control/errors":
        e = p.get("errors")
        if not isinstance(e, dict) or any(v is not None and (isinstance(v, bool) or not isinstance(v, int | float))
                                          for v in e.values()):
            raise ValueError("errors must be an object of numbers")
    elif rel == "control/phase":
        if not all(isinstance(p.get(k), str) for k in ("phase", "step", "reason")):
            raise ValueError("phase, step and reason must be strings")
    elif rel == "control/setpoint":
        m = p.get("maneuver")
        if m is not None:
            if not isinstance(m, dict):
                raise ValueError("maneuver must be an object")
            _vector(m.get("start"), 3, "maneuver.start")
            _vector(m.get("goal"), 3, "maneuver.goal")
    elif rel == "events":
        if not isinstance(p.get("kind"), str) or not isinstance(p.get("reason"), str):
            raise ValueError("kind and reason must be strings")
    elif rel == "health":
        if not isinstance(p.get("checks", {}), dict) or not isinstance(p.get("loop", {}), dict):
            raise ValueError("loop and checks must be objects")


# -- pages ---------------------------------------------------------------------------------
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
class Login:
    user: str
    role: str
    session: zenoh.Session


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
        self.endpoints = list(connect or zc.connect or zc.listen)
        if not self.endpoints:
            raise DashboardError("no endpoint to connect to: give --connect tcp/HOST:PORT or set zenoh.connect")
        self.acl_file = acl_file or zc.acl_file
        self.lab = bool(lab) or self.acl_file is not None
        if self.lab and self.acl_file is None:
            self.acl_file = lab_config_path()
        self._acl_text = ""
        if self.lab:
            try:
                self._acl_text = Path(self.acl_file).read_text(encoding="utf-8")
            except OSError as e:
                raise DashboardError(f"zenoh.acl_file: cannot read {self.acl_file}: {e.strerror}") from None
        # client mode, connecting only; the ACL is the node's business (as `testbed ctl`)
        self._zc = zc.model_copy(update={"mode": "client", "listen": [], "connect": self.endpoints,
                                         "acl_file": None, "users_file": None})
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
        self._lock = threading.Lock()  # the memory below (read by new pages' snapshots)
        self._clients: set[Client] = set()
        self._logins: dict[str, Login] = {}
        self._alive: dict[str, bool] = {}
        self._last: dict[str, dict] = {}
        self._phases: deque[dict] = deque(maxlen=PHASES_KEPT)
        self._events: deque[dict] = deque(maxlen=EVENTS_KEPT)
        self._errors: deque[dict] = deque(maxlen=int(WINDOW_S * 50 * 2))
        self._status: dict | None = None
        self._target: list | None = None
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
        with self._lock:
            logins, self._logins = list(self._logins.values()), {}
        for lg in logins:
            lg.session.close()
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
            alive = sample.kind == zenoh.SampleKind.PUT
            with self._lock:
                self._alive[node] = alive
                doc = dict(self._alive)
            items.append({"k": "alive", "p": doc})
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
            p["view"] = self.view.state_view(_vector(p["q"], 7, "q"), _vector(p["object_pose"], 3, "object_pose"))
        elif rel == "control/setpoint" and p.get("maneuver") is not None:
            p["view"] = {"path": self.view.planned_path(p["maneuver"], self._last.get("state"))}
        with self._lock:
            last = self._last.get(rel)
            if rel == "state" and last is not None and p["t"] < last["t"] - RESTART_JUMP:
                self._reset_run()  # a new run, or a replay started over
            self._last[rel] = p
            if rel == "control/phase":
                self._phases.append(p)
            elif rel == "events":
                self._events.append(p)
            elif rel == "control/errors":
                self._errors.append(p)
        return {"k": rel, "p": p}

    def _reset_run(self) -> None:
        self._last.clear()
        self._phases.clear()
        self._events.clear()
        self._errors.clear()

    def _push(self, items: list[dict]) -> None:
        chunk = encode({"items": items})
        self.stats.batches += 1
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.put(chunk)

    def _poll_status(self) -> None:
        """The node's status once a second (state, phase, target) to the pages when it changes."""
        last = None
        while not self._stop.is_set():
            s = self._session
            st = None
            if s is not None:
                try:
                    st = query_json(s, self.robot, "status", timeout=0.5)
                except (zenoh.ZError, ValueError):
                    st = None
            if isinstance(st, dict):
                target = st.get("detail", {}).get("target") if isinstance(st.get("detail"), dict) else None
                ok = isinstance(target, list) and len(target) == 3 and all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in target)
                content = {k: v for k, v in st.items() if k != "t"}
                with self._lock:
                    self._status = st
                    if ok:
                        self._target = [float(v) for v in target]
                    # started after the run: `control/phase` comes only on change, so the
                    # phase so far is the status's until the next change
                    seed = None
                    if not self._phases and isinstance(st.get("phase"), str) and st["phase"] \
                            and isinstance(st.get("t"), int | float):
                        step = st["detail"].get("step", "") if isinstance(st.get("detail"), dict) else ""
                        seed = {"schema": "testbed.phase", "t": float(st["t"]), "phase": st["phase"],
                                "step": str(step), "reason": "status"}
                        self._phases.append(seed)
                if seed is not None:
                    self._push([{"k": "control/phase", "p": seed}])
                if content != last:
                    last = content
                    items = [{"k": "status", "p": st}]
                    if ok:
                        items.append({"k": "target", "p": self._target_doc()})
                    self._push(items)
            self._status_now.wait(1.0)
            self._status_now.clear()

    def _target_doc(self) -> dict:
        t = self._target
        return {"pose": t, "rod": self.view.rod(t) if t is not None else None}

    # -- what the HTTP side asks --
    def config_doc(self) -> dict:
        with self._lock:
            target = self._target
        return self._config(target)

    def _config(self, target: list | None) -> dict:
        return self.view.config(self.robot, self.lab, target) | {"insecure_listen": self.listen_warning is not None}

    def stats_doc(self, rates: Mapping[str, float] | None = None) -> dict:
        s = self.stats
        with self._lock:
            clients = [{"dropped": c.dropped} for c in self._clients]
        doc = {"received": s.received, "forwarded": s.forwarded, "malformed": s.malformed,
               "last_malformed": s.last_malformed, "per_key": dict(s.per_key), "batches": s.batches,
               "pump_errors": s.pump_errors, "clients": clients, "connection": self.connection,
               "refused": s.refused, "refused_by": dict(s.refused_by), "last_refused": s.last_refused,
               "insecure_listen": self.listen_warning is not None}
        if rates is not None:
            doc["rates_hz"] = {k: round(v, 1) for k, v in rates.items()}
        return doc

    def snapshot(self) -> bytes:
        """Everything a page that (re)connects needs, as one batch."""
        with self._lock:
            doc = {"config": self._config(self._target),
                   "alive": dict(self._alive), "last": dict(self._last), "phases": list(self._phases),
                   "events": list(self._events), "errors": list(self._errors), "status": self._status,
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
        lg = self._logins.get(token or "")
        if not self.lab:
            return {"lab": False, "user": None, "role": "operator", "can_command": True}
        return {"lab": True, "user": lg.user if lg else None, "role": lg.role if lg else None,
                "can_command": bool(lg and lg.role == "operator")}

    def login(self, user: str, password: str) -> tuple[str, dict]:
        """A zenoh session with these credentials; (token, session doc). PermissionError
        says why it failed (no node, or the credentials were refused)."""
        if not self.lab:
            raise BadRequest("this dashboard has no login (not a lab config): commands need none")
        zc = self._zc.model_copy(update={"user": user, "password": password})
        try:
            s = open_session(zc, log=lambda line: None)
        except (zenoh.ZError, ValueError):
            raise PermissionError(f"cannot connect to {', '.join(self.endpoints)} as {user!r}: no node "
                                  "listening there, or the user/password was refused") from None
        token = secrets.token_urlsafe(18)
        with self._lock:
            while len(self._logins) >= MAX_LOGINS:
                old = self._logins.pop(next(iter(self._logins)))
                old.session.close()
            self._logins[token] = Login(user, command_role(self._acl_text, user, self.robot), s)
        if self._session is None and self._zc.user is None:
            self._connect(user, password)
        return token, self.session_doc(token)

    def logout(self, token: str | None) -> None:
        with self._lock:
            lg = self._logins.pop(token or "", None)
        if lg is not None:
            lg.session.close()

    def refused(self, r: Refusal) -> None:
        """Count a request the same-origin checks refused."""
        with self._lock:
            s = self.stats
            s.refused += 1
            s.refused_by[r.kind] = s.refused_by.get(r.kind, 0) + 1
            s.last_refused = r.reason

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
            lg = self._logins.get(token or "")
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
