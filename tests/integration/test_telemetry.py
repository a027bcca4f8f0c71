"""Telemetry over zenoh: payload schemas, rates, the contract seen from another process,
port conflicts, command queryables, liveliness, and the lab config's access control.

Every session is loopback-only with multicast scouting off, on a free port, and closed.
Waits are bounded (queues, events, process timeouts), never bare sleeps.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
from dataclasses import replace

import jsonschema
import numpy as np
import pytest
from zenoh_nodes import WAIT, CommandNode, client_cfg, eventually, node_cfg, session, status_when_ready

from testbed.config import default_config
from testbed.control.laws import Setpoint
from testbed.json_payload import encode
from testbed.loop.safety import ProposedActuation, SafetyInputs, SafetySupervisor
from testbed.messages import (
    BaseWrench,
    Event,
    GripperCommand,
    GripperState,
    GripPointsObservation,
    GyroMeasurement,
    JointCommand,
    JointMeasurement,
    JointMode,
    PoseObservation,
    RobotState,
    ValveCommand,
    ValveState,
)
from testbed.telemetry.client import Inbox, query_json, send_command
from testbed.telemetry.commands import accept, refuse
from testbed.telemetry.keys import ON_CHANGE, TOPICS, key
from testbed.telemetry.payloads import (
    commands_payload,
    config_payload,
    errors_payload,
    event_payload,
    grippers_payload,
    gyro_payload,
    health_payload,
    joints_payload,
    observation_payload,
    phase_payload,
    record_from_payload,
    safety_payload,
    setpoint_payload,
    state_payload,
    status_payload,
    valves_payload,
)
from testbed.telemetry.publisher import ChangeFilter, RateLimiter, Telemetry, limiter_for
from testbed.telemetry.schemas import load_schema, schema_names
from testbed.telemetry.session import free_port, lab_config_path, loopback, open_session, zenoh_config

BUILDERS = {"testbed.state": state_payload, "testbed.joints": joints_payload, "testbed.gyro": gyro_payload,
            "testbed.valves": valves_payload, "testbed.grippers": grippers_payload,
            "testbed.pose_observation": observation_payload}


def sample_payloads(t: float, phase: str = "alignment") -> dict[str, dict]:
    """One payload per topic, built from testbed.messages records."""
    st = RobotState(t=t, q=np.arange(7.0), qd=np.zeros(7), object_pose=np.array([1.0, 0.5, 0.2]),
                    object_vel=np.zeros(3), source="ekf")
    return {
        "state": state_payload(st),
        "truth": state_payload(RobotState(t=t, q=np.zeros(7), qd=np.zeros(7), object_pose=np.zeros(3),
                                          object_vel=np.zeros(3))),
        "measurements/joints": joints_payload(JointMeasurement(t, np.zeros(4), np.zeros(4),
                                                               np.array([0.1, np.nan, 0, 0]))),
        "measurements/gyro": gyro_payload(GyroMeasurement(t, 0.01, counter=3)),
        "measurements/valves": valves_payload(ValveState(t, 6e5, 0b1010_0001)),
        "measurements/grippers": grippers_payload(GripperState(t, (True, False), (False, False))),
        "vision/observations": observation_payload(PoseObservation(t, "base", np.array([0.1, 0.2, 0.3]),
                                                                   np.eye(3) * 1e-6, 4)),
        "control/phase": phase_payload(t, phase, "translate", "start"),
        "control/setpoint": setpoint_payload(t, Setpoint(joints=np.zeros(4))),
        "control/commands": commands_payload(
            t, JointCommand(t, JointMode.TORQUE, np.ones(4)), BaseWrench(t, np.array([0.1, 0.0]), 0.01),
            ValveCommand(t, np.zeros(8), 0.1), GripperCommand(t, (False, True))),
        "control/errors": errors_payload(t, {"centroid_m": 0.002, "theta0_rad": float("inf")}),
        "health": health_payload(t, "runtime", "ok", loop_period_s=0.004, loop_max_s=0.0051, overruns=0,
                                 checks={"can": True, "gyro_age_s": 0.004}),
        "safety": safety_payload(_stopping_status(t)),
        "events": event_payload(Event(t, "phase", "aligned", {"err": np.float64(0.001), "x": np.ones(2)})),
    }


def _stopping_status(t: float):
    """A safety stage braking after an operator e-stop (its status, for the `safety` payload)."""
    s = SafetySupervisor(default_config())
    st = RobotState(t=t, q=np.array([1.5, 0.3, 1.5, -0.3, 0.0, 0.0, 0.0]), qd=np.array([0, 0, 0, 0, 0, 0.03, 0]),
                    object_pose=np.array([0.0, 1.0, 0.0]), object_vel=np.zeros(3))
    clean = SafetyInputs(t_joints=t, t_gyro=t, t_vision=t, estimate_trusted=True, state=st, clearance=0.2)
    s.step(t, clean, ProposedActuation())
    s.arm(t)
    s.step(t, replace(clean, estop_operator=True), ProposedActuation())
    return s.status()


def validate(payload: dict, allowed: tuple[str, ...] | None = None) -> None:
    assert allowed is None or payload["schema"] in allowed
    jsonschema.Draft202012Validator(load_schema(payload["schema"])).validate(payload)


# -- payloads, schemas, rates (no network) -----------------------------------------
def test_every_schema_is_valid_and_every_payload_matches_it(cfg):
    for name in schema_names():
        jsonschema.Draft202012Validator.check_schema(load_schema(name))
    for rel, p in sample_payloads(1.5).items():
        validate(json.loads(encode(p)), TOPICS[rel])
    grip = observation_payload(GripPointsObservation(2.0, np.zeros((2, 2)), np.array([0.0, 1.0]), np.eye(4)))
    validate(grip, TOPICS["vision/observations"])
    validate(config_payload(0.0, cfg))
    validate(status_payload(0.0, "dualarm", "runtime", "idle", "init", {"seed": 3}))
    validate(commands_payload(0.0))  # nothing sent this tick


def test_non_finite_numbers_become_null():
    p = sample_payloads(0.0)
    assert json.loads(encode(p["measurements/joints"]))["torque"] == [0.1, None, 0.0, 0.0]
    assert json.loads(encode(p["control/errors"]))["errors"] == {"centroid_m": 0.002, "theta0_rad": None}
    assert json.loads(encode({"schema": "x", "t": 0.0, "detail": {"a": float("nan")}}))["detail"] == {"a": None}


def test_payloads_give_back_their_records_exactly():
    p = sample_payloads(0.123456789)
    for rel in ("state", "measurements/joints", "measurements/gyro", "measurements/valves",
                "measurements/grippers", "vision/observations"):
        wire = json.loads(encode(p[rel]))
        assert json.loads(encode(BUILDERS[wire["schema"]](record_from_payload(wire)))) == wire, rel
    st = record_from_payload(json.loads(encode(p["state"])))
    assert st.object_pose.tolist() == [1.0, 0.5, 0.2] and st.source == "ekf" and st.t == 0.123456789
    with pytest.raises(KeyError, match="no record type for payload schema 'testbed.health'"):
        record_from_payload(p["health"])


def test_rate_limiter_takes_every_fifth_tick_of_a_250_hz_loop():
    lim = RateLimiter(50.0)
    admitted = [k for k in range(250) if lim.admit(sum([0.004] * k))]
    assert admitted == list(range(0, 250, 5))
    lim = RateLimiter(1.0)
    assert [lim.admit(t) for t in (0.0, 0.5, 0.999999999, 5.0, 5.5, 6.0)] == [True, False, True, True, False,
                                                                              True]


def test_change_filter_ignores_time():
    f = ChangeFilter()
    a, b = phase_payload(0.0, "alignment"), phase_payload(0.5, "alignment")
    assert [f.admit(a), f.admit(b), f.admit(phase_payload(0.6, "acquisition"))] == [True, False, True]


def test_the_safety_state_is_repeated_for_a_viewer_that_joins_late():
    f = limiter_for("safety", ON_CHANGE)
    same = [{"t": t, "state": "armed"} for t in (0.0, 0.5, 0.99, 1.0, 1.5, 2.1)]
    assert [f.admit(p) for p in same] == [True, False, False, True, False, True]  # once a second
    assert f.admit({"t": 2.2, "state": "tripped"})  # a change at once
    phase = limiter_for("control/phase", ON_CHANGE)  # the dashboard seeds the phase itself
    assert [phase.admit(phase_payload(t, "alignment")) for t in (0.0, 5.0)] == [True, False]


def test_configs_never_scout_by_multicast(cfg):
    conf = zenoh_config(cfg.zenoh)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    lab = zenoh_config(cfg.zenoh.model_copy(update={"acl_file": str(lab_config_path())}))
    assert json.loads(lab.get_json("scouting/multicast/enabled")) is False
    assert json.loads(lab.get_json("access_control/enabled")) is True



def test_the_serving_nodes_users_file_comes_from_the_toml_and_must_be_readable(cfg, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("operator:op-secret\n")
    conf = zenoh_config(cfg.zenoh.model_copy(update={"users_file": str(users)}))
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(users)
    other = tmp_path / "other.txt"
    other.write_text("viewer:v\n")
    conf = zenoh_config(cfg.zenoh.model_copy(update={"users_file": str(users)}), users_file=other)
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(other)  # the argument wins
    missing = tmp_path / "missing.txt"
    with pytest.raises(ValueError, match=r"^zenoh.users_file: cannot read .*missing.txt: No such file or directory$"):
        zenoh_config(cfg.zenoh.model_copy(update={"users_file": str(missing)}))


# -- sessions ----------------------------------------------------------------------
_SUBSCRIBER = textwrap.dedent("""
    import json, sys, zenoh
    endpoint, robot, n_keys = sys.argv[1], sys.argv[2], int(sys.argv[3])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    got = {}
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber("testbed/**")
        print("ready", flush=True)
        for sample in sub:  # the subscriber's own channel: no callback, no zenoh call inside one
            got.setdefault(str(sample.key_expr), json.loads(sample.payload.to_bytes()))
            if len(got) == n_keys:
                break
        tokens = [str(r.ok.key_expr) for r in s.liveliness().get(f"testbed/{robot}/alive/**", timeout=5)
                  if r.ok is not None]
    print(json.dumps({"samples": got, "alive": tokens}), flush=True)
""")


def test_another_process_receives_every_key_valid_against_its_schema(cfg):
    port = free_port()
    with session(node_cfg(cfg, port)) as s:
        tel = Telemetry(s, cfg, node="runtime")
        proc = subprocess.Popen([sys.executable, "-c", _SUBSCRIBER, loopback(port), cfg.robot.name,
                                 str(len(TOPICS))], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            # publish rounds until the other process has every key; t advances 1 s per
            # round so each rate limiter (50 Hz, 1 Hz, on change) admits one sample
            for k in range(int(WAIT / 0.02)):
                for rel, p in sample_payloads(float(k), ("alignment", "acquisition")[k % 2]).items():
                    assert tel.publish(rel, p)
                try:
                    proc.wait(timeout=0.02)
                    break
                except subprocess.TimeoutExpired:
                    pass
            out, _ = proc.communicate(timeout=WAIT)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        tel.close()
    result = json.loads(out.splitlines()[-1])
    assert sorted(result["samples"]) == sorted(key(cfg.robot.name, rel) for rel in TOPICS)
    for rel in TOPICS:
        validate(result["samples"][key(cfg.robot.name, rel)], TOPICS[rel])
    assert result["alive"] == [f"testbed/{cfg.robot.name}/alive/runtime"]


def test_rates_are_applied_to_publishing(cfg):
    port = free_port()
    with session(node_cfg(cfg, port)) as s:
        tel = Telemetry(s, cfg)
        for k in range(250):  # one second of a 250 Hz loop
            t = k * 0.004
            p = sample_payloads(t, "alignment" if k < 100 else "acquisition")
            for rel in ("state", "health", "control/phase"):
                due = tel.due(rel, t)
                assert tel.publish(rel, p[rel]) == due or rel == "control/phase"
        tel.close()
    assert tel.stats.per_topic == {"state": 50, "health": 1, "control/phase": 2}


_STALLED = textwrap.dedent("""
    import json, sys, zenoh
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber("testbed/**")
        print("ready", flush=True)
        sys.stdin.read()
""")


def test_a_stalled_subscriber_never_blocks_publishing(cfg):
    """A subscriber that stops reading (SIGSTOP) fills the TCP buffers; puts then drop
    instead of waiting (congestion control BLOCK would hold one put for 5 s)."""
    port = free_port()
    with session(node_cfg(cfg, port)) as s:
        tel = Telemetry(s, cfg, rates={"state": "every"})
        proc = subprocess.Popen([sys.executable, "-c", _STALLED, loopback(port)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            pub = tel._pubs["state"]
            for _ in range(int(WAIT / 0.01)):  # bounded: until the subscription is known here
                if pub.matching_status.matching:
                    break
                threading.Event().wait(0.01)
            assert pub.matching_status.matching
            os.kill(proc.pid, signal.SIGSTOP)
            big = {"schema": "testbed.state", "t": 0.0, "pad": "x" * 8000}
            published: list[bool] = []

            def publish_all() -> None:
                for i in range(3000):  # 24 MB, far more than the socket buffers hold
                    big["t"] = float(i)
                    published.append(tel.publish("state", big))

            # a bound, not a budget: dropping, the 3000 puts take well under a second; a put that
            # waited for the stopped reader (congestion control BLOCK) would hold 5 s each
            worker = threading.Thread(target=publish_all, daemon=True)
            worker.start()
            worker.join(timeout=2 * WAIT)
            done = not worker.is_alive()
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=WAIT)
        worker.join(timeout=2 * WAIT)
        tel.close()
    assert done, f"publishing blocked on a stalled subscriber: {len(published)} of 3000 puts in {2 * WAIT:g} s"
    assert published == [True] * 3000


def test_a_failing_status_provider_gives_an_error_reply(cfg):
    port = free_port()
    with session(node_cfg(cfg, port)) as s, session(client_cfg(cfg, port)) as c:
        tel = Telemetry(s, cfg)

        def broken():
            raise KeyError("phase")
        tel.serve({}, status=broken, clock=lambda: 0.0)
        stop = threading.Event()

        def loop():
            while not stop.is_set():
                tel.poll()
                stop.wait(0.002)
        th = threading.Thread(target=loop, daemon=True)
        th.start()
        try:
            def error_replies():  # zenoh's own "Timeout" reply: not answered yet, ask again
                return [e for r in c.get(key(cfg.robot.name, "status"), timeout=1.0)
                        if r.err is not None and (e := r.err.payload.to_string()) != "Timeout"] or None
            assert eventually(error_replies) == ["status failed: KeyError: 'phase'"]
            assert send_command(c, cfg.robot.name, "estop") == refuse("estop", "estop is not available in this node")
        finally:
            stop.set()
            th.join(timeout=WAIT)
            tel.close()


def test_observations_from_a_remote_vision_node_keep_their_capture_time(cfg):
    port = free_port()
    with session(node_cfg(cfg, port)) as runtime_s, session(client_cfg(cfg, port)) as vision_s:
        inbox = Inbox(runtime_s, cfg.robot.name, "vision/observations")
        vision = Telemetry(vision_s, cfg, node="vision", rates={"vision/observations": "every"})
        obs = PoseObservation(12.3456, "object", np.array([0.4, -0.2, 1.0]), np.eye(3) * 1e-6, 2)
        got: list = []
        for _ in range(int(WAIT / 0.02)):  # until the subscription has propagated
            vision.publish("vision/observations", observation_payload(obs))
            got = inbox.drain()
            if got:
                break
            threading.Event().wait(0.02)
        vision.close()
        inbox.close()
    assert got and got[0].t == 12.3456 and got[0].body == "object"
    assert got[0].pose.tolist() == [0.4, -0.2, 1.0] and inbox.malformed == 0


def _receive_one(sub, pub_session, rel_key):
    """Publish on pub_session until sub has a sample (subscriptions take a moment to propagate)."""
    for _ in range(int(WAIT / 0.02)):
        pub_session.put(rel_key, b"{}")
        sample = sub.try_recv()
        if sample is not None:
            return sample
        threading.Event().wait(0.02)
    return None


@pytest.mark.parametrize("policy", ["join", "no-listen"])
def test_taken_listen_port_says_so_in_one_line_and_goes_on(cfg, policy):
    port = free_port()
    lines: list[str] = []
    with session(node_cfg(cfg, port)) as first:
        second = open_session(node_cfg(cfg, port), on_port_taken=policy, log=lines.append)
        try:
            if policy == "join":
                assert lines == [f"zenoh: listen endpoint tcp/127.0.0.1:{port} is taken (another run?); "
                                 f"connecting to tcp/127.0.0.1:{port} instead"]
                # it joined the holder of the port: data flows between the two runs
                sub = second.declare_subscriber("testbed/other/**")
                assert _receive_one(sub, first, "testbed/other/state") is not None
            else:
                assert lines == [f"zenoh: listen endpoint tcp/127.0.0.1:{port} is taken (another run?); "
                                 "going on without it"]
                assert not second.is_closed()
        finally:
            second.close()


def test_command_queryables_reply_accepted_or_refused(cfg):
    port = free_port()
    robot = cfg.robot.name
    with session(node_cfg(cfg, port)) as s, session(client_cfg(cfg, port)) as c:
        node = CommandNode(s, cfg)
        try:
            # the first query may race the queryables' declarations reaching the client
            st = status_when_ready(c, robot)
            validate(st)
            assert st["state"] == "idle"
            assert send_command(c, robot, "target", {"x": 1.0, "y": -0.5, "theta": 0.25}) == accept("target")
            assert send_command(c, robot, "target", {"x": 9.0, "y": 0, "theta": 0}) == refuse(
                "target", "target: (9.000, 0.000) m is off the table's usable area |x| <= 1.900, |y| <= 1.400 m")
            assert send_command(c, robot, "start") == accept("start")
            assert send_command(c, robot, "start") == refuse("start", "cannot start while running")
            assert send_command(c, robot, "estop", {"reason": "hand in the way"}) == accept("estop")
            # a malformed payload straight from zenoh: a refusal reply, and the node goes on
            replies = [json.loads(r.ok.payload.to_bytes())
                       for r in c.get(key(robot, "cmd/abort"), payload=b"{oops", timeout=WAIT)]
            assert [(r["accepted"], r["reason"][:20]) for r in replies] == [(False, "payload is not JSON:")]
            validate(replies[0])
            conf = query_json(c, robot, "config")
            validate(conf)
            assert conf["config"]["table"]["size"] == [4.0, 3.0]
            assert [(x.name, x.target) for x in node.seen] == [
                ("target", (1.0, -0.5, 0.25)), ("start", None), ("start", None), ("estop", None)]
            assert node.state == "estop"
        finally:
            node.close()


def test_send_command_without_a_node_is_a_refusal(cfg):
    port = free_port()
    with session(node_cfg(cfg, port)) as c:
        reply = send_command(c, "nobody", "start", timeout=0.2)
    assert reply == refuse("start", "no reply from testbed/nobody/cmd/start within 0.2 s "
                                    "(no node serving it, or not authorized)")


def test_lab_config_viewer_cannot_command_operator_can(cfg, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("operator:op-secret\nviewer:view-secret\nnode:node-secret\n")
    port = free_port()
    robot = cfg.robot.name
    lab = str(lab_config_path())
    as_user = {name: client_cfg(cfg, port, user=name, password=pw)
               for name, pw in (("operator", "op-secret"), ("viewer", "view-secret"), ("node", "node-secret"),
                               ("intruder", "x"))}
    node_s = open_session(node_cfg(cfg, port, acl_file=lab), users_file=users)
    try:
        node = CommandNode(node_s, cfg)
        try:
            with session(as_user["operator"]) as op, session(as_user["viewer"]) as viewer, \
                    session(as_user["intruder"]) as intruder:
                assert status_when_ready(viewer, robot)["state"] == "idle"  # viewers may read
                assert status_when_ready(op, robot) is not None  # the operator's session sees them too
                for cmd, body in (("start", None), ("abort", None), ("target", {"x": 0, "y": 0, "theta": 0})):
                    assert not send_command(viewer, robot, cmd, body, timeout=0.5).accepted
                    assert not send_command(intruder, robot, cmd, body, timeout=0.5).accepted
                assert query_json(intruder, robot, "status", timeout=0.5) is None
                assert node.seen == []  # nothing reached the runtime
                assert send_command(op, robot, "start") == accept("start")
                assert send_command(op, robot, "estop") == accept("estop")
                assert [x.name for x in node.seen] == ["start", "estop"]

                # viewers receive telemetry ...
                sub = viewer.declare_subscriber(key(robot, "state"))
                got = None
                for k in range(int(WAIT / 0.02)):
                    node.tel.publish("state", sample_payloads(float(k))["state"])
                    got = sub.try_recv()
                    if got is not None:
                        break
                    threading.Event().wait(0.02)
                assert got is not None
                # ... but cannot inject any: their puts are dropped at the node, a node account's are not
                inbox = Inbox(node_s, robot, "vision/observations")
                with session(as_user["node"]) as vision:
                    obs = observation_payload(PoseObservation(1.0, "base", np.zeros(3), np.eye(3), 4))
                    for _ in range(int(WAIT / 0.02)):
                        vision.put(key(robot, "vision/observations"), encode(obs))
                        if inbox.drain():
                            break
                        threading.Event().wait(0.02)
                    else:
                        pytest.fail("a node account's observation never arrived")
                fake = observation_payload(PoseObservation(99.0, "base", np.zeros(3), np.eye(3), 4))
                for _ in range(10):  # 0.2 s of attempts; an allowed one arrives in ~1 ms
                    viewer.put(key(robot, "vision/observations"), encode(fake))
                    op.put(key(robot, "vision/observations"), encode(fake))
                    threading.Event().wait(0.02)
                assert [o.t for o in inbox.drain() if o.t == 99.0] == []
                inbox.close()
        finally:
            node.close()
    finally:
        node_s.close()
