"""The optimizer: dynamics and limits hold, robustness is certified, infeasible cases are reported."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gcs.scenario_file import load_scenario
from planning.milp import assign_tasks
from planning.mission import evaluate
from planning.optimizer import OptimizerResult, optimize
from planning.pipeline import plan_mission
from planning.plan import VehiclePlan, plan_to_document
from planning.scenario import (
    Blade,
    BladeSide,
    Box,
    MavlinkConfig,
    ReplanConfig,
    Safety,
    Scenario,
    Target,
    Timing,
    Vehicle,
)
from planning.seed import seed_plan
from planning.tasks import TaskWindow, scenario_tasks
from planning.trajectory import Trajectory
from planning.transcription import dynamics_defect


def _vehicle(name: str, home: tuple[float, float, float], vmax: tuple[float, float, float],
             amax: tuple[float, float, float], sysid: int) -> Vehicle:
    return Vehicle(name, home, 0.5, vmax, amax, (2.0, 2.0, 2.0), (5.0, 5.0, 5.0), MavlinkConfig(sysid))


def small_scenario(horizon_s: float = 20.0, dt_s: float = 0.1, far_target: bool = False) -> Scenario:
    """Two heterogeneous drones, a pillar between them, two targets and one blade side."""
    t2 = Box("T2", (7.5, 4.0, 0.5), (8.5, 5.0, 1.5))
    if far_target:
        t2 = Box("T2", (8.5, 18.5, 4.5), (9.5, 19.5, 5.5))
    return Scenario(
        name="optimizer_test",
        timing=Timing(dt_s, horizon_s, 1.0, 1.0),
        workspace=Box("workspace", (0.0, 0.0, 0.0), (10.0, 20.0, 6.0)),
        vehicles=(
            _vehicle("u1", (1.0, 1.0, 1.0), (1.0, 1.0, 0.8), (1.0, 1.0, 0.8), 1),
            _vehicle("u2", (9.0, 1.0, 1.0), (0.7, 0.8, 0.5), (0.7, 0.7, 0.5), 2),
        ),
        safety=Safety(1.0, 0.2),
        replan=ReplanConfig(1.0),
        obstacles=(Box("pillar", (1.5, 2.2, 0.0), (2.5, 3.0, 5.0)),),
        targets=(
            Target("T1", Box("T1", (2.5, 4.0, 1.5), (3.5, 5.0, 2.5)), math.pi / 2, ("u1", "u2")),
            Target("T2", t2, None, ("u2",)),
        ),
        blades=(Blade("b1", (5.0, 7.0, 4.0), (5.0, 7.0, 1.5), 1.5, 0.5, ("u1",),
                      (BladeSide("b1_front", Box("b1_front", (4.0, 5.0, 1.5), (6.0, 6.0, 4.0))),)),),
    )


ROUTE = {
    "u1": [("target:T1", (3.0, 4.5, 2.0)), ("blade:b1_front", (5.0, 5.5, 2.75))],
    "u2": [("target:T2", (8.0, 4.5, 1.0))],
}


def line_seed(scenario: Scenario, route: dict[str, list[tuple[str, tuple[float, float, float]]]],
              speed_fraction: float = 0.8) -> dict[str, VehiclePlan]:
    """A crude seed: straight legs at a fraction of the slowest axis limit, 1.3 s dwells, then home.

    It ignores acceleration limits and obstacles, like a careless MILP seed would.
    """
    dt = scenario.timing.dt_s
    n = scenario.timing.n_steps
    t = np.arange(n + 1) * dt
    out: dict[str, VehiclePlan] = {}
    for v in scenario.vehicles:
        speed = speed_fraction * min(v.max_velocity_mps)
        pts = [np.asarray(v.home_enu_m, dtype=float)]
        times = [0.0]
        windows = []
        for task, p in route.get(v.name, []):
            q = np.asarray(p, dtype=float)
            arrive = times[-1] + float(np.linalg.norm(q - pts[-1])) / speed + 1.0
            pts += [q, q]
            times += [arrive, arrive + 1.3]
            windows.append(TaskWindow(task, v.name, arrive, arrive + 1.3))
        home = np.asarray(v.home_enu_m, dtype=float)
        back = min(times[-1] + float(np.linalg.norm(home - pts[-1])) / speed + 1.0, scenario.timing.horizon_s - 0.2)
        pts += [home, home]
        times += [max(back, times[-1] + dt), scenario.timing.horizon_s + 1.0]
        pos = np.stack([np.interp(t, times, [q[j] for q in pts]) for j in range(3)], axis=1)
        vel = np.gradient(pos, dt, axis=0)
        vel[0] = vel[-1] = 0.0
        out[v.name] = VehiclePlan(Trajectory(t, pos, vel, np.zeros_like(pos), np.zeros(n + 1)), tuple(windows))
    return out


@pytest.fixture(scope="module")
def solved() -> tuple[Scenario, dict[str, VehiclePlan], OptimizerResult]:
    """The small mission seeded by the real MILP + motion-primitive seed."""
    scn = small_scenario()
    seed = seed_plan(scn, assign_tasks(scn))
    return scn, seed, optimize(scn, seed)


def test_dynamics_and_heterogeneous_bounds_hold_at_every_step(solved) -> None:
    scn, _, result = solved
    for veh in scn.vehicles:
        tr = result.vehicles[veh.name].trajectory
        assert tr.t_s.shape == (scn.timing.n_steps + 1,)
        assert dynamics_defect(tr.position_enu_m, tr.velocity_enu_mps, tr.acceleration_enu_mps2,
                               scn.timing.dt_s) < 1e-6
        assert np.all(np.abs(tr.velocity_enu_mps) <= np.asarray(veh.max_velocity_mps) + 1e-6), veh.name
        assert np.all(np.abs(tr.acceleration_enu_mps2) <= np.asarray(veh.max_acceleration_mps2) + 1e-6), veh.name
        np.testing.assert_allclose(tr.position_enu_m[0], veh.home_enu_m, atol=1e-9)
        np.testing.assert_allclose(tr.velocity_enu_mps[0], 0.0, atol=1e-9)
        np.testing.assert_allclose(tr.velocity_enu_mps[-1], 0.0, atol=1e-9)
    # The slower drone really is held to its own, tighter limits.
    u2 = result.vehicles["u2"].trajectory
    assert np.max(np.abs(u2.velocity_enu_mps[:, 2])) <= 0.5 + 1e-6


def test_robustness_improves_on_the_seed_and_meets_the_margin(solved) -> None:
    scn, seed, result = solved
    before = evaluate(scn, {k: v.trajectory for k, v in seed.items()})
    after = evaluate(scn, {k: v.trajectory for k, v in result.vehicles.items()})
    # The seed skims the pillar; the optimizer buys real margin (a strict gain, not just no loss).
    assert after.exact > before.exact + 0.05
    assert after.exact > scn.safety.robustness_margin
    assert result.stages[0].status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert result.stages[0].accepted and result.source in ("epigraph", "refine")


def test_reported_bound_is_certified_and_tight(solved) -> None:
    scn, _, result = solved
    rob = evaluate(scn, {k: v.trajectory for k, v in result.vehicles.items()})
    # The epigraph bound never exceeds the independently evaluated exact robustness ...
    assert result.robustness_bound <= rob.exact + 1e-6
    for name, bound in result.requirement_bounds.items():
        assert bound <= rob.requirements[name] + 1e-6, name
    # ... and on this small mission, the fixed choices are the best ones, so it is tight.
    assert result.robustness_bound == pytest.approx(rob.exact, abs=2e-3)


def test_headings_hold_the_target_yaw_and_face_the_blade(solved) -> None:
    scn, _, result = solved
    vp = result.vehicles["u1"]
    windows = {w.task: w for w in vp.tasks}
    tr = vp.trajectory
    dt = scn.timing.dt_s
    w = windows["target:T1"]
    ks = np.arange(round(w.start_s / dt), round(w.end_s / dt) + 1)
    np.testing.assert_allclose(tr.yaw_enu_rad[ks], math.pi / 2, atol=1e-9)
    w = windows["blade:b1_front"]
    ks = np.arange(round(w.start_s / dt), round(w.end_s / dt) + 1)
    # The blade is due north (+y) of the side region.
    assert np.all(np.abs(tr.yaw_enu_rad[ks] - math.pi / 2) < 0.3)
    # No heading jumps into or out of the windows (the blends are continuous).
    for other in result.vehicles.values():
        steps = np.abs(np.diff(np.unwrap(other.trajectory.yaw_enu_rad)))
        assert steps.max() < math.pi / 4


def test_task_out_of_reach_is_reported_not_raised() -> None:
    scn = small_scenario(horizon_s=10.0, far_target=True)
    seed = line_seed(scn, {"u1": ROUTE["u1"], "u2": [("target:T2", (9.0, 19.0, 5.0))]}, speed_fraction=3.0)
    result = optimize(scn, seed)
    rob = evaluate(scn, {k: v.trajectory for k, v in result.vehicles.items()})
    assert result.robustness_bound < 0
    assert rob.exact < 0
    assert "target:T2" in rob.violated()
    for veh in scn.vehicles:
        tr = result.vehicles[veh.name].trajectory
        assert np.all(np.abs(tr.velocity_enu_mps) <= np.asarray(veh.max_velocity_mps) + 1e-6)


def test_seed_on_the_wrong_grid_is_refused() -> None:
    from planning.errors import PlanningError

    scn = small_scenario()
    seed = line_seed(small_scenario(dt_s=0.2), ROUTE)
    with pytest.raises(PlanningError, match="samples"):
        optimize(scn, seed)


# --- the whole pipeline -------------------------------------------------------

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def test_plan_mission_two_drones_meets_the_margin_with_consistent_report() -> None:
    scn = load_scenario(SCENARIOS / "two_drones.yaml")
    events: list[str] = []
    plan = plan_mission(scn, progress=lambda stage, info: events.append(stage))
    assert plan.robustness.exact > scn.safety.robustness_margin
    assert plan.solver["meets_margin"] is True
    stages = plan.solver["stages"]
    for key in ("milp_s", "seed_s", "build_s", "solve_s", "evaluate_s", "total_s"):
        assert stages[key] >= 0.0, key
    assert plan.solver["iterations"] > 0
    # Progress names the stages in order, with IPOPT iterations in between.
    order = [s for i, s in enumerate(events) if i == 0 or events[i - 1] != s]
    assert order == ["assign", "seed", "optimize:seed", "optimize:epigraph", "optimize:refine", "evaluate", "done"]
    # The plan's robustness is the independent evaluation of its trajectories.
    again = evaluate(scn, plan.trajectories())
    assert plan.robustness.exact == pytest.approx(again.exact, abs=1e-12)
    assert plan.solver["robustness_bound"] <= plan.robustness.exact + 1e-6
    doc = json.loads(json.dumps(plan_to_document(plan)))
    assert len(doc["vehicles"]["uav1"]["t"]) == scn.timing.n_steps + 1


def test_plan_mission_seed_only_skips_the_optimizer() -> None:
    scn = load_scenario(SCENARIOS / "single_drone.yaml")
    plan = plan_mission(scn, seed_only=True)
    assert plan.solver["status"] == "seed_only"
    assert "build_s" not in plan.solver["stages"]
    seed = seed_plan(scn, assign_tasks(scn))
    # The written plan is the (admissible) seed itself, judged independently.
    assert plan.solver["source"] == "seed" and plan.solver["seed_admissible"] is True
    for name, vp in plan.vehicles.items():
        np.testing.assert_array_equal(vp.trajectory.position_enu_m, seed[name].trajectory.position_enu_m)
    assert plan.robustness.exact == pytest.approx(evaluate(scn, plan.trajectories()).exact, abs=1e-12)


def test_plan_mission_out_of_reach_task_gives_a_flagged_plan() -> None:
    scn = small_scenario(horizon_s=10.0, far_target=True)
    plan = plan_mission(scn)
    # In 10 s no task can be done there and back (u1 needs 13 s for T1, 16 s for the blade; u2 48 s
    # for T2): every task is dropped from the routes, named with its numbers, and the seed fits.
    assert plan.solver["seed"] == "fits"
    dropped = {d["task"]: d["reason"] for d in plan.solver["dropped_tasks"]}
    assert set(dropped) == {"target:T1", "target:T2", "blade:b1"}
    assert all("from home and back, horizon 10.0 s" in r for r in dropped.values())
    assert plan.robustness.exact < 0
    assert plan.solver["meets_margin"] is False
    # (a dropped blade node ``blade:b1`` covers its sides' requirements ``blade:b1_front``, ...)
    violated = set(plan.robustness.violated())
    assert violated and all(any(v == d or v.startswith(f"{d}_") for d in dropped) for v in violated), (violated, dropped)
    from planning.plan_checks import plan_admissibility

    adm = plan_admissibility(scn, plan)
    assert adm.ok, adm.describe()


def test_weighted_stage_is_kept_only_if_exact_robustness_does_not_drop(monkeypatch: pytest.MonkeyPatch) -> None:
    import planning.optimizer as optimizer
    import planning.smooth_stage as smooth_stage
    from planning.plan_checks import admissibility

    scn = load_scenario(SCENARIOS / "single_drone.yaml")
    seed = seed_plan(scn, assign_tasks(scn))
    stage1 = optimize(scn, seed)
    r1 = evaluate(scn, {k: v.trajectory for k, v in stage1.vehicles.items()}).exact
    real = smooth_stage.optimize_smooth
    seen: dict[str, float] = {}

    def spy(sc, plans, **kw):  # type: ignore[no-untyped-def]
        new, report = real(sc, plans, **kw)
        seen["exact"] = evaluate(sc, {k: v.trajectory for k, v in new.items()}).exact
        seen["admissible"] = float(admissibility(sc, {k: v.trajectory for k, v in new.items()}).ok)
        return new, report

    monkeypatch.setattr(optimizer, "optimize_smooth", spy)
    both = optimize(scn, seed, weighted=True)
    assert [s.name for s in both.stages][0] == "epigraph"
    last = both.stages[-1]
    assert last.name == "weighted"
    r2 = evaluate(scn, {k: v.trajectory for k, v in both.vehicles.items()}).exact
    # The rule, both ways: kept exactly when it converged, is admissible and does not lose robustness.
    keep = (last.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level") and bool(seen["admissible"])
            and seen["exact"] >= r1)
    assert last.accepted == keep
    assert r2 == pytest.approx(seen["exact"] if keep else r1, abs=1e-12)


def test_weighted_stage_that_loses_robustness_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    import planning.optimizer as optimizer

    scn = load_scenario(SCENARIOS / "single_drone.yaml")
    seed = seed_plan(scn, assign_tasks(scn))
    stage1 = optimize(scn, seed)
    r1 = evaluate(scn, {k: v.trajectory for k, v in stage1.vehicles.items()}).exact

    def returns_the_seed(sc, plans, **kw):  # type: ignore[no-untyped-def]
        from planning.optimizer import StageReport

        return dict(seed), StageReport("weighted", 0.0, 0.0, 1, "Solve_Succeeded", 0.0, False)

    monkeypatch.setattr(optimizer, "optimize_smooth", returns_the_seed)
    both = optimize(scn, seed, weighted=True)
    seed_exact = evaluate(scn, {k: v.trajectory for k, v in seed.items()}).exact
    assert seed_exact < r1 - 0.05  # the stand-in result really is worse
    assert not both.stages[-1].accepted and "not better" in both.stages[-1].note
    assert evaluate(scn, {k: v.trajectory for k, v in both.vehicles.items()}).exact == pytest.approx(r1, abs=1e-12)


@pytest.mark.slow
def test_wind_turbine_plan_meets_the_margin() -> None:
    scn = load_scenario(SCENARIOS / "wind_turbine.yaml")
    plan = plan_mission(scn)
    assert plan.robustness.exact > scn.safety.robustness_margin
    assert not plan.robustness.violated()


@pytest.mark.slow
def test_full_smooth_stage_windows_witness_their_requirements(solved) -> None:
    scn, seed, stage1 = solved
    both = optimize(scn, seed, full_smooth=True)
    smooth = both.stages[-1]
    assert smooth.name == "smooth"
    r1 = evaluate(scn, {k: v.trajectory for k, v in stage1.vehicles.items()})
    r2 = evaluate(scn, {k: v.trajectory for k, v in both.vehicles.items()})
    # Kept exactly when it did not lose exact robustness (and converged, admissible).
    assert (both.source == "smooth") == smooth.accepted
    assert r2.exact >= r1.exact - 1e-9 if smooth.accepted else r2.exact == pytest.approx(r1.exact, abs=1e-12)
    # Task windows (re-read from the smooth result, or fixed by stage 1) each witness their requirement.
    for name, vp in both.vehicles.items():
        tr = vp.trajectory
        for w in vp.tasks:
            task = next(t for t in scenario_tasks(scn) if t.name == w.task)
            ks = slice(round(w.start_s / scn.timing.dt_s), round(w.end_s / scn.timing.dt_s) + 1)
            inside = np.minimum(tr.position_enu_m[ks] - task.region.lo, task.region.hi - tr.position_enu_m[ks])
            assert inside.min() >= r2.requirements[w.task] - 1e-6 or task.blade is not None, (name, w.task)


def test_sparse_dynamics_matrix_matches_the_symbolic_defects() -> None:
    import casadi as ca

    from planning.transcription import build_fleet, dynamics_matrix

    scn = small_scenario(horizon_s=2.0)
    fleet = build_fleet(scn.vehicles, scn.timing.n_steps, scn.timing.dt_s, n_extra=1)
    x = np.random.default_rng(3).normal(size=int(fleet.x.numel()))
    symbolic = np.asarray(ca.Function("d", [fleet.x], [fleet.dynamics])(x)).ravel()
    sparse = np.asarray(ca.mtimes(dynamics_matrix(fleet), ca.DM(x))).ravel()
    np.testing.assert_allclose(sparse, symbolic, atol=1e-12)


def test_separation_rows_are_linearised_at_a_time_stretched_seed() -> None:
    """A stretched seed (resampled, so its columns disagree a little with the discretisation) is still a
    place the vehicles can be: its separation rows must be tangent there (value = true distance margin),
    not the home-direction fallback of an unrealizable seed (which made stage 1 infeasible at 6 x 20 x 600)."""
    from planning.epigraph import build_margins
    from planning.optimizer import stretch_seed
    from planning.plan_checks import trajectory_limit_margins
    from planning.transcription import build_fleet

    scn = small_scenario()
    stretched = stretch_seed(scn, seed_plan(scn, assign_tasks(scn)))
    trajs = {k: v.trajectory for k, v in stretched.items()}
    margins = trajectory_limit_margins(scn, trajs)
    assert margins.violated() and not margins.limits_violated()  # only the resampling's disagreement
    fleet = build_fleet(scn.vehicles, scn.timing.n_steps, scn.timing.dt_s, n_extra=1)
    rows = build_margins(scn, fleet, stretched)
    x = fleet.pack([0.0], trajs)
    (pair,) = rows.pairs
    true = np.linalg.norm(trajs["u1"].position_enu_m - trajs["u2"].position_enu_m, axis=1) - scn.safety.min_separation_m
    np.testing.assert_allclose(pair.values(x), true, atol=1e-9)


def test_weighted_stage_starts_from_the_stretched_seed_not_an_optimised_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    # From an optimised epigraph plan the weighted objective is nearly stationary (wind turbine: refused
    # at -0.003 m); from the seed stage 1 started at, it frees visits and windows (+0.03 m).
    import planning.optimizer as optimizer

    scn = small_scenario()
    seed = seed_plan(scn, assign_tasks(scn))
    start = optimizer._separated_start(scn, seed)
    started: dict[str, np.ndarray] = {}

    def spy(sc, plans, **kw):  # type: ignore[no-untyped-def]
        started.update({k: v.trajectory.position_enu_m for k, v in plans.items()})
        return dict(plans), optimizer.StageReport("weighted", 0.0, 0.0, 1, "Solve_Succeeded", 0.0, False)

    monkeypatch.setattr(optimizer, "optimize_smooth", spy)
    result = optimize(scn, seed, weighted=True)
    assert result.seed_admissible and result.stages[0].accepted
    for name, vp in start.items():
        np.testing.assert_allclose(started[name], vp.trajectory.position_enu_m, atol=1e-12)
    assert any(not np.allclose(started[k], v.trajectory.position_enu_m) for k, v in result.vehicles.items())


def test_decision_layout_indices_are_the_transcription_symbols() -> None:
    # The one home of every offset: its indices must name exactly the symbols build_fleet made,
    # and pack/unpack must round-trip.
    import casadi as ca

    from planning.transcription import build_fleet

    scn = small_scenario(horizon_s=1.0)
    fleet = build_fleet(scn.vehicles, scn.timing.n_steps, scn.timing.dt_s, n_extra=1)
    lay = fleet.layout
    assert lay.size == int(fleet.x.numel())
    x = np.random.default_rng(5).normal(size=lay.size)
    for vv in fleet.vehicles:
        for sym, index in ((vv.pos, lay.position_index(vv.name)), (vv.vel, lay.velocity_index(vv.name)),
                           (vv.acc, lay.acceleration_index(vv.name))):
            value = np.asarray(ca.Function("f", [fleet.x], [sym])(x))  # (3, samples)
            np.testing.assert_array_equal(value.T, x[index])
        pos, vel, acc = lay.unpack(x, vv.name)
        assert pos.shape == (scn.timing.n_steps + 1, 3) and acc.shape == (scn.timing.n_steps, 3)
    states = {v: lay.unpack(x, v) for v in lay.vehicles}
    np.testing.assert_array_equal(lay.pack([x[lay.extra_index(0)]], states), x)
    with pytest.raises(IndexError):
        lay.extra_index(1)
