"""The mock testbed's physical side: a MuJoCo plant with thrusters, grippers and contacts.

`MockPlant` is what the mock devices (CAN drives, valve board, IMU, camera)
sit on and what the result metrics read; the controller never sees it. It runs
on a virtual clock in lockstep: `step(duration)` advances whole physics steps
(1/cfg.rates.physics). Same config, seed and inputs give the same trajectory
bit for bit (MuJoCo is deterministic on one thread, and no decision here
depends on the wall clock).

Stepping is exact where it matters and cheap where nothing happens; the pieces, a
module each:

- `plant_thrust.py`: between valve edges the actuator inputs are constant, so whole
  runs of steps go to `mj_step(m, d, k)` in C; a step that contains an edge gets the
  valves' exact open fractions (impulse = force × effective on-time);
- `plant_contacts.py`: a probe bounds how long no pair of geoms can touch; for that
  long the plant skips the collision pipeline (no number changes), and near a contact
  it steps one step at a time with collision on and records every contact;
- `plant_grasp.py`: the grippers and the welds that carry a grasp;
- `plant_table.py`: the table keep-out margin, checked every `TABLE_CHECK_PERIOD`;
- `plant_state.py`: `Truth`, the ground truth read out for scoring.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.model.frames import wrap

from . import mjcf
from .imperfections import Imperfections
from .plant_contacts import KINDS, ContactEvent, ContactWatch
from .plant_grasp import GraspEvent, Grippers
from .plant_state import Truth
from .plant_table import TABLE_CHECK_PERIOD, TableWatch
from .plant_thrust import ThrustInput
from .thrusters import STUCK_CLOSED, STUCK_OPEN, TANK_GAS_MASS, ThrusterBank

MAX_RUN = 20  # physics steps per mj_step call at most (pressure and gas mass update)
FAULTS = ("valve_stuck_open", "valve_stuck_closed", "valve_ok")

__all__ = ["FAULTS", "KINDS", "MAX_RUN", "TABLE_CHECK_PERIOD", "ContactEvent", "GraspEvent",
           "MockPlant", "Truth"]


def _as_vector(name: str, value, n: int) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: must be finite, got {a.tolist()}")
    return a


class MockPlant:
    """The planar testbed in MuJoCo: base on air bearings, two arms, grippers, object."""

    def __init__(self, cfg: TestbedConfig, seed: int = 0,
                 imperfections: Imperfections | None = None, *,
                 integrator: str = "RK4", tank_mass: float = TANK_GAS_MASS):
        """`imperfections` None means `Imperfections.default(seed, cfg)`; pass
        `Imperfections.none()` for the ideal table."""
        self.cfg = cfg
        self.seed = seed
        self.imperfections = (Imperfections.default(seed, cfg) if imperfections is None
                              else imperfections)
        imp = self.imperfections
        n = len(cfg.thrusters.valve)
        for name in ("thrust_scale", "open_delay_scale", "close_delay_scale"):
            got = len(getattr(imp, name))
            if got not in (0, n):
                raise ValueError(f"imperfections.{name}: drawn for {got} valves, the config has "
                                 f"{n} (use Imperfections.default(seed, cfg))")
        self.model = mjcf.build_model(cfg, imp, integrator)
        self.data = mujoco.MjData(self.model)
        self.index = mjcf.ModelIndex.of(self.model)
        self.dt = float(self.model.opt.timestep)
        m, d, ix = self.model, self.data, self.index
        self._max_torque = np.array([cfg.drive_for(j).max_torque for j in JOINT_NAMES])
        self._min_torque = -self._max_torque
        self._bank = ThrusterBank(cfg, imp, tank_mass)
        self._thrust = ThrustInput(cfg, self._bank, d)
        self._contacts = ContactWatch(cfg, m, d, ix)
        self._grippers = Grippers(cfg, m, d, ix, on_change=self._contacts.invalidate)
        self._table = TableWatch(cfg, m, d, ix)
        self._has_friction = any(f > 0 for f in imp.joint_friction)
        self._no_contact = int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self._no_constraint = int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        self._no_midphase = int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
        self._m0 = cfg.robot.m0
        self._base_id = ix.body["base"]
        # A harmless start (arms forward, object well clear); callers reset() to their scenario.
        self.reset(np.array([math.pi / 2, 0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0]),
                   np.array([cfg.robot.w / 2, 1.0, 0.0]))

    # -- state ------------------------------------------------------------------
    def reset(self, q: np.ndarray, object_pose: np.ndarray, qd: np.ndarray | None = None) -> None:
        """Initial state (q of docs/architecture.md §3, object (x, y, θ) at rest).

        Clock, gas, events, faults, valve commands and joint torques go back to
        zero; grippers open.
        """
        q = _as_vector("reset: q", q, 7)
        object_pose = _as_vector("reset: object_pose", object_pose, 3)
        qd = np.zeros(7) if qd is None else _as_vector("reset: qd", qd, 7)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        mjcf.set_state(m, d, q, qd, object_pose, np.zeros(3))
        self._n = 0
        self._bank.reset()
        self._fault_end: dict[int, float] = {}  # valve -> time its injected fault clears
        self._thrust.reset()
        self._update_gas_mass()
        self._events: list[ContactEvent | GraspEvent] = []
        self._grippers.reset(self._events)
        self._contacts.reset(self._events)
        self._table.reset()
        m.opt.disableflags &= ~(self._no_contact | self._no_constraint | self._no_midphase)
        mujoco.mj_forward(m, d)
        self._contacts.probe(self.t, self.dt)
        self._table.check(self.t)

    @property
    def t(self) -> float:
        """Virtual clock, s (whole physics steps since reset)."""
        return self._n * self.dt

    def step(self, duration: float) -> None:
        """Advance by `duration` s, rounded to whole physics steps."""
        if not (duration >= 0.0 and math.isfinite(duration)):
            raise ValueError(f"step: duration must be a finite time >= 0 s, got {duration!r}")
        self._advance(round(duration / self.dt))

    # -- inputs -----------------------------------------------------------------
    def set_joint_torques(self, tau: np.ndarray) -> None:
        """Joint torques (τ1, τ2, τ1', τ2') in N m, clipped at the drives' max_torque; held."""
        tau = _as_vector("set_joint_torques: tau", tau, 4)
        # np.clip's values (finite here) without its dispatch: the drives set them every tick
        tau = np.minimum(np.maximum(tau, self._min_torque), self._max_torque)
        self.data.qfrc_applied[mjcf.DOF_JOINTS] = tau
        self._contacts.torques_changed(tau)

    def set_valve_command(self, t_start: float, on_times: np.ndarray) -> None:
        """Valve i's coil on over [t_start, t_start + on_times[i]) (valve delays follow)."""
        on = _as_vector("set_valve_command: on_times", on_times, self._bank.n)
        if np.any(on < 0):
            raise ValueError(f"set_valve_command: on_times must be >= 0 s, got {on.tolist()}")
        if not math.isfinite(t_start):
            raise ValueError(f"set_valve_command: t_start must be finite, got {t_start!r}")
        self._bank.command(float(t_start), on, self.t)

    def set_gripper(self, arm: int, close: bool) -> None:
        """Start closing (takes cfg.grippers.close_time) or open at once (releases)."""
        if arm not in (0, 1):
            raise ValueError(f"set_gripper: arm must be 0 or 1, got {arm!r}")
        self._grippers.command(arm, close, self.t)

    def push(self, force: tuple[float, float] | None) -> None:
        """An external force (N, table frame) on the base at its centre of mass from now on,
        None to end it: a hand on the robot, a hose that snags. Not the thrusters: the valve
        board and the impulse count do not see it."""
        b = self._base_id
        self.data.xfrc_applied[b, :] = 0.0
        if force is not None:
            f = _as_vector("push: force", force, 2)
            self.data.xfrc_applied[b, :2] = f
        self._contacts.invalidate()  # the last q̈ no longer bounds the motion

    def inject(self, fault: str, **params) -> None:
        """Fault injection from now on: "valve_stuck_open" / "valve_stuck_closed" /
        "valve_ok" with valve=<index or thrusters.valve name>, optional duration=<s>
        (the fault clears itself after it; absent: until changed)."""
        if fault not in FAULTS:
            raise ValueError(f"inject: unknown fault {fault!r}; known: {', '.join(FAULTS)}")
        extra = set(params) - {"valve", "duration"}
        if extra:
            raise ValueError(f"inject {fault}: unknown parameter(s) {sorted(extra)}")
        valve = params.get("valve")
        names = [v.name for v in self.cfg.thrusters.valve]
        if isinstance(valve, str) and valve in names:
            valve = names.index(valve)
        elif isinstance(valve, np.integer):
            valve = int(valve)
        if not isinstance(valve, int) or isinstance(valve, bool) or not 0 <= valve < self._bank.n:
            raise ValueError(f"inject {fault}: valve must be an index 0..{self._bank.n - 1} or a "
                             f"name ({', '.join(names)}), got {valve!r}")
        duration = params.get("duration")
        if duration is not None and (isinstance(duration, bool)
                                     or not isinstance(duration, int | float)
                                     or not duration >= 0 or not math.isfinite(duration)):
            raise ValueError(f"inject {fault}: duration must be a number of seconds >= 0, "
                             f"got {duration!r}")
        state = {"valve_stuck_open": STUCK_OPEN, "valve_stuck_closed": STUCK_CLOSED}.get(fault)
        self._bank.stick(valve, state)
        if duration is None or state is None:
            self._fault_end.pop(valve, None)
        else:
            self._fault_end[valve] = self.t + float(duration)

    # -- outputs ----------------------------------------------------------------
    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """True joint angles and rates (θ1, θ2, θ1', θ2')."""
        q = mjcf.Q_TO_QPOS[:4]
        return self.data.qpos[q].copy(), self.data.qvel[q].copy()

    def base_rate(self) -> float:
        return float(self.data.qvel[2])

    def supply_pressure(self) -> float:
        return self._bank.gas.pressure

    def valve_open_mask(self) -> int:
        return self._bank.open_mask(self.t)

    def valve_delays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-valve (open, close) delays in s, scatter included (ground truth)."""
        return np.array(self._bank.open_delay), np.array(self._bank.close_delay)

    def gripper_state(self) -> tuple[tuple[bool, bool], tuple[bool, bool]]:
        """((closed1, closed2), (holding1, holding2))."""
        g = self._grippers.g
        return (g[0].closed, g[1].closed), (g[0].holding, g[1].holding)

    def truth(self) -> Truth:
        d = self.data
        q, qd = mjcf.robot_q(d)
        q[4] = wrap(q[4])
        op = d.qpos[mjcf.OBJECT_QPOS].copy()
        op[2] = wrap(op[2])
        return Truth(t=self.t, q=q, qd=qd, object_pose=op,
                     object_vel=d.qvel[mjcf.OBJECT_QPOS].copy(),
                     grasped=(self._grippers.g[0].holding, self._grippers.g[1].holding),
                     gas_used_kg=self._bank.gas.used, impulse_Ns=self._thrust.impulse,
                     contacts=self._contacts.collisions, table_violations=self._table.violations)

    def events(self) -> list[ContactEvent | GraspEvent]:
        return list(self._events)

    def collision_count(self) -> int:
        """Contact events that are collisions (every kind but a gripper at its point)."""
        return self._contacts.collisions

    def table_violations(self) -> int:
        """Entries of base, object or an arm into the table's keep-out margin (each once)."""
        return self._table.violations

    def site_position(self, name: str) -> np.ndarray:
        """Table-frame position (x, y, z) of a named site (markers are "marker<id>")."""
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.index.site[name]].copy()

    def body_pose(self, name: str) -> np.ndarray:
        """(x, y, θ) of a body frame ("base" is O with e_x, "object" the rod centre)."""
        mujoco.mj_kinematics(self.model, self.data)
        return mjcf.planar_pose(self.data, self.index.body[name])

    # -- stepping ---------------------------------------------------------------
    def _advance(self, n: int) -> None:
        dt = self.dt
        end = self._n + n
        while self._n < end:
            self._grippers.finish_closing(self.t)
            t = self.t
            k, thrust_sum = self._thrust.apply(t, dt, self._run_length(t, end))
            k = self._physics(t, k)
            if thrust_sum:
                self._thrust.account(thrust_sum, k, dt)
                self._update_gas_mass()
            if self._thrust.thrusting:
                self._bank.prune(self.t)
            if self._table.due(self.t):
                self._table.check(self.t)
        self._grippers.finish_closing(self.t)
        self._expire_faults()

    def _run_length(self, t: float, end: int) -> int:
        """Physics steps from t that may go to one mj_step call: up to `end`, MAX_RUN, a
        gripper's end of closing, an injected fault's end."""
        k = self._grippers.steps_to_event(t, self.dt, min(end - self._n, MAX_RUN))
        self._expire_faults()
        for t_end in self._fault_end.values():
            k = min(k, max(1, math.ceil((t_end - t) / self.dt - 1e-9)))
        return k

    def _physics(self, t: float, k: int) -> int:
        """Up to k physics steps from t with the inputs set; returns the steps taken."""
        m, d, dt, contacts = self.model, self.data, self.dt, self._contacts
        near = t + dt > contacts.clear_until + 1e-12 and contacts.probe(t, dt)
        if near:
            for _ in range(k):  # something is near: every step's contacts count
                mujoco.mj_step(m, d)
                self._n += 1
                contacts.record(self.t)
            return k
        k = min(k, math.floor((contacts.clear_until - t) / dt + 1e-9))
        # No pair can touch before clear_until: skip collision; with no weld and no
        # friction there is no constraint at all (nefc = 0).
        off = self._no_contact
        if not self._has_friction and not self._grippers.holding_any:
            off |= self._no_constraint
        m.opt.disableflags |= off
        mujoco.mj_step(m, d, k)
        m.opt.disableflags &= ~off
        self._n += k
        return k

    def _expire_faults(self) -> None:
        for valve, t_end in list(self._fault_end.items()):
            if self.t >= t_end - 1e-9:
                self._bank.stick(valve, None)
                del self._fault_end[valve]

    def _update_gas_mass(self) -> None:
        if self.imperfections.gas_mass:
            self.model.body_mass[self._base_id] = self._m0 - self._bank.gas.used
