"""The vectorised exact DP (planning/routing_exact.py) against brute force on generated missions.

Brute force: every owner per node, every order, every variant (tests/test_milp.py), over the
node subsets from the largest down when not every node fits. The missions come from
tests/mission_families.py (capability restrictions, blade nodes with two side orders, loose
and tight horizons).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from planning.milp import _restrict, routing_instance
from planning.routing import Objective, RoutingProblem, screen_nodes
from planning.routing_exact import _size_groups, _split, solve_exact
from tests.mission_families import generate_mission
from tests.test_milp import brute_force


def _mission_problem(family: str, n_vehicles: int, n_tasks: int, seed: int,
                     objective: Objective = Objective.BALANCED) -> tuple[RoutingProblem, list[int]]:
    sc = generate_mission(family, n_vehicles, n_tasks, seed).scenario
    inst = routing_instance(sc)
    p = RoutingProblem(inst.costs, inst.visit_node, inst.node_names,
                       dict.fromkeys(sc.vehicle_names, sc.timing.horizon_s), objective)
    return p, list(screen_nodes(p).kept)


def _most_nodes_then_best(p: RoutingProblem, nodes: list[int]) -> tuple[int, float]:
    """(number of nodes done, best objective) by brute force: the largest subset that fits, its optimum."""
    horizon = max(p.limits_s.values())
    for k in range(len(nodes), 0, -1):
        values = []
        for subset in itertools.combinations(nodes, k):
            sub = _restrict(p, subset)
            values.append(brute_force(dict(sub.costs), list(sub.visit_node), p.total_time_weight, p.objective,
                                      max_route=horizon))
        if any(math.isfinite(v) for v in values):
            return k, min(values)
    return 0, 0.0


def _check_routes(p: RoutingProblem, result) -> None:  # type: ignore[no-untyped-def]
    """Every route within its limit, only visits the vehicle may fly, each node at most once."""
    seen = []
    for d, route in result.routes.items():
        cost = p.route_cost(d, route)
        assert math.isfinite(cost), f"{d} flies an edge it may not"
        assert cost <= p.limits_s[d] + 1e-9
        assert cost == pytest.approx(result.route_costs[d])
        seen += [p.visit_node[v] for v in route]
    assert len(seen) == len(set(seen))


@pytest.mark.parametrize(("family", "seed"), [
    ("field_loose", 0), ("restricted_loose", 1), ("restricted_tight", 2), ("turbine_loose", 3),
    ("turbine_tight", 4), ("unreachable_tight", 5), ("restricted_tight", 6), ("field_tight", 7),
])
def test_exact_equals_brute_force_on_generated_missions(family: str, seed: int) -> None:
    p, nodes = _mission_problem(family, 3, 5, seed)
    ex = solve_exact(p, nodes)
    k, best = _most_nodes_then_best(p, nodes)
    assert ex.optimal and ex.status == "optimal"
    assert len(nodes) - len(ex.dropped_nodes) == k
    assert ex.objective == pytest.approx(best, rel=1e-9)
    _check_routes(p, ex)


@pytest.mark.parametrize(("family", "seed", "share"), [
    ("field_loose", 2, 0.8), ("restricted_loose", 3, 0.7), ("turbine_loose", 1, 0.75), ("field_tight", 4, 0.6),
])
def test_exact_keeps_every_route_within_a_binding_limit(family: str, seed: int, share: float) -> None:
    free, nodes = _mission_problem(family, 3, 5, seed)
    makespan = max(solve_exact(free, nodes).route_costs.values())
    p = replace(free, limits_s=dict.fromkeys(free.vehicles, share * makespan))
    ex = solve_exact(p, nodes)
    k, best = _most_nodes_then_best(p, nodes)
    assert len(nodes) - len(ex.dropped_nodes) == k
    assert ex.objective == pytest.approx(best, rel=1e-9)
    _check_routes(p, ex)


@pytest.mark.parametrize("seed", range(3))
def test_exact_total_time_objective_equals_brute_force(seed: int) -> None:
    p, nodes = _mission_problem("restricted_loose", 2, 5, seed, Objective.TOTAL_TIME)
    ex = solve_exact(p, nodes)
    assert ex.objective == pytest.approx(_most_nodes_then_best(p, nodes)[1], rel=1e-9)


@pytest.mark.parametrize(("family", "seed"), [("field_loose", 1), ("restricted_loose", 0), ("turbine_loose", 2)])
def test_cap_bisection_finds_the_minimum_over_every_makespan_cap(family: str, seed: int) -> None:
    # The definition: min over every route-cost value M of M + w h_M(all nodes), h from the split.
    p, nodes = _mission_problem(family, 4, 9, seed)
    ex = solve_exact(p, nodes)
    assert not ex.dropped_nodes
    from planning.routing_exact import _route_tables

    cost = _route_tables(p, nodes).cost
    full = np.asarray([cost.shape[1] - 1])
    every = [float(cap) + 0.05 * float(_split(cost, float(cap), full).stages[-1][full[0]])
             for cap in np.unique(np.round(cost[np.isfinite(cost)], 9))]
    assert ex.objective == pytest.approx(min(every), rel=1e-12)
    _check_routes(p, ex)


def test_out_of_time_returns_a_feasible_answer_with_a_valid_bound() -> None:
    p, nodes = _mission_problem("restricted_loose", 4, 10, 1)
    proven = solve_exact(p, nodes)
    rushed = solve_exact(p, nodes, time_left=lambda: 0.0)
    _check_routes(p, rushed)
    assert len(rushed.dropped_nodes) == len(proven.dropped_nodes)
    assert rushed.lower_bound <= proven.objective + 1e-9 <= rushed.objective + 1e-9
    if rushed.objective > proven.objective + 1e-9:
        assert not rushed.optimal and rushed.status == "time_limit" and rushed.gap > 0


@pytest.mark.parametrize("n", [0, 1, 4, 7])
def test_size_groups_hold_every_set_subset_pair_once(n: int) -> None:
    groups = _size_groups(n)
    pairs = {(int(s), int(sub)) for g in groups for s, row in zip(g.sets, g.subsets, strict=True) for sub in row}
    assert len(pairs) == 3 ** n == sum(g.subsets.size for g in groups)
    for g in groups:
        assert np.all((g.rest | g.subsets) == g.sets[:, None]) and np.all((g.rest & g.subsets) == 0)


@pytest.mark.parametrize("seed", range(4))
def test_polish_re_splitting_three_routes_reaches_the_optimum_of_a_three_vehicle_fleet(seed: int) -> None:
    # The longest route with both others is one group: its exact re-split is the fleet's optimum.
    from planning.routing_search import _Model, _polish_groups, _start_state, construct

    p, nodes = _mission_problem("restricted_loose", 3, 8, seed)
    start = construct(p, nodes)
    m = _Model(p, nodes)
    state = _start_state(m, start.routes)
    _polish_groups(m, state, lambda: math.inf)
    assert m.value(state.costs) == pytest.approx(solve_exact(p, nodes).objective, rel=1e-9)
    assert all(c <= p.limits_s[d] + 1e-9 for d, c in zip(m.names, state.costs, strict=True))
