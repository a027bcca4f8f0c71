"""The dashboard page in headless Chromium (Debian's `chromium`, driven by Playwright's sync
API) against a mock mission running in a background thread (truth + bus, ~10x real time
alone, telemetry on a free loopback port).

Skipped with the reason when Playwright or Chromium is missing, unless the CI environment
variable is set: then they must run, and fail instead. Waits are bounded (Playwright's
wait_for_function with timeouts, threading.Event and thread joins), never bare sleeps.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from background_mission import Mission, estop_if_running, status_of
from paths import REPO
from zenoh_nodes import eventually

from testbed.config import default_config, with_overrides
from testbed.mission.sim import RunOptions
from testbed.telemetry.session import free_port, lab_config_path, loopback
from testbed.ui.dashboard import Dashboard

CFG = default_config()
ROBOT = CFG.robot.name
MS = 1000  # Playwright timeouts are in ms
REBIND = "rebind.test"  # a DNS-rebinding page's name: Chromium resolves it to 127.0.0.1 (CHROMIUM_ARGS)
# --no-sandbox: Chromium's sandbox needs user namespaces, which containers often lack; nothing
# in the background talks to the network
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
                 "--disable-extensions", "--disable-sync", "--disable-default-apps",
                 f"--host-resolver-rules=MAP {REBIND} 127.0.0.1"]


def _chromium() -> str | None:
    found = shutil.which("chromium")
    if found:
        return found
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None


def _unavailable() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright)"
    if _chromium() is None:
        return "no chromium executable (apt-get install chromium)"
    return None


@pytest.fixture(scope="module")
def browser():
    why = _unavailable()
    if why is not None:
        if os.environ.get("CI"):
            pytest.fail(f"browser tests must run on CI: {why}")
        pytest.skip(why)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=_chromium(), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def _wait(page, expr: str, timeout_s: float, arg=None):
    return page.wait_for_function(expr, arg=arg, timeout=timeout_s * MS, polling=50)


def _stats(page) -> dict:
    return page.evaluate("() => ({...window.dashboardStats})")


def test_a_live_mission_moves_advances_plots_and_the_estop_aborts_it(browser, tmp_path):
    port = free_port()
    node = with_overrides(CFG, zenoh={"listen": [loopback(port)], "connect": []})
    mission = Mission(node, RunOptions(seed=0, estimator="truth", io="bus", max_time=120.0, telemetry=True,
                                       wait_for_start=True))
    dash = Dashboard(CFG, [loopback(port)], port=0).start()
    page = browser.new_page(viewport={"width": 1400, "height": 1200})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    # an asset that fails to load (the favicon a browser asks for on its own too) is a console error
    console_errors: list[str] = []
    page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
    not_ok: list[str] = []
    page.on("response", lambda r: not_ok.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    try:
        page.goto(dash.url)
        _wait(page, "document.body.dataset.runState === 'waiting'", 40)  # armed, waiting for a start
        assert "runtime" in page.inner_text("#nodes")
        assert page.locator("#btn-estop").is_enabled()

        page.click("#btn-start")
        _wait(page, "document.getElementById('reply').dataset.accepted === 'true'", 5)
        assert page.inner_text("#reply") == "start: accepted — mission starting"

        # the robot moves: the drawn base centroid leaves where it was
        _wait(page, "window.dashboardStats.baseX !== null && window.dashboardStats.phase === 'alignment'", 10)
        s0 = _stats(page)
        _wait(page, "([x, y]) => Math.hypot(window.dashboardStats.baseX - x, window.dashboardStats.baseY - y) > 0.01",
              20, [s0["baseX"], s0["baseY"]])
        assert page.get_attribute("#view", "data-base-x") is not None

        # the phase advances (alignment to acquisition: 20 s of the run) and the Δp plot grows
        timeline0 = page.inner_text("#phase-list")
        dp0 = _stats(page)["dpPoints"]
        _wait(page, "window.dashboardStats.phase === 'acquisition' && window.dashboardStats.step === 'approach'", 60)
        assert page.inner_text("#phase-list") != timeline0
        assert page.inner_text("#phase-now").startswith("acquisition · approach")
        _wait(page, "(n) => window.dashboardStats.dpPoints > n + 50", 5, dp0)

        # mid-approach: the screenshot, for people to look at
        shot = tmp_path / "dashboard-mid-approach.png"
        page.screenshot(path=str(shot), full_page=True)
        assert shot.stat().st_size > 10_000
        if os.environ.get("TESTBED_ARTIFACTS"):
            (REPO / "artifacts").mkdir(exist_ok=True)
            shutil.copy(shot, REPO / "artifacts" / "dashboard-mid-approach.png")

        # (how far the page lags the run and its frame times: benchmarks/bench_dashboard.py)
        # the e-stop: accepted, the mission aborts, the page logs the events
        page.click("#btn-estop")
        _wait(page, "document.getElementById('reply').dataset.command === 'estop'", 5)
        assert page.inner_text("#reply") == "estop: accepted — e-stop latched: valves closed, drives holding"
        res = mission.join(30)
        _wait(page, "document.getElementById('events').innerText.includes('safety: estop_operator')", 5)
        assert "operator: estop" in page.inner_text("#events")
        assert res.outcome == "aborted"
        assert [t.reason for t in res.safety_trips][:1] == ["estop_operator"]
        assert [c.command for c in res.operator_commands] == ["start", "estop"]
        assert dash.stats.malformed == 0 and errors == []
        assert console_errors == [] and not_ok == []
    finally:
        page.close()
        dash.close()
        estop_if_running(mission, CFG, port)  # a failed test: without waiting 120 s


def test_with_the_lab_config_a_viewer_gets_no_controls_and_cannot_command(browser, lab_users, monkeypatch):
    import testbed.mission.assembly as sim  # where the run opens its session

    port = free_port()
    lab = str(lab_config_path())
    node = with_overrides(CFG, zenoh={"listen": [loopback(port)], "connect": [], "acl_file": lab})
    original = sim.open_session
    monkeypatch.setattr(sim, "open_session", lambda zc, **kw: original(zc, users_file=lab_users, **kw))
    mission = Mission(node, RunOptions(seed=0, estimator="truth", io="bus", max_time=60.0, telemetry=True,
                                       wait_for_start=True))
    dash = Dashboard(with_overrides(CFG, zenoh={"acl_file": lab}), [loopback(port)], port=0).start()
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    try:
        page.goto(dash.url)
        _wait(page, "document.body.dataset.role === 'none'", 10)
        assert page.locator("#login").is_visible()
        assert page.locator("#controls").is_hidden()
        assert page.locator("#btn-estop").is_disabled()
        # no login: a command attempt is refused by the dashboard (it has no session to send it on)
        doc = page.evaluate("dashboardCommand('estop', {reason: 'anonymous'})")
        assert doc == {"command": "estop", "accepted": False,
                       "reason": "not logged in: log in as an operator to command (lab config)"}

        for _ in range(100):  # until the mission's node listens (its start-up opens the session)
            page.fill("#login-user", "viewer")
            page.fill("#login-password", "view-secret")
            page.click("#login-submit")
            _wait(page, "document.body.dataset.role === 'viewer' || "
                        "!['', 'logging in…'].includes(document.getElementById('login-error').textContent)", 10)
            if page.evaluate("document.body.dataset.role") == "viewer" or mission.done.wait(0.1):
                break
        _wait(page, "document.body.dataset.role === 'viewer'", 1)
        assert page.inner_text("#whoami") == "viewer (viewer)"
        assert page.locator("#controls").is_hidden() and page.locator("#btn-estop").is_disabled()
        _wait(page, "document.body.dataset.runState === 'waiting'", 20)  # the viewer sees the telemetry
        # a viewer's command: zenoh's ACL on the node drops the query, the page shows the refusal
        doc = page.evaluate("dashboardCommand('estop', {reason: 'viewer'})")
        assert doc == {"command": "estop", "accepted": False,
                       "reason": f"no reply from testbed/{ROBOT}/cmd/estop within 2 s "
                                 "(no node serving it, or not authorized)"}
        assert page.locator("#reply .refused").inner_text() == "refused"

        # the operator gets the controls; an abort while waiting ends the mission
        page.click("#logout")
        _wait(page, "document.body.dataset.role === 'none'", 5)
        page.fill("#login-user", "operator")  # a wrong password: the node's authentication refuses it
        page.fill("#login-password", "wrong")
        page.click("#login-submit")
        _wait(page, "document.getElementById('login-error').textContent.startsWith('cannot connect')", 10)
        assert page.inner_text("#login-error").endswith(
            "as 'operator': no node listening there, or the user/password was refused")
        assert page.locator("#controls").is_hidden()
        page.fill("#login-user", "operator")
        page.fill("#login-password", "op-secret")
        page.click("#login-submit")
        _wait(page, "document.body.dataset.role === 'operator'", 10)
        assert page.locator("#controls").is_visible() and page.locator("#btn-estop").is_enabled()
        page.click("#btn-abort")
        _wait(page, "document.getElementById('reply').dataset.command === 'abort'", 5)
        assert page.inner_text("#reply") == "abort: accepted — aborting: safe state, then stop"
        res = mission.join(20)
        assert (res.outcome, res.reason) == ("aborted", "startup")  # it never started
        _wait(page, "document.getElementById('events').innerText.includes("
                    "\"abort while waiting for the operator's start\")", 5)
        log = page.inner_text("#events")
        assert "operator: abort" in log and "operator: estop" not in log  # the viewer's never arrived
        assert json.dumps(dash.session_doc(None)) == json.dumps(
            {"lab": True, "user": None, "role": None, "can_command": False})
    finally:
        page.close()
        dash.close()
        if not mission.done.is_set():
            mission.done.wait(70)


# Another site's page (another origin: another port): it tries what any page can do to 127.0.0.1.
EVIL_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>a page on another site</title></head>
<body><form id="form" method="POST" enctype="text/plain" target="sink" action="{dash}api/cmd/estop">
<input name='{{"reason": "' value='form"}}'></form><iframe name="sink"></iframe></body></html>"""


class EvilSite:
    """An HTTP server on another loopback port serving EVIL_PAGE (for `dash`, the dashboard's URL)."""

    def __init__(self, dash: str):
        page = EVIL_PAGE.format(dash=dash).encode()

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - the stdlib's name
                self.send_response(200)
                self.send_header("Content-Type", "text/html; charset=utf-8")
                self.send_header("Content-Length", str(len(page)))
                self.end_headers()
                self.wfile.write(page)

            def log_message(self, *args):
                pass

        self.http = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.http.server_address[1]}/"
        self._th = threading.Thread(target=self.http.serve_forever, daemon=True)
        self._th.start()

    def close(self):
        self.http.shutdown()
        self.http.server_close()
        self._th.join(10)


def test_other_sites_and_rebinding_pages_cannot_command_the_pages_own_buttons_can(browser):
    port = free_port()
    node = with_overrides(CFG, zenoh={"listen": [loopback(port)], "connect": []})
    mission = Mission(node, RunOptions(seed=0, estimator="truth", io="bus", max_time=120.0, telemetry=True,
                                       wait_for_start=True))
    dash = Dashboard(CFG, [loopback(port)], port=0).start()
    evil_site = EvilSite(dash.url)
    own, evil, rebound = (browser.new_page() for _ in range(3))
    try:
        own.goto(dash.url)
        _wait(own, "document.body.dataset.runState === 'waiting'", 40)

        # another site's page: a no-CORS text/plain POST (sent, its answer unreadable), a JSON POST
        # (needs a preflight, refused: the request never goes) and a text/plain form
        evil.goto(evil_site.url)
        tried = evil.evaluate("""async (dash) => {
            await fetch(dash + "api/cmd/start", {method: "POST", mode: "no-cors",
                headers: {"Content-Type": "text/plain"}, body: "{}"});
            let json;
            try {
                await fetch(dash + "api/cmd/target", {method: "POST", headers: {"Content-Type": "application/json"},
                    body: JSON.stringify({x: 0.5, y: 0.2, theta: 0})});
                json = "sent";
            } catch (e) { json = "blocked: " + e.name; }
            document.getElementById("form").submit();
            return json;
        }""", dash.url)
        assert tried == "blocked: TypeError"
        assert eventually(lambda: dash.stats.refused >= 3, 10), dash.stats
        assert dash.stats.refused_by == {"origin": 2, "preflight": 1}
        assert dash.stats.last_refused.startswith(f"Origin '{evil_site.url.rstrip('/')}' is not this dashboard's")

        # a DNS-rebinding page: its name now resolves to 127.0.0.1, so its requests are same-origin
        # to the browser; the Host header gives it away, for the page (and its token) as for commands
        resp = rebound.goto(f"http://{REBIND}:{dash.port}/")
        assert resp.status == 403
        assert json.loads(rebound.inner_text("body"))["error"].startswith(f"Host '{REBIND}:{dash.port}' is not")
        doc = rebound.evaluate("""async () => {
            const r = await fetch("/api/cmd/start", {method: "POST", headers: {"Content-Type": "application/json"},
                                                     body: "{}"});
            return {status: r.status, ...(await r.json())};
        }""")
        assert doc["status"] == 403 and doc["error"].startswith(f"Host '{REBIND}:{dash.port}' is not")

        # the dashboard's own origin without the page's token
        doc = own.evaluate("""async () => {
            const r = await fetch("/api/cmd/start", {method: "POST", headers: {"Content-Type": "application/json"},
                                                     body: "{}"});
            return {status: r.status, ...(await r.json())};
        }""")
        assert doc == {"status": 403, "error": "no X-Testbed-CSRF token: reload the dashboard's page"}
        by = dict(dash.stats.refused_by)
        assert by.pop("host") >= 2  # the page, the command (and the browser's own favicon request)
        assert by == {"origin": 2, "preflight": 1, "csrf": 1}

        # none of it reached the run: still waiting for its start
        assert status_of(CFG, port, lambda st: True)["state"] == "waiting"
        assert own.evaluate("document.body.dataset.runState") == "waiting"

        # the page's own controls: retarget, start, abort (the e-stop button: the test above)
        own.fill("#target-x", "0.6")
        own.fill("#target-y", "0.1")
        own.fill("#target-theta", "90")
        own.click("#btn-target")
        _wait(own, "document.getElementById('reply').dataset.command === 'target'", 5)
        assert own.inner_text("#reply") == "target: accepted — target set to x 0.600 m, y 0.100 m, θ 90.0°"
        own.click("#btn-start")
        _wait(own, "document.getElementById('reply').dataset.command === 'start'", 5)
        assert own.inner_text("#reply") == "start: accepted — mission starting"
        _wait(own, "window.dashboardStats.phase === 'alignment'", 20)
        own.click("#btn-abort")
        _wait(own, "document.getElementById('reply').dataset.command === 'abort'", 5)
        assert own.inner_text("#reply") == "abort: accepted — aborting: safe state, then stop"
        res = mission.join(30)
        assert res.outcome == "aborted"
        assert [c.command for c in res.operator_commands] == ["target", "start", "abort"]
        assert res.operator_commands[0].detail["target"] == pytest.approx([0.6, 0.1, 1.5707963267948966])
    finally:
        for p in (own, evil, rebound):
            p.close()
        evil_site.close()
        dash.close()
        estop_if_running(mission, CFG, port)
