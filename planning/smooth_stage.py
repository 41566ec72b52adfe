"""Stage 2 of the optimizer: the full smooth (or wSTL-weighted) robustness of formula (2).

Problem (1) of the paper (weighted: problem (5)): maximise the smooth
robustness of the whole mission formula over the same multiple-shooting
transcription as stage 1, warm-started from the stage-1 trajectory. Every
``eventually`` and ``or`` is free again, so the optimizer may move or
reassign task visits (Figure 7).

Why limited memory: the objective is a log-sum-exp over thousands of terms,
so its exact Hessian is a dense outer product of gradients (the prototype
never finished building it in 300 s). L-BFGS needs only gradients, which
CasADi's reverse mode gives at a few times the cost of one evaluation.

The stage result is accepted (by :func:`planning.optimizer.optimize`) only if
IPOPT converged, the result is admissible (dynamics, limits, safety) and the
*exact* robustness (evaluated independently by
:func:`planning.mission.evaluate`) does not drop below that of the plan it
started from.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping

import casadi as ca
import numpy as np

from planning import ipopt_stage as stage
from planning.epigraph import windows_from_trajectories
from planning.mission import evaluate, mission_casadi, mission_requirements
from planning.plan import VehiclePlan
from planning.scenario import Scenario
from planning.transcription import build_fleet

#: Default settings of the smooth stage: L-BFGS, a looser tolerance (the
#: acceptance test is on the exact robustness anyway) and an iteration limit
#: (no time limit: the plan must not depend on the machine's load).
SMOOTH_OPTIONS = stage.SolverOptions(tol=1e-3, max_iter=300, limited_memory=True, mu_oracle="quality-function")


def smoothing_for(scenario: Scenario) -> float:
    """The lambda of the smooth stage [1/m] (see docs/optimizer.md).

    A log-sum-exp min over M terms underestimates by up to ln(M)/lambda. With
    the scenario's lambda (10 in the paper) and thousands of terms that bias
    (about 0.7 m for the wind turbine) swamps the margin zeta, so the smooth
    objective would mostly reward terms that are far from the minimum. We use
    the larger of the scenario's lambda and 4 ln(M) / zeta, which keeps the
    bias below zeta / 4; M counts one term per sample and requirement.
    """
    n_req = len(mission_requirements(scenario))
    m = (scenario.timing.n_steps + 1) * max(1, n_req)
    zeta = scenario.safety.robustness_margin
    lam = float(scenario.smoothing)
    if zeta > 0:
        lam = max(lam, 4.0 * math.log(m) / zeta)
    return lam


def optimize_smooth(scenario: Scenario, plans: Mapping[str, VehiclePlan], *, weighted: bool = False, progress: stage.ProgressFn | None = None,
                    options: stage.SolverOptions | None = None, smoothing: float | None = None,
                    timer: Callable[[], float] = time.perf_counter,
                    ) -> tuple[dict[str, VehiclePlan], stage.StageReport]:
    """Maximise the smooth (``weighted``: wSTL smooth) robustness, warm-started from stage 1.

    Bounded by ``options.max_iter`` IPOPT iterations (default :data:`SMOOTH_OPTIONS`);
    ``timer`` [s] times the report only.
    """
    name = "weighted" if weighted else "smooth"
    opts = options or SMOOTH_OPTIONS
    lam = smoothing_for(scenario) if smoothing is None else float(smoothing)
    t0 = timer()
    n = scenario.timing.n_steps
    dt = scenario.timing.dt_s
    fleet = build_fleet(scenario.vehicles, n, dt, n_extra=0)
    exprs = mission_casadi(scenario, {vv.name: vv.pos.T for vv in fleet.vehicles}, weighted=weighted,
                           smoothing=lam)
    rho = exprs["mission"]
    energy = ca.sumsqr(ca.vertcat(*[ca.vec(vv.acc) for vv in fleet.vehicles])) * dt
    nlp = {"x": fleet.x, "f": -rho + stage.ACCEL_REGULARISATION * energy, "g": fleet.dynamics}
    ng = int(fleet.dynamics.numel())
    x0 = fleet.pack([], {k: v.trajectory for k, v in plans.items()})
    pre_build_s = timer() - t0
    sol = stage.solve_stage(name, nlp, stage.StageBounds(x0, fleet.lbx, fleet.ubx, np.zeros(ng), np.zeros(ng)), opts,
                      progress, lambda _x, f: -f, timer)
    x, status = sol.x, sol.status
    # The smooth stage may move or reassign visits: read the windows off the result.
    windows = windows_from_trajectories(scenario, {vv.name: fleet.unpack(x, vv.name)[0] for vv in fleet.vehicles})
    new_plans = stage.vehicle_plans(scenario, fleet, x, windows)
    after = evaluate(scenario, {k: v.trajectory for k, v in new_plans.items()}, weighted=weighted)
    # Acceptance (IPOPT status, dynamics, limits, safety, exact robustness not lower) is the
    # optimizer's: see planning.optimizer.stage_verdict.
    # The objective at the stage's own lambda (the plan's ``smooth`` uses the scenario's).
    objective = evaluate(dataclasses.replace(scenario, smoothing=lam),
                         {k: v.trajectory for k, v in new_plans.items()}, weighted=weighted).smooth
    report = stage.StageReport(name, pre_build_s + sol.build_s, sol.solve_s, sol.iterations, status, float(objective), False)
    if progress is not None:
        progress(f"optimize:{name}", {"done": True, "objective": objective, "exact": after.exact,
                                      "status": status, "smoothing": lam})
    return new_plans, report
