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

import copy
import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import pytest
from scipy.stats import chi2

from testbed.config import JOINT_NAMES, default_config
from testbed.estimation.ekf import EkfTuning, MissionEKF
from testbed.estimation.ekf_aid_sources import edge_floor
from testbed.estimation.ekf_fuse import Measurement
from testbed.estimation.ekf_gating import Supervision
from testbed.estimation.ekf_models import BASE_POSE, OBJ_POSE, ValveSchedule, pose_from_points
from testbed.estimation.vision import VisionPipeline, fit_rigid, square_corners
from testbed.messages import (
    GripPointsObservation,
    GyroMeasurement,
    JointMeasurement,
    PoseObservation,
    ValveCommand,
)
from testbed.mocksim.camera import MockCamera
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
def simulate(seed: int, duration: float = 10.0, latency: tuple[float, float] = (0.025, 0.05),
             grasp: bool = False, camera: bool = False) -> Run:
    """One open-loop run of the mock and its sensor streams. `camera`: vision from rendered
    frames through the real pipeline (slow) instead of synthesized from the truth."""
    cfg = CFG
    rng = np.random.default_rng(seed)
    if camera:
        cam = MockCamera(cfg, seed=seed)
        pipe = VisionPipeline(cfg)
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
        if camera and i == round(frame / cfg.camera.fps / MS):
            f = cam.render(t, tr.q, tr.object_pose, tr.qd, tr.object_vel)
            obs = [] if f is None else pipe.process(f).observations
            if obs:
                run.vision.append((t + cfg.camera.latency, obs))
        elif i == round(frame / cfg.camera.fps / MS):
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
            # A pipeline delivers in capture order, each frame 25-50 ms after its capture.
            arrival = max(t + rng.uniform(*latency), run.vision[-1][0] if run.vision else 0.0)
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
            frame = [corrupt(o) for o in vis[vi][1]] if corrupt is not None else vis[vi][1]
            frame = [replace(o, t=t) if at_arrival else o for o in frame if o is not None]
            ekf.update_vision(frame)  # a frame's observations together, as the pipeline gives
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


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def _grasp_hook(run: Run, release: float | None = None):
    def hook(t: float, ekf: MissionEKF) -> None:
        if run.grasp_t is not None and t >= run.grasp_t and not ekf.grasped and \
                (release is None or t < release):
            ekf.set_grasped(t, True)
        if release is not None and t >= release and ekf.grasped:
            ekf.set_grasped(t, False)
    return hook


# -- process-model pieces -------------------------------------------------------
def test_valve_schedule_applies_delays_and_keeps_full_periods_open():
    vs = ValveSchedule(CFG)
    od, cd = CFG.thrusters.open_delay, CFG.thrusters.close_delay
    on = np.zeros(8)
    on[0], on[1], on[2] = 0.040, 0.100, 0.0005  # a pulse, a full period, one too short to open
    vs.command(ValveCommand(0.0, on, 0.1))
    on2 = np.zeros(8)
    on2[1] = 0.100  # valve 1 stays on: no edge at 0.1 s, so no delay either
    vs.command(ValveCommand(0.1, on2, 0.1))
    vs.command(ValveCommand(0.2, np.zeros(8), 0.1))
    total = vs.open_time(0.0, 0.5)
    assert total[0] == pytest.approx(0.040 + cd - od, abs=1e-12)
    assert total[1] == pytest.approx(0.200 + cd - od, abs=1e-12)
    assert total[2] == 0.0
    assert np.all(total[3:] == 0.0)
    # Split into ticks, the open time adds up to the same.
    ticks = sum(vs.open_time(k * TICK, (k + 1) * TICK) for k in range(round(0.5 / TICK)))
    np.testing.assert_allclose(ticks, total, atol=1e-12)
    assert vs.open_time(0.0, od)[0] == 0.0  # nothing before the valve opens


def test_valve_command_with_wrong_shape_is_a_clear_error():
    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    with pytest.raises(ValueError, match=r"on_times: expected shape \(8,\), got \(3,\)"):
        ekf.apply_valve_command(ValveCommand(0.0, np.zeros(3), 0.1))
    with pytest.raises(ValueError, match="on_times: must be finite and >= 0 s"):
        ekf.apply_valve_command(ValveCommand(0.0, -np.ones(8), 0.1))


def test_grip_points_map_back_to_the_pose_fit_exactly():
    rng = np.random.default_rng(3)
    grip = np.asarray(CFG.object.gripping_points, float)
    for _ in range(20):
        pose = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi)])
        L = rng.normal(size=(3, 3)) * 1e-4
        cov = L @ L.T + np.eye(3) * 1e-12
        G = np.zeros((4, 3))
        for k, g in enumerate(grip):
            G[2 * k:2 * k + 2, :2] = np.eye(2)
            G[2 * k:2 * k + 2, 2] = rot(pose[2]) @ np.array([-g[1], g[0]])
        p, c = pose_from_points(body_to_table(pose, grip), grip, G @ cov @ G.T)
        np.testing.assert_allclose(p[:2], pose[:2], atol=1e-12)
        assert wrap(p[2] - pose[2]) == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(c, cov, rtol=1e-9, atol=1e-20)


def test_bad_inputs_are_clear_errors():
    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    with pytest.raises(ValueError, match="predict: t must be finite"):
        ekf.predict(math.nan)
    with pytest.raises(ValueError, match="PoseObservation.body must be 'base' or 'object', got 'table'"):
        ekf.update_vision(PoseObservation(0.0, "table", np.zeros(3), np.eye(3)))
    with pytest.raises(TypeError, match="expected a PoseObservation or GripPointsObservation"):
        ekf.update_vision(GyroMeasurement(0.0, 0.1))
    with pytest.raises(ValueError, match="set_joint_torques: tau must be 4 finite numbers"):
        ekf.set_joint_torques(0.0, np.zeros(3))


def test_a_base_view_with_a_malformed_covariance_is_dropped():
    """A remote vision node's message can hold anything: a covariance that is not 3×3 is
    counted as dropped (it used to be broadcast against the 3×3 vision floor, or raise)."""
    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    replay(simulate(1), ekf, until=1.0)
    assert ekf.initialized
    for cov in (np.eye(2), np.ones(3), 1e-8):
        before = ekf.health().dropped["vision_base"]
        assert ekf.update_vision(PoseObservation(ekf.t, "base", ekf.x[BASE_POSE], cov, 4)) is False
        assert ekf.health().dropped["vision_base"] == before + 1


# -- accuracy and consistency ---------------------------------------------------
SEEDS = (1, 2, 3, 4)


# The synthetic runs here have white vision noise of exactly its covariance, an exact model and
# a rigid grasp: the filter's allowances for the rendered camera, a ±10 % model and a settling
# grasp are off, so consistency is tested against the noise the data really have.
SYNTHETIC = EkfTuning(vision_marker_floor=0.0, vision_angle_floor=0.0, grasp_sigma=2e-4, grasp_angle_sigma=0.0,
                      model_uncertainty=0.0)


@lru_cache(maxsize=8)
def reference(seed: int) -> tuple[Run, MissionEKF, dict]:
    """The filter on one seed's synthetic run (cached: several tests score it)."""
    run = simulate(seed)
    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    return run, ekf, replay(run, ekf)


def test_accuracy_and_consistency_over_seeds():
    """Errors far inside the issue's limits; average NEES and NIS inside their 95 % bounds."""
    results = [reference(s) for s in SEEDS]
    _accuracy(results)
    _nees_bounds(results)
    _nis_bounds(results)


def _accuracy(results):
    for run, ekf, r in results:
        h = ekf.health()
        assert h.initialized and not h.diverged, (run.seed, h.reason)
        m = r["t"] > 0.5
        e = r["err"][m]
        pos = math.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1)))
        att = _rms(e[:, 2])
        grip = _rms(r["grip_err"][m])
        assert pos <= 1e-3 and att <= math.radians(0.1) and grip <= 1e-3, (run.seed, pos, att, grip)
        # Far better than required: the figures the report quotes.
        assert pos < 1e-4 and grip < 1e-4


def _nees_bounds(results):
    n = len(results)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    for key, cov in (("err", "P"), ("obj_err", "Po")):
        per_run = []
        for _, _, r in results:
            t = r["t"]
            pick = [int(np.argmin(np.abs(t - tk))) for tk in np.arange(1.0, 10.0, 0.2)]
            per_run.append(nees(r[key][pick], r[cov][pick]))
        avg = np.mean(per_run, axis=0)  # average NEES over the runs, per instant
        inside = np.mean((avg >= lo) & (avg <= hi))
        assert inside >= 0.9, (key, inside, avg.round(2).tolist())
        assert lo <= avg.mean() <= hi, (key, avg.mean())


def _nis_bounds(results):
    for sensor in ("vision_base", "vision_object", "gyro"):
        count = sum(ekf.health().accepted[sensor] for _, ekf, _ in results)
        total = sum(ekf.health().nis_mean[sensor] * ekf.health().accepted[sensor]
                    for _, ekf, _ in results)
        dof = results[0][1].health().nis_dof[sensor]
        lo, hi = chi2.ppf([0.025, 0.975], count * dof) / count
        assert lo <= total / count <= hi, (sensor, total / count, lo, hi)


# -- late vision ------------------------------------------------------------------
def test_late_vision_fused_at_capture_time_beats_fusing_it_on_arrival():
    run, ekf, r = reference(1)
    late = MissionEKF(CFG, tuning=replace(SYNTHETIC, max_consecutive_rejects=()))
    r2 = replay(run, late, at_arrival=True)
    m, m2 = r["t"] > 0.5, r2["t"] > 0.5
    at_capture = math.sqrt(np.mean(np.sum(r["err"][m][:, :2] ** 2, axis=1)))
    at_arrival = math.sqrt(np.mean(np.sum(r2["err"][m2][:, :2] ** 2, axis=1)))
    assert at_arrival > 3 * at_capture, (at_capture, at_arrival)
    h = late.health()
    assert h.nis_mean["vision_base"] > 2 * ekf.health().nis_mean["vision_base"]


# -- supervision ------------------------------------------------------------------
def test_a_selection_h_updates_exactly_as_the_dense_product():
    """Encoders and a vision pose at the estimate's own time read state entries directly:
    the update by columns and rows of P (Measurement.rows) gives the dense H's numbers."""
    run = simulate(1, duration=3.0)
    ekf = MissionEKF(CFG)
    replay(run, ekf, until=2.0)
    R, rows, model = ekf.encoders._every
    x = ekf.x
    z_j = x[rows] + 2e-6  # innovations within the gates that move the estimate
    z_b = x[BASE_POSE] + np.array([1e-5, -1e-5, 1e-5])
    base = ekf.base_vision.measurement(ekf, PoseObservation(ekf.t, "base", z_b, np.eye(3) * 1e-9, 4))
    out = []
    for sel in (True, False):
        e = copy.deepcopy(ekf)
        joints = Measurement("joints", z_j, R, model, (), rows if sel else None)
        pose = replace(base, rows=base.rows if sel else None)
        assert e.fuse(e.t, [joints]) == [True] and e.fuse(e.t, [pose]) == [True]
        out.append((e.x, e.covariance(), e.history.A))
    assert np.max(np.abs(out[0][0] - x)) > 1e-7  # the updates did something
    for a, b in zip(*out, strict=True):
        assert np.array_equal(a, b)


def test_nis_statistics_are_over_the_gated_updates_alone():
    """The initializing fix counts as the vision's first accepted update but has no
    innovation: the mean NIS and its dof are over the updates the gate passed."""
    sup = Supervision(EkfTuning())
    sup.initialized_at(0.0)
    sup.accepted("vision_base", 2.5, 3, 0.1)
    h = sup.report(0.1, True, 0)
    assert h.accepted["vision_base"] == 2
    assert h.nis_mean["vision_base"] == 2.5 and h.nis_dof["vision_base"] == 3.0
    _, ekf, _ = reference(1)  # a whole run: every vision update is a 3-dof pose
    assert ekf.health().nis_dof["vision_base"] == 3.0 == ekf.health().nis_dof["vision_object"]


def test_chi2_gate_rejects_an_outlier():
    run = simulate(1)
    hit = {}

    def corrupt(o):
        if isinstance(o, PoseObservation) and o.body == "base" and abs(o.t - 5.0) < 0.008 \
                and not hit:
            hit["t"] = o.t
            return replace(o, pose=o.pose + np.array([0.003, 0.0, 0.0]))  # 3 mm off
        return o

    counts = []
    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    r = replay(run, ekf, corrupt=corrupt, until=5.5,
               on_tick=lambda t, e: counts.append((t, e.health().rejected["vision_base"])))
    h = ekf.health()
    assert hit and not h.diverged
    arrival = next(a for a, obs in run.vision if obs[0].t == hit["t"])
    before = [c for t, c in counts if t < arrival - 1e-9][-1]
    after = [c for t, c in counts if t >= arrival - 1e-9][0]
    assert after == before + 1  # exactly that observation was rejected
    near = np.abs(r["t"] - hit["t"]) < 0.2
    assert np.abs(r["err"][near][:, 0]).max() < 2e-4  # and it left no mark on the estimate


def test_persistent_vision_corruption_is_detected_as_divergence():
    run = simulate(1)

    def corrupt(o):
        if isinstance(o, PoseObservation) and o.body == "base" and o.t >= 4.0:
            return replace(o, pose=o.pose + np.array([0.0, 0.002, 0.0]))  # a 2 mm bias
        return o

    seen = {}

    def on_tick(t, ekf):
        if ekf.diverged and "t" not in seen:
            seen["t"] = t

    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    replay(run, ekf, corrupt=corrupt, until=5.0, on_tick=on_tick)
    h = ekf.health()
    assert h.diverged
    assert h.reason == "vision_base: 12 consecutive updates rejected by the χ² gate"
    assert 4.0 < seen["t"] < 4.0 + 0.3


def test_a_rod_that_jumps_is_reacquired_not_a_divergence():
    """The free rod seen 3 mm away from t = 4 s on (nudged): its estimate restarts from vision
    after a run of gated frames, the base stays trusted."""
    run = simulate(1)
    shift = np.array([0.003, 0.0])

    def corrupt(o):
        if o.t < 4.0:
            return o
        if isinstance(o, PoseObservation) and o.body == "object":
            return replace(o, pose=o.pose + np.array([*shift, 0.0]))
        if isinstance(o, GripPointsObservation):
            return replace(o, points=o.points + shift)
        return o

    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    rows = replay(run, ekf, corrupt=corrupt, until=6.0)
    h = ekf.health()
    assert not h.diverged, h.reason
    assert h.object_reacquired == 1
    late = rows["t"] > 5.0
    assert np.all(np.abs(rows["obj_err"][late][:, 0] - shift[0]) < 3e-4)
    assert _rms(np.linalg.norm(rows["err"][late][:, :2], axis=1)) < 2e-4


def test_covariance_blow_up_without_vision_is_detected():
    run = simulate(1)
    tuning = replace(SYNTHETIC, max_position_std=1e-4)  # 0.1 mm, so the test needs only a few seconds
    ekf = MissionEKF(CFG, tuning=tuning)
    replay(run, ekf, corrupt=lambda o: None if o.t > 2.0 else o, until=6.0)
    h = ekf.health()
    assert h.diverged and h.reason.startswith("covariance: base position std")
    assert h.reason.endswith("exceeds 0.1 mm")
    assert h.last_update["vision_base"] <= 2.0


def test_initialization_waits_for_a_consistent_fix():
    run = simulate(1)

    def corrupt(o):
        if o.t < 0.3 and not (isinstance(o, PoseObservation) and o.body == "base"):
            return None  # base only: no fix
        if 0.3 <= o.t < 0.5 and isinstance(o, PoseObservation) and o.body == "object":
            k = round(o.t * CFG.camera.fps)
            return replace(o, pose=o.pose + np.array([0.05 * (-1) ** k, 0.0, 0.0]))  # jumps
        return o

    first = {}

    def on_tick(t, ekf):
        if ekf.initialized and "t" not in first:
            first["t"] = t
            first["health"] = ekf.health()

    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    r = replay(run, ekf, corrupt=corrupt, until=2.0, on_tick=on_tick)
    assert 0.5 < first["t"] < 0.6  # two good frames after the jumps stop, plus latency
    assert first["health"].accepted["vision_object"] >= 1
    assert np.abs(r["err"][0, :2]).max() < 2e-4 and np.abs(r["obj_err"][0, :2]).max() < 1e-3
    assert not ekf.diverged


def test_nothing_is_fused_before_initialization():
    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    run = simulate(1)
    ekf.predict(0.1)
    assert not ekf.update_joints(run.joints[25])
    assert not ekf.update_gyro(run.gyro[20])
    h = ekf.health()
    assert not h.initialized and h.dropped["joints"] == 1 and h.dropped["gyro"] == 1
    assert ekf.state().source == "ekf"


# -- grasp --------------------------------------------------------------------------
def test_grasp_makes_the_object_ride_on_the_base():
    run = simulate(7, 6.0, grasp=True)
    assert run.grasp_t is not None
    release = 5.0
    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    offsets = []

    def on_tick(t, e):
        _grasp_hook(run, release)(t, e)
        if e.grasped:
            x = e.x
            d = rot(x[4]).T @ (x[17:19] - x[5:7])
            offsets.append([*d, wrap(x[19] - x[4])])

    r = replay(run, ekf, on_tick=on_tick)
    h = ekf.health()
    assert not h.diverged, h.reason
    assert h.rejected["vision_object"] == 0 and h.rejected["vision_base"] == 0
    assert 1.0 < h.nis_mean["vision_object"] < 4.0  # < 3: the grasp compliance allowed for
    offsets = np.array(offsets)
    assert np.ptp(offsets, axis=0).max() < 1e-9  # the rod stays where it was grasped
    att = (r["t"] > run.grasp_t) & (r["t"] < release)
    moved = np.linalg.norm(run.truth[4.9][0][5:7] - run.truth[round(run.grasp_t, 6)][0][5:7])
    assert moved > 0.01  # the composite was pushed around
    assert np.abs(r["grip_err"][att]).max() < 1e-3
    assert _rms(r["grip_err"][att]) < 2e-4
    assert not ekf.grasped and ekf.state().grasped is False


def test_a_held_rod_locks_the_joints_against_the_drives_squeeze():
    """Both grippers on the rod close a chain through the base: the drives' torques against
    a grasp misfit are internal to it. A Monte Carlo run held 0.06-0.12 N m for a minute; as free
    joints they were predicted at 2°/s within 8 ms of an encoder sample, above the carry's
    1°/s settle tolerance, and the carry timed out. Free arms do accelerate under the same
    torques."""
    run = simulate(7, 3.0, grasp=True)
    squeeze = np.array([-0.12, -0.055, -0.12, -0.06])
    rates = {}
    for held in (True, False):
        ekf = MissionEKF(CFG, tuning=SYNTHETIC)
        replay(run, ekf, on_tick=_grasp_hook(run) if held else None)
        assert ekf.grasped is held
        t = ekf.t
        ekf.set_joint_torques(t, squeeze)
        qd0 = ekf.x[7:11].copy()
        ekf.predict(t + 0.008)
        rates[held] = np.abs(ekf.state().qd[:4] - qd0).max()
    assert rates[True] < 1e-9
    assert rates[False] > math.radians(1.0)


# -- end to end: rendered frames through the real pipeline -----------------------
def test_end_to_end_with_rendered_frames():
    """One second of frames rendered by MockCamera and measured by VisionPipeline."""
    run = simulate(11, 1.0, camera=True)
    assert len(run.vision) > 50
    ekf = MissionEKF(CFG, tuning=SYNTHETIC)
    r = replay(run, ekf)
    h = ekf.health()
    assert h.initialized and not h.diverged, h.reason
    assert h.accepted["vision_base"] > 40 and h.accepted["vision_object"] > 40
    m = r["t"] > r["t"][0] + 0.1
    e = r["err"][m]
    assert math.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))) <= 1e-3
    assert _rms(e[:, 2]) <= math.radians(0.1)
    assert _rms(r["grip_err"][m]) <= 1e-3


def test_a_rod_in_the_jaws_coasts_with_the_contact_noise():
    """Grippers around the free rod: its pose uncertainty grows as the contact PSD says."""
    run = simulate(1)
    grown = {}
    for contact in (False, True):
        ekf = MissionEKF(CFG, tuning=SYNTHETIC)
        replay(run, ekf, until=2.0)
        assert ekf.initialized and not ekf.grasped
        ekf.set_object_contact(contact)
        var0 = np.diag(ekf.covariance())[OBJ_POSE].copy()
        ekf.predict(ekf.t + 1.0)
        grown[contact] = np.diag(ekf.covariance())[OBJ_POSE] - var0
    tn = SYNTHETIC
    # A random walk in acceleration: variance grows by psd·t³/3 (plus the velocity term's share).
    assert grown[True][0] >= tn.object_contact_accel_psd / 3.0 * 0.99
    assert grown[True][2] >= tn.object_contact_alpha_psd / 3.0 * 0.99
    assert grown[False][0] < tn.object_contact_accel_psd / 3.0 * 0.2


def test_a_view_of_the_rod_beside_an_arm_is_fused_with_the_armedge_floor():
    """An arm beside the rod: its views still correct the rod, with the arm-edge floor added.

    A view 0.4 mm off (the corner pull the mock shows there) is accepted either way; the
    correction is the scalar Kalman gain P/(P + R), with R the view's covariance plus, in
    contact, arm_edge_sigma²/n: a smaller step than the same view gets in the open.
    """
    run = simulate(1)
    tn = SYNTHETIC
    step, expected = {}, {}
    for contact in (False, True):
        ekf = MissionEKF(CFG, tuning=tn)
        replay(run, ekf, until=2.0)
        ekf.set_object_contact(contact)
        x0 = ekf.x[OBJ_POSE].copy()
        cov = np.diag([1e-8, 1e-8, 1e-6])
        # Only x is observed off: y and θ as estimated, so the step is x's own gain (the
        # rod's states are nearly independent of the robot's before the grasp).
        obs = PoseObservation(ekf.t, "object", x0 + [4e-4, 0.0, 0.0], cov, 2)
        assert ekf.update_vision(obs)
        step[contact] = ekf.x[OBJ_POSE][0] - x0[0]
    ekf = MissionEKF(CFG, tuning=tn)
    replay(run, ekf, until=2.0)
    P = ekf.covariance()[OBJ_POSE[0], OBJ_POSE[0]]
    for contact in (False, True):
        R = 1e-8 + (tn.arm_edge_sigma ** 2 / 2 if contact else 0.0)
        expected[contact] = 4e-4 * P / (P + R)
        assert step[contact] == pytest.approx(expected[contact], rel=0.05)
    assert step[True] < 0.5 * step[False]


def _one_marker_fit(heading_error: float = 0.0):
    """The rod (at the origin, heading 0) seen through one of its markers alone, with 0.1 mm
    corner noise, the marker's corners turned about its centre by `heading_error`."""
    m = CFG.markers_on("object")[0]
    model = np.asarray(m.position) + square_corners(m.size)
    seen = np.asarray(m.position) + square_corners(m.size) @ rot(heading_error).T
    return m, fit_rigid(model, seen, np.repeat(np.eye(2)[None] / 1e-4 ** 2, 4, axis=0))


def test_the_arm_edge_floor_of_a_one_marker_view_keeps_the_fit_geometry():
    """σ per axis at the marker seen, and the heading that marker's corners give: a pull
    σ of one edge turns a marker of side s by σ√2/s (0.95° for 0.7 mm on 60 mm), carried
    to the rod's origin by the marker's lever."""
    m, fit = _one_marker_fit()
    var = 7e-4 ** 2
    floor = edge_floor(fit.cov, var)
    assert math.sqrt(floor[2, 2]) == pytest.approx(math.sqrt(2 * var) / m.size, rel=0.02)
    lever = np.array([[1.0, 0.0, -m.position[1]], [0.0, 1.0, m.position[0]]])  # δp = δc + δθ J p
    assert lever @ floor @ lever.T == pytest.approx(np.eye(2) * var, rel=0.02, abs=var * 0.02)
    # Not a pose covariance (no heading variance, or not positive semi-definite: what a remote
    # vision node may send): the floor falls back to x and y alone, never negative.
    for bad in (np.zeros((3, 3)), np.diag([1e-8, 1e-8, -1e-6]),
                np.array([[1e-8, 0.0, 1e-7], [0.0, 1e-8, 0.0], [1e-7, 0.0, 1e-7]])):
        assert np.allclose(edge_floor(bad, var), np.diag([var, var, 0.0]))


def test_a_one_marker_view_beside_an_arm_barely_turns_the_rod():
    """One rod marker seen, an arm's edge beside it, the view turned about that
    marker (0.1° here, 1.5σ of the fit's own noise, so the open view is not gated out; the
    mock's pull reached 0.5°). Beside the arm the rod's heading moves by less than 2 % of
    what the same view moves it in the open (a diagonal 0.2° floor, the one before, let
    10 % through: 60 Hz of that carried the far gripping point 2 mm off)."""
    run = simulate(1)
    turn = {}
    for contact in (False, True):
        ekf = MissionEKF(CFG, tuning=SYNTHETIC)
        replay(run, ekf, until=2.0)
        ekf.set_object_contact(contact)
        x0 = ekf.x[OBJ_POSE].copy()
        m, fit = _one_marker_fit(math.radians(0.1))
        # The fit's offset from the truth, applied to the estimate: the same view of this rod.
        c, s_ = math.cos(x0[2]), math.sin(x0[2])
        d = fit.pose
        z = np.array([x0[0] + c * d[0] - s_ * d[1], x0[1] + s_ * d[0] + c * d[1], x0[2] + d[2]])
        Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        assert ekf.update_vision(PoseObservation(ekf.t, "object", z, Rz @ fit.cov @ Rz.T, 1))
        turn[contact] = abs(wrap(ekf.x[OBJ_POSE][2] - x0[2]))
    assert turn[True] < 0.02 * turn[False]
