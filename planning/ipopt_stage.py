"""What every planning IPOPT stage shares: its options, its report, one solve, and its plans.

Both stage families of the optimizer use it, the epigraph stage (and its
re-solves) in :mod:`planning.optimizer` and the smooth / weighted stage in
:mod:`planning.smooth_stage`; neither imports the other's internals, so the
modules form no cycle (``optimizer -> smooth_stage -> ipopt_stage``).

Determinism: a plan stage is bounded by IPOPT **iterations** (``max_iter``),
never by wall or CPU time, so the same scenario gives the same plan on an
idle and on a loaded machine. Timings are measured with the injected
``timer`` for reporting only. (The replanner, whose deadline is a real-time
requirement of flight, is the one place with a time limit: see
:mod:`planning.replan_problem`.)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from planning.headings import plan_headings
from planning.plan import VehiclePlan
from planning.scenario import Scenario
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory
from planning.transcription import FleetTranscription

#: progress(stage, info): stage names "optimize:epigraph", "optimize:smooth", "optimize:weighted".
ProgressFn = Callable[[str, dict[str, Any]], None]

#: Weight of the acceleration-energy regulariser relative to the robustness.
#: Small enough to cost < 1e-3 m of robustness, large enough to make the
#: max-min problem strictly convex in the samples that no active constraint
#: pins down, which IPOPT rewards with fewer iterations and smooth flight.
ACCEL_REGULARISATION = 1e-4

#: IPOPT return statuses whose result may be accepted. ``Solved_To_Acceptable_Level`` means
#: IPOPT met ``acceptable_tol`` (10 x tol) for 15 iterations: accepted because the result is
#: then checked anyway (dynamics, limits, safety, exact robustness).
ACCEPTED_STATUSES = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})


@dataclass(frozen=True)
class SolverOptions:
    """IPOPT settings of one plan stage: bounded by iterations only (no time limit, see the module).

    Attributes:
        tol: IPOPT convergence tolerance (scaled NLP error).
        max_iter: iteration limit; a stage that reaches it reports
            ``Maximum_Iterations_Exceeded`` and is refused.
        limited_memory: use an L-BFGS Hessian instead of the exact one.
        mu_oracle: IPOPT's barrier oracle of the adaptive strategy. "probing"
            (Mehrotra's probing heuristic) took half the iterations of the
            default "quality-function" on the 6 vehicle x 20 task x 600 sample
            benchmark (32 against 64, each iteration no dearer) and found a
            higher bound; see docs/optimizer.md.
        mu_strategy: IPOPT's barrier update, "adaptive" or "monotone".
        extra: further nlpsol options as ``(key, value)`` pairs (``"ipopt.nlp_scaling_method"``,
            ``"expand"``, ...), for the option comparisons of benchmarks/bench_planning.py.
    """

    tol: float = 1e-4
    max_iter: int = 200
    limited_memory: bool = False
    mu_oracle: str = "probing"
    mu_strategy: str = "adaptive"
    extra: tuple[tuple[str, Any], ...] = ()

    def ipopt(self) -> dict[str, Any]:
        """The nlpsol option dict."""
        opts: dict[str, Any] = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            # Adaptive barrier updates take far fewer iterations on max-min
            # problems whose active set changes, than the monotone default.
            "ipopt.mu_strategy": self.mu_strategy,
            "ipopt.mu_oracle": self.mu_oracle,
            "ipopt.tol": self.tol,
            "ipopt.acceptable_tol": 10 * self.tol,
            "ipopt.max_iter": self.max_iter,
        }
        if self.limited_memory:
            opts["ipopt.hessian_approximation"] = "limited-memory"
            opts["ipopt.limited_memory_max_history"] = 20
        opts.update(dict(self.extra))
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
        accepted: whether the stage's trajectory was kept
            (see :func:`planning.optimizer.stage_verdict`).
        note: why it was or was not kept, e.g. ``"IPOPT status Maximum_Iterations_Exceeded"``.
    """

    name: str
    build_s: float
    solve_s: float
    iterations: int
    status: str
    objective: float
    accepted: bool
    note: str = ""


@dataclass(frozen=True)
class StageSolution:
    """One IPOPT run: the solution vector, IPOPT's status and iterations, and its timings [s]."""

    x: np.ndarray
    status: str
    iterations: int
    build_s: float
    solve_s: float


class IterationReporter(ca.Callback):  # type: ignore[misc]
    """IPOPT iteration callback forwarding (iteration, objective) to ``progress``.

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


@dataclass(frozen=True)
class StageBounds:
    """Start point and bounds of one NLP: ``lbx <= x <= ubx``, ``lbg <= g(x) <= ubg``."""

    x0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray


def solve_stage(name: str, nlp: dict[str, Any], bounds: StageBounds, options: SolverOptions,
                progress: ProgressFn | None, objective_of: Callable[[np.ndarray, float], float],
                timer: Callable[[], float]) -> StageSolution:
    """Build IPOPT for ``nlp`` and solve it once from ``bounds.x0``.

    ``objective_of(x, f)`` turns an iterate into the robustness figure the
    per-iteration progress lines report; ``timer`` [s] only times the build
    and the solve for the report.
    """
    t_build = timer()
    opts = options.ipopt()
    if progress is not None:
        opts["iteration_callback"] = IterationReporter(f"{name}_cb", int(nlp["x"].numel()), int(nlp["g"].numel()),
                                                       f"optimize:{name}", progress, objective_of)
    solver = ca.nlpsol(name, "ipopt", nlp, opts)
    build_s = timer() - t_build
    t_solve = timer()
    sol = solver(x0=bounds.x0, lbx=bounds.lbx, ubx=bounds.ubx, lbg=bounds.lbg, ubg=bounds.ubg)
    solve_s = timer() - t_solve
    stats = dict(solver.stats())
    return StageSolution(np.asarray(sol["x"]).ravel(), str(stats.get("return_status", "unknown")),
                         max(0, int(stats.get("iter_count", 0))), build_s, solve_s)


def vehicle_plans(scenario: Scenario, fleet: FleetTranscription, x: np.ndarray,
                  windows: Mapping[str, tuple[TaskWindow, ...]]) -> dict[str, VehiclePlan]:
    """Per vehicle, the trajectory of solution ``x`` (headings from :func:`planning.headings.plan_headings`)
    with its task windows."""
    t = np.arange(fleet.n_steps + 1) * fleet.dt_s
    out: dict[str, VehiclePlan] = {}
    for vv in fleet.vehicles:
        pos, vel, acc = fleet.unpack(x, vv.name)
        yaw = plan_headings(scenario, vv.name, pos, vel, windows[vv.name])
        out[vv.name] = VehiclePlan(Trajectory(t, pos, vel, acc, yaw), tuple(windows[vv.name]))
    return out
