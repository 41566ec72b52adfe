"""The wire layer does not depend on the planner, and the shared types depend on nothing.

Direction of dependency: ``gcs`` -> ``mavlink_bridge`` -> ``fleet_types`` and
``gcs`` -> ``planning`` -> ``fleet_types``. ``mavlink_bridge`` (the
simulator in ``sim/`` too: it takes VehicleSpecs that gcs builds from the
scenario) imports nothing from ``planning`` or ``gcs``; ``fleet_types`` imports only the standard library.
Imports inside functions count too: every import statement is walked.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BRIDGE = sorted((ROOT / "mavlink_bridge").rglob("*.py"))
FLEET_TYPES = sorted((ROOT / "fleet_types").rglob("*.py"))


def _imported_packages(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            names.add("<relative>")
    return names


def test_the_walk_sees_every_kind_of_import(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text("import planning.scenario\ndef f():\n    from planning.trajectory import Trajectory\n"
                   "    from . import x\n")
    assert _imported_packages(src) == {"planning", "<relative>"}


@pytest.mark.parametrize("path", BRIDGE, ids=lambda p: str(p.relative_to(ROOT)))
def test_bridge_module_does_not_import_the_planner(path: Path) -> None:
    bad = _imported_packages(path) & {"planning", "gcs", "<relative>"}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize("path", FLEET_TYPES, ids=lambda p: str(p.relative_to(ROOT)))
def test_fleet_types_import_only_the_standard_library(path: Path) -> None:
    names = _imported_packages(path) - {"__future__"}
    outside = {n for n in names if n not in sys.stdlib_module_names}
    assert not outside, f"{path.relative_to(ROOT)} imports {sorted(outside)}"


def test_there_are_bridge_modules() -> None:
    assert len(BRIDGE) >= 10 and FLEET_TYPES


def test_planning_re_exports_the_shared_types() -> None:
    import fleet_types
    from planning import scenario

    assert scenario.Autopilot is fleet_types.Autopilot and scenario.Origin is fleet_types.Origin
