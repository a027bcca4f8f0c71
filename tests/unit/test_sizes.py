"""Size limits of the code: no module over 500 lines, no function over 60, no class over 300.

Big pieces hide more than one idea; the limits keep each module one idea a newcomer can read
in one go. The sources are walked with `ast` (the subsystem folders and testbed/); a piece
over its limit fails the test by name unless it is in EXCEPTIONS, with the reason it may be.
An exception that is no longer needed fails too, so the table only holds what is still big.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from paths import REPO

ROOTS = ("testbed", "drivers", "estimation", "control", "mocksim")
MODULE_LINES, FUNCTION_LINES, CLASS_LINES = 500, 60, 300

# "path" exempts a module and everything in it, "path:Qualified.name" one function or class.
EXCEPTIONS: dict[str, str] = {}  # none: every piece is within its limit


@dataclass(frozen=True)
class Oversize:
    key: str  # "path" or "path:Qualified.name"
    what: str  # module, function, class
    lines: int
    limit: int

    def __str__(self) -> str:
        return f"{self.key}: {self.what} of {self.lines} lines (limit {self.limit})"


def oversized(path: Path, rel: str) -> list[Oversize]:
    """Every piece of one source file over its limit."""
    text = path.read_text(encoding="utf-8")
    out = []
    n = text.count("\n")
    if n > MODULE_LINES:
        out.append(Oversize(rel, "module", n, MODULE_LINES))

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                lines = child.end_lineno - child.lineno + 1
                is_class = isinstance(child, ast.ClassDef)
                limit = CLASS_LINES if is_class else FUNCTION_LINES
                if lines > limit:
                    out.append(Oversize(f"{rel}:{name}", "class" if is_class else "function", lines, limit))
                visit(child, f"{name}.")
            else:
                visit(child, prefix)

    visit(ast.parse(text, filename=rel), "")
    return out


@cache
def all_oversized() -> tuple[Oversize, ...]:
    found = []
    for root in ROOTS:
        for path in sorted((REPO / root).rglob("*.py")):
            found += oversized(path, path.relative_to(REPO).as_posix())
    return tuple(found)


def exempt(o: Oversize) -> bool:
    return o.key in EXCEPTIONS or o.key.split(":", 1)[0] in EXCEPTIONS


def test_no_module_function_or_class_over_its_limit():
    over = [o for o in all_oversized() if not exempt(o)]
    assert not over, "split these along their ideas (or add them to EXCEPTIONS with a reason):\n" + "\n".join(
        map(str, over))


def test_every_exception_is_still_needed_and_has_a_reason():
    found = all_oversized()
    needed = {o.key for o in found} | {o.key.split(":", 1)[0] for o in found}
    stale = [k for k in EXCEPTIONS if k not in needed]
    assert not stale, "within the limits now, remove from EXCEPTIONS: " + ", ".join(stale)
    assert all(reason.strip() for reason in EXCEPTIONS.values())


def test_the_walk_finds_an_oversize_piece(tmp_path):
    """The check itself can fail: a planted long function, class and module are each named."""
    body = "\n".join(f"    x{i} = {i}" for i in range(FUNCTION_LINES))
    src = f"def long():\n{body}\n\n\nclass Big:\n" + "\n".join(
        f"    def m{i}(self):\n        return {i}\n" for i in range(CLASS_LINES // 3 + 1))
    src += "\n" * (MODULE_LINES - src.count("\n") + 1)
    f = tmp_path / "planted.py"
    f.write_text(src, encoding="utf-8")
    found = {o.key: o for o in oversized(f, "planted.py")}
    assert set(found) == {"planted.py", "planted.py:long", "planted.py:Big"}
    assert found["planted.py:long"].lines == FUNCTION_LINES + 1
    assert str(found["planted.py:long"]) == (f"planted.py:long: function of {FUNCTION_LINES + 1} lines "
                                             f"(limit {FUNCTION_LINES})")
