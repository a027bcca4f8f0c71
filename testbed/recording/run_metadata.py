"""The recording's "run" metadata record as one dataclass, written by every run (`testbed sim`,
`testbed run`) and read back by the replay and the report.

On disk it is an MCAP metadata record of strings (docs/architecture.md §6 "Recording"):
`config_toml`, `scenario`, `seed` ("none" for a run on the testbed), `git_revision`,
`source` ("mock" / "hardware"), `io` (the backend's io), `scenario_json` (a mock run's
scenario document), `target_json` (a testbed run's target), `options_json` (the run's
options) and `controller_params_json` (the controller's model, `RobotParams`).

A recording older than a field has the field's default below; `options` keys read through
`option()` have the defaults of `OPTION_DEFAULTS` (those of `testbed sim`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from testbed.json_payload import plain
from testbed.recording.mcap_file import Recorder, open_run_recording

# What a replay reads of a run's options, and what a recording without one meant.
OPTION_DEFAULTS: dict[str, Any] = {"seed": 0, "estimator": "ekf", "io": "bus", "imperfections": True,
                                   "max_time": 900.0, "settle_after_end": 1.0, "rest_timeout": 10.0,
                                   "wait_for_start": False, "dry_run": None}
REQUIRED = ("config_toml", "options_json", "controller_params_json")  # without them nothing can be rebuilt


class MetadataError(ValueError):
    """A "run" record that cannot be replayed; the message names what is missing or bad."""


@dataclass(frozen=True)
class RunMetadata:
    """What a replay needs to rebuild a run's controller, and what a report titles it with."""

    config_toml: str
    scenario: str = "?"  # the scenario's name; "hardware" for a run on the physical testbed
    seed: int | None = None  # None: a run on the testbed (no mock to seed)
    git_revision: str = "unknown"
    source: str = "mock"  # "mock" / "hardware"
    io: str | None = None  # the backend's io name: "bus" / "truth" (mock), None: not recorded
    scenario_doc: dict | None = None  # the mock's scenario (Scenario.to_dict); None on hardware
    target: tuple[float, float, float] | None = None  # a testbed run's target (x, y, θ)
    options: dict = field(default_factory=dict)  # the run's options (RunSpec.options_doc)
    controller_params: dict | None = None  # RobotParams fields

    def option(self, name: str) -> Any:
        """A run option, or its documented default for a recording without it."""
        return self.options.get(name, OPTION_DEFAULTS.get(name))

    def to_record(self) -> dict[str, str]:
        """The MCAP metadata record (strings only)."""
        out = {"config_toml": self.config_toml, "scenario": self.scenario,
               "seed": "none" if self.seed is None else str(self.seed), "git_revision": self.git_revision}
        if self.scenario_doc is not None:
            out["scenario_json"] = json.dumps(plain(self.scenario_doc))
        if self.target is not None:
            out["target_json"] = json.dumps([float(x) for x in self.target])
        out["options_json"] = json.dumps(plain(self.options))
        if self.controller_params is not None:
            out["controller_params_json"] = json.dumps(plain(self.controller_params))
        out["source"] = self.source
        if self.io is not None:
            out["io"] = self.io
        return out

    @classmethod
    def from_record(cls, run: Mapping[str, str], where: str = "recording") -> RunMetadata:
        """The record as written by any version; MetadataError naming what a replay lacks."""
        missing = [k for k in REQUIRED if k not in run]
        if "scenario_json" not in run and "target_json" not in run:
            missing.append("scenario_json or target_json")
        if missing:
            raise MetadataError(f"{where}: not a replayable run recording (no {', '.join(missing)} in its 'run' "
                                "metadata; recorded by `testbed sim` or `testbed run`?)")
        try:
            seed = run.get("seed", "none")
            target = json.loads(run["target_json"]) if "target_json" in run else None
            return cls(config_toml=run["config_toml"], scenario=run.get("scenario", "?"),
                       seed=None if seed == "none" else int(seed),
                       git_revision=run.get("git_revision", "unknown"), source=run.get("source", "mock"),
                       io=run.get("io"),
                       scenario_doc=json.loads(run["scenario_json"]) if "scenario_json" in run else None,
                       target=None if target is None else tuple(float(x) for x in target),
                       options=json.loads(run["options_json"]),
                       controller_params=json.loads(run["controller_params_json"]))
        except (ValueError, TypeError) as e:
            raise MetadataError(f"{where}: run metadata: {e}") from None


def record_run(path: str, meta: RunMetadata, **kwargs) -> Recorder:
    """A run's Recorder with its "run" record written first (the git revision of this build)."""
    rec = meta.to_record()
    fixed = ("config_toml", "scenario", "seed", "git_revision")  # open_run_recording writes these
    return open_run_recording(path, config_toml=meta.config_toml, scenario=meta.scenario, seed=meta.seed,
                              extra={k: v for k, v in rec.items() if k not in fixed}, **kwargs)


__all__ = ["OPTION_DEFAULTS", "MetadataError", "RunMetadata", "record_run"]
