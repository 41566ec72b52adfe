"""AUTO mission execution: the stored items flown one after the other.

Supported items: NAV_TAKEOFF, NAV_WAYPOINT (param1 hold time [s], param2
acceptance radius [m], else the firmware's default, param4 yaw [deg]),
NAV_LOITER_TIME, DO_CHANGE_SPEED, CONDITION_YAW, NAV_LAND and
NAV_RETURN_TO_LAUNCH; other items are skipped, as PX4 does with items it
cannot fly. MISSION_ITEM_REACHED and MISSION_CURRENT are sent as items
complete.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fleet_types import wrap_angle
from mavlink_bridge.sim.geo import HomeGeo
from mavlink_bridge.sim.mission import MissionItem, MissionServer
from mavlink_bridge.sim.navigator import REACHED_ALT_M, Navigator, Target
from mavlink_bridge.sim.vehicle import Setpoint

_GLOBAL_FRAMES = (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL)
_RELATIVE_FRAMES = (
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
)
_YAW_REACHED_RAD = math.radians(3.0)
_LAND_ABOVE_M = 0.5
"""NAV_LAND descends once this close to the landing point horizontally [m]."""
_MIN_TAKEOFF_M = 0.5


class MissionHost(Protocol):
    """What the mission runner asks of the autopilot that runs it."""

    landed: bool
    """Whether the autopilot considers the vehicle landed (ends a NAV_LAND)."""
    outbox: list[Any]
    """Where MISSION_ITEM_REACHED / MISSION_CURRENT go."""

    def mission_finished(self) -> None:
        """The last item is done (PX4 switches to hold; ArduCopter holds in AUTO)."""

    def return_to_launch(self, now_s: float) -> None:
        """A NAV_RETURN_TO_LAUNCH item starts at clock time ``now_s`` [s]."""


class MissionRunner:
    """Flies the vehicle's stored mission in AUTO.

    Args:
        mission: the stored mission (its current item advances as items complete).
        nav: the navigator whose target the items set (and whose acceptance radius they default to).
        geo: WGS84 of the local origin, for global item frames.
        host: the autopilot it runs for.
    """

    def __init__(self, mission: MissionServer, nav: Navigator, geo: HomeGeo, host: MissionHost) -> None:
        self.mission = mission
        self.nav = nav
        self.geo = geo
        self.host = host
        self._handlers: dict[int, Callable[[MissionItem, float], Setpoint | None]] = {
            mavlink.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            mavlink.MAV_CMD_NAV_WAYPOINT: self._waypoint,
            mavlink.MAV_CMD_NAV_LOITER_TIME: self._waypoint,
            mavlink.MAV_CMD_DO_CHANGE_SPEED: self._change_speed,
            mavlink.MAV_CMD_CONDITION_YAW: self._condition_yaw,
            mavlink.MAV_CMD_NAV_LAND: self._land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._return,
        }
        self.finished = False
        self.item_since_s: float | None = None
        """When the current item's phase began (reached, turning, descending) [clock s]; None: not yet."""

    def restart(self) -> None:
        """Fly the current item from its beginning (a mode change or a new mission)."""
        self.finished = False
        self.item_since_s = None

    def setpoint(self, now_s: float) -> Setpoint | None:
        """What the current item asks the controller to track (None: landed at its end)."""
        items = self.mission.items
        seq = self.mission.current_seq
        if self.finished or not 0 <= seq < len(items):
            return self.nav.hold_sp()
        item = items[seq]
        handler = self._handlers.get(item.command, self._skip)
        return handler(item, now_s)

    def _advance(self, item: MissionItem) -> None:
        self.host.outbox.append(mavlink.MAVLink_mission_item_reached_message(item.seq))
        self.item_since_s = None
        if not self.mission.set_current(item.seq + 1):
            self.finished = True
            self.host.mission_finished()
        self.host.outbox.append(self.mission.current_message())

    def item_ned(self, item: MissionItem) -> tuple[float, float, float]:
        """Where ``item`` points [m; NED]; lat/lon 0/0 means here, unknown frames here too."""
        n, e, d = self.nav.pos()
        if item.frame in _GLOBAL_FRAMES:
            if item.x == 0 and item.y == 0:
                return n, e, -(item.z - self.geo.alt_amsl_m)
            return self.geo.geodetic_to_ned(item.x * 1e-7, item.y * 1e-7, item.z)
        if item.frame in _RELATIVE_FRAMES:
            if item.x == 0 and item.y == 0:
                return n, e, -item.z
            n2, e2, _ = self.geo.geodetic_to_ned(item.x * 1e-7, item.y * 1e-7, self.geo.alt_amsl_m)
            return n2, e2, -item.z
        if item.frame == mavlink.MAV_FRAME_LOCAL_NED:
            return item.x * 1e-4, item.y * 1e-4, item.z
        return n, e, d

    def _acceptance_radius_m(self, item: MissionItem) -> float:
        if math.isfinite(item.param2) and item.param2 > 0:
            return item.param2
        return self.nav.params().acceptance_radius_m

    def _takeoff(self, item: MissionItem, now_s: float) -> Setpoint | None:
        nav = self.nav
        if nav.target is None or self.item_since_s is None:
            n, e, _ = nav.pos()
            nav.target = Target((n, e, -max(-self.item_ned(item)[2], _MIN_TAKEOFF_M)), nav.body.state.yaw_ned_rad)
            self.item_since_s = now_s
        if abs(nav.body.estimated_pos_ned_m[2] - nav.target.pos_ned_m[2]) < REACHED_ALT_M:
            self._advance(item)
        return nav.hold_sp()

    def _waypoint(self, item: MissionItem, now_s: float) -> Setpoint | None:
        nav = self.nav
        goal = self.item_ned(item)
        yaw = None
        if item.command == mavlink.MAV_CMD_NAV_WAYPOINT and math.isfinite(item.param4):
            yaw = math.radians(item.param4)
        if yaw is None and nav.target is not None:
            yaw = nav.target.yaw_ned_rad
        nav.target = Target(goal, yaw)
        hold_s = item.param1 if math.isfinite(item.param1) and item.param1 > 0 else 0.0
        if self.item_since_s is None:
            dist = float(np.linalg.norm(np.asarray(nav.body.estimated_pos_ned_m) - np.asarray(goal)))
            if dist < self._acceptance_radius_m(item):
                self.item_since_s = now_s
        if self.item_since_s is not None and now_s - self.item_since_s >= hold_s:
            self._advance(item)
        return nav.hold_sp()

    def _change_speed(self, item: MissionItem, now_s: float) -> Setpoint | None:
        if item.param2 > 0 and math.isfinite(item.param2):
            self.nav.cruise_override_mps = item.param2
        self._advance(item)
        return self.nav.hold_sp()

    def _condition_yaw(self, item: MissionItem, now_s: float) -> Setpoint | None:
        nav = self.nav
        yaw_now = nav.body.state.yaw_ned_rad
        base = yaw_now if item.param4 == 1 else 0.0
        sign = -1.0 if item.param3 == -1 else 1.0
        target = nav.ensure_target()
        if self.item_since_s is None:
            target = nav.target = Target(target.pos_ned_m, base + sign * math.radians(item.param1))
            self.item_since_s = now_s
        goal_yaw = target.yaw_ned_rad if target.yaw_ned_rad is not None else yaw_now
        err = wrap_angle(yaw_now - goal_yaw)
        if abs(err) < _YAW_REACHED_RAD:
            self._advance(item)
        return nav.hold_sp()

    def _land(self, item: MissionItem, now_s: float) -> Setpoint | None:
        nav = self.nav
        goal = self.item_ned(item)
        if self.item_since_s is None:
            n, e, d = nav.pos()
            nav.target = Target((goal[0], goal[1], d), nav.target.yaw_ned_rad if nav.target else None)
            if math.hypot(n - goal[0], e - goal[1]) < _LAND_ABOVE_M:
                self.item_since_s = now_s
            return nav.hold_sp()
        if self.host.landed:
            self._advance(item)
            return None
        return nav.land_sp((goal[0], goal[1]))

    def _return(self, item: MissionItem, now_s: float) -> Setpoint | None:
        self._advance(item)
        self.host.return_to_launch(now_s)
        return self.nav.rtl_sp()

    def _skip(self, item: MissionItem, now_s: float) -> Setpoint | None:
        self._advance(item)
        return self.nav.hold_sp()
