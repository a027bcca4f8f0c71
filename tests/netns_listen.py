"""Run inside a network namespace of its own (`unshare -n`), whose only interface is loopback:
the accept path of the listen guard off loopback, with nothing exposed beyond this namespace.

    unshare -n python tests/netns_listen.py

Brings `lo` up, then starts the real commands bound to the wildcard address (0.0.0.0) and
talks to them through 127.0.0.1: `testbed dashboard --insecure-listen` and `--lab`,
`testbed foxglove-bridge --insecure-listen`, and `testbed sim --listen tcp/0.0.0.0:PORT
--insecure-listen` (whose health topic must say so). Prints one JSON line of what it saw
for tests/integration/test_listen_netns.py to judge. Every wait is bounded by a deadline.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

DEADLINE_S = 60.0


def eventually(probe, timeout: float = DEADLINE_S, pause: float = 0.05):
    end = time.monotonic() + timeout
    while True:
        got = probe()
        if got or time.monotonic() >= end:
            return got
        threading.Event().wait(pause)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def testbed(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "testbed.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def stop(p: subprocess.Popen) -> tuple[int, str, str]:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    return p.returncode, out, err


def get(port: int, path: str, host: str | None = None) -> tuple[int, str]:
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", headers={"Host": host} if host else {})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()
    except OSError:
        return 0, ""


def wildcard_listeners() -> set[int]:
    """Ports this namespace listens on at 0.0.0.0 (/proc/net/tcp: state 0A, local 00000000)."""
    ports = set()
    with open("/proc/net/tcp") as f:
        for line in f.readlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, port = local.split(":")
            if state == "0A" and addr == "00000000":
                ports.add(int(port, 16))
    return ports


def dashboard_insecure(seen: dict) -> None:
    port = free_port()
    p = testbed("dashboard", "--host", "0.0.0.0", "--port", str(port), "--insecure-listen",
                "--connect", f"tcp/127.0.0.1:{free_port()}")
    try:
        status, body = eventually(lambda: (lambda r: r if r[0] else None)(get(port, "/api/stats"))) or (0, "")
        seen["dashboard_insecure"] = {
            "stats_status": status, "insecure_listen": json.loads(body).get("insecure_listen") if body else None,
            "wildcard": port in wildcard_listeners(),
            "ip_host": get(port, "/api/session", host=f"10.1.2.3:{port}")[0],
            "rebind_host": get(port, "/api/session", host=f"rebind.test:{port}")}
    finally:
        seen["dashboard_insecure"]["exit"] = stop(p)


def dashboard_lab(seen: dict) -> None:
    port = free_port()
    p = testbed("dashboard", "--host", "0.0.0.0", "--port", str(port), "--lab",
                "--connect", f"tcp/127.0.0.1:{free_port()}")
    try:
        status, body = eventually(lambda: (lambda r: r if r[0] else None)(get(port, "/api/session"))) or (0, "")
        seen["dashboard_lab"] = {"session_status": status, "session": json.loads(body) if body else None,
                                 "wildcard": port in wildcard_listeners()}
    finally:
        seen["dashboard_lab"]["exit"] = stop(p)


def bridge_insecure(seen: dict) -> None:
    port = free_port()
    p = testbed("foxglove-bridge", "--host", "0.0.0.0", "--port", str(port), "--insecure-listen",
                "--connect", f"tcp/127.0.0.1:{free_port()}", "--duration", "30")

    def handshake(origin: str) -> str:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
                s.sendall(f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                          "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                          "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n"
                          f"Origin: {origin}\r\n\r\n".encode())
                return s.recv(4096).decode("latin-1")
        except OSError:
            return ""
    try:
        evil = eventually(lambda: handshake("http://evil.example"))
        seen["bridge_insecure"] = {"evil": evil.split("\r\n")[0], "app": handshake("https://app.foxglove.dev")
                                   .split("\r\n")[0], "wildcard": port in wildcard_listeners()}
    finally:
        seen["bridge_insecure"]["exit"] = stop(p)


def sim_insecure(seen: dict) -> None:
    import zenoh

    from testbed.config import default_config
    from testbed.telemetry.client import query_json, send_command
    from testbed.telemetry.keys import key
    from testbed.telemetry.session import open_session

    cfg = default_config()
    port = free_port()
    p = testbed("sim", "--truth", "--listen", f"tcp/0.0.0.0:{port}", "--insecure-listen", "--no-record",
                "--wait-start", "--max-time", "3")
    zc = cfg.zenoh.model_copy(update={"mode": "client", "listen": [], "connect": [f"tcp/127.0.0.1:{port}"]})

    def connect():
        try:
            return open_session(zc, log=lambda line: None)
        except zenoh.ZError:
            return None
    s = eventually(connect)
    health = None
    try:
        if s is not None:
            sub = s.declare_subscriber(key(cfg.robot.name, "health"), zenoh.handlers.RingChannel(16))
            waiting = eventually(lambda: (query_json(s, cfg.robot.name, "status", timeout=1.0) or {})
                                 .get("state") == "waiting")
            wildcard = port in wildcard_listeners()
            start = send_command(s, cfg.robot.name, "start")
            sample = eventually(lambda: sub.try_recv(), 30)
            health = json.loads(sample.payload.to_bytes()) if sample is not None else None
            seen["sim_insecure"] = {"waiting": waiting, "start": start.accepted, "wildcard": wildcard,
                                    "health_checks": health["checks"] if health else None}
    finally:
        try:  # it ends by itself after its 3 s of mission
            _, err = p.communicate(timeout=DEADLINE_S)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        seen.setdefault("sim_insecure", {})["exit"] = (p.returncode, "", err)
        if s is not None:
            s.close()


def main() -> None:
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    seen: dict = {}
    for step in (dashboard_insecure, dashboard_lab, bridge_insecure, sim_insecure):
        step(seen)
    print(json.dumps(seen))


if __name__ == "__main__":
    main()
