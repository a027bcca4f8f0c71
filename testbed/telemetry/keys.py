"""The telemetry's key tree: testbed/<robot>/<topic>, the topics with the payload schemas
each may carry, the queryables, and each topic's publication rate."""

from __future__ import annotations

from testbed.config import TestbedConfig
from testbed.telemetry.commands import COMMANDS

# Published topics (relative to testbed/<robot>/) and the schemas each may carry.
TOPICS: dict[str, tuple[str, ...]] = {
    "state": ("testbed.state",),
    "truth": ("testbed.state",),
    "measurements/joints": ("testbed.joints",),
    "measurements/gyro": ("testbed.gyro",),
    "measurements/valves": ("testbed.valves",),
    "measurements/grippers": ("testbed.grippers",),
    "vision/observations": ("testbed.pose_observation", "testbed.grip_points_observation"),
    "control/phase": ("testbed.phase",),
    "control/setpoint": ("testbed.setpoint",),
    "control/commands": ("testbed.commands",),
    "control/errors": ("testbed.errors",),
    "health": ("testbed.health",),
    "safety": ("testbed.safety",),
    "events": ("testbed.event",),
}
# status is declared last: declarations reach a peer in order over its link, so a client
# that gets a status reply can already reach every cmd/* queryable (its readiness signal).
QUERYABLES = tuple(f"cmd/{c}" for c in COMMANDS) + ("config", "status")
ON_CHANGE = "change"  # rate of a topic published only when its content changes
EVERY = "every"  # rate of a topic published on every occurrence (events, observations)
# s between repeats of an unchanged on-change topic: the safety state is what a viewer must
# never be without, however late it joined (the dashboard seeds the phase itself)
REFRESH = {"safety": 1.0}


def key(robot: str, rel: str) -> str:
    """Full key of a topic, queryable or liveliness token: testbed/<robot>/<rel>."""
    return f"testbed/{robot}/{rel}"


def alive_key(robot: str, node: str) -> str:
    return key(robot, f"alive/{node}")


def topic_rates(cfg: TestbedConfig) -> dict[str, float | str]:
    """Publication rate of every topic: Hz, ON_CHANGE or EVERY (the recording keeps all)."""
    state = cfg.rates.telemetry_state
    rates: dict[str, float | str] = {k: state for k in TOPICS}
    rates.update({"health": cfg.rates.telemetry_health, "control/phase": ON_CHANGE,
                  "safety": ON_CHANGE, "events": EVERY, "vision/observations": EVERY})
    return rates
