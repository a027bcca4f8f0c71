"""The controller's state in the mock's truth modes, recorded as the loop took it and replayed.

In `testbed sim --truth --bus` the controller's state is not estimated from what the
sensors sent: the joints come from the drives and the base rate from the IMU (both on the
CAN bus, recorded), but the base and object poses come from the mock's truth, which no
sensor saw. A closed-loop replay through the EKF cannot start from such a recording. So
the recording keeps every state the source gave the loop (channel `source/states`, one
testbed.state payload per call, log time = the tick), and the replay takes those as its
state source: drivers, supervisor, control law and safety stage run again on the recorded
frames and states, and their commands are compared tick by tick.

`testbed sim --truth` alone drives the mock by direct calls: no CAN frames, nothing for
the drivers to replay. Its recording is refused for a closed-loop replay, naming the mode
and what to use instead.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping

import numpy as np

from testbed.loop.interfaces import MeasuredState
from testbed.messages import RobotState, ValveCommand
from testbed.telemetry.payloads import state_payload

TRUTH_STATES = "source/states"  # recording only: the state the loop was given, at each call
SAME_TICK = 1e-7  # s: a log time (whole ns) and a tick time are the same instant within this


def is_truth_mode(options: Mapping) -> bool:
    """Whether a run's options (the recording's options_json) took its state from the mock's truth."""
    return options.get("estimator") == "truth"


def replay_refusal(options: Mapping, has_states: bool) -> str | None:
    """Why a run with these options cannot be replayed closed-loop, or None if it can."""
    if not is_truth_mode(options):
        return None
    if options.get("io") != "bus":
        return ("recorded by `testbed sim --truth` (the mock's devices by direct calls: no CAN frames for the "
                "drivers to replay); use `testbed replay --into-mock`, or record with --truth --bus or the "
                "full stack")
    if not has_states:
        return (f"recorded by `testbed sim --truth --bus` without its states ({TRUTH_STATES}: an older "
                "recording); use `testbed replay --into-mock`, or record it again")
    return None


class RecordingSource:
    """A state source whose every answer goes into the recording (`write(channel, payload,
    log_time)`); everything else is the source's own."""

    def __init__(self, source, write: Callable[[str, Mapping, float], None]):
        self._source = source
        self._write = write

    def sense(self, t: float) -> RobotState:
        s = self._source.sense(t)
        self._write(TRUTH_STATES, state_payload(s), t)
        return s

    @property
    def ready(self) -> bool:
        return self._source.ready

    @property
    def trusted(self) -> bool:
        return self._source.trusted

    def t_vision(self) -> float | None:
        return self._source.t_vision()

    def on_valves(self, cmd: ValveCommand) -> None:
        self._source.on_valves(cmd)

    def on_joint_torques(self, t: float, tau: np.ndarray) -> None:
        self._source.on_joint_torques(t, tau)

    def on_grasp(self, t: float, grasped: bool) -> None:
        self._source.on_grasp(t, grasped)


class RecordedTruthSource(MeasuredState):
    """The replay's state source for a `--truth --bus` run: at each call the state the run's
    source gave at that tick, in the recorded order, after the tick's CAN poll (the bus+truth
    state reads the drives and the IMU from it, so the drivers see the frames when they did)."""

    ready = True
    trusted = True

    def __init__(self, states: list[tuple[float, RobotState]], io):
        self._states = deque(states)
        self.io = io
        self._last: RobotState | None = None
        self.missing = 0  # calls at a tick the run never sensed at (the replay went elsewhere)

    def sense(self, t: float) -> RobotState:
        self.io.measurements(t)
        q = self._states
        while q and q[0][0] < t - SAME_TICK:
            q.popleft()  # the run sensed at a tick the replay skipped
        if q and q[0][0] <= t + SAME_TICK:
            self._last = q.popleft()[1]
        else:
            self.missing += 1
            if self._last is None:
                if not q:
                    raise ValueError("no recorded state to replay")
                self._last = q[0][1]
        return self._last

    def t_vision(self) -> float | None:
        # the truth modes' poses are always fresh: as of the state's own time
        return None if self._last is None else self._last.t


__all__ = ["SAME_TICK", "TRUTH_STATES", "RecordedTruthSource", "RecordingSource", "is_truth_mode",
           "replay_refusal"]
