"""`testbed dashboard` without a browser: the server against a synthetic node on a free
loopback port (the real Telemetry publisher and queryables, the real command dispatch).

Loopback only, multicast off, client mode; every wait is bounded (queues with timeouts,
threading.Event waits), never a bare sleep.
"""

from __future__ import annotations

import json
import math
import queue
import re
import socket
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from contextlib import contextmanager

import numpy as np
import pytest

from testbed.config import default_config
from testbed.messages import Event, RobotState
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.model import DualArmModel, RobotParams
from testbed.model.geometry import RobotGeometry
from testbed.recording.replay import republish
from testbed.telemetry.commands import accept, parse_target
from testbed.telemetry.keys import EVERY, TOPICS, key
from testbed.telemetry.payloads import errors_payload, event_payload, phase_payload, state_payload, status_payload
from testbed.telemetry.publisher import Telemetry
from testbed.telemetry.session import free_port, lab_config_path, loopback, open_session
from testbed.ui.dashboard import CSRF_HEADER, Dashboard, DashboardError, command_role

CFG = default_config()
ROBOT = CFG.robot.name
WAIT = 10.0  # s: upper bound of any wait; normally milliseconds
TARGET = [0.8, -0.35, math.pi]
Q = np.array([1.7, -0.5, 1.4, 0.5, -1.5, -0.8, 0.25])
OBJ = np.array([0.2, 0.01, -1.57])


@contextmanager
def synthetic_node(port: int):
    """A testbed node on `port`: the runtime's Telemetry (publishers, liveliness token,
    config/status/cmd queryables with the real dispatch) answered from a polling thread."""
    zc = CFG.zenoh.model_copy(update={"listen": [loopback(port)], "connect": []})
    session = open_session(zc, log=lambda line: None)
    tel = Telemetry(session, CFG, node="runtime", rates={k: EVERY for k in TOPICS})
    got: list = []

    def estop(cmd):
        got.append(cmd)
        return accept("estop", "e-stop latched")

    tel.serve({"estop": estop, "target": lambda cmd: accept("target", "set")},
              lambda: status_payload(1.0, ROBOT, "runtime", "running", "alignment",
                                     {"step": "move_away", "target": TARGET}), lambda: 1.0)
    stop = threading.Event()

    def serve():
        while not stop.wait(0.002):
            tel.poll()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        yield tel, session, got
    finally:
        stop.set()
        th.join(WAIT)
        tel.close()
        session.close()


class SSE:
    """An /events reader in a thread: every item lands in a queue."""

    def __init__(self, url: str):
        self.items: queue.Queue = queue.Queue()
        self.seen: list[dict] = []  # every item taken so far
        host, port = url.removeprefix("http://").rstrip("/").split(":")
        self.sock = socket.create_connection((host, int(port)), timeout=WAIT)
        self.sock.sendall(f"GET /events HTTP/1.1\r\nHost: {host}:{port}\r\n\r\n".encode())
        self.f = self.sock.makefile("rb")
        head = []
        while (line := self.f.readline()) not in (b"\r\n", b""):
            head.append(line.decode().strip())
        assert head[0] == "HTTP/1.1 200 OK" and "Content-Type: text/event-stream" in head, head
        self.th = threading.Thread(target=self._read, daemon=True)
        self.th.start()

    def _read(self):
        try:
            for line in self.f:
                if line.startswith(b"data: "):
                    for it in json.loads(line[6:])["items"]:
                        self.items.put(it)
        except (OSError, ValueError):
            pass

    def wait_for(self, pred, timeout: float = WAIT, *, seen: bool = False):
        """The first new item with pred(item) true (`seen`: or one taken before), within
        timeout (AssertionError otherwise)."""
        if seen:
            for it in self.seen:
                if pred(it):
                    return it
        deadline = threading.Event()
        timer = threading.Timer(timeout, deadline.set)
        timer.start()
        try:
            while not deadline.is_set():
                try:
                    it = self.items.get(timeout=0.05)
                except queue.Empty:
                    continue
                self.seen.append(it)
                if pred(it):
                    return it
        finally:
            timer.cancel()
        raise AssertionError("no such item within the timeout")

    def close(self):
        self.sock.shutdown(socket.SHUT_RDWR)  # ends the reader's readline at once
        self.th.join(WAIT)
        self.f.close()
        self.sock.close()


@pytest.fixture
def node_and_dash():
    port = free_port()
    with synthetic_node(port) as (tel, session, got):
        dash = Dashboard(CFG, [loopback(port)], port=0).start()
        try:
            yield tel, session, got, dash
        finally:
            dash.close()


def get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=WAIT) as r:
        return json.loads(r.read())


def page_token(base: str) -> str:
    """The CSRF token the dashboard serves with its page (what the page echoes on every POST)."""
    with urllib.request.urlopen(base, timeout=WAIT) as r:
        return re.search(r'<meta name="testbed-csrf" content="([^"]+)">', r.read().decode())[1]


def post(url: str, body: bytes) -> tuple[int, dict]:
    """A POST as the dashboard's own page sends it: its Origin, a JSON body, the page's token."""
    base = url[:url.index("/", len("http://"))]
    req = urllib.request.Request(url, data=body, method="POST", headers={
        "Content-Type": "application/json", "Origin": base, CSRF_HEADER: page_token(base + "/")})
    try:
        with urllib.request.urlopen(req, timeout=WAIT) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def publish_until(tel: Telemetry, sse: SSE, rel: str, payload: dict, pred, tries: int = 200):
    """Publish until the page's stream shows it (the subscription is routed in ms)."""
    for _ in range(tries):
        tel.publish(rel, payload)
        try:
            return sse.wait_for(pred, timeout=0.05)
        except AssertionError:
            continue
    raise AssertionError(f"{rel} never reached the page")


def test_api_config_has_what_the_view_draws_to_scale(node_and_dash):
    _, _, _, dash = node_and_dash
    geom = RobotGeometry(CFG)
    doc = {}
    for _ in range(100):  # the target comes from the node's status (polled once a second)
        doc = get_json(dash.url + "api/config")
        if doc["target"] is not None:
            break
        threading.Event().wait(0.1)
    assert doc["robot"] == ROBOT and doc["lab"] is False
    assert doc["table"] == {"size": [4.0, 3.0], "keep_out": 0.1}
    assert doc["base"]["outline_body"] == geom.base_body.tolist()
    assert doc["base"]["centroid_body"] == [0.25, -0.2]
    assert doc["links"] == {"link_radius": CFG.base.link_radius, "joint_radius": CFG.base.joint_radius}
    assert doc["gripper_length"] == CFG.grippers.length
    assert doc["rod"]["length"] == 0.4 and doc["rod"]["width"] == 0.08
    assert doc["boundary_layer"] == CFG.control.boundary_layer
    assert doc["target"] == TARGET
    assert doc["target_rod"] == geom.object_vertices(np.array(TARGET)).tolist()


def test_state_on_the_stream_carries_the_models_joint_points_exactly(node_and_dash):
    tel, _, _, dash = node_and_dash
    sse = SSE(dash.url)
    try:
        snap = sse.wait_for(lambda it: it["k"] == "snapshot")
        assert snap["p"]["config"]["table"]["size"] == [4.0, 3.0]
        st = RobotState(2.5, Q, np.zeros(7), OBJ, np.zeros(3), source="ekf")
        item = publish_until(tel, sse, "state", state_payload(st), lambda it: it["k"] == "state")
        view = item["p"]["view"]
        model = DualArmModel(RobotParams.from_config(CFG))
        geom = RobotGeometry(CFG)
        assert view["joints"] == model.joint_points(Q).tolist()  # exact: JSON keeps float64
        assert view["base"] == geom.base_vertices(Q).tolist()
        assert view["centroid"] == geom.centroid(Q).tolist()
        assert view["rod"] == geom.object_vertices(OBJ).tolist()
        P = model.joint_points(Q)
        ee_to_elbow = P[1] - P[2]
        np.testing.assert_allclose(view["grippers"][0][0], P[2] + ee_to_elbow * CFG.grippers.length / CFG.robot.arm1.l2)
        assert view["grippers"][0][1] == P[2].tolist()
        # the other topics the page shows come through unchanged
        e = errors_payload(2.5, {"dp1_m": 0.1, "dp2_m": math.nan})
        got = publish_until(tel, sse, "control/errors", e, lambda it: it["k"] == "control/errors")
        assert got["p"]["errors"] == {"dp1_m": 0.1, "dp2_m": None}
        # the node's liveliness token (in the snapshot if it was seen before this page came)
        sse.wait_for(lambda it: (it["k"] == "alive" and it["p"].get("runtime") is True)
                     or (it["k"] == "snapshot" and it["p"]["alive"].get("runtime") is True), seen=True)
    finally:
        sse.close()


def test_a_page_started_after_the_run_gets_the_history_in_its_snapshot(node_and_dash):
    tel, _, _, dash = node_and_dash
    first = SSE(dash.url)
    try:
        first.wait_for(lambda it: it["k"] == "snapshot")
        publish_until(tel, first, "control/phase", phase_payload(3.0, "acquisition", "approach", "aligned"),
                      lambda it: it["k"] == "control/phase" and it["p"]["phase"] == "acquisition")
        tel.publish("events", event_payload(Event(3.1, "operator", "estop", {"command": "estop"})))
        first.wait_for(lambda it: it["k"] == "events")
    finally:
        first.close()
    late = SSE(dash.url)
    try:
        snap = late.wait_for(lambda it: it["k"] == "snapshot")["p"]
        assert [p["phase"] for p in snap["phases"]][-1] == "acquisition"
        assert [(e["kind"], e["reason"]) for e in snap["events"]] == [("operator", "estop")]
    finally:
        late.close()


def test_commands_are_the_nodes_replies_and_bad_bodies_get_400(node_and_dash):
    _, _, got, dash = node_and_dash
    url = dash.url + "api/cmd/"
    status, reply = 503, {}
    for _ in range(50):  # until the view session is up (it connects at start)
        status, reply = post(url + "target", json.dumps({"x": 50.0, "y": 0.0, "theta": 0.0}).encode())
        if status != 503:
            break
        threading.Event().wait(0.1)
    with pytest.raises(ValueError) as why:  # the node's own words, from its dispatch
        parse_target(b'{"x": 50.0, "y": 0.0, "theta": 0.0}', CFG.table)
    assert (status, reply) == (200, {"command": "target", "accepted": False, "reason": str(why.value)})
    assert reply["reason"] == "target: (50.000, 0.000) m is off the table's usable area |x| <= 1.900, |y| <= 1.400 m"
    assert post(url + "target", b'{"x": 0.5, "y": 0.2, "theta": 0}') == (
        200, {"command": "target", "accepted": True, "reason": "set"})
    assert post(url + "target", b"{nope") == (
        400, {"error": "body is not JSON: Expecting property name enclosed in double quotes: line 1 column 2 (char 1)"})
    assert post(url + "abort", b"[1, 2]") == (400, {"error": "body must be a JSON object, got list"})
    assert post(url + "fly", b"{}") == (
        400, {"error": "unknown command 'fly' (known: start, abort, estop, target, fault_reset)"})
    assert post(url + "target", b'{"x": NaN, "y": 0, "theta": 0}')[0] == 400
    # an e-stop goes out whatever its body (docs/architecture.md §7)
    assert post(url + "estop", b"garbage") == (200, {"command": "estop", "accepted": True, "reason": "e-stop latched"})
    assert len(got) == 1
    # a command the node does not serve is its refusal, not the dashboard's
    assert post(url + "start", b"") == (200, {"command": "start", "accepted": False,
                                             "reason": "start is not available in this node"})
    assert post(dash.url + "api/login", b'{"user": "a", "password": "b"}') == (
        400, {"error": "this dashboard has no login (not a lab config): commands need none"})


def test_malformed_telemetry_is_counted_and_skipped_never_fatal(node_and_dash):
    tel, session, _, dash = node_and_dash
    sse = SSE(dash.url)
    try:
        sse.wait_for(lambda it: it["k"] == "snapshot")
        good = state_payload(RobotState(1.0, Q, np.zeros(7), OBJ, np.zeros(3)))
        publish_until(tel, sse, "state", good, lambda it: it["k"] == "state")
        base = dash.stats.malformed
        pub = session.declare_publisher(key(ROBOT, "state"))
        pub.put(b"not json")
        pub.put(json.dumps(good | {"q": [1.0, 2.0]}).encode())
        pub.put(json.dumps(good | {"schema": "testbed.joints"}).encode())
        session.put(key(ROBOT, "events"), b'{"schema": "testbed.event", "t": "soon"}')
        pub.put(json.dumps(good | {"t": 9.0}).encode())  # still flowing after the bad ones
        item = sse.wait_for(lambda it: it["k"] == "state" and it["p"]["t"] == 9.0)
        assert item["p"]["view"]["joints"] == DualArmModel(RobotParams.from_config(CFG)).joint_points(Q).tolist()
        stats = get_json(dash.url + "api/stats")
        assert stats["malformed"] - base == 4
        assert stats["pump_errors"] == 0
        assert stats["last_malformed"] == f"testbed/{ROBOT}/events: t must be a finite number"
        pub.undeclare()
    finally:
        sse.close()


def test_a_slow_page_loses_its_oldest_batches_and_never_stalls_the_others(node_and_dash):
    tel, _, _, dash = node_and_dash
    dash.client_queue = 16  # batches per page (256 by default: seconds of a run)
    fast = SSE(dash.url)
    slow = socket.create_connection(("127.0.0.1", dash.port), timeout=WAIT)
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    slow.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{dash.port}\r\n\r\n".encode())  # ...never reads
    try:
        fast.wait_for(lambda it: it["k"] == "snapshot")
        ev = event_payload(Event(0.0, "step", "approach", {"note": "x" * 4000}))
        publish_until(tel, fast, "events", ev, lambda it: it["k"] == "events")
        for i in range(3000):  # 12 MB: far more than the slow page's socket buffers hold (4 MB)
            tel.publish("events", ev | {"t": 10.0 + i})
            if i % 10 == 0:
                threading.Event().wait(0.001)  # let the pump batch it as a run's pace would
        # The fast page still gets what comes next (telemetry itself may drop a sample of the
        # burst on a loaded machine, so the proof is a new one, published until it shows).
        publish_until(tel, fast, "events", ev | {"t": 1e6}, lambda it: it["k"] == "events" and it["p"]["t"] == 1e6)
        stats = get_json(dash.url + "api/stats")
        assert len(stats["clients"]) == 2
        slow_drops, fast_drops = sorted((c["dropped"] for c in stats["clients"]), reverse=True)
        assert slow_drops > 0  # the page that never reads lost its oldest batches
        assert fast_drops < slow_drops  # the one that reads kept up (all of it on a quiet machine)
    finally:
        slow.close()
        fast.close()


def test_a_replay_republishing_in_real_time_looks_like_a_live_run(tmp_path):
    rec = tmp_path / "run.mcap"
    run_mission(CFG, load_scenario("default", CFG), RunOptions(seed=0, estimator="truth", io="truth",
                                                               max_time=1.0, record=str(rec)))
    port = free_port()
    zc = CFG.zenoh.model_copy(update={"listen": [loopback(port)], "connect": []})
    with open_session(zc, log=lambda line: None) as s, Dashboard(CFG, [loopback(port)], port=0) as dash:
        sse = SSE(dash.url)
        try:
            sse.wait_for(lambda it: it["k"] == "snapshot")
            assert dash.connection == f"connected to {loopback(port)}"
            doc = republish(rec, s, 4.0)  # `testbed replay --realtime`, 4x faster
            assert doc["messages"] > 100
            item = sse.wait_for(lambda it: it["k"] == "state", seen=True)
            q = np.array(item["p"]["q"])
            assert item["p"]["view"]["joints"] == DualArmModel(RobotParams.from_config(CFG)).joint_points(q).tolist()
            sse.wait_for(lambda it: it["k"] == "alive" and it["p"].get("replay") is True, seen=True)
            sse.wait_for(lambda it: it["k"] == "alive" and it["p"].get("replay") is False, seen=True)
            assert dash.stats.malformed == 0
        finally:
            sse.close()


def test_a_taken_http_port_is_one_clear_line_and_exit_2():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(DashboardError) as e:
            Dashboard(CFG, [loopback(free_port())], port=port).start()
        line = f"cannot serve on 127.0.0.1:{port}: the port is taken (another dashboard?); choose another with --port"
        assert str(e.value) == line
        cli = subprocess.run(
            [sys.executable, "-c", "import testbed.cli.dashboard; from testbed.cli.main import app; app()",
             "dashboard", "--port", str(port), "--connect", loopback(free_port())],
            capture_output=True, text=True, timeout=60)
    assert cli.returncode == 2
    assert cli.stderr.strip() == f"error: {line}"
    assert cli.stdout == ""


def test_bad_connect_endpoint_is_exit_2():
    cli = subprocess.run(
        [sys.executable, "-c", "import testbed.cli.dashboard; from testbed.cli.main import app; app()",
         "dashboard", "--port", "0", "--connect", "localhost"], capture_output=True, text=True, timeout=60)
    assert cli.returncode == 2
    assert "--connect: 'localhost' is not an endpoint; expected PROTOCOL/HOST:PORT" in cli.stderr


def test_roles_come_from_the_lab_acl():
    text = lab_config_path().read_text()
    assert command_role(text, "operator", ROBOT) == "operator"
    assert command_role(text, "viewer", ROBOT) == "viewer"
    assert command_role(text, "node", ROBOT) == "viewer"  # publishes, never commands
    assert command_role(text, "stranger", ROBOT) == "viewer"  # default deny


def test_a_ctrl_c_before_the_serving_loop_is_an_orderly_stop(monkeypatch):
    """The server's threads can answer before the command's thread reaches its loop (a busy
    machine); a Ctrl-C in that window stops the dashboard cleanly (exit 0, closed), as in the loop."""
    import os  # noqa: PLC0415
    import signal  # noqa: PLC0415

    from typer.testing import CliRunner  # noqa: PLC0415

    import testbed.cli.dashboard  # noqa: F401, PLC0415  registers the command
    from testbed.cli.main import app  # noqa: PLC0415

    start, closed = Dashboard.start, []

    def start_then_ctrl_c(self):
        started = start(self)
        os.kill(os.getpid(), signal.SIGINT)  # delivered here, before the command's loop
        return started

    def close(self, real=Dashboard.close):
        closed.append(self.port)
        real(self)

    monkeypatch.setattr(Dashboard, "start", start_then_ctrl_c)
    monkeypatch.setattr(Dashboard, "close", close)
    before = signal.getsignal(signal.SIGINT)
    r = CliRunner().invoke(app, ["dashboard", "--port", "0", "--connect", loopback(free_port())])
    assert r.exit_code == 0, r.output
    assert closed and "dashboard: http://127.0.0.1:" in r.output
    assert signal.getsignal(signal.SIGINT) is before  # the handlers are given back
