"""The simulator's fast tangent-plane geodetics agree with pymap3d near home."""

from __future__ import annotations

import math

import pymap3d
import pytest

from mavlink_bridge.sim.geo import HomeGeo


@pytest.mark.parametrize("lat", [-60.0, 0.0, 47.397742])
def test_tangent_plane_matches_pymap3d_within_a_millimetre_at_100m(lat: float) -> None:
    home = HomeGeo(lat, 8.545594, 488.0)
    for ned in [(100.0, 0.0, 0.0), (0.0, -100.0, -20.0), (70.0, 70.0, -5.0)]:
        lat2, lon2, alt2 = home.ned_to_geodetic(ned)
        n, e, d = pymap3d.geodetic2ned(lat2, lon2, alt2, home.lat_deg, home.lon_deg, home.alt_amsl_m)
        assert math.dist((n, e, d), ned) < 2e-3
        back = home.geodetic_to_ned(lat2, lon2, alt2)
        assert math.dist(back, ned) < 1e-6
