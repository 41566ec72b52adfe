"""The autopilot's own targets: hold, pilot descent, take-off height, landing and return to launch.

The :class:`Navigator` keeps the target of the modes that fly themselves
and turns it into the :class:`~mavlink_bridge.sim.vehicle.Setpoint` the
controller tracks. Every position is in the vehicle-local NED frame [m]
whose origin is home on the ground.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from mavlink_bridge.sim.vehicle import PointMass, Setpoint

REACHED_ALT_M = 0.3
"""An altitude target counts as reached within this [m]."""
GROUND_ALT_M = 0.05
"""A target this close to the ground [m] keeps a landed vehicle on it."""
HOME_REACHED_M = 0.3
"""RTL lands once this close to home horizontally [m]."""


@dataclass(frozen=True)
class Target:
    """An autopilot target [m; NED] and heading [rad; 0 north, clockwise], None to keep it."""

    pos_ned_m: tuple[float, float, float]
    yaw_ned_rad: float | None = None


@dataclass(frozen=True)
class NavParams:
    """The firmware's navigation parameters in SI units (read every step: a PARAM_SET acts at once).

    Attributes:
        cruise_speed_mps: horizontal speed of autopilot-generated targets [m/s].
        land_speed_mps: descent speed when landing [m/s].
        rtl_alt_m: height above home of the return leg [m].
        acceptance_radius_m: waypoint acceptance radius when an item gives none [m].
    """

    cruise_speed_mps: float
    land_speed_mps: float
    rtl_alt_m: float
    acceptance_radius_m: float


class Navigator:
    """The current autopilot target and the setpoints of hold, land and RTL.

    Args:
        body: the point mass it flies (its state is read, never written).
        params: the firmware's navigation parameters now.
    """

    def __init__(self, body: PointMass, params: Callable[[], NavParams]) -> None:
        self.body = body
        self.params = params
        self.reset()

    def reset(self) -> None:
        """No target, the return phase at its start, the cruise speed from the parameters."""
        self.target: Target | None = None
        self.cruise_override_mps: float | None = None
        """Set by DO_CHANGE_SPEED; None: the parameter."""
        self._rtl_phase = "climb"
        self._rtl_alt_d = 0.0

    def pos(self) -> tuple[float, float, float]:
        """The vehicle's position [m; NED] as floats."""
        p = self.body.estimated_pos_ned_m
        return float(p[0]), float(p[1]), float(p[2])

    def hold_here(self) -> None:
        """Make the current position and heading the target."""
        self.target = Target(self.pos(), self.body.state.yaw_ned_rad)

    def ensure_target(self) -> Target:
        """The target, holding here first if there is none."""
        if self.target is None:
            self.hold_here()
        assert self.target is not None
        return self.target

    def cruise_speed_mps(self) -> float:
        """The horizontal speed of autopilot targets [m/s] (DO_CHANGE_SPEED or the parameter)."""
        if self.cruise_override_mps is not None:
            return self.cruise_override_mps
        return self.params().cruise_speed_mps

    def hold_sp(self) -> Setpoint:
        """Fly to the target at cruise speed and hold there."""
        t = self.ensure_target()
        return Setpoint(pos_ned_m=t.pos_ned_m, yaw_ned_rad=t.yaw_ned_rad, max_speed_xy_mps=self.cruise_speed_mps())

    def landed_hold_sp(self) -> Setpoint | None:
        """A hold for a landed vehicle whose target is on the ground (keeps it there), else None."""
        t = self.target
        if t is not None and t.pos_ned_m[2] >= -GROUND_ALT_M:
            return Setpoint(pos_ned_m=t.pos_ned_m)
        return None

    def takeoff_reached(self) -> bool:
        """Whether the vehicle is within :data:`REACHED_ALT_M` of the target's height."""
        t = self.target
        return t is not None and abs(self.body.estimated_pos_ned_m[2] - t.pos_ned_m[2]) < REACHED_ALT_M

    def climbing_to_takeoff(self) -> bool:
        """Whether the vehicle is still below the take-off target by more than :data:`REACHED_ALT_M`."""
        t = self.target
        return t is not None and self.body.estimated_pos_ned_m[2] > t.pos_ned_m[2] + REACHED_ALT_M

    def pilot_sp(self, down_mps: float) -> Setpoint:
        """A pilot mode with the throttle stick low: position held horizontally, descending at ``down_mps``."""
        t = self.ensure_target()
        n, e, _ = t.pos_ned_m
        return Setpoint(pos_ned_m=(n, e, math.nan), vel_ned_mps=(0.0, 0.0, down_mps), yaw_ned_rad=t.yaw_ned_rad)

    def land_sp(self, north_east: tuple[float, float] | None = None) -> Setpoint:
        """Descend at the landing speed above ``north_east`` [m; NED] (default: the target)."""
        if north_east is None:
            t = self.ensure_target()
            north_east = (t.pos_ned_m[0], t.pos_ned_m[1])
        return Setpoint(
            pos_ned_m=(north_east[0], north_east[1], math.nan),
            vel_ned_mps=(0.0, 0.0, self.params().land_speed_mps),
            yaw_ned_rad=self.target.yaw_ned_rad if self.target else None,
        )

    def start_rtl(self) -> None:
        """Begin a return to launch with the climb."""
        self._rtl_phase = "climb"

    def rtl_sp(self) -> Setpoint:
        """Return to launch: climb to the return height, fly home at cruise speed, land."""
        n, e, d = self.pos()
        if self._rtl_phase == "climb":
            cruise_d = min(d, -self.params().rtl_alt_m)
            if abs(d - cruise_d) >= REACHED_ALT_M:
                above = (self.target.pos_ned_m[0], self.target.pos_ned_m[1]) if self.target else (n, e)
                return Setpoint(pos_ned_m=(above[0], above[1], cruise_d))
            self._rtl_phase = "return"
            self._rtl_alt_d = cruise_d
        if self._rtl_phase == "return":
            if math.hypot(n, e) >= HOME_REACHED_M:
                return Setpoint(pos_ned_m=(0.0, 0.0, self._rtl_alt_d), max_speed_xy_mps=self.cruise_speed_mps())
            self._rtl_phase = "land"
        return self.land_sp((0.0, 0.0))
