"""Replanned task windows keep a task margin; a replan that cannot rejoin the plan's end in time flies
into the home box instead of failing (docs/replanner.md, "Task margins" and "Near the end")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planning.errors import PlanningError
from planning.geometry import box_inside_margin
from planning.plan import Plan, Robustness, VehiclePlan
from planning.replan_window import MARGIN_FRACTION, box_margins, reachable_margins
from planning.replanner import Replanner, ReplanOptions, ReplanResult, ReplanStatus
from planning.scenario import Box, MavlinkConfig, ReplanConfig, Safety, Scenario, Timing, Vehicle
from tests.test_replanner import AMAX_REPLAN, HORIZON, VMAX_REPLAN, _hover, _world

#: Generous, so that a loaded test machine does not turn an answer into TIMEOUT.
BUDGET_S = 5.0


def _late_dwell(asked_m: float | None, option_m: float | None = None) -> tuple[ReplanResult, float]:
    """uav1 pushed 1.5 m back 0.4 s before its T1 dwell (box 1 m wide): the dwell is done late."""
    scenario, plan = _world()
    s = plan.vehicles["uav1"].trajectory.sample(9.6)
    p0 = np.array(s.position_enu_m) + np.array([-1.5, 0.0, 0.0])
    rp = Replanner(scenario, plan, "uav1", options=ReplanOptions(time_budget_s=BUDGET_S, prebuild=False,
                                                                 task_margin_m=option_m))
    r = rp.replan(9.6, p0, np.zeros(3), task_margin_m=asked_m)
    assert r.status is ReplanStatus.OK, r.message
    (win,) = r.task_windows
    t, p = r.trajectory.t_s, r.trajectory.position_enu_m
    during = (t >= win.start_s - 1e-9) & (t <= win.end_s + 1e-9)
    assert during.sum() >= 10
    region = scenario.targets[0].region
    return r, float(np.min(box_inside_margin(p[during], region.lo, region.hi)))


def test_a_late_dwell_keeps_the_asked_margin_inside_the_task_box() -> None:
    # The deviation term pulls towards the plan, which has left T1 by then: with the plain box
    # (margin 0) the dwell skims the box edge; every asked margin is kept at every sample.
    plain, rho_plain = _late_dwell(None, option_m=0.0)
    assert plain.task_margin_m == 0.0 and rho_plain < 0.01
    zeta, rho_zeta = _late_dwell(None)  # default: the scenario's robustness margin (0.1 m)
    assert zeta.task_margin_m == pytest.approx(0.1) and rho_zeta >= 0.1 - 1e-6
    asked, rho_asked = _late_dwell(0.3)
    assert asked.task_margin_m == pytest.approx(0.3) and rho_asked >= 0.3 - 1e-6
    assert "task margin 0.30 m" in asked.message


def test_a_margin_beyond_half_the_box_is_just_under_half_of_it() -> None:
    r, rho = _late_dwell(2.0)
    assert r.task_margin_m == pytest.approx(MARGIN_FRACTION * 1.0)
    assert rho >= MARGIN_FRACTION - 1e-6 and rho < 0.5


def test_margins_are_clamped_per_axis_and_shrink_only_when_provably_out_of_reach() -> None:
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([4.0, 1.0, 0.2])
    np.testing.assert_allclose(box_margins(lo, hi, 0.8), [0.8, 0.45, 0.09])
    np.testing.assert_allclose(box_margins(lo, hi, -1.0), 0.0)
    vmax, amax = np.full(3, 2.0), np.full(3, 4.0)
    inside = np.array([2.0, 0.5, 0.1])
    np.testing.assert_allclose(reachable_margins(inside, np.zeros(3), lo, hi, 0.3, 0.0, vmax, amax), [0.3, 0.3, 0.09])
    # 1 m west of the box at rest with 0.85 s to go: 0.5 m accelerating (0.5 s), 0.7 m at 2 m/s: 0.2 m in.
    west = np.array([-1.0, 0.5, 0.1])
    m = reachable_margins(west, np.zeros(3), lo, hi, 0.3, 0.85, vmax, amax)
    assert m[0] == pytest.approx(0.2, abs=0.005)
    # Out of reach even for the plain box: no margin (the solve decides, as without margins).
    np.testing.assert_allclose(reachable_margins(west, np.zeros(3), lo, hi, 0.3, 0.7, vmax, amax), 0.0)


def test_a_bad_task_margin_is_a_typed_error() -> None:
    scenario, plan = _world()
    rp = Replanner(scenario, plan, "uav1", options=ReplanOptions(prebuild=False))
    with pytest.raises(PlanningError, match="task_margin_m"):
        rp.replan(5.0, (5.0, 3.0, 2.0), (0.0, 0.0, 0.0), task_margin_m=math.nan)


# ---------------------------------------------------------------------------- near the end
HOME = (5.0, 5.0, 2.0)


def _homing_world() -> tuple[Scenario, Plan]:
    """uav1 hovers at its home (radius 1 m) all mission long; uav2 hovers 2.5 m north of it."""
    def vehicle(name: str, home: tuple[float, float, float], sysid: int) -> Vehicle:
        return Vehicle(name, home, 1.0, (1.0, 1.0, 1.0), (0.5, 0.5, 0.5), VMAX_REPLAN, AMAX_REPLAN,
                       MavlinkConfig(sysid))

    other = (5.0, 7.5, 2.0)
    scenario = Scenario(
        name="homing", timing=Timing(0.1, HORIZON, 1.0, 1.0), workspace=Box("workspace", (0, 0, 0), (10, 10, 5)),
        vehicles=(vehicle("uav1", HOME, 1), vehicle("uav2", other, 2)), safety=Safety(1.0, 0.1),
        replan=ReplanConfig(0.8),
    )
    plan = Plan("homing", 0.1, HORIZON, {"uav1": VehiclePlan(_hover(HOME)), "uav2": VehiclePlan(_hover(other))},
                Robustness(math.nan, math.nan, {}))
    return scenario, plan


def test_with_the_end_state_out_of_reach_it_flies_into_the_home_box_safely() -> None:
    scenario, plan = _homing_world()
    # 1.3 m east of home, drifting east at 0.5 m/s, 1 s before the end: home's point needs 1.28 s, a point
    # 0.3 m inside the box 0.92 s (rest to rest, per axis, under the relaxed limits).
    t_event, p0, v0 = HORIZON - 1.0, np.array([6.3, 5.0, 2.0]), np.array([0.5, 0.0, 0.0])
    opts = ReplanOptions(time_budget_s=BUDGET_S, prebuild=False)
    strict = Replanner(scenario, plan, "uav1", options=ReplanOptions(time_budget_s=BUDGET_S, prebuild=False,
                                                                      end_box=False)).replan(t_event, p0, v0)
    assert strict.status is ReplanStatus.INFEASIBLE and "out of reach" in strict.message
    r = Replanner(scenario, plan, "uav1", options=opts).replan(t_event, p0, v0, task_margin_m=0.3)
    assert r.status is ReplanStatus.OK, r.message
    assert not r.rejoins_plan and "flies into its home box instead" in r.message and "out of reach" in r.message
    w = r.trajectory
    home = scenario.vehicle("uav1").home_region
    assert w.t_end_s == pytest.approx(HORIZON)
    assert float(box_inside_margin(w.position_enu_m[-1][None, :], home.lo, home.hi)[0]) >= 0.3 - 1e-6
    np.testing.assert_allclose(w.velocity_enu_mps[-1], 0.0, atol=1e-9)  # at rest, as the plan ends
    np.testing.assert_allclose(w.position_enu_m[0], p0, atol=1e-12)
    h = np.diff(w.t_s)
    np.testing.assert_allclose(w.position_enu_m[1:], w.position_enu_m[:-1] + w.velocity_enu_mps[:-1] * h[:, None]
                               + w.acceleration_enu_mps2[:-1] * h[:, None] ** 2 / 2, atol=1e-9)
    assert np.all(np.abs(w.acceleration_enu_mps2) <= np.asarray(AMAX_REPLAN) + 1e-6)
    assert np.all(np.abs(w.velocity_enu_mps[1:]) <= np.asarray(VMAX_REPLAN) + 1e-6)
    # Safety is never traded: every margin is recomputed from the samples and holds.
    assert r.margins and all(v >= 0 for v in r.margins.values()), r.margins


def test_the_home_box_window_keeps_separation_from_a_vehicle_parked_at_home() -> None:
    scenario, plan = _homing_world()
    t_event, p0, v0 = HORIZON - 1.0, np.array([6.3, 5.0, 2.0]), np.array([0.5, 0.0, 0.0])
    parked = _hover((4.6, 5.0, 2.0))  # uav2 sits in uav1's home box: only the box's east edge is clear
    r = Replanner(scenario, plan, "uav1", options=ReplanOptions(time_budget_s=BUDGET_S, prebuild=False)).replan(
        t_event, p0, v0, others={"uav2": parked})
    assert r.status is ReplanStatus.OK, r.message
    assert not r.rejoins_plan
    d = np.linalg.norm(r.trajectory.position_enu_m[1:] - np.array([4.6, 5.0, 2.0]), axis=1)
    assert d.min() >= 1.0 - 1e-6
    assert r.margins["separation:uav1-uav2"] >= 0.0


def test_with_the_home_box_out_of_reach_too_it_flies_towards_it_and_stops_as_close_as_it_can() -> None:
    scenario, plan = _homing_world()
    # 2 m east of home (1 m outside its box), drifting east at 1 m/s, 1 s before the end: at rest in
    # the box needs ~1.3 s. A hold where it is would end 1 m outside, more with the drift.
    t_event, p0, v0 = HORIZON - 1.0, np.array([7.0, 5.0, 2.0]), np.array([1.0, 0.0, 0.0])
    r = Replanner(scenario, plan, "uav1", options=ReplanOptions(time_budget_s=BUDGET_S, prebuild=False)).replan(
        t_event, p0, v0)
    assert r.status is ReplanStatus.OK, r.message
    assert not r.rejoins_plan and "cannot reach its home box in time either: flies towards it" in r.message
    home = scenario.vehicle("uav1").home_region
    end = r.trajectory.position_enu_m[-1]
    assert r.home_margin_m == pytest.approx(float(box_inside_margin(end[None, :], home.lo, home.hi)[0]))
    # Bang-bang at 4 m/s^2 (brake 0.625 s, then stop) ends at rest 0.5625 m outside at best; the
    # window's box is grown by 10 % + 5 cm beyond the closed form's. A hold would end 1.1 m outside.
    assert -0.75 < r.home_margin_m <= -0.5625 + 1e-6
    np.testing.assert_allclose(r.trajectory.velocity_enu_mps[-1], 0.0, atol=1e-9)
    assert r.margins and all(v >= 0 for v in r.margins.values()), r.margins
