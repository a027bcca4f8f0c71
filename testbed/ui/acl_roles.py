"""The role a lab account has on a robot, read from the lab config's ACL (zenoh_lab.json5).

For display only: the dashboard shows an operator the controls and a viewer none; zenoh's
ACL on the node decides what a session may really do.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

import zenoh

from testbed.telemetry.keys import key


def command_role(acl_text: str, user: str, robot: str) -> str:
    """"operator" if the lab ACL lets `user` query testbed/<robot>/cmd/estop, else "viewer"."""
    try:
        acl = json.loads(zenoh.Config.from_json5(acl_text).get_json("access_control"))
    except (zenoh.ZError, ValueError, TypeError):
        return "viewer"
    if not isinstance(acl, dict) or not acl.get("enabled", False):
        return "operator"
    subjects = {s.get("id") for s in acl.get("subjects", []) if user in s.get("usernames", [])}
    rules = {r.get("id"): r for r in acl.get("rules", [])}
    applied = [rules[rid] for pol in acl.get("policies", []) if subjects & set(pol.get("subjects", []))
               for rid in pol.get("rules", []) if rid in rules]
    cmd = zenoh.KeyExpr(key(robot, "cmd/estop"))

    def covers(r: Mapping) -> bool:
        return ("ingress" in r.get("flows", ["ingress"]) and "query" in r.get("messages", [])
                and any(zenoh.KeyExpr(k).intersects(cmd) for k in r.get("key_exprs", [])))
    if any(covers(r) and r.get("permission") == "deny" for r in applied):
        return "viewer"  # an explicit deny wins
    if any(covers(r) and r.get("permission") == "allow" for r in applied):
        return "operator"
    return "operator" if acl.get("default_permission") == "allow" else "viewer"


__all__ = ["command_role"]
