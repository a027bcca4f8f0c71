"""Small dense inverses for the EKF: LAPACK's gesv called directly.

numpy.linalg's `inv` checks types and sets up an error state around every call; on the
3-8-wide matrices of the filter (M of the dynamics, a measurement's S) that is most of
its cost (about 9 µs of a call, against 3 µs for gesv itself). The factorization is the
same (LU with partial pivoting on the identity); the results can differ from numpy's
in the last bits (another LAPACK build).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

_EYE = {n: np.eye(n) for n in range(1, 24)}


def inverse(a: np.ndarray) -> np.ndarray:
    """a⁻¹ of a square float matrix; numpy's LinAlgError when a is singular."""
    n = a.shape[0]
    eye = _EYE.get(n)
    return solve(a, np.eye(n) if eye is None else eye)


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a x = b; numpy's LinAlgError when a is singular."""
    _, _, x, info = lapack.dgesv(a, b)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular matrix (gesv info {info})")
    return x
