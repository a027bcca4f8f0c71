"""What each fault of the matrix is and what the stack must do about it: the phases and
instants of injection, the expected trip reason and detection bound per kind (`expectations`),
the safe-state bound, and how long a row may run."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from testbed.config import TestbedConfig
from testbed.mission.scenario import FAULT_KINDS

# Mission phase (the result's `phases[].name`) -> the scenario's fault `phase` key.
PHASES = {"alignment": "P1", "acquisition": "P2", "task": "P3"}
# Seconds into the phase the fault starts. Alignment: 6 s, the base turning and translating
# (the instant tests/missions/test_faults.py validated); acquisition and task: 2 s, the approach under
# way and the carry just started (the grasp closes the acquisition phase).
AFTER = {"alignment": 6.0, "acquisition": 2.0, "task": 2.0}
# Phase starts (s, run clock) of the default mission, full stack, seed 1, measured once
# (alignment 0.05, acquisition 19.95, task 41.13; placed at 113.8 s). Only `max_time` uses them,
# with PHASE_MARGIN: a row whose phase starts later is reported "not injected", never wrong.
PHASE_START = {"alignment": 0.05, "acquisition": 19.95, "task": 41.13}
PHASE_MARGIN = 1.1
SCENARIO = "default"
SEED = 1
ESTOP_FRAME_PERIOD = 0.05  # s, the e-stop node's frame period (the DBC's ESTOP_STATE cycle)
TIME_EPS = 1e-9
DEMAND_WAIT_S = 20.0  # s a row of an on-demand fault runs past its injection for the first demand


@dataclass(frozen=True)
class Expectation:
    """How one fault kind is injected and what the stack must do about it."""

    params: dict
    # The first trip's reason (TripReason value), also the run's abort reason. None: a fault
    # the stack must ride through (refuse what is wrong, lose nothing, trip nothing).
    reason: str | None
    detect_bound_s: float  # detection after the injection (after its first demand: `on_demand`), at most
    injected_as: str
    note: str = ""  # a known gap, when the current stack does not detect the fault
    phase_params: Mapping[str, dict] = field(default_factory=dict)  # per phase, over `params`
    # A latent fault (a valve that does not open) has no effect, so nothing can show it, until
    # the mission asks for what failed: its detection is timed from that first demand.
    on_demand: bool = False

    def params_at(self, phase: str) -> dict:
        return dict(self.params) | dict(self.phase_params.get(phase, {}))


def expectations(cfg: TestbedConfig) -> dict[str, Expectation]:
    """The expected trip reason and detection bound of every fault kind (FAULT_KINDS order)."""
    tick = 1.0 / cfg.rates.joint_loop
    gyro = cfg.safety.stale_gyro + 3 * tick
    vision = cfg.safety.stale_vision + 0.05
    valve = 0.3  # 3 valve-status frames + a PWM period
    imu = [cfg.imu.can_id]
    # A valve that does not open shows it only while it is commanded open long enough to be
    # seen in 3 status frames: seconds, depending on the thrust the maneuver asks of it.
    closed = 3.0
    # The stuck-closed valve of each phase is one its maneuvers fire (default mission, seed 1,
    # full stack): FL_y turns the base in alignment (first >= 25 ms pulse 3.3 s after the
    # injection) and carries the first correction of the acquisition's station keeping (11.9 s
    # after); FL_x pushes the carry (task). FL_x itself is first fired in the task phase.
    closed_valve = {"alignment": {"valve": "FL_y"}, "acquisition": {"valve": "FL_y"}}
    table = {
        "estop": Expectation({}, "estop_hardware", ESTOP_FRAME_PERIOD + 2 * tick,
                             "e-stop node reports pressed"),
        "drive_fault": Expectation({"joint": "theta2"}, "drive_fault", 3 * tick, "EMCY + FAULT, theta2"),
        "drive_silent": Expectation({"joint": "theta1p"}, "stale_joints", 6 * tick,
                                    "drive theta1p sends nothing"),
        "imu_silent": Expectation({}, "stale_gyro", gyro, "no gyro frames"),
        "imu_self_test": Expectation({}, "stale_gyro", gyro, "gyro frames flagged self-test failed"),
        "camera_dark": Expectation({"duration": 1.0}, "stale_vision", vision, "black frames for 1 s"),
        "markers_occluded": Expectation({}, "stale_vision", vision, "every marker covered"),
        "bus_off": Expectation({"duration": 0.5}, "bus_off", 3 * tick, "master bus-off for 0.5 s"),
        "valve_stuck_open": Expectation({"valve": "FL_x"}, "valve_stuck", valve, "valve FL_x stays open"),
        "valve_stuck_closed": Expectation({"valve": "FL_x"}, "valve_stuck", closed,
                                          "a valve the phase fires stays closed", phase_params=closed_valve,
                                          on_demand=True),
        "valve_board_ignore": Expectation({}, "valve_stuck", closed,
                                          "valve board ignores commands (its watchdog closes them)"),
        "frame_drop": Expectation({"ids": imu, "count": 100}, "stale_gyro", gyro,
                                  "the next 100 gyro frames dropped (0.5 s)"),
        "frame_corrupt": Expectation({"how": "range", "ids": imu, "count": 100}, "stale_gyro", gyro,
                                     "the next 100 gyro frames out of range (0.5 s)"),
        "babble": Expectation({"load": 1.0, "duration": 2.0}, None, 0.0,
                              "a node fills every free bit of the bus with malformed frames for 2 s"),
        "overrun_storm": Expectation({"count": 60, "extra": 0.010}, "overrun",
                                     (cfg.safety.overrun_budget + 2) * tick, "60 ticks 10 ms late"),
    }
    return {k: table[k] for k in FAULT_KINDS}


def safe_bound(cfg: TestbedConfig, braking: bool) -> float:
    """Time (s) from detection to the safe state, at most: one tick, or the braking burn's cap."""
    from testbed.loop.safety import SafetySupervisor  # noqa: PLC0415  keeps `testbed --help` fast

    tick = 1.0 / cfg.rates.joint_loop
    return (SafetySupervisor(cfg).max_brake_time if braking else 0.0) + tick


def max_time(cfg: TestbedConfig, phase: str, kind: str | None = None) -> float:
    """Simulated seconds a row may run: its injection (with margin), the wait for the first
    demand of an on-demand fault, detection, brake, settle."""
    exp = expectations(cfg)
    worst_detect = max(e.detect_bound_s for e in exp.values())
    wait = DEMAND_WAIT_S if kind is not None and exp[kind].on_demand else 0.0
    settle = 1.0  # RunOptions.settle_after_end
    return (PHASE_MARGIN * PHASE_START[phase] + AFTER[phase] + wait + worst_detect + safe_bound(cfg, True)
            + settle + 1.0)


def demand_on_time(cfg: TestbedConfig) -> float:
    """The on-time (s) a command must exceed for the valve to be due open at all (ValveWatch:
    after the open delay and the inner slack, before the on-time's end less that slack): the
    first such command is a closed valve's first chance to show in a VALVE_STATUS frame."""
    from testbed.loop.can_io import ValveWatch  # noqa: PLC0415  keeps `testbed --help` fast

    w = ValveWatch(cfg)
    return w.open_delay + 2 * w.inner

