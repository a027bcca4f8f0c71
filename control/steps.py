"""The plan's queue of named steps: each step builds its maneuver from the live state when
it starts, so a drifting object is planned against where it is, not where it was."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

from testbed.control.maneuvers import Maneuver
from testbed.control.phases import Phase
from testbed.messages import RobotState

Builder = Callable[[float, RobotState], Maneuver]


@dataclass
class Step:
    """A named step of the plan; `build` makes its maneuver from the live state."""

    phase: Phase
    name: str
    build: Builder
    grippers: tuple[bool, bool] | None = None  # command issued when the step starts
    wait_grippers: str | None = None  # "holding" / "open": also wait for the grippers


class StepQueue:
    """The steps still to run, in order. A builder may put steps in front of the rest (a
    standoff first, then the step again; the legs of a path)."""

    def __init__(self) -> None:
        self._steps: list[Step] = []

    def replace(self, steps: list[Step]) -> None:
        self._steps = list(steps)

    def insert(self, i: int, step: Step) -> None:
        self._steps.insert(i, step)

    def pop(self) -> Step:
        return self._steps.pop(0)

    def clear(self) -> None:
        self._steps.clear()

    def __bool__(self) -> bool:
        return bool(self._steps)

    def __len__(self) -> int:
        return len(self._steps)

    def __getitem__(self, i: int) -> Step:
        return self._steps[i]

    def __iter__(self) -> Iterator[Step]:
        return iter(self._steps)
