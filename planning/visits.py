"""Visits: how a vehicle does one node of the MILP graph, and how long everything takes.

A task is satisfied by *staying inside* its box (a pylon target) or inside its
side box *and* within the blade's distance band (a blade side) for T_ins /
T_bla; the vehicle need not reach the centre. So every task has an
:class:`Area`: its box shrunk by a margin (:func:`visit_margin`, so the exact
robustness of a hold there stays positive and the optimizer can raise it),
for blade sides intersected with the distance band shrunk by the same margin,
and kept clear of the obstacles. A vehicle does a task by a :class:`Hold`: it
hovers at one point of the area for the task's time (plus slack).

Which point? The one that makes the vehicle's route fastest, which depends on
the neighbours, i.e. on the order the MILP chooses. Hence two steps:

* MILP edge costs (:meth:`FlightModel.link`) use the *nearest pair* of
  points between the two areas (minimum rest-to-rest flight time over a grid
  of candidate points of each area), an optimistic estimate;
* once the order is known, :meth:`FlightModel.place` picks every hold point
  of a route at once: a shortest path through the layers of candidate points
  (dynamic programming, exact on the candidate grids), preferring points near
  the area centres among equally fast ones. The resulting timeline is the
  route's true duration (:meth:`FlightModel.route_steps`), which the MILP
  loop checks against the horizon (:func:`planning.milp.assign_tasks`).

Graph nodes: a pylon target is one node; a blade is one node (the paper: "the
four blade extreme points (two on each side) are considered as a single node
... to guarantee seamless coverage": one vehicle covers all its sides in a
row, in one of two side orders) or, as a relaxation, one node per side.

:class:`FlightModel` turns visits and transfers into grid-snapped rest-to-rest
motion segments for one vehicle (see :mod:`planning.primitives`).

All positions [m; scenario ENU], durations in sampling intervals or [s].
"""

from __future__ import annotations

import enum
import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from planning.geometry import nearest_box_points, segment_distance
from planning.min_time import paired_line_times, straight_line_times
from planning.primitives import (
    GridProfile,
    Router,
    grid_profile,
    grid_steps,
    segments_hit_boxes,
)
from planning.requirements import RequirementId, RequirementKind
from planning.scenario import Box, Scenario, Vehicle

Vec3 = tuple[float, float, float]

#: Largest margin [m] by which a task box is shrunk to get its hold area.
MAX_VISIT_MARGIN_M = 0.25
#: The margin never exceeds this fraction of the box's half-size on any axis.
VISIT_MARGIN_FRACTION = 0.4
#: Candidate grid points per axis of a target's area (boundaries included).
TARGET_GRID = 4
#: Candidate grid points per axis of a blade side's area (before the band filter).
BLADE_GRID = 4
#: Among equally fast hold points prefer the one nearer the area centre: cost [s/m].
CENTRE_PREFERENCE_S_PER_M = 1e-3
#: Extra cost [s] of a straight candidate leg through an (inflated) obstacle in placement.
BLOCKED_LEG_PENALTY_S = 3.0


@dataclass(frozen=True)
class BladeBand:
    """Distances [m] from the blade segment ``rotor_shaft -> leading_edge`` a hold must keep."""

    rotor_shaft: Vec3
    leading_edge: Vec3
    min_m: float
    max_m: float

    def distance_m(self, p_enu_m: np.ndarray) -> np.ndarray:
        """Distance [m] of each point of (n, 3) ``p_enu_m`` to the blade segment."""
        return np.asarray(segment_distance(p_enu_m, self.rotor_shaft, self.leading_edge))

    def slack_m(self, p_enu_m: np.ndarray) -> np.ndarray:
        """How far inside the band each point is [m] (negative: outside)."""
        d = self.distance_m(p_enu_m)
        return np.minimum(d - self.min_m, self.max_m - d)

    def facing_yaw(self, p_enu_m: Sequence[float]) -> float | None:
        """Heading [rad; ENU] from ``p_enu_m`` towards the nearest blade point, None if nearly vertical."""
        a = np.asarray(self.rotor_shaft, dtype=float)
        ab = np.asarray(self.leading_edge, dtype=float) - a
        p = np.asarray(p_enu_m, dtype=float)
        s = min(max(float((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0), 1.0)
        d = a + s * ab - p
        return math.atan2(float(d[1]), float(d[0])) if float(np.hypot(d[0], d[1])) > 0.1 else None


@dataclass(frozen=True)
class Area:
    """Where a vehicle may hold to do a task.

    Attributes:
        region: the task box shrunk by the visit margin [m; ENU].
        band: for blade sides, the distance band shrunk by the margin; else None.
        keep_out: obstacle boxes inflated by the obstacle margin, to stay out of
            when possible [m; ENU].
        grid: candidate points per axis.
    """

    region: Box
    band: BladeBand | None = None
    keep_out: tuple[Box, ...] = ()
    grid: int = TARGET_GRID

    def contains(self, p_enu_m: np.ndarray) -> np.ndarray:
        """Whether each point of (n, 3) ``p_enu_m`` is in the region and the band (keep-out ignored)."""
        p = np.asarray(p_enu_m, dtype=float).reshape(-1, 3)
        ok = np.all((p >= np.asarray(self.region.lo) - 1e-9) & (p <= np.asarray(self.region.hi) + 1e-9), axis=1)
        if self.band is not None:
            ok &= self.band.slack_m(p) >= -1e-9
        return np.asarray(ok)

    def candidates(self) -> np.ndarray:
        """(n, 3) candidate hold points [m; ENU] (cached; read-only), see :func:`area_candidates`."""
        return area_candidates(self)


@functools.lru_cache(maxsize=512)
def area_candidates(area: Area) -> np.ndarray:
    """Grid points of the area's box that lie in its band and outside its keep-out boxes.

    When no grid point is in the band, the points deepest into it are kept
    (the optimizer has to finish the job); when keep-out removes every point,
    it is ignored. The result is read-only.
    """
    lo = np.asarray(area.region.lo, dtype=float)
    hi = np.asarray(area.region.hi, dtype=float)
    axes = [np.linspace(lo[j], hi[j], area.grid) if hi[j] > lo[j] else np.asarray([lo[j]]) for j in range(3)]
    pts = np.array(np.meshgrid(*axes, indexing="ij")).reshape(3, -1).T
    if area.band is not None:
        slack = area.band.slack_m(pts)
        keep = slack >= 0.0
        if not np.any(keep):
            keep = slack >= float(np.max(slack)) - 1e-6
        pts = pts[keep]
    if area.keep_out:
        olo = np.asarray([b.lo for b in area.keep_out], dtype=float)
        ohi = np.asarray([b.hi for b in area.keep_out], dtype=float)
        inside = np.any(np.all((pts[:, None, :] > olo[None]) & (pts[:, None, :] < ohi[None]), axis=2), axis=1)
        if not np.all(inside):
            pts = pts[~inside]
    pts = np.ascontiguousarray(pts)
    pts.setflags(write=False)
    return pts


def visit_margin(box: Box) -> Vec3:
    """Per-axis margin [m] by which a task box is shrunk: min(0.25, 0.4 * half-size)."""
    h = box.half_size
    return tuple(min(MAX_VISIT_MARGIN_M, VISIT_MARGIN_FRACTION * x) for x in h)  # type: ignore[return-value]


def _shrunk(box: Box) -> Box:
    m = visit_margin(box)
    return Box(box.name, tuple(box.lo[j] + m[j] for j in range(3)),  # type: ignore[arg-type]
               tuple(box.hi[j] - m[j] for j in range(3)))  # type: ignore[arg-type]


@dataclass(frozen=True)
class Hold:
    """Hover at ``point_enu_m`` for at least ``min_duration_s`` doing ``task``.

    Attributes:
        task: the task name.
        point_enu_m: where to hover [m; ENU]. In the visits of
            :func:`scenario_visits` it is the area's candidate nearest its
            centre; :meth:`FlightModel.place` replaces it by the route's best point.
        min_duration_s: T_ins or T_bla [s].
        yaw_enu_rad: heading while holding [rad; ENU]; None means keep the
            heading of arrival.
        area: where the hold may be placed (None: only at ``point_enu_m``).
        exit_enu_m: where the vehicle is when the task time is over [m; ENU]:
            during the task it moves slowly in a straight line (rest to rest)
            from ``point_enu_m`` to here, inside the area; None: it hovers
            at ``point_enu_m``.
        arrive_credit: the end of the arrival leg that lies inside the area
            counts towards the task time, so the vehicle hovers only for what
            is missing (exclusive with ``exit_enu_m``).
    """

    task: str
    point_enu_m: Vec3
    min_duration_s: float
    yaw_enu_rad: float | None
    area: Area | None = None
    exit_enu_m: Vec3 | None = None
    arrive_credit: bool = False

    @property
    def end_enu_m(self) -> Vec3:
        """Where the hold ends [m; ENU]."""
        return self.point_enu_m if self.exit_enu_m is None else self.exit_enu_m


@dataclass(frozen=True)
class Visit:
    """One way of doing one MILP node.

    Attributes:
        node: the node's name (``target:T1``, ``blade:blade1`` or, per side, ``blade:blade1_front``).
        tasks: the task names done, in order.
        pieces: the holds, in order.
        vehicles: who may do it.
        variant: a short label of the variant (``""`` for targets).
    """

    node: str
    tasks: tuple[str, ...]
    pieces: tuple[Hold, ...]
    vehicles: tuple[str, ...]
    variant: str = ""


class SegmentKind(enum.Enum):
    """What a vehicle is doing during a segment."""

    FLY = "fly"
    HOLD = "hold"


@dataclass(frozen=True)
class Segment:
    """A piece of one vehicle's timeline: a rest-to-rest grid profile (a hold when p0 == p1).

    Attributes:
        profile: the motion.
        kind: flying between nodes, holding in a target, sweeping a blade side.
        task: the task done during it (None while flying).
        yaw_enu_rad: the heading to hold, or None for "along the motion"
            (or, when not moving, the previous heading).
        lead_steps: for a task segment, how many intervals of the arrival
            leg before it already count towards the task (the vehicle is
            inside the task's area while braking into it); its window starts
            that much earlier.
    """

    profile: GridProfile
    kind: SegmentKind
    task: str | None = None
    yaw_enu_rad: float | None = None
    lead_steps: int = 0

    @property
    def n_steps(self) -> int:
        """Duration in sampling intervals."""
        return self.profile.n_steps


def _vec(a: np.ndarray | Sequence[float]) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))


class BladeNodes(enum.Enum):
    """How blades enter the MILP graph."""

    PER_BLADE = "per_blade"  # the paper: all sides of a blade are one node (one vehicle, in a row)
    PER_SIDE = "per_side"  # each side is its own node (any capable vehicle; a relaxation of PER_BLADE)


def default_obstacle_margin(scenario: Scenario) -> float:
    """Clearance [m] the seed keeps from obstacles: max(0.3, robustness_margin + 0.1)."""
    return max(0.3, scenario.safety.robustness_margin + 0.1)


def _inflated(scenario: Scenario, margin_m: float) -> tuple[Box, ...]:
    return tuple(
        Box(o.name, tuple(x - margin_m for x in o.lo), tuple(x + margin_m for x in o.hi))  # type: ignore[arg-type]
        for o in scenario.obstacles
    )


def _default_point(area: Area) -> Vec3:
    c = area.candidates()
    centre = np.asarray(area.region.center, dtype=float)
    return _vec(c[int(np.argmin(np.linalg.norm(c - centre, axis=1)))])


def scenario_visits(
    scenario: Scenario,
    blade_nodes: BladeNodes = BladeNodes.PER_BLADE,
    obstacle_margin_m: float | None = None,
) -> tuple[Visit, ...]:
    """Every visit variant of every node: one per target, one per side order of a blade (or one per side).

    Args:
        obstacle_margin_m: clearance of hold points from obstacles [m];
            default :func:`default_obstacle_margin`.
    """
    margin = default_obstacle_margin(scenario) if obstacle_margin_m is None else obstacle_margin_m
    keep_out = _inflated(scenario, margin)
    visits: list[Visit] = []
    t_ins, t_bla = scenario.timing.inspect_time_s, scenario.timing.blade_time_s
    for t in scenario.targets:
        name = str(RequirementId(RequirementKind.TARGET, t.name))
        area = Area(_shrunk(t.region), None, keep_out, TARGET_GRID)
        visits.append(Visit(name, (name,), (Hold(name, _default_point(area), t_ins, t.yaw_enu_rad, area),),
                            t.vehicles))
    for b in scenario.blades:
        if not b.sides:
            continue
        holds: dict[str, Hold] = {}
        for side in b.sides:
            region = _shrunk(side.region)
            m = min(visit_margin(side.region))
            band = BladeBand(b.rotor_shaft, b.leading_edge, b.distance_m - b.margin_m + m,
                             b.distance_m + b.margin_m - m)
            area = Area(region, band, keep_out, BLADE_GRID)
            point = _default_point(area)
            holds[side.name] = Hold(str(RequirementId(RequirementKind.BLADE, side.name)), point, t_bla, band.facing_yaw(point), area)
        if blade_nodes is BladeNodes.PER_SIDE:
            for side in b.sides:
                rid = str(RequirementId(RequirementKind.BLADE, side.name))
                visits.append(Visit(rid, (rid,), (holds[side.name],), b.vehicles))
            continue
        orders = [tuple(b.sides)]
        if len(b.sides) > 1:
            orders.append(tuple(reversed(b.sides)))
        for order in orders:
            visits.append(Visit(
                f"blade:{b.name}",
                tuple(str(RequirementId(RequirementKind.BLADE, s.name)) for s in order),
                tuple(holds[s.name] for s in order),
                b.vehicles,
                ">".join(s.name for s in order),
            ))
    return tuple(visits)


def entry_point(visit: Visit) -> Vec3:
    """Where a visit starts [m; ENU]: its first hold point."""
    return visit.pieces[0].point_enu_m


#: A place a flight starts or ends at: a fixed point (a home) or a hold area.
Spot = Vec3 | Area


def _spot_points(spot: Spot) -> np.ndarray:
    if isinstance(spot, Area):
        return spot.candidates()
    return np.asarray([spot], dtype=float)


def _spot_box(spot: Spot) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of a spot's box [m; ENU] (a point is a box of size 0)."""
    if isinstance(spot, Area):
        return np.asarray(spot.region.lo, dtype=float), np.asarray(spot.region.hi, dtype=float)
    p = np.asarray(spot, dtype=float)
    return p, p


def arrival_tail_times(
    p_enu_m: np.ndarray, q_enu_m: np.ndarray, box: Box, vehicle: Vehicle
) -> np.ndarray:
    """(n, m) time [s] the rest-to-rest straight flight p[i] -> q[j] spends inside ``box`` before it stops.

    ``q`` lies in the box (convex), so the flight is inside from where its
    segment enters the box to its end. The path parameter's trapezoid
    (limits ``v_s``, ``a_s`` as in :func:`planning.min_time.straight_line_times`)
    covers the last fraction ``delta`` of the way in ``sqrt(2 delta / a_s)``
    while braking, plus ``(delta - d_a) / v_peak`` at the peak speed, etc.
    Continuous time; the seed counts the actual samples.
    """
    p = np.asarray(p_enu_m, dtype=float)[:, None, :]
    q = np.asarray(q_enu_m, dtype=float)[None, :, :]
    d = q - p
    lo, hi = np.asarray(box.lo, dtype=float), np.asarray(box.hi, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        enter = np.where(p < lo, (lo - p) / d, np.where(p > hi, (hi - p) / d, 0.0))
    sigma = np.clip(np.max(np.nan_to_num(enter, nan=0.0, posinf=1.0, neginf=0.0), axis=2), 0.0, 1.0)
    delta = 1.0 - sigma
    ad = np.abs(d)
    inv_v = np.max(ad / np.asarray(vehicle.max_velocity_mps, dtype=float), axis=2)
    inv_a = np.max(ad / np.asarray(vehicle.max_acceleration_mps2, dtype=float), axis=2)
    moving = inv_a > 1e-12
    a_s = np.where(moving, 1.0 / np.where(moving, inv_a, 1.0), 1.0)
    v_s = np.where(inv_v > 1e-12, 1.0 / np.where(inv_v > 1e-12, inv_v, 1.0), np.inf)
    v_peak = np.minimum(v_s, np.sqrt(a_s))
    d_a = v_peak * v_peak / (2.0 * a_s)
    t_a = v_peak / a_s
    total = 2.0 * t_a + (1.0 - 2.0 * d_a) / v_peak
    t = np.where(
        delta <= d_a,
        np.sqrt(2.0 * delta / a_s),
        np.where(delta <= 1.0 - d_a, t_a + (delta - d_a) / v_peak,
                 total - np.sqrt(np.maximum(2.0 * (1.0 - delta) / a_s, 0.0))),
    )
    return np.asarray(np.where(moving, t, 0.0))


def _hold_spot(hold: Hold) -> Spot:
    return hold.area if hold.area is not None else hold.point_enu_m


def _centre_cost(spot: Spot) -> np.ndarray:
    """Tie-break cost [s] of each candidate of a spot: prefer points near the area centre."""
    pts = _spot_points(spot)
    if not isinstance(spot, Area):
        return np.zeros(pts.shape[0])
    c = np.asarray(spot.region.center, dtype=float)
    return CENTRE_PREFERENCE_S_PER_M * np.linalg.norm(pts - c, axis=1)


class FlightModel:
    """Grid-snapped timing of flights and visits for the vehicles of one scenario.

    Built once per scenario (it owns the obstacle :class:`Router`); results
    are cached, so the MILP and the seed share them. (About 300 lines: one
    object owns every cache keyed by vehicle limits: flights, links between
    areas, in-task moves, visit timelines; the placement's DP and its
    rebuild are module functions.)

    Args:
        scenario: the mission.
        obstacle_margin_m: clearance kept from obstacles by the seed's paths
            and hold points [m]; default :func:`default_obstacle_margin`.
    """

    def __init__(self, scenario: Scenario, obstacle_margin_m: float | None = None) -> None:
        self.scenario = scenario
        self.dt_s = scenario.timing.dt_s
        self.obstacle_margin_m = default_obstacle_margin(scenario) if obstacle_margin_m is None else obstacle_margin_m
        self.router = Router(scenario.workspace, scenario.obstacles, self.obstacle_margin_m)
        self._keep_out = _inflated(scenario, self.obstacle_margin_m)
        self._flights: dict[tuple[str, Vec3, Vec3], tuple[Segment, ...]] = {}
        self._visits: dict[tuple[str, Visit], tuple[Segment, ...]] = {}
        self._links: dict[tuple[object, Spot, Spot], tuple[Vec3, Vec3]] = {}
        self._links_by_id: dict[tuple[object, int, int], tuple[Spot, Spot, tuple[Vec3, Vec3]]] = {}
        self._steps: dict[tuple[tuple[tuple[float, ...], tuple[float, ...]], Vec3, Vec3], int] = {}
        self._moves: dict[tuple[Vec3, Vec3, Spot, int], np.ndarray] = {}

    def visits(self, blade_nodes: BladeNodes = BladeNodes.PER_BLADE) -> tuple[Visit, ...]:
        """:func:`scenario_visits` with this model's obstacle margin."""
        return scenario_visits(self.scenario, blade_nodes, self.obstacle_margin_m)

    def steps(self, duration_s: float) -> int:
        """A duration [s] in whole sampling intervals (rounded up)."""
        return self.scenario.timing.steps(duration_s)

    def flight(self, a: Vec3, b: Vec3, vehicle: Vehicle) -> tuple[Segment, ...]:
        """Rest-to-rest legs from ``a`` to ``b`` around the obstacles."""
        key = (vehicle.name, a, b)
        cached = self._flights.get(key)
        if cached is not None:
            return cached
        pts = self.router.path(a, b)
        legs = tuple(
            Segment(grid_profile(p, q, vehicle.max_velocity_mps, vehicle.max_acceleration_mps2, self.dt_s),
                    SegmentKind.FLY)
            for p, q in zip(pts[:-1], pts[1:], strict=True)
            if p != q
        )
        self._flights[key] = legs
        return legs

    def flight_steps(self, a: Vec3, b: Vec3, vehicle: Vehicle) -> int:
        """Duration of :meth:`flight` in sampling intervals."""
        return int(self.flight_steps_many([(a, b)], vehicle)[0])

    def flight_steps_many(self, pairs: Sequence[tuple[Vec3, Vec3]], vehicle: Vehicle) -> np.ndarray:
        """:meth:`flight_steps` of every ``(a, b)`` pair [intervals] (cached per limit set).

        The obstacle-avoiding geometry comes from the router (once per pair,
        for every vehicle); only the timing of the legs depends on the
        vehicle's limits, and it is computed for all new legs at once
        (:func:`planning.primitives.grid_steps`).
        """
        lim = _limits(vehicle)
        out = np.zeros(len(pairs), dtype=np.int64)
        todo = [(k, a, b) for k, (a, b) in enumerate(pairs)]
        hits = [self._steps.get((lim, a, b)) for _, a, b in todo]
        missing = [t for t, h in zip(todo, hits, strict=True) if h is None]
        for (k, _, _), h in zip(todo, hits, strict=True):
            if h is not None:
                out[k] = h
        if missing:
            paths = self.router.paths([(a, b) for _, a, b in missing])
            sizes = np.asarray([len(p) for p in paths])
            pts = np.asarray([x for p in paths for x in p], dtype=float).reshape(-1, 3)
            last = np.cumsum(sizes) - 1  # a path's last point starts no leg
            starts = np.setdiff1d(np.arange(pts.shape[0] - 1), last)
            deltas = pts[starts + 1] - pts[starts]
            owner = np.repeat(np.arange(len(paths)), sizes - 1)
            legs = grid_steps(deltas, vehicle.max_velocity_mps, vehicle.max_acceleration_mps2, self.dt_s)
            totals = np.bincount(owner, weights=legs, minlength=len(paths)).astype(np.int64)
            for (k, a, b), total in zip(missing, totals, strict=True):
                out[k] = self._steps[(lim, a, b)] = int(total)
        return out

    # ------------------------------------------------------------------ placing holds

    def _leg_cost(self, p: np.ndarray, q: np.ndarray, vehicle: Vehicle) -> np.ndarray:
        """(n, m) rest-to-rest straight flight times [s], penalised where the segment meets an obstacle."""
        t = straight_line_times(p, q, vehicle.max_velocity_mps, vehicle.max_acceleration_mps2)
        if not self.scenario.obstacles:
            return t
        lo = np.asarray([o.lo for o in self.scenario.obstacles], dtype=float)
        hi = np.asarray([o.hi for o in self.scenario.obstacles], dtype=float)
        both = np.vstack([p, q])
        near = np.all((lo < both.max(axis=0)) & (hi > both.min(axis=0)), axis=1)
        if not np.any(near):  # no obstacle meets the hull of both point sets
            return t
        a = np.repeat(p, q.shape[0], axis=0)
        b = np.tile(q, (p.shape[0], 1))
        hit = np.any(segments_hit_boxes(a, b, lo[near], hi[near]), axis=1).reshape(t.shape)
        return t + BLOCKED_LEG_PENALTY_S * hit

    def link(self, src: Spot, dst: Spot, vehicle: Vehicle) -> tuple[Vec3, Vec3]:
        """The fastest pair of points (one of ``src``, one of ``dst``) to fly between (cached).

        Between two boxes (a home is a point box) the nearest points per axis
        (closed form, the overlap's middle where the boxes overlap on an axis);
        a blade area is searched over its candidates, each against its nearest
        point of the other spot. The MILP's edge cost is the grid-snapped
        flight between them: a lower estimate of the leg once the hold points
        are placed for the whole route (up to obstacles and grid rounding).
        """
        banded_src = isinstance(src, Area) and src.band is not None
        banded_dst = isinstance(dst, Area) and dst.band is not None
        # Only a blade area's search depends on the vehicle (through its limits).
        lim = _limits(vehicle) if banded_src or banded_dst else None
        # By identity first: hashing a spot (nested frozen dataclasses) costs more than the closed form.
        fast = self._links_by_id.get((lim, id(src), id(dst)))
        if fast is not None and fast[0] is src and fast[1] is dst:
            return fast[2]
        key = (lim, src, dst)
        hit = self._links.get(key)
        if hit is None:
            hit = self._links[key] = self._link(src, dst, vehicle, banded_src, banded_dst)
        self._links_by_id[(lim, id(src), id(dst))] = (src, dst, hit)  # holds src, dst: ids stay valid
        return hit

    def _link(self, src: Spot, dst: Spot, vehicle: Vehicle, banded_src: bool, banded_dst: bool) -> tuple[Vec3, Vec3]:
        """:meth:`link` without the cache."""
        if banded_src and banded_dst:
            # Two blade areas (sides of one blade): the boxes' nearest points, snapped to candidates.
            (alo, ahi), (blo, bhi) = _spot_box(src), _spot_box(dst)
            a, b = nearest_box_points(alo, ahi, blo, bhi)
            p, q = _spot_points(src), _spot_points(dst)
            out = (_vec(p[int(np.argmin(np.linalg.norm(p - a, axis=1)))]),
                   _vec(q[int(np.argmin(np.linalg.norm(q - b, axis=1)))]))
        elif banded_src or banded_dst:
            band_spot, other = (src, dst) if banded_src else (dst, src)
            pts = _spot_points(band_spot)
            lo, hi = _spot_box(other)
            proj = np.clip(pts, lo, hi)
            t = paired_line_times(pts, proj, vehicle.max_velocity_mps, vehicle.max_acceleration_mps2) + _centre_cost(band_spot)
            k = int(np.argmin(t))
            out = (_vec(pts[k]), _vec(proj[k])) if banded_src else (_vec(proj[k]), _vec(pts[k]))
        else:
            (alo, ahi), (blo, bhi) = _spot_box(src), _spot_box(dst)
            a, b = nearest_box_points(alo, ahi, blo, bhi)
            out = (_vec(a), _vec(b))
        return out

    def link_steps(self, src: Spot, dst: Spot, vehicle: Vehicle) -> int:
        """Grid-snapped flight time [intervals] between the :meth:`link` points."""
        a, b = self.link(src, dst, vehicle)
        return self.flight_steps(a, b, vehicle)

    @staticmethod
    def entry(visit: Visit) -> Spot:
        """Where a visit may start: its first hold's area."""
        return _hold_spot(visit.pieces[0])

    @staticmethod
    def exit(visit: Visit) -> Spot:
        """Where a visit may end: its last hold's area."""
        return _hold_spot(visit.pieces[-1])

    def estimate_visit_steps(self, visit: Visit, vehicle: Vehicle) -> int:
        """Minimum time [intervals] inside a visit: its holds and the fastest flights between them."""
        n = sum(self.steps(h.min_duration_s) for h in visit.pieces)
        for h0, h1 in itertools.pairwise(visit.pieces):
            n += self.link_steps(_hold_spot(h0), _hold_spot(h1), vehicle)
        return n

    def _move_ok(self, hold: Hold, pts: np.ndarray, vehicle: Vehicle) -> np.ndarray:
        """(n, n) whether the vehicle can move from ``pts[i]`` to ``pts[j]`` while doing ``hold`` (cached).

        The move is rest to rest in a straight line and must fit the task time
        with two sampling intervals to spare (grid snapping); for a blade
        side, points along it must also stay in the band.
        """
        n_steps = self.steps(hold.min_duration_s)
        key = (vehicle.max_velocity_mps, vehicle.max_acceleration_mps2, _hold_spot(hold), n_steps)
        hit = self._moves.get(key)
        if hit is not None:
            return hit
        budget = (n_steps - 2) * self.dt_s
        ok = straight_line_times(pts, pts, vehicle.max_velocity_mps, vehicle.max_acceleration_mps2) <= budget
        np.fill_diagonal(ok, True)
        band = hold.area.band if hold.area is not None else None
        if band is not None:
            ii, jj = np.nonzero(ok)
            good = np.ones(ii.shape[0], dtype=bool)
            for w in (0.25, 0.5, 0.75):
                good &= band.slack_m((1.0 - w) * pts[ii] + w * pts[jj]) >= 0.0
            ok[ii[~good], jj[~good]] = False
        self._moves[key] = ok
        return ok

    def place(self, vehicle: Vehicle, visits: Sequence[Visit]) -> tuple[Visit, ...]:
        """The visits of one route (home, visits, home) with every hold placed for speed.

        A hold is done in one of two ways, whichever is faster in the route:

        * *arrival credit*: the vehicle stops at a point of the area; the end
          of its arrival leg inside the area counts towards the task time
          (:func:`arrival_tail_times`) and it hovers only for the rest;
        * *moving hold*: it stops at an entry point and, during the task,
          moves slowly to an exit point of the area (:meth:`_move_ok`), which
          carries it towards the next task.

        Dynamic programming over layers of candidate points (entry, in both
        ways, and exit of every hold; the home at both ends) minimises the
        route time (rest-to-rest straight flights, where a leg through an
        obstacle is penalised since the seed has to route around it, plus the
        hover times), preferring points near the area centres among equally
        fast ones. Blade holds face the blade from their entry point.
        """
        holds = [h for v in visits for h in v.pieces]
        if not holds:
            return tuple(visits)
        layers, costs, sizes = self._placement_layers(vehicle, holds)
        return _placed_visits(visits, layers, shortest_layer_path(costs), sizes)

    def _placement_layers(self, vehicle: Vehicle, holds: Sequence[Hold]
                          ) -> tuple[list[np.ndarray], list[np.ndarray], list[int]]:
        """:meth:`place`'s layered graph: candidate points per layer [m; ENU], the cost matrices [s]
        between consecutive layers, and each hold's number of candidates.

        Per hold two layers: its entry points twice (arrival credit, then moving hold) and its
        exit points; the home at both ends.
        """
        home = np.asarray([vehicle.home_enu_m], dtype=float)
        layers: list[np.ndarray] = [home]
        costs: list[np.ndarray] = []
        sizes: list[int] = []
        for h in holds:
            spot = _hold_spot(h)
            pts = _spot_points(spot)
            n = pts.shape[0]
            sizes.append(n)
            pref = _centre_cost(spot)
            t_task = self.steps(h.min_duration_s) * self.dt_s
            leg = self._leg_cost(layers[-1], pts, vehicle)
            if isinstance(spot, Area):
                tail = arrival_tail_times(layers[-1], pts, spot.region, vehicle)
                credit = leg + np.maximum(t_task - tail + self.dt_s, 0.0)
            else:
                credit = leg + t_task
            costs.append(np.hstack([credit, leg + t_task]) + np.concatenate([pref, pref])[None, :])
            layers.append(np.vstack([pts, pts]))
            stay = np.full((n, n), np.inf)
            np.fill_diagonal(stay, 0.0)
            move = np.where(self._move_ok(h, pts, vehicle), 0.0, np.inf)
            costs.append(np.vstack([stay, move]))
            layers.append(pts)
        costs.append(self._leg_cost(layers[-1], home, vehicle))
        layers.append(home)
        return layers, costs, sizes

    # ------------------------------------------------------------------ timelines

    def _hold_segment(self, piece: Hold, vehicle: Vehicle, arrival: Segment | None) -> Segment:
        """The task segment of a hold; ``arrival`` is the flight leg just before it, if any."""
        n = self.steps(piece.min_duration_s)
        if piece.exit_enu_m is not None and piece.exit_enu_m != piece.point_enu_m:
            prof = grid_profile(piece.point_enu_m, piece.exit_enu_m, vehicle.max_velocity_mps,
                                vehicle.max_acceleration_mps2, self.dt_s, min_steps=n)
            return Segment(prof, SegmentKind.HOLD, piece.task, piece.yaw_enu_rad)
        lead = 0
        if (piece.arrive_credit and piece.area is not None and arrival is not None
                and arrival.kind is SegmentKind.FLY and arrival.profile.p1_enu_m == piece.point_enu_m):
            pos = arrival.profile.sample()[0]
            inside = piece.area.contains(pos)[::-1]  # from the arrival backwards
            run = int(np.argmin(inside)) if not np.all(inside) else inside.shape[0]
            lead = min(max(run - 1, 0), n)  # intervals inside before the stop
        prof = GridProfile(piece.point_enu_m, piece.point_enu_m, n - lead, 0, self.dt_s)
        return Segment(prof, SegmentKind.HOLD, piece.task, piece.yaw_enu_rad, lead_steps=lead)

    def visit_segments(self, visit: Visit, vehicle: Vehicle) -> tuple[Segment, ...]:
        """The vehicle's timeline inside a visit at its hold points (minimum durations).

        The first hold gets no arrival credit here (its arrival is outside the
        visit); :meth:`timeline` gives it.
        """
        key = (vehicle.name, visit)
        cached = self._visits.get(key)
        if cached is not None:
            return cached
        segs: list[Segment] = []
        for piece in visit.pieces:
            if segs:
                segs.extend(self.flight(segs[-1].profile.p1_enu_m, piece.point_enu_m, vehicle))
            segs.append(self._hold_segment(piece, vehicle, segs[-1] if segs else None))
        out = tuple(segs)
        self._visits[key] = out
        return out

    def timeline(self, vehicle: Vehicle, visits: Sequence[Visit]) -> list[Segment]:
        """Home -> visits at their hold points -> home, minimum durations."""
        segs: list[Segment] = []
        here = vehicle.home_enu_m
        for visit in visits:
            for piece in visit.pieces:
                segs.extend(self.flight(here, piece.point_enu_m, vehicle))
                arrival = segs[-1] if segs else None
                seg = self._hold_segment(piece, vehicle, arrival)
                segs.append(seg)
                here = seg.profile.p1_enu_m
        if visits:
            segs.extend(self.flight(here, vehicle.home_enu_m, vehicle))
        return segs

    def route_steps(self, vehicle: Vehicle, visits: Sequence[Visit]) -> int:
        """Minimum duration [intervals] of :meth:`timeline`."""
        return sum(s.n_steps for s in self.timeline(vehicle, visits))


def shortest_layer_path(costs: Sequence[np.ndarray]) -> list[int]:
    """Dynamic programming through layers: the index chosen in each layer (the first layer has one
    node) minimising the sum of ``costs[k][i, j]`` (layer k node i -> layer k+1 node j)."""
    acc = np.zeros(1)
    back: list[np.ndarray] = []
    for cost in costs:
        total = acc[:, None] + cost
        back.append(np.argmin(total, axis=0))
        acc = np.min(total, axis=0)
    idx = [0]
    for k in range(len(costs) - 1, -1, -1):
        idx.append(int(back[k][idx[-1]]))
    idx.reverse()
    return idx


def _placed_visits(visits: Sequence[Visit], layers: Sequence[np.ndarray], idx: Sequence[int],
                   sizes: Sequence[int]) -> tuple[Visit, ...]:
    """The visits with each hold at the points the layer path chose (entry, exit, how it is held)."""
    out: list[Visit] = []
    k = 1
    h_no = 0
    for v in visits:
        pieces = []
        for h in v.pieces:
            e_idx = idx[k]
            credit_mode = e_idx < sizes[h_no]
            p = _vec(layers[k][e_idx])
            x = _vec(layers[k + 1][idx[k + 1]])
            k += 2
            h_no += 1
            yaw = h.yaw_enu_rad
            if h.area is not None and h.area.band is not None:
                yaw = h.area.band.facing_yaw(p)
            pieces.append(replace(h, point_enu_m=p, yaw_enu_rad=yaw,
                                  exit_enu_m=None if credit_mode or x == p else x,
                                  arrive_credit=credit_mode and h.area is not None))
        out.append(replace(v, pieces=tuple(pieces)))
    return tuple(out)


def _limits(vehicle: Vehicle) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The vehicle's (velocity, acceleration) limits: the only part of it a flight's timing depends on."""
    return tuple(vehicle.max_velocity_mps), tuple(vehicle.max_acceleration_mps2)


def can_do(visit: Visit, vehicle: Vehicle) -> bool:
    """Whether ``vehicle`` is allowed to do ``visit``."""
    return vehicle.name in visit.vehicles
