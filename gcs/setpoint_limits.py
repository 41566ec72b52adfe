"""A scenario vehicle's setpoint limits: scenario policy, built here and handed to the wire layer."""

from __future__ import annotations

from mavlink_bridge.setpoints import SetpointLimits
from planning.scenario import Scenario


def setpoint_limits(
    scenario: Scenario, vehicle: str, *, allow_replan_limits: bool = False, **tolerances: float
) -> SetpointLimits:
    """Limits of ``vehicle`` in ``scenario`` (workspace, velocity, acceleration); the replanner's relaxed ones if allowed.

    ``tolerances`` are :class:`SetpointLimits`' slack fields
    (``workspace_tolerance_m``, ``velocity_tolerance_mps``, ``acceleration_tolerance_mps2``).
    """
    v = scenario.vehicle(vehicle)
    vmax = v.replan_max_velocity_mps if allow_replan_limits else v.max_velocity_mps
    amax = v.replan_max_acceleration_mps2 if allow_replan_limits else v.max_acceleration_mps2
    return SetpointLimits(scenario.workspace, vmax, amax, **tolerances)
