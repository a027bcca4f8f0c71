"""Thruster effectiveness from per-valve data (PX4-style), shared by allocation and estimation."""

from __future__ import annotations

import numpy as np


def effectiveness_matrix(positions: np.ndarray, directions: np.ndarray, point: np.ndarray) -> np.ndarray:
    """B (3 × n): a unit thrust of valve i gives the body-frame wrench (d_x, d_y, (r_i − p) × d)
    about the point p of C_B (the centroid for allocation, O for the estimator's model)."""
    r = np.asarray(positions, dtype=float) - np.asarray(point, dtype=float)
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return np.vstack([d[:, 0], d[:, 1], r[:, 0] * d[:, 1] - r[:, 1] * d[:, 0]])
