"""Construction heuristic and ruin-and-recreate search for the task routing (:mod:`planning.routing`).

Made for this problem's objective, ``makespan + w * total`` (or the total),
which generic routing local search handles poorly (the makespan only moves
when the longest route changes):

* :func:`construct`: regret-2 insertion. Repeatedly insert the node whose
  best insertion (any vehicle allowed to do it, any variant, any position,
  route within its limit) is most ahead of its second best, at its best
  place; a node that fits nowhere is left out. A feasible incumbent at once.
* :func:`search`: ruin and recreate (Schrimpf et al. 2000; Christiaens and
  Vanden Berghe's SISR 2020 in spirit). Each step removes a few nodes (at
  random, a string of one route, or from the longest route), reinserts them
  with randomised greedy insertion, and keeps the result if it does more
  nodes or has a lower objective, or with a small simulated-annealing
  probability; the best solution is kept. Stops at the time limit, or when
  the objective meets the lower bound (proven optimal). The last share of the
  limit re-splits the longest route with one or two others exactly
  (:mod:`planning.routing_exact`), the move that lowers a tied makespan.

Deterministic for a given ``seed`` and iteration count (the time limit only
decides how many iterations run). Objective values [s].
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from planning.routing import Objective, RouteResult, RoutingProblem, RoutingProgress
from planning.routing_exact import solve_exact

_EPS = 1e-9
#: Share of the time limit for ruin and recreate; the rest goes to the exact re-split of route groups.
SEARCH_SHARE = 0.85


@dataclass
class _State:
    """Mutable search state (private): routes as visit lists, and their costs."""

    routes: list[list[int]]
    costs: list[float]
    undone: set[int]


class _Model:
    """The problem in the arrays the search needs.

    Attributes:
        names: vehicle names; vehicle d below is ``names[d]``.
        edge_s: per vehicle its (1+V, 1+V) edge costs [s] (see :mod:`planning.routing`).
        limit_s: per vehicle its route bound [s].
        nodes: the nodes to route; ``variants[g]`` their visits, ``node_of[v]`` the node of a visit.
        able: per node the (vehicle, visit) pairs allowed at all (home -> visit -> home finite).
        w: the total time's weight; ``balanced``: the objective is makespan + w * total (else total).
    """

    def __init__(self, problem: RoutingProblem, nodes: Sequence[int]) -> None:
        self.problem = problem
        self.names = problem.vehicles
        self.edge_s = [np.array(problem.costs[d], dtype=float) for d in self.names]
        self.limit_s = [float(problem.limits_s[d]) for d in self.names]
        node_arr = np.asarray(problem.visit_node, dtype=int)
        self.nodes = list(nodes)
        self.variants = {g: [int(v) for v in np.nonzero(node_arr == g)[0]] for g in self.nodes}
        self.node_of = {v: g for g, vs in self.variants.items() for v in vs}
        self.w = problem.total_time_weight
        self.balanced = problem.objective is Objective.BALANCED
        # Who may do which variant at all.
        self.able = {
            g: [(d, v) for d in range(len(self.names)) for v in vs
                if math.isfinite(self.edge_s[d][0, v + 1]) and math.isfinite(self.edge_s[d][v + 1, 0])]
            for g, vs in self.variants.items()
        }

    def value(self, costs: Sequence[float]) -> float:
        total = float(sum(costs))
        return (max(costs, default=0.0) + self.w * total) if self.balanced else total

    def route_cost(self, d: int, route: Sequence[int]) -> float:
        if not route:
            return 0.0
        c = self.edge_s[d]
        seq = [0, *(v + 1 for v in route), 0]
        return float(c[seq[:-1], seq[1:]].sum())

    def best_insertions(self, state: _State, g: int) -> list[tuple[float, int, int, int, float]]:
        """Per vehicle the cheapest feasible insertion of node g: (objective after, d, pos, visit, new cost)."""
        out: list[tuple[float, int, int, int, float]] = []
        costs = state.costs
        total = sum(costs)
        order = sorted(range(len(costs)), key=lambda k: -costs[k])
        for d in range(len(self.names)):
            best: tuple[float, int, int, int, float] | None = None
            seq = np.asarray([0, *(v + 1 for v in state.routes[d]), 0])
            c = self.edge_s[d]
            base = c[seq[:-1], seq[1:]] if len(seq) > 2 else np.zeros(1)
            other_max = next((costs[k] for k in order if k != d), 0.0)
            for dd, v in self.able[g]:
                if dd != d:
                    continue
                if len(seq) == 2:
                    delta = np.asarray([c[0, v + 1] + c[v + 1, 0]])
                else:
                    delta = c[seq[:-1], v + 1] + c[v + 1, seq[1:]] - base
                k = int(np.argmin(delta))
                new = costs[d] + float(delta[k])
                if not math.isfinite(new) or new > self.limit_s[d] + _EPS:
                    continue
                obj = (max(other_max, new) + self.w * (total + float(delta[k]))) if self.balanced \
                    else total + float(delta[k])
                if best is None or obj < best[0] - _EPS:
                    best = (obj, d, k, v, new)
            if best is not None:
                out.append(best)
        out.sort()
        return out

    def insert(self, state: _State, g: int, choice: tuple[float, int, int, int, float]) -> None:
        _, d, pos, v, new = choice
        state.routes[d].insert(pos, v)
        state.costs[d] = new
        state.undone.discard(g)

    def remove(self, state: _State, v: int) -> None:
        for d, r in enumerate(state.routes):
            if v in r:
                r.remove(v)
                state.costs[d] = self.route_cost(d, r)
                state.undone.add(self.node_of[v])
                return

    def recreate(self, state: _State, order: Sequence[int], rng: np.random.Generator | None, regret: bool,
                 time_left: Callable[[], float] | None = None) -> int:
        """Insert the nodes of ``order`` (regret-2 when ``regret``, else greedily in that order).

        Regret-2 scores every node left at each step (quadratic in the nodes);
        once ``time_left()`` is not positive the rest goes in greedily in
        ``order`` (linear), so a construction always ends.

        Returns:
            how many nodes were placed by regret before the time ran out
            (all of them when it did not).
        """
        left = [g for g in order if g in state.undone]
        by_regret = 0
        while left:
            if regret and time_left is not None and time_left() <= 0:
                regret = False  # out of time: the cheaper greedy construction for the rest
            if regret:
                by_regret += 1
                scored = []
                for g in left:
                    ins = self.best_insertions(state, g)
                    if not ins:
                        continue
                    second = ins[1][0] if len(ins) > 1 else math.inf
                    scored.append((-(second - ins[0][0]), ins[0][0], g, ins[0]))
                if not scored:
                    return by_regret
                scored.sort(key=lambda t: (t[0], t[1], t[2]))
                _, _, g, choice = scored[0]
                self.insert(state, g, choice)
                left.remove(g)
            else:
                g = left.pop(0)
                ins = self.best_insertions(state, g)
                if ins:
                    k = 0
                    if rng is not None and len(ins) > 1 and rng.uniform() < 0.1:
                        k = 1  # a little noise: sometimes the second best vehicle
                    self.insert(state, g, ins[k])
        return by_regret

    def two_opt(self, state: _State, time_left: Callable[[], float] | None = None) -> bool:
        """Improve every route by 2-opt and or-opt (move one visit) until no move helps or time is out.

        Returns:
            whether it ran to the end (False: stopped by ``time_left()``, routes still valid).
        """
        for d, r in enumerate(state.routes):
            improved = True
            while improved and len(r) >= 2:
                if time_left is not None and time_left() <= 0:
                    return False
                improved = False
                best = state.costs[d]
                for i in range(len(r)):
                    for j in range(i + 1, len(r)):
                        cand = r[:i] + r[i:j + 1][::-1] + r[j + 1:]
                        cost = self.route_cost(d, cand)
                        if cost < best - 1e-7:
                            r[:] = cand
                            best = cost
                            improved = True
                    for j in range(len(r)):
                        if j == i:
                            continue
                        cand = r[:i] + r[i + 1:]
                        cand.insert(j, r[i])
                        cost = self.route_cost(d, cand)
                        if cost < best - 1e-7:
                            r[:] = cand
                            best = cost
                            improved = True
                state.costs[d] = best
        return True


def _copy(state: _State) -> _State:
    return _State([list(r) for r in state.routes], list(state.costs), set(state.undone))


def construct(problem: RoutingProblem, nodes: Sequence[int]) -> RouteResult:
    """Regret-2 insertion of ``nodes`` (see the module docstring); nodes that fit nowhere are dropped."""
    m = _Model(problem, nodes)
    state = _State([[] for _ in m.names], [0.0] * len(m.names), set(m.nodes))
    m.recreate(state, m.nodes, None, regret=True)
    m.two_opt(state)
    return _result(m, state, bound=0.0, optimal=False, solver="construct", status="heuristic")


def _result(m: _Model, state: _State, bound: float, optimal: bool, solver: str, status: str) -> RouteResult:
    routes = {name: tuple(state.routes[d]) for d, name in enumerate(m.names)}
    costs = {name: m.problem.route_cost(name, r) for name, r in routes.items()}
    value = m.problem.value(costs)
    return RouteResult(
        routes=MappingProxyType(routes),
        route_costs=MappingProxyType(costs),
        objective=value,
        lower_bound=min(bound, value),
        dropped_nodes=tuple(sorted(state.undone)),
        optimal=optimal,
        solver=solver,
        solve_time_s=0.0,
        status=status,
    )


def _start_state(m: _Model, start: Mapping[str, Sequence[int]] | None) -> _State:
    """The empty routes, or ``start`` (visit indices per vehicle) with its nodes marked done."""
    state = _State([[] for _ in m.names], [0.0] * len(m.names), set(m.nodes))
    for d, name in enumerate(m.names):
        state.routes[d] = [int(v) for v in (start or {}).get(name, ())]
        state.costs[d] = m.route_cost(d, state.routes[d])
        for v in state.routes[d]:
            state.undone.discard(m.node_of[v])
    return state


def _construct_within(m: _Model, state: _State, time_left: Callable[[], float]) -> str:
    """Complete ``state`` by regret-2 (greedy once out of time) and 2-opt; says how far it got."""
    n_undone = len(state.undone)
    by_regret = m.recreate(state, sorted(state.undone), None, regret=True, time_left=time_left)
    polished = m.two_opt(state, time_left=time_left)
    construction = ("regret-2" if by_regret >= n_undone else
                    f"regret-2 for {by_regret} of {n_undone} nodes, then greedy (time limit)")
    return construction if polished else construction + "; 2-opt cut short (time limit)"


#: The search's order of solutions: (nodes left undone, objective [s], route costs longest first [s]).
_Key = tuple[int, float, tuple[float, ...]]


def _key(m: _Model, s: _State) -> _Key:
    """Most nodes, then the objective, then (ties, e.g. two routes at the makespan) the routes longest
    first: moving work off one of two longest routes is progress, not a plateau."""
    return (len(s.undone), round(m.value(s.costs), 9), tuple(sorted((round(c, 9) for c in s.costs), reverse=True)))


def _ruin(m: _Model, state: _State, rng: np.random.Generator) -> None:
    """Remove a few visits from ``state``: at random, from the longest route, a string of one route,
    or (rarely) all of them; mostly small ruins, now and then a large one to leave a deep local optimum."""
    n = len(m.nodes)
    done = [v for r in state.routes for v in r]
    k_max = max(2, min(6, n // 3 + 1)) if rng.uniform() < 0.8 else min(n, max(3, min(10, n // 2)))
    k = int(rng.integers(1, k_max + 1))
    mode = rng.uniform()
    if not done:
        return
    if mode < 0.05:
        removed = list(done)  # a restart: everything is reinserted in a random order
    elif mode < 0.4:
        removed = list(rng.choice(done, size=min(k, len(done)), replace=False))
    elif mode < 0.7:
        r = state.routes[int(np.argmax(state.costs))]
        removed = list(rng.choice(r, size=min(k, len(r)), replace=False)) if r else []
    else:
        r = state.routes[int(rng.choice([i for i, r in enumerate(state.routes) if r]))]
        s = int(rng.integers(len(r)))
        removed = r[s:s + k]
    for v in list(removed):
        m.remove(state, int(v))


def search(
    problem: RoutingProblem,
    nodes: Sequence[int],
    *,
    time_limit_s: float,
    clock: Callable[[], float],
    bound_s: float,
    start: Mapping[str, Sequence[int]] | None = None,
    progress: RoutingProgress | None = None,
    seed: int = 0,
    max_iterations: int | None = None,
) -> RouteResult:
    """Ruin and recreate from the regret-2 construction (or ``start``) until the time limit or the bound.

    The construction and the ruin-and-recreate steps share :data:`SEARCH_SHARE` of
    the limit; the exact re-split of route groups (:func:`_polish_groups`) has the rest.

    Args:
        bound_s: a valid lower bound on the objective of doing every node (stops the search when met).
        start: initial routes (visit indices) to improve instead of the construction.
        max_iterations: stop after this many ruin-and-recreate steps (tests; None: only the time limit).
    """
    t0 = clock()
    m = _Model(problem, nodes)

    def search_left() -> float:
        return SEARCH_SHARE * time_limit_s - (clock() - t0)

    state = _start_state(m, start)
    construction = _construct_within(m, state, search_left)

    def report(best_key: _Key, iterations: int) -> None:
        if progress is not None:
            progress({"solver": "search", "construction": construction, "iterations": iterations,
                      "incumbent_s": round(best_key[1], 3), "bound_s": round(bound_s, 3),
                      "nodes_routed": len(m.nodes) - best_key[0],
                      "gap": round(max(0.0, 1 - bound_s / best_key[1]), 4) if best_key[1] > 0 else 0.0})

    best = _ruin_and_recreate(m, state, bound_s, search_left, SEARCH_SHARE * time_limit_s,
                              np.random.default_rng(seed), report, max_iterations)
    proven = _meets(m, best, bound_s)
    if not proven:
        _polish_groups(m, best, lambda: time_limit_s - (clock() - t0))
        proven = _meets(m, best, bound_s)
    return _result(m, best, bound=bound_s if not best.undone else 0.0, optimal=proven, solver="search",
                   status="optimal" if proven else "time_limit")


def _meets(m: _Model, state: _State, bound_s: float) -> bool:
    """Whether ``state`` does every node and its objective meets the lower bound (proven optimal)."""
    return not state.undone and m.value(state.costs) <= bound_s + 1e-6 * max(1.0, bound_s)


def _ruin_and_recreate(m: _Model, state: _State, bound_s: float, time_left: Callable[[], float],
                       duration_s: float, rng: np.random.Generator, report: Callable[[_Key, int], None],
                       max_iterations: int | None) -> _State:
    """The best state found by ruin and recreate from ``state`` until ``time_left()`` or the bound.

    Acceptance is simulated annealing on :func:`_key` (a worse objective with
    probability ``exp(-increase / temperature)``, never fewer nodes), the
    temperature falling linearly from 1 % of the start's objective to 0 over
    ``duration_s``. ``report(key, iterations)`` at the start and at each new best.
    """
    best, best_key = _copy(state), _key(m, state)
    cur, cur_key = _copy(state), best_key
    it = 0
    report(best_key, it)
    temp0 = 0.01 * max(best_key[1], 1e-3)
    while not _meets(m, best, bound_s) and m.nodes and time_left() > 0:
        if max_iterations is not None and it >= max_iterations:
            break
        it += 1
        temp = temp0 * max(0.0, time_left() / duration_s)
        cand = _copy(cur)
        _ruin(m, cand, rng)
        order = sorted(cand.undone)
        rng.shuffle(order)
        m.recreate(cand, order, rng, regret=rng.uniform() < 0.3)
        m.two_opt(cand)
        ck = _key(m, cand)
        if ck < cur_key or (ck[0] == cur_key[0] and temp > 0
                            and rng.uniform() < math.exp(-(ck[1] - cur_key[1]) / temp)):
            cur, cur_key = cand, ck
        if ck < best_key:
            best, best_key = _copy(cand), ck
            report(best_key, it)
    return best


#: Groups of routes (the longest with one or two others) with at most this many nodes together are
#: re-split exactly in the polish.
GROUP_MAX_NODES = 12


def _polish_groups(m: _Model, state: _State, time_left: Callable[[], float]) -> None:
    """Re-split the longest route with each other route, then with each two others, exactly
    (:mod:`planning.routing_exact`), while it helps.

    A large-neighbourhood move aimed at the makespan: the nodes of two or three
    routes are redistributed among their vehicles and the routes re-ordered
    optimally (for the group's own balanced objective); the change is kept when
    the whole fleet's objective drops. Runs until no group improves or the time left
    is less than 1.5 times the longest re-split so far (so the polish ends within the limit).
    """
    longest_step = 0.0  # [s]: a re-split is started only while 1.5 times this is left

    def resplit(group: Sequence[int]) -> bool:
        nonlocal longest_step
        before = time_left()
        better = _resplit(m, state, group, time_left)
        longest_step = max(longest_step, before - time_left())
        return better

    improved = True
    while improved and time_left() > 1.5 * longest_step:
        top = int(np.argmax(state.costs))
        others = sorted((k for k in range(len(m.names)) if k != top), key=lambda k: -state.costs[k])
        groups = [(top, e) for e in others] + [(top, *two) for two in itertools.combinations(others, 2)]
        improved = any(time_left() > 1.5 * longest_step and resplit(group) for group in groups)


def _resplit(m: _Model, state: _State, group: Sequence[int], time_left: Callable[[], float]) -> bool:
    """Re-split the nodes of the ``group``'s routes among its vehicles exactly; whether the fleet improved."""
    nodes = sorted({m.node_of[v] for d in group for v in state.routes[d]})
    if not nodes or len(nodes) > GROUP_MAX_NODES:
        return False
    names = [m.names[d] for d in group]
    sub = RoutingProblem({n: m.problem.costs[n] for n in names}, m.problem.visit_node, m.problem.node_names,
                         {n: m.problem.limits_s[n] for n in names}, m.problem.objective, m.w)
    ex = solve_exact(sub, nodes, time_left=time_left)
    if ex.dropped_nodes:
        return False
    costs = list(state.costs)
    for d, n in zip(group, names, strict=True):
        costs[d] = m.route_cost(d, ex.routes[n])
    if m.value(costs) >= m.value(state.costs) - 1e-9:
        return False
    for d, n in zip(group, names, strict=True):
        state.routes[d] = list(ex.routes[n])
    state.costs = costs
    return True
