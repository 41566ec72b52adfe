"""The few small types the planner and the MAVLink bridge both speak, with no dependencies.

``planning`` (the pure planner) and ``mavlink_bridge`` (the wire layer) must
not import each other's internals: the bridge may not depend on the planner,
and the planner may not depend on the wire. The two words they share live
here, importing nothing but the standard library:

* :class:`Autopilot` -- which firmware a vehicle runs (a scenario names it, a
  HEARTBEAT reports it, :mod:`mavlink_bridge.autopilots` holds its facts);
* :class:`Origin` -- the WGS84 point the scenario's ENU frame is anchored at;
* ``Vec3`` -- a plain 3-tuple of floats (units and frame in each field's name);
* :func:`wrap_angle` -- an angle wrapped to [-pi, pi) (headings in either frame).

``planning.scenario`` re-exports them, so ``planning.scenario.Autopilot is
fleet_types.Autopilot``: a value read from a HEARTBEAT compares equal (``is``)
to one parsed from a scenario.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, TypeVar

Vec3 = tuple[float, float, float]


class Autopilot(enum.Enum):
    """Which autopilot firmware a vehicle runs (the scenario's ``mavlink.autopilot`` value)."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"


@dataclass(frozen=True)
class Origin:
    """Geodetic origin of the scenario's ENU frame (WGS84).

    Attributes:
        lat_deg: latitude [deg].
        lon_deg: longitude [deg].
        alt_m: altitude above mean sea level [m].
    """

    lat_deg: float
    lon_deg: float
    alt_m: float


_Angle = TypeVar("_Angle", float, Any)


def wrap_angle(angle_rad: _Angle) -> _Angle:
    """Wrap an angle [rad] to [-pi, pi): a float, or elementwise a numpy array (anything with ``%``)."""
    if isinstance(angle_rad, (int, float)):
        return (float(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


__all__ = ["Autopilot", "Origin", "Vec3", "wrap_angle"]
