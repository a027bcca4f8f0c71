"""Shared fixtures: the default configuration and model."""

from __future__ import annotations

import tomllib

import pytest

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


# The suite runs on two xdist workers, which take tests in collection order: the files of long
# missions go first, so neither worker is left running one alone at the end.
LONG_FIRST = ("test_fullstack.py", "test_missions_drives.py", "test_faults.py", "test_babble.py",
              "test_safe_stop.py", "test_run_telemetry.py", "test_replay.py", "test_missions_bus.py",
              "test_tutorial.py", "test_campaign_engine.py", "test_fault_matrix.py", "test_missions.py")


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.path.name not in LONG_FIRST)  # stable: the rest keep their order
