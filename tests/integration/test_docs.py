"""The operator documentation in docs/ against the code it describes.

- docs/configuration.md is exactly what tools/gen_config_reference.py generates now;
- every telemetry topic (testbed.telemetry.keys.TOPICS), queryable, payload schema and operator
  command (testbed.telemetry.commands.COMMANDS) is in docs/telemetry.md, every safety trip reason in
  docs/troubleshooting.md, every CLI command registered on the app in docs/README.md;
- every folder of the package has a README.md;
- every relative link in docs/*.md points at a file that exists (and a heading that exists,
  for links with an anchor).
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest
from paths import REPO

import testbed.cli.commands  # noqa: F401  registers every sub-command on the app
from testbed.cli.main import app
from testbed.loop.safety import TripReason
from testbed.telemetry.commands import COMMANDS
from testbed.telemetry.keys import QUERYABLES, TOPICS
from testbed.telemetry.schemas import schema_names

ROOT = REPO
DOCS = ROOT / "docs"
PAGES = ("README.md", "architecture.md", "bring-up.md", "telemetry.md", "configuration.md", "troubleshooting.md",
         "fault-matrix.md", "security.md",
         "campaigns.md", "tutorial.md")
# package folders whose contents are described by the folder above (served or shipped as they are)
DATA_ONLY = {"testbed/ui/static", "testbed/data/schemas"}


def _generator():
    spec = importlib.util.spec_from_file_location("gen_config_reference", ROOT / "tools" / "gen_config_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _text(name: str) -> str:
    return (DOCS / name).read_text(encoding="utf-8")


def test_every_page_exists():
    assert sorted(p.name for p in DOCS.glob("*.md")) == sorted(PAGES)


def test_every_folder_of_the_package_has_its_readme():
    folders = [d for top in ("testbed", "drivers", "estimation", "control", "mocksim")
               for d in [ROOT / top, *(ROOT / top).rglob("*")]
               if d.is_dir() and d.name != "__pycache__" and d.relative_to(ROOT).as_posix() not in DATA_ONLY]
    assert [d.relative_to(ROOT).as_posix() for d in folders if not (d / "README.md").is_file()] == []


def test_the_configuration_reference_is_what_the_generator_gives():
    gen = _generator()
    text = gen.render()
    assert text == gen.render()  # deterministic
    assert _text("configuration.md") == text, \
        "docs/configuration.md is out of date: run .venv/bin/python tools/gen_config_reference.py"


def test_the_configuration_reference_covers_every_key_and_rule():
    from pydantic import BaseModel

    from testbed.config import TestbedConfig

    text = _text("configuration.md")

    def model_of(annotation) -> type[BaseModel] | None:
        for t in (annotation, *getattr(annotation, "__args__", ())):
            if isinstance(t, type) and issubclass(t, BaseModel):
                return t
        return None

    missing = []

    def walk(model: type[BaseModel], path: str) -> None:
        for name, f in model.model_fields.items():
            sub, full = model_of(f.annotation), f"{path}.{name}" if path else name
            if sub is not None:
                if f"`[{full}]`" not in text and f"`[[{full}]]`" not in text:
                    missing.append(f"[{full}]")
                walk(sub, full)
            elif not _row(text, f"`{name}`"):
                missing.append(full)

    walk(TestbedConfig, "")
    assert not missing, f"not in docs/configuration.md: {missing}"
    gen = _generator()
    assert gen.cross_key_rules(), "no Problem(...) found in config.py's rule functions"
    assert "| `rates.valves` | must be 1 / thrusters.pwm_period |" in text
    # the literal text of default.toml, not a float's repr
    assert "| `supply_pressure` | float > 0 | `6.0e5` | Pa |" in text


def _row(text: str, first_cell: str) -> bool:
    return re.search(rf"^\| {re.escape(first_cell)} \|", text, re.M) is not None


def test_every_telemetry_topic_schema_queryable_and_command_is_documented():
    text = _text("telemetry.md")
    assert [t for t in TOPICS if not _row(text, f"`{t}`")] == [], "topics without a row in the key tree"
    assert [s for s in schema_names() if not _row(text, f"`{s}`")] == [], "schemas without a row"
    assert [q for q in QUERYABLES if not _row(text, f"`{q}`")] == [], "queryables without a row"
    assert [c for c in COMMANDS if f"`cmd/{c}`" not in text] == []


def test_every_safety_trip_reason_is_in_the_troubleshooting_table():
    text = _text("troubleshooting.md")
    assert [r.value for r in TripReason if not _row(text, f"`{r.value}`")] == []


def _cli_commands() -> list[str]:
    names = [c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands]
    for g in app.registered_groups:
        names += [f"{g.name} {c.name or c.callback.__name__}" for c in g.typer_instance.registered_commands]
    return names


def test_every_cli_command_is_in_the_readme_command_list():
    text = _text("README.md")
    names = _cli_commands()
    assert {"run", "sim", "ctl estop", "calibrate table"} <= set(names)
    missing = [n for n in names if re.search(rf"^\| `testbed {re.escape(n)}[ `]", text, re.M) is None]
    assert not missing, f"commands without a row in docs/README.md: {missing}"


_LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = re.sub(r"[`*_]", lambda m: "_" if m.group() == "_" else "", heading.strip().lower())
    return "".join(c for c in text if c.isalnum() or c in " -_").replace(" ", "-")


def anchors(path: Path) -> set[str]:
    out: set[str] = set()
    in_code = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        elif not in_code and (m := re.match(r"#{1,6} (.+)", line)):
            out.add(slug(m.group(1)))
    return out


@pytest.mark.parametrize("page", PAGES)
def test_every_relative_link_resolves(page):
    path = DOCS / page
    broken = []
    for target in _LINK.findall(path.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no heading #{anchor}")
    assert not broken, f"{page}: {broken}"


def test_the_link_checker_sees_a_broken_link(tmp_path):
    (tmp_path / "a.md").write_text("# Title `x`\n\n[ok](#title-x) [bad](nowhere.md) [bad anchor](#nope)\n")
    assert anchors(tmp_path / "a.md") == {"title-x"}
    found = _LINK.findall((tmp_path / "a.md").read_text())
    assert found == ["#title-x", "nowhere.md", "#nope"]
