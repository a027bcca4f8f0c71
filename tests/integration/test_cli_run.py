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
    r = RUNNER.invoke(app, ["run", "--config", str(cfg), "--camera", "0", "--target", "0.5", "0.2", "0",
                            "--no-telemetry", "--no-record"])
    assert r.exit_code == 2
    assert "lab.toml: can: cannot open interface 'no_such_interface' channel 'testbed0'" in r.output
    assert "Traceback" not in r.output


def test_run_names_the_camera_it_cannot_open(tmp_path):
    cfg = tmp_path / "lab.toml"
    cfg.write_text(DEFAULT)
    missing = tmp_path / "no_such_video.avi"
    r = RUNNER.invoke(app, ["run", "--config", str(cfg), "--camera", str(missing), "--target", "0.5", "0.2", "0",
                            "--no-telemetry", "--no-record"])
    assert r.exit_code == 2
    assert f"--camera {missing}:" in r.output
    assert "Traceback" not in r.output


def test_a_drive_that_does_not_answer_ends_the_start_up_in_one_line(tmp_path):
    """The virtual bus with nobody on it: the first drive's SDO gets no answer."""
    import cv2
    import numpy as np

    cfg = tmp_path / "lab.toml"
    cfg.write_text(DEFAULT.replace('channel = "testbed0"', f'channel = "nobody-{tmp_path.name}"'))
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "img_00.png"), np.zeros((64, 64), np.uint8))
    r = RUNNER.invoke(app, ["run", "--config", str(cfg), "--camera", str(frames), "--target", "0.5", "0.2", "0",
                            "--no-telemetry", "--no-record", "--no-wait-start"])
    assert r.exit_code == 3  # the mission did not place the rod
    assert "start-up: bus and drives: drive theta1 (node 1):" in r.output
    assert "aborted: startup" in r.output
    assert "Traceback" not in r.output
