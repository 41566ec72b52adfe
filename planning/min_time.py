"""Minimum flight times of a bounded double integrator (closed forms): the one home of minimum times.

Each vehicle is a double integrator per ENU axis with ``|v_j| <= V_j`` and
``|a_j| <= A_j``. Two families:

* rest to rest (:func:`rest_to_rest_time_1d`, :func:`axis_min_time`,
  :func:`straight_line_min_time`, :func:`straight_line_times`,
  :func:`paired_line_times`): what the seed and the assignment's edge costs
  fly. Triangular profile (bang-bang) when the distance is short,
  trapezoidal (bang-coast-bang) when the speed limit is reached; along a
  straight line the axes are synchronised by one path parameter.
* arbitrary start and end states (:func:`min_time_1d`, :func:`min_time_3d`,
  :func:`min_time_to_box`): used by the replanner to skip rejoin points that
  are out of reach without calling the solver. Axes are independent under
  per-axis bounds, so the time for a 3D move is at least the largest per-axis
  time: a lower bound, never optimistic about feasibility.

Positions [m; ENU], times [s], limits [m/s], [m/s^2].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

_EPS = 1e-12


def rest_to_rest_time_1d(distance_m: float, max_velocity_mps: float, max_acceleration_mps2: float) -> float:
    """Rest-to-rest minimum time [s] to travel ``|distance_m|`` on one axis.

    Triangular profile (accelerate, decelerate) when the distance is shorter
    than ``V^2/A``, where the speed limit is never reached: ``2 sqrt(D/A)``.
    Trapezoidal profile otherwise (accelerate to ``V``, coast, decelerate):
    ``D/V + V/A``.
    """
    d = abs(float(distance_m))
    v, a = float(max_velocity_mps), float(max_acceleration_mps2)
    if v <= 0 or a <= 0:
        raise ValueError("velocity and acceleration limits must be positive")
    if d <= v * v / a:
        return 2.0 * math.sqrt(d / a)
    return d / v + v / a


def axis_min_time(
    p0_enu_m: Sequence[float],
    p1_enu_m: Sequence[float],
    max_velocity_mps: Sequence[float],
    max_acceleration_mps2: Sequence[float],
) -> float:
    """Rest-to-rest minimum time [s] with independent axes: the max over axes of :func:`rest_to_rest_time_1d`.

    A lower bound of :func:`straight_line_min_time`, equal to it when the
    same axis binds both limits.
    """
    return max(
        rest_to_rest_time_1d(float(p1_enu_m[j]) - float(p0_enu_m[j]), max_velocity_mps[j], max_acceleration_mps2[j])
        for j in range(3)
    )


def effective_line_limits(
    delta_m: np.ndarray, max_velocity_mps: Sequence[float], max_acceleration_mps2: Sequence[float]
) -> tuple[float, float]:
    """Velocity and acceleration limits [1/s, 1/s^2] of the path parameter s in [0, 1] along ``delta_m``
    so that every axis respects its own (inf for a zero move)."""
    v = np.asarray(max_velocity_mps, dtype=float)
    a = np.asarray(max_acceleration_mps2, dtype=float)
    moving = np.abs(delta_m) > _EPS
    if not np.any(moving):
        return math.inf, math.inf
    d = np.abs(delta_m[moving])
    return float(np.min(v[moving] / d)), float(np.min(a[moving] / d))


def straight_line_min_time(
    p0_enu_m: Sequence[float],
    p1_enu_m: Sequence[float],
    max_velocity_mps: Sequence[float],
    max_acceleration_mps2: Sequence[float],
) -> float:
    """Rest-to-rest minimum time [s] along the straight segment, all axes synchronised."""
    delta = np.asarray(p1_enu_m, dtype=float) - np.asarray(p0_enu_m, dtype=float)
    v_s, a_s = effective_line_limits(delta, max_velocity_mps, max_acceleration_mps2)
    if math.isinf(v_s):
        return 0.0
    return rest_to_rest_time_1d(1.0, v_s, a_s)


def straight_line_times(
    p_enu_m: np.ndarray,
    q_enu_m: np.ndarray,
    max_velocity_mps: Sequence[float],
    max_acceleration_mps2: Sequence[float],
) -> np.ndarray:
    """:func:`straight_line_min_time` from every point of ``p`` to every point of ``q`` [s].

    Vectorised: with ``1/v_s = max_j |D_j|/V_j`` and ``1/a_s = max_j |D_j|/A_j``
    the path-parameter trapezoid over s in [0, 1] takes ``2 sqrt(1/a_s)`` when
    it never reaches ``v_s`` (``(1/v_s)^2 <= 1/a_s``), else ``1/v_s + v_s/a_s``.

    Args:
        p_enu_m: (n, 3) start points [m; ENU].
        q_enu_m: (m, 3) end points [m; ENU].

    Returns:
        (n, m) rest-to-rest times [s].
    """
    d = np.abs(np.asarray(q_enu_m, dtype=float)[None, :, :] - np.asarray(p_enu_m, dtype=float)[:, None, :])
    inv_v = np.max(d / np.asarray(max_velocity_mps, dtype=float), axis=2)
    inv_a = np.max(d / np.asarray(max_acceleration_mps2, dtype=float), axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        coast = inv_v + np.where(inv_v > _EPS, inv_a / inv_v, 0.0)
    return np.where(inv_v * inv_v <= inv_a, 2.0 * np.sqrt(inv_a), coast)


def paired_line_times(p_enu_m: np.ndarray, q_enu_m: np.ndarray, max_velocity_mps: Sequence[float],
                      max_acceleration_mps2: Sequence[float]) -> np.ndarray:
    """:func:`straight_line_min_time` from ``p[i]`` to ``q[i]`` for each row i [s] (the diagonal of
    :func:`straight_line_times`, without the (n, n) work)."""
    d = np.abs(np.asarray(q_enu_m, dtype=float) - np.asarray(p_enu_m, dtype=float))
    inv_v = np.max(d / np.asarray(max_velocity_mps, dtype=float), axis=1)
    inv_a = np.max(d / np.asarray(max_acceleration_mps2, dtype=float), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        coast = inv_v + np.where(inv_v > _EPS, inv_a / inv_v, 0.0)
    return np.asarray(np.where(inv_v * inv_v <= inv_a, 2.0 * np.sqrt(inv_a), coast))




def min_time_1d(x0: float, v0: float, x1: float, v1: float, vmax: float, amax: float) -> float:
    """Least time [s] to go from (x0 [m], v0 [m/s]) to (x1, v1) with |v| <= vmax, |a| <= amax.

    Bang-bang (accelerate, optionally cruise at the velocity limit, decelerate)
    in the better of the two directions. A start or end faster than ``vmax``
    (a vehicle a gust has pushed beyond the limit) widens the limit to that
    speed: the result is then still a lower bound, never an impossible ``inf``.
    """
    if amax <= 0 or vmax <= 0:
        raise ValueError("min_time_1d: vmax and amax must be positive")
    vmax = max(vmax, abs(v0), abs(v1))
    best = math.inf
    for sign in (1.0, -1.0):
        # Mirror so that the first arc accelerates in +x.
        d, a0, a1 = sign * (x1 - x0), sign * v0, sign * v1
        peak_sq = amax * d + (a0**2 + a1**2) / 2
        if peak_sq < 0:
            continue
        peak = math.sqrt(peak_sq)
        if peak < max(a0, a1) - 1e-12:
            continue
        if peak <= vmax:
            t = (2 * peak - a0 - a1) / amax
        else:
            # Cruise at vmax in between.
            d_acc = (vmax**2 - a0**2) / (2 * amax) + (vmax**2 - a1**2) / (2 * amax)
            t = (2 * vmax - a0 - a1) / amax + (d - d_acc) / vmax
        best = min(best, t)
    return best


def min_time_3d(p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray,
                vmax: np.ndarray, amax: np.ndarray) -> float:
    """Lower bound [s] on the time from (p0, v0) to (p1, v1) [m, m/s; ENU]: the slowest axis."""
    return max(
        min_time_1d(float(p0[j]), float(v0[j]), float(p1[j]), float(v1[j]), float(vmax[j]), float(amax[j]))
        for j in range(3)
    )


def min_time_to_reach_1d(x0: float, v0: float, lo: float, hi: float, vmax: float, amax: float) -> float:
    """Least time [s] to get from (x0 [m], v0 [m/s]) into [lo, hi] at any speed (a lower bound).

    Full acceleration towards the interval, capped at ``vmax``.
    """
    if lo <= x0 <= hi:
        return 0.0
    d = lo - x0 if x0 < lo else x0 - hi
    v = v0 if x0 < lo else -v0  # speed towards the interval
    v = min(v, vmax)
    t_acc = (vmax - v) / amax
    d_acc = v * t_acc + amax * t_acc**2 / 2
    if d <= d_acc:
        return (-v + math.sqrt(v * v + 2 * amax * d)) / amax
    return t_acc + (d - d_acc) / vmax


def min_time_to_box(p0: np.ndarray, v0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    vmax: np.ndarray, amax: np.ndarray) -> float:
    """Lower bound [s] on the time from (p0, v0) [m, m/s; ENU] into the box [lo, hi]."""
    return max(
        min_time_to_reach_1d(float(p0[j]), float(v0[j]), float(lo[j]), float(hi[j]), float(vmax[j]),
                             float(amax[j]))
        for j in range(3)
    )
