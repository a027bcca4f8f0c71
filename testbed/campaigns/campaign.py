"""What a Monte Carlo campaign runs (`Campaign`: seeds, mode, model error, max time, config)
and the files of its folder."""

from __future__ import annotations

from dataclasses import dataclass

MODES = ("full-stack", "truth")
# (estimator, io) of each mode (testbed.mission.sim.RunOptions)
MODE_OPTIONS = {"full-stack": ("ekf", "bus"), "truth": ("truth", "truth")}
DEFAULT_MAX_TIME = 900.0  # s, as `testbed sim --max-time`

RESULTS, SUMMARY, CAMPAIGN, FAILURES = "results.jsonl", "summary.json", "campaign.json", "failures"
PLOTS = ("grasp.png", "placement.png", "clearance.png", "gas.png", "durations.png", "outcomes.png")


class CampaignError(Exception):
    """Bad usage: an output folder that cannot be used, a resume that does not match."""


@dataclass(frozen=True)
class Campaign:
    """What a campaign runs. Seeds seed0 .. seed0+n-1; `config` a testbed TOML path or None."""

    n: int
    mode: str = "full-stack"
    seed0: int = 0
    model_error: float = 0.1
    max_time: float = DEFAULT_MAX_TIME
    config: str | None = None

    def __post_init__(self) -> None:
        problems = []
        if self.mode not in MODES:
            problems.append(f"mode {self.mode!r}: expected one of {', '.join(MODES)}")
        if self.n < 1:
            problems.append(f"--n {self.n}: need at least one run")
        if self.seed0 < 0:
            problems.append(f"--seed0 {self.seed0}: seeds are non-negative")
        if not 0.0 <= self.model_error < 1.0:
            problems.append(f"--model-error {self.model_error:g}: expected a fraction in [0, 1), e.g. 0.1 = ±10 %")
        if not self.max_time > 0.0:
            problems.append(f"--max-time {self.max_time:g}: expected a positive number of seconds")
        if problems:
            raise CampaignError("; ".join(problems))

    @property
    def seeds(self) -> range:
        return range(self.seed0, self.seed0 + self.n)

    def identity(self) -> dict:
        """What every run of the campaign depends on (must match on resume)."""
        return {"mode": self.mode, "model_error": self.model_error, "max_time": self.max_time,
                "config": self.config}

