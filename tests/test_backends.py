"""The loop's backends by name."""

from __future__ import annotations

import subprocess
import sys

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
        [sys.executable, "-c", "import testbed.drivers.cameras as c; print(sorted(c.BACKENDS))"],
        capture_output=True, text=True, check=True).stdout
    assert drivers_table.strip() == "['genicam', 'images', 'opencv', 'video']"
