"""Closed-form minimum times, grid-snapped profiles and the obstacle router."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planning.min_time import axis_min_time, rest_to_rest_time_1d, straight_line_min_time
from planning.primitives import Router, grid_profile, grid_steps, segments_hit_boxes
from planning.scenario import Box


def test_triangular_profile_time() -> None:
    # 0.5 m at V=1, A=1: never reaches V (needs 1 m), so t = 2 sqrt(D/A).
    assert rest_to_rest_time_1d(0.5, 1.0, 1.0) == pytest.approx(2 * math.sqrt(0.5))
    assert rest_to_rest_time_1d(-0.5, 1.0, 1.0) == pytest.approx(2 * math.sqrt(0.5))


def test_trapezoidal_profile_time() -> None:
    # 4 m at V=1, A=1: accelerate 1 s (0.5 m), coast 3 s, brake 1 s -> 5 s = D/V + V/A.
    assert rest_to_rest_time_1d(4.0, 1.0, 1.0) == pytest.approx(5.0)
    assert rest_to_rest_time_1d(3.0, 0.7, 0.7) == pytest.approx(3.0 / 0.7 + 1.0)


def test_profiles_meet_at_the_switch_distance() -> None:
    d = 0.7 * 0.7 / 0.7
    assert rest_to_rest_time_1d(d, 0.7, 0.7) == pytest.approx(2 * math.sqrt(d / 0.7))
    assert rest_to_rest_time_1d(d, 0.7, 0.7) == pytest.approx(d / 0.7 + 1.0)


def test_three_axes_take_the_slowest_axis() -> None:
    t = axis_min_time((0, 0, 0), (4.0, 0.5, 0.0), (1.0, 1.0, 1.0), (1.0, 1.0, 1.0))
    assert t == pytest.approx(5.0)
    # Equal limits on every axis: the synchronised straight line is as fast.
    assert straight_line_min_time((0, 0, 0), (4.0, 0.5, 0.0), (1, 1, 1), (1, 1, 1)) == pytest.approx(5.0)


def test_straight_line_is_never_faster_than_independent_axes() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        p1 = rng.uniform(-5, 5, 3).tolist()
        v = rng.uniform(0.3, 2, 3).tolist()
        a = rng.uniform(0.3, 2, 3).tolist()
        assert straight_line_min_time((0, 0, 0), p1, v, a) >= axis_min_time((0, 0, 0), p1, v, a) - 1e-12


@pytest.mark.parametrize("delta", [(4.0, 2.0, 0.0), (0.3, -0.2, 0.1), (0.0, 0.0, 7.0), (-2.0, 5.0, 1.0)])
def test_grid_profile_respects_limits_and_discrete_model(delta: tuple[float, float, float]) -> None:
    vmax, amax, dt = (1.0, 0.7, 0.9), (1.0, 0.7, 0.5), 0.05
    prof = grid_profile((1.0, 1.0, 1.0), tuple(1.0 + d for d in delta), vmax, amax, dt)
    p, v, a = prof.sample()
    assert p.shape == (prof.n_steps + 1, 3)
    assert np.allclose(p[0], 1.0) and np.allclose(p[-1], np.asarray(delta) + 1.0)
    assert np.allclose(v[0], 0) and np.allclose(v[-1], 0)
    assert np.all(np.abs(v) <= np.asarray(vmax) + 1e-9)
    assert np.all(np.abs(a) <= np.asarray(amax) + 1e-9)
    # Acceleration held over each step reproduces the next knot exactly.
    assert np.allclose(p[1:], p[:-1] + v[:-1] * dt + 0.5 * a[:-1] * dt * dt, atol=1e-12)
    assert np.allclose(v[1:], v[:-1] + a[:-1] * dt, atol=1e-12)
    # At most a few steps slower than the continuous minimum time.
    t_min = straight_line_min_time((0, 0, 0), delta, vmax, amax)
    assert t_min - 1e-9 <= prof.duration_s <= t_min + 3 * dt


def test_grid_profile_stretches_to_min_steps() -> None:
    prof = grid_profile((0, 0, 0), (1.0, 0, 0), (1, 1, 1), (1, 1, 1), 0.05, min_steps=200)
    assert prof.n_steps == 200
    _, v, a = prof.sample()
    assert np.max(np.abs(a)) < 0.2  # gentle: the longest feasible acceleration phase


def test_segment_box_intersection() -> None:
    lo, hi = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]])
    p0 = np.array([[-1, 0.5, 0.5], [-1, 2.0, 0.5], [0.5, 0.5, 2.0], [-1, -1, -1], [-1, 1.0, 0.5]])
    p1 = np.array([[2, 0.5, 0.5], [2, 2.0, 0.5], [0.5, 0.5, 1.5], [2, 2, 2], [2, 1.0, 0.5]])
    hit = segments_hit_boxes(p0, p1, lo, hi)[:, 0]
    assert hit.tolist() == [True, False, False, True, False]  # the last one only touches a face


def test_router_goes_around_a_box_and_keeps_the_margin() -> None:
    ws = Box("ws", (0, 0, 0), (10, 10, 10))
    tower = Box("tower", (4, 4, 0), (6, 6, 8))
    r = Router(ws, [tower], margin_m=0.3)
    path = r.path((1, 5, 2), (9, 5, 2))
    assert len(path) > 2
    pts = np.asarray(path)
    inflated_lo = np.asarray(tower.lo) - 0.3
    inflated_hi = np.asarray(tower.hi) + 0.3
    hits = segments_hit_boxes(pts[:-1], pts[1:], inflated_lo[None], inflated_hi[None])
    assert not hits.any()
    assert np.all(pts >= 0) and np.all(pts <= 10)
    assert r.path((1, 1, 2), (1, 9, 2)) == ((1.0, 1.0, 2.0), (1.0, 9.0, 2.0))  # free: straight


def test_grid_steps_equal_grid_profile_on_random_legs() -> None:
    # The vectorised timing of the edge costs must agree with the seed's own profile, leg by leg.
    rng = np.random.default_rng(7)
    for _ in range(20):
        v = rng.uniform(0.2, 3.0, 3)
        a = rng.uniform(0.2, 3.0, 3)
        dt = float(rng.choice([0.05, 0.1, 0.2, 0.5]))
        delta = rng.normal(0, 10, (60, 3)) * (rng.uniform(size=(60, 3)) < 0.8)  # some axes still
        delta[0] = 0.0
        delta[1] = [1e-3, 0.0, 0.0]
        got = grid_steps(delta, v, a, dt)
        want = [grid_profile((0.0, 0.0, 0.0), tuple(d), v, a, dt).n_steps for d in delta]
        assert got.tolist() == want


def _random_field(rng: np.random.Generator, n_boxes: int) -> tuple[Box, list[Box]]:
    boxes = []
    for _ in range(n_boxes):
        lo = rng.uniform([0, 0, 0], [18, 18, 4])
        boxes.append(Box(f"b{len(boxes)}", tuple(lo), tuple(lo + rng.uniform(0.5, 3.0, 3))))
    return Box("ws", (0.0, 0.0, 0.0), (20.0, 20.0, 8.0)), boxes


def test_router_paths_are_free_and_as_short_as_the_graph_search() -> None:
    # The all-pairs corner distances answer each query; compare with a plain Dijkstra on the
    # corner graph plus both ends, on random fields, and check every leg is free.
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(3)
    routed = 0
    for _ in range(6):
        ws, boxes = _random_field(rng, 6)
        r = Router(ws, boxes, margin_m=0.3)
        corners = r._corners
        n = corners.shape[0]
        pairs = [(tuple(rng.uniform(ws.lo, ws.hi)), tuple(rng.uniform(ws.lo, ws.hi))) for _ in range(40)]
        pairs = [(a, b) for a, b in pairs if not any(bx.contains(a, -0.3) or bx.contains(b, -0.3) for bx in boxes)]
        for (a, b), path in zip(pairs, r.paths(pairs), strict=True):
            assert path[0] == a and path[-1] == b
            if len(path) == 2:
                continue
            routed += 1
            assert all(r.is_free(p, q) for p, q in zip(path[:-1], path[1:], strict=True))
            nodes = np.vstack([corners, a, b])
            ii, jj = np.triu_indices(n + 2, k=1)
            free = ~r._blocked(nodes[ii], nodes[jj]) & ~((ii == n) & (jj == n + 1))
            w = np.zeros((n + 2, n + 2))
            w[ii[free], jj[free]] = np.linalg.norm(nodes[ii[free]] - nodes[jj[free]], axis=1)
            w = w + w.T
            best = dijkstra(csr_matrix(w), indices=n)[n + 1]
            length = sum(math.dist(p, q) for p, q in zip(path[:-1], path[1:], strict=True))
            assert length == pytest.approx(best, abs=1e-5)
            break  # one routed query per field keeps the O(n^2) reference cheap
    assert routed >= 3
