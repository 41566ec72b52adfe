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
from dataclasses import replace

import numpy as np

from planning.errors import InfeasibleError
from planning.milp import Assignment
from planning.plan import VehiclePlan
from planning.primitives import GridProfile, grid_profile
from planning.scenario import Scenario, Vehicle
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory, wrap_angle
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
