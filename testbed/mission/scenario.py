"""Scenarios: the initial state of a mission and where the rod must go (docs/architecture.md §6).

A scenario file is TOML, SI units (angles in radians):

    name = "my-case"              # optional (default: the file stem)
    seed = 7                      # optional, default 0
    [robot]
    pose = [X, Y, θ0]             # joint O in the table frame, θ0 the angle of e_x
    joints = [θ1, θ2, θ1', θ2']   # body-referenced (docs/architecture.md §3)
    [object]
    pose = [x, y, θ]              # rod centre and the angle of its long axis
    [target]
    pose = [x, y, θ]              # where the rod must be placed
    [disturbances]                # optional: the mock's imperfections to set
    tilt_g = 5e-5                 # keys: the fields of testbed.mocksim.imperfections.
    drag_base = [0.03, 0.002]     #   Imperfections (tilt, tilt_g, tilt_direction,
    gas_mass = true               #   drag_base, drag_object, centroid_offset, thrust_scale,
                                  #   open_delay_scale, close_delay_scale, joint_friction, gas_mass)
    [[faults]]                    # optional, any number
    kind = "drive_fault"          # one of FAULT_KINDS, or a DISTURBANCE_KINDS (base_push)
    t = 12.0                      # seconds after the start, or
    # phase = "P2"                #   at the start of a phase (P1, P2, P3) plus `after` seconds
    params = { joint = "theta2", code = 0x2310 }   # per kind, see FAULT_PARAMS

`load_scenario(spec, cfg)` takes a built-in name (`default`, `case1`-`case4`,
`case4_infeasible`), a file path, or `random:SEED`. Every problem is reported
with the key it concerns (`object.pose: overlaps the robot (link2p ...)`), as
a `ScenarioError` (a `ConfigError`: same `problems` and rendering).

Built-ins put the rod in the four situations of the paper's §4.1 relative to
co(Σ_R(Θ0)) (Fig. 4a-d); `control.retreat.classify_case` confirms each. The
robot starts heading +x on the left half of the 4 × 3 m table, so the
retreat, the rotation, the approach, the carry and the back-away all keep
ROOM_MARGIN from the keep-out margin (`room_problems`).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import ValidationError

from testbed.config import (
    ConfigError,
    Problem,
    TestbedConfig,
    default_config,
    pydantic_problems,
    read_toml,
)
from testbed.mission.scenario_builtins import builtin, random_scenario
from testbed.mission.scenario_checks import composite_disc, robot_excess, room_problems, validate
from testbed.mission.scenario_records import (
    BACK_AWAY,
    BUILTINS,
    CORRUPTIONS,
    DISTURBANCE_KINDS,
    FAULT_KINDS,
    FAULT_PARAMS,
    INJECTED_KINDS,
    NOMINAL_REACH,
    PHASES,
    ROOM_MARGIN,
    Fault,
    ParamValue,
    Scenario,
    ScenarioError,
    ScenarioFile,
    Vec3,
)

# The scenario's interface, whichever module holds each piece.
__all__ = ["BACK_AWAY", "BUILTINS", "CORRUPTIONS", "DISTURBANCE_KINDS", "FAULT_KINDS", "FAULT_PARAMS",
           "INJECTED_KINDS", "NOMINAL_REACH", "PHASES", "ROOM_MARGIN", "Fault", "ParamValue", "Scenario",
           "ScenarioError", "builtin", "composite_disc", "load_scenario", "parse_scenario", "random_scenario",
           "robot_excess", "room_problems", "validate", "Vec3"]


def parse_scenario(data: dict, cfg: TestbedConfig, source: str = "<scenario>", name: str = "scenario",
                   ) -> Scenario:
    """A parsed TOML document to a validated Scenario."""
    try:
        f = ScenarioFile.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(source, pydantic_problems(err)) from None
    scn = Scenario(
        name=f.name or name, robot_pose=tuple(f.robot.pose), joints=tuple(f.robot.joints),
        object_pose=tuple(f.object.pose), target_pose=tuple(f.target.pose),
        disturbances=dict(f.disturbances),
        faults=tuple(Fault(x.kind, x.t, x.phase, x.after, dict(x.params)) for x in f.faults),
        seed=f.seed)
    return validate(scn, cfg, source)


def load_scenario(spec: str, cfg: TestbedConfig | None = None) -> Scenario:
    """A built-in (BUILTINS), a TOML file, or `random:SEED` (a feasible random scenario)."""
    cfg = cfg or default_config()
    if spec in BUILTINS:
        return builtin(spec, cfg)
    if spec.startswith("random:"):
        s = spec.split(":", 1)[1]
        if not s.isdigit():
            raise ScenarioError(spec, [Problem("", f"random:SEED needs a non-negative integer seed, got {s!r}")])
        return random_scenario(int(s), cfg)
    path = Path(spec)
    if not path.exists():
        raise ScenarioError(spec, [Problem("", "no such file, and not a built-in "
                                               f"({', '.join(BUILTINS)}) or random:SEED")])
    try:
        data = read_toml(path)
    except ConfigError as e:
        raise ScenarioError(e.source, e.problems) from None
    return parse_scenario(data, cfg, str(path), path.stem)

