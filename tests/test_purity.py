"""The planning core is pure: it imports no shell package, does no I/O and reads no clock.

Durations may be measured with ``time.perf_counter`` to report solve times; the
core never sleeps or reads wall-clock (or CPU) time, and no plan stage gives
IPOPT a time limit, which would make plans depend on when and on how loaded a
machine they ran. The replanner is the one exception for IPOPT time limits:
its deadline is a real-time requirement of flight (planning/replan_problem.py).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLANNING = sorted((ROOT / "planning").rglob("*.py"))

FORBIDDEN_MODULES = {"gcs", "mavlink_bridge", "socket", "pymavlink", "mavsdk", "rerun", "subprocess", "threading",
                     "asyncio", "logging"}
#: The only names of the ``time`` module planning may use: a monotonic duration for reports.
ALLOWED_TIME = {"perf_counter", "perf_counter_ns"}
#: Clock reads of ``datetime`` / ``date`` objects.
FORBIDDEN_DATETIME_ATTRS = {"now", "utcnow", "today", "fromtimestamp"}
FORBIDDEN_CALLS = {"open", "print", "input"}
#: IPOPT options that bound a solve by time.
TIME_LIMIT_OPTIONS = ("max_wall_time", "max_cpu_time")
#: Modules allowed to give IPOPT a time limit: the replanner's real-time deadline.
TIME_LIMITED = {"replan_problem.py"}


def _imports(tree: ast.AST) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def clock_reads(source: str) -> list[str]:
    """Every clock read or sleep in ``source``: ``time.X`` (through any alias) and ``from time import X``
    with X not in :data:`ALLOWED_TIME`, and ``datetime``/``date`` ``now``/``today``-style calls."""
    tree = ast.parse(source)
    time_aliases: set[str] = set()
    found: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            time_aliases.update(a.asname or a.name for a in node.names if a.name == "time")
        elif isinstance(node, ast.ImportFrom) and node.module == "time":
            found += [f"from time import {a.name}" for a in node.names if a.name not in ALLOWED_TIME]
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            if node.value.id in time_aliases and node.attr not in ALLOWED_TIME:
                found.append(f"time.{node.attr}")
            if node.attr in FORBIDDEN_DATETIME_ATTRS and node.value.id in ("datetime", "date"):
                found.append(f"{node.value.id}.{node.attr}")
    return found


def time_limit_options(source: str) -> list[str]:
    """String constants in ``source`` that name an IPOPT time-limit option (``"ipopt.max_wall_time"``...)."""
    tree = ast.parse(source)
    return [node.value for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str)
            and any(node.value == o or node.value.endswith("." + o) for o in TIME_LIMIT_OPTIONS)]


@pytest.mark.parametrize("path", PLANNING, ids=lambda p: str(p.relative_to(ROOT)))
def test_planning_module_is_pure(path: Path) -> None:
    source = path.read_text()
    tree = ast.parse(source, filename=str(path))
    bad = _imports(tree) & FORBIDDEN_MODULES
    assert not bad, f"{path.name} imports {sorted(bad)}"
    calls = {
        node.func.id
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
    }
    assert not calls & FORBIDDEN_CALLS, f"{path.name} calls {sorted(calls & FORBIDDEN_CALLS)}"
    assert not clock_reads(source), f"{path.name} reads a clock: {clock_reads(source)}"


@pytest.mark.parametrize("path", PLANNING, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_plan_stage_gives_ipopt_a_time_limit(path: Path) -> None:
    if path.name in TIME_LIMITED:
        return
    options = time_limit_options(path.read_text())
    assert not options, f"{path.name} sets {options}: plan stages are bounded by iterations only"


def test_the_replanner_keeps_its_real_time_bound() -> None:
    # The exception is real: the replanner's deadline is a time bound (a real-time requirement).
    assert time_limit_options((ROOT / "planning" / "replan_problem.py").read_text())


@pytest.mark.parametrize("source, expected", [
    ("import time\nt = time.time()", ["time.time"]),
    ("import time as clock\nclock.sleep(1)", ["time.sleep"]),
    ("from time import monotonic\n", ["from time import monotonic"]),
    ("from time import time as now\n", ["from time import time"]),
    ("from time import process_time\n", ["from time import process_time"]),
    ("from datetime import datetime\nx = datetime.now()", ["datetime.now"]),
    ("import time\nt = time.perf_counter()", []),
    ("from time import perf_counter\nt = perf_counter()", []),
])
def test_the_clock_check_sees_every_form(source: str, expected: list[str]) -> None:
    assert clock_reads(source) == expected


def test_the_time_limit_check_sees_ipopt_options() -> None:
    assert time_limit_options('opts = {"ipopt.max_wall_time": 60.0}') == ["ipopt.max_wall_time"]
    assert time_limit_options('opts = {"ipopt": {"max_cpu_time": 1.0}}') == ["max_cpu_time"]
    assert time_limit_options('opts = {"ipopt.max_iter": 200}') == []


def test_there_are_planning_modules() -> None:
    assert len(PLANNING) >= 5
