"""The loop's I/O on a recording (`testbed replay`): the recorded CAN frames into the real
drivers through a `ReplayBus`, vision results at their recorded arrival, operator commands
at the tick they acted, on the recorded tick times; every tick's commands compared with the
recorded `control/commands`, byte for byte of their JSON.

Its input is a decoded recording (`testbed.recording.replay.RunRecord`); its output the
counts and the first differences (`ticks`, `differing`, `differences`) and the bus's own
comparison (`replay_bus.report()`). Runs in the caller's thread, on the recording's clock.
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

from testbed.backends.replay_bus import ReplayBus
from testbed.canproto.od import Mode
from testbed.config import TestbedConfig
from testbed.drivers import bringup
from testbed.drivers.bus import CanBus
from testbed.drivers.canio import CanNodes
from testbed.json_payload import encode
from testbed.loop.can_io import CanLoopIO
from testbed.loop.runtime import Runtime
from testbed.messages import GripperCommand, JointCommand, ValveCommand
from testbed.recording.truth_states import RecordedTruthSource
from testbed.telemetry.payloads import commands_payload

if TYPE_CHECKING:  # the recording's side imports this module
    from testbed.recording.replay import RunRecord

MAX_DIFFERENCES = 20  # kept in the report (all are counted)


class EndOfRecording(Exception):
    """The recorded ticks ran out (a truncated file, or a replay that runs longer)."""


class ReplayIO(CanLoopIO):
    """The loop's io on a recording: frames from a ReplayBus, vision results at their
    recorded arrival, the recorded tick times; every tick's commands compared."""

    name = "replay"

    def __init__(self, cfg: TestbedConfig, run: RunRecord):
        self.run = run
        self._ticks = deque(float(c["t"]) for c in run.commands)
        self._recorded = deque(run.commands)
        self._t = self._ticks[0]
        self.replay_bus = ReplayBus(run.frames, lambda: self._t)
        super().__init__(cfg, CanNodes(cfg, CanBus(self.replay_bus, cfg.can.bitrate, lambda: self._t)))
        self._vision = deque(run.vision)
        self._operator = deque(run.operator)
        self._sent: dict = {}
        self.runtime: Runtime | None = None
        self.ticks = 0  # replayed ticks, each compared with its recorded one (if any)
        self.differing = 0  # of those, the ticks whose commands differ
        self.unreplayed = 0  # recorded ticks after the replayed loop ended
        self.differences: list[dict] = []
        self._loop_ended = False
        self._shutting_down = False
        self._t_next: float | None = None  # shutdown: the next instant, the bus's clock at the next poll

    def measured_state(self) -> RecordedTruthSource:
        """A `--truth --bus` run's state source: the states it recorded, tick by tick."""
        return RecordedTruthSource(self.run.states, self)

    def start(self, t: float) -> None:
        # The master's start-up SDO exchange, request by request from the recording.
        self.nodes.start(t, mode=Mode.CST, peer=lambda: None)

    def now(self) -> float:
        return self._t if self._t_next is None else self._t_next

    def _poll_nodes(self, t: float):
        if self._t_next is not None:
            self._t, self._t_next = self._t_next, None
        return self.nodes.poll(t)

    def vision_results(self, t: float) -> list:
        out = []
        while self._vision and self._vision[0][0] <= t:
            out.append(self._vision.popleft()[1])
        return out

    def send_joint(self, cmd: JointCommand) -> None:
        self._sent["joints"] = cmd
        super().send_joint(cmd)

    def send_valves(self, cmd: ValveCommand) -> None:
        self._sent["valves"] = cmd
        super().send_valves(cmd)

    def send_grippers(self, cmd: GripperCommand) -> None:
        self._sent["grippers"] = cmd
        super().send_grippers(cmd)

    def advance(self, t_next: float) -> None:
        if self._shutting_down:
            # After the recorded ticks, the drives' shutdown on the joint period. As on the mock,
            # the bus's clock moves at the next poll: frames sent before it keep this instant's.
            self._t_next = t_next
            return
        t = self._t
        self._compare(t)
        self._apply_operator(t)
        self._ticks.popleft()
        if not self._ticks:
            raise EndOfRecording(f"the recording's ticks end at t = {t:.3f} s")
        self._t = self._ticks[0]

    def finish(self) -> None:
        """The loop ended: its last tick (and the shutdown's commands) against the recording's;
        recorded ticks left over mean the replayed loop ended earlier."""
        self._loop_ended = True
        self._compare(self._t)
        left = len(self._recorded)
        if left:
            self.unreplayed = left
            self.differences.append({"t": self._t, "fields": {"ticks": {"recorded": self.ticks + left,
                                                                         "replayed": self.ticks}}})

    def _compare(self, t: float) -> None:
        rt = self.runtime
        mine = commands_payload(t, self._sent.get("joints"), rt.wrench if rt else None,
                                self._sent.get("valves"), self._sent.get("grippers"))
        self._sent = {}
        rec = self._recorded.popleft() if self._recorded else None
        self.ticks += 1
        if rec is not None and encode(mine) == encode(rec):
            return
        self.differing += 1
        if len(self.differences) < MAX_DIFFERENCES:
            fields = [k for k in mine if rec is None or mine.get(k) != rec.get(k)]
            self.differences.append({"t": t, "fields": {k: {"recorded": None if rec is None else rec.get(k),
                                                           "replayed": mine.get(k)} for k in fields}})

    def _apply_operator(self, t: float) -> None:
        """Operator commands act where they acted: asked at the end of the tick at t, as the
        run's tap asked them, with the recorded command's detail."""
        rt = self.runtime
        while self._operator and float(self._operator[0]["t"]) <= t:
            e = self._operator.popleft()
            what, d = e["reason"], dict(e.get("detail", {}))
            if what == "estop":
                rt.request_estop(d)
            elif what == "abort":
                rt.request_abort(d.get("note"), d)
            elif what == "start":
                rt.request_start(d)
            elif what == "target" and d.get("target") is not None:
                rt.request_set_target(d["target"], d)
            elif what == "fault_reset":
                rt.request_fault_reset(d.get("joint"), d)

    def close(self) -> None:
        """After a loop that ended, the drives' orderly shutdown as the recorded run made it (its
        frames follow the last tick; a recording without them has nothing pending), then the bus."""
        try:
            if self._loop_ended and self.replay_bus.report().tx_pending \
                    and any(d.started for d in self.nodes.drives.drives):
                self._shutting_down = True
                bringup.shutdown(self, peer=lambda: None)
        finally:
            self.nodes.close()
