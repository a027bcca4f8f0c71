"""A scenario's `[[faults]]` injected into the mock testbed at their times.

Each fault starts at its time `t` (s on the run's clock) or `after` seconds into
a phase (P1 alignment, P2 acquisition, P3 task), and ends after its `duration`
(absent: never). The mock side acts on the wire and on the plant only (the
controller sees a fault the way it would see it on the physical testbed):

| kind | injected as |
| --- | --- |
| estop | the hardware e-stop node reports pressed |
| drive_fault | the drive sends EMCY and goes to FAULT (torque off); `persistent`: a fault reset does not clear it |
| drive_silent | the drive stops sending (heartbeat, TPDOs) |
| imu_silent | no gyro frames |
| imu_self_test | the IMU's frames go on, with STATUS bit 0 (self-test failed) set and its rate frozen |
| camera_dark | every frame black (lens capped, lights off) |
| markers_occluded | the markers `ids` (default all) covered in the image |
| bus_off | the master's controller goes bus-off for `duration` (default 0.5 s) |
| valve_stuck_open / _closed | the valve stays open / closed whatever it is commanded |
| valve_board_ignore | the board ignores its commands (its watchdog closes the valves) |
| frame_drop / frame_corrupt | the next `count` frames (of `ids`) dropped / corrupted |
| babble | a node floods the bus with malformed frames up to `load` (default 1: all) of the bitrate |
| overrun_storm | the controller's ticks take `extra` s (default 10 ms) for `count` ticks |
| base_push | a disturbance: `force` [fx, fy] N on the base, in C_B at the start (e_y the heading), then fixed |

The one controller-side fault, the overrun storm, is handed to the loop as its
tick-time load (`tick_load`): the deadline monitor sees the slow ticks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.messages import Event
from testbed.mission.scenario import Fault
from testbed.model import rot

_PHASES = {"P1": "alignment", "P2": "acquisition", "P3": "task"}


@dataclass
class _Active:
    fault: Fault
    t_start: float
    t_end: float | None


class FaultSchedule:
    """Starts and ends a scenario's faults on the mock (BusIO: its CAN network, camera, plant)."""

    def __init__(self, cfg: TestbedConfig, faults: tuple[Fault, ...], io):
        self.cfg = cfg
        self.io = io
        self.pending = list(faults)
        self.active: list[_Active] = []
        self.events: list[Event] = []
        self._phase_start: dict[str, float] = {}
        self._storm: tuple[float, float, int] | None = None  # (t_start, extra, ticks)
        self._storm_ticks = 0

    def __bool__(self) -> bool:
        return bool(self.pending or self.active)

    def tick(self, t: float, phase: str) -> None:
        self._phase_start.setdefault(phase, t)
        for f in list(self.pending):
            start = f.t if f.t is not None else (
                self._phase_start[_PHASES[f.phase]] + f.after if _PHASES.get(f.phase) in self._phase_start
                else None)
            if start is not None and t >= start - 1e-9:
                self.pending.remove(f)
                self._start(t, f)
        for a in list(self.active):
            if a.t_end is not None and t >= a.t_end - 1e-9:
                self.active.remove(a)
                self._stop(t, a.fault)

    def tick_load(self, t: float) -> float:
        """Injected tick time (s) of the overrun storm, 0 otherwise."""
        if self._storm is None:
            return 0.0
        _, extra, count = self._storm
        if self._storm_ticks >= count:
            return 0.0
        self._storm_ticks += 1
        return extra

    # -- the faults ---------------------------------------------------------------------
    def _duration(self, f: Fault) -> float | None:
        d = f.params.get("duration")
        return None if d is None else float(d)

    def _joint(self, f: Fault) -> str | int:
        return f.params.get("joint", JOINT_NAMES[0])

    def _valve(self, f: Fault) -> int:
        names = [v.name for v in self.cfg.thrusters.valve]
        return names.index(f.params["valve"]) if "valve" in f.params else 0

    def _start(self, t: float, f: Fault) -> None:
        p, mock, k = f.params, self.io.mock.faults, f.kind
        d = self._duration(f)
        if k == "drive_fault":
            mock.drive_fault(self._joint(f), int(p.get("code", 0x2310)), bool(p.get("persistent", False)))
        elif k == "bus_off":
            mock.bus_off(0.5 if d is None else d)
            d = None  # the mock ends its bus-off itself
        elif k == "frame_drop":
            mock.drop(p.get("ids"), int(p.get("count", 1)), float(p.get("probability", 1.0)))
        elif k == "frame_corrupt":
            mock.corrupt(str(p.get("how", "range")), p.get("ids"), int(p.get("count", 1)),
                         float(p.get("probability", 1.0)))
        elif k == "babble":
            mock.babble(float(p.get("load", 1.0)))
        elif k == "overrun_storm":
            self._storm = (t, float(p.get("extra", 0.010)), int(p.get("count", 50)))
            self._storm_ticks = 0
        elif k == "base_push":
            self.io.plant.push(self._table_force(p.get("force", [0.0, 1.0])))
        else:
            self._set(f, True)
        self.events.append(Event(t, "fault", k, {"injected": True, **{str(a): b for a, b in p.items()}}))
        if d is not None:
            self.active.append(_Active(f, t, t + d))

    def _stop(self, t: float, f: Fault) -> None:
        self._set(f, False)
        self.events.append(Event(t, "fault", f.kind, {"injected": False}))

    def _table_force(self, force_body) -> tuple[float, float]:
        """A force given in the base's frame C_B (N) in the table frame, at the base's heading now."""
        th = float(self.io.plant.body_pose("base")[2])
        f = rot(th) @ np.asarray(force_body, float)
        return float(f[0]), float(f[1])

    def _set(self, f: Fault, on: bool) -> None:
        """The faults that hold a state: on at their start, off at their end."""
        io, mock, k = self.io, self.io.mock.faults, f.kind
        if k == "base_push" and not on:
            io.plant.push(None)
        elif k == "estop":
            mock.estop(on)
        elif k == "drive_silent":
            mock.drive_silent(self._joint(f), on)
        elif k == "imu_silent":
            mock.imu_silent(on)
        elif k == "imu_self_test":
            mock.imu_self_test_failed(on)
        elif k == "camera_dark":
            io.camera.dark = on
        elif k == "markers_occluded":
            ids = f.params.get("ids") or [m.id for m in self.cfg.markers.marker]
            io.camera.hidden = set(ids) if on else set()
        elif k in ("valve_stuck_open", "valve_stuck_closed"):
            io.plant.inject(k if on else "valve_ok", valve=self._valve(f))
        elif k == "valve_board_ignore":
            mock.valve_ignore(on)
        elif k == "babble" and not on:
            mock.babble_off()
