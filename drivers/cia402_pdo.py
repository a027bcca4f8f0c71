"""The cyclic exchange with the drives: RPDOs and SYNC out, TPDOs in, the joint sample.

Never blocks and never uses SDO: `PdoExchange.command` packs each started drive's RPDOs
(precompiled structs of the mapping start-up wrote, `drive_setup.PDO_LAYOUT`) with the
controlword `DriveStateMachine` gives, sends them, then the SYNC that applies them, and
the master's heartbeat when due (the drives consume it, 0x1016). `tpdo_decoder` checks and
decodes a drive's TPDO straight into its `RemoteDrive` (canopen's PdoMap would only copy
the bytes again); `sample` makes the joint measurement of the latest TPDOs, and
`close_sync_window` counts the TPDOs that did not answer a SYNC before the next one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import can
import numpy as np

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.drivers.bus import BadFrames, check_frame_length
from testbed.drivers.cia402_drive import PumpedNetwork, RemoteDrive
from testbed.drivers.cia402_state import DriveStateMachine
from testbed.messages import JointCommand, JointMeasurement, JointMode

_MASTER_HEARTBEAT = od.HEARTBEAT_BASE + od.MASTER_NODE_ID
_OPERATIONAL = bytes([0x05])  # NMT state of the master's heartbeat
_FAULTED = (State402.FAULT, State402.FAULT_REACTION_ACTIVE)


class MasterHeartbeat:
    """The master's heartbeat producer (CiA 301): one frame per period of the run's clock."""

    def __init__(self, network: PumpedNetwork, period: float):
        self.network, self.period = network, period
        self.next_due = -math.inf

    def send_if_due(self, t: float) -> None:
        if t >= self.next_due:
            self.network.send_message(_MASTER_HEARTBEAT, _OPERATIONAL)
            self.next_due = t + self.period


class PdoExchange:
    """RPDOs + SYNC out, the joint sample of the TPDOs in (module docstring)."""

    def __init__(self, drives: Sequence[RemoteDrive], network: PumpedNetwork, state: DriveStateMachine,
                 heartbeat: MasterHeartbeat, stale: float):
        self.drives, self.network, self.state, self.heartbeat = drives, network, state, heartbeat
        self.stale = stale  # s: a sample older than this is not valid
        self.mode = Mode.CST
        self.syncs = 0
        self.sync_t: float | None = None

    def command(self, cmd: JointCommand) -> None:
        """Send the RPDOs for `cmd`, then the SYNC that applies them (at time `cmd.t`)."""
        t = cmd.t
        self.close_sync_window()
        if cmd.mode is JointMode.POSITION:
            self.mode = Mode.CSP
        elif cmd.mode is JointMode.TORQUE:
            self.mode = Mode.CST
        mode = self.mode
        torque = _joint_values("torque", cmd.torque)
        pos = None if cmd.position is None else _joint_values("position", cmd.position)
        state = self.state
        state.begin_cycle(cmd.mode is JointMode.HOLD)  # HOLD holds for as long as it is commanded
        send = self.network.send_message
        for d in self.drives:
            if not d.started:
                continue
            cw = state.controlword(d, t)
            enabled = d.state is State402.OPERATION_ENABLED and not state.hold
            if d.homing:  # the drive's own homing method: mode 6, no torque from here
                send(d.rpdo_id[1], d.rpdo[1].pack(cw, Mode.HOMING, 0))
                d.mode_cmd = Mode.HOMING
                continue
            d.mode_cmd = mode
            tq = d.scale.permille(torque[d.index]) if enabled else 0
            if mode is Mode.CSP:
                # Until enabled, the target follows the actual position: no jump on enable.
                target = d.scale.counts(pos[d.index]) if (enabled and pos is not None) else d.position
                send(d.rpdo_id[1], d.rpdo[1].pack(cw, mode, 0))
                send(d.rpdo_id[2], d.rpdo[2].pack(target, tq))
            else:
                send(d.rpdo_id[1], d.rpdo[1].pack(cw, mode, tq))
        self.network.sync.transmit()
        self.syncs += 1
        self.sync_t = t
        self.heartbeat.send_if_due(t)

    def close_sync_window(self) -> None:
        """Count the TPDOs that did not answer the previous SYNC before this one."""
        if self.sync_t is None:
            return
        for d in self.drives:
            if not d.started or d.hb_lost:
                continue
            for tt in d.t_tpdo.values():
                if tt < self.sync_t:
                    d.missed += 1

    def sample(self, t: float) -> JointMeasurement:
        """The latest joint sample (SI units) with its validity, stamped with when it was taken."""
        pos, vel, tq, valid = [], [], [], []
        t_sample = -math.inf
        stale = self.stale
        for d in self.drives:
            sc = d.scale
            pos.append(sc.angle(d.position))
            vel.append(sc.rate(d.velocity))
            tq.append(sc.torque(d.torque))
            ts = d.t_sample
            ok = (d.started and not d.hb_lost and d.state is not None and d.state not in _FAULTED
                  and t - ts <= stale)
            valid.append(ok)
            if ok:
                t_sample = max(t_sample, ts)
        if not math.isfinite(t_sample):
            t_sample = t
        return JointMeasurement(t=t_sample, position=np.array(pos), velocity=np.array(vel),
                                torque=np.array(tq), valid=np.array(valid, dtype=bool))


def tpdo_decoder(d: RemoteDrive, n: int, bad: BadFrames) -> Callable[[can.Message], bool]:
    """The route of drive `d`'s TPDO `n`: length and range checked, decoded into `d`; False
    (nothing for canopen to do with it)."""
    codec = d.tpdo[n]
    size = codec.size
    what = f"{d.joint} TPDO{n}"
    limit: list = [None, 0.0]  # (the scaling it is of, 1.5 x its max torque per mille)

    def decode(msg: can.Message) -> bool:
        if len(msg.data) != size or msg.dlc != size:
            check_frame_length(msg, size, bad, what)  # counts why
            return False
        vals = codec.unpack(msg.data)
        if n == 1:
            sw, pos, tq = vals
            state = od.state_from_statusword(sw)
            if limit[0] is not d.scale:  # start-up replaces it once 0x6076 is read
                limit[:] = [d.scale, 1.5 * d.scale.max_torque_permille]
            if state is None or abs(tq) > limit[1]:
                bad.add("out_of_range", msg, f"{what}: statusword 0x{sw:04X}, torque {tq} per-mille")
                return False
            d.statusword, d.state, d.position, d.torque = sw, state, pos, tq
        else:
            d.velocity, d.mode_display, d.error_code = vals
        d.t_tpdo[n] = msg.timestamp
        return False
    return decode


def _joint_values(name: str, values) -> list[float]:
    """A command's four joint values as floats, a non-finite one as 0."""
    arr = np.asarray(values, dtype=float)
    if arr.shape != (4,):
        raise ValueError(f"JointCommand.{name}: expected 4 values (θ1, θ2, θ1', θ2'), got shape {arr.shape}")
    return [x if math.isfinite(x) else 0.0 for x in arr.tolist()]
