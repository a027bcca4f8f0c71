"""The mission EKF on the mock testbed: accuracy, consistency, late vision, gating, faults.

A MockPlant with its imperfections on (Imperfections.default) is driven
open-loop by valve pulses and joint torques; the sensors are emulated from
it as the drives, the IMU and the camera would give them: encoders quantized
at 2π/(gear·counts), velocities at one count per second, torques in per
mille of the rated torque (250 Hz); the gyro at 200 Hz with white noise of
cfg.imu and a Gauss-Markov bias; vision at 60 fps synthesized from the truth
with the pipeline's typical covariances (base 0.03 mm / 0.003°, rod
0.04 mm / 0.015°, grip points from the same fit), delivered 25-50 ms after
capture. One short test renders real frames (MockCamera + VisionPipeline).
Each run is simulated once per seed (module cache) and replayed into
differently configured filters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import pytest
from scipy.stats import chi2

from testbed.config import JOINT_NAMES, default_config
from testbed.estimation.ekf import EkfTuning, MissionEKF
from testbed.estimation.ekf_models import BASE_POSE, OBJ_POSE, ValveSchedule, pose_from_points
from testbed.messages import (
    GripPointsObservation,
    GyroMeasurement,
    JointMeasurement,
    PoseObservation,
    ValveCommand,
)
from testbed.mocksim.imperfections import Imperfections
from testbed.mocksim.plant import MockPlant
from testbed.model.frames import body_to_table, rot, wrap
from testbed.model.geometry import RobotGeometry

CFG = default_config()
TICK = 1.0 / CFG.rates.estimator
MS = 0.001
BASE_SIGMA = (3e-5, math.radians(0.003))
OBJ_SIGMA = (4e-5, math.radians(0.015))
Q0 = np.array([1.9, 0.5, 1.2, -0.5, 0.3, -0.3, -0.2])  # arms apart, clear of the base
OBJ0 = np.array([0.7, 0.7, 0.2])


@dataclass
class Run:
    """Sensor streams of one simulated run, and the truth to score them."""

    seed: int
    ticks: list[float] = field(default_factory=list)
    joints: list[JointMeasurement] = field(default_factory=list)  # one per tick
    gyro: list[GyroMeasurement] = field(default_factory=list)
    valves: list[ValveCommand] = field(default_factory=list)
    vision: list[tuple[float, list]] = field(default_factory=list)  # (arrival, observations)
    truth: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    grasp_t: float | None = None


def _valve_plan(t: float) -> np.ndarray:
    """Open-loop valve pulses: accelerate, turn, brake; on-times (s) of the period at t."""
    on = np.zeros(8)
    k = round(t / 0.1)
    if 10 <= k < 16:
        on[[0, 4]] = 0.040  # FL_x, RL_x: +x
    elif 20 <= k < 24:
        on[[1, 3]] = 0.030  # FL_y, FR_y: −y
    elif 30 <= k < 33:
        on[[0, 6]] = 0.020  # FL_x and RR_x: a turn
    elif 60 <= k < 64:
        on[[2, 6]] = 0.050  # brake x
    elif 90 <= k < 93:
        on[[5, 7]] = 0.100  # full periods: back-to-back, +y
    return on


def _torques(t: float) -> np.ndarray:
    w = np.array([0.9, 1.3, 1.1, 0.7]) * 2 * math.pi * 0.5
    return np.array([0.04, 0.02, -0.04, 0.02]) * np.cos(w * t)


@lru_cache(maxsize=16)
def simulate(seed: int, duration: float = 12.0, latency: tuple[float, float] = (0.025, 0.05),
             vision_from: float = 0.0, grasp: bool = False) -> Run:
    cfg = CFG
    rng = np.random.default_rng(seed)
    plant = MockPlant(cfg, seed=seed, imperfections=Imperfections.default(seed, cfg))
    geo = RobotGeometry(cfg)
    if grasp:
        q0, obj0 = _grasp_configuration(geo)
    else:
        q0, obj0 = Q0, OBJ0
    plant.reset(q0, obj0)
    run = Run(seed)
    drives = [cfg.drive_for(j) for j in JOINT_NAMES]
    quantum = np.array([2 * math.pi / (d.gear_ratio * d.encoder_counts) for d in drives])
    rated = np.array([d.rated_torque for d in drives])
    sig_g = math.radians(cfg.imu.noise_density_deg) * math.sqrt(cfg.imu.rate)
    bias_sig = math.radians(cfg.imu.bias_instability_deg_h) / 3600
    bias = rng.normal(0, bias_sig)
    phi = math.exp(-1 / cfg.imu.rate / 100.0)
    n_ms = round(duration / MS)
    tick_ms, gyro_ms = round(TICK / MS), round(1 / cfg.imu.rate / MS)
    frame = 0
    G = np.zeros((4, 3))
    grip = np.asarray(cfg.object.gripping_points, float)
    for i in range(n_ms + 1):
        t = i * MS
        if i % 100 == 0 and not grasp:
            on = _valve_plan(t)
            plant.set_valve_command(t, on)
            run.valves.append(ValveCommand(t, on, 0.1))
        if i % tick_ms == 0:
            tau = _torques(t) if not grasp else np.zeros(4)
            plant.set_joint_torques(tau)
        tr = plant.truth()
        run.truth[round(t, 6)] = (tr.q.copy(), tr.qd.copy(), tr.object_pose.copy())
        if i % tick_ms == 0:
            th, om = plant.joint_state()
            meas_tau = np.round(tau / rated * 1000) * rated / 1000
            run.ticks.append(t)
            run.joints.append(JointMeasurement(t, np.round(th / quantum) * quantum,
                                               np.round(om / quantum) * quantum, meas_tau))
        if i % gyro_ms == 0:
            bias = phi * bias + bias_sig * math.sqrt(1 - phi ** 2) * rng.standard_normal()
            run.gyro.append(GyroMeasurement(t, plant.base_rate() + bias + sig_g * rng.standard_normal()))
        if t >= vision_from and i == round(frame / cfg.camera.fps / MS):
            pose_b = np.array([tr.q[5], tr.q[6], tr.q[4]])
            cb = np.diag([BASE_SIGMA[0] ** 2] * 2 + [BASE_SIGMA[1] ** 2])
            co = np.diag([OBJ_SIGMA[0] ** 2] * 2 + [OBJ_SIGMA[1] ** 2])
            zb = pose_b + rng.multivariate_normal(np.zeros(3), cb)
            zo = tr.object_pose + rng.multivariate_normal(np.zeros(3), co)
            for k, g in enumerate(grip):
                G[2 * k:2 * k + 2, :2] = np.eye(2)
                G[2 * k:2 * k + 2, 2] = rot(zo[2]) @ np.array([-g[1], g[0]])
            obs = [PoseObservation(t, "base", zb, cb, 4), PoseObservation(t, "object", zo, co, 2),
                   GripPointsObservation(t, body_to_table(zo, grip), rot(zo[2]) @ [0, 1],
                                         G @ co @ G.T)]
            arrival = t + rng.uniform(*latency)
            run.vision.append((arrival, obs))
        while round(frame / cfg.camera.fps / MS) <= i:
            frame += 1
        if grasp and t == 1.0:
            plant.set_gripper(0, True)
            plant.set_gripper(1, True)
        if grasp and run.grasp_t is None and all(plant.gripper_state()[1]):
            run.grasp_t = t
        if grasp and run.grasp_t is not None and i % 100 == 0:
            on = np.zeros(8)
            if 1.5 <= t < 2.5:
                on[[0, 4]] = 0.05
            elif 4.0 <= t < 4.3:
                on[[0, 6]] = 0.05
            plant.set_valve_command(t, on)
            run.valves.append(ValveCommand(t, on, 0.1))
        plant.step(MS)
    return run


def _grasp_configuration(geo: RobotGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Base at the origin, the end-effectors on the gripping points, links 2 along n_o."""
    p = geo.params
    grip = np.asarray(CFG.object.gripping_points, float)
    half = 0.5 * (grip[1, 0] - grip[0, 0])
    dx = p.w / 2 - half  # O to grip point 1 along e_x
    dy = math.sqrt(p.l1 ** 2 - dx ** 2)
    a1 = math.atan2(dy, dx)
    q = np.array([a1, math.pi / 2 - a1, math.pi - a1, a1 - math.pi / 2, 0.0, 0.0, 0.0])
    y_grip = dy + p.l2
    obj = np.array([p.w / 2, y_grip - grip[0, 1], 0.0])
    return q, obj


def replay(run: Run, ekf: MissionEKF, *, at_arrival: bool = False, corrupt=None,
           until: float | None = None, on_tick=None) -> dict[str, np.ndarray]:
    """Feed a run to a filter tick by tick; returns errors and covariances over time."""
    vis = sorted(run.vision, key=lambda v: v[0])
    vi = gi = ci = 0
    rows = {"t": [], "err": [], "P": [], "obj_err": [], "Po": [], "grip_err": []}
    geo = RobotGeometry(CFG)
    for k, t in enumerate(run.ticks):
        if until is not None and t > until:
            break
        while ci < len(run.valves) and run.valves[ci].t <= t + 1e-9:
            ekf.apply_valve_command(run.valves[ci])
            ci += 1
        ekf.predict(t)
        ekf.update_joints(run.joints[k])
        while gi < len(run.gyro) and run.gyro[gi].t <= t + 1e-9:
            ekf.update_gyro(run.gyro[gi])
            gi += 1
        while vi < len(vis) and vis[vi][0] <= t + 1e-9:
            for o in vis[vi][1]:
                if corrupt is not None:
                    o = corrupt(o)
                    if o is None:
                        continue
                if at_arrival:
                    o = replace(o, t=t)
                ekf.update_vision(o)
            vi += 1
        if on_tick is not None:
            on_tick(t, ekf)
        if ekf.initialized:
            q, _, op = run.truth[round(t, 6)]
            x, P = ekf.x, ekf.covariance()
            e = x[BASE_POSE] - np.array([q[5], q[6], q[4]])
            e[2] = wrap(e[2])
            eo = x[OBJ_POSE] - op
            eo[2] = wrap(eo[2])
            rows["t"].append(t)
            rows["err"].append(e)
            rows["P"].append(P[np.ix_(BASE_POSE, BASE_POSE)])
            rows["obj_err"].append(eo)
            rows["Po"].append(P[np.ix_(OBJ_POSE, OBJ_POSE)])
            ge = geo.grip_points(x[OBJ_POSE]) - geo.grip_points(op)
            rows["grip_err"].append(np.linalg.norm(ge, axis=1))
    return {k: np.array(v) for k, v in rows.items()}


def nees(err: np.ndarray, P: np.ndarray) -> np.ndarray:
    return np.einsum("ni,nij,nj->n", err, np.linalg.inv(P), err)
