"""Minimum flight time of a bounded double integrator, per axis (closed form).

Used by the replanner to skip rejoin points that are out of reach without
calling the solver, and to estimate how late a task can start after a
disturbance. Axes are independent under per-axis bounds, so the time for a 3D
move is at least the largest per-axis time: a lower bound, never optimistic
about feasibility in the wrong direction.
"""

from __future__ import annotations

import math

import numpy as np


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
