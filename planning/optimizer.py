"""The STL motion planner (section 3.6, formula (1); weighted: section 4.4, formula (5)).

Two stages, both CasADi SX + IPOPT on the multiple-shooting transcription of
:mod:`planning.transcription`, warm-started from the seed:

1. **Epigraph** (primary, fast): maximise ``t`` subject to ``margin >= t`` for
   every row of :func:`planning.epigraph.build_margins` (each task fixed to the
   seed's vehicle and window, one obstacle face per sample). Why it is fast:
   almost every constraint is linear; the nonlinear rows (separation, blade
   band) each touch at most six variables, so the *exact* Hessian is
   block-sparse and cheap, and IPOPT converges in a few tens of Newton steps.
   ``t`` at the optimum is a certified lower bound of the exact robustness.
   A seed that finishes early is first stretched over the horizon, and one
   refine pass re-fixes the choices on the result (windows may move 0.5 s).
2. **Smooth / weighted** (optional, ``full_smooth=True`` or ``weighted=True``):
   maximise the smooth (or wSTL-weighted smooth) robustness of the whole
   formula (2) from :func:`planning.mission.mission_casadi`, which frees the
   task assignment again (the paper's Figure 7). Its Hessian would be dense
   (an outer product of the gradients of thousands of log-sum-exp terms), so it
   runs with a limited-memory (L-BFGS) Hessian, warm-started from stage 1, and
   its result is accepted only if the exact robustness does not drop.

See docs/optimizer.md for why ``robustness_margin`` is checked against the
exact robustness and how the smoothing parameter is used.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from planning.epigraph import (
    EpigraphMargins,
    LinearRows,
    PairRows,
    build_margins,
    robustness_cap,
    separation_distances,
    windows_from_choices,
)
from planning.errors import PlanningError
from planning.ipopt_stage import (
    ACCEL_REGULARISATION,
    ACCEPTED_STATUSES,
    ProgressFn,
    SolverOptions,
    StageBounds,
    StageReport,
    solve_stage,
    vehicle_plans,
)
from planning.mission import evaluate
from planning.plan import VehiclePlan
from planning.plan_checks import Admissibility, admissibility, trajectory_limit_margins
from planning.requirements import (
    RequirementId,
    RequirementKind,
    is_safety_requirement,
    is_task_requirement,
    requirement_kind,
)
from planning.scenario import Scenario
from planning.smooth_stage import optimize_smooth
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory
from planning.transcription import DecisionLayout, FleetTranscription, build_fleet, dynamics_matrix

__all__ = [
    "ACCEPTED_STATUSES",
    "DEFAULT_ITERATION_BUDGET",
    "OptimizerResult",
    "ProgressFn",
    "SeedCheck",
    "SolverOptions",
    "StageReport",
    "check_seed",
    "hover_plan",
    "optimize",
    "optimize_epigraph",
    "stage_verdict",
    "stretch_seed",
]

#: Linear rows the seed satisfies by this much become variable bounds [m].
FAR_MARGIN_M = 3.0
#: Separation rows are built where the pair is closer than Gamma_dis + this [m].
SEPARATION_SCREEN_M = 2.0
#: A sample without a separation row within this of binding triggers a re-solve [m].
SEPARATION_ACTIVE_M = 0.1
#: A stretched seed arrives home this long before the horizon [s].
HOME_RESERVE_S = 0.5
#: At most this time stretch of the seed.
MAX_STRETCH = 2.0
#: How far a refine pass lets each task window move [s].
REFINE_SHIFT_S = 0.5
#: Re-solves allowed when skipped separation samples come close.
MAX_SEPARATION_ROUNDS = 3
#: Every safety row (workspace, obstacles, separation, home) is kept at least this [m] whatever the
#: epigraph variable ``t`` does: safety is a hard constraint, only task rows follow ``t`` below zero.
SAFETY_FLOOR_M = 0.01
#: Default IPOPT iteration budget of :func:`optimize` over its epigraph-family stages (stage 1 and
#: its re-solves: safe geometry, give-up, refine). Stage 1 takes 20 to 40 iterations on the bundled
#: and generated missions; an optional stage starts only while the iterations left cover the last
#: stage's again, and runs with at most that many. Iterations, not seconds: the plan must not
#: depend on the machine's load (docs/optimizer.md, "Deterministic limits").
DEFAULT_ITERATION_BUDGET = 400
#: Rounds of giving up tasks whose rows cannot reach zero (see :func:`optimize`).
MAX_GIVE_UP_ROUNDS = 3
#: A task is given up when its stage-1 bound is negative and within this of the bound ``t`` [m].
GIVE_UP_TOL_M = 1e-2


@dataclass(frozen=True)
class OptimizerResult:
    """The optimized fleet plan and how it was obtained.

    Attributes:
        vehicles: per vehicle, the optimized trajectory and its task windows.
        source: the stage the plan came from: ``"epigraph"``, ``"refine"``,
            ``"smooth"``, ``"weighted"``, or the fallback ``"seed"`` /
            ``"hover_and_return"`` when no stage was accepted.
        seed_admissible: whether the seed itself was admissible.
        seed_reason: ``"admissible"`` or why not (failures with margins).
        skipped: optional stages not started because the iteration budget was spent.
        stages: one report per stage run, in order.
        iterations: IPOPT iterations over all stages.
        status: IPOPT status of the last accepted stage (``fallback:<source>`` if none).
        objective: robustness objective of the last accepted epigraph/refine/smooth stage [m]
            (-inf if none).
        robustness_bound: the epigraph bound of the last accepted epigraph
            stage: a lower bound of its exact robustness [m] (-inf if none).
        requirement_bounds: per requirement, that stage's lower bound of its
            exact robustness [m].
    """

    vehicles: Mapping[str, VehiclePlan]
    source: str
    seed_admissible: bool
    seed_reason: str
    skipped: tuple[str, ...]
    stages: tuple[StageReport, ...]
    iterations: int
    status: str
    objective: float
    robustness_bound: float
    requirement_bounds: Mapping[str, float] = field(default_factory=dict)

    def stage_timings(self) -> dict[str, dict[str, float]]:
        """``{stage: {"build_s", "solve_s"}}`` for the plan's solver info."""
        return {s.name: {"build_s": s.build_s, "solve_s": s.solve_s} for s in self.stages}


def hover_plan(scenario: Scenario) -> dict[str, VehiclePlan]:
    """The safe hover-and-return plan: every vehicle stays at its home at rest for the whole horizon.

    It obeys every vehicle limit and the dynamics exactly, ends at home and,
    for a valid scenario (homes inside the workspace, outside every obstacle
    and apart), satisfies every safety requirement; it does no task. It is
    the plan of last resort when the seed is not admissible and no optimizer
    stage is accepted.
    """
    n = scenario.timing.n_steps
    t = np.arange(n + 1) * scenario.timing.dt_s
    zeros = np.zeros((n + 1, 3))
    out: dict[str, VehiclePlan] = {}
    for veh in scenario.vehicles:
        pos = np.tile(np.asarray(veh.home_enu_m, dtype=float), (n + 1, 1))
        out[veh.name] = VehiclePlan(Trajectory(t, pos, zeros, zeros, np.zeros(n + 1)), ())
    return out


@dataclass(frozen=True)
class SeedCheck:
    """Whether the seed may be flown as it is, and the plan the optimizer falls back to.

    Attributes:
        admissible: the seed obeys the dynamics, every limit, starts at home
            at rest, ends at rest, and satisfies every safety requirement.
        reason: ``"admissible"`` or the failures with their margins.
        fallback: the seed if admissible, else :func:`hover_plan`.
        fallback_name: ``"seed"`` or ``"hover_and_return"``.
    """

    admissible: bool
    reason: str
    fallback: Mapping[str, VehiclePlan]
    fallback_name: str


def check_seed(scenario: Scenario, seed: Mapping[str, VehiclePlan]) -> SeedCheck:
    """Check the seed's admissibility; an inadmissible seed is replaced by the hover-and-return plan."""
    _check_seed(scenario, seed)
    problems: list[str] = []
    for veh in scenario.vehicles:
        tr = seed[veh.name].trajectory
        if np.max(np.abs(tr.position_enu_m[0] - np.asarray(veh.home_enu_m))) > 1e-9:
            problems.append(f"start:{veh.name} not at home")
        if np.max(np.abs(tr.velocity_enu_mps[0])) > 1e-9 or np.max(np.abs(tr.velocity_enu_mps[-1])) > 1e-9:
            problems.append(f"rest:{veh.name} not at rest at the start or end")
    adm = admissibility(scenario, {k: v.trajectory for k, v in seed.items()})
    if not adm.ok:
        problems.insert(0, adm.describe())
    if not problems:
        return SeedCheck(True, "admissible", dict(seed), "seed")
    partial = _partial_seed(scenario, seed)
    if partial is not None:
        plans, hovering = partial
        return SeedCheck(False, "; ".join(problems) + f"; hovering at home: {', '.join(hovering)}", plans,
                         "partial_seed")
    return SeedCheck(False, "; ".join(problems), hover_plan(scenario), "hover_and_return")


def _partial_seed(scenario: Scenario, seed: Mapping[str, VehiclePlan]
                  ) -> tuple[dict[str, VehiclePlan], tuple[str, ...]] | None:
    """The seed for the vehicles whose own seed is admissible and in no conflict, hovering at home for the rest.

    A vehicle hovers when its seed alone breaks a limit, the dynamics or a safety
    requirement, or starts or ends wrong; then, while the fleet breaks separation,
    every vehicle of a pair too close hovers as well (a hovering vehicle is at its home, so
    a route passing over that home makes the passer hover too). Returns the plans and
    the hovering vehicles, or None when no vehicle that keeps its seed does a task.
    """
    hover = hover_plan(scenario)
    hovering: set[str] = set()
    for veh in scenario.vehicles:
        tr = seed[veh.name].trajectory
        # Its own requirements, with everybody else at home (separation is judged below).
        own_fail = admissibility(scenario, {v: tr if v == veh.name else hover[v].trajectory
                                            for v in scenario.vehicle_names}).failures()
        at_home = np.max(np.abs(tr.position_enu_m[0] - np.asarray(veh.home_enu_m))) <= 1e-9
        rest = max(np.max(np.abs(tr.velocity_enu_mps[0])), np.max(np.abs(tr.velocity_enu_mps[-1]))) <= 1e-9
        if any(requirement_kind(k) is not RequirementKind.SEPARATION for k in own_fail) or not (at_home and rest):
            hovering.add(veh.name)
    gap = scenario.safety.min_separation_m
    for _ in range(len(scenario.vehicles)):
        plans = {v: hover[v] if v in hovering else seed[v] for v in scenario.vehicle_names}
        dist = separation_distances({k: v.trajectory.position_enu_m for k, v in plans.items()},
                                    scenario.vehicle_names)
        close = {v for pair, d in dist.items() if d.min() < gap for v in pair} - hovering
        if not close:
            break
        hovering |= close
    if not any(seed[v].tasks for v in scenario.vehicle_names if v not in hovering):
        return None  # nobody left who does a task: that is the hover-and-return plan
    plans = {v: hover[v] if v in hovering else seed[v] for v in scenario.vehicle_names}
    if not admissibility(scenario, {k: v.trajectory for k, v in plans.items()}).ok:
        return None
    return plans, tuple(v for v in scenario.vehicle_names if v in hovering)


#: Plan score: (-number of violated requirements, exact robustness [m]).
Score = tuple[int, float]


def _score(scenario: Scenario, plans: Mapping[str, VehiclePlan]) -> Score:
    """Most requirements satisfied first, then the exact robustness.

    For a satisfiable mission this orders plans by exact robustness. When a
    task cannot be done its (large negative) robustness dominates the exact
    value, so comparing the exact value alone would not prefer a plan that
    additionally does an easy task.
    """
    rob = evaluate(scenario, {k: v.trajectory for k, v in plans.items()})
    return (-len(rob.violated()), rob.exact)


def _better(a: Score, b: Score, strict: bool) -> bool:
    """Whether score ``a`` beats ``b`` (``strict``: by more than 1e-6 m in robustness)."""
    if a[0] != b[0]:
        return a[0] > b[0]
    return a[1] > b[1] + 1e-6 if strict else a[1] >= b[1]


def _describe(score: Score) -> str:
    return f"{-score[0]} violated, exact {score[1]:+.4f} m"


def stage_verdict(scenario: Scenario, plans: Mapping[str, VehiclePlan], status: str) -> tuple[bool, str]:
    """Whether a stage's result may be accepted, and why not.

    Accepted only when IPOPT's status is in :data:`ACCEPTED_STATUSES`, and the
    result satisfies the dynamics within
    :data:`planning.plan_checks.DYNAMICS_TOLERANCE_MPS`, every velocity and
    acceleration limit and every safety requirement
    (:func:`planning.plan_checks.admissibility`).
    """
    if status not in ACCEPTED_STATUSES:
        return False, f"IPOPT status {status}"
    adm: Admissibility = admissibility(scenario, {k: v.trajectory for k, v in plans.items()})
    if not adm.ok:
        return False, adm.describe()
    return True, "accepted"


def stretch_seed(scenario: Scenario, seed: Mapping[str, VehiclePlan], *,
                 reserve_s: float = HOME_RESERVE_S) -> dict[str, VehiclePlan]:
    """The seed slowed down in time so that each vehicle's tour uses the whole horizon.

    A seed that finishes early (its slack spent hovering at home) fixes task
    windows right after the fastest possible arrivals, where the vehicle can
    barely reach the inside of the task region; stage 1 then cannot do better
    than the seed's own dwell margin. Stretching time by ``s >= 1`` (positions
    resampled at ``t / s``, velocities divided by ``s``, accelerations by
    ``s^2``, so the limits still hold) moves every window later by the same
    factor and leaves time to fly into the middle of each task. The vehicle
    is kept to arrive home ``reserve_s`` [s] (default :data:`HOME_RESERVE_S`) before the end.
    """
    horizon = scenario.timing.horizon_s
    out: dict[str, VehiclePlan] = {}
    for veh in scenario.vehicles:
        vp = seed[veh.name]
        tr = vp.trajectory
        home = np.asarray(veh.home_enu_m)
        at_home = np.max(np.abs(tr.position_enu_m - home), axis=1) <= 0.5 * veh.home_radius_m
        stays = np.flip(np.cumprod(np.flip(at_home)).astype(bool))
        k_home = int(np.argmax(stays)) if np.any(stays) else tr.t_s.size - 1
        t_home = float(tr.t_s[k_home])
        factor = (horizon - reserve_s) / t_home if t_home > 0 else 1.0
        if factor <= 1.0 + 1e-6:
            out[veh.name] = vp
            continue
        factor = min(factor, MAX_STRETCH)
        samples = [tr.sample(float(t) / factor) for t in tr.t_s]
        pos = np.array([sm.position_enu_m for sm in samples])
        vel = np.array([sm.velocity_enu_mps for sm in samples]) / factor
        acc = np.array([sm.acceleration_enu_mps2 for sm in samples]) / factor**2
        vel[-1] = 0.0
        windows = tuple(TaskWindow(w.task, w.vehicle, w.start_s * factor, min(horizon, w.end_s * factor))
                        for w in vp.tasks)
        out[veh.name] = VehiclePlan(Trajectory(tr.t_s, pos, vel, acc, tr.yaw_enu_rad), windows)
    return out


def _separated_start(scenario: Scenario, seed: Mapping[str, VehiclePlan]) -> dict[str, VehiclePlan]:
    """Stage 1's start: the stretched seed (:func:`stretch_seed`) unless stretching brings two vehicles
    closer than the separation distance where the seed keeps them apart; then the seed itself.

    Stretching moves each vehicle by its own factor in time, so it can undo the waits that
    :func:`planning.seed.separate_seed` put in; stage 1 fixes the task windows and cannot
    resolve such a crossing itself.
    """
    stretched = stretch_seed(scenario, seed)
    if len(scenario.vehicles) < 2:
        return stretched
    gap = scenario.safety.min_separation_m

    def closest(plans: Mapping[str, VehiclePlan]) -> float:
        dist = separation_distances({k: v.trajectory.position_enu_m for k, v in plans.items()},
                                    scenario.vehicle_names)
        return float(min(d.min() for d in dist.values()))

    if closest(stretched) < gap <= closest(seed):
        return dict(seed)
    return stretched


def _widened(windows: tuple[TaskWindow, ...], shift_s: float, horizon_s: float) -> tuple[TaskWindow, ...]:
    return tuple(TaskWindow(w.task, w.vehicle, max(0.0, w.start_s - shift_s), min(horizon_s, w.end_s + shift_s))
                 for w in windows)


def _check_seed(scenario: Scenario, seed: Mapping[str, VehiclePlan]) -> None:
    n = scenario.timing.n_steps
    for name in scenario.vehicle_names:
        if name not in seed:
            raise PlanningError(f"seed: no trajectory for vehicle {name!r}")
        k = seed[name].trajectory.t_s.shape[0]
        if k != n + 1:
            raise PlanningError(
                f"seed: vehicle {name!r} has {k} samples, expected {n + 1} (dt {scenario.timing.dt_s} s "
                f"from 0 to {scenario.timing.horizon_s} s)")


def _linear_to_bounds(lin: LinearRows, x0: np.ndarray, lbx: np.ndarray, ubx: np.ndarray,
                      cap: float) -> np.ndarray:
    """Turn the rows the seed satisfies by :data:`FAR_MARGIN_M` into variable bounds at ``cap``.

    Such a row ``sign * x_i + const >= t`` becomes ``sign * x_i + const >= cap``,
    a bound IPOPT handles without a constraint row. Since ``t <= cap`` (the
    robustness cap), the row still holds for every feasible point, so ``t``
    stays a certified lower bound. This removes most workspace and obstacle
    rows: each removed row is one slack and one Jacobian row less in every
    KKT factorisation, which is where the solve time goes.
    Bounds are only tightened (``lbx``/``ubx`` updated in place); returns the
    mask of the rows that must stay rows.
    """
    m0 = lin.values(x0)
    fixed = lbx[lin.index] == ubx[lin.index]
    far = (m0 >= FAR_MARGIN_M) & ~fixed
    keep = ~far
    lo_new = np.where(far & (lin.sign > 0), cap - lin.const, -np.inf)
    hi_new = np.where(far & (lin.sign < 0), lin.const - cap, np.inf)
    lb = lbx.copy()
    ub = ubx.copy()
    np.maximum.at(lb, lin.index, lo_new)
    np.minimum.at(ub, lin.index, hi_new)
    clash = lb > ub - 1e-6
    if np.any(clash):
        # Two far rows squeeze one variable (rare: narrow gaps); keep them as rows.
        back = far & clash[lin.index]
        keep |= back
        lo_new[back] = -np.inf
        hi_new[back] = np.inf
        lb = lbx.copy()
        ub = ubx.copy()
        np.maximum.at(lb, lin.index, lo_new)
        np.minimum.at(ub, lin.index, hi_new)
    lbx[:] = lb
    ubx[:] = ub
    return keep


def _separation_selection(scenario: Scenario, positions: Mapping[str, np.ndarray],
                          previous: Mapping[tuple[str, str], np.ndarray] | None = None
                          ) -> dict[tuple[str, str], np.ndarray]:
    """Samples whose separation row is built: those closer than Gamma_dis + :data:`SEPARATION_SCREEN_M`."""
    dist = separation_distances(positions, scenario.vehicle_names)
    out: dict[tuple[str, str], np.ndarray] = {}
    for pair, d in dist.items():
        ks = np.nonzero(d < scenario.safety.min_separation_m + SEPARATION_SCREEN_M)[0]
        if previous is not None:
            ks = np.union1d(ks, previous[pair])
        out[pair] = ks.astype(int)
    return out


def _pair_matrix(pairs: Sequence[PairRows], nx: int, t_index: int | None) -> tuple[ca.DM, np.ndarray]:
    """The linearised separation rows as a sparse matrix (and constants): ``A x + b``, minus the epigraph
    variable ``x[t_index]`` unless ``t_index`` is None."""
    m = sum(p.const.size for p in pairs)
    if m == 0:
        return ca.DM(0, nx), np.zeros(0)
    rows, cols, vals = [], [], []
    r0 = 0
    for p in pairs:
        r = r0 + np.repeat(np.arange(p.const.size), 3)
        rows += [r, r]
        cols += [p.index_a.reshape(-1), p.index_b.reshape(-1)]
        vals += [p.normal.reshape(-1), -p.normal.reshape(-1)]
        if t_index is not None:
            rows.append(r0 + np.arange(p.const.size))
            cols.append(np.full(p.const.size, t_index))
            vals.append(-np.ones(p.const.size))
        r0 += p.const.size
    mat = ca.DM.triplet(np.concatenate(rows).tolist(), np.concatenate(cols).tolist(),
                        np.concatenate(vals).tolist(), m, nx)
    return mat, np.concatenate([p.const for p in pairs])


def _epigraph_nlp(fleet: FleetTranscription, nl_fn: ca.Function, nl_safety: np.ndarray, idx: np.ndarray,
                  sign: np.ndarray, const: np.ndarray, pairs: Sequence[PairRows], dt: float
                  ) -> tuple[dict[str, ca.MX], int, int, int]:
    """The stage-1 NLP with every linear part as a constant sparse matrix.

    Why: the dynamics, the single-variable margin rows and the linearised
    separation rows are affine, so we hand them to CasADi as ``A @ x + b``
    with a numeric sparse ``A`` (an MX matrix product): their Jacobian is
    ``A`` itself and they add nothing to the Hessian, so ``nlpsol``
    differentiates only the small SX function of the nonlinear rows (the
    blade band). The layout's extra variable 0 is the epigraph variable ``t``. The
    safety rows get a second copy without ``t``, bounded below by
    :data:`SAFETY_FLOOR_M` (separation here, nonlinear safety rows via
    ``nl_safety``; the single-variable safety rows get that floor as variable
    bounds instead, see :func:`_safety_floor_bounds`).
    Returns the NLP and the numbers of dynamics rows, ``margin - t`` rows and
    floored safety rows, in that order in ``g``.
    """
    layout = fleet.layout
    nx = layout.size
    t_i = layout.extra_index(0)
    x = ca.MX.sym("x", nx)
    a_dyn = dynamics_matrix(fleet)
    n_lin = int(idx.size)
    rows = np.concatenate([np.arange(n_lin), np.arange(n_lin)])
    cols = np.concatenate([idx, np.full(n_lin, t_i)])
    vals = np.concatenate([sign, -np.ones(n_lin)])
    a_lin = ca.DM.triplet(rows.tolist(), cols.tolist(), vals.tolist(), n_lin, nx)
    a_pair_t, b_pair = _pair_matrix(pairs, nx, t_i)
    a_pair, _ = _pair_matrix(pairs, nx, None)
    energy = ca.sumsqr(x[layout.all_accelerations().tolist()]) * dt
    n_nl = int(nl_fn.numel_out(0))
    nl = nl_fn(x)
    safety_rows = np.nonzero(nl_safety)[0]
    floored = nl[safety_rows.tolist()] if safety_rows.size else ca.MX(0, 1)
    n_pair = int(b_pair.size)
    g = ca.vertcat(ca.mtimes(a_dyn, x), ca.mtimes(a_lin, x) + ca.DM(const), ca.mtimes(a_pair_t, x) + ca.DM(b_pair),
                   nl - x[t_i], ca.mtimes(a_pair, x) + ca.DM(b_pair), floored)
    return ({"x": x, "f": -x[t_i] + ACCEL_REGULARISATION * energy, "g": g},
            int(a_dyn.shape[0]), n_lin + n_pair + n_nl, n_pair + int(safety_rows.size))


def _safety_floor_bounds(lin: LinearRows, lbx: np.ndarray, ubx: np.ndarray) -> None:
    """Bound the variables of a safety requirement's linear rows so that each row is >= :data:`SAFETY_FLOOR_M`.

    ``sign * x_i + const >= floor`` is a bound on ``x_i``; it holds whatever
    ``t`` does, so safety is never traded for a task. Variables fixed by the
    transcription (the start at home) are left as they are.
    """
    free = lbx[lin.index] < ubx[lin.index]
    lo_new = np.where(free & (lin.sign > 0), SAFETY_FLOOR_M - lin.const, -np.inf)
    hi_new = np.where(free & (lin.sign < 0), lin.const - SAFETY_FLOOR_M, np.inf)
    np.maximum.at(lbx, lin.index, lo_new)
    np.minimum.at(ubx, lin.index, hi_new)


def _skipped_separation_binds(scenario: Scenario, positions: Mapping[str, np.ndarray],
                               selection: Mapping[tuple[str, str], np.ndarray], t_safety: float) -> bool:
    """Whether a sample without a separation row has a margin below ``t_safety + SEPARATION_ACTIVE_M``.

    Only then can a row there change the solution; otherwise the reported
    bound (computed over every sample anyway) stays valid without a re-solve.
    """
    dist = separation_distances(positions, scenario.vehicle_names)
    for pair, d in dist.items():
        skipped = np.ones(d.size, dtype=bool)
        skipped[selection[pair]] = False
        if np.any(skipped & (d - scenario.safety.min_separation_m < t_safety + SEPARATION_ACTIVE_M)):
            return True
    return False


@dataclass(frozen=True, eq=False)
class _EpigraphProblem:
    """One stage-1 NLP: transcription, margins, the nonlinear rows' function, the NLP and its bounds."""

    fleet: FleetTranscription
    margins: EpigraphMargins
    nl_fn: ca.Function
    nlp: dict[str, ca.MX]
    bounds: StageBounds


def _build_epigraph(scenario: Scenario, seed: Mapping[str, VehiclePlan],
                    selection: Mapping[tuple[str, str], np.ndarray],
                    geometry_seed: Mapping[str, VehiclePlan] | None, x_start: np.ndarray | None) -> _EpigraphProblem:
    """The stage-1 NLP for ``seed``'s choices, started at ``x_start`` (default: the seed itself).

    The far linear rows become bounds (:func:`_linear_to_bounds`), the safety
    rows get their floor, and ``t`` starts at the start point's own bound so
    that every margin row holds there.
    """
    fleet = build_fleet(scenario.vehicles, scenario.timing.n_steps, scenario.timing.dt_s, n_extra=1)
    t_i = fleet.layout.extra_index(0)
    cap = robustness_cap(scenario)
    margins = build_margins(scenario, fleet, seed, selection, geometry_seed)
    lbx, ubx = fleet.lbx.copy(), fleet.ubx.copy()
    ubx[t_i] = cap
    x0 = fleet.pack([0.0], {k: v.trajectory for k, v in seed.items()}) if x_start is None else x_start.copy()
    kept: list[LinearRows] = []
    for lin in margins.linear:
        keep = _linear_to_bounds(lin, x0, lbx, ubx, cap)
        if is_safety_requirement(lin.requirement):
            _safety_floor_bounds(lin, lbx, ubx)
        kept.append(LinearRows(lin.requirement, lin.index[keep], lin.sign[keep], lin.const[keep]))
    x0 = np.clip(x0, lbx, ubx)
    nl_rows = ca.vertcat(*[m.rows for m in margins.nonlinear]) if margins.nonlinear else ca.SX(0, 1)
    nl_safety = (np.concatenate([np.full(int(m.rows.numel()), is_safety_requirement(m.requirement))
                                 for m in margins.nonlinear]) if margins.nonlinear else np.zeros(0, bool))
    nl_fn = ca.Function("nonlinear_margins", [fleet.x], [nl_rows])
    nlp, n_dyn, n_rows, n_floor = _epigraph_nlp(fleet, nl_fn, nl_safety, np.concatenate([k.index for k in kept]),
                                                np.concatenate([k.sign for k in kept]),
                                                np.concatenate([k.const for k in kept]), margins.pairs, fleet.dt_s)
    lbg = np.concatenate([np.zeros(n_dyn + n_rows), np.full(n_floor, SAFETY_FLOOR_M)])
    ubg = np.concatenate([np.zeros(n_dyn), np.full(n_rows + n_floor, np.inf)])
    start_vals = ([lin.values(x0) for lin in margins.linear] + [p.values(x0) for p in margins.pairs]
                  + [np.asarray(nl_fn(x0)).ravel()])
    x0[t_i] = min(cap, float(np.min(np.concatenate(start_vals))))
    return _EpigraphProblem(fleet, margins, nl_fn, nlp, StageBounds(x0, lbx, ubx, lbg, ubg))


def _requirement_bounds(scenario: Scenario, problem: _EpigraphProblem, x: np.ndarray,
                        positions: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Per requirement, the smallest of its rows at ``x``: a lower bound of its exact robustness [m].

    Separation is measured exactly over every pair and sample (also the
    samples without rows), so it needs no row to be certified.
    """
    values: dict[str, list[np.ndarray]] = {}
    for lin in problem.margins.linear:
        values.setdefault(lin.requirement, []).append(lin.values(x))
    nl_vals = np.asarray(problem.nl_fn(x)).ravel()
    i = 0
    for m in problem.margins.nonlinear:
        k = int(m.rows.numel())
        values.setdefault(m.requirement, []).append(nl_vals[i:i + k])
        i += k
    bounds = {name: float(np.min(np.concatenate(v))) for name, v in values.items() if sum(a.size for a in v)}
    if len(scenario.vehicles) > 1:
        dist = separation_distances(positions, scenario.vehicle_names)
        bounds[str(RequirementId.separation())] = float(min(d.min() for d in dist.values())) - scenario.safety.min_separation_m
    return bounds


def _epigraph_t(x: np.ndarray, _f: float) -> float:
    """The epigraph variable ``t`` of a stage-1 iterate (the layout's extra variable 0) [m]."""
    return float(x[DecisionLayout(0, (), 1).extra_index(0)])


def optimize_epigraph(scenario: Scenario, seed: Mapping[str, VehiclePlan], *,
                      options: SolverOptions | None = None, progress: ProgressFn | None = None,
                      geometry_seed: Mapping[str, VehiclePlan] | None = None,
                      timer: Callable[[], float] = time.perf_counter,
                      ) -> tuple[dict[str, VehiclePlan], StageReport, dict[str, float], np.ndarray,
                                 FleetTranscription]:
    """Stage 1: maximise the epigraph bound ``t`` with the seed's choices fixed.

    Separation rows are built lazily: only for samples where the seed's pair
    distance is within :data:`SEPARATION_SCREEN_M` of the threshold. After the
    solve every pair and sample is checked; if a skipped sample came closer
    than ``t`` allows, its rows are added and the problem is re-solved warm
    (rarely needed; at most :data:`MAX_SEPARATION_ROUNDS` solves, each within
    ``options.max_iter`` iterations). ``geometry_seed`` fixes the obstacle faces and
    separation directions instead of ``seed`` (see
    :func:`planning.epigraph.build_margins`). ``timer`` [s] times the report only.
    Returns the vehicle plans, the stage report, the
    per-requirement lower bounds, the solution vector and the transcription.
    """
    _check_seed(scenario, seed)
    opts = options or SolverOptions()
    selection = _separation_selection(scenario, {k: v.trajectory.position_enu_m for k, v in seed.items()})
    x_start: np.ndarray | None = None
    build_total = solve_total = 0.0
    iterations = 0
    for _round in range(MAX_SEPARATION_ROUNDS):
        t0 = timer()
        problem = _build_epigraph(scenario, seed, selection, geometry_seed, x_start)
        build_total += timer() - t0
        sol = solve_stage("epigraph", problem.nlp, problem.bounds, opts, progress, _epigraph_t, timer)
        build_total += sol.build_s
        solve_total += sol.solve_s
        iterations += sol.iterations
        x = sol.x
        positions = {name: problem.fleet.layout.unpack(x, name)[0] for name in scenario.vehicle_names}
        if not _skipped_separation_binds(scenario, positions, selection, max(_epigraph_t(x, 0.0), SAFETY_FLOOR_M)):
            break
        # A sample without a row came close enough to bind: add rows and re-solve from here.
        selection = _separation_selection(scenario, positions, selection)
        x_start = x
    bounds = _requirement_bounds(scenario, problem, x, positions)
    t_bound = float(min(bounds.values()))
    dt = scenario.timing.dt_s
    windows = {v: windows_from_choices(problem.margins.tasks, v, dt) for v in scenario.vehicle_names}
    plans = vehicle_plans(scenario, problem.fleet, x, windows)
    report = StageReport("epigraph", build_total, solve_total, iterations, sol.status, t_bound, True)
    if progress is not None:
        progress("optimize:epigraph", {"done": True, "objective": t_bound, "iterations": report.iterations,
                                       "status": report.status})
    return plans, report, bounds, x, problem.fleet


def _renamed(progress: ProgressFn | None, name: str) -> ProgressFn | None:
    """``progress`` with the epigraph stage's lines named ``optimize:<name>`` (a re-solve of stage 1)."""
    if progress is None:
        return None
    inner = progress
    return lambda stage, info: inner(f"optimize:{name}" if stage == "optimize:epigraph" else stage, info)


class _Keeper:
    """The best plan so far and every stage's verdict: one stage is kept only if accepted and better.

    Holds what :func:`optimize` reports: the plans, their source, the stage
    reports, the iteration budget left for optional stages, and the figures of
    the last accepted stage.
    """

    def __init__(self, scenario: Scenario, seed_check: SeedCheck, options: SolverOptions,
                 iteration_budget: int, progress: ProgressFn | None) -> None:
        self.scenario = scenario
        self.progress = progress
        self.options = options
        self.iterations_left = iteration_budget
        self.plans: dict[str, VehiclePlan] = dict(seed_check.fallback)
        self.best = _score(scenario, self.plans)
        self.source = seed_check.fallback_name
        self.status = f"fallback:{seed_check.fallback_name}"
        self.objective = -math.inf
        self.bound = -math.inf
        self.bounds: dict[str, float] = {}
        self.stages: list[StageReport] = []
        self.skipped: list[str] = []

    def consider(self, name: str, plans: dict[str, VehiclePlan], report: StageReport, *, strict: bool,
                 bounds: dict[str, float] | None = None) -> bool:
        """Judge one stage's result; keep it when accepted and better than the best so far.

        ``bounds`` (epigraph-family stages) are its per-requirement lower bounds; its
        objective then also becomes the reported robustness bound.
        """
        ok, why = stage_verdict(self.scenario, plans, report.status)
        score = _score(self.scenario, plans) if ok else None
        # Never hand back less than we hold: IPOPT stops ~tol short of a bound the
        # fallback (an admissible seed) may already touch.
        better = score is not None and _better(score, self.best, strict)
        if score is not None and not better:
            why = f"not better: {_describe(score)} vs {_describe(self.best)}"
        self.stages.append(dataclasses.replace(report, name=name, accepted=better, note=why))
        if bounds is not None:
            self.iterations_left -= report.iterations
        if self.progress is not None:
            self.progress(f"optimize:{name}", {"accepted": better, "verdict": why})
        if better and score is not None:
            self.plans, self.best, self.source = plans, score, name
            self.status, self.objective = report.status, report.objective
            if bounds is not None:
                self.bound, self.bounds = report.objective, bounds
        return better

    def options_for(self, name: str, last: StageReport) -> SolverOptions | None:
        """Options of optional stage ``name`` within the iteration budget, or None (skipped, reported).

        It starts only while the iterations left are at least ``last``'s, and may use all of them.
        """
        left = self.iterations_left
        if left < max(1, last.iterations):
            self.skipped.append(name)
            if self.progress is not None:
                self.progress(f"optimize:{name}", {"skipped": True, "iterations_left": left,
                                                   "last_stage_iterations": last.iterations})
            return None
        return dataclasses.replace(self.options, max_iter=min(self.options.max_iter, left))

    def result(self, seed_check: SeedCheck) -> OptimizerResult:
        """What :func:`optimize` returns."""
        return OptimizerResult(vehicles=self.plans, source=self.source, seed_admissible=seed_check.admissible,
                               seed_reason=seed_check.reason, skipped=tuple(self.skipped), stages=tuple(self.stages),
                               iterations=sum(s.iterations for s in self.stages), status=self.status,
                               objective=self.objective, robustness_bound=self.bound,
                               requirement_bounds=self.bounds)


def _safe_geometry_stage(keeper: _Keeper, seed: Mapping[str, VehiclePlan], start: Mapping[str, VehiclePlan],
                         last: StageReport, timer: Callable[[], float]
                         ) -> tuple[Mapping[str, VehiclePlan], StageReport, dict[str, float]] | None:
    """Stage 1 again with the faces and directions fixed from a realizable geometry.

    Returns that geometry with the stage's report and bounds, or None when the budget is spent.

    The faces and directions of a seed the vehicles cannot fly may be out of reach
    (IPOPT: infeasible). Fix them, for each vehicle whose seed breaks its limits, from
    hovering at home instead (which satisfies them), keeping the seed's task windows.
    """
    scenario = keeper.scenario
    opts = keeper.options_for("safe_geometry", last)
    if opts is None:
        return None
    hover = hover_plan(scenario)
    geometry = {v: seed[v] if not trajectory_limit_margins(scenario, {v: seed[v].trajectory}).limits_violated()
                else hover[v] for v in scenario.vehicle_names}
    plans, report, bounds, _x, _fleet = optimize_epigraph(scenario, start, options=opts, geometry_seed=geometry,
                                                          progress=_renamed(keeper.progress, "safe_geometry"),
                                                          timer=timer)
    keeper.consider("safe_geometry", plans, report, strict=False, bounds=bounds)
    return geometry, report, bounds


def _give_up_stages(keeper: _Keeper, seed: Mapping[str, VehiclePlan], report: StageReport,
                    bounds: Mapping[str, float], geometry: Mapping[str, VehiclePlan] | None,
                    timer: Callable[[], float]) -> None:
    """Give up the tasks that hold ``t`` below zero and re-solve, so that the tasks that can be done are.

    A task the fixed choices cannot satisfy caps ``t`` below zero, and every other task then
    only needs ``margin >= t``; given-up tasks stay violated and named.
    """
    scenario = keeper.scenario
    given_up: frozenset[str] = frozenset()
    for _ in range(MAX_GIVE_UP_ROUNDS):
        # The tasks that hold t down (bound within GIVE_UP_TOL_M of it), if it is below zero.
        t_now = min(bounds.values(), default=0.0)
        failing = frozenset(k for k, v in bounds.items()
                            if is_task_requirement(k) and v < 0.0 and v <= t_now + GIVE_UP_TOL_M) - given_up
        if not failing or report.status not in ACCEPTED_STATUSES:
            return
        opts = keeper.options_for("give_up", report)
        if opts is None:
            return
        given_up |= failing
        kept = {k: VehiclePlan(v.trajectory, tuple(w for w in v.tasks if w.task not in given_up))
                for k, v in seed.items()}
        plans, report, bounds, _x, _fleet = optimize_epigraph(scenario, _separated_start(scenario, kept),
                                                              options=opts, geometry_seed=geometry,
                                                              progress=_renamed(keeper.progress, "give_up"),
                                                              timer=timer)
        keeper.consider("give_up", plans, report, strict=True, bounds=bounds)


def _refine_stages(keeper: _Keeper, passes: int, timer: Callable[[], float]) -> None:
    """Re-fix the choices on the best trajectory so far and re-solve, while that improves.

    Each task window is free to move by :data:`REFINE_SHIFT_S` and the obstacle faces are
    re-chosen: the seed's timing no longer caps stage 1 (for a seed that fills the horizon
    with minimal dwells this is where most of the gain comes from).
    """
    scenario = keeper.scenario
    for _ in range(passes):
        if keeper.source == "hover_and_return":
            return  # no task windows to re-fix
        opts = keeper.options_for("refine", keeper.stages[-1])
        if opts is None:
            return
        widened = {k: VehiclePlan(v.trajectory, _widened(v.tasks, REFINE_SHIFT_S, scenario.timing.horizon_s))
                   for k, v in keeper.plans.items()}
        plans, report, bounds, _x, _fleet = optimize_epigraph(scenario, stretch_seed(scenario, widened),
                                                              options=opts, timer=timer,
                                                              progress=_renamed(keeper.progress, "refine"))
        if not keeper.consider("refine", plans, report, strict=True, bounds=bounds):
            return


def optimize(scenario: Scenario, seed: Mapping[str, VehiclePlan], *, weighted: bool = False,
             full_smooth: bool = False, progress: ProgressFn | None = None,
             options: SolverOptions | None = None, refine_passes: int = 1,
             iteration_budget: int = DEFAULT_ITERATION_BUDGET,
             timer: Callable[[], float] = time.perf_counter) -> OptimizerResult:
    """Optimize the seed into a fleet plan maximising the robustness of formula (2).

    Stage 1 (:func:`optimize_epigraph`) from the separated, stretched seed; if it
    failed on an inadmissible seed, once more with a realizable geometry; then
    give-up re-solves (tasks that cannot be done), refine passes, and the
    optional smooth / weighted stage. Every stage is judged by
    :func:`stage_verdict` and kept only if better than the best so far.

    Args:
        scenario: the mission.
        seed: per vehicle, the seed trajectory (sampled on the scenario's dt
            from 0 to the horizon) with its task windows.
        weighted: run the wSTL-weighted smooth stage (section 4.4) after the
            epigraph stage, with the weights of ``scenario.weights``.
        full_smooth: run the unweighted full smooth stage after the epigraph stage.
        progress: ``progress(stage, info)`` called per IPOPT iteration and stage.
        options: IPOPT settings of the epigraph-family stages.
        refine_passes: epigraph re-solves with the choices re-fixed on the
            previous result (stops at the first that does not improve).
        iteration_budget: IPOPT iterations for the epigraph-family stages
            together; an optional stage (safe geometry, give-up, refine) starts
            only while at least the last stage's iterations are left, with at
            most the iterations left. A skipped stage is reported (progress
            line and ``skipped``). Deterministic: no stage depends on time.
        timer: monotonic time source [s] used only to report stage timings.

    Raises:
        PlanningError: the seed does not cover every vehicle on the scenario grid.
    """
    seed_check = check_seed(scenario, seed)
    if progress is not None:
        progress("optimize:seed", {"admissible": seed_check.admissible, "fallback": seed_check.fallback_name,
                                   "reason": seed_check.reason})
    keeper = _Keeper(scenario, seed_check, options or SolverOptions(), iteration_budget, progress)
    start = _separated_start(scenario, seed)
    e_plans, e_report, e_bounds, _x, _fleet = optimize_epigraph(scenario, start, options=keeper.options,
                                                                progress=progress, timer=timer)
    keeper.consider("epigraph", e_plans, e_report, strict=False, bounds=e_bounds)
    geometry: Mapping[str, VehiclePlan] | None = None
    if not keeper.stages[-1].accepted and not seed_check.admissible and e_report.status not in ACCEPTED_STATUSES:
        safe = _safe_geometry_stage(keeper, seed, start, e_report, timer)
        if safe is not None:
            geometry, e_report, e_bounds = safe
    _give_up_stages(keeper, seed, e_report, e_bounds, geometry, timer)
    # The smooth stage starts where stage 1 started (the separated, stretched seed) when the seed is
    # admissible, else from stage 1's plan; never from an optimised epigraph plan, where the weighted
    # objective is nearly stationary (wind turbine: 5-6 iterations, exact -0.003 m, refused); from the
    # seed it frees visits and windows (+0.424 m against +0.392 m, docs/optimizer.md).
    warm = start if seed_check.admissible else keeper.plans
    _refine_stages(keeper, refine_passes, timer)
    if weighted or full_smooth:
        smooth_plans, smooth_report = optimize_smooth(scenario, warm, weighted=weighted, progress=progress,
                                                      timer=timer)
        keeper.consider(smooth_report.name, smooth_plans, smooth_report, strict=False)
    return keeper.result(seed_check)
