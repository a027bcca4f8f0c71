"""The bring-up commands against the mock (`--mock`): what each prints and writes, and its errors."""

from __future__ import annotations

import itertools
import json
import math
import os

import can
import pytest
from drive_helpers import VENDOR_EDS, vendor_doc, write_config
from test_cia402 import FakePlant
from typer.testing import CliRunner

import testbed.cli.commands  # noqa: F401  registers the commands
from testbed.cli.main import app
from testbed.config import parse_config
from testbed.drivers import bringup
from testbed.drivers.bus import CanBus, VirtualClock
from testbed.drivers.canio import CanNodes
from testbed.mocksim.can_devices import MockCanNetwork

RUNNER = CliRunner()
DEFAULT_JOINTS_DEG = [100.0, -30.0, 80.0, 30.0]  # the default scenario's start joints: the --mock pose
_channels = itertools.count()


def run(*args: str, code: int = 0) -> tuple[str, dict | None]:
    r = RUNNER.invoke(app, list(args))
    assert r.exit_code == code, r.output
    assert "Traceback" not in r.output
    return r.output, None


def run_json(tmp_path, *args: str, code: int = 0) -> tuple[str, dict]:
    out = tmp_path / f"out-{next(_channels)}.json"
    text, _ = run(*args, "--json", str(out), code=code)
    return text, json.loads(out.read_text())


@pytest.fixture
def vendor_toml(tmp_path, default_doc):
    return str(write_config(vendor_doc(default_doc), tmp_path / "vendor.toml"))


# -- scan ------------------------------------------------------------------------------------------
def test_scan_finds_the_four_drives_with_their_identity(tmp_path, vendor_toml):
    text, doc = run_json(tmp_path, "drives", "scan", "--mock")
    assert "4 of 4 configured drives answer with identity" in text and doc["problems"] == []
    assert [(n["node_id"], n["joint"], n["identity"]["device_type"], n["identity"]["serial"])
            for n in doc["nodes"]] == [(1, "theta1", 0x20192, 1), (2, "theta2", 0x20192, 2),
                                       (3, "theta1p", 0x20192, 3), (4, "theta2p", 0x20192, 4)]
    assert all(n["bootup"] and n["identity"]["device_name"] == "testbed joint drive" for n in doc["nodes"])
    text, doc = run_json(tmp_path, "drives", "scan", "--mock", "--config", vendor_toml)
    ident = [n["identity"] for n in doc["nodes"]]
    assert [(i["vendor_id"], i["product_code"], i["software_version"], i["supported_modes"]) for i in ident] == \
        [(0xE5, 0x4020, "2.1.0", 0x3A5)] * 4
    assert [i["serial"] for i in ident] == [0x401001, 0x401002, 0x401003, 0x401004]


def test_scan_names_node_ids_and_drive_models_that_do_not_match_the_config(cfg, default_doc):
    """The lab's file says theta2 is at node 6 and theta1p is the EM-402: the bus says otherwise."""
    doc = dict(default_doc)
    doc["drives"] = [dict(d) for d in default_doc["drives"]]
    doc["drives"][1]["node_id"] = 6
    doc["drives"][2].update(eds=str(VENDOR_EDS))
    lab = parse_config(doc, "lab.toml")
    ch = f"scan-{os.getpid()}-{next(_channels)}"
    factory = lambda: can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)  # noqa: E731
    clock = VirtualClock()
    nodes = CanNodes(lab, CanBus(factory, lab.can.bitrate, clock))
    mock = MockCanNetwork(cfg, factory, FakePlant(0.1))  # the real bus: the default drives at 1-4
    for d in mock.drives:
        d.power_on()

    def wait(s: float) -> None:
        for _ in range(int(s / 0.004)):
            clock.t += 0.004
            mock.step(clock.t)

    try:
        rep = bringup.scan(nodes, wait, listen=0.15, peer=mock.service)
    finally:
        nodes.close()
        mock.close()
    assert rep.problems == [
        "theta2: node 6 (drives[1].node_id) does not answer",
        f"theta1p: node 3 reports vendor_id 0x00000000, {VENDOR_EDS} describes 0x000000E5: another drive model",
        f"theta1p: node 3 reports product_code 0x00000402, {VENDOR_EDS} describes 0x00004020: another drive model",
        "node 2 is on the bus (device type 0x00020192) but not in the config"]


# -- configure ---------------------------------------------------------------------------------------
def test_configure_dry_run_lists_every_write_with_the_dictionarys_names(tmp_path, vendor_toml):
    text, doc = run_json(tmp_path, "drives", "configure", "--dry-run", "--config", vendor_toml)
    assert "dry run: 260 SDO writes on 4 drive(s), nothing sent" in text
    d = doc["drives"][0]
    assert (d["joint"], d["dictionary"], d["rated_torque_Nm"]) == ("theta1", str(VENDOR_EDS), 6.0)
    writes = {(s["index"], s["subindex"]): (s["value"], s["name"], s["from"])
              for s in d["steps"] if s["kind"] == "write"}
    assert writes[(0x6007, 0)] == (3, "Abort connection option code", "drive_safety.on_master_loss")
    assert writes[(0x1016, 1)] == (0x7F00FA, "Consumer heartbeat time 1", "drive_timing.heartbeat_consumer")
    assert writes[(0x6072, 0)] == (1667, "Max torque", "drives[0].max_torque / rated torque")
    assert writes[(0x1A00, 1)][1:] == ("Mapped object 1", "PDO mapping")
    assert (0x6076, 0) not in writes


def test_configure_dry_run_names_a_missing_object_and_exits_1(tmp_path, default_doc):
    eds = tmp_path / "no6085.eds"
    text = VENDOR_EDS.read_text()
    start = text.index("[6085]")
    eds.write_text(text[:start] + text[text.index("[", start + 1):])
    path = write_config(vendor_doc(default_doc, theta2={"eds": str(eds)}), tmp_path / "lab.toml")
    out, doc = run_json(tmp_path, "drives", "configure", "--dry-run", "--config", str(path), code=1)
    assert doc["drives"][1]["problems"] == [
        f"drive theta2 (node 2): write 0x6085:00 (drive_safety.quick_stop_deceleration): not in the dictionary in "
        f"{eds}; if the drive has no such object, add 0x6085 to drives[1].skip"]
    assert "1 problem(s)" in out


def test_configure_on_the_mock_writes_and_reads_everything_back(tmp_path):
    text, doc = run_json(tmp_path, "drives", "configure", "--mock")
    assert "configured 4 drive(s): 232 SDO writes, every one read back; quick_stop: 4 of 4 drives followed; " \
           "disable: 4 of 4 drives followed; NMT pre-operational" in text
    for d in doc["drives"]:  # every write but the PDO mapping was read back
        written = {(s["index"], s["subindex"]) for s in d["steps"]
                   if s["kind"] == "write" and s["from"] != "PDO mapping"}
        assert written <= {(s["index"], s["subindex"]) for s in d["steps"] if s["kind"] == "check"}


# -- sdo, home, monitor, fault reset ------------------------------------------------------------------
def test_sdo_read_and_write_decoded_with_the_dictionary(tmp_path, vendor_toml):
    text, doc = run_json(tmp_path, "drives", "sdo", "read", "theta2", "0x6076", "--mock", "--config", vendor_toml)
    assert "node 2 0x6076:00 Motor rated torque = 60 (0x3C)" in text and doc["value"] == 60
    text, doc = run_json(tmp_path, "drives", "sdo", "write", "1", "0x6085", "0", "12345", "--mock")
    assert "node 1 0x6085:00 Quick stop deceleration = 12345" in text and doc["written"]
    text, _ = run("drives", "sdo", "write", "1", "0x6076", "0", "40", "--mock", "--config", vendor_toml, code=1)
    assert "node 1 0x6076:00 Motor rated torque: Code 0x06010002, Attempt to write a read only object" in text
    text, _ = run("drives", "sdo", "read", "1", "0x2345", "--mock", code=1)
    assert "Object does not exist" in text


def test_home_the_vendor_drives_on_their_current_position(tmp_path, vendor_toml):
    text, doc = run_json(tmp_path, "home", "--mock", "--config", vendor_toml)
    assert [(j["joint"], j["state"], round(j["angle_deg"], 3)) for j in doc["joints"]] == [
        ("theta1", "done", 0.0), ("theta2", "done", 0.0), ("theta1p", "done", 0.0), ("theta2p", "done", 0.0)]
    assert "theta1 (node 1): homing done (method 37), now at 0.000°" in text
    text, doc = run_json(tmp_path, "home", "theta2", "--at", "-30", "--mock", "--config", vendor_toml)
    assert doc["joints"][0]["angle_deg"] == pytest.approx(-30.0, abs=1e-3)
    text, doc = run_json(tmp_path, "home", "--mock")  # the built-in drives: absolute, inside their windows
    assert [(j["mode"], j["state"]) for j in doc["joints"]] == [("absolute", "inside")] * 4
    assert [j["angle_deg"] for j in doc["joints"]] == pytest.approx(DEFAULT_JOINTS_DEG, abs=1e-3)


def test_monitor_shows_angle_velocity_torque_state_per_joint(tmp_path, vendor_toml):
    text, doc = run_json(tmp_path, "drives", "monitor", "--mock", "--duration", "0.2", "--config", vendor_toml)
    rows = doc["joints"]
    assert [r["joint"] for r in rows] == ["theta1", "theta2", "theta1p", "theta2p"]
    assert [r["angle_deg"] for r in rows] == pytest.approx(DEFAULT_JOINTS_DEG, abs=1e-3)  # homed on the pose
    assert {(r["state"], r["nmt"], r["emcy"], r["valid"]) for r in rows} == {("SWITCH ON DISABLED", "OPERATIONAL",
                                                                              None, True)}
    assert all(abs(r["velocity_deg_s"]) < 1e-6 and r["torque_Nm"] == 0 for r in rows)
    assert "drives (disabled: move the joints by hand)" in text


def test_fault_reset_shows_the_fault_and_resets_it(tmp_path):
    text, doc = run_json(tmp_path, "drives", "fault-reset", "--mock", "--mock-fault", "theta2:0x2310")
    assert "theta2 (node 2): FAULT 0x2310 continuous over-current -> SWITCH ON DISABLED" in text
    assert [r.get("after") for r in doc["drives"]] == [None, "SWITCH ON DISABLED", None, None]


# -- jog ----------------------------------------------------------------------------------------------
def test_jog_moves_one_joint_by_the_commanded_amount(tmp_path):
    text, doc = run_json(tmp_path, "jog", "theta1", "--position", "10", "--for", "3", "--mock")
    assert doc["reason"] == "done" and doc["moved_deg"] == pytest.approx(10.0, abs=0.06)
    assert doc["start_deg"] == pytest.approx(100.0, abs=1e-3)
    assert "theta1: done; moved +10.0" in text


@pytest.mark.parametrize(("args", "config"), [(("--position", "20", "--speed", "10"), None),
                                              (("--torque", "0.05"), "vendor")])
def test_jog_stops_within_100_ms_of_the_deadman(tmp_path, vendor_toml, args, config):
    extra = ["--config", vendor_toml] if config else []
    text, doc = run_json(tmp_path, "jog", "theta2p", *args, "--for", "0.5", "--mock", *extra)
    assert doc["reason"] == "deadman" and doc["t_release"] is not None
    assert 0.0 < doc["stop_latency_s"] <= 0.100
    assert abs(doc["moved_deg"]) > 1.0  # it did move while held
    assert "after the deadman" in text


# -- errors ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "message"), [
    (("jog", "theta9", "--torque", "0.1", "--for", "1", "--mock"), "joint 'theta9': expected one of theta1"),
    (("jog", "theta1", "--position", "5", "--mock"), "jog needs a deadman: run it in a terminal"),
    (("jog", "theta1", "--mock", "--for", "1"), "give --torque NM or --position DEG"),
    (("drives", "sdo", "read", "x", "0x6076", "--mock"), "NODE 'x': expected an integer"),
    (("drives", "sdo", "peek", "1", "0x6076", "--mock"), "action 'peek': expected read or write"),
    (("home", "--at", "10", "--mock"), "--at names one joint's angle"),
])
def test_bad_usage_is_one_line_and_exit_2(args, message):
    text, _ = run(*args, code=2)
    assert message in text and len([ln for ln in text.splitlines() if ln.strip()]) == 1


def test_a_bus_that_cannot_be_opened_is_named(tmp_path, default_doc):
    doc = dict(default_doc)
    doc["can"] = dict(default_doc["can"], interface="no_such_interface")
    path = write_config(doc, tmp_path / "lab.toml")
    text, _ = run("drives", "scan", "--config", str(path), code=2)
    assert "can: cannot open interface 'no_such_interface' channel 'testbed0'" in text


def test_jog_soft_limits_come_from_the_config(tmp_path, default_doc):
    drives = [dict(d) for d in default_doc["drives"]]
    drives[0]["position_limits"] = [-0.5, math.radians(105)]
    path = write_config(dict(default_doc, drives=drives), tmp_path / "lab.toml")
    text, doc = run_json(tmp_path, "jog", "theta1", "--position", "20", "--for", "3", "--mock", "--config", str(path))
    # 105° less the 3° margin the jog keeps inside the drive's own limit
    assert doc["reason"] == "done" and doc["end_deg"] == pytest.approx(102.0, abs=0.06)
