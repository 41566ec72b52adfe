"""A vehicle pushed past the obstacle face its plan used gets a detour (issue 10, item 4)."""

from __future__ import annotations

import numpy as np
import pytest

from planning.fleet_check import box_clearance
from planning.replanner import Replanner, ReplanOptions
from tests.fly_support import Mission, mission


@pytest.fixture(scope="module")
def two(tmp_path_factory: pytest.TempPathFactory) -> Mission:
    return mission("two_drones", tmp_path_factory.mktemp("two"))


def test_pushed_past_the_pillar_the_replan_detours_around_it(two: Mission) -> None:
    sc, plan = two.scenario, two.plan
    pillar = sc.obstacles[0]
    generous = dict(time_budget_s=6.0, prebuild=False)  # a loaded machine must not turn this into a timeout
    plain = Replanner(sc, plan, "uav1", options=ReplanOptions(max_detours=0, **generous))
    detouring = Replanner(sc, plan, "uav1", options=ReplanOptions(**generous))
    # States where a gust left uav1 on the far side of the pillar from its plan: the straight
    # way back (the faded reference) runs through the pillar.
    states = [(2.0, (3.7, 3.0, 1.1)), (1.0, (3.6, 3.0, 1.0)), (2.5, (3.0, 3.7, 1.1)), (2.0, (3.6, 3.6, 1.0)),
              (3.0, (3.7, 2.9, 1.1)), (1.5, (3.7, 3.2, 1.0))]
    rescued = 0
    for t, p in states:
        p0 = np.asarray(p)
        if plain.replan(t, p0, np.zeros(3)).ok:
            continue  # the reference's faces were enough here
        res = detouring.replan(t, p0, np.zeros(3))
        if not res.ok:
            continue
        rescued += 1
        assert "via a detour around 'pillar'" in res.message
        assert res.trajectory is not None
        clear = min(box_clearance(q, pillar) for q in res.trajectory.position_enu_m)
        assert clear >= 0.0 and res.margins["obstacles:uav1"] == pytest.approx(clear, abs=1e-6)
        assert np.allclose(res.trajectory.position_enu_m[0], p0)
        end = plan.vehicles["uav1"].trajectory.sample(res.trajectory.t_end_s)
        assert np.allclose(res.trajectory.position_enu_m[-1], end.position_enu_m, atol=1e-6)
    assert rescued >= 1, "no state where the detour turned an infeasible replan into a safe one"
