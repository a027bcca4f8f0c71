"""Mock drive profile "vendor": a CiA 402 drive as a vendor ships it (`[[drives]] mock_profile`).

Where it differs from the project's own drive (`cia402_device.MockDrive`), as real drives
(maxon EPOS4, Elmo, Nanotec) do:

- its dictionary is the device description the config names (`[[drives]] eds`), the same
  file the master loads; a write to a read-only object (0x6076 motor rated torque) is
  refused with SDO abort 0x06010002 by canopen's SDO server;
- its units are its own commissioning: torque per-mille of its 0x6076, velocity in the
  unit of its 0x60A9 (rpm in the test EDS), positions in encoder counts;
- an incremental encoder: the count is 0 where the joint was at power-on and nothing is
  homed until homing (mode 6, controlword bit 4) runs method 37 or 35 (the current
  position is the home position, reported as 0x607C); other methods end in a homing
  error (statusword bit 13); in homing mode, statusword bit 12 says "homing attained";
- on master heartbeat loss (0x1016, watched in PRE-OPERATIONAL and OPERATIONAL) it sends
  EMCY 0x8130 and does what 0x6007 says: 0 nothing (the last torque stays applied),
  1 fault, 2 disable voltage, 3 quick stop; it has no RPDO watchdog of its own;
- quick stop follows 0x605A (5-8 hold in QUICK STOP ACTIVE, 1-4 stop then SWITCH ON
  DISABLED, 0 off at once); its own limits once homed: software position limits 0x607D
  (no torque further out, the target clipped in CSP), max motor speed 0x6080 (no torque
  that speeds it up further), following error 0x6065/0x6066 in CSP (EMCY 0x8611).
"""

from __future__ import annotations

import math

from canopen import objectdictionary as odm

from testbed.canproto import od
from testbed.canproto.od import Mode, State402
from testbed.canproto.units import DriveScaling, joint_rated_torque, velocity_unit_name
from testbed.mocksim.cia402_device import MockDrive

_RPM = {"rpm": 1.0, "0.1rpm": 0.1, "0.01rpm": 0.01, "0.001rpm": 0.001}
HOMING_METHODS_HERE = (35, od.HOMING_ON_CURRENT_POSITION)  # what this mock can do
STANDSTILL = 0.01  # rad/s: quick stop options 1-4 end in SWITCH ON DISABLED below this


class VendorDrive(MockDrive):
    """The "vendor" mock drive profile (module docstring)."""

    MODES = (Mode.NONE, Mode.HOMING, Mode.CSP, Mode.CST)

    def _dictionary(self) -> odm.ObjectDictionary:
        if self.cfg.eds is None:
            raise ValueError(f"drive {self.cfg.joint}: the vendor mock drive loads the device description "
                             f"the config names: give its eds")
        return od.load_dictionary(self.cfg.eds, self.cfg.node_id)

    def _scaling(self) -> DriveScaling:
        c = self.cfg
        rated = joint_rated_torque(self._raw(od.RATED_TORQUE), c)
        unit = velocity_unit_name(self._raw(od.SI_UNIT_VELOCITY))
        factor = 1.0 if unit == "counts/s" else 60.0 / c.encoder_counts / _RPM[unit]
        return DriveScaling(c.gear_ratio * c.encoder_counts / (2.0 * math.pi), rated, c.max_torque,
                            c.polarity, 0.0, factor)

    def _reset_application(self) -> None:
        super()._reset_application()
        self.homed = False
        self.homing_error = False
        self._power_on: int | None = None  # the raw count at power-on (incremental encoder)
        self._raw_count = 0
        self._home_shift = 0
        self._hb_event = False  # one heartbeat event per loss, re-armed by the next heartbeat
        self._qs_then_disable = False
        self._following_since: float | None = None
        self.limit_active = False
        serial = 0x0040_1000 + self.node_id
        self.node.data_store.setdefault(od.IDENTITY, {})[4] = serial.to_bytes(4, "little")

    def encoder(self, angle: float) -> int:
        raw = self.scale.counts(angle)
        if self._power_on is None:
            self._power_on = raw
        self._raw_count = raw - self._power_on
        return self._raw_count + self._home_shift

    # -- statusword, controlword --------------------------------------------------------
    @property
    def statusword(self) -> int:
        limit = od.SW_INTERNAL_LIMIT if self.limit_active else 0
        if self.mode is Mode.HOMING:
            extra = (od.SW_HOMING_ATTAINED | od.SW_TARGET_REACHED if self.homed else 0) | \
                (od.SW_HOMING_ERROR if self.homing_error else 0)
            return od.statusword_for(self.state, extra | limit)
        return super().statusword | limit

    def _apply_controlword(self, cw: int) -> None:
        before, prev = self.state, self.controlword
        super()._apply_controlword(cw)
        s = self.state
        if s is State402.QUICK_STOP_ACTIVE and before is not State402.QUICK_STOP_ACTIVE:
            self._enter_quick_stop()
        if self.mode is Mode.HOMING and s is State402.OPERATION_ENABLED \
                and cw & od.CW_HOMING_START and not prev & od.CW_HOMING_START:
            self._home()

    def _home(self) -> None:
        """Homing on the current position (methods 37, 35); anything else is a homing error."""
        method = self._raw(od.HOMING_METHOD)
        supported = self._supported_methods()
        if method in supported and method in HOMING_METHODS_HERE:
            self._home_shift = self._raw(od.HOME_OFFSET) - self._raw_count
            self.position = self._raw_count + self._home_shift
            self.homed, self.homing_error = True, False
        else:
            self.homed, self.homing_error = False, True

    def _supported_methods(self) -> list[int]:
        if od.SUPPORTED_HOMING_METHODS not in self.dic:
            return list(HOMING_METHODS_HERE)
        n = self._raw(od.SUPPORTED_HOMING_METHODS, 0)
        return [self._raw(od.SUPPORTED_HOMING_METHODS, k) for k in range(1, n + 1)]

    def _enter_quick_stop(self) -> None:
        option = self._raw(od.QUICK_STOP_OPTION)
        self.hold_position = self.position
        if option == 0:
            self.state = State402.SWITCH_ON_DISABLED
        self._qs_then_disable = option in (1, 2, 3, 4)

    # -- master heartbeat: 0x6007 --------------------------------------------------------
    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.master_hb_t = self.network.t
        self._hb_event = False

    def watchdogs(self, t: float) -> None:
        """Heartbeat consumer (0x1016) in PRE-OPERATIONAL and OPERATIONAL; no RPDO watchdog."""
        self.t = t
        if self.node.nmt.state not in ("PRE-OPERATIONAL", "OPERATIONAL"):
            return
        if self._dirty:
            self._layouts()
        limit = self._consumer_limit
        if limit > 0 and self._consumer_ok and self.master_hb_t is not None and not self._hb_event \
                and t - self.master_hb_t > limit:
            self._hb_event = True
            self.abort_connection()

    def abort_connection(self) -> None:
        """What 0x6007 says on a lost master (EMCY 0x8130 first, whatever it says)."""
        code = self._raw(od.ABORT_CONNECTION_OPTION)
        S = State402
        if code == 1:
            self.fault(0x8130)
            return
        self._emcy(0x8130, od.ERR_REG_COMMUNICATION)
        if code == 2 and self.state not in (S.FAULT, S.NOT_READY):
            self.state = S.SWITCH_ON_DISABLED
        elif code == 3 and self.state is S.OPERATION_ENABLED:
            self.state = S.QUICK_STOP_ACTIVE
            self._enter_quick_stop()

    # -- the drive's own limits ---------------------------------------------------------
    def sync_step(self, t: float, angle: float, rate: float) -> None:
        super().sync_step(t, angle, rate)
        if self.state is State402.QUICK_STOP_ACTIVE and self._qs_then_disable and abs(rate) < STANDSTILL:
            self.state = State402.SWITCH_ON_DISABLED
            self.torque = 0.0
        self._following(t)

    def _following(self, t: float) -> None:
        """CSP following error: |target − actual| beyond 0x6065 for longer than 0x6066."""
        if not (self.homed and self.mode is Mode.CSP and self.state is State402.OPERATION_ENABLED):
            self._following_since = None
            return
        if abs(self.target_position - self.position) <= self._raw(od.FOLLOWING_ERROR_WINDOW):
            self._following_since = None
        elif self._following_since is None:
            self._following_since = t
        elif t - self._following_since > self._raw(od.FOLLOWING_ERROR_TIMEOUT) / 1000.0:
            self.fault(0x8611)

    def _torque_law(self, rate: float) -> float:
        if self.homed and self.mode is Mode.CSP:
            lo, hi = self._raw(od.SOFTWARE_POSITION_LIMIT, 1), self._raw(od.SOFTWARE_POSITION_LIMIT, 2)
            self.target_position = min(max(self.target_position, lo), hi)
        tau = super()._torque_law(rate)
        self.limit_active = False
        # Directions in the drive's own frame (motor counts): the joint torque times polarity.
        motor_tau = self.scale.polarity * tau
        if self.homed:
            lo, hi = self._raw(od.SOFTWARE_POSITION_LIMIT, 1), self._raw(od.SOFTWARE_POSITION_LIMIT, 2)
            if (self.position >= hi and motor_tau > 0) or (self.position <= lo and motor_tau < 0):
                tau, self.limit_active = 0.0, True
        speed_limit = abs(self.scale.rate(self._raw(od.MAX_MOTOR_SPEED)))
        if abs(rate) > speed_limit and tau * rate > 0:
            tau, self.limit_active = 0.0, True
        return tau
