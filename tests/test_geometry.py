"""planning.geometry: segment and box distances and angle wrapping, against brute force."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from fleet_types import wrap_angle
from planning.geometry import (
    box_contains,
    box_covers,
    box_inside_margin,
    box_outside_margin,
    nearest_box_points,
    segment_closest,
    segment_distance,
)
from planning.min_time import (
    paired_line_times,
    rest_to_rest_time_1d,
    straight_line_min_time,
    straight_line_times,
)
from planning.stl.casadi_backend import CasadiOps
from planning.trajectory import true_runs

RNG = np.random.default_rng(7)


def _brute_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    s = np.linspace(0.0, 1.0, 20001)
    q = a + s[:, None] * (b - a)
    return np.array([np.min(np.linalg.norm(q - x, axis=1)) for x in p])


@pytest.mark.parametrize("trial", range(5))
def test_segment_distance_matches_dense_sampling(trial: int) -> None:
    a, b = RNG.uniform(-5, 5, 3), RNG.uniform(-5, 5, 3)
    p = RNG.uniform(-8, 8, (50, 3))
    d = segment_distance(p, a, b)
    # the dense samples are at most |ab| / 40000 from the true closest point
    assert np.allclose(d, _brute_segment_distance(p, a, b), atol=np.linalg.norm(b - a) / 20000 + 1e-9)
    q = segment_closest(p, a, b)
    assert np.allclose(np.linalg.norm(p - q, axis=1), d, atol=1e-9)


def test_segment_distance_single_point_and_degenerate_segment() -> None:
    assert segment_distance((0.0, 3.0, 0.0), (0, 0, 0), (10, 0, 0)) == pytest.approx([3.0])
    assert segment_distance((13.0, 4.0, 0.0), (0, 0, 0), (10, 0, 0)) == pytest.approx([5.0])
    # a zero-length segment is its point, not a division by zero
    assert segment_distance((3.0, 4.0, 0.0), (0, 0, 0), (0, 0, 0)) == pytest.approx([5.0])


def test_segment_distance_casadi_backend_agrees_with_numpy() -> None:
    a, b = (1.0, -2.0, 0.5), (4.0, 3.0, 2.0)
    p = RNG.uniform(-5, 5, (30, 3))
    x = ca.SX.sym("x", 30, 3)
    f = ca.Function("d", [x], [segment_distance(x, a, b, CasadiOps)])
    assert np.allclose(np.asarray(f(p)).ravel(), segment_distance(p, a, b), atol=1e-9)
    # and has a gradient: d/dp of the distance is the unit vector from the segment to p
    g = ca.Function("g", [x], [ca.jacobian(ca.sum1(segment_distance(x, a, b, CasadiOps)), x)])
    grad = np.asarray(g(p)).reshape(3, 30).T
    unit = (p - segment_closest(p, a, b)) / segment_distance(p, a, b)[:, None]
    assert np.allclose(grad, unit, atol=1e-6)


def test_box_margins_sign_and_value() -> None:
    lo, hi = (0.0, 0.0, 0.0), (2.0, 4.0, 6.0)
    p = RNG.uniform(-3, 9, (400, 3))
    inside = np.all((p > lo) & (p < hi), axis=1)
    m_in = box_inside_margin(p, lo, hi)
    m_out = box_outside_margin(p, lo, hi)
    assert np.array_equal(m_in > 0, inside)
    assert np.array_equal(m_out < 0, inside)
    # inside: both are the distance to the nearest face, with opposite signs
    assert np.allclose(m_in[inside], -m_out[inside])
    assert box_inside_margin((1.0, 1.0, 1.0), lo, hi) == pytest.approx([1.0])
    assert box_outside_margin((5.0, 1.0, 1.0), lo, hi) == pytest.approx([3.0])


def test_box_predicates() -> None:
    lo, hi = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
    assert box_contains((1.0, 0.5, 0.5), lo, hi)
    assert not box_contains((1.0, 0.5, 0.5), lo, hi, strict=True)
    assert not box_contains((0.95, 0.5, 0.5), lo, hi, margin_m=0.1)
    assert box_covers(lo, hi, (0.2, 0.2, 0.2), (1.0, 0.5, 0.5))
    assert not box_covers(lo, hi, (0.2, 0.2, 0.2), (1.1, 0.5, 0.5))


@pytest.mark.parametrize("trial", range(5))
def test_nearest_box_points_realise_the_box_distance(trial: int) -> None:
    alo = RNG.uniform(-5, 5, 3)
    blo = RNG.uniform(-5, 5, 3)
    ahi, bhi = alo + RNG.uniform(0.1, 3, 3), blo + RNG.uniform(0.1, 3, 3)
    pa, pb = nearest_box_points(alo, ahi, blo, bhi)
    assert np.all(pa >= alo - 1e-12) and np.all(pa <= ahi + 1e-12)
    assert np.all(pb >= blo - 1e-12) and np.all(pb <= bhi + 1e-12)
    # per axis the gap between intervals, 0 where they overlap
    gap = np.maximum(0.0, np.maximum(alo - bhi, blo - ahi))
    assert np.linalg.norm(pa - pb) == pytest.approx(np.linalg.norm(gap))


def test_wrap_angle_range_and_equivalence() -> None:
    x = RNG.uniform(-50, 50, 1000)
    w = wrap_angle(x)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    assert np.allclose(np.cos(w), np.cos(x)) and np.allclose(np.sin(w), np.sin(x))
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)
    assert isinstance(wrap_angle(7.0), float)


def test_rest_to_rest_times_agree() -> None:
    v, a = (1.0, 2.0, 0.5), (1.0, 1.5, 0.8)
    p = RNG.uniform(-5, 5, (20, 3))
    q = RNG.uniform(-5, 5, (20, 3))
    every = straight_line_times(p, q, v, a)
    assert np.allclose(paired_line_times(p, q, v, a), np.diag(every))
    assert every[3, 5] == pytest.approx(straight_line_min_time(p[3], q[5], v, a))
    # one axis moving: the straight line is that axis' rest-to-rest time
    assert straight_line_min_time((0, 0, 0), (0, 3.0, 0), v, a) == pytest.approx(rest_to_rest_time_1d(3.0, 2.0, 1.5))


def test_true_runs_match_a_scan() -> None:
    for _ in range(200):
        mask = RNG.random(int(RNG.integers(0, 30))) < 0.6
        runs, k = [], 0
        while k < mask.size:
            if mask[k]:
                j = k
                while j + 1 < mask.size and mask[j + 1]:
                    j += 1
                runs.append((k, j))
                k = j
            k += 1
        assert true_runs(mask) == runs
