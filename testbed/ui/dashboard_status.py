"""The dashboard's status poller: the node's `status` (state, phase, target) once a second, or
at once when woken (a new view session, an accepted target), to the pages when it changes."""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh

from testbed.telemetry.client import query_json
from testbed.ui.dashboard_feed import RunMemory


def status_target(st: dict) -> list | None:
    """The target pose [x, y, θ] in a node's status, None without a valid one."""
    target = st.get("detail", {}).get("target") if isinstance(st.get("detail"), dict) else None
    ok = isinstance(target, list) and len(target) == 3 and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in target)
    return [float(v) for v in target] if ok else None


class StatusPoller:
    """Asks the node for its status through the view session (`session()`, None while there
    is none) and hands the items to `push`; remembers the status and target in `memory`."""

    def __init__(self, robot: str, session: Callable[[], zenoh.Session | None], memory: RunMemory,
                 push: Callable[[list[dict]], None], target_doc: Callable[[], dict]):
        self.robot, self.session, self.memory, self.push, self.target_doc = robot, session, memory, push, target_doc

    def query(self) -> dict | None:
        s = self.session()
        if s is None:
            return None
        try:
            st = query_json(s, self.robot, "status", timeout=0.5)
        except (zenoh.ZError, ValueError):
            return None
        return st if isinstance(st, dict) else None

    def run(self, stop: threading.Event, wake: threading.Event) -> None:
        """Until `stop`: poll once a second (or when `wake` is set)."""
        last = None
        while not stop.is_set():
            st = self.query()
            if st is not None:
                target = status_target(st)
                content = {k: v for k, v in st.items() if k != "t"}
                seed = self.memory.set_status(st, target)
                if seed is not None:
                    self.push([{"k": "control/phase", "p": seed}])
                if content != last:
                    last = content
                    items = [{"k": "status", "p": st}]
                    if target is not None:
                        items.append({"k": "target", "p": self.target_doc()})
                    self.push(items)
            wake.wait(1.0)
            wake.clear()
