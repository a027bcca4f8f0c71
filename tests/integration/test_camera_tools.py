"""The camera tools on the mock camera: snapshots, the printable board, camera info, vision --show,
and the calibration chain (snapshot → calibrate intrinsics → calibrate table) scored against the
mock's true camera."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

import testbed.cli.commands  # noqa: F401  registers every sub-command
from testbed.cli.main import app
from testbed.estimation.camera_model import camera_model, read_extrinsics, read_intrinsics

runner = CliRunner()


def _ok(args):
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    return r.output


def test_snapshots_then_calibration_reproduce_the_mock_camera(cfg, tmp_path):
    _ok(["camera", "snapshot", "--camera", "mock:board", "--out", str(tmp_path / "board"), "--count", "48",
         "--every", "0"])
    boards = sorted(str(p) for p in (tmp_path / "board").glob("*.png"))
    assert len(boards) == 48
    _ok(["calibrate", "intrinsics", "--out", str(tmp_path / "intrinsics.json"), *boards])
    _ok(["camera", "snapshot", "--mock", "--out", str(tmp_path / "table"), "--count", "4", "--every", "0"])
    out = _ok(["calibrate", "table", "--intrinsics", str(tmp_path / "intrinsics.json"), "--out",
               str(tmp_path / "extrinsics.json"), *sorted(str(p) for p in (tmp_path / "table").glob("*.png"))])
    assert "from markers [20, 21, 22, 23]" in out
    truth = camera_model(cfg)
    K, _, size = read_intrinsics(tmp_path / "intrinsics.json")
    assert size == truth.size
    assert abs(K[0, 0] / truth.K[0, 0] - 1) < 0.005 and abs(K[1, 1] / truth.K[1, 1] - 1) < 0.005
    R, t = read_extrinsics(tmp_path / "extrinsics.json")
    error = -R.T @ t - truth.center
    angle_error = math.degrees(math.acos(min(1.0, (np.trace(R @ truth.R.T) - 1) / 2)))
    assert np.linalg.norm(error[:2]) < 1e-3 and angle_error < 0.05
    # Seen from above, height and focal length trade against each other: the table's pose is
    # exact given the intrinsics when the height is off by the focal length's own relative error
    # (48 noisy board views leave fx a few 0.01 % off, i.e. about 1-2 mm of 3.2 m).
    height = truth.center[2]  # above the table's markers
    assert abs(error[2] / height - (K[0, 0] / truth.K[0, 0] - 1)) < 2e-4, (error, K[0, 0] / truth.K[0, 0] - 1)
    assert abs(K[0, 0] / truth.K[0, 0] - 1) < 1e-3


def test_the_printable_board_is_the_one_calibrate_intrinsics_detects_at_scale(tmp_path):
    from PIL import Image

    out = tmp_path / "board.png"
    text = _ok(["calibrate", "board", "--out", str(out), "--dpi", "300"])
    assert "5x7 squares of 472 px = 39.963 mm at 300 dpi" in " ".join(text.split())
    img = Image.open(out)
    assert img.info["dpi"] == pytest.approx((300, 300), abs=0.01)
    grey = np.asarray(img)
    board = cv2.aruco.CharucoBoard((5, 7), 0.040, 0.020, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250))
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    assert len(ids) == 24  # every inner corner
    c = corners.reshape(-1, 2)[np.argsort(ids.ravel())]
    assert np.diff(c[:4, 0]) == pytest.approx([472, 472, 472], abs=0.2)  # one square = 472 px = 40 mm at 300 dpi
    r = runner.invoke(app, ["calibrate", "board", "--out", str(out), "--marker", "0.05"])
    assert r.exit_code == 2 and "marker side 0.05 m must be positive and smaller" in " ".join(r.output.split())


def test_camera_info_on_the_mock_reports_backend_modes_and_frame():
    doc = json.loads(_ok(["camera", "info", "--mock", "--json"]))
    assert doc["backend"] == "mock" and doc["scene"] == "default" and doc["settings"] == []
    assert doc["frame"]["size"] == [1280, 1024] and doc["modes"] == ["1280x1024 Mono8 @ 60 fps"]


def test_an_unknown_backend_or_missing_camera_is_one_line():
    r = runner.invoke(app, ["camera", "info", "--camera", "mock:sky"])
    assert r.exit_code == 2 and "mock camera scene 'sky'" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["camera", "snapshot", "--out", "/tmp/x"])
    assert r.exit_code == 2 and "give --camera SPEC (or --mock" in r.output


def test_vision_show_writes_the_annotated_frame(cfg, tmp_path):
    from testbed.cli.camera import mock_state
    from testbed.estimation.annotate import annotate, reprojection_rms
    from testbed.estimation.vision import VisionPipeline
    from testbed.mocksim.camera_source import MockCameraSource

    png = tmp_path / "latest.png"
    out = _ok(["vision", "--mock", "--frames", "2", "--show", str(png)])
    assert "markers [" in out and "base (" in out and "object (" in out
    img = cv2.imread(str(png))
    assert img.shape == (1024, 1280, 3) and not np.array_equal(img[..., 0], img[..., 2])  # coloured overlay
    # What is drawn: each body's reprojection error, from its estimated pose, is sub-pixel.
    frame = MockCameraSource(cfg, state=mock_state(cfg)).read()
    result = VisionPipeline(cfg).process(frame)
    _, errors = annotate(frame.image, result, cfg, camera_model(cfg))
    assert set(errors) == {"base", "object"} and max(errors.values()) < 0.5
    base = next(o for o in result.observations if getattr(o, "body", "") == "base")
    assert reprojection_rms(result, base, cfg, camera_model(cfg)) == errors["base"]
