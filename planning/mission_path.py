"""The geometry and timing of a mission: a plan reduced to timed waypoints.

Streaming setpoints reproduces a plan exactly but needs a live link for the
whole flight. An uploaded mission flies on its own, at the cost of fidelity:
the autopilot flies straight lines between waypoints at a commanded speed.
This module turns one vehicle's :class:`~planning.trajectory.Trajectory` into
such a path and says what was lost; turning the path into MAVLink mission
items for one firmware is the bridge's job
(:mod:`mavlink_bridge.mission_items`), and ``gcs.missions`` joins the two.

1. The plan is sampled densely (``substeps`` points per planner step, with the
   planner's own Hermite interpolation), so the bound below covers the motion
   *between* knots too.
2. Dwell runs are found: every task window, and every stretch where the plan
   is at rest (speed < ``rest_speed_mps`` for at least ``min_rest_s``). A run
   whose samples all lie within the tolerance of one point becomes one
   waypoint with a hold time -- that is how the "stay inside the target for
   T_ins" of a pylon inspection reaches the autopilot. A run that moves more
   than that keeps its first and last sample as waypoints, so the task
   window's ends are never simplified away.
3. Between dwell points the path is reduced with Ramer-Douglas-Peucker in 3D
   (point-to-segment distance), keeping as few vertices as leave every dense
   sample within ``tolerance_m`` of the waypoint polyline.
4. Each leg gets the constant speed that makes the vehicle arrive at the next
   waypoint at the plan's time, clipped to [``min_speed_mps``, the vehicle's
   horizontal speed limit]; a leg slower than the minimum speed is flown at
   the minimum and the spare time is added to the hold at its start, so
   waypoint arrival times still match the plan.

Frames: everything here is scenario ENU [m], times are plan times [s], yaw
is ENU [rad]. The launch point is the vehicle's home at ENU height
``ground_z_enu_m`` (default 0).

Pure: no I/O, no clock, no printing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planning.errors import PlanningError
from planning.geometry import segment_distance
from planning.plan import VehiclePlan
from planning.requirements import RequirementId, RequirementKind
from planning.scenario import Scenario, Vec3, Vehicle
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory, true_runs


class MissionPathError(PlanningError):
    """A plan cannot be turned into a mission path (names the vehicle and why)."""


@dataclass(frozen=True)
class Waypoint:
    """One vertex of the reduced path, with the plan's timing.

    Attributes:
        pos_enu_m: position [m; scenario ENU].
        arrive_s: plan time of arrival [s].
        depart_s: plan time of departure [s] (= arrive_s unless it is a dwell).
        hold_s: hold commanded at the waypoint [s] (dwell plus any spare time
            of a leg slower than the minimum speed).
        speed_to_next_mps: commanded speed of the leg that starts here [m/s]
            (0 for the last waypoint).
        yaw_enu_rad: heading to hold at the waypoint [rad; ENU].
        task: the task this waypoint serves, if any.
    """

    pos_enu_m: tuple[float, float, float]
    arrive_s: float
    depart_s: float
    hold_s: float
    speed_to_next_mps: float
    yaw_enu_rad: float
    task: str | None = None


@dataclass(frozen=True)
class Fidelity:
    """What flying the mission loses compared with streaming the plan.

    Attributes:
        tolerance_m: the requested path bound [m].
        path_bound_m: achieved bound: max distance from every dense plan sample
            to the waypoint polyline [m] (<= tolerance_m).
        n_plan_samples: dense samples the bound was checked on.
        n_waypoints: waypoints kept.
        max_time_deviation_s: max |t_mission - t_plan| over the dense samples,
            for a traversal at the commanded constant speed per leg (instant
            speed changes) [s].
        plan_duration_s: plan duration [s].
        mission_duration_s: the same constant-speed traversal's duration [s].
        stop_and_go_duration_s: duration when the vehicle accelerates and
            brakes at its acceleration limit on every leg (a pessimistic model
            of an autopilot that stops at each waypoint) [s].
        hold_rounding_s: total |commanded - planned| hold over all waypoints
            from the firmware's hold resolution (ArduCopter: whole seconds) [s];
            the mission can drift from the plan's timeline by up to this much.
            0 here; the mission encoder (which knows the firmware) fills it in.
    """

    tolerance_m: float
    path_bound_m: float
    n_plan_samples: int
    n_waypoints: int
    max_time_deviation_s: float
    plan_duration_s: float
    mission_duration_s: float
    stop_and_go_duration_s: float
    hold_rounding_s: float = 0.0

    @property
    def duration_difference_s(self) -> float:
        """mission_duration_s - plan_duration_s [s]."""
        return self.mission_duration_s - self.plan_duration_s


@dataclass(frozen=True)
class PathOptions:
    """How to reduce a plan to a mission path.

    Attributes:
        tolerance_m: max distance of the waypoint path from the plan [m].
        substeps: dense samples per planner step used for the bound.
        min_speed_mps: slowest commanded leg speed [m/s] (autopilots refuse
            or misbehave on tiny speeds).
        rest_speed_mps: speed below which the plan counts as at rest [m/s].
        min_rest_s: a rest shorter than this is not a dwell [s].
        ground_z_enu_m: ENU height of the launch points [m].
    """

    tolerance_m: float = 0.3
    substeps: int = 4
    min_speed_mps: float = 0.2
    rest_speed_mps: float = 0.05
    min_rest_s: float = 0.5
    ground_z_enu_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.tolerance_m > 0:
            raise ValueError(f"tolerance_m must be positive, got {self.tolerance_m}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        if not self.min_speed_mps > 0:
            raise ValueError(f"min_speed_mps must be positive, got {self.min_speed_mps}")


def rdp_indices(points: np.ndarray, tolerance_m: float) -> np.ndarray:
    """Ramer-Douglas-Peucker on a 3D polyline: indices of the vertices kept.

    Every input point ends within ``tolerance_m`` of the segment joining the
    kept vertices that bracket it; the first and last points are always kept.
    """
    pts = np.asarray(points, dtype=float)
    n = pts.shape[0]
    if n <= 2:
        return np.arange(n)
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        d = segment_distance(pts[i + 1 : j], pts[i], pts[j])
        k = int(np.argmax(d))
        if d[k] > tolerance_m:
            m = i + 1 + k
            keep[m] = True
            stack.append((i, m))
            stack.append((m, j))
    return np.flatnonzero(keep)


def polyline_distance(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Distance [m] of each of (N, 3) ``points`` to the polyline through ``vertices``."""
    pts = np.asarray(points, dtype=float)
    v = np.asarray(vertices, dtype=float)
    if v.shape[0] == 1:
        return np.linalg.norm(pts - v[0], axis=1)
    best = np.full(pts.shape[0], np.inf)
    for a, b in zip(v[:-1], v[1:], strict=True):
        best = np.minimum(best, segment_distance(pts, a, b))
    return best


# ---------------------------------------------------------------- reduction


@dataclass(frozen=True)
class _Dense:
    t: np.ndarray
    p: np.ndarray
    speed: np.ndarray
    yaw: np.ndarray


def _densify(traj: Trajectory, substeps: int) -> _Dense:
    n = traj.t_s.shape[0]
    ts = np.interp(np.arange((n - 1) * substeps + 1) / substeps, np.arange(n), traj.t_s)
    samples = [traj.sample(float(t)) for t in ts]
    p = np.array([s.position_enu_m for s in samples])
    v = np.array([s.velocity_enu_mps for s in samples])
    yaw = np.array([s.yaw_enu_rad for s in samples])
    # sample() reports rest after the last knot; the knot's own velocity matters here.
    v[-1] = traj.velocity_enu_mps[-1]
    return _Dense(ts, p, np.linalg.norm(v, axis=1), yaw)


@dataclass(frozen=True)
class _Run:
    """A dwell candidate: dense indices [a, b] and the task it serves."""

    a: int
    b: int
    task: str | None


def _dwell_runs(d: _Dense, windows: Sequence[TaskWindow], opts: PathOptions) -> list[_Run]:
    runs: list[_Run] = []
    for w in windows:
        idx = np.flatnonzero((d.t >= w.start_s - 1e-9) & (d.t <= w.end_s + 1e-9))
        if idx.size:
            runs.append(_Run(int(idx[0]), int(idx[-1]), w.task))
    for k, j in true_runs(d.speed < opts.rest_speed_mps):
        if d.t[j] - d.t[k] >= opts.min_rest_s - 1e-9:
            runs.append(_Run(k, j, None))
    runs.sort(key=lambda r: (r.a, r.b))
    merged: list[_Run] = []
    for r in runs:
        if merged and r.a <= merged[-1].b:
            last = merged[-1]
            merged[-1] = _Run(last.a, max(last.b, r.b), last.task or r.task)
        else:
            merged.append(r)
    return merged


@dataclass(frozen=True)
class _Vertex:
    pos: np.ndarray
    arrive: int
    depart: int
    task: str | None
    dwell: bool


def _reduce(d: _Dense, runs: Sequence[_Run], tol: float) -> list[_Vertex]:
    """Waypoint vertices: collapsed dwells plus RDP vertices in between."""
    n = d.t.shape[0]
    # Anchors: (first index, last index, position, task, is_dwell), in time order.
    anchors: list[_Vertex] = []
    for r in runs:
        seg = d.p[r.a : r.b + 1]
        centre = (seg.min(axis=0) + seg.max(axis=0)) / 2.0
        if float(np.max(np.linalg.norm(seg - centre, axis=1))) <= tol:
            anchors.append(_Vertex(centre, r.a, r.b, r.task, True))
        else:
            anchors.append(_Vertex(d.p[r.a].copy(), r.a, r.a, r.task, False))
            anchors.append(_Vertex(d.p[r.b].copy(), r.b, r.b, r.task, False))
    if not anchors or anchors[0].arrive > 0:
        anchors.insert(0, _Vertex(d.p[0].copy(), 0, 0, None, False))
    if anchors[-1].depart < n - 1:
        anchors.append(_Vertex(d.p[n - 1].copy(), n - 1, n - 1, None, False))
    out: list[_Vertex] = [anchors[0]]
    for prev, nxt in zip(anchors[:-1], anchors[1:], strict=True):
        i, j = prev.depart, nxt.arrive
        if j - i >= 2:
            pts = d.p[i : j + 1].copy()
            pts[0], pts[-1] = prev.pos, nxt.pos
            keep = rdp_indices(pts, tol)
            for k in keep[1:-1]:
                out.append(_Vertex(d.p[i + int(k)].copy(), i + int(k), i + int(k), None, False))
        out.append(nxt)
    return out


def _horizontal_limit(v: Vehicle) -> tuple[float, float]:
    vmax = math.hypot(v.max_velocity_mps[0], v.max_velocity_mps[1])
    amax = math.hypot(v.max_acceleration_mps2[0], v.max_acceleration_mps2[1])
    return vmax, amax


def _timing(
    d: _Dense, verts: list[_Vertex], vehicle: Vehicle, opts: PathOptions
) -> tuple[list[float], list[float], float, float, float]:
    """Per-vertex hold and leg speed; max time deviation; mission and stop-and-go durations."""
    vmax, amax = _horizontal_limit(vehicle)
    vmax = max(vmax, opts.min_speed_mps)
    holds = [float(d.t[v.depart] - d.t[v.arrive]) for v in verts]
    speeds = [0.0] * len(verts)
    t_now = float(d.t[verts[0].arrive])
    t_stop = t_now
    max_dev = 0.0
    for j, v in enumerate(verts):
        # Samples inside a dwell are "holding": the mission is there too.
        t_arr_mission = t_now
        max_dev = max(max_dev, abs(t_arr_mission - float(d.t[v.arrive])))
        if j == len(verts) - 1:
            t_now += holds[j]
            t_stop += holds[j]
            break
        nxt = verts[j + 1]
        length = float(np.linalg.norm(nxt.pos - v.pos))
        plan_dur = float(d.t[nxt.arrive] - d.t[v.depart])
        if length < 1e-6:
            speed = 0.0
            holds[j] += plan_dur
            fly = 0.0
        else:
            speed = length / plan_dur if plan_dur > 0 else vmax
            speed = min(max(speed, opts.min_speed_mps), vmax)
            fly = length / speed
            if fly < plan_dur:
                holds[j] += plan_dur - fly
        speeds[j] = speed
        t_dep = t_now + holds[j]
        # Time deviation of each plan sample on this leg, projected on the chord.
        if speed > 0:
            seg = d.p[v.depart : nxt.arrive + 1]
            ab = nxt.pos - v.pos
            s = np.clip((seg - v.pos) @ ab / (length * length), 0.0, 1.0) * length
            t_mission = t_dep + s / speed
            dev = np.abs(t_mission - d.t[v.depart : nxt.arrive + 1])
            # Samples before departure belong to the hold at the waypoint.
            waiting = d.t[v.depart : nxt.arrive + 1] < t_dep
            dev = np.where(waiting & (s < 1e-9), 0.0, dev)
            max_dev = max(max_dev, float(np.max(dev)))
        t_now = t_dep + fly
        t_stop += holds[j] + fly
        if speed > 0 and amax > 0:
            # Trapezoid (or triangle) profile from rest to rest.
            if length >= speed * speed / amax:
                t_stop += speed / amax
            else:
                t_stop += 2.0 * math.sqrt(length / amax) - fly
    return holds, speeds, max_dev, t_now - float(d.t[0]), t_stop - float(d.t[0])


# ---------------------------------------------------------------- the path


@dataclass(frozen=True)
class MissionPath:
    """One vehicle's plan as a mission path (no firmware, no MAVLink yet).

    Attributes:
        vehicle: vehicle name.
        waypoints: the reduced path with timing [ENU, plan time].
        home_enu_m: the launch point [m; scenario ENU]: the home's x, y at the
            ground height ``PathOptions.ground_z_enu_m``.
        fidelity: path bound and timing loss.
    """

    vehicle: str
    waypoints: tuple[Waypoint, ...]
    home_enu_m: Vec3
    fidelity: Fidelity


def _waypoint_yaw(d: _Dense, v: _Vertex, scenario: Scenario) -> float:
    """An inspection waypoint's target heading when it has one, else the plan's heading at arrival [rad; ENU]."""
    req = RequirementId.parse(v.task) if v.task is not None else None
    if req is not None and req.kind is RequirementKind.TARGET:
        for tgt in scenario.targets:
            if tgt.name == req.subject and tgt.yaw_enu_rad is not None:
                return float(tgt.yaw_enu_rad)
    return float(d.yaw[v.arrive])


def mission_path(
    scenario: Scenario, vehicle_name: str, vehicle_plan: VehiclePlan, options: PathOptions | None = None
) -> MissionPath:
    """One vehicle's mission path from its plan.

    Args:
        scenario: the scenario (vehicle limits, target headings).
        vehicle_name: which vehicle.
        vehicle_plan: its trajectory [ENU] and task windows.
        options: tolerance and the rest (default: 0.3 m).

    Raises:
        MissionPathError: the vehicle is unknown, or the reduction missed the tolerance.
    """
    opts = options or PathOptions()
    try:
        vehicle = scenario.vehicle(vehicle_name)
    except KeyError as exc:
        raise MissionPathError(str(exc.args[0])) from None
    d = _densify(vehicle_plan.trajectory, opts.substeps)
    verts = _reduce(d, _dwell_runs(d, vehicle_plan.tasks, opts), opts.tolerance_m)
    holds, speeds, max_dev, mission_dur, stop_dur = _timing(d, verts, vehicle, opts)
    bound = float(np.max(polyline_distance(d.p, np.array([v.pos for v in verts]))))
    if bound > opts.tolerance_m + 1e-9:
        raise MissionPathError(
            f"vehicle {vehicle_name}: reduced path is {bound:.3f} m from the plan, "
            f"above the {opts.tolerance_m} m tolerance"
        )
    waypoints = tuple(
        Waypoint((float(v.pos[0]), float(v.pos[1]), float(v.pos[2])), float(d.t[v.arrive]),
                 float(d.t[v.depart]), holds[j], speeds[j], _waypoint_yaw(d, v, scenario), v.task)
        for j, v in enumerate(verts)
    )
    fidelity = Fidelity(
        tolerance_m=opts.tolerance_m,
        path_bound_m=bound,
        n_plan_samples=int(d.t.shape[0]),
        n_waypoints=len(waypoints),
        max_time_deviation_s=max_dev,
        plan_duration_s=float(d.t[-1] - d.t[0]),
        mission_duration_s=mission_dur,
        stop_and_go_duration_s=stop_dur,
    )
    home = (float(vehicle.home_enu_m[0]), float(vehicle.home_enu_m[1]), float(opts.ground_z_enu_m))
    return MissionPath(vehicle_name, waypoints, home, fidelity)
