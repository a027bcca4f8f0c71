"""The admissible joint set C2 (paper §3, (1)-(4)): the θ1 (θ1') ranges for which no θ2 can
bring link 2 or the elbow into the base, the paper's closed forms and the derived bounds."""

from __future__ import annotations

import math
from dataclasses import dataclass

from testbed.model.params import RobotParams


@dataclass(frozen=True)
class JointBounds:
    """The admissible joint set of C2: θ1 ∈ (lo, hi), θ1' ∈ (lo', hi'), |θ2|, |θ2'| < theta2_max.

    Angles are body-referenced; θ1 is compared modulo 2π (the interval may
    extend past π when the arm can swing past the base corner).
    """

    theta1: tuple[float, float]
    theta1p: tuple[float, float]
    theta2_max: float

    @staticmethod
    def _in(a: float, lo: float, hi: float) -> bool:
        a = lo + (a - lo) % (2.0 * math.pi)
        return lo < a < hi

    def contains(self, joints) -> bool:
        t1, t2, t1p, t2p = (float(v) for v in joints[:4])
        return (self._in(t1, *self.theta1) and self._in(t1p, *self.theta1p)
                and abs(math.remainder(t2, 2 * math.pi)) < self.theta2_max
                and abs(math.remainder(t2p, 2 * math.pi)) < self.theta2_max)

    def problems(self, joints) -> list[str]:
        """Human-readable reasons why `joints` are outside this set (empty if inside)."""
        out = []
        names = (("θ1", self.theta1), ("θ1'", self.theta1p))
        for (name, (lo, hi)), v in zip(names, (joints[0], joints[2]), strict=True):
            if not self._in(float(v), lo, hi):
                out.append(f"{name} = {math.degrees(v):.1f}° outside C2 "
                           f"({math.degrees(lo):.1f}°, {math.degrees(hi):.1f}°)")
        for name, v in (("θ2", joints[1]), ("θ2'", joints[3])):
            if not abs(math.remainder(float(v), 2 * math.pi)) < self.theta2_max:
                out.append(f"|{name}| = {abs(math.degrees(v)):.1f}° must be < "
                           f"{math.degrees(self.theta2_max):.1f}° (C2 (4))")
        return out


def paper_c2_angles(l1: float, l2: float, h: float) -> tuple[float, float]:
    """The paper's closed forms (1)-(2): θ̂ = acos(l2/l1), θ̌ = 2 atan(γ/(s − l2)).

    s = (l1 + l2 + h)/2 and γ = sqrt((s−l1)(s−l2)(s−h)/s) is the inradius of
    the triangle with sides l1, l2, h, so θ̌ (half-angle formula) is that
    triangle's angle between the sides l1 and h: the link-1 angle, measured
    from a base edge, at which a reach of l2 from the elbow just touches the
    base corner at distance h from the joint along that edge. Its law-of-cosines
    form is cos θ̌ = (l1² + h² − l2²)/(2 l1 h), the "corner regime" of
    `elbow_bound`.

    Where they apply to this base (derived in `c2_bounds`, with l2 replaced by
    the effective reach R = max(l2 + link_radius, joint_radius) + 2 layer and
    h = the corner inset of the joint on that side, 0.05 m here):
      * θ̂ is the joint-at-a-corner case h = 0: the elbow may go a depth
        θ̂ below the edge line beside the base as long as l1 cos φ > l2. With an
        inset h > 0 the same regime gives cos φ = (h + R)/l1 (θ̂ is its h = 0
        limit); it holds when R < l1 − h (here: layer 0, R = 0.215 < 0.23).
      * θ̌ applies when l1 − h ≤ R ≤ sqrt(l1² − h²) (here: the default layer
        0.02, R = 0.255): the critical contact is link 2's tip on the corner.
      * Toward the long side of the base (the corner 0.55 m away, beyond
        sqrt(l1² − R²)) neither applies: the bound is the elbow height,
        sin φ = R/l1, which is θ̌ maximised over h.
    The OCR of (3) loosens the bounds by ε̄ and mixes the hats of arm 2; the
    derived, conservative form is φ_in + ε̄ < θ1 < π − φ_out − ε̄ for arm 1
    (φ_out, φ_in: the bounds above toward −e_x and +e_x) and the mirror for
    arm 2, see `c2_bounds`.
    """
    s = 0.5 * (l1 + l2 + h)
    gamma = math.sqrt(max(0.0, (s - l1) * (s - l2) * (s - h) / s))
    return math.acos(l2 / l1), 2.0 * math.atan2(gamma, s - l2)


def elbow_bound(l1: float, reach: float, d: float) -> float:
    """Smallest angle φ (from a base edge through the joint, positive away from the
    base) at which a reach `reach` from the elbow cannot touch the base on that side.

    The elbow is at l1 (cos φ, sin φ) from the joint, the base corner at (d, 0).
    Its distance to the base grows monotonically with φ on (−π/2, π/2]: the
    horizontal gap l1 cos φ − d below the edge line (beside the base), the
    distance to the corner while beyond it, the height l1 sin φ above the edge.
    Setting it to `reach` gives the three regimes (θ̂-type, θ̌-type corner,
    elbow height) of `paper_c2_angles`. inf: no angle is safe.
    """
    if reach >= l1:
        return math.inf
    if reach < l1 - d:
        return -math.acos(min(1.0, (d + reach) / l1))
    if reach < math.sqrt(max(0.0, l1 * l1 - d * d)):
        return math.acos(max(-1.0, min(1.0, (l1 * l1 + d * d - reach * reach) / (2.0 * d * l1))))
    return math.asin(reach / l1)


def link1_bound(d: float, housing: float) -> float:
    """Smallest φ at which link 1's centre line beyond the housing radius stays off the base:
    φ ≥ 0 when the corner is farther than the housing, else it may dip to −acos(d/housing)."""
    return 0.0 if d > housing else -math.acos(max(-1.0, min(1.0, d / housing)))


def c2_bounds(p: RobotParams, x_range: tuple[float, float], link_radius: float, joint_radius: float,
              angle_margin: float, layer: float = 0.0) -> JointBounds:
    """θ1 (θ1') ranges for which NO θ2 can bring link 2 or the elbow into the base.

    Derivation (arm 1; arm 2 is the mirror): measure φ from a base edge
    through the joint, positive away from the base. Link 2 with any angle
    sweeps the disc of radius l2 + r_link about the elbow (the elbow disc has
    radius r_joint), and the base grows by the layer too, so with
    R = max(l2 + r_link, r_joint) + 2 layer nothing can touch the base iff
    dist(elbow, base) > R; `elbow_bound` solves this in closed form per side
    (the base corner on that side at distance d from the joint: 0.05 m
    toward −e_x, 0.55 m toward +e_x for arm 1). Ignoring the small
    forbidden wedge |θ2| ≥ π − ε̄ only makes the bound conservative. Link 1
    is rooted on the base (its housing overlaps the base by design, and
    (iii) of the paper concerns second links and joints), so for link 1 only
    its centre line outside the housing must stay off the base: φ ≥ 0 on a
    side whose corner is farther than the housing radius. The paper's ε̄ is
    applied inward: φ_+ + ε̄ < θ1 < π − φ_− − ε̄. Assumes the base is deeper
    than l1 (true here), so the elbow never passes below the rear edge.
    """
    (x0, x1) = x_range
    eps = angle_margin
    rl, rj = link_radius, joint_radius

    def arm(l1: float, l2: float, xj: float) -> tuple[float, float]:
        reach = max(l2 + rl, rj) + 2.0 * layer
        lo = max(elbow_bound(l1, reach, x1 - xj), link1_bound(x1 - xj, rj))  # toward +e_x
        hi = math.pi - max(elbow_bound(l1, reach, xj - x0), link1_bound(xj - x0, rj))  # toward −e_x
        return lo + eps, hi - eps

    return JointBounds(arm(p.l1, p.l2, 0.0), arm(p.l1p, p.l2p, p.w), math.pi - eps)
