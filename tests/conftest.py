"""Shared fixtures (the default configuration and model), the suite's order on its two xdist
workers, and the guards that keep it hermetic (the default zenoh port, runs/)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
import zenoh
from paths import REPO

from testbed.config import default_config, default_toml_text
from testbed.model import DualArmModel, RobotParams
from testbed.model.geometry import RobotGeometry


@pytest.fixture(scope="session")
def cfg():
    return default_config()


@pytest.fixture(scope="session")
def params():
    return RobotParams.default()


@pytest.fixture(scope="session")
def model(params):
    return DualArmModel(params)


@pytest.fixture(scope="session")
def geom(cfg):
    return RobotGeometry(cfg)


@pytest.fixture
def default_doc():
    """The default TOML as a fresh dict a test may mutate."""
    return tomllib.loads(default_toml_text())


@pytest.fixture
def lab_users(tmp_path):
    """The users file of a lab-config node: one operator and one viewer account."""
    users = tmp_path / "users.txt"
    users.write_text("operator:op-secret\nviewer:view-secret\n")
    users.chmod(0o600)
    return users


# -- order -----------------------------------------------------------------------------------------
# The suite runs on two xdist workers (`--dist loadgroup`), which take tests in collection order:
# the longest files first, longest at the head, so neither worker is left running one long test
# alone at the end. The rest keep their order behind them.
LONG_FIRST = ("test_fullstack.py", "test_faults.py", "test_missions_bus.py", "test_tutorial.py",
              "test_replay.py", "test_babble.py", "test_run_telemetry.py", "test_fault_matrix.py",
              "test_missions.py", "test_dashboard_browser.py", "test_campaign_engine.py",
              "test_vision_pipeline.py", "test_safe_stop.py", "test_missions_drives.py",
              "test_replay_bus.py", "test_replay_truth.py", "test_listen_netns.py", "test_report.py")
# Files whose tests share one costly module fixture (a recorded mission, a pair of full-stack
# runs, a namespace's processes): each file's tests on one worker, so the fixture runs once.
SHARED_FIXTURE = ("test_babble.py", "test_report.py", "test_replay_truth.py", "test_replay_bus.py",
                  "test_listen_netns.py", "test_vision_pipeline.py", "test_dashboard_browser.py")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in SHARED_FIXTURE:
            item.add_marker(pytest.mark.xdist_group(item.path.stem))
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FIRST)))  # stable: file order kept within


# -- hermetic --------------------------------------------------------------------------------------
def _default_ports() -> set[str]:
    """The ports of the default config's zenoh endpoints (7447): someone's `testbed sim` may hold them."""
    return {ep.rsplit(":", 1)[1] for ep in default_config().zenoh.listen}


@pytest.fixture(autouse=True, scope="session")
def _no_zenoh_on_the_default_port():
    """Every zenoh session a test opens in this process is on a free port: one on the default
    port would join (or be joined by) a developer's running node, two nodes of one robot."""
    ports, real = _default_ports(), zenoh.open

    def guarded(conf, *args, **kwargs):
        endpoints = []
        for key in ("listen/endpoints", "connect/endpoints"):
            value = json.loads(conf.get_json(key))
            endpoints += value if isinstance(value, list) else []  # a dict: zenoh's defaults, unset
        on_default = [ep for ep in endpoints if ep.rsplit(":", 1)[-1].split("#")[0] in ports]
        if on_default:
            raise AssertionError(f"a test opened zenoh on the default endpoint {', '.join(on_default)}: "
                                 "use testbed.telemetry.free_port()")
        return real(conf, *args, **kwargs)

    zenoh.open = guarded
    yield
    zenoh.open = real


_RUNS_BEFORE = pytest.StashKey[set]()


def _runs_files() -> set[Path]:
    runs = REPO / "runs"
    return set(runs.rglob("*")) if runs.is_dir() else set()


def pytest_sessionstart(session):
    session.config.stash[_RUNS_BEFORE] = _runs_files()


def pytest_sessionfinish(session, exitstatus):
    if hasattr(session.config, "workerinput"):  # the controller judges, once
        return
    new = sorted(_runs_files() - session.config.stash[_RUNS_BEFORE])
    if new:
        session.config.get_terminal_writer().line(
            f"the tests wrote into runs/ (write under tmp_path): {', '.join(str(p) for p in new[:5])}", red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED

