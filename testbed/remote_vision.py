"""Vision from a vision node in another process or on the camera PC (DESIGN §5 "Processes").

`testbed vision --publish` puts each observation on `testbed/<robot>/vision/observations`
with its capture time; here they are taken from a bounded zenoh ring (oldest dropped, zenoh
never blocked, no Python in a callback) and handed to the estimator as VisionResults, one
per capture time, so the EKF fuses them in the past exactly as local ones. The capture
time is on the vision node's clock: on one machine both use the monotonic clock; across
machines the clocks must be synchronized (PTP/chrony) to well under a frame period.
"""

from __future__ import annotations

from testbed.estimation.vision import VisionResult
from testbed.telemetry import Inbox


class RemoteVision:
    """The `take()` of a VisionThread, fed over zenoh."""

    def __init__(self, session, robot: str, capacity: int = 256):
        self.inbox = Inbox(session, robot, "vision/observations", capacity)
        self.received = 0

    def take(self) -> list[VisionResult]:
        by_t: dict[float, list] = {}
        for o in self.inbox.drain():
            by_t.setdefault(o.t, []).append(o)
        self.received += sum(len(v) for v in by_t.values())
        return [VisionResult(-1, t, "remote", [], obs) for t, obs in sorted(by_t.items())]

    @property
    def malformed(self) -> int:
        return self.inbox.malformed

    def close(self) -> None:
        self.inbox.close()
