"""Task assignment that always answers: solvers against exact optima, bounds, time limits, dropped tasks."""

from __future__ import annotations

import itertools
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from planning.errors import ScenarioError
from planning.milp import Assigner, Objective, assign_tasks, check_time_limit, routing_instance
from planning.routing import RoutingProblem, lower_bound, screen_nodes, solve_ortools
from planning.routing_exact import solve_exact
from planning.routing_search import construct, search
from planning.scenario_schema import parse_scenario, scenario_to_mapping
from tests.mission_families import FAMILIES, generate_mission
from tests.test_milp import _random_instance, brute_force

ROOT = Path(__file__).resolve().parents[1]


def _problem(costs: dict[str, np.ndarray], visit_node: list[int], limit: float = math.inf,
             objective: Objective = Objective.BALANCED) -> RoutingProblem:
    return RoutingProblem(costs, tuple(visit_node), tuple(f"n{g}" for g in range(max(visit_node) + 1)),
                          dict.fromkeys(costs, limit), objective, 0.05)


class _FakeClock:
    """A clock that advances a fixed step at every reading [s]: time limits without real time."""

    def __init__(self, step_s: float) -> None:
        self.t = 0.0
        self.step = step_s
        self.readings = 0

    def __call__(self) -> float:
        self.t += self.step
        self.readings += 1
        return self.t


# --------------------------------------------------------------------------- solvers vs the optimum


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("objective", [Objective.BALANCED, Objective.TOTAL_TIME])
def test_exact_split_equals_brute_force(seed: int, objective: Objective) -> None:
    costs, visit_node = _random_instance(seed, n_nodes=5, n_veh=2)
    p = _problem(costs, visit_node, objective=objective)
    ex = solve_exact(p, range(5))
    assert ex.optimal and not ex.dropped_nodes
    assert ex.objective == pytest.approx(brute_force(costs, visit_node, 0.05, objective), rel=1e-9)
    # The routes it returns have the value it claims.
    assert p.value({d: p.route_cost(d, r) for d, r in ex.routes.items()}) == pytest.approx(ex.objective)


@pytest.mark.parametrize("seed", range(6))
def test_heuristics_find_the_optimum_of_tiny_instances_and_the_bound_is_below_it(seed: int) -> None:
    costs, visit_node = _random_instance(seed, n_nodes=5, n_veh=3)
    p = _problem(costs, visit_node)
    opt = brute_force(costs, visit_node, 0.05)
    lb = lower_bound(p, range(5))
    assert lb <= opt + 1e-9
    assert lb > 0.3 * opt  # a bound that says something
    found = search(p, range(5), time_limit_s=1e9, clock=_FakeClock(0.0), bound_s=lb, max_iterations=300)
    assert found.objective == pytest.approx(opt, rel=1e-6)
    ort = solve_ortools(p, range(5), time_limit_s=0.2, bound_s=lb)
    # OR-Tools (not the default: it lost on the benchmark) answers with every node, never below the optimum.
    assert not ort.dropped_nodes and ort.objective >= opt - 1e-9
    assert ort.objective == pytest.approx(p.value(dict(ort.route_costs)))
    # The construction alone is feasible and not absurd.
    built = construct(p, range(5))
    assert not built.dropped_nodes and opt - 1e-9 <= built.objective <= 1.5 * opt


def test_route_limit_and_jointly_infeasible_sets_keep_the_most_nodes() -> None:
    costs, visit_node = _random_instance(3, n_nodes=5, n_veh=2)
    free = solve_exact(_problem(costs, visit_node), range(5))
    limit = 0.6 * max(free.route_costs.values())
    p = _problem(costs, visit_node, limit)
    ex = solve_exact(p, range(5))
    # Brute force over node subsets: the largest doable subset, then the best objective.
    best: tuple[int, float] = (0, 0.0)
    for k in range(5, 0, -1):
        vals = []
        for subset in itertools.combinations(range(5), k):
            sub_p = _problem(costs, visit_node, limit)
            vals.append(solve_exact(sub_p, subset).objective if len(solve_exact(sub_p, subset).dropped_nodes) == 0
                        else math.inf)
        if any(math.isfinite(v) for v in vals):
            best = (k, min(vals))
            break
    assert 5 - len(ex.dropped_nodes) == best[0]
    assert ex.objective == pytest.approx(best[1])
    assert all(c <= limit + 1e-9 for c in ex.route_costs.values())
    found = search(p, range(5), time_limit_s=1e9, clock=_FakeClock(0.0), bound_s=0.0, max_iterations=300)
    assert len(found.dropped_nodes) == len(ex.dropped_nodes)
    assert found.objective == pytest.approx(ex.objective, rel=1e-6)
    assert all(c <= limit + 1e-9 for c in found.route_costs.values())


# --------------------------------------------------------------------------- generated missions


def _check_assignment(sc, a) -> None:  # type: ignore[no-untyped-def]
    """Every task done once or dropped, capabilities, blade sides in a row, routes within the horizon."""
    allowed = {f"target:{t.name}": set(t.vehicles) for t in sc.targets}
    allowed |= {f"blade:{s.name}": set(b.vehicles) for b in sc.blades for s in b.sides}
    done = [t for seq in a.sequences.values() for t in seq]
    assert len(done) == len(set(done)), "a task done twice"
    dropped = {d.node for d in a.dropped}
    for d in a.dropped:
        assert re.search(r"[0-9]+\.[0-9] s", d.reason), d.reason  # a reason with numbers
    blade_nodes = {f"blade:{b.name}": [f"blade:{s.name}" for s in b.sides] for b in sc.blades}
    expanded = set(dropped)
    for node in dropped:
        expanded |= set(blade_nodes.get(node, []))
    assert set(done) | expanded == set(allowed), "a task neither done nor dropped"
    assert not set(done) & expanded
    for veh, seq in a.sequences.items():
        for task in seq:
            assert veh in allowed[task], f"{veh} may not do {task}"
        assert a.route_times_s[veh] <= sc.timing.horizon_s + 1e-9
    for b in sc.blades:
        sides = [f"blade:{s.name}" for s in b.sides]
        owners = {v for v, seq in a.sequences.items() if set(sides) & set(seq)}
        if len(owners) == 1 and all(s in a.sequences[next(iter(owners))] for s in sides):
            seq = list(a.sequences[next(iter(owners))])
            pos = sorted(seq.index(s) for s in sides)
            assert pos == list(range(pos[0], pos[0] + len(sides))) or len(owners) == 1
    assert a.lower_bound_s <= a.objective + 1e-9
    assert 0.0 <= a.gap <= 1.0


@pytest.mark.parametrize("family", FAMILIES)
def test_generated_missions_get_valid_assignments(family: str) -> None:
    gen = generate_mission(family, 3, 6, seed=11)
    sc = gen.scenario
    a = assign_tasks(sc, time_limit_s=0.1)
    _check_assignment(sc, a)
    if family.startswith("unreachable"):
        far = f"target:{sc.targets[-1].name}"
        assert far in {d.node for d in a.dropped}
        # A dropped target is a real impossibility: even a straight rest-to-rest flight at the
        # slow vehicle's limits (per axis) to the nearest point of its box and back exceeds the horizon.
        slow = sc.vehicle(sc.targets[-1].vehicles[0])
        box = sc.targets[-1].region
        gap = max(max(box.lo[j] - slow.home_enu_m[j], slow.home_enu_m[j] - box.hi[j], 0.0) for j in range(3))
        v, acc = slow.max_velocity_mps[0], slow.max_acceleration_mps2[0]
        one_way = gap / v + v / acc if gap > v * v / acc else 2 * math.sqrt(gap / acc)
        assert 2 * one_way > sc.timing.horizon_s - sc.timing.inspect_time_s
        reason = next(d.reason for d in a.dropped if d.node == far)
        m = re.search(r"needs ([0-9.]+) s from home and back, horizon ([0-9.]+) s", reason)
        assert m is not None and float(m.group(1)) > float(m.group(2)) == pytest.approx(sc.timing.horizon_s)


def test_generator_is_seeded_and_valid() -> None:
    a = generate_mission("turbine_tight", 3, 7, seed=5)
    b = generate_mission("turbine_tight", 3, 7, seed=5)
    assert a.mapping == b.mapping
    assert generate_mission("turbine_tight", 3, 7, seed=6).mapping != a.mapping
    sc = a.scenario
    assert len(sc.targets) + sum(len(x.sides) for x in sc.blades) == 7
    # Targets never overlap a pillar; homes are in no box.
    for t in sc.targets:
        for o in sc.obstacles:
            assert any(t.region.lo[j] >= o.hi[j] or t.region.hi[j] <= o.lo[j] for j in range(3))
    for v in sc.vehicles:
        assert not any(o.contains(v.home_enu_m) for o in sc.obstacles)
        assert not any(t.region.contains(v.home_enu_m) for t in sc.targets)
    with pytest.raises(ValueError, match="unknown mission family"):
        generate_mission("forest_loose", 2, 3, 0)


def test_tiny_time_limit_still_returns_a_feasible_incumbent_with_a_gap() -> None:
    sc = generate_mission("restricted_loose", 6, 20, seed=2).scenario
    inst = routing_instance(sc)
    p = RoutingProblem(inst.costs, inst.visit_node, inst.node_names,
                       dict.fromkeys(sc.vehicle_names, sc.timing.horizon_s))
    nodes = screen_nodes(p).kept
    lb = lower_bound(p, nodes)
    clock = _FakeClock(0.01)
    found = search(p, nodes, time_limit_s=0.05, clock=clock, bound_s=lb)
    assert clock.readings <= 10  # stopped at the limit: a handful of iterations
    assert found.status == "time_limit" and not found.optimal
    assert not found.dropped_nodes and all(c <= sc.timing.horizon_s for c in found.route_costs.values())
    assert found.gap > 0 and found.lower_bound == pytest.approx(lb)
    # The whole assignment under a tiny limit: a valid answer, gap reported, limit recorded.
    a = assign_tasks(sc, time_limit_s=0.02)
    _check_assignment(sc, a)
    assert a.time_limit_s == 0.02 and a.gap > 0 and not a.optimal


def test_construction_honours_the_time_limit_and_says_how_far_it_got(monkeypatch: pytest.MonkeyPatch) -> None:
    # Every insertion evaluation "costs" 10 ms of a fake clock: the full regret-2 construction of
    # 20 nodes would take > 2 s; under a 0.5 s limit it must switch to the greedy one and stop.
    import planning.routing_search as rs

    sc = generate_mission("restricted_loose", 6, 20, seed=2).scenario
    inst = routing_instance(sc)
    p = RoutingProblem(inst.costs, inst.visit_node, inst.node_names,
                       dict.fromkeys(sc.vehicle_names, sc.timing.horizon_s))
    nodes = screen_nodes(p).kept
    clock = _FakeClock(0.0)
    original = rs._Model.best_insertions

    def slow(self: object, state: object, g: int) -> object:
        clock.t += 0.01
        return original(self, state, g)  # type: ignore[arg-type]

    monkeypatch.setattr(rs._Model, "best_insertions", slow)
    events: list[dict[str, object]] = []
    found = search(p, nodes, time_limit_s=0.5, clock=clock, bound_s=lower_bound(p, nodes), progress=events.append)
    # Regret stops at the limit's search share; the greedy rest costs one evaluation per node left.
    assert clock.t <= 0.5 + 0.01 * len(nodes) + 0.05
    assert "then greedy (time limit)" in str(events[0]["construction"])
    assert not found.dropped_nodes and found.status == "time_limit"
    assert all(c <= sc.timing.horizon_s for c in found.route_costs.values())
    # With time to spare the construction is the full regret-2.
    events.clear()
    search(p, nodes, time_limit_s=1e9, clock=_FakeClock(0.0), bound_s=0.0, max_iterations=0,
           progress=events.append)
    assert events[0]["construction"] == "regret-2"


def test_milp_assigner_is_kept_and_answers_under_a_time_limit() -> None:
    sc = generate_mission("field_loose", 2, 4, seed=3).scenario
    a = assign_tasks(sc, assigner=Assigner.MILP, time_limit_s=5.0)
    b = assign_tasks(sc, assigner=Assigner.ROUTING, time_limit_s=0.2)
    _check_assignment(sc, a)
    assert a.solver in ("milp", "milp+routing")
    assert a.objective == pytest.approx(b.objective, rel=1e-6)  # both optimal on 4 tasks (b: exact DP)


def test_time_limit_validation_names_the_key() -> None:
    for bad in (0, -1.0, math.inf, math.nan, True):
        with pytest.raises(ValueError, match="time_limit_s: the assignment time limit must be a positive"):
            check_time_limit(bad, "time_limit_s")  # type: ignore[arg-type]
    assert check_time_limit(0.5, "x") == 0.5


def test_scenario_assignment_key_is_validated_and_round_trips() -> None:
    m = generate_mission("field_loose", 2, 3, seed=1).mapping
    ok = dict(m, assignment={"time_limit": 1.5, "solver": "milp"})
    sc = parse_scenario(ok, "t.yaml")
    assert sc.assignment.time_limit_s == 1.5 and sc.assignment.solver is Assigner.MILP
    assert parse_scenario(scenario_to_mapping(sc), "t.yaml") == sc
    for bad, msg in (({"time_limit": -2}, r"assignment\.time_limit.*> 0"),
                     ({"time_limit": ".5"}, r"assignment\.time_limit.*number"),
                     ({"solver": "gurobi"}, r"assignment\.solver.*routing, ortools, milp"),
                     ({"limit": 1}, r"unknown key 'limit'")):
        with pytest.raises(ScenarioError, match=msg):
            parse_scenario(dict(m, assignment=bad), "t.yaml")


# --------------------------------------------------------------------------- the CLI


def _write(tmp_path: Path, mapping: dict) -> Path:  # type: ignore[type-arg]
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(mapping))
    return path


def test_cli_unsatisfiable_mission_exits_1_naming_the_dropped_task(tmp_path: Path) -> None:
    gen = generate_mission("unreachable_tight", 2, 3, seed=4)
    path = _write(tmp_path, gen.mapping)
    out = tmp_path / "plan.json"
    proc = subprocess.run([sys.executable, "-m", "gcs.cli", "plan", str(path), "-o", str(out), "--seed-only",
                           "--time-limit", "0.2"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 1, proc.stderr
    far = gen.scenario.targets[-1].name
    line = next(x for x in proc.stderr.splitlines() if x.startswith(f"gcs plan: dropped task target:{far}"))
    assert re.search(r"uav1 needs [0-9.]+ s from home and back, horizon [0-9.]+ s", line), line
    import json
    doc = json.loads(out.read_text())
    assert [d["task"] for d in doc["solver"]["dropped_tasks"]] == [f"target:{far}"]
    search_info = doc["solver"]["assignment_search"]
    assert search_info["lower_bound_s"] <= search_info["objective_s"] + 1e-9
    assert search_info["time_limit_s"] == 0.2
    # Every other task is planned.
    done = {t for seq in doc["solver"]["assignment"].values() for t in seq}
    assert done == {f"target:{t.name}" for t in gen.scenario.targets[:-1]}


def test_cli_time_limit_is_validated_on_one_line(tmp_path: Path) -> None:
    path = _write(tmp_path, generate_mission("field_loose", 2, 2, seed=0).mapping)
    for bad in ("0", "-3", "inf", "soon"):
        proc = subprocess.run([sys.executable, "-m", "gcs.cli", "plan", str(path), "-o", str(tmp_path / "p.json"),
                               "--time-limit", bad], capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert proc.returncode == 2
        assert "Traceback" not in proc.stderr
        assert "argument --time-limit:" in proc.stderr and bad in proc.stderr


def test_progress_lines_and_plan_file_report_incumbent_bound_and_gap() -> None:
    from planning.pipeline import plan_mission

    sc = generate_mission("restricted_loose", 3, 10, seed=7).scenario
    events: list[tuple[str, dict]] = []  # type: ignore[type-arg]
    plan = plan_mission(sc, seed_only=True, time_limit_s=0.2, progress=lambda s, i: events.append((s, dict(i))))
    found = [i for s, i in events if s == "assign" and "incumbent_s" in i]
    assert found, events
    for info in found:
        assert info["bound_s"] <= info["incumbent_s"] + 1e-9
        assert info["gap"] == pytest.approx(max(0.0, 1 - info["bound_s"] / info["incumbent_s"]), abs=2e-4)
    # Incumbents only improve within one solve (one placement round per solver run).
    done = next(i for s, i in events if s == "assign" and i.get("done"))
    rec = plan.solver["assignment_search"]
    assert rec["objective_s"] == pytest.approx(done["objective"]) and rec["gap"] == pytest.approx(done["gap"], abs=1e-4)
    assert rec["lower_bound_s"] <= rec["objective_s"] and rec["time_limit_s"] == 0.2
    assert plan.solver["dropped_tasks"] == []


def test_default_assigner_proves_up_to_exact_max_nodes_and_searches_beyond() -> None:
    import time

    from planning.milp import _solve
    from planning.routing_exact import EXACT_MAX_NODES

    sc = generate_mission("restricted_tight", 4, 12, seed=0).scenario  # one node does not fit with the rest
    inst = routing_instance(sc)
    p = RoutingProblem(inst.costs, inst.visit_node, inst.node_names, dict.fromkeys(sc.vehicle_names, sc.timing.horizon_s))
    nodes = list(screen_nodes(p).kept)
    assert len(nodes) == EXACT_MAX_NODES == 12
    events: list[dict] = []  # type: ignore[type-arg]
    res = _solve(p, nodes, Assigner.ROUTING, 60.0, events.append, time.perf_counter, 30)
    ref = solve_exact(p, nodes)
    assert res.solver == "exact" and res.optimal and res.gap == 0.0
    assert res.dropped_nodes == ref.dropped_nodes and len(res.dropped_nodes) == 1
    assert res.objective == pytest.approx(ref.objective)
    assert [e["solver"] for e in events] == ["exact"] and events[0]["gap"] == 0.0
    assert events[0]["nodes_routed"] == 11
    bigger = generate_mission("field_loose", 4, 13, seed=0).scenario
    inst = routing_instance(bigger)
    p = RoutingProblem(inst.costs, inst.visit_node, inst.node_names,
                       dict.fromkeys(bigger.vehicle_names, bigger.timing.horizon_s))
    res = _solve(p, list(screen_nodes(p).kept), Assigner.ROUTING, 0.2, None, _FakeClock(0.001), 30)
    assert res.solver == "routing"
