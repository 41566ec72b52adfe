"""The simulator runs without the planner: a fleet built from VehicleSpecs loads no planning or gcs module.

(tests/test_bridge_imports.py walks every import statement of mavlink_bridge,
sim/ included; this runs one, so an import chain through another module
counts too.)
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROGRAM = """
import sys
from fleet_types import Autopilot
from mavlink_bridge.clock import ManualClock
from mavlink_bridge.sim.fleet import SimFleet
from mavlink_bridge.sim.geo import HomeGeo
from mavlink_bridge.sim.spec import VehicleSpec
from mavlink_bridge.sim.vehicle import Limits

specs = [VehicleSpec(f"v{i}", i + 1, autopilot, (4.0 * i, 0.0, 0.0), HomeGeo(47.0, 8.0, 400.0), Limits())
         for i, autopilot in enumerate(Autopilot)]
with SimFleet(specs, ManualClock(), base_port=int(sys.argv[1]), gcs_port=None) as fleet:
    fleet.step(1.0)
    assert [fleet.mode_name(i) for i in range(2)] == ["AUTO.LOITER", "STABILIZE"], fleet.mode_name(1)
print(sorted(m for m in sys.modules if m.split(".")[0] in ("planning", "gcs")))
"""


def test_a_fleet_runs_without_loading_the_planner() -> None:
    from mavlink_bridge.ports import free_udp_base

    out = subprocess.run([sys.executable, "-c", PROGRAM, str(free_udp_base(2))], cwd=ROOT, capture_output=True,
                         text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
