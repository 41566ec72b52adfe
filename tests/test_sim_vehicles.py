"""gcs/sim_vehicles.py: the scenario policy the simulator does not hold (boot point, ids, firmware, limits)."""

from __future__ import annotations

import dataclasses

import pytest

from fleet_types import Autopilot
from gcs.sim_vehicles import DEFAULT_ORIGIN, sim_vehicle_specs
from planning.scenario import MavlinkConfig
from tests.sim_support import make_scenario


def test_specs_boot_on_the_floor_with_the_relaxed_limits_and_the_scenarios_ids() -> None:
    sc = make_scenario(2)
    sc = dataclasses.replace(sc, vehicles=(
        dataclasses.replace(sc.vehicles[0], home_enu_m=(1.0, 2.0, 3.0)),
        dataclasses.replace(sc.vehicles[1], mavlink=MavlinkConfig(system_id=0, autopilot=Autopilot.ARDUPILOT)),
    ))
    a, b = sim_vehicle_specs(sc)
    assert a.home_enu_m == (1.0, 2.0, sc.workspace.lo[2])  # below its home, on the workspace floor
    assert a.limits.max_velocity_mps == (4.0, 4.0, 2.5)  # NED: the replan limits (north, east, down)
    assert (a.system_id, a.autopilot) == (1, Autopilot.PX4)
    assert (b.system_id, b.autopilot) == (2, Autopilot.ARDUPILOT)  # system id 0: its index + 1
    assert a.home_geo.lat_deg == pytest.approx(DEFAULT_ORIGIN.lat_deg, abs=1e-4)  # no origin: PX4 SITL's home
    assert all(s.autopilot is Autopilot.ARDUPILOT for s in sim_vehicle_specs(sc, Autopilot.ARDUPILOT))
