"""Every written plan is flyable (issue 8): stage acceptance, fallbacks, safety kept hard, plan checks.

The regression mission (``UNSAT``): the target ``far`` may only be done by the
slow vehicle, which cannot fly there and back in the horizon (12 s here, 10 s when the
failure was reported; the fast vehicle needs 11 s for the easy target). Before the
fix, ``gcs plan --weighted`` wrote a plan with the fast vehicle 3.0 m outside
the workspace and never home, the slow vehicle's positions disagreeing with
its velocities (``dynamics:slow`` -0.14), and the easy target ``near`` undone.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.cli import main
from gcs.commands.fly import flight_refusal
from gcs.plan_file import read_plan
from gcs.scenario_file import load_scenario
from planning.milp import assign_tasks
from planning.mission import evaluate
from planning.optimizer import SolverOptions, check_seed, hover_plan, optimize
from planning.pipeline import plan_mission
from planning.plan import Plan, VehiclePlan
from planning.plan_checks import (
    DYNAMICS_TOLERANCE_MPS,
    admissibility,
    plan_admissibility,
    trajectory_limit_margins,
)
from planning.requirements import is_safety_requirement, is_task_requirement
from planning.seed import seed_plan
from planning.trajectory import Trajectory
from tests.mission_families import generate_mission

ROOT = Path(__file__).resolve().parents[1]
TWO = ROOT / "scenarios" / "two_drones.yaml"

UNSAT = """\
name: unsat
description: one far target only the slow vehicle may do, out of its reach in the horizon
origin: {lat: 47.3977, lon: 8.5456, alt: 488.0}
timing: {dt: 0.1, horizon: 12.0, inspect_time: 1.0}
workspace: {min: [0, 0, 0], max: [20, 8, 4]}
obstacles:
  - {name: pillar, min: [5.0, 2.5, 0.0], max: [6.0, 5.5, 3.0]}
targets:
  - {name: near, min: [7.0, 3.5, 1.0], max: [8.0, 4.5, 2.0]}
  - {name: far, min: [18.0, 3.5, 1.0], max: [19.0, 4.5, 2.0], vehicles: [slow]}
vehicles:
  - name: fast
    home: [2.0, 2.0, 0.5]
    max_velocity: 2.0
    max_acceleration: 2.0
    mavlink: {system_id: 1, autopilot: px4}
  - name: slow
    home: [2.0, 6.0, 0.5]
    max_velocity: 0.8
    max_acceleration: 1.0
    mavlink: {system_id: 2, autopilot: ardupilot}
safety: {min_separation: 1.0, robustness_margin: 0.1}
smoothing: 10
"""


def _assert_flyable(scenario, trajectories) -> None:  # type: ignore[no-untyped-def]
    adm = admissibility(scenario, trajectories)
    assert adm.ok, adm.describe()
    assert all(v > 0 for v in adm.safety.values()), adm.safety
    for d in adm.limits.vehicles.values():
        assert d.position_velocity_mps <= DYNAMICS_TOLERANCE_MPS, d
        assert d.speed_fd_margin_mps >= -1e-3 and d.velocity_margin_mps >= -1e-4, d


@pytest.fixture(scope="module")
def unsat_plans(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[int, Path, Path]]:
    tmp = tmp_path_factory.mktemp("unsat")
    scen = tmp / "unsat.yaml"
    scen.write_text(UNSAT)
    out: dict[str, tuple[int, Path, Path]] = {}
    for label, extra in (("plain", []), ("weighted", ["--weighted"])):
        plan = tmp / f"{label}.plan.json"
        code = main(["plan", str(scen), "-o", str(plan), "-q", *extra])
        out[label] = (code, scen, plan)
    return out


@pytest.mark.parametrize("label", ["plain", "weighted"])
def test_unsatisfiable_mission_writes_a_flyable_plan_naming_only_the_task(
        label: str, unsat_plans: dict[str, tuple[int, Path, Path]], capsys: pytest.CaptureFixture[str]) -> None:
    code, scen, path = unsat_plans[label]
    assert code == 1
    scenario = load_scenario(scen)
    plan = read_plan(path)
    # Safety and the vehicle model hold with non-negative margin; only the task is violated.
    _assert_flyable(scenario, plan.trajectories())
    rob = evaluate(scenario, plan.trajectories())
    assert set(rob.violated()) == {"target:far"}
    # The easy target the fast vehicle can do is done (it was left undone before the fix).
    assert rob.requirements["target:near"] > scenario.safety.robustness_margin
    # gcs check agrees: flyable, violated only by the task, dynamics in m/s per vehicle.
    capsys.readouterr()
    assert main(["check", str(scen), str(path), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["flyable"] is True and report["satisfied"] is False
    assert {k for k, v in report["requirements"].items() if v <= 0} == {"target:far"}
    assert set(report["dynamics"]) == {"fast", "slow"}
    for d in report["dynamics"].values():
        assert d["position_velocity_mps"] <= DYNAMICS_TOLERANCE_MPS
        assert d["speed_fd_mps"] <= d["speed_fd_limit_mps"] + 1e-3


def test_fly_refuses_safety_violations_even_with_accept_violations(
        unsat_plans: dict[str, tuple[int, Path, Path]], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _code, scen, path = unsat_plans["plain"]
    scenario = load_scenario(scen)
    plan = read_plan(path)
    # Only a task is violated: flown with --accept-violations, refused without.
    assert flight_refusal(scenario, plan, accept_violations=True) is None
    refusal = flight_refusal(scenario, plan, accept_violations=False)
    assert refusal is not None and "target:far" in refusal
    # Push the fast vehicle 2.4 m out of the workspace in the middle (consistently: a
    # smooth bump, so only the workspace breaks).
    doc = json.loads(path.read_text())
    veh = doc["vehicles"]["fast"]
    pos = np.asarray(veh["position"])
    n = len(pos)
    bump = np.clip(1.0 - np.abs(np.arange(n) - n // 2) / 15.0, 0.0, None) ** 2
    pos[:, 1] -= (pos[n // 2, 1] + 2.4) * bump
    veh["position"] = pos.tolist()
    bad = tmp_path / "outside.plan.json"
    bad.write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["fly", str(scen), str(bad), "--sim", "--accept-violations", "--no-record"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refusing to fly" in err[0] and "never flown" in err[0]
    assert "workspace:fast by 2.4" in err[0] or "dynamics:fast" in err[0] or "speed_fd:fast" in err[0]


def test_check_reports_a_jump_in_physical_units(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scenario = load_scenario(TWO)
    plan = plan_mission(scenario)
    out = tmp_path / "two.plan.json"
    from planning.plan import plan_to_document

    doc = plan_to_document(plan)
    pos = np.asarray(doc["vehicles"]["uav1"]["position"])
    k = len(pos) // 2
    pos[k:, 0] += 0.19  # a 0.19 m jump in one 0.1 s step: 1.9 m/s the velocities do not show
    doc["vehicles"]["uav1"]["position"] = pos.tolist()
    out.write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["check", str(TWO), str(out), "--json"]) == 1
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    d = report["dynamics"]["uav1"]
    assert d["position_velocity_mps"] == pytest.approx(1.9, abs=0.05)
    assert report["limits"]["dynamics:uav1"] == pytest.approx(DYNAMICS_TOLERANCE_MPS - d["position_velocity_mps"])
    assert report["flyable"] is False
    assert "VIOLATED dynamics:uav1: exceeded by 1.89" in captured.err and "m/s" in captured.err
    assert report["dynamics"]["uav2"]["position_velocity_mps"] < DYNAMICS_TOLERANCE_MPS


def test_non_converging_stage_is_refused_and_the_admissible_seed_kept() -> None:
    scenario = load_scenario(TWO)
    seed = seed_plan(scenario, assign_tasks(scenario))
    assert check_seed(scenario, seed).admissible
    result = optimize(scenario, seed, options=SolverOptions(max_iter=1))
    assert result.stages[0].name == "epigraph"
    assert result.stages[0].status == "Maximum_Iterations_Exceeded"
    assert not result.stages[0].accepted and "IPOPT status" in result.stages[0].note
    assert all(not s.accepted for s in result.stages)
    assert result.source == "seed" and result.status == "fallback:seed"
    for name, vp in result.vehicles.items():
        np.testing.assert_array_equal(vp.trajectory.position_enu_m, seed[name].trajectory.position_enu_m)
    _assert_flyable(scenario, {k: v.trajectory for k, v in result.vehicles.items()})


def test_inadmissible_seed_is_replaced_by_hover_and_return() -> None:
    scenario = load_scenario(TWO)
    seed = seed_plan(scenario, assign_tasks(scenario))
    # The seed squeezed to twice the speed: velocities and accelerations over the limits.
    fast = {}
    for name, vp in seed.items():
        tr = vp.trajectory
        fast[name] = VehiclePlan(Trajectory(tr.t_s, tr.position_enu_m, 2.0 * tr.velocity_enu_mps,
                                            4.0 * tr.acceleration_enu_mps2, tr.yaw_enu_rad), vp.tasks)
    checked = check_seed(scenario, fast)
    assert not checked.admissible and "velocity:" in checked.reason
    assert checked.fallback_name == "hover_and_return"
    events: list[tuple[str, dict]] = []
    result = optimize(scenario, fast, options=SolverOptions(max_iter=1),
                      progress=lambda s, i: events.append((s, i)))
    assert result.source == "hover_and_return" and not result.seed_admissible
    assert ("optimize:seed", {"admissible": False, "fallback": "hover_and_return",
                              "reason": checked.reason}) in events
    for veh in scenario.vehicles:
        np.testing.assert_allclose(result.vehicles[veh.name].trajectory.position_enu_m,
                                   np.tile(veh.home_enu_m, (scenario.timing.n_steps + 1, 1)))
    _assert_flyable(scenario, {k: v.trajectory for k, v in result.vehicles.items()})


def test_seed_only_with_an_inadmissible_seed_writes_hover_and_return(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import planning.pipeline

    real = planning.pipeline.seed_plan

    def squeezed(scenario, assignment, **kw):  # type: ignore[no-untyped-def]
        # Whatever the assignment does, hand the pipeline a seed over the limits (a route squeezed in time).
        out = {}
        for name, vp in real(scenario, assignment, **kw).items():
            tr = vp.trajectory
            out[name] = VehiclePlan(Trajectory(tr.t_s, tr.position_enu_m, 3.0 * tr.velocity_enu_mps,
                                               9.0 * tr.acceleration_enu_mps2, tr.yaw_enu_rad), vp.tasks)
        return out

    monkeypatch.setattr(planning.pipeline, "seed_plan", squeezed)
    scen = tmp_path / "unsat.yaml"
    scen.write_text(UNSAT)
    out = tmp_path / "seed.plan.json"
    assert main(["plan", str(scen), "-o", str(out), "--seed-only", "-q"]) == 1
    doc = json.loads(out.read_text())
    assert doc["solver"]["source"] == "hover_and_return" and doc["solver"]["seed_admissible"] is False
    assert "velocity:" in doc["solver"]["seed_check"]
    scenario = load_scenario(scen)
    _assert_flyable(scenario, read_plan(out).trajectories())


def test_a_smooth_stage_result_that_breaks_safety_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    import planning.optimizer as optimizer
    import planning.smooth_stage as smooth_stage

    scenario = load_scenario(TWO)
    seed = seed_plan(scenario, assign_tasks(scenario))
    real = smooth_stage.optimize_smooth

    def leaves_the_workspace(sc, plans, **kw):  # type: ignore[no-untyped-def]
        new, report = real(sc, plans, **kw)
        out = {}
        for name, vp in new.items():
            tr = vp.trajectory
            out[name] = VehiclePlan(Trajectory(tr.t_s, tr.position_enu_m - [0.0, 0.0, 5.0], tr.velocity_enu_mps,
                                               tr.acceleration_enu_mps2, tr.yaw_enu_rad), vp.tasks)
        return out, replace(report, status="Solve_Succeeded")

    monkeypatch.setattr(optimizer, "optimize_smooth", leaves_the_workspace)
    result = optimize(scenario, seed, weighted=True)
    last = result.stages[-1]
    assert last.name == "weighted" and not last.accepted and "workspace:" in last.note
    assert result.source in ("epigraph", "refine")
    _assert_flyable(scenario, {k: v.trajectory for k, v in result.vehicles.items()})


@pytest.mark.parametrize(("family", "n_vehicles", "n_tasks", "seed"), [
    ("field_loose", 2, 3, 1), ("restricted_tight", 2, 3, 2), ("unreachable_tight", 2, 3, 3),
    ("field_tight", 3, 4, 4),
])
def test_generated_families_give_flyable_plans(family: str, n_vehicles: int, n_tasks: int, seed: int) -> None:
    mission = generate_mission(family, n_vehicles, n_tasks, seed)
    scenario = mission.scenario
    plan = plan_mission(scenario)
    # gcs check semantics: the plan belongs to the scenario, its stored robustness is the
    # recomputed one, safety and the vehicle model hold; only tasks may be violated.
    again = evaluate(scenario, plan.trajectories())
    assert plan.robustness.exact == pytest.approx(again.exact, abs=1e-9)
    adm = plan_admissibility(scenario, plan)
    assert adm.ok, (family, adm.describe())
    assert all(is_task_requirement(k) for k in again.violated()), again.violated()
    if family.startswith("unreachable"):
        assert again.violated(), "the unreachable family has a task nobody can do in time"


def test_requirement_kinds_cover_every_requirement() -> None:
    scenario = load_scenario(ROOT / "scenarios" / "wind_turbine.yaml")
    rob = evaluate(scenario, {k: v.trajectory for k, v in hover_plan(scenario).items()})
    for name in rob.requirements:
        assert is_safety_requirement(name) != is_task_requirement(name), name
    assert {n for n in rob.requirements if is_safety_requirement(n)} >= {"separation", "home:uav1", "workspace:uav2"}


def _rest_to_rest(rng: np.random.Generator, n: int, dt: float, amax: float) -> Trajectory:
    """A random double-integrator trajectory within +-amax, starting and ending at rest."""
    a = rng.uniform(-amax, amax, size=(n, 3))
    a[n // 2:] = -a[: n - n // 2][::-1]  # mirror: returns to rest
    v = np.vstack([np.zeros(3), np.cumsum(a * dt, axis=0)])
    p = np.vstack([np.zeros(3), np.cumsum(v[:-1] * dt + 0.5 * a * dt * dt, axis=0)])
    acc = np.vstack([a, np.zeros(3)])
    return Trajectory(np.arange(n + 1) * dt, p, v, acc, np.zeros(n + 1))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.02, 1.0), st.integers(2, 38))
def test_limit_margins_pass_model_trajectories_and_catch_any_jump(seed: int, jump_m: float, k: int) -> None:
    scenario = load_scenario(TWO)
    rng = np.random.default_rng(seed)
    amax = float(np.min(scenario.vehicle("uav1").max_acceleration_mps2))
    tr = _rest_to_rest(rng, 40, scenario.timing.dt_s, 0.2 * amax)
    margins = trajectory_limit_margins(scenario, {"uav1": tr})
    assert not margins.violated(), margins.margins
    # A position jump of >= 2 cm in one step, that the velocity columns do not show (a lying sender).
    p = tr.position_enu_m.copy()
    p[k:, int(rng.integers(3))] += jump_m
    lying = Trajectory(tr.t_s, p, tr.velocity_enu_mps, tr.acceleration_enu_mps2, tr.yaw_enu_rad)
    bad = trajectory_limit_margins(scenario, {"uav1": lying})
    assert "dynamics:uav1" in bad.violated()
    assert bad.vehicles["uav1"].position_velocity_mps == pytest.approx(jump_m / scenario.timing.dt_s, rel=0.2)


def test_plan_admissibility_names_each_failure_with_its_margin() -> None:
    scenario = load_scenario(TWO)
    hover = hover_plan(scenario)
    assert plan_admissibility(scenario, Plan("two_drones", 0.1, 8.0, hover, evaluate(scenario, {
        k: v.trajectory for k, v in hover.items()}))).ok
    tr = hover["uav1"].trajectory
    outside = Trajectory(tr.t_s, tr.position_enu_m + [0.0, 0.0, 10.0], tr.velocity_enu_mps,
                         tr.acceleration_enu_mps2, tr.yaw_enu_rad)
    adm = admissibility(scenario, {"uav1": outside, "uav2": hover["uav2"].trajectory})
    fails = adm.failures()
    assert fails["workspace:uav1"] == pytest.approx(-6.5, abs=1e-9)
    assert "workspace:uav1 -6.500 m" in adm.describe()


def test_stage_one_keeps_safety_hard_while_an_impossible_task_pulls_t_below_zero(tmp_path: Path) -> None:
    from planning.optimizer import SAFETY_FLOOR_M, optimize_epigraph, stretch_seed

    scen = tmp_path / "unsat.yaml"
    scen.write_text(UNSAT)
    scenario = load_scenario(scen)
    seed = seed_plan(scenario, assign_tasks(scenario, enforce_horizon=False), compress=True)
    assert [w.task for w in seed["slow"].tasks] == ["target:far"]  # routed although impossible
    geometry = {"fast": seed["fast"], "slow": hover_plan(scenario)["slow"]}
    plans, report, bounds, _x, _fleet = optimize_epigraph(scenario, stretch_seed(scenario, seed),
                                                          geometry_seed=geometry)
    assert report.status == "Solve_Succeeded"
    assert report.objective < -5.0  # target:far holds t down
    safety = {k: v for k, v in evaluate(scenario, {k: v.trajectory for k, v in plans.items()}).requirements.items()
              if is_safety_requirement(k)}
    assert min(safety.values()) >= SAFETY_FLOOR_M - 1e-6, safety
    assert all(v >= SAFETY_FLOOR_M - 1e-6 for k, v in bounds.items() if is_safety_requirement(k)), bounds


def test_a_routed_impossible_task_still_gives_a_flyable_plan_doing_the_rest(tmp_path: Path) -> None:
    # The assignment of before issue 8 routed a task nobody can do in time and squeezed the
    # seed into the horizon; the optimizer alone must still return a flyable plan.
    scen = tmp_path / "unsat.yaml"
    scen.write_text(UNSAT)
    scenario = load_scenario(scen)
    seed = seed_plan(scenario, assign_tasks(scenario, enforce_horizon=False), compress=True)
    events: list[str] = []
    # The default iteration budget: the give-up re-solve runs whatever the machine's load.
    result = optimize(scenario, seed,
                      progress=lambda s, i: events.append(s) if "accepted" in i else None)
    assert not result.seed_admissible
    assert "optimize:give_up" in events
    trajs = {k: v.trajectory for k, v in result.vehicles.items()}
    _assert_flyable(scenario, trajs)
    rob = evaluate(scenario, trajs)
    assert set(rob.violated()) == {"target:far"}
    assert rob.requirements["target:near"] > scenario.safety.robustness_margin
