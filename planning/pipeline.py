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
from planning.milp import Assigner, Assignment, assign_tasks
from planning.mission import evaluate
from planning.optimizer import OptimizerResult, ProgressFn, check_seed, optimize
from planning.plan import Plan, VehiclePlan
from planning.scenario import Scenario
from planning.seed import SEPARATION_HOLDS, seed_plan, separate_seed


def _emit(progress: ProgressFn | None, stage: str, info: dict[str, Any]) -> None:
    if progress is not None:
        progress(stage, info)


def plan_mission(scenario: Scenario, *, seed_only: bool = False, weighted: bool = False,
                 full_smooth: bool = False, progress: ProgressFn | None = None,
                 timer: Callable[[], float] = time.perf_counter, time_limit_s: float | None = None,
                 assigner: Assigner | None = None) -> Plan:
    """Plan ``scenario``: assign tasks (MILP), seed, optimize, evaluate.

    Args:
        seed_only: skip the optimizer; the plan is the seed.
        weighted: add the wSTL-weighted smooth stage (section 4.4).
        full_smooth: add the unweighted full smooth stage.
        progress: ``progress(stage, info)``; stages "assign", "seed",
            "optimize:epigraph", "optimize:smooth"/"optimize:weighted", "evaluate",
            "done". Optimizer stages report per IPOPT iteration
            ``{"iteration", "objective", "best"}``.
        timer: monotonic time source [s], used only for the reported timings.
        time_limit_s: the assignment's time limit [s] (default: the scenario's
            ``assignment.time_limit``, else :func:`planning.milp.default_time_limit_s`).
        assigner: the assignment solver (default: the scenario's ``assignment.solver``).

    The assignment always answers: tasks that cannot be done in time (alone,
    or together with the others) are dropped from the routes and listed in
    ``solver["dropped_tasks"]`` with the reason in numbers; the routes of the
    rest fit the horizon. Progress stage "assign" reports the incumbent, the
    lower bound and the gap.
    """
    stages: dict[str, float] = {}
    solver: dict[str, Any] = {"stages": stages}
    t0 = timer()
    assignment = _assign(scenario, solver, progress, timer, time_limit_s, assigner)
    stages["milp_s"] = timer() - t0
    _report_assignment(progress, assignment, stages["milp_s"])

    _emit(progress, "seed", {})
    t0 = timer()
    seed = _separated_seed(scenario, assignment, solver, progress)
    stages["seed_s"] = timer() - t0
    _emit(progress, "seed", {"done": True, "elapsed_s": stages["seed_s"]})

    if seed_only:
        vehicles = _seed_only(scenario, seed, solver, progress)
    else:
        result = optimize(scenario, seed, weighted=weighted, full_smooth=full_smooth, progress=progress,
                          timer=timer)
        vehicles = dict(result.vehicles)
        _record_optimizer(result, solver, stages)

    _emit(progress, "evaluate", {})
    t0 = timer()
    robustness = evaluate(scenario, {k: v.trajectory for k, v in vehicles.items()}, weighted=weighted)
    stages["evaluate_s"] = timer() - t0
    stages["total_s"] = sum(v for k, v in stages.items() if k != "total_s")
    solver["total_s"] = stages["total_s"]
    solver["meets_margin"] = bool(robustness.exact >= scenario.safety.robustness_margin)
    _emit(progress, "done", {"exact": robustness.exact, "smooth": robustness.smooth,
                             "violated": robustness.violated()})
    return Plan(scenario=scenario.name, dt_s=scenario.timing.dt_s, horizon_s=scenario.timing.horizon_s,
                vehicles=vehicles, robustness=robustness, solver=solver)


def _assign(scenario: Scenario, solver: dict[str, Any], progress: ProgressFn | None, timer: Callable[[], float],
            time_limit_s: float | None, assigner: Assigner | None) -> Assignment:
    """The bounded-time assignment, recorded in ``solver`` (routes, search figures, dropped tasks)."""
    _emit(progress, "assign", {})
    limit = time_limit_s if time_limit_s is not None else scenario.assignment.time_limit_s
    assignment = assign_tasks(scenario, assigner=assigner or scenario.assignment.solver, time_limit_s=limit,
                              progress=lambda info: _emit(progress, "assign", info), clock=timer)
    solver["assignment"] = {v: list(seq) for v, seq in assignment.sequences.items()}
    solver["milp_objective_s"] = float(assignment.objective)
    solver["assignment_search"] = {
        "solver": assignment.solver,
        "objective_s": float(assignment.objective),
        "lower_bound_s": float(assignment.lower_bound_s),
        "gap": float(assignment.gap),
        "optimal": bool(assignment.optimal),
        "time_limit_s": float(assignment.time_limit_s),
        "solve_s": float(assignment.solve_time_s),
        "makespan_s": float(assignment.makespan_s),
    }
    solver["dropped_tasks"] = [{"task": d.node, "reason": d.reason, "alone": d.alone} for d in assignment.dropped]
    return assignment


def _report_assignment(progress: ProgressFn | None, assignment: Assignment, elapsed_s: float) -> None:
    """The "assign" progress lines of a finished assignment: incumbent, bound, gap, each dropped task."""
    _emit(progress, "assign", {"done": True, "elapsed_s": elapsed_s, "solver": assignment.solver,
                               "objective": assignment.objective, "bound": assignment.lower_bound_s,
                               "gap": round(assignment.gap, 4), "dropped": len(assignment.dropped)})
    for d in assignment.dropped:
        _emit(progress, "assign", {"dropped": d.node, "reason": d.reason})


def _separated_seed(scenario: Scenario, assignment: Assignment, solver: dict[str, Any],
                    progress: ProgressFn | None) -> dict[str, VehiclePlan]:
    """The seed (compressed if it does not fit), with waits where two routes meet; recorded in ``solver``.

    Vehicles wait where two seed routes meet at the same time; the waits are paid from a
    hold at home kept free at the end (a growing share of the horizon, :data:`SEPARATION_HOLDS`).
    """
    compressed = False
    try:
        seed = seed_plan(scenario, assignment, compress=compressed)
    except InfeasibleError:
        seed = seed_plan(scenario, assignment, compress=True)
        compressed = True
    sep = separate_seed(scenario, seed)
    if sep.unresolved and not compressed:
        for share in SEPARATION_HOLDS:
            again = separate_seed(scenario, seed_plan(scenario, assignment,
                                                      home_hold_s=share * scenario.timing.horizon_s))
            if len(again.unresolved) < len(sep.unresolved):
                sep = again
            if not sep.unresolved:
                break
    solver["seed_waits"] = [{"vehicle": v, "t_s": t, "wait_s": d} for v, t, d in sep.waits]
    solver["seed_conflicts"] = [{"pair": [a, b], "t_s": t, "margin_m": m} for a, b, t, m in sep.unresolved]
    solver["seed"] = "compressed" if compressed else "fits"
    _emit(progress, "seed", {"waits": len(sep.waits), "conflicts": len(sep.unresolved)})
    return dict(sep.plans)


def _seed_only(scenario: Scenario, seed: dict[str, VehiclePlan], solver: dict[str, Any],
               progress: ProgressFn | None) -> dict[str, VehiclePlan]:
    """The plan without the optimizer: the seed if admissible, else its fallback; recorded in ``solver``."""
    checked = check_seed(scenario, seed)
    _emit(progress, "seed", {"admissible": checked.admissible, "written": checked.fallback_name,
                             "reason": checked.reason})
    solver["status"] = "seed_only"
    solver["iterations"] = 0
    solver["source"] = checked.fallback_name
    solver["seed_admissible"] = checked.admissible
    solver["seed_check"] = checked.reason
    return dict(checked.fallback)


def _record_optimizer(result: OptimizerResult, solver: dict[str, Any], stages: dict[str, float]) -> None:
    """The optimizer's stages, status, source and bound in the plan's ``solver`` record."""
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


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
