"""The mock drive's CiA 402 state machine: controlword in, statusword out, faults and EMCY.

`MockStateMachine402` is the part of `cia402_device.MockDrive` that follows the
controlword (by RPDO or SDO) through the transitions 2-16 of CiA 402-2 fig. 8 (their
numbers in the comments), reports the statusword, and enters FAULT with its EMCY (code,
error register 0x1001, 0x603F); a fault reset sends the EMCY "error reset", unless the
fault is persistent (its cause still there): then the drive stays in FAULT and sends its
EMCY again. A mixin of `MockDrive`, working on its `state`, `controlword` and `network`.
"""

from __future__ import annotations

from testbed.canproto import od
from testbed.canproto.od import State402


class MockStateMachine402:
    """The drive side of the CiA 402 state machine (module docstring)."""

    @property
    def statusword(self) -> int:
        extra = od.SW_FOLLOWS_COMMAND if self.state is State402.OPERATION_ENABLED else 0
        return od.statusword_for(self.state, extra)

    def _apply_controlword(self, cw: int) -> None:
        """CiA 402-2 table 28 commands and the transitions of fig. 8."""
        s, S = self.state, State402
        edge = cw & od.CW_FAULT_RESET and not self.controlword & od.CW_FAULT_RESET
        self.controlword = cw
        if s is S.FAULT:
            if edge and self.fault_persistent:  # the cause is still there: no transition 15
                self._emcy(self.error_code, self.error_register)
            elif edge:  # transition 15
                self.state = S.SWITCH_ON_DISABLED
                self.error_code = 0
                self.error_register = 0
                self._emcy(0x0000, 0)
            return
        if cw & od.CW_FAULT_RESET or s in (S.NOT_READY, S.FAULT_REACTION_ACTIVE):
            return
        disable_voltage = cw & 0x02 == 0
        quick_stop = not disable_voltage and cw & 0x04 == 0
        shutdown = cw & 0x07 == 0x06
        switch_on = cw & 0x0F == 0x07
        enable_op = cw & 0x0F == 0x0F
        if disable_voltage:
            self.state = S.SWITCH_ON_DISABLED  # 7, 9, 10, 12
        elif quick_stop:
            if s is S.OPERATION_ENABLED:  # 11
                self.state = S.QUICK_STOP_ACTIVE
                self.hold_position = self.position
            elif s is not S.QUICK_STOP_ACTIVE:
                self.state = S.SWITCH_ON_DISABLED  # 7, 10
        elif s is S.SWITCH_ON_DISABLED:
            if shutdown:
                self.state = S.READY_TO_SWITCH_ON  # 2
        elif s is S.READY_TO_SWITCH_ON:
            if switch_on:
                self.state = S.SWITCHED_ON  # 3
            elif enable_op:
                self.state = S.OPERATION_ENABLED  # 3 + 4
        elif s is S.SWITCHED_ON:
            if enable_op:
                self.state = S.OPERATION_ENABLED  # 4
            elif shutdown:
                self.state = S.READY_TO_SWITCH_ON  # 6
        elif s is S.OPERATION_ENABLED:
            if switch_on:
                self.state = S.SWITCHED_ON  # 5
            elif shutdown:
                self.state = S.READY_TO_SWITCH_ON  # 8
        elif s is S.QUICK_STOP_ACTIVE and enable_op:
            self.state = S.OPERATION_ENABLED  # 16 (quick stop option 5-8)

    def fault(self, code: int, register: int | None = None, persistent: bool = False) -> None:
        """Enter FAULT (fault reaction: torque off) and send the EMCY; `persistent`: its cause
        stays, so a fault reset leaves the drive in FAULT."""
        self.fault_persistent = persistent
        if self.state is State402.FAULT:
            return
        self.state = State402.FAULT
        self.error_code = code
        self.error_register = od.emcy_register_for(code) if register is None else register
        self.torque = 0.0
        self._emcy(code, self.error_register)

    def _emcy(self, code: int, register: int) -> None:
        self.network.send_message(od.EMCY_BASE + self.node_id,
                                  od.EMCY_STRUCT.pack(code, register, b"\0" * 5))
