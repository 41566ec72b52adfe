"""One home for the mission's geometry: segments and boxes (angles: fleet_types.wrap_angle).

Every function works on points in scenario ENU metres, vectorised over rows
of an ``(n, 3)`` array (a single ``(3,)`` point is accepted and treated as one
row). Robustness conventions are the STL's (docs/stl.md): "inside a box" is
the distance to the nearest face (negative outside), "outside a box" its
negation's dual, the largest distance beyond a face (negative inside).

The segment functions are written against an array backend (the ``ops`` of
:mod:`planning.stl.ops`), so the same arithmetic serves the numpy evaluators
and CasADi expressions with their gradients (pass the CasADi backend).
Minimum flight times live in :mod:`planning.min_time`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from planning.stl.ops import NumpyOps

#: Squared segment lengths below this count as a point (a degenerate segment).
_DEGENERATE_SQ_M2 = 1e-24


def _rows(points: Any) -> np.ndarray:
    return np.asarray(points, dtype=float).reshape(-1, 3)


def segment_parameter(points: Any, a: Sequence[float], b: Sequence[float], ops: Any = NumpyOps) -> Any:
    """Parameter s in [0, 1] of the point of segment a-b closest to each row of ``points``.

    ``points`` is an (n, 3) matrix of the backend ``ops``; ``a``, ``b`` are fixed
    points [m; ENU]. A zero-length segment gives s = 0 (the point ``a``).
    """
    d = tuple(float(y) - float(x) for x, y in zip(a, b, strict=True))
    dd = sum(c * c for c in d)
    rel = ops.sub_point(points, tuple(float(x) for x in a))
    if dd <= _DEGENERATE_SQ_M2:
        return ops.clip(ops.dot_rows(rel, (0.0, 0.0, 0.0)), 0.0, 0.0)
    return ops.clip(ops.dot_rows(rel, tuple(c / dd for c in d)), 0.0, 1.0)


def segment_closest(points: Any, a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Closest point of segment a-b to each row of ``points`` (n, 3) [m; ENU] (numpy)."""
    p = _rows(points)
    s = segment_parameter(p, a, b)
    a_ = np.asarray(a, dtype=float)
    return np.asarray(a_ + np.outer(s, np.asarray(b, dtype=float) - a_))


def segment_distance(points: Any, a: Sequence[float], b: Sequence[float], ops: Any = NumpyOps) -> Any:
    """Euclidean distance [m] of each row of ``points`` to the segment a-b.

    With the default numpy backend ``points`` may be any (n, 3) or (3,) array
    and the result is an (n,) array; with another backend (CasADi) ``points``
    is that backend's (n, 3) matrix and the result its column. The norm is
    derivative-safe at zero distance (:data:`planning.stl.ops.SQRT_FLOOR`:
    values below 1e-6 m are raised to 1e-6 m).
    """
    if ops is NumpyOps:
        points = _rows(points)
    s = segment_parameter(points, a, b, ops)
    d = tuple(float(y) - float(x) for x, y in zip(a, b, strict=True))
    rel = ops.sub_point(points, tuple(float(x) for x in a))
    return ops.norm_rows(rel - ops.outer(s, d))


def box_inside_margin(points: Any, lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """Exact robustness [m] of "inside the box lo..hi" per row: distance to the nearest face, negative outside."""
    p = _rows(points)
    return np.asarray(np.minimum(p - np.asarray(lo, dtype=float), np.asarray(hi, dtype=float) - p).min(axis=1))


def box_outside_margin(points: Any, lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """Exact robustness [m] of "outside the box lo..hi" per row: the largest distance beyond a face, negative inside."""
    p = _rows(points)
    return np.asarray(np.maximum(np.asarray(lo, dtype=float) - p, p - np.asarray(hi, dtype=float)).max(axis=1))


def box_contains(point: Sequence[float] | np.ndarray, lo: Sequence[float], hi: Sequence[float],
                 margin_m: float = 0.0, *, strict: bool = False) -> bool:
    """Whether ``point`` [m; ENU] lies in the box lo..hi shrunk by ``margin_m`` (open box if ``strict``)."""
    p = [float(point[j]) for j in range(3)]
    if strict:
        return all(lo[j] + margin_m < p[j] < hi[j] - margin_m for j in range(3))
    return all(lo[j] + margin_m <= p[j] <= hi[j] - margin_m for j in range(3))


def box_covers(outer_lo: Sequence[float], outer_hi: Sequence[float],
               inner_lo: Sequence[float], inner_hi: Sequence[float]) -> bool:
    """Whether the box inner_lo..inner_hi lies (closed) inside outer_lo..outer_hi."""
    return all(outer_lo[j] <= inner_lo[j] and inner_hi[j] <= outer_hi[j] for j in range(3))


def nearest_box_points(alo: np.ndarray, ahi: np.ndarray, blo: np.ndarray, bhi: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest points [m; ENU] of two axis-aligned boxes, per axis (the overlap's middle where they overlap)."""
    olo, ohi = np.maximum(alo, blo), np.minimum(ahi, bhi)
    mid = (olo + ohi) / 2.0
    a = np.where(olo <= ohi, mid, np.where(ahi < blo, ahi, alo))
    b = np.where(olo <= ohi, mid, np.where(ahi < blo, blo, bhi))
    return a, b


