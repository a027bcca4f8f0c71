"""Where the tests find the repository, their helper scripts and data (one place, not per file)."""

from __future__ import annotations

from pathlib import Path

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
DATA = TESTS / "data"
# The real photographs are read in place beside the repository, not copied into it (their README
# asks that; the tests that use them skip where the folder is absent).
REAL_PHOTOS = REPO.parent / "shared" / "data" / "vision" / "real"
# The shortest mission that goes through all three phases: what CI places on the full stack
# and on the bus (the built-in cases are breadth there).
SHORT_MISSION = DATA / "short_mission.toml"
