"""The mock lab in its own process, for `testbed run` against the mock devices (test_dry_run_lab.py).

What `testbed run` finds in a lab, on the config's bus (python-can's socketcand interface to
a loopback hub, mocksim.can_hub) and on zenoh: the mock's CAN devices (the four drives, the
IMU, the valve board, the grippers, the e-stop node) on a MuJoCo plant of the default
scenario, stepped in real time at the drives' own rate (DRIVE_HZ); and a vision node: the mock camera
renders the plant's truth every `1 / VISION_HZ` s of the wall clock, the vision pipeline
processes the frame, and its result goes out on `vision/results` stamped with the
monotonic time of the render (one machine: the run's clock), as `testbed vision --publish`
does; it listens on ENDPOINT, where the run connects. Prints `ready` once the devices are on the bus; runs until killed.

    python tests/mock_lab_child.py CONFIG.toml ENDPOINT
"""

from __future__ import annotations

import logging
import sys
import threading
import time

import zenoh

from testbed.backends.remote_vision import RESULTS
from testbed.config import load_config
from testbed.estimation.vision import VisionPipeline
from testbed.json_payload import encode
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, make_plant
from testbed.mocksim.camera import MockCamera
from testbed.mocksim.can_devices import MockCanNetwork
from testbed.model.camera_geometry import Frame
from testbed.telemetry.keys import key
from testbed.telemetry.payloads import vision_result_payload

# The drives' RPDO timeout (3 communication cycles: 60 ms at 50 Hz) stretched this many times:
# four real-time processes on a shared machine's two cores see frames late by more than that.
RPDO_TIMEOUT_SLACK = 10.0
# The drives' own loop (their torque and position laws between SYNCs), whatever rate the
# master's joint loop runs at: a drive's loop does not slow down with its master's.
DRIVE_HZ = 250.0
VISION_HZ = 8.0  # inside a lab's stale-vision limit (0.25 s), light enough for a shared machine


def main() -> None:
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)  # "incomplete message": TCP
    cfg = load_config(sys.argv[1])
    endpoint = sys.argv[2]
    plant = make_plant(cfg, load_scenario("default", cfg), RunOptions(seed=1, io="bus", estimator="ekf"))
    mock = MockCanNetwork(cfg, None, plant, seed=1)
    for d in mock.drives:
        d.power_on()
        layouts = d._layouts

        def stretched(layouts=layouts, d=d) -> None:
            layouts()
            d._cycle *= RPDO_TIMEOUT_SLACK

        d._layouts = stretched
    lock = threading.Lock()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    # the vision node listens and the run connects to it at its start: no connect retry to wait out
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("connect/endpoints", "[]")
    session = zenoh.open(conf)
    results = session.declare_publisher(key(cfg.robot.name, RESULTS))
    camera = MockCamera(cfg, 1, drops=False)
    pipeline = VisionPipeline(cfg)

    def vision() -> None:
        k = 0
        while True:
            with lock:
                tr = plant.truth()
            t = time.monotonic()
            img = camera.render_image(tr.q, tr.object_pose)
            res = pipeline.process(Frame(k, t, img, "mock", t))
            results.put(encode(vision_result_payload(res, t)))
            k += 1
            time.sleep(max(0.0, t + 1.0 / VISION_HZ - time.monotonic()))

    threading.Thread(target=vision, name="vision", daemon=True).start()
    print("ready", flush=True)
    dt = 1.0 / DRIVE_HZ
    t0, k, t_last = time.monotonic(), 0, 0.0
    while True:
        while (delay := t0 + k * dt - time.monotonic()) > 0:
            with lock:
                mock.service()  # SDO answered between steps, as a drive does
            time.sleep(min(delay, 0.0005))
        t = time.monotonic() - t0
        with lock:
            mock.step(t)
            plant.step(t - t_last if k else dt)
        t_last, k = t, k + 1


if __name__ == "__main__":
    main()
