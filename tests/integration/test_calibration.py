"""Calibration: intrinsics from the real ChArUco photographs, the camera pose from the table
markers of a mock frame, the calibration files and the CLI commands."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from paths import REAL_PHOTOS
from typer.testing import CliRunner

import testbed.cli.vision  # noqa: F401  registers the commands
from testbed.cli.main import app
from testbed.config import with_overrides
from testbed.estimation.calibration import (
    CalibrationError,
    calibrate_intrinsics,
    calibrate_table,
    charuco_board,
    parse_board,
)
from testbed.estimation.camera_model import (
    CalibrationFileError,
    camera_model,
    read_extrinsics,
    read_intrinsics,
    write_intrinsics,
)
from testbed.mocksim.camera import MockCamera

REAL = REAL_PHOTOS
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason=f"real photographs not present at {REAL}")
PHOTOS = [REAL / f"img_0{i}.jpg" for i in range(4)]
runner = CliRunner()


def _opencv_reference():
    """OpenCV's own ChArUco calibration of the four photographs, written out here."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard((5, 7), 0.040, 0.020, d)
    det = cv2.aruco.CharucoDetector(board)
    obj, img = [], []
    for p in PHOTOS:
        cc, ci, _, _ = det.detectBoard(cv2.imread(str(p)))
        o, i = board.matchImagePoints(cc, ci)
        obj.append(o)
        img.append(i)
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, (640, 480), None, None)
    return rms, K, dist.ravel()


@needs_real
def test_intrinsics_from_the_real_charuco_photos_match_opencv():
    board = charuco_board(parse_board("5x7"), 0.040, 0.020, "DICT_6X6_250")
    cal = calibrate_intrinsics([(str(p), cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for p in PHOTOS], board)
    rms, K, _ = _opencv_reference()
    assert cal.image_size == (640, 480)
    assert cal.rms_px < 0.3
    for (i, j) in ((0, 0), (1, 1), (0, 2), (1, 2)):
        assert cal.camera_matrix[i, j] == pytest.approx(K[i, j], rel=0.03)
    assert cal.rms_px == pytest.approx(rms, rel=0.05)
    assert all(p["corners"] == 24 for p in cal.per_image)  # (5-1) × (7-1) inner corners each


@needs_real
def test_cli_calibrate_intrinsics_writes_the_json_the_config_reads(cfg, tmp_path):
    out = tmp_path / "intrinsics.json"
    r = runner.invoke(app, ["calibrate", "intrinsics", "--board", "5x7", "--square", "0.040", "--marker",
                            "0.020", "--dictionary", "DICT_6X6_250", "--out", str(out), *map(str, PHOTOS)])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert np.asarray(doc["camera_matrix"]).shape == (3, 3)
    assert len(doc["dist_coeffs"]) == 5 and doc["image_size"] == [640, 480] and doc["rms_px"] < 0.3
    K, dist, size = read_intrinsics(out)
    assert size == (640, 480) and K[2, 2] == 1.0
    # The config names it (relative to the config's folder) and the camera model uses it.
    named = with_overrides(cfg, camera={"intrinsics_file": "intrinsics.json"})
    cam = camera_model(named, tmp_path)
    assert cam.size == (640, 480) and np.allclose(cam.K, doc["camera_matrix"])


@pytest.mark.parametrize(("args", "message"), [
    (["--board", "5by7"], "board '5by7': expected squares along x and y as NxM, e.g. 5x7"),
    (["--dictionary", "DICT_NOPE"], "unknown marker dictionary 'DICT_NOPE'"),
    (["--marker", "0.05"], "marker side 0.05 m must be positive and smaller than the square side 0.04 m"),
])
def test_cli_calibrate_intrinsics_bad_arguments(tmp_path, args, message):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((10, 10), np.uint8))
    r = runner.invoke(app, ["calibrate", "intrinsics", "--out", str(tmp_path / "o.json"), *args, str(img)])
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert message in " ".join(r.output.split())


def test_cli_calibrate_intrinsics_without_enough_views(tmp_path):
    imgs = []
    for i in range(3):
        p = tmp_path / f"blank{i}.png"
        cv2.imwrite(str(p), np.full((48, 64), 128, np.uint8))
        imgs.append(str(p))
    r = runner.invoke(app, ["calibrate", "intrinsics", "--out", str(tmp_path / "o.json"), *imgs])
    assert r.exit_code == 2
    assert "the board was found in 0 image(s); at least 3 views are needed" in " ".join(r.output.split())


def test_table_calibration_recovers_the_camera_pose(cfg, tmp_path):
    moved = with_overrides(cfg, camera={"position": [0.03, -0.02], "yaw_deg": 1.5, "height_above_table": 3.23})
    cam = MockCamera(moved, seed=4, drops=False)
    q = np.array([1.0, -0.8, 2.2, 0.8, 0.3, -0.5, -0.2])
    img = cam.render_image(q, np.array([0.6, 0.7, 0.3]))
    nominal = camera_model(cfg)  # calibrating starts from the nominal intrinsics
    cal = calibrate_table([img], nominal.K, nominal.dist, cfg)
    C = -cal.R.T @ cal.t
    assert np.allclose(C, [0.03, -0.02, 3.23], atol=3e-3)
    yaw = math.degrees(math.atan2(cal.R[0, 1], cal.R[0, 0]))
    assert yaw == pytest.approx(1.5, abs=0.02)
    assert cal.marker_ids == [20, 21, 22, 23] and cal.rms_px < 0.2
    # The CLI writes it; the camera model then back-projects like the true camera.
    frame = tmp_path / "table.png"
    cv2.imwrite(str(frame), img)
    out = tmp_path / "extrinsics.json"
    r = runner.invoke(app, ["calibrate", "table", "--out", str(out), str(frame)])
    assert r.exit_code == 0, r.output
    R, t = read_extrinsics(out)
    model = camera_model(with_overrides(cfg, camera={"extrinsics_file": str(out)}))
    truth = camera_model(moved)
    px = truth.project_at([[0.5, 0.4], [-1.0, 0.8]], 0.25)
    assert np.allclose(model.backproject(px, 0.25), [[0.5, 0.4], [-1.0, 0.8]], atol=1e-3)


def test_table_calibration_needs_two_table_markers(cfg):
    blank = np.full((cfg.camera.height, cfg.camera.width), 120, np.uint8)
    cam = camera_model(cfg)
    with pytest.raises(CalibrationError, match=r"found 0 of the table markers \[20, 21, 22, 23\]"):
        calibrate_table([blank], cam.K, cam.dist, cfg)


def test_bad_calibration_files_name_the_file_and_key(tmp_path):
    p = tmp_path / "k.json"
    write_intrinsics(p, np.eye(3), np.zeros(5), (640, 480), 0.1)
    doc = json.loads(p.read_text())
    doc["camera_matrix"] = [[1, 0], [0, 1]]
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError, match=r"k.json: camera_matrix: expected shape \[3, 3\], got \[2, 2\]"):
        read_intrinsics(p)
    p.write_text("{not json")
    with pytest.raises(CalibrationFileError, match="k.json: not valid JSON"):
        read_intrinsics(p)
    with pytest.raises(CalibrationFileError, match="missing.json: cannot read"):
        read_extrinsics(tmp_path / "missing.json")


@needs_real
def test_cli_vision_json_on_the_real_photographs(tmp_path):
    r = runner.invoke(app, ["vision", "--source", str(REAL), "--dictionary", "DICT_6X6_250", "--json"])
    assert r.exit_code == 0, r.output
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    assert len(lines) == 7  # every image of the folder, one line each
    single = next(x for x in lines if x["source"].endswith("singlemarkersoriginal.jpg"))
    assert set(single) >= {"source", "frame", "t", "markers", "observations"}
    assert len(single["markers"]) >= 5
    m = single["markers"][0]
    assert isinstance(m["id"], int) and np.asarray(m["corners"]).shape == (4, 2)


def test_cli_vision_errors_are_one_line():
    r = runner.invoke(app, ["vision", "--source", "/no/such/video.avi"])
    assert r.exit_code == 2 and "/no/such/video.avi: no such video file" in r.output
    assert "Traceback" not in r.output
    r = runner.invoke(app, ["vision", "--source", "x.avi", "--dictionary", "DICT_NOPE"])
    assert r.exit_code == 2 and "unknown marker dictionary 'DICT_NOPE'" in r.output
