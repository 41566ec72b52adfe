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

Task boxes are tightened by a task margin where the geometry allows it (so a
flown dwell can be verified, not only skim the box edge), with the plain box
as the fallback; near the end, when the plan's end state is out of reach, the
window ends at rest in (or as close as it can to) the home box instead of
failing (docs/replanner.md, "Task margins" and "Near the end").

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
from planning.geometry import box_inside_margin, box_outside_margin
from planning.min_time import min_time_3d
from planning.plan import Plan
from planning.replan_problem import ProblemInputs, ProblemSolution, ProblemWeights, ReplanProblem
from planning.replan_schedule import Scheduler, delay_text, detour_of, detours, task_regions
from planning.replan_window import (
    TIGHTEN_M,
    Dwell,
    Reference,
    WindowBounds,
    WindowKnots,
    obstacle_rows,
    pad,
    reference_path,
    separation_rows,
    states_at,
    velocity_envelope,
    window_bounds,
    window_knots,
)
from planning.requirements import RequirementId, RequirementKind
from planning.scenario import Box, Scenario
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory, splice

#: Slack [m/s, m/s^2, m] granted to solver round-off when checking a solution.
CHECK_TOLERANCE = 1e-5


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
        task_margin_m: how far inside each task box a replanned dwell stays [m]
            (per axis, at most just under half the box; less when provably out
            of reach, the plain box when the tightened one is infeasible);
            None means the scenario's ``safety.robustness_margin`` (zeta).
            :meth:`Replanner.replan` may ask for more (the estimate's accuracy).
        end_box: when the plan's end state is out of reach, fly into the home
            box instead (still every safety constraint) rather than fail.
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
    task_margin_m: float | None = None
    end_box: bool = True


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
        task_margin_m: the least margin [m] the window's task boxes (dwells, the
            end box) were tightened by: 0 for the plain boxes, NaN without any.
        rejoins_plan: False when the window does not end on the plan's end
            state but in the home box (that state was out of reach in time).
        home_margin_m: when not ``rejoins_plan``, how far inside the home box
            the window ends at rest [m] (negative: it could not reach the box in
            time either and ends that far outside, as close as it can); else NaN.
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
    task_margin_m: float = math.nan
    rejoins_plan: bool = True
    home_margin_m: float = math.nan

    @property
    def ok(self) -> bool:
        """Whether the replan is usable."""
        return self.status is ReplanStatus.OK


class Replanner:
    """Replans one vehicle of a fleet plan from a disturbed state (section 4.3).

    Not safe for concurrent calls on one instance (each vehicle gets its own).
    About 400 lines: it keeps one call's control flow in one place (rejoin
    candidates, task schedules and margins, detours, the home box near the end, one attempt and its
    independent check);
    the numbers of a window are :mod:`planning.replan_window`'s, the schedules and
    detours :mod:`planning.replan_schedule`'s, the problem :mod:`planning.replan_problem`'s.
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
        self._scheduler = Scheduler(self._traj, self._windows, task_regions(scenario), self._vmax, self._amax,
                                    plan.dt_s)
        self._margin_caps = _plan_margins(self._traj, self._windows, task_regions(scenario),
                                          self._spec.home_region)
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
        task_margin_m: float | None = None,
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
            task_margin_m: how far inside its task boxes the vehicle should dwell [m]
                (e.g. what its estimate can verify); at least the options' margin.

        The rejoin candidates are tried nearest first, each with its task
        schedules; then detours around an obstacle a reference ran through. The
        call is bounded in time (``options.time_budget_s``, a real-time
        requirement of flight, see :mod:`planning.replan_problem`).
        Never raises for a normal infeasibility: the status says what happened.
        """
        p0 = np.asarray(pos_enu_m, dtype=float).reshape(3)
        v0 = np.asarray(vel_enu_mps, dtype=float).reshape(3)
        t_event = float(t_event_s)
        if not (math.isfinite(separation_margin_m) and separation_margin_m >= 0):
            raise PlanningError(f"replanner: separation_margin_m must be finite and >= 0, got {separation_margin_m}")
        if not (np.all(np.isfinite(p0)) and np.all(np.isfinite(v0)) and math.isfinite(t_event)):
            return self._fail(ReplanStatus.INFEASIBLE, t_event, math.nan, 0.0, 0,
                              "the current state or event time is not finite")
        candidates = self.rejoin_candidates(t_event)
        if t_event < self._traj.t0_s - 1e-9 or not candidates:
            return self._fail(ReplanStatus.INFEASIBLE, t_event, math.nan, 0.0, 0,
                              f"t_event={t_event:g} s leaves no rejoin point on {self.vehicle}'s plan "
                              f"[{self._traj.t0_s:g}, {self._traj.t_end_s:g}] s")
        if task_margin_m is not None and not (math.isfinite(task_margin_m) and task_margin_m >= 0):
            raise PlanningError(f"replanner: task_margin_m must be finite and >= 0, got {task_margin_m}")
        other_trajs = {n: (others or {}).get(n, self.plan.vehicles[n].trajectory) for n in self._others}
        base_margin = (self.options.task_margin_m if self.options.task_margin_m is not None
                       else self.scenario.safety.robustness_margin)
        call = _Call(t_event, p0, v0, other_trajs, separation_margin_m, max(base_margin, task_margin_m or 0.0))
        tried = candidates[: max(1, self.options.max_rejoin_attempts)]
        done = self._rejoin_attempts(call, tried)
        if done is None:
            done = self._detour_attempts(call)
        if done is None and self.options.end_box and abs(tried[-1] - self._traj.t_end_s) < 1e-9:
            done = self._end_box_attempts(call)
        if done is not None:
            return done
        return self._fail(ReplanStatus.INFEASIBLE, t_event, call.last_t, call.spent, call.attempts,
                          f"no safe replan for {self.vehicle}: " + "; ".join(self._start_problems(p0) + call.reasons))

    def _rejoin_attempts(self, call: _Call, candidates: tuple[float, ...]) -> ReplanResult | None:
        """Each rejoin candidate in reach, with each task schedule: the first success, a timeout, or None."""
        for t_rejoin in candidates:
            call.last_t = t_rejoin
            k_rejoin = self._rejoin_index(t_rejoin)
            # A lower bound even when a gust left |v0| above the limits (min_time widens them).
            need = min_time_3d(call.p0, call.v0, self._traj.position_enu_m[k_rejoin],
                               self._traj.velocity_enu_mps[k_rejoin], self._vmax, self._amax)
            if need > t_rejoin - call.t_event + 1e-9:
                call.reasons.append(f"rejoin at t={t_rejoin:g} s: out of reach (needs at least {need:.2f} s "
                                    f"under the relaxed limits, {t_rejoin - call.t_event:.2f} s left)")
                continue
            for variant in self._scheduler.variants(call.t_event, t_rejoin, k_rejoin, call.p0, call.v0):
                if isinstance(variant, str):
                    call.reasons.append(f"rejoin at t={t_rejoin:g} s: {variant}")
                    continue
                outcome = self._with_margin(call, t_rejoin, variant, None)
                if outcome is None:
                    return self._fail(ReplanStatus.TIMEOUT, call.t_event, call.last_t, call.spent, call.attempts,
                                      f"time budget {self.options.time_budget_s:g} s spent; "
                                      + "; ".join(call.reasons))
                if isinstance(outcome, _Failure) and outcome.blocked and not outcome.timed_out:
                    call.blocked_seen.append((t_rejoin, variant, outcome.blocked))
                if isinstance(outcome, ReplanResult):
                    earlier = (f" (nearer rejoin points or schedules failed: {'; '.join(call.reasons)})"
                               if call.reasons else "")
                    return replace(outcome, solve_time_s=call.spent, attempts=call.attempts,
                                   message=outcome.message + earlier)
                call.reasons.append(f"rejoin at t={t_rejoin:g} s{delay_text(variant)}: {outcome.reason}")
                if outcome.timed_out:
                    return self._fail(ReplanStatus.TIMEOUT, call.t_event, t_rejoin, call.spent, call.attempts,
                                      "; ".join(call.reasons))
        return None

    def _detour_attempts(self, call: _Call) -> ReplanResult | None:
        """Every candidate failed and some reference ran through an obstacle (the vehicle was pushed past
        the face the plan used): detours around it, nearest first, with what is left of the budget."""
        for t_rejoin, variant, blocked in reversed(call.blocked_seen):
            k_rejoin = self._rejoin_index(t_rejoin)
            for way in detours(self.scenario, call.p0, self._traj.position_enu_m[k_rejoin],
                               blocked)[: self.options.max_detours]:
                outcome = self._with_margin(call, t_rejoin, variant, way)
                if outcome is None:
                    break
                if isinstance(outcome, ReplanResult):
                    return replace(outcome, solve_time_s=call.spent, attempts=call.attempts,
                                   message=outcome.message + f" (without the detour: {'; '.join(call.reasons)})")
                call.reasons.append(f"rejoin at t={t_rejoin:g} s via a detour: {outcome.reason}")
        return None

    def _end_box_attempts(self, call: _Call) -> ReplanResult | None:
        """The plan's end state is out of reach in time (or every window to it failed): a window that
        ends at rest in the home box instead, with every safety constraint, rather than a hold that
        misses home. Said so in the result (``rejoins_plan`` False, the message)."""
        t_end = self._traj.t_end_s
        k_end = self._traj.t_s.shape[0] - 1
        home = self._spec.home_region
        box = (np.asarray(home.lo, dtype=float), np.asarray(home.hi, dtype=float))
        for variant in self._scheduler.variants(call.t_event, t_end, k_end, call.p0, call.v0):
            if isinstance(variant, str):
                continue
            outcome = self._with_margin(call, t_end, variant, None, box)
            if outcome is None:
                return None
            if isinstance(outcome, ReplanResult):
                return replace(outcome, solve_time_s=call.spent, attempts=call.attempts,
                               message=outcome.message + f" (the plan's end state: {'; '.join(call.reasons)})")
            call.reasons.append(f"into the home box by t={t_end:g} s{delay_text(variant)}: {outcome.reason}")
            grown = self._home_within_reach(call, box)
            if grown is None or call.spent > self.options.time_budget_s / 2:
                continue
            outcome = self._counted(call, t_end, variant, None, 0.0, grown)
            if isinstance(outcome, ReplanResult):
                return replace(outcome, solve_time_s=call.spent, attempts=call.attempts,
                               message=outcome.message + f" (the plan's end state: {'; '.join(call.reasons)})")
            call.reasons.append(f"towards the home box by t={t_end:g} s: {outcome.reason}")
        return None

    def _home_within_reach(self, call: _Call, box: tuple[np.ndarray, np.ndarray]
                           ) -> tuple[np.ndarray, np.ndarray] | None:
        """The home box grown just enough (closed form, plus 10 % and 5 cm for the solve) that the vehicle
        can be at rest in it by the plan's end; None when the box itself is in reach or no growth helps
        (it cannot even stop in time)."""
        avail = self._traj.t_end_s - call.t_event
        lo, hi = box
        p0, v0 = call.p0, call.v0
        stop = p0 + v0 * np.abs(v0) / (2.0 * self._amax)

        def need(grow: float) -> float:
            target = np.clip(stop, lo - grow, hi + grow)
            return min_time_3d(p0, v0, target, np.zeros(3), self._vmax, self._amax)

        far = float(np.max(np.maximum(np.maximum(lo - stop, stop - hi), 0.0)))
        if need(0.0) <= avail or need(far) > avail:
            return None
        ok, bad = far, 0.0
        for _ in range(10):
            mid = 0.5 * (ok + bad)
            ok, bad = (mid, bad) if need(mid) <= avail else (ok, mid)
        grow = min(far, 1.1 * ok + 0.05)
        return lo - grow, hi + grow

    def _with_margin(self, call: _Call, t_rejoin: float, dwells: tuple[Dwell, ...], detour: np.ndarray | None,
                     end_box: tuple[np.ndarray, np.ndarray] | None = None) -> ReplanResult | _Failure | None:
        """The window with its task boxes tightened by the call's task margin, else with the plain boxes
        (today's window) when that fails; None when the time budget allows no (further) solve."""
        outcome: ReplanResult | _Failure | None = None
        for margin in (call.task_margin_m, 0.0) if call.task_margin_m > 0 else (0.0,):
            # A solve may take half the budget: start one only while it fits.
            if call.spent > self.options.time_budget_s / 2:
                return outcome
            outcome = self._counted(call, t_rejoin, dwells, detour, margin, end_box)
            if isinstance(outcome, ReplanResult) or outcome.timed_out or not outcome.tightened:
                return outcome  # a window without a tightened box would only be solved again
        return outcome

    def _counted(self, call: _Call, t_rejoin: float, dwells: tuple[Dwell, ...], detour: np.ndarray | None,
                 task_margin_m: float = 0.0, end_box: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> ReplanResult | _Failure:
        """One :meth:`_attempt`, counted in ``call`` (attempts, solve time)."""
        call.attempts += 1
        outcome = self._attempt(call.t_event, t_rejoin, call.p0, call.v0, call.others, dwells,
                                call.separation_margin_m, detour, task_margin_m, end_box)
        call.spent += outcome.solve_time_s
        return outcome

    def _start_problems(self, p0: np.ndarray) -> list[str]:
        """What is already wrong with the start state (it is measured, so no replan can fix it)."""
        out: list[str] = []
        ws = self.scenario.workspace
        if not ws.contains(p0):
            out.append(f"the vehicle is outside the workspace at {np.round(p0, 2).tolist()}")
        for box in self.scenario.obstacles:
            if float(box_outside_margin(p0, box.lo, box.hi)[0]) < 0:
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

    def _inputs(self, knots: WindowKnots, ref: Reference, bounds: WindowBounds, v0: np.ndarray,
                others: Mapping[str, Trajectory], gamma: float, free_end: bool = False
                ) -> tuple[ProblemInputs, dict[str, np.ndarray]]:
        """The problem's numbers for one window, and the others' positions at its knots (the safety rows
        cover the last knot too when it is ``free_end``: not the plan's own state)."""
        sc, opts, n = self.scenario, self.options, knots.n_steps
        obs_normal, obs_offset = obstacle_rows(sc.obstacles, ref.pos, n, self._n_obstacle_rows, free_end)
        sep_normal, sep_offset, other_pos = separation_rows({o: others[o] for o in self._others}, knots.t_knots,
                                                            ref, gamma, n, free_end)
        cap = opts.margin_cap_m if opts.margin_cap_m is not None else sc.safety.robustness_margin
        floor = opts.min_margin_m + TIGHTEN_M + knots.slack_m
        ref_pad = pad(ref.pos, n + 1)
        guess_vel = pad(ref.plan_vel + ref.fade[:, None] * (v0 - ref.plan_vel[0]), n + 1)
        guess_vel[knots.n_win:] = self._traj.velocity_enu_mps[knots.k_rejoin]
        inputs = ProblemInputs(
            h_s=knots.step_lengths(), ref_enu_m=ref_pad, guess_pos_enu_m=ref_pad, guess_vel_enu_mps=guess_vel,
            pos_lo_enu_m=bounds.pos_lo, pos_hi_enu_m=bounds.pos_hi, vel_lo_enu_mps=bounds.vel_lo,
            vel_hi_enu_mps=bounds.vel_hi, acc_lo_enu_mps2=bounds.acc_lo, acc_hi_enu_mps2=bounds.acc_hi,
            obs_normal=obs_normal, obs_offset_m=obs_offset, sep_normal=sep_normal, sep_offset_m=sep_offset,
            margin_lo_m=floor, margin_hi_m=max(cap, floor),
        )
        return inputs, other_pos

    def _attempt(
        self,
        t_event: float,
        t_rejoin: float,
        p0: np.ndarray,
        v0: np.ndarray,
        other_trajs: Mapping[str, Trajectory],
        dwells: tuple[Dwell, ...],
        separation_margin_m: float = 0.0,
        detour: np.ndarray | None = None,
        task_margin_m: float = 0.0,
        end_box: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> ReplanResult | _Failure:
        """One solve of the window ``t_event -> t_rejoin`` with the schedule ``dwells`` (and a ``detour``
        waypoint), its task boxes (and the ``end_box`` the window ends in instead of the rejoin
        position) tightened by ``task_margin_m``, checked independently (:meth:`_checked`)."""
        sc, tr = self.scenario, self._traj
        knots = window_knots(tr.t_s, t_event, self._rejoin_index(t_rejoin), self._block, self._amax, self._buckets)
        if isinstance(knots, str):
            return _Failure(knots, 0.0, False)
        prob = self._problem(knots.n_steps)
        p_end, v_end = tr.position_enu_m[knots.k_rejoin], tr.velocity_enu_mps[knots.k_rejoin]
        ref = reference_path(tr, knots, p0, detour)
        blocked = tuple(b for b in sc.obstacles
                        if float(np.min(box_outside_margin(ref.pos[1:-1], b.lo, b.hi), initial=np.inf)) < 0)
        # Task requirements inside the window: stay in the task's box over its (possibly delayed)
        # window, widened by one block so the dwell's samples between knots lie between two constrained knots.
        bounds = window_bounds(knots, p0, v0, p_end, v_end, self._vmax, self._amax, dwells, sc.workspace,
                               (self._block - 1) * self.plan.dt_s + 1e-9, task_margin_m, end_box, self._margin_caps)
        if isinstance(bounds, str):
            return _Failure(bounds, 0.0, False)
        gamma = sc.safety.min_separation_m + separation_margin_m
        inputs, other_pos = self._inputs(knots, ref, bounds, v0, other_trajs, gamma, end_box is not None)
        sol = prob.solve(inputs)
        if not sol.solved:
            why = "IPOPT ran out of time" if sol.timed_out else _explain(sol.status)
            return _Failure(f"{why} ({sol.status}, {sol.iterations} iterations)", sol.solve_time_s, sol.timed_out,
                            blocked, bounds.tightened)
        return self._checked(knots, ref, sol, p0, v0, other_trajs, other_pos, dwells, gamma, detour, blocked,
                             bounds)

    def _checked(self, knots: WindowKnots, ref: Reference, sol: ProblemSolution, p0: np.ndarray, v0: np.ndarray,
                 other_trajs: Mapping[str, Trajectory], other_pos: dict[str, np.ndarray],
                 dwells: tuple[Dwell, ...], gamma: float, detour: np.ndarray | None,
                 blocked: tuple[Box, ...], bounds: WindowBounds) -> ReplanResult | _Failure:
        """The solution back on the plan's grid (each fine step holds its block's acceleration, the
        rejoin closed exactly), checked in numpy (limits, safety margins) and spliced into the plan.

        A window that ends in a box (``bounds``' last position is a box, not a point) is closed on
        the solver's end position clipped into that box."""
        sc, opts, name, tr = self.scenario, self.options, self.vehicle, self._traj
        t_fine, t_event, n_fine = knots.t_fine, knots.t_fine[0], knots.n_fine
        p_end, v_end = tr.position_enu_m[knots.k_rejoin], tr.velocity_enu_mps[knots.k_rejoin]
        h_fine = np.diff(t_fine)
        block_of = np.searchsorted(knots.cidx, np.arange(n_fine), side="right") - 1
        end_lo, end_hi = bounds.pos_lo[-1], bounds.pos_hi[-1]
        in_box = bool(np.any(end_hi - end_lo > 1e-9))
        if in_box:
            p_end = np.clip(_integrate(sol.acc_enu_mps2[: knots.n_win][block_of], h_fine, p0, v0)[0][-1],
                            end_lo, end_hi)
        acc = _exact_rejoin(sol.acc_enu_mps2[: knots.n_win][block_of], h_fine, p0, v0, p_end, v_end)
        pos, vel = _integrate(acc, h_fine, p0, v0)
        pos[-1], vel[-1] = p_end, v_end  # equal to round-off; make the splice bit-exact
        plan_yaw = ref.plan_yaw
        if self._block > 1:
            other_pos = {k: states_at(other_trajs[k], t_fine)[0] for k in other_pos}
            plan_yaw = states_at(tr, t_fine)[2]
        ws = sc.workspace
        problems = _check_limits(vel, acc, velocity_envelope(v0, self._vmax, self._amax, t_fine - t_event),
                                 self._amax)
        margins = _margins(name, pos, ws.lo, ws.hi, sc.obstacles, other_pos, gamma)
        # The rejoin sample is the plan's own (checked with the plan); a window's own end is checked too.
        last = None if in_box else -1
        inner_margins = _margins(name, pos[1:last], ws.lo, ws.hi, sc.obstacles,
                                 {k: v[1:last] for k, v in other_pos.items()}, gamma) if n_fine > 1 or in_box else {}
        problems += [f"{req} margin {rho:.3g} m" for req, rho in inner_margins.items()
                     if rho < opts.min_margin_m - CHECK_TOLERANCE]
        if problems:
            return _Failure("the solution fails the independent check: " + ", ".join(problems),
                            sol.solve_time_s, False, blocked, bounds.tightened)
        yaw = plan_yaw.copy()
        yaw[-1] = tr.yaw_enu_rad[knots.k_rejoin]
        window = Trajectory(t_fine, pos, vel, np.vstack([acc, tr.acceleration_enu_mps2[knots.k_rejoin][None, :]]), yaw)
        via = (" via a detour around " + ", ".join(repr(b.name) for b in detour_of(sc, detour))
               if detour is not None else "")
        tasks = (f"; task margin {bounds.task_margin_m:.2f} m" if math.isfinite(bounds.task_margin_m) else "")
        inside = math.nan
        if in_box:
            home = self._spec.home_region
            inside = float(box_inside_margin(pos[-1][None, :], home.lo, home.hi)[0])
            where = (f"flies into its home box instead (at rest {inside:.2f} m inside it" if inside >= 0 else
                     f"cannot reach its home box in time either: flies towards it (at rest {-inside:.2f} m "
                     f"outside it")
            msg = (f"{name}: cannot rejoin the plan's end state in time; {where} at t={t_fine[-1]:g} s) after "
                   f"{n_fine} steps from t={t_event:g} s{via}; safety margin {sol.margin_m:.3g} m{tasks}"
                   f"{delay_text(dwells)}")
        else:
            msg = (f"{name}: rejoins the plan at t={t_fine[-1]:g} s after {n_fine} steps "
                   f"from t={t_event:g} s{via}; safety margin {sol.margin_m:.3g} m{tasks}{delay_text(dwells)}")
        return ReplanResult(
            ReplanStatus.OK, name, t_event, float(t_fine[-1]), window, splice(tr, window), sol.solve_time_s, 1,
            margins, sol.margin_m, msg,
            task_windows=tuple(TaskWindow(d.task, name, d.start_s, d.end_s) for d in dwells),
            task_delays_s={d.task: d.delay_s for d in dwells},
            task_margin_m=bounds.task_margin_m, rejoins_plan=not in_box, home_margin_m=inside,
        )

    def _rejoin_index(self, t_rejoin: float) -> int:
        t_grid = self._traj.t_s
        k = int(np.searchsorted(t_grid, t_rejoin - 1e-9, side="left"))
        return min(k, t_grid.shape[0] - 1)


@dataclass(eq=False)
class _Call:
    """The state of one :meth:`Replanner.replan` call over its attempts (mutable, call-local)."""

    t_event: float
    p0: np.ndarray
    v0: np.ndarray
    others: Mapping[str, Trajectory]
    separation_margin_m: float
    task_margin_m: float = 0.0
    spent: float = 0.0
    attempts: int = 0
    last_t: float = math.nan
    reasons: list[str] = field(default_factory=list)
    blocked_seen: list[tuple[float, tuple[Dwell, ...], tuple[Box, ...]]] = field(default_factory=list)


@dataclass(frozen=True)
class _Failure:
    reason: str
    solve_time_s: float
    timed_out: bool
    #: Obstacles the reference path ran through (a detour around them may work).
    blocked: tuple[Box, ...] = ()
    #: Whether the attempt's task boxes were tightened (else it was the plain window).
    tightened: bool = False


def _plan_margins(traj: Trajectory, windows: tuple[TaskWindow, ...], regions: Mapping[str, tuple],
                  home: Box) -> dict[str, np.ndarray]:
    """Per task (``""``: the home box at the plan's end), how far inside its box the plan stays on each
    axis over its planned window [m]: the most a replanned dwell is asked to keep (the plan shows
    that much can be flown; more would only cost solves that fail)."""
    out: dict[str, np.ndarray] = {}
    pos, t = traj.position_enu_m, traj.t_s
    for w in windows:
        if w.task not in regions:
            continue
        lo, hi = (np.asarray(x, dtype=float) for x in regions[w.task])
        during = pos[(t >= w.start_s - 1e-9) & (t <= w.end_s + 1e-9)]
        if during.shape[0]:
            out[w.task] = np.clip(np.min(np.minimum(during - lo, hi - during), axis=0), 0.0, None)
    end = pos[-1]
    out[""] = np.clip(np.minimum(end - np.asarray(home.lo, dtype=float), np.asarray(home.hi, dtype=float) - end),
                      0.0, None)
    return out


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
    out = {str(RequirementId(RequirementKind.WORKSPACE, vehicle)): float(np.min(box_inside_margin(pos, ws_lo, ws_hi)))}
    if obstacles:
        out[str(RequirementId(RequirementKind.OBSTACLES, vehicle))] = float(
            min(np.min(box_outside_margin(pos, b.lo, b.hi)) for b in obstacles))
    for other, op in others.items():
        out[str(RequirementId.separation(vehicle, other))] = float(np.min(np.linalg.norm(pos - op, axis=1)) - gamma)
    return out


def _explain(status: str) -> str:
    if status == "Infeasible_Problem_Detected":
        return "no trajectory meets the rejoin state within the relaxed limits and the safety constraints"
    if status == "Maximum_Iterations_Exceeded":
        return "IPOPT did not converge"
    return "IPOPT failed"
