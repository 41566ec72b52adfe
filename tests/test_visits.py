"""Hold areas and the arrival-credit timing against sampled profiles."""

from __future__ import annotations

import numpy as np
import pytest

from planning.primitives import grid_profile
from planning.scenario import Box
from planning.visits import Area, BladeBand, arrival_tail_times, visit_margin
from tests.milp_fixtures import vehicle


@pytest.mark.parametrize("start", [(-1.0, 0.5, 0.5), (0.5, -0.3, 0.5), (-2.0, -1.0, 3.0)])
def test_arrival_tail_matches_a_finely_sampled_flight(start: tuple[float, float, float]) -> None:
    box = Box("b", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    stop = (0.8, 0.6, 0.4)
    veh = vehicle("uav", (0.0, 0.0, 0.0), vmax=0.7, amax=0.9)
    tail = float(arrival_tail_times(np.asarray([start]), np.asarray([stop]), box, veh)[0, 0])
    dt = 1e-3
    prof = grid_profile(start, stop, veh.max_velocity_mps, veh.max_acceleration_mps2, dt)
    pos = prof.sample()[0]
    inside = np.all((pos >= 0.0) & (pos <= 1.0), axis=1)
    assert inside[-1] and not inside[0]
    # Inside from the entry to the stop (convex box, straight line).
    first = int(np.argmax(inside))
    assert np.all(inside[first:])
    assert tail == pytest.approx((pos.shape[0] - 1 - first) * dt, abs=0.02)


def test_area_candidates_keep_the_margin_band_and_obstacles() -> None:
    side = Box("side", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    m = visit_margin(side)
    assert m == pytest.approx((0.2, 0.2, 0.2))  # min(0.25, 0.4 * 0.5)
    region = Box("side", tuple(x + 0.2 for x in side.lo), tuple(x - 0.2 for x in side.hi))  # type: ignore[arg-type]
    band = BladeBand((3.0, 0.5, 5.0), (3.0, 0.5, 0.0), 2.2, 2.6)
    keep_out = (Box("post", (0.5, 0.5, 0.0), (2.0, 2.0, 0.45)),)
    pts = Area(region, band, keep_out, 5).candidates()
    assert pts.shape[0] > 0 and not pts.flags.writeable
    assert np.all((pts >= 0.2 - 1e-9) & (pts <= 0.8 + 1e-9))
    d = band.distance_m(pts)
    assert np.all((d >= 2.2 - 1e-9) & (d <= 2.6 + 1e-9))
    assert not np.any(np.all((pts > (0.5, 0.5, 0.0)) & (pts < (2.0, 2.0, 0.45)), axis=1))
