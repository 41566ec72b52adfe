"""The replanner's transcription: one parametric CasADi/IPOPT problem per window size.

The replanning problem of section 4.3 for one vehicle over ``n_steps``
sampling intervals, built once and solved many times with new parameter and
bound values (the rockit "build once, solve many" habit). Everything that
changes between events enters as a value, never as a new expression:

* step lengths ``h_k`` [s] (a parameter): the first step may be shorter than
  ``dt`` (the event falls between two plan samples) and trailing steps of a
  window shorter than ``n_steps`` get ``h_k = 0``, so the state is simply
  carried to the last knot (padding keeps the problem's shape fixed);
* the reference positions the deviation term pulls towards (a parameter);
* the outward normal of every linearised obstacle face and separation
  half-space (a parameter), with its offset in the constraint bounds;
* the start and rejoin states, velocity/acceleration limits, workspace and
  task boxes (variable and constraint bounds).

Decision vector ``x = [s, P (3, n+1), V (3, n+1), A (3, n)]`` column-major (its
offsets owned by :class:`planning.transcription.DecisionLayout`, one vehicle, one
extra variable), with the double integrator ``p+ = p + v h + a h^2/2``, ``v+ = v + a h``
(acceleration held over each step, [m, m/s, m/s^2; ENU]) as equality rows.
``s`` [m] is the common safety margin the objective maximises (up to a cap)
and every safety row subtracts: an obstacle face ``n . p >= d + s`` (the
nearest ``n_obstacle_rows`` obstacles per knot), a separation half-space
``n . p >= n . o + Gamma + s``. The workspace and task boxes are plain bounds
on the positions (no rows: they are the bulk of the constraints, and the
workspace boundary is rarely what limits a replan). All constraints are linear in ``x``, so IPOPT
solves a convex QP; IPOPT beat HiGHS' and qrqp's active-set QP solvers and
OSQP by an order of magnitude on this structure (docs/replanner.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from planning.transcription import DecisionLayout

#: IPOPT return statuses that mean "solved".
SOLVED_STATUSES = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})
#: IPOPT return statuses that mean "ran out of time".
TIMEOUT_STATUSES = frozenset({"Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded"})


@dataclass(frozen=True)
class ProblemWeights:
    """Objective weights.

    Attributes:
        effort: weight of sum_k h_k |a_k|^2 [1/(m^2 s^3)].
        deviation: weight of sum_k h_k |p_k - ref_k|^2 [1/(m^2 s)].
        margin: reward per metre of common safety margin ``s`` [1/m].
    """

    effort: float
    deviation: float
    margin: float


@dataclass(frozen=True)
class ProblemInputs:
    """Numbers for one solve of a :class:`ReplanProblem` (shapes for ``n`` steps).

    Attributes:
        h_s: (n,) step lengths [s]; zero for padding steps.
        ref_enu_m: (n+1, 3) reference positions of the deviation term [m; ENU].
        guess_pos_enu_m: (n+1, 3) initial guess positions [m; ENU].
        guess_vel_enu_mps: (n+1, 3) initial guess velocities [m/s; ENU].
        pos_lo_enu_m, pos_hi_enu_m: (n+1, 3) position bounds [m; ENU]
            (equal at fixed knots: the start and the rejoin state).
        vel_lo_enu_mps, vel_hi_enu_mps: (n+1, 3) velocity bounds [m/s; ENU].
        acc_lo_enu_mps2, acc_hi_enu_mps2: (n, 3) acceleration bounds [m/s^2; ENU].
        obs_normal: (n_obstacle_rows, n+1, 3) unit outward face normals.
        obs_offset_m: (n_obstacle_rows, n+1) face offsets d [m] (-inf: row inactive).
        sep_normal: (n_sep, n+1, 3) unit normals from the other vehicle.
        sep_offset_m: (n_sep, n+1) n . o + Gamma [m] (-inf: row inactive).
        margin_lo_m, margin_hi_m: bounds of the common margin ``s`` [m].
    """

    h_s: np.ndarray
    ref_enu_m: np.ndarray
    guess_pos_enu_m: np.ndarray
    guess_vel_enu_mps: np.ndarray
    pos_lo_enu_m: np.ndarray
    pos_hi_enu_m: np.ndarray
    vel_lo_enu_mps: np.ndarray
    vel_hi_enu_mps: np.ndarray
    acc_lo_enu_mps2: np.ndarray
    acc_hi_enu_mps2: np.ndarray
    obs_normal: np.ndarray
    obs_offset_m: np.ndarray
    sep_normal: np.ndarray
    sep_offset_m: np.ndarray
    margin_lo_m: float
    margin_hi_m: float


@dataclass(frozen=True)
class ProblemSolution:
    """What one IPOPT solve returned.

    Attributes:
        status: IPOPT's return status string.
        solved: whether it is one of :data:`SOLVED_STATUSES`.
        timed_out: whether it is one of :data:`TIMEOUT_STATUSES`.
        solve_time_s: IPOPT's own wall time for the solve [s].
        iterations: IPOPT iterations.
        acc_enu_mps2: (n, 3) accelerations [m/s^2; ENU].
        margin_m: the common margin ``s`` [m].
    """

    status: str
    solved: bool
    timed_out: bool
    solve_time_s: float
    iterations: int
    acc_enu_mps2: np.ndarray
    margin_m: float


#: The one vehicle of a replanning problem, as its layout names it.
_VEHICLE = "vehicle"


def _ipopt_options(max_time_s: float) -> dict[str, Any]:
    """IPOPT settings of a replanning solve, bounded by iterations *and* by ``max_time_s`` [s].

    The time bound is a real-time requirement, not a planning choice: a replan
    runs in flight and must answer before the vehicle reaches the window it
    replans (the caller's deadline), so a solve that runs out of time is
    reported as timed out (:data:`TIMEOUT_STATUSES`) and the flight keeps its
    reference. This is the only IPOPT time limit in ``planning``; the plan
    stages are bounded by iterations only (:mod:`planning.ipopt_stage`).
    """
    return {
        "print_time": False,
        "record_time": True,
        "error_on_fail": False,
        "ipopt": {
            "print_level": 0,
            "sb": "yes",
            "max_cpu_time": max_time_s,
            "max_wall_time": max_time_s,
            "max_iter": 50,
            # Stop early on a good-enough point: the result is re-checked and its
            # rejoin closed exactly afterwards (planning/replanner.py).
            "acceptable_tol": 1e-4,
            "acceptable_iter": 3,
            "acceptable_constr_viol_tol": 1e-6,
            "tol": 1e-6,
            "constr_viol_tol": 1e-7,
            # Linear constraints, quadratic objective: Jacobian and Hessian
            # do not depend on x (they do on the parameters, fixed per solve).
            "jac_c_constant": "yes",
            "jac_d_constant": "yes",
            "hessian_constant": "yes",
        },
    }


def _replan_nlp(layout: DecisionLayout, n_obstacle_rows: int, n_others: int, weights: ProblemWeights
                ) -> dict[str, ca.SX]:
    """The parametric NLP: dynamics with step lengths ``h``, safety rows minus ``s``, the objective.

    Parameters ``p = [h, ref, obs_n, sep_n]``; decision vector in ``layout``'s order.
    """
    n = layout.n_steps
    s = ca.SX.sym("s", layout.n_extra)
    z = ca.SX.sym("z", layout.block_size)
    P, V, A = layout.split(z)
    h = ca.SX.sym("h", n)
    ref = ca.SX.sym("ref", 3, n + 1)
    obs_n = ca.SX.sym("obs_n", 3, max(n_obstacle_rows, 1) * (n + 1))
    sep_n = ca.SX.sym("sep_n", 3, max(n_others, 1) * (n + 1))
    margin = s[layout.extra_index(0)]
    dyn = []
    for k in range(n):
        dyn.append(P[:, k + 1] - P[:, k] - V[:, k] * h[k] - A[:, k] * (h[k] ** 2 / 2))
        dyn.append(V[:, k + 1] - V[:, k] - A[:, k] * h[k])
    obs, sep = [], []
    for k in range(1, n):
        for b in range(n_obstacle_rows):
            obs.append(ca.dot(obs_n[:, b * (n + 1) + k], P[:, k]) - margin)
        for o in range(n_others):
            sep.append(ca.dot(sep_n[:, o * (n + 1) + k], P[:, k]) - margin)
    effort = sum(h[k] * ca.sumsqr(A[:, k]) for k in range(n))
    dev = sum(h[k] * ca.sumsqr(P[:, k + 1] - ref[:, k + 1]) for k in range(n))
    f = weights.effort * effort + weights.deviation * dev - weights.margin * margin
    return {"x": ca.vertcat(s, z), "p": ca.veccat(h, ref, obs_n, sep_n), "f": f, "g": ca.vertcat(*dyn, *obs, *sep)}


class ReplanProblem:
    """One parametric replanning problem over ``n_steps`` intervals, built at construction.

    Rows for the knots ``k = 1 .. n-1`` carry the safety constraints (the
    start is measured and the last knot is the fixed rejoin state). Each solve
    is bounded by ``max_time_s`` [s] as well as by iterations: the replanner's
    deadline is a real-time requirement of flight (see :func:`_ipopt_options`).
    """

    def __init__(
        self,
        n_steps: int,
        n_obstacle_rows: int,
        n_others: int,
        weights: ProblemWeights,
        max_time_s: float,
    ) -> None:
        if n_steps < 1:
            raise ValueError(f"n_steps must be at least 1, got {n_steps}")
        self.n_steps = n_steps
        self.n_obstacles = n_obstacle_rows
        self.n_others = n_others
        self.layout = DecisionLayout(n_steps, (_VEHICLE,), n_extra=1)
        nlp = _replan_nlp(self.layout, n_obstacle_rows, n_others, weights)
        self.function: ca.Function = ca.nlpsol(f"replan_{n_steps}", "ipopt", nlp, _ipopt_options(max_time_s))
        self._n_x = int(nlp["x"].numel())
        self._n_g = int(nlp["g"].numel())
        self._n_p = int(nlp["p"].numel())

    def solve(self, inp: ProblemInputs) -> ProblemSolution:
        """Solve with the given numbers (never raises for an infeasible problem)."""
        n = self.n_steps
        n_obs = max(self.n_obstacles, 1)
        n_sep = max(self.n_others, 1)
        layout = self.layout

        def cm(a: np.ndarray) -> np.ndarray:
            # (rows, 3) -> column-major flattening of the (3, rows) CasADi parameter matrix.
            return np.asarray(a, dtype=float).reshape(-1, 3).ravel()

        obs_n = np.zeros((n_obs, n + 1, 3))
        obs_n[: self.n_obstacles] = inp.obs_normal
        sep_n = np.zeros((n_sep, n + 1, 3))
        sep_n[: self.n_others] = inp.sep_normal
        p = np.concatenate([inp.h_s, cm(inp.ref_enu_m), cm(obs_n), cm(sep_n)])
        lbx = layout.pack([inp.margin_lo_m], {_VEHICLE: (inp.pos_lo_enu_m, inp.vel_lo_enu_mps, inp.acc_lo_enu_mps2)})
        ubx = layout.pack([inp.margin_hi_m], {_VEHICLE: (inp.pos_hi_enu_m, inp.vel_hi_enu_mps, inp.acc_hi_enu_mps2)})
        x0 = layout.pack([inp.margin_lo_m], {_VEHICLE: (inp.guess_pos_enu_m, inp.guess_vel_enu_mps,
                                                        np.zeros((n, 3)))})
        x0 = np.clip(x0, lbx, ubx)
        inner = slice(1, n)
        # Rows are ordered knot-major (k outer, obstacle/other inner).
        obs_lb = inp.obs_offset_m[:, inner].T.ravel()
        sep_lb = inp.sep_offset_m[:, inner].T.ravel()
        lbg = np.concatenate([np.zeros(6 * n), obs_lb, sep_lb])
        ubg = np.concatenate([np.zeros(6 * n), np.full(obs_lb.shape, np.inf), np.full(sep_lb.shape, np.inf)])
        sol = self.function(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = self.function.stats()
        status = str(stats.get("return_status", "unknown"))
        xs = np.asarray(sol["x"], dtype=float).ravel()
        return ProblemSolution(
            status=status,
            solved=status in SOLVED_STATUSES,
            timed_out=status in TIMEOUT_STATUSES,
            solve_time_s=float(stats.get("t_wall_total", stats.get("t_wall_solver", 0.0))),
            iterations=int(stats.get("iter_count", 0)),
            acc_enu_mps2=layout.unpack(xs, _VEHICLE)[2],
            margin_m=float(xs[layout.extra_index(0)]),
        )
