"""The simulated vehicles of a scenario: the scenario policy the simulator must not hold.

:class:`~mavlink_bridge.sim.fleet.SimFleet` takes one
:class:`~mavlink_bridge.sim.spec.VehicleSpec` per vehicle; this module
decides them from a scenario: where each vehicle boots (on the workspace
floor below its home), its system id, its firmware, and what its airframe
can do (the relaxed replanning limits, since the normal ones are the
planner's choice, not the vehicle's).
"""

from __future__ import annotations

from collections.abc import Sequence

from mavlink_bridge.frames import enu_to_geodetic
from mavlink_bridge.sim.geo import HomeGeo
from mavlink_bridge.sim.spec import VehicleSpec
from mavlink_bridge.sim.vehicle import AirframeModel, Limits
from planning.scenario import Autopilot, Origin, Scenario

DEFAULT_ORIGIN = Origin(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)
"""Used when a scenario has no origin (PX4 SITL's default home, Zurich)."""


def _axis_max(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    return (max(a[0], b[0]), max(a[1], b[1]), max(a[2], b[2]))


def sim_vehicle_specs(
    scenario: Scenario, autopilot: Autopilot | None = None, airframe: AirframeModel = AirframeModel.DEFAULT,
) -> list[VehicleSpec]:
    """One spec per scenario vehicle, homes in scenario ENU.

    Args:
        scenario: the fleet (homes, limits, MAVLink ids).
        autopilot: overrides every vehicle's firmware if given.
        airframe: the physics every vehicle flies (SIH: PX4 vehicles only, ValueError otherwise).
    """
    origin = scenario.origin or DEFAULT_ORIGIN
    specs = []
    for i, v in enumerate(scenario.vehicles):
        # A vehicle boots on the ground below its scenario home (the workspace floor):
        # that point is its EKF origin, and the plan's home is above it.
        home = (float(v.home_enu_m[0]), float(v.home_enu_m[1]), float(scenario.workspace.lo[2]))
        lat, lon, alt = enu_to_geodetic(home, origin)
        specs.append(
            VehicleSpec(
                name=v.name,
                system_id=v.mavlink.system_id if v.mavlink.system_id else i + 1,
                autopilot=autopilot or v.mavlink.autopilot,
                home_enu_m=home,
                home_geo=HomeGeo(float(lat), float(lon), float(alt)),
                limits=Limits.from_enu(
                    _axis_max(v.max_velocity_mps, v.replan_max_velocity_mps),
                    _axis_max(v.max_acceleration_mps2, v.replan_max_acceleration_mps2),
                ),
                component_id=v.mavlink.component_id,
                airframe=airframe,
            )
        )
    return specs
