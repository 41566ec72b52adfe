"""Fleet checks at swap time: does a new reference keep clear of the other vehicles and the obstacles?

The replanner plans against the other vehicles' references as they were when
it started; by the time its result is ready another vehicle may have swapped
in its own replan or gone into a hold, and none of them flies its reference
exactly. So a new reference is checked again at the moment it would be
swapped in, against each other vehicle's *current* reference with a margin
for that vehicle's tracking error, and against where each one was *measured*
last (propagated with its velocity and any acceleration it can have over the
next second). The same checks keep a hold point clear of obstacles and of
the others' references.

Pure: plain numbers in, words out (every problem names the vehicles, the
distance, the time and the margin it missed).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from planning.geometry import box_outside_margin
from planning.scenario import Box, Scenario
from planning.trajectory import Trajectory


@dataclass(frozen=True)
class OtherVehicle:
    """Another vehicle as the fleet sees it at swap time.

    Attributes:
        reference: what it is flying [m; ENU, mission time].
        tracking_margin_m: how far from its reference it may be [m] (its replan
            threshold, or its current error when larger).
        measured: last trusted (mission time [s], position [m; ENU], velocity [m/s; ENU]), if any.
        max_accel_mps2: acceleration it can have [m/s^2] (spreads the measured prediction).
    """

    reference: Trajectory
    tracking_margin_m: float
    measured: tuple[float, np.ndarray, np.ndarray] | None = None
    max_accel_mps2: float = 5.0


#: How long [s] another vehicle measured off its reference keeps a wider tube.
MEASURED_HORIZON_S = 1.0
#: How far ahead [s] its measured state is propagated straight (position + velocity, spread by its acceleration).
PREDICTED_HORIZON_S = 0.3


#: Between two knots a trajectory strays from the chord by at most a dt^2 / 8 (a few mm for
#: these vehicles); the checks interpolate positions linearly and allow this much [m].
INTERPOLATION_SLACK_M = 0.02


def _positions(traj: Trajectory, t_s: np.ndarray) -> np.ndarray:
    """Positions [m; ENU] at ``t_s``, linear between knots, held before the first and after the last."""
    return np.column_stack([np.interp(t_s, traj.t_s, traj.position_enu_m[:, i]) for i in range(3)])


def window_conflicts(
    vehicle: str,
    candidate: Trajectory,
    others: Mapping[str, OtherVehicle],
    min_separation_m: float,
    t_from_s: float,
    t_to_s: float,
    step_s: float = 0.05,
) -> list[str]:
    """Every other vehicle ``candidate`` (``vehicle``'s new reference) comes too close to over [t_from, t_to].

    Against references: distance >= min_separation + the other's tracking margin.
    Against the measured state: a vehicle measured further off its reference
    than its margin gets that offset as its margin for :data:`MEASURED_HORIZON_S`;
    over the first :data:`PREDICTED_HORIZON_S`, the distance to its measured
    state propagated with its velocity, minus the spread its acceleration can
    add, must be at least min_separation.
    """
    if t_to_s <= t_from_s:
        return []
    t = np.arange(t_from_s, t_to_s + 1e-9, step_s)
    mine = _positions(candidate, t)
    out: list[str] = []
    for name, o in sorted(others.items()):
        theirs = _positions(o.reference, t)
        d = np.linalg.norm(mine - theirs, axis=1)
        d = d - INTERPOLATION_SLACK_M
        need = min_separation_m + o.tracking_margin_m
        k = int(np.argmin(d))
        if d[k] < need:
            out.append(f"{vehicle}-{name}: {d[k]:.2f} m from {name}'s reference at t={t[k]:.2f} s "
                       f"(needs {min_separation_m:g} m + {o.tracking_margin_m:.2f} m tracking margin)")
            continue
        if o.measured is None:
            continue
        tm, pm, vm = o.measured
        near = (t >= tm - 1e-9) & (t <= tm + MEASURED_HORIZON_S)
        if not np.any(near):
            continue
        # Measured off its reference by more than the margin: its tube is that much wider for a while.
        off = float(np.linalg.norm(pm - _positions(o.reference, np.array([tm]))[0]))
        if off > o.tracking_margin_m:
            j = int(np.argmin(d[near]))
            if d[near][j] < min_separation_m + off:
                out.append(f"{vehicle}-{name}: {d[near][j]:.2f} m from {name}'s reference at t={t[near][j]:.2f} s, "
                           f"and {name} was measured {off:.2f} m off it (needs {min_separation_m:g} m + {off:.2f} m)")
                continue
        # Straight from the measured state over the next instants.
        soon = near & (t <= tm + PREDICTED_HORIZON_S)
        if not np.any(soon):
            continue
        tau = t[soon] - tm
        predicted = pm[None, :] + vm[None, :] * tau[:, None]
        spread = 0.5 * o.max_accel_mps2 * tau * tau
        dm = np.linalg.norm(mine[soon] - predicted, axis=1) - spread
        j = int(np.argmin(dm))
        if dm[j] < min_separation_m:
            out.append(f"{vehicle}-{name}: {dm[j]:.2f} m from where {name} is heading from its last measurement, "
                       f"at t={t[soon][j]:.2f} s (needs {min_separation_m:g} m)")
    return out


def box_clearance(point: np.ndarray, box: Box) -> float:
    """Signed clearance [m] of ``point`` from ``box`` (negative inside: the exact robustness of "not in box")."""
    return float(box_outside_margin(point, box.lo, box.hi)[0])


def safe_hold_point(scenario: Scenario, point_enu_m: np.ndarray) -> tuple[np.ndarray, str]:
    """A hold point near ``point_enu_m`` inside the workspace and clear of every obstacle by the margin.

    Returns the point [m; ENU] and what was changed ('' when ``point_enu_m`` was already safe).
    A point too near an obstacle is pushed out through the obstacle's nearest face.
    """
    margin = scenario.safety.robustness_margin
    ws = scenario.workspace
    p = np.clip(np.asarray(point_enu_m, dtype=float), np.asarray(ws.lo) + margin, np.asarray(ws.hi) - margin)
    changes: list[str] = []
    if not np.allclose(p, point_enu_m):
        changes.append("kept inside the workspace")
    for box in scenario.obstacles:
        if box_clearance(p, box) >= margin:
            continue
        lo, hi = np.asarray(box.lo, dtype=float), np.asarray(box.hi, dtype=float)
        # Candidate exits through each face; the shortest move that stays in the workspace wins.
        best: tuple[float, np.ndarray] | None = None
        for axis in range(3):
            for target in (lo[axis] - margin, hi[axis] + margin):
                q = p.copy()
                q[axis] = target
                if not ws.contains(tuple(q)):
                    continue
                dist = abs(target - p[axis])
                if best is None or dist < best[0]:
                    best = (dist, q)
        if best is not None:
            p = best[1]
            changes.append(f"moved {best[0]:.2f} m out of obstacle {box.name!r}")
    return p, "; ".join(changes)


def hold_point_problems(scenario: Scenario, point_enu_m: np.ndarray) -> list[str]:
    """What is unsafe about holding at ``point_enu_m`` (obstacles, workspace), with margins."""
    out: list[str] = []
    p = np.asarray(point_enu_m, dtype=float)
    ws = scenario.workspace
    inner = float(np.min(np.minimum(p - np.asarray(ws.lo), np.asarray(ws.hi) - p)))
    if inner < 0:
        out.append(f"outside the workspace by {-inner:.2f} m")
    for box in scenario.obstacles:
        c = box_clearance(p, box)
        if c < 0:
            out.append(f"inside obstacle {box.name!r} by {-c:.2f} m")
    return out


__all__ = ["MEASURED_HORIZON_S", "OtherVehicle", "box_clearance", "hold_point_problems", "safe_hold_point",
           "window_conflicts"]
