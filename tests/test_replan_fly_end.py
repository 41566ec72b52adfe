"""A gust shortly before the horizon, flown on our simulator: the plan's end state is out of reach in the
time left, so the vehicle flies into its home box instead of holding where the gust left it (before:
'no safe replan (... rejoin at t=6 s: out of reach ...); the vehicle holds at ...', home VIOLATED -0.23 m)."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs.executor import FlightEnd, FlyOptions
from gcs.postflight import spliced_reference
from planning.geometry import box_inside_margin
from tests.fly_support import Mission, fly_replanning_on_time, mission


@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> Mission:
    return mission("single_drone", tmp_path_factory.mktemp("single_end"))


def test_a_gust_before_the_horizon_ends_in_the_home_box_not_in_a_hold(tmp_path: Path, single: Mission) -> None:
    horizon = single.scenario.timing.horizon_s
    # 1.7 s before the end, north-east for 0.4 s: ~0.7 m off at ~1.2 s left, drifting away at ~1 m/s;
    # the plan's end point (at rest) then needs ~1.3 s under the relaxed limits, its home box less.
    # A solve slower than its lead (a starved machine) is retried from later, with no time left at
    # all this near the horizon: such a flight is flown again slower (fly_replanning_on_time).
    f = fly_replanning_on_time(tmp_path, single, gusts=[("uav1", horizon - 1.7, (6.0, 6.0, 0.0), 0.4)], speed=2.0,
                               options=FlyOptions(replan_threshold_m=0.6))
    assert f.outcome.end is FlightEnd.COMPLETED, f.outcome.message
    texts = [t for _, _, t in f.data.events]
    assert any("replanning from" in t for t in texts), "the gust should have pushed uav1 beyond 0.6 m"
    assert not any("the vehicle holds at" in t for t in texts), texts
    accepted = [r for r in f.data.replans if r.status == "ok"]
    assert accepted, [r.message for r in f.data.replans]
    # A window that does not rejoin the plan says so, in the record and in the event line.
    if any("cannot rejoin the plan's end state" in r.message for r in accepted):
        assert any("its plan's end state is out of reach in time" in t and "keeping every safety constraint" in t
                   for t in texts), texts
    # What the vehicle was last told to fly ends at rest inside its home box (the hold it replaces
    # ended ~0.25 m outside); the flown end lags behind that reference by the tracking error.
    home = single.scenario.vehicle("uav1").home_region
    ref = spliced_reference(single.plan, f.data)["uav1"]
    assert float(box_inside_margin(ref.position_enu_m[-1][None, :], home.lo, home.hi)[0]) >= 0.0
    assert f.post.verdict.requirements["home:uav1"] > -0.15, f.post.verdict.requirements
    assert f.armed_at_end == {"uav1": False}
