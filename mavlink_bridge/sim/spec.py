"""What the simulator needs to know of one vehicle: ids, firmware, home, limits.

The simulator takes these specs, never a mission scenario: the ground
station builds them from its scenario (``gcs.sim_vehicles``), so the wire
layer holds no scenario policy and imports nothing from the planner.
"""

from __future__ import annotations

from dataclasses import dataclass

from fleet_types import Autopilot
from mavlink_bridge.sim.geo import HomeGeo
from mavlink_bridge.sim.vehicle import AirframeModel, Limits

DEFAULT_ACCURACY_M = (0.005, 0.005)
"""Horizontal and vertical position accuracy the simulated vehicles report [m, 1 sigma]. The
simulated estimate is the true state, exact to the telemetry's encoding (float32 metres,
GLOBAL_POSITION_INT millimetres), so 5 mm is stated, not an error it makes; a VehicleSpec
can state another (real SIH: about 0.5 m vertical). A larger default would mark small
but real margins NOT VERIFIED in the product's verdict."""


@dataclass(frozen=True)
class VehicleSpec:
    """What the fleet needs to build one simulated vehicle.

    Attributes:
        name: vehicle name (in log lines; ``SimFleet.node(name)``).
        system_id: MAVLink system id (1-255).
        autopilot: the firmware it runs (its personality and profile).
        home_enu_m: where the vehicle boots, on the ground; also its local NED origin
            [m; the ground station's ENU frame, for ``SimFleet.position_enu_m``].
        home_geo: WGS84 of the home.
        limits: airframe limits [NED axes].
        component_id: MAVLink component id of the autopilot.
        accuracy_m: horizontal and vertical position accuracy reported in GPS_RAW_INT
            (h_acc, v_acc) and ESTIMATOR_STATUS [m, 1 sigma].
        airframe: the physics it flies: our light-drag point mass, or PX4 SIH's quadrotor
            (PX4 only; its drag from the parameters ``SIH_KDV`` / ``SIH_MASS``).
    """

    name: str
    system_id: int
    autopilot: Autopilot
    home_enu_m: tuple[float, float, float]
    home_geo: HomeGeo
    limits: Limits
    component_id: int = 1
    accuracy_m: tuple[float, float] = DEFAULT_ACCURACY_M
    airframe: AirframeModel = AirframeModel.DEFAULT

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 255:
            raise ValueError(f"vehicle {self.name!r}: system id {self.system_id} is not in 1-255")
        if self.airframe is AirframeModel.SIH and self.autopilot is not Autopilot.PX4:
            raise ValueError(f"vehicle {self.name!r}: the SIH airframe is PX4's simulator; "
                             f"{self.autopilot.value} has none (use the default airframe)")
