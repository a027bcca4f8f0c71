"""Two nodes, one robot: a second node for a robot that already has a live node on the
network refuses to start, naming where it reached that node, instead of joining it.
Sessions on loopback only, multicast scouting off, free ports."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner
from zenoh_nodes import WAIT, eventually, node_cfg, session

import testbed.cli.run  # noqa: F401  registers the commands
import testbed.cli.sim  # noqa: F401
from testbed.cli.main import app
from testbed.config import default_toml_text
from testbed.mission.scenario import load_scenario
from testbed.mission.sim import RunOptions, run_mission
from testbed.telemetry.publisher import Telemetry
from testbed.telemetry.robot_claim import RobotTaken, claim_robot, live_robot_nodes, open_as_robot
from testbed.telemetry.session import free_port, loopback

RUNNER = CliRunner()
HINT = "--listen tcp/127.0.0.1:PORT, or zenoh.listen in the config"


def _taken(cfg, port: int, rel: str = "runtime") -> str:
    return (f"robot {cfg.robot.name!r} already has a live node (testbed/{cfg.robot.name}/alive/{rel}) reached through "
            f"{loopback(port)}: a second one would answer its commands too; stop that one, or give this one "
            f"another port")


def test_a_second_node_on_a_taken_port_refuses_naming_the_first_nodes_endpoint(cfg):
    port = free_port()
    with session(node_cfg(cfg, port)) as first:
        tel = Telemetry(first, cfg, node="runtime")
        try:
            notes: list[str] = []
            with pytest.raises(RobotTaken) as e:
                open_as_robot(node_cfg(cfg, port), cfg.robot.name, port_hint=HINT, log=notes.append)
            msg = str(e.value)
            assert msg.startswith(_taken(cfg, port)) and "\n" not in msg, msg
            assert msg.endswith(f"({HINT}) or another robot name (robot.name in the config)")
            assert notes == []  # the taken-port notice is not printed for a node that does not start
            # another robot name on the same network is another robot
            other = open_as_robot(node_cfg(cfg, port), "otherarm", port_hint=HINT, log=notes.append)
            try:
                assert notes == [f"zenoh: listen endpoint {loopback(port)} is taken (another run?); "
                                 f"connecting to {loopback(port)} instead"]
            finally:
                other.close()
        finally:
            tel.close()


def test_the_robot_is_free_again_once_its_node_is_gone_and_a_vision_node_does_not_hold_it(cfg):
    port = free_port()
    with session(node_cfg(cfg, port)) as first, session(node_cfg(cfg, port)) as second:
        tel = Telemetry(first, cfg, node="runtime")
        vision = Telemetry(first, cfg, node="vision", rates={"vision/observations": "every"})
        try:
            live = eventually(lambda: live_robot_nodes(second, cfg.robot.name) or None, WAIT)
            assert live == [f"testbed/{cfg.robot.name}/alive/runtime"]
        finally:
            tel.close()
        try:
            # the token's removal travels to the second session; the vision node stays alive
            assert eventually(lambda: live_robot_nodes(second, cfg.robot.name) == [], WAIT)
            claim_robot(second, cfg.robot.name, port_hint=HINT)
        finally:
            vision.close()


def test_sim_and_run_refuse_to_join_a_live_node_of_their_robot_in_one_line(cfg, tmp_path):
    port = free_port()
    with session(node_cfg(cfg, port)) as first:
        tel = Telemetry(first, cfg, node="runtime")
        try:
            with pytest.raises(RobotTaken, match="already has a live node"):
                run_mission(cfg, load_scenario("default", cfg),
                            RunOptions(io="truth", estimator="truth", max_time=1.0, telemetry=True,
                                       zenoh_listen=(loopback(port),)))
            r = RUNNER.invoke(app, ["sim", "--truth", "--listen", loopback(port), "--no-record", "--max-time", "1"])
            assert r.exit_code == 2, r.output
            assert r.output.count("\n") == 1 and r.output.startswith(f"error: {_taken(cfg, port)}"), r.output
            assert HINT in r.output
            lab = tmp_path / "lab.toml"
            lab.write_text(default_toml_text().replace('listen = ["tcp/127.0.0.1:7447"]',
                                                       f'listen = ["{loopback(port)}"]'))
            # a camera that does not exist: had the run got past its session, it would say so instead
            r = RUNNER.invoke(app, ["run", "--config", str(lab), "--camera", str(tmp_path / "none"),
                                    "--target", "0.5", "0.2", "0", "--no-record"])
            assert r.exit_code == 2, r.output
            assert r.output.count("\n") == 1 and r.output.startswith(f"error: {lab}: {_taken(cfg, port)}"), r.output
            assert f"another port (zenoh.listen in {lab})" in r.output
        finally:
            tel.close()
