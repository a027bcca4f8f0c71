"""The dashboard takes commands only from its own page (testbed.ui.same_origin), seen with raw
HTTP (http.client: every header is the test's): against a real mission waiting for its
start, each foreign request is refused 403 with its one-line reason, counted, and never
reaches the node, which stays waiting; the page's own kind of request still commands it.

Loopback only, free ports, multicast off; waits bounded by deadlines.
"""

from __future__ import annotations

import http.client
import json
import re

import pytest
from background_mission import Mission, estop_if_running, status_of
from zenoh_nodes import eventually

from testbed.config import default_config, with_overrides
from testbed.mission.sim import RunOptions
from testbed.telemetry.session import free_port, loopback
from testbed.ui.dashboard import Dashboard
from testbed.ui.same_origin import CSRF_HEADER, CsrfTokens, SameOrigin, split_host

CFG = default_config()
ROBOT = CFG.robot.name
WAIT = 10.0
JSON = "application/json"


def request(port: int, method: str, path: str, body: bytes = b"", host: str | None = None,
            **headers: str) -> tuple[int, dict | str]:
    """One request with exactly these headers (Host: 127.0.0.1:port unless given); (status, JSON or text)."""
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=WAIT)
    try:
        c.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        c.putheader("Host", host or f"127.0.0.1:{port}")
        for k, v in headers.items():
            c.putheader(k.replace("_", "-"), v)
        c.putheader("Content-Length", str(len(body)))
        c.endheaders(body)
        r = c.getresponse()
        data = r.read().decode()
        return r.status, json.loads(data) if r.getheader("Content-Type") == JSON else data
    finally:
        c.close()


def page_token(port: int) -> str:
    status, html = request(port, "GET", "/")
    assert status == 200
    return re.search(r'<meta name="testbed-csrf" content="([^"]+)">', html)[1]


@pytest.fixture
def waiting_run():
    """A truth-mode mission armed and waiting for its start, and a dashboard on it."""
    port = free_port()
    node = with_overrides(CFG, zenoh={"listen": [loopback(port)], "connect": []})
    mission = Mission(node, RunOptions(seed=0, estimator="truth", io="truth", max_time=30.0, telemetry=True,
                                       wait_for_start=True))
    dash = Dashboard(CFG, [loopback(port)], port=0).start()
    try:
        assert status_of(CFG, port, lambda st: st["state"] == "waiting") is not None, "the run never waited"
        assert eventually(lambda: dash.connection.startswith("connected"), WAIT), dash.connection
        yield mission, dash, port
    finally:
        dash.close()
        estop_if_running(mission, CFG, port)


def test_foreign_requests_are_refused_403_and_the_waiting_run_stays_waiting(waiting_run):
    mission, dash, node_port = waiting_run
    port = dash.port
    own = f"http://127.0.0.1:{port}"
    token = page_token(port)
    target = json.dumps({"x": 0.5, "y": 0.2, "theta": 0.0}).encode()
    hdr = {"Content_Type": JSON, CSRF_HEADER: token}
    attempts = [
        # the issue's request: what any web page can send without a preflight
        ("origin", "POST", "/api/cmd/start", b"{}", None, {"Content_Type": "text/plain", "Origin": "http://evil.example"}),
        ("origin", "POST", "/api/cmd/estop", b"{}", None, hdr | {"Origin": "http://evil.example"}),
        ("origin", "POST", "/api/cmd/abort", b"{}", None, hdr | {"Origin": "null"}),
        ("origin", "POST", "/api/cmd/start", b"{}", None, hdr | {"Origin": f"http://127.0.0.1:{port + 1}"}),
        # a DNS-rebinding page: its own name, resolved to 127.0.0.1; same origin as far as it knows
        ("host", "POST", "/api/cmd/target", target, f"rebind.test:{port}", hdr | {"Origin": f"http://rebind.test:{port}"}),
        ("csrf", "POST", "/api/cmd/start", b"{}", None, {"Content_Type": JSON, "Origin": own}),
        ("csrf", "POST", "/api/cmd/start", b"{}", None, {"Content_Type": JSON, "Origin": own,
                                                         CSRF_HEADER: CsrfTokens().issue()}),
        ("content_type", "POST", "/api/cmd/start", b"{}", None, {"Content_Type": "text/plain", "Origin": own,
                                                                 CSRF_HEADER: token}),
        ("origin", "POST", "/api/cmd/start", b"{}", None, hdr),  # neither Origin nor Referer
        ("origin", "POST", "/api/cmd/start", b"{}", None, hdr | {"Referer": "http://evil.example/form.html"}),
        ("origin", "POST", "/api/login", b'{"user": "operator", "password": "x"}', None,
         hdr | {"Origin": "http://evil.example"}),
        ("preflight", "OPTIONS", "/api/cmd/start", b"", None, {"Origin": "http://evil.example",
                                                               "Access-Control-Request-Method": "POST"}),
        ("host", "GET", "/", b"", f"rebind.test:{port}", {}),  # the page, and so its token, too
    ]
    reasons = []
    for kind, method, path, body, host, headers in attempts:
        status, doc = request(port, method, path, body, host, **headers)
        assert status == 403 and isinstance(doc, dict) and set(doc) == {"error"}, (kind, path, status, doc)
        assert "\n" not in doc["error"]
        reasons.append((kind, doc["error"]))
    assert reasons[0] == ("origin", "Origin 'http://evil.example' is not this dashboard's page "
                                    f"({own}): cross-site requests are refused")
    assert reasons[4] == ("host", f"Host 'rebind.test:{port}' is not this dashboard's address "
                                  f"(127.0.0.1:{port}): refused (a DNS-rebinding page?)")
    assert reasons[5] == ("csrf", f"no {CSRF_HEADER} token: reload the dashboard's page")
    assert reasons[6][1] == f"{CSRF_HEADER} token is not one this dashboard issued (restarted since?): reload the page"
    assert reasons[7] == ("content_type", "Content-Type 'text/plain' refused: commands are application/json "
                                          "from the dashboard's page")
    assert reasons[8] == ("origin", "no Origin or Referer header: only the dashboard's own page may send commands")
    assert reasons[11] == ("preflight", "cross-origin request to /api/cmd/start refused: this dashboard grants "
                                        "no CORS preflight")

    # counted, and the run is still waiting for its start
    status, stats = request(port, "GET", "/api/stats")
    assert status == 200
    kinds = [k for k, *_ in attempts]
    assert stats["refused"] == len(attempts)
    assert stats["refused_by"] == {k: kinds.count(k) for k in set(kinds)}
    assert stats["last_refused"] == reasons[-1][1]
    assert status_of(CFG, node_port, lambda st: True)["state"] == "waiting"

    # what the page sends (a browser may leave the Origin out and send the Referer): obeyed
    assert request(port, "POST", "/api/cmd/target", target, **hdr, Referer=own + "/") == (
        200, {"command": "target", "accepted": True, "reason": "target set to x 0.500 m, y 0.200 m, θ 0.0°"})
    assert request(port, "POST", "/api/cmd/start", b"{}", **hdr, Origin=own) == (
        200, {"command": "start", "accepted": True, "reason": "mission starting"})
    assert request(port, "POST", "/api/cmd/abort", b'{"reason": "test"}', **hdr, Origin=own) == (
        200, {"command": "abort", "accepted": True, "reason": "aborting: safe state, then stop"})
    res = mission.join(30)
    assert res.outcome == "aborted"
    # none of the refused start, estop, abort and target ever reached the node
    assert [c.command for c in res.operator_commands] == ["target", "start", "abort"]
    assert res.operator_commands[0].detail["target"] == [0.5, 0.2, 0.0]


def test_every_response_forbids_framing_by_another_site(waiting_run):
    _, dash, _ = waiting_run
    c = http.client.HTTPConnection("127.0.0.1", dash.port, timeout=WAIT)
    try:
        c.request("GET", "/")
        r = c.getresponse()
        r.read()
    finally:
        c.close()
    assert r.status == 200
    assert r.getheader("X-Frame-Options") == "DENY"
    assert r.getheader("Content-Security-Policy") == "frame-ancestors 'none'"


def test_same_origin_rules_without_a_server():
    assert split_host("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert split_host("[::1]:8080") == ("::1", 8080) and split_host("[::1]") == ("::1", 80)
    assert split_host("Example.org") == ("example.org", 80)
    for bad in ("", "::1", "a:b", "1.2.3.4:", "user@host:1", "a/b:1", "[::1"):
        assert split_host(bad) is None, bad
    loop = SameOrigin("127.0.0.1", 8080)
    assert loop.host_ok("127.0.0.1:8080") is None and loop.host_ok("localhost:8080") is None
    for bad in ("127.0.0.1:8081", "evil.example:8080", "10.0.0.2:8080", "", None, "127.0.0.1:8080/x"):
        assert loop.host_ok(bad).kind == "host", bad
    # bound to the wildcard: any address typed in, and the computer's own names; never another name
    wild = SameOrigin("0.0.0.0", 8080, local_names=["labpc", "labpc.lab.example"])
    for ok in ("192.168.1.20:8080", "[fe80::1]:8080", "labpc:8080", "LABPC.lab.example:8080", "localhost:8080"):
        assert wild.host_ok(ok) is None, ok
    assert wild.host_ok("rebind.example:8080").kind == "host"
    t = loop.tokens.issue()
    base = {"Host": "127.0.0.1:8080", "Content-Type": "application/json; charset=utf-8", CSRF_HEADER: t}
    assert loop.command_ok(base | {"Origin": "http://127.0.0.1:8080"}) is None
    assert loop.command_ok(base | {"Origin": "http://localhost:8080", "Host": "localhost:8080"}) is None
    assert loop.command_ok(base | {"Origin": "https://127.0.0.1:8080"}).kind == "origin"  # another scheme
    assert loop.command_ok(base | {"Origin": "http://localhost:8080"}).kind == "origin"  # not the Host used
    assert loop.command_ok(base | {"Referer": "http://127.0.0.1:8080/?x"}) is None
    assert loop.command_ok(base | {"Referer": "http://127.0.0.1:8080.evil.example/"}).kind == "origin"
    assert not loop.tokens.valid(t + "0") and not loop.tokens.valid("") and not loop.tokens.valid(None)
    assert not SameOrigin("127.0.0.1", 8080).tokens.valid(t)  # another server's key
