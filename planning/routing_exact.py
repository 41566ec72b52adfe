"""Exact routing for small instances: Held-Karp per vehicle, then an exact split of the nodes.

The default assigner's answer for instances of at most
:data:`EXACT_MAX_NODES` nodes (proven optimal, gap 0), the re-split of route
groups in the search's polish for larger ones, and the reference optima of
the tests and the benchmark. Every step is vectorised with numpy over node sets (bit masks).

1. **Routes** (Held-Karp): for every vehicle d and node set S, ``r_d(S)``,
   the cheapest route from home through one variant of every node of S and
   back (``inf`` where d may not do a node of S or the route exceeds d's
   limit). The table over (set, last visit) is filled one set size at a time,
   every set of that size at once: ``2^n * V^2`` per vehicle (V visits).
2. **Split** for a makespan cap M: ``h_M(S)``, the least total cost of giving
   disjoint subsets of S to the vehicles with every route <= M (a subset
   convolution, one vehicle at a time, over every (set, subset) pair: ``3^n``
   per vehicle; the last vehicle only for the sets wanted).
3. **Balanced objective** ``M + w h_M(all)``: the optimum is the minimum over
   the route-cost values M (for optimal routes with makespan M*,
   ``M* + w h_M*(all) <= opt``, and every term is the value of a real
   solution). The least-total split (no cap) is the first incumbent. The caps
   tried lie between the least makespan at all (one min-max convolution) and
   where ``M + w h_inf(all)``, a lower bound on every later term, reaches the
   incumbent, searched by bisection (:func:`_scan_caps`). With a time budget
   it may stop earlier; the answer is then the best found, with a lower bound.

Memory and time grow as ``3^n``: 12 nodes x 4 vehicles take 0.05-0.1 s of CPU
(docs/milp_seed.md); more than :data:`HARD_MAX_NODES` is refused.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from planning.routing import Objective, RouteResult, RoutingProblem

#: The default assigner proves optimality with this module up to this many nodes.
EXACT_MAX_NODES = 12
#: Refuse more nodes than this (memory and time grow as 3^n).
HARD_MAX_NODES = 14
#: Costs within this of a cap count as within it [s] (sums of multiples of the sampling period).
_CAP_TOL_S = 1e-9


@dataclass(frozen=True)
class _RouteTables:
    """Held-Karp results for one set of nodes (private).

    Attributes:
        nodes: the problem's node indices, bit b of a node set is ``nodes[b]``.
        cost: (vehicles, 2^n) the cheapest route cost [s] per vehicle and node set (inf: impossible).
        best_to: (vehicles, 2^n, V) the cheapest cost [s] from home through the set ending at each visit.
        visit: (V,) the problem's visit index of every local visit.
        visit_bit: (V,) the node-set bit of every local visit.
    """

    nodes: tuple[int, ...]
    cost: np.ndarray
    best_to: np.ndarray
    visit: np.ndarray
    visit_bit: np.ndarray


def _masks_by_size(n: int) -> list[np.ndarray]:
    """The node sets (bit masks) of ``n`` nodes grouped by their number of nodes."""
    masks = np.arange(1 << n, dtype=np.int64)
    sizes = np.zeros(1 << n, dtype=np.int64)
    for b in range(n):
        sizes += (masks >> b) & 1
    return [masks[sizes == k] for k in range(n + 1)]


def _route_tables(problem: RoutingProblem, nodes: Sequence[int]) -> _RouteTables:
    """Held-Karp for every vehicle and node set at once (see the module docstring, step 1)."""
    node_arr = np.asarray(problem.visit_node, dtype=int)
    nodes = tuple(nodes)
    n = len(nodes)
    per_node = [np.nonzero(node_arr == g)[0] for g in nodes]
    visit = np.concatenate(per_node) if n else np.zeros(0, dtype=np.int64)
    visit_bit = np.concatenate([np.full(len(v), 1 << b, dtype=np.int64) for b, v in enumerate(per_node)]) \
        if n else np.zeros(0, dtype=np.int64)
    rows = visit + 1
    mats = np.stack([np.asarray(problem.costs[d], dtype=float) for d in problem.vehicles])
    from_home = mats[:, 0, rows]  # (D, V)
    to_home = mats[:, rows, 0]  # (D, V)
    between = mats[:, rows[:, None], rows[None, :]]  # (D, V from, V to)
    n_veh, n_vis = from_home.shape
    best_to = np.full((n_veh, 1 << n, n_vis), np.inf)
    best_to[:, visit_bit, np.arange(n_vis)] = from_home
    for size_masks in _masks_by_size(n)[2:]:
        for j in range(n_vis):
            # best_to[S, j] = min_i best_to[S - node(j), i] + between[i, j], for the sets S holding j's node.
            sets = size_masks[(size_masks & visit_bit[j]) != 0]
            best_to[:, sets, j] = (best_to[:, sets ^ visit_bit[j], :] + between[:, None, :, j]).min(axis=2)
    cost = np.min(best_to + to_home[:, None, :], axis=2) if n_vis else np.full((n_veh, 1), np.inf)
    cost[:, 0] = 0.0
    limits = np.asarray([float(problem.limits_s[d]) for d in problem.vehicles])
    cost[cost > limits[:, None] + 1e-6] = np.inf
    return _RouteTables(nodes, cost, best_to, visit, visit_bit)


@dataclass(frozen=True)
class _SizeGroup:
    """Every node set of one size k with all its subsets (private).

    Attributes:
        sets: (m,) the sets (bit masks), ascending.
        rest: (m, 2^k) per set, the set minus each of its subsets.
        subsets: (m, 2^k) per set, each of its subsets.
    """

    sets: np.ndarray
    rest: np.ndarray
    subsets: np.ndarray


@functools.lru_cache(maxsize=HARD_MAX_NODES + 1)  # one entry per size: the polish mixes them
def _size_groups(n: int) -> tuple[_SizeGroup, ...]:
    """The (set, subset) pairs of ``n`` nodes (``3^n`` in all), one group per set size 0..n.

    Sets of one size have equally many subsets, so a convolution over a group is
    a row-wise minimum of an (m, 2^k) array instead of a ragged reduction.
    """
    masks = np.arange(1 << n, dtype=np.int64)
    members = (masks[:, None] >> np.arange(n)) & 1  # (2^n, n)
    size = members.sum(axis=1)
    groups = []
    for k in range(n + 1):
        sets = masks[size == k]
        bit_pos = np.nonzero(members[sets])[1].reshape(len(sets), k)
        pick = (np.arange(1 << k)[:, None] >> np.arange(k)[None, :]) & 1  # (2^k, k): which bits a subset keeps
        subsets = (np.int64(1) << bit_pos) @ pick.T
        groups.append(_SizeGroup(sets, sets[:, None] ^ subsets, subsets))
    return tuple(groups)


def _convolve(prev: np.ndarray, route: np.ndarray, combine: np.ufunc,
              wanted: np.ndarray | None = None) -> np.ndarray:
    """One vehicle more: ``out[S] = min over subsets s of S of combine(prev[S - s], route[s])``.

    For every node set, or only for ``wanted`` sets (all of one size; inf elsewhere).
    """
    groups = _size_groups(int(route.shape[0]).bit_length() - 1)  # route: one value per node set
    out = np.full(prev.shape, np.inf)
    if wanted is None:
        for g in groups:
            out[g.sets] = combine(prev[g.rest], route[g.subsets]).min(axis=1)
        return out
    g = groups[bin(int(wanted[0])).count("1")]
    rows = np.searchsorted(g.sets, wanted)
    out[wanted] = combine(prev[g.rest[rows]], route[g.subsets[rows]]).min(axis=1)
    return out


@dataclass(frozen=True)
class _Split:
    """The split for one makespan cap (private): ``stages[d][S]`` = least total of vehicles 0..d doing S."""

    cap: float
    stages: tuple[np.ndarray, ...]
    capped: np.ndarray  # (vehicles, 2^n) route costs, inf above the cap


def _split(cost: np.ndarray, cap: float, wanted: np.ndarray | None = None) -> _Split:
    """h_cap (module docstring, step 2): for every node set, or the last vehicle only for ``wanted`` sets."""
    capped = np.where(cost <= cap + _CAP_TOL_S, cost, np.inf)
    stages = [capped[0]]
    for d in range(1, cost.shape[0]):
        stages.append(_convolve(stages[-1], capped[d], np.add, wanted if d == cost.shape[0] - 1 else None))
    return _Split(cap, tuple(stages), capped)


def _least_makespan(cost: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """For the ``wanted`` node sets, the least makespan [s] of any split over the vehicles (min-max)."""
    g = cost[0]
    for d in range(1, cost.shape[0]):
        g = _convolve(g, cost[d], np.maximum, wanted if d == cost.shape[0] - 1 else None)
    return g


def _subsets_of(s: int) -> np.ndarray:
    """Every subset of the bit mask ``s``."""
    bits = [1 << b for b in range(s.bit_length()) if s >> b & 1]
    out = np.zeros(1, dtype=np.int64)
    for bit in bits:
        out = np.concatenate([out, out | bit])
    return out


def _recover(split: _Split, full: int) -> list[int]:
    """The node set of each vehicle in a least-total split of ``full`` under the split's cap."""
    n_veh = split.capped.shape[0]
    sets = [0] * n_veh
    mask = full
    for d in range(n_veh - 1, 0, -1):
        sub = _subsets_of(mask)
        vals = split.stages[d - 1][mask ^ sub] + split.capped[d][sub]
        k = int(np.argmin(vals))
        if not math.isclose(float(vals[k]), float(split.stages[d][mask]), rel_tol=1e-12, abs_tol=1e-9):
            raise AssertionError("split recovery failed")
        sets[d] = int(sub[k])
        mask ^= sets[d]
    sets[0] = mask
    return sets


def _route_of(problem: RoutingProblem, tables: _RouteTables, d: int, mask: int) -> tuple[int, ...]:
    """Visit order of vehicle d's cheapest route through node set ``mask`` (backtracking the table)."""
    if mask == 0:
        return ()
    c = np.asarray(problem.costs[problem.vehicles[d]], dtype=float)
    rows = tables.visit + 1
    best_to = tables.best_to[d]
    bit = tables.visit_bit
    seq = [int(np.argmin(best_to[mask] + c[rows, 0]))]
    while mask != int(bit[seq[-1]]):
        prev_mask = mask ^ int(bit[seq[-1]])
        cand = best_to[prev_mask] + c[rows, rows[seq[-1]]]
        cand[(bit & prev_mask) == 0] = np.inf
        seq.append(int(np.argmin(cand)))
        mask = prev_mask
    return tuple(int(tables.visit[k]) for k in reversed(seq))


@dataclass(frozen=True)
class _Best:
    """The best split found so far (private)."""

    value: float
    split: _Split
    node_set: int


def _scan_caps(cost: np.ndarray, targets: np.ndarray, w: float, first: _Best, h_inf: float,
               time_left: Callable[[], float]) -> tuple[_Best, float]:
    """The balanced optimum over the makespan caps (module docstring, step 3), and a lower bound on it.

    ``first`` is an incumbent (the least-total split) whose value bounds the caps
    worth trying. ``h`` (the least total under a cap) never grows with the cap,
    so the caps are searched by bisection: between two evaluated caps with the
    same ``h`` no cap does better than the lower one, and an interval whose least
    cap plus ``w h`` at its upper end reaches the best value is pruned. The lower
    bound equals the value when the search ran to its end; out of time, it is the
    least such bound over what is left.
    """
    if time_left() <= 0:
        return first, min(first.value, h_inf / cost.shape[0] + w * h_inf)  # makespan >= total / vehicles
    start = float(np.min(_least_makespan(cost, targets)[targets]))
    values = np.unique(np.round(cost[np.isfinite(cost)], 9))
    caps = values[values >= start - _CAP_TOL_S]
    last = int(np.searchsorted(caps + w * h_inf, first.value - 1e-12, side="left")) - 1
    if last < 0:
        return first, first.value
    least_total: dict[int, float] = {}
    best = first

    def evaluate(k: int) -> None:
        nonlocal best
        split = _split(cost, float(caps[k]), targets)
        vals = split.stages[-1][targets]
        j = int(np.argmin(vals))
        least_total[k] = float(vals[j])
        value = float(caps[k]) + w * least_total[k]
        if value < best.value - 1e-12:
            best = _Best(value, split, int(targets[j]))

    if time_left() <= 0:
        return best, min(best.value, start + w * h_inf)
    evaluate(0)  # the least makespan: some target splits within it
    if last > 0:
        if time_left() <= 0:
            return best, min(best.value, float(caps[1]) + w * h_inf)
        evaluate(last)
    intervals = [(0, last)] if last > 0 else []
    while intervals:
        lo, hi = intervals.pop()
        floor = float(caps[lo + 1]) + w * least_total[hi] if hi - lo > 1 else math.inf
        if floor >= best.value - 1e-12 or least_total[lo] <= least_total[hi] + 1e-12:
            continue
        if time_left() <= 0:
            left = [float(caps[a + 1]) + w * least_total[b] for a, b in intervals if b - a > 1]
            return best, min([best.value, floor, *left])
        mid = (lo + hi) // 2
        evaluate(mid)
        intervals += [(mid, hi), (lo, mid)]
    return best, best.value


def solve_exact(problem: RoutingProblem, nodes: Sequence[int],
                time_left: Callable[[], float] | None = None) -> RouteResult:
    """The optimum routes within the limits: the most nodes of ``nodes``, then the least objective.

    Nodes left out (when not all fit together) are in ``dropped_nodes``; the
    optimum is over the node sets of that largest size.

    Args:
        time_left: seconds left of a time budget, read after the route tables and the
            least-total split (the first incumbent) and between makespan caps; when it
            reaches 0 the best routes so far are returned with a lower bound and
            ``optimal=False``. None: run to the proven optimum.

    Raises:
        ValueError: more than :data:`HARD_MAX_NODES` nodes.
    """
    nodes = tuple(nodes)
    if len(nodes) > HARD_MAX_NODES:
        raise ValueError(f"solve_exact: {len(nodes)} nodes, more than the {HARD_MAX_NODES} it can handle")
    tables = _route_tables(problem, nodes)
    cost = tables.cost
    # Most nodes first: every node if some split fits them at all (no makespan cap), else the
    # largest node sets that fit.
    full = np.asarray([cost.shape[1] - 1])
    uncapped = _split(cost, math.inf, full)
    targets = full
    if not np.isfinite(uncapped.stages[-1][full[0]]):
        uncapped = _split(cost, math.inf)
        feasible = np.nonzero(np.isfinite(uncapped.stages[-1]))[0]
        sizes = np.array([bin(int(x)).count("1") for x in feasible])
        targets = feasible[sizes == sizes.max()]
    t = int(targets[np.argmin(uncapped.stages[-1][targets])])
    h_inf = float(uncapped.stages[-1][t])
    if problem.objective is Objective.TOTAL_TIME:
        best, bound = _Best(h_inf, uncapped, t), h_inf
    else:
        makespan = max(float(cost[d, s]) for d, s in enumerate(_recover(uncapped, t)))
        first = _Best(makespan + problem.total_time_weight * h_inf, uncapped, t)
        best, bound = _scan_caps(cost, targets, problem.total_time_weight, first, h_inf,
                                 time_left if time_left is not None else lambda: math.inf)
    return _result(problem, tables, best, bound)


def _result(problem: RoutingProblem, tables: _RouteTables, best: _Best, bound: float) -> RouteResult:
    """The routes of ``best`` with their objective, proven optimal when it meets ``bound``."""
    sets = _recover(best.split, best.node_set)
    routes = {name: _route_of(problem, tables, d, sets[d]) for d, name in enumerate(problem.vehicles)}
    costs = {name: problem.route_cost(name, r) for name, r in routes.items()}
    value = problem.value(costs)
    optimal = bound >= value - 1e-9 * max(1.0, value)
    dropped = tuple(g for b, g in enumerate(tables.nodes) if not best.node_set >> b & 1)
    return RouteResult(MappingProxyType(routes), MappingProxyType(costs), value, min(bound, value), dropped,
                       optimal, "exact", 0.0, "optimal" if optimal else "time_limit")
