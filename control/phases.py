"""Phases of the mission and the typed reasons of every transition."""

from __future__ import annotations

from enum import Enum


class Phase(Enum):
    INIT = "init"
    P1_ALIGNMENT = "alignment"
    P2_ACQUISITION = "acquisition"
    P3_TASK = "task"
    HOLD = "hold"
    ABORT = "abort"
    DONE = "done"


class Reason(Enum):
    START = "start"
    RETREAT_DONE = "retreat_done"
    ALIGNED = "aligned"
    CONTACT = "contact_reached"
    GRASPED = "grasped"
    PLACED = "placed"
    BACKED_AWAY = "backed_away"
    STEP_DONE = "step_done"
    INFEASIBLE = "infeasible"
    NO_GRASP_CONFIGURATION = "no_grasp_configuration"
    NO_SAFE_PATH = "no_safe_path"
    CLEARANCE = "clearance_violation"
    NON_MONOTONE = "non_monotone_approach"
    SPEED_BOUND = "relative_speed_bound"
    GRASP_FAILED = "grasp_failed"
    TIMEOUT = "maneuver_timeout"
    OPERATOR_ABORT = "operator_abort"
    OPERATOR_HOLD = "operator_hold"
    RESUME = "resume"
