"""A mock mission in a background thread, for tests that act on it from outside (a browser,
raw HTTP, zenoh clients) while it runs; every wait on it is bounded."""

from __future__ import annotations

import threading

import zenoh
from zenoh_nodes import eventually

from testbed.config import TestbedConfig
from testbed.mission.result import MissionResult
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.telemetry.client import query_json, send_command
from testbed.telemetry.session import loopback, open_session


class Mission:
    """run_mission(cfg, the default scenario, opts) in a daemon thread; `result` once `done`."""

    def __init__(self, cfg: TestbedConfig, opts: RunOptions, scenario: str = "default"):
        self.cfg = cfg
        self.result: MissionResult | None = None
        self.error: BaseException | None = None
        self.done = threading.Event()
        self._th = threading.Thread(target=self._run, args=(cfg, opts, scenario), daemon=True)
        self._th.start()

    def _run(self, cfg, opts, scenario):
        try:
            self.result = run_mission(cfg, load_scenario(scenario, cfg), opts)
        except BaseException as e:  # noqa: BLE001 - reported by join()
            self.error = e
        finally:
            self.done.set()

    def join(self, timeout: float) -> MissionResult:
        assert self.done.wait(timeout), f"the mission did not end within {timeout:g} s"
        if self.error is not None:
            raise self.error
        return self.result


def client(cfg: TestbedConfig, port: int):
    """The [zenoh] section of a client of the node listening on loopback `port`."""
    return cfg.zenoh.model_copy(update={"mode": "client", "listen": [], "connect": [loopback(port)]})


def status_of(cfg: TestbedConfig, port: int, pred, timeout: float = 60.0) -> dict | None:
    """The node's first status for which pred holds, from a session of its own (to a deadline)."""
    def probe(s):
        st = query_json(s, cfg.robot.name, "status", timeout=0.5)
        return st if st is not None and pred(st) else None

    def attempt():
        try:
            s = open_session(client(cfg, port), log=lambda line: None)
        except zenoh.ZError:
            return None  # the mission's node does not listen yet
        with s:
            return eventually(lambda: probe(s), timeout)
    return eventually(attempt, timeout, pause=0.05)


def estop_if_running(mission: Mission, cfg: TestbedConfig, port: int, timeout: float = 30.0) -> None:
    """A failed test's teardown: stop the mission without waiting for its max_time."""
    if mission.done.is_set():
        return
    try:
        with open_session(client(cfg, port), log=lambda line: None) as s:
            send_command(s, cfg.robot.name, "estop", {"reason": "test teardown"})
    except zenoh.ZError:
        pass  # the node never listened
    mission.done.wait(timeout)
