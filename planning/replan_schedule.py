"""What a replanning window must do, and which way around: task schedules and detour waypoints.

For :class:`planning.replanner.Replanner`: the tasks whose windows fall inside
``[t_event, t_rejoin]`` as dwells (on time, or delayed to the earliest arrival
when the disturbance made them late), and the waypoints around an obstacle a
reference path runs through. Pure numpy; positions [m; ENU], times [s; mission time].
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from planning.geometry import box_outside_margin
from planning.min_time import min_time_3d, min_time_to_box
from planning.replan_window import Dwell
from planning.scenario import Box, Scenario
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory

#: A task's region as (lo, hi) corners [m; ENU].
Region = tuple[tuple[float, float, float], tuple[float, float, float]]


def delay_text(dwells: tuple[Dwell, ...] | str) -> str:
    """`` with T1 +0.40 s`` for the dwells that start late, else empty."""
    if isinstance(dwells, str):
        return ""
    late = [f"{d.task} {d.delay_s:+.2f} s" for d in dwells if abs(d.delay_s) > 1e-9]
    return f" with {', '.join(late)}" if late else ""


def task_regions(scenario: Scenario) -> dict[str, Region]:
    """Every task requirement's region, by requirement name (``target:T1``, ``blade:b1_front``)."""
    regions = {f"target:{t.name}": (t.region.lo, t.region.hi) for t in scenario.targets}
    for blade in scenario.blades:
        for side in blade.sides:
            regions[f"blade:{side.name}"] = (side.region.lo, side.region.hi)
    return regions


@dataclass(frozen=True, eq=False)
class Scheduler:
    """Task schedules of one vehicle's plan under its relaxed limits.

    Attributes:
        plan: the vehicle's planned trajectory.
        windows: its task windows, in time order.
        regions: task regions by requirement name.
        vmax, amax: relaxed per-axis limits [m/s, m/s^2].
        dt_s: the plan's sampling period [s].
    """

    plan: Trajectory
    windows: tuple[TaskWindow, ...]
    regions: Mapping[str, Region]
    vmax: np.ndarray
    amax: np.ndarray
    dt_s: float

    def on_grid(self, t_s: float) -> float:
        """``t_s`` rounded up to the plan's sampling grid [s]."""
        t0 = self.plan.t0_s
        return t0 + math.ceil((t_s - t0) / self.dt_s - 1e-9) * self.dt_s

    def variants(self, t_event: float, t_rejoin: float, k_rejoin: int, p0: np.ndarray,
                 v0: np.ndarray) -> list[tuple[Dwell, ...] | str]:
        """Task schedules to try inside [t_event, t_rejoin] (rejoin sample ``k_rejoin``), or why none fits.

        First the planned windows (a dwell the disturbance interrupted, with the
        vehicle pushed out of the region, is redone in full from the earliest
        arrival); then every task delayed to no earlier than its earliest
        arrival, each keeping its planned duration.
        """
        interior = [w for w in self.windows
                    if w.end_s > t_event + 1e-9 and w.start_s < t_rejoin - 1e-9 and w.task in self.regions]
        if not interior:
            return [()]
        out: list[tuple[Dwell, ...] | str] = []
        for shift_all in (False, True):
            sched = self._schedule(interior, t_event, t_rejoin, k_rejoin, p0, v0, shift_all)
            if sched not in out:
                out.append(sched)
        return out

    def _start(self, w: TaskWindow, arrive: float, cur_t: float, cur_p: np.ndarray, cur_v: np.ndarray,
               t_event: float, inside_now: bool, shift_all: bool) -> float:
        """When the dwell of ``w`` starts: on time, or delayed (asked to, overlapping the previous dwell,
        or provably unreachable on time), or redone from the arrival if interrupted."""
        lo, hi = (np.asarray(x, dtype=float) for x in self.regions[w.task])
        if w.start_s <= t_event and not (inside_now and not shift_all):
            return self.on_grid(max(arrive, t_event))
        if shift_all or w.start_s < cur_t + 1e-9 or w.start_s < cur_t + min_time_to_box(
                cur_p, cur_v, lo, hi, self.vmax, self.amax) - 1e-9:
            return max(w.start_s, self.on_grid(arrive))
        return w.start_s

    def _schedule(self, interior: list[TaskWindow], t_event: float, t_rejoin: float, k_rejoin: int,
                  p0: np.ndarray, v0: np.ndarray, shift_all: bool) -> tuple[Dwell, ...] | str:
        # Estimates only: a gust may leave |v0| above the limits the closed form needs.
        cur_t, cur_p, cur_v = t_event, p0, np.clip(v0, -self.vmax, self.vmax)
        dwells: list[Dwell] = []
        for w in interior:
            lo, hi = (np.asarray(x, dtype=float) for x in self.regions[w.task])
            shrink = 0.25 * (hi - lo)
            aim = np.clip(cur_p, lo + shrink, hi - shrink)
            arrive = cur_t + min_time_3d(cur_p, cur_v, aim, np.zeros(3), self.vmax, self.amax)
            inside_now = bool(np.all((p0 >= lo) & (p0 <= hi)))
            start = self._start(w, arrive, cur_t, cur_p, cur_v, t_event, inside_now, shift_all)
            end = start + (w.end_s - w.start_s) if start != w.start_s else w.end_s
            if end > t_rejoin - 1e-9:
                return f"{w.task} cannot be done before the rejoin (needs until t={end:.2f} s)"
            dwells.append(Dwell(w.task, start, end, start - w.start_s, lo, hi))
            cur_t, cur_p, cur_v = end, aim, np.zeros(3)
        back = min_time_3d(cur_p, cur_v, self.plan.position_enu_m[k_rejoin], self.plan.velocity_enu_mps[k_rejoin],
                           self.vmax, self.amax)
        if shift_all and cur_t + back > t_rejoin + 1e-9:
            return (f"{dwells[-1].task} done late leaves too little time to rejoin "
                    f"(t={cur_t:.2f} s + {back:.2f} s > {t_rejoin:g} s)")
        return tuple(dwells)


def detours(scenario: Scenario, p0: np.ndarray, p_end: np.ndarray, blocked: Sequence[Box]) -> list[np.ndarray]:
    """Waypoints around each obstacle in ``blocked``, shortest path p0 -> waypoint -> p_end first.

    Around a box: beside each of its vertical edges, and over its top when the
    workspace leaves room, each by the robustness margin plus a little.
    """
    clear = scenario.safety.robustness_margin + 0.3
    ws_lo, ws_hi = np.asarray(scenario.workspace.lo, float), np.asarray(scenario.workspace.hi, float)
    out: list[tuple[float, np.ndarray]] = []
    for box in blocked:
        lo, hi = np.asarray(box.lo, float), np.asarray(box.hi, float)
        z = float(np.clip(0.5 * (p0[2] + p_end[2]), ws_lo[2] + clear, ws_hi[2] - clear))
        cands = [np.array([x, y, z]) for x in (lo[0] - clear, hi[0] + clear) for y in (lo[1] - clear, hi[1] + clear)]
        if hi[2] + clear < ws_hi[2] - scenario.safety.robustness_margin:
            cands.append(np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), hi[2] + clear]))
        for w in cands:
            if np.all(w >= ws_lo) and np.all(w <= ws_hi) and all(
                    float(box_outside_margin(w, b.lo, b.hi)[0]) > 0 for b in scenario.obstacles):
                out.append((float(np.linalg.norm(w - p0) + np.linalg.norm(p_end - w)), w))
    out.sort(key=lambda c: c[0])
    return [w for _, w in out]


def detour_of(scenario: Scenario, way: np.ndarray | None) -> list[Box]:
    """The obstacles a detour waypoint goes around (the nearest one)."""
    if way is None or not scenario.obstacles:
        return []
    return [min(scenario.obstacles, key=lambda b: float(box_outside_margin(way, b.lo, b.hi)[0]))]
