"""A vehicle pushed past the obstacle face its plan used gets a detour (issue 10, item 4)."""

from __future__ import annotations

import numpy as np
import pytest

from planning.fleet_check import box_clearance
from planning.replanner import Replanner, ReplanOptions, ReplanStatus
from tests.fly_support import Mission, mission


@pytest.fixture(scope="module")
def two(tmp_path_factory: pytest.TempPathFactory) -> Mission:
    return mission("two_drones", tmp_path_factory.mktemp("two"))


def test_pushed_past_the_pillar_the_replan_detours_around_it(two: Mission) -> None:
    sc, plan = two.scenario, two.plan
    # uav1 is on its way to T2, south of the pillar; a gust left it east of the pillar:
    # the straight way back (the faded reference) runs through the pillar.
    t, p0 = 2.0, np.array([3.7, 3.0, 1.1])
    pillar = sc.obstacles[0]
    generous = dict(time_budget_s=6.0, prebuild=False)  # a loaded machine must not turn this into a timeout
    fixed = Replanner(sc, plan, "uav1", options=ReplanOptions(max_detours=0, **generous)).replan(t, p0, np.zeros(3))
    assert fixed.status is ReplanStatus.INFEASIBLE  # the reference's faces alone cannot get it back
    res = Replanner(sc, plan, "uav1", options=ReplanOptions(**generous)).replan(t, p0, np.zeros(3))
    assert res.ok, res.message
    assert "via a detour around 'pillar'" in res.message
    assert res.trajectory is not None
    clear = min(box_clearance(p, pillar) for p in res.trajectory.position_enu_m)
    assert clear >= 0.0 and res.margins["obstacles:uav1"] == pytest.approx(clear, abs=1e-6)
    # It starts where the vehicle is and ends on the plan.
    assert np.allclose(res.trajectory.position_enu_m[0], p0)
    end = plan.vehicles["uav1"].trajectory.sample(res.trajectory.t_end_s)
    assert np.allclose(res.trajectory.position_enu_m[-1], end.position_enu_m, atol=1e-6)
