"""Planned trajectories as autopilot missions (PX4 and ArduPilot dialects).

Streaming setpoints reproduces a plan exactly but needs a live link for the
whole flight. An uploaded mission flies on its own, at the cost of fidelity:
the autopilot flies straight lines between waypoints at a commanded speed.
This module turns one vehicle's :class:`~planning.trajectory.Trajectory` into
such a mission and says what was lost:

1. The plan is sampled densely (``substeps`` points per planner step, with the
   planner's own Hermite interpolation), so the bound below covers the motion
   *between* knots too.
2. Dwell runs are found: every task window, and every stretch where the plan
   is at rest (speed < ``rest_speed_mps`` for at least ``min_rest_s``). A run
   whose samples all lie within the tolerance of one point becomes one
   waypoint with a hold time (waypoint param1) -- that is how the "stay
   inside the target for T_ins" of a pylon inspection reaches the autopilot.
   A run that moves more than that keeps its first and last sample as
   waypoints, so the task window's ends are never simplified away.
3. Between dwell points the path is reduced with Ramer-Douglas-Peucker in 3D
   (point-to-segment distance), keeping as few vertices as leave every dense
   sample within ``tolerance_m`` of the waypoint polyline.
4. Each leg gets the constant speed that makes the vehicle arrive at the next
   waypoint at the plan's time (``MAV_CMD_DO_CHANGE_SPEED``), clipped to
   [``min_speed_mps``, the vehicle's horizontal speed limit]; a leg slower than
   the minimum speed is flown at the minimum and the spare time is added to
   the hold at its start, so waypoint arrival times still match the plan.

Frames: the plan is in the scenario ENU frame. Mission positions are WGS84
latitude/longitude [deg] from the scenario ``origin`` (pymap3d), altitude is
relative to the vehicle's launch point [m] (``MAV_FRAME_GLOBAL_RELATIVE_ALT_INT``),
which is taken to be at ENU height ``ground_z_enu_m`` (default 0, i.e. the
origin's altitude is the ground). MAVLink headings are NED degrees, clockwise
from north, in [0, 360).

Dialect differences handled here (see docs/missions.md):

* ArduPilot reserves sequence 0 for home: a home item (NAV_WAYPOINT, frame
  GLOBAL, altitude AMSL) is prepended; the vehicle overwrites it with its own.
  PX4 keeps home outside the mission.
* NAV_TAKEOFF: PX4 takes off at the item's lat/lon and uses param4 as yaw;
  ArduCopter ignores params 1-4 and lat/lon and climbs where it stands, so
  they are sent as 0.
* Headings: PX4 takes the waypoint's param4 (yaw). ArduCopter ignores
  waypoint yaw, so a ``MAV_CMD_CONDITION_YAW`` (param1 heading, param3
  direction, param4 0 = absolute) precedes each waypoint whose heading
  differs from the previous one.
* DO_CHANGE_SPEED: param1 1 = ground speed, param2 speed [m/s], param3 -1
  (throttle unchanged), param4 0 (absolute). Both read param2; ArduCopter
  ignores param1/param3.
* Waypoint hold (param1): PX4 keeps a float; ArduCopter stores whole seconds
  and drops params 2-4, so holds are rounded and param2 is sent as 0
  (``Fidelity.hold_rounding_s`` reports the loss).
* NAV_LAND: PX4 uses param4 as yaw (sent as the final heading, never NaN);
  ArduPilot ignores it.

Pure: no I/O, no clock, no printing.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from planning.errors import PlanningError, ScenarioError
from planning.plan import Plan, VehiclePlan
from planning.scenario import Autopilot, Origin, Scenario, Vehicle
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory

LatLonAlt = tuple[float, float, float]
GeodeticConverter = Callable[[np.ndarray, Origin], tuple[np.ndarray, np.ndarray]]
"""(N, 3) ENU positions [m] and the origin -> (lat_deg (N,), lon_deg (N,))."""


class MavCmd(enum.IntEnum):
    """The MAV_CMD values a mission uses (values of the MAVLink common dialect)."""

    NAV_WAYPOINT = 16
    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    CONDITION_YAW = 115
    DO_CHANGE_SPEED = 178


class MavFrame(enum.IntEnum):
    """The MAV_FRAME values a mission uses."""

    GLOBAL = 0
    MISSION = 2
    GLOBAL_RELATIVE_ALT = 3
    GLOBAL_RELATIVE_ALT_INT = 6


class Dialect(enum.Enum):
    """Which autopilot's mission conventions to follow."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"

    @classmethod
    def for_autopilot(cls, autopilot: Autopilot) -> Dialect:
        """The dialect of a scenario vehicle's autopilot."""
        return cls.PX4 if autopilot is Autopilot.PX4 else cls.ARDUPILOT


class MissionEnd(enum.Enum):
    """How a mission ends."""

    LAND = "land"
    """NAV_LAND at the vehicle's home."""
    RTL = "rtl"
    """NAV_RETURN_TO_LAUNCH (the autopilot's own return: its RTL altitude applies)."""


class MissionItemsError(PlanningError):
    """A plan cannot be turned into a mission (names the vehicle and why)."""


@dataclass(frozen=True)
class MissionItem:
    """One autopilot-neutral mission item (a MISSION_ITEM_INT before encoding).

    Attributes:
        command: MAV_CMD value.
        frame: MAV_FRAME value.
        param1..param4: command parameters (float32 on the wire).
        lat_deg: x: latitude [deg, WGS84] (0 when unused).
        lon_deg: y: longitude [deg, WGS84] (0 when unused).
        alt_m: z: altitude [m], relative to home for the RELATIVE_ALT frames,
            above mean sea level for GLOBAL.
        autocontinue: continue to the next item when this one completes.
        note: why the item is there (``takeoff``, ``dwell target:T1``...); not sent.
    """

    command: int
    frame: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0
    autocontinue: bool = True
    note: str = field(default="", compare=False)

    @property
    def params(self) -> tuple[float, float, float, float]:
        """(param1, param2, param3, param4)."""
        return (self.param1, self.param2, self.param3, self.param4)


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
            from the dialect's hold resolution (ArduCopter: whole seconds) [s];
            the mission can drift from the plan's timeline by up to this much.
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
class MissionOptions:
    """How to build a mission.

    Attributes:
        tolerance_m: max distance of the waypoint path from the plan [m].
        end: land at home or RTL.
        substeps: dense samples per planner step used for the bound.
        min_speed_mps: slowest commanded leg speed [m/s] (autopilots refuse
            or misbehave on tiny speeds).
        rest_speed_mps: speed below which the plan counts as at rest [m/s].
        min_rest_s: a rest shorter than this is not a dwell [s].
        acceptance_radius_m: waypoint param2 (PX4; ArduCopter uses WPNAV_RADIUS) [m].
        yaw_tolerance_deg: heading changes smaller than this emit no
            CONDITION_YAW (ArduPilot) [deg].
        min_takeoff_alt_m: lowest takeoff altitude [m above launch].
        ground_z_enu_m: ENU height of the launch points [m].
    """

    tolerance_m: float = 0.3
    end: MissionEnd = MissionEnd.LAND
    substeps: int = 4
    min_speed_mps: float = 0.2
    rest_speed_mps: float = 0.05
    min_rest_s: float = 0.5
    acceptance_radius_m: float = 0.5
    yaw_tolerance_deg: float = 2.0
    min_takeoff_alt_m: float = 1.0
    ground_z_enu_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.tolerance_m > 0:
            raise ValueError(f"tolerance_m must be positive, got {self.tolerance_m}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        if not self.min_speed_mps > 0:
            raise ValueError(f"min_speed_mps must be positive, got {self.min_speed_mps}")


@dataclass(frozen=True)
class VehicleMission:
    """One vehicle's mission.

    Attributes:
        vehicle: vehicle name.
        dialect: the autopilot conventions the items follow.
        items: the items in upload order (index = MAVLink seq; for ArduPilot
            item 0 is home).
        home: launch point (lat [deg], lon [deg], alt AMSL [m]).
        waypoints: the reduced path with timing.
        fidelity: path bound and timing loss.
    """

    vehicle: str
    dialect: Dialect
    items: tuple[MissionItem, ...]
    home: LatLonAlt
    waypoints: tuple[Waypoint, ...]
    fidelity: Fidelity


# ---------------------------------------------------------------- geometry


def yaw_enu_to_ned_deg(yaw_enu_rad: float) -> float:
    """ENU yaw [rad, 0 = east, CCW] as a MAVLink heading [deg, 0 = north, CW] in [0, 360)."""
    deg = 90.0 - math.degrees(yaw_enu_rad)
    out = deg % 360.0
    return 0.0 if math.isclose(out, 360.0) else out


def enu_to_latlon(p_enu_m: np.ndarray, origin: Origin) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) ENU positions [m] -> latitude, longitude [deg, WGS84] (pymap3d)."""
    import pymap3d

    p = np.atleast_2d(np.asarray(p_enu_m, dtype=float))
    lat, lon, _ = pymap3d.enu2geodetic(
        p[:, 0], p[:, 1], p[:, 2], origin.lat_deg, origin.lon_deg, origin.alt_m
    )
    return np.asarray(lat, dtype=float).reshape(-1), np.asarray(lon, dtype=float).reshape(-1)


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance [m] of each of (N, 3) ``points`` to the segment ``a``-``b``."""
    ab = b - a
    denom = float(ab @ ab)
    if denom <= 0.0:
        return np.linalg.norm(points - a, axis=1)
    s = np.clip((points - a) @ ab / denom, 0.0, 1.0)
    return np.linalg.norm(points - (a + s[:, None] * ab), axis=1)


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
        d = point_segment_distance(pts[i + 1 : j], pts[i], pts[j])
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
        best = np.minimum(best, point_segment_distance(pts, a, b))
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


def _dwell_runs(d: _Dense, windows: Sequence[TaskWindow], opts: MissionOptions) -> list[_Run]:
    runs: list[_Run] = []
    for w in windows:
        idx = np.flatnonzero((d.t >= w.start_s - 1e-9) & (d.t <= w.end_s + 1e-9))
        if idx.size:
            runs.append(_Run(int(idx[0]), int(idx[-1]), w.task))
    at_rest = d.speed < opts.rest_speed_mps
    k = 0
    n = at_rest.shape[0]
    while k < n:
        if not at_rest[k]:
            k += 1
            continue
        j = k
        while j + 1 < n and at_rest[j + 1]:
            j += 1
        if d.t[j] - d.t[k] >= opts.min_rest_s - 1e-9:
            runs.append(_Run(k, j, None))
        k = j + 1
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
    d: _Dense, verts: list[_Vertex], vehicle: Vehicle, opts: MissionOptions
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


# ---------------------------------------------------------------- items


def _waypoint_yaw(d: _Dense, v: _Vertex, scenario: Scenario) -> float:
    if v.task is not None and v.task.startswith("target:"):
        for tgt in scenario.targets:
            if f"target:{tgt.name}" == v.task and tgt.yaw_enu_rad is not None:
                return float(tgt.yaw_enu_rad)
    return float(d.yaw[v.arrive])


def mission_for_vehicle(
    scenario: Scenario,
    vehicle_name: str,
    vehicle_plan: VehiclePlan,
    *,
    dialect: Dialect | None = None,
    options: MissionOptions | None = None,
    to_latlon: GeodeticConverter | None = None,
) -> VehicleMission:
    """One vehicle's mission from its plan.

    Args:
        scenario: the scenario (its ``origin`` is required).
        vehicle_name: which vehicle.
        vehicle_plan: its trajectory [ENU] and task windows.
        dialect: PX4 or ArduPilot; default from the vehicle's ``mavlink.autopilot``.
        options: tolerance and the rest (defaults: 0.3 m, land at home).
        to_latlon: ENU -> lat/lon converter; default :func:`enu_to_latlon`.

    Raises:
        ScenarioError: the scenario has no origin.
        MissionItemsError: the vehicle is unknown.
    """
    opts = options or MissionOptions()
    if scenario.origin is None:
        raise ScenarioError("origin", "a mission needs the scenario's geodetic origin (lat, lon, alt)")
    try:
        vehicle = scenario.vehicle(vehicle_name)
    except KeyError as exc:
        raise MissionItemsError(str(exc.args[0])) from None
    dia = dialect or Dialect.for_autopilot(vehicle.mavlink.autopilot)
    convert = to_latlon or enu_to_latlon
    origin = scenario.origin

    d = _densify(vehicle_plan.trajectory, opts.substeps)
    runs = _dwell_runs(d, vehicle_plan.tasks, opts)
    verts = _reduce(d, runs, opts.tolerance_m)
    holds, speeds, max_dev, mission_dur, stop_dur = _timing(d, verts, vehicle, opts)
    vpos = np.array([v.pos for v in verts])
    bound = float(np.max(polyline_distance(d.p, vpos)))
    if bound > opts.tolerance_m + 1e-9:
        raise MissionItemsError(
            f"vehicle {vehicle_name}: reduced path is {bound:.3f} m from the plan, "
            f"above the {opts.tolerance_m} m tolerance"
        )
    waypoints = tuple(
        Waypoint(
            (float(v.pos[0]), float(v.pos[1]), float(v.pos[2])),
            float(d.t[v.arrive]),
            float(d.t[v.depart]),
            holds[j],
            speeds[j],
            _waypoint_yaw(d, v, scenario),
            v.task,
        )
        for j, v in enumerate(verts)
    )
    home_enu = np.array(
        [[vehicle.home_enu_m[0], vehicle.home_enu_m[1], opts.ground_z_enu_m]], dtype=float
    )
    lat, lon = convert(np.vstack([vpos, home_enu]), origin)
    home: LatLonAlt = (float(lat[-1]), float(lon[-1]), origin.alt_m + opts.ground_z_enu_m)
    items = _items(dia, waypoints, lat[:-1], lon[:-1], home, opts)
    fidelity = Fidelity(
        tolerance_m=opts.tolerance_m,
        path_bound_m=bound,
        n_plan_samples=int(d.t.shape[0]),
        n_waypoints=len(waypoints),
        max_time_deviation_s=max_dev,
        plan_duration_s=float(d.t[-1] - d.t[0]),
        mission_duration_s=mission_dur,
        stop_and_go_duration_s=stop_dur,
        hold_rounding_s=sum(abs(_hold_param(w.hold_s, dia is Dialect.PX4) - w.hold_s) for w in waypoints),
    )
    return VehicleMission(vehicle_name, dia, tuple(items), home, waypoints, fidelity)


def _hold_param(hold_s: float, px4: bool) -> float:
    # ArduCopter stores the waypoint delay as whole seconds (uint16); PX4 keeps a float.
    return round(hold_s, 3) if px4 else float(round(hold_s))


def _items(
    dia: Dialect,
    wps: Sequence[Waypoint],
    lat: np.ndarray,
    lon: np.ndarray,
    home: LatLonAlt,
    opts: MissionOptions,
) -> list[MissionItem]:
    rel = MavFrame.GLOBAL_RELATIVE_ALT_INT
    px4 = dia is Dialect.PX4
    items: list[MissionItem] = []
    if not px4:
        items.append(MissionItem(MavCmd.NAV_WAYPOINT, MavFrame.GLOBAL, lat_deg=home[0],
                                 lon_deg=home[1], alt_m=home[2], note="home (ArduPilot seq 0)"))
    z0 = wps[0].pos_enu_m[2] - opts.ground_z_enu_m
    takeoff_alt = max(z0, opts.min_takeoff_alt_m)
    yaw0 = yaw_enu_to_ned_deg(wps[0].yaw_enu_rad)
    if px4:
        items.append(MissionItem(MavCmd.NAV_TAKEOFF, rel, param4=yaw0, lat_deg=home[0],
                                 lon_deg=home[1], alt_m=takeoff_alt, note="takeoff"))
    else:
        items.append(MissionItem(MavCmd.NAV_TAKEOFF, rel, alt_m=takeoff_alt, note="takeoff"))
    last_speed = -1.0
    last_yaw = yaw0
    for j, wp in enumerate(wps):
        yaw = yaw_enu_to_ned_deg(wp.yaw_enu_rad)
        if not px4:
            turn = (yaw - last_yaw + 180.0) % 360.0 - 180.0
            if j == 0 or abs(turn) > opts.yaw_tolerance_deg:
                items.append(MissionItem(MavCmd.CONDITION_YAW, MavFrame.MISSION, param1=yaw,
                                         param3=1.0 if turn >= 0 else -1.0,
                                         note=f"heading for waypoint {j}"))
                last_yaw = yaw
        note = f"dwell {wp.task}" if wp.task else f"waypoint {j}"
        items.append(MissionItem(
            MavCmd.NAV_WAYPOINT, rel,
            param1=_hold_param(wp.hold_s, px4),
            param2=opts.acceptance_radius_m if px4 else 0.0,
            param3=0.0,
            param4=yaw if px4 else 0.0,
            lat_deg=float(lat[j]), lon_deg=float(lon[j]),
            alt_m=wp.pos_enu_m[2] - opts.ground_z_enu_m,
            note=note,
        ))
        if j < len(wps) - 1 and wp.speed_to_next_mps > 0 and abs(wp.speed_to_next_mps - last_speed) > 0.01:
            items.append(MissionItem(MavCmd.DO_CHANGE_SPEED, MavFrame.MISSION, param1=1.0,
                                     param2=round(wp.speed_to_next_mps, 3), param3=-1.0,
                                     note=f"speed of leg {j}->{j + 1}"))
            last_speed = wp.speed_to_next_mps
    final_yaw = yaw_enu_to_ned_deg(wps[-1].yaw_enu_rad)
    if opts.end is MissionEnd.LAND:
        items.append(MissionItem(MavCmd.NAV_LAND, rel, param4=final_yaw if px4 else 0.0,
                                 lat_deg=home[0], lon_deg=home[1], alt_m=0.0, note="land at home"))
    else:
        items.append(MissionItem(MavCmd.NAV_RETURN_TO_LAUNCH, MavFrame.MISSION, note="return to launch"))
    return items


def fleet_missions(
    scenario: Scenario,
    plan: Plan,
    *,
    dialects: Mapping[str, Dialect] | None = None,
    options: MissionOptions | None = None,
    to_latlon: GeodeticConverter | None = None,
) -> dict[str, VehicleMission]:
    """Every planned vehicle's mission (vehicle name -> mission), in plan order.

    Raises:
        MissionItemsError: the plan names a vehicle the scenario does not have.
    """
    out: dict[str, VehicleMission] = {}
    for name, vp in plan.vehicles.items():
        if name not in scenario.vehicle_names:
            raise MissionItemsError(
                f"plan vehicle {name!r} is not in scenario {scenario.name!r} "
                f"(vehicles: {', '.join(scenario.vehicle_names)})"
            )
        out[name] = mission_for_vehicle(
            scenario, name, vp, dialect=(dialects or {}).get(name), options=options, to_latlon=to_latlon
        )
    return out
