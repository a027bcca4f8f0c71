"""Where the servers may listen (testbed.telemetry.listen_guard): loopback freely; off loopback only with
the lab config or --insecure-listen; a users file of the node's own, mode 0600.

Nothing here binds an address off loopback: the refusals happen before any bind, and the
accept path off loopback is in tests/integration/test_listen_netns.py (inside a network namespace of
its own with only a loopback interface).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

import testbed.cli.dashboard  # noqa: F401  registers the commands
import testbed.cli.run  # noqa: F401
import testbed.cli.sim  # noqa: F401
from testbed.cli import bridge as _bridge  # noqa: F401
from testbed.cli.main import app
from testbed.config import default_toml_text
from testbed.recording.run_tap import RunTap
from testbed.telemetry.listen_guard import (
    ListenRefused,
    acl_enabled,
    check_http,
    check_node,
    check_users_file,
    endpoint_host,
    is_loopback,
    off_loopback,
)
from testbed.telemetry.session import free_port, lab_config_path, loopback

RUNNER = CliRunner()
LAB = str(lab_config_path())


def lab_toml(tmp_path, users, text: str | None = None) -> str:
    """A testbed TOML with the lab config: the shipped ACL and `users` as the node's users file."""
    lab = f"connect = []\nacl_file = {json.dumps(LAB)}\nusers_file = {json.dumps(str(users))}"
    path = tmp_path / "lab.toml"
    path.write_text((text or default_toml_text()).replace("connect = []", lab, 1))
    return str(path)


def test_loopback_is_a_literal_or_localhost_never_a_name_resolved():
    for host in ("127.0.0.1", "127.0.0.2", "127.255.0.9", "::1", "[::1]", "localhost", "LocalHost",
                 "::ffff:127.0.0.1"):
        assert is_loopback(host), host
    for host in ("0.0.0.0", "::", "", "192.168.1.10", "10.0.0.2", "testbed-pc", "example.org",
                 "127.0.0.1.example.org", "[::]"):
        assert not is_loopback(host), host
    assert endpoint_host("tcp/0.0.0.0:7447") == "0.0.0.0"
    assert endpoint_host("tcp/[::1]:7447") == "[::1]"
    assert endpoint_host("tls/10.1.2.3:7447#iface=eth0") == "10.1.2.3"
    assert endpoint_host("unixsock-stream//tmp/testbed.sock") is None
    assert off_loopback(["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7448", "udp/[::1]:7449",
                         "unixsock-stream//tmp/x", "tcp/lab-router:7447"]) == ["tcp/0.0.0.0:7448",
                                                                                "tcp/lab-router:7447"]


def test_off_loopback_is_refused_naming_the_safe_option_or_warned_with_insecure_listen():
    kw = {"safe": "--lab", "risk": "anyone on the network could command the robot"}
    assert check_http("--host", "127.0.0.1", lab=False, insecure=False, **kw) is None
    assert check_http("--host", "0.0.0.0", lab=True, insecure=False, **kw) is None
    with pytest.raises(ListenRefused) as e:
        check_http("--host", "0.0.0.0", lab=False, insecure=False, **kw)
    assert str(e.value) == ("--host 0.0.0.0 is not on loopback: anyone on the network could command the robot; "
                            "give --lab, or --insecure-listen on a closed lab network")
    warning = check_http("--host", "192.168.1.10", lab=False, insecure=True, **kw)
    assert warning == ("warning: --host 192.168.1.10 is not on loopback and the lab config is not in force: "
                       "anyone on the network could command the robot (--insecure-listen: only on a closed "
                       "lab network)")


def test_a_node_off_loopback_needs_the_acl_and_a_users_file_of_its_own(cfg, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("operator:op-secret\n")
    users.chmod(0o600)
    zc = cfg.zenoh
    assert check_node(zc) is None  # the default: loopback
    with pytest.raises(ListenRefused, match=r"^zenoh endpoint tcp/0\.0\.0\.0:7447 is not on loopback: any host "
                                            r"on the network could command the robot; give the lab config "
                                            r"\(zenoh\.acl_file and zenoh\.users_file, docs/security\.md\), "
                                            r"or --insecure-listen on a closed lab network$"):
        check_node(zc, listen=["tcp/0.0.0.0:7447"])
    # a peer it connects to can query its cmd/* as well
    with pytest.raises(ListenRefused, match=r"^zenoh endpoint tcp/10\.0\.0\.2:7447 is not on loopback"):
        check_node(zc.model_copy(update={"connect": ["tcp/10.0.0.2:7447"]}))
    # the ACL alone, or the users alone, is not the lab config
    with pytest.raises(ListenRefused):
        check_node(zc.model_copy(update={"acl_file": LAB}), listen=["tcp/0.0.0.0:7447"])
    with pytest.raises(ListenRefused):
        check_node(zc.model_copy(update={"users_file": str(users)}), listen=["tcp/0.0.0.0:7447"])
    no_acl = tmp_path / "plain.json5"
    no_acl.write_text("{ scouting: { multicast: { enabled: false } } }")
    assert not acl_enabled(no_acl) and acl_enabled(LAB) and not acl_enabled(tmp_path / "missing.json5")
    with pytest.raises(ListenRefused):
        check_node(zc.model_copy(update={"acl_file": str(no_acl), "users_file": str(users)}),
                   listen=["tcp/0.0.0.0:7447"])
    lab = zc.model_copy(update={"acl_file": LAB, "users_file": str(users)})
    assert check_node(lab, listen=["tcp/0.0.0.0:7447"]) is None
    assert check_node(zc, listen=["tcp/0.0.0.0:7447"], insecure=True).startswith(
        "warning: zenoh endpoint tcp/0.0.0.0:7447 is not on loopback and the lab config is not in force")


def test_the_users_file_must_be_mode_600_and_the_users_own(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("operator:op-secret\n")
    for mode in (0o600, 0o400):
        users.chmod(mode)
        check_users_file(users)
    for mode, text in ((0o644, "0644 (-rw-r--r--)"), (0o640, "0640 (-rw-r-----)"), (0o606, "0606 (-rw----rw-)")):
        users.chmod(mode)
        with pytest.raises(ListenRefused) as e:
            check_users_file(users)
        assert str(e.value) == (f"zenoh.users_file: {users} is mode {text}: its passwords are readable by others; "
                                f"it must be 0600 (chmod 600 {users})")
    with pytest.raises(ListenRefused, match=r"^zenoh.users_file: cannot read .*missing: No such file or directory$"):
        check_users_file(tmp_path / "missing")
    users.chmod(0o600)
    if os.geteuid() == 0:  # root can give the file away: someone else's file is refused too
        os.chown(users, 65534, 65534)
        with pytest.raises(ListenRefused) as e:
            check_users_file(users)
        assert str(e.value) == (f"zenoh.users_file: {users} is owned by uid 65534, not by this user (uid 0); "
                                "it must be the node's own file, mode 0600")


def test_run_with_a_world_readable_users_file_is_refused_before_any_bus_or_device(tmp_path):
    users = tmp_path / "zenoh_users"
    users.write_text("operator:op-secret\n")
    users.chmod(0o644)
    # a CAN interface that does not exist: had the run got that far, it would say so instead
    cfg = lab_toml(tmp_path, users, default_toml_text().replace('interface = "virtual"',
                                                                'interface = "no_such_interface"'))
    p = subprocess.run([sys.executable, "-m", "testbed.cli", "run", "--config", cfg, "--camera", "0",
                        "--target", "0.5", "0.2", "0", "--no-record"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip() == (f"error: zenoh.users_file: {users} is mode 0644 (-rw-r--r--): its passwords are "
                                f"readable by others; it must be 0600 (chmod 600 {users})")
    assert p.stdout == ""


def test_sim_and_run_refuse_a_zenoh_endpoint_off_loopback_without_the_lab_config(tmp_path):
    # a free port, not the default 7447: were the refusal to regress, no one else's run is joined
    port = free_port()
    r = RUNNER.invoke(app, ["sim", "--truth", "--listen", f"tcp/0.0.0.0:{port}", "--no-record"])
    assert r.exit_code == 2
    assert r.output.strip() == (f"error: zenoh endpoint tcp/0.0.0.0:{port} is not on loopback: any host on the "
                                "network could command the robot; give the lab config (zenoh.acl_file and "
                                "zenoh.users_file, docs/security.md), or --insecure-listen on a closed lab network")
    cfg = tmp_path / "lab.toml"
    cfg.write_text(default_toml_text().replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/0.0.0.0:{port}"]'))
    r = RUNNER.invoke(app, ["run", "--config", str(cfg), "--camera", "0", "--target", "0.5", "0.2", "0",
                            "--no-record"])
    assert r.exit_code == 2
    assert r.output.startswith(f"error: zenoh endpoint tcp/0.0.0.0:{port} is not on loopback")


def test_dashboard_and_bridge_off_loopback_exit_2_in_one_line():
    where = loopback(free_port())
    p = subprocess.run([sys.executable, "-m", "testbed.cli", "dashboard", "--host", "0.0.0.0", "--port", "0",
                        "--connect", where], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.splitlines() == [
        "error: --host 0.0.0.0 is not on loopback: anyone on the network could command the robot; give --lab "
        "or --config with a zenoh.acl_file (the lab config: login and ACL), or --insecure-listen on a closed "
        "lab network"]
    r = RUNNER.invoke(app, ["foxglove-bridge", "--host", "0.0.0.0", "--port", "0", "--connect", where])
    assert r.exit_code == 2
    assert r.output.strip() == (
        "error: --host 0.0.0.0 is not on loopback: anyone on the network could read the telemetry without an "
        "account; give --config with a zenoh.acl_file and an account (--user, --password), or --insecure-listen "
        "on a closed lab network")


def test_health_says_insecure_listen_when_the_node_listens_so(cfg):
    assert RunTap(cfg, insecure_listen=True).health(0.0)["checks"]["insecure_listen"] is True
    assert "insecure_listen" not in RunTap(cfg).health(0.0)["checks"]
