"""The mock testbed's physical side: a MuJoCo plant with thrusters, grippers and contacts.

`MockPlant` is what the mock devices (CAN drives, valve board, IMU, camera)
sit on and what the result metrics read; the controller never sees it. It runs
on a virtual clock in lockstep: `step(duration)` advances whole physics steps
(1/cfg.rates.physics). Same config, seed and inputs give the same trajectory
bit for bit (MuJoCo is deterministic on one thread, and no decision here
depends on the wall clock).

Stepping is exact where it matters and cheap where nothing happens:

- between valve edges the actuator inputs are constant, so whole runs of
  steps go to `mj_step(m, d, k)` in C; a step that contains an edge gets the
  valves' exact open fractions (impulse = force × effective on-time);
- contacts: a probe runs MuJoCo's collision detection at the current state
  with every geom's margin at mjcf.PROBE_MARGIN (margins are 0 otherwise) and
  finds the smallest gap g between any two geoms that may collide. Bounds V
  and A on the speed and acceleration of every geom point follow from q̇ and
  q̈ (link lengths times absolute rates), so no pair can touch while
  (2V + V_ACC) t + A t² < g - NEAR: for that long (at most CLEAR_MAX; a joint
  torque step or a grasp change ends it) the plant skips the collision
  pipeline, which changes no number because no contact would have acted
  (tests/unit/test_mocksim.py checks bit-identity with plain mj_step through a
  collision). When g < NEAR it steps one step at a time with collision on and
  records every contact that touches;
- the table keep-out margin is checked every `TABLE_CHECK_PERIOD`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from testbed.config import JOINT_NAMES, TestbedConfig
from testbed.messages import Event, RobotState
from testbed.model.frames import wrap

from . import mjcf
from .imperfections import Imperfections
from .thrusters import STUCK_CLOSED, STUCK_OPEN, TANK_GAS_MASS, ThrusterBank

MAX_RUN = 20  # physics steps per mj_step call at most (pressure and gas mass update)
NEAR = 0.005  # m: a gap below this steps with collision on
CLEAR_MAX = 0.02  # s, longest stretch without a probe
V_ACC = 0.5  # m/s: speed allowance for what the last step's q̈ does not show (25 m/s² over
#              CLEAR_MAX: a torque change below TORQUE_STEP moves a tip < 20 m/s²)
TORQUE_STEP = 1.0  # N m: a joint torque change beyond this forces a new probe
TABLE_CHECK_PERIOD = 0.02  # s
WELD_SOLREF = (0.004, 1.0)  # s, 1: a stiff grasp (time constant 4 physics steps)
FAULTS = ("valve_stuck_open", "valve_stuck_closed", "valve_ok")
KINDS = ("robot_object", "arm_arm", "arm_base", "table_edge", "gripper")


@dataclass(frozen=True)
class Truth:
    """Ground truth for tests and result metrics only (never for the controller)."""

    t: float
    q: np.ndarray  # (7,) docs/architecture.md §3; θ0 wrapped to (-π, π], joint angles as they are
    qd: np.ndarray  # (7,)
    object_pose: np.ndarray  # (3,) rod centre and long-axis angle (wrapped)
    object_vel: np.ndarray  # (3,)
    grasped: tuple[bool, bool]
    gas_used_kg: float
    impulse_Ns: float  # total thruster impulse (= fuel_Ns of the result JSON)
    contacts: int  # collision events so far (allowed gripper contacts excluded)
    table_violations: int = 0

    def robot_state(self) -> RobotState:
        """The truth as the state record the controller takes (estimator "truth")."""
        return RobotState(t=self.t, q=self.q, qd=self.qd, object_pose=self.object_pose,
                          object_vel=self.object_vel, grasped=all(self.grasped), source="truth")


@dataclass(frozen=True)
class ContactEvent:
    """Two bodies touching, from first touch `t` to `t_end` (None while touching)."""

    t: float
    bodies: tuple[str, str]
    geoms: tuple[str, str]
    depth: float  # m, deepest penetration so far
    kind: str  # one of KINDS
    allowed: bool = False  # a gripper at its own gripping point
    t_end: float | None = None

    @property
    def collision(self) -> bool:
        return not self.allowed

    def as_event(self) -> Event:
        return Event(t=self.t, kind="contact", reason=self.kind,
                     detail={"bodies": list(self.bodies), "geoms": list(self.geoms),
                             "depth_m": self.depth, "allowed": self.allowed, "t_end": self.t_end})


@dataclass(frozen=True)
class GraspEvent:
    """A gripper finished closing: attached, or not with the errors that prevented it."""

    t: float
    arm: int
    success: bool
    reason: str  # "attached" or "outside tolerance"
    position_error: float  # m, end-effector to its gripping point
    angle_error: float  # rad, link 2 direction to the approach direction

    def as_event(self) -> Event:
        return Event(t=self.t, kind="grasp", reason=self.reason,
                     detail={"arm": self.arm, "success": self.success,
                             "position_error_m": self.position_error,
                             "angle_error_rad": self.angle_error})


@dataclass
class _Gripper:
    closing_done: float | None = None  # time the jaws finish closing
    closed: bool = False
    holding: bool = False


@dataclass
class _ContactState:
    active: dict = field(default_factory=dict)  # (g1, g2) -> index into events


def _as_vector(name: str, value, n: int) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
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
        m, ix = self.model, self.index
        for w in ix.weld:
            m.eq_solref[w] = WELD_SOLREF
        self._max_torque = np.array([cfg.drive_for(j).max_torque for j in JOINT_NAMES])
        self._bank = ThrusterBank(cfg, imp, tank_mass)
        # Valve forces -> body-frame wrench about O: (fx, fy, p × d) per unit thrust.
        self._wrench = np.array([[v.direction[0], v.direction[1],
                                  v.position[0] * v.direction[1] - v.position[1] * v.direction[0]]
                                 for v in cfg.thrusters.valve]).T
        self._has_friction = any(f > 0 for f in imp.joint_friction)
        self._no_contact = int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self._no_constraint = int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        self._no_midphase = int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
        self._m0 = cfg.robot.m0
        self._base_id = ix.body["base"]
        self._obj_id = ix.body["object"]
        self._ee_site = [ix.site["ee1"], ix.site["ee2"]]
        self._grip_site = [ix.site["grip0"], ix.site["grip1"]]
        self._ee_body = [ix.body[b] for b in mjcf.EE_BODIES]
        self._gripper_geom = [ix.geom[g] for g in mjcf.GRIPPER_GEOMS]
        self._link2_geoms = [
            [g for g in range(m.ngeom) if m.geom_bodyid[g] == self._ee_body[a]] for a in (0, 1)]
        o = cfg.object
        self._approach_angle = math.atan2(o.approach[1], o.approach[0])
        self._tol = cfg.grippers.capture_tolerance
        self._tol_angle = math.radians(cfg.grippers.capture_tolerance_angle_deg)
        # A gripper touching the object this close to its own gripping point is the grasp.
        self._grip_zone = 2.0 * cfg.base.link_radius + self._tol
        self._classify_geoms()
        b = cfg.base
        # Radii for _motion_bounds: base geometry about O; links (elbow, tip + radius);
        # arm roots about O; object half-diagonal.
        corners = [math.hypot(x, y) for x in b.x_range for y in b.y_range]
        r_link = b.link_radius
        a1, a2 = cfg.robot.arm1, cfg.robot.arm2
        self._reach = (max(*corners, cfg.robot.w + b.joint_radius),
                       (a1.l1 + b.joint_radius, a1.l2 + r_link * math.sqrt(2)),
                       (a2.l1 + b.joint_radius, a2.l2 + r_link * math.sqrt(2)),
                       0.0, cfg.robot.w, math.hypot(o.length, o.width) / 2)
        self._base_corners = [(x, y) for x in b.x_range for y in b.y_range]
        hl, hw = o.length / 2, o.width / 2
        self._obj_corners = [(x, y) for x in (-hl, hl) for y in (-hw, hw)]
        sx, sy = cfg.table.size
        self._keep = (sx / 2 - cfg.table.keep_out, sy / 2 - cfg.table.keep_out)
        # A harmless start (arms forward, object well clear); callers reset() to their scenario.
        self.reset(np.array([math.pi / 2, 0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0]),
                   np.array([cfg.robot.w / 2, 1.0, 0.0]))

    def _classify_geoms(self) -> None:
        m, ix = self.model, self.index
        owner = {}
        for g in ix.geom.values():
            body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])
            if body == "world":
                owner[g] = "edge"
            elif body in ("link1", "link2"):
                owner[g] = "arm1"
            elif body in ("link1p", "link2p"):
                owner[g] = "arm2"
            else:
                owner[g] = body  # base, object
        self._owner = owner
        self._geom_name = {g: n for n, g in ix.geom.items()}
        self._body_name = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])
                           for g in range(m.ngeom)]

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
        self._thrusting = False  # mj_resetData zeroed ctrl and qfrc_applied
        self._impulse = 0.0
        self._update_gas_mass()
        self._grippers = [_Gripper(), _Gripper()]
        for a in (0, 1):
            self._set_holding(a, False)
        self._events: list[ContactEvent | GraspEvent] = []
        self._contacts = _ContactState()
        self._n_collisions = 0
        self._outside: dict[str, bool] = {}
        self._violations = 0
        self._next_table_check = 0.0
        self._clear_until = 0.0
        self._tau_probe = np.zeros(4)
        m.opt.disableflags &= ~(self._no_contact | self._no_constraint | self._no_midphase)
        mujoco.mj_forward(m, d)
        self._probe()
        self._check_table()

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
        tau = np.clip(tau, -self._max_torque, self._max_torque)
        self.data.qfrc_applied[mjcf.DOF_JOINTS] = tau
        if np.abs(tau - self._tau_probe).max() > TORQUE_STEP:
            self._clear_until = 0.0  # last q̈ no longer bounds the motion: probe again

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
        g = self._grippers[arm]
        if close:
            if not g.closed and g.closing_done is None:
                g.closing_done = self.t + self.cfg.grippers.close_time
        else:
            g.closing_done = None
            g.closed = False
            if g.holding:
                self._set_holding(arm, False)

    def push(self, force: tuple[float, float] | None) -> None:
        """An external force (N, table frame) on the base at its centre of mass from now on,
        None to end it: a hand on the robot, a hose that snags. Not the thrusters: the valve
        board and the impulse count do not see it."""
        b = self._base_id
        self.data.xfrc_applied[b, :] = 0.0
        if force is not None:
            f = _as_vector("push: force", force, 2)
            self.data.xfrc_applied[b, :2] = f
        self._clear_until = 0.0  # the last q̈ no longer bounds the motion: probe again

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
        g = self._grippers
        return (g[0].closed, g[1].closed), (g[0].holding, g[1].holding)

    def truth(self) -> Truth:
        d = self.data
        q, qd = mjcf.robot_q(d)
        q[4] = wrap(q[4])
        op = d.qpos[mjcf.OBJECT_QPOS].copy()
        op[2] = wrap(op[2])
        return Truth(t=self.t, q=q, qd=qd, object_pose=op,
                     object_vel=d.qvel[mjcf.OBJECT_QPOS].copy(),
                     grasped=(self._grippers[0].holding, self._grippers[1].holding),
                     gas_used_kg=self._bank.gas.used, impulse_Ns=self._impulse,
                     contacts=self._n_collisions, table_violations=self._violations)

    def events(self) -> list[ContactEvent | GraspEvent]:
        return list(self._events)

    def collision_count(self) -> int:
        """Contact events that are collisions (every kind but a gripper at its point)."""
        return self._n_collisions

    def table_violations(self) -> int:
        """Entries of base, object or an arm into the table's keep-out margin (each once)."""
        return self._violations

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
        m, d, bank = self.model, self.data, self._bank
        dt = self.dt
        end = self._n + n
        while self._n < end:
            self._finish_closing()
            t = self.t
            k = min(end - self._n, MAX_RUN)
            for g in self._grippers:
                if g.closing_done is not None:
                    k = min(k, max(1, math.ceil((g.closing_done - t) / dt - 1e-9)))
            self._expire_faults()
            for t_end in self._fault_end.values():
                k = min(k, max(1, math.ceil((t_end - t) / dt - 1e-9)))
            if bank.idle:
                thrust_sum = 0.0
                if self._thrusting:  # all valves shut: zero wrench, once
                    d.ctrl[mjcf.ACT_THRUST] = 0.0
                    d.qfrc_applied[mjcf.DOF_BASE_TH] = 0.0
                    self._thrusting = False
            else:
                tb = bank.next_change(t)
                if tb < t + dt - 1e-12:
                    k = 1  # an edge inside this step: its exact open fractions
                    frac = bank.fractions(t, t + dt)
                else:
                    if tb - t < k * dt:
                        k = max(1, math.floor((tb - t) / dt + 1e-9))
                    frac = bank.states(t + 0.5 * dt)
                thrust = bank.force * (bank.gas.ratio * frac)
                thrust_sum = float(thrust.sum())
                w = self._wrench @ thrust
                d.ctrl[mjcf.ACT_THRUST] = w[:2]
                d.qfrc_applied[mjcf.DOF_BASE_TH] = w[2]
                self._thrusting = True
            near = t + dt > self._clear_until + 1e-12 and self._probe()
            if not near:
                k = min(k, math.floor((self._clear_until - t) / dt + 1e-9))
            if near:
                for _ in range(k):  # something is near: every step's contacts count
                    mujoco.mj_step(m, d)
                    self._n += 1
                    self._record_contacts()
            else:
                # No pair can touch before _clear_until: skip collision; with no
                # weld and no friction there is no constraint at all (nefc = 0).
                off = self._no_contact
                if not self._has_friction and not any(g.holding for g in self._grippers):
                    off |= self._no_constraint
                m.opt.disableflags |= off
                mujoco.mj_step(m, d, k)
                m.opt.disableflags &= ~off
                self._n += k
            if thrust_sum:
                impulse = thrust_sum * k * dt
                self._impulse += impulse
                bank.gas.consume(impulse)
                self._update_gas_mass()
            if self._thrusting:
                bank.prune(self.t)
            if self.t >= self._next_table_check - 1e-12:
                self._check_table()
        self._finish_closing()
        self._expire_faults()

    def _expire_faults(self) -> None:
        for valve, t_end in list(self._fault_end.items()):
            if self.t >= t_end - 1e-9:
                self._bank.stick(valve, None)
                del self._fault_end[valve]

    def _probe(self) -> bool:
        """Collision detection at the current state with every geom's margin at PROBE_MARGIN.

        Records what touches; True if some gap is below NEAR, else sets how long
        no pair can touch (`_clear_until`).
        """
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        # The midphase culls with bounding boxes compiled for margin 0: off for the probe.
        m.opt.disableflags |= self._no_midphase
        m.geom_margin[:] = mjcf.PROBE_MARGIN
        mujoco.mj_collision(m, d)
        m.geom_margin[:] = 0.0
        m.opt.disableflags &= ~self._no_midphase
        self._record_contacts()
        gap = float(d.contact.dist.min()) if d.ncon else 2.0 * mjcf.PROBE_MARGIN
        self._tau_probe = d.qfrc_applied[mjcf.DOF_JOINTS].copy()
        # Two points close at most at 2V + V_ACC + 2A t: no touch while
        # (2V + V_ACC) t + A t² < gap - NEAR.
        speed, acc = self._motion_bounds()
        b, room = 2.0 * speed + V_ACC, gap - NEAR
        clear = (2.0 * room / (b + math.sqrt(b * b + 4.0 * acc * room)) if room > 0 else 0.0)
        clear = min(CLEAR_MAX, clear)
        if clear < self.dt:
            return True
        self._clear_until = self.t + clear
        return False

    def _motion_bounds(self) -> tuple[float, float]:
        """Upper bounds on the speed and the acceleration of any point of any geom.

        From q̇ and the last step's q̈: a point at distance r along a chain moves at
        most Σ |ω| r and accelerates at most Σ (|α| + ω²) r, plus its root's.
        """
        v, a = self.data.qvel, self.data.qacc
        vo, ao = math.hypot(v[0], v[1]), math.hypot(a[0], a[1])
        w0, e0 = abs(v[2]), abs(a[2]) + v[2] * v[2]
        r = self._reach
        speed, acc = vo + w0 * r[0], ao + e0 * r[0]
        for arm, (i1, i2) in enumerate(((3, 4), (5, 6))):
            w1, w2 = v[2] + v[i1], v[2] + v[i1] + v[i2]
            e1, e2 = abs(a[2] + a[i1]) + w1 * w1, abs(a[2] + a[i1] + a[i2]) + w2 * w2
            l1, l2 = r[1 + arm]
            root = r[3 + arm]
            speed = max(speed, vo + w0 * root + abs(w1) * l1 + abs(w2) * l2)
            acc = max(acc, ao + e0 * root + e1 * l1 + e2 * l2)
        speed = max(speed, math.hypot(v[7], v[8]) + abs(v[9]) * r[5])
        acc = max(acc, math.hypot(a[7], a[8]) + (abs(a[9]) + v[9] * v[9]) * r[5])
        return speed, acc

    def _update_gas_mass(self) -> None:
        if self.imperfections.gas_mass:
            self.model.body_mass[self._base_id] = self._m0 - self._bank.gas.used

    # -- contacts -----------------------------------------------------------------
    def _record_contacts(self) -> bool:
        """Open and close contact events from MuJoCo's contact list; True if anything is near."""
        d = self.data
        ncon = d.ncon
        active = self._contacts.active
        if ncon == 0 and not active:
            return False
        touching: dict[tuple[int, int], tuple[float, int]] = {}
        if ncon:
            con = d.contact
            dist = con.dist
            hits = np.flatnonzero(dist < 0.0)
            if hits.size:
                geoms = con.geom
                for i in hits:
                    g1, g2 = int(geoms[i, 0]), int(geoms[i, 1])
                    key = (g1, g2) if g1 < g2 else (g2, g1)
                    depth = -float(dist[i])
                    if key not in touching or depth > touching[key][0]:
                        touching[key] = (depth, int(i))
        t = self.t
        for key in [k for k in active if k not in touching]:
            i = active.pop(key)
            self._events[i] = replace(self._events[i], t_end=t)
        for key, (depth, ci) in touching.items():
            if key in active:
                i = active[key]
                ev = self._events[i]
                if depth > ev.depth:
                    self._events[i] = replace(ev, depth=depth)
                continue
            kind, allowed = self._kind(key, d.contact.pos[ci])
            g1, g2 = key
            ev = ContactEvent(t=t, bodies=(self._body_name[g1], self._body_name[g2]),
                              geoms=(self._geom_name[g1], self._geom_name[g2]),
                              depth=depth, kind=kind, allowed=allowed)
            active[key] = len(self._events)
            self._events.append(ev)
            if not allowed:
                self._n_collisions += 1
        return ncon > 0

    def _kind(self, key: tuple[int, int], pos: np.ndarray) -> tuple[str, bool]:
        a, b = (self._owner[g] for g in key)
        owners = {a, b}
        if "edge" in owners:
            return "table_edge", False
        if "object" in owners:
            g = key[0] if self._owner[key[0]] != "object" else key[1]
            if g in self._gripper_geom:
                arm = self._gripper_geom.index(g)
                mujoco.mj_kinematics(self.model, self.data)
                gp = self.data.site_xpos[self._grip_site[arm], :2]
                if math.dist(gp, pos[:2]) <= self._grip_zone:
                    return "gripper", True
            return "robot_object", False
        if owners == {"arm1", "arm2"}:
            return "arm_arm", False
        return "arm_base", False

    # -- grasp --------------------------------------------------------------------
    def _finish_closing(self) -> None:
        t = self.t
        for arm, g in enumerate(self._grippers):
            if g.closing_done is not None and t >= g.closing_done - 1e-9:
                g.closing_done = None
                g.closed = True
                self._try_attach(arm)

    def _grasp_errors(self, arm: int) -> tuple[float, float]:
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        ee = d.site_xpos[self._ee_site[arm], :2]
        gp = d.site_xpos[self._grip_site[arm], :2]
        link = d.xmat[self._ee_body[arm]]
        link_angle = math.atan2(link[3], link[0])
        obj_angle = float(d.qpos[mjcf.OBJECT_QPOS[2]])
        return (math.dist(ee, gp),
                abs(wrap(link_angle - (obj_angle + self._approach_angle))))

    def _try_attach(self, arm: int) -> None:
        pos_err, ang_err = self._grasp_errors(arm)
        ok = pos_err <= self._tol and ang_err <= self._tol_angle
        self._events.append(GraspEvent(t=self.t, arm=arm, success=ok,
                                       reason="attached" if ok else "outside tolerance",
                                       position_error=pos_err, angle_error=ang_err))
        if ok:
            self._set_holding(arm, True)

    def _set_holding(self, arm: int, hold: bool) -> None:
        """Weld (or release) the object to link 2 of `arm` at their current relative pose."""
        m, d = self.model, self.data
        w = self.index.weld[arm]
        if hold:
            mujoco.mj_kinematics(m, d)
            b1, b2 = self._ee_body[arm], self._obj_id
            # MuJoCo's weld: body1 point R1·relpos + p1 = body2 anchor (here its origin),
            # and q1·relquat = q2 (engine_core_constraint.c).
            relpos = d.xmat[b1].reshape(3, 3).T @ (d.xpos[b2] - d.xpos[b1])
            q1inv = np.zeros(4)
            mujoco.mju_negQuat(q1inv, d.xquat[b1])
            relquat = np.zeros(4)
            mujoco.mju_mulQuat(relquat, q1inv, d.xquat[b2])
            m.eq_data[w, 0:3] = 0.0
            m.eq_data[w, 3:6] = relpos
            m.eq_data[w, 6:10] = relquat
            m.eq_data[w, 10] = 1.0
        d.eq_active[w] = 1 if hold else 0
        self._clear_until = 0.0  # which pairs may collide changed: probe again
        # The weld carries the grasp: that link 2 no longer collides with the object.
        aff = mjcf.HOLDING_AFFINITY if hold else mjcf.ROBOT_AFFINITY
        for g in self._link2_geoms[arm]:
            m.geom_conaffinity[g] = aff
        self._grippers[arm].holding = hold

    # -- table --------------------------------------------------------------------
    def _check_table(self) -> None:
        """Count entries into the keep-out margin, once per entry, per member."""
        d = self.data
        self._next_table_check = self.t + TABLE_CHECK_PERIOD
        kx, ky = self._keep
        qp = d.qpos
        mujoco.mj_kinematics(self.model, d)
        r = self.cfg.base.link_radius
        members = (
            ("base", _rect_out(self._base_corners, qp[0], qp[1], qp[2], kx, ky)),
            ("object", _rect_out(self._obj_corners, *qp[mjcf.OBJECT_QPOS], kx, ky)),
        )
        arms = []
        for a in (0, 1):
            e, s = d.xpos[self._ee_body[a]], d.site_xpos[self._ee_site[a]]
            arms.append(max(abs(e[0]), abs(s[0])) + r > kx or max(abs(e[1]), abs(s[1])) + r > ky)
        for name, out in (*members, ("arm1", arms[0]), ("arm2", arms[1])):
            if out and not self._outside.get(name, False):
                self._violations += 1
            self._outside[name] = out


def _rect_out(corners: list[tuple[float, float]], x: float, y: float, th: float,
              kx: float, ky: float) -> bool:
    """True if any corner of a rectangle at pose (x, y, θ) lies outside |x| ≤ kx, |y| ≤ ky."""
    c, s = math.cos(th), math.sin(th)
    return any(abs(x + c * px - s * py) > kx or abs(y + s * px + c * py) > ky
               for px, py in corners)
