"""Process-model pieces of the mission EKF: state layout, valve impulses, composite body.

Kept apart from the filter (ekf_core.py) because they are plain physics
of the testbed, testable on their own:

- `ValveSchedule`: the valve on-times actually commanded (ValveCommand) turned
  into the time each valve is OPEN within any interval, with the valve
  delays of cfg.thrusters (a pulse gives thrust over
  [t + open_delay, t + on_time + close_delay); back-to-back full periods keep
  the valve open without a gap), and the body-frame wrench per unit of open
  time.
- `valve_wrench_matrix`: body-frame (fx, fy, moment about O) per valve at full
  force. It is the effectiveness matrix of control/allocation.py taken about O
  instead of the centroid; estimation does not import control, so this tiny
  pure function lives here (candidate to move into testbed.model).
- `composite_params`: the base with the grasped rod welded to it (the
  composite of the task phase), as RobotParams for DualArmModel.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from testbed.config import TestbedConfig
from testbed.messages import ValveCommand
from testbed.model import RobotParams
from testbed.model.thrusters import effectiveness_matrix

# -- state layout (n = 23) ------------------------------------------------------
# q and q̇ in the paper's order (θ1, θ2, θ1', θ2', θ0, X0, Y0), so the
# robot block is the model's own coordinates.
Q = slice(0, 7)
QD = slice(7, 14)
JOINTS = slice(0, 4)
JOINT_RATES = slice(7, 11)
TH0, X0, Y0 = 4, 5, 6
TH0D, X0D, Y0D = 11, 12, 13
BIAS = 14  # gyro bias, rad/s
DIST = slice(15, 17)  # constant base disturbance acceleration, table frame, m/s² (tilt)
OBJ = slice(17, 20)  # object pose (x, y, θ)
OBJD = slice(20, 23)  # object velocity
OBJ_TH = 19
NX = 23
BASE_POSE = [X0, Y0, TH0]  # index order of a base PoseObservation (x, y, θ)
OBJ_POSE = [17, 18, 19]
STATE_NAMES = ("theta1", "theta2", "theta1p", "theta2p", "theta0", "X0", "Y0",
               "theta1_rate", "theta2_rate", "theta1p_rate", "theta2p_rate", "theta0_rate",
               "X0_rate", "Y0_rate", "gyro_bias", "dist_x", "dist_y",
               "obj_x", "obj_y", "obj_theta", "obj_vx", "obj_vy", "obj_omega")

_J = np.array([[0.0, -1.0], [1.0, 0.0]])  # d/dθ R(θ) = R(θ) J


def valve_wrench_matrix(cfg: TestbedConfig) -> np.ndarray:
    """(3, n_valves): body-frame force (fx, fy) and moment about O of each valve at full force.

    The moment is about O (not the centroid) because θ0's generalized force in
    the model's coordinates is the moment about O (DualArmModel.force_map);
    so the mapping does not depend on the (uncertain) centroid at all.
    """
    valves = cfg.thrusters.valve
    B = effectiveness_matrix(np.array([v.position for v in valves]), np.array([v.direction for v in valves]),
                             np.zeros(2))
    return B * np.array([v.force for v in valves])


class ValveSchedule:
    """Open windows of every valve from the commands applied; open time over any interval.

    Uses the nominal delays of cfg.thrusters (the estimator does not know a
    valve's individual scatter; the process noise covers it). Commands older
    than `keep` seconds are forgotten.
    """

    def __init__(self, cfg: TestbedConfig, keep: float = 1.0):
        t = cfg.thrusters
        self.n = len(t.valve)
        self.period = float(t.pwm_period)
        self.open_delay = float(t.open_delay)
        self.close_delay = float(t.close_delay)
        self.wrench = valve_wrench_matrix(cfg)  # (3, n) at full force
        self.forces = np.array([v.force for v in t.valve])
        self.keep = float(keep)
        # [t, coil_off (n,), open_start (n,), open_end (n,), earliest start, latest end]
        self._cmds: list[list] = []
        self.closed = np.zeros(self.n)  # `open_time` when no command's window meets the interval

    def reset(self) -> None:
        self._cmds = []

    def command(self, cmd: ValveCommand) -> None:
        """Coil i on over [cmd.t, cmd.t + on_times[i]); replaces the old signal from cmd.t on."""
        on = np.asarray(cmd.on_times, dtype=float)
        if on.shape != (self.n,):
            raise ValueError(f"ValveCommand.on_times: expected shape ({self.n},), got {on.shape}")
        if not np.all(np.isfinite(on)) or np.any(on < 0):
            raise ValueError(f"ValveCommand.on_times: must be finite and >= 0 s, got {on.tolist()}")
        t0 = float(cmd.t)
        if not math.isfinite(t0):
            raise ValueError(f"ValveCommand.t: must be finite, got {cmd.t!r}")
        on = np.minimum(on, float(cmd.period) if cmd.period > 0 else on)
        coil_off = t0 + on
        start = np.where(on > 0, t0 + self.open_delay, np.inf)
        end = np.where(on > 0, coil_off + self.close_delay, -np.inf)
        # Drop commands that start at or after this one (a re-sent period).
        while self._cmds and self._cmds[-1][0] >= t0 - 1e-12:
            self._cmds.pop()
        if self._cmds:
            prev = self._cmds[-1]
            # Coil still on at t0 and on again now: no edge, no delay (valve stays open).
            cont = (prev[1] >= t0 - 1e-9) & (on > 0) & (prev[2] < t0)
            start = np.where(cont, t0, start)
            cut = prev[1] > t0  # the new command ends the old coil signal at t0
            new_end = np.where(cont, t0, np.where(cut, t0 + self.close_delay, prev[3]))
            prev[3] = np.minimum(prev[3], new_end)
            prev[1] = np.minimum(prev[1], t0)
            start = np.maximum(start, np.where(np.isfinite(prev[3]), prev[3], start))
            prev[4], prev[5] = _span(prev[2], prev[3])
        self._cmds.append([t0, coil_off, start, end, *_span(start, end)])
        while len(self._cmds) > 1 and self._cmds[0][0] < t0 - self.keep:
            self._cmds.pop(0)

    def open_time(self, ta: float, tb: float) -> np.ndarray:
        """(n,) seconds each valve is open within [ta, tb). Time only moves forward here
        (the filter predicts forward; late measurements are fused without re-predicting),
        so commands whose windows closed before ta are forgotten (the last one is kept for
        the no-gap continuation of full periods)."""
        cmds = self._cmds
        while len(cmds) > 1 and cmds[0][5] <= ta:
            cmds.pop(0)
        out = None
        for _, _, s, e, smin, emax in cmds:
            if emax <= ta or smin >= tb:
                continue  # nothing open in this command's windows then (the usual case)
            o = np.clip(np.minimum(e, tb) - np.maximum(s, ta), 0.0, None)
            out = o if out is None else out + o
        return self.closed if out is None else out


def _span(start: np.ndarray, end: np.ndarray) -> tuple[float, float]:
    """(earliest start, latest end) of the non-empty windows; (inf, -inf) if none."""
    ok = end > start
    if not ok.any():
        return math.inf, -math.inf
    return float(start[ok].min()), float(end[ok].max())


def composite_params(params: RobotParams, mass: float, inertia: float,
                     offset: np.ndarray) -> RobotParams:
    """The base with a rigid body (mass, inertia about its centre) at body point `offset`.

    The grasped rod is welded to the end-effectors; for the dynamics its mass
    joins the base (parallel-axis theorem): a new base mass, centroid and
    inertia about that centroid. The arms stay as they are (the task phase
    holds the joints).
    """
    c = np.array([params.x_co, params.y_co])
    r = np.asarray(offset, dtype=float)[:2]
    m = params.m0 + mass
    cn = (params.m0 * c + mass * r) / m
    inertia_new = (params.I0 + params.m0 * float((c - cn) @ (c - cn))
                   + inertia + mass * float((r - cn) @ (r - cn)))
    return replace(params, m0=m, I0=inertia_new, x_co=float(cn[0]), y_co=float(cn[1]))


def attached_pose(base: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose (x, y, θ) of a body attached at body-frame `offset` (x, y, φ) to the base pose
    (X0, Y0, θ0), and its 3×3 Jacobian with respect to (X0, Y0, θ0)."""
    x, y, th = base
    c, s = math.cos(th), math.sin(th)
    ox, oy, phi = offset
    px, py = c * ox - s * oy, s * ox + c * oy
    G = np.array([[1.0, 0.0, -py], [0.0, 1.0, px], [0.0, 0.0, 1.0]])
    return np.array([x + px, y + py, th + phi]), G


def pose_from_points(points: np.ndarray, body_points: np.ndarray, cov: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Rigid pose (x, y, θ) from two measured points of known body coordinates, and its
    3×3 covariance from the points' 4×4 one (the left inverse of ∂points/∂pose, so a
    rank-3 covariance from a pose fit maps back to that fit's covariance exactly)."""
    p = np.asarray(points, dtype=float).reshape(2, 2)
    g = np.asarray(body_points, dtype=float).reshape(2, 2)
    d, e = p[1] - p[0], g[1] - g[0]
    th = math.atan2(d[1], d[0]) - math.atan2(e[1], e[0])
    c, s = math.cos(th), math.sin(th)
    R = np.array([[c, -s], [s, c]])
    mg = g.mean(axis=0)
    centre = p.mean(axis=0) - R @ mg
    a = np.array([-d[1], d[0]]) / float(d @ d)  # ∂θ/∂p2 (= -∂θ/∂p1)
    dth = np.concatenate((-a, a))  # (4,)
    Jc = 0.5 * np.hstack((np.eye(2), np.eye(2))) - np.outer(R @ _J @ mg, dth)
    Jp = np.vstack((Jc, dth))  # (3, 4)
    return np.array([centre[0], centre[1], th]), Jp @ np.asarray(cov, float) @ Jp.T
