"""Mock CiA 402 joint drive answering on the CAN wire.

Built on `canopen.LocalNode` (its SDO server and NMT slave) with the drive's
object dictionary from `testbed.canproto.od`, the one definition both sides
use. What the drive does on top:

- PDO mapping honoured: the layouts are read from the dictionary as the
  master wrote them (0x1400-0x1A03); mapping entries are checked when
  written (SDO abort 0x06040041 / 0x06040042, PDO must be invalid first);
- synchronous RPDOs are latched and applied at the next SYNC, TPDOs are sent
  on SYNC (every n-th for transmission type n), with the plant sampled at
  the SYNC time; an RPDO of the wrong length gives EMCY 0x8210;
- the full CiA 402 state machine (transitions 2-16 of CiA 402-2 fig. 8)
  from the controlword, by RPDO or SDO; quick stop holds position (0x605A);
- CST: target torque (per-mille of rated) limited by 0x6072 and by the
  drive's max torque; CSP: the drive's own position loop on its encoder
  plus the torque offset 0x60B2, same limits;
- encoder quantisation (counts at the motor, `units.DriveScaling`);
- heartbeat producer (0x1017) on the mock's virtual clock, heartbeat
  consumer of the master (0x1016, EMCY 0x8130) and an RPDO watchdog (no
  command for 3 communication cycles 0x1006, EMCY 0x8250): both fault the
  drive, which then applies no torque;
- faults raise EMCY (code, error register 0x1001, 0x603F) and FAULT state;
  fault reset sends the EMCY "error reset", unless the fault is persistent
  (its cause still there): then the drive stays in FAULT and sends its EMCY
  again.

The drive is passive: `MockCanNetwork` (can_devices.py) feeds it frames and
calls `sync_step(t, q, qd)` after a SYNC; `torque` is what it applies. Its services, one
module each: the PDO mapping and the PDOs (`cia402_pdo_map.MockPdoMapping`), the CiA 402
state machine, faults and EMCY (`cia402_state_machine.MockStateMachine402`); here the
life cycle (boot-up, NMT), object access over SDO, the watchdogs and the torque laws.
"""

from __future__ import annotations

import math

import canopen
import numpy as np
from canopen import objectdictionary as odm
from canopen.sdo import SdoAbortedError

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.canproto.units import DriveScaling, motor_rated_mNm
from testbed.config import DriveConfig, TestbedConfig
from testbed.mocksim.cia402_pdo_map import LIVE_OBJECTS, MockPdoMapping, Pdo
from testbed.mocksim.cia402_state_machine import MockStateMachine402
from testbed.model import DualArmModel, RobotParams


def effective_joint_inertia(cfg: TestbedConfig,
                            joints: tuple[float, float, float, float] = (1.5708, 0.6, 1.5708, -0.6),
                            ) -> np.ndarray:
    """Inertia each joint drive sees (kg m²): the diagonal of the joint-space mass matrix
    with the free-floating base eliminated (Schur complement), at a nominal pose.

    The mock drives tune their position loops on it, as a drive is commissioned on its axis.
    """
    M = DualArmModel(RobotParams.from_config(cfg)).mass_matrix(np.r_[joints, 0.0, 0.0, 0.0])
    Mjj, Mjb, Mbb = M[:4, :4], M[:4, 4:], M[4:, 4:]
    return np.diag(Mjj - Mjb @ np.linalg.solve(Mbb, Mjb.T)).copy()


def position_gains(inertia: float, bandwidth: float = 30.0, damping: float = 0.8
                   ) -> tuple[float, float]:
    """(kp N m/rad, kd N m s/rad) of a drive's position loop for one axis.

    Run at the SYNC rate only (the mock is stepped at 250 Hz), so the bandwidth
    stays well below the sampling rate: kd T / J = 2 ζ ω T ≈ 0.2 at the defaults.
    """
    return inertia * bandwidth ** 2, 2.0 * damping * inertia * bandwidth


class MockDrive(MockStateMachine402, MockPdoMapping):
    """One mock drive on a canopen `Network` owned by `MockCanNetwork`: the "builtin"
    profile, the project's own drive (absolute encoder, the built-in dictionary unless the
    config names a device description)."""

    #: Modes of operation (0x6060) the drive accepts.
    MODES = (Mode.NONE, Mode.CSP, Mode.CST)

    def __init__(self, cfg: DriveConfig, index: int, network: canopen.Network, *,
                 kp: float = 2.0, kd: float = 0.1):
        self.cfg = cfg
        self.index = index
        self.node_id = cfg.node_id
        self.kp, self.kd = kp, kd  # N m/rad, N m s/rad: the drive's CSP/hold position loop
        self.network = network
        self.node = canopen.LocalNode(cfg.node_id, self._dictionary())
        network.add_node(self.node)
        self.dic = self.node.object_dictionary
        self.scale = self._scaling()
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        network.subscribe(od.SYNC_ID, self._on_sync)
        network.subscribe(od.NMT_ID, self._on_nmt)  # after the NmtSlave's own handler
        network.subscribe(od.HEARTBEAT_BASE + od.MASTER_NODE_ID, self._on_master_heartbeat)
        self._rpdo_subscribed: set[int] = set()
        self.t = 0.0
        self.silent = False  # fault injection: sends nothing at all
        self.fault_persistent = False  # fault injection: a fault reset does not clear it
        self._reset_application()
        self._boot()

    def _dictionary(self) -> odm.ObjectDictionary:
        if self.cfg.rated_torque is None:
            raise ValueError(f"drive {self.cfg.joint}: the builtin mock drive needs rated_torque")
        return od.dictionary_for(self.cfg, motor_rated_mNm(self.cfg))[0]

    def _scaling(self) -> DriveScaling:
        """What the drive's own units are: those of the axis the config describes."""
        return DriveScaling.from_config(self.cfg)

    def encoder(self, angle: float) -> int:
        """The position the drive reports at joint angle `angle` (absolute encoder)."""
        return self.scale.counts(angle)

    # -- life cycle -------------------------------------------------------------------
    def _reset_application(self) -> None:
        self.state = State402.SWITCH_ON_DISABLED
        self.controlword = 0
        self.mode = Mode.NONE
        self.target_torque = 0
        self.target_position = 0
        self.target_velocity = 0.0  # counts/s
        self.torque_offset = 0
        self.error_code = 0
        self.error_register = 0
        self.position = 0  # counts
        self.velocity = 0  # counts/s
        self.torque_actual = 0  # per-mille
        self.torque = 0.0  # N m applied to the plant
        self.hold_position = 0
        self.sync_count = 0
        self.sync_pending = False
        self.last_rpdo_t: float | None = None
        self.master_hb_t: float | None = None
        self._latched: dict[int, int] = {}
        self._dirty = True
        self._rpdos: dict[int, Pdo] = {}
        self._tpdos: dict[int, Pdo] = {}
        self._rpdo_by_cob: dict[int, tuple[Pdo, ...]] = {}
        self._sync_tpdos: list[Pdo] = []  # sent on SYNC (transmission types 0-240)
        self._timed_tpdos: list[tuple[int, Pdo]] = []  # on their event timer (254, 255)
        self._next_event: dict[int, float] = {}

    def _boot(self) -> None:
        """Boot-up: INITIALISING -> boot-up frame -> PRE-OPERATIONAL (CiA 301 §7.3.2)."""
        self.node.nmt._state = 0
        self.network.send_message(od.HEARTBEAT_BASE + self.node_id, bytes([0]))
        self.node.nmt.state = "PRE-OPERATIONAL"  # starts the 0x1017 heartbeat task

    def power_on(self) -> None:
        """Switch the drive off and on (a mock action): stored values back to the dictionary's,
        the application reset, then the boot-up frame."""
        self.node.nmt.stop_heartbeat()
        self.node.data_store.clear()
        self._reset_application()
        self._boot()

    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        if data[0] in (0x81, 0x82):  # reset node / reset communication
            self.node.nmt.stop_heartbeat()
            if data[0] == 0x81:
                self.node.data_store.clear()
                self._reset_application()
            else:
                for index in [i for i in self.node.data_store if i < 0x2000]:
                    del self.node.data_store[index]
                self._dirty = True
            self._boot()

    # -- object access ------------------------------------------------------------------
    def _raw(self, index: int, sub: int = 0) -> int:
        obj = self.dic[index]
        var = obj if isinstance(obj, odm.ODVariable) else obj[sub]
        return var.decode_raw(self.node.get_data(index, sub))

    def _on_read(self, index: int, subindex: int, **_: object) -> int | None:
        if subindex == 0 and index in LIVE_OBJECTS:
            return int(getattr(self, LIVE_OBJECTS[index]))
        return None

    def _on_write(self, index: int, subindex: int, data: bytes, **kw: object) -> None:
        var: odm.ODVariable = kw["od"]  # type: ignore[assignment]
        value = var.decode_raw(data)
        if index == od.CONTROLWORD:
            self._apply_controlword(value)
        elif index == od.MODES_OF_OPERATION:
            if value not in self.MODES:
                raise SdoAbortedError(od.ABORT_VALUE_RANGE)
            self._set_mode(Mode(value))
        elif index == od.TARGET_TORQUE:
            self.target_torque = value
        elif index == od.TARGET_POSITION:
            self.target_position = value
        elif index == od.TORQUE_OFFSET:
            self.torque_offset = value
        elif index == od.MAX_TORQUE and value > self.scale.max_torque_permille:
            raise SdoAbortedError(od.ABORT_VALUE_RANGE)
        elif od.RPDO_MAP <= index < od.RPDO_MAP + od.N_PDO or \
                od.TPDO_MAP <= index < od.TPDO_MAP + od.N_PDO:
            self._check_mapping_write(index, subindex, value)
        self._dirty = True  # stored after this callback returns: re-read lazily

    def _set_mode(self, mode: Mode) -> None:
        if mode is Mode.CSP and self.mode is not Mode.CSP:
            self.target_position = self.position  # the interpolator starts where the axis is
        self.mode = mode

    # -- frames --------------------------------------------------------------------------
    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt.state == "OPERATIONAL":
            self.sync_pending = True

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.master_hb_t = self.network.t  # the drive's own clock (a frame's stamp is its sender's)

    def _apply(self, values: dict[int, int]) -> None:
        tracking = self.mode is Mode.CSP and self.state is State402.OPERATION_ENABLED
        if od.MODES_OF_OPERATION in values and values[od.MODES_OF_OPERATION] in self.MODES \
                and values[od.MODES_OF_OPERATION] != Mode.NONE:
            self._set_mode(Mode(values[od.MODES_OF_OPERATION]))
        if od.TARGET_TORQUE in values:
            self.target_torque = values[od.TARGET_TORQUE]
        if od.TARGET_POSITION in values:
            new = values[od.TARGET_POSITION]
            # Velocity feed-forward of the drive's interpolator: the target's slope over
            # one interpolation period (0x60C2), as CSP drives do.
            ip = self._interp_period
            self.target_velocity = (new - self.target_position) / ip if ip > 0 and tracking \
                else 0.0
            self.target_position = new
        if od.TORQUE_OFFSET in values:
            self.torque_offset = values[od.TORQUE_OFFSET]
        if od.CONTROLWORD in values:
            self._apply_controlword(values[od.CONTROLWORD])

    # -- per step --------------------------------------------------------------------------
    def watchdogs(self, t: float) -> None:
        """The drive's own supervision: master heartbeat (0x1016) and RPDO timeout (0x1006)."""
        self.t = t
        if self.node.nmt.state != "OPERATIONAL" or self.state is State402.FAULT:
            return
        if self._dirty:
            self._layouts()
        limit, cycle = self._consumer_limit, self._cycle
        if limit > 0 and self._consumer_ok \
                and self.master_hb_t is not None and t - self.master_hb_t > limit:
            self.fault(0x8130)
            return
        active = self.state in (State402.OPERATION_ENABLED, State402.QUICK_STOP_ACTIVE)
        if active and cycle > 0 and self.last_rpdo_t is not None \
                and t - self.last_rpdo_t > 3 * cycle + 1e-9:
            self.fault(0x8250)

    def sample(self, angle: float, rate: float) -> None:
        """The encoder read (position 0x6064, velocity 0x606C), no torque computed: what an SDO
        read sees between SYNCs (start-up reads the position of an absolute encoder)."""
        self.position = self.encoder(angle)
        self.velocity = self.scale.velocity(rate)

    def sync_step(self, t: float, angle: float, rate: float) -> None:
        """After a SYNC: apply the latched RPDOs, sample the plant, compute torque, send TPDOs.

        Also called without a SYNC (sync_pending False) to keep the torque law
        running on the new sample; TPDOs go out only on SYNC.
        """
        self.t = t
        if self._dirty:
            self._layouts()
        synced = self.sync_pending
        if synced:
            self.sync_pending = False
            self.sync_count += 1
            if self._latched:
                self._apply(self._latched)
                self._latched = {}
        self.sample(angle, rate)  # encoder quantisation
        self.torque = self._torque_law(rate)
        self.torque_actual = int(round(self.scale.polarity * 1000.0 * self.torque / self.scale.rated_torque))
        if self.silent:
            return
        if synced:
            for p in self._sync_tpdos:
                if p.trans_type == 0 or self.sync_count % p.trans_type == 0:
                    self._send_tpdo(p)
        for n, p in self._timed_tpdos:
            timer = self._event_timer.get(n, 0.0)
            if timer > 0 and t >= self._next_event.get(n, 0.0):
                self._send_tpdo(p)
                self._next_event[n] = t + timer

    def _torque_law(self, rate: float) -> float:
        S = State402
        limit = self._torque_limit
        if self.state is S.OPERATION_ENABLED and self.mode is Mode.CST:
            tau = self.scale.torque(self.target_torque)
        elif self.state is S.OPERATION_ENABLED and self.mode is Mode.CSP:
            err = self.scale.angle_delta(self.target_position - self.position)
            rate_err = self.scale.count_rate(self.target_velocity) - rate
            tau = self.kp * err + self.kd * rate_err + self.scale.torque(self.torque_offset)
        elif self.state is S.QUICK_STOP_ACTIVE:
            err = self.scale.angle_delta(self.hold_position - self.position)
            tau = self.kp * err - self.kd * rate
        else:
            return 0.0
        return max(-limit, min(limit, tau)) if math.isfinite(tau) else 0.0
