"""How far the dashboard's page lags a live run, and how long it takes to draw a frame.

    .venv/bin/python benchmarks/bench_dashboard.py [--samples 20] [--frames 120]

A truth-mode mission on the mock's CAN bus (about 10x real time here) publishes on a free
loopback port; `testbed dashboard` serves it; Debian's headless Chromium (Playwright) shows
the page. Prints:

- lag (s of run time): the newest state a zenoh subscriber of its own has received minus
  the page's last drawn state, read right after the page's (so never flattered), p50 and max
  over `samples` readings; at 10x real time one slow page round trip of 0.1 s shows as 1 s;
- frame time (ms): drawing one frame of the view and the five plots, measured in the page
  (mean and p95 of the last 300 frames), and the mean interval between frames.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import threading
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # the tests' background mission helper

from background_mission import Mission, estop_if_running  # noqa: E402

from testbed.config import default_config, with_overrides  # noqa: E402
from testbed.mission.sim import RunOptions  # noqa: E402
from testbed.telemetry.client import Inbox  # noqa: E402
from testbed.telemetry.session import free_port, loopback, open_session  # noqa: E402
from testbed.ui.dashboard import Dashboard  # noqa: E402

CFG = default_config()
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
        "--disable-extensions"]


def measure(samples: int = 20, frames: int = 120) -> dict:
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    port = free_port()
    node = with_overrides(CFG, zenoh={"listen": [loopback(port)], "connect": []})
    mission = Mission(node, RunOptions(seed=0, estimator="truth", io="bus", max_time=120.0, telemetry=True,
                                       wait_for_start=True))
    dash = Dashboard(CFG, [loopback(port)], port=0).start()
    client = CFG.zenoh.model_copy(update={"mode": "client", "listen": [], "connect": [loopback(port)]})
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 1200})
            page.goto(dash.url)
            page.wait_for_function("document.body.dataset.runState === 'waiting'", timeout=60_000)
            page.click("#btn-start")
            page.wait_for_function("window.dashboardStats.phase === 'alignment'", timeout=30_000)
            with open_session(client, log=lambda line: None) as watcher:
                inbox = Inbox(watcher, CFG.robot.name, "state", capacity=4)
                lags: list[float] = []
                pause = threading.Event()
                while len(lags) < samples and not mission.done.is_set():
                    page_t = page.evaluate("window.dashboardStats.lastStateT")
                    recs = inbox.drain()  # after the page's reading
                    if recs and page_t is not None:
                        lags.append(max(r.t for r in recs) - page_t)
                    pause.wait(0.05)
                page.wait_for_function(f"window.dashboardStats.frames >= {frames}", timeout=60_000)
                st = page.evaluate("() => ({...window.dashboardStats})")
            page.click("#btn-estop")
            browser.close()
    finally:
        dash.close()
        estop_if_running(mission, CFG, port)
    return {"lag_p50_s": statistics.median(lags) if lags else float("nan"),
            "lag_max_s": max(lags) if lags else float("nan"), "lag_samples": len(lags),
            "frames": st["frames"], "frame_mean_ms": st["meanFrameMs"], "frame_p95_ms": st["p95FrameMs"],
            "frame_interval_ms": st["meanIntervalMs"], "messages": st["messages"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20, help="lag readings")
    ap.add_argument("--frames", type=int, default=120, help="frames drawn before the frame times are read")
    a = ap.parse_args()
    r = measure(a.samples, a.frames)
    print(f"dashboard lag behind the run: p50 {r['lag_p50_s']:.3f} s, max {r['lag_max_s']:.3f} s of run time "
          f"({r['lag_samples']} readings, mission at ~10x real time)")
    print(f"page frame time: mean {r['frame_mean_ms']:.2f} ms, p95 {r['frame_p95_ms']:.2f} ms over "
          f"{r['frames']} frames; mean interval {r['frame_interval_ms']:.1f} ms; {r['messages']} messages")


if __name__ == "__main__":
    main()
