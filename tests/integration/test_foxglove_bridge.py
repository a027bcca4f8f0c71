"""`testbed foxglove-bridge`: a Foxglove WebSocket client sees one advertised
channel per published key (per schema on vision/observations) with the telemetry's JSON
Schemas, and the messages it receives validate against them.

The client speaks the Foxglove WebSocket protocol itself (`websockets`): serverInfo and
advertise ops, subscribe, binary message-data frames (opcode 0x01, uint32 subscription id,
uint64 log time, payload). foxglove-sdk 0.30's server names the protocol
"foxglove.sdk.v1" (the renamed foxglove.websocket.v1, same ops) and rejects a client
offering only the old name, so the client offers both. Loopback, free ports, multicast
scouting off; every wait is bounded (receive timeouts and a deadline), no bare sleeps.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import time
from dataclasses import replace
from types import SimpleNamespace

import jsonschema
import numpy as np
import pytest
from typer.testing import CliRunner

from testbed.cli import bridge as _bridge_cli  # noqa: F401  registers the commands
from testbed.cli.ctl import client_zenoh
from testbed.cli.main import app
from testbed.json_payload import encode
from testbed.loop.safety import SafetySupervisor
from testbed.messages import (
    Event,
    GripperState,
    GripPointsObservation,
    GyroMeasurement,
    JointMeasurement,
    PoseObservation,
    RobotState,
    ValveState,
)
from testbed.telemetry.keys import EVERY, TOPICS, key
from testbed.telemetry.payloads import (
    commands_payload,
    errors_payload,
    event_payload,
    grip_points_payload,
    grippers_payload,
    gyro_payload,
    health_payload,
    joints_payload,
    phase_payload,
    pose_observation_payload,
    safety_payload,
    setpoint_payload,
    state_payload,
    valves_payload,
)
from testbed.telemetry.publisher import Telemetry
from testbed.telemetry.schemas import schema_text
from testbed.telemetry.session import free_port, loopback, open_session
from testbed.ui.foxglove_bridge import NO_SCHEMA, NO_TIME, NOT_JSON, NOT_OBJECT, FoxgloveBridge

websockets_sync = pytest.importorskip("websockets.sync.client")

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
DEADLINE_S = 12.0
MIN_MESSAGES = 5  # per channel: a stream, not one sample


def _payloads(cfg, t: float) -> list[tuple[str, dict]]:
    """One payload of every telemetry schema, on its key, built by the telemetry's builders."""
    q = np.array([1.0, 0.5, 2.0, -0.5, -1.5707963, -0.75, 0.25]) + 1e-3 * t
    st = RobotState(t, q, np.zeros(7), np.array([0.2, 0.0, 1.5707963]), np.zeros(3), False, "truth")
    sp = SimpleNamespace(joints=q[:4], joints_rate=np.zeros(4), centroid=q[5:], centroid_vel=np.zeros(2),
                         theta0=q[4], theta0_rate=0.0)
    cov3, cov4 = np.eye(3) * 1e-6, np.eye(4) * 1e-6
    return [
        ("state", state_payload(st)),
        ("truth", state_payload(st)),
        ("measurements/joints", joints_payload(JointMeasurement(t, q[:4], np.zeros(4), np.full(4, 0.1)))),
        ("measurements/gyro", gyro_payload(GyroMeasurement(t, 0.001, 25.0, int(t * 100) % 256, 0))),
        ("measurements/valves", valves_payload(ValveState(t, 6e5, 0b101, 3, False))),
        ("measurements/grippers", grippers_payload(GripperState(t, (False, False), (False, False)))),
        ("vision/observations", pose_observation_payload(PoseObservation(t, "base", q[[5, 6, 4]], cov3, 4))),
        ("vision/observations", grip_points_payload(
            GripPointsObservation(t, np.array([[0.1, -0.04], [0.3, -0.04]]), np.array([0.0, 1.0]), cov4))),
        ("control/phase", phase_payload(t, "alignment", "rotate", "start")),
        ("control/setpoint", setpoint_payload(t, sp)),
        ("control/commands", commands_payload(t)),
        ("control/errors", errors_payload(t, {"dp1_m": 0.5 - 0.01 * t, "dp2_m": 0.5, "dn_rad": float("nan")})),
        ("health", health_payload(t, "test", "ok", loop_period_s=0.004, loop_max_s=0.005, overruns=0,
                                  checks={"camera_fps": 60.0})),
        ("safety", safety_payload(replace(SafetySupervisor(cfg).status(), t=t))),  # before arming: no stop
        ("events", event_payload(Event(t, "phase", "start", {"from": "init", "to": "alignment"}))),
    ]


def _expected_topics(cfg) -> dict[str, str]:
    out = {}
    for rel, schemas in TOPICS.items():
        for s in schemas:
            out[f"/testbed/{cfg.robot.name}/{rel}" + (f"/{s.removeprefix('testbed.')}" if len(schemas) > 1 else "")] = s
    return out


def test_a_foxglove_client_gets_every_key_as_a_channel_with_messages_valid_against_its_schema(cfg):
    expected = _expected_topics(cfg, )
    port = free_port()
    node_zc = cfg.zenoh.model_copy(update={"listen": [loopback(port)], "connect": []})
    with open_session(node_zc, log=lambda line: None) as node, \
            FoxgloveBridge(cfg.robot.name, port=0, log_time="run") as bridge, \
            open_session(client_zenoh(cfg.zenoh, [loopback(port)]), log=lambda line: None) as client:
        tel = Telemetry(node, cfg, node="test", rates={k: EVERY for k in TOPICS})
        bridge.subscribe(client)
        channels: dict[int, dict] = {}  # advertised, by channel id
        subs: dict[int, int] = {}  # subscription id -> channel id
        got: dict[str, list[tuple[int, bytes]]] = {}  # topic -> (log time, payload)
        sent: dict[tuple[str, float], bytes] = {}  # (schema, t) -> the bytes published
        with websockets_sync.connect(bridge.url, subprotocols=SUBPROTOCOLS, open_timeout=5) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            info = json.loads(ws.recv(timeout=5))
            assert info["op"] == "serverInfo"
            n = 0
            deadline = time.monotonic() + DEADLINE_S
            while time.monotonic() < deadline:
                t = 0.02 * n
                n += 1
                for rel, p in _payloads(cfg, t):
                    assert tel.publish(rel, p)
                    sent[(p["schema"], p["t"])] = encode(p)
                node.put(key(cfg.robot.name, "state"), b"not json {")  # malformed: counted, skipped
                node.put(key(cfg.robot.name, "control/errors"), b'{"t": 1.0, "errors": {}}')
                if n % 25 == 0:  # a subscription the server took for an unknown channel (its
                    # advertise raced it, under load) is asked again under a new id
                    quiet = [c for c in channels if channels[c]["topic"] not in got]
                    if quiet:
                        new = {len(subs) + 1000 * (n + 1) + c: c for c in quiet}
                        subs.update(new)
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": i, "channelId": c} for i, c in new.items()]}))
                # the frames this round brought (the first rounds may precede the subscription)
                while True:
                    try:
                        frame = ws.recv(timeout=0.05)
                    except TimeoutError:
                        break
                    if isinstance(frame, str):
                        op = json.loads(frame)
                        if op["op"] == "advertise":
                            for ch in op["channels"]:
                                channels[ch["id"]] = ch
                                subs[1000 + ch["id"]] = ch["id"]
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                                {"id": 1000 + ch["id"], "channelId": ch["id"]} for ch in op["channels"]]}))
                        continue
                    assert frame[0] == 0x01  # message data
                    sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                    got.setdefault(channels[subs[sub_id]]["topic"], []).append((log_time, frame[13:]))
                if (set(got) == set(expected) and min(len(m) for m in got.values()) >= MIN_MESSAGES
                        and {NOT_JSON, NO_SCHEMA} <= set(bridge.stats.malformed)):
                    break
            assert set(got) == set(expected), (sorted(expected), sorted(got), n)
        tel.close()
        stats, live = bridge.stats, bridge.channels()

    # advertised: exactly one channel per key and schema, the shipped schema, json encoding
    assert {ch["topic"]: ch["schemaName"] for ch in channels.values()} == expected == live
    validators = {}
    for ch in channels.values():
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert ch["schema"] == schema_text(ch["schemaName"])
        rel = ch["topic"].removeprefix(f"/testbed/{cfg.robot.name}/")
        assert ch["metadata"]["zenoh_key"] == key(cfg.robot.name, rel.removesuffix("/pose_observation")
                                                  .removesuffix("/grip_points_observation"))
        validators[ch["topic"]] = jsonschema.Draft202012Validator(json.loads(ch["schema"]))
    # every message: valid against its channel's schema, the bytes published, log time = t
    for topic, msgs in got.items():
        for log_time, data in msgs:
            p = json.loads(data)
            errs = [e.message for e in validators[topic].iter_errors(p)]
            assert errs == [], (topic, errs)
            assert p["schema"] == expected[topic]
            assert data == sent[(p["schema"], p["t"])]
            assert log_time == round(p["t"] * 1e9)
        times = [lt for lt, _ in msgs]
        assert len(times) >= MIN_MESSAGES and times == sorted(times), topic  # in order, as published
    assert stats.malformed[NOT_JSON] >= 1 and stats.malformed[NO_SCHEMA] >= 1
    assert stats.forwarded >= sum(len(m) for m in got.values())
    assert stats.errors == 0


def test_the_bridge_advertises_nothing_a_client_could_command_with_and_checks_the_origin(cfg):
    from websockets.exceptions import InvalidStatus

    refused: list[str] = []
    with FoxgloveBridge(cfg.robot.name, port=0, allowed_origins=("https://app.foxglove.dev", "http://lab-pc:3000"),
                        on_refused=refused.append) as bridge:
        # no client publishing, services, parameters or anything else: read only
        for origin in (None, "https://app.foxglove.dev", "http://lab-pc:3000"):
            with websockets_sync.connect(bridge.url, subprotocols=SUBPROTOCOLS, open_timeout=5, origin=origin) as ws:
                info = json.loads(ws.recv(timeout=5))
                assert info["op"] == "serverInfo" and info["capabilities"] == [], info
        # another site's page (and a sandboxed frame, "null") is refused at the handshake
        for origin in ("http://evil.example", "null", "http://127.0.0.1:8080"):
            with pytest.raises(InvalidStatus) as e:
                websockets_sync.connect(bridge.url, subprotocols=SUBPROTOCOLS, open_timeout=5, origin=origin)
            assert e.value.response.status_code == 403
            assert e.value.response.body.decode().strip() == refused[-1]
        assert refused[0] == ("Origin 'http://evil.example' is not allowed (allowed: http://lab-pc:3000, "
                              "https://app.foxglove.dev; no Origin: non-browser clients); add --allow-origin "
                              "http://evil.example to trust it")
        assert bridge.stats.refused == 3 and bridge.stats.last_refused == refused[-1]
        # the server behind the gate listens on loopback only
        assert bridge.gate.upstream[0].startswith("127.")


def test_channel_names_and_malformed_payloads_without_network(cfg):
    with FoxgloveBridge(cfg.robot.name, port=0) as b:
        obs = key(cfg.robot.name, "vision/observations")
        assert b.topic_for(key(cfg.robot.name, "state"), "testbed.state") == f"/testbed/{cfg.robot.name}/state"
        assert b.topic_for(obs, "testbed.grip_points_observation") == f"/{obs}/grip_points_observation"
        # a key outside TOPICS: the first schema seen keeps the plain name, others are suffixed
        other = key(cfg.robot.name, "vision/results")
        assert b.topic_for(other, "testbed.vision_result") == f"/{other}"
        assert b.topic_for(other, "testbed.event") == f"/{other}/event"
        assert b.topic_for(other, "testbed.vision_result") == f"/{other}"
        for data in (b"\xff\xfe", b"[1, 2]", b'{"schema": "testbed.nope", "t": 0}', b'{"schema": "testbed.state"}',
                     b'{"schema": "testbed.state", "t": NaN}', b'{"schema": "testbed.state", "t": true}'):
            assert not b.forward(key(cfg.robot.name, "state"), data)
        assert b.stats.malformed == {NOT_JSON: 1, NOT_OBJECT: 1, NO_SCHEMA: 1, NO_TIME: 3}
        assert b.channels() == {}
        assert b.forward(key(cfg.robot.name, "events"), encode(event_payload(Event(1.5, "info", "x"))))
        assert b.channels() == {f"/testbed/{cfg.robot.name}/events": "testbed.event"}
        assert b.stats.forwarded == 1 and b.stats.per_channel == {f"/testbed/{cfg.robot.name}/events": 1}


def test_cli_a_taken_port_is_one_line_and_exit_2():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        res = CliRunner().invoke(app, ["foxglove-bridge", "--port", str(port), "--connect", loopback(free_port())])
    assert res.exit_code == 2, res.output
    assert res.output.strip() == (f"error: --port {port}: 127.0.0.1:{port} is already in use "
                                  "(another bridge or Foxglove server?); choose another --port")


def test_cli_without_a_node_waits_then_says_so_within_its_duration():
    where = loopback(free_port())
    res = CliRunner().invoke(app, ["foxglove-bridge", "--port", "0", "--connect", where, "--duration", "0.6"])
    assert res.exit_code == 1, res.output
    lines = res.output.strip().splitlines()
    assert lines[0].startswith("Foxglove WebSocket server on ws://127.0.0.1:")
    assert lines[1] == f"waiting for a testbed node at {where} ..."
    assert lines[-1] == f"error: no testbed node reached at {where} within --duration 0.6 s"


def test_cli_a_ctrl_c_as_the_server_starts_is_an_orderly_stop(monkeypatch):
    """A Ctrl-C the moment the server is up (before the command waits for a node: a busy
    machine) stops the bridge like one in its wait: closed, its closing line, exit 0."""
    real_init = FoxgloveBridge.__init__

    def init_then_ctrl_c(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(FoxgloveBridge, "__init__", init_then_ctrl_c)
    before = signal.getsignal(signal.SIGINT)
    res = CliRunner().invoke(app, ["foxglove-bridge", "--port", "0", "--connect", loopback(free_port())])
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1] == "bridge stopped: 0 messages on 0 channels"
    assert signal.getsignal(signal.SIGINT) is before


def test_cli_bad_endpoint_is_one_line_and_exit_2():
    res = CliRunner().invoke(app, ["foxglove-bridge", "--port", "0", "--connect", "localhost:7447"])
    assert res.exit_code == 2
    assert res.output.strip() == ("error: --connect: 'localhost:7447' is not an endpoint; expected "
                                  "PROTOCOL/HOST:PORT such as tcp/127.0.0.1:7447")
