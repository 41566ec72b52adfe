"""The scenario model: frozen, validated data describing one fleet mission.

Everything is in the scenario's local ENU frame: x east [m], y north [m],
z up [m], with the origin at ``Scenario.origin`` (if given). Times in seconds,
angles in radians (ENU yaw: 0 = facing east, counter-clockwise positive).

Objects here are built by :func:`planning.scenario_schema.parse_scenario`,
which validates a plain mapping (parsed YAML); construct them directly only in
tests.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

# Defined in the dependency-free fleet_types (the bridge speaks them too) and re-exported here.
from fleet_types import Autopilot, Origin, Vec3
from planning.geometry import box_contains
from planning.requirements import RequirementId, RequirementKind


@dataclass(frozen=True)
class Box:
    """An axis-aligned box [m; ENU] with ``lo < hi`` on every axis."""

    name: str
    lo: Vec3
    hi: Vec3

    @property
    def center(self) -> Vec3:
        """Centre of the box [m; ENU]."""
        return (
            (self.lo[0] + self.hi[0]) / 2,
            (self.lo[1] + self.hi[1]) / 2,
            (self.lo[2] + self.hi[2]) / 2,
        )

    @property
    def half_size(self) -> Vec3:
        """Half the edge lengths [m]."""
        return (
            (self.hi[0] - self.lo[0]) / 2,
            (self.hi[1] - self.lo[1]) / 2,
            (self.hi[2] - self.lo[2]) / 2,
        )

    def contains(self, p: Vec3 | np.ndarray, margin_m: float = 0.0) -> bool:
        """Whether ``p`` [m; ENU] lies inside the box shrunk by ``margin_m``."""
        return box_contains(p, self.lo, self.hi, margin_m)


@dataclass(frozen=True)
class Timing:
    """Mission timing (the paper's T_s, T_N, T_ins, T_bla).

    Attributes:
        dt_s: sampling period T_s [s].
        horizon_s: mission duration T_N [s].
        inspect_time_s: minimum stay inside a pylon target T_ins [s].
        blade_time_s: minimum duration of one blade-side coverage T_bla [s].
    """

    dt_s: float
    horizon_s: float
    inspect_time_s: float
    blade_time_s: float

    @property
    def n_steps(self) -> int:
        """Number of sampling intervals N (there are N+1 samples)."""
        return int(round(self.horizon_s / self.dt_s))

    def steps(self, duration_s: float) -> int:
        """A duration [s] as a whole number of sampling intervals (rounded up)."""
        return int(math.ceil(duration_s / self.dt_s - 1e-9))


@dataclass(frozen=True)
class Target:
    """A pylon inspection area: stay inside ``region`` for at least T_ins.

    Attributes:
        region: the box to stay in [m; ENU].
        yaw_enu_rad: heading to hold while inspecting [rad; ENU], or None for
            "any heading" (the planner then keeps the heading of arrival).
        vehicles: names of the vehicles that may do it.
    """

    name: str
    region: Box
    yaw_enu_rad: float | None
    vehicles: tuple[str, ...]


@dataclass(frozen=True)
class BladeSide:
    """One side of a blade, covered as one task: stay inside ``region`` at the blade distance."""

    name: str
    region: Box


@dataclass(frozen=True)
class Blade:
    """A turbine blade modelled as the segment between its two extreme points.

    Attributes:
        rotor_shaft: blade root [m; ENU].
        leading_edge: blade tip [m; ENU].
        distance_m: Gamma_bla, the distance to keep from the segment [m].
        margin_m: epsilon, the allowed band: distance in (Gamma-eps, Gamma+eps) [m].
        vehicles: names of the vehicles that may cover it.
        sides: the covering regions, one task each.
    """

    name: str
    rotor_shaft: Vec3
    leading_edge: Vec3
    distance_m: float
    margin_m: float
    vehicles: tuple[str, ...]
    sides: tuple[BladeSide, ...]


@dataclass(frozen=True)
class MavlinkConfig:
    """How to address a vehicle over MAVLink."""

    system_id: int
    component_id: int = 1
    autopilot: Autopilot = Autopilot.PX4
    #: How far ahead of mission time [s] the vehicle's setpoints are sampled: its
    #: position controller's response lag (0 = none). A vehicle that follows a
    #: moving setpoint tau seconds late flies on the plan's clock when it is sent
    #: the plan at t + tau. Measured on PX4 SIH: docs/flying.md "Setpoint lead".
    setpoint_lead_s: float = 0.0


@dataclass(frozen=True)
class Vehicle:
    """One multirotor with its own limits (symmetric bounds per ENU axis).

    Attributes:
        home_enu_m: start position, where it must return [m; ENU].
        home_radius_m: the home region (3c) is the box home +- this [m].
        max_velocity_mps: |v| bound per axis (x, y, z) [m/s].
        max_acceleration_mps2: |a| bound per axis [m/s^2].
        replan_max_velocity_mps: relaxed |v| bound the replanner may use [m/s].
        replan_max_acceleration_mps2: relaxed |a| bound for the replanner [m/s^2].
    """

    name: str
    home_enu_m: Vec3
    home_radius_m: float
    max_velocity_mps: Vec3
    max_acceleration_mps2: Vec3
    replan_max_velocity_mps: Vec3
    replan_max_acceleration_mps2: Vec3
    mavlink: MavlinkConfig

    @property
    def home_region(self) -> Box:
        """The home box (3c) [m; ENU]."""
        r = self.home_radius_m
        h = self.home_enu_m
        return Box(str(RequirementId(RequirementKind.HOME, self.name)), (h[0] - r, h[1] - r, h[2] - r), (h[0] + r, h[1] + r, h[2] + r))


@dataclass(frozen=True)
class Safety:
    """Safety parameters.

    Attributes:
        min_separation_m: Gamma_dis, the minimum distance between vehicles [m].
        robustness_margin: zeta, the robustness the plan must reach [m].
    """

    min_separation_m: float
    robustness_margin: float


@dataclass(frozen=True)
class Weights:
    """wSTL weights of the requirement groups (section 4.4); 1 means unweighted."""

    workspace: float = 1.0
    obstacles: float = 1.0
    separation: float = 1.0
    targets: float = 1.0
    blades: float = 1.0
    home: float = 1.0


@dataclass(frozen=True)
class ReplanConfig:
    """Event-triggered replanning (section 4.3).

    Attributes:
        threshold_m: eta, the position error that triggers a replan [m].
    """

    threshold_m: float


class AssignmentSolver(enum.Enum):
    """Which solver assigns and orders the tasks (:func:`planning.milp.assign_tasks`)."""

    ROUTING = "routing"  # regret construction + ruin-and-recreate search (exact DP for small missions); default
    ORTOOLS = "ortools"  # OR-Tools routing library with guided local search
    MILP = "milp"  # the paper's MILP (4) in cvxpy/HiGHS, under the time limit


@dataclass(frozen=True)
class AssignmentConfig:
    """Task assignment settings.

    Attributes:
        time_limit_s: the solver's time limit [s], or None for the size-based default
            (:func:`planning.milp.default_time_limit_s`).
        solver: which solver.
    """

    time_limit_s: float | None = None
    solver: AssignmentSolver = AssignmentSolver.ROUTING


@dataclass(frozen=True)
class Scenario:
    """One fleet mission, validated.

    ``description`` is free text for people (shown by the CLI); it never affects planning.
    """

    name: str
    timing: Timing
    workspace: Box
    vehicles: tuple[Vehicle, ...]
    safety: Safety
    replan: ReplanConfig
    smoothing: float = 10.0
    weights: Weights = field(default_factory=Weights)
    obstacles: tuple[Box, ...] = ()
    targets: tuple[Target, ...] = ()
    blades: tuple[Blade, ...] = ()
    origin: Origin | None = None
    description: str = ""
    assignment: AssignmentConfig = field(default_factory=AssignmentConfig)

    def vehicle(self, name: str) -> Vehicle:
        """The vehicle called ``name`` (KeyError naming it otherwise)."""
        for v in self.vehicles:
            if v.name == name:
                return v
        raise KeyError(f"no vehicle named {name!r}; known: {', '.join(self.vehicle_names)}")

    @property
    def vehicle_names(self) -> tuple[str, ...]:
        """Vehicle names in scenario order."""
        return tuple(v.name for v in self.vehicles)
