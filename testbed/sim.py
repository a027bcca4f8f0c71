"""`testbed sim`: a mission on the mock testbed, scored from its ground truth.

The composition layer: it wires the mock plant, the controller (supervisor,
computed-torque law, thruster allocation and modulation) and the scorer, in
lockstep on the virtual clock. In truth mode the controller's state is the
mock's truth (issue 4); the controller code is the same that runs on sensors.

Rates (cfg.rates): joint loop 250 Hz (torques), supervisor and base control
50 Hz (model terms refreshed, wrench allocated), valve PWM period 100 ms.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from testbed.config import TestbedConfig
from testbed.control.allocation import ThrusterAllocator
from testbed.control.laws import ComputedTorqueLaw, Gains
from testbed.control.modulation import SigmaDeltaModulator
from testbed.control.phases import Phase
from testbed.control.supervisor import Supervisor
from testbed.fusion import SensorFusion
from testbed.messages import ValveCommand
from testbed.mocksim.imperfections import Imperfections
from testbed.mocksim.plant import MockPlant
from testbed.model import RobotParams
from testbed.model.geometry import RobotGeometry
from testbed.plant_io import BusIO, TruthIO
from testbed.scenario import Scenario
from testbed.scoring import MissionScore


@dataclass(frozen=True)
class RunOptions:
    seed: int = 0
    estimator: str = "truth"  # "truth" (issue 4) or "ekf" (full stack)
    io: str = "bus"  # "bus": every device exchange in CAN frames; "truth": direct calls
    can_log: str | None = None  # write every CAN frame here (.log, .blf, .asc)
    imperfections: bool = True
    model_error: float = 0.0  # controller's masses/inertias drawn within ±this (relative)
    max_time: float = 900.0  # s of simulated time
    settle_after_end: float = 1.0  # s simulated after DONE/ABORT (safe state observed)


def controller_params(cfg: TestbedConfig, opts: RunOptions) -> RobotParams:
    """The controller's model: nominal, or with a seeded ±model_error on masses and inertias."""
    p = RobotParams.from_config(cfg)
    if opts.model_error <= 0:
        return p
    rng = np.random.default_rng([opts.seed, 7])
    fm, fi = 1.0 + rng.uniform(-opts.model_error, opts.model_error, 2)
    return p.scaled(mass=float(fm), inertia=float(fi))


def make_plant(cfg: TestbedConfig, scenario: Scenario, opts: RunOptions) -> MockPlant:
    imp = Imperfections.default(opts.seed, cfg) if opts.imperfections else Imperfections.none()
    if scenario.disturbances:
        imp = imp.with_overrides(**scenario.disturbances)
    plant = MockPlant(cfg, seed=opts.seed, imperfections=imp)
    plant.reset(scenario.q0(), np.asarray(scenario.object_pose, float))
    return plant


def run_mission(cfg: TestbedConfig, scenario: Scenario, opts: RunOptions | None = None) -> dict:
    """Run one mission to its end; return the result dictionary of DESIGN §6."""
    opts = opts or RunOptions(seed=scenario.seed or 0)
    wall0 = time.perf_counter()
    geom = RobotGeometry(cfg)
    params = controller_params(cfg, opts)
    ctl = cfg.control
    law = ComputedTorqueLaw(params, Gains.from_bandwidths(ctl.translation_bandwidth, ctl.rotation_bandwidth,
                                                          ctl.joint_bandwidth, ctl.damping))
    alloc = ThrusterAllocator(cfg, centroid=(params.x_co, params.y_co))
    modulator = SigmaDeltaModulator(cfg)
    target = np.asarray(scenario.target_pose, float)
    sup = Supervisor(cfg, params, target, geom)
    plant = make_plant(cfg, scenario, opts)
    score = MissionScore(cfg, geom)

    full = opts.estimator == "ekf"
    if full and opts.io != "bus":
        raise ValueError("the EKF needs the sensors: estimator 'ekf' runs with io 'bus'")
    io = BusIO(cfg, plant, opts.seed, opts.can_log, camera=full) if opts.io == "bus" else TruthIO(cfg, plant)
    fusion = SensorFusion(cfg, params) if full else None
    try:
        _loop(cfg, opts, io, plant, sup, law, alloc, modulator, score, target, fusion)
    finally:
        io.close()
    return _result(cfg, scenario, opts, sup, plant, score, time.perf_counter() - wall0)


def _loop(cfg: TestbedConfig, opts: RunOptions, io, plant: MockPlant, sup: Supervisor, law: ComputedTorqueLaw,
          alloc: ThrusterAllocator, modulator: SigmaDeltaModulator, score: MissionScore, target: np.ndarray,
          fusion: SensorFusion | None = None) -> None:
    rates = cfg.rates
    dt = 1.0 / rates.joint_loop
    n_sup = round(rates.joint_loop / rates.supervisor)
    n_valve = round(rates.joint_loop * cfg.thrusters.pwm_period)
    n_valves = len(cfg.thrusters.valve)
    grippers_cmd = (False, False)
    end_t: float | None = None
    wrench = np.zeros(3)
    k = 0
    io.start(plant.t)

    def sense(t: float):
        if fusion is None:
            return io.state(t)
        m = io.measurements(t)
        fusion.on_joints(m.joints)
        fusion.on_gyro(m.gyro)
        for f in io.frames(t):
            fusion.on_frame(f)
        fusion.predict(t)
        return fusion.state(t)

    # Orderly start-up: joints unloaded until every device reports and, on
    # sensors, until the estimator has its first consistent vision fix.
    while not (io.ready(plant.t) and (fusion is None or fusion.ready)):
        if plant.t > 3.0:
            raise RuntimeError("start-up: the devices did not report (or no vision fix) within 3 s")
        sense(plant.t)
        io.send_joints(plant.t, np.zeros(4))
        io.after_tick(plant.t)
        plant.step(dt)
    state = sense(plant.t)
    sup.start(plant.t, state)
    sp = sup.setpoint(plant.t, state)
    t_sp = plant.t
    while True:
        t = plant.t
        state = sense(t) if fusion is not None else state
        if k % n_sup == 0:
            state = state if fusion is not None else io.state(t)
            status = sup.step(t, state, io.grippers(t))
            law.payload = sup.payload
            sp, t_sp = sup.setpoint(t, state), t
            u = law.command(state.q, state.qd, sp)
            wrench = u[4:]
            law.integrate(state.q, sp, dt * n_sup)
            truth = plant.truth()
            score.on_events(status.events)
            for e in status.events:
                if e.kind == "grasp" and e.reason.startswith("contact"):
                    score.on_grasp(truth)
                if e.kind == "step" and e.reason == "release":
                    score.on_release(truth, target)
                if fusion is not None and e.kind == "grasp" and e.reason == "both grippers holding":
                    fusion.on_grasp(t, True)
                if fusion is not None and e.kind == "phase" and e.reason == "placed":
                    fusion.on_grasp(t, False)
            if fusion is not None:
                score.on_estimate(state.q, state.object_pose, truth,
                                  approaching=sup.step_name == "approach" and sup.phase is Phase.P2_ACQUISITION)
            if score.grasp is None:  # before the grasp, whatever the phase
                last = sup.monitor.last_clearance
                same = io.name == "truth" and last is not None and last[0] == t  # state is this truth
                score.tick(truth, approaching=sup.step_name == "approach" and sup.phase is Phase.P2_ACQUISITION,
                           clearances=last[1] if same else None)
            if status.grippers != grippers_cmd:
                grippers_cmd = status.grippers
                io.send_grippers(t, grippers_cmd)
            if sup.phase in (Phase.DONE, Phase.ABORT) and end_t is None:
                end_t = t
            tau = u[:4]
        else:
            pos, vel = (state.q[:4], state.qd[:4]) if fusion is not None else io.joints(t)
            tau = law.joint_torques(pos, vel, sp, t - t_sp)
        io.send_joints(t, tau)
        if fusion is not None:
            fusion.on_joint_torques(t, np.asarray(tau, float))
        if k % n_valve == 0:
            if end_t is not None:
                modulator.reset()
                io.send_valves(t, np.zeros(n_valves))
                if fusion is not None:
                    fusion.on_valves(ValveCommand(t, np.zeros(n_valves), cfg.thrusters.pwm_period))
            else:
                a = alloc.allocate(np.array([wrench[1], wrench[2]]), float(wrench[0]))
                cmd = modulator.update(t, a.thrusts)
                io.send_valves(t, cmd.on_times)
                if fusion is not None:
                    fusion.on_valves(cmd)
        io.after_tick(t)
        plant.step(dt)
        k += 1
        if end_t is not None and plant.t >= end_t + opts.settle_after_end:
            break
        if plant.t >= opts.max_time:
            break


def _result(cfg, scenario: Scenario, opts: RunOptions, sup: Supervisor, plant: MockPlant,
            score: MissionScore, wall: float) -> dict:
    truth = plant.truth()
    score.close(truth.t)
    outcome = sup.outcome or "timeout"
    placed = outcome == "placed"
    ok = placed and score.placement is not None
    return {
        "success": bool(ok),
        "outcome": outcome,
        "reason": sup.reason,
        "seed": opts.seed,
        "scenario": scenario.name,
        "phases": [{"name": p.name, "t_start": p.t_start, "t_end": p.t_end} for p in score.phases],
        "grasp": score.grasp,
        "placement": score.placement,
        "min_clearance_m": None if math.isinf(score.min_clearance) else float(score.min_clearance),
        "collisions": int(plant.collision_count()),
        "table_violations": int(plant.table_violations()),
        "fuel_Ns": float(truth.impulse_Ns),
        "sim_time_s": float(truth.t),
        "wall_time_s": float(wall),
        "realtime_factor": float(truth.t / wall) if wall > 0 else None,
        "log": None,
        "estimator": opts.estimator,
        "io": opts.io,
        "can_log": opts.can_log,
        "estimation_error": score.estimation_error() if opts.estimator == "ekf" else None,
    }
