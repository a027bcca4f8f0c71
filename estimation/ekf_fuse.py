"""The EKF's measurement update: gate each measurement, fuse the accepted ones as one correction.

A measurement is fused now when it was captured close to the estimate's time, at the
nearest history record when it is late (the correction then carried forward). The
updates are written out rather than filterpy's `update`: each one is gated on its own
innovation first and feeds the history's transition (I − K H); they use the optimal-gain
form P − K S Kᵀ = P − K (P Hᵀ)ᵀ, symmetrized (estimation/README.md, "Updates").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from testbed.model.frames import wrap

from .ekf_gating import batched_nis, block_nis
from .ekf_linalg import inverse
from .ekf_tuning import EkfTuning

if TYPE_CHECKING:  # the facade, for the type hints only (it imports this module)
    from .ekf import MissionEKF


@dataclass(slots=True)  # not frozen: built per sample, and a frozen __init__ costs ~1 µs
class Measurement:
    """One measurement to fuse: z ≈ h(x, dt) with h, H = model(x, dt), noise R."""

    sensor: str
    z: np.ndarray
    R: np.ndarray
    model: Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray]]
    angles: tuple[int, ...]  # rows of z that are angles (their innovation is wrapped)
    rows: np.ndarray | None = None  # the state entries z measures: H at dt = 0 selects them


def selection(items: list[Measurement], dt: float) -> np.ndarray | None:
    """The state rows the stacked H selects (None: H is not a selection). P Hᵀ and H P Hᵀ
    are then columns and rows of P, exactly the products with a 0/1 matrix."""
    if dt != 0.0:
        return None
    if len(items) == 1:
        return items[0].rows
    if any(it.rows is None for it in items):
        return None
    return np.concatenate([it.rows for it in items])


def stack_innovations(items: list[Measurement], x: np.ndarray, dt: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """y = z − h(x, dt), H and R of all items stacked (R block-diagonal), and each item's size."""
    n = len(items)
    hs, Hs, sizes = [], [], []
    for it in items:
        h, H = it.model(x, dt)
        hs.append(it.z - h)
        Hs.append(H)
        sizes.append(len(h))
    if n == 1:
        y, H, R = hs[0], Hs[0], items[0].R
    else:
        y, H = np.concatenate(hs), np.vstack(Hs)
        R = np.zeros((len(y), len(y)))
    k = 0
    for it, m in zip(items, sizes, strict=True):
        for a in it.angles:
            y[k + a] = wrap(y[k + a])
        if n > 1:
            R[k:k + m, k:k + m] = it.R
        k += m
    return y, H, R, sizes


class MeasurementFusion:
    """`fuse(ekf, t, items)`: one stacked H P Hᵀ for all items, each gated on its own diagonal
    block (its marginal innovation covariance), the accepted ones fused together: one
    correction, so one pass over the history for a whole vision frame."""

    def __init__(self, tuning: EkfTuning):
        self.tuning = tuning
        self._direct_tol = dict(tuning.direct_tolerance)

    def fuse(self, ekf: MissionEKF, t: float, items: list[Measurement]) -> list[bool]:
        """Fuse items captured at t; True where accepted."""
        n = len(items)
        prior = self._prior_at(ekf, t, items)
        if prior is None:
            for it in items:
                ekf.supervision.drop(it.sensor)
            return [False] * n
        x, P, dt, rec = prior
        y, H, R, sizes = stack_innovations(items, x, dt)
        rows = selection(items, dt)
        if rows is None:
            PHt = P @ H.T
            S = H @ PHt + R
        else:
            PHt = P[:, rows]
            S = PHt[rows] + R
        ok, keep, Si = self._gate(ekf, t, items, sizes, y, S)
        if not keep:
            return ok
        if len(keep) < len(y):
            y, H, PHt, S = y[keep], H[keep], PHt[:, keep], S[np.ix_(keep, keep)]
            rows = None if rows is None else rows[keep]
        if not self._correct(ekf, rec, y, H if rows is None else rows, PHt, S, Si):
            return [False] * n
        # (Health is checked once per predict: an update only shrinks the covariance.)
        return ok

    def _prior_at(self, ekf: MissionEKF, t: float, items: list[Measurement]):
        """The prior x, P at capture time t, the offset dt still to extrapolate, and the history
        record it is (None: now; the estimate is predicted to t first if t is ahead). None
        when the items are not fused: t not finite, too far ahead, older than the history."""
        tn = self.tuning
        if not math.isfinite(t):
            return None
        core, hist = ekf.core, ekf.history
        tol = min(self._direct_tol[it.sensor] for it in items)
        if t > core.t + tol:
            if t - core.t > tn.max_gap:  # a time stamp this far ahead is not believed
                return None
            ekf.predict(t)
        rec = None
        x, P, dt = core.kf.x, core.kf.P, t - core.t
        if t < core.t - tol and len(hist):
            if t < hist.oldest() - tn.max_step:
                return None
            rec = hist.nearest(t, core.t)
            if rec is not None:
                t_rec, x, P = hist.record(rec)
                dt = t - t_rec
        return x, P, dt, rec

    def _gate(self, ekf: MissionEKF, t: float, items: list[Measurement], sizes: list[int],
              y: np.ndarray, S: np.ndarray) -> tuple[list[bool], list[int], np.ndarray | None]:
        """Each item's marginal NIS against its gate. Returns which passed, the rows to fuse,
        and the inverse of S when a single item's gate computed it."""
        n = len(items)
        sup = ekf.supervision
        batch = None
        if n > 1 and min(sizes) == max(sizes) > 1:  # all blocks alike (a vision frame)
            batch = batched_nis(y, S, n, sizes[0])
        ok, keep, Si = [False] * n, [], None
        k = 0
        for i, (it, m) in enumerate(zip(items, sizes, strict=True)):
            if batch is not None:
                nis = float(batch[i])
            else:
                nis, Si = block_nis(y[k:k + m], S[k:k + m, k:k + m], S, n == 1)
            k += m
            source = ekf.aid_sources[it.sensor]
            if not sup.passes(nis, m):
                sup.rejected(it.sensor)
                source.on_rejected(ekf, it)
                continue
            ok[i] = True
            keep.extend(range(k - m, k))
            source.on_accepted(ekf, it)
            if sup.accepted(it.sensor, nis, m, t):
                source.on_nis_excess(ekf, it, m)
        return ok, keep, Si

    def _correct(self, ekf: MissionEKF, rec: int | None, y: np.ndarray, H: np.ndarray,
                 PHt: np.ndarray, S: np.ndarray, Si: np.ndarray | None) -> bool:
        """The gain and the correction, now or at history record `rec` and carried forward;
        H is the measurement matrix, or the state rows it selects (an integer vector).
        False when S is singular (nothing fused)."""
        if len(y) == 1:
            Si = 1.0 / S
        elif Si is None:
            try:
                Si = inverse(S)
            except np.linalg.LinAlgError:
                return False
        K = PHt @ Si
        dx = K @ y
        core, hist = ekf.core, ekf.history
        if rec is None:
            core.correct(dx, K, PHt)
            HA = hist.A[H] if H.ndim == 1 else H @ hist.A
            hist.A = hist.A - K @ HA  # (I − K H) A
            if core.grasp is not None:
                hist.A = core.attach() @ hist.A
        else:
            W = hist.carry(rec, dx, K, PHt)
            m = K.shape[1]
            core.correct(W[:, 0], W[:, 1:1 + m], W[:, 1 + m:])
            if core.grasp is not None:
                core.attach()
        return True
