"""Separation-aware seed (issue 8, large fleets): waits resolve crossings before stage 1; partial fallback.

The crossing mission (``CROSS``): two identical vehicles start at the two ends of
a field and each must inspect the target above the other's home, so their
straight seed legs cross in the middle at the same time (0.0 m apart) - stage 1
keeps the task windows fixed and cannot resolve that itself.
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.scenario_file import load_scenario
from planning.epigraph import separation_distances
from planning.milp import assign_tasks
from planning.mission import evaluate
from planning.optimizer import check_seed, hover_plan
from planning.pipeline import plan_mission
from planning.plan import VehiclePlan
from planning.plan_checks import DYNAMICS_TOLERANCE_MPS, admissibility
from planning.requirements import is_task_requirement
from planning.seed import insert_wait, seed_plan, separate_seed
from planning.trajectory import Trajectory

CROSS = """\
name: cross
description: two vehicles whose routes cross in the middle at the same time
origin: {lat: 47.3977, lon: 8.5456, alt: 488.0}
timing: {dt: 0.1, horizon: 30.0, inspect_time: 1.0}
workspace: {min: [0, 0, 0], max: [20, 8, 4]}
targets:
  - {name: A, min: [16.5, 5.5, 1.0], max: [17.5, 6.5, 2.0], vehicles: [a]}
  - {name: B, min: [2.5, 5.5, 1.0], max: [3.5, 6.5, 2.0], vehicles: [b]}
vehicles:
  - name: a
    home: [2.0, 2.0, 1.5]
    max_velocity: 2.0
    max_acceleration: 2.0
    mavlink: {system_id: 1, autopilot: px4}
  - name: b
    home: [18.0, 2.0, 1.5]
    max_velocity: 2.0
    max_acceleration: 2.0
    mavlink: {system_id: 2, autopilot: px4}
safety: {min_separation: 1.0, robustness_margin: 0.1}
smoothing: 10
"""


@functools.cache
def _cross():  # type: ignore[no-untyped-def]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cross.yaml"
        path.write_text(CROSS)
        scenario = load_scenario(path)
    return scenario, assign_tasks(scenario)


def _closest(plans: dict[str, VehiclePlan], names: tuple[str, ...]) -> float:
    dist = separation_distances({k: v.trajectory.position_enu_m for k, v in plans.items()}, names)
    return float(min(d.min() for d in dist.values()))


def test_the_crossing_seed_breaks_separation_and_the_waits_resolve_it() -> None:
    scenario, assignment = _cross()
    gap = scenario.safety.min_separation_m
    seed = seed_plan(scenario, assignment, home_hold_s=10.0)
    assert _closest(seed, scenario.vehicle_names) < gap  # the regression: they meet
    sep = separate_seed(scenario, seed, buffer_m=0.3)
    assert not sep.unresolved and sep.waits
    assert _closest(sep.plans, scenario.vehicle_names) >= gap + 0.3
    # Waiting keeps the seed flyable and its tasks done; windows moved with the vehicle.
    adm = admissibility(scenario, {k: v.trajectory for k, v in sep.plans.items()})
    assert adm.ok, adm.describe()
    rob = evaluate(scenario, {k: v.trajectory for k, v in sep.plans.items()})
    assert not rob.violated(), rob.violated()
    assert check_seed(scenario, sep.plans).fallback_name == "seed"


def test_plan_mission_separates_the_crossing_and_does_both_tasks() -> None:
    scenario, _ = _cross()
    plan = plan_mission(scenario)
    assert plan.solver["seed_waits"] and not plan.solver["seed_conflicts"]
    assert plan.solver["source"] in ("epigraph", "refine")
    assert plan.robustness.exact > 0.0, plan.robustness.violated()
    assert _closest(dict(plan.vehicles), scenario.vehicle_names) > scenario.safety.min_separation_m


def test_partial_fallback_hovers_only_the_conflicting_vehicles() -> None:
    scenario, assignment = _cross()
    seed = seed_plan(scenario, assignment)
    # b's seed is made unflyable (twice the speed); a alone is fine and in no conflict once b hovers.
    tr = seed["b"].trajectory
    fast = dict(seed)
    fast["b"] = VehiclePlan(Trajectory(tr.t_s, tr.position_enu_m, 2.0 * tr.velocity_enu_mps,
                                       4.0 * tr.acceleration_enu_mps2, tr.yaw_enu_rad), seed["b"].tasks)
    checked = check_seed(scenario, fast)
    assert not checked.admissible and checked.fallback_name == "partial_seed"
    assert "hovering at home: b" in checked.reason
    np.testing.assert_array_equal(checked.fallback["a"].trajectory.position_enu_m, seed["a"].trajectory.position_enu_m)
    np.testing.assert_array_equal(checked.fallback["b"].trajectory.position_enu_m,
                                  hover_plan(scenario)["b"].trajectory.position_enu_m)
    adm = admissibility(scenario, {k: v.trajectory for k, v in checked.fallback.items()})
    assert adm.ok, adm.describe()
    rob = evaluate(scenario, {k: v.trajectory for k, v in checked.fallback.items()})
    assert rob.violated() and all(is_task_requirement(k) for k in rob.violated())
    assert "target:A" not in rob.violated()  # a still does its task


def test_both_vehicles_of_a_conflict_hover() -> None:
    scenario, assignment = _cross()
    seed = seed_plan(scenario, assignment)
    assert _closest(seed, scenario.vehicle_names) < scenario.safety.min_separation_m
    checked = check_seed(scenario, seed)
    # Both are in the one conflict: every vehicle of a pair too close hovers, and then none is left.
    assert checked.fallback_name == "hover_and_return"
    assert "separation" in checked.reason


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 200), st.integers(1, 60), st.sampled_from(["a", "b"]))
def test_insert_wait_keeps_dynamics_limits_and_end(k_hint: int, d: int, name: str) -> None:
    scenario, assignment = _cross()
    seed = seed_plan(scenario, assignment, home_hold_s=10.0)
    vp = seed[name]
    rest = np.nonzero(np.max(np.abs(vp.trajectory.velocity_enu_mps), axis=1) <= 1e-9)[0]
    k = int(rest[k_hint % rest.size])
    p = vp.trajectory.position_enu_m
    still = np.max(np.abs(p - p[-1]), axis=1) <= 1e-9
    tail = int(np.argmin(still[::-1][1:])) if not still.all() else still.size - 1  # samples before the last
    if d > tail:
        with pytest.raises(ValueError, match="end hold"):
            insert_wait(vp, k, d)
        return
    out = insert_wait(vp, k, d)
    tr, orig = out.trajectory, vp.trajectory
    others = {o: hover_plan(scenario)[o].trajectory for o in scenario.vehicle_names if o != name}
    adm = admissibility(scenario, {name: tr, **others})
    assert adm.ok, adm.describe()
    assert adm.limits.vehicles[name].position_velocity_mps <= DYNAMICS_TOLERANCE_MPS
    np.testing.assert_array_equal(tr.position_enu_m[-1], orig.position_enu_m[-1])
    np.testing.assert_array_equal(tr.velocity_enu_mps[-1], 0.0)
    np.testing.assert_array_equal(tr.position_enu_m[k + d:], orig.position_enu_m[k:orig.t_s.size - d])
    dt = scenario.timing.dt_s
    for w_new, w_old in zip(out.tasks, vp.tasks, strict=True):
        if w_old.start_s >= k * dt - 1e-9:
            assert w_new.start_s == pytest.approx(w_old.start_s + d * dt)
    rob = evaluate(scenario, {name: tr, **others})
    assert f"target:{'A' if name == 'a' else 'B'}" not in rob.violated()


def test_insert_wait_refuses_a_moving_sample() -> None:
    scenario, assignment = _cross()
    vp = seed_plan(scenario, assignment, home_hold_s=10.0)["a"]
    moving = int(np.argmax(np.max(np.abs(vp.trajectory.velocity_enu_mps), axis=1)))
    with pytest.raises(ValueError, match="not at rest"):
        insert_wait(vp, moving, 1)
