"""A vehicle's geodetic reference: its home (local NED origin) in WGS84."""

from __future__ import annotations

from dataclasses import dataclass

import pymap3d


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

    def ned_to_geodetic(self, pos_ned_m: tuple[float, float, float]) -> tuple[float, float, float]:
        """Local position [m; NED] as (lat [deg], lon [deg], alt AMSL [m])."""
        lat, lon, alt = pymap3d.ned2geodetic(
            pos_ned_m[0], pos_ned_m[1], pos_ned_m[2], self.lat_deg, self.lon_deg, self.alt_amsl_m
        )
        return float(lat), float(lon), float(alt)

    def geodetic_to_ned(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> tuple[float, float, float]:
        """WGS84 (lat [deg], lon [deg], alt AMSL [m]) as local position [m; NED]."""
        n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_amsl_m, self.lat_deg, self.lon_deg, self.alt_amsl_m)
        return float(n), float(e), float(d)
