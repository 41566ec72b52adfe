"""A mission path as MAVLink mission items for one firmware (commands, frames, dialect quirks).

The planner reduces a plan to timed waypoints in scenario ENU
(:mod:`planning.mission_path`); this module encodes them for one autopilot,
reading every firmware difference from its profile
(:class:`~mavlink_bridge.autopilots.MissionConventions`):

* ArduPilot reserves sequence 0 for home (``home_is_item0``): a home item
  (NAV_WAYPOINT, frame GLOBAL, altitude AMSL) is prepended; the vehicle
  overwrites it with its own. PX4 keeps home outside the mission.
* NAV_TAKEOFF: PX4 takes off at the item's lat/lon and uses param4 as yaw
  (``takeoff_at_position``); ArduCopter ignores params 1-4 and lat/lon and
  climbs where it stands, so they are sent as 0.
* Headings: PX4 takes the waypoint's param4 (``waypoint_yaw``). ArduCopter
  ignores waypoint yaw, so a ``MAV_CMD_CONDITION_YAW`` (param1 heading,
  param3 direction, param4 0 = absolute) precedes each waypoint whose
  heading differs from the previous one by more than the tolerance.
* DO_CHANGE_SPEED: param1 1 = ground speed, param2 speed [m/s], param3 -1
  (throttle unchanged), param4 0 (absolute). Both read param2.
* Waypoint hold (param1): PX4 keeps a float; ArduCopter stores whole seconds
  (``hold_resolution_s``) and drops params 2-4, so holds are rounded and
  param2 (acceptance radius) is sent as 0; the rounding is reported.
* NAV_LAND: PX4 uses param4 as yaw (``land_yaw_param``: the final heading,
  never NaN); ArduPilot ignores it.

Frames: positions are WGS84 latitude/longitude [deg] from the scenario
origin (:func:`mavlink_bridge.frames.enu_to_geodetic`); altitudes are
relative to the launch point [m] (``MAV_FRAME_GLOBAL_RELATIVE_ALT_INT``);
headings are MAVLink mission headings [deg, 0 = north, CW, in [0, 360)]
(:func:`mavlink_bridge.frames.yaw_enu_to_ned_deg`).

Pure: no socket, no clock.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from fleet_types import Origin, Vec3
from mavlink_bridge.autopilots import AutopilotProfile, MissionConventions
from mavlink_bridge.frames import enu_to_geodetic, yaw_enu_to_ned_deg

LatLonAlt = tuple[float, float, float]

#: The commands whose items carry no position (their frame is MAV_FRAME_MISSION).
POSITIONLESS_COMMANDS = frozenset({
    mavlink2.MAV_CMD_CONDITION_YAW, mavlink2.MAV_CMD_DO_CHANGE_SPEED, mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH,
})


def command_name(command: int) -> str:
    """``MAV_CMD_NAV_WAYPOINT`` ... for a MAV_CMD value (the number itself when unknown)."""
    entry = mavlink2.enums["MAV_CMD"].get(int(command))
    return entry.name if entry is not None else str(command)


class MissionEnd(enum.Enum):
    """How a mission ends."""

    LAND = "land"
    """NAV_LAND at the vehicle's home."""
    RTL = "rtl"
    """NAV_RETURN_TO_LAUNCH (the autopilot's own return: its RTL altitude applies)."""


@dataclass(frozen=True)
class MissionItem:
    """One mission item before the wire (degrees and metres; :class:`~mavlink_bridge.mission_wire.WireItem` encodes it).

    Attributes:
        command: MAV_CMD value.
        frame: MAV_FRAME value.
        param1..param4: command parameters (float32 on the wire).
        lat_deg: x: latitude [deg, WGS84] (0 when unused).
        lon_deg: y: longitude [deg, WGS84] (0 when unused).
        alt_m: z: altitude [m], relative to home for the RELATIVE_ALT frames,
            above mean sea level for GLOBAL.
        autocontinue: continue to the next item when this one completes.
        note: why the item is there (``takeoff``, ``dwell target:T1``...); not sent.
    """

    command: int
    frame: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0
    autocontinue: bool = True
    note: str = field(default="", compare=False)

    @property
    def params(self) -> tuple[float, float, float, float]:
        """(param1, param2, param3, param4)."""
        return (self.param1, self.param2, self.param3, self.param4)


class PathWaypoint(Protocol):
    """What the encoder reads of one planned waypoint (``planning.mission_path.Waypoint`` is one)."""

    @property
    def pos_enu_m(self) -> Vec3:
        """Position [m; scenario ENU]."""
        ...

    @property
    def hold_s(self) -> float:
        """Hold at the waypoint [s]."""
        ...

    @property
    def speed_to_next_mps(self) -> float:
        """Speed of the leg that starts here [m/s] (0 for the last waypoint)."""
        ...

    @property
    def yaw_enu_rad(self) -> float:
        """Heading to hold [rad; ENU]."""
        ...

    @property
    def task(self) -> str | None:
        """The task it serves, if any (for the item's note)."""
        ...


@dataclass(frozen=True)
class EncodingOptions:
    """How to encode a path as items.

    Attributes:
        end: land at home or RTL.
        acceptance_radius_m: waypoint param2 where the firmware reads it [m].
        yaw_tolerance_deg: heading changes smaller than this emit no
            CONDITION_YAW (firmwares without waypoint yaw) [deg].
        min_takeoff_alt_m: lowest takeoff altitude [m above launch].
    """

    end: MissionEnd = MissionEnd.LAND
    acceptance_radius_m: float = 0.5
    yaw_tolerance_deg: float = 2.0
    min_takeoff_alt_m: float = 1.0


@dataclass(frozen=True)
class EncodedMission:
    """A path's items for one firmware.

    Attributes:
        items: in upload order (index = MAVLink seq; item 0 is home where the
            firmware says so).
        home: launch point (lat [deg], lon [deg], alt AMSL [m]).
        hold_rounding_s: total |commanded - planned| hold [s] from the
            firmware's hold resolution.
    """

    items: tuple[MissionItem, ...]
    home: LatLonAlt
    hold_rounding_s: float


def hold_param(hold_s: float, conventions: MissionConventions) -> float:
    """The waypoint param1 for a hold [s]: whole seconds where the firmware stores them (ArduCopter)."""
    step = conventions.hold_resolution_s
    return float(round(hold_s / step) * step) if step > 0 else round(hold_s, 3)


def encode_mission(
    profile: AutopilotProfile,
    waypoints: Sequence[PathWaypoint],
    *,
    home_enu_m: Vec3,
    origin: Origin,
    options: EncodingOptions | None = None,
) -> EncodedMission:
    """The items that fly ``waypoints`` on ``profile``'s firmware.

    Args:
        profile: the vehicle's firmware.
        waypoints: the reduced path [scenario ENU], at least one.
        home_enu_m: the launch point [m; scenario ENU]; altitudes are relative to it.
        origin: the scenario's geodetic origin.
        options: end of the mission, radii, tolerances.
    """
    if not waypoints:
        raise ValueError("a mission needs at least one waypoint")
    opts = options or EncodingOptions()
    pos = np.array([w.pos_enu_m for w in waypoints] + [home_enu_m], dtype=float)
    lat_lon_alt = enu_to_geodetic(pos, origin)
    lat, lon = np.asarray(lat_lon_alt[0], dtype=float), np.asarray(lat_lon_alt[1], dtype=float)
    home: LatLonAlt = (float(lat[-1]), float(lon[-1]), origin.alt_m + float(home_enu_m[2]))
    conv = profile.mission
    ground = float(home_enu_m[2])
    items: list[MissionItem] = []
    if conv.home_is_item0:
        items.append(MissionItem(mavlink2.MAV_CMD_NAV_WAYPOINT, mavlink2.MAV_FRAME_GLOBAL, lat_deg=home[0],
                                 lon_deg=home[1], alt_m=home[2], note=f"home ({profile.name} seq 0)"))
    items.append(_takeoff(conv, waypoints[0], home, ground, opts))
    items += _path_items(conv, waypoints, lat, lon, ground, opts)
    items.append(_end(conv, waypoints[-1], home, opts))
    rounding = sum(abs(hold_param(w.hold_s, conv) - w.hold_s) for w in waypoints)
    return EncodedMission(tuple(items), home, rounding)


def _takeoff(conv: MissionConventions, first: PathWaypoint, home: LatLonAlt, ground_m: float,
             opts: EncodingOptions) -> MissionItem:
    alt = max(first.pos_enu_m[2] - ground_m, opts.min_takeoff_alt_m)
    rel = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    if conv.takeoff_at_position:
        return MissionItem(mavlink2.MAV_CMD_NAV_TAKEOFF, rel, param4=yaw_enu_to_ned_deg(first.yaw_enu_rad),
                           lat_deg=home[0], lon_deg=home[1], alt_m=alt, note="takeoff")
    return MissionItem(mavlink2.MAV_CMD_NAV_TAKEOFF, rel, alt_m=alt, note="takeoff")


def _path_items(conv: MissionConventions, wps: Sequence[PathWaypoint], lat: np.ndarray, lon: np.ndarray,
                ground_m: float, opts: EncodingOptions) -> list[MissionItem]:
    """Per waypoint: a heading item where needed, the waypoint, a speed change where the speed changes."""
    rel = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items: list[MissionItem] = []
    last_speed = -1.0
    last_yaw = yaw_enu_to_ned_deg(wps[0].yaw_enu_rad)
    for j, wp in enumerate(wps):
        yaw = yaw_enu_to_ned_deg(wp.yaw_enu_rad)
        if not conv.waypoint_yaw:
            turn = (yaw - last_yaw + 180.0) % 360.0 - 180.0
            if j == 0 or abs(turn) > opts.yaw_tolerance_deg:
                items.append(MissionItem(mavlink2.MAV_CMD_CONDITION_YAW, mavlink2.MAV_FRAME_MISSION, param1=yaw,
                                         param3=1.0 if turn >= 0 else -1.0, note=f"heading for waypoint {j}"))
                last_yaw = yaw
        items.append(MissionItem(
            mavlink2.MAV_CMD_NAV_WAYPOINT, rel,
            param1=hold_param(wp.hold_s, conv),
            param2=opts.acceptance_radius_m if conv.acceptance_radius_param else 0.0,
            param4=yaw if conv.waypoint_yaw else 0.0,
            lat_deg=float(lat[j]), lon_deg=float(lon[j]), alt_m=wp.pos_enu_m[2] - ground_m,
            note=f"dwell {wp.task}" if wp.task else f"waypoint {j}",
        ))
        if j < len(wps) - 1 and wp.speed_to_next_mps > 0 and abs(wp.speed_to_next_mps - last_speed) > 0.01:
            items.append(MissionItem(mavlink2.MAV_CMD_DO_CHANGE_SPEED, mavlink2.MAV_FRAME_MISSION, param1=1.0,
                                     param2=round(wp.speed_to_next_mps, 3), param3=-1.0,
                                     note=f"speed of leg {j}->{j + 1}"))
            last_speed = wp.speed_to_next_mps
    return items


def _end(conv: MissionConventions, last: PathWaypoint, home: LatLonAlt, opts: EncodingOptions) -> MissionItem:
    if opts.end is MissionEnd.RTL:
        return MissionItem(mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink2.MAV_FRAME_MISSION, note="return to launch")
    yaw = yaw_enu_to_ned_deg(last.yaw_enu_rad) if conv.land_yaw_param else 0.0
    return MissionItem(mavlink2.MAV_CMD_NAV_LAND, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, param4=yaw,
                       lat_deg=home[0], lon_deg=home[1], alt_m=0.0, note="land at home")
