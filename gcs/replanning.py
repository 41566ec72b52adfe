"""Fleet-aware replanning: solve on a worker, check against the whole fleet at swap time, swap atomically.

One replan of one vehicle, on its worker thread:

1. the solve, against the other vehicles' *current* references, with the
   separation widened by their tracking margins;
2. under the fleet's swap lock (so two vehicles replanning at once are
   serialised at the only moment that matters), the result is checked again
   against every other vehicle's reference *now* and where it was last
   measured (:func:`planning.fleet_check.window_conflicts`), and swapped in
   by :meth:`~gcs.vehicle_state.VehicleMachine.set_reference`, which refuses a
   window that already started or a vehicle that left the replanning state;
3. a refused swap is retried from the vehicle's newest trusted state (a late
   window, a conflict with a replan that landed meanwhile), at most
   ``attempts`` times (a late window's retry starts further ahead:
   :meth:`~gcs.replan_trigger.ReplanTrigger.late_retry_lead_s`); then, or when no safe replan exists,
   a vehicle still within the plan's robustness margin of its reference (and
   in conflict with nobody) keeps flying it and replans again if it deviates;
   any other vehicle holds
   at a safe point near where it was last *trusted* to be (inside the
   workspace, clear of the obstacles), and every other vehicle whose
   reference passes too close to that hold is told and replans around it
   (or holds itself).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from gcs.flight_log import ReplanRecord
from gcs.vehicle_state import PendingSwap, SwapRefused, VehicleMachine, VehicleState
from planning.fleet_check import (
    OtherVehicle,
    hold_point_problems,
    safe_hold_point,
    window_conflicts,
)
from planning.scenario import Scenario
from planning.trajectory import Trajectory, splice_window

if TYPE_CHECKING:
    from gcs.executor import MissionExecutor

log = logging.getLogger(__name__)


class ReplannerLike(Protocol):
    """What the coordinator needs of a replanner (:class:`planning.replanner.Replanner`)."""

    def replan(self, t_event_s: float, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, *,
               others: Mapping[str, Trajectory] | None = None, separation_margin_m: float = 0.0,
               task_margin_m: float | None = None) -> Any:
        """A result with ``status`` (``OK`` when usable), ``trajectory`` (the new window,
        None unless OK), ``message`` and optionally ``solve_time_s`` and ``rejoins_plan``."""
        ...


def hold_trajectory(t_s: float, pos_enu_m: np.ndarray, yaw_enu_rad: float, horizon_s: float) -> Trajectory:
    """Stay at ``pos_enu_m`` from mission time ``t_s`` on (zero velocity)."""
    t = np.array([t_s, max(horizon_s, t_s) + 1.0])
    p = np.tile(np.asarray(pos_enu_m, dtype=float), (2, 1))
    return Trajectory(t, p, np.zeros((2, 3)), np.zeros((2, 3)), np.full(2, yaw_enu_rad))


def _status_text(status: Any) -> str:
    return str(getattr(status, "value", getattr(status, "name", status))).lower()


@dataclass(frozen=True)
class _Job:
    t_event_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    #: When the vehicle measured the sample that triggered it [clock s]: the latency counts from here.
    measured_s: float


class ReplanCoordinator:
    """The replanning half of the fleet coordinator (see the module docstring).

    Args:
        fleet: the executor (clock, machines, streamer, log, options, event()).
        attempts: solves per replan before the vehicle holds.
    """

    def __init__(self, fleet: MissionExecutor, attempts: int = 3) -> None:
        self.fleet = fleet
        self.attempts = attempts

    @property
    def scenario(self) -> Scenario:
        return self.fleet.scenario

    def task_margin_m(self) -> float:
        """How far inside its task boxes a replanned dwell should stay [m]: twice the verdict's resolution
        (the fleet's largest reported 1-sigma accuracy, 3-D): one to let the estimate verify the
        margin, one for a tracking error of the same order (PX4 SIH: 0.44 m accuracy, 0.3-0.5 m
        tracking). The replanner keeps at least the scenario's zeta and at most just under half a box."""
        return 2.0 * max((o.accuracy.position_m for o in self.fleet.runs.values()), default=0.0)

    # ------------------------------------------------------------------ fleet views
    def others_view(self, name: str) -> dict[str, OtherVehicle]:
        """Every other vehicle's current reference, tracking margin and last trusted state."""
        f = self.fleet
        out: dict[str, OtherVehicle] = {}
        for n, o in f.runs.items():
            if n == name or o.in_states(VehicleState.LANDED):
                continue
            err = o.error_m if math.isfinite(o.error_m) else 0.0
            margin = max(f.trigger.threshold_m(o), err)
            measured = None
            if o.trusted is not None and f.t0 is not None:
                tm, pm, vm = o.trusted
                measured = (tm, pm, vm)
            amax = float(np.linalg.norm(self.scenario.vehicle(n).replan_max_acceleration_mps2))
            out[n] = OtherVehicle(o.reference, margin, measured, amax)
        return out

    def conflicts(self, name: str, candidate: Trajectory, t_from_s: float) -> list[str]:
        """Conflicts of ``candidate`` (``name``'s new reference) with the fleet from ``t_from_s`` to the end."""
        horizon = self.scenario.timing.horizon_s + self.fleet.options.hold_at_end_s
        return window_conflicts(name, candidate, self.others_view(name), self.scenario.safety.min_separation_m,
                                t_from_s, horizon)

    # ------------------------------------------------------------------ the job (worker thread)
    def run(self, r: VehicleMachine, job: _Job) -> None:
        """One replan of ``r`` (worker thread): never raises."""
        f = self.fleet
        try:
            self._run(r, job)
        except Exception as exc:  # a bug here must never take the flight (or the worker) down
            log.exception("replan job failed")
            f.safe_event(f"{r.name}: replan handling failed ({type(exc).__name__}: {exc}); it holds", "ERROR")
            try:
                self.hold(r, f"replan handling failed: {type(exc).__name__}")
            except Exception:
                log.exception("holding after a failed replan failed")
        # No cleanup of the state here: once this job swapped (MISSION) the receive thread
        # may already have started the next replan (REPLANNING again), which is not ours.

    def _run(self, r: VehicleMachine, job: _Job) -> None:
        f = self.fleet
        late_in_a_row = 0
        for attempt in range(1, self.attempts + 1):
            if not r.in_states(VehicleState.REPLANNING) or f.phase != "mission":
                return
            others_view = self.others_view(r.name)
            others = {n: o.reference for n, o in others_view.items()}
            margin = max((o.tracking_margin_m for o in others_view.values()), default=0.0)
            t_start = time.perf_counter()
            c_start = f.clock.now()
            note = ""
            try:
                result = f.replanners[r.name].replan(job.t_event_s, job.pos_enu_m, job.vel_enu_mps,
                                                     others=others, separation_margin_m=margin,
                                                     task_margin_m=self.task_margin_m())
                status = _status_text(result.status)
                window: Trajectory | None = result.trajectory if status == "ok" else None
                message = str(getattr(result, "message", ""))
                if window is not None and not getattr(result, "rejoins_plan", True):
                    home_m = float(getattr(result, "home_margin_m", math.nan))
                    where = ("it flies into its home box instead" if not home_m < 0 else
                             f"it cannot reach its home box in time either and flies towards it "
                             f"(ends {-home_m:.2f} m outside it)")
                    note = f"; its plan's end state is out of reach in time: {where}, keeping every safety constraint"
            except Exception as exc:  # a replanner bug must never take the flight down
                log.exception("replanner raised")
                window, status, message = None, "error", f"{type(exc).__name__}: {exc}"
            compute_s = time.perf_counter() - t_start
            compute_clock_s = f.clock.now() - c_start
            f.trigger.note_compute(compute_clock_s)
            if window is None:
                self._record(r, job, status, compute_s, None, message, None)
                self.fail(r, f"no safe replan ({status}: {message})")
                return
            refused = self._swap(r, job, window, compute_s, message, note)
            if refused is None:
                return
            self._record(r, job, "discarded", compute_s, None, f"{refused}; {message}", None)
            if not r.in_states(VehicleState.REPLANNING) or f.phase != "mission":
                return
            late_in_a_row = late_in_a_row + 1 if refused.startswith("late:") else 0
            lead = f.trigger.late_retry_lead_s(compute_clock_s, late_in_a_row) if late_in_a_row else None
            nxt = f.trigger.next_job(r, lead)
            if nxt is None or attempt == self.attempts:
                break
            f.safe_event(f"{r.name}: replan discarded ({refused}); retrying from t={nxt.t_event_s:.2f} s "
                         f"(attempt {attempt + 1} of {self.attempts})", "WARN")
            job = nxt
        self.fail(r, f"no replan could be swapped in after {self.attempts} attempts")

    def fail(self, r: VehicleMachine, why: str) -> None:
        """A replan of ``r`` that could not be swapped in: it keeps flying its reference while that
        is safe (:meth:`keeps_reference`), else it holds."""
        keep = self.keeps_reference(r)
        if not keep:
            self.hold(r, why)
            return
        f = self.fleet
        if r.try_transition(VehicleState.MISSION, f"{why}; keeps its reference",
                            only_from=[VehicleState.REPLANNING]):
            r.note_replan_done(False, 0.0, None, None)
            f.safe_event(f"{r.name}: {why}; {keep}: it keeps flying its reference and replans again "
                         "if it deviates", "WARN")

    def keeps_reference(self, r: VehicleMachine) -> str:
        """Why ``r`` may go on flying its current reference after a failed replan ('' when it must hold).

        Only when that reference is a plan (not a hold), the vehicle's latest error is below the
        robustness margin the plan was built with (zeta: every requirement keeps that much
        robustness, so a tracking error below it breaks none), its last trusted sample is recent,
        and the reference conflicts with no other vehicle from now on."""
        f = self.fleet
        zeta = self.scenario.safety.robustness_margin
        t_now = f.mission_time()
        with r.lock:
            error, trusted, holding = r.error_m, r.trusted, r.hold_point_enu_m is not None
        if holding or not (math.isfinite(error) and error < zeta) or trusted is None or not math.isfinite(t_now):
            return ""
        if t_now - trusted[0] > 0.5:  # the error is not current
            return ""
        if self.conflicts(r.name, r.reference, t_now):
            return ""
        return f"its error {error:.2f} m is within the plan's robustness margin {zeta:g} m"

    def _swap(self, r: VehicleMachine, job: _Job, window: Trajectory, compute_s: float, message: str,
              note: str = "") -> str | None:
        """Check and swap under the fleet lock; None when swapped, else why it was refused.
        ``note`` (what the window gives up, e.g. the plan's end state) goes into the event line."""
        f = self.fleet
        new_ref = splice_window(r.reference, window, r.plan_trajectory)
        pending = PendingSwap(job.t_event_s, job.measured_s)

        def fleet_check() -> str:
            problems = self.conflicts(r.name, new_ref, max(job.t_event_s, f.mission_time()))
            return "; ".join(problems)

        with f.swap_lock:
            try:
                r.set_reference(new_ref, allowed=[VehicleState.REPLANNING], mission_now_s=f.mission_time(),
                                window_start_s=job.t_event_s, pending=pending, then=VehicleState.MISSION,
                                why="replan accepted", check=fleet_check)
            except SwapRefused as exc:
                return exc.reason
        # The latency the operator cares about ends at the first new setpoint on the wire.
        until = max(f.clock.now(), f.t0_or_now() + job.t_event_s) + 3.0 / f.options.rate_hz
        while not pending.done.is_set() and f.clock.now() < until and f.streaming:
            pending.done.wait(0.002)
        latency = pending.sent_s - job.measured_s if pending.sent_s is not None else None
        if f.recorder is not None:
            try:
                f.recorder.log_replan(job.t_event_s, r.name, window)
            except Exception:
                log.exception("recording a replan failed")
        r.note_replan_done(True, compute_s * 1000.0, None if latency is None else latency * 1000.0, None, pending)
        with r.lock:
            r.hold_reason = ""
            r.hold_point_enu_m = None
        lat = f", first new setpoint {latency * 1000:.0f} ms after the deviating sample" if latency is not None else ""
        f.safe_event(f"{r.name}: replan accepted (compute {compute_s * 1000:.0f} ms{lat}){note}",
                     "WARN" if note else "INFO")
        self._record(r, job, "ok", compute_s, latency, message, window)
        return None

    def _record(self, r: VehicleMachine, job: _Job, status: str, compute_s: float, latency: float | None,
                message: str, window: Trajectory | None) -> None:
        f = self.fleet
        record = ReplanRecord(r.name, job.t_event_s, status, compute_s, latency, message)
        with f.records_lock:
            f.replan_records.append(record)
        try:
            f.log.replan(record, window)
        except Exception:
            log.exception("logging a replan failed")

    # ------------------------------------------------------------------ holding
    def hold(self, r: VehicleMachine, why: str) -> None:
        """Hold ``r`` at a safe point near its last trusted position; tell the vehicles whose path it blocks."""
        f = self.fleet
        t_now = f.mission_time()
        if not math.isfinite(t_now) or f.phase != "mission":
            return
        with r.lock:
            trusted = r.trusted
        if trusted is None:  # nothing trusted to hold at: the reference stays, never stuck replanning
            r.try_transition(VehicleState.HOLDING, f"{why}; no trusted position to hold at",
                             only_from=[VehicleState.REPLANNING])
            f.safe_event(f"{r.name}: {why}; no trusted position to hold at: it keeps its reference", "ERROR")
            return
        here = np.asarray(trusted[1], dtype=float)
        point, moved = safe_hold_point(self.scenario, here)
        yaw = float(r.reference.sample(max(0.0, t_now)).yaw_enu_rad)
        hold = hold_trajectory(t_now, point, yaw, self.scenario.timing.horizon_s)
        problems = hold_point_problems(self.scenario, point)
        try:
            r.set_reference(hold, allowed=[VehicleState.REPLANNING, VehicleState.MISSION, VehicleState.HOLDING],
                            mission_now_s=t_now, then=VehicleState.HOLDING, why=why)
        except SwapRefused as exc:
            f.safe_event(f"{r.name}: cannot hold ({exc.reason})", "ERROR")
            r.try_transition(VehicleState.HOLDING, why, only_from=[VehicleState.REPLANNING])
            return
        r.note_replan_done(False, 0.0, None, t_now + 2.0 * f.options.replan_cooldown_s)
        with r.lock:
            r.hold_reason = why
            r.hold_point_enu_m = point
        where = "(" + ", ".join(f"{x:.2f}" for x in point) + ")"
        extra = f"; {moved}" if moved else ""
        extra += f"; UNSAFE hold point: {', '.join(problems)}" if problems else ""
        f.safe_event(f"{r.name}: {why}; the vehicle holds at {where} m{extra}", "ERROR")
        self.tell_others(r, hold, t_now)

    def tell_others(self, r: VehicleMachine, hold: Trajectory, t_now: float) -> None:
        """Every other vehicle whose reference passes too close to ``r``'s hold replans around it (or holds)."""
        f = self.fleet
        horizon = self.scenario.timing.horizon_s + f.options.hold_at_end_s
        run = f.runs[r.name]
        margin = max(f.trigger.threshold_m(run), r.error_m if math.isfinite(r.error_m) else 0.0)
        me = {r.name: OtherVehicle(hold, margin, None)}
        for n, o in f.runs.items():
            if n == r.name or not o.in_states(VehicleState.MISSION, VehicleState.REPLANNING, VehicleState.HOLDING):
                continue
            problems = window_conflicts(n, o.reference, me, self.scenario.safety.min_separation_m, t_now, horizon)
            if not problems:
                continue
            f.safe_event(f"{n}: its path passes {r.name}'s hold ({problems[0]}); {n} replans around it", "WARN")
            f.trigger.request_replan(o, f"{r.name} holds in its path")


__all__ = ["ReplanCoordinator", "ReplannerLike", "hold_trajectory"]
