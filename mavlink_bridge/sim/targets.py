"""SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT as the simulated autopilots read them.

The type_mask's bits mean *ignore*; a non-finite field (NaN, +-inf) counts
as not given, as PX4's receiver and position controller treat it
(``PX4_ISFINITE``). Each firmware then decides what to make of the result
(:meth:`~mavlink_bridge.sim.personality.Personality.on_setpoint`).
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.sim.geo import HomeGeo
from mavlink_bridge.sim.vehicle import Setpoint

Vec3 = tuple[float, float, float]

_IGNORE_POS = (1, 2, 4)
_IGNORE_VEL = (8, 16, 32)
_IGNORE_ACC = (64, 128, 256)
_FORCE = 512
_IGNORE_YAW = 1024

_RELATIVE_FRAMES = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)


def setpoint_from_mask(type_mask: int, pos: Vec3, vel: Vec3, acc: Vec3, yaw: float) -> Setpoint:
    """Turn a POSITION_TARGET_TYPEMASK and the fields [NED] into a Setpoint (NaN: axis not given)."""

    def pick(values: Vec3, bits: tuple[int, int, int]) -> Vec3 | None:
        if all(type_mask & b for b in bits):
            return None
        out = tuple(math.nan if type_mask & b or not math.isfinite(v) else float(v) for v, b in zip(values, bits, strict=True))
        return None if all(math.isnan(x) for x in out) else out  # type: ignore[return-value]

    p = pick(pos, _IGNORE_POS)
    v = pick(vel, _IGNORE_VEL)
    a = None if type_mask & _FORCE else pick(acc, _IGNORE_ACC)
    y = None if type_mask & _IGNORE_YAW or not math.isfinite(yaw) else float(yaw)
    return Setpoint(pos_ned_m=p, vel_ned_mps=v, acc_ned_mps2=a, yaw_ned_rad=y)


def local_target(msg: Any) -> Setpoint | None:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED (None: another frame, ignored)."""
    if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
        return None
    return setpoint_from_mask(msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                              (msg.afx, msg.afy, msg.afz), msg.yaw)


def global_target(msg: Any, geo: HomeGeo) -> Setpoint | None:
    """SET_POSITION_TARGET_GLOBAL_INT (AMSL or relative altitude) in local NED (None: another frame)."""
    if msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT:
        alt_amsl = msg.alt
    elif msg.coordinate_frame in _RELATIVE_FRAMES:
        alt_amsl = geo.alt_amsl_m + msg.alt
    else:
        return None
    pos = geo.geodetic_to_ned(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt_amsl)
    return setpoint_from_mask(msg.type_mask, pos, (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw)
