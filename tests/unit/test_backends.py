"""The loop's backends by name, and what the hardware path leaves out."""

from __future__ import annotations

import subprocess
import sys
from importlib import resources

import cv2
import numpy as np
import pytest

from testbed.backends import BACKENDS, backend_for
from testbed.drivers import cameras


def test_every_backend_name_resolves_to_a_class_of_that_name():
    assert set(BACKENDS) == {"mock-truth", "mock-bus", "hardware", "replay"}
    for name, (module, cls) in BACKENDS.items():
        io = backend_for(name)
        assert (io.__module__, io.__name__) == (module, cls)
        assert callable(io.advance) and callable(io.send_joint)  # the loop's io (LoopIO)


def test_an_unknown_backend_is_refused_with_the_known_names():
    with pytest.raises(ValueError, match=r"unknown backend 'socketcan'; known: mock-truth, mock-bus, hardware, replay"):
        backend_for("socketcan")


def test_the_mock_camera_is_registered_by_the_composition_layer_not_the_drivers():
    assert cameras.BACKENDS["mock"] == ("testbed.mocksim.camera_source", "MockCameraSource")
    drivers_table = subprocess.run(
        [sys.executable, "-c", "import testbed.drivers.cameras as c; print(' '.join(sorted(c.BACKENDS)))"],
        capture_output=True, text=True, check=True).stdout.split()
    # the drivers' own backends, whatever their number (a new one is a module and a table line)
    assert "mock" not in drivers_table and {"opencv", "genicam", "images"} <= set(drivers_table), drivers_table


HARDWARE_RUN = """
import sys
from typer.testing import CliRunner
import testbed.cli.commands  # every sub-command, as the `testbed` entry point registers them
from testbed.cli.main import app
r = CliRunner().invoke(app, sys.argv[1:])
assert r.exit_code == 3 and "start-up: bus and drives:" in r.output, r.output
print(sorted(m for m in sys.modules if m == "mujoco" or m.startswith(("mujoco.", "testbed.mocksim"))))
"""


def test_the_hardware_path_imports_neither_mujoco_nor_the_mock(tmp_path):
    """`testbed run` to the end of a start-up on a virtual bus with no drive on it (every import of
    the run done), in a fresh interpreter: this one has the mock loaded by other tests."""
    cfg = tmp_path / "lab.toml"
    cfg.write_text(resources.files("testbed").joinpath("data/default.toml").read_text()
                   .replace('channel = "testbed0"', f'channel = "nobody-{tmp_path.name}"'))
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "img_00.png"), np.zeros((64, 64), np.uint8))
    argv = ["run", "--config", str(cfg), "--camera", str(frames), "--target", "0.5", "0.2", "0",
            "--no-telemetry", "--no-record", "--no-wait-start"]
    out = subprocess.run([sys.executable, "-c", HARDWARE_RUN, *argv], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"loaded by `testbed run`: {out.stdout}"
