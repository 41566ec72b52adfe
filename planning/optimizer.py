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
from typing import Any

import casadi as ca
import numpy as np

from planning.epigraph import (
    LinearRows,
    build_margins,
    robustness_cap,
    separation_distances,
    windows_from_choices,
)
from planning.errors import PlanningError
from planning.headings import plan_headings
from planning.mission import evaluate
from planning.plan import VehiclePlan
from planning.scenario import Scenario
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory
from planning.transcription import FleetTranscription, build_fleet, dynamics_defect, dynamics_matrix

#: progress(stage, info): stage names "optimize:epigraph", "optimize:smooth", "optimize:weighted".
ProgressFn = Callable[[str, dict[str, Any]], None]

#: Weight of the acceleration-energy regulariser relative to the robustness.
#: Small enough to cost < 1e-3 m of robustness, large enough to make the
#: max-min problem strictly convex in the samples that no active constraint
#: pins down, which IPOPT rewards with fewer iterations and smooth flight.
ACCEL_REGULARISATION = 1e-4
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


@dataclass(frozen=True)
class SolverOptions:
    """IPOPT settings of one stage.

    Attributes:
        tol: IPOPT convergence tolerance (scaled NLP error).
        max_iter: iteration limit.
        max_wall_time_s: wall-time limit [s] of the IPOPT run.
        limited_memory: use an L-BFGS Hessian instead of the exact one.
    """

    tol: float = 1e-4
    max_iter: int = 200
    max_wall_time_s: float = 20.0
    limited_memory: bool = False

    def ipopt(self) -> dict[str, Any]:
        """The nlpsol option dict."""
        opts: dict[str, Any] = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            # Adaptive barrier updates take far fewer iterations on max-min
            # problems whose active set changes, than the monotone default.
            "ipopt.mu_strategy": "adaptive",
            "ipopt.tol": self.tol,
            "ipopt.acceptable_tol": 10 * self.tol,
            "ipopt.max_iter": self.max_iter,
            "ipopt.max_wall_time": self.max_wall_time_s,
        }
        if self.limited_memory:
            opts["ipopt.hessian_approximation"] = "limited-memory"
            opts["ipopt.limited_memory_max_history"] = 20
        return opts


@dataclass(frozen=True)
class StageReport:
    """What one optimizer stage did.

    Attributes:
        name: "epigraph", "smooth" or "weighted".
        build_s: time to build the CasADi problem and the IPOPT solver [s].
        solve_s: IPOPT wall time [s].
        iterations: IPOPT iterations.
        status: IPOPT return status, e.g. "Solve_Succeeded".
        objective: the stage's robustness objective at its solution: the
            epigraph bound ``t``, or the smooth / weighted robustness [m].
        accepted: whether the stage's trajectory was kept.
    """

    name: str
    build_s: float
    solve_s: float
    iterations: int
    status: str
    objective: float
    accepted: bool


@dataclass(frozen=True)
class OptimizerResult:
    """The optimized fleet plan and how it was obtained.

    Attributes:
        vehicles: per vehicle, the optimized trajectory and its task windows.
        stages: one report per stage run, in order.
        iterations: IPOPT iterations over all stages.
        status: IPOPT status of the last accepted stage.
        objective: robustness objective of the last accepted stage [m].
        robustness_bound: the epigraph bound: a lower bound of the exact
            robustness of the stage-1 trajectory [m].
        requirement_bounds: per requirement, the stage-1 lower bound of its
            exact robustness [m].
    """

    vehicles: Mapping[str, VehiclePlan]
    stages: tuple[StageReport, ...]
    iterations: int
    status: str
    objective: float
    robustness_bound: float
    requirement_bounds: Mapping[str, float] = field(default_factory=dict)

    def stage_timings(self) -> dict[str, dict[str, float]]:
        """``{stage: {"build_s", "solve_s"}}`` for the plan's solver info."""
        return {s.name: {"build_s": s.build_s, "solve_s": s.solve_s} for s in self.stages}


class _IterationReporter(ca.Callback):  # type: ignore[misc]
    """IPOPT iteration callback forwarding (iteration, epigraph t) to ``progress``.

    It receives the primal iterate, which is cheap to copy (a few thousand
    doubles) compared with one IPOPT iteration.
    """

    def __init__(self, name: str, nx: int, ng: int, stage: str, progress: ProgressFn,
                 objective_of: Callable[[np.ndarray, float], float]) -> None:
        ca.Callback.__init__(self)
        self._nx, self._ng = nx, ng
        self._stage = stage
        self._progress = progress
        self._objective_of = objective_of
        self._iteration = 0
        self.best = -math.inf
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return int(ca.nlpsol_n_out())

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return str(ca.nlpsol_out(i))

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n = ca.nlpsol_out(i)
        if n in ("f",):
            return ca.Sparsity.scalar()
        if n in ("x", "lam_x"):
            return ca.Sparsity.dense(self._nx)
        if n in ("g", "lam_g"):
            return ca.Sparsity.dense(self._ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg: Sequence[ca.DM]) -> list[Any]:
        x = np.asarray(arg[0]).ravel()
        f = float(arg[1])
        value = self._objective_of(x, f)
        self.best = max(self.best, value)
        self._progress(self._stage, {"iteration": self._iteration, "objective": value, "best": self.best})
        self._iteration += 1
        return [0]


def _solve(name: str, nlp: dict[str, Any], x0: np.ndarray, lbx: np.ndarray, ubx: np.ndarray,
           lbg: np.ndarray, ubg: np.ndarray, options: SolverOptions, progress: ProgressFn | None,
           objective_of: Callable[[np.ndarray, float], float],
           timer: Callable[[], float]) -> tuple[np.ndarray, dict[str, Any], float, float]:
    t_build = timer()
    opts = options.ipopt()
    reporter = None
    if progress is not None:
        reporter = _IterationReporter(f"{name}_cb", int(nlp["x"].numel()), int(nlp["g"].numel()),
                                      f"optimize:{name}", progress, objective_of)
        opts["iteration_callback"] = reporter
    solver = ca.nlpsol(name, "ipopt", nlp, opts)
    build_s = timer() - t_build
    t_solve = timer()
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    solve_s = timer() - t_solve
    stats = dict(solver.stats())
    return np.asarray(sol["x"]).ravel(), stats, build_s, solve_s


def _vehicle_plans(scenario: Scenario, fleet: FleetTranscription, x: np.ndarray,
                   windows: Mapping[str, tuple[Any, ...]]) -> dict[str, VehiclePlan]:
    t = np.arange(fleet.n_steps + 1) * fleet.dt_s
    out: dict[str, VehiclePlan] = {}
    for vv in fleet.vehicles:
        pos, vel, acc = fleet.unpack(x, vv.name)
        yaw = plan_headings(scenario, vv.name, pos, vel, windows[vv.name])
        out[vv.name] = VehiclePlan(Trajectory(t, pos, vel, acc, yaw), tuple(windows[vv.name]))
    return out


def _seed_is_admissible(scenario: Scenario, seed: Mapping[str, VehiclePlan]) -> bool:
    """Whether the seed itself obeys the dynamics, each vehicle's limits, the start and the final rest."""
    dt = scenario.timing.dt_s
    for veh in scenario.vehicles:
        tr = seed[veh.name].trajectory
        a = tr.acceleration_enu_mps2[:-1]
        if (dynamics_defect(tr.position_enu_m, tr.velocity_enu_mps, tr.acceleration_enu_mps2, dt) > 1e-6
                or np.any(np.abs(tr.velocity_enu_mps) > np.asarray(veh.max_velocity_mps) + 1e-9)
                or np.any(np.abs(a) > np.asarray(veh.max_acceleration_mps2) + 1e-9)
                or np.max(np.abs(tr.position_enu_m[0] - np.asarray(veh.home_enu_m))) > 1e-9
                or np.max(np.abs(tr.velocity_enu_mps[0])) > 1e-9
                or np.max(np.abs(tr.velocity_enu_mps[-1])) > 1e-9):
            return False
    return True


def stretch_seed(scenario: Scenario, seed: Mapping[str, VehiclePlan]) -> dict[str, VehiclePlan]:
    """The seed slowed down in time so that each vehicle's tour uses the whole horizon.

    A seed that finishes early (its slack spent hovering at home) fixes task
    windows right after the fastest possible arrivals, where the vehicle can
    barely reach the inside of the task region; stage 1 then cannot do better
    than the seed's own dwell margin. Stretching time by ``s >= 1`` (positions
    resampled at ``t / s``, velocities divided by ``s``, accelerations by
    ``s^2``, so the limits still hold) moves every window later by the same
    factor and leaves time to fly into the middle of each task. The vehicle
    is kept to arrive home :data:`HOME_RESERVE_S` before the end.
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
        factor = (horizon - HOME_RESERVE_S) / t_home if t_home > 0 else 1.0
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


def _epigraph_nlp(fleet: FleetTranscription, nl_fn: ca.Function, idx: np.ndarray, sign: np.ndarray,
                  const: np.ndarray, dt: float) -> tuple[dict[str, ca.MX], int, int]:
    """The stage-1 NLP with every linear part as a constant sparse matrix.

    Why: the dynamics and the single-variable margin rows are affine, so we
    hand them to CasADi as ``A @ x + b`` with a numeric sparse ``A`` (an MX
    matrix product): their Jacobian is ``A`` itself and they add nothing to
    the Hessian, so ``nlpsol`` differentiates only the small SX function of
    the nonlinear rows (separation, blade band). That removes most of the
    build time compared with differentiating thousands of scalar SX rows.
    Decision variable 0 is the epigraph variable ``t``.
    """
    nx = int(fleet.x.numel())
    x = ca.MX.sym("x", nx)
    a_dyn = dynamics_matrix(fleet)
    n_lin = int(idx.size)
    rows = np.concatenate([np.arange(n_lin), np.arange(n_lin)])
    cols = np.concatenate([idx, np.zeros(n_lin, dtype=int)])
    vals = np.concatenate([sign, -np.ones(n_lin)])
    a_lin = ca.DM.triplet(rows.tolist(), cols.tolist(), vals.tolist(), n_lin, nx)
    acc = np.concatenate([vv.offset + 6 * (fleet.n_steps + 1) + np.arange(3 * fleet.n_steps)
                          for vv in fleet.vehicles])
    energy = ca.sumsqr(x[acc.tolist()]) * dt
    n_nl = int(nl_fn.numel_out(0))
    g = ca.vertcat(ca.mtimes(a_dyn, x), ca.mtimes(a_lin, x) + ca.DM(const), nl_fn(x) - x[0])
    return ({"x": x, "f": -x[0] + ACCEL_REGULARISATION * energy, "g": g},
            int(a_dyn.shape[0]), n_lin + n_nl)


def _skipped_separation_binds(scenario: Scenario, positions: Mapping[str, np.ndarray],
                               selection: Mapping[tuple[str, str], np.ndarray], t: float) -> bool:
    """Whether a sample without a separation row has a margin below ``t + SEPARATION_ACTIVE_M``.

    Only then can a row there change the solution; otherwise the reported
    bound (computed over every sample anyway) stays valid without a re-solve.
    """
    dist = separation_distances(positions, scenario.vehicle_names)
    for pair, d in dist.items():
        skipped = np.ones(d.size, dtype=bool)
        skipped[selection[pair]] = False
        if np.any(skipped & (d - scenario.safety.min_separation_m < t + SEPARATION_ACTIVE_M)):
            return True
    return False


def optimize_epigraph(scenario: Scenario, seed: Mapping[str, VehiclePlan], *,
                      options: SolverOptions | None = None, progress: ProgressFn | None = None,
                      timer: Callable[[], float] = time.perf_counter,
                      ) -> tuple[dict[str, VehiclePlan], StageReport, dict[str, float], np.ndarray,
                                 FleetTranscription]:
    """Stage 1: maximise the epigraph bound ``t`` with the seed's choices fixed.

    Separation rows are built lazily: only for samples where the seed's pair
    distance is within :data:`SEPARATION_SCREEN_M` of the threshold. After the
    solve every pair and sample is checked; if a skipped sample came closer
    than ``t`` allows, its rows are added and the problem is re-solved warm
    (rarely needed). Returns the vehicle plans, the stage report, the
    per-requirement lower bounds, the solution vector and the transcription.
    """
    _check_seed(scenario, seed)
    opts = options or SolverOptions()
    n = scenario.timing.n_steps
    dt = scenario.timing.dt_s
    cap = robustness_cap(scenario)
    seed_pos = {k: v.trajectory.position_enu_m for k, v in seed.items()}
    selection = _separation_selection(scenario, seed_pos)
    x_start: np.ndarray | None = None
    build_total = solve_total = 0.0
    iterations = 0
    for _round in range(MAX_SEPARATION_ROUNDS):
        t0 = timer()
        fleet = build_fleet(scenario.vehicles, n, dt, n_extra=1)
        margins = build_margins(scenario, fleet, seed, selection)
        lbx, ubx = fleet.lbx.copy(), fleet.ubx.copy()
        ubx[0] = cap
        x0 = fleet.pack([0.0], {k: v.trajectory for k, v in seed.items()}) if x_start is None else x_start
        kept_idx: list[np.ndarray] = []
        kept_sign: list[np.ndarray] = []
        kept_const: list[np.ndarray] = []
        for lin in margins.linear:
            keep = _linear_to_bounds(lin, x0, lbx, ubx, cap)
            kept_idx.append(lin.index[keep])
            kept_sign.append(lin.sign[keep])
            kept_const.append(lin.const[keep])
        x0 = np.clip(x0, lbx, ubx)
        nl_rows = ca.vertcat(*[m.rows for m in margins.nonlinear]) if margins.nonlinear else ca.SX(0, 1)
        nl_fn = ca.Function("nonlinear_margins", [fleet.x], [nl_rows])
        nlp, n_dyn, n_rows = _epigraph_nlp(fleet, nl_fn, np.concatenate(kept_idx), np.concatenate(kept_sign),
                                           np.concatenate(kept_const), dt)
        lbg = np.zeros(n_dyn + n_rows)
        ubg = np.concatenate([np.zeros(n_dyn), np.full(n_rows, np.inf)])
        # Start with t = the start point's own bound, so every margin row holds at x0.
        start_vals = [lin.values(x0) for lin in margins.linear] + [np.asarray(nl_fn(x0)).ravel()]
        x0[0] = min(cap, float(np.min(np.concatenate(start_vals))))
        pre_build_s = timer() - t0

        x, stats, build_s, solve_s = _solve("epigraph", nlp, x0, lbx, ubx, lbg, ubg, opts,
                                            progress, lambda xk, _f: float(xk[0]), timer)
        build_total += pre_build_s + build_s
        solve_total += solve_s
        iterations += max(0, int(stats.get("iter_count", 0)))
        positions = {vv.name: fleet.unpack(x, vv.name)[0] for vv in fleet.vehicles}
        if not _skipped_separation_binds(scenario, positions, selection, float(x[0])):
            break
        # A sample without a row came close enough to bind: add rows and re-solve from here.
        selection = _separation_selection(scenario, positions, selection)
        x_start = x

    values: dict[str, list[np.ndarray]] = {}
    for lin in margins.linear:
        values.setdefault(lin.requirement, []).append(lin.values(x))
    nl_vals = np.asarray(nl_fn(x)).ravel()
    i = 0
    for m in margins.nonlinear:
        k = int(m.rows.numel())
        values.setdefault(m.requirement, []).append(nl_vals[i:i + k])
        i += k
    bounds = {name: float(np.min(np.concatenate(v))) for name, v in values.items() if sum(a.size for a in v)}
    if len(scenario.vehicles) > 1:
        # Every pair and sample, including the samples without rows.
        dist = separation_distances(positions, scenario.vehicle_names)
        bounds["separation"] = float(min(d.min() for d in dist.values())) - scenario.safety.min_separation_m
    t_bound = float(min(bounds.values()))
    windows = {vv.name: windows_from_choices(margins.tasks, vv.name, dt) for vv in fleet.vehicles}
    plans = _vehicle_plans(scenario, fleet, x, windows)
    report = StageReport("epigraph", build_total, solve_total, iterations,
                         str(stats.get("return_status", "unknown")), t_bound, True)
    if progress is not None:
        progress("optimize:epigraph", {"done": True, "objective": t_bound, "iterations": report.iterations,
                                       "status": report.status})
    return plans, report, bounds, x, fleet


def optimize(scenario: Scenario, seed: Mapping[str, VehiclePlan], *, weighted: bool = False,
             full_smooth: bool = False, progress: ProgressFn | None = None,
             options: SolverOptions | None = None, refine_passes: int = 1,
             timer: Callable[[], float] = time.perf_counter) -> OptimizerResult:
    """Optimize the seed into a fleet plan maximising the robustness of formula (2).

    Args:
        scenario: the mission.
        seed: per vehicle, the seed trajectory (sampled on the scenario's dt
            from 0 to the horizon) with its task windows.
        weighted: run the wSTL-weighted smooth stage (section 4.4) after the
            epigraph stage, with the weights of ``scenario.weights``.
        full_smooth: run the unweighted full smooth stage after the epigraph stage.
        progress: ``progress(stage, info)`` called per IPOPT iteration and stage.
        options: IPOPT settings of the epigraph stage.
        refine_passes: epigraph re-solves with the choices re-fixed on the
            previous result (stops at the first that does not improve).
        timer: monotonic time source [s] used only to report stage timings.

    Raises:
        PlanningError: the seed does not cover every vehicle on the scenario grid.
    """
    plans, report, bounds, x, fleet = optimize_epigraph(scenario, stretch_seed(scenario, seed), options=options,
                                                        progress=progress, timer=timer)
    stages = [report]
    final_status = report.status
    final_objective = report.objective
    bound = report.objective
    best_exact = evaluate(scenario, {k: v.trajectory for k, v in plans.items()}).exact
    if _seed_is_admissible(scenario, seed):
        # Never hand back less than we started from: IPOPT stops ~tol short of
        # a bound the seed may already touch, and the seed obeys the limits.
        seed_exact = evaluate(scenario, {k: v.trajectory for k, v in seed.items()}).exact
        if seed_exact > best_exact:
            plans = {k: seed[k] for k in scenario.vehicle_names}
            final_status = f"{report.status}:seed_kept"
            best_exact = seed_exact
    for _ in range(refine_passes):
        # Re-fix the choices on the best trajectory so far, each task window free
        # to move by REFINE_SHIFT_S and the obstacle faces re-chosen: the seed's
        # timing no longer caps stage 1 (for a seed that fills the horizon with
        # minimal dwells this is where most of the gain comes from).
        widened = {k: VehiclePlan(v.trajectory, _widened(v.tasks, REFINE_SHIFT_S, scenario.timing.horizon_s))
                   for k, v in plans.items()}
        r_plans, r_report, r_bounds, r_x, r_fleet = optimize_epigraph(scenario, stretch_seed(scenario, widened),
                                                                      options=options, progress=progress,
                                                                      timer=timer)
        r_exact = evaluate(scenario, {k: v.trajectory for k, v in r_plans.items()}).exact
        accepted = r_exact > best_exact + 1e-6
        stages.append(dataclasses.replace(r_report, name="refine", accepted=accepted))
        if not accepted:
            break
        plans, bounds, x, fleet, best_exact = r_plans, r_bounds, r_x, r_fleet, r_exact
        final_status, final_objective, bound = r_report.status, r_report.objective, r_report.objective
    if weighted or full_smooth:
        from planning.smooth_stage import optimize_smooth

        smooth_plans, smooth_report = optimize_smooth(scenario, plans, fleet, x, weighted=weighted,
                                                      progress=progress, timer=timer)
        stages.append(smooth_report)
        if smooth_report.accepted:
            plans = smooth_plans
            final_status = smooth_report.status
            final_objective = smooth_report.objective
    return OptimizerResult(
        vehicles=plans,
        stages=tuple(stages),
        iterations=sum(s.iterations for s in stages),
        status=final_status,
        objective=final_objective,
        robustness_bound=bound,
        requirement_bounds=bounds,
    )
