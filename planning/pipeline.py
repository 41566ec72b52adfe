"""Plan a fleet mission once: MILP assignment -> seed -> optimizer -> independent evaluation.

The final robustness in the plan is computed by :func:`planning.mission.evaluate`
on the returned trajectories, independently of the optimizer's own bound, so a
plan never reports more than it achieves.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from planning.errors import InfeasibleError
from planning.milp import assign_tasks
from planning.mission import evaluate
from planning.optimizer import ProgressFn, check_seed, optimize
from planning.plan import Plan
from planning.scenario import Scenario
from planning.seed import seed_plan


def _emit(progress: ProgressFn | None, stage: str, info: dict[str, Any]) -> None:
    if progress is not None:
        progress(stage, info)


def plan_mission(scenario: Scenario, *, seed_only: bool = False, weighted: bool = False,
                 full_smooth: bool = False, progress: ProgressFn | None = None,
                 timer: Callable[[], float] = time.perf_counter) -> Plan:
    """Plan ``scenario``: assign tasks (MILP), seed, optimize, evaluate.

    Args:
        seed_only: skip the optimizer; the plan is the seed.
        weighted: add the wSTL-weighted smooth stage (section 4.4).
        full_smooth: add the unweighted full smooth stage.
        progress: ``progress(stage, info)``; stages "milp", "seed",
            "optimize:epigraph", "optimize:smooth"/"optimize:weighted", "evaluate",
            "done". Optimizer stages report per IPOPT iteration
            ``{"iteration", "objective", "best"}``.
        timer: monotonic time source [s], used only for the reported timings.

    When no assignment fits the horizon, the routes are planned without the
    horizon bound and the seed is squeezed into it; the optimizer then
    enforces the limits and the plan comes back with negative robustness on
    the requirements it cannot meet (``solver["seed"] == "compressed"``),
    instead of failing.

    Raises:
        InfeasibleError: a task no vehicle is allowed to do.
    """
    stages: dict[str, float] = {}
    solver: dict[str, Any] = {"stages": stages}
    _emit(progress, "milp", {})
    t0 = timer()
    compressed = False
    try:
        assignment = assign_tasks(scenario)
    except InfeasibleError:
        assignment = assign_tasks(scenario, enforce_horizon=False)
        compressed = True
    stages["milp_s"] = timer() - t0
    solver["assignment"] = {v: list(seq) for v, seq in assignment.sequences.items()}
    solver["milp_objective_s"] = float(assignment.objective)
    _emit(progress, "milp", {"done": True, "elapsed_s": stages["milp_s"], "objective": assignment.objective})

    _emit(progress, "seed", {})
    t0 = timer()
    try:
        seed = seed_plan(scenario, assignment, compress=compressed)
    except InfeasibleError:
        seed = seed_plan(scenario, assignment, compress=True)
        compressed = True
    stages["seed_s"] = timer() - t0
    solver["seed"] = "compressed" if compressed else "fits"
    _emit(progress, "seed", {"done": True, "elapsed_s": stages["seed_s"]})

    if seed_only:
        checked = check_seed(scenario, seed)
        _emit(progress, "seed", {"admissible": checked.admissible, "written": checked.fallback_name,
                                 "reason": checked.reason})
        vehicles = dict(checked.fallback)
        solver["status"] = "seed_only"
        solver["iterations"] = 0
        solver["source"] = checked.fallback_name
        solver["seed_admissible"] = checked.admissible
        solver["seed_check"] = checked.reason
    else:
        result = optimize(scenario, seed, weighted=weighted, full_smooth=full_smooth, progress=progress,
                          timer=timer)
        vehicles = dict(result.vehicles)
        for st in result.stages:
            prefix = "" if st.name == "epigraph" else f"{st.name}_"
            stages[f"{prefix}build_s"] = st.build_s
            stages[f"{prefix}solve_s"] = st.solve_s
        solver["iterations"] = result.iterations
        solver["status"] = result.status
        solver["optimizer"] = [
            {"stage": st.name, "build_s": st.build_s, "solve_s": st.solve_s, "iterations": st.iterations,
             "status": st.status, "objective": _finite(st.objective), "accepted": st.accepted,
             "verdict": st.note}
            for st in result.stages
        ]
        solver["source"] = result.source
        solver["skipped"] = list(result.skipped)
        solver["seed_admissible"] = result.seed_admissible
        solver["seed_check"] = result.seed_reason
        solver["robustness_bound"] = _finite(result.robustness_bound)

    _emit(progress, "evaluate", {})
    t0 = timer()
    robustness = evaluate(scenario, {k: v.trajectory for k, v in vehicles.items()}, weighted=weighted)
    stages["evaluate_s"] = timer() - t0
    stages["total_s"] = sum(v for k, v in stages.items() if k != "total_s")
    solver["total_s"] = stages["total_s"]
    solver["meets_margin"] = bool(robustness.exact >= scenario.safety.robustness_margin)
    _emit(progress, "done", {"exact": robustness.exact, "smooth": robustness.smooth,
                             "violated": robustness.violated()})
    return Plan(
        scenario=scenario.name,
        dt_s=scenario.timing.dt_s,
        horizon_s=scenario.timing.horizon_s,
        vehicles=vehicles,
        robustness=robustness,
        solver=solver,
    )


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
