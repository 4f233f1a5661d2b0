"""The plant package: no import circle (module-level or inside functions), and no import of
the packages above it (bench, calibrate, plans)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "plant"


def _imports() -> dict[str, set[str]]:
    mods: dict[str, set[str]] = {}
    for f in ROOT.rglob("*.py"):
        parts = f.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        deps: set[str] = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:  # "from pkg import sub": the submodule, not the package
                    sub = ROOT.parent.joinpath(*f"{node.module}.{a.name}".split("."))
                    is_sub = sub.with_suffix(".py").exists() or (sub / "__init__.py").exists()
                    deps.add(f"{node.module}.{a.name}" if is_sub else node.module)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        mods[name] = deps
    return mods


def test_plant_imports_nothing_above_it():
    bad = {
        (m, d)
        for m, deps in _imports().items()
        for d in deps
        if d.split(".")[0] in ("bench", "calibrate", "plans")
    }
    assert not bad


def test_no_import_circle_inside_plant():
    mods = _imports()
    # "plant" itself (the package) only re-exports lazily; edges to it are not dependencies
    graph = {
        m: {d for d in deps if d in mods and d not in (m, "plant")} for m, deps in mods.items()
    }
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                return [*stack[stack.index(d) :], d]
            if d not in state and (cycle := visit(d)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            cycle = visit(m)
            assert cycle is None, " -> ".join(cycle)
