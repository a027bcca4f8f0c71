"""What the dashboard's page draws and relies on: the table-frame view of a state sample
(`ViewGeometry`, from the testbed's model: the single source of truth for kinematics; the
page only draws) and the checks of each forwarded payload (`check_payload`)."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from testbed.config import TestbedConfig
from testbed.model.geometry import RobotGeometry
from testbed.telemetry.keys import TOPICS

WINDOW_S = 60.0  # s of run time the page plots and the snapshot keeps


# -- geometry: the view of a state sample ------------------------------------------------
def vector(value: object, n: int, name: str) -> np.ndarray:
    """`n` numbers (null -> NaN, as the schemas allow) or ValueError naming the field."""
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{name} must be a list of {n} numbers")
    out = []
    for v in value:
        if v is None:
            out.append(math.nan)
        elif isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"{name} must be a list of {n} numbers")
        else:
            out.append(float(v))
    return np.array(out)


class ViewGeometry:
    """Table-frame points of everything the page draws, from the testbed's model."""

    def __init__(self, cfg: TestbedConfig):
        self.cfg = cfg
        self.geom = RobotGeometry(cfg)
        self.model = self.geom.model
        p = self.model.params
        # the gripper is the last `grippers.length` of link 2 (RobotGeometry's tip)
        self.tips = (min(self.geom.tip_length, p.l2) / p.l2, min(self.geom.tip_length, p.l2p) / p.l2p)

    def state_view(self, q: np.ndarray, object_pose: np.ndarray) -> dict | None:
        """joints (6,2: O, elbow1, EE1, O', elbow1', EE2), base outline (4,2), centroid,
        grippers (2 segments: jaw root, end-effector), rod corners (4,2); None if q is not finite."""
        if not np.all(np.isfinite(q)):
            return None
        P = self.model.joint_points(q)
        grippers = [[P[e] + (P[el] - P[e]) * f, P[e]] for (el, e), f in zip(((1, 2), (4, 5)), self.tips, strict=True)]
        view = {"joints": P.tolist(), "base": self.geom.base_vertices(q).tolist(),
                "centroid": self.geom.centroid(q).tolist(), "grippers": np.array(grippers).tolist()}
        view["rod"] = self.rod(object_pose) if np.all(np.isfinite(object_pose)) else None
        return view

    def planned_path(self, maneuver: Mapping, state: Mapping | None) -> list | None:
        """The planned straight line of the base centroid, [start, goal] (table frame).

        A maneuver whose goal tracks the object (the P2 approach reports its start as its
        end pose) ends where both end-effectors sit on their gripping points: the
        centroid moved by the mean remaining offset, from the latest estimate."""
        a = vector(maneuver.get("start"), 3, "maneuver.start")[:2]
        b = vector(maneuver.get("goal"), 3, "maneuver.goal")[:2]
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            return None
        if np.hypot(*(b - a)) < 1e-6 and state is not None and not state.get("grasped"):
            q = vector(state["q"], 7, "q")
            obj = vector(state["object_pose"], 3, "object_pose")
            if np.all(np.isfinite(q)) and np.all(np.isfinite(obj)):
                ee = self.model.joint_points(q)[[2, 5]]
                b = self.geom.centroid(q) + np.mean(self.geom.grip_points(obj) - ee, axis=0)
        return [a.tolist(), b.tolist()]

    def rod(self, pose) -> list:
        return self.geom.object_vertices(np.asarray(pose, float)).tolist()

    def config(self, robot: str, lab: bool, target: list | None) -> dict:
        """What /api/config gives the page (SI units, table frame)."""
        cfg, g = self.cfg, self.geom
        return {
            "robot": robot, "lab": lab, "window_s": WINDOW_S,
            "table": {"size": list(cfg.table.size), "keep_out": cfg.table.keep_out},
            "base": {"outline_body": g.base_body.tolist(), "centroid_body": g.centroid_body.tolist()},
            "links": {"link_radius": g.link_radius, "joint_radius": g.joint_radius},
            "gripper_length": cfg.grippers.length,
            "rod": {"length": cfg.object.length, "width": cfg.object.width,
                    "grip_points_body": [list(p) for p in cfg.object.gripping_points]},
            "boundary_layer": cfg.control.boundary_layer,
            "limits": {"base_speed": cfg.limits.base_speed, "approach_speed": cfg.limits.approach_speed},
            "rates": {"state": cfg.rates.telemetry_state, "health": cfg.rates.telemetry_health},
            "target": target, "target_rod": self.rod(target) if target is not None else None,
        }


# -- payload checks ------------------------------------------------------------------------
def check_payload(rel: str, p: object) -> None:
    """ValueError saying what is wrong with a payload on testbed/<robot>/<rel> (what the page
    relies on; the full JSON Schemas are the publishers' contract, tested there)."""
    if not isinstance(p, dict):
        raise ValueError("not a JSON object")
    if p.get("schema") not in TOPICS[rel]:
        raise ValueError(f"schema {p.get('schema')!r} is not one of {', '.join(TOPICS[rel])}")
    t = p.get("t")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        raise ValueError("t must be a finite number")
    if rel in ("state", "truth"):
        vector(p.get("q"), 7, "q")
        vector(p.get("object_pose"), 3, "object_pose")
    elif rel == "control/errors":
        e = p.get("errors")
        if not isinstance(e, dict) or any(v is not None and (isinstance(v, bool) or not isinstance(v, int | float))
                                          for v in e.values()):
            raise ValueError("errors must be an object of numbers")
    elif rel == "control/phase":
        if not all(isinstance(p.get(k), str) for k in ("phase", "step", "reason")):
            raise ValueError("phase, step and reason must be strings")
    elif rel == "control/setpoint":
        m = p.get("maneuver")
        if m is not None:
            if not isinstance(m, dict):
                raise ValueError("maneuver must be an object")
            vector(m.get("start"), 3, "maneuver.start")
            vector(m.get("goal"), 3, "maneuver.goal")
    elif rel == "events":
        if not isinstance(p.get("kind"), str) or not isinstance(p.get("reason"), str):
            raise ValueError("kind and reason must be strings")
    elif rel == "health":
        if not isinstance(p.get("checks", {}), dict) or not isinstance(p.get("loop", {}), dict):
            raise ValueError("loop and checks must be objects")
