"""The fleet coordinator: fly a fleet plan over MAVLink links, replan on deviation, land and confirm it.

:class:`MissionExecutor` runs the flight's phases in order and owns what they
share (the links, the clock, the flight log, the worker pools, mission time
0). Each phase and each concern is a unit of its own:

- :mod:`gcs.preflight`: connect and check every vehicle (estimate, battery,
  modes, home, accuracy) before anything is armed;
- :mod:`gcs.takeoff`: climb to a safe height, transit to the plan's start, settle;
- :mod:`gcs.streaming`: the one setpoint stream and the mission clock;
- :mod:`gcs.telemetry_intake`: every message on each link's receive thread
  (trusted or not, logged, error against the reference);
- :mod:`gcs.replan_trigger` (when and from which state a vehicle replans)
  and :mod:`gcs.replanning` (solve, fleet check and swap under one lock, holds);
- :mod:`gcs.monitor`: the mission's monitor loop (link health, telemetry
  trust, confirmed status checks, console);
- :mod:`gcs.landing`: hold, land, confirm every landing;
- :mod:`gcs.vehicle_state` / :mod:`gcs.vehicle_run`: the per-vehicle state
  machine and records under one lock; :mod:`gcs.failsafe`: the failsafe policy.

Threads: each link's receive thread (telemetry intake), the streamer thread,
one replan worker per vehicle, a command pool (HOLD, holds off the receive
thread), the calling thread (the phases and the monitor), and one landing
supervisor per vehicle at the end. Everything the flight sees is written to
the :class:`~gcs.flight_log.FlightLog` first (flushed per line), so nothing
is lost whatever ends the flight; a failing log or console never stops a
landing (:meth:`MissionExecutor.safe_event`).
"""

from __future__ import annotations

import concurrent.futures
import functools
import logging
import math
import threading
from collections.abc import Callable, Mapping
from typing import Any

from gcs.accuracy import DEFAULT_ACCURACY_M, EstimateAccuracy, estimate_accuracy, estimate_problem
from gcs.commanding import Expectation, send_checked
from gcs.console import ConsoleView
from gcs.failsafe import LandingReport
from gcs.flight_log import FlightLog, ReplanRecord
from gcs.fly_options import FlightEnd, FlightOutcome, FlyOptions
from gcs.landing import FleetLanding
from gcs.monitor import FlightMonitor
from gcs.preflight import Preflight, PreflightError, texts_hint
from gcs.recording import FlightRecorder
from gcs.replan_trigger import ReplanTrigger
from gcs.replanning import ReplanCoordinator, ReplannerLike
from gcs.streaming import FleetStream
from gcs.takeoff import TakeoffSequence
from gcs.telemetry_intake import TelemetryIntake
from gcs.vehicle_run import VehicleRun
from gcs.vehicle_state import VehicleState
from mavlink_bridge.clock import Clock
from mavlink_bridge.link import CommandResult, LinkError, VehicleLink
from mavlink_bridge.modes import UnsupportedModeError
from planning.plan import Plan
from planning.scenario import Scenario

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_ACCURACY_M",
    "EstimateAccuracy",
    "FlightEnd",
    "FlightOutcome",
    "FlyOptions",
    "MissionExecutor",
    "PreflightError",
    "ReplannerLike",
    "estimate_accuracy",
    "estimate_problem",
]


class MissionExecutor:
    """Flies ``plan`` with one link per vehicle; see the module docstring.

    Args:
        scenario, plan: what to fly (ENU, mission time).
        links: vehicle name -> link (not yet started is fine).
        clock: the shared clock (also the links' and the simulator's).
        log: the flight log (the flight's source of truth).
        recorder: optional rerun recording.
        console: optional operator console.
        replanners: vehicle name -> replanner, built before take-off so no
            build time lands in the flight.
        on_mission_start: called with the clock time of mission time 0 (the
            simulator's fault schedule hooks in here).
        on_monitor_tick: called with the mission time on every monitor tick
            (tests inject Ctrl-C here; exceptions it raises end the flight).
    """

    def __init__(
        self,
        scenario: Scenario,
        plan: Plan,
        links: Mapping[str, VehicleLink],
        clock: Clock,
        log: FlightLog,
        *,
        recorder: FlightRecorder | None = None,
        console: ConsoleView | None = None,
        replanners: Mapping[str, ReplannerLike] | None = None,
        options: FlyOptions | None = None,
        on_mission_start: Callable[[float], None] | None = None,
        on_monitor_tick: Callable[[float], None] | None = None,
    ) -> None:
        self.scenario = scenario
        self.plan = plan
        self.links = dict(links)
        self.clock = clock
        self.log = log
        self.recorder = recorder
        self.console = console
        self.replanners = dict(replanners or {})
        self.options = options or FlyOptions()
        self.on_mission_start = on_mission_start
        self.on_monitor_tick = on_monitor_tick
        #: True once the operator pressed Ctrl-C. CasADi swallows a KeyboardInterrupt
        #: raised inside an IPOPT solve (the warm-up runs on this thread), so the
        #: shell remembers the request and the executor re-raises it after each solve.
        self.interrupt_pending: Callable[[], bool] = lambda: False
        self.runs: dict[str, VehicleRun] = {}
        self.replan_records: list[ReplanRecord] = []
        self.records_lock = threading.Lock()
        #: Serialises the fleet check and swap of every replan and hold.
        self.swap_lock = threading.RLock()
        self.replan_pool: concurrent.futures.ThreadPoolExecutor | None = None
        self.command_pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._listeners: dict[str, Callable[[Any], None]] = {}
        #: Clock time of mission time 0 (None until the mission starts).
        self.t0: float | None = None
        self.took_off = False
        self.phase = "connecting"
        self.preflight = Preflight(self)
        self.takeoff = TakeoffSequence(self)
        self.stream = FleetStream(self)
        self.intake = TelemetryIntake(self)
        self.trigger = ReplanTrigger(self)
        self.replanning = ReplanCoordinator(self, attempts=max(1, self.options.replan_attempts))
        self.monitor = FlightMonitor(self)
        self.landing = FleetLanding(self)

    # ------------------------------------------------------------------ what every unit shares
    @property
    def streaming(self) -> bool:
        """Whether setpoints go out (from take-off to the end of the landing)."""
        return self.stream.streaming

    @property
    def landing_reports(self) -> dict[str, LandingReport]:
        """Per vehicle that took off, how its landing ended (so far)."""
        return self.landing.reports

    def mission_time(self) -> float:
        """Mission time now [s] (-inf before the start is fixed)."""
        return -math.inf if self.t0 is None else self.clock.now() - self.t0

    def t0_or_now(self) -> float:
        """Clock time of mission time 0, or now before it is fixed."""
        return self.t0 if self.t0 is not None else self.clock.now()

    def t_for_log(self) -> float:
        """Mission time now for a log line (0 before the mission starts) [s]."""
        t = self.mission_time()
        return t if math.isfinite(t) else 0.0

    def event(self, text: str, level: str = "INFO") -> None:
        """Tell the operator (console), and keep it (log, recording)."""
        t = self.t_for_log()
        self.log.event(t, text, level)
        if self.recorder is not None:
            try:
                self.recorder.log_event(t, text, level)
            except Exception:  # the recording is a view; the log is what must not fail
                log.exception("recording an event failed")
        if self.console is not None:
            self.console.event(t, text, level)

    def safe_event(self, text: str, level: str = "INFO") -> None:
        """:meth:`event` that never raises: a failing log or console must not stop a landing or a worker."""
        try:
            self.event(text, level)
        except Exception:  # noqa: BLE001 - reported to the Python log, the flight goes on
            log.exception("reporting an event failed: %s", text)

    def on_transition(self, name: str, old: VehicleState, new: VehicleState, why: str) -> None:
        """Every state transition of every vehicle, logged (``uav1: mission -> replanning (deviation)``)."""
        self.safe_event(f"{name}: {old.value} -> {new.value}" + (f" ({why})" if why else ""))

    def command(self, name: str, what: str, fn: Callable[[], CommandResult], expect: Expectation | None = None) -> bool:
        """Send a command; with ``expect``, a missing or refused ACK is resolved by newer telemetry."""
        r = self.runs.get(name)
        if expect is not None and r is not None:
            res = send_checked(r.link, self.clock, fn, expect, confirm_s=self.options.confirm_s)
            if res.ok and res.note:
                self.safe_event(f"{name}: {what}: {res.note}", "WARN")
            elif not res.ok:
                self.safe_event(f"{name}: {what} refused: {res.error}" + texts_hint(r.link), "ERROR")
            return res.ok
        try:
            out = fn()
        except (LinkError, UnsupportedModeError, OSError) as exc:
            self.safe_event(f"{name}: {what} failed: {exc}", "ERROR")
            return False
        if not out.ok:
            self.safe_event(f"{name}: {what} refused: {out.describe()}", "ERROR")
            return False
        return True

    # ------------------------------------------------------------------ the flight
    def run(self) -> FlightOutcome:
        """Pre-flight, take-off, mission, landing. Ctrl-C lands everyone (a second one stops waiting)."""
        try:
            return self._run()
        except KeyboardInterrupt:
            self.safe_event("Ctrl-C: every vehicle holds, then lands (Ctrl-C again: land at once, stop waiting)", "WARN")
            return self._abort(FlightEnd.INTERRUPTED, "interrupted by the operator")
        except Exception as exc:  # a bug of ours must still bring the fleet down safely
            log.exception("flight failed")
            self.safe_event(f"internal error: {type(exc).__name__}: {exc}", "ERROR")
            return self._abort(FlightEnd.ERROR, f"internal error ({type(exc).__name__}: {exc})")

    def _run(self) -> FlightOutcome:
        opts = self.options
        self.phase = "pre-flight"
        try:
            self.preflight.run()
        except PreflightError as exc:
            for f in exc.failures:
                self.event(f"pre-flight: {f}", "ERROR")
            return self._finish(FlightEnd.PREFLIGHT_FAILED,
                                f"{len(exc.failures)} pre-flight check(s) failed: " + "; ".join(exc.failures))
        self.event("pre-flight checks passed for " + ", ".join(self.runs))
        if opts.replan and opts.warm_up_replanners and self.replanners:
            self.phase = "warm-up"
            self.trigger.warm_up()
        self._start_streaming()
        self.phase = "take-off"
        if not self.takeoff.run():
            self.landing.safe_land("take-off failed")
            return self._finish(FlightEnd.TAKEOFF_FAILED, "take-off failed; every vehicle told to land")
        self._start_mission()
        end, why = self.monitor.run_until(self.scenario.timing.horizon_s + opts.hold_at_end_s)
        if end is FlightEnd.COMPLETED:
            self.phase = "landing"
            self.event("mission complete: landing every vehicle at home")
            self.landing.land_all()
        else:
            self.landing.safe_land(why)
        return self._finish(end, why)

    def _start_mission(self) -> None:
        """Mission time 0 on a streamer tick; every vehicle in MISSION; the fault schedule hooked in."""
        self.t0 = self.stream.start_mission_clock()
        for r in self.runs.values():
            with r.lock:
                r.commanded_s = max(r.commanded_s, self.clock.now())
            r.transition(VehicleState.MISSION, "mission starts")
        if self.on_mission_start is not None:
            self.on_mission_start(self.t0)
        self.event(f"mission starts: {self.scenario.timing.horizon_s:g} s on one clock for {len(self.runs)} vehicles")
        self.phase = "mission"

    def _abort(self, end: FlightEnd, why: str) -> FlightOutcome:
        if self.phase in ("connecting", "pre-flight", "warm-up"):
            return self._finish(end, f"{why} before take-off; nothing was armed")
        try:
            self.landing.safe_land(why)
        except KeyboardInterrupt:
            self.safe_event("second Ctrl-C: LAND to every vehicle now; not waiting for touchdown", "WARN")
            try:
                self.landing.land_now()
            except KeyboardInterrupt:
                pass
            return self._finish(end, f"{why}; LAND sent to every vehicle, touchdown not awaited")
        return self._finish(end, f"{why}; every vehicle told to land")

    def _start_streaming(self) -> None:
        """The setpoint stream, the telemetry listeners and the worker pools, from take-off on."""
        self.stream.start()
        for name, r in self.runs.items():
            listener = functools.partial(self.intake.on_message, r)
            r.link.add_listener(listener)
            self._listeners[name] = listener
        n = max(1, len(self.runs))
        self.replan_pool = concurrent.futures.ThreadPoolExecutor(max_workers=n, thread_name_prefix="replan")
        self.command_pool = concurrent.futures.ThreadPoolExecutor(max_workers=n, thread_name_prefix="command")

    def _finish(self, end: FlightEnd, message: str) -> FlightOutcome:
        self.stream.stop()
        for pool in (self.replan_pool, self.command_pool):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        self.replan_pool = self.command_pool = None
        for name, listener in self._listeners.items():
            try:
                self.runs[name].link.remove_listener(listener)
            except ValueError:
                pass
        self._listeners.clear()
        if self.took_off:
            for name in self.runs:
                if name not in self.landing.reports:
                    self.landing.landing_done(LandingReport(name, False, None, "", None, "landing not awaited"))
        self.phase = end.value
        self.monitor.refresh_console()
        with self.records_lock:
            records = tuple(self.replan_records)
        self.safe_event(f"flight ended: {message}", "INFO" if end is FlightEnd.COMPLETED else "WARN")
        return FlightOutcome(
            end, message, records, {n: r.max_error_m for n, r in self.runs.items()},
            {n: tuple(r.errors) for n, r in self.runs.items()}, dict(self.landing.reports),
        )
