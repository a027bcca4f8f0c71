"""The EKF's gating and health: χ² gates, per-sensor statistics, divergence.

Every update is gated on its own innovation (NIS against the χ² quantile of
`tuning.gate_probability`); rejected updates are counted and not fused. Divergence
(non-finite state, covariance blow-up, a run of consecutive rejects of one sensor, a
persistent NIS excess) latches with a reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import gammaincinv

from .ekf_linalg import inverse, solve
from .ekf_models import TH0, X0, Y0
from .ekf_tuning import EkfTuning

SENSORS = ("joints", "gyro", "vision_base", "vision_object")


@dataclass(frozen=True)
class EkfHealth:
    """What the supervisor and telemetry need to trust (or not) the estimate."""

    t: float
    initialized: bool
    diverged: bool
    reason: str | None
    accepted: dict[str, int]
    rejected: dict[str, int]
    dropped: dict[str, int]  # not fused for other reasons: before init, too old, duplicate
    nis_mean: dict[str, float]  # mean NIS of the updates accepted by the gate (dof: nis_dof)
    nis_recent: dict[str, float]  # EWMA of the NIS
    nis_dof: dict[str, float]  # mean measurement dimension per sensor
    last_update: dict[str, float | None]  # capture time of the last accepted update
    object_reacquired: int = 0  # times the free rod's estimate was restarted from vision


@dataclass
class SensorStats:
    accepted: int = 0
    rejected: int = 0
    dropped: int = 0
    consecutive: int = 0  # rejects in a row
    # The NIS statistics are over the gated updates only: `accepted` also counts the
    # initializing fix, which has no innovation.
    nis_count: int = 0
    nis_sum: float = 0.0
    dof_sum: float = 0.0
    nis_recent: float | None = None
    last: float | None = None


def batched_nis(y: np.ndarray, S: np.ndarray, n: int, m: int) -> np.ndarray | None:
    """The marginal NIS of n stacked blocks of size m (None: a block is singular)."""
    out = np.empty(n)
    try:
        for i in range(n):
            b = slice(i * m, (i + 1) * m)
            out[i] = y[b] @ solve(S[b, b], y[b])
    except np.linalg.LinAlgError:
        return None
    return out


def block_nis(yb: np.ndarray, Sb: np.ndarray, S: np.ndarray, alone: bool
              ) -> tuple[float, np.ndarray | None]:
    """NIS of one block (yb, Sb) of the stacked innovation; NaN when singular. `alone`: the
    block is all of S, whose inverse is then returned too (the update needs it)."""
    if len(yb) == 1:
        return (float(yb[0] * yb[0] / Sb[0, 0]) if Sb[0, 0] > 0 else math.nan), None
    if alone:
        try:
            Si = inverse(S)
            return float(yb @ Si @ yb), Si
        except np.linalg.LinAlgError:
            return math.nan, None
    try:
        return float(yb @ solve(Sb, yb)), None
    except np.linalg.LinAlgError:
        return math.nan, None


class Supervision:
    """χ² gates, each sensor's statistics, and the divergence latch."""

    def __init__(self, tuning: EkfTuning):
        self.tuning = tuning
        # The χ² quantile as scipy.stats.chi2.ppf computes it (2 P⁻¹(k/2, p)), without
        # importing scipy.stats (about 0.6 s of every process start).
        self.gate = {k: 2.0 * float(gammaincinv(k / 2, tuning.gate_probability)) for k in range(1, 9)}
        self.max_rejects = dict(tuning.max_consecutive_rejects)
        self.reset()

    def reset(self) -> None:
        self.stats = {s: SensorStats() for s in SENSORS}
        self.diverged = False
        self.reason: str | None = None

    def diverge(self, reason: str) -> None:
        if not self.diverged:
            self.diverged = True
            self.reason = reason

    def drop(self, sensor: str) -> None:
        self.stats[sensor].dropped += 1

    def passes(self, nis: float, m: int) -> bool:
        """Inside the χ² gate of m degrees of freedom."""
        return math.isfinite(nis) and nis <= self.gate[m]

    def rejected(self, sensor: str) -> None:
        st = self.stats[sensor]
        st.rejected += 1
        st.consecutive += 1

    def check_reject_run(self, sensor: str) -> None:
        """Diverge on a run of consecutive rejects (tuning.max_consecutive_rejects)."""
        st = self.stats[sensor]
        if st.consecutive >= self.max_rejects.get(sensor, 10 ** 9):
            self.diverge(f"{sensor}: {st.consecutive} consecutive updates rejected by the χ² gate")

    def accepted(self, sensor: str, nis: float, m: int, t: float) -> bool:
        """Count an accepted update of NIS `nis`, m dof, captured at t. True when the recent
        NIS (after tuning.nis_min_samples) exceeds tuning.nis_limit × m."""
        tn = self.tuning
        st = self.stats[sensor]
        st.accepted += 1
        st.consecutive = 0
        st.nis_count += 1
        st.nis_sum += nis
        st.dof_sum += m
        st.nis_recent = nis if st.nis_recent is None else \
            st.nis_recent + tn.nis_alpha * (nis - st.nis_recent)
        st.last = t if st.last is None else max(st.last, t)
        return st.accepted >= tn.nis_min_samples and st.nis_recent > tn.nis_limit * m

    def diverge_nis(self, sensor: str, m: int) -> None:
        self.diverge(f"{sensor}: recent NIS {self.stats[sensor].nis_recent:.1f} exceeds "
                     f"{self.tuning.nis_limit:g} × its {m} dof")

    def initialized_at(self, t: float) -> None:
        """The fix that initialized the filter counts as the vision's first update."""
        base, obj = self.stats["vision_base"], self.stats["vision_object"]
        base.accepted += 1
        obj.accepted += 1
        base.last = obj.last = t

    def check_covariance(self, x: np.ndarray, P: np.ndarray) -> None:
        """Diverge on a non-finite state or covariance, or a base pose variance out of bounds."""
        if self.diverged:
            return
        # One reduction each: a NaN or inf anywhere propagates into the sums.
        if not (math.isfinite(float(x.sum())) and math.isfinite(float(P.sum()))):
            self.diverge("numerical: non-finite state or covariance")
            return
        vx, vy, va = P[X0, X0], P[Y0, Y0], P[TH0, TH0]
        tn = self.tuning
        if min(vx, vy, va) < 0.0:
            self.diverge("numerical: negative base pose variance")
        elif max(vx, vy) > tn.max_position_std ** 2:
            pos = math.sqrt(max(vx, vy))
            self.diverge(f"covariance: base position std {pos * 1e3:.1f} mm exceeds "
                         f"{tn.max_position_std * 1e3:.1f} mm")
        elif va > tn.max_attitude_std ** 2:
            self.diverge(f"covariance: base attitude std {math.degrees(math.sqrt(va)):.2f}° "
                         f"exceeds {math.degrees(tn.max_attitude_std):.2f}°")

    def report(self, t: float, initialized: bool, object_reacquired: int) -> EkfHealth:
        st = self.stats
        return EkfHealth(
            t=t, initialized=initialized, diverged=self.diverged, reason=self.reason,
            accepted={k: v.accepted for k, v in st.items()},
            rejected={k: v.rejected for k, v in st.items()},
            dropped={k: v.dropped for k, v in st.items()},
            nis_mean={k: v.nis_sum / v.nis_count if v.nis_count else math.nan
                      for k, v in st.items()},
            nis_recent={k: math.nan if v.nis_recent is None else v.nis_recent
                        for k, v in st.items()},
            nis_dof={k: v.dof_sum / v.nis_count if v.nis_count else math.nan
                     for k, v in st.items()},
            last_update={k: v.last for k, v in st.items()}, object_reacquired=object_reacquired)
