"""`testbed camera info|snapshot` and `testbed calibrate board`: the camera at bring-up.

Each opens its camera as `testbed run` does (`testbed.drivers.cameras.open_camera`
with the config's camera settings); `--mock` opens the mock camera on the
default scene (the default scenario's start), and `--camera mock:board` the
mock with a ChArUco board in front of it, for calibration snapshots without
hardware. Registered on `testbed.cli.main.app` when imported.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import typer

from testbed.backends import open_camera  # the drivers' camera table with the mock's camera
from testbed.cli.main import app, console, err_console, fail, load_or_fail
from testbed.cli.vision import calibrate_app
from testbed.drivers.cameras import CameraError, parse_spec, refused_lines
from testbed.estimation.calibration import CalibrationError, charuco_board, parse_board

camera_app = typer.Typer(no_args_is_help=True, add_completion=False,
                         help="The camera at bring-up: what it is and runs at, calibration snapshots.")
app.add_typer(camera_app, name="camera")

CAMERA_HELP = ("camera: BACKEND:DEVICE (opencv:/dev/video0, genicam:SERIAL, mock, mock:board) or a device "
               "index, /dev/videoN, a GStreamer pipeline, a video file or an image folder")
FRAME_WAIT = 5.0  # s a command waits for a live camera's first frame


def board_or_fail(board: str, square: float, marker: float, dictionary: str, legacy: bool = False):
    """OpenCV's CharucoBoard from the command line's board options, or a one-line failure."""
    try:
        return charuco_board(parse_board(board), square, marker, dictionary, legacy)
    except (CalibrationError, ValueError) as e:
        fail(str(e))


def mock_state(cfg) -> tuple[np.ndarray, np.ndarray]:
    """The default scenario's start: what the mock camera's default scene shows."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.mission.scenario import builtin

    scn = builtin("default", cfg)
    return scn.q0(), np.asarray(scn.object_pose, float)


def open_cli_camera(spec: str | None, mock: bool, cfg, board=None, *, fps: float | None = None):
    """The camera a command names (`--camera SPEC` or `--mock`), started; refusals printed once."""
    if mock:
        spec = "mock"
    if not spec:
        fail("give --camera SPEC (or --mock for the mock camera)")
    try:
        name, device = parse_spec(spec)
        options: dict = {"fps": fps}
        if name == "mock":
            if device == "board":
                options["board"] = board
            else:
                options["state"] = mock_state(cfg)
        cam = open_camera(spec, cfg, **options)
    except (CameraError, ValueError) as e:
        fail(f"--camera {spec}: {e}")
    for line in refused_lines(cam):
        err_console.print(f"warning: {line}", highlight=False, markup=False, soft_wrap=True)
    return cam


def next_frame(cam, wait: float = FRAME_WAIT):
    """The camera's next frame, waiting for a live one up to `wait` s; None when it has ended."""
    deadline = time.monotonic() + wait
    while True:
        f = cam.read()
        if f is not None or cam.exhausted:
            return f
        if time.monotonic() > deadline:
            fail(f"{cam.name}: no frame in {wait:g} s" + (f" ({cam.error})" if getattr(cam, "error", None) else ""))
        time.sleep(0.002)  # a live camera between frames (the CLI, not the control loop)


@camera_app.command("info")
def info_cmd(
    camera: str = typer.Option(None, "--camera", help=CAMERA_HELP),
    mock: bool = typer.Option(False, "--mock", help="the mock camera on the default scene"),
    config: Path = typer.Option(None, help="testbed TOML (default: the embedded one)"),
    as_json: bool = typer.Option(False, "--json", help="the report as JSON on stdout"),
) -> None:
    """What the camera is: backend, device, modes, current settings, what it refused; one frame's size."""
    cfg = load_or_fail(config)
    cam = open_cli_camera(camera, mock, cfg)
    try:
        doc = cam.info()
        f = next_frame(cam)
        doc["frame"] = None if f is None or f.image is None else {"size": [f.image.shape[1], f.image.shape[0]],
                                                                   "dtype": str(f.image.dtype), "t": f.t}
        doc["settings"] = [{"name": s.name, "asked": s.asked, "got": s.got, "accepted": s.accepted,
                            "note": s.note} for s in getattr(cam, "settings", [])]
    finally:
        cam.close()
    if as_json:
        print(json.dumps(doc, default=str))
        return
    for k, v in doc.items():
        if k != "settings":
            console.print(f"{k}: {v}", highlight=False, markup=False, soft_wrap=True)
    for s in doc["settings"]:
        console.print(f"setting {s['name']}: asked {s['asked']}, got {s['got']}"
                      f"{'' if s['accepted'] else ' REFUSED'}{' (' + s['note'] + ')' if s['note'] else ''}",
                      highlight=False, markup=False)


@camera_app.command("snapshot")
def snapshot_cmd(
    out: Path = typer.Option(..., "--out", help="folder to write the PNGs to"),
    count: int = typer.Option(1, "--count", min=1, help="how many pictures"),
    every: float = typer.Option(1.0, "--every", min=0.0, help="seconds between pictures (move the board)"),
    camera: str = typer.Option(None, "--camera", help=CAMERA_HELP),
    mock: bool = typer.Option(False, "--mock", help="the mock camera on the default scene"),
    config: Path = typer.Option(None, help="testbed TOML (default: the embedded one)"),
    board: str = typer.Option("5x7", help="mock:board: squares along x, then y (as `calibrate intrinsics`)"),
    square: float = typer.Option(0.040, help="mock:board: square side, m"),
    marker: float = typer.Option(0.020, help="mock:board: marker side, m"),
    dictionary: str = typer.Option("DICT_6X6_250", help="mock:board: OpenCV dictionary of the board's markers"),
) -> None:
    """Pictures from the camera as it runs (the config's settings): calibration photos, table views."""
    cfg = load_or_fail(config)
    b = board_or_fail(board, square, marker, dictionary) if camera and camera.startswith("mock:board") else None
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        fail(f"--out {out}: cannot create: {e.strerror}")
    cam = open_cli_camera(camera, mock, cfg, b)
    written = []
    try:
        for i in range(count):
            if i and every > 0:
                time.sleep(every)
            while (f := next_frame(cam)) is not None and f.image is None:
                err_console.print(f"skipped a frame: {f.error}", highlight=False, markup=False)
            if f is None:
                fail(f"{cam.name}: ended after {len(written)} picture(s)")
            path = out / f"snap_{i:03d}.png"
            if not cv2.imwrite(str(path), f.image):
                fail(f"{path}: cannot write")
            written.append(path)
            console.print(f"{path} ({f.image.shape[1]}x{f.image.shape[0]}, t={f.t:.3f} s)", highlight=False)
    finally:
        cam.close()


@calibrate_app.command("board")
def board_cmd(
    out: Path = typer.Option(..., "--out", help="PNG to write"),
    dpi: int = typer.Option(300, "--dpi", min=72, max=2400, help="printer resolution (dots per inch)"),
    board: str = typer.Option("5x7", help="squares along x, then y, as OpenCV's CharucoBoard takes them"),
    square: float = typer.Option(0.040, help="square side, m"),
    marker: float = typer.Option(0.020, help="marker side, m"),
    dictionary: str = typer.Option("DICT_6X6_250", help="OpenCV dictionary of the board's markers"),
    legacy: bool = typer.Option(False, help="the pattern of OpenCV < 4.6 (even number of rows)"),
) -> None:
    """The ChArUco board `calibrate intrinsics` expects (same options), to print at 100 % scale."""
    b = board_or_fail(board, square, marker, dictionary, legacy)
    nx, ny = b.getChessboardSize()
    side_px = round(square / 0.0254 * dpi)
    margin = side_px // 2  # white paper around the squares (the detector needs a quiet zone)
    img = b.generateImage((nx * side_px + 2 * margin, ny * side_px + 2 * margin), marginSize=margin, borderBits=1)
    from PIL import Image  # pillow, matplotlib's image backend: PNG with its print resolution

    try:
        Image.fromarray(img).save(out, dpi=(dpi, dpi))
    except (OSError, ValueError) as e:
        fail(f"{out}: cannot write: {e}")
    printed = side_px / dpi * 25.4
    console.print(f"{out}: {nx}x{ny} squares of {side_px} px = {printed:.3f} mm at {dpi} dpi "
                  f"({img.shape[1] / dpi * 25.4:.1f} x {img.shape[0] / dpi * 25.4:.1f} mm); print at 100 % "
                  f"(no fit to page), measure a square and give `calibrate intrinsics --square` the "
                  f"measured side", highlight=False, soft_wrap=True)
