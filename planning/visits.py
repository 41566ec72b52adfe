"""Visits: how a vehicle does one node of the MILP graph, and how long everything takes.

A *visit* is one way of doing one node of the paper's graph (section 4.2):

* a pylon target is one node, done by hovering at the centre of its box for
  T_ins (a :class:`Hold`);
* a blade is **one** node (the paper: "the four blade extreme points (two on
  each side) are considered as a single node ... to guarantee seamless
  coverage"): one vehicle covers all its sides in a row. Each side is swept
  parallel to the blade at exactly the blade distance Gamma_bla, from one
  extreme point towards the other (a :class:`Sweep`), then the vehicle turns
  around the blade to the next side, which is swept back the other way. The
  MILP picks one of several variants (side order and starting extreme point)
  so that the node's entry and exit can match the route.

:class:`FlightModel` turns visits and transfers into grid-snapped motion
segments for one vehicle (see :mod:`planning.primitives`); the MILP's edge
costs and the seed are built from the same segments, so the MILP's route time
is exactly the seed's minimum duration.

All positions [m; scenario ENU], durations in sampling intervals or [s].
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from planning.errors import InfeasibleError
from planning.primitives import GridProfile, Router, grid_profile
from planning.scenario import Blade, BladeSide, Scenario, Vehicle

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Hold:
    """Hover at ``point_enu_m`` for at least ``min_duration_s`` doing ``task``.

    ``yaw_enu_rad`` None means keep the heading of arrival.
    """

    task: str
    point_enu_m: Vec3
    min_duration_s: float
    yaw_enu_rad: float | None


@dataclass(frozen=True)
class Sweep:
    """Fly along ``start_enu_m -> end_enu_m`` (at the blade distance) doing ``task``.

    The segment is the whole usable coverage line inside the side's box, in
    the direction of travel; each vehicle sweeps a centred part of it that it
    covers gently in ``min_duration_s`` (see :meth:`FlightModel.sweep_segment`).
    ``yaw_enu_rad`` faces the blade.
    """

    task: str
    start_enu_m: Vec3
    end_enu_m: Vec3
    min_duration_s: float
    yaw_enu_rad: float | None


@dataclass(frozen=True)
class Visit:
    """One way of doing one MILP node.

    Attributes:
        node: the node's name (``target:T1`` or ``blade:blade1``).
        tasks: the task names done, in order.
        pieces: what the vehicle does, in order.
        vehicles: who may do it.
        variant: a short label of the variant (``""`` for targets).
    """

    node: str
    tasks: tuple[str, ...]
    pieces: tuple[Hold | Sweep, ...]
    vehicles: tuple[str, ...]
    variant: str = ""


class SegmentKind(enum.Enum):
    """What a vehicle is doing during a segment."""

    FLY = "fly"
    HOLD = "hold"
    SWEEP = "sweep"


@dataclass(frozen=True)
class Segment:
    """A piece of one vehicle's timeline: a rest-to-rest grid profile (a hold when p0 == p1).

    Attributes:
        profile: the motion.
        kind: flying between nodes, holding in a target, sweeping a blade side.
        task: the task done during it (None while flying).
        yaw_enu_rad: the heading to hold, or None for "along the motion"
            (or, when not moving, the previous heading).
    """

    profile: GridProfile
    kind: SegmentKind
    task: str | None = None
    yaw_enu_rad: float | None = None

    @property
    def n_steps(self) -> int:
        """Duration in sampling intervals."""
        return self.profile.n_steps


def _blade_line(blade: Blade, side: BladeSide) -> tuple[np.ndarray, np.ndarray, float | None]:
    """Usable coverage line of one side: (point at the rotor-shaft end, point at the leading-edge end, yaw).

    The line runs parallel to the blade at exactly Gamma_bla on the side of
    the box's centre, clipped to the box shrunk by a small margin.
    """
    a = np.asarray(blade.rotor_shaft, dtype=float)
    b = np.asarray(blade.leading_edge, dtype=float)
    ab = b - a
    length = float(np.linalg.norm(ab))
    if length < 1e-9:
        raise InfeasibleError(f"blade {blade.name!r}: rotor_shaft and leading_edge coincide")
    u = ab / length
    c = np.asarray(side.region.center, dtype=float)
    off = (c - a) - float(np.dot(c - a, u)) * u
    if float(np.linalg.norm(off)) < 1e-6:
        raise InfeasibleError(
            f"blade side {side.name!r}: its box is centred on the blade axis, so the side to cover is ambiguous"
        )
    n_hat = off / float(np.linalg.norm(off))
    base = a + distance_offset(blade) * n_hat
    lo = np.asarray(side.region.lo, dtype=float)
    hi = np.asarray(side.region.hi, dtype=float)
    shrink = np.minimum(0.25, 0.25 * (hi - lo))
    lo, hi = lo + shrink, hi - shrink
    s_lo, s_hi = 0.0, 1.0
    for j in range(3):
        if abs(ab[j]) < 1e-12:
            if not lo[j] <= base[j] <= hi[j]:
                s_lo, s_hi = 1.0, 0.0
            continue
        t1, t2 = (lo[j] - base[j]) / ab[j], (hi[j] - base[j]) / ab[j]
        s_lo, s_hi = max(s_lo, min(t1, t2)), min(s_hi, max(t1, t2))
    if s_lo > s_hi:
        # The distance band line misses the shrunk box: cover from the point of
        # the line nearest the box centre, clipped into the box (the optimizer
        # restores the distance band).
        s_c = min(max(float(np.dot(c - a, u)) / length, 0.0), 1.0)
        p = np.clip(base + s_c * ab, lo, hi)
        rs_end = le_end = p
    else:
        rs_end, le_end = base + s_lo * ab, base + s_hi * ab
    horiz = -n_hat[:2]
    yaw = math.atan2(float(horiz[1]), float(horiz[0])) if float(np.linalg.norm(horiz)) > 0.1 else None
    return rs_end, le_end, yaw


def distance_offset(blade: Blade) -> float:
    """How far from the blade axis the seed sweeps [m]: the middle of the band, Gamma_bla."""
    return blade.distance_m


def _vec(a: np.ndarray) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))


class BladeNodes(enum.Enum):
    """How blades enter the MILP graph."""

    PER_BLADE = "per_blade"  # the paper: all sides of a blade are one node (one vehicle, in a row)
    PER_SIDE = "per_side"  # each side is its own node (any capable vehicle; a relaxation of PER_BLADE)


def scenario_visits(scenario: Scenario, blade_nodes: BladeNodes = BladeNodes.PER_BLADE) -> tuple[Visit, ...]:
    """Every visit variant of every node: one per target, several per blade (or per blade side)."""
    visits: list[Visit] = []
    t_ins, t_bla = scenario.timing.inspect_time_s, scenario.timing.blade_time_s
    for t in scenario.targets:
        name = f"target:{t.name}"
        visits.append(Visit(name, (name,), (Hold(name, t.region.center, t_ins, t.yaw_enu_rad),), t.vehicles))
    for b in scenario.blades:
        if not b.sides:
            continue
        lines = {s.name: _blade_line(b, s) for s in b.sides}
        if blade_nodes is BladeNodes.PER_SIDE:
            groups: list[tuple[str, list[tuple[BladeSide, ...]]]] = [
                (f"blade:{side.name}", [(side,)]) for side in b.sides
            ]
        else:
            orders = [tuple(b.sides)]
            if len(b.sides) > 1:
                orders.append(tuple(reversed(b.sides)))
            groups = [(f"blade:{b.name}", orders)]
        for node, node_orders in groups:
            for order in node_orders:
                for start in ("leading_edge", "rotor_shaft"):
                    pieces: list[Hold | Sweep] = []
                    from_le = start == "leading_edge"
                    for side in order:
                        rs_end, le_end, yaw = lines[side.name]
                        p0, p1 = (le_end, rs_end) if from_le else (rs_end, le_end)
                        pieces.append(Sweep(f"blade:{side.name}", _vec(p0), _vec(p1), t_bla, yaw))
                        from_le = not from_le
                    if len(pieces) == 1 and isinstance(pieces[0], Sweep) and pieces[0].start_enu_m == pieces[0].end_enu_m and start == "rotor_shaft":
                        continue  # a degenerate (point) sweep has one direction only
                    visits.append(Visit(
                        node,
                        tuple(f"blade:{s.name}" for s in order),
                        tuple(pieces),
                        b.vehicles,
                        f"{'>'.join(s.name for s in order)} from {start}",
                    ))
    return tuple(visits)


def entry_point(visit: Visit) -> Vec3:
    """Where a visit starts [m; ENU] (for sweeps, of the whole line; see :meth:`FlightModel.visit_segments`)."""
    first = visit.pieces[0]
    return first.point_enu_m if isinstance(first, Hold) else first.start_enu_m


class FlightModel:
    """Grid-snapped timing of flights and visits for the vehicles of one scenario.

    Built once per scenario (it owns the obstacle :class:`Router`); results
    are cached, so the MILP and the seed share them.

    Args:
        scenario: the mission.
        obstacle_margin_m: clearance kept from obstacles by the seed's paths
            [m]; default: max(0.3, robustness_margin + 0.1).
    """

    def __init__(self, scenario: Scenario, obstacle_margin_m: float | None = None) -> None:
        self.scenario = scenario
        self.dt_s = scenario.timing.dt_s
        margin = (max(0.3, scenario.safety.robustness_margin + 0.1)
                  if obstacle_margin_m is None else obstacle_margin_m)
        self.router = Router(scenario.workspace, scenario.obstacles, margin)
        self._flights: dict[tuple[str, Vec3, Vec3], tuple[Segment, ...]] = {}
        self._visits: dict[tuple[str, Visit], tuple[Segment, ...]] = {}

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
        return sum(s.n_steps for s in self.flight(a, b, vehicle))

    def sweep_segment(self, sweep: Sweep, vehicle: Vehicle, n_steps: int | None = None) -> Segment:
        """The vehicle's part of a sweep: centred on the line, long enough for a gentle pass.

        Its length is at most half of what the vehicle could fly rest-to-rest
        in ``min_duration_s`` along that direction, so it takes exactly
        ``steps(min_duration_s)`` intervals (or ``n_steps`` if given, for
        slack).
        """
        n_min = self.steps(sweep.min_duration_s)
        n = n_min if n_steps is None else max(n_steps, n_min)
        p0 = np.asarray(sweep.start_enu_m)
        p1 = np.asarray(sweep.end_enu_m)
        d = p1 - p0
        length = float(np.linalg.norm(d))
        if length > 1e-9:
            u = np.abs(d / length)
            moving = u > 1e-12
            v_u = float(np.min(np.asarray(vehicle.max_velocity_mps)[moving] / u[moving]))
            a_u = float(np.min(np.asarray(vehicle.max_acceleration_mps2)[moving] / u[moving]))
            t = n_min * self.dt_s
            reach = a_u * t * t / 4.0 if t <= 2.0 * v_u / a_u else v_u * (t - v_u / a_u)
            keep = min(length, 0.5 * reach)
            mid = (p0 + p1) / 2.0
            p0, p1 = mid - d / length * keep / 2.0, mid + d / length * keep / 2.0
        prof = grid_profile(_vec(p0), _vec(p1), vehicle.max_velocity_mps, vehicle.max_acceleration_mps2,
                            self.dt_s, min_steps=n)
        return Segment(prof, SegmentKind.SWEEP, sweep.task, sweep.yaw_enu_rad)

    def visit_segments(self, visit: Visit, vehicle: Vehicle) -> tuple[Segment, ...]:
        """The vehicle's timeline inside a visit (minimum durations)."""
        key = (vehicle.name, visit)
        cached = self._visits.get(key)
        if cached is not None:
            return cached
        segs: list[Segment] = []
        for piece in visit.pieces:
            if isinstance(piece, Hold):
                seg = Segment(
                    GridProfile(piece.point_enu_m, piece.point_enu_m, self.steps(piece.min_duration_s), 0, self.dt_s),
                    SegmentKind.HOLD, piece.task, piece.yaw_enu_rad,
                )
            else:
                seg = self.sweep_segment(piece, vehicle)
            if segs:
                segs.extend(self.flight(segs[-1].profile.p1_enu_m, seg.profile.p0_enu_m, vehicle))
            segs.append(seg)
        out = tuple(segs)
        self._visits[key] = out
        return out


def can_do(visit: Visit, vehicle: Vehicle) -> bool:
    """Whether ``vehicle`` is allowed to do ``visit``."""
    return vehicle.name in visit.vehicles
