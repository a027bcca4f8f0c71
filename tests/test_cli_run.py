"""`testbed run` (the physical testbed): what it says when the lab's bus or camera is not there."""

from __future__ import annotations

from importlib import resources

from typer.testing import CliRunner

import testbed.cli.run  # noqa: F401  registers the command
from testbed.cli.main import app

RUNNER = CliRunner()
DEFAULT = resources.files("testbed").joinpath("data/default.toml").read_text()


def test_run_names_the_can_interface_it_cannot_open(tmp_path):
    cfg = tmp_path / "lab.toml"
    cfg.write_text(DEFAULT.replace('interface = "virtual"', 'interface = "no_such_interface"'))
    r = RUNNER.invoke(app, ["run", "--config", str(cfg), "--camera", "0", "--target", "0.5", "0.2", "0"])
    assert r.exit_code == 2
    assert "lab.toml: can: cannot open interface 'no_such_interface' channel 'testbed0'" in r.output
    assert "Traceback" not in r.output


def test_run_names_the_camera_it_cannot_open(tmp_path):
    cfg = tmp_path / "lab.toml"
    cfg.write_text(DEFAULT)
    missing = tmp_path / "no_such_video.avi"
    r = RUNNER.invoke(app, ["run", "--config", str(cfg), "--camera", str(missing), "--target", "0.5", "0.2", "0"])
    assert r.exit_code == 2
    assert f"--camera {missing}:" in r.output
    assert "Traceback" not in r.output
