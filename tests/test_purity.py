"""The planning core is pure: it imports no shell package and does no I/O."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLANNING = sorted((ROOT / "planning").rglob("*.py"))

FORBIDDEN_MODULES = {"gcs", "mavlink_bridge", "socket", "pymavlink", "mavsdk", "rerun", "subprocess", "threading", "asyncio", "logging"}
# Durations may be measured (time.perf_counter) to report solve times; the core
# never sleeps or reads wall-clock time, which would make plans depend on when they ran.
FORBIDDEN_ATTRS = {("time", "sleep"), ("time", "time"), ("time", "monotonic"), ("datetime", "now")}
FORBIDDEN_CALLS = {"open", "print", "input"}


def _imports(tree: ast.AST) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("path", PLANNING, ids=lambda p: str(p.relative_to(ROOT)))
def test_planning_module_is_pure(path: Path) -> None:
    tree = ast.parse(path.read_text(), filename=str(path))
    bad = _imports(tree) & FORBIDDEN_MODULES
    assert not bad, f"{path.name} imports {sorted(bad)}"
    calls = {
        node.func.id
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
    }
    assert not calls & FORBIDDEN_CALLS, f"{path.name} calls {sorted(calls & FORBIDDEN_CALLS)}"
    attrs = {
        (node.value.id, node.attr)
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
    }
    assert not attrs & FORBIDDEN_ATTRS, f"{path.name} uses {sorted(attrs & FORBIDDEN_ATTRS)}"


def test_there_are_planning_modules() -> None:
    assert len(PLANNING) >= 5
