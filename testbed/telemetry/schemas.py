"""The payloads' JSON Schemas as shipped in testbed/data/schemas ("testbed.state", ...)."""

from __future__ import annotations

import json
from functools import cache
from importlib import resources


def _schema_dir():
    return resources.files("testbed") / "data" / "schemas"


@cache
def schema_names() -> tuple[str, ...]:
    """Every payload schema shipped in testbed/data/schemas ("testbed.state", ...)."""
    return tuple(sorted(f"testbed.{p.name[:-5]}" for p in _schema_dir().iterdir()
                        if p.name.endswith(".json")))


@cache
def schema_text(name: str) -> str:
    """The JSON Schema of payload `name` ("testbed.state"), as shipped."""
    if name not in schema_names():
        raise KeyError(f"no schema {name!r} (known: {', '.join(schema_names())})")
    return (_schema_dir() / f"{name.removeprefix('testbed.')}.json").read_text(encoding="utf-8")


def load_schema(name: str) -> dict:
    return json.loads(schema_text(name))
