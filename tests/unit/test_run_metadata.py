"""The recording's "run" record (testbed.recording.run_metadata): written and read back as one
dataclass; an older record's missing fields have their documented defaults; a record a replay
cannot use is refused naming what it lacks."""

from __future__ import annotations

import pytest

from testbed.recording.mcap_file import read_recording
from testbed.recording.run_metadata import OPTION_DEFAULTS, MetadataError, RunMetadata, record_run

MOCK = RunMetadata(config_toml="[robot]\nname = 'dualarm'\n", scenario="case1", seed=7, source="mock", io="bus",
                   scenario_doc={"robot": {"pose": [0.0, 0.0, 0.0]}}, options={"seed": 7, "max_time": 40.0},
                   controller_params={"m0": 14.0})
LAB = RunMetadata(config_toml="", scenario="hardware", seed=None, source="hardware", target=(0.5, 0.2, 0.0),
                  options={"wait_for_start": True, "dry_run": "no_valves"}, controller_params={"m0": 14.0})


@pytest.mark.parametrize("meta", [MOCK, LAB], ids=["mock", "hardware"])
def test_a_run_record_reads_back_as_written(tmp_path, meta):
    path = tmp_path / "run.mcap"
    with record_run(str(path), meta):
        pass
    run = read_recording(path).run
    assert run["seed"] == ("none" if meta.seed is None else str(meta.seed)) and len(run["git_revision"]) == 40
    back = RunMetadata.from_record(run, where=str(path))
    assert back == RunMetadata(**{**meta.__dict__, "git_revision": run["git_revision"]})


def test_an_older_record_reads_its_missing_fields_as_their_defaults():
    old = {"config_toml": "", "scenario": "default", "seed": "3", "scenario_json": "{}", "options_json": "{}",
           "controller_params_json": "{}"}  # no git revision, source, io, nor any option
    meta = RunMetadata.from_record(old)
    assert (meta.seed, meta.git_revision, meta.source, meta.io, meta.target) == (3, "unknown", "mock", None, None)
    assert {k: meta.option(k) for k in OPTION_DEFAULTS} == OPTION_DEFAULTS
    assert OPTION_DEFAULTS["max_time"] == 900.0 and OPTION_DEFAULTS["wait_for_start"] is False
    assert meta.option("model_error") is None  # not one a replay reads


def test_a_record_a_replay_cannot_use_names_what_it_lacks():
    with pytest.raises(MetadataError, match=r"^x.mcap: not a replayable run recording \(no options_json, "
                                            r"controller_params_json, scenario_json or target_json in its 'run'"):
        RunMetadata.from_record({"config_toml": ""}, where="x.mcap")
    with pytest.raises(MetadataError, match=r"^x.mcap: run metadata: invalid literal for int\(\)"):
        RunMetadata.from_record({"config_toml": "", "seed": "seven", "target_json": "[0, 0, 0]",
                                 "options_json": "{}", "controller_params_json": "{}"}, where="x.mcap")
