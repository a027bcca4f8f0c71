"""`testbed bus monitor`: every frame on the bus by name, per-id rates and the bus load.

Frames come from the configured bus (live), from the mock's CAN devices
(`--mock`, a virtual bus in lockstep) or from a CAN log (`--log`, any format
python-can reads). Names and decoding: `testbed.drivers.can_names`.
Registered on `testbed.cli.main.app` when imported.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import can
import typer

from testbed.canproto.frames import frame_bits
from testbed.cli.devices import CONFIG_HELP, MOCK_HELP, open_bench
from testbed.cli.main import app, console, fail, load_or_fail
from testbed.drivers.can_names import FrameNamer

bus_app = typer.Typer(no_args_is_help=True, add_completion=False, help="The CAN bus: what is on it.")
app.add_typer(bus_app, name="bus")


class Monitor:
    """Names each frame and keeps per-id counts and bits, for the rates and the load."""

    def __init__(self, cfg, as_json: bool, quiet: bool):
        self.namer = FrameNamer(cfg)
        self.bitrate = cfg.can.bitrate
        self.as_json, self.quiet = as_json, quiet
        self.counts: Counter[int] = Counter()
        self.first: dict[int, float] = {}
        self.last: dict[int, float] = {}
        self.names: dict[int, str] = {}
        self.kinds: Counter[str] = Counter()
        self.bits = 0
        self.t0: float | None = None
        self.t1 = 0.0

    def __call__(self, msg: can.Message) -> None:
        f = self.namer.name(msg)
        self.t0 = msg.timestamp if self.t0 is None else self.t0
        self.t1 = max(self.t1, msg.timestamp)
        self.counts[msg.arbitration_id] += 1
        self.first.setdefault(msg.arbitration_id, msg.timestamp)
        self.last[msg.arbitration_id] = msg.timestamp
        self.names.setdefault(msg.arbitration_id, f.name if f.kind != "unknown" else "?")
        self.kinds[f.kind] += 1
        if not msg.is_error_frame:
            self.bits += frame_bits(msg.dlc, msg.is_extended_id)
        if self.quiet:
            return
        t = msg.timestamp - self.t0
        if self.as_json:
            print(json.dumps({"t": t, "id": msg.arbitration_id, "kind": f.kind, "name": f.name,
                              "detail": f.detail}), flush=True)
        else:
            console.print(f"{t:9.4f} 0x{msg.arbitration_id:03X} {f.name}: {f.detail}", highlight=False,
                          markup=False, soft_wrap=True)

    def summary(self) -> dict:
        span = self.t1 - (self.t0 or 0.0)
        rows = []
        for i, n in sorted(self.counts.items()):
            dt = self.last[i] - self.first[i]
            rows.append({"id": i, "name": self.names[i], "frames": n, "rate_hz": (n - 1) / dt if dt > 0 else None})
        return {"frames": sum(self.counts.values()), "span_s": span, "unnamed": self.kinds.get("unknown", 0),
                "kinds": dict(self.kinds), "load": self.bits / (self.bitrate * span) if span > 0 else None,
                "ids": rows}


@bus_app.command("monitor")
def monitor_cmd(
    seconds: float = typer.Option(5.0, "--seconds", min=0.0, help="how long to listen (live or --mock)"),
    log: Path = typer.Option(None, "--log", help="decode a CAN log instead (.log, .asc, .blf, .csv, .trc)"),
    config: Path = typer.Option(None, help=CONFIG_HELP),
    as_json: bool = typer.Option(False, "--json", help="one JSON line per frame, then the summary"),
    quiet: bool = typer.Option(False, "--quiet", help="the summary only"),
    mock: bool = typer.Option(False, "--mock", help=MOCK_HELP),
) -> None:
    """Live decode of every frame (DBC and CANopen names), then per-id rates and the bus load."""
    if log is not None:
        cfg = load_or_fail(config)
        mon = Monitor(cfg, as_json, quiet)
        if not log.is_file():
            fail(f"--log {log}: no such file")
        try:
            for msg in can.LogReader(str(log)):
                mon(msg)
        except (ValueError, OSError) as e:
            fail(f"--log {log}: cannot read: {e}")
    else:
        cfg, bench = open_bench(config, mock)
        mon = Monitor(cfg, as_json, quiet)
        try:
            bench.wait(seconds, on_frame=mon)
        except KeyboardInterrupt:
            pass
        finally:
            bench.close()
    doc = mon.summary()
    if as_json:
        print(json.dumps(doc))
        return
    for r in doc["ids"]:
        rate = f"{r['rate_hz']:8.1f} Hz" if r["rate_hz"] is not None else "       ? Hz"
        console.print(f"0x{r['id']:03X} {rate} {r['frames']:7d}  {r['name']}", highlight=False, markup=False)
    load = f"{doc['load'] * 100:.1f} %" if doc["load"] is not None else "?"
    console.print(f"{doc['frames']} frames in {doc['span_s']:.3f} s, bus load {load} of "
                  f"{cfg.can.bitrate / 1e6:g} Mbit/s, {doc['unnamed']} unnamed", highlight=False, markup=False)
