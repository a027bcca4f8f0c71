"""Commands out at the end of a tick (docs/architecture.md §5, steps 6-7): what the safety
stage let through to the drives and grippers, and the base wrench (the mission's, limited,
or the safety stage's braking burn) through allocation and modulation to the valves, one
command per PWM period; and the orderly shutdown's valves closed and drives holding."""

from __future__ import annotations

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.phases import Phase
from testbed.loop.controller import Controller
from testbed.loop.interfaces import LoopIO, StateSource
from testbed.loop.safety import SAFE_STATES, SafetyOutput, SafetySupervisor
from testbed.messages import BaseWrench, Event, JointCommand, JointMode, ValveCommand


class Actuation:
    """The loop's commands to the backend, each valve command told to the safety stage and the
    state source (the estimator predicts with what was commanded)."""

    def __init__(self, cfg: TestbedConfig, io: LoopIO, source: StateSource, ctl: Controller,
                 safety: SafetySupervisor):
        self.io, self.source, self.ctl, self.safety = io, source, ctl, safety
        self.n_valves = len(cfg.thrusters.valve)
        self.period = cfg.thrusters.pwm_period

    def closed(self, t: float) -> ValveCommand:
        return ValveCommand(t, np.zeros(self.n_valves), self.period)

    def act(self, t: float, out: SafetyOutput, wrench: BaseWrench, valve_slot: bool, events: list[Event]) -> None:
        """The safety stage's output at the tick t; a trip's first event aborts the mission."""
        io, sup = self.io, self.ctl.supervisor
        if out.events:
            events.extend(out.events)
            if sup.phase not in (Phase.DONE, Phase.ABORT):
                first = out.events[0]
                sup.abort(t, first.reason, f"safety: {first.reason}")
        if out.quick_stop:
            io.quick_stop()
        if out.joints is not None:
            io.send_joint(out.joints)
            self.source.on_joint_torques(t, np.asarray(out.joints.torque, float)
                                         if out.joints.mode is JointMode.TORQUE else np.zeros(4))
        if out.gripper is not None:
            io.send_grippers(out.gripper)
        if not (valve_slot or out.send_valves_now):
            return
        if out.state in SAFE_STATES and not out.braking:
            self.ctl.modulator.reset()
            cmd = self.closed(t)
        else:
            # The mission's wrench, limited, or the safety stage's braking burn: the same
            # allocation and modulation, then the valve stage. A burn's first command goes out
            # at once (it replaces the PWM period under way) without the mission's carried impulse.
            if out.send_valves_now:
                self.ctl.modulator.reset()
            w = out.wrench if out.wrench is not None else wrench
            a = self.ctl.allocator.allocate(np.asarray(w.force, float), float(w.torque))
            cmd = self.safety.filter_valves(t, self.ctl.modulator.update(t, a.thrusts))
        self.send_valves(cmd)

    def send_valves(self, cmd: ValveCommand) -> None:
        self.io.send_valves(cmd)
        self.safety.on_valves_sent(cmd)
        self.source.on_valves(cmd)

    def shutdown(self, t: float, events: list[Event]) -> None:
        """Valves closed at once, drives holding; never raises (the caller closes the io)."""
        try:
            self.ctl.modulator.reset()
            closed = self.closed(t)
            self.io.send_valves(closed)
            self.safety.on_valves_sent(closed)
            self.io.send_joint(JointCommand(t, JointMode.HOLD, np.zeros(4), None))
            self.safety.disarm(t)
        except Exception as e:  # noqa: BLE001 - shutdown must finish; the fault is in the events
            events.append(Event(t, "safety", "shutdown_error", {"error": repr(e)}))


__all__ = ["Actuation"]
