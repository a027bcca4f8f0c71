"""Vision in another process or on the camera PC (docs/architecture.md §5 "Processes"), over zenoh.

The vision node (`testbed vision --publish`) puts each frame's result on
`testbed/<robot>/vision/results` (a testbed.vision_result payload: the frame index, the
capture time, the observations or why there are none) and each observation on
`vision/observations` for the dashboards. Consumers:

- `RemoteVision` (`testbed run --camera remote`): the `take()` of a VisionThread, fed from
  a bounded zenoh ring (oldest dropped, zenoh never blocked, no Python in a callback); the
  EKF fuses the results at their capture time exactly as local ones. The capture time is
  on the vision node's clock: on one machine both use the monotonic clock; across
  machines the clocks must be synchronized (PTP/chrony) well under a frame period.
- `RemotePipeline` (`testbed sim --vision remote`): the mock's rendered frames go to the
  node on `camera/frames` (raw mono8 with a JSON header; the mock only: a real camera is
  attached to the camera PC) and the loop waits for each frame's result, so the run stays
  deterministic: a remote run is the local run, bit for bit.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import numpy as np
import zenoh

from testbed.estimation.vision import VisionResult
from testbed.model.camera_geometry import Frame
from testbed.telemetry.client import Inbox
from testbed.telemetry.keys import key
from testbed.telemetry.payloads import record_from_payload

FRAMES = "camera/frames"
RESULTS = "vision/results"
FRAME_SCHEMA = "testbed.camera_frame"


def encode_frame(frame: Frame) -> bytes:
    """A frame as one zenoh payload: a JSON header line, then the image bytes."""
    img = np.ascontiguousarray(frame.image) if frame.image is not None else None
    head = {"schema": FRAME_SCHEMA, "t": frame.t, "index": frame.index, "source": frame.source,
            "t_available": frame.t_available, "error": frame.error,
            "shape": list(img.shape) if img is not None else None, "dtype": str(img.dtype) if img is not None else None}
    return json.dumps(head).encode() + b"\n" + (img.tobytes() if img is not None else b"")


def decode_frame(data: bytes) -> Frame:
    """The Frame of `encode_frame`; a malformed payload gives a Frame with `error` set."""
    head, sep, body = data.partition(b"\n")
    try:
        h = json.loads(head)
        if h.get("schema") != FRAME_SCHEMA:
            raise ValueError(f"schema {h.get('schema')!r}")
        img = None
        if h["shape"] is not None:
            img = np.frombuffer(body, dtype=np.dtype(h["dtype"])).reshape(h["shape"])
        return Frame(int(h["index"]), float(h["t"]), img, str(h.get("source", "")), h.get("t_available"),
                     h.get("error"))
    except (ValueError, KeyError, TypeError) as e:
        return Frame(-1, float("nan"), None, "zenoh", None, f"malformed camera frame: {e}")


class RemoteVision:
    """Results of a vision node, for the loop (`take()` like a VisionThread's)."""

    def __init__(self, session: zenoh.Session, robot: str, capacity: int = 64):
        self.inbox = Inbox(session, robot, RESULTS, capacity)
        self.received = 0

    def take(self) -> list[VisionResult]:
        out = [r for r in self.inbox.drain() if isinstance(r, VisionResult)]
        self.received += len(out)
        return out

    @property
    def malformed(self) -> int:
        return self.inbox.malformed

    def close(self) -> None:
        self.inbox.close()


class RemotePipeline:
    """`process(frame)` of a VisionPipeline done by a vision node: the frame is published and
    its result awaited (bounded), so the mock's lockstep run stays deterministic."""

    def __init__(self, session: zenoh.Session, robot: str, timeout: float = 5.0,
                 clock: Callable[[], float] = time.monotonic):
        self.session, self.robot, self.timeout, self.clock = session, robot, timeout, clock
        self._pub = session.declare_publisher(key(robot, FRAMES), congestion_control=zenoh.CongestionControl.BLOCK)
        self._token = session.liveliness().declare_token(key(robot, "alive/camera"))
        self._results = session.declare_subscriber(key(robot, RESULTS), zenoh.handlers.RingChannel(64))
        self.timeouts = 0

    def wait_for_node(self, timeout: float = 10.0) -> bool:
        """True once a vision node is alive (its liveliness token), within `timeout` s."""
        end = self.clock() + timeout
        while self.clock() < end:
            for r in self.session.liveliness().get(key(self.robot, "alive/vision"), timeout=0.5):
                if r.ok is not None:
                    return True
        return False

    def process(self, frame: Frame) -> VisionResult:
        self._pub.put(encode_frame(frame))
        end = self.clock() + self.timeout
        while self.clock() < end:
            sample = self._results.try_recv()
            if sample is None:
                time.sleep(0.0002)  # the node is working on it (another process)
                continue
            try:
                res = record_from_payload(json.loads(sample.payload.to_bytes()))
            except (ValueError, KeyError, TypeError):
                continue
            if isinstance(res, VisionResult) and res.frame == frame.index:
                return res
        self.timeouts += 1
        return VisionResult(frame.index, frame.t, "remote", [], [],
                            f"remote vision: no result within {self.timeout:g} s")

    def close(self) -> None:
        for e in (self._pub, self._token, self._results):
            try:
                e.undeclare()
            except zenoh.ZError:
                pass


class ZenohFrameSource:
    """FrameSource of `testbed vision --source zenoh`: the mock's frames; exhausted once the
    camera's liveliness token (the sim) has come and gone."""

    name = "zenoh"

    def __init__(self, session: zenoh.Session, robot: str):
        self._sub = session.declare_subscriber(key(robot, FRAMES), zenoh.handlers.FifoChannel(8))
        self._live = session.liveliness().declare_subscriber(key(robot, "alive/camera"), history=True)
        self._seen = self._gone = False

    def read(self) -> Frame | None:
        while (tok := self._live.try_recv()) is not None:
            if tok.kind == zenoh.SampleKind.PUT:
                self._seen = True
            elif self._seen:
                self._gone = True
        sample = self._sub.try_recv()
        return decode_frame(sample.payload.to_bytes()) if sample is not None else None

    @property
    def exhausted(self) -> bool:
        return self._gone

    def close(self) -> None:
        for e in (self._sub, self._live):
            try:
                e.undeclare()
            except zenoh.ZError:
                pass
