"""The simulator is wire layer only: mavlink_bridge/sim imports nothing from the planner or the ground station.

It takes its vehicles as :class:`~mavlink_bridge.sim.spec.VehicleSpec`
(built by ``gcs.sim_vehicles`` from a scenario), so a scenario never
reaches it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SIM = Path(__file__).resolve().parents[1] / "mavlink_bridge" / "sim"
FORBIDDEN = ("planning", "gcs")


def imported_modules(source: str) -> set[str]:
    """Every module an ``import`` or ``from ... import`` in ``source`` names (relative ones with their dots)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            found.add("." * node.level + (node.module or ""))
    return found


def forbidden_imports(source: str) -> list[str]:
    """The imports of ``source`` that reach into the planner or the ground station."""
    return sorted(m for m in imported_modules(source) if m.split(".")[0] in FORBIDDEN or m.startswith(".."))


@pytest.mark.parametrize("path", sorted(SIM.glob("*.py")), ids=lambda p: p.name)
def test_simulator_module_imports_nothing_from_planning_or_gcs(path: Path) -> None:
    assert forbidden_imports(path.read_text()) == [], f"{path.name} must not depend on the planner or gcs"


def test_the_check_sees_every_import_form() -> None:
    # The check must not be blind: each of these forms is a dependency on the planner.
    for line in ("import planning", "import planning.scenario as s", "from planning.scenario import Autopilot",
                 "from planning import scenario", "def f():\n    from gcs.cli import main", "from .. import planning"):
        assert forbidden_imports(line), line
    assert forbidden_imports("from mavlink_bridge.sim.firmware import Firmware\nimport math") == []
