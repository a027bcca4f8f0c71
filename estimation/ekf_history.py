"""The EKF's late-measurement history: posterior records, and a correction carried forward.

A measurement captured before the estimate's time is fused against the record nearest
its capture time, and the correction is carried to every later record and to now through
the stored error transitions (Larsen et al. 1998; estimation/README.md, "Late vision").
"""

from __future__ import annotations

import numpy as np

from .ekf_core import EYE
from .ekf_models import NX
from .ekf_tuning import EkfTuning


class DelayHistory:
    """A ring of records (time, posterior x and P, error transition A to the next record).

    `A` is the live transition from the newest record to now: predicts and updates since
    that record compose into it. Preallocated and circular, so a late correction updates
    all later records in two batched operations.
    """

    def __init__(self, tuning: EkfTuning, cap: int = 1024):
        # cap records: the history is pruned by time long before (125 at 250 Hz).
        self._period = tuning.record_period
        self._span = tuning.history
        self._cap = cap
        self._rt = np.zeros(cap)
        self._rx = np.zeros((cap, NX))
        self._rP = np.zeros((cap, NX, NX))
        self._rA = np.zeros((cap, NX, NX))
        self.clear()

    def clear(self) -> None:
        """Forget every record (a slot is always written before it is read again)."""
        self._head = 0
        self._len = 0
        self.A = EYE.copy()

    def __len__(self) -> int:
        return self._len

    def due(self, t: float) -> bool:
        """A record of the posterior at t is due (tuning.record_period after the newest)."""
        n = self._len
        return not n or t - self._rt[(self._head + n - 1) % self._cap] >= self._period

    def push(self, t: float, x: np.ndarray, P: np.ndarray, t_next: float) -> None:
        """Store the posterior at t as the newest record (before predicting to t_next); the
        transition so far becomes the previous record's, records older than the span go."""
        cap, head, n = self._cap, self._head, self._len
        if n:
            self._rA[(head + n - 1) % cap] = self.A
        if n == cap:
            head, n = (head + 1) % cap, n - 1
        sl = (head + n) % cap
        self._rt[sl] = t
        self._rx[sl] = x
        self._rP[sl] = P
        n += 1
        limit = t_next - self._span
        while n > 1 and self._rt[head] < limit:
            head, n = (head + 1) % cap, n - 1
        self._head, self._len = head, n

    def oldest(self) -> float:
        return self._rt[self._head]

    def nearest(self, t: float, t_now: float) -> int | None:
        """Index (0 = oldest) of the record nearest t, or None when now (t_now) is nearer."""
        rt, cap, head = self._rt, self._cap, self._head
        nxt, nxt_j = t_now, None
        for j in range(self._len - 1, -1, -1):  # late data is recent: search from the end
            tj = rt[(head + j) % cap]
            if tj <= t:
                return nxt_j if nxt - t < t - tj else j
            nxt, nxt_j = tj, j
        return 0

    def record(self, j: int) -> tuple[float, np.ndarray, np.ndarray]:
        """Record j's time, x and P (views into the ring)."""
        sl = (self._head + j) % self._cap
        return self._rt[sl], self._rx[sl], self._rP[sl]

    def carry(self, j: int, dx: np.ndarray, K: np.ndarray, PHt: np.ndarray) -> np.ndarray:
        """Apply a correction made at record j (δ = dx, ΔP = K (P Hᵀ)ᵀ) to it and every later
        record, carried by the stored transitions: δ ← A δ, ΔP ← A ΔP Aᵀ, the latter kept as
        its rank-m factors (A K, A P Hᵀ): one 23×(2m+1) product per record, then the records'
        x and P in one batched update each. Returns [δ, A K, A P Hᵀ] carried to now."""
        m = K.shape[1]
        W = np.hstack((dx[:, None], K, PHt))
        slots = (self._head + np.arange(j, self._len)) % self._cap
        Ws = np.empty((len(slots), NX, W.shape[1]))
        last = len(slots) - 1
        rA = self._rA
        for i, sl in enumerate(slots):
            Ws[i] = W
            W = (rA[sl] if i < last else self.A) @ W
        self._rx[slots] += Ws[:, :, 0]
        self._rP[slots] -= Ws[:, :, 1:1 + m] @ Ws[:, :, 1 + m:].transpose(0, 2, 1)
        return W
