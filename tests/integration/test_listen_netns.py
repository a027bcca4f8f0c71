"""Off loopback with the lab config or --insecure-listen, the commands do serve: each bound to
0.0.0.0, but inside a network namespace of their own whose only interface is loopback
(tests/netns_listen.py under `unshare -n`), so nothing is reachable from outside it.

Skipped, saying why, where the machine does not let this user make a network namespace.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from paths import TESTS

SCRIPT = TESTS / "netns_listen.py"


def _netns_unavailable() -> str | None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip is not installed (util-linux, iproute2)"
    p = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True)
    return None if p.returncode == 0 else f"cannot make a network namespace: {p.stderr.strip()}"


@pytest.fixture(scope="module")
def seen() -> dict:
    why = _netns_unavailable()
    if why is not None:
        pytest.skip(why)
    p = subprocess.run(["unshare", "-n", sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_dashboard_on_0_0_0_0_with_insecure_listen_serves_warns_and_still_checks_the_host(seen):
    d = seen["dashboard_insecure"]
    assert d["wildcard"] and d["stats_status"] == 200 and d["insecure_listen"] is True
    code, out, err = d["exit"]
    assert code == 0
    assert err.splitlines() == ["warning: --host 0.0.0.0 is not on loopback and the lab config is not in force: "
                                "anyone on the network could command the robot (--insecure-listen: only on a "
                                "closed lab network)"]
    assert d["ip_host"] == 200  # an address typed in: no name to rebind
    status, body = d["rebind_host"]
    assert status == 403 and json.loads(body)["error"].startswith("Host 'rebind.test:")


def test_dashboard_on_0_0_0_0_with_the_lab_config_serves_the_login_quietly(seen):
    d = seen["dashboard_lab"]
    assert d["wildcard"] and d["session_status"] == 200
    assert d["session"] == {"lab": True, "user": None, "role": None, "can_command": False}
    code, _, err = d["exit"]
    assert code == 0 and err == ""


def test_bridge_on_0_0_0_0_with_insecure_listen_serves_and_refuses_a_foreign_origin(seen):
    b = seen["bridge_insecure"]
    assert b["wildcard"]
    assert b["evil"] == "HTTP/1.1 403 Forbidden"
    assert b["app"] == "HTTP/1.1 101 Switching Protocols"
    code, out, _ = b["exit"]
    assert code == 0
    lines = out.splitlines()
    assert lines[0].startswith("warning: --host 0.0.0.0 is not on loopback and the lab config is not in force")
    assert ("refused a WebSocket client: Origin 'http://evil.example' is not allowed (allowed: "
            "https://app.foxglove.dev; no Origin: non-browser clients); add --allow-origin http://evil.example "
            "to trust it") in lines
    assert lines[-1].endswith("refused 1 WebSocket client(s) for their Origin")


def test_sim_on_0_0_0_0_with_insecure_listen_runs_and_says_so_in_health(seen):
    s = seen["sim_insecure"]
    assert s["wildcard"] and s["waiting"] and s["start"]
    assert s["health_checks"]["insecure_listen"] is True
    code, _, err = s["exit"]
    assert code == 3  # the 3 s mission timed out, as asked
    assert err.splitlines()[0].startswith("warning: zenoh endpoint tcp/0.0.0.0:")
    assert "is not on loopback and the lab config is not in force" in err
