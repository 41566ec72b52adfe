"""Checks of a plan against its scenario that are not task requirements.

The mission formula (2) says where vehicles must be; these checks say
whether the plan is something the vehicles can fly:

- it belongs to the scenario (same vehicles, sampling and horizon);
- every vehicle follows the double integrator the plan claims
  (p+ = p + v dt + a dt^2 / 2, v+ = v + a dt), measured in physical units:
  the largest disagreement between the mean velocity of consecutive
  positions ``(p[k+1] - p[k]) / dt`` and the planned velocities
  ``(v[k] + v[k+1]) / 2`` [m/s] (the two are equal for the model);
- every vehicle stays within its own per-axis velocity and acceleration
  limits, both in the planned velocity/acceleration columns and in finite
  differences of the positions alone (a plan that jumps cannot hide behind
  plausible velocity columns);
- the *safety* requirements of formula (2) (workspace, obstacles,
  separation, return home) hold with non-negative margin.

Only the *task* requirements (``target:*``, ``blade:*``) may be violated by a
plan that is flown (``gcs fly --accept-violations``); everything checked by
:func:`admissibility` never may.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from planning.mission import requirement_robustness
from planning.plan import Plan
from planning.requirements import is_safety_requirement
from planning.scenario import Scenario
from planning.trajectory import Trajectory

#: Numerical slack [m/s, m/s^2] granted to optimizer round-off on the velocity/acceleration columns.
LIMIT_TOLERANCE = 1e-4
#: Largest accepted disagreement between consecutive positions and the velocities [m/s].
#: Plan files round positions to 1e-6 m (2e-5 m/s at dt = 0.1 s); IPOPT meets the
#: linear dynamics rows to ~1e-9 m. 1e-3 m/s is 1e-4 m of position per 0.1 s step.
DYNAMICS_TOLERANCE_MPS = 1e-3
_UNITS = {"velocity": "m/s", "speed_fd": "m/s", "dynamics": "m/s", "acceleration": "m/s^2",
          "acceleration_fd": "m/s^2", "dynamics_acceleration": "m/s^2"}


def margin_unit(name: str) -> str:
    """The unit of a margin named ``name`` (``velocity:uav1`` -> ``m/s``; requirements -> ``m``)."""
    return _UNITS.get(name.split(":", 1)[0], "m")


@dataclass(frozen=True)
class VehicleDynamics:
    """How one vehicle's planned samples agree with the model and its limits (worst axis, worst sample).

    Attributes:
        vehicle: vehicle name.
        position_velocity_mps: largest |(p[k+1]-p[k])/dt - (v[k]+v[k+1])/2| [m/s].
        velocity_acceleration_mps2: largest |(v[k+1]-v[k])/dt - a[k]| [m/s^2].
        speed_fd_mps: largest per-axis |p[k+1]-p[k]| / dt [m/s].
        speed_fd_limit_mps: that axis's velocity limit [m/s].
        acceleration_fd_mps2: largest per-axis |p[k+2]-2p[k+1]+p[k]| / dt^2 [m/s^2]
            (equals |a[k]+a[k+1]| / 2 for the model).
        acceleration_fd_limit_mps2: that axis's acceleration limit [m/s^2].
        velocity_margin_mps: smallest per-axis limit minus |v| of the velocity column [m/s].
        acceleration_margin_mps2: smallest per-axis limit minus |a| of the acceleration column [m/s^2].
        speed_fd_margin_mps: smallest per-axis limit minus the finite-difference speed [m/s].
        acceleration_fd_margin_mps2: smallest per-axis limit minus the finite-difference acceleration [m/s^2].
    """

    vehicle: str
    position_velocity_mps: float
    velocity_acceleration_mps2: float
    speed_fd_mps: float
    speed_fd_limit_mps: float
    acceleration_fd_mps2: float
    acceleration_fd_limit_mps2: float
    velocity_margin_mps: float
    acceleration_margin_mps2: float
    speed_fd_margin_mps: float
    acceleration_fd_margin_mps2: float

    def as_dict(self) -> dict[str, float | str]:
        """JSON-ready fields."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _worst_axis(values: np.ndarray, limit: np.ndarray) -> tuple[float, float, float]:
    """(value, limit, margin) of the axis with the smallest ``limit - max|values|``; values (K, 3)."""
    if values.size == 0:
        return 0.0, float(limit[0]), float(np.min(limit))
    peak = np.max(np.abs(values), axis=0)
    margin = limit - peak
    i = int(np.argmin(margin))
    return float(peak[i]), float(limit[i]), float(margin[i])


def vehicle_dynamics(scenario: Scenario, name: str, tr: Trajectory) -> VehicleDynamics:
    """The dynamics and limit figures of vehicle ``name``'s trajectory ``tr`` (uniform knots)."""
    veh = scenario.vehicle(name)
    vmax = np.asarray(veh.max_velocity_mps, dtype=float)
    amax = np.asarray(veh.max_acceleration_mps2, dtype=float)
    p, v, a = tr.position_enu_m, tr.velocity_enu_mps, tr.acceleration_enu_mps2
    dt = float(tr.t_s[1] - tr.t_s[0]) if tr.t_s.size > 1 else scenario.timing.dt_s
    dp = np.diff(p, axis=0) / dt
    pv = float(np.max(np.abs(dp - 0.5 * (v[1:] + v[:-1])))) if len(dp) else 0.0
    va = float(np.max(np.abs(np.diff(v, axis=0) / dt - a[:-1]))) if len(dp) else 0.0
    speed, speed_lim, speed_margin = _worst_axis(dp, vmax)
    acc_fd = np.diff(p, n=2, axis=0) / dt**2
    accel, accel_lim, accel_margin = _worst_axis(acc_fd, amax)
    return VehicleDynamics(
        vehicle=name,
        position_velocity_mps=pv,
        velocity_acceleration_mps2=va,
        speed_fd_mps=speed,
        speed_fd_limit_mps=speed_lim,
        acceleration_fd_mps2=accel,
        acceleration_fd_limit_mps2=accel_lim,
        velocity_margin_mps=_worst_axis(v, vmax)[2],
        # The last acceleration sample drives nothing; the plan holds it at zero or repeats it.
        acceleration_margin_mps2=_worst_axis(a[:-1], amax)[2],
        speed_fd_margin_mps=speed_margin,
        acceleration_fd_margin_mps2=accel_margin,
    )


@dataclass(frozen=True)
class LimitMargins:
    """How far a plan stays inside the vehicle model and limits.

    ``margins`` maps, per vehicle, ``velocity:<veh>`` [m/s] and
    ``acceleration:<veh>`` [m/s^2] (limit minus the largest per-axis magnitude
    of the planned columns), ``speed_fd:<veh>`` [m/s] and
    ``acceleration_fd:<veh>`` [m/s^2] (the same from finite differences of
    the positions), ``dynamics:<veh>`` [m/s] (:data:`DYNAMICS_TOLERANCE_MPS`
    minus the largest position/velocity disagreement) and
    ``dynamics_acceleration:<veh>`` [m/s^2] (its velocity/acceleration
    counterpart, tolerance ``DYNAMICS_TOLERANCE_MPS / dt``). Negative means
    exceeded. ``vehicles`` holds the underlying figures.
    """

    margins: dict[str, float]
    tolerances: dict[str, float]
    vehicles: dict[str, VehicleDynamics]

    def violated(self) -> dict[str, float]:
        """Margins below zero by more than their tolerance, worst first."""
        bad = {k: v for k, v in self.margins.items() if v < -self.tolerances.get(k, LIMIT_TOLERANCE)}
        return dict(sorted(bad.items(), key=lambda kv: kv[1]))

    def limits_violated(self) -> dict[str, float]:
        """:meth:`violated` without the dynamics-consistency margins: the velocity and acceleration
        limits only (of the sampled columns and of the position finite differences).

        Whether positions are a place the vehicles can be at those times: a time-stretched seed
        (resampled, so its columns disagree slightly with the exact discretisation) passes; a route
        squeezed into too short a horizon does not.
        """
        return {k: v for k, v in self.violated().items() if not k.startswith("dynamics")}


def trajectory_limit_margins(scenario: Scenario, trajectories: Mapping[str, Trajectory]) -> LimitMargins:
    """Velocity, acceleration and dynamics margins of every trajectory of a scenario vehicle."""
    margins: dict[str, float] = {}
    tolerances: dict[str, float] = {}
    vehicles: dict[str, VehicleDynamics] = {}
    dt = scenario.timing.dt_s
    for name, tr in trajectories.items():
        if name not in scenario.vehicle_names:
            continue
        d = vehicle_dynamics(scenario, name, tr)
        vehicles[name] = d
        margins[f"velocity:{name}"] = d.velocity_margin_mps
        margins[f"acceleration:{name}"] = d.acceleration_margin_mps2
        margins[f"dynamics:{name}"] = DYNAMICS_TOLERANCE_MPS - d.position_velocity_mps
        margins[f"dynamics_acceleration:{name}"] = DYNAMICS_TOLERANCE_MPS / dt - d.velocity_acceleration_mps2
        margins[f"speed_fd:{name}"] = d.speed_fd_margin_mps
        margins[f"acceleration_fd:{name}"] = d.acceleration_fd_margin_mps2
        # Consistent dynamics within the tolerance bound the finite differences by the limits
        # plus what the tolerance lets through: dp/dt by e, the second difference by 2 e / dt.
        tolerances[f"speed_fd:{name}"] = LIMIT_TOLERANCE + DYNAMICS_TOLERANCE_MPS
        tolerances[f"acceleration_fd:{name}"] = LIMIT_TOLERANCE + 2.0 * DYNAMICS_TOLERANCE_MPS / dt
        tolerances[f"dynamics:{name}"] = 0.0
        tolerances[f"dynamics_acceleration:{name}"] = 0.0
    return LimitMargins(margins, tolerances, vehicles)


def consistency_errors(scenario: Scenario, plan: Plan) -> list[str]:
    """Why ``plan`` does not belong to ``scenario`` (empty when it does)."""
    errors: list[str] = []
    want = set(scenario.vehicle_names)
    have = set(plan.vehicles)
    if want - have:
        errors.append(f"vehicles: plan has no trajectory for {', '.join(sorted(want - have))}")
    if have - want:
        errors.append(f"vehicles: plan has vehicles not in the scenario: {', '.join(sorted(have - want))}")
    if abs(plan.dt_s - scenario.timing.dt_s) > 1e-9:
        errors.append(f"dt: plan samples every {plan.dt_s} s, scenario every {scenario.timing.dt_s} s")
    for name, vp in plan.vehicles.items():
        tr = vp.trajectory
        if tr.t0_s > 1e-9 or tr.t_end_s < scenario.timing.horizon_s - 1e-6:
            errors.append(
                f"vehicles.{name}.t: covers [{tr.t0_s:g}, {tr.t_end_s:g}] s, "
                f"the horizon is [0, {scenario.timing.horizon_s:g}] s"
            )
    return errors


def limit_margins(scenario: Scenario, plan: Plan) -> LimitMargins:
    """Velocity, acceleration and dynamics margins of every planned vehicle."""
    return trajectory_limit_margins(scenario, plan.trajectories())


@dataclass(frozen=True)
class Admissibility:
    """Whether a set of trajectories may be flown, whatever its tasks achieve.

    Attributes:
        safety: exact robustness [m] of every safety requirement of formula (2).
        limits: the vehicle-model and limit margins.
    """

    safety: dict[str, float]
    limits: LimitMargins

    def failures(self) -> dict[str, float]:
        """Every violated safety requirement [m] and limit margin, worst first (empty: admissible)."""
        bad = {k: v for k, v in self.safety.items() if not v >= 0.0}
        bad.update(self.limits.violated())
        return dict(sorted(bad.items(), key=lambda kv: kv[1]))

    @property
    def ok(self) -> bool:
        """No failure."""
        return not self.failures()

    def describe(self) -> str:
        """One line naming each failure with its margin, e.g. ``workspace:uav1 -2.400 m, velocity:uav2 -1.900 m/s``."""
        fails = self.failures()
        if not fails:
            return "admissible"
        return ", ".join(f"{k} {v:+.3f} {margin_unit(k)}" for k, v in fails.items())


def admissibility(scenario: Scenario, trajectories: Mapping[str, Trajectory]) -> Admissibility:
    """Safety requirements and vehicle-model margins of ``trajectories`` (every scenario vehicle)."""
    rob = requirement_robustness(scenario, trajectories)
    safety = {k: v for k, v in rob.items() if is_safety_requirement(k)}
    return Admissibility(safety, trajectory_limit_margins(scenario, trajectories))


def plan_admissibility(scenario: Scenario, plan: Plan) -> Admissibility:
    """:func:`admissibility` of a plan's trajectories."""
    return admissibility(scenario, plan.trajectories())
