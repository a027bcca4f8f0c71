"""Bring-up commands for the joint drives: `testbed drives scan|sdo|configure|monitor|fault-reset`
(`testbed home` and `testbed jog`, which move the axes, are in testbed.cli.motion).

Each takes `--config` (the lab's TOML), `--json PATH` (what it found, for the lab's records),
`--can-log` and `--mock` (the mock's drives on python-can's virtual bus, so every command can
be tried without hardware). Errors are one line and a non-zero exit: 2 for bad usage or a bus
that cannot be used, 1 when the command ran and found a problem (a mismatch, a failed
homing, a faulted drive).
"""

from __future__ import annotations

from pathlib import Path

import typer
from rich.live import Live
from rich.table import Table

from testbed.cli.main import app, check_can_log, console, err_console, fail, load_or_fail, write_json
from testbed.config import JOINT_NAMES, TestbedConfig

drives_app = typer.Typer(no_args_is_help=True, help="Bring-up of the CiA 402 joint drives: scan, SDO, "
                                                     "configure, monitor, fault reset.")
app.add_typer(drives_app, name="drives")

CONFIG = typer.Option(None, "--config", "-c", help="the lab's testbed TOML (embedded default when omitted)")
JSON = typer.Option(None, "--json", help="write what the command found here (JSON)")
MOCK = typer.Option(False, "--mock", help="the mock's drives on a virtual bus instead of the lab's bus")
CAN_LOG = typer.Option(None, "--can-log", help="log every CAN frame (.log, .blf, .asc)")


def _int(text: str, what: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        fail(f"{what} {text!r}: expected an integer (decimal or 0x hex)")
        raise  # unreachable: fail exits


def joint_name(name: str) -> str:
    if name not in JOINT_NAMES:
        fail(f"joint {name!r}: expected one of {', '.join(JOINT_NAMES)}")
    return name


def bench_or_fail(cfg: TestbedConfig, mock: bool, can_log: Path | None, *, realtime: bool = False,
              mock_homed: bool = False, mock_faults: list[str] | None = None):
    """The bench, or a one-line failure naming the interface."""
    # imported when the command runs: off the CLI's start-up path
    import can

    from testbed.canproto.od import DictionaryError
    from testbed.cli.drive_bench import open_bench

    check_can_log(can_log)
    try:
        bench = open_bench(cfg, mock=mock, can_log=can_log, realtime=realtime, mock_homed=mock_homed)
    except DictionaryError as e:
        fail(str(e))
    except (can.CanError, OSError, ValueError, ImportError) as e:
        fail(f"can: cannot open interface {cfg.can.interface!r} channel {cfg.can.channel!r}: {e}")
    for spec in mock_faults or []:
        if not mock:
            bench.close()
            fail("--mock-fault needs --mock")
        joint, _, code = spec.partition(":")
        bench.mock.faults.drive_fault(joint_name(joint), _int(code or "0x2310", "--mock-fault code"))
    return bench


def start_bench(bench, **kw) -> None:
    # imported when the command runs: off the CLI's start-up path
    from testbed.drivers.cia402 import DriveStartError

    try:
        bench.nodes.start(bench.io.now(), peer=bench.peer, **kw)
    except DriveStartError as e:
        bench.close()
        fail(str(e), code=1)


# -- scan ---------------------------------------------------------------------------------------
@drives_app.command("scan")
def scan(config: Path = CONFIG, json_path: Path = JSON, mock: bool = MOCK, can_log: Path = CAN_LOG,
         listen: float = typer.Option(None, "--listen", help="s to listen for heartbeats and boot-ups "
                                                            "(default 1.5 heartbeat periods)"),
         all_ids: bool = typer.Option(False, "--all", help="ask every node id 1-127, not only the configured")):
    """Heartbeats and boot-ups heard, then per node 0x1000, 0x1018, 0x1008, 0x100A, 0x6502 over SDO;
    node ids, identities or bitrates that do not match the config, named."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.drivers import bringup

    cfg = load_or_fail(config)
    bench = bench_or_fail(cfg, mock, can_log)
    try:
        rep = bringup.scan(bench.nodes, bench.wait, peer=bench.peer, all_ids=all_ids,
                           listen=listen if listen is not None else 1.5 * cfg.drive_timing.heartbeat_period)
    finally:
        bench.close()
    t = Table(title=f"CAN scan ({cfg.can.interface}:{cfg.can.channel}, {cfg.can.bitrate / 1e6:g} Mbit/s)")
    for col in ("node", "joint", "NMT", "0x1000", "0x1018 vendor product rev serial", "0x1008 / 0x100A", "0x6502"):
        t.add_column(col)
    for n in rep.nodes:
        i = n.identity
        nmt = n.heartbeat or ("boot-up" if n.bootup else "-")
        ident = " ".join(_hex(i.get(k)) for k in ("vendor_id", "product_code", "revision", "serial"))
        names = f"{i.get('device_name') or '-'} / {i.get('software_version') or '-'}"
        t.add_row(str(n.node_id), n.joint or "?", nmt, _hex(i.get("device_type")), ident, names,
                  _hex(i.get("supported_modes"), 4))
    console.print(t)
    found = [n for n in rep.nodes if n.answered and n.joint is not None]
    console.print(f"{len(found)} of {len(cfg.drives)} configured drives answer with identity", highlight=False,
                  soft_wrap=True)
    for p in rep.problems:
        console.print(f"problem: {p}", highlight=False, markup=False, soft_wrap=True)
    write_json(json_path, rep.as_dict())
    if rep.problems:
        raise typer.Exit(1)


def _value(v: int) -> str:
    """A value as the vendor's tool shows it: in hex too when it is an id or a code."""
    return f"{v} (0x{v:X})" if abs(v) > 0xFFFF else str(v)


def _hex(v: object, width: int = 0) -> str:
    return "-" if v is None else f"0x{int(v):0{width}X}"


# -- sdo ----------------------------------------------------------------------------------------
_TYPES = {"u8": (1, False), "u16": (2, False), "u32": (4, False), "i8": (1, True), "i16": (2, True),
          "i32": (4, True)}


@drives_app.command("sdo")
def sdo(action: str = typer.Argument(..., help="read or write"),
        node: str = typer.Argument(..., help="node id (or a joint name)"),
        index: str = typer.Argument(..., help="object index, e.g. 0x6076"),
        sub: str = typer.Argument("0", help="subindex"),
        value: str = typer.Argument(None, help="the value to write"),
        type_: str = typer.Option(None, "--type", help="u8|u16|u32|i8|i16|i32 for an object the dictionary "
                                                       "does not describe"),
        config: Path = CONFIG, json_path: Path = JSON, mock: bool = MOCK, can_log: Path = CAN_LOG):
    """Read or write one object over SDO, decoded with the drive's dictionary (EDS or built-in)."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.drivers.drive_setup import find_variable

    if action not in ("read", "write"):
        fail(f"action {action!r}: expected read or write")
    if (action == "write") != (value is not None):
        fail("write needs a VALUE" if action == "write" else "read takes no VALUE")
    if type_ is not None and type_ not in _TYPES:
        fail(f"--type {type_!r}: expected one of {', '.join(_TYPES)}")
    cfg = load_or_fail(config)
    node_id = next((d.node_id for d in cfg.drives if d.joint == node), None) or _int(node, "NODE")
    idx, sb = _int(index, "INDEX"), _int(sub, "SUB")
    bench = bench_or_fail(cfg, mock, can_log)
    drives = bench.nodes.drives
    configured = next((d for d in drives.drives if d.node_id == node_id), None)
    var = find_variable(configured.dic, idx, sb) if configured is not None else None
    where = f"node {node_id} 0x{idx:04X}:{sb:02X}" + (f" {var.name}" if var is not None else "")
    # imported when the command runs: off the CLI's start-up path
    import canopen

    try:
        with drives.sdo_session(bench.peer), drives.probe(node_id) as client:
            if action == "write":
                raw = _encode(var, type_, _int(value, "VALUE"), where)
                client.download(idx, sb, raw)
            data = bytes(client.upload(idx, sb))
    except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as e:
        bench.close()
        fail(f"{where}: {e}", code=1)
    bench.close()
    decoded = _decode(var, type_, data)
    console.print(f"{where} = {decoded}" + (f" (0x{decoded:X})" if isinstance(decoded, int) else "")
                  + f"  [{data.hex()}]", highlight=False, markup=False, soft_wrap=True)
    write_json(json_path, {"node_id": node_id, "index": idx, "subindex": sb, "name": var.name if var else None,
                           "value": decoded if isinstance(decoded, int | str) else data.hex(), "raw": data.hex(),
                           "written": action == "write"})


def _encode(var, type_: str | None, value: int, where: str) -> bytes:
    if type_ is not None:
        n, signed = _TYPES[type_]
        try:
            return value.to_bytes(n, "little", signed=signed)
        except OverflowError:
            fail(f"{where}: {value} does not fit in {type_}")
    if var is None:
        fail(f"{where}: not in the drive's dictionary: give --type")
    try:
        return var.encode_raw(value)
    except (ValueError, TypeError) as e:
        fail(f"{where}: {value}: {e}")
        raise


def _decode(var, type_: str | None, data: bytes):
    if type_ is not None:
        n, signed = _TYPES[type_]
        return int.from_bytes(data[:n], "little", signed=signed)
    if var is not None:
        try:
            return var.decode_raw(data)
        except Exception:  # noqa: BLE001 - a length the dictionary does not expect: show the bytes
            return data.hex()
    return int.from_bytes(data[:4], "little") if len(data) <= 4 else data.hex()


# -- configure ------------------------------------------------------------------------------------
@drives_app.command("configure")
def configure(config: Path = CONFIG, json_path: Path = JSON, mock: bool = MOCK, can_log: Path = CAN_LOG,
              dry_run: bool = typer.Option(False, "--dry-run", help="print every SDO write start-up would "
                                                                   "make; touch no bus"),
              joint: str = typer.Option(None, "--joint", help="only this drive (the listing)"),
              pdo: bool = typer.Option(False, "--pdo", help="list the PDO mapping writes too")):
    """Every SDO write start-up makes per drive, with the dictionary's name of each object; without
    --dry-run, make them (and read them back) and leave the drives disabled in PRE-OPERATIONAL."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.canproto.od import DictionaryError
    from testbed.drivers.cia402 import dry_run_plans

    cfg = load_or_fail(config)
    if joint is not None:
        joint_name(joint)
    if dry_run:
        try:
            plans = dry_run_plans(cfg)
        except DictionaryError as e:
            fail(str(e))
    else:
        bench = bench_or_fail(cfg, mock, can_log)
        start_bench(bench, enable=False, require_homed=False)
        plans = [(d.plan, d.dic, []) for d in bench.nodes.drives.drives]
        log = bench.close()
    doc = {"dry_run": dry_run, "drives": []}
    n_problems = 0
    for plan, dic, problems in plans:
        d = cfg.drive_for(plan.joint)
        if joint is not None and d.joint != joint:
            continue
        _print_plan(d, plan, dic, problems, pdo)
        n_problems += len(problems)
        doc["drives"].append(_plan_record(d, plan, dic, problems))
    writes = sum(1 for e in doc["drives"] for s in e["steps"] if s["kind"] == "write")
    if dry_run:
        console.print(f"dry run: {writes} SDO writes on {len(doc['drives'])} drive(s), nothing sent"
                      + (f"; {n_problems} problem(s)" if n_problems else ""), highlight=False, soft_wrap=True)
    else:
        console.print(f"configured {len(doc['drives'])} drive(s): {writes} SDO writes, every one read back; "
                      + "; ".join(log), highlight=False, soft_wrap=True)
    write_json(json_path, doc)
    if n_problems:
        raise typer.Exit(1)


def _print_plan(d, plan, dic, problems: list[str], pdo: bool) -> None:
    """One drive's start-up plan as a table (PDO mapping writes with --pdo), its skips, notes, problems."""
    rows = [s for s in plan.steps if pdo or s.source != "PDO mapping"]
    t = Table(title=f"{d.joint} (node {d.node_id}): {plan.source}; rated torque {plan.scaling.rated_torque:g} N m"
                    f" at the joint")
    for col in ("step", "object", "name", "value", "from"):
        t.add_column(col)
    for s in rows:
        t.add_row(s.kind, s.where, plan.name(dic, s), _value(s.value), s.source)
    console.print(t)
    for s in plan.skipped:
        console.print(f"  skipped (drives skip): {s.where} {plan.name(dic, s)} = {s.value}", highlight=False)
    for note in plan.notes:
        console.print(f"  note: {note}", highlight=False, markup=False, soft_wrap=True)
    for p in problems:
        console.print(f"problem: {p}", highlight=False, markup=False, soft_wrap=True)


def _plan_record(d, plan, dic, problems: list[str]) -> dict:
    """One drive's start-up plan for --json."""
    return {"joint": d.joint, "node_id": d.node_id, "dictionary": plan.source,
            "rated_torque_Nm": plan.scaling.rated_torque,
            "steps": [{"kind": s.kind, "index": s.index, "subindex": s.sub, "value": s.value,
                       "name": plan.name(dic, s), "from": s.source} for s in plan.steps],
            "skipped": [{"index": s.index, "subindex": s.sub} for s in plan.skipped],
            "notes": plan.notes, "problems": problems}


# -- monitor --------------------------------------------------------------------------------------
@drives_app.command("monitor")
def monitor(config: Path = CONFIG, json_path: Path = JSON, mock: bool = MOCK, can_log: Path = CAN_LOG,
            duration: float = typer.Option(None, "--duration", help="s to run (default: until Ctrl-C)"),
            refresh: float = typer.Option(10.0, "--refresh", help="table refreshes per second")):
    """Live angle, velocity, torque, statusword state and EMCY per joint, the drives disabled: move
    each joint by hand and check its sign and zero."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.drivers import bringup

    cfg = load_or_fail(config)
    bench = bench_or_fail(cfg, mock, can_log, realtime=duration is None, mock_homed=True)
    start_bench(bench, enable=False, require_homed=False)
    io = bench.io
    t0 = io.now()
    rows: list[dict] = []
    span: dict[str, list[float]] = {}
    live = Live(console=console, auto_refresh=False) if console.is_terminal else None
    next_draw = t0
    try:
        if live is not None:
            live.start()
        while duration is None or io.now() - t0 < duration:
            m = bringup.cycle(io, bringup.zero_torque)
            rows = bringup.monitor_rows(bench.nodes, m)
            for r in rows:
                lo_hi = span.setdefault(r["joint"], [r["angle_deg"], r["angle_deg"]])
                lo_hi[0], lo_hi[1] = min(lo_hi[0], r["angle_deg"]), max(lo_hi[1], r["angle_deg"])
            if live is not None and io.now() >= next_draw:
                live.update(_monitor_table(rows), refresh=True)
                next_draw = io.now() + 1.0 / refresh
    except KeyboardInterrupt:
        pass
    finally:
        if live is not None:
            live.stop()
        bench.close()
    console.print(_monitor_table(rows))
    write_json(json_path, {"duration_s": io.now() - t0, "joints": rows,
                           "angle_range_deg": {j: {"min": a, "max": b} for j, (a, b) in span.items()}})


def _monitor_table(rows: list[dict]) -> Table:
    t = Table(title="drives (disabled: move the joints by hand)")
    for col in ("joint", "node", "angle °", "velocity °/s", "torque N m", "state", "NMT", "EMCY"):
        t.add_column(col)
    for r in rows:
        t.add_row(r["joint"], str(r["node_id"]), f"{r['angle_deg']:9.3f}", f"{r['velocity_deg_s']:8.2f}",
                  f"{r['torque_Nm']:7.3f}", r["state"], r["nmt"], r["emcy"] or "-")
    return t


# -- fault reset ------------------------------------------------------------------------------------
@drives_app.command("fault-reset")
def fault_reset(joint: str = typer.Argument(None, help="only this joint (default: every drive in FAULT)"),
                config: Path = CONFIG, json_path: Path = JSON, mock: bool = MOCK, can_log: Path = CAN_LOG,
                mock_fault: list[str] = typer.Option(None, "--mock-fault",
                                                     help="with --mock: latch a fault first, JOINT:CODE")):
    """Show each drive's fault (statusword, 0x603F) and reset it (controlword 0x0000, then the 0x0080
    edge) over SDO; the drives stay disabled."""
    # imported when the command runs: off the CLI's start-up path
    from testbed.canproto import od
    from testbed.canproto.od import State402

    cfg = load_or_fail(config)
    if joint is not None:
        joint_name(joint)
    bench = bench_or_fail(cfg, mock, can_log, mock_faults=mock_fault)
    drives = bench.nodes.drives
    out = []
    # imported when the command runs: off the CLI's start-up path
    import canopen

    try:
        with drives.sdo_session(bench.peer):
            for d in drives.drives:
                if joint is not None and d.joint != joint:
                    continue
                sw = int(drives.sdo_read(d, od.STATUSWORD))
                state = od.state_from_statusword(sw)
                rec = {"joint": d.joint, "node_id": d.node_id, "before": state.value if state else f"0x{sw:04X}"}
                if state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
                    code = int(drives.sdo_read(d, od.ERROR_CODE))
                    rec["error_code"], rec["error"] = code, od.emcy_text(code)
                    drives.sdo_write(d, od.CONTROLWORD, 0, od.CW_DISABLE_VOLTAGE)
                    drives.sdo_write(d, od.CONTROLWORD, 0, od.CW_FAULT_RESET)
                    after = od.state_from_statusword(int(drives.sdo_read(d, od.STATUSWORD)))
                    rec["after"] = after.value if after else "?"
                out.append(rec)
    except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as e:
        bench.close()
        fail(f"fault reset: {e}", code=1)
    bench.close()
    still = []
    for r in out:
        if "error_code" in r:
            console.print(f"{r['joint']} (node {r['node_id']}): FAULT 0x{r['error_code']:04X} {r['error']} -> "
                          f"{r['after']}", highlight=False, soft_wrap=True)
            if r["after"] in ("FAULT", "FAULT REACTION ACTIVE"):
                still.append(r["joint"])
        else:
            console.print(f"{r['joint']} (node {r['node_id']}): {r['before']}, no fault", highlight=False)
    write_json(json_path, {"drives": out})
    if still:
        err_console.print(f"still in FAULT after the reset: {', '.join(still)} (the cause persists)",
                          highlight=False)
        raise typer.Exit(1)
