"""The task-assignment MILP against brute force, capabilities, subtours and infeasibility."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest

from planning.errors import InfeasibleError
from planning.milp import Objective, assign_tasks, routing_instance, solve_routing
from tests.milp_fixtures import scenario, target, vehicle


def _route_cost(c: np.ndarray, seq: tuple[int, ...]) -> float:
    full = (0, *[v + 1 for v in seq], 0)
    return float(sum(c[a, b] for a, b in zip(full[:-1], full[1:], strict=True))) if seq else 0.0


def brute_force(costs: dict[str, np.ndarray], visit_node: list[int], weight: float,
                objective: Objective = Objective.BALANCED, max_route: float | None = None) -> float:
    """Best objective over every assignment of nodes to vehicles, every order and every variant."""
    names = list(costs)
    n_nodes = max(visit_node) + 1
    variants = {g: [v for v, n in enumerate(visit_node) if n == g] for g in range(n_nodes)}
    best = np.inf
    for owner in itertools.product(range(len(names)), repeat=n_nodes):
        per_vehicle = []
        for d, name in enumerate(names):
            nodes = [g for g in range(n_nodes) if owner[g] == d]
            c = costs[name]
            best_d = np.inf
            for order in itertools.permutations(nodes):
                for choice in itertools.product(*[variants[g] for g in order]):
                    best_d = min(best_d, _route_cost(c, choice))
            per_vehicle.append(best_d)
        if not all(np.isfinite(per_vehicle)):
            continue
        if max_route is not None and max(per_vehicle) > max_route:
            continue
        tot = sum(per_vehicle)
        val = max(per_vehicle) + weight * tot if objective is Objective.BALANCED else tot
        best = min(best, val)
    return best


def _random_instance(seed: int, n_nodes: int = 4, n_veh: int = 2) -> tuple[dict[str, np.ndarray], list[int]]:
    rng = np.random.default_rng(seed)
    visit_node = list(range(n_nodes)) + [n_nodes - 1]  # the last node has two variants
    pts = rng.uniform(0, 10, (len(visit_node), 2))
    dwell = rng.uniform(0.5, 2.0, len(visit_node))
    costs = {}
    for d in range(n_veh):
        home = rng.uniform(0, 10, 2)
        allp = np.vstack([home, pts])
        speed = rng.uniform(0.5, 1.5)
        c = np.linalg.norm(allp[:, None] - allp[None], axis=2) / speed
        c[:, 1:] += dwell[None, :]
        if d == 0:
            c[:, 1] = np.inf  # vehicle 0 may not do node 0
        costs[f"uav{d}"] = c
    return costs, visit_node


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("objective", [Objective.BALANCED, Objective.TOTAL_TIME])
def test_milp_matches_brute_force(seed: int, objective: Objective) -> None:
    costs, visit_node = _random_instance(seed)
    names = [f"n{g}" for g in range(max(visit_node) + 1)]
    sol = solve_routing(costs, visit_node, names, objective=objective, total_time_weight=0.05)
    ref = brute_force(costs, visit_node, 0.05, objective)
    assert sol.objective == pytest.approx(ref, rel=1e-3)
    # Every node done exactly once, vehicle 0 never does node 0.
    done = [visit_node[v] for r in sol.routes.values() for v in r]
    assert sorted(done) == list(range(len(names)))
    assert all(visit_node[v] != 0 for v in sol.routes["uav0"])
    # The reported route costs are the routes' real costs.
    for name, r in sol.routes.items():
        assert sol.route_costs[name] == pytest.approx(_route_cost(costs[name], r))


def test_horizon_bound_matches_brute_force() -> None:
    costs, visit_node = _random_instance(7)
    names = [f"n{g}" for g in range(max(visit_node) + 1)]
    free = solve_routing(costs, visit_node, names, objective=Objective.TOTAL_TIME)
    bound = max(free.route_costs.values()) * 0.9
    try:
        sol = solve_routing(costs, visit_node, names, objective=Objective.TOTAL_TIME, max_route_s=bound)
    except InfeasibleError:
        assert not np.isfinite(brute_force(costs, visit_node, 0.0, Objective.TOTAL_TIME, bound))
        return
    assert max(sol.route_costs.values()) <= bound + 1e-6
    assert sol.objective == pytest.approx(brute_force(costs, visit_node, 0.0, Objective.TOTAL_TIME, bound), rel=1e-3)


def _two_clusters() -> tuple[dict[str, np.ndarray], list[int]]:
    # One vehicle at the origin, three nodes near it and three 50 m away: without
    # subtour cuts, the far triangle closes on itself and the tour skips the trip.
    pts = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [50, 50], [51, 50], [50, 51]], dtype=float)
    return {"uav": np.linalg.norm(pts[:, None] - pts[None], axis=2)}, list(range(6))


def test_subtours_are_cut_and_the_optimum_is_found() -> None:
    costs, visit_node = _two_clusters()
    names = [f"n{g}" for g in range(6)]
    sol = solve_routing(costs, visit_node, names, objective=Objective.TOTAL_TIME)
    assert sol.iterations >= 2  # the first solve had a detached subtour
    assert not sol.reconnected
    assert sorted(sol.routes["uav"]) == list(range(6))
    assert sol.objective == pytest.approx(brute_force(costs, visit_node, 0.0, Objective.TOTAL_TIME), rel=1e-3)


def test_leftover_subtours_are_reconnected_like_the_paper() -> None:
    costs, visit_node = _two_clusters()
    sol = solve_routing(costs, visit_node, [f"n{g}" for g in range(6)], objective=Objective.TOTAL_TIME,
                        max_iterations=1)
    assert sol.reconnected and sol.iterations == 1
    assert sorted(sol.routes["uav"]) == list(range(6))
    assert sol.route_costs["uav"] == pytest.approx(_route_cost(costs["uav"], sol.routes["uav"]))


def test_capabilities_are_honoured_on_a_scenario() -> None:
    uav1, uav2 = vehicle("uav1", (2, 2, 1), sysid=1), vehicle("uav2", (8, 2, 1), vmax=0.7, amax=0.7, sysid=2)
    targets = (
        target("A", (3, 4, 2), ("uav2",)),  # near uav1 but only uav2 may do it
        target("B", (7, 4, 2), ("uav1", "uav2")),
        target("C", (5, 6, 2), ("uav1",)),
    )
    sc = scenario((uav1, uav2), targets, horizon=30.0)
    a = assign_tasks(sc)
    assert "target:A" in a.sequences["uav2"]
    assert "target:C" in a.sequences["uav1"]
    done = sorted(t for seq in a.sequences.values() for t in seq)
    assert done == ["target:A", "target:B", "target:C"]
    inst = routing_instance(sc)
    for name, seq in a.sequences.items():
        assert a.route_times_s[name] <= sc.timing.horizon_s + 1e-9
        for task in seq:
            assert name in next(t.vehicles for t in sc.targets if f"target:{t.name}" == task)
    assert a.solve_time_s > 0 and a.subtour_iterations >= 1
    assert a.objective == pytest.approx(
        brute_force(dict(inst.costs), list(inst.visit_node), 0.05), rel=1e-3)


def test_balanced_objective_shares_the_work() -> None:
    uav1, uav2 = vehicle("uav1", (1, 1, 1), sysid=1), vehicle("uav2", (1.5, 1, 1), sysid=2)
    targets = tuple(target(f"T{k}", (2 + 2 * k, 5, 2), ("uav1", "uav2")) for k in range(4))
    sc = scenario((uav1, uav2), targets, horizon=60.0)
    balanced = assign_tasks(sc, objective=Objective.BALANCED)
    total = assign_tasks(sc, objective=Objective.TOTAL_TIME)
    assert balanced.makespan_s <= total.makespan_s + 1e-9
    assert all(balanced.sequences.values())  # both vehicles work


def test_task_out_of_reach_is_dropped_and_named_with_numbers() -> None:
    sc = scenario((vehicle("uav1", (1, 1, 1)),), (target("near", (2, 2, 2), ("uav1",)),
                                                  target("far", (18, 18, 12), ("uav1",))), horizon=8.0)
    a = assign_tasks(sc)
    assert a.sequences["uav1"] == ("target:near",)  # the rest is still planned
    assert [d.node for d in a.dropped] == ["target:far"]
    reason = a.dropped[0].reason
    # Per-axis limits: the x (and y) leg of 16.25 m (to the hold area, 0.25 m inside the box) at
    # 1 m/s and 1 m/s^2 takes 16.25 + 1 s each way, plus the 1 s dwell: 35.5 s (grid rounding adds < 1 s).
    m = re.search(r"uav1 needs ([0-9.]+) s from home and back, horizon ([0-9.]+) s", reason)
    assert m is not None, reason
    assert 35.5 - 0.05 <= float(m.group(1)) <= 35.5 + 1.0
    assert "horizon 8.0 s" in reason and a.dropped[0].alone
    assert a.route_times_s["uav1"] <= 8.0 + 1e-9


def test_jointly_infeasible_tasks_keep_the_most_then_the_shortest() -> None:
    # Each target alone fits, both together do not: one is done (the nearer, shorter mission), one dropped.
    sc = scenario((vehicle("uav1", (10, 10, 1)),), (target("a", (15, 10, 1), ("uav1",)),
                                                    target("b", (6, 10, 1), ("uav1",))), horizon=14.0)
    a = assign_tasks(sc)
    assert a.sequences["uav1"] == ("target:b",)
    assert [d.node for d in a.dropped] == ["target:a"] and not a.dropped[0].alone
    m = re.search(r"makes it ([0-9.]+) s, horizon ([0-9.]+) s", a.dropped[0].reason)
    assert m is not None and float(m.group(1)) > float(m.group(2)) == 14.0
