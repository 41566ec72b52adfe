"""Checks of a plan against its scenario that are not STL requirements.

The mission formula (2) says where vehicles must be; these checks say
whether the plan is something the vehicles can fly: it belongs to the
scenario (same vehicles, sampling and horizon), and every vehicle stays
within its own velocity and acceleration limits and follows the double
integrator the plan claims (p+ = p + v dt + a dt^2 / 2, v+ = v + a dt).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planning.plan import Plan
from planning.scenario import Scenario

#: Numerical slack [m/s, m/s^2] granted to optimizer round-off.
LIMIT_TOLERANCE = 1e-4
#: Largest accepted dynamics residual [m] (plan files round to 1e-6 m).
DYNAMICS_TOLERANCE_M = 1e-3


@dataclass(frozen=True)
class LimitMargins:
    """How far a plan stays inside the vehicles' limits.

    ``margins`` maps ``velocity:<veh>`` [m/s], ``acceleration:<veh>`` [m/s^2]
    (limit minus the largest per-axis magnitude; negative means exceeded) and
    ``dynamics:<veh>`` [m] (tolerance minus the largest residual).
    """

    margins: dict[str, float]

    def violated(self) -> dict[str, float]:
        """Margins below zero beyond :data:`LIMIT_TOLERANCE`."""
        return {k: v for k, v in self.margins.items() if v < -LIMIT_TOLERANCE}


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
    margins: dict[str, float] = {}
    for name, vp in plan.vehicles.items():
        if name not in scenario.vehicle_names:
            continue
        veh = scenario.vehicle(name)
        tr = vp.trajectory
        vmax = np.asarray(veh.max_velocity_mps, dtype=float)
        amax = np.asarray(veh.max_acceleration_mps2, dtype=float)
        margins[f"velocity:{name}"] = float(np.min(vmax - np.abs(tr.velocity_enu_mps)))
        # The last acceleration sample drives nothing; the plan holds it at zero or repeats it.
        margins[f"acceleration:{name}"] = float(np.min(amax - np.abs(tr.acceleration_enu_mps2[:-1])))
        dt = np.diff(tr.t_s)[:, None]
        p, v, a = tr.position_enu_m, tr.velocity_enu_mps, tr.acceleration_enu_mps2
        res_p = p[1:] - (p[:-1] + v[:-1] * dt + 0.5 * a[:-1] * dt**2)
        res_v = (v[1:] - (v[:-1] + a[:-1] * dt)) * dt
        residual = float(max(np.max(np.abs(res_p)), np.max(np.abs(res_v)))) if len(dt) else 0.0
        margins[f"dynamics:{name}"] = DYNAMICS_TOLERANCE_M - residual
    return LimitMargins(margins)
