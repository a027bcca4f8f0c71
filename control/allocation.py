"""Thruster allocation: the base wrench (fx, fy, τz) to per-valve thrusts, minimum gas.

The control laws ask for a force in body components at the base centroid and a
torque about it (u's fcx, fcy, τc, docs/architecture.md §3). The valves can only push, each
up to its own force F_i, so the allocation is the linear programme

    minimise Σ t_i   subject to   B t = w,   0 <= t <= F                  (LP)

(gas mass = impulse / (Isp g0) and every valve has the same Isp, so Σ t_i is
the gas flow). B (3 × n) is the effectiveness matrix built PX4-style from each
valve's position r_i in C_B and unit force direction d_i: column i is
(d_ix, d_iy, (r_i - c) × d_i) with c the centroid.

Why not call `scipy.optimize.linprog` every tick: HiGHS costs about a
millisecond per call (benchmarks/bench_allocation.py measures it), a large
slice of the 20 ms base-control period on a 2-core machine that also runs the
estimator and the mock. The LP is tiny and only its right-hand side w changes,
so it is solved exactly by enumeration of its optimal bases, computed once:

- Bounded-variable simplex theory: when (LP) is feasible it has an optimal
  basic solution, a set S of 3 columns with B_S invertible, every other
  variable at one of its bounds, and reduced costs d_j = 1 - b_jᵀ B_S^-T 1 of
  the right sign (d_j > 0: t_j at 0; d_j < 0: t_j at F_j; d_j = 0: either).
- The reduced costs do not depend on w or F, so the dual-feasible
  (basis, bound pattern) pairs form a fixed finite list. For a given w each
  pair gives t(w) = P_k w + q_k; any pair whose t is within the bounds is
  primal and dual feasible, hence an LP optimum (strong duality). The list
  contains every basis the simplex method could finish on, so some pair is
  feasible whenever (LP) is: the enumeration is exact, not a heuristic.
- The feasible wrenches form the zonotope Z = B [0, F]; its facets have the
  normals b_i × b_j, so membership, and the largest feasible scaling of the
  force at a fixed torque, are one matrix product and a ratio test.

When several pairs are optimal (ties are generic here: two +x valves with
opposite torque arms and two +y valves can trade torque at equal gas), the
returned thrusts are the mean of the optimal vertices. A convex combination of
optima is an optimum; the mean is deterministic and treats symmetric valves
alike, so a symmetric layout shares load evenly instead of loading one valve
to its limit as a simplex vertex would. The LP itself (`min_gas_lp`) remains
the reference the tests compare against, and the fallback if the enumeration
would be too large (many valves) or misses numerically.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from testbed.config import ConfigError, Problem, TestbedConfig
from testbed.model.thrusters import effectiveness_matrix

# Above this many (basis, bound pattern) pairs the vectorised enumeration stops
# paying off against HiGHS; 8 valves give a few hundred at most.
_MAX_CANDIDATES = 20000
# Relative tolerances: reduced costs are O(1) (cost 1 per N), wrenches O(F).
_TOL_DUAL = 1e-9
_TOL_PRIMAL = 1e-9


@dataclass(frozen=True)
class Allocation:
    """Thrusts for one requested wrench; wrenches are (fx, fy, τz), body frame at the centroid."""

    thrusts: np.ndarray  # N, (n,), each within [0, F_i]
    achieved: np.ndarray  # (3,) B @ thrusts
    requested: np.ndarray  # (3,)
    saturated: bool  # True when the request was scaled down to fit
    force_scale: float  # in [0, 1]: achieved force = force_scale * requested force
    torque_scale: float  # in [0, 1]: achieved torque = torque_scale * requested torque

    @property
    def total_thrust(self) -> float:
        """Σ t_i in N: the gas flow is this / (Isp g0)."""
        return float(self.thrusts.sum())


@dataclass(frozen=True)
class WrenchLimits:
    """What the valves can do, for the control layer to set its limits.

    Directional maxima are pure wrenches (the other two components zero);
    `force_isotropic` is the largest force magnitude reachable in every
    direction at zero torque (see `ThrusterAllocator.isotropic_force`).
    """

    fx_pos: float  # N, along +e_x
    fx_neg: float  # N, along -e_x (a magnitude)
    fy_pos: float
    fy_neg: float
    torque_pos: float  # N m, counter-clockwise
    torque_neg: float  # N m, clockwise (a magnitude)
    force_isotropic: float  # N

    @property
    def force_x(self) -> float:
        """Symmetric limit along e_x: min of both directions."""
        return min(self.fx_pos, self.fx_neg)

    @property
    def force_y(self) -> float:
        return min(self.fy_pos, self.fy_neg)

    @property
    def torque(self) -> float:
        return min(self.torque_pos, self.torque_neg)


def min_gas_lp(B: np.ndarray, limits: np.ndarray, wrench: np.ndarray) -> np.ndarray | None:
    """Reference solution of (LP) by HiGHS; None when the wrench is infeasible."""
    from scipy.optimize import linprog  # noqa: PLC0415 - only the reference and fallback need it

    n = B.shape[1]
    bounds = list(zip(np.zeros(n), limits, strict=True))
    res = linprog(np.ones(n), A_eq=B, b_eq=wrench, bounds=bounds, method="highs")
    return res.x if res.status == 0 else None


def _facet_normals(B: np.ndarray) -> np.ndarray:
    """Unit outward normals (both signs) of the zonotope B [0, F]: b_i × b_j, deduplicated."""
    normals = []
    for i, j in itertools.combinations(range(B.shape[1]), 2):
        nv = np.cross(B[:, i], B[:, j])
        norm = np.linalg.norm(nv)
        if norm > 1e-9:
            normals.append(nv / norm)
    N = np.array(normals)
    # Canonical sign (first non-zero component positive) so n and -n dedupe.
    first = np.argmax(np.abs(N) > 1e-9, axis=1)
    N *= np.sign(N[np.arange(len(N)), first])[:, None]
    # Dedupe on rounded copies but keep exact normals: a rounded normal would
    # give a supporting half-space slightly off the facet, so Z would grow.
    _, keep = np.unique(np.round(N, 9), axis=0, return_index=True)
    N = N[np.sort(keep)]
    return np.vstack([N, -N])


class ThrusterAllocator:
    """Minimum-gas allocation of a body wrench to the valves of `cfg.thrusters`.

    `centroid` (x, y in C_B) defaults to the nominal `cfg.robot.centroid`; pass
    an estimated one to allocate about it. Valve order is `cfg.thrusters.valve`.
    """

    def __init__(self, cfg: TestbedConfig, centroid: tuple[float, float] | None = None):
        valves = cfg.thrusters.valve
        self.names: tuple[str, ...] = tuple(v.name for v in valves)
        c = np.asarray(cfg.robot.centroid if centroid is None else centroid, dtype=float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"centroid must be two finite numbers (x, y) in C_B, got {centroid!r}")
        self.centroid = c
        self._B = effectiveness_matrix(np.array([v.position for v in valves]),
                                       np.array([v.direction for v in valves]), c)
        self._B.setflags(write=False)
        self._nominal = np.array([v.force for v in valves], dtype=float)
        rank = np.linalg.matrix_rank(self._B, tol=1e-9)
        if rank < 3:
            raise ConfigError("<thrusters>", [Problem(
                "thrusters.valve",
                f"the valves span only {rank} of the 3 wrench components (fx, fy, τz) about the "
                f"centroid {tuple(c)}: add valves with other directions or lever arms")])
        self._normals = _facet_normals(self._B)
        self._build_candidates()
        self.set_force_scale(None)

    # -- set-up --------------------------------------------------------------
    def _build_candidates(self) -> None:
        """The dual-feasible (basis, bound pattern) pairs; they depend on B only."""
        B, n = self._B, self._B.shape[1]
        bases, Pinv, uppers = [], [], []
        for S in itertools.combinations(range(n), 3):
            BS = B[:, S]
            if abs(np.linalg.det(BS)) < 1e-9:
                continue
            inv = np.linalg.inv(BS)
            y = inv.T @ np.ones(3)  # simplex multipliers for unit costs
            nonbasic = [j for j in range(n) if j not in S]
            d = 1.0 - B[:, nonbasic].T @ y
            # Zero reduced cost: both bounds are dual feasible; keep both.
            choices = [(False,) if dj > _TOL_DUAL else (True,) if dj < -_TOL_DUAL else (False, True)
                       for dj in d]
            for pattern in itertools.product(*choices):
                up = np.zeros(n, dtype=bool)
                up[[j for j, u in zip(nonbasic, pattern, strict=True) if u]] = True
                bases.append(S)
                Pinv.append(inv)
                uppers.append(up)
                if len(bases) > _MAX_CANDIDATES:
                    self._cand = None
                    return
        self._cand = (np.array(bases), np.array(Pinv), np.array(uppers))

    def set_force_scale(self, scale: np.ndarray | None) -> None:
        """Scale each valve's force limit (e.g. measured supply pressure / nominal); None = 1."""
        n = len(self._nominal)
        s = np.ones(n) if scale is None else np.asarray(scale, dtype=float)
        if s.shape != (n,) or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"force scale must be {n} finite numbers >= 0, got {scale!r}")
        self._F = self._nominal * s
        # Support function of Z = B [0, F] on every facet normal: h = Σ F_i max(0, nᵀ b_i).
        self._h = np.maximum(self._normals @ self._B, 0.0) @ self._F
        self._tol = _TOL_PRIMAL * max(float(self._F.max()), 1e-12)
        self._limits = self._compute_limits()
        if self._cand is None:
            self._P = self._q = None
            return
        bases, Pinv, uppers = self._cand
        K = len(bases)
        # t(w) = P_k w + q_k: basic rows B_S^-1 (w - B_U F_U), upper-bound rows F_U, others 0.
        P = np.zeros((K, n, 3))
        q = np.where(uppers, self._F, 0.0)
        rhs_off = q @ self._B.T  # (K, 3): B_U F_U
        rows = np.arange(K)[:, None]
        P[rows, bases] = Pinv
        q[rows, bases] = -np.einsum("kij,kj->ki", Pinv, rhs_off)
        self._P = P.reshape(K * n, 3)
        self._q = q

    # -- properties ----------------------------------------------------------
    @property
    def effectiveness(self) -> np.ndarray:
        """B (3 × n), read-only: thrusts in N to (fx, fy, τz) at the centroid."""
        return self._B

    @property
    def force_limits(self) -> np.ndarray:
        """F_i in N (nominal × force scale)."""
        return self._F.copy()

    @property
    def n_candidates(self) -> int:
        """Number of precomputed optimal-basis candidates (0: HiGHS is used instead)."""
        return 0 if self._cand is None else len(self._cand[0])

    # -- geometry of the feasible set ----------------------------------------
    def feasible(self, wrench: np.ndarray) -> bool:
        """Whether B t = wrench has a solution with 0 <= t <= F."""
        return bool(np.all(self._normals @ wrench <= self._h + self._tol))

    def _ray(self, w0: np.ndarray, d: np.ndarray, s_max: float = 1.0) -> float:
        """Largest s in [0, s_max] with w0 + s d feasible (w0 feasible)."""
        nd = self._normals @ d
        slack = self._h - self._normals @ w0
        pos = nd > 1e-15
        if not np.any(pos):
            return s_max
        return float(np.clip(np.min(slack[pos] / nd[pos]), 0.0, s_max))

    def isotropic_force(self, torque: float = 0.0) -> float:
        """Largest |f| such that (f, torque) is feasible for every direction of f (0 if none)."""
        w0 = np.array([0.0, 0.0, torque])
        if not self.feasible(w0):
            return 0.0
        nxy = np.hypot(self._normals[:, 0], self._normals[:, 1])
        slack = self._h - self._normals @ w0
        m = nxy > 1e-12
        return float(max(0.0, np.min(slack[m] / nxy[m])))

    def _compute_limits(self) -> WrenchLimits:
        def reach(axis: int, sign: float) -> float:
            d = np.zeros(3)
            d[axis] = sign
            return self._ray(np.zeros(3), d, s_max=np.inf)

        return WrenchLimits(reach(0, 1), reach(0, -1), reach(1, 1), reach(1, -1),
                            reach(2, 1), reach(2, -1), self.isotropic_force(0.0))

    def max_wrench(self) -> WrenchLimits:
        """Pure-wrench maxima and the isotropic force, at the current force limits."""
        return self._limits

    # -- allocation ----------------------------------------------------------
    def allocate(self, force_body: np.ndarray, torque: float) -> Allocation:
        """Minimum-gas thrusts for (force_body, torque); on saturation keep the torque.

        If the request is infeasible the force is scaled by the largest
        s in [0, 1] that fits with the full torque; if the torque alone does
        not fit, the force is dropped and the torque scaled to fit. Both
        scales are reported, with `saturated`.
        """
        f = np.asarray(force_body, dtype=float)
        if f.shape != (2,) or not np.all(np.isfinite(f)):
            raise ValueError(
                f"force_body must be 2 finite numbers (fx, fy) in N, got {force_body!r}")
        tau = float(torque)
        if not np.isfinite(tau):
            raise ValueError(f"torque must be a finite number in N m, got {torque!r}")
        requested = np.array([f[0], f[1], tau])
        s = r = 1.0
        w = requested
        if not self.feasible(requested):
            w0 = np.array([0.0, 0.0, tau])
            if self.feasible(w0):
                s = self._ray(w0, np.array([f[0], f[1], 0.0]))
            else:
                s = 0.0
                r = self._ray(np.zeros(3), w0)
            w = np.array([s * f[0], s * f[1], r * tau])
        t = self._solve(w)
        return Allocation(thrusts=t, achieved=self._B @ t, requested=requested,
                          saturated=(s < 1.0 or r < 1.0), force_scale=s, torque_scale=r)

    def _solve(self, w: np.ndarray) -> np.ndarray:
        """Minimum-gas thrusts for a feasible wrench w (see the module docstring)."""
        if self._P is not None:
            T = (self._P @ w).reshape(self._q.shape) + self._q
            ok = np.all((T >= -self._tol) & (T <= self._F + self._tol), axis=1)
            if np.any(ok):
                return np.clip(T[ok].mean(axis=0), 0.0, self._F)
        # Many valves, or w on the surface of Z beyond the tolerance: the LP decides.
        t = min_gas_lp(self._B, self._F, w)
        return np.zeros(len(self._F)) if t is None else np.clip(t, 0.0, self._F)
