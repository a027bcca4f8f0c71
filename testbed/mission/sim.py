"""`testbed sim`: a mission on the mock testbed, scored from its ground truth.

The composition layer: it wires the mock plant and its CAN devices and
camera, the estimator, the controller (supervisor, computed-torque law,
thruster allocation and modulation), the safety stage and the scorer into
`testbed.loop.runtime.Runtime`, the same loop as on the physical testbed, in
lockstep on the virtual clock. By default the controller's state is the EKF's
(drivers, rendered camera, vision, EKF: the full stack); in truth mode it is
the mock's truth. Truth is read here only to score the run.

Rates (cfg.rates): joint loop 250 Hz (torques), supervisor and base control
50 Hz (model terms refreshed, wrench allocated), valve PWM period 100 ms.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from testbed.backends.mock import truth_state
from testbed.config import TestbedConfig
from testbed.control.phases import Phase
from testbed.control.supervisor import Supervisor
from testbed.estimation.ekf_models import BASE_POSE, OBJ_POSE
from testbed.loop.fusion import SensorFusion
from testbed.loop.rest import RestWatch
from testbed.loop.runtime import START_TIMEOUT, Observer, RunEnd
from testbed.mission.assembly import Assembly, RunSpec, build_runtime
from testbed.mission.fault_schedule import FaultSchedule
from testbed.mission.result import (
    EstimationError,
    EstimatorHealth,
    GraspRecord,
    InjectedFault,
    MissionResult,
    OperatorCommand,
    PhaseSpan,
    PlacementRecord,
    trips_from,
)
from testbed.mission.scenario import Scenario
from testbed.mission.scoring import MissionScore
from testbed.mocksim.imperfections import Imperfections
from testbed.mocksim.plant import MockPlant
from testbed.model import RobotParams, rot
from testbed.model.geometry import RobotGeometry


@dataclass(frozen=True)
class RunOptions:
    seed: int = 0
    estimator: str = "ekf"  # "ekf": the full stack; "truth": the mock's truth
    io: str = "bus"  # "bus": every device exchange in CAN frames; "truth": direct calls
    can_log: str | None = None  # write every CAN frame here (.log, .blf, .asc)
    imperfections: bool = True
    model_error: float = 0.0  # controller's masses/inertias drawn within ±this (relative)
    max_time: float = 900.0  # s of simulated time
    settle_after_end: float = 1.0  # s the base stays at rest (on the estimate) after DONE/ABORT
    rest_timeout: float = 10.0  # s after a stop began at most (a base that never shows rest)
    record: str | None = None  # write the run's MCAP here (docs/architecture.md §6 "Recording")
    telemetry: bool = False  # publish on zenoh (cfg.zenoh) and serve config/status/cmd/*
    zenoh_listen: tuple[str, ...] | None = None  # overrides cfg.zenoh.listen (tests: a free port)
    wait_for_start: bool = False  # armed, then wait for an operator's cmd/start
    start_timeout: float = START_TIMEOUT  # s of wall time that wait lasts at most (then aborted)
    vision: str = "local"  # "remote": the frames to a `testbed vision --source zenoh --publish` node
    pace: float = 0.0  # > 0: at most this x real time (testbed.loop.realtime.PacedIO); 0: as fast as it goes
    insecure_listen: bool = False  # zenoh off loopback without the lab config (--insecure-listen): in health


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


def mission_spec(cfg: TestbedConfig, scenario: Scenario, opts: RunOptions, params: RobotParams,
                 plant: MockPlant, observers: Sequence[Observer] = ()) -> RunSpec:
    """The RunSpec of a mission on the mock: its backend on `plant`, its recording's metadata
    (the config, the scenario, the seed, the options and the controller's model)."""
    full = opts.estimator == "ekf"
    if full and opts.io != "bus":
        raise ValueError("the EKF needs the sensors: estimator 'ekf' runs with io 'bus'")
    if scenario.faults and opts.io != "bus":
        raise ValueError(f"scenario {scenario.name!r} injects faults on the devices: it needs io 'bus'")
    if opts.io == "bus":
        backend, args = "mock-bus", {"plant": plant, "seed": opts.seed, "can_log": opts.can_log, "camera": full}
    else:
        backend, args = "mock-truth", {"plant": plant}
    faults = scenario.faults
    return RunSpec(cfg=cfg, backend=backend, backend_args=args, target=tuple(scenario.target_pose),
                   estimator="ekf" if full else "measured", params=params, scenario=scenario.name,
                   scenario_doc=scenario.to_dict(), seed=opts.seed, options_doc=asdict(opts), record=opts.record,
                   telemetry=opts.telemetry, vision=opts.vision, zenoh_listen=opts.zenoh_listen,
                   port_hint="--listen tcp/127.0.0.1:PORT, or zenoh.listen in the config",
                   insecure_listen=opts.insecure_listen, truth=lambda: truth_state(plant.truth()),
                   wait_for_start=opts.wait_for_start, start_timeout=opts.start_timeout, max_time=opts.max_time,
                   settle_after_end=opts.settle_after_end, rest_timeout=opts.rest_timeout, pace=opts.pace,
                   fault_schedule=(lambda io: FaultSchedule(cfg, faults, io)) if faults else None,
                   observers=tuple(observers))


def run_mission(cfg: TestbedConfig, scenario: Scenario, opts: RunOptions | None = None,
                observers: Sequence[Observer] = ()) -> MissionResult:
    """Run one mission to its end; return its result (docs/architecture.md §6).

    `observers` also watch the loop (the CLI's progress); one with a `bind(runtime)` method is
    given the runtime before it starts."""
    opts = opts or RunOptions(seed=scenario.seed or 0)
    wall0 = time.perf_counter()
    params = controller_params(cfg, opts)
    plant = make_plant(cfg, scenario, opts)
    target = np.asarray(scenario.target_pose, float)
    score = MissionScore(cfg, RobotGeometry(cfg))
    scorer = _Scorer(score, plant, target, "bus" if opts.io == "bus" else "truth")
    run = build_runtime(mission_spec(cfg, scenario, opts, params, plant, [scorer, *observers]))
    scorer.attach(run.fusion, RestWatch(run.safety.stop_speed, run.safety.stop_rate))
    bus: list[dict | None] = []
    end = run.run(before_close=lambda: bus.append(run.io.bus_report()))
    res = mission_result(scenario, opts, end, plant, score, time.perf_counter() - wall0, scorer, run)
    res.can = None if bus[0] is None else bus[0] | {"mock_babbled": dict(run.io.mock.faults.babbled)}
    run.finish(end, res.to_json())
    return res


class _Scorer:
    """Scores the run from the mock's truth at every supervisor tick (never fed back), and the
    stop of the base from the tick it began (`rest`, a RestWatch on truth)."""

    def __init__(self, score: MissionScore, plant: MockPlant, target: np.ndarray, io_name: str):
        self.score, self.plant, self.target, self.io_name = score, plant, target, io_name
        self.fusion: SensorFusion | None = None
        self.nees: dict[str, list[float]] = {"base_pose": [], "object_pose": []}
        self.rest: RestWatch | None = None
        self._contacts_at_stop = 0
        self._c_body = np.array(score.cfg.robot.centroid, float)

    def attach(self, fusion: SensorFusion | None, rest: RestWatch) -> None:
        """The run's EKF (None in truth mode: nothing to score against truth) and the watch of
        the base's stop on truth (the safety stage's rest thresholds)."""
        self.fusion, self.rest = fusion, rest

    def on_stop(self, t: float, stop) -> None:
        truth = self.plant.truth()
        self._contacts_at_stop = self.plant.collision_count()
        self.rest.start(t, stop.cause, self._centroid(truth.q))
        self._sample_rest(truth)

    def _centroid(self, q: np.ndarray) -> np.ndarray:
        return q[5:7] + rot(q[4]) @ self._c_body

    def _sample_rest(self, truth, clearance: float | None = None) -> None:
        q, qd = truth.q, truth.qd
        r = rot(q[4]) @ self._c_body
        v = qd[5:7] + qd[4] * np.array([-r[1], r[0]])
        if clearance is None and not any(truth.grasped):
            clearance = self.score.geom.clearances(q, truth.object_pose, 0.0).min
        self.rest.sample(truth.t, self._centroid(q), float(np.hypot(*v)), float(qd[4]),
                         self.plant.valve_open_mask() == 0, clearance)

    def rest_figures(self) -> dict | None:
        """`rest` of the result: the stop as the mock's truth shows it, and the contacts
        after it began."""
        if not self.rest.started:
            return None
        self._sample_rest(self.plant.truth())
        return self.rest.figures().as_dict() | {
            "contacts": self.plant.collision_count() - self._contacts_at_stop}

    def on_supervisor(self, t: float, state, status, sup: Supervisor) -> None:
        score, truth = self.score, self.plant.truth()
        if self.rest.started:
            self._sample_rest(truth)
        score.on_events(status.events)
        for e in status.events:
            if e.kind == "grasp" and e.reason.startswith("contact"):
                score.on_grasp(truth)
            if e.kind == "step" and e.reason == "release":
                score.on_release(truth, self.target)
        approaching = sup.step_name == "approach" and sup.phase is Phase.P2_ACQUISITION
        if self.fusion is not None:
            score.on_estimate(state.q, state.object_pose, truth, approaching=approaching)
            self._consistency(state, truth)
        if score.grasp is None:  # before the grasp, whatever the phase
            last = sup.monitor.last_clearance
            same = self.io_name == "truth" and last is not None and last[0] == t  # state is this truth
            score.tick(truth, approaching=approaching, clearances=last[1] if same else None)

    def _consistency(self, state, truth) -> None:
        """NEES of the base pose and (until the grasp) the object pose against truth."""
        ekf = self.fusion.ekf
        if not ekf.initialized:
            return
        P = ekf.covariance()
        est_b, tru_b = state.q[[5, 6, 4]], truth.q[[5, 6, 4]]
        pairs = [("base_pose", est_b - tru_b, P[np.ix_(BASE_POSE, BASE_POSE)])]
        if not ekf.grasped:
            pairs.append(("object_pose", state.object_pose - truth.object_pose, P[np.ix_(OBJ_POSE, OBJ_POSE)]))
        for key, e, C in pairs:
            e[2] = math.remainder(e[2], 2 * math.pi)
            self.nees[key].append(float(e @ np.linalg.solve(C, e)))

    def consistency(self) -> dict:
        return {f"{k}_nees_mean": float(np.mean(v)) if v else None for k, v in self.nees.items()} | {
            "samples": {k: len(v) for k, v in self.nees.items()}, "dof": 3}


def mission_result(scenario: Scenario, opts: RunOptions, end: RunEnd, plant: MockPlant, score: MissionScore,
                   wall: float, scorer: _Scorer, run: Assembly) -> MissionResult:
    """The result of the mission from the mock's truth (the scorer's) and the loop's end."""
    truth = plant.truth()
    score.close(truth.t)
    ok = end.outcome == "placed" and score.placement is not None
    fusion = run.fusion
    res = MissionResult(
        success=bool(ok), outcome=end.outcome, reason=end.reason, seed=opts.seed, scenario=scenario.name,
        phases=[PhaseSpan(p.name, p.t_start, p.t_end) for p in score.phases],
        grasp=None if score.grasp is None else GraspRecord.from_score(score.grasp),
        placement=None if score.placement is None else PlacementRecord.from_score(score.placement),
        min_clearance_m=None if math.isinf(score.min_clearance) else float(score.min_clearance),
        collisions=int(plant.collision_count()), table_violations=int(plant.table_violations()),
        fuel_Ns=float(truth.impulse_Ns), sim_time_s=float(truth.t), wall_time_s=float(wall),
        realtime_factor=float(truth.t / wall) if wall > 0 else None, log=opts.record, estimator=opts.estimator,
        io=opts.io, can_log=opts.can_log,
        estimation_error=EstimationError(**score.estimation_error()) if opts.estimator == "ekf" else None,
        timing=end.timing, safety_trips=trips_from(end.trips),
        stop=None if end.stop is None else end.stop | {"rest_estimate": end.rest},
        rest=scorer.rest_figures(),
        operator_commands=[OperatorCommand(e.t, e.reason, dict(e.detail)) for e in end.events if e.kind == "operator"],
        faults=[InjectedFault(e.t, e.reason, e.detail.get("injected")) for e in (
            run.schedule.events if run.schedule is not None else [])])
    if fusion is not None:
        h = fusion.health()
        res.estimator_health = EstimatorHealth(
            diverged=h.diverged, reason=h.reason, accepted=h.accepted, rejected=h.rejected, nis_mean=h.nis_mean,
            nis_dof=h.nis_dof, object_reacquired=h.object_reacquired,
            frames_without_observation=dict(fusion.counters.frames_without_observation))
        res.estimation_consistency = scorer.consistency()
    return res
