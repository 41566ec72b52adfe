"""A vehicle's geodetic reference: its home (local NED origin) in WGS84.

Conversions use the local tangent plane with WGS84's meridian and prime
vertical radii of curvature at the home latitude. Against the exact ECEF
route (pymap3d, used by :mod:`mavlink_bridge.frames`) this differs by the
Earth's curvature drop, d^2 / (2 R): under 1 mm within 100 m of home and
8 cm at 1 km. It is about 100 times faster, which matters at 10-50 Hz per
vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

_A = 6378137.0  # WGS84 semi-major axis [m]
_E2 = 6.69437999014e-3  # WGS84 first eccentricity squared


@dataclass(frozen=True)
class HomeGeo:
    """The WGS84 position of a vehicle's local NED origin.

    Attributes:
        lat_deg: latitude [deg].
        lon_deg: longitude [deg].
        alt_amsl_m: altitude above mean sea level [m] (ground level at home).
    """

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    _m_per_rad: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat_deg < 90.0 and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"home latitude/longitude out of range: {self.lat_deg}, {self.lon_deg}")
        s = math.sin(math.radians(self.lat_deg))
        w = math.sqrt(1.0 - _E2 * s * s)
        meridian = _A * (1.0 - _E2) / (w * w * w) + self.alt_amsl_m
        prime = (_A / w + self.alt_amsl_m) * math.cos(math.radians(self.lat_deg))
        object.__setattr__(self, "_m_per_rad", (meridian, prime))

    def ned_to_geodetic(self, pos_ned_m: tuple[float, float, float]) -> tuple[float, float, float]:
        """Local position [m; NED] as (lat [deg], lon [deg], alt AMSL [m])."""
        mn, me = self._m_per_rad
        return (
            self.lat_deg + math.degrees(pos_ned_m[0] / mn),
            self.lon_deg + math.degrees(pos_ned_m[1] / me),
            self.alt_amsl_m - pos_ned_m[2],
        )

    def geodetic_to_ned(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> tuple[float, float, float]:
        """WGS84 (lat [deg], lon [deg], alt AMSL [m]) as local position [m; NED]."""
        mn, me = self._m_per_rad
        dlon = (lon_deg - self.lon_deg + 180.0) % 360.0 - 180.0
        return (
            math.radians(lat_deg - self.lat_deg) * mn,
            math.radians(dlon) * me,
            self.alt_amsl_m - alt_amsl_m,
        )
