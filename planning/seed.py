"""The seed: each vehicle flies its MILP sequence with the motion primitives.

For every vehicle the timeline is home -> visit -> ... -> visit -> home, made
of rest-to-rest grid-snapped straight legs (around obstacles through corner
waypoints) and hovers at the hold points the assignment placed inside each
task's shrunk box (and blade distance band), see :mod:`planning.visits`.
Because every leg starts and
ends at rest and its acceleration switches only at sample instants, the
sampled seed obeys the vehicle's velocity and acceleration limits at every
sample and satisfies the planner's discrete double-integrator model exactly.

A task window may start before its hover: when the assignment counts the
braking end of the arrival leg (the samples already inside the task's shrunk
area, ``Segment.lead_steps``), the window covers those samples and the hover
only lasts what is missing.

Fitting to the horizon T_N: the minimum timeline must fit (else
:class:`InfeasibleError` naming the vehicle and the excess). The slack is
spent, in this order, on (1) ``dwell_margin_s`` extra time in each task (so
the optimizer can shift windows and still meet T_ins / T_bla), (2) up to
``home_hold_s`` at home at the end, (3) slower flights (each flight leg
stretched in proportion to its duration: gentler accelerations; legs whose
end counts towards a task keep their timing), and (4) whatever rounding
leaves, again at home.

Headings (section 5.1): along the horizontal motion while flying, turning
towards the next heading during each leg's deceleration phase (done by the
time a task window starts); the target's ``yaw`` while inspecting (if none,
the arrival heading); facing the blade while covering a side.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from fleet_types import wrap_angle
from planning.errors import InfeasibleError
from planning.milp import Assignment
from planning.plan import VehiclePlan
from planning.primitives import GridProfile, grid_profile
from planning.scenario import Scenario, Vehicle
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory
from planning.visits import FlightModel, Segment, SegmentKind


def seed_plan(
    scenario: Scenario,
    assignment: Assignment,
    *,
    model: FlightModel | None = None,
    dwell_margin_s: float = 0.2,
    home_hold_s: float = 1.0,
    compress: bool = False,
) -> dict[str, VehiclePlan]:
    """Seed trajectories of every vehicle, sampled on dt from 0 to the horizon (N+1 samples).

    Args:
        scenario: the mission.
        assignment: the MILP's answer (:func:`planning.milp.assign_tasks`).
        model: the flight model used for the assignment (rebuilt if None).
        dwell_margin_s: extra time added to each task when the horizon allows [s].
        home_hold_s: time reserved at home at the end when the horizon allows [s].
        compress: when a route does not fit, squeeze it in time to the horizon
            instead of raising: velocities then exceed the limits by the factor
            need/horizon and accelerations by its square. Only a warm start
            for an optimizer that enforces the limits itself.

    Raises:
        InfeasibleError: a vehicle's route does not fit the horizon (unless ``compress``).
    """
    model = model or FlightModel(scenario)
    return {
        veh.name: _vehicle_seed(scenario, veh, assignment, model, dwell_margin_s, home_hold_s, compress)
        for veh in scenario.vehicles
    }


def _timeline(veh: Vehicle, assignment: Assignment, model: FlightModel) -> list[Segment]:
    return model.timeline(veh, assignment.visits.get(veh.name, ()))


def _restep(seg: Segment, n_steps: int, veh: Vehicle) -> Segment:
    p = seg.profile
    if p.p0_enu_m == p.p1_enu_m:
        prof = GridProfile(p.p0_enu_m, p.p1_enu_m, n_steps, 0, p.dt_s)
    else:
        prof = grid_profile(p.p0_enu_m, p.p1_enu_m, veh.max_velocity_mps, veh.max_acceleration_mps2,
                            p.dt_s, min_steps=n_steps)
    return replace(seg, profile=prof)


def _vehicle_seed(
    scenario: Scenario,
    veh: Vehicle,
    assignment: Assignment,
    model: FlightModel,
    dwell_margin_s: float,
    home_hold_s: float,
    compress: bool,
) -> VehiclePlan:
    timing = scenario.timing
    dt = timing.dt_s
    n_total = timing.n_steps
    segs = _timeline(veh, assignment, model)
    need = sum(s.n_steps for s in segs)
    if need > n_total and compress:
        return _compressed(_sample(segs, veh, dt, need), n_total * dt)
    if need > n_total:
        raise InfeasibleError(
            f"seed: vehicle {veh.name}'s route needs {need * dt:.2f} s, "
            f"{(need - n_total) * dt:.2f} s more than the horizon of {n_total * dt:.2f} s"
        )
    slack = n_total - need
    extra = timing.steps(dwell_margin_s) if dwell_margin_s > 0 else 0
    if extra:
        for k, s in enumerate(segs):
            if s.task is not None and slack >= extra:
                segs[k] = _restep(s, s.n_steps + extra, veh)
                slack -= extra
    reserve = min(slack, timing.steps(home_hold_s) if home_hold_s > 0 else 0)
    slack -= reserve
    # Legs braking into a task that counts their end (lead_steps) keep their timing: the
    # samples inside the task's area were counted on it.
    fly = [k for k, s in enumerate(segs) if s.kind is SegmentKind.FLY and s.n_steps > 0
           and not (k + 1 < len(segs) and segs[k + 1].lead_steps > 0)]
    fly_steps = sum(segs[k].n_steps for k in fly)
    if fly_steps and slack:
        for k in fly:
            add = (slack * segs[k].n_steps) // fly_steps
            if add:
                segs[k] = _restep(segs[k], segs[k].n_steps + add, veh)
    rest = n_total - sum(s.n_steps for s in segs)
    if rest:
        h = veh.home_enu_m
        segs.append(Segment(GridProfile(h, h, rest, 0, dt), SegmentKind.HOLD))
    return _sample(segs, veh, dt, n_total)


def _headings(segs: Sequence[Segment]) -> list[float]:
    """The heading each segment holds [rad; ENU] (before blending)."""
    raw: list[float | None] = []
    for s in segs:
        if s.yaw_enu_rad is not None:
            raw.append(s.yaw_enu_rad)
            continue
        d = np.asarray(s.profile.p1_enu_m) - np.asarray(s.profile.p0_enu_m)
        raw.append(math.atan2(float(d[1]), float(d[0])) if float(np.hypot(d[0], d[1])) > 0.05 else None)
    first = next((y for y in raw if y is not None), 0.0)
    out: list[float] = []
    prev = first
    for y in raw:
        prev = prev if y is None else y
        out.append(prev)
    return out


def _sample(segs: Sequence[Segment], veh: Vehicle, dt: float, n_total: int) -> VehiclePlan:
    pos, vel, acc, yaw = [], [], [], []
    windows: list[TaskWindow] = []
    heads = _headings(segs)
    k0 = 0
    for idx, s in enumerate(segs):
        n = s.n_steps
        if s.task is not None:
            windows.append(TaskWindow(s.task, veh.name, round((k0 - s.lead_steps) * dt, 9),
                                      round((k0 + n) * dt, 9)))
        if n == 0:
            continue
        p, v, a = s.profile.sample()
        pos.append(p[:n])
        vel.append(v[:n])
        acc.append(a[:n])
        y = np.full(n, heads[idx])
        nxt = heads[idx + 1] if idx + 1 < len(segs) else heads[idx]
        lead = segs[idx + 1].lead_steps if idx + 1 < len(segs) else 0
        m = s.profile.accel_steps
        if s.kind is SegmentKind.FLY and m > 0:
            # Turn towards the next heading while braking, so the heading is continuous; done
            # by the time the next task's window starts (its lead samples belong to it).
            stop = max(n - min(lead, n), 0)
            start = max(stop - m, 0)
            if stop > start:
                w = np.arange(1, stop - start + 1) / (stop - start)
                y[start:stop] = heads[idx] + w * wrap_angle(nxt - heads[idx])
            y[stop:] = nxt
        yaw.append(y)
        k0 += n
    last = segs[-1].profile.p1_enu_m if segs else veh.home_enu_m
    pos.append(np.asarray([last], dtype=float))
    vel.append(np.zeros((1, 3)))
    acc.append(np.zeros((1, 3)))
    yaw.append(np.asarray([heads[-1] if heads else 0.0]))
    yaw_all = np.asarray([wrap_angle(float(x)) for x in np.concatenate(yaw)])
    traj = Trajectory(
        np.arange(n_total + 1) * dt,
        np.vstack(pos),
        np.vstack(vel),
        np.vstack(acc),
        yaw_all,
    )
    return VehiclePlan(traj, tuple(windows))


def _compressed(plan: VehiclePlan, horizon_s: float) -> VehiclePlan:
    """The plan squeezed in time onto [0, horizon_s] with the same number of intervals as the grid."""
    tr = plan.trajectory
    dt = tr.dt_s
    n = int(round(horizon_s / dt))
    r = tr.t_end_s / horizon_s  # > 1
    samples = [tr.sample(k * dt * r) for k in range(n + 1)]
    traj = Trajectory(
        np.arange(n + 1) * dt,
        np.asarray([x.position_enu_m for x in samples]),
        np.asarray([x.velocity_enu_mps for x in samples]) * r,
        np.asarray([x.acceleration_enu_mps2 for x in samples]) * r * r,
        np.asarray([x.yaw_enu_rad for x in samples]),
    )
    windows = tuple(TaskWindow(w.task, w.vehicle, w.start_s / r, w.end_s / r) for w in plan.tasks)
    return VehiclePlan(traj, windows)


@dataclass(frozen=True)
class Separation:
    """The outcome of :func:`separate_seed`.

    Attributes:
        plans: the seed with the waits inserted (the input where nothing was needed).
        waits: per inserted wait ``(vehicle, t_s, duration_s)``: the vehicle holds at
            rest at mission time ``t_s`` [s] for ``duration_s`` [s] more.
        unresolved: pairs still closer than the separation distance plus the buffer,
            ``(vehicle_a, vehicle_b, t_s, margin_m)`` at the earliest such sample
            (margin = distance - Gamma_dis [m], negative when violated).
    """

    plans: dict[str, VehiclePlan]
    waits: tuple[tuple[str, float, float], ...]
    unresolved: tuple[tuple[str, str, float, float], ...]


#: Shares of the horizon kept as a hold at home, tried in turn, when the seed's own end hold
#: cannot pay for the waits that separate it (see :func:`separate_seed`).
SEPARATION_HOLDS = (0.1, 0.2, 0.35)

#: Waits tried before the earliest conflict, per vehicle of the pair: the latest rest points.
_REST_POINTS_TRIED = 4


def _home_tail(plan: VehiclePlan) -> int:
    """How many samples before the last one repeat it exactly at rest (they may be dropped)."""
    tr = plan.trajectory
    last_p, n = tr.position_enu_m[-1], tr.position_enu_m.shape[0]
    same = ((np.max(np.abs(tr.position_enu_m - last_p), axis=1) <= 1e-9)
            & (np.max(np.abs(tr.velocity_enu_mps), axis=1) <= 1e-9)
            & (np.max(np.abs(tr.acceleration_enu_mps2), axis=1) <= 1e-9))
    same[-1] = True  # its acceleration is never applied
    k = n - 1
    while k > 0 and same[k - 1]:
        k -= 1
    return n - 1 - k


def _rest_points(plan: VehiclePlan, before: int) -> list[int]:
    """The last sample of each run of samples at rest that ends at or before ``before``, latest first."""
    v = np.max(np.abs(plan.trajectory.velocity_enu_mps[: before + 1]), axis=1) <= 1e-9
    ends = [k for k in range(v.size) if v[k] and (k + 1 >= v.size or not v[k + 1])]
    return sorted(ends, reverse=True)


def _waited_positions(pos: np.ndarray, k: int, d: int) -> np.ndarray:
    if k + d >= pos.shape[0]:
        return pos  # inside the end hold: waiting there is the hold itself
    return np.concatenate([pos[:k], np.repeat(pos[k:k + 1], d, axis=0), pos[k:pos.shape[0] - d]])


def insert_wait(plan: VehiclePlan, k: int, d: int) -> VehiclePlan:
    """``plan`` holding at rest ``d`` more samples at sample ``k`` (where it is at rest).

    The ``d`` samples are taken from the hold at the end (see :func:`_home_tail`), so the
    plan still ends where it did, at rest. The inserted samples repeat sample ``k`` with
    zero velocity and acceleration, so the discrete double-integrator dynamics and every
    limit hold exactly as before; windows starting at or after ``k`` move ``d`` samples
    later, a window around ``k`` ends ``d`` samples later (the vehicle waits inside it).

    Raises:
        ValueError: the vehicle is not at rest at ``k`` or the end hold is shorter than ``d``.
    """
    tr = plan.trajectory
    if d <= 0:
        return plan
    if np.max(np.abs(tr.velocity_enu_mps[k])) > 1e-9:
        raise ValueError(f"insert_wait: not at rest at sample {k}")
    if d > _home_tail(plan):
        raise ValueError(f"insert_wait: {d} samples wanted, the end hold has {_home_tail(plan)}")
    n = tr.t_s.shape[0]
    if k + d >= n:
        return plan  # inside the end hold: waiting there is the hold itself
    hold = np.zeros((d, 3))

    def shifted(a: np.ndarray, fill: np.ndarray) -> np.ndarray:
        return np.concatenate([a[:k], fill, a[k:n - d]])

    dt = tr.dt_s
    traj = Trajectory(tr.t_s, _waited_positions(tr.position_enu_m, k, d), shifted(tr.velocity_enu_mps, hold),
                      shifted(tr.acceleration_enu_mps2, hold), shifted(tr.yaw_enu_rad, np.full(d, tr.yaw_enu_rad[k])))
    t_k = float(tr.t_s[k])
    windows = []
    for w in plan.tasks:
        if w.start_s >= t_k - 1e-9:
            windows.append(TaskWindow(w.task, w.vehicle, round(w.start_s + d * dt, 9), round(w.end_s + d * dt, 9)))
        elif w.end_s > t_k + 1e-9:
            windows.append(TaskWindow(w.task, w.vehicle, w.start_s, round(w.end_s + d * dt, 9)))
        else:
            windows.append(w)
    return VehiclePlan(traj, tuple(windows))


def _conflicts(pos: dict[str, np.ndarray], names: Sequence[str], limit_m: float) -> np.ndarray:
    """Per sample, how many pairs are closer than ``limit_m`` [m]."""
    n = next(iter(pos.values())).shape[0]
    count = np.zeros(n, dtype=int)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            count += np.linalg.norm(pos[a] - pos[b], axis=1) < limit_m
    return count


def _meeting(pos: dict[str, np.ndarray], names: Sequence[str], k_c: int, limit_m: float
             ) -> tuple[tuple[str, str], int]:
    """The first pair closer than ``limit_m`` [m] at sample ``k_c`` and the last sample of that meeting."""
    a_, b_ = next((a, b) for i, a in enumerate(names) for b in names[i + 1:]
                  if np.linalg.norm(pos[a][k_c] - pos[b][k_c]) < limit_m)
    ab = np.linalg.norm(pos[a_] - pos[b_], axis=1) < limit_m
    k_end = k_c + int(np.argmin(ab[k_c:])) - 1 if not ab[k_c:].all() else ab.size - 1
    return (a_, b_), k_end


def _shortest_wait(plans: dict[str, VehiclePlan], pos: dict[str, np.ndarray], names: Sequence[str],
                   pair: tuple[str, str], k_c: int, k_end: int, floor: int, limit_m: float,
                   count: np.ndarray) -> tuple[int, str, int] | None:
    """(samples, vehicle, rest sample) of the shortest wait that clears the meeting ``[k_c, k_end]``.

    Of both vehicles of ``pair`` and their latest rest points before ``k_c``: the
    fewest samples that leave no conflict from ``floor`` to ``k_end`` while the
    total number of conflicting samples falls. None when no wait the home tail can
    pay for does.
    """
    total = int(count.sum())
    best: tuple[int, str, int] | None = None
    for v in pair:
        tail = _home_tail(plans[v])
        others = [o for o in names if o != v]
        without = count - sum((np.linalg.norm(pos[v] - pos[o], axis=1) < limit_m).astype(int) for o in others)
        for k in _rest_points(plans[v], k_c)[:_REST_POINTS_TRIED]:
            top = min(tail, best[0] - 1 if best else tail)
            for d in range(1, top + 1):
                moved = _waited_positions(pos[v], k, d)
                c = without + sum((np.linalg.norm(moved - pos[o], axis=1) < limit_m).astype(int) for o in others)
                # This meeting cleared (and nothing before it), fewer conflicting samples overall.
                if not np.any(c[floor:k_end + 1]) and int(c.sum()) < total:
                    best = (d, v, k)
                    break
    return best


def _unresolved(scenario: Scenario, plans: dict[str, VehiclePlan], limit_m: float
                ) -> tuple[tuple[str, str, float, float], ...]:
    """Per pair still closer than ``limit_m``: (a, b, first time [s], distance margin [m])."""
    names = list(scenario.vehicle_names)
    pos = {v: plans[v].trajectory.position_enu_m for v in names}
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            dist = np.linalg.norm(pos[a] - pos[b], axis=1)
            ks = np.nonzero(dist < limit_m)[0]
            if ks.size:
                out.append((a, b, float(ks[0] * scenario.timing.dt_s),
                            float(dist.min() - scenario.safety.min_separation_m)))
    return tuple(out)


def separate_seed(scenario: Scenario, seed: dict[str, VehiclePlan], *, buffer_m: float = 0.3,
                  max_waits: int = 50) -> Separation:
    """Make the seed separation-feasible by letting vehicles wait (greedy, earliest conflict first).

    Where two seed trajectories come closer than Gamma_dis + ``buffer_m`` [m] at the same
    sample, one of the two vehicles waits at rest at one of its latest rest points before
    that sample (at home before departing, or after a task's hover) for the fewest samples
    that clear every conflict up to the end of that meeting while the total number of
    conflicting samples falls; of both vehicles and their rest points the shortest wait is
    taken (:func:`_shortest_wait`). Waits are paid from the hold at home at the end, so the
    horizon bounds them. The windows move with the vehicle. A meeting no wait clears is left
    (to stage 1) and the pass goes on after it. At most ``max_waits`` meetings are handled;
    the pairs left in conflict are named in ``unresolved``.
    """
    names = list(scenario.vehicle_names)
    limit = scenario.safety.min_separation_m + buffer_m
    plans = dict(seed)
    waits: list[tuple[str, float, float]] = []
    if len(names) < 2:
        return Separation(plans, (), ())
    floor = 0  # meetings before this sample were found impossible to clear: left to stage 1
    for _ in range(max_waits):
        pos = {v: plans[v].trajectory.position_enu_m for v in names}
        count = _conflicts(pos, names, limit)
        hit = np.nonzero(count[floor:])[0] + floor
        if hit.size == 0:
            break
        k_c = int(hit[0])
        pair, k_end = _meeting(pos, names, k_c, limit)
        best = _shortest_wait(plans, pos, names, pair, k_c, k_end, floor, limit, count)
        if best is None:
            floor = k_end + 1  # no wait clears this meeting: go on with the next one
            continue
        d, v, k = best
        plans[v] = insert_wait(plans[v], k, d)
        waits.append((v, float(k * scenario.timing.dt_s), float(d * scenario.timing.dt_s)))
    return Separation(plans, tuple(waits), _unresolved(scenario, plans, limit))
