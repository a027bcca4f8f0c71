"""A running mock mission on zenoh: the telemetry contract seen from another
process, and operator commands (with the lab config's access control) acting on the loop.

Loopback only, multicast scouting off, free ports; waits are bounded by process timeouts
and the mission's own end, never bare sleeps.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading

import zenoh
from zenoh_nodes import eventually, status_when_ready

from testbed.config import with_overrides
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.telemetry.client import query_json, send_command
from testbed.telemetry.commands import accept
from testbed.telemetry.keys import TOPICS, topic_rates
from testbed.telemetry.session import free_port, lab_config_path, loopback, open_session

SIM_S = 6.0  # s of mission, full stack: start-up, alignment under way
MISSION_WAIT = 120.0  # s: bound of a wait on a mission's start-up (a loaded machine), normally ~1 s


def connect_when_listening(zc) -> zenoh.Session:
    """A session to the mission's node, once its start-up has opened it and listens."""
    def attempt():
        try:
            return open_session(zc, log=lambda line: None)
        except zenoh.ZError:
            return None
    s = eventually(attempt, MISSION_WAIT, pause=0.05)
    if s is None:
        raise AssertionError("the mission's node never listened")
    return s


def status_when(cfg, s: zenoh.Session, pred) -> dict | None:
    """The node's first status for which pred holds (queried to a deadline, not a count of tries)."""
    def probe():
        st = query_json(s, cfg.robot.name, "status", timeout=0.5)
        return st if st is not None and pred(st) else None
    return eventually(probe, MISSION_WAIT)

# A subscriber in its own process and session: it listens (so the mission connects to it
# whenever it starts), validates every payload against its schema, counts samples and the
# span of their t per key, and ends when the runtime's liveliness token goes away.
_SUBSCRIBER = textwrap.dedent("""
    import json, sys, time, zenoh, jsonschema
    from testbed.telemetry.schemas import load_schema
    endpoint, robot = sys.argv[1], sys.argv[2]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/endpoints", "[]")
    got, alive = [], []
    with zenoh.open(conf) as s:
        # a deep FIFO and nothing but a copy per sample while the run goes: the publisher
        # drops samples nobody takes in time, so this subscriber must keep up
        sub = s.declare_subscriber(f"testbed/{robot}/**", zenoh.handlers.FifoChannel(100000))
        live = s.liveliness().declare_subscriber(f"testbed/{robot}/alive/**")
        print("ready", flush=True)
        while True:
            sample = sub.try_recv()
            if sample is not None:
                got.append((str(sample.key_expr), sample.payload.to_bytes()))
                continue
            tok = live.try_recv()
            if tok is not None:
                alive.append([str(tok.key_expr), str(tok.kind)])
                if str(tok.kind) == "SampleKind.DELETE" and str(tok.key_expr).endswith("alive/runtime"):
                    break
                continue
            time.sleep(0.0005)  # both channels empty: poll again (zenoh fills them in its threads)
    # every payload validated against its schema, after the run
    stats, bad, validators = {}, [], {}
    for k, raw in got:
        p = json.loads(raw)
        v = validators.get(p.get("schema"))
        if v is None:
            v = validators[p.get("schema")] = jsonschema.Draft202012Validator(load_schema(p["schema"]))
        errs = [e.message for e in v.iter_errors(p)]
        if errs:
            bad.append([k, errs[0]])
        st = stats.setdefault(k, {"n": 0, "t0": p["t"], "t1": p["t"], "schemas": []})
        st["n"] += 1
        st["t1"] = p["t"]
        if p["schema"] not in st["schemas"]:
            st["schemas"].append(p["schema"])
    print(json.dumps({"stats": stats, "bad": bad, "alive": alive}), flush=True)
""")


def _connected(cfg, port: int, **zenoh):
    return with_overrides(cfg, zenoh={"listen": [], "connect": [loopback(port)], **zenoh})


def test_a_running_mission_publishes_every_key_at_its_rate_valid_against_its_schema(cfg):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-c", _SUBSCRIBER, loopback(port), cfg.robot.name],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        res = run_mission(_connected(cfg, port), load_scenario("default", cfg),
                          RunOptions(seed=0, max_time=SIM_S, telemetry=True))
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    got = json.loads(out.splitlines()[-1])
    assert res.outcome == "timeout"
    assert got["bad"] == []
    stats = {k.removeprefix(f"testbed/{cfg.robot.name}/"): v for k, v in got["stats"].items()}
    assert set(stats) == set(TOPICS)  # every key of docs/architecture.md §6, the mock's truth included
    rates = topic_rates(cfg)
    for rel, st in stats.items():
        assert set(st["schemas"]) <= set(TOPICS[rel])
        rate = rates[rel]
        if isinstance(rate, float):
            span = st["t1"] - st["t0"]
            assert span > 0.6 * SIM_S
            expected = span * rate + 1  # one sample per period (the first and last may be cut)
            assert st["n"] <= expected + 1, (rel, st)  # never above the configured rate
            # At its rate: a device's status only when it is new (the mock's bus drops 1 % of
            # the frames; the grippers report at 20 Hz, below the topic's rate). The publisher
            # drops rather than block the loop, so a subscriber sharing 2 cores with a second
            # mission misses some (84 % measured so, 100 % alone): half here, the delivery
            # figure under load is benchmarks/bench_telemetry.py's.
            low = 0.5 * (min(expected, 20.0 * span) if rel.startswith("measurements/") else expected)
            assert st["n"] >= low - 2, (rel, st)
    assert stats["vision/observations"]["n"] > 100  # every observation (60 Hz frames)
    assert stats["control/phase"]["n"] >= 1
    assert [a for a in got["alive"] if a[0].endswith("alive/runtime")][-1][1] == "SampleKind.DELETE"


def test_operator_estop_stops_a_running_mission_within_one_tick_a_viewer_cannot_command(cfg, lab_users):
    port = free_port()
    node = with_overrides(cfg, zenoh={"listen": [loopback(port)], "connect": [], "acl_file": str(lab_config_path())})
    replies: dict[str, object] = {}

    def client(user: str, password: str):
        zc = cfg.zenoh.model_copy(update={"listen": [], "connect": [loopback(port)], "mode": "client",
                                          "user": user, "password": password})
        return connect_when_listening(zc)

    def operator() -> None:
        # waits on the node's status, then: a viewer tries to abort and re-target, the operator e-stops
        with client("viewer", "view-secret") as viewer, client("operator", "op-secret") as op:
            replies["status"] = status_when(cfg, viewer, lambda st: st["state"] == "running" and st["t"] > 2.0)
            status_when_ready(op, cfg.robot.name)
            replies["viewer_abort"] = send_command(viewer, cfg.robot.name, "abort", {"reason": "viewer"}, timeout=0.5)
            replies["viewer_target"] = send_command(viewer, cfg.robot.name, "target", {"x": 0, "y": 0, "theta": 0},
                                                    timeout=0.5)
            replies["estop"] = send_command(op, cfg.robot.name, "estop", {"reason": "test"}, timeout=5)

    th = threading.Thread(target=operator, daemon=True)
    original = open_session

    def node_session(zc, **kw):  # the mission's session checks the lab accounts
        return original(zc, users_file=lab_users, **kw)

    import testbed.mission.assembly as sim  # where the run opens its session

    sim.open_session, saved = node_session, sim.open_session
    try:
        th.start()
        res = run_mission(node, load_scenario("default", cfg),
                          RunOptions(seed=0, estimator="truth", io="bus", max_time=120.0, telemetry=True))
    finally:
        sim.open_session = saved
    th.join(timeout=30)
    assert replies["status"]["state"] == "running"
    assert not replies["viewer_abort"].accepted and "no reply" in replies["viewer_abort"].reason
    assert not replies["viewer_target"].accepted
    assert replies["estop"] == accept("estop", "e-stop latched: valves closed, drives holding")
    assert res.outcome == "aborted"
    trip = [x for x in res.safety_trips if x.reason == "estop_operator"]
    assert trip, res.safety_trips
    (cmd,) = [c for c in res.operator_commands if c.command == "estop"]
    assert cmd.t >= replies["status"]["t"]
    dt = 1.0 / cfg.rates.joint_loop
    assert 0 < trip[0].t_detect - cmd.t <= dt + 1e-9  # acted on at the next tick
    assert [c.command for c in res.operator_commands] == ["estop"]  # the viewer's never arrived


def test_remote_vision_results_keep_their_capture_time_and_frame(cfg):
    import numpy as np

    from testbed.backends.remote_vision import RESULTS, RemoteVision
    from testbed.estimation.vision import VisionResult
    from testbed.json_payload import encode
    from testbed.messages import PoseObservation
    from testbed.telemetry.keys import key
    from testbed.telemetry.payloads import vision_result_payload

    port = free_port()
    zc = cfg.zenoh.model_copy(update={"listen": [loopback(port)], "connect": []})
    client = cfg.zenoh.model_copy(update={"listen": [], "connect": [loopback(port)]})
    cov = np.diag([1e-8, 2e-8, 3e-8])
    sent = [VisionResult(7, 1.234567891, "cam", [], [PoseObservation(1.234567891, "base", np.array([0.1, 0.2, 0.3]),
                                                                     cov, 4),
                                                      PoseObservation(1.234567891, "object", np.array([1.0, 0.5, -2.0]),
                                                                      cov, 2)]),
            VisionResult(8, 1.251234567, "cam", [], [], "no markers")]
    with open_session(zc, log=lambda line: None) as runtime_s, open_session(client, log=lambda line: None) as cam_s:
        remote = RemoteVision(runtime_s, cfg.robot.name)
        pub = cam_s.declare_publisher(key(cfg.robot.name, RESULTS))
        got: list = []

        def publish_and_take():  # until the subscription is routed (ms on loopback)
            for r in sent:
                pub.put(encode(vision_result_payload(r, r.t + 0.03)))
            got[:] = remote.take()
            return len(got) >= 2
        eventually(publish_and_take, pause=0.01)
        pub.put(b"not json")
        threading.Event().wait(0.05)
        remote.take()
        pub.undeclare()
        remote.close()
    assert [(r.frame, r.t, r.reason) for r in got[:2]] == [(7, 1.234567891, None), (8, 1.251234567, "no markers")]
    o = got[0].observations[1]
    assert o.body == "object" and o.n_markers == 2 and np.array_equal(o.pose, [1.0, 0.5, -2.0])
    assert np.array_equal(o.cov, cov)
    assert remote.malformed == 1  # counted, skipped, never raised


def test_a_waiting_run_takes_a_target_then_starts_on_the_operators_command(cfg):
    port = free_port()
    node = with_overrides(cfg, zenoh={"listen": [loopback(port)], "connect": []})
    replies: dict[str, object] = {}
    client_zc = cfg.zenoh.model_copy(update={"listen": [], "connect": [loopback(port)], "mode": "client"})

    def operator() -> None:
        with connect_when_listening(client_zc) as s:
            replies["waiting"] = status_when(cfg, s, lambda st: st["state"] == "waiting")
            replies["bad_target"] = send_command(s, cfg.robot.name, "target", {"x": 50.0, "y": 0.0, "theta": 0.0})
            replies["target"] = send_command(s, cfg.robot.name, "target", {"x": 1.2, "y": 0.9, "theta": 0.5})
            replies["start"] = send_command(s, cfg.robot.name, "start")
            replies["start_again"] = send_command(s, cfg.robot.name, "start")
            replies["running"] = query_json(s, cfg.robot.name, "status")

    th = threading.Thread(target=operator, daemon=True)
    th.start()
    res = run_mission(node, load_scenario("default", cfg),
                      RunOptions(seed=0, estimator="truth", io="bus", max_time=2.0, telemetry=True,
                                 wait_for_start=True))
    th.join(timeout=30)
    assert replies["waiting"]["state"] == "waiting"
    assert not replies["bad_target"].accepted and "table" in replies["bad_target"].reason
    assert replies["target"].accepted
    assert replies["start"] == accept("start", "mission starting")
    assert not replies["start_again"].accepted and "not waiting" in replies["start_again"].reason
    assert replies["running"]["detail"]["target"] == [1.2, 0.9, 0.5]
    assert [c.command for c in res.operator_commands] == ["target", "start"]
    assert res.operator_commands[0].detail["target"] == [1.2, 0.9, 0.5]
    assert res.outcome == "timeout"  # it ran its 2 s after the start


def test_sim_with_remote_vision_in_another_process_is_the_local_run_bit_for_bit(cfg):
    """The mock's frames to a `testbed vision --source zenoh --publish` process and its results
    back: the EKF, the controller and the mission are exactly those of the local run."""
    port = free_port()
    node = subprocess.Popen([sys.executable, "-m", "testbed.cli", "vision", "--source", "zenoh", "--publish",
                             "--connect", loopback(port)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        node_cfg = with_overrides(cfg, zenoh={"listen": [loopback(port)], "connect": []})
        opts = RunOptions(seed=0, max_time=3.0)
        remote = run_mission(node_cfg, load_scenario("default", cfg), RunOptions(seed=0, max_time=3.0, vision="remote"))
        _, err = node.communicate(timeout=60)  # the node ends when the sim's camera goes away
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
    assert node.returncode == 0, err
    local = run_mission(cfg, load_scenario("default", cfg), opts)
    assert remote.estimator_health.accepted["vision_base"] > 100
    for k in ("estimation_error", "estimation_consistency", "estimator_health", "phases", "fuel_Ns"):
        assert getattr(remote, k) == getattr(local, k), k
