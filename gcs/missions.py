"""Plans as autopilot missions: the planner's path, encoded by the bridge for each vehicle's firmware.

``planning.mission_path`` reduces a plan to timed waypoints (pure geometry
and timing); ``mavlink_bridge.mission_items`` encodes them as MAVLink items
for one firmware (its :class:`~mavlink_bridge.autopilots.AutopilotProfile`).
This module joins the two for the shell commands (``gcs upload``,
``gcs export``): the scenario names each vehicle's autopilot.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

from fleet_types import Autopilot
from mavlink_bridge.autopilots import AutopilotProfile, profile_for
from mavlink_bridge.mission_items import EncodingOptions, LatLonAlt, MissionItem, encode_mission
from planning.errors import ScenarioError
from planning.mission_path import Fidelity, MissionPathError, PathOptions, Waypoint, mission_path
from planning.plan import Plan, VehiclePlan
from planning.scenario import Scenario


@dataclass(frozen=True)
class VehicleMission:
    """One vehicle's mission.

    Attributes:
        vehicle: vehicle name.
        profile: the firmware the items are encoded for.
        items: the items in upload order (index = MAVLink seq; item 0 is home
            where the firmware says so).
        home: launch point (lat [deg], lon [deg], alt AMSL [m]).
        waypoints: the reduced path with timing [ENU, plan time].
        fidelity: path bound and timing loss (with the firmware's hold rounding).
    """

    vehicle: str
    profile: AutopilotProfile
    items: tuple[MissionItem, ...]
    home: LatLonAlt
    waypoints: tuple[Waypoint, ...]
    fidelity: Fidelity

    @property
    def autopilot(self) -> Autopilot:
        """The firmware the mission is for."""
        return self.profile.autopilot


def mission_for_vehicle(
    scenario: Scenario,
    vehicle_name: str,
    vehicle_plan: VehiclePlan,
    *,
    autopilot: Autopilot | None = None,
    path: PathOptions | None = None,
    encoding: EncodingOptions | None = None,
) -> VehicleMission:
    """One vehicle's mission from its plan; ``autopilot`` defaults to the scenario's.

    Raises:
        ScenarioError: the scenario has no origin.
        MissionPathError: the vehicle is unknown.
    """
    if scenario.origin is None:
        raise ScenarioError("origin", "a mission needs the scenario's geodetic origin (lat, lon, alt)")
    p = mission_path(scenario, vehicle_name, vehicle_plan, path)
    profile = profile_for(autopilot or scenario.vehicle(vehicle_name).mavlink.autopilot)
    enc = encode_mission(profile, p.waypoints, home_enu_m=p.home_enu_m, origin=scenario.origin, options=encoding)
    fidelity = dataclasses.replace(p.fidelity, hold_rounding_s=enc.hold_rounding_s)
    return VehicleMission(vehicle_name, profile, enc.items, enc.home, p.waypoints, fidelity)


def fleet_missions(
    scenario: Scenario,
    plan: Plan,
    *,
    autopilots: Mapping[str, Autopilot] | None = None,
    path: PathOptions | None = None,
    encoding: EncodingOptions | None = None,
) -> dict[str, VehicleMission]:
    """Every planned vehicle's mission (vehicle name -> mission), in plan order.

    Raises:
        MissionPathError: the plan names a vehicle the scenario does not have.
    """
    out: dict[str, VehicleMission] = {}
    for name, vp in plan.vehicles.items():
        if name not in scenario.vehicle_names:
            raise MissionPathError(
                f"plan vehicle {name!r} is not in scenario {scenario.name!r} "
                f"(vehicles: {', '.join(scenario.vehicle_names)})"
            )
        out[name] = mission_for_vehicle(scenario, name, vp, autopilot=(autopilots or {}).get(name),
                                        path=path, encoding=encoding)
    return out
