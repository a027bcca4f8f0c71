"""The CLI's messages echo what the user typed exactly: no rich markup, no emoji codes.

Names with `:smile:` (an emoji code), `[bold]` (a style tag) and `[/]` (a closing tag with
nothing to close, which rich's markup parser raises on) go through the error paths of sim,
replay, check-config and vision; each message holds the name as typed, the exit is non-zero,
and there is no traceback.
"""

from __future__ import annotations

from importlib import resources

import pytest
from typer.testing import CliRunner

import testbed.cli.commands  # noqa: F401  registers the sub-commands
from testbed.cli.main import app

RUNNER = CliRunner()
NAME = "x:smile:[bold]y[/]z"
DEFAULT = resources.files("testbed").joinpath("data/default.toml").read_text()


def _refused(args: list[str], *expected: str) -> str:
    r = RUNNER.invoke(app, args)
    assert r.exit_code not in (0, None), r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "Traceback" not in r.output
    assert "😄" not in r.output
    for text in expected:
        assert text in r.output, f"{text!r} not in {r.output!r}"
    return r.output


def test_sim_scenario_name_as_typed():
    _refused(["sim", "--scenario", NAME, "--no-record", "--no-telemetry"], NAME)


def test_sim_random_seed_as_typed():
    out = _refused(["sim", "--scenario", "random:abc", "--no-record", "--no-telemetry"], "random:abc")
    assert "🔤" not in out  # ':abc:' is rich's emoji code for the ABC key cap


def test_sim_config_path_as_typed(tmp_path):
    path = tmp_path / f"{NAME}.toml"
    _refused(["sim", "--config", str(path), "--no-record", "--no-telemetry"], str(path))


def test_replay_recording_path_as_typed(tmp_path):
    path = tmp_path / f"{NAME}.mcap"
    _refused(["replay", str(path)], f"{path}: no such file")


def test_check_config_missing_file_as_typed(tmp_path):
    path = tmp_path / f"{NAME}.toml"
    _refused(["check-config", str(path)], str(path))


def test_check_config_bad_value_as_typed(tmp_path):
    path = tmp_path / f"{NAME}.toml"
    path.parent.mkdir()  # the name's "[/" is a folder
    assert "min_on_time = 0.010" in DEFAULT
    path.write_text(DEFAULT.replace("min_on_time = 0.010", f'min_on_time = "{NAME}"', 1))
    _refused(["check-config", str(path)], f"{path}: thrusters.min_on_time:", NAME)


@pytest.mark.parametrize("source", [NAME, f"opencv:{NAME}"])
def test_vision_source_as_typed(source):
    _refused(["vision", "--source", source, "--frames", "1"], NAME)


def _commands(group, path=()):
    for name, cmd in getattr(group, "commands", {}).items():
        yield (*path, name), cmd
        yield from _commands(cmd, (*path, name))


def test_every_help_text_renders_every_character_it_holds():
    """Typer renders help with rich markup: a bracketed word ("[zenoh] of the config") is taken
    for a style tag and vanishes unless escaped (\\[)."""
    from rich.text import Text
    from typer.main import get_command

    lost = []
    for path, cmd in _commands(get_command(app)):
        for text in [cmd.help or ""] + [getattr(p, "help", None) or "" for p in cmd.params]:
            if Text.from_markup(text).plain != text.replace("\\[", "["):
                lost.append(f"{' '.join(path)}: {text!r}")
    assert not lost, "\n".join(lost)
