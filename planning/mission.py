"""The mission specification: formula (2) with the predicates (3a)-(3f) (paper section 4.1).

Every top-level requirement is a named conjunct of the mission formula, so a
report can say which one holds and by how much:

- ``workspace:<veh>``  G_[0,N] (3a) inside the workspace box;
- ``obstacles:<veh>``  G_[0,N] (3b) outside every obstacle box (only if there are obstacles);
- ``separation``       G_[0,N] (3d) ||p_d - p_m|| >= Gamma_dis for every pair (only with >= 2 vehicles);
- ``target:<T>``       F_[0,N-N_ins] OR_{capable d} G_[0,N_ins] (3e) inside the target;
- ``blade:<side>``     F_[0,N-N_bla] OR_{capable d} G_[0,N_bla] (3f) inside the side region
  and dist(p, blade segment) in (Gamma_bla - eps, Gamma_bla + eps);
- ``home:<veh>``       (3c) inside the home box at the final sample N.

Intervals are in sampling steps: N = T_N / T_s, N_ins = ceil(T_ins / T_s),
N_bla = ceil(T_bla / T_s), so G_[0,N_ins] spans T_ins seconds.

The home requirement deviates from the letter of (2): its last two lines,
F_[1,T_N] hm and G_[1,T_N-1](hm => X hm), force a drone that is inside its home
box at step 1 to stay there for the whole mission, and every drone starts inside
it, so taken literally the formula cannot be satisfied together with any task.
The intent ("return home and remain there thereafter") over a finite horizon,
max_k min_{t in [k, N]} hm(t), equals hm(N) exactly (the minimum over a
shorter suffix is never smaller), so ``home:<veh>`` is hm at the final sample.
Headings (towards the blade, the target's yaw) are not robustness predicates.

Signals: each vehicle's ENU position, (N+1, 3) [m], named by the vehicle.

wSTL (section 4.4): the top-level conjunction carries the scenario's group
weights (``weights.workspace`` for every ``workspace:*``, ...); the weighted
interpreters use them, the others ignore them.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Mapping
from typing import Any

import numpy as np

from planning.errors import PlanningError, ScenarioError
from planning.plan import Robustness
from planning.requirements import RequirementId, RequirementKind
from planning.scenario import Box, Scenario
from planning.stl.evaluator import EXACT, Evaluation, Semantics
from planning.stl.exact import NUMPY
from planning.stl.formula import (
    Always,
    And,
    Eventually,
    Formula,
    Interval,
    conjunction,
    disjunction,
)
from planning.stl.predicates import inside_box, outside_box, segment_distance_band, separated
from planning.tasks import Task, scenario_tasks
from planning.trajectory import Trajectory

MISSION = "mission"


def position_signal(vehicle: str) -> str:
    """Name of a vehicle's position signal in the mission formula."""
    return vehicle


def _inside(vehicle: str, box: Box) -> Formula:
    return inside_box(position_signal(vehicle), box.lo, box.hi)


def _steps(scenario: Scenario) -> tuple[int, int, int]:
    tm = scenario.timing
    n, n_ins, n_bla = tm.n_steps, tm.steps(tm.inspect_time_s), tm.steps(tm.blade_time_s)
    if scenario.targets and n_ins > n:
        raise ScenarioError("timing.inspect_time", f"{tm.inspect_time_s} s is longer than the horizon {tm.horizon_s} s")
    if scenario.blades and n_bla > n:
        raise ScenarioError("timing.blade_time", f"{tm.blade_time_s} s is longer than the horizon {tm.horizon_s} s")
    return n, n_ins, n_bla


def task_stay_formula(scenario: Scenario, task: Task, vehicle: str) -> Formula:
    """G_[0, N_task] of what ``vehicle`` must satisfy while doing ``task``.

    Evaluated at sample k it is the robustness of "``vehicle`` does ``task``
    from k": inside the target, or inside the blade side within the band.
    """
    _, n_ins, n_bla = _steps(scenario)
    stay: Formula = _inside(vehicle, task.region)
    if task.kind is RequirementKind.BLADE:
        blade = next(b for b in scenario.blades if b.name == task.blade)
        band = segment_distance_band(position_signal(vehicle), blade.rotor_shaft, blade.leading_edge,
                                     blade.distance_m, blade.margin_m)
        stay = stay & band
        return Always(stay, Interval(0, n_bla))
    return Always(stay, Interval(0, n_ins))


def mission_requirements(scenario: Scenario) -> dict[str, tuple[Formula, float]]:
    """Every named requirement of formula (2) with its wSTL group weight, in report order."""
    n, n_ins, n_bla = _steps(scenario)
    w = scenario.weights
    whole = Interval(0, n)
    out: dict[str, tuple[Formula, float]] = {}
    for v in scenario.vehicle_names:
        rid = str(RequirementId(RequirementKind.WORKSPACE, v))
        out[rid] = (Always(_inside(v, scenario.workspace), whole, name=rid), w.workspace)
    if scenario.obstacles:
        for v in scenario.vehicle_names:
            avoid = conjunction([outside_box(position_signal(v), o.lo, o.hi) for o in scenario.obstacles])
            rid = str(RequirementId(RequirementKind.OBSTACLES, v))
            out[rid] = (Always(avoid, whole, name=rid), w.obstacles)
    pairs = list(itertools.combinations(scenario.vehicle_names, 2))
    if pairs:
        apart = conjunction([separated(position_signal(a), position_signal(b), scenario.safety.min_separation_m)
                             for a, b in pairs])
        rid = str(RequirementId.separation())
        out[rid] = (Always(apart, whole, name=rid), w.separation)
    for task in scenario_tasks(scenario):
        if not task.vehicles:
            raise ScenarioError(task.name, "no vehicle may do this task")
        unknown = [v for v in task.vehicles if v not in scenario.vehicle_names]
        if unknown:
            raise ScenarioError(task.name, f"names unknown vehicle(s) {', '.join(unknown)}")
        span = n_ins if task.kind is RequirementKind.TARGET else n_bla
        some = disjunction([task_stay_formula(scenario, task, v) for v in task.vehicles])
        weight = w.targets if task.kind is RequirementKind.TARGET else w.blades
        out[task.name] = (Eventually(some, Interval(0, n - span), name=task.name), weight)
    for v in scenario.vehicle_names:
        home = scenario.vehicle(v).home_region
        rid = str(RequirementId(RequirementKind.HOME, v))
        out[rid] = (Always(_inside(v, home), Interval(n, n), name=rid), w.home)
    return out


def mission_formula(scenario: Scenario) -> And:
    """Formula (2) for ``scenario``: the weighted conjunction of its named requirements.

    Its signals are the vehicles' positions named by vehicle
    (:func:`position_signal`). The tree is immutable, so it is built once per
    scenario and shared.
    """
    try:
        return _mission_formula(scenario)
    except TypeError:  # a hand-built scenario holding a list is not hashable: build uncached
        return _build_mission_formula(scenario)


@functools.lru_cache(maxsize=32)
def _mission_formula(scenario: Scenario) -> And:
    return _build_mission_formula(scenario)


def _build_mission_formula(scenario: Scenario) -> And:
    reqs = mission_requirements(scenario)
    return And(tuple(f for f, _ in reqs.values()), tuple(wt for _, wt in reqs.values()), name=MISSION)


def mission_signals(scenario: Scenario, trajectories: Mapping[str, Trajectory]) -> dict[str, np.ndarray]:
    """Each vehicle's position on the scenario grid t_k = k * dt, k = 0..N [m; ENU].

    Trajectories already sampled on that grid are used as they are; others are
    resampled with :meth:`Trajectory.sample` (which holds the last position
    after the trajectory ends).
    """
    n = scenario.timing.n_steps
    grid = np.arange(n + 1) * scenario.timing.dt_s
    out: dict[str, np.ndarray] = {}
    for v in scenario.vehicle_names:
        tr = trajectories.get(v)
        if tr is None:
            raise PlanningError(f"no trajectory for vehicle {v!r}; got {', '.join(trajectories) or 'none'}")
        if tr.t_s.shape[0] == n + 1 and np.allclose(tr.t_s, grid, atol=1e-6):
            out[position_signal(v)] = np.asarray(tr.position_enu_m, dtype=float)
        else:
            out[position_signal(v)] = np.array([tr.sample(float(t)).position_enu_m for t in grid])
    return out


def _numpy_values(scenario: Scenario, signals: Mapping[str, np.ndarray], semantics: Semantics) -> dict[str, float]:
    formula = mission_formula(scenario)
    ev = Evaluation(signals, NUMPY, semantics)
    values = {MISSION: float(ev.column(formula, 0, 1)[0])}
    for child in formula.children:
        assert child.name is not None
        values[child.name] = float(ev.column(child, 0, 1)[0])
    return values


def requirement_robustness(scenario: Scenario, trajectories: Mapping[str, Trajectory]) -> dict[str, float]:
    """Exact robustness [m] at t = 0 of every named requirement (positions resampled on dt)."""
    values = _numpy_values(scenario, mission_signals(scenario, trajectories), EXACT)
    del values[MISSION]
    return values


def evaluate(scenario: Scenario, trajectories: Mapping[str, Trajectory], *, weighted: bool = False) -> Robustness:
    """Exact robustness of formula (2), its smooth (or weighted smooth) value and every requirement's exact value.

    ``smooth`` uses lambda = ``scenario.smoothing``; with ``weighted`` it is the
    wSTL-weighted smooth robustness the attrition-aware planner maximises.
    """
    signals = mission_signals(scenario, trajectories)
    exact = _numpy_values(scenario, signals, EXACT)
    whole = exact.pop(MISSION)
    ev = Evaluation(signals, NUMPY, Semantics(smoothing=scenario.smoothing, weighted=weighted))
    smooth = float(ev.column(mission_formula(scenario), 0, 1)[0])
    return Robustness(exact=whole, smooth=smooth, requirements=exact)


def mission_casadi(
    scenario: Scenario,
    positions: Mapping[str, Any],
    *,
    weighted: bool = False,
    smoothing: float | None = None,
    exact: bool = False,
) -> dict[str, Any]:
    """CasADi expressions of the robustness of formula (2) and of each requirement at t = 0.

    Args:
        positions: vehicle name -> (N+1, 3) SX or MX matrix of ENU positions [m],
            row k at t_k = k * dt.
        weighted: the wSTL weighted robustness (section 4.4) for ``"mission"``.
        smoothing: lambda; default ``scenario.smoothing``.
        exact: build the exact (non-smooth fmin/fmax) robustness instead.

    Returns:
        ``{"mission": expr, "<requirement>": expr, ...}``, scalar expressions;
        sub-formulas shared between requirements are built once.
    """
    from planning.stl.casadi_backend import CASADI  # CasADi only where symbols are built

    n = scenario.timing.n_steps
    signals: dict[str, Any] = {}
    for v in scenario.vehicle_names:
        if v not in positions:
            raise PlanningError(f"no position symbols for vehicle {v!r}")
        sym = positions[v]
        if tuple(sym.shape) != (n + 1, 3):
            raise PlanningError(f"positions of {v!r} must be ({n + 1}, 3), got {tuple(sym.shape)}")
        signals[position_signal(v)] = sym
    lam = None if exact else float(scenario.smoothing if smoothing is None else smoothing)
    formula = mission_formula(scenario)
    ev = Evaluation(signals, CASADI, Semantics(smoothing=lam, weighted=weighted))
    out = {MISSION: ev.column(formula, 0, 1)}
    for child in formula.children:
        assert child.name is not None
        out[child.name] = ev.column(child, 0, 1)
    return out
