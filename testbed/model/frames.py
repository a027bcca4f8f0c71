"""Planar frames and angles: rotations, wrapping (docs/architecture.md §3)."""

from __future__ import annotations

import math

import numpy as np


def wrap(angle: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.remainder(angle, 2.0 * math.pi)
    return math.pi if a == -math.pi else a


def rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def unit(theta: float) -> np.ndarray:
    return np.array([math.cos(theta), math.sin(theta)])


def body_to_table(pose: tuple[float, float, float] | np.ndarray, p_body) -> np.ndarray:
    """Point(s) given in a body frame with table pose (x, y, theta), in the table frame."""
    x, y, th = pose
    p = np.asarray(p_body, dtype=float)
    return p @ rot(th).T + np.array([x, y])


def table_to_body(pose: tuple[float, float, float] | np.ndarray, p_table) -> np.ndarray:
    x, y, th = pose
    p = np.asarray(p_table, dtype=float) - np.array([x, y])
    return p @ rot(th)
