"""The safety stage's trip conditions, by source (docs/architecture.md §7).

- the operator and the e-stop chain: cmd/estop; the chain's frame pressed, or stale;
- timing: the last VALID joints older than `safety.stale_joints_cycles` joint-loop periods,
  gyro older than `safety.stale_gyro`, vision older than `safety.stale_vision`; more
  overruns in a row than `safety.overrun_budget`;
- the devices: a drive fault, a lost heartbeat, bus-off, a valve stuck open;
- the estimate: untrusted while the base moves or base actuation is proposed; else its
  state: speed > `limits.base_speed` or rate > `limits.base_rate_deg`; the geofence (any
  robot point beyond the fence minus the stopping distance: `BaseEnvelope`); the C2 joint
  bounds;
- the mission: the monitor's clearance below the boundary layer before the grasp; a
  non-monotone approach.

`holding(t, inputs, moving_cmd)` returns every condition that holds, with its detail, in
that order (the first new one names the stop).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from testbed.config import TestbedConfig
from testbed.loop.safety_envelope import BaseEnvelope
from testbed.loop.safety_records import TIME_EPS, SafetyInputs, TripReason
from testbed.messages import RobotState

Conditions = dict[TripReason, dict]


class TripConditions:
    """The trip conditions on one step's inputs; remembers the last valid sensor samples and
    whether the last trusted estimate showed the base moving."""

    def __init__(self, cfg: TestbedConfig, envelope: BaseEnvelope):
        s, lim = cfg.safety, cfg.limits
        self.env = envelope
        self.joint_period = 1.0 / cfg.rates.joint_loop
        self.stale_limits = {
            "joints": s.stale_joints_cycles * self.joint_period,
            "gyro": s.stale_gyro,
            "vision": s.stale_vision,
        }
        self.overrun_budget = s.overrun_budget
        self.speed_limit = lim.base_speed
        self.rate_limit = math.radians(lim.base_rate_deg)
        self.stop_speed, self.stop_rate = s.stop_speed, math.radians(s.stop_rate_deg)
        self.layer_default = cfg.control.boundary_layer
        self._last_valid: dict[str, float | None] = {"joints": None, "gyro": None, "vision": None}
        self.moving = False  # the last trusted estimate showed base motion

    # -- what the conditions remember ---------------------------------------------------
    def note_sensors(self, inp: SafetyInputs) -> None:
        for name, tm, ok in (("joints", inp.t_joints, inp.joints_valid),
                             ("gyro", inp.t_gyro, inp.gyro_valid),
                             ("vision", inp.t_vision, True)):
            last = self._last_valid[name]
            if tm is not None and ok and (last is None or tm > last):
                self._last_valid[name] = tm

    def note_motion(self, inp: SafetyInputs) -> None:
        if inp.estimate_trusted and inp.state is not None:
            speed = self.env.centroid_speed(inp.state)
            self.moving = bool(speed > self.stop_speed or abs(inp.state.qd[4]) > self.stop_rate)

    def sensor_ages(self, t: float) -> dict[str, float]:
        """Age (s) of the last valid joints, gyro and vision sample as the stale checks see
        them (inf: none yet); a flagged or invalid sample does not make a sensor younger."""
        return {k: (math.inf if v is None else t - v) for k, v in self._last_valid.items()}

    # -- the conditions -------------------------------------------------------------------
    def holding(self, t: float, inp: SafetyInputs, moving_cmd: bool) -> Conditions:
        """Every trip condition that holds now, with its detail; `moving_cmd`: base actuation
        is proposed (it needs a trusted estimate)."""
        out = self._operator(inp)
        out.update(self._stale(t))
        out.update(self._devices(inp))
        if inp.overruns_in_row > self.overrun_budget:
            out[TripReason.OVERRUN] = {"in_row": inp.overruns_in_row, "total": inp.overruns_total,
                                       "budget": self.overrun_budget}
        if not inp.estimate_trusted:
            if moving_cmd or self.moving:
                out[TripReason.ESTIMATOR] = {"trusted": False, "proposed_actuation": moving_cmd,
                                             "was_moving": self.moving}
        elif inp.state is not None:
            out.update(self._state(inp.state, inp))
        out.update(self._mission(inp))
        return out

    @staticmethod
    def _operator(inp: SafetyInputs) -> Conditions:
        out: Conditions = {}
        if inp.estop_operator:
            out[TripReason.ESTOP_OPERATOR] = {"source": "operator"}
        if inp.estop_hardware or inp.estop_hardware_stale:
            out[TripReason.ESTOP_HARDWARE] = {"pressed": inp.estop_hardware,
                                             "stale": inp.estop_hardware_stale}
        return out

    def _stale(self, t: float) -> Conditions:
        out: Conditions = {}
        ages = self.sensor_ages(t)
        for name, reason in (("joints", TripReason.STALE_JOINTS), ("gyro", TripReason.STALE_GYRO),
                             ("vision", TripReason.STALE_VISION)):
            if ages[name] > self.stale_limits[name] + TIME_EPS:
                age = ages[name]
                d = {"sensor": name, "age_s": age if math.isfinite(age) else None,
                     "never_seen": not math.isfinite(age), "limit_s": self.stale_limits[name]}
                if name == "joints" and math.isfinite(age):
                    d["cycles"] = age / self.joint_period
                out[reason] = d
        return out

    @staticmethod
    def _devices(inp: SafetyInputs) -> Conditions:
        out: Conditions = {}
        if inp.drive_faults:
            out[TripReason.DRIVE_FAULT] = {"faults": dict(inp.drive_faults)}
        if inp.heartbeat_lost:
            out[TripReason.HEARTBEAT_LOST] = {"nodes": list(inp.heartbeat_lost)}
        if inp.bus_off:
            out[TripReason.BUS_OFF] = {"error_passive": inp.error_passive}
        if inp.valves_stuck:
            out[TripReason.VALVE_STUCK] = {"valves": list(inp.valves_stuck)}
        return out

    def _state(self, st: RobotState, inp: SafetyInputs) -> Conditions:
        out: Conditions = {}
        env = self.env
        speed, rate = env.centroid_speed(st), float(st.qd[4])
        grasped = inp.grasped or st.grasped
        if speed > self.speed_limit or abs(rate) > self.rate_limit:
            out[TripReason.SPEED_LIMIT] = {"speed_mps": speed, "rate_rad_s": rate,
                                           "speed_limit_mps": self.speed_limit,
                                           "rate_limit_rad_s": self.rate_limit}
        d_stop = env.stopping_distance(speed, grasped)
        lim = env.fence - d_stop
        if not env.surely_inside(st, grasped, lim):
            self._fence(out, st, grasped, lim, d_stop, speed)
        q = np.asarray(st.q, float)
        if not env.arms_admissible(q):
            out[TripReason.JOINT_LIMIT] = {"joints_rad": q[:4].tolist(),
                                           "problems": env.c2.problems(q[:4])}
        return out

    def _fence(self, out: Conditions, st: RobotState, grasped: bool, lim: np.ndarray,
               d_stop: float, speed: float) -> None:
        """The geofence on the robot's points, where the reach disks could cross it."""
        pts = self.env.robot_points(st if st.grasped == grasped else replace(st, grasped=grasped))
        excess = np.abs(pts) - lim
        if (excess > 0.0).any():
            i = int(np.argmax(excess.max(axis=1)))
            out[TripReason.GEOFENCE] = {"point": pts[i].tolist(), "limit_m": lim.tolist(),
                                        "stopping_distance_m": d_stop, "speed_mps": speed,
                                        "excess_m": float(excess.max())}

    def _mission(self, inp: SafetyInputs) -> Conditions:
        out: Conditions = {}
        if not inp.grasped and inp.clearance is not None:
            layer = self.layer_default if inp.boundary_layer is None else inp.boundary_layer
            if inp.clearance < layer:
                out[TripReason.CLEARANCE] = {"clearance_m": inp.clearance, "layer_m": layer,
                                             "phase": inp.phase}
        if inp.approach_monotone is False:
            out[TripReason.NON_MONOTONE] = {"phase": inp.phase}
        return out
