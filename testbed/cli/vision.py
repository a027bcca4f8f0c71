"""`testbed calibrate intrinsics|table` and `testbed vision`: the camera from the command line.

Registered on `testbed.cli.main.app` when imported (testbed.cli.commands
imports this module). Errors end in one line and a non-zero exit.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import typer

from testbed.cli.main import app, console, err_console, fail, load_or_fail
from testbed.drivers.cameras import FrameSource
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
    write_extrinsics,
    write_intrinsics,
)
from testbed.estimation.markers import MarkerDetector, dictionary_by_name
from testbed.estimation.vision import VisionPipeline, observation_to_json
from testbed.json_payload import encode
from testbed.telemetry.keys import key
from testbed.telemetry.payloads import observation_payload, vision_result_payload

calibrate_app = typer.Typer(no_args_is_help=True, add_completion=False,
                            help="Camera calibration: intrinsics from ChArUco photos, pose from the table markers.")
app.add_typer(calibrate_app, name="calibrate")


def _check_dictionary(name: str) -> str:
    """The marker dictionary's name, or a one-line failure for one OpenCV does not know."""
    try:
        dictionary_by_name(name)
    except ValueError as e:
        fail(str(e))
    return name


def _read_images(paths: list[Path]) -> list[tuple[str, np.ndarray | None]]:
    out = []
    for p in paths:
        if not p.is_file():
            fail(f"{p}: no such file")
        out.append((str(p), cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)))
    return out


@calibrate_app.command("intrinsics")
def intrinsics_cmd(
    images: list[Path] = typer.Argument(..., help="photos of the ChArUco board (3 or more views)"),
    board: str = typer.Option("5x7", help="squares along x, then y, as OpenCV's CharucoBoard takes them"),
    square: float = typer.Option(0.040, help="square side, m"),
    marker: float = typer.Option(0.020, help="marker side, m"),
    dictionary: str = typer.Option("DICT_6X6_250", help="OpenCV dictionary of the board's markers"),
    legacy: bool = typer.Option(False, help="boards printed by OpenCV < 4.6 with an even number of rows"),
    out: Path = typer.Option(..., "--out", help="JSON file to write"),
) -> None:
    """Intrinsic calibration from ChArUco photos: writes camera_matrix, dist_coeffs, image_size, rms_px."""
    _check_dictionary(dictionary)
    try:
        b = charuco_board(parse_board(board), square, marker, dictionary, legacy)
        cal = calibrate_intrinsics(_read_images(images), b)
    except CalibrationError as e:
        fail(str(e))
    write_intrinsics(out, cal.camera_matrix, cal.dist_coeffs, cal.image_size, cal.rms_px,
                     board={"squares": list(parse_board(board)), "square": square, "marker": marker,
                            "dictionary": dictionary},
                     images=cal.per_image)
    K = cal.camera_matrix
    console.print(f"{len([p for p in cal.per_image if 'rms_px' in p])} of {len(images)} images used; "
                  f"fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} px; "
                  f"rms {cal.rms_px:.3f} px → {out}")
    for p in cal.per_image:
        if "skipped" in p:
            err_console.print(f"skipped {p['image']}: {p['skipped']}", highlight=False)


@calibrate_app.command("table")
def table_cmd(
    images: list[Path] = typer.Argument(..., help="images from the mounted camera showing the table markers"),
    intrinsics: Path = typer.Option(None, help="intrinsics JSON (default: the config's camera)"),
    config: Path = typer.Option(None, help="testbed TOML (default: the embedded one)"),
    dictionary: str = typer.Option(None, help="marker dictionary (default: the config's)"),
    out: Path = typer.Option(..., "--out", help="JSON file to write"),
) -> None:
    """Camera pose in the table frame from the fixed table markers: writes R, t and the position."""
    cfg = load_or_fail(config)
    if dictionary:
        _check_dictionary(dictionary)
    try:
        if intrinsics is not None:
            K, dist, _ = read_intrinsics(intrinsics)
        else:
            cam = camera_model(cfg, config.parent if config else None)
            K, dist = cam.K, cam.dist
        imgs = []
        for name, im in _read_images(images):
            if im is None:
                fail(f"{name}: cannot decode the image (corrupt or not an image)")
            imgs.append(im)
        cal = calibrate_table(imgs, K, dist, cfg, dictionary)
    except (CalibrationError, CalibrationFileError) as e:
        fail(str(e))
    write_extrinsics(out, cal.R, cal.t, cal.rms_px, marker_ids=cal.marker_ids, images=cal.images)
    C = -cal.R.T @ cal.t
    console.print(f"camera at ({C[0]:.4f}, {C[1]:.4f}, {C[2]:.4f}) m from markers {cal.marker_ids}, "
                  f"rms {cal.rms_px:.3f} px → {out}")


def _frame_json(source: str, result) -> str:
    doc = {"source": source, "frame": result.frame, "t": result.t,
           "markers": [{"id": m.id, "corners": np.round(m.corners, 4).tolist()} for m in result.markers],
           "observations": [observation_to_json(o) for o in result.observations]}
    if result.reason:
        doc["reason"] = result.reason
    return json.dumps(doc)


class _MarkersOnly:
    """For images that are not the configured camera's: markers, no observations."""

    def __init__(self, dictionary: str):
        self.detector = MarkerDetector(dictionary, track=False)

    def process(self, frame):
        # imported when the command runs: off the CLI's start-up path
        from testbed.estimation.vision import VisionResult

        if frame.image is None:
            return VisionResult(frame.index, frame.t, frame.source, [], [], "corrupt")
        if frame.image.size == 0:
            return VisionResult(frame.index, frame.t, frame.source, [], [], "empty")
        return VisionResult(frame.index, frame.t, frame.source, self.detector.detect(frame.image), [])


def _write_annotated(path: Path, image: np.ndarray, result, cfg, cam) -> None:
    """The frame annotated (testbed.estimation.annotate), replacing the file atomically."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.estimation.annotate import annotate

    img, _ = annotate(image, result, cfg, cam)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)  # a viewer never sees a half-written file
    if not cv2.imwrite(str(tmp), img):
        fail(f"--show {path}: cannot write")
    tmp.replace(path)


def _show(path: Path | None, frame, result, cfg, cam) -> None:
    """--show: the frame annotated into `path` (nothing without --show or an image)."""
    if path is not None and frame.image is not None:
        _write_annotated(path, frame.image, result, cfg, cam)


def _vision_node(cfg, connect: str | None):
    """The vision node's telemetry: observations only, liveliness testbed/<robot>/alive/vision."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.telemetry.keys import EVERY
    from testbed.telemetry.publisher import Telemetry
    from testbed.telemetry.session import open_session

    if connect is not None and not connect.startswith("tcp/"):
        fail(f"--connect {connect!r}: expected a zenoh endpoint such as tcp/127.0.0.1:7447")
    try:
        session = open_session(cfg.zenoh, listen=[] if connect else None,
                               connect=[connect] if connect else None)
    except Exception as e:  # noqa: BLE001 - zenoh's errors are one line
        fail(f"zenoh: {e}")
    return Telemetry(session, cfg, node="vision", rates={"vision/observations": EVERY})


def _source_spec(source: str | None, mock: bool, publish: bool) -> str:
    """The --source to open (--mock: the mock camera), or a one-line failure."""
    if mock:
        source = "mock"
    if source is None:
        fail("give --source SPEC (or --mock for the mock camera)")
    if source == "zenoh" and not publish:
        fail("--source zenoh (the mock's frames from `testbed sim --vision remote`) goes with --publish")
    return source


class _Published:
    """The vision node's outputs on zenoh: each frame's result and its observations."""

    def __init__(self, tel, cfg):
        # imported when the command runs: off the CLI's start-up path
        from testbed.backends.remote_vision import RESULTS

        self.tel = tel
        self.results = tel.session.declare_publisher(key(cfg.robot.name, RESULTS))

    def put(self, frame, result) -> None:
        # the capture time travels in the payloads
        self.results.put(encode(vision_result_payload(result, frame.t_available or frame.t)))
        for o in result.observations:
            self.tel.publish("vision/observations", observation_payload(o))

    def close(self) -> None:
        self.results.undeclare()
        self.tel.close()
        self.tel.session.close()


@app.command("vision")
def vision_cmd(
    source: str = typer.Option(None, "--source", help="a camera as `testbed run --camera` takes it (BACKEND:DEVICE, "
                                                       "a device index, /dev/videoN, a GStreamer pipeline, mock), "
                                                       "'zenoh' (the frames of `testbed sim --vision remote`), "
                                                       "a video file, an image file or a folder"),
    dictionary: str = typer.Option(None, help="marker dictionary (default: the config's)"),
    as_json: bool = typer.Option(False, "--json", help="one JSON line per frame on stdout"),
    config: Path = typer.Option(None, help="testbed TOML (default: the embedded one)"),
    intrinsics: Path = typer.Option(None, help="intrinsics JSON (overrides the config's)"),
    extrinsics: Path = typer.Option(None, help="camera pose JSON (overrides the config's)"),
    frames: int = typer.Option(0, help="stop after this many frames (0: until the source ends)"),
    fps: float = typer.Option(None, help="frame rate of an image folder (default 1) or a video"),
    publish: bool = typer.Option(False, "--publish", help="publish the observations on zenoh for a `testbed run "
                                                          "--camera remote` elsewhere "
                                                          "(the config's \\[zenoh] section)"),
    connect: str = typer.Option(None, "--connect", help="with --publish: zenoh endpoint of the runtime, "
                                                        "e.g. tcp/10.0.0.2:7447"),
    mock: bool = typer.Option(False, "--mock", help="the mock camera on the default scene (as --source mock)"),
    show: Path = typer.Option(None, "--show", help="write the latest annotated frame to this PNG (markers, "
                                                   "ids, pose axes, reprojection error)"),
) -> None:
    """Run the vision pipeline on a camera, a video, an image or a folder of images."""
    cfg = load_or_fail(config)
    source = _source_spec(source, mock, publish)
    tel = _vision_node(cfg, connect) if publish else None
    name = _check_dictionary(dictionary or cfg.markers.dictionary)
    cam = _camera(cfg, config, intrinsics, extrinsics)
    # imported when the command runs: testbed.cli.camera imports this module
    from testbed.cli.camera import open_cli_camera

    try:  # the camera as `testbed run` opens it: same code, same config
        src = _zenoh_source(tel, cfg) if source == "zenoh" else open_cli_camera(source, False, cfg, fps=fps)
    except CalibrationFileError as e:
        fail(str(e))
    pipeline, n = None, 0
    out = _Published(tel, cfg) if tel is not None else None
    try:
        while not frames or n < frames:
            frame = src.read()
            if frame is None:
                if src.exhausted:
                    break
                time.sleep(0.001)  # a live camera between frames (the CLI, not the control loop)
                continue
            if pipeline is None:
                pipeline = _pipeline(cfg, cam, name, frame)
            result = pipeline.process(frame)
            n += 1
            _show(show, frame, result, cfg, cam)
            if out is not None:
                out.put(frame, result)
            _print_frame(frame.source or source, result, as_json)
    except KeyboardInterrupt:
        pass
    finally:
        src.close()
        if out is not None:
            out.close()
    if not as_json:
        _print_rejected(pipeline)


def _camera(cfg, config: Path | None, intrinsics: Path | None, extrinsics: Path | None):
    """The camera model of the config, with --intrinsics / --extrinsics over it."""
    try:
        cam = camera_model(cfg, config.parent if config else None)
        if intrinsics is not None:
            K, dist, size = read_intrinsics(intrinsics)
            cam = cam.replace(K=K, dist=dist, size=size)
        if extrinsics is not None:
            R, t = read_extrinsics(extrinsics)
            cam = cam.replace(R=R, t=t)
    except CalibrationFileError as e:
        fail(str(e))
    return cam


def _zenoh_source(tel, cfg) -> FrameSource:
    """The mock's frames over zenoh (`testbed sim --vision remote`)."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.backends.remote_vision import ZenohFrameSource

    return ZenohFrameSource(tel.session, cfg.robot.name)


def _pipeline(cfg, cam, name: str, frame):
    """The pipeline for the source's frames: markers only when its images are not the camera's size."""
    img = frame.image
    if img is not None and img.ndim >= 2 and (img.shape[1], img.shape[0]) != cam.size:
        err_console.print(f"note: {img.shape[1]}x{img.shape[0]} images are not the configured "
                          f"camera's {cam.size[0]}x{cam.size[1]}: markers only, no "
                          f"observations (give --intrinsics and --extrinsics)", highlight=False)
        return _MarkersOnly(name)
    return VisionPipeline(cfg, cam, dictionary=name)


def _print_frame(source: str, result, as_json: bool) -> None:
    """One frame's result: a JSON line on stdout, or a line of markers and poses."""
    if as_json:
        sys.stdout.write(_frame_json(source, result) + "\n")
        sys.stdout.flush()
        return
    ids = [m.id for m in result.markers]
    obs = ", ".join(f"{o.body} ({o.pose[0]:+.4f}, {o.pose[1]:+.4f}) m {np.degrees(o.pose[2]):+.3f}°"
                    for o in result.observations if hasattr(o, "body"))
    console.print(f"frame {result.frame} t={result.t:.3f} s markers {ids} "
                  f"{obs or ''}{' ' + result.reason if result.reason else ''}", highlight=False)


def _print_rejected(pipeline) -> None:
    """What the pipeline rejected, by reason (none printed when it rejected nothing)."""
    counters = getattr(pipeline, "counters", None)
    if counters:
        console.print("rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(counters.items())))
