"""When a vehicle replans, and from which state: the trigger half of replanning.

A trusted sample further than the vehicle's threshold from its reference
(the scenario's eta, at least ``threshold_sigmas`` x its accuracy), a retry
after a failed replan, or another vehicle's hold in its path hands a replan
job to the worker pool (the receive thread never waits for it). A job starts
from the state predicted a *lead* after the sample, on a streamer tick: the
lead is 1.5 times the replanner's recent compute time on the mission clock
plus 10 ms, between ``replan_lead_s`` and ``replan_max_lead_s``, so the
result is ready before its window starts; "recent" is the larger of a smoothed
average and the slowest of the last :data:`RECENT_SOLVES` solves (one slow solve
on a loaded machine lengthens the next lead at once, not by 30 %). A retry after
a window came too late (it started before the solve was done) gets a lead of
at least 1.5 times *that* solve's compute time, growing by 1.5 per further late
window, up to twice ``replan_max_lead_s``: the discards cannot cascade into a
hold while the solves stay that slow. The solve, the fleet check and the swap
are :mod:`gcs.replanning`'s.
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from gcs.replanning import _Job
from gcs.vehicle_run import VehicleRun
from gcs.vehicle_state import VehicleMachine, VehicleState

if TYPE_CHECKING:
    from gcs.executor import MissionExecutor

#: How many recent solves the lead looks back on (their slowest).
RECENT_SOLVES = 5
#: A late retry's lead grows by this factor per late window in a row.
LATE_GROWTH = 1.5


class ReplanTrigger:
    """Decides when each vehicle replans (see the module docstring)."""

    def __init__(self, fleet: MissionExecutor) -> None:
        self.fleet = fleet
        self._compute_clock_s = 0.0
        self._recent_clock_s: deque[float] = deque(maxlen=RECENT_SOLVES)

    def threshold_m(self, r: VehicleRun) -> float:
        """The deviation [m] that triggers a replan for ``r``: eta, at least ``threshold_sigmas`` x its accuracy."""
        opts = self.fleet.options
        eta = self.fleet.scenario.replan.threshold_m if opts.replan_threshold_m is None else opts.replan_threshold_m
        return max(eta, opts.threshold_sigmas * r.accuracy.position_m)

    def note_compute(self, clock_s: float) -> None:
        """A replan's compute time on the mission clock [s] (smoothed and kept among the recent; sets the lead)."""
        self._compute_clock_s = 0.7 * self._compute_clock_s + 0.3 * clock_s
        self._recent_clock_s.append(clock_s)

    def lead_s(self) -> float:
        """How far after the deviating sample the next replan starts [clock s]."""
        o = self.fleet.options
        recent = max(self._compute_clock_s, max(self._recent_clock_s, default=0.0))
        lead = max(o.replan_lead_s, 1.5 * recent + 0.01)
        return min(lead, o.replan_max_lead_s)

    def late_retry_lead_s(self, compute_clock_s: float, late_in_a_row: int) -> float:
        """The least lead [clock s] of a retry after ``late_in_a_row`` windows in a row came too late,
        the last after a solve of ``compute_clock_s`` [clock s]: 1.5 x that solve + 10 ms, x 1.5 per
        further late window, at most twice ``replan_max_lead_s``."""
        o = self.fleet.options
        lead = (1.5 * compute_clock_s + 0.01) * LATE_GROWTH ** max(late_in_a_row - 1, 0)
        return min(max(lead, self.lead_s()), 2.0 * o.replan_max_lead_s)

    def warm_up(self) -> None:
        """Solve one replan per vehicle before take-off: warms the solver and measures its time.

        The state is the plan's own a little way in, so the solve is a
        realistic one; its result is thrown away. A replanner that fails
        here is dropped (no replanning for that vehicle), and said so.
        """
        f = self.fleet
        worst = 0.0
        for name, rp in list(f.replanners.items()):
            traj = f.plan.vehicles[name].trajectory
            t = min(traj.t0_s + 0.25 * (traj.t_end_s - traj.t0_s), traj.t_end_s)
            s = traj.sample(t)
            try:
                rp.replan(t, np.asarray(s.position_enu_m) + 0.3, np.asarray(s.velocity_enu_mps))  # cold
                c0 = f.clock.now()
                rp.replan(t, np.asarray(s.position_enu_m) + 0.2, np.asarray(s.velocity_enu_mps))  # warm, timed
            except Exception as exc:  # reported, and the flight goes on without that replanner
                f.event(f"{name}: replanner failed its warm-up ({type(exc).__name__}: {exc}); no replanning for it",
                        "ERROR")
                del f.replanners[name]
                continue
            worst = max(worst, f.clock.now() - c0)
            if f.interrupt_pending():
                raise KeyboardInterrupt
        self._compute_clock_s = worst
        if f.replanners:
            f.event(f"replanners warm: a solve takes {worst:.3f} s of mission clock; "
                    f"replans start {self.lead_s():.2f} s ahead")

    # ------------------------------------------------------------------ on a trusted sample (receive thread)
    def maybe_replan(self, r: VehicleRun, t_sample: float, received_s: float, pos: np.ndarray, vel: np.ndarray) -> None:
        """Hand ``r`` a replan when it deviates, retries after a hold, or was asked to; never waits."""
        f = self.fleet
        opts = f.options
        horizon = f.scenario.timing.horizon_s
        if not (opts.replan and r.name in f.replanners and f.replan_pool is not None) or r.autopilot_hold or r.lost:
            return
        holding = r.in_states(VehicleState.HOLDING)
        retry = holding and r.retry_at_s is not None and t_sample >= r.retry_at_s
        asked = bool(r.replan_requested)
        # An accepted replan whose window has not begun yet (its first new setpoint not sent: a late
        # retry starts up to 1.2 s ahead) already answers this deviation, which is measured against
        # the reference it replaces: a second replan now would only supersede it unseen.
        deviating = r.error_m > self.threshold_m(r) and not holding and r.pending is None
        if not (deviating or retry or asked) or not (0.0 <= t_sample < horizon - 1.0):
            return
        if t_sample - r.last_replan_t < opts.replan_cooldown_s and not asked:
            return
        if not r.try_transition(VehicleState.REPLANNING, "deviation" if deviating else ("asked" if asked else "retry"),
                                only_from=[VehicleState.MISSION, VehicleState.HOLDING]):
            return
        with r.lock:
            why, r.replan_requested = r.replan_requested, ""
        job = self.job(r, t_sample, received_s, pos, vel)
        r.note_replan_started(t_sample)
        if asked:
            f.safe_event(f"{r.name}: replanning from t={job.t_event_s:.2f} s because {why}", "WARN")
        elif retry:
            f.safe_event(f"{r.name}: holding since a failed replan; trying again from t={job.t_event_s:.2f} s", "WARN")
        else:
            f.safe_event(f"{r.name}: deviation {r.error_m:.2f} m > {self.threshold_m(r):.2f} m at t={t_sample:.2f} s; "
                         f"replanning from t={job.t_event_s:.2f} s", "WARN")
        try:
            f.replan_pool.submit(f.replanning.run, r, job)
        except RuntimeError:  # the pool is shutting down: the flight is ending
            r.try_transition(VehicleState.MISSION, "flight ending", only_from=[VehicleState.REPLANNING])

    def job(self, r: VehicleMachine, t_sample: float, received_s: float, pos: np.ndarray, vel: np.ndarray,
            lead_s: float | None = None) -> _Job:
        """A replan from the state at ``t_sample`` [mission s, when the vehicle measured it] predicted
        to a lead (``lead_s``, default :meth:`lead_s`) past its reading at ``received_s`` [clock s]."""
        sc = self.fleet.scenario
        dt = sc.timing.dt_s
        period = 1.0 / self.fleet.options.rate_hz
        lead = self.lead_s() if lead_s is None else lead_s
        # The lead counts from when the sample was read (``received_s``, clock): a sample read late
        # from a backlog is older than its reading, and the solve starts only now.
        t0 = self.fleet.t0
        t_read = max(t_sample, received_s - t0) if t0 is not None else t_sample
        measured_s = t0 + t_sample if t0 is not None else received_s
        # On a streamer tick: the first new setpoint goes out exactly at t_event.
        t_event = math.ceil((t_read + lead) / period - 1e-9) * period
        k = math.ceil(t_event / dt - 1e-9)
        if 1e-9 < k * dt - t_event < 0.25 * dt:  # no sliver of a first interval for the solver
            t_event = k * dt
        # Predict the state at t_event (constant acceleration, bounded by the
        # relaxed limits): by the time the replan is ready the vehicle is there.
        return self._predicted(r, t_event, t_sample, pos, vel, measured_s)

    def _predicted(self, r: VehicleMachine, t_event: float, t_s: float, pos: np.ndarray, vel: np.ndarray,
                   measured_s: float) -> _Job:
        """The job starting at ``t_event`` from the state at ``t_s`` carried forward [mission s; m, m/s ENU]."""
        tau = t_event - t_s
        amax = np.asarray(self.fleet.scenario.vehicle(r.name).replan_max_acceleration_mps2, dtype=float)
        acc = np.clip(r.acc_enu_mps2, -amax, amax)
        return _Job(t_event, pos + vel * tau + 0.5 * acc * tau * tau, vel + acc * tau, measured_s)

    def next_job(self, r: VehicleMachine, lead_s: float | None = None) -> _Job | None:
        """A fresh replan job for ``r`` from its newest trusted sample (a retry after a refused swap),
        starting ``lead_s`` [clock s] (default :meth:`lead_s`) past now."""
        f = self.fleet
        with r.lock:
            trusted = r.trusted
        if trusted is None or f.t0 is None:
            return None
        t_s, pos, vel = trusted
        # The sample is old by now: predict from it to a lead past *now*.
        job = self.job(r, max(t_s, f.mission_time()), f.t0 + t_s, pos, vel, lead_s)
        return self._predicted(r, job.t_event_s, t_s, pos, vel, f.t0 + t_s)

    def request_replan(self, r: VehicleMachine, why: str) -> None:
        """Ask ``r`` to replan on its next trusted sample (another vehicle holds in its path)."""
        f = self.fleet
        run = f.runs.get(r.name)
        if run is None:
            return
        if not f.options.replan or run.name not in f.replanners:
            self._hold_in_place(run, f"{why}, and it cannot replan")
            return
        with run.lock:
            run.replan_requested = why

    def _hold_in_place(self, r: VehicleRun, why: str) -> None:
        """``r`` holds (it cannot replan around what blocks it); on a worker when there is one."""
        f = self.fleet
        if f.command_pool is not None:
            try:
                f.command_pool.submit(f.replanning.hold, r, why)
                return
            except RuntimeError:
                pass
        f.replanning.hold(r, why)


__all__ = ["ReplanTrigger"]
