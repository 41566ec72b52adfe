"""Task routing on explicit edge costs: screening, lower bounds and the OR-Tools solver.

The routing problem (built by :func:`planning.milp.routing_instance`): each
vehicle d has a (1+V, 1+V) matrix ``costs[d]`` [s] (row/column 0 its home,
v+1 visit v; ``cost[i, j]`` is the flight from i to j *plus doing j*; ``inf``
where the vehicle may not go). Visits of one node are alternative variants
(blade side orders): at most one is done. Every route is bounded by a limit
(the horizon T_N). The objective is :data:`Objective.BALANCED`,
``makespan + w * total``, or the paper's ``total``.

What this module adds to the paper's MILP (:mod:`planning.milp`):

* :func:`screen_nodes`: the nodes no capable vehicle can do even alone
  (home -> node -> home over the limit, shortest paths through the cost
  matrix, so the test is exact), with the reason in numbers;
* :func:`lower_bound`: a valid bound on the objective of doing a set of
  nodes (assignment relaxation for the total, shortest there-and-back paths
  and total / vehicles for the makespan), so a heuristic answer can report
  its gap;
* :func:`solve_ortools`: the OR-Tools routing library (heterogeneous vehicle
  costs, allowed vehicles per node, a time dimension with per-vehicle route
  limits, the makespan as the dimension's global span, one disjunction per
  node so the variants are alternatives and a node may be dropped at a
  penalty larger than any mission: the most nodes are done first, then the
  shortest mission). A parallel-cheapest-insertion start gives a feasible
  incumbent at once; guided local search improves it until the time limit
  or until the incumbent meets the lower bound.

Costs inside OR-Tools are integers: milliseconds (the costs are multiples of
the sampling period, so nothing is lost for dt >= 1 ms).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

_TOL = 1e-6
#: Cost unit inside OR-Tools [s].
_UNIT_S = 1e-3
#: Objective scale inside OR-Tools: makespan and total are multiplied by it before rounding.
_SCALE = 100


class Objective(enum.Enum):
    """What the assignment minimises."""

    BALANCED = "balanced"  # makespan + total_time_weight * total flight time
    TOTAL_TIME = "total_time"  # the paper's (4a)


@dataclass(frozen=True)
class RoutingProblem:
    """Explicit routing data (see the module docstring).

    Attributes:
        costs: vehicle -> (1+V, 1+V) edge costs [s]; ``inf`` = not allowed.
        visit_node: node index of every visit.
        node_names: name of every node (requirement-like names for messages).
        limits_s: vehicle -> route bound [s] (``inf``: none).
        objective: what to minimise.
        total_time_weight: w in ``makespan + w * total``.
    """

    costs: Mapping[str, np.ndarray]
    visit_node: tuple[int, ...]
    node_names: tuple[str, ...]
    limits_s: Mapping[str, float]
    objective: Objective = Objective.BALANCED
    total_time_weight: float = 0.05

    @property
    def vehicles(self) -> tuple[str, ...]:
        """Vehicle names, in cost order."""
        return tuple(self.costs)

    def value(self, route_costs: Mapping[str, float]) -> float:
        """The objective [s] of routes with these costs."""
        total = float(sum(route_costs.values()))
        if self.objective is Objective.TOTAL_TIME:
            return total
        return max(route_costs.values(), default=0.0) + self.total_time_weight * total

    def route_cost(self, vehicle: str, visits: Sequence[int]) -> float:
        """Cost [s] of flying ``visits`` (0-based visit indices) from home and back (0 if empty)."""
        if not visits:
            return 0.0
        c = self.costs[vehicle]
        seq = [0, *(v + 1 for v in visits), 0]
        return float(sum(c[a, b] for a, b in zip(seq[:-1], seq[1:], strict=True)))


@dataclass(frozen=True)
class DroppedNode:
    """A node left out of the routes, and why (in numbers).

    Attributes:
        node: node name (``target:T3``, ``blade:blade1``, ...).
        reason: one line, e.g. "uav1 needs 78.0 s from home and back, horizon 40.0 s".
        alone: True when no capable vehicle can do it even alone (screened before routing);
            False when it fits alone but not together with the other nodes.
    """

    node: str
    reason: str
    alone: bool


@dataclass(frozen=True)
class Screening:
    """Result of :func:`screen_nodes`: nodes to route and nodes dropped up front."""

    kept: tuple[int, ...]
    dropped: tuple[DroppedNode, ...]
    #: Per node: the smallest home -> node -> home time per capable vehicle [s].
    alone_s: Mapping[int, Mapping[str, float]] = field(default_factory=dict)


def _shortest_paths(c: np.ndarray) -> np.ndarray:
    """All-pairs shortest path costs [s] through a cost matrix (Floyd-Warshall, diagonal 0)."""
    d = np.array(c, dtype=float)
    np.fill_diagonal(d, 0.0)
    for k in range(d.shape[0]):
        np.minimum(d, d[:, k:k + 1] + d[k:k + 1, :], out=d)
    return d


def there_and_back_s(problem: RoutingProblem) -> dict[str, np.ndarray]:
    """Vehicle -> per visit the shortest home -> visit -> home cost [s] (inf: not allowed).

    Shortest paths through the whole matrix, so no route containing the visit is cheaper.
    """
    out: dict[str, np.ndarray] = {}
    for name, c in problem.costs.items():
        c = np.asarray(c, dtype=float)
        paths = _shortest_paths(c)
        out[name] = paths[0, 1:] + paths[1:, 0]
    return out


def _fmt_s(x: float) -> str:
    return f"{x:.1f} s"


def screen_nodes(problem: RoutingProblem) -> Screening:
    """Split the nodes into those some capable vehicle can do alone within its limit, and the rest.

    A dropped node's reason names every capable vehicle with its home -> node
    -> home time, and the limit, e.g. ``uav1 needs 78.0 s from home and back,
    horizon 40.0 s``; a node no vehicle may do says so.
    """
    tb = there_and_back_s(problem)
    node_arr = np.asarray(problem.visit_node, dtype=int)
    kept: list[int] = []
    dropped: list[DroppedNode] = []
    alone: dict[int, Mapping[str, float]] = {}
    for g, name in enumerate(problem.node_names):
        sel = node_arr == g
        need = {d: float(np.min(tb[d][sel])) for d in problem.vehicles if np.any(np.isfinite(tb[d][sel]))}
        alone[g] = MappingProxyType(need)
        if not need:
            dropped.append(DroppedNode(name, "no vehicle is allowed to do it (check its 'vehicles' list)", True))
            continue
        if any(t <= problem.limits_s[d] + _TOL for d, t in need.items()):
            kept.append(g)
            continue
        limits = {problem.limits_s[d] for d in need}
        parts = ", ".join(f"{d} needs {_fmt_s(t)}" for d, t in sorted(need.items(), key=lambda kv: kv[1]))
        lim = _fmt_s(min(limits)) if len(limits) == 1 else "route limits " + ", ".join(
            f"{d} {_fmt_s(problem.limits_s[d])}" for d in need)
        dropped.append(DroppedNode(name, f"{parts} from home and back, horizon {lim}", True))
    return Screening(tuple(kept), tuple(dropped), MappingProxyType(alone))


def lower_bound(problem: RoutingProblem, nodes: Sequence[int]) -> float:
    """A valid lower bound [s] on the objective of any routes doing exactly ``nodes`` within the limits.

    * total >= the assignment relaxation: each node gets one predecessor and
      one successor (cheapest over vehicles and variants), with one home copy
      per vehicle (``scipy.optimize.linear_sum_assignment``);
    * makespan >= max over nodes of the cheapest shortest-path there-and-back
      over the capable vehicles, and >= total / number of vehicles.
    """
    nodes = list(nodes)
    if not nodes:
        return 0.0
    vehicles = problem.vehicles
    node_arr = np.asarray(problem.visit_node, dtype=int)
    n, k = len(nodes), len(vehicles)
    big = 1e9
    # Node-to-node relaxed costs: min over vehicles and variants (the visits grouped by node).
    visit_rows = np.concatenate([np.nonzero(node_arr == g)[0] + 1 for g in nodes])
    starts = np.searchsorted(np.concatenate([np.full(np.count_nonzero(node_arr == g), a)
                                             for a, g in enumerate(nodes)]), np.arange(n))
    stacked = np.stack([np.asarray(problem.costs[d], dtype=float) for d in vehicles]).min(axis=0)
    from_home = np.minimum.reduceat(stacked[0, visit_rows], starts)
    to_home = np.minimum.reduceat(stacked[visit_rows, 0], starts)
    between = np.minimum.reduceat(np.minimum.reduceat(stacked[np.ix_(visit_rows, visit_rows)], starts, axis=0), starts, axis=1)
    np.fill_diagonal(between, np.inf)
    m = np.full((n + k, n + k), big)
    m[:n, :n] = np.where(np.isfinite(between), between, big)
    m[n:, :n] = np.where(np.isfinite(from_home), from_home, big)[None, :]
    m[:n, n:] = np.where(np.isfinite(to_home), to_home, big)[:, None]
    m[n:, n:] = 0.0  # an unused vehicle: home to home
    rows, cols = linear_sum_assignment(m)
    total_lb = float(m[rows, cols].sum())
    if total_lb >= big:
        return math.inf
    if problem.objective is Objective.TOTAL_TIME:
        return total_lb
    tb = there_and_back_s(problem)
    span_lb = 0.0
    for g in nodes:
        s = node_arr == g
        best = min(float(np.min(tb[d][s])) for d in vehicles)
        span_lb = max(span_lb, best)
    return max(span_lb, total_lb / k) + problem.total_time_weight * total_lb


@dataclass(frozen=True)
class RouteResult:
    """Routes found by a solver on a :class:`RoutingProblem`.

    Attributes:
        routes: vehicle -> visit indices (0-based) in flying order.
        route_costs: vehicle -> route cost [s].
        objective: the objective of these routes [s].
        lower_bound: a valid lower bound on the objective for the same set of nodes [s].
        dropped_nodes: nodes left out because they did not fit together with the others.
        optimal: whether the objective is proven optimal (for the nodes done).
        solver: which solver found the routes.
        solve_time_s: the solver's time [s].
        status: "optimal", "time_limit" or "heuristic".
    """

    routes: Mapping[str, tuple[int, ...]]
    route_costs: Mapping[str, float]
    objective: float
    lower_bound: float
    dropped_nodes: tuple[int, ...]
    optimal: bool
    solver: str
    solve_time_s: float
    status: str

    @property
    def gap(self) -> float:
        """Relative gap (objective - bound) / objective (0: proven optimal)."""
        if self.optimal or self.objective <= 0:
            return 0.0
        return max(0.0, (self.objective - self.lower_bound) / self.objective)


#: ``progress(info)`` with ``{"incumbent_s", "bound_s", "gap", "solver"}`` when a better incumbent is found.
RoutingProgress = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class _OrToolsModel:
    """The OR-Tools routing model of one solve (private).

    Attributes:
        manager, routing: OR-Tools' index manager and routing model.
        index_of: per OR-Tools node its row/column in the cost matrices (0..k-1 the homes, then the visits).
        by_node: per routing node the OR-Tools indices of its variants (one disjunction each).
        penalty: the cost of leaving a node out (above any mission), in objective units.
    """

    manager: Any
    routing: Any
    index_of: tuple[int, ...]
    by_node: Mapping[int, tuple[int, ...]]
    penalty: int


def _ortools_model(problem: RoutingProblem, nodes: Sequence[int]) -> _OrToolsModel:
    """Per-vehicle transit and arc costs, the time dimension with the route limits and the makespan
    as its global span cost, allowed vehicles per visit, one droppable disjunction per node."""
    from ortools.constraint_solver import pywrapcp

    vehicles = problem.vehicles
    node_arr = np.asarray(problem.visit_node, dtype=int)
    visits = [int(v) for v in np.nonzero(np.isin(node_arr, list(nodes)))[0]]
    k = len(vehicles)
    # OR-Tools nodes: 0..k-1 the homes (vehicle d starts and ends at d), then one per visit.
    index_of = [0] * k + [v + 1 for v in visits]
    manager = pywrapcp.RoutingIndexManager(len(index_of), k, list(range(k)), list(range(k)))
    routing = pywrapcp.RoutingModel(manager)
    w = problem.total_time_weight if problem.objective is Objective.BALANCED else 1.0
    big = 10**9
    time_cb: list[int] = []
    limit_ms = []
    worst = 0.0
    for d, name in enumerate(vehicles):
        c = np.array(problem.costs[name], dtype=float)
        c[0, 0] = 0.0  # an unused vehicle flies home -> home at no cost
        sub = c[np.ix_(index_of, index_of)]  # other vehicles' homes: row/col of this one's (never visited)
        finite = np.isfinite(sub)
        worst += float(np.max(sub[finite], initial=0.0)) * len(index_of)
        ms_list = np.where(finite, np.rint(sub / _UNIT_S), big).astype(np.int64).tolist()
        arc_list = np.where(finite, np.rint(sub / _UNIT_S * w * _SCALE), big * _SCALE).astype(np.int64).tolist()

        def transit(i: int, j: int, _m: list[list[int]] = ms_list) -> int:
            return _m[manager.IndexToNode(i)][manager.IndexToNode(j)]

        def arc(i: int, j: int, _m: list[list[int]] = arc_list) -> int:
            return _m[manager.IndexToNode(i)][manager.IndexToNode(j)]

        time_cb.append(routing.RegisterTransitCallback(transit))
        routing.SetArcCostEvaluatorOfVehicle(routing.RegisterTransitCallback(arc), d)
        lim = problem.limits_s[name]
        limit_ms.append(int(math.floor(lim / _UNIT_S + 1e-6)) if math.isfinite(lim) else big)
    routing.AddDimensionWithVehicleTransitAndCapacity(time_cb, 0, limit_ms, True, "time")
    if problem.objective is Objective.BALANCED:
        routing.GetDimensionOrDie("time").SetGlobalSpanCostCoefficient(_SCALE)
    penalty = int(min(2**62, (worst / _UNIT_S + 1) * _SCALE * (1 + k) * 4))
    by_node: dict[int, list[int]] = {}
    for pos, v in enumerate(visits):
        index = manager.NodeToIndex(k + pos)
        by_node.setdefault(int(node_arr[v]), []).append(index)
        allowed = [d for d, name in enumerate(vehicles)
                   if math.isfinite(problem.costs[name][0, v + 1]) and math.isfinite(problem.costs[name][v + 1, 0])]
        routing.VehicleVar(index).SetValues([-1, *allowed])  # -1: left out (the disjunction's penalty paid)
    for idx in by_node.values():
        routing.AddDisjunction(idx, penalty, 1)
    return _OrToolsModel(manager, routing, tuple(index_of), MappingProxyType({g: tuple(i) for g, i in by_node.items()}),
                         penalty)


def _ortools_routes(model: _OrToolsModel, vehicles: Sequence[str], assignment: Any) -> dict[str, list[int]]:
    """Vehicle -> visit indices (0-based) of an OR-Tools assignment, in flying order."""
    routing, manager = model.routing, model.manager
    routes: dict[str, list[int]] = {}
    for d, name in enumerate(vehicles):
        seq: list[int] = []
        i = assignment.Value(routing.NextVar(routing.Start(d)))
        while not routing.IsEnd(i):
            seq.append(model.index_of[manager.IndexToNode(i)] - 1)
            i = assignment.Value(routing.NextVar(i))
        routes[name] = seq
    return routes


def solve_ortools(
    problem: RoutingProblem,
    nodes: Sequence[int],
    *,
    time_limit_s: float,
    progress: RoutingProgress | None = None,
    bound_s: float | None = None,
) -> RouteResult:
    """Route ``nodes`` with the OR-Tools routing library (cheapest insertion, then guided local search).

    Nodes that cannot all fit within the route limits are dropped at a penalty
    larger than any mission, so as many nodes as possible are done, then the
    objective is minimised. The search stops at ``time_limit_s`` or when the
    incumbent meets the lower bound ``bound_s`` (default :func:`lower_bound`).

    Raises:
        ValueError: ``time_limit_s`` not positive and finite.
    """
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    if not (math.isfinite(time_limit_s) and time_limit_s > 0):
        raise ValueError(f"time_limit_s must be positive and finite, got {time_limit_s!r}")
    vehicles = problem.vehicles
    nodes = list(nodes)
    bound = lower_bound(problem, nodes) if bound_s is None else bound_s
    nothing = MappingProxyType(dict.fromkeys(vehicles, 0.0))
    empty = MappingProxyType({d: () for d in vehicles})
    if not nodes:
        return RouteResult(empty, nothing, 0.0, 0.0, (), True, "ortools", 0.0, "optimal")
    model = _ortools_model(problem, nodes)
    routing = model.routing

    def on_solution() -> None:
        # Called inside the search for each improving solution (the model's current assignment).
        obj_units = routing.CostVar().Value()
        if progress is not None:
            done = sum(1 for idx in model.by_node.values() if any(routing.NextVar(i).Value() != i for i in idx))
            inc = (obj_units - model.penalty * (len(model.by_node) - done)) / _SCALE * _UNIT_S
            progress({"solver": "ortools", "incumbent_s": round(inc, 3), "bound_s": round(bound, 3),
                      "nodes_routed": done, "gap": _gap(inc, bound)})
        if obj_units <= math.ceil(bound / _UNIT_S * _SCALE * (1 + 1e-9)):
            routing.solver().FinishCurrentSearch()

    routing.AddAtSolutionCallback(on_solution)
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PARALLEL_CHEAPEST_INSERTION
    params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    params.time_limit.FromMilliseconds(max(1, int(time_limit_s * 1000)))
    solution = routing.SolveWithParameters(params)
    if solution is None:
        # No first solution (cannot happen with droppable nodes, kept for safety): route nothing.
        return RouteResult(empty, nothing, 0.0, 0.0, tuple(nodes), False, "ortools", 0.0, "heuristic")
    routes = _ortools_routes(model, vehicles, solution)
    costs = {name: problem.route_cost(name, r) for name, r in routes.items()}
    value = problem.value(costs)
    node_arr = np.asarray(problem.visit_node, dtype=int)
    done_nodes = {int(node_arr[v]) for r in routes.values() for v in r}
    dropped = tuple(g for g in nodes if g not in done_nodes)
    if dropped:
        bound = lower_bound(problem, sorted(done_nodes))
    optimal = not dropped and value <= bound + 1e-6 * max(1.0, value)
    return RouteResult(MappingProxyType({d: tuple(r) for d, r in routes.items()}), MappingProxyType(costs), value,
                       min(bound, value), dropped, optimal, "ortools", 0.0, "optimal" if optimal else "time_limit")


def _gap(incumbent: float, bound: float) -> float:
    return round(max(0.0, (incumbent - bound) / incumbent), 4) if incumbent > 0 else 0.0


def cheapest_insertion(problem: RoutingProblem, routes: Mapping[str, Sequence[int]], node: int
                       ) -> tuple[str, float] | None:
    """The vehicle whose route grows least [s] by inserting ``node`` (any variant, any place), or None.

    Returns (vehicle, resulting route cost [s]) ignoring the limits; None when no vehicle may do the node.
    """
    node_arr = np.asarray(problem.visit_node, dtype=int)
    variants = np.nonzero(node_arr == node)[0]
    best: tuple[str, float] | None = None
    for d in problem.vehicles:
        r = list(routes.get(d, ()))
        for v in variants:
            for pos in range(len(r) + 1):
                cost = problem.route_cost(d, r[:pos] + [int(v)] + r[pos:])
                if math.isfinite(cost) and (best is None or cost < best[1]):
                    best = (d, cost)
    return best
