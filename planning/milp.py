"""Task assignment: the MILP (4) of section 4.2, in cvxpy, solved by HiGHS.

The graph (the paper's G = (V, E, W, D)): one depot per vehicle (its home),
one node per pylon target and one node per blade (all its sides, done in a
row by one vehicle; see :mod:`planning.visits`). Nodes are fully connected
to each other and to every depot; depots are not connected to each other.
Each vehicle has its own edge weights, because its limits differ: ``w[i, j | d]``
is vehicle d's grid-snapped flight time between the nearest points of the
hold areas of nodes i and j (around the obstacles) plus the time it spends
doing node j (see :mod:`planning.visits`: a task is done anywhere inside its
shrunk box, so the true leg depends on the neighbours; the weights are
estimates). A blade node comes in two variants (side order) of which exactly
one is used.

Binary ``z[i, j | d]`` selects edges. Constraints, as in (4b)-(4e):

* (4b) flow conservation at every node, per vehicle;
* (4c) every node is entered exactly once by the whole fleet (the paper
  writes ``>= 1``; with positive weights an optimum never visits twice, and
  exactly-once is what the seed needs);
* (4d)/(4e) each vehicle leaves and re-enters its own depot once (a "stay
  home" self-loop lets a vehicle without work stay);
* each vehicle's route time is at most the horizon T_N (so the seed fits);
  a vehicle may only use nodes it is capable of (``vehicles`` lists).

Objective: the paper minimises the fleet's total flight time (4a) and says
it "included the mission time ... to distribute it equally among fleet
members". We minimise ``makespan + total_time_weight * total time``
(:attr:`Objective.BALANCED`, default), or the paper's plain total
(:attr:`Objective.TOTAL_TIME`).

Subtours: the paper drops subtour elimination and reconnects disconnected
subtours afterwards. We do better at little cost: 2-cycles are cut up front,
then solve -> find subtours -> add a cut ``sum z(S) <= |S| - 1`` per subtour
for every vehicle -> re-solve (lazy constraints), up to ``max_iterations``;
if subtours remain after that, they are spliced into their vehicle's route
at the cheapest place (the paper's reconnection).

Placement (:func:`assign_tasks`): after each solve the hold points of every
route are placed for that route (:meth:`planning.visits.FlightModel.place`)
and its true minimum duration computed; a vehicle whose true route overruns
T_N gets its route bound lowered by the overrun and the MILP is solved again.

The problem is built from sparse matrices stacked into three constraint
blocks, so cvxpy's canonicalisation stays in the milliseconds. It is solved
by HiGHS through SciPy (see :func:`_solver_args` for why not cvxpy's highspy
interface).
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from types import MappingProxyType
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from planning.errors import InfeasibleError
from planning.routing import (
    DroppedNode,
    Objective,
    RouteResult,
    RoutingProblem,
    RoutingProgress,
    cheapest_insertion,
    lower_bound,
    screen_nodes,
    solve_ortools,
)
from planning.routing_exact import EXACT_MAX_NODES, solve_exact
from planning.routing_search import search
from planning.scenario import AssignmentSolver, Scenario
from planning.visits import BladeNodes, FlightModel, Vec3, Visit, can_do

_TOL = 1e-6


@dataclass(frozen=True)
class RoutingSolution:
    """Solution of :func:`solve_routing`.

    Attributes:
        routes: vehicle -> visit indices (0-based, i.e. matrix row - 1) in flying order.
        route_costs: vehicle -> route cost [s] (depot to depot).
        objective: the MILP objective value [s] (after reconnection: recomputed).
        solve_time_s: the solver's time, summed over iterations [s] (see :func:`_solver_time`).
        iterations: number of MILP solves (1 = no subtour appeared).
        reconnected: whether leftover subtours were spliced in afterwards.
        proven: whether HiGHS proved the last solve optimal (within ``mip_rel_gap``), i.e. it
            did not stop at the time limit.
    """

    routes: Mapping[str, tuple[int, ...]]
    route_costs: Mapping[str, float]
    objective: float
    solve_time_s: float
    iterations: int
    reconnected: bool
    proven: bool = True


def solve_routing(
    costs: Mapping[str, np.ndarray],
    visit_node: Sequence[int],
    node_names: Sequence[str],
    *,
    max_route_s: float | None = None,
    route_limits_s: Mapping[str, float] | None = None,
    objective: Objective = Objective.BALANCED,
    total_time_weight: float = 0.05,
    max_iterations: int = 30,
    mip_rel_gap: float = 1e-4,
    time_limit_s: float | None = None,
) -> RoutingSolution:
    """Solve the multi-vehicle routing MILP on explicit edge costs.

    Args:
        costs: vehicle -> (1+V, 1+V) matrix [s]; index 0 is the vehicle's
            depot, index v+1 is visit v. ``cost[i, j]`` is the time to go from
            i to j *and do j*. ``inf`` marks an edge the vehicle may not use
            (capability). The diagonal is ignored.
        visit_node: node index of every visit (visits of one node are
            alternative variants; exactly one is done).
        node_names: name of every node (for error messages).
        max_route_s: upper bound on every vehicle's route cost [s] (the horizon), or None.
        route_limits_s: tighter per-vehicle bounds [s] (vehicles not named: ``max_route_s`` only).
        objective: what to minimise.
        total_time_weight: weight of the total time next to the makespan (BALANCED).
        max_iterations: MILP solves before falling back to reconnection.
        mip_rel_gap: HiGHS's relative optimality gap of each solve.
        time_limit_s: HiGHS's time limit over all solves (subtour rounds) [s]
            (None: none); when it runs out, subtours left are reconnected. A
            solve stopped by it without a solution raises InfeasibleError
            saying so (SciPy's HiGHS interface takes no starting incumbent).

    Raises:
        InfeasibleError: a node no vehicle can do (within ``max_route_s``),
            or no assignment fits every route within ``max_route_s``.
    """
    vehicles = list(costs)
    visit_node_arr = np.asarray(visit_node, dtype=int)
    _check_each_node_doable(costs, visit_node_arr, node_names, max_route_s)
    arcs = _arcs(costs, visit_node_arr)
    model = _MilpModel.build(arcs, visit_node_arr, len(node_names), len(vehicles),
                             _route_limits(vehicles, max_route_s, route_limits_s), objective, total_time_weight)
    cuts = _solve_with_subtour_cuts(model, arcs, vehicles, visit_node_arr, mip_rel_gap, max_iterations,
                                    time_limit_s, max_route_s)
    routes, reconnected = _reconnect(costs, cuts)
    route_costs = {name: _route_cost(np.asarray(costs[name], dtype=float), routes[name]) for name in vehicles}
    obj = cuts.objective
    if reconnected:
        span, tot = max(route_costs.values()), sum(route_costs.values())
        obj = span + total_time_weight * tot if objective is Objective.BALANCED else tot
        _check_reconnected_limits(vehicles, route_costs, model.limits)
    return RoutingSolution(MappingProxyType({k: tuple(v - 1 for v in r) for k, r in routes.items()}),
                           MappingProxyType(route_costs), obj, cuts.solve_time_s, cuts.iterations, reconnected,
                           cuts.proven)


def _reconnect(costs: Mapping[str, np.ndarray], cuts: _CutRounds) -> tuple[dict[str, list[int]], bool]:
    """Each vehicle's route with its leftover subtours spliced in (the paper's reconnection); whether any was."""
    routes = {name: list(r) for name, r in cuts.routes.items()}
    reconnected = False
    for name, subs in cuts.cycles.items():
        for cyc in subs:
            routes[name] = _splice(np.asarray(costs[name], dtype=float), routes[name], cyc)
            reconnected = True
    return routes, reconnected


@dataclass(frozen=True)
class _Arcs:
    """The MILP's arcs (private): vehicle, from and to matrix index, cost [s]; (d, 0, 0) is "stay home"."""

    d: np.ndarray
    i: np.ndarray
    j: np.ndarray
    cost: np.ndarray


def _arcs(costs: Mapping[str, np.ndarray], visit_node: np.ndarray) -> _Arcs:
    """Every arc with a finite cost (never between two variants of one node), per vehicle."""
    n_visits = visit_node.shape[0]
    arc_d, arc_i, arc_j, arc_c = [], [], [], []
    same = visit_node[:, None] == visit_node[None, :]
    for d, name in enumerate(costs):
        c = np.asarray(costs[name], dtype=float)
        if c.shape != (n_visits + 1, n_visits + 1):
            raise ValueError(f"costs[{name!r}] must be {(n_visits + 1,) * 2}, got {c.shape}")
        ok = np.isfinite(c)
        ok[1:, 1:] &= ~same  # variants of one node never follow each other
        np.fill_diagonal(ok, False)
        ok[0, 0] = True
        ii, jj = np.nonzero(ok)
        arc_d.append(np.full(ii.shape, d))
        arc_i.append(ii)
        arc_j.append(jj)
        arc_c.append(np.where((ii == 0) & (jj == 0), 0.0, c[ii, jj]))
    return _Arcs(np.concatenate(arc_d), np.concatenate(arc_i), np.concatenate(arc_j), np.concatenate(arc_c))


@dataclass(frozen=True)
class _MilpModel:
    """The MILP (4) without subtour cuts (private): variables, stacked constraint blocks, objective.

    Attributes:
        node_i, node_j: per arc the node at each end (0 where the end is a depot); ``inner``: both are nodes.
        limits: per vehicle the route bound [s] (None: no vehicle has one).
    """

    z: cp.Variable
    base: tuple[cp.Constraint, ...]
    ub_blocks: tuple[sp.csr_matrix, ...]
    ub_rhs: tuple[np.ndarray, ...]
    goal: cp.Expression
    inner: np.ndarray
    node_i: np.ndarray
    node_j: np.ndarray
    limits: np.ndarray | None

    @staticmethod
    def build(arcs: _Arcs, visit_node: np.ndarray, n_nodes: int, n_veh: int, limits: np.ndarray | None,
              objective: Objective, total_time_weight: float) -> _MilpModel:
        """(4b)-(4e), the route bounds, 2-cycle cuts and the objective, in few stacked blocks
        (cvxpy's canonicalisation time grows with the number of constraint objects)."""
        n_visits = visit_node.shape[0]
        n_arcs = arcs.d.shape[0]
        cols = np.arange(n_arcs)

        def rows(selector: np.ndarray, row_of: np.ndarray, n_rows: int,
                 vals: np.ndarray | float = 1.0) -> sp.csr_matrix:
            v = np.broadcast_to(np.asarray(vals, dtype=float), selector.shape)[selector]
            return sp.csr_matrix((v, (row_of[selector], cols[selector])), shape=(n_rows, n_arcs))

        dep_out = rows(arcs.i == 0, arcs.d, n_veh)  # (4d)/(4e): leave and re-enter the own depot once
        dep_in = rows(arcs.j == 0, arcs.d, n_veh)
        flow = (rows(arcs.j > 0, arcs.d * n_visits + (arcs.j - 1), n_veh * n_visits)  # (4b): in == out
                - rows(arcs.i > 0, arcs.d * n_visits + (arcs.i - 1), n_veh * n_visits))
        enters = arcs.j > 0  # (4c): each node entered exactly once over its variants and vehicles
        once = rows(enters, np.where(enters, visit_node[np.maximum(arcs.j - 1, 0)], 0), n_nodes)
        route = rows(np.ones(n_arcs, dtype=bool), arcs.d, n_veh, arcs.cost)
        inner = (arcs.i > 0) & (arcs.j > 0)
        node_i = np.where(inner, visit_node[np.maximum(arcs.i - 1, 0)], 0)
        node_j = np.where(inner, visit_node[np.maximum(arcs.j - 1, 0)], 0)
        lo_n, hi_n = np.minimum(node_i, node_j), np.maximum(node_i, node_j)
        two_cycle = rows(inner & (lo_n != hi_n), lo_n * n_nodes + hi_n, n_nodes * n_nodes)
        two_cycle = two_cycle[np.asarray(two_cycle.getnnz(axis=1) > 0).ravel()]
        z = cp.Variable(n_arcs, boolean=True)
        makespan = cp.Variable(nonneg=True)
        a_eq = sp.vstack([dep_out, dep_in, flow, once]).tocsr()
        b_eq = np.concatenate([np.ones(n_veh), np.ones(n_veh), np.zeros(n_veh * n_visits), np.ones(n_nodes)])
        blocks = [(two_cycle, np.ones(two_cycle.shape[0]))] if two_cycle.shape[0] else []
        if limits is not None:
            blocks.append((route, limits))
        total = arcs.cost @ z
        goal = (makespan + total_time_weight * total) if objective is Objective.BALANCED else total
        return _MilpModel(z, (a_eq @ z == b_eq, route @ z <= makespan), tuple(b for b, _ in blocks),
                          tuple(r for _, r in blocks), goal, inner, node_i, node_j, limits)


@dataclass(frozen=True)
class _CutRounds:
    """The result of the subtour-cut rounds (private): routes and cycles in matrix indices."""

    routes: dict[str, list[int]]
    cycles: dict[str, list[list[int]]]
    objective: float
    solve_time_s: float
    iterations: int
    proven: bool


def _solve_with_subtour_cuts(model: _MilpModel, arcs: _Arcs, vehicles: Sequence[str], visit_node: np.ndarray,
                             mip_rel_gap: float, max_iterations: int, time_limit_s: float | None,
                             max_route_s: float | None) -> _CutRounds:
    """Solve, find subtours, cut them for every vehicle, re-solve; until none, ``max_iterations`` or the time.

    Raises:
        InfeasibleError: a solve found no assignment (infeasible, or out of time), saying which.
    """
    cut_rows: list[np.ndarray] = []
    cut_rhs: list[float] = []
    solve_time = 0.0
    iterations = 0
    while True:
        iterations += 1
        cons = list(model.base)
        blocks = list(model.ub_blocks) + ([sp.csr_matrix(np.vstack(cut_rows))] if cut_rows else [])
        if blocks:
            rhs = np.concatenate(list(model.ub_rhs) + ([np.asarray(cut_rhs)] if cut_rows else []))
            cons.append(sp.vstack(blocks).tocsr() @ model.z <= rhs)
        prob = cp.Problem(cp.Minimize(model.goal), cons)
        left = None if time_limit_s is None else max(0.05, time_limit_s - solve_time)
        _solve_milp(prob, mip_rel_gap, left, time_limit_s)
        solve_time += _solver_time(prob)
        if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or model.z.value is None:
            raise _no_assignment(prob.status, vehicles, max_route_s, time_limit_s, solve_time)
        chosen = np.nonzero(model.z.value > 0.5)[0]
        routes, cycles = _decompose(vehicles, arcs.d[chosen], arcs.i[chosen], arcs.j[chosen])
        out_of_time = time_limit_s is not None and solve_time >= time_limit_s
        if not any(cycles.values()) or iterations >= max_iterations or out_of_time:
            return _CutRounds(routes, cycles, float(prob.value), solve_time, iterations, prob.status == cp.OPTIMAL)
        for subs in cycles.values():
            for cyc in subs:
                group = list({int(visit_node[v - 1]) for v in cyc})
                in_s = model.inner & np.isin(model.node_i, group) & np.isin(model.node_j, group)
                cut_rows.append(in_s.astype(float))
                cut_rhs.append(len(group) - 1.0)


def _solve_milp(prob: cp.Problem, mip_rel_gap: float, left_s: float | None, time_limit_s: float | None) -> None:
    """One HiGHS solve of ``prob`` (see :func:`_solver_args`).

    Raises:
        InfeasibleError: SciPy reported "time limit, no solution" (cvxpy raises for it).
    """
    with warnings.catch_warnings():
        # A solve stopped by the time limit comes back "inaccurate" with its incumbent: expected here.
        warnings.simplefilter("ignore", UserWarning)
        try:
            prob.solve(**_solver_args(mip_rel_gap, left_s))
        except cp.SolverError:
            raise InfeasibleError(f"task assignment: the MILP found no assignment within its time limit "
                                  f"of {time_limit_s} s") from None


def _no_assignment(status: str, vehicles: Sequence[str], max_route_s: float | None, time_limit_s: float | None,
                   solve_time_s: float) -> InfeasibleError:
    """The error for a solve without an assignment: out of time, or no assignment fits."""
    if time_limit_s is not None and solve_time_s >= 0.9 * time_limit_s:
        return InfeasibleError(f"task assignment: the MILP found no assignment within its time limit "
                               f"of {time_limit_s:g} s (status {status})")
    limit = "" if max_route_s is None else f" within {max_route_s:.2f} s per vehicle"
    return InfeasibleError(
        f"task assignment: no assignment of all tasks to {', '.join(vehicles)} fits{limit} "
        f"(MILP status {status}); lengthen the horizon or allow more vehicles per task"
    )


def _check_reconnected_limits(vehicles: Sequence[str], route_costs: Mapping[str, float],
                              limits: np.ndarray | None) -> None:
    """Raise InfeasibleError when reconnecting subtours pushed a route over its bound."""
    if limits is None:
        return
    for name, lim in zip(vehicles, limits, strict=True):
        if route_costs[name] > lim + _TOL:
            raise InfeasibleError(
                f"task assignment: reconnecting subtours made {name}'s route {route_costs[name]:.2f} s "
                f"long, over {lim:.2f} s"
            )


def _solver_args(mip_rel_gap: float, time_limit_s: float | None = None) -> dict[str, Any]:
    """cvxpy solve arguments: HiGHS's MILP solver, through SciPy's build of it.

    Why not ``solver=cp.HIGHS``? highspy prints a two-line banner to C-level
    stdout from inside ``highspy.Highs()`` (the constructor registers its
    callbacks, which logs the header) the first time a process creates one,
    before cvxpy can pass ``output_flag``/``log_to_console``; no option or
    environment variable prevents it. ``scipy.optimize.milp`` runs the same
    HiGHS branch-and-cut with output off from the start.
    """
    options: dict[str, Any] = {"method": "highs", "disp": False, "mip_rel_gap": mip_rel_gap}
    if time_limit_s is not None:
        options["time_limit"] = float(time_limit_s)
    return {"solver": cp.SCIPY, "ignore_dpp": True, "scipy_options": options}


def _solver_time(prob: cp.Problem) -> float:
    """The solver's time [s] as cvxpy measured it (SciPy reports none itself: the call, with its interface)."""
    stats = prob.solver_stats
    if stats is not None and stats.solve_time is not None:
        return float(stats.solve_time)
    measured = getattr(prob, "_solve_time", None)
    return float(measured) if measured is not None else 0.0


def _route_limits(
    vehicles: Sequence[str], max_route_s: float | None, route_limits_s: Mapping[str, float] | None
) -> np.ndarray | None:
    """Each vehicle's route bound [s] (inf: none), or None when no vehicle has one."""
    out = np.full(len(vehicles), np.inf if max_route_s is None else float(max_route_s))
    for k, name in enumerate(vehicles):
        if route_limits_s is not None and name in route_limits_s:
            out[k] = min(out[k], float(route_limits_s[name]))
    if not np.any(np.isfinite(out)):
        return None
    return np.where(np.isfinite(out), out, 1e9)


def _check_each_node_doable(
    costs: Mapping[str, np.ndarray], visit_node: np.ndarray, node_names: Sequence[str], max_route_s: float | None
) -> None:
    """Name the first node no vehicle can do alone from its depot (within the horizon)."""
    for g, name in enumerate(node_names):
        visits = np.nonzero(visit_node == g)[0] + 1
        best = np.inf
        capable = False
        for c in costs.values():
            c = np.asarray(c, dtype=float)
            there_back = c[0, visits] + c[visits, 0]
            if np.any(np.isfinite(there_back)):
                capable = True
                best = min(best, float(np.min(there_back)))
        if not capable:
            raise InfeasibleError(f"task {name}: no vehicle is allowed to do it (check its 'vehicles' list)")
        if max_route_s is not None and best > max_route_s + _TOL:
            raise InfeasibleError(
                f"task {name}: even alone, the fastest capable vehicle needs {best:.2f} s from home and back, "
                f"over the horizon of {max_route_s:.2f} s"
            )


def _decompose(
    vehicles: Sequence[str], d: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[dict[str, list[int]], dict[str, list[list[int]]]]:
    """Split chosen arcs into each vehicle's depot route (matrix indices) and its detached cycles."""
    routes: dict[str, list[int]] = {}
    cycles: dict[str, list[list[int]]] = {}
    for k, name in enumerate(vehicles):
        sel = d == k
        succ = {int(a): int(b) for a, b in zip(i[sel], j[sel], strict=True)}
        tour: list[int] = []
        node = succ.get(0, 0)
        while node != 0:
            tour.append(node)
            node = succ[node]
        seen = set(tour) | {0}
        subs: list[list[int]] = []
        for start in sorted(succ):
            if start in seen:
                continue
            cyc = [start]
            seen.add(start)
            node = succ[start]
            while node != start:
                cyc.append(node)
                seen.add(node)
                node = succ[node]
            subs.append(cyc)
        routes[name] = tour
        cycles[name] = subs
    return routes, cycles


def _route_cost(c: np.ndarray, tour: Sequence[int]) -> float:
    seq = [0, *tour, 0]
    return float(sum(c[a, b] for a, b in zip(seq[:-1], seq[1:], strict=True))) if tour else 0.0


def _splice(c: np.ndarray, tour: list[int], cycle: list[int]) -> list[int]:
    """Insert a detached cycle into the tour where it costs least (any rotation, any gap)."""
    best: tuple[float, list[int]] | None = None
    for r in range(len(cycle)):
        rot = cycle[r:] + cycle[:r]
        for pos in range(len(tour) + 1):
            cand = tour[:pos] + rot + tour[pos:]
            cost = _route_cost(c, cand)
            if best is None or cost < best[0]:
                best = (cost, cand)
    assert best is not None
    return best[1]


# --------------------------------------------------------------------------- scenario level


@dataclass(frozen=True)
class Assignment:
    """Who does which task, in which order (the MILP's answer).

    Attributes:
        sequences: vehicle -> ordered task names (``target:T1``, ``blade:blade1_front``, ...).
        visits: vehicle -> the visits (nodes with their chosen variant) in
            flying order, with every hold point placed for that route
            (:meth:`planning.visits.FlightModel.place`).
        route_times_s: vehicle -> minimum route duration home to home [s] at
            those hold points (grid-snapped rest-to-rest flights plus the
            minimum task times): exactly the seed's minimum duration.
        objective: MILP objective [s] (on the MILP's edge estimates).
        solve_time_s: solver time summed over all solves [s].
        subtour_iterations: number of solves (MILP solves with subtour cuts, or routing solves).
        reconnected: whether leftover subtours were spliced in (paper's fallback).
        lower_bound_s: a valid lower bound on ``objective`` for the tasks done [s]
            (see :func:`planning.routing.lower_bound`; equal to it when proven optimal).
        optimal: whether ``objective`` is proven optimal (for the tasks done, on the edge estimates).
        solver: who found the routes: "exact", "routing" (the search), "ortools", "milp" (or
            "milp+routing" when the MILP had nothing better in time and the search's answer was kept).
        time_limit_s: the time limit the solver ran under [s].
        dropped: tasks left out, each with the reason in numbers (empty: every task is done).
    """

    sequences: Mapping[str, tuple[str, ...]]
    visits: Mapping[str, tuple[Visit, ...]]
    route_times_s: Mapping[str, float]
    objective: float
    solve_time_s: float
    subtour_iterations: int
    reconnected: bool = False
    lower_bound_s: float = 0.0
    optimal: bool = False
    solver: str = "milp"
    time_limit_s: float = math.inf
    dropped: tuple[DroppedNode, ...] = ()

    @property
    def gap(self) -> float:
        """Relative optimality gap (objective - lower bound) / objective; 0 when proven optimal."""
        if self.optimal or self.objective <= 0:
            return 0.0
        return max(0.0, (self.objective - self.lower_bound_s) / self.objective)

    @property
    def makespan_s(self) -> float:
        """The longest route [s]."""
        return max(self.route_times_s.values(), default=0.0)


@dataclass(frozen=True)
class RoutingInstance:
    """The explicit MILP data of a scenario (for the seed, tests and diagnostics).

    Attributes:
        visits: every visit variant (hold points not yet placed).
        node_names: every node, in order; ``visit_node[v]`` indexes it.
        visit_node: node index of each visit.
        costs: vehicle -> (1+V, 1+V) edge costs [s] (see :func:`solve_routing`):
            the grid-snapped flight between the fastest pair of points of the
            two hold areas, plus the destination's minimum task time.
    """

    visits: tuple[Visit, ...]
    node_names: tuple[str, ...]
    visit_node: tuple[int, ...]
    costs: Mapping[str, np.ndarray]


def routing_instance(
    scenario: Scenario, model: FlightModel | None = None, blade_nodes: BladeNodes = BladeNodes.PER_BLADE
) -> RoutingInstance:
    """Build the graph and each vehicle's edge costs from the scenario.

    The hold point of a task depends on its neighbours in the route, so the
    edge costs are estimates: the fastest flight between the two hold areas
    (:meth:`FlightModel.link`). They never exceed the cost of the same leg
    once the points are placed, up to obstacles and grid rounding.
    """
    model = model or FlightModel(scenario)
    visits = model.visits(blade_nodes)
    node_names = tuple(dict.fromkeys(v.node for v in visits))
    index = {n: k for k, n in enumerate(node_names)}
    visit_node = tuple(index[v.node] for v in visits)
    dt = scenario.timing.dt_s
    costs: dict[str, np.ndarray] = {}
    n = len(visits)
    for veh in scenario.vehicles:
        c = np.full((n + 1, n + 1), np.inf)
        able = [can_do(v, veh) for v in visits]
        do = [model.estimate_visit_steps(v, veh) if ok else 0 for v, ok in zip(visits, able, strict=True)]
        home = veh.home_enu_m
        # Only the pairs this vehicle may fly (both ends allowed, not two variants of one node),
        # timed all at once; the path geometry is shared with the other vehicles (router cache).
        cells: list[tuple[int, int]] = []
        links: list[tuple[Vec3, Vec3]] = []
        for a in range(n + 1):
            if a > 0 and not able[a - 1]:
                continue
            src = home if a == 0 else model.exit(visits[a - 1])
            for b in range(n + 1):
                if a == b or (b > 0 and not able[b - 1]):
                    continue
                if a > 0 and b > 0 and visit_node[a - 1] == visit_node[b - 1]:
                    continue
                dst = home if b == 0 else model.entry(visits[b - 1])
                cells.append((a, b))
                links.append(model.link(src, dst, veh))
        if cells:
            steps = model.flight_steps_many(links, veh)
            rows, cols = np.asarray(cells).T
            do_b = np.asarray([0, *do], dtype=float)[cols]
            c[rows, cols] = (steps + do_b) * dt
        costs[veh.name] = c
    return RoutingInstance(visits, node_names, visit_node, MappingProxyType(costs))


#: Re-solves with tightened per-vehicle bounds when placed routes overrun the horizon.
MAX_PLACEMENT_ROUNDS = 6


#: The assignment solvers (an alias: the enum lives with the scenario, whose ``assignment.solver`` key names it).
Assigner = AssignmentSolver


#: With the MILP assigner: share of the time limit for the search's incumbent (the MILP gets the rest).
MILP_INCUMBENT_SHARE = 0.2

#: Default assignment time limit: this many seconds per node and vehicle ...
DEFAULT_TIME_PER_NODE_VEHICLE_S = 0.008
#: ... but at least / at most this long [s].
DEFAULT_TIME_LIMIT_RANGE_S = (0.3, 8.0)


def default_time_limit_s(n_nodes: int, n_vehicles: int) -> float:
    """The default assignment time limit [s]: 8 ms per node and vehicle, within 0.3..8 s."""
    lo, hi = DEFAULT_TIME_LIMIT_RANGE_S
    return float(min(hi, max(lo, DEFAULT_TIME_PER_NODE_VEHICLE_S * n_nodes * n_vehicles)))


def check_time_limit(value: float, key: str) -> float:
    """``value`` if it is a positive finite number of seconds, else ValueError naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{key}: the assignment time limit must be a positive, finite number of seconds, "
                         f"got {value!r}")
    return float(value)


def _solve(problem: RoutingProblem, nodes: Sequence[int], assigner: Assigner, time_limit_s: float,
           progress: RoutingProgress | None, clock: Callable[[], float], max_iterations: int) -> RouteResult:
    """One routing solve of ``nodes`` under ``problem``'s limits with the chosen solver, within ``time_limit_s``.

    ROUTING: the exact DP up to :data:`EXACT_MAX_NODES` nodes (proven optimal
    unless the time runs out first), else the search. The bound and every
    solver share the one time limit, read from ``clock``.
    """
    t0 = clock()

    def time_left() -> float:
        return time_limit_s - (clock() - t0)

    if assigner is Assigner.ROUTING and len(nodes) <= EXACT_MAX_NODES:
        exact = solve_exact(problem, nodes, time_left=time_left)
        if progress is not None:
            progress({"solver": "exact", "incumbent_s": round(exact.objective, 3),
                      "bound_s": round(exact.lower_bound, 3), "nodes_routed": len(nodes) - len(exact.dropped_nodes),
                      "gap": round(exact.gap, 4)})
        return replace(exact, solve_time_s=clock() - t0)
    bound = lower_bound(problem, nodes)
    if assigner is Assigner.ORTOOLS:
        heur = solve_ortools(problem, nodes, time_limit_s=max(1e-3, time_left()), progress=progress, bound_s=bound)
    else:
        # The regret construction + ruin-and-recreate search: what won on the benchmark families
        # (docs/milp_seed.md); for the MILP, its answer is the incumbent to beat.
        share = 1.0 if assigner is Assigner.ROUTING else MILP_INCUMBENT_SHARE
        heur = search(problem, nodes, time_limit_s=share * max(0.0, time_left()), clock=clock, bound_s=bound,
                      progress=progress)
    if heur.dropped_nodes:
        done = sorted(set(nodes) - set(heur.dropped_nodes))
        heur = replace(heur, lower_bound=min(heur.objective, lower_bound(problem, done)))
    if assigner is Assigner.MILP and not heur.dropped_nodes:
        heur = _milp_or_incumbent(problem, nodes, heur, bound, max(0.05, time_left()), max_iterations)
    elif assigner is Assigner.ROUTING:
        heur = replace(heur, solver="routing")
    return replace(heur, solve_time_s=clock() - t0)


def _milp_or_incumbent(problem: RoutingProblem, nodes: Sequence[int], incumbent: RouteResult, bound: float,
                       time_limit_s: float, max_iterations: int) -> RouteResult:
    """The paper's MILP on ``nodes`` within ``time_limit_s``; ``incumbent`` ("milp+routing") unless it does better."""
    kept = replace(incumbent, solver="milp+routing")
    sub = _restrict(problem, nodes)
    try:
        sol = solve_routing(sub.costs, sub.visit_node, sub.node_names, route_limits_s=problem.limits_s,
                            max_route_s=None, objective=problem.objective,
                            total_time_weight=problem.total_time_weight, max_iterations=max_iterations,
                            time_limit_s=time_limit_s)
    except InfeasibleError:
        return kept
    routes = {d: tuple(sub.visits[k] for k in r) for d, r in sol.routes.items()}
    costs = {d: problem.route_cost(d, r) for d, r in routes.items()}
    value = problem.value(costs)
    if value > incumbent.objective + 1e-9:
        return kept
    proven = sol.proven and not sol.reconnected
    return RouteResult(MappingProxyType(routes), MappingProxyType(costs), value,
                       value if proven else min(bound, value), (), proven, "milp", 0.0,
                       "optimal" if proven else "time_limit")


@dataclass(frozen=True)
class _Sub:
    costs: Mapping[str, np.ndarray]
    visit_node: tuple[int, ...]
    node_names: tuple[str, ...]
    visits: tuple[int, ...]  # original visit index of each row


def _restrict(problem: RoutingProblem, nodes: Sequence[int]) -> _Sub:
    """The problem cut down to ``nodes`` (for the MILP, which must do every node it is given)."""
    node_arr = np.asarray(problem.visit_node, dtype=int)
    keep = [int(v) for v in np.nonzero(np.isin(node_arr, list(nodes)))[0]]
    new_node = {g: k for k, g in enumerate(sorted(set(int(node_arr[v]) for v in keep)))}
    idx = [0] + [v + 1 for v in keep]
    costs = {d: np.asarray(c, dtype=float)[np.ix_(idx, idx)] for d, c in problem.costs.items()}
    return _Sub(MappingProxyType(costs), tuple(new_node[int(node_arr[v])] for v in keep),
                tuple(problem.node_names[g] for g in sorted(new_node)), tuple(keep))


def assign_tasks(
    scenario: Scenario,
    *,
    objective: Objective = Objective.BALANCED,
    total_time_weight: float = 0.05,
    model: FlightModel | None = None,
    max_iterations: int = 30,
    blade_nodes: BladeNodes | None = None,
    enforce_horizon: bool = True,
    assigner: Assigner = Assigner.ROUTING,
    time_limit_s: float | None = None,
    progress: RoutingProgress | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> Assignment:
    """Assign the tasks to the vehicles and order each vehicle's tasks, then place the holds.

    Always answers: tasks no capable vehicle can do alone within the horizon
    are dropped first (:func:`planning.routing.screen_nodes`), the rest is
    routed with as many tasks as fit (then the least objective), and every
    task left out is in :attr:`Assignment.dropped` with its reason in numbers.

    After each solve the hold points of every route are placed
    (:meth:`FlightModel.place`) and the route's true minimum duration is
    computed. With ``enforce_horizon``, a vehicle whose true route overruns
    T_N gets its route bound lowered by the overrun and the routing is
    solved again (at most :data:`MAX_PLACEMENT_ROUNDS` times; the last resort
    drops the overrunning vehicle's last task), so every returned route fits
    and the seed built from the assignment (:func:`planning.seed.seed_plan`)
    always fits.

    Args:
        blade_nodes: PER_BLADE (the paper: one vehicle covers a whole blade in
            a row), PER_SIDE (each side its own node), or None (default): the
            paper's PER_BLADE, falling back to PER_SIDE when that drops a task.
        enforce_horizon: bound every route by T_N (default).
        assigner: ROUTING (default: the exact DP of :mod:`planning.routing_exact` for at most
            :data:`planning.routing_exact.EXACT_MAX_NODES` nodes, else the ruin-and-recreate
            search of :mod:`planning.routing_search`), ORTOOLS (OR-Tools' routing library with
            guided local search) or MILP (the paper's, with the search's answer kept when the
            MILP has nothing better in time).
        time_limit_s: the assignment's time limit [s], shared by the placement rounds (each
            gets at least a fifth of it); default :func:`default_time_limit_s`.
        progress: called with ``{"solver", "incumbent_s", "bound_s", "gap", "nodes_routed"}``
            at each improving incumbent.
        clock: monotonic time source [s] for the time limits and the reported solve times.

    Raises:
        ValueError: ``time_limit_s`` not positive and finite.

    (Over 60 lines for this docstring; the body is about 45.)
    """
    if time_limit_s is not None:
        check_time_limit(time_limit_s, "time_limit_s")
    model = model or FlightModel(scenario)
    if blade_nodes is None:
        def with_nodes(kind: BladeNodes) -> Assignment:
            return assign_tasks(scenario, objective=objective, total_time_weight=total_time_weight, model=model,
                                max_iterations=max_iterations, blade_nodes=kind, enforce_horizon=enforce_horizon,
                                assigner=assigner, time_limit_s=time_limit_s, progress=progress, clock=clock)
        return _per_blade_else_per_side(scenario, with_nodes)
    inst = routing_instance(scenario, model, blade_nodes)
    names = scenario.vehicle_names
    if not inst.visits:
        return Assignment(
            MappingProxyType({v: () for v in names}), MappingProxyType({v: () for v in names}),
            MappingProxyType(dict.fromkeys(names, 0.0)), 0.0, 0.0, 0, optimal=True, solver=assigner.value,
            time_limit_s=0.0,
        )
    limit = scenario.timing.n_steps * scenario.timing.dt_s if enforce_horizon else math.inf
    problem = RoutingProblem(inst.costs, inst.visit_node, inst.node_names, MappingProxyType(dict.fromkeys(names, limit)),
                             objective, total_time_weight)
    screening = screen_nodes(problem)
    nodes = list(screening.kept)
    budget = time_limit_s if time_limit_s is not None else default_time_limit_s(len(nodes), len(names))

    def solve(p: RoutingProblem, todo: Sequence[int], limit_s: float) -> RouteResult:
        return _solve(p, todo, assigner, limit_s, progress, clock, max_iterations)

    placed = _placement_rounds(scenario, model, inst, problem, nodes, budget, solve, clock)
    sol = placed.result
    dropped = [*screening.dropped, *placed.dropped,
               *_jointly_dropped(placed.problem, sol, inst.node_names)]
    sequences = {v: tuple(itertools.chain.from_iterable(x.tasks for x in vis)) for v, vis in placed.visits.items()}
    return Assignment(
        sequences=MappingProxyType(sequences),
        visits=MappingProxyType(placed.visits),
        route_times_s=MappingProxyType(placed.times),
        objective=sol.objective,
        solve_time_s=placed.solve_time_s,
        subtour_iterations=placed.solves,
        lower_bound_s=sol.lower_bound,
        optimal=sol.optimal,
        solver=sol.solver,
        time_limit_s=budget,
        dropped=tuple(dropped),
    )


def _per_blade_else_per_side(scenario: Scenario, with_nodes: Callable[[BladeNodes], Assignment]) -> Assignment:
    """The paper's one node per blade; when that drops a task, one node per side if it does more tasks."""
    whole = with_nodes(BladeNodes.PER_BLADE)
    if not scenario.blades or not whole.dropped:
        return whole
    sides = with_nodes(BladeNodes.PER_SIDE)
    n_whole = sum(len(s) for s in whole.sequences.values())
    n_sides = sum(len(s) for s in sides.sequences.values())
    return sides if n_sides > n_whole else whole


@dataclass(frozen=True)
class _Placed:
    """The last routing solve with its routes placed (private).

    Attributes:
        problem: the routing problem with the route bounds the rounds ended with.
        visits, times: per vehicle the placed visits and the true route time [s].
        dropped: tasks the last resort left out (a route still over the horizon).
        solve_time_s, solves: solver time summed over the rounds [s], and how many solves.
    """

    result: RouteResult
    problem: RoutingProblem
    visits: Mapping[str, tuple[Visit, ...]]
    times: Mapping[str, float]
    dropped: tuple[DroppedNode, ...]
    solve_time_s: float
    solves: int


def _placement_rounds(scenario: Scenario, model: FlightModel, inst: RoutingInstance, problem: RoutingProblem,
                      nodes: list[int], budget: float,
                      solve: Callable[[RoutingProblem, Sequence[int], float], RouteResult],
                      clock: Callable[[], float]) -> _Placed:
    """Solve, place every route's holds, and re-solve with a lower bound for each vehicle that overruns.

    At most :data:`MAX_PLACEMENT_ROUNDS` rounds share ``budget`` [s] (each gets at
    least a fifth of it); if the last still overruns, each overrunning vehicle's last
    task is dropped, with its placed route time as the reason, and the rest solved once more.
    """
    dt = scenario.timing.dt_s
    limits = dict(problem.limits_s)
    solve_time, solves = 0.0, 0
    started = clock()

    def solve_and_place(limit_s: float) -> tuple[RouteResult, dict[str, tuple[Visit, ...]], dict[str, float]]:
        nonlocal solve_time, solves
        sol = solve(problem, nodes, limit_s)
        solve_time += sol.solve_time_s
        solves += 1
        visits = {v.name: model.place(v, [inst.visits[k] for k in sol.routes[v.name]]) for v in scenario.vehicles}
        return sol, visits, {v.name: model.route_steps(v, visits[v.name]) * dt for v in scenario.vehicles}

    for _ in range(MAX_PLACEMENT_ROUNDS + 1):
        sol, visits, times = solve_and_place(max(0.2 * budget, budget - (clock() - started)))
        over = {name: t - limits[name] for name, t in times.items() if t > limits[name] + _TOL}
        if not over:
            return _Placed(sol, problem, visits, times, (), solve_time, solves)
        for name, excess in over.items():
            limits[name] = min(limits[name], sol.route_costs[name]) - excess - dt / 2
        problem = replace(problem, limits_s=MappingProxyType(dict(limits)))
    dropped = []
    for name in over:
        g = inst.visit_node[sol.routes[name][-1]]
        nodes.remove(g)
        dropped.append(DroppedNode(inst.node_names[g], f"{name}'s placed route needed {times[name]:.1f} s with "
                                   f"it, horizon {scenario.timing.n_steps * dt:.1f} s", False))
    sol, visits, times = solve_and_place(0.2 * budget)
    return _Placed(sol, problem, visits, times, tuple(dropped), solve_time, solves)


def _jointly_dropped(problem: RoutingProblem, sol: RouteResult, node_names: Sequence[str]) -> list[DroppedNode]:
    """The nodes the routing left out, each with its cheapest insertion into the routes against the limit."""
    out = []
    for g in sol.dropped_nodes:
        fit = cheapest_insertion(problem, sol.routes, g)
        if fit is None:
            reason = "no capable vehicle can add it to its route"
        else:
            reason = (f"does not fit with the other tasks: the cheapest place, in {fit[0]}'s route, makes it "
                      f"{fit[1]:.1f} s, horizon {problem.limits_s[fit[0]]:.1f} s")
        out.append(DroppedNode(node_names[g], reason, False))
    return out
