"""The monitor: the calling thread's loop during the mission, on fixed deadlines.

Each tick, per vehicle: link health (:class:`~gcs.link_watch.LinkWatch`: no
position for ``link_timeout_s`` while the ground station ran is a lost link;
its own failsafe acts and the others are landed), telemetry trust
(untrusted for ``untrusted_alarm_s`` raises "telemetry inconsistent": the
autopilot holds the vehicle for the rest of the mission, and the fleet keeps
clear of where it was last trusted), a low battery or an odd HEARTBEAT once
confirmed over two periods, then the console. It returns how the mission
ended; the landing is :mod:`gcs.landing`'s.
"""

from __future__ import annotations

import functools
import logging
import math
from typing import TYPE_CHECKING

import numpy as np

from gcs.commanding import expect_mode
from gcs.console import FleetStatus, VehicleStatus
from gcs.fly_options import FlightEnd
from gcs.link_watch import LinkWatch
from gcs.replanning import hold_trajectory
from gcs.vehicle_run import VehicleRun
from gcs.vehicle_state import TransitionError, VehicleState
from mavlink_bridge.modes import FlightMode

if TYPE_CHECKING:
    from gcs.executor import MissionExecutor

log = logging.getLogger(__name__)


class FlightMonitor:
    """The mission's monitor loop and the operator's console (see the module docstring)."""

    def __init__(self, fleet: MissionExecutor) -> None:
        self.fleet = fleet

    def run_until(self, t_end: float) -> tuple[FlightEnd, str]:
        """Watch the fleet until mission time ``t_end`` [s] or a failsafe: (how it ended, why)."""
        f = self.fleet
        period = 1.0 / f.options.monitor_hz
        watches = {name: LinkWatch(f.options.link_timeout_s, period) for name in f.runs}
        deadline = f.clock.now()
        while True:
            # Fixed deadlines; after a stall, one tick now rather than a burst of missed ones.
            deadline = max(deadline + period, f.clock.now() - period)
            f.clock.sleep_until(deadline)
            t = f.mission_time()
            if f.on_monitor_tick is not None:
                f.on_monitor_tick(t)
            if t > t_end:
                return FlightEnd.COMPLETED, "completed"
            for name, r in f.runs.items():
                ended = self._check(r, watches[name], t)
                if ended is not None:
                    return ended
            self.refresh_console()

    def _check(self, r: VehicleRun, watch: LinkWatch, t: float) -> tuple[FlightEnd, str] | None:
        """One vehicle on one tick at mission time ``t``: how the flight ends because of it, or None."""
        f = self.fleet
        opts = f.options
        now = f.clock.now()
        lp = r.link.telemetry().local_position
        watch.tick(now, lp.received_s if lp is not None else -math.inf, backlog=r.link.backlogged())
        if watch.lost:
            with r.lock:
                r.lost = True
            stalled = watch.discounted_s
            f.safe_event(
                f"{r.name}: link lost (no position for {opts.link_timeout_s:g} s"
                + (f"; {stalled:.2f} s of the ground station's own stalls or unread backlog not counted"
                   if stalled > 0.01 else "")
                + "); its own failsafe acts (hold, then land); the others are landed from here",
                "ERROR",
            )
            return FlightEnd.LINK_LOST, f"link to {r.name} lost"
        since = r.gate.untrusted_since
        if since is not None and now - since > opts.untrusted_alarm_s and not r.autopilot_hold:
            self.telemetry_inconsistent(r, r.gate.last_reason)
            return None
        low = r.battery_watch.confirmed()
        if low:
            f.safe_event(f"{r.name}: {low} mid-mission, confirmed over {r.battery_watch.confirm_s:g} s of SYS_STATUS",
                         "ERROR")
            return FlightEnd.CHECK_FAILED, f"{r.name} {low}"
        if t < 0.0 or r.autopilot_hold:
            return None
        odd = r.status_watch.confirmed()
        if odd:
            f.safe_event(f"{r.name}: {odd} mid-mission (confirmed over {r.status_watch.confirm_s:g} s "
                         "of HEARTBEATs); the flight cannot go on", "ERROR")
            return FlightEnd.CHECK_FAILED, f"{r.name} {odd}"
        return None

    def telemetry_inconsistent(self, r: VehicleRun, reason: str) -> None:
        """Alarm; the autopilot holds ``r`` (HOLD/BRAKE) for the rest of the mission, the fleet keeps
        clear of where it was last trusted."""
        f = self.fleet
        with r.lock:
            r.autopilot_hold = True
            r.alarmed = True
            r.send_targets = False  # never steered towards a telemetry point
            trusted = r.trusted
        t_now = f.mission_time()
        where = ""
        if trusted is not None and math.isfinite(t_now):
            point = np.asarray(trusted[1], dtype=float)
            where = " at (" + ", ".join(f"{x:.2f}" for x in point) + ") m, where it was last trusted"
            yaw = float(r.reference.sample(max(0.0, t_now)).yaw_enu_rad)
            hold = hold_trajectory(t_now, point, yaw, f.scenario.timing.horizon_s)
            with f.swap_lock:
                r.force_reference(hold)  # what the fleet keeps clear of; not streamed (send_targets off)
            with r.lock:
                r.hold_point_enu_m = point
                r.hold_reason = "telemetry inconsistent"
            f.replanning.tell_others(r, hold, t_now)
        try:
            r.transition(VehicleState.HOLDING, f"telemetry inconsistent: {reason}")
        except TransitionError:
            pass
        f.safe_event(f"{r.name}: ALARM telemetry inconsistent ({reason}); the autopilot holds it{where} for the "
                     "rest of the mission, then it lands with the others; no setpoint or replan is based on its "
                     "telemetry (take it over by hand to fly it on)", "ERROR")
        if f.command_pool is not None:
            try:
                f.command_pool.submit(f.command, r.name, "HOLD", functools.partial(r.link.set_mode, FlightMode.HOLD),
                                      expect_mode(r.link, FlightMode.HOLD))
            except RuntimeError:
                pass

    def refresh_console(self) -> None:
        """Show the fleet on the console (if any); a failing console never stops the flight."""
        f = self.fleet
        if f.console is None:
            return
        try:
            t = f.mission_time()
            rows = [self._row(name, r, t) for name, r in f.runs.items()]
            f.console.update(FleetStatus(t if math.isfinite(t) else 0.0, f.scenario.timing.horizon_s, f.phase, rows))
        except KeyboardInterrupt:
            raise
        except Exception:  # the console is a view: it must not stop a landing
            log.exception("console update failed")

    def _row(self, name: str, r: VehicleRun, t: float) -> VehicleStatus:
        snap = r.link.telemetry()
        st = snap.status.value if snap.status is not None else None
        bat = snap.battery.value.remaining_pct if snap.battery is not None else None
        task = ""
        if math.isfinite(t):
            for w in self.fleet.plan.vehicles[name].tasks:
                if w.start_s <= t <= w.end_s:
                    task = w.task
        return VehicleStatus(
            name, st.mode_name if st else "?", bool(st and st.armed), snap.age_s("local_position"), r.error_m, task,
            r.replans, r.last_replan_ms, float(bat) if bat is not None and bat >= 0 else None, r.last_latency_ms,
        )


__all__ = ["FlightMonitor"]
