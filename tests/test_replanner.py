"""Event-triggered replanner (paper section 4.3): continuity, limits, safety, failures, build-once."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planning.errors import PlanningError
from planning.min_time import min_time_1d, min_time_3d, min_time_to_reach_1d
from planning.plan import Plan, Robustness, VehiclePlan
from planning.replanner import Replanner, ReplanOptions, ReplanStatus
from planning.scenario import (
    Box,
    MavlinkConfig,
    ReplanConfig,
    Safety,
    Scenario,
    Target,
    Timing,
    Vehicle,
)
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory

DT = 0.1
HORIZON = 14.0
GAMMA = 1.0
VMAX_REPLAN = (2.0, 2.0, 1.5)
AMAX_REPLAN = (4.0, 4.0, 3.0)
#: Generous, so that a loaded test machine does not turn an answer into TIMEOUT.
OPTS = ReplanOptions(time_budget_s=5.0, prebuild=False)
#: Optimisation knots on every plan sample (m = 1) and every second one (m = 2).
SPACINGS = pytest.mark.parametrize("spacing_s", [DT, 2 * DT])


def _opts(spacing_s: float) -> ReplanOptions:
    return ReplanOptions(time_budget_s=5.0, prebuild=False, knot_spacing_s=spacing_s)


def _integrate(p0: np.ndarray, acc: np.ndarray, dt: float) -> Trajectory:
    """A plan-like trajectory: the ZOH double integrator from rest at p0."""
    n = acc.shape[0]
    pos = np.zeros((n + 1, 3))
    vel = np.zeros((n + 1, 3))
    pos[0] = p0
    for k in range(n):
        pos[k + 1] = pos[k] + vel[k] * dt + acc[k] * dt**2 / 2
        vel[k + 1] = vel[k] + acc[k] * dt
    acc_knots = np.vstack([acc, np.zeros((1, 3))])
    return Trajectory(np.arange(n + 1) * dt, pos, vel, acc_knots, np.zeros(n + 1))


def _line_plan() -> Trajectory:
    """uav1: x from 1 to 9 at y=3, z=2 (0.5 m/s^2 for 2 s, cruise 1 m/s, brake), then hover."""
    n = int(round(HORIZON / DT))
    acc = np.zeros((n, 3))
    acc[:20, 0] = 0.5
    acc[80:100, 0] = -0.5
    return _integrate(np.array([1.0, 3.0, 2.0]), acc, DT)


def _hover(p: tuple[float, float, float]) -> Trajectory:
    n = int(round(HORIZON / DT))
    return _integrate(np.array(p), np.zeros((n, 3)), DT)


def _vehicle(name: str, home: tuple[float, float, float], sysid: int) -> Vehicle:
    return Vehicle(name, home, 0.5, (1.0, 1.0, 1.0), (0.5, 0.5, 0.5), VMAX_REPLAN, AMAX_REPLAN,
                   MavlinkConfig(sysid))


def _world(obstacles: tuple[Box, ...] = (), other_at: tuple[float, float, float] = (9.0, 8.0, 2.0),
           ) -> tuple[Scenario, Plan]:
    target = Target("T1", Box("T1", (8.5, 2.5, 1.5), (9.5, 3.5, 2.5)), None, ("uav1",))
    scenario = Scenario(
        name="replan_test",
        timing=Timing(DT, HORIZON, 1.0, 1.0),
        workspace=Box("workspace", (0.0, 0.0, 0.0), (10.0, 10.0, 5.0)),
        vehicles=(_vehicle("uav1", (1.0, 3.0, 2.0), 1), _vehicle("uav2", other_at, 2)),
        safety=Safety(GAMMA, 0.1),
        replan=ReplanConfig(0.8),
        obstacles=obstacles,
        targets=(target,),
    )
    plan = Plan(
        scenario="replan_test",
        dt_s=DT,
        horizon_s=HORIZON,
        vehicles={
            "uav1": VehiclePlan(_line_plan(), (TaskWindow("target:T1", "uav1", 10.0, 11.0),)),
            "uav2": VehiclePlan(_hover(other_at)),
        },
        robustness=Robustness(math.nan, math.nan, {}),
    )
    return scenario, plan


def _check_window(scenario: Scenario, plan: Plan, result, p0: np.ndarray, v0: np.ndarray) -> None:
    """Continuity, dynamics and relaxed limits of an OK result, checked from its samples."""
    assert result.status is ReplanStatus.OK, result.message
    w = result.trajectory
    base = plan.vehicles["uav1"].trajectory
    k_end = int(np.argmin(np.abs(base.t_s - result.rejoin_time_s)))
    np.testing.assert_allclose(w.position_enu_m[0], p0, atol=1e-9)
    np.testing.assert_allclose(w.velocity_enu_mps[0], v0, atol=1e-9)
    np.testing.assert_allclose(w.position_enu_m[-1], base.position_enu_m[k_end], atol=1e-6)
    np.testing.assert_allclose(w.velocity_enu_mps[-1], base.velocity_enu_mps[k_end], atol=1e-6)
    assert w.t_s[0] == pytest.approx(result.t_event_s)
    # Knots after the first are the plan's own sample times.
    np.testing.assert_allclose(w.t_s[1:], base.t_s[k_end - (w.t_s.shape[0] - 2): k_end + 1], atol=1e-12)
    h = np.diff(w.t_s)
    a = w.acceleration_enu_mps2[:-1]
    p, v = w.position_enu_m, w.velocity_enu_mps
    np.testing.assert_allclose(p[1:], p[:-1] + v[:-1] * h[:, None] + a * h[:, None] ** 2 / 2, atol=1e-9)
    np.testing.assert_allclose(v[1:], v[:-1] + a * h[:, None], atol=1e-9)
    assert np.all(np.abs(v) <= np.asarray(VMAX_REPLAN) + 1e-6)
    assert np.all(np.abs(a) <= np.asarray(AMAX_REPLAN) + 1e-6)
    lo, hi = np.asarray(scenario.workspace.lo), np.asarray(scenario.workspace.hi)
    assert np.all((p >= lo) & (p <= hi))
    for box in scenario.obstacles:
        inside = np.all((p > np.asarray(box.lo)) & (p < np.asarray(box.hi)), axis=1)
        assert not inside.any(), f"enters {box.name}"
    # The splice: old plan before t_event, the window, old plan after the rejoin.
    sp = result.spliced
    before = base.t_s < result.t_event_s - 1e-9
    np.testing.assert_array_equal(sp.position_enu_m[: before.sum()], base.position_enu_m[before])
    np.testing.assert_array_equal(sp.position_enu_m[sp.t_s > result.rejoin_time_s + 1e-9],
                                  base.position_enu_m[base.t_s > result.rejoin_time_s + 1e-9])


@SPACINGS
def test_displaced_state_rejoins_plan_exactly_within_relaxed_limits(spacing_s: float) -> None:
    scenario, plan = _world()
    rp = Replanner(scenario, plan, "uav1", options=_opts(spacing_s))
    base = plan.vehicles["uav1"].trajectory
    t_event = 2.05  # between two samples: the first step is shorter than dt
    s = base.sample(t_event)
    p0 = np.array(s.position_enu_m) + np.array([0.0, -1.5, 0.0])
    v0 = np.array(s.velocity_enu_mps)
    r = rp.replan(t_event, p0, v0)
    _check_window(scenario, plan, r, p0, v0)
    assert r.rejoin_time_s == pytest.approx(10.0)  # the start of target:T1
    assert r.margins["workspace:uav1"] >= 0
    assert r.margins["separation:uav1-uav2"] >= 0
    assert r.solve_time_s > 0


@SPACINGS
def test_keeps_out_of_an_obstacle_between_the_state_and_the_plan(spacing_s: float) -> None:
    # A wall across the direct way back (y from 2.0 to 2.6 over x 2.4..4.0, full height).
    wall = Box("wall", (2.4, 2.0, 0.0), (4.0, 2.6, 5.0))
    scenario, plan = _world(obstacles=(wall,))
    base = plan.vehicles["uav1"].trajectory
    t_event = 2.0
    s = base.sample(t_event)
    p0 = np.array(s.position_enu_m) + np.array([0.5, -1.5, 0.0])  # (3.5, 1.5, 2): south of the wall
    v0 = np.array(s.velocity_enu_mps)
    r = Replanner(scenario, plan, "uav1", options=_opts(spacing_s)).replan(t_event, p0, v0)
    _check_window(scenario, plan, r, p0, v0)
    assert r.margins["obstacles:uav1"] >= 0
    # Independent check: every knot outside the wall's box.
    p = r.trajectory.position_enu_m
    outside = np.max(np.concatenate([np.asarray(wall.lo) - p, p - np.asarray(wall.hi)], axis=1), axis=1)
    assert np.all(outside >= -1e-9)


@SPACINGS
def test_keeps_separation_from_another_vehicle_parked_on_the_way_back(spacing_s: float) -> None:
    base = _line_plan()
    t_event = 2.0
    s = base.sample(t_event)
    p0 = np.array(s.position_enu_m) + np.array([0.0, -1.5, 0.0])
    # uav2 hovers where the straight way back to the line would pass.
    other = (float(s.position_enu_m[0]) + 1.0, 2.3, 2.0)
    scenario, plan = _world(other_at=other)
    v0 = np.array(s.velocity_enu_mps)
    r = Replanner(scenario, plan, "uav1", options=_opts(spacing_s)).replan(t_event, p0, v0)
    _check_window(scenario, plan, r, p0, v0)
    d = np.linalg.norm(r.trajectory.position_enu_m - np.asarray(other), axis=1)
    assert d.min() >= GAMMA - 1e-9
    assert r.margins["separation:uav1-uav2"] == pytest.approx(d.min() - GAMMA)


def test_rejoin_out_of_reach_is_infeasible_without_raising() -> None:
    scenario, plan = _world()
    base = plan.vehicles["uav1"].trajectory
    s = base.sample(9.0)
    # 9 m behind with 1 s to the next task and 3 s to the plan end: out of reach at 2 m/s.
    r = Replanner(scenario, plan, "uav1", options=OPTS).replan(9.0, np.array([0.5, 9.5, 2.0]), s.velocity_enu_mps)
    assert r.status is ReplanStatus.INFEASIBLE
    assert r.trajectory is None and r.spliced is None
    assert "out of reach" in r.message


def test_infeasible_solver_case_returns_status_not_exception() -> None:
    # Start inside an obstacle: no safe next knot exists.
    box = Box("block", (2.0, 1.0, 1.0), (3.5, 2.5, 3.0))
    scenario, plan = _world(obstacles=(box,))
    r = Replanner(scenario, plan, "uav1", options=OPTS).replan(2.0, np.array([2.75, 1.75, 2.0]), np.zeros(3))
    assert r.status is ReplanStatus.INFEASIBLE
    assert r.attempts >= 1
    assert "uav1" in r.message and "inside obstacle 'block'" in r.message


def test_faster_than_the_relaxed_limit_after_a_gust_still_replans() -> None:
    scenario, plan = _world()
    s = plan.vehicles["uav1"].trajectory.sample(3.0)
    p0 = np.array(s.position_enu_m) + np.array([0.0, -1.0, 0.0])
    v0 = np.array([2.3, -0.5, 0.0])  # 2.3 m/s east > 2 m/s: must brake at once
    r = Replanner(scenario, plan, "uav1", options=OPTS).replan(3.0, p0, v0)
    assert r.ok, r.message
    v = r.trajectory.velocity_enu_mps
    np.testing.assert_allclose(v[0], v0)
    assert np.all(np.abs(v[1:]) <= np.asarray(VMAX_REPLAN) + 1e-6)


def test_far_beyond_the_relaxed_limit_brakes_along_the_envelope() -> None:
    # 3.2 m/s east with 2 m/s allowed and 4 m/s^2 of braking: it cannot be back
    # within the limit in one step; the replan brakes as hard as it may instead
    # of declaring the (normal) aftermath of a strong gust infeasible.
    scenario, plan = _world()
    s = plan.vehicles["uav1"].trajectory.sample(3.0)
    p0 = np.array(s.position_enu_m) + np.array([-0.5, -1.0, 0.0])
    v0 = np.array([3.2, 0.0, 0.0])
    r = Replanner(scenario, plan, "uav1", options=OPTS).replan(3.0, p0, v0)
    assert r.ok, r.message
    t = r.trajectory.t_s - r.trajectory.t_s[0]
    v = r.trajectory.velocity_enu_mps
    envelope = np.maximum(np.asarray(VMAX_REPLAN)[None, :], np.abs(v0)[None, :] - np.asarray(AMAX_REPLAN)[None, :] * t[:, None])
    assert np.all(np.abs(v) <= envelope + 1e-6)
    assert np.all(np.abs(r.trajectory.acceleration_enu_mps2[:-1]) <= np.asarray(AMAX_REPLAN) + 1e-6)
    assert abs(v[-1] - plan.vehicles["uav1"].trajectory.sample(r.rejoin_time_s).velocity_enu_mps).max() < 1e-6


def test_min_time_is_a_lower_bound_above_the_limit() -> None:
    # Faster than vmax towards the goal: finite, and no more than at vmax.
    fast = min_time_1d(0.0, 3.0, 10.0, 0.0, 2.0, 1.0)
    assert np.isfinite(fast)
    assert fast <= min_time_1d(0.0, 2.0, 10.0, 0.0, 2.0, 1.0) + 1e-9


def test_tiny_time_budget_times_out() -> None:
    scenario, plan = _world()
    rp = Replanner(scenario, plan, "uav1", options=ReplanOptions(time_budget_s=1e-6))
    s = plan.vehicles["uav1"].trajectory.sample(2.0)
    r = rp.replan(2.0, np.array(s.position_enu_m) + np.array([0.0, -1.5, 0.0]), s.velocity_enu_mps)
    assert r.status is ReplanStatus.TIMEOUT
    assert "time" in r.message


@SPACINGS
def test_late_task_is_done_late_when_its_window_cannot_be_met(spacing_s: float) -> None:
    scenario, plan = _world()
    base = plan.vehicles["uav1"].trajectory
    # Pushed far back 0.4 s before the T1 dwell: it cannot be in T1 at t=10.
    s = base.sample(9.6)
    p0 = np.array(s.position_enu_m) + np.array([-1.5, 0.0, 0.0])
    r = Replanner(scenario, plan, "uav1", options=_opts(spacing_s)).replan(9.6, p0, np.zeros(3))
    _check_window(scenario, plan, r, p0, np.zeros(3))
    assert r.rejoin_time_s == pytest.approx(HORIZON)
    assert r.task_delays_s["target:T1"] > 0
    (win,) = r.task_windows
    region = scenario.targets[0].region
    t, p = r.trajectory.t_s, r.trajectory.position_enu_m
    during = (t >= win.start_s - 1e-9) & (t <= win.end_s + 1e-9)
    assert during.sum() >= 10
    assert all(region.contains(q) for q in p[during])


def test_problem_is_built_once_and_reused() -> None:
    scenario, plan = _world()
    rp = Replanner(scenario, plan, "uav1", options=ReplanOptions(time_budget_s=5.0, prebuild=False))
    assert rp.build_count == 0
    base = plan.vehicles["uav1"].trajectory
    results = []
    for t_event, dy in ((2.0, -1.5), (2.3, 1.2), (2.0, -1.5)):
        s = base.sample(t_event)
        results.append(rp.replan(t_event, np.array(s.position_enu_m) + np.array([0.0, dy, 0.0]),
                                 s.velocity_enu_mps))
        assert results[-1].ok, results[-1].message
    assert rp.build_count == 1  # same window bucket: the same CasADi Function re-solved
    # Same inputs give the same answer from the reused Function.
    np.testing.assert_allclose(results[0].trajectory.position_enu_m, results[2].trajectory.position_enu_m,
                               atol=1e-9)
    pre = Replanner(scenario, plan, "uav1", options=ReplanOptions(time_budget_s=5.0))
    built = pre.build_count
    assert built == len(pre.bucket_sizes)
    s = base.sample(5.0)
    pre.replan(5.0, np.array(s.position_enu_m) + 1.0, s.velocity_enu_mps)
    assert pre.build_count == built


def test_unknown_vehicle_is_a_typed_error() -> None:
    scenario, plan = _world()
    with pytest.raises(PlanningError, match="uav9"):
        Replanner(scenario, plan, "uav9")


def test_min_time_closed_forms() -> None:
    # Rest to rest, no cruise: 2 sqrt(d / a).
    assert min_time_1d(0.0, 0.0, 1.0, 0.0, 10.0, 1.0) == pytest.approx(2.0)
    # With a cruise at the velocity limit: d / v + v / a.
    assert min_time_1d(0.0, 0.0, 10.0, 0.0, 1.0, 1.0) == pytest.approx(11.0)
    # Moving the wrong way first costs the turn-around: bang-bang, +a for 1 + sqrt(2)/2 s then -a,
    # total 1 + sqrt(2) (stopping first, 1 s, then 0.5 m rest to rest, sqrt(2) s, is the same).
    assert min_time_1d(0.0, -1.0, 0.0, 0.0, 10.0, 1.0) == pytest.approx(1.0 + math.sqrt(2.0))
    assert min_time_1d(0.0, 0.0, 0.0, 0.0, 1.0, 1.0) == pytest.approx(0.0)
    assert min_time_to_reach_1d(0.0, 0.0, 2.0, 3.0, 10.0, 1.0) == pytest.approx(2.0)  # sqrt(2 d / a)
    assert min_time_to_reach_1d(2.5, 0.0, 2.0, 3.0, 1.0, 1.0) == 0.0
    assert min_time_to_reach_1d(5.0, 0.0, 0.0, 1.0, 1.0, 1.0) == pytest.approx(4.5)  # 1 s + 3.5 m at 1 m/s
    assert min_time_3d(np.zeros(3), np.zeros(3), np.array([1.0, 4.0, 0.0]), np.zeros(3),
                       np.full(3, 10.0), np.ones(3)) == pytest.approx(4.0)
