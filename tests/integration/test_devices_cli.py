"""`testbed valves|imu|estop ...` against the mock's CAN devices on a virtual bus, their output
asserted; what the valve test actuates is read back from the CAN log and the mock's valves."""

from __future__ import annotations

import json

import can
import numpy as np
import pytest
from typer.testing import CliRunner

import testbed.cli.commands  # noqa: F401  registers every sub-command
from testbed.backends.bench import Bench
from testbed.canproto.dbc import load_dbc
from testbed.cli.devices import fire
from testbed.cli.main import app

runner = CliRunner()


def _run(args, code=0):
    r = runner.invoke(app, args)
    assert r.exit_code == code, r.output
    return r.output


def test_valves_test_opens_exactly_that_valve_for_the_commanded_time(cfg, tmp_path):
    log = tmp_path / "valves.log"
    doc = json.loads(_run(["valves", "test", "FL_y", "--ms", "20", "--mock", "--json", "--can-log", str(log)]))
    assert doc["valve"] == "FL_y" and doc["index"] == 1 and doc["seen_open_mask"] == 0b10
    assert not doc["others_opened"] and doc["status_frames"] == 5
    assert doc["before"]["open_mask"] == 0 and doc["after"]["open_mask"] == 0
    assert doc["before"]["supply_pressure_pa"] == pytest.approx(6.0e5, abs=20)
    # The CAN log: one VALVE_CMD with ON_TIME_1 = 20 ms and every other valve 0, then all closed.
    db = load_dbc(cfg)
    cmd = db.get_message_by_name("VALVE_CMD")
    sent = [cmd.decode(bytes(m.data)) for m in can.LogReader(str(log)) if m.arbitration_id == cmd.frame_id]
    assert [{k: v for k, v in s.items() if k.startswith("ON_TIME") and v} for s in sent] == [{"ON_TIME_1": 20}, {}]


def test_the_valve_is_open_for_the_on_time_less_its_delays(cfg):
    bench = Bench(cfg, mock=True)
    opened = []
    bench.on_step = lambda t: opened.append(bench.plant.valve_open_mask())
    try:
        doc = fire(bench, 1, 20.0, 3)
    finally:
        bench.close()
    mask = np.array(opened)
    assert np.all(mask & ~0b10 == 0)  # no other valve ever opened
    runs = np.diff(np.concatenate(([0], (mask >> 1) & 1, [0])))
    durations = (np.flatnonzero(runs == -1) - np.flatnonzero(runs == 1)) * 1e-3
    th = cfg.thrusters
    assert durations == pytest.approx([0.020 + th.close_delay - th.open_delay] * 3, abs=1e-3)  # ±1 ms
    assert doc["repeat"] == 3 and len(doc["commands"]) == 4


def test_valves_sweep_sees_each_valve_alone(cfg):
    lines = _run(["valves", "sweep", "--ms", "30", "--pause", "0", "--mock", "--json"]).splitlines()
    docs = [json.loads(x) for x in lines]
    assert [d["valve"] for d in docs] == [v.name for v in cfg.thrusters.valve]
    assert [d["seen_open_mask"] for d in docs] == [1 << i for i in range(8)] and all(d["ok"] for d in docs)


def test_valves_watch_reports_status_and_its_rate():
    out = _run(["valves", "watch", "--seconds", "1", "--mock"])
    assert "open mask 0x00 supply 600000 Pa" in out and "VALVE_STATUS frames, 50.0 Hz" in out


def test_valve_commands_refuse_bad_input_in_one_line():
    out = _run(["valves", "test", "NOPE", "--mock"], code=2)
    assert "valve 'NOPE': not in thrusters.valve (FL_x, FL_y," in " ".join(out.split())
    out = _run(["valves", "test", "FL_x", "--ms", "150", "--mock"], code=2)
    assert "--ms 150: must be > 0 and at most thrusters.pwm_period (100 ms)" in " ".join(out.split())
    out = _run(["valves", "test", "FL_x", "--ms", "2.5", "--mock"], code=2)
    assert "not a multiple of thrusters.resolution (1 ms)" in " ".join(out.split())


def test_imu_watch_gives_rate_temperature_status_and_the_bias_at_rest(cfg):
    doc = json.loads(_run(["imu", "watch", "--seconds", "2", "--mock", "--json"]))
    assert doc["rate_hz"] == pytest.approx(cfg.imu.rate, rel=0.01) and doc["sequence_gaps"] == 0
    assert doc["temperature_c"] == [25.0, 25.0] and doc["status_bits"] == []
    assert doc["noise_density_deg"] == pytest.approx(cfg.imu.noise_density_deg, rel=0.15)
    # the mean at rest is within a few standard errors of the mock's bias (≤ a few °/h)
    assert abs(doc["bias_deg_h"]) < 4 * doc["bias_stderr_deg_h"] + 5.0


def test_estop_watch_shows_each_change_and_the_period():
    lines = [json.loads(x) for x in _run(["estop", "watch", "--seconds", "1", "--mock", "--json",
                                          "--mock-press", "0.3", "--mock-press", "0.6"]).splitlines()]
    changes = [(round(d["t"], 3), d["pressed"]) for d in lines if "pressed" in d]
    assert changes == [(0.001, False), (0.301, True), (0.601, False)]
    assert lines[-1]["period_s"] == pytest.approx(0.050) and lines[-1]["stale"] == 0
    out = _run(["estop", "watch", "--mock-press", "1"], code=2)
    assert "--mock-press needs --mock" in out


def test_a_bus_that_cannot_open_is_one_line(tmp_path):
    bad = tmp_path / "lab.toml"
    from testbed.config import default_toml_text

    bad.write_text(default_toml_text().replace('interface = "virtual"', 'interface = "nosuchcan"'))
    out = _run(["imu", "watch", "--config", str(bad)], code=2)
    assert "can: cannot open interface 'nosuchcan' channel 'testbed0'" in out and "Traceback" not in out
