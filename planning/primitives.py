"""Minimum-time motion primitives for a double integrator with box limits.

Each vehicle is a double integrator per ENU axis with symmetric bounds
``|v_j| <= V_j`` and ``|a_j| <= A_j`` (the paper's model S^(j)). Two families
of closed forms live here:

* the rest-to-rest minimum times (one axis, the max over the axes, the
  straight line) are in :mod:`planning.min_time`, the one home of minimum
  times;
* :class:`GridProfile` (timed by :func:`planning.min_time.straight_line_min_time`): what the seed
  actually flies. The vehicle moves on the straight segment ``p0 -> p1`` with
  one trapezoidal profile of a path parameter ``s in [0, 1]``; axis ``j``
  moves ``s * D_j``, so the path stays straight (which makes the obstacle
  test of a segment exact) and every axis is slowed to the one that binds.
  This is a 1D problem with effective limits ``min_j V_j/|D_j|`` and
  ``min_j A_j/|D_j|``; it equals the per-axis max whenever the same axis
  binds velocity and acceleration (e.g. equal limits on all axes).

Why not the Mueller/Hehn/D'Andrea quintic segments the paper cites? They
minimise jerk for a *fixed* duration and need a feasibility search for the
time; for a double integrator under box limits the trapezoid is the exact
minimum-time answer in closed form, and the seed only has to be feasible.

:class:`GridProfile` additionally snaps the profile to the sampling grid: the
acceleration switches only at sample instants, so the sampled seed satisfies
the planner's discrete model ``p[k+1] = p[k] + v[k] dt + a[k] dt^2/2``
exactly (zero multiple-shooting defects for the optimizer's warm start).

:class:`Router` adds obstacle avoidance: a shortest path on the visibility
graph of the corners (and edge midpoints) of the obstacle boxes inflated by a
margin. The vehicle stops at each corner waypoint (rest-to-rest legs), which
is slower than flying through but feasible by construction.

All positions are [m; scenario ENU], times [s], limits [m/s], [m/s^2].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path

from planning.min_time import effective_line_limits, rest_to_rest_time_1d
from planning.scenario import Box

_EPS = 1e-12


@dataclass(frozen=True)
class GridProfile:
    """A rest-to-rest straight-line trapezoid whose switches fall on the sample grid.

    The path parameter accelerates for ``accel_steps`` samples, coasts, and
    decelerates for ``accel_steps`` samples; ``n_steps`` intervals of ``dt_s``
    in total (``accel_steps == 0`` only for a pure hold).

    Attributes:
        p0_enu_m: start [m; ENU].
        p1_enu_m: end [m; ENU].
        n_steps: duration in sampling intervals.
        accel_steps: length of the acceleration (and deceleration) phase in intervals.
        dt_s: sampling period [s].
    """

    p0_enu_m: tuple[float, float, float]
    p1_enu_m: tuple[float, float, float]
    n_steps: int
    accel_steps: int
    dt_s: float

    @property
    def duration_s(self) -> float:
        """Duration [s]."""
        return self.n_steps * self.dt_s

    @property
    def path_acceleration(self) -> float:
        """Acceleration of the path parameter s [1/s^2] during the first phase."""
        if self.accel_steps == 0:
            return 0.0
        m, n, h = self.accel_steps, self.n_steps, self.dt_s
        return 1.0 / (m * (n - m) * h * h)

    def sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States at the ``n_steps + 1`` knots: position, velocity, acceleration, each (n+1, 3).

        Acceleration row k is held over [t_k, t_k+1); the last row is zero
        (the vehicle is at rest at ``p1``).
        """
        p0 = np.asarray(self.p0_enu_m, dtype=float)
        delta = np.asarray(self.p1_enu_m, dtype=float) - p0
        n, m, h = self.n_steps, self.accel_steps, self.dt_s
        k = np.arange(n + 1, dtype=float)
        if m == 0:
            s = np.zeros(n + 1)
            sd = np.zeros(n + 1)
            sdd = np.zeros(n + 1)
        else:
            a = self.path_acceleration
            t = k * h
            t_acc = m * h
            t_dec = (n - m) * h
            t_end = n * h
            v_c = a * t_acc
            s = np.where(
                t <= t_acc,
                0.5 * a * t * t,
                np.where(t <= t_dec, 0.5 * a * t_acc**2 + v_c * (t - t_acc), 1.0 - 0.5 * a * (t_end - t) ** 2),
            )
            sd = np.where(t <= t_acc, a * t, np.where(t <= t_dec, v_c, a * (t_end - t)))
            sdd = np.where(k < m, a, np.where(k < n - m, 0.0, -a))
            sdd[-1] = 0.0
            s[-1], sd[-1] = 1.0, 0.0
        pos = p0[None, :] + s[:, None] * delta[None, :]
        vel = sd[:, None] * delta[None, :]
        acc = sdd[:, None] * delta[None, :]
        return pos, vel, acc


def grid_profile(
    p0_enu_m: Sequence[float],
    p1_enu_m: Sequence[float],
    max_velocity_mps: Sequence[float],
    max_acceleration_mps2: Sequence[float],
    dt_s: float,
    min_steps: int = 0,
) -> GridProfile:
    """The shortest grid-snapped straight-line profile lasting at least ``min_steps`` intervals.

    Among the feasible acceleration phases it takes the longest one (the
    gentlest acceleration that still respects the speed limit), so a profile
    stretched beyond its minimum duration flies smoothly rather than
    bang-coast-bang.
    """
    p0 = tuple(float(x) for x in p0_enu_m)
    p1 = tuple(float(x) for x in p1_enu_m)
    delta = np.asarray(p1) - np.asarray(p0)
    v_s, a_s = effective_line_limits(delta, max_velocity_mps, max_acceleration_mps2)
    if math.isinf(v_s):
        return GridProfile(p0, p1, max(0, int(min_steps)), 0, dt_s)  # type: ignore[arg-type]
    k_v = 1.0 / (v_s * dt_s)  # need n - m >= k_v
    k_a = 1.0 / (a_s * dt_s * dt_s)  # need m (n - m) >= k_a
    n = max(int(min_steps), int(math.ceil(rest_to_rest_time_1d(1.0, v_s, a_s) / dt_s - 1e-9)), 2)
    while True:
        disc = n * n - 4.0 * k_a
        if disc >= 0:
            m_lo = max(1, int(math.ceil((n - math.sqrt(disc)) / 2.0 - 1e-9)))
            m_hi = min(n // 2, int(math.floor(n - k_v + 1e-9)))
            # Guard the rounding tolerance: keep only phases that truly satisfy both limits.
            while m_hi >= m_lo and (m_hi * (n - m_hi) < k_a * (1 - 1e-12) or n - m_hi < k_v * (1 - 1e-12)):
                m_hi -= 1
            if m_lo <= m_hi:
                return GridProfile(p0, p1, n, m_hi, dt_s)  # type: ignore[arg-type]
        n += 1


def grid_steps(
    delta_m: np.ndarray, max_velocity_mps: Sequence[float], max_acceleration_mps2: Sequence[float], dt_s: float
) -> np.ndarray:
    """``grid_profile(p, p + delta[i], ...).n_steps`` for every row i at once [intervals].

    The same arithmetic as :func:`grid_profile` with ``min_steps = 0``, on
    arrays: the edge costs time thousands of legs per vehicle, and the legs'
    geometry does not depend on the vehicle (only this timing does).

    Args:
        delta_m: (M, 3) leg displacements [m; ENU].
        max_velocity_mps, max_acceleration_mps2: per-axis limits [m/s], [m/s^2].
        dt_s: sampling period [s].

    Returns:
        (M,) int durations in sampling intervals (0 for a leg that does not move).
    """
    d = np.abs(np.asarray(delta_m, dtype=float)).reshape(-1, 3)
    v = np.asarray(max_velocity_mps, dtype=float)
    a = np.asarray(max_acceleration_mps2, dtype=float)
    moving = d > _EPS
    out = np.zeros(d.shape[0], dtype=np.int64)
    rows = np.nonzero(np.any(moving, axis=1))[0]
    if rows.size == 0:
        return out
    d, moving = d[rows], moving[rows]
    with np.errstate(divide="ignore"):
        v_s = np.min(np.where(moving, v / d, np.inf), axis=1)
        a_s = np.min(np.where(moving, a / d, np.inf), axis=1)
    k_v = 1.0 / (v_s * dt_s)
    k_a = 1.0 / (a_s * dt_s * dt_s)
    t_min = np.where(1.0 <= v_s * v_s / a_s, 2.0 * np.sqrt(1.0 / a_s), 1.0 / v_s + v_s / a_s)
    n = np.maximum(np.ceil(t_min / dt_s - 1e-9), 2.0)
    steps = np.zeros(rows.size)
    todo = np.arange(rows.size)
    while todo.size:
        nn, ka, kv = n[todo], k_a[todo], k_v[todo]
        disc = nn * nn - 4.0 * ka
        root = np.sqrt(np.maximum(disc, 0.0))
        m_lo = np.maximum(1.0, np.ceil((nn - root) / 2.0 - 1e-9))
        m_hi = np.minimum(np.floor(nn / 2.0), np.floor(nn - kv + 1e-9))
        while True:  # the rounding guard of grid_profile, on every row at once
            bad = (m_hi >= m_lo) & ((m_hi * (nn - m_hi) < ka * (1 - 1e-12)) | (nn - m_hi < kv * (1 - 1e-12)))
            if not np.any(bad):
                break
            m_hi = m_hi - bad
        found = (disc >= 0) & (m_lo <= m_hi)
        steps[todo[found]] = nn[found]
        todo = todo[~found]
        n[todo] += 1.0
    out[rows] = steps.astype(np.int64)
    return out


# --------------------------------------------------------------------------- obstacles


def segments_hit_boxes(
    p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Whether each segment ``p0[i] -> p1[i]`` meets the open box ``(lo[i, b], hi[i, b])``.

    Args:
        p0, p1: (M, 3) segment ends [m; ENU].
        lo, hi: (M, B, 3) or (B, 3) box corners [m; ENU].

    Returns:
        (M, B) booleans (slab test; touching the boundary does not count).
    """
    p0 = np.asarray(p0, dtype=float)[:, None, :]
    d = np.asarray(p1, dtype=float)[:, None, :] - p0
    lo = np.broadcast_to(lo, (p0.shape[0],) + np.shape(lo)[-2:])
    hi = np.broadcast_to(hi, (p0.shape[0],) + np.shape(hi)[-2:])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_a = (lo - p0) / d
        t_b = (hi - p0) / d
    t_in = np.minimum(t_a, t_b)
    t_out = np.maximum(t_a, t_b)
    parallel = np.abs(d) < _EPS
    inside_slab = (p0 > lo) & (p0 < hi)
    t_in = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), t_in)
    t_out = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), t_out)
    enter = np.max(t_in, axis=2)
    leave = np.min(t_out, axis=2)
    lo_t = np.maximum(enter, 0.0)
    hi_t = np.minimum(leave, 1.0)
    return np.asarray(hi_t - lo_t > 1e-9, dtype=bool)


class Router:
    """Obstacle-avoiding waypoint paths between points of one scenario (built once, queried many times).

    The free space is the workspace minus the obstacle boxes inflated by
    ``margin_m``. A straight segment is used when it is free; otherwise the
    shortest (by length) path on the visibility graph of the inflated boxes'
    corners and edge midpoints (pushed ``clearance_m`` further out). An
    endpoint that lies within ``margin_m`` of an obstacle (a target hugging
    the tower) is allowed: that obstacle is then tested without inflation for
    the segments touching that endpoint. When no free path exists the
    straight segment is returned (the optimizer has to repair it).
    """

    def __init__(
        self,
        workspace: Box,
        obstacles: Sequence[Box],
        margin_m: float = 0.3,
        clearance_m: float = 0.05,
    ) -> None:
        self._lo = np.asarray([b.lo for b in obstacles], dtype=float).reshape(-1, 3)
        self._hi = np.asarray([b.hi for b in obstacles], dtype=float).reshape(-1, 3)
        self._margin = float(margin_m)
        self._corners = self._candidates(workspace, margin_m + clearance_m)
        n = self._corners.shape[0]
        ii, jj = np.triu_indices(n, k=1)
        free = ~self._blocked(self._corners[ii], self._corners[jj])
        length = np.linalg.norm(self._corners[jj] - self._corners[ii], axis=1)
        # The corner graph as edge lists (both directions); each query adds its two endpoints.
        w = np.maximum(length[free], 1e-9)
        self._edges = (np.concatenate([ii[free], jj[free]]), np.concatenate([jj[free], ii[free]]),
                       np.concatenate([w, w]))
        self._cache: dict[tuple[tuple[float, ...], tuple[float, ...]], tuple[tuple[float, float, float], ...]] = {}
        self._seen: dict[tuple[float, float, float], tuple[np.ndarray, np.ndarray]] = {}
        self._apsp: tuple[np.ndarray, np.ndarray] | None = None

    def _candidates(self, workspace: Box, pad: float) -> np.ndarray:
        if self._lo.shape[0] == 0:
            return np.zeros((0, 3))
        pts: list[np.ndarray] = []
        for lo, hi in zip(self._lo - pad, self._hi + pad, strict=True):
            mid = (lo + hi) / 2
            levels = np.stack([lo, mid, hi])  # 3 levels per axis -> corners, edge and face midpoints
            grid = np.array(np.meshgrid(levels[:, 0], levels[:, 1], levels[:, 2], indexing="ij")).reshape(3, -1).T
            pts.append(grid)
        cand = np.vstack(pts)
        ws_lo, ws_hi = np.asarray(workspace.lo) + 1e-6, np.asarray(workspace.hi) - 1e-6
        in_ws = np.all((cand >= ws_lo) & (cand <= ws_hi), axis=1)
        inside_obstacle = np.any(
            np.all((cand[:, None, :] > self._lo - self._margin) & (cand[:, None, :] < self._hi + self._margin), axis=2),
            axis=1,
        )
        return np.unique(cand[in_ws & ~inside_obstacle], axis=0)

    def _blocked(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(M,) whether segment a[i] -> b[i] enters an (inflated) obstacle."""
        if self._lo.shape[0] == 0 or a.shape[0] == 0:
            return np.zeros(a.shape[0], dtype=bool)
        m = self._margin
        lo_m, hi_m = self._lo - m, self._hi + m
        # Only the (segment, box) pairs whose bounding boxes overlap can meet: test those exactly.
        seg_lo, seg_hi = np.minimum(a, b), np.maximum(a, b)
        seg, box = np.nonzero(np.all((seg_lo[:, None, :] < hi_m[None]) & (seg_hi[:, None, :] > lo_m[None]), axis=2))
        out = np.zeros(a.shape[0], dtype=bool)
        if seg.size == 0:
            return out
        pa, pb, blo, bhi = a[seg], b[seg], lo_m[box], hi_m[box]
        near = np.all((pa > blo) & (pa < bhi), axis=1) | np.all((pb > blo) & (pb < bhi), axis=1)
        lo = np.where(near[:, None], self._lo[box], blo)[:, None, :]
        hi = np.where(near[:, None], self._hi[box], bhi)[:, None, :]
        out[seg[segments_hit_boxes(pa, pb, lo, hi)[:, 0]]] = True
        return out

    def path(
        self, a: Sequence[float], b: Sequence[float]
    ) -> tuple[tuple[float, float, float], ...]:
        """Waypoints [m; ENU] from ``a`` to ``b``, both included (cached)."""
        key = (tuple(float(x) for x in a), tuple(float(x) for x in b))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        out = self._search(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        self._cache[key] = out
        return out

    def paths(self, pairs: Sequence[tuple[Sequence[float], Sequence[float]]]) -> list[tuple[tuple[float, float, float], ...]]:
        """:meth:`path` of every ``(a, b)`` pair, with one vectorised free-segment test for the new ones."""
        keys = [(tuple(float(x) for x in a), tuple(float(x) for x in b)) for a, b in pairs]
        new = list(dict.fromkeys(k for k in keys if k not in self._cache))
        if new:
            a = np.asarray([k[0] for k in new], dtype=float).reshape(-1, 3)
            b = np.asarray([k[1] for k in new], dtype=float).reshape(-1, 3)
            free = ~self._blocked(a, b) | np.all(np.isclose(a, b), axis=1)
            if self._corners.shape[0]:
                self._see(np.vstack([a[~free], b[~free]]))
            for k, is_free, pa, pb in zip(new, free, a, b, strict=True):
                self._cache[k] = (k[0], k[1]) if is_free else self._search(pa, pb, checked=True)  # type: ignore[assignment]
        return [self._cache[k] for k in keys]

    def _corner_paths(self) -> tuple[np.ndarray, np.ndarray]:
        """All-pairs shortest distances [m] and predecessors on the corner graph (computed once)."""
        if self._apsp is None:
            n = self._corners.shape[0]
            graph = sp.csr_matrix((self._edges[2], (self._edges[0], self._edges[1])), shape=(n, n))
            dist, pred = shortest_path(graph, method="D", directed=False, return_predecessors=True)
            self._apsp = (np.asarray(dist, dtype=float), np.asarray(pred))
        return self._apsp

    def _search(self, a: np.ndarray, b: np.ndarray, checked: bool = False) -> tuple[tuple[float, float, float], ...]:
        """The shortest path a -> corner i -> ... -> corner j -> b over the corners visible from each end.

        ``checked``: the caller already knows the straight segment is blocked.
        """
        direct = (_vec(a), _vec(b))
        if self._corners.shape[0] == 0 or (not checked and (np.allclose(a, b) or self.is_free(a, b))):
            return direct
        free_a, dist_a = self._visible(a)
        free_b, dist_b = self._visible(b)
        if free_a.size == 0 or free_b.size == 0:
            return direct
        dist, pred = self._corner_paths()
        total = dist_a[:, None] + dist[np.ix_(free_a, free_b)] + dist_b[None, :]
        k = int(np.argmin(total))
        if not math.isfinite(float(total.flat[k])):
            return direct
        i, j = int(free_a[k // free_b.size]), int(free_b[k % free_b.size])
        chain = [j]
        while chain[-1] != i:
            chain.append(int(pred[i, chain[-1]]))
        return (direct[0], *(_vec(self._corners[c]) for c in reversed(chain)), direct[1])

    def _see(self, points: np.ndarray, chunk_segments: int = 20000) -> None:
        """Fill the visibility cache of :meth:`_visible` for many points, in vectorised chunks."""
        todo = list(dict.fromkeys(_vec(p) for p in points if _vec(p) not in self._seen))
        n = self._corners.shape[0]
        if not todo or n == 0:
            return
        per = max(1, chunk_segments // n)
        for s in range(0, len(todo), per):
            pts = np.asarray(todo[s:s + per], dtype=float)
            blocked = self._blocked(np.repeat(pts, n, axis=0), np.tile(self._corners, (pts.shape[0], 1)))
            for key, p, row in zip(todo[s:s + per], pts, blocked.reshape(pts.shape[0], n), strict=True):
                free = np.nonzero(~row)[0]
                dist = np.maximum(np.linalg.norm(self._corners[free] - p[None, :], axis=1), 1e-9)
                self._seen[key] = (free, dist)

    def _visible(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The corners visible from ``p`` and their distances [m] (cached: endpoints recur across queries)."""
        key = _vec(p)
        hit = self._seen.get(key)
        if hit is None:
            n = self._corners.shape[0]
            rep = np.repeat(p[None, :], n, axis=0)
            free = np.nonzero(~self._blocked(rep, self._corners))[0]
            dist = np.maximum(np.linalg.norm(self._corners[free] - p[None, :], axis=1), 1e-9)
            hit = self._seen[key] = (free, dist)
        return hit

    def is_free(self, a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> bool:
        """Whether the straight segment a -> b avoids every inflated obstacle."""
        return not bool(self._blocked(np.asarray([a], float), np.asarray([b], float))[0])


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))
