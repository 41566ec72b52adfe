"""Ending a flight: every vehicle holds where it is, then lands, and each landing is confirmed.

At the end of the mission the fleet lands at once; on a failsafe (a lost
link, a confirmed odd status, Ctrl-C, an internal error) every vehicle with
a live link first holds (a streamed hold at a safe point near where it was
last trusted, and the autopilot's HOLD), then lands. Each landing is
supervised on its own thread by :func:`gcs.failsafe.land_vehicle` (LAND
re-sent, fallbacks, disarm, timeout) and reported as it ends, not all at
the end. A second Ctrl-C sends LAND to every vehicle once and stops waiting.
"""

from __future__ import annotations

import concurrent.futures
import functools
import logging
import threading
from typing import TYPE_CHECKING

import numpy as np

from gcs.commanding import expect_mode
from gcs.failsafe import LandingPolicy, LandingReport, land_vehicle
from gcs.replanning import hold_trajectory
from gcs.vehicle_state import TransitionError, VehicleMachine, VehicleState
from mavlink_bridge.modes import FlightMode
from planning.fleet_check import safe_hold_point

if TYPE_CHECKING:
    from gcs.executor import MissionExecutor

log = logging.getLogger(__name__)


def enter(r: VehicleMachine, state: VehicleState, why: str) -> None:
    """Move ``r`` to ``state`` if the state machine allows it from where it is (else stay)."""
    try:
        r.transition(state, why)
    except TransitionError:
        pass


class FleetLanding:
    """Holds and lands the fleet and confirms every landing (see the module docstring).

    ``reports`` holds, per vehicle, how its landing ended.
    """

    def __init__(self, fleet: MissionExecutor) -> None:
        self.fleet = fleet
        self.reports: dict[str, LandingReport] = {}
        #: Set to stop every landing supervisor (a second Ctrl-C, or the landing is over).
        self.stop = threading.Event()

    def hold_all_here(self) -> None:
        """Stream a hold for every vehicle at a safe point near where it was last trusted (or seen)."""
        f = self.fleet
        t = f.t_for_log()
        with f.swap_lock:
            for r in f.runs.values():
                with r.lock:
                    trusted = r.trusted
                if trusted is not None:
                    here = np.asarray(trusted[1], dtype=float)
                else:
                    snap = r.link.telemetry()
                    if snap.local_position is None:
                        continue
                    here, _ = snap.local_position.value.to_scenario(r.frame)
                    if not np.all(np.isfinite(here)):
                        continue
                point, _moved = safe_hold_point(f.scenario, here)
                yaw = float(r.reference.sample(max(0.0, t)).yaw_enu_rad)
                r.force_reference(hold_trajectory(t, point, yaw, t))

    def safe_land(self, why: str) -> None:
        """Every vehicle with a live link holds where it is, then lands (and the landing is confirmed)."""
        f = self.fleet
        f.phase = "failsafe"
        f.safe_event(f"safe state ({why}): hold, then land", "WARN")
        for r in f.runs.values():
            if r.airborne_state:
                enter(r, VehicleState.FAILSAFE, why)
        self.hold_all_here()
        for name, r in f.runs.items():
            if r.lost or not f.took_off:
                continue
            f.command(name, "HOLD", functools.partial(r.link.set_mode, FlightMode.HOLD),
                      expect_mode(r.link, FlightMode.HOLD))
        f.clock.sleep_until(f.clock.now() + f.options.hold_before_land_s)
        self.land_all()

    def land_now(self) -> None:
        """LAND to every vehicle once, no waiting (a second Ctrl-C)."""
        f = self.fleet
        self.stop.set()
        for name, r in f.runs.items():
            if not f.took_off or name in self.reports and self.reports[name].confirmed:
                continue
            f.command(name, "LAND", functools.partial(r.link.set_mode, FlightMode.LAND))

    def land_all(self) -> None:
        """Land every vehicle that took off and confirm it (one supervisor thread per vehicle)."""
        f = self.fleet
        opts = f.options
        f.phase = "landing"
        for r in f.runs.values():
            if not r.in_states(VehicleState.LANDING, VehicleState.LANDED):
                enter(r, VehicleState.LANDING, "landing")
        if not f.took_off:
            return
        self.hold_all_here()  # the streamed hold until LAND is accepted
        policy = LandingPolicy(timeout_s=opts.land_timeout_s, resend_s=opts.land_resend_s,
                               link_timeout_s=opts.link_timeout_s)
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(f.runs)), thread_name_prefix="landing")
        pending = {name: pool.submit(land_vehicle, r, f.clock, policy, f.safe_event, self.stop)
                   for name, r in f.runs.items()}
        try:
            while pending:
                for name, fut in list(pending.items()):
                    if fut.done():
                        del pending[name]
                        self.landing_done(self._report(name, fut))  # as each one ends, not all at the end
                f.monitor.refresh_console()
                if pending:
                    f.clock.sleep_until(f.clock.now() + 0.1)
        finally:
            self.stop.set()
            pool.shutdown(wait=False)
        f.stream.stop()
        bad = [rep for rep in self.reports.values() if not rep.confirmed]
        if not bad:
            f.safe_event("every vehicle landed and disarmed")
        lost = [rep.vehicle for rep in bad if f.runs[rep.vehicle].lost]
        if lost:
            f.safe_event(f"{', '.join(lost)}: link still lost; its own failsafe (hold, then land) is in charge", "ERROR")

    @staticmethod
    def _report(name: str, fut: concurrent.futures.Future[LandingReport]) -> LandingReport:
        try:
            return fut.result(timeout=0)
        except Exception as exc:  # noqa: BLE001 - a supervisor bug is an unconfirmed landing, said so
            return LandingReport(name, False, None, "", None, f"landing supervisor failed: {type(exc).__name__}: {exc}")

    def landing_done(self, report: LandingReport) -> None:
        """Keep ``report``, log it and tell the operator."""
        f = self.fleet
        self.reports[report.vehicle] = report
        if report.confirmed:
            enter(f.runs[report.vehicle], VehicleState.LANDED, "landed and disarmed")
        try:
            f.log.landing(report.vehicle, report.confirmed, report.position_enu_m, report.mode, report.armed,
                          report.detail)
        except Exception:
            log.exception("logging a landing failed")
        f.safe_event(report.describe(), "INFO" if report.confirmed else "ERROR")


__all__ = ["FleetLanding", "enter"]
