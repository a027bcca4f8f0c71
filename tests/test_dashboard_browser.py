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
from pathlib import Path

import pytest
import zenoh

from testbed.config import default_config, with_overrides
from testbed.dashboard import Dashboard
from testbed.scenario import load_scenario
from testbed.sim import RunOptions, run_mission
from testbed.telemetry import Inbox, free_port, lab_config_path, loopback, open_session, send_command

CFG = default_config()
ROBOT = CFG.robot.name
REPO = Path(__file__).resolve().parents[1]
MS = 1000  # Playwright timeouts are in ms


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
        # --no-sandbox: Chromium's sandbox needs user namespaces, which containers often lack
        b = pw.chromium.launch(executable_path=_chromium(), args=["--no-sandbox"])
        try:
            yield b
        finally:
            b.close()


class Mission:
    """run_mission in a background thread; `result` once `done` is set."""

    def __init__(self, cfg, opts: RunOptions):
        self.result: dict | None = None
        self.error: BaseException | None = None
        self.done = threading.Event()
        self._th = threading.Thread(target=self._run, args=(cfg, opts), daemon=True)
        self._th.start()

    def _run(self, cfg, opts):
        try:
            self.result = run_mission(cfg, load_scenario("default", CFG), opts)
        except BaseException as e:  # noqa: BLE001 - reported by join()
            self.error = e
        finally:
            self.done.set()

    def join(self, timeout: float) -> dict:
        assert self.done.wait(timeout), f"the mission did not end within {timeout:g} s"
        if self.error is not None:
            raise self.error
        return self.result


def _wait(page, expr: str, timeout_s: float, arg=None):
    return page.wait_for_function(expr, arg=arg, timeout=timeout_s * MS, polling=50)


def _stats(page) -> dict:
    return page.evaluate("() => ({...window.dashboardStats})")


def test_a_live_mission_moves_advances_plots_keeps_up_and_the_estop_aborts_it(browser, tmp_path):
    port = free_port()
    node = with_overrides(CFG, zenoh={"listen": [loopback(port)], "connect": []})
    mission = Mission(node, RunOptions(seed=0, estimator="truth", io="bus", max_time=120.0, telemetry=True,
                                       wait_for_start=True))
    dash = Dashboard(CFG, [loopback(port)], port=0).start()
    page = browser.new_page(viewport={"width": 1400, "height": 1200})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    watcher = None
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

        # keeping up: the page's last state is within 1 s of run time of what the mission publishes
        client = CFG.zenoh.model_copy(update={"mode": "client", "listen": [], "connect": [loopback(port)]})
        watcher = open_session(client, log=lambda line: None)
        inbox = Inbox(watcher, ROBOT, "state", capacity=4)
        lags = []
        for _ in range(200):
            page_t = page.evaluate("window.dashboardStats.lastStateT")
            recs = inbox.drain()  # after the page's: a lag measured here is never flattered
            if recs:
                lags.append(max(r.t for r in recs) - page_t)
            if len(lags) >= 10:
                break
            threading.Event().wait(0.05)
        # The truth-mode mission runs at up to 10x real time here, so one slow page.evaluate round
        # trip on a loaded machine (0.2 s wall) shows as 2 s of run time: the median must be
        # within 1 s, the worst within 3 s.
        assert len(lags) >= 10 and sorted(lags)[len(lags) // 2] < 1.0 and max(lags) < 3.0, lags

        # frame time measured in the page (drawing one frame of the view and the five plots)
        _wait(page, "window.dashboardStats.frames >= 60", 10)
        st = _stats(page)
        print(f"\npage frames {st['frames']}, mean {st['meanFrameMs']:.2f} ms, p95 {st['p95FrameMs']:.2f} ms, "
              f"interval {st['meanIntervalMs']:.1f} ms, messages {st['messages']}, lag max {max(lags):.3f} s")
        assert st["p95FrameMs"] < 50.0, st

        # the e-stop: accepted, the mission aborts, the page logs the events
        page.click("#btn-estop")
        _wait(page, "document.getElementById('reply').dataset.command === 'estop'", 5)
        assert page.inner_text("#reply") == "estop: accepted — e-stop latched: valves closed, drives holding"
        res = mission.join(30)
        _wait(page, "document.getElementById('events').innerText.includes('safety: estop_operator')", 5)
        assert "operator: estop" in page.inner_text("#events")
        assert res["outcome"] == "aborted"
        assert [t["reason"] for t in res["safety_trips"]][:1] == ["estop_operator"]
        assert [c["command"] for c in res["operator_commands"]] == ["start", "estop"]
        assert dash.stats.malformed == 0 and errors == []
    finally:
        if watcher is not None:
            watcher.close()
        page.close()
        dash.close()
        if not mission.done.is_set():  # a failed test: stop the mission without waiting 120 s
            try:
                with open_session(CFG.zenoh.model_copy(update={"mode": "client", "listen": [],
                                                               "connect": [loopback(port)]}),
                                  log=lambda line: None) as s:
                    send_command(s, ROBOT, "estop", {"reason": "test teardown"})
            except zenoh.ZError:
                pass  # the node never listened
            mission.done.wait(30)


def test_with_the_lab_config_a_viewer_gets_no_controls_and_cannot_command(browser, lab_users, monkeypatch):
    import testbed.sim as sim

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
        assert (res["outcome"], res["reason"]) == ("aborted", "startup")  # it never started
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
