"""`testbed valves test|sweep|watch`, `testbed imu watch`, `testbed estop watch`: the DBC nodes at bring-up.

Each talks to the nodes through `testbed.backends.bench.Bench`: the configured bus, or
with `--mock` the mock's CAN devices on a virtual bus. `--json` prints one
JSON document (or line) instead of text; errors are one line and exit 2.
Registered on `testbed.cli.main.app` when imported.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import typer

from testbed.cli.main import app, check_can_log, console, fail, load_or_fail
from testbed.drivers.canio import ESTOP_STALE, EstopState
from testbed.messages import GyroMeasurement, ValveState

valves_app = typer.Typer(no_args_is_help=True, add_completion=False,
                         help="The valve board: fire one valve, each in turn, watch its status.")
imu_app = typer.Typer(no_args_is_help=True, add_completion=False, help="The IMU: rate, temperature, status, bias.")
estop_app = typer.Typer(no_args_is_help=True, add_completion=False, help="The hardware e-stop chain's node.")
app.add_typer(valves_app, name="valves")
app.add_typer(imu_app, name="imu")
app.add_typer(estop_app, name="estop")

CONFIG_HELP = "testbed TOML (default: the embedded one)"
MOCK_HELP = "the mock's CAN devices on a virtual bus instead of the configured bus"
IMU_STATUS = {0: "self-test failed", 1: "rate saturated"}


def open_bench(config: Path | None, mock: bool, can_log: Path | None = None):
    """(cfg, Bench) for a command, or a one-line failure."""
    # imported when the command runs: off the CLI's start-up path
    import can

    from testbed.backends.bench import Bench

    cfg = load_or_fail(config)
    check_can_log(can_log)
    try:
        return cfg, Bench(cfg, mock=mock, can_log=str(can_log) if can_log else None)
    except (can.CanError, OSError, ValueError, ImportError) as e:
        fail(f"{config or 'embedded default'}: can: cannot open interface {cfg.can.interface!r} channel "
             f"{cfg.can.channel!r}: {e}")


def _emit(as_json: bool, doc: dict, text: str) -> None:
    if as_json:
        print(json.dumps(doc), flush=True)
    else:
        console.print(text, highlight=False, markup=False, soft_wrap=True)


def _status(records: list) -> ValveState | None:
    return next((r for r in reversed(records) if isinstance(r, ValveState)), None)


def _status_doc(s: ValveState | None) -> dict | None:
    return None if s is None else {"t": s.t, "open_mask": s.open_mask, "supply_pressure_pa": s.supply_pressure,
                                   "watchdog": s.watchdog_tripped}


def _valve_index(cfg, valve: str) -> int:
    names = [v.name for v in cfg.thrusters.valve]
    if valve in names:
        return names.index(valve)
    if valve.isdigit() and int(valve) < len(names):
        return int(valve)
    fail(f"valve {valve!r}: not in thrusters.valve ({', '.join(names)}, or an index 0-{len(names) - 1})")


def _check_ms(cfg, ms: float) -> None:
    th = cfg.thrusters
    if not 0 < ms <= th.pwm_period * 1e3:
        fail(f"--ms {ms:g}: must be > 0 and at most thrusters.pwm_period ({th.pwm_period * 1e3:g} ms)")
    steps = ms / (th.resolution * 1e3)
    if abs(steps - round(steps)) > 1e-6:
        fail(f"--ms {ms:g}: not a multiple of thrusters.resolution ({th.resolution * 1e3:g} ms)")


def fire(bench, index: int, ms: float, repeat: int) -> dict:
    """One valve open `ms` in each of `repeat` PWM periods, the others closed; status before and after."""
    cfg = bench.cfg
    period = cfg.thrusters.pwm_period
    n = len(cfg.thrusters.valve)
    before = _status(bench.wait(0.1))
    seen, frames, sent = 0, 0, []
    for _ in range(repeat):
        on = np.zeros(n)
        on[index] = ms * 1e-3
        msg = bench.send_valves(on)
        sent.append(bytes(msg.data).hex())
        for r in bench.wait(period):
            if isinstance(r, ValveState):
                frames += 1
                seen |= r.open_mask
    msg = bench.send_valves(np.zeros(n))  # the period after: all closed, then the board's watchdog
    sent.append(bytes(msg.data).hex())
    after = _status(bench.wait(period))
    name = cfg.thrusters.valve[index].name
    return {"valve": name, "index": index, "ms": ms, "repeat": repeat, "commands": sent,
            "before": _status_doc(before), "after": _status_doc(after), "seen_open_mask": seen,
            "status_frames": frames, "others_opened": bool(seen & ~(1 << index))}


def _fire_text(doc: dict) -> str:
    def st(s):
        return "no VALVE_STATUS" if s is None else (f"open mask 0x{s['open_mask']:02X}, supply "
                                                   f"{s['supply_pressure_pa']:.0f} Pa"
                                                   + (", WATCHDOG" if s["watchdog"] else ""))
    drop = "" if not (doc["before"] and doc["after"]) else \
        f" ({doc['after']['supply_pressure_pa'] - doc['before']['supply_pressure_pa']:+.0f} Pa)"
    seen = doc["seen_open_mask"]
    return (f"valve {doc['valve']} (bit {doc['index']}): {doc['ms']:g} ms x {doc['repeat']}\n"
            f"  before: {st(doc['before'])}\n"
            f"  while firing: open mask 0x{seen:02X} in {doc['status_frames']} status frame(s)"
            f"{' (OTHER VALVES OPENED)' if doc['others_opened'] else ''}"
            f"{'' if seen & (1 << doc['index']) else ' (not seen open: too short for the 20 ms status?)'}\n"
            f"  after: {st(doc['after'])}{drop}")


@valves_app.command("test")
def valves_test(
    valve: str = typer.Argument(..., help="valve name (thrusters.valve) or index"),
    ms: float = typer.Option(20.0, "--ms", help="on-time, ms (a multiple of thrusters.resolution)"),
    repeat: int = typer.Option(1, "--repeat", min=1, help="PWM periods in a row to fire it"),
    config: Path = typer.Option(None, help=CONFIG_HELP),
    as_json: bool = typer.Option(False, "--json", help="the result as JSON"),
    mock: bool = typer.Option(False, "--mock", help=MOCK_HELP),
    can_log: Path = typer.Option(None, "--can-log", help="log every CAN frame (.log, .blf, .asc)"),
) -> None:
    """Fire one valve and show VALVE_STATUS (open mask, supply pressure) before and after."""
    cfg, bench = open_bench(config, mock, can_log)
    try:
        index = _valve_index(cfg, valve)
        _check_ms(cfg, ms)
        doc = fire(bench, index, ms, repeat)
    finally:
        bench.close()
    _emit(as_json, doc, _fire_text(doc))


@valves_app.command("sweep")
def valves_sweep(
    ms: float = typer.Option(50.0, "--ms", help="on-time of each valve, ms"),
    pause: float = typer.Option(1.0, "--pause", min=0.0, help="seconds between valves (listen, or watch a streamer)"),
    config: Path = typer.Option(None, help=CONFIG_HELP),
    as_json: bool = typer.Option(False, "--json", help="one JSON line per valve"),
    mock: bool = typer.Option(False, "--mock", help=MOCK_HELP),
    can_log: Path = typer.Option(None, "--can-log", help="log every CAN frame (.log, .blf, .asc)"),
) -> None:
    """Each valve in turn, `--pause` apart: its name, and whether VALVE_STATUS showed it (and only it) open."""
    cfg, bench = open_bench(config, mock, can_log)
    try:
        _check_ms(cfg, ms)
        for i in range(len(cfg.thrusters.valve)):
            doc = fire(bench, i, ms, 1)
            ok = bool(doc["seen_open_mask"] & (1 << i)) and not doc["others_opened"]
            doc["ok"] = ok
            _emit(as_json, doc, f"{doc['valve']:>8} (bit {i}): seen open mask 0x{doc['seen_open_mask']:02X} "
                                f"{'ok' if ok else 'CHECK'}")
            if pause:
                bench.wait(pause)
    finally:
        bench.close()


@valves_app.command("watch")
def valves_watch(
    seconds: float = typer.Option(5.0, "--seconds", min=0.0, help="how long to watch"),
    config: Path = typer.Option(None, help=CONFIG_HELP),
    as_json: bool = typer.Option(False, "--json", help="one JSON line per change, then a summary"),
    mock: bool = typer.Option(False, "--mock", help=MOCK_HELP),
) -> None:
    """VALVE_STATUS as it changes (open mask, supply pressure, watchdog), and its rate."""
    cfg, bench = open_bench(config, mock)
    frames, last = [], None
    try:
        for r in bench.wait(seconds):
            if not isinstance(r, ValveState):
                continue
            frames.append(r)
            key = (r.open_mask, round(r.supply_pressure), r.watchdog_tripped)
            if key != last:
                last = key
                _emit(as_json, {"t": r.t - bench.t0, **_status_doc(r)},
                      f"t={r.t - bench.t0:7.3f} s open mask 0x{r.open_mask:02X} supply {r.supply_pressure:.0f} Pa"
                      f"{' WATCHDOG (valves held closed)' if r.watchdog_tripped else ''}")
    finally:
        bench.close()
    rate = (len(frames) - 1) / (frames[-1].t - frames[0].t) if len(frames) > 1 else 0.0
    _emit(as_json, {"frames": len(frames), "rate_hz": rate, "sequence_gaps": bench.codec.sequence_gaps.get(
        "VALVE_STATUS", 0)}, f"{len(frames)} VALVE_STATUS frames, {rate:.1f} Hz"
        + ("" if frames else ": the valve board is silent (power, wiring, bitrate?)"))
    if not frames:
        raise typer.Exit(1)


def imu_summary(samples: list[GyroMeasurement], expected_rate: float) -> dict:
    """Rate, temperature, status bits, and the bias at rest (mean rate, its standard error)."""
    if len(samples) < 2:
        return {"samples": len(samples)}
    t = np.array([s.t for s in samples])
    w = np.array([s.rate for s in samples])
    status = 0
    for s in samples:
        status |= s.status
    rate = (len(samples) - 1) / (t[-1] - t[0])
    sigma = float(np.std(w, ddof=1))
    return {"samples": len(samples), "rate_hz": rate, "expected_hz": expected_rate,
            "temperature_c": [float(min(s.temperature for s in samples)), float(max(s.temperature for s in samples))],
            "status_bits": [IMU_STATUS[b] for b in IMU_STATUS if status >> b & 1],
            "bias_rad_s": float(np.mean(w)), "bias_deg_h": math.degrees(float(np.mean(w))) * 3600.0,
            "bias_stderr_deg_h": math.degrees(sigma / math.sqrt(len(w))) * 3600.0,
            "noise_density_deg": math.degrees(sigma) / math.sqrt(rate)}


@imu_app.command("watch")
def imu_watch(
    seconds: float = typer.Option(10.0, "--seconds", min=0.1, help="how long to average (keep the robot at rest)"),
    config: Path = typer.Option(None, help=CONFIG_HELP),
    as_json: bool = typer.Option(False, "--json", help="the summary as JSON"),
    mock: bool = typer.Option(False, "--mock", help=MOCK_HELP),
) -> None:
    """IMU_RATE over `--seconds` at rest: frame rate, temperature, status bits, the gyro's bias and noise."""
    cfg, bench = open_bench(config, mock)
    try:
        samples = [r for r in bench.wait(seconds) if isinstance(r, GyroMeasurement)]
        gaps = bench.codec.sequence_gaps.get("IMU_RATE", 0)
    finally:
        bench.close()
    doc = imu_summary(samples, cfg.imu.rate) | {"sequence_gaps": gaps}
    if len(samples) < 2:
        _emit(as_json, doc, f"{len(samples)} IMU_RATE frame(s) on 0x{cfg.imu.can_id:03X} in {seconds:g} s: the IMU is "
                            "silent (power, wiring, imu.can_id?)")
        raise typer.Exit(1)
    _emit(as_json, doc,
          f"IMU_RATE 0x{cfg.imu.can_id:03X}: {doc['samples']} samples, {doc['rate_hz']:.1f} Hz (expected "
          f"{cfg.imu.rate:g}), {gaps} counter gap(s)\n"
          f"  temperature {doc['temperature_c'][0]:.2f}..{doc['temperature_c'][1]:.2f} °C; status "
          f"{', '.join(doc['status_bits']) or 'ok'}\n"
          f"  bias at rest {doc['bias_deg_h']:+.1f} ± {doc['bias_stderr_deg_h']:.1f} °/h "
          f"({doc['bias_rad_s']:+.2e} rad/s); noise {doc['noise_density_deg']:.4f} °/s/√Hz "
          f"(config {cfg.imu.noise_density_deg:g})")


@estop_app.command("watch")
def estop_watch(
    seconds: float = typer.Option(5.0, "--seconds", min=0.0, help="how long to watch"),
    config: Path = typer.Option(None, help=CONFIG_HELP),
    as_json: bool = typer.Option(False, "--json", help="one JSON line per change, then a summary"),
    mock: bool = typer.Option(False, "--mock", help=MOCK_HELP),
    mock_press: list[float] = typer.Option([], "--mock-press", help="with --mock: toggle the mock's e-stop "
                                                                     "button at these seconds"),
) -> None:
    """ESTOP_STATE as it changes (pressed, released), its period, and silences over the stale limit."""
    _, bench = open_bench(config, mock)
    if mock_press and not mock:
        bench.close()
        fail("--mock-press needs --mock")
    frames: list[EstopState] = []
    last, stale = None, 0
    try:
        times = sorted(mock_press) + [seconds]
        for k, until in enumerate(times):
            records = bench.wait(max(0.0, min(until, seconds) - bench.elapsed))
            for r in records:
                if not isinstance(r, EstopState):
                    continue
                if frames and r.t - frames[-1].t > ESTOP_STALE:
                    stale += 1
                    _emit(as_json, {"t": r.t - bench.t0, "silent_s": r.t - frames[-1].t},
                          f"t={r.t - bench.t0:7.3f} s no ESTOP_STATE for {r.t - frames[-1].t:.3f} s (stale limit "
                          f"{ESTOP_STALE:g} s)")
                frames.append(r)
                if r.pressed != last:
                    last = r.pressed
                    _emit(as_json, {"t": r.t - bench.t0, "pressed": r.pressed, "counter": r.counter},
                          f"t={r.t - bench.t0:7.3f} s {'PRESSED' if r.pressed else 'released'}")
            if k < len(mock_press) and bench.mock is not None:
                bench.mock.estop.set(not bench.mock.estop.pressed)
    finally:
        bench.close()
    period = float(np.median(np.diff([f.t for f in frames]))) if len(frames) > 1 else None
    _emit(as_json, {"frames": len(frames), "period_s": period, "stale": stale},
          f"{len(frames)} ESTOP_STATE frames" + (f", every {period * 1e3:.0f} ms" if period else "")
          + (f", {stale} silence(s) over {ESTOP_STALE:g} s" if stale else "")
          + ("" if frames else ": the e-stop node is silent (power, wiring?)"))
    if not frames:
        raise typer.Exit(1)
