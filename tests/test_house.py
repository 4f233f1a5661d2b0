"""House rules the renovation set (issue 11), kept by a test: no function in the four packages
is longer than 120 lines, except the numba kernels ARCHITECTURE.md lists with the reason."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("calibrate", "plant", "bench", "plans")
MAX_LINES = 120
#: numba kernels allowed to be longer (one compiled loop body each; see ARCHITECTURE.md)
KERNELS = {
    "plant/ecu/ecu.py:ecu_tick",
    "plant/models/driveline.py:driveline_step",
    "plant/models/driver.py:driver_tick",
    "plant/models/engine.py:_core",
}


def _is_numba(fn: ast.FunctionDef) -> bool:
    return any("jit" in ast.unparse(d) for d in fn.decorator_list)


def _long_functions() -> dict[str, tuple[int, bool]]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).as_posix()
            for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = node.end_lineno - node.lineno + 1
                    if n > MAX_LINES:
                        out[f"{rel}:{node.name}"] = (n, _is_numba(node))
    return out


def test_no_function_longer_than_120_lines_but_the_listed_kernels() -> None:
    long = _long_functions()
    assert set(long) <= KERNELS, {k: v for k, v in long.items() if k not in KERNELS}
    assert all(numba for _, numba in long.values())
    text = (ROOT / "ARCHITECTURE.md").read_text(encoding="utf-8")
    assert all(k.split(":")[1] in text for k in KERNELS)  # listed with the reason
