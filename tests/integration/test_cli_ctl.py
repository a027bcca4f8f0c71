"""`testbed ctl`: the operator's client against a node on a free loopback port.

The node is a `Telemetry.serve` with recording handlers, polled from a background
thread like the supervisor loop; the CLI runs in-process (CliRunner) and blocks in its
query until the node answers. Multicast scouting is off everywhere; waits are zenoh's
own query timeouts, never sleeps.
"""

from __future__ import annotations

import json
import math
import re
from contextlib import contextmanager

import pytest
from typer.testing import CliRunner
from zenoh_nodes import CommandNode

import testbed.cli.ctl  # noqa: F401  registers `testbed ctl`
from testbed.cli.ctl import client_zenoh, parse_endpoint, status_lines
from testbed.cli.main import app
from testbed.config import default_toml_text
from testbed.telemetry.payloads import status_payload
from testbed.telemetry.session import free_port, lab_config_path, loopback, open_session, zenoh_config

RUNNER = CliRunner()
DEFAULT = default_toml_text()
OFF_TABLE = "target: (9.000, 0.000) m is off the table's usable area |x| <= 1.900, |y| <= 1.400 m"


@contextmanager
def serving(cfg, **zenoh_extra):
    """A node listening on a free loopback port: yields (node, its endpoint)."""
    port = free_port()
    users = zenoh_extra.pop("users_file", None)
    zc = cfg.zenoh.model_copy(update={"listen": [loopback(port)], "connect": [], **zenoh_extra})
    s = open_session(zc, users_file=users, log=lambda line: None)
    node = CommandNode(s, cfg, t=12.5, phase="alignment", detail={"seed": 7, "loop": {"overruns": 0}},
                       estop_reason="valves closed", period=0.001)
    try:
        yield node, loopback(port)
    finally:
        node.close()
        s.close()


@pytest.fixture
def node(cfg):
    with serving(cfg) as n:
        yield n


def ctl(*args, env=None):
    r = RUNNER.invoke(app, ["ctl", *args], env=env)
    assert "Traceback" not in r.output and (r.exception is None or isinstance(r.exception, SystemExit)), r.output
    return r


# -- the client's session (no network) ------------------------------------------------
def test_the_client_connects_only_never_listens_nor_scouts(cfg):
    zc = client_zenoh(cfg.zenoh)  # the default node listens on tcp/127.0.0.1:7447: go there
    assert (zc.mode, zc.listen, zc.connect) == ("client", [], ["tcp/127.0.0.1:7447"])
    conf = zenoh_config(zc)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    lab = cfg.zenoh.model_copy(update={"acl_file": str(lab_config_path()), "user": "viewer", "password": "v"})
    zc = client_zenoh(lab, ["tcp/10.0.0.2:7447"], user="operator", password="p")
    assert (zc.connect, zc.user, zc.password, zc.acl_file) == (["tcp/10.0.0.2:7447"], "operator", "p", None)
    assert client_zenoh(lab).user == "viewer"


@pytest.mark.parametrize("text, message", [
    ("tcp/127.0.0.1", "'tcp/127.0.0.1' is not an endpoint; expected PROTOCOL/HOST:PORT such as tcp/127.0.0.1:7447"),
    ("127.0.0.1:7447", "'127.0.0.1:7447' is not an endpoint; expected PROTOCOL/HOST:PORT such as "
                       "tcp/127.0.0.1:7447"),
    ("tcp/127.0.0.1:99999", "'tcp/127.0.0.1:99999': port 99999 is not in 1..65535"),
    ("serial/127.0.0.1:7447", "'serial/127.0.0.1:7447': unknown protocol 'serial' (known: tcp, udp, tls, quic, ws)"),
], ids=["no-port", "no-protocol", "port-range", "unknown-protocol"])
def test_bad_endpoint_text_is_exit_2_naming_it(text, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        parse_endpoint(text)
    r = ctl("start", "--connect", text)
    assert r.exit_code == 2
    assert r.output.strip() == f"error: --connect: {message}"


def test_good_endpoints_pass_unchanged():
    for ep in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "udp/lab-pc.local:7448", "tls/10.0.0.2:7447"):
        assert parse_endpoint(ep) == ep


def test_status_lines_put_the_known_fields_first():
    st = status_payload(3.25, "dualarm", "runtime", "running", "task", {"seed": 3, "loop": {"overruns": 1}})
    assert status_lines(st) == ["robot                 dualarm",
                                "node                  runtime",
                                "state                 running",
                                "phase                 task",
                                "t                     3.250 s",
                                "detail.seed           3",
                                "detail.loop.overruns  1"]


# -- against a node -------------------------------------------------------------------
def test_start_abort_estop_are_accepted_and_carry_the_reason(node):
    n, ep = node
    r = ctl("start", "--connect", ep, "--reason", "run 12")
    assert (r.exit_code, r.output) == (0, "start: accepted\n")
    r = ctl("abort", "--connect", ep, "--reason", "rod slipped")
    assert (r.exit_code, r.output) == (0, "abort: accepted\n")
    r = ctl("estop", "--connect", ep, "--reason", "hand in the way")
    assert (r.exit_code, r.output) == (0, "estop: accepted (valves closed)\n")
    assert [(c.name, c.note) for c in n.seen] == [("start", "run 12"), ("abort", "rod slipped"),
                                                   ("estop", "hand in the way")]
    assert n.state == "estop"


def test_fault_reset_carries_its_joint_and_a_bad_joint_is_exit_2(node):
    n, ep = node
    r = ctl("fault-reset", "--connect", ep, "--joint", "theta2", "--reason", "EMCY understood")
    assert (r.exit_code, r.output) == (0, "fault_reset: accepted\n")
    assert ctl("fault-reset", "--connect", ep).exit_code == 0  # every drive in fault
    assert [(c.name, c.joint, c.note) for c in n.seen] == [("fault_reset", "theta2", "EMCY understood"),
                                                           ("fault_reset", None, "")]
    r = ctl("fault-reset", "--connect", ep, "--joint", "elbow")
    assert r.exit_code == 2 and "--joint 'elbow': choose from theta1, theta2, theta1p, theta2p" in r.output
    assert len(n.seen) == 2


def test_a_refusal_is_exit_1_with_the_nodes_reason(node):
    n, ep = node
    assert ctl("start", "--connect", ep).exit_code == 0
    r = ctl("start", "--connect", ep)
    assert (r.exit_code, r.output) == (1, "start: refused: cannot start while running\n")
    assert [c.name for c in n.seen] == ["start", "start"]


def test_target_reaches_the_node_in_si_and_deg_converts(node):
    n, ep = node
    r = ctl("target", "1.0", "-0.5", "0.25", "--connect", ep)
    assert (r.exit_code, r.output) == (0, "target: accepted\n")
    r = ctl("target", "-0.5", "-1e-1", "-90", "--deg", "--connect", ep)  # negatives are numbers
    assert r.exit_code == 0, r.output
    assert n.seen[0].target == (1.0, -0.5, 0.25)
    x, y, theta = n.seen[1].target
    assert (x, y) == (-0.5, -0.1) and math.isclose(theta, -math.pi / 2, rel_tol=0, abs_tol=1e-15)


def test_an_off_table_target_is_refused_by_the_node(node):
    n, ep = node
    r = ctl("target", "9", "0", "0", "--connect", ep)
    assert (r.exit_code, r.output) == (1, f"target: refused: {OFF_TABLE}\n")
    assert n.seen == []  # validated before the handler


def test_status_prints_the_nodes_fields(node, cfg):
    _, ep = node
    r = ctl("status", "--connect", ep)
    assert r.exit_code == 0, r.output
    rows = dict(line.split(None, 1) for line in r.output.splitlines())
    assert rows == {"robot": cfg.robot.name, "node": "runtime", "state": "idle", "phase": "alignment",
                    "t": "12.500 s", "detail.seed": "7", "detail.loop.overruns": "0"}
    r = ctl("status", "--json", "--connect", ep)
    assert r.exit_code == 0
    assert json.loads(r.output) == status_payload(12.5, cfg.robot.name, "runtime", "idle", "alignment",
                                                  {"seed": 7, "loop": {"overruns": 0}})


def test_no_node_serving_is_exit_1_no_reply_within_the_timeout(cfg, monkeypatch):
    port = free_port()  # a session listens there but serves nothing
    zc = cfg.zenoh.model_copy(update={"listen": [loopback(port)], "connect": []})
    waits = []  # the --timeout each query got: the one bound on how long the command waits

    def timed(query):
        def wrapper(*args):
            waits.append(args[-1])
            return query(*args)
        return wrapper

    monkeypatch.setattr(testbed.cli.ctl, "send_command", timed(testbed.cli.ctl.send_command))
    monkeypatch.setattr(testbed.cli.ctl, "query_json", timed(testbed.cli.ctl.query_json))
    with open_session(zc, log=lambda line: None):
        r = ctl("abort", "--connect", loopback(port), "--timeout", "0.3")
        r2 = ctl("status", "--connect", loopback(port), "--timeout", "0.3")
    assert waits == [0.3, 0.3]
    assert (r.exit_code, r.output) == (1, f"abort: refused: no reply from testbed/{cfg.robot.name}/cmd/abort "
                                          "within 0.3 s (no node serving it, or not authorized)\n")
    assert (r2.exit_code, r2.output) == (1, f"status: no reply from testbed/{cfg.robot.name}/status within 0.3 s "
                                            "(no node serving it, or not authorized)\n")


def test_nobody_listening_is_exit_1_in_one_line():
    ep = loopback(free_port())
    r = ctl("estop", "--connect", ep)
    assert r.exit_code == 1
    assert r.output == f"error: cannot connect to {ep} (no node listening there, or it requires a user/password)\n"


def toml_with(connect: list[str], robot: str = "dualarm", **zenoh: str) -> str:
    """The default TOML with other zenoh connect endpoints, robot name and [zenoh] keys."""
    extra = "".join(f"\n{k} = {json.dumps(v)}" for k, v in zenoh.items())
    text = DEFAULT.replace("connect = []", f"connect = {json.dumps(connect)}{extra}", 1)
    return text.replace('name = "dualarm"', f"name = {json.dumps(robot)}", 1)


def test_bad_usage_and_bad_config_are_exit_2_in_clear_words(tmp_path):
    cases = [
        (["target", "abc", "0", "0"], "Invalid value for 'X'"),
        (["target", "0", "0", "nan"], "error: THETA must be a finite number, got nan"),
        (["start", "--timeout", "0"], "error: --timeout must be a positive number of seconds, got 0"),
        (["start", "--password", "p", "--connect", "tcp/127.0.0.1:9"],
         "error: a password without a user: give --user (or TESTBED_ZENOH_USER)"),
        (["status", "--config", str(tmp_path / "missing.toml")],
         f"{tmp_path / 'missing.toml'}: cannot read: No such file or directory"),
    ]
    bad = tmp_path / "bad.toml"
    bad.write_text(toml_with(["tcp/lab-pc"]))
    cases.append((["abort", "--config", str(bad)], "error: zenoh.connect: 'tcp/lab-pc' is not an endpoint; "
                                                   "expected PROTOCOL/HOST:PORT such as tcp/127.0.0.1:7447"))
    for args, message in cases:
        r = ctl(*args)
        assert r.exit_code == 2, (args, r.output)
        assert message in r.output, (args, r.output)


def test_the_robot_name_and_endpoint_come_from_the_config(cfg, tmp_path):
    with serving(cfg) as (n, ep):
        toml = tmp_path / "mine.toml"
        toml.write_text(toml_with([ep]))
        assert ctl("start", "--config", str(toml)).exit_code == 0
        other = tmp_path / "other.toml"
        other.write_text(toml_with([ep], robot="other"))
        r = ctl("start", "--config", str(other), "--timeout", "0.3")
    assert r.output.startswith("start: refused: no reply from testbed/other/cmd/start within 0.3 s")
    assert [c.name for c in n.seen] == ["start"]


def test_lab_config_viewer_cannot_abort_operator_can(cfg, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("operator:op-secret\nviewer:view-secret\n")
    with serving(cfg, acl_file=str(lab_config_path()), users_file=users) as (n, ep):
        viewer = {"TESTBED_ZENOH_USER": "viewer", "TESTBED_ZENOH_PASSWORD": "view-secret"}
        r = ctl("abort", "--connect", ep, "--timeout", "0.5", env=viewer)
        assert (r.exit_code, r.output) == (1, f"abort: refused: no reply from testbed/{cfg.robot.name}/cmd/abort "
                                              "within 0.5 s (no node serving it, or not authorized)\n")
        r = ctl("fault-reset", "--connect", ep, "--timeout", "0.5", env=viewer)
        assert (r.exit_code, r.output) == (1, f"fault_reset: refused: no reply from testbed/{cfg.robot.name}/"
                                              "cmd/fault_reset within 0.5 s (no node serving it, or not "
                                              "authorized)\n")
        assert ctl("status", "--connect", ep, env=viewer).exit_code == 0  # viewers may read
        r = ctl("abort", "--connect", ep, "--timeout", "0.5", "--user", "intruder", "--password", "x")
        assert (r.exit_code, r.output) == (1, f"error: cannot connect to {ep} (no node listening there, or the "
                                              "user/password was refused)\n")
        assert n.seen == []
        r = ctl("abort", "--connect", ep, "--user", "operator", "--password", "op-secret", "--reason", "drill",
                env=viewer)  # the options override the environment
        assert (r.exit_code, r.output) == (0, "abort: accepted\n")
        r = ctl("fault-reset", "--connect", ep, "--user", "operator", "--password", "op-secret")
        assert (r.exit_code, r.output) == (0, "fault_reset: accepted\n")
        # the node's lab TOML as the client's config: its ACL file is the node's business
        # (applied on the client's own link it would drop the reply), its account is used
        lab = tmp_path / "lab.toml"
        lab.write_text(toml_with([ep], acl_file=str(lab_config_path()), user="operator", password="op-secret"))
        r = ctl("estop", "--config", str(lab), "--timeout", "0.5")
        assert (r.exit_code, r.output) == (0, "estop: accepted (valves closed)\n")
    assert [(c.name, c.note) for c in n.seen] == [("abort", "drill"), ("fault_reset", ""), ("estop", "")]
