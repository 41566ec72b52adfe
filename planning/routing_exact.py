"""Exact routing for small instances: Held-Karp per vehicle, then an exact split of the nodes.

Used to prove optima (tests, the benchmark's reference values) and, for
instances of at most :data:`EXACT_MAX_NODES` nodes, as the assignment's proof
of optimality. Complexity: ``2^n * V^2`` per vehicle for the route table and
``3^n`` per vehicle and makespan candidate for the split, so it is meant for
n <= 12 or so.

1. For every vehicle d and node set S: ``r_d(S)``, the cheapest route from
   home through one variant of every node of S and back (dynamic programming
   over (set, last visit); ``inf`` where d may not do a node of S or the
   route exceeds d's limit).
2. For a makespan cap M: ``h_M(S)``, the least total cost of giving disjoint
   subsets of S to the vehicles with every route <= M (subset convolution,
   one vehicle at a time). The balanced optimum is ``min_M (M + w h_M(all))``
   over the route-cost values M (for the optimal routes with makespan M*,
   M* + w h_M*(all) <= opt, and every term is at least the value of a real
   solution). M is scanned upwards from the smallest value and the scan stops
   when M alone reaches the best value found.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from planning.routing import Objective, RouteResult, RoutingProblem

#: The assignment proves optimality with this module up to this many nodes.
EXACT_MAX_NODES = 8
#: Refuse more nodes than this (memory and time grow as 3^n).
HARD_MAX_NODES = 14


@dataclass(frozen=True)
class _Tables:
    nodes: tuple[int, ...]
    cost: np.ndarray  # (vehicles, 2^n) route cost per node set
    last: list[np.ndarray]  # per vehicle (2^n, V) dp table
    visits: tuple[np.ndarray, ...]  # per local node: its visit indices


def _route_tables(problem: RoutingProblem, nodes: Sequence[int]) -> _Tables:
    node_arr = np.asarray(problem.visit_node, dtype=int)
    nodes = tuple(nodes)
    n = len(nodes)
    visits = tuple(np.nonzero(node_arr == g)[0] for g in nodes)
    vis = np.concatenate(visits) if n else np.zeros(0, dtype=int)
    local = np.concatenate([np.full(len(v), k) for k, v in enumerate(visits)]) if n else np.zeros(0, dtype=int)
    n_masks = 1 << n
    out = np.full((len(problem.vehicles), n_masks), np.inf)
    tables = []
    bit = 1 << local
    for d, name in enumerate(problem.vehicles):
        c = np.asarray(problem.costs[name], dtype=float)
        inner = c[np.ix_(vis + 1, vis + 1)]
        dp = np.full((n_masks, len(vis)), np.inf)
        dp[bit, np.arange(len(vis))] = c[0, vis + 1]
        back = c[vis + 1, 0]
        for mask in range(1, n_masks):
            row = dp[mask]
            if not np.any(np.isfinite(row)):
                continue
            out[d, mask] = float(np.min(row + back))
            free = (bit & mask) == 0
            if not np.any(free):
                continue
            cand = np.min(row[:, None] + inner[:, free], axis=0)
            targets = mask | bit[free]
            idx = np.nonzero(free)[0]
            np.minimum.at(dp, (targets, idx), cand)
        out[d, 0] = 0.0
        lim = problem.limits_s[name]
        out[d, out[d] > lim + 1e-6] = np.inf
        tables.append(dp)
    return _Tables(nodes, out, tables, visits)


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (mask, submask) pair, sorted by mask, and the start of each mask's block."""
    masks, subs = [], []
    for mask in range(1 << n):
        s = mask
        while True:
            masks.append(mask)
            subs.append(s)
            if s == 0:
                break
            s = (s - 1) & mask
    m = np.asarray(masks, dtype=np.int64)
    s_ = np.asarray(subs, dtype=np.int64)
    starts = np.searchsorted(m, np.arange(1 << n))
    return m, s_, starts


def _split(cost: np.ndarray, cap: float, pairs: tuple[np.ndarray, np.ndarray, np.ndarray]
           ) -> tuple[np.ndarray, list[np.ndarray]]:
    """h(S) = least total with routes <= cap over all vehicles; also each stage's table for recovery."""
    m, s, starts = pairs
    capped = np.where(cost <= cap + 1e-9, cost, np.inf)
    h = capped[0].copy()
    stages = [h]
    for d in range(1, cost.shape[0]):
        vals = h[m ^ s] + capped[d][s]
        h = np.minimum.reduceat(vals, starts)
        stages.append(h)
    return h, stages


def _recover(cost: np.ndarray, cap: float, stages: list[np.ndarray], full: int) -> list[int]:
    """The node set of each vehicle in an optimal split of ``full``."""
    capped = np.where(cost <= cap + 1e-9, cost, np.inf)
    sets = [0] * cost.shape[0]
    mask = full
    for d in range(cost.shape[0] - 1, 0, -1):
        target = stages[d][mask]
        s = mask
        while True:
            if math.isclose(stages[d - 1][mask ^ s] + capped[d][s], target, rel_tol=1e-12, abs_tol=1e-9):
                sets[d] = s
                mask ^= s
                break
            if s == 0:
                raise AssertionError("split recovery failed")
            s = (s - 1) & mask
    sets[0] = mask
    return sets


def _route_of(problem: RoutingProblem, tables: _Tables, d: int, mask: int) -> tuple[int, ...]:
    """Visit order of vehicle d's optimal route through node set ``mask`` (backtracking the DP)."""
    if mask == 0:
        return ()
    name = problem.vehicles[d]
    c = np.asarray(problem.costs[name], dtype=float)
    dp = tables.last[d]
    vis = np.concatenate(tables.visits)
    local = np.concatenate([np.full(len(v), k) for k, v in enumerate(tables.visits)])
    bit = 1 << local
    end = int(np.argmin(dp[mask] + c[vis + 1, 0]))
    seq = [end]
    while mask != int(bit[seq[-1]]):
        cur = seq[-1]
        prev_mask = mask ^ int(bit[cur])
        cand = dp[prev_mask] + c[vis + 1, vis[cur] + 1]
        cand[(bit & prev_mask) == 0] = np.inf
        prev = int(np.argmin(cand))
        seq.append(prev)
        mask = prev_mask
    return tuple(int(vis[k]) for k in reversed(seq))


def solve_exact(problem: RoutingProblem, nodes: Sequence[int]) -> RouteResult:
    """The proven optimum routes within the limits: the most nodes of ``nodes``, then the least objective.

    Nodes left out (when not all fit together) are in ``dropped_nodes``; the
    optimum is over the node sets of that largest size.

    Raises:
        ValueError: more than :data:`HARD_MAX_NODES` nodes.
    """
    nodes = tuple(nodes)
    if len(nodes) > HARD_MAX_NODES:
        raise ValueError(f"solve_exact: {len(nodes)} nodes, more than the {HARD_MAX_NODES} it can handle")
    tables = _route_tables(problem, nodes)
    cost = tables.cost
    pairs = _pairs(len(nodes))
    w = problem.total_time_weight
    # Most nodes first: the largest node sets that some split fits at all (no makespan cap).
    h_any, stages_any = _split(cost, math.inf, pairs)
    feasible = np.nonzero(np.isfinite(h_any))[0]
    popcount = np.array([bin(int(x)).count("1") for x in feasible])
    most = int(popcount.max())
    targets = feasible[popcount == most]
    best: tuple[float, float, int, list[np.ndarray]]  # value, cap, node set, stages
    if problem.objective is Objective.TOTAL_TIME:
        t = int(targets[np.argmin(h_any[targets])])
        best = (float(h_any[t]), math.inf, t, stages_any)
    else:
        best = (math.inf, math.inf, 0, stages_any)
        for cap in np.unique(np.round(cost[np.isfinite(cost)], 9)):
            if cap >= best[0]:
                break
            h, stages = _split(cost, float(cap), pairs)
            vals = h[targets]
            if np.any(np.isfinite(vals)):
                k = int(np.argmin(vals))
                value = float(cap) + w * float(vals[k])
                if value < best[0] - 1e-12:
                    best = (value, float(cap), int(targets[k]), stages)
    vehicles = problem.vehicles
    full = best[2]
    dropped = tuple(g for b, g in enumerate(nodes) if not full >> b & 1)
    sets = _recover(cost, best[1], best[3], full)
    routes = {name: _route_of(problem, tables, d, sets[d]) for d, name in enumerate(vehicles)}
    costs = {name: problem.route_cost(name, r) for name, r in routes.items()}
    value = problem.value(costs)
    return RouteResult(MappingProxyType(routes), MappingProxyType(costs), value, value, dropped, True,
                       "exact", 0.0, "optimal")
