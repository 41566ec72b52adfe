"""Event-triggered replanning of one vehicle (paper section 4.3).

When a vehicle is pushed off its plan (position error above the scenario's
``replan.threshold``), :meth:`Replanner.replan` computes, from the vehicle's
current state at ``t_event``, a new trajectory over ``[t_event, t_rejoin]``
that ends *exactly* on the original plan's state (position and velocity) at
``t_rejoin``, the start of the vehicle's next task (or the end of the plan).
The new trajectory uses the relaxed limits ``replan_max_velocity_mps`` /
``replan_max_acceleration_mps2``, keeps the safety requirements of formula (2)
(workspace, obstacles, separation from the other vehicles' planned
trajectories, which are left unchanged) and the task requirements whose
windows fall inside the replanning window.

Rejoin point ("repeat while the vehicle is still behind"): the first
candidate is the next task start at least ``min_window_steps`` ahead. When the
rejoin is out of reach under the relaxed limits, the next candidates are the
starts of the following tasks and finally the end of the plan; tasks whose
windows then fall inside the replanning window are kept as constraints (stay
in the task's box over its window), so the vehicle still does them on time.
Each call is a fresh event: a caller that sees the vehicle deviate again
simply calls :meth:`Replanner.replan` again.

Build once, solve many: one parametric IPOPT problem per window size bucket
(:mod:`planning.replan_problem`) is built in the constructor (``prebuild``)
and re-solved with new numbers for every event; :attr:`Replanner.build_count`
counts the CasADi Functions built.

Linearisations (so the problem is a convex QP and solves in tens of ms):

* each obstacle is kept out of by one face per knot: the face the reference
  path (the plan, shifted by the current offset that fades out towards the
  rejoin) is furthest outside of; when that path runs through an obstacle
  (the vehicle was pushed past the face the plan used) and the solve fails,
  the faces come from a detour path around the obstacle instead;
* separation from another vehicle is the half-space through the point at
  ``Gamma_dis`` from its planned position, facing the reference; the half-space
  lies inside the true constraint ``|p - o| >= Gamma_dis``, so it is safe.

All margins in the result are recomputed independently in numpy from the
returned samples.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from planning.errors import PlanningError
from planning.min_time import min_time_3d, min_time_to_box
from planning.plan import Plan
from planning.replan_problem import ProblemInputs, ProblemWeights, ReplanProblem
from planning.scenario import Box, Scenario
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory, splice

#: Slack [m/s, m/s^2, m] granted to solver round-off when checking a solution.
CHECK_TOLERANCE = 1e-5
#: Constraints are tightened by this much [m] so that IPOPT's bound
#: relaxation (~1e-8) never shows up as a (tiny) violation in the samples.
_TIGHTEN_M = 1e-6


class ReplanStatus(enum.Enum):
    """How a replan ended."""

    OK = "ok"
    INFEASIBLE = "infeasible"
    TIMEOUT = "timeout"


@dataclass(frozen=True)
class ReplanOptions:
    """Tuning of the replanner.

    Attributes:
        time_budget_s: IPOPT time for one call, over all rejoin attempts [s];
            one solve may use half of it (IPOPT's max_cpu_time/max_wall_time),
            and no new solve starts once half is spent, so a call stays
            within the budget.
        max_rejoin_attempts: how many rejoin candidates to try, nearest first.
        min_window_steps: a rejoin candidate must be at least this many
            sampling intervals after ``t_event``.
        effort_weight: weight of the acceleration effort sum h |a|^2.
        deviation_weight: weight of the deviation from the reference path
            sum h |p - ref|^2 (the plan, shifted by the fading offset).
        margin_weight: reward per metre of common safety margin [1/m].
        knot_spacing_s: spacing of the optimisation knots [s], rounded to a
            whole number m of plan steps; with m > 1 the acceleration is held
            over m steps and the constraints between knots are covered by
            tightening (every plan sample is still checked on the result).
        obstacle_rows: obstacles constrained per knot, the nearest to the
            reference path (the others are checked on the result).
        margin_cap_m: margin beyond which only effort counts [m]; None means
            the scenario's ``safety.robustness_margin`` (zeta).
        min_margin_m: the least acceptable safety margin [m] (0: the STL
            safety requirements hold with robustness >= 0 at every knot).
        prebuild: build every window size's problem in the constructor, so
            no build ever happens during a flight.
        max_detours: when the reference path runs through an obstacle and the
            solve fails, this many detours around it are tried (each one's
            obstacle faces lead around the box, not through it).
    """

    time_budget_s: float = 0.5
    max_rejoin_attempts: int = 3
    min_window_steps: int = 2
    effort_weight: float = 1.0
    deviation_weight: float = 1.0
    margin_weight: float = 100.0
    margin_cap_m: float | None = None
    obstacle_rows: int = 3
    knot_spacing_s: float = 0.1
    min_margin_m: float = 0.0
    prebuild: bool = True
    max_detours: int = 2


@dataclass(frozen=True)
class ReplanResult:
    """The outcome of one replan.

    Attributes:
        status: OK, INFEASIBLE or TIMEOUT.
        vehicle: the replanned vehicle.
        t_event_s: when the new trajectory starts [s; mission time].
        rejoin_time_s: where it meets the original plan [s]; for a failure,
            the last candidate tried (NaN if none was).
        trajectory: the new trajectory on [t_event, t_rejoin] (the plan's
            sample times after t_event), starting at the given state and
            ending on the plan's state; None unless OK.
        spliced: the old plan before t_event, the new trajectory, the old
            plan after t_rejoin; None unless OK.
        solve_time_s: IPOPT's wall time summed over the attempts [s].
        attempts: rejoin candidates tried.
        margins: robustness [m] of ``workspace:<veh>``, ``obstacles:<veh>`` and
            ``separation:<veh>-<other>`` over the new trajectory's knots
            (empty unless OK), computed in numpy from the samples.
        margin_m: the common margin the optimiser reached (NaN unless OK) [m].
        message: what was done or what failed, in words.
        task_windows: the tasks the new trajectory does inside the window, with
            the windows it does them over (shifted when the disturbance made
            them late) [s].
        task_delays_s: per task in the window, how much later than planned it
            starts [s] (the time lost to the disturbance; 0 when on time).
    """

    status: ReplanStatus
    vehicle: str
    t_event_s: float
    rejoin_time_s: float
    trajectory: Trajectory | None
    spliced: Trajectory | None
    solve_time_s: float
    attempts: int
    margins: Mapping[str, float] = field(default_factory=dict)
    margin_m: float = math.nan
    message: str = ""
    task_windows: tuple[TaskWindow, ...] = ()
    task_delays_s: Mapping[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether the replan is usable."""
        return self.status is ReplanStatus.OK


class Replanner:
    """Replans one vehicle of a fleet plan from a disturbed state (section 4.3).

    Not safe for concurrent calls on one instance (each vehicle gets its own).
    """

    def __init__(
        self,
        scenario: Scenario,
        plan: Plan,
        vehicle: str,
        *,
        options: ReplanOptions | None = None,
    ) -> None:
        if vehicle not in plan.vehicles:
            raise PlanningError(
                f"replanner: the plan has no trajectory for vehicle {vehicle!r}; "
                f"it has {', '.join(sorted(plan.vehicles))}"
            )
        self.scenario = scenario
        self.plan = plan
        self.vehicle = vehicle
        self.options = options or ReplanOptions()
        self._spec = scenario.vehicle(vehicle)
        self._vmax = np.asarray(self._spec.replan_max_velocity_mps, dtype=float)
        self._amax = np.asarray(self._spec.replan_max_acceleration_mps2, dtype=float)
        self._traj = plan.vehicles[vehicle].trajectory
        self._windows = tuple(sorted(plan.vehicles[vehicle].tasks, key=lambda w: w.start_s))
        self._others = tuple(n for n in plan.vehicles if n != vehicle)
        self._regions = _task_regions(scenario)
        self._n_obstacle_rows = min(len(scenario.obstacles), self.options.obstacle_rows)
        n_total = self._traj.t_s.shape[0] - 1
        self._block = max(1, int(round(self.options.knot_spacing_s / plan.dt_s)))
        self._buckets = _bucket_sizes(-(-n_total // self._block))
        self._weights = ProblemWeights(
            self.options.effort_weight, self.options.deviation_weight, self.options.margin_weight
        )
        self._problems: dict[int, ReplanProblem] = {}
        self.build_count = 0
        if self.options.prebuild:
            for b in self._buckets:
                self._problem(b)

    # ------------------------------------------------------------------ public
    @property
    def bucket_sizes(self) -> tuple[int, ...]:
        """The window sizes [steps] a problem is built for (a window is padded up)."""
        return self._buckets

    def rejoin_candidates(self, t_event_s: float) -> tuple[float, ...]:
        """Rejoin times [s] after ``t_event_s``, nearest first: task starts, then the plan end."""
        t = self._traj.t_s
        earliest = t_event_s + self.options.min_window_steps * self.plan.dt_s - 1e-9
        out = [w.start_s for w in self._windows if w.start_s >= earliest]
        if t[-1] >= earliest and (not out or abs(out[-1] - t[-1]) > 1e-9):
            out.append(float(t[-1]))
        return tuple(out)

    def replan(
        self,
        t_event_s: float,
        pos_enu_m: np.ndarray | tuple[float, float, float],
        vel_enu_mps: np.ndarray | tuple[float, float, float],
        *,
        others: Mapping[str, Trajectory] | None = None,
        separation_margin_m: float = 0.0,
    ) -> ReplanResult:
        """A new trajectory from the state at ``t_event_s`` back onto the plan.

        Args:
            t_event_s: mission time the new trajectory starts at [s]; the
                caller predicts the state at a time slightly ahead so the
                trajectory is ready when the vehicle gets there.
            pos_enu_m: position at ``t_event_s`` [m; ENU].
            vel_enu_mps: velocity at ``t_event_s`` [m/s; ENU].
            others: trajectories to keep apart from, by vehicle name, when they
                differ from the plan (e.g. another vehicle's accepted replan or its hold).
            separation_margin_m: kept from the others' trajectories beyond the
                scenario's minimum separation [m] (their tracking error: they do
                not fly their references exactly).

        Never raises for a normal infeasibility: the status says what happened.
        """
        p0 = np.asarray(pos_enu_m, dtype=float).reshape(3)
        v0 = np.asarray(vel_enu_mps, dtype=float).reshape(3)
        t_event = float(t_event_s)
        name = self.vehicle
        if not (math.isfinite(separation_margin_m) and separation_margin_m >= 0):
            raise PlanningError(f"replanner: separation_margin_m must be finite and >= 0, got {separation_margin_m}")
        if not (np.all(np.isfinite(p0)) and np.all(np.isfinite(v0)) and math.isfinite(t_event)):
            return self._fail(ReplanStatus.INFEASIBLE, t_event, math.nan, 0.0, 0,
                              "the current state or event time is not finite")
        candidates = self.rejoin_candidates(t_event)
        if t_event < self._traj.t0_s - 1e-9 or not candidates:
            return self._fail(ReplanStatus.INFEASIBLE, t_event, math.nan, 0.0, 0,
                              f"t_event={t_event:g} s leaves no rejoin point on {name}'s plan "
                              f"[{self._traj.t0_s:g}, {self._traj.t_end_s:g}] s")
        other_trajs = {n: (others or {}).get(n, self.plan.vehicles[n].trajectory) for n in self._others}
        spent = 0.0
        blocked_seen: list[tuple[float, tuple[_Dwell, ...], tuple[Box, ...]]] = []
        reasons: list[str] = []
        attempts = 0
        last_t = math.nan
        for t_rejoin in candidates[: max(1, self.options.max_rejoin_attempts)]:
            last_t = t_rejoin
            k_rejoin = self._rejoin_index(t_rejoin)
            # A lower bound even when a gust left |v0| above the limits (min_time widens them).
            need = min_time_3d(p0, v0, self._traj.position_enu_m[k_rejoin],
                               self._traj.velocity_enu_mps[k_rejoin], self._vmax, self._amax)
            if need > t_rejoin - t_event + 1e-9:
                reasons.append(f"rejoin at t={t_rejoin:g} s: out of reach (needs at least {need:.2f} s "
                               f"under the relaxed limits, {t_rejoin - t_event:.2f} s left)")
                continue
            for variant in self._task_variants(t_event, t_rejoin, p0, v0):
                if isinstance(variant, str):
                    reasons.append(f"rejoin at t={t_rejoin:g} s: {variant}")
                    continue
                # A solve may take half the budget: start one only while it fits.
                if spent > self.options.time_budget_s / 2:
                    return self._fail(ReplanStatus.TIMEOUT, t_event, last_t, spent, attempts,
                                      f"time budget {self.options.time_budget_s:g} s spent; " + "; ".join(reasons))
                attempts += 1
                outcome = self._attempt(t_event, t_rejoin, p0, v0, other_trajs, variant, separation_margin_m)
                spent += outcome.solve_time_s
                if isinstance(outcome, _Failure) and outcome.blocked and not outcome.timed_out:
                    blocked_seen.append((t_rejoin, variant, outcome.blocked))
                if isinstance(outcome, ReplanResult):
                    earlier = f" (nearer rejoin points or schedules failed: {'; '.join(reasons)})" if reasons else ""
                    return replace(outcome, solve_time_s=spent, attempts=attempts,
                                   message=outcome.message + earlier)
                reasons.append(f"rejoin at t={t_rejoin:g} s{_delay_text(variant)}: {outcome.reason}")
                if outcome.timed_out:
                    return self._fail(ReplanStatus.TIMEOUT, t_event, t_rejoin, spent, attempts, "; ".join(reasons))
        # Every candidate failed and some reference ran through an obstacle (the vehicle
        # was pushed past the face the plan used): detours around it, nearest first,
        # with what is left of the budget.
        for t_rejoin, variant, blocked in reversed(blocked_seen):
            k_rejoin = self._rejoin_index(t_rejoin)
            for way in self._detours(p0, self._traj.position_enu_m[k_rejoin], blocked)[: self.options.max_detours]:
                if spent > self.options.time_budget_s / 2:
                    break
                attempts += 1
                outcome = self._attempt(t_event, t_rejoin, p0, v0, other_trajs, variant, separation_margin_m, way)
                spent += outcome.solve_time_s
                if isinstance(outcome, ReplanResult):
                    return replace(outcome, solve_time_s=spent, attempts=attempts,
                                   message=outcome.message + f" (without the detour: {'; '.join(reasons)})")
                reasons.append(f"rejoin at t={t_rejoin:g} s via a detour: {outcome.reason}")
        return self._fail(ReplanStatus.INFEASIBLE, t_event, last_t, spent, attempts,
                          f"no safe replan for {name}: " + "; ".join(self._start_problems(p0) + reasons))

    def _start_problems(self, p0: np.ndarray) -> list[str]:
        """What is already wrong with the start state (it is measured, so no replan can fix it)."""
        out: list[str] = []
        ws = self.scenario.workspace
        if not ws.contains(p0):
            out.append(f"the vehicle is outside the workspace at {np.round(p0, 2).tolist()}")
        for box in self.scenario.obstacles:
            if float(_box_outside(p0[None, :], box)[0]) < 0:
                out.append(f"the vehicle is inside obstacle {box.name!r}")
        return out

    # ------------------------------------------------------------------ internals
    def _problem(self, n_steps: int) -> ReplanProblem:
        prob = self._problems.get(n_steps)
        if prob is None:
            prob = ReplanProblem(
                n_steps, self._n_obstacle_rows, len(self._others), self._weights,
                self.options.time_budget_s / 2,
            )
            self._problems[n_steps] = prob
            self.build_count += 1
        return prob

    def _fail(self, status: ReplanStatus, t_event: float, t_rejoin: float, spent: float,
              attempts: int, message: str) -> ReplanResult:
        return ReplanResult(status, self.vehicle, t_event, t_rejoin, None, None, spent, attempts,
                            {}, math.nan, message)

    def _attempt(
        self,
        t_event: float,
        t_rejoin: float,
        p0: np.ndarray,
        v0: np.ndarray,
        other_trajs: Mapping[str, Trajectory],
        dwells: tuple[_Dwell, ...],
        separation_margin_m: float = 0.0,
        detour: np.ndarray | None = None,
    ) -> ReplanResult | _Failure:
        sc, opts, name = self.scenario, self.options, self.vehicle
        tr = self._traj
        t_grid = tr.t_s
        # Knots: t_event, then the plan's samples after it, up to the rejoin sample.
        k_first = int(np.searchsorted(t_grid, t_event + 1e-9, side="left"))
        while k_first < t_grid.shape[0] and t_grid[k_first] <= t_event + 1e-6:
            k_first += 1
        k_rejoin = self._rejoin_index(t_rejoin)
        if k_rejoin < k_first:
            return _Failure("the rejoin sample is not after t_event", 0.0, False)
        t_fine = np.concatenate([[t_event], t_grid[k_first : k_rejoin + 1]])
        n_fine = t_fine.shape[0] - 1
        # Optimisation knots: every m-th fine knot counted back from the rejoin
        # (acceleration held over m plan steps), plus t_event.
        m = self._block
        cidx = np.concatenate([[0], np.arange(n_fine, 0, -m)[::-1]])
        t_knots = t_fine[cidx]
        n_win = t_knots.shape[0] - 1
        # Between optimisation knots a sample strays from the chord by at most
        # |a|max tau^2 / 8: convex constraints are tightened by that much.
        block_s = float(np.max(np.diff(t_knots)))
        slack = float(np.linalg.norm(self._amax)) * block_s**2 / 8 if m > 1 else 0.0
        n = next((b for b in self._buckets if b >= n_win), None)
        if n is None:
            return _Failure(f"the window of {n_win} steps exceeds the plan", 0.0, False)
        prob = self._problem(n)

        h = np.zeros(n)
        h[:n_win] = np.diff(t_knots)
        p_end = tr.position_enu_m[k_rejoin]
        v_end = tr.velocity_enu_mps[k_rejoin]

        # Reference: the plan at the knots, shifted by the current offset fading
        # out smoothly (smoothstep) towards the rejoin.
        plan_pos, plan_vel, plan_yaw = _states_at(tr, t_knots)
        tau = (t_knots - t_event) / max(t_knots[-1] - t_event, 1e-9)
        fade = 1.0 - (3 * tau**2 - 2 * tau**3)
        ref_win = plan_pos + fade[:, None] * (p0 - plan_pos[0])
        if detour is not None:
            ref_win = _detour_reference(tau, p0, np.asarray(detour, dtype=float), plan_pos)
        ref_win[-1] = p_end
        blocked = tuple(b for b in sc.obstacles if float(np.min(_box_outside(ref_win[1:-1], b), initial=np.inf)) < 0)
        ref = _pad(ref_win, n + 1)
        guess_vel = _pad(plan_vel + fade[:, None] * (v0 - plan_vel[0]), n + 1)
        guess_vel[n_win:] = v_end

        inf = np.inf
        vmax, amax = self._vmax, self._amax
        pos_lo = np.full((n + 1, 3), -inf)
        pos_hi = np.full((n + 1, 3), inf)
        # A gust can leave the vehicle faster than the relaxed limit: then the
        # bound is the braking envelope |v0| - amax t (never below vmax), so the
        # problem asks for the hardest braking the airframe can do, not the impossible.
        env = _pad(_velocity_envelope(v0, vmax, amax, t_knots - t_event), n + 1)
        vel_lo = -env
        vel_hi = env.copy()
        pos_lo[0] = pos_hi[0] = p0
        vel_lo[0] = vel_hi[0] = v0
        # Only the last knot is fixed: padding knots follow it through h = 0
        # steps (fixing them too would leave IPOPT degenerate 0 = 0 rows).
        pos_lo[n] = pos_hi[n] = p_end
        vel_lo[n] = vel_hi[n] = v_end
        acc_lo = np.tile(-amax, (n, 1))
        acc_hi = np.tile(amax, (n, 1))
        acc_lo[n_win:] = acc_hi[n_win:] = 0.0

        # Task requirements inside the window: stay in the task's box over its
        # (possibly delayed) window.
        for d in dwells:
            # Widened by one block: the samples of the dwell between knots then
            # lie between two constrained knots.
            widen = (m - 1) * self.plan.dt_s + 1e-9
            inside = (t_knots >= d.start_s - widen) & (t_knots <= d.end_s + widen)
            inside[0] = inside[-1] = False
            idx = np.nonzero(inside)[0]
            pos_lo[idx] = np.maximum(pos_lo[idx], d.lo + _TIGHTEN_M + slack)
            pos_hi[idx] = np.minimum(pos_hi[idx], d.hi - _TIGHTEN_M - slack)
        if np.any(pos_lo > pos_hi):
            return _Failure("the task schedule asks for two regions at once", 0.0, False)

        inner = np.zeros(n + 1, dtype=bool)
        inner[1:n_win] = True
        ws = sc.workspace
        ws_lo = np.asarray(ws.lo, dtype=float) + _TIGHTEN_M + slack
        ws_hi = np.asarray(ws.hi, dtype=float) - _TIGHTEN_M - slack
        pos_lo[1:n] = np.maximum(pos_lo[1:n], ws_lo)
        pos_hi[1:n] = np.minimum(pos_hi[1:n], ws_hi)
        if np.any(pos_lo > pos_hi):
            return _Failure("a task region lies outside the workspace", 0.0, False)

        # Per knot, rows for the nearest obstacles to the reference path.
        n_rows = self._n_obstacle_rows
        obs_normal = np.zeros((n_rows, n + 1, 3))
        obs_offset = np.full((n_rows, n + 1), -inf)
        if n_rows:
            faces = [_box_faces(ref_win, np.asarray(b.lo, float), np.asarray(b.hi, float)) for b in sc.obstacles]
            all_normals = np.stack([f[0] for f in faces])  # (n_obs, k, 3)
            all_offsets = np.stack([f[1] for f in faces])  # (n_obs, k)
            clearance = np.stack([_box_outside(ref_win, b) for b in sc.obstacles])  # (n_obs, k)
            nearest = np.argsort(clearance, axis=0)[:n_rows]  # (rows, k)
            ks = np.arange(1, n_win)
            for r in range(n_rows):
                obs_normal[r, ks] = all_normals[nearest[r, ks], ks]
                obs_offset[r, ks] = all_offsets[nearest[r, ks], ks]

        gamma = sc.safety.min_separation_m + separation_margin_m
        sep_normal = np.zeros((len(self._others), n + 1, 3))
        sep_offset = np.full((len(self._others), n + 1), -inf)
        other_pos: dict[str, np.ndarray] = {}
        for o, other in enumerate(self._others):
            op = _states_at(other_trajs[other], t_knots)[0]
            other_pos[other] = op
            normals = _separating_normals(ref_win, op, plan_pos)
            sep_normal[o, : n_win + 1] = normals
            off = np.einsum("kj,kj->k", normals, op) + gamma
            sep_offset[o, : n_win + 1] = np.where(inner[: n_win + 1], off, -inf)

        cap = opts.margin_cap_m if opts.margin_cap_m is not None else sc.safety.robustness_margin
        floor = opts.min_margin_m + _TIGHTEN_M + slack
        cap = max(cap, floor)
        inputs = ProblemInputs(
            h_s=h, ref_enu_m=ref, guess_pos_enu_m=ref, guess_vel_enu_mps=guess_vel,
            pos_lo_enu_m=pos_lo, pos_hi_enu_m=pos_hi, vel_lo_enu_mps=vel_lo, vel_hi_enu_mps=vel_hi,
            acc_lo_enu_mps2=acc_lo, acc_hi_enu_mps2=acc_hi,
            obs_normal=obs_normal, obs_offset_m=obs_offset,
            sep_normal=sep_normal, sep_offset_m=sep_offset,
            margin_lo_m=floor, margin_hi_m=cap,
        )
        sol = prob.solve(inputs)
        if not sol.solved:
            why = "IPOPT ran out of time" if sol.timed_out else _explain(sol.status)
            return _Failure(f"{why} ({sol.status}, {sol.iterations} iterations)", sol.solve_time_s, sol.timed_out,
                            blocked)

        # Back on the plan's grid: each fine step holds its block's acceleration.
        h_fine = np.diff(t_fine)
        block_of = np.searchsorted(cidx, np.arange(n_fine), side="right") - 1
        acc = _exact_rejoin(sol.acc_enu_mps2[:n_win][block_of], h_fine, p0, v0, p_end, v_end)
        pos, vel = _integrate(acc, h_fine, p0, v0)
        pos[-1], vel[-1] = p_end, v_end  # equal to round-off; make the splice bit-exact
        if m > 1:
            other_pos = {k: _states_at(other_trajs[k], t_fine)[0] for k in other_pos}
            plan_yaw = _states_at(tr, t_fine)[2]

        problems = _check_limits(vel, acc, _velocity_envelope(v0, vmax, amax, t_fine - t_event), amax)
        margins = _margins(name, pos, ws.lo, ws.hi, sc.obstacles, other_pos, gamma)
        inner_margins = _margins(name, pos[1:-1], ws.lo, ws.hi, sc.obstacles,
                                 {k: v[1:-1] for k, v in other_pos.items()}, gamma) if n_fine > 1 else {}
        for req, rho in inner_margins.items():
            if rho < opts.min_margin_m - CHECK_TOLERANCE:
                problems.append(f"{req} margin {rho:.3g} m")
        if problems:
            return _Failure("the solution fails the independent check: " + ", ".join(problems),
                            sol.solve_time_s, False, blocked)

        acc_knots = np.vstack([acc, tr.acceleration_enu_mps2[k_rejoin][None, :]])
        yaw = plan_yaw.copy()
        yaw[-1] = tr.yaw_enu_rad[k_rejoin]
        window = Trajectory(t_fine, pos, vel, acc_knots, yaw)
        spliced = splice(tr, window)
        via = (" via a detour around " + ", ".join(repr(b.name) for b in self._detour_of(detour))
               if detour is not None else "")
        msg = (f"{name}: rejoins the plan at t={t_fine[-1]:g} s after {n_fine} steps "
               f"from t={t_event:g} s{via}; safety margin {sol.margin_m:.3g} m{_delay_text(dwells)}")
        return ReplanResult(
            ReplanStatus.OK, name, t_event, float(t_fine[-1]), window, spliced, sol.solve_time_s, 1,
            margins, sol.margin_m, msg,
            task_windows=tuple(TaskWindow(d.task, name, d.start_s, d.end_s) for d in dwells),
            task_delays_s={d.task: d.delay_s for d in dwells},
        )

    def _detours(self, p0: np.ndarray, p_end: np.ndarray, blocked: tuple[Box, ...]) -> list[np.ndarray]:
        """Waypoints around each obstacle in ``blocked``, shortest path p0 -> waypoint -> p_end first.

        Around a box: beside each of its vertical edges, and over its top when the
        workspace leaves room, each by the robustness margin plus a little.
        """
        sc = self.scenario
        clear = sc.safety.robustness_margin + 0.3
        ws_lo, ws_hi = np.asarray(sc.workspace.lo, float), np.asarray(sc.workspace.hi, float)
        out: list[tuple[float, np.ndarray]] = []
        for box in blocked:
            lo, hi = np.asarray(box.lo, float), np.asarray(box.hi, float)
            z = float(np.clip(0.5 * (p0[2] + p_end[2]), ws_lo[2] + clear, ws_hi[2] - clear))
            cands = [np.array([x, y, z]) for x in (lo[0] - clear, hi[0] + clear) for y in (lo[1] - clear, hi[1] + clear)]
            if hi[2] + clear < ws_hi[2] - sc.safety.robustness_margin:
                cands.append(np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), hi[2] + clear]))
            for w in cands:
                if np.all(w >= ws_lo) and np.all(w <= ws_hi) and all(
                        float(_box_outside(w[None, :], b)[0]) > 0 for b in sc.obstacles):
                    out.append((float(np.linalg.norm(w - p0) + np.linalg.norm(p_end - w)), w))
        out.sort(key=lambda c: c[0])
        return [w for _, w in out]

    def _detour_of(self, way: np.ndarray | None) -> list[Box]:
        """The obstacles a detour waypoint goes around (the nearest one)."""
        if way is None or not self.scenario.obstacles:
            return []
        return [min(self.scenario.obstacles, key=lambda b: float(_box_outside(way[None, :], b)[0]))]

    def _rejoin_index(self, t_rejoin: float) -> int:
        t_grid = self._traj.t_s
        k = int(np.searchsorted(t_grid, t_rejoin - 1e-9, side="left"))
        return min(k, t_grid.shape[0] - 1)

    def _on_grid(self, t_s: float) -> float:
        """``t_s`` rounded up to the plan's sampling grid [s]."""
        t0, dt = self._traj.t0_s, self.plan.dt_s
        return t0 + math.ceil((t_s - t0) / dt - 1e-9) * dt

    def _task_variants(self, t_event: float, t_rejoin: float, p0: np.ndarray,
                       v0: np.ndarray) -> list[tuple[_Dwell, ...] | str]:
        """Task schedules to try inside [t_event, t_rejoin], or why none fits.

        First the planned windows (a dwell the disturbance interrupted, with the
        vehicle pushed out of the region, is redone in full from the earliest
        arrival); then every task delayed to no earlier than its earliest
        arrival, each keeping its planned duration.
        """
        interior = [w for w in self._windows
                    if w.end_s > t_event + 1e-9 and w.start_s < t_rejoin - 1e-9 and w.task in self._regions]
        if not interior:
            return [()]
        out: list[tuple[_Dwell, ...] | str] = []
        for shift_all in (False, True):
            sched = self._schedule(interior, t_event, t_rejoin, p0, v0, shift_all)
            if sched not in out:
                out.append(sched)
        return out

    def _schedule(self, interior: list[TaskWindow], t_event: float, t_rejoin: float,
                  p0: np.ndarray, v0: np.ndarray, shift_all: bool) -> tuple[_Dwell, ...] | str:
        # Estimates only: a gust may leave |v0| above the limits the closed form needs.
        cur_t, cur_p, cur_v = t_event, p0, np.clip(v0, -self._vmax, self._vmax)
        dwells: list[_Dwell] = []
        for w in interior:
            lo, hi = (np.asarray(x, dtype=float) for x in self._regions[w.task])
            shrink = 0.25 * (hi - lo)
            aim = np.clip(cur_p, lo + shrink, hi - shrink)
            arrive = cur_t + min_time_3d(cur_p, cur_v, aim, np.zeros(3), self._vmax, self._amax)
            duration = w.end_s - w.start_s
            inside_now = bool(np.all((p0 >= lo) & (p0 <= hi)))
            if w.start_s <= t_event and not (inside_now and not shift_all):
                start = self._on_grid(max(arrive, t_event))
            elif shift_all or w.start_s < cur_t + 1e-9 or w.start_s < cur_t + min_time_to_box(
                    cur_p, cur_v, lo, hi, self._vmax, self._amax) - 1e-9:
                # Delayed: asked to, overlapping the previous dwell, or provably unreachable on time.
                start = max(w.start_s, self._on_grid(arrive))
            else:
                start = w.start_s
            end = start + duration if start != w.start_s else w.end_s
            if end > t_rejoin - 1e-9:
                return f"{w.task} cannot be done before the rejoin (needs until t={end:.2f} s)"
            dwells.append(_Dwell(w.task, start, end, start - w.start_s, lo, hi))
            cur_t, cur_p, cur_v = end, aim, np.zeros(3)
        k = self._rejoin_index(t_rejoin)
        back = min_time_3d(cur_p, cur_v, self._traj.position_enu_m[k], self._traj.velocity_enu_mps[k],
                           self._vmax, self._amax)
        if shift_all and cur_t + back > t_rejoin + 1e-9:
            return (f"{dwells[-1].task} done late leaves too little time to rejoin "
                    f"(t={cur_t:.2f} s + {back:.2f} s > {t_rejoin:g} s)")
        return tuple(dwells)


@dataclass(frozen=True, eq=False)
class _Dwell:
    """A task to do inside the window: stay in [lo, hi] over [start_s, end_s]."""

    task: str
    start_s: float
    end_s: float
    delay_s: float
    lo: np.ndarray
    hi: np.ndarray

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, _Dwell) and self.task == other.task
                and abs(self.start_s - other.start_s) < 1e-9 and abs(self.end_s - other.end_s) < 1e-9)

    def __hash__(self) -> int:
        return hash((self.task, round(self.start_s, 6), round(self.end_s, 6)))


def _delay_text(dwells: tuple[_Dwell, ...] | str) -> str:
    if isinstance(dwells, str):
        return ""
    late = [f"{d.task} {d.delay_s:+.2f} s" for d in dwells if abs(d.delay_s) > 1e-9]
    return f" with {', '.join(late)}" if late else ""


@dataclass(frozen=True)
class _Failure:
    reason: str
    solve_time_s: float
    timed_out: bool
    #: Obstacles the reference path ran through (a detour around them may work).
    blocked: tuple[Box, ...] = ()


def _bucket_sizes(n_total: int) -> tuple[int, ...]:
    """Window sizes [steps]: 16, 24, 32, 48, 64, 96, ... below the plan length, then the plan length + 1.

    Steps of 1.5x and 1.33x alternately: a window pads at most 50% (on average
    about 20%) while a whole mission needs only a dozen problems.
    """
    out: list[int] = []
    b = 16
    while b < n_total + 1:
        out.append(b)
        b = b * 3 // 2 if (b & (b - 1)) == 0 else b * 4 // 3
    out.append(n_total + 1)  # + 1: an off-grid t_event adds a knot
    return tuple(out)


def _states_at(traj: Trajectory, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, velocities and yaws of ``traj`` at ``t_s``: knots read directly, others sampled."""
    k = np.clip(np.searchsorted(traj.t_s, t_s), 0, traj.t_s.shape[0] - 1)
    on_knot = np.abs(traj.t_s[k] - t_s) < 1e-9
    pos = traj.position_enu_m[k].copy()
    vel = traj.velocity_enu_mps[k].copy()
    yaw = traj.yaw_enu_rad[k].copy()
    for i in np.nonzero(~on_knot)[0]:
        smp = traj.sample(float(t_s[i]))
        pos[i], vel[i], yaw[i] = smp.position_enu_m, smp.velocity_enu_mps, smp.yaw_enu_rad
    return pos, vel, yaw


def _detour_reference(tau: np.ndarray, p0: np.ndarray, way: np.ndarray, plan_pos: np.ndarray) -> np.ndarray:
    """A reference path from ``p0`` to the waypoint ``way`` (first 40 % of the window), then onto the plan.

    ``tau`` is each knot's fraction of the window [0, 1]; the obstacle faces are
    chosen along this path, so they lead around the obstacle instead of through it.
    """
    split = 0.4
    first = np.clip(tau / split, 0.0, 1.0)[:, None]
    s = np.clip((tau - split) / (1.0 - split), 0.0, 1.0)
    blend = (3 * s**2 - 2 * s**3)[:, None]
    towards = p0 + first * (way - p0)
    return np.where((tau <= split)[:, None], towards, way * (1.0 - blend) + plan_pos * blend)


def _pad(a: np.ndarray, rows: int) -> np.ndarray:
    out = np.empty((rows, a.shape[1]))
    out[: a.shape[0]] = a
    out[a.shape[0] :] = a[-1]
    return out


def _task_regions(scenario: Scenario) -> dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]]:
    regions = {f"target:{t.name}": (t.region.lo, t.region.hi) for t in scenario.targets}
    for blade in scenario.blades:
        for side in blade.sides:
            regions[f"blade:{side.name}"] = (side.region.lo, side.region.hi)
    return regions


def _box_faces(ref: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per reference point, the box face it is furthest outside of: normal n, offset d (n.p >= d)."""
    outside = np.concatenate([ref - hi, lo - ref], axis=1)  # (k, 6): +x, +y, +z, -x, -y, -z faces
    face = np.argmax(outside, axis=1)
    normals = np.zeros((ref.shape[0], 3))
    axis = face % 3
    sign = np.where(face < 3, 1.0, -1.0)
    normals[np.arange(ref.shape[0]), axis] = sign
    offsets = np.where(face < 3, hi[axis], -lo[axis])
    return normals, offsets


def _box_outside(points: np.ndarray, box: Box) -> np.ndarray:
    """Signed distance-like clearance of each point from ``box`` [m] (exact robustness of "not in box")."""
    lo, hi = np.asarray(box.lo, dtype=float), np.asarray(box.hi, dtype=float)
    return np.max(np.concatenate([lo - points, points - hi], axis=1), axis=1)


def _separating_normals(ref: np.ndarray, other: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """Unit normals pointing from the other vehicle to the reference (plan, then up, as fallbacks)."""
    out = np.tile(np.array([0.0, 0.0, 1.0]), (ref.shape[0], 1))
    for cand in (plan - other, ref - other):  # later candidates win where usable
        nrm = np.linalg.norm(cand, axis=1)
        ok = nrm > 1e-6
        out[ok] = cand[ok] / nrm[ok, None]
    return out


def _integrate(acc: np.ndarray, h: np.ndarray, p0: np.ndarray, v0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The double integrator from (p0, v0) under piecewise-constant ``acc``."""
    n = acc.shape[0]
    pos = np.empty((n + 1, 3))
    vel = np.empty((n + 1, 3))
    pos[0], vel[0] = p0, v0
    for k in range(n):
        pos[k + 1] = pos[k] + vel[k] * h[k] + acc[k] * (h[k] ** 2 / 2)
        vel[k + 1] = vel[k] + acc[k] * h[k]
    return pos, vel


def _exact_rejoin(acc: np.ndarray, h: np.ndarray, p0: np.ndarray, v0: np.ndarray,
                  p_end: np.ndarray, v_end: np.ndarray) -> np.ndarray:
    """``acc`` with the least-norm correction that makes the end state exactly (p_end, v_end).

    The solver meets the rejoin equality to its tolerance (~1e-8); the end
    state is linear in the accelerations, so one projection per axis closes it.
    """
    remaining = np.concatenate([np.cumsum(h[::-1])[::-1][1:], [0.0]])  # time after step k
    m = np.vstack([h**2 / 2 + h * remaining, h])  # (2, n): d(p_end, v_end)/d a_k per axis
    pos, vel = _integrate(acc, h, p0, v0)
    err = np.vstack([p_end - pos[-1], v_end - vel[-1]])  # (2, 3)
    gram = m @ m.T
    if abs(np.linalg.det(gram)) < 1e-18:
        # One step only: it cannot fix both; the velocity row alone.
        corr = np.outer(m[1] / max(float(m[1] @ m[1]), 1e-18), err[1])
    else:
        corr = m.T @ np.linalg.solve(gram, err)
    return acc + corr


def _velocity_envelope(v0: np.ndarray, vmax: np.ndarray, amax: np.ndarray, elapsed_s: np.ndarray) -> np.ndarray:
    """Per-axis speed bound [m/s] at each elapsed time: vmax, or the braking line from |v0|."""
    brake = np.abs(np.asarray(v0, dtype=float))[None, :] - np.asarray(amax)[None, :] * np.asarray(elapsed_s)[:, None]
    return np.maximum(np.asarray(vmax, dtype=float)[None, :], brake + 1e-9)


def _check_limits(vel: np.ndarray, acc: np.ndarray, vmax: np.ndarray, amax: np.ndarray) -> list[str]:
    """Excess over the relaxed limits; ``vmax`` may be (3,) or one row per sample."""
    out: list[str] = []
    vmax_rows = np.broadcast_to(vmax, vel.shape)
    v_excess = float(np.max(np.abs(vel[1:]) - vmax_rows[1:]))
    if v_excess > CHECK_TOLERANCE:
        out.append(f"velocity exceeds the relaxed limit by {v_excess:.3g} m/s")
    a_excess = float(np.max(np.abs(acc) - amax)) if acc.size else 0.0
    if a_excess > CHECK_TOLERANCE:
        out.append(f"acceleration exceeds the relaxed limit by {a_excess:.3g} m/s^2")
    return out


def _margins(vehicle: str, pos: np.ndarray, ws_lo: tuple[float, float, float],
             ws_hi: tuple[float, float, float], obstacles: tuple, others: Mapping[str, np.ndarray],
             gamma: float) -> dict[str, float]:
    """Exact robustness [m] of the safety requirements over the knots ``pos``."""
    if pos.shape[0] == 0:
        return {}
    lo, hi = np.asarray(ws_lo, float), np.asarray(ws_hi, float)
    out = {f"workspace:{vehicle}": float(np.min(np.minimum(pos - lo, hi - pos)))}
    if obstacles:
        per_box = [np.max(np.concatenate([np.asarray(b.lo) - pos, pos - np.asarray(b.hi)], axis=1), axis=1)
                   for b in obstacles]
        out[f"obstacles:{vehicle}"] = float(np.min(per_box))
    for other, op in others.items():
        out[f"separation:{vehicle}-{other}"] = float(np.min(np.linalg.norm(pos - op, axis=1)) - gamma)
    return out


def _explain(status: str) -> str:
    if status == "Infeasible_Problem_Detected":
        return "no trajectory meets the rejoin state within the relaxed limits and the safety constraints"
    if status == "Maximum_Iterations_Exceeded":
        return "IPOPT did not converge"
    return "IPOPT failed"
