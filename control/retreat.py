"""The collision-free straight-line retreat of the paper's §4.1 (Cases 1-4, (5)-(8)).

Before any alignment the robot moves away from the rod Σ_O by one straight
translation with locked joints and no rotation (P1), until the swept region
Γ(r_co*) is ε_A from the rod (5). The direction depends on where Σ_O lies
relative to co(Σ_R), the convex hull of the Fig. 3 robot (arms as segments,
base a rectangle; `RobotGeometry.convex_hull`):

* Case 1, no common interior points: η is the normal of a line separating
  Σ_O and co(Σ_R), directed toward the hull; the robot moves along η.
* Case 2, partly inside: an exit edge E and v with (6) P_v(Σ_O ∩ co) ⊂ int(E);
  the robot moves along −v (the rod leaves through E, moving along +v in the
  robot's frame). The OCR's "E ∩ Σ_O = ∅" cannot hold for the edge the rod
  crosses; every exit edge is tried, the one it crosses included.
* Case 3, inside: E is the exit edge of the domain D ⊂ co(Σ_R) containing
  Σ_O, v satisfies (7) P_v(Σ_O) ⊂ int(E) and (8) co(Σ_O ∪ P_v(Σ_O)) ∩ Σ_R = ∅.
* Case 4, inside with no such v: change the joint angles only (base held),
  growing D_j ⊂ D_{j+1}, until (7)-(8) hold; or report that no admissible
  change exists.

Every paper condition is evaluated on a grid of directions; a direction is
kept only if the rod, swept along it relative to the robot until it is
outside Γ, also clears the actual members (capsules, discs, base) by the
boundary layer, which implies (8) with the layer and also covers the jaws
that stick out of the Fig. 3 hull. Of the admissible cone the middle is taken
(largest margin to both sides). The plan is then verified by sampling the
translation with `RobotGeometry.clearances`.

Clearance rule: a translation keeps the rod at least min(layer, d0) from the
robot, d0 the gap at its start (it never brings the rod closer than the layer,
nor than it already is). An arm movement (Case 4) near the rod must keep the
full boundary layer at every instant (requirement (a) with the layer), so it
is refused when the rod is already inside the layer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from scipy.optimize import brentq
from shapely.geometry import MultiPoint, Point, Polygon
from shapely.geometry.polygon import orient

from testbed.model.geometry import Hull, HullEdge, JointBounds, Pose, RobotGeometry

N_DIRECTIONS = 360  # direction grid: 1° steps
JOINT_STEP = math.radians(1.0)  # joint-path sampling for Case 4
PATH_STEP = 0.002  # m, translation sampling in the verification
AREA_TOL = 1e-9  # m², "no common interior points" / containment tolerance
MAX_JOINT_CANDIDATES = 150  # Case 4 joint targets tried, smallest change first
COARSE_DIRECTIONS = 72  # 5° grid for screening Case 4 targets
MIN_CONE = math.radians(5.0)  # preferred width of the admissible cone after a Case 4 change


@dataclass(frozen=True)
class RetreatPlan:
    """What the supervisor executes before the alignment rotation (P1).

    Order: first the `joint_targets` (Case 4; each a (θ1, θ2, θ1', θ2') setting
    reached by a straight joint-space move with the base held), then a
    translation of `distance` metres along `direction` (table frame unit
    vector) with the joints locked and no rotation. `case` is 0 when no
    retreat is needed (Γ(r_co) is already ≥ ε_A from the rod).
    """

    case: int
    feasible: bool
    direction: tuple[float, float]
    distance: float
    joint_targets: tuple[tuple[float, float, float, float], ...] = ()
    exit_edge: HullEdge | None = None
    cone: tuple[float, float] | None = None  # admissible translation angles (rad, table frame), CCW
    clearance: float = math.inf  # least robot-rod gap along the verified joint moves and translation
    reason: str = ""
    final_q: tuple[float, ...] = field(default=(), repr=False)  # q after the plan (for checks)


# -- helpers --------------------------------------------------------------------
def _directions(n: int) -> np.ndarray:
    a = np.arange(n) * (2.0 * math.pi / n)
    return np.c_[np.cos(a), np.sin(a)]


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def swept_rod(obj: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """CCW vertices of co(Σ_O ∪ (Σ_O + shift)): the set a convex rod sweeps under a translation."""
    hull = orient(MultiPoint(np.vstack((obj, obj + shift))).convex_hull, 1.0)
    return np.asarray(hull.exterior.coords)[:-1]


def projection_ok(points: np.ndarray, edge: HullEdge, v: np.ndarray, margin: float = 1e-6) -> np.ndarray:
    """(6)/(7) for every direction in v (n, 2): P_v(points) ⊂ int(E), moving forward along v.

    The projection of p along v onto L(E) is e0 + τ (e1 − e0) with
    τ = cross(p − e0, v) / cross(e1 − e0, v); v must also cross E outward
    (the hull is CCW, so its outward normal is (t_y, −t_x)).
    """
    e0, e1 = np.array(edge.start), np.array(edge.end)
    t = e1 - e0
    den = _cross2(t[None], v)  # (n,)
    outward = v @ np.array([t[1], -t[0]])
    rel = points - e0  # (k, 2)
    num = rel[None, :, 0] * v[:, None, 1] - rel[None, :, 1] * v[:, None, 0]  # (n, k)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = num / den[:, None]
    m = margin / max(edge.length, 1e-12)
    return (outward > 1e-9) & np.all((tau > m) & (tau < 1.0 - m), axis=1)


def _arcs(ok: np.ndarray) -> list[tuple[int, int]]:
    """Maximal circular runs of True as (start index, length), longest first."""
    n = len(ok)
    if ok.all():
        return [(0, n)]
    if not ok.any():
        return []
    s = int(np.argmin(ok))  # a False: start scanning after it so no run wraps
    runs, i = [], 0
    while i < n:
        k = (s + 1 + i) % n
        if ok[k]:
            j = i
            while j < n and ok[(s + 1 + j) % n]:
                j += 1
            runs.append((k, j - i))
            i = j
        else:
            i += 1
    return sorted(runs, key=lambda r: -r[1])


@dataclass(frozen=True)
class _Direction:
    d: np.ndarray  # robot translation direction, unit
    cone: tuple[float, float]
    edge: HullEdge | None


class _Solver:
    """Direction search for one configuration (q, rod)."""

    def __init__(self, geom: RobotGeometry, q: np.ndarray, obj: np.ndarray, layer: float,
                 required: float, n_dirs: int):
        self.geom, self.q, self.obj, self.layer = geom, q, obj, layer
        self.required = required
        self.D = _directions(n_dirs)
        self.step = 2.0 * math.pi / n_dirs
        self.hull: Hull = geom.convex_hull(q)
        self.obj_poly = Polygon(obj)
        gamma = geom.swept_region(q, layer)
        c = np.array(gamma.centre)
        # Long enough that the swept rod ends outside Γ ⊇ robot: beyond it nothing can be met.
        self.sweep_len = gamma.radius + float(np.max(np.linalg.norm(obj - c, axis=1))) + 0.05
        self._sweep_cache: dict[int, bool] = {}

    def classify(self) -> tuple[int, Polygon | None]:
        co = self.hull.polygon
        inter = co.intersection(self.obj_poly)
        if inter.area <= AREA_TOL:
            return 1, None
        if self.obj_poly.difference(co).area <= AREA_TOL:
            return 3, inter
        return 2, inter

    def domain(self) -> Polygon | None:
        faces = self.geom.domains(self.q, self.hull)
        best = max(faces, key=lambda f: f.intersection(self.obj_poly).area, default=None)
        return best

    def domain_exit_edges(self, D: Polygon) -> list[HullEdge]:
        return [e for e in self.hull.exit_edges()
                if D.boundary.intersection(e.line()).length > 1e-9]

    def sweep_clear(self, k: int) -> bool:
        if k not in self._sweep_cache:
            verts = swept_rod(self.obj, -self.sweep_len * self.D[k])
            gap = self.geom.polygon_clearance(self.q, verts)[0]
            self._sweep_cache[k] = gap >= self.required - 1e-9
        return self._sweep_cache[k]

    def _best(self, paper_ok: np.ndarray, edge: HullEdge | None) -> list[_Direction]:
        ok = paper_ok.copy()
        for k in np.flatnonzero(paper_ok):
            ok[k] = self.sweep_clear(int(k))
        out = []
        for start, length in _arcs(ok):
            a0 = start * self.step
            mid = a0 + 0.5 * (length - 1) * self.step
            out.append((length, _Direction(np.array([math.cos(mid), math.sin(mid)]),
                                           (a0, a0 + (length - 1) * self.step), edge)))
        return [d for _, d in out]

    def solve(self) -> tuple[int, list[_Direction]]:
        """(case 1..4, admissible directions best first); empty for Case 4."""
        case, inter = self.classify()
        D = self.D
        if case == 1:
            H = np.asarray(self.hull.polygon.exterior.coords)[:-1]
            sep = (D @ H.T).min(axis=1) >= (D @ self.obj.T).max(axis=1) - 1e-12
            return 1, self._best(sep, None)
        cands: list[tuple[float, _Direction]] = []
        if case == 2:
            K = np.asarray(orient(inter, 1.0).exterior.coords)[:-1] if isinstance(inter, Polygon) \
                else np.asarray(inter.convex_hull.exterior.coords)[:-1]
            for e in self.hull.exit_edges():
                for d in self._best(projection_ok(K, e, -D), e):
                    cands.append((d.cone[1] - d.cone[0], d))
            cands.sort(key=lambda x: -x[0])
            return 2, [d for _, d in cands]
        Dom = self.domain()
        edges = self.domain_exit_edges(Dom) if Dom is not None else []
        for e in edges:
            for d in self._best(projection_ok(self.obj, e, -D), e):
                cands.append((d.cone[1] - d.cone[0], d))
        cands.sort(key=lambda x: -x[0])
        return (3 if cands else 4), [d for _, d in cands]


def classify_case(geom: RobotGeometry, q, obj_pose: Pose, layer: float = 0.0) -> int:
    """The §4.1 situation (1-4) of the rod relative to co(Σ_R(Θ0)).

    1: no common interior points; 2: common interior points, not contained;
    3: contained and some v satisfies (7)-(8) (with the boundary layer);
    4: contained and none does.
    """
    q = np.asarray(q, float)
    obj = geom.object_vertices(obj_pose)
    d0 = geom.polygon_clearance(q, obj)[0]
    solver = _Solver(geom, q, obj, layer, min(layer, d0), N_DIRECTIONS)
    case, _ = solver.classify()
    if case != 3:
        return case
    return solver.solve()[0]


def retreat_distance(geom: RobotGeometry, q, obj: np.ndarray, direction: np.ndarray,
                     eps_A: float, layer: float) -> float:
    """α ≥ 0 with dist(Γ(r_co + α d), Σ_O) = ε_A, the stop condition (5).

    Γ is a disc of radius R about the centroid c, so (5) is
    dist(c + α d, Σ_O) = R + ε_A; that distance is convex in α, negative-offset
    at α = 0 when a retreat is needed, so the root past 0 is unique (Brent).
    """
    gamma = geom.swept_region(q, layer)
    c = np.array(gamma.centre)
    poly = Polygon(obj)
    target = gamma.radius + eps_A

    def f(a: float) -> float:
        return shapely.distance(Point(c + a * direction), poly) - target

    if f(0.0) >= 0.0:
        return 0.0
    hi = target + float(np.max(np.linalg.norm(obj - c, axis=1))) + 0.01
    return float(brentq(f, 0.0, hi, xtol=1e-9))


def _translate(q: np.ndarray, d: np.ndarray, a: float) -> np.ndarray:
    out = q.copy()
    out[5:7] += a * d
    return out


def _verify_translation(geom: RobotGeometry, q: np.ndarray, obj: np.ndarray, d: np.ndarray,
                        dist: float, eps_A: float, layer: float, required: float) -> tuple[bool, float, str]:
    n = max(50, int(math.ceil(dist / PATH_STEP)) + 1)
    least = math.inf
    for a in np.linspace(0.0, dist, n):
        gap, member = geom.polygon_clearance(_translate(q, d, a), obj)
        least = min(least, gap)
        if gap < required - 1e-9:
            return False, least, f"{member} comes within {gap * 1e3:.1f} mm of the rod at {a:.3f} m"
    end = geom.swept_region(_translate(q, d, dist), layer).distance(Polygon(obj))
    if end < eps_A - 1e-3:
        return False, least, f"Γ ends {end * 1e3:.1f} mm from the rod (< ε_A)"
    return True, least, ""


def _plan_translation(geom: RobotGeometry, q: np.ndarray, obj: np.ndarray, eps_A: float,
                      layer: float, required: float, n_dirs: int, verify: bool = True
                      ) -> tuple[int, tuple[_Direction, float, float] | None, str]:
    solver = _Solver(geom, q, obj, layer, required, n_dirs)
    case, dirs = solver.solve()
    why = "no direction satisfies the conditions of the case and clears the members"
    if not verify:
        return case, ((dirs[0], math.nan, math.nan) if dirs else None), why
    for cand in dirs[:6]:
        dist = retreat_distance(geom, q, obj, cand.d, eps_A, layer)
        ok, least, why = _verify_translation(geom, q, obj, cand.d, dist, eps_A, layer, required)
        if ok:
            return case, (cand, dist, least), ""
    return case, None, why


# -- Case 4: joint-angle changes ------------------------------------------------------
def _joint_candidates(j0: np.ndarray, bounds: JointBounds) -> list[np.ndarray]:
    """Target settings (θ1, θ2, θ1', θ2'): the opening moves first, then a grid by size.

    Opening moves (what widens the pocket a rod sits in): both arms rotated
    outward (away from each other: +θ1 for arm 1, −θ1' for arm 2) by 0-45°,
    with the links 2 kept, half or fully straightened. Then, per arm, θ1 kept,
    outward by 15°-60° or inward by 15°, × θ2 kept, halved, 0 or ±45°/±90°,
    smallest largest change first. Everything clipped into C2.
    """
    m = math.radians(0.5)
    lim = bounds.theta2_max - m

    def c1(t: float, lo_hi: tuple[float, float]) -> float:
        lo, hi = lo_hi
        return min(hi - m, max(lo + m, lo + (t - lo) % (2 * math.pi)))

    def c2(t: float) -> float:
        return max(-lim, min(lim, t))

    def setting(d1: float, d1p: float, t2: float, t2p: float) -> np.ndarray:
        return np.array([c1(j0[0] + d1, bounds.theta1), c2(t2), c1(j0[2] - d1p, bounds.theta1p), c2(t2p)])

    first = []
    for deg in (0, 15, 30, 45):
        a = math.radians(deg)
        for f in (1.0, 0.5, 0.0):
            first.append(setting(a, a, f * j0[1], f * j0[3]))
    rest = []
    d1s = [math.radians(d) for d in (0, 15, 30, 45, 60, -15)]
    t2s = [math.radians(d) for d in (-90, -45, 45, 90)]
    arm1 = [(d, t) for d in d1s for t in [j0[1], 0.5 * j0[1], 0.0, *t2s]]
    arm2 = [(d, t) for d in d1s for t in [j0[3], 0.5 * j0[3], 0.0, *t2s]]
    for d1, t2 in arm1:
        for d1p, t2p in arm2:
            rest.append(setting(d1, d1p, t2, t2p))
    rest.sort(key=lambda j: (float(np.max(np.abs(j - j0))), float(np.sum(np.abs(j - j0)))))
    out, seen = [], set()
    for j in first + rest:
        key = tuple(np.round(j, 9))
        if key in seen or np.allclose(j, j0):
            continue
        seen.add(key)
        out.append(j)
    return out


def _joint_path(j0: np.ndarray, j1: np.ndarray, order: str) -> list[np.ndarray]:
    """Waypoints of a joint move: both arms together, or one arm after the other."""
    if order == "both":
        return [j1]
    mid = j0.copy()
    if order == "arm1":
        mid[:2] = j1[:2]
    else:
        mid[2:] = j1[2:]
    return [mid, j1]


def _with_joints(q: np.ndarray, j: np.ndarray) -> np.ndarray:
    out = q.copy()
    out[:4] = j
    return out


def _check_joint_path(geom: RobotGeometry, q: np.ndarray, obj: np.ndarray, waypoints: list[np.ndarray],
                      bounds: JointBounds, layer: float, aa_required: float
                      ) -> tuple[bool, float, list[np.ndarray]]:
    """Sample the joint path: C2, arm-arm, the full layer to the rod. Returns the samples."""
    samples = [q[:4].copy()]
    least = math.inf
    cur = q[:4].copy()
    for w in waypoints:
        n = max(2, int(math.ceil(float(np.max(np.abs(w - cur))) / JOINT_STEP)) + 1)
        for s in np.linspace(0.0, 1.0, n)[1:]:
            j = cur + s * (w - cur)
            if not bounds.contains(j):
                return False, least, samples
            qq = _with_joints(q, j)
            gap = geom.polygon_clearance(qq, obj)[0]
            least = min(least, gap)
            if gap < layer - 1e-9:
                return False, least, samples
            if geom.self_clearances(qq, 0.0)[0] < aa_required - 1e-9:
                return False, least, samples
            samples.append(j)
        cur = w
    return True, least, samples


def _domains_grow(geom: RobotGeometry, q: np.ndarray, obj: np.ndarray, samples: list[np.ndarray]) -> bool:
    """D_j ⊂ D_{j+1} along the joint path (every 3rd sample) while the rod is inside co(Σ_R).

    Read as: D_j ⊂ D_{j+1} ∪ (the plane minus co_{j+1}). Whatever D loses may only leave
    the hull (the pocket opens to the outside, as when straight arms tilt out
    and their tips drop), never become robot or part of another pocket; the
    literal inclusion would refuse such plainly opening moves.
    """
    poly = Polygon(obj)
    prev = None
    for j in samples[::3] + [samples[-1]]:
        qq = _with_joints(q, j)
        hull = geom.convex_hull(qq)
        if poly.difference(hull.polygon).area > AREA_TOL:
            break  # the rod is no longer inside: D is no longer defined
        faces = geom.domains(qq, hull)
        D = max(faces, key=lambda f: f.intersection(poly).area)
        if prev is not None and prev.difference(D).intersection(hull.polygon).area > 1e-6:
            return False
        prev = D
    return True


def plan_retreat(geom: RobotGeometry, q, obj_pose: Pose, eps_A: float, layer: float,
                 bounds: JointBounds | None = None, n_dirs: int = N_DIRECTIONS,
                 max_joint_targets: int = MAX_JOINT_CANDIDATES) -> RetreatPlan:
    """Plan the P1 retreat (§4.1) from joint and base state q (docs/architecture.md §3) for the rod at obj_pose.

    `bounds`: the admissible joint set for Case 4 moves (default C2 of the
    geometry without layer); `max_joint_targets` caps the Case 4 search. Every returned feasible plan has been verified
    by sampling: no robot-rod gap below the clearance rule along the joint
    moves and the translation, and dist(Γ, Σ_O) ≥ ε_A − 1 mm at the end.
    """
    q = np.asarray(q, float)
    obj = geom.object_vertices(obj_pose)
    obj_poly = Polygon(obj)
    bounds = bounds or geom.c2_bounds(0.0)
    d0, member = geom.polygon_clearance(q, obj)
    if d0 <= 0.0:
        return RetreatPlan(-1, False, (0.0, 0.0), 0.0, clearance=0.0, final_q=tuple(q),
                           reason=f"the rod touches the robot ({member}): no collision-free retreat")
    dG = geom.swept_region(q, layer).distance(obj_poly)
    if dG >= eps_A:
        return RetreatPlan(0, True, (0.0, 0.0), 0.0, clearance=d0, final_q=tuple(q),
                           reason=f"no retreat needed: Γ(r_co) is {dG * 1e3:.0f} mm from the rod (≥ ε_A)")
    required = min(layer, d0)
    case, sol, why = _plan_translation(geom, q, obj, eps_A, layer, required, n_dirs)
    if sol is not None:
        cand, dist, least = sol
        return RetreatPlan(case, True, (float(cand.d[0]), float(cand.d[1])), dist, (), cand.edge,
                           cand.cone, least, _describe(case, cand, dist),
                           tuple(_translate(q, cand.d, dist)))
    # No straight retreat with these joints: change them first (Case 4).
    if d0 < layer:
        return RetreatPlan(case, False, (0.0, 0.0), 0.0, clearance=d0, final_q=tuple(q), reason=(
            f"Case {case}: no straight retreat ({why}), and no admissible joint change exists: the rod "
            f"is {d0 * 1e3:.1f} mm from {member}, inside the {layer * 1e3:.0f} mm boundary layer, so no "
            f"arm movement can keep requirement (a) with the layer"))
    return _plan_case4(geom, q, obj, eps_A, layer, bounds, n_dirs, max_joint_targets, case, why, d0)


def _plan_case4(geom: RobotGeometry, q: np.ndarray, obj: np.ndarray, eps_A: float, layer: float,
                bounds: JointBounds, n_dirs: int, max_joint_targets: int, case: int, why: str,
                d0: float) -> RetreatPlan:
    """Case 4: joint targets within `bounds` that keep the rod outside the boundary layer and
    the arms apart, each reached by a path along which D grows (D_j ⊂ D_j+1), after which a
    straight retreat exists: the first such plan, or the infeasible plan saying what was tried."""
    aa0 = geom.self_clearances(q, 0.0)[0]
    aa_required = min(2.0 * layer, aa0)
    targets = [t for t in _joint_candidates(q[:4], bounds)[:max_joint_targets]
               if bounds.contains(t) and geom.polygon_clearance(_with_joints(q, t), obj)[0] >= layer]
    # Pass 1 screens on a coarse direction grid and wants a cone ≥ MIN_CONE (margin for the
    # translation controller); pass 2 accepts any verified cone on the fine grid.
    tried = 0
    for grid, min_cone, limit in ((COARSE_DIRECTIONS, MIN_CONE, len(targets)), (n_dirs, 0.0, 30)):
        for target in targets[:limit]:
            qf = _with_joints(q, target)
            # The target must allow a (wide enough) retreat before any path to it is worth checking.
            case_f, sol, _ = _plan_translation(geom, qf, obj, eps_A, layer, layer, grid, verify=False)
            if sol is None or sol[0].cone[1] - sol[0].cone[0] < min_cone - 1e-9:
                continue
            case_f, sol, _ = _plan_translation(geom, qf, obj, eps_A, layer, layer, n_dirs)
            if sol is None:
                continue
            for order in ("both", "arm2", "arm1"):
                tried += 1
                way = _joint_path(q[:4], target, order)
                ok, least_j, samples = _check_joint_path(geom, q, obj, way, bounds, layer, aa_required)
                if not ok or not _domains_grow(geom, q, obj, samples):
                    continue
                cand, dist, least = sol
                jt = tuple(tuple(float(v) for v in w) for w in way)
                return RetreatPlan(
                    4 if case >= 3 else case, True, (float(cand.d[0]), float(cand.d[1])), dist,
                    jt, cand.edge, cand.cone, min(least, least_j),
                    f"Case 4: {len(jt)} joint move(s) to "
                    f"({', '.join(f'{math.degrees(v):.1f}°' for v in target)}) growing D, then "
                    + _describe(case_f, cand, dist), tuple(_translate(qf, cand.d, dist)))
    return RetreatPlan(4 if case >= 3 else case, False, (0.0, 0.0), 0.0, clearance=d0, final_q=tuple(q),
                       reason=(f"Case 4: no straight retreat ({why}), and none of {len(targets)} joint "
                               f"targets ({tried} paths; within C2, arms apart, the rod outside the "
                               "boundary layer, D_j ⊂ D_j+1) makes (7)-(8) hold"))


def _describe(case: int, cand: _Direction, dist: float) -> str:
    ang = math.degrees(math.atan2(cand.d[1], cand.d[0]))
    width = math.degrees(cand.cone[1] - cand.cone[0])
    what = {1: "separating-line normal", 2: "exit edge, direction in the cone of (6)",
            3: "exit edge of D, (7)-(8) hold"}.get(case, "")
    return f"Case {case} ({what}): translate {dist:.3f} m toward {ang:.1f}° (cone {width:.0f}° wide)"
