"""The fleet coordinator: fly a fleet plan over MAVLink links, replan on deviation, land and confirm it.

The flight logic is split into units a reader can find:

- this module, the **fleet coordinator** (:class:`MissionExecutor`):
  pre-flight, take-off, the mission clock, the monitor loop, and the
  decisions that involve the whole fleet;
- :mod:`gcs.vehicle_state`, the **per-vehicle state machine**
  (:class:`~gcs.vehicle_state.VehicleMachine`: preflight, taking off,
  mission, replanning, holding, failsafe, landing, landed) under one lock,
  with the one ``set_reference()`` that swaps what the streamer flies;
- :mod:`gcs.failsafe`, the **failsafe policy**: when an odd HEARTBEAT or
  SYS_STATUS counts (confirmed over two heartbeat periods), and the
  confirmed landing (re-sent LAND, fallbacks, disarm, timeout);
- :mod:`gcs.replanning`, fleet-aware replanning (checked against the whole
  fleet at swap time, serialised, late windows discarded, holds that tell
  the others); :mod:`gcs.plausibility`, which telemetry samples are trusted;
  :mod:`gcs.commanding`, commands resolved against the telemetry that follows.

Threads and who owns what:

- each :class:`~mavlink_bridge.link.VehicleLink` has its own receive thread;
  a listener on it judges every LOCAL_POSITION_NED
  (:class:`~gcs.plausibility.TelemetryGate`), writes it to the flight log
  (marked when untrusted), measures the error of trusted samples against the
  vehicle's reference and, beyond the replan threshold, hands a replan to the
  worker pool (it never waits for it); HEARTBEAT and SYS_STATUS feed the
  vehicle's :class:`~gcs.failsafe.StatusWatch`;
- one :class:`~mavlink_bridge.setpoints.SetpointStreamer` thread sends every
  vehicle's setpoints on fixed deadlines; it never waits for anything else,
  and exists from take-off to the end of the landing (never None under a worker);
- replans run on a worker pool, one worker per vehicle (:mod:`gcs.replanning`);
- the calling thread runs the monitor loop on fixed deadlines: link health,
  telemetry trust, confirmed status checks, console, the end of the mission,
  and every failsafe; landings are supervised on one thread per vehicle.

Everything the flight sees is written to the :class:`~gcs.flight_log.FlightLog`
first (flushed per line), so nothing is lost whatever ends the flight; a
failing log or console never stops a landing (:meth:`MissionExecutor.safe_event`).
"""

from __future__ import annotations

import concurrent.futures
import enum
import functools
import logging
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs.commanding import Expectation, expect_armed, expect_landed_state, expect_mode, send_checked
from gcs.console import ConsoleView, FleetStatus, VehicleStatus
from gcs.failsafe import (
    LandingPolicy,
    LandingReport,
    StatusWatch,
    heartbeat_confirm_s,
    land_vehicle,
)
from gcs.flight_log import FlightLog
from gcs.plausibility import PlausibilityLimits, TelemetryGate
from gcs.recording import FlightRecorder
from gcs.replanning import ReplanCoordinator, ReplannerLike, _Job, hold_trajectory
from gcs.setpoint_limits import setpoint_limits
from gcs.vehicle_state import TransitionError, VehicleMachine, VehicleState
from mavlink_bridge.autopilots import autopilot_from_heartbeat, decode_mode, mode_request
from mavlink_bridge.clock import Clock
from mavlink_bridge.frames import VehicleFrame, geodetic_to_enu, ned_to_enu, yaw_ned_to_enu
from mavlink_bridge.link import (
    CommandResult,
    HeartbeatTimeout,
    LinkError,
    VehicleLink,
)
from mavlink_bridge.modes import FlightMode, UnsupportedModeError
from mavlink_bridge.setpoints import SetpointStreamer, StreamTarget
from mavlink_bridge.telemetry import LandedState, TelemetrySnapshot
from planning.fleet_check import safe_hold_point
from planning.plan import Plan
from planning.scenario import Autopilot, Scenario
from planning.trajectory import Trajectory
from planning.verdict import ReplanRecord

log = logging.getLogger(__name__)

# MAVLink message ids we ask for at a useful rate.
_LOCAL_POSITION_NED = 32
_ATTITUDE = 30
_EXTENDED_SYS_STATE = 245
_GLOBAL_POSITION_INT = 33
_GPS_RAW_INT = 24
_EKF_STATUS_REPORT = 193  # ArduPilot
_ESTIMATOR_STATUS = 230  # PX4
_MAV_MODE_FLAG_SAFETY_ARMED = 128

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


class FlightEnd(enum.Enum):
    """Why a flight ended."""

    COMPLETED = "completed"
    INTERRUPTED = "interrupted by the operator"
    LINK_LOST = "link lost"
    CHECK_FAILED = "in-flight check failed"
    PREFLIGHT_FAILED = "pre-flight checks failed"
    TAKEOFF_FAILED = "take-off failed"
    ERROR = "internal error"


class PreflightError(Exception):
    """Pre-flight checks failed; ``failures`` lists each one (vehicle: what)."""

    def __init__(self, failures: list[str]) -> None:
        self.failures = failures
        super().__init__("; ".join(failures))


@dataclass(frozen=True)
class FlyOptions:
    """Tunables of a flight (times in clock seconds, distances in metres)."""

    #: SCHED_FIFO priority of the setpoint thread (None: normal scheduling).
    realtime_priority: int | None = 10
    rate_hz: float = 20.0
    monitor_hz: float = 20.0
    heartbeat_timeout_s: float = 5.0
    #: How long pre-flight waits for a valid position estimate [s]. A real
    #: ArduCopter's EKF uses GPS about 30-40 s after start, PX4 SIH's in a few s.
    position_timeout_s: float = 60.0
    #: Period of the "waiting for a position estimate" progress line [s].
    progress_every_s: float = 5.0
    prestream_s: float = 1.2
    #: Climb to at least this height above the ground before anything else [m]:
    #: well above estimator noise (SIH GPS height noise is 0.5 m, 1 sigma), so
    #: the autopilot's land detector lets go. Clipped to the workspace.
    takeoff_height_m: float = 1.5
    #: Bound on the climb to the take-off height [s].
    takeoff_timeout_s: float = 20.0
    #: Bound on the transit from the take-off point to the plan's start and settling there [s].
    transit_timeout_s: float = 30.0
    #: Least start tolerance [m]; the used one is the larger of this and the
    #: vehicle's reported 1-sigma position accuracy (3-D).
    start_tolerance_m: float = 0.15
    #: Least speed tolerance at the start [m/s] (the larger of this and the reported speed accuracy).
    start_speed_tolerance_mps: float = 0.25
    #: Settled at the start = the mean position and velocity over this window are within tolerance [s].
    settle_window_s: float = 1.0
    #: The deviation that triggers a replan is at least this many times the
    #: reported 1-sigma position accuracy (3-D), so noise alone does not replan.
    threshold_sigmas: float = 1.0
    #: Replaces the scenario's ``replan.threshold`` (eta) [m] when set.
    replan_threshold_m: float | None = None
    home_tolerance_m: float = 1.0
    min_battery_pct: float = 20.0
    link_timeout_s: float = 1.5
    #: The vehicles' HEARTBEAT period [s] (MAVLink: 1 Hz). An odd HEARTBEAT or
    #: SYS_STATUS (disarmed, out of the offboard mode, battery low) fails the
    #: flight only when confirmed over two of these periods.
    heartbeat_period_s: float = 1.0
    #: Untrusted telemetry for this long raises "telemetry inconsistent" and the autopilot holds the vehicle [s].
    untrusted_alarm_s: float = 0.3
    #: After a command, how long a lost ACK may be resolved by the telemetry that follows [s].
    confirm_s: float = 2.5
    #: Take-off mode and arm commands refused are tried this many times in all, this far apart [s].
    command_attempts: int = 3
    command_retry_s: float = 0.5
    hold_at_end_s: float = 1.0
    hold_before_land_s: float = 1.0
    #: Bound on confirming every landing (landed and disarmed) [s].
    land_timeout_s: float = 25.0
    #: Re-send LAND this often while a vehicle is not in its land mode [s].
    land_resend_s: float = 2.0
    replan: bool = True
    #: Least lead of a replan: it starts from the state predicted this far
    #: after the deviating sample [s], rounded up to a streamer tick. The
    #: executor lengthens it to 1.5 times the replanner's recent compute
    #: time (in clock seconds) plus 10 ms.
    replan_lead_s: float = 0.05
    replan_max_lead_s: float = 0.6
    replan_cooldown_s: float = 0.5
    #: Solves per replan (a late window or a fleet conflict at swap time is retried) before holding.
    replan_attempts: int = 3
    #: Solve a replan once before take-off (warms the solver, measures its time).
    warm_up_replanners: bool = True


@dataclass(frozen=True)
class FlightOutcome:
    """How the flight ended and what it did.

    ``errors`` holds, per vehicle, every (mission time [s], position error
    against the reference being flown [m]) the monitor saw during the mission.
    ``landing`` holds, per vehicle that took off, how its landing ended.
    """

    end: FlightEnd
    message: str
    replans: tuple[ReplanRecord, ...] = field(default_factory=tuple)
    max_error_m: Mapping[str, float] = field(default_factory=dict)
    errors: Mapping[str, tuple[tuple[float, float], ...]] = field(default_factory=dict)
    landing: Mapping[str, LandingReport] = field(default_factory=dict)

    def unconfirmed_landings(self) -> list[LandingReport]:
        """Vehicles that took off and are not confirmed landed and disarmed."""
        return [rep for rep in self.landing.values() if not rep.confirmed]


#: Position accuracy [m, 1 sigma] assumed when a vehicle reports none
#: (no ESTIMATOR_STATUS accuracy, no GPS_RAW_INT h_acc/v_acc). Our in-process
#: simulator reports none; its estimate is the true state.
DEFAULT_ACCURACY_M = 0.05


@dataclass(frozen=True)
class EstimateAccuracy:
    """The 1-sigma accuracy a vehicle reports for its position estimate.

    Attributes:
        horiz_m / vert_m: position accuracy [m].
        speed_mps: speed accuracy [m/s] (None when not reported).
        source: which message said so (``ESTIMATOR_STATUS``, ``GPS_RAW_INT``, ``default``).
    """

    horiz_m: float
    vert_m: float
    speed_mps: float | None
    source: str

    @property
    def position_m(self) -> float:
        """3-D position accuracy [m] (root sum of squares)."""
        return math.hypot(self.horiz_m, self.vert_m)

    def describe(self) -> str:
        """e.g. ``0.30 m horizontal, 0.30 m vertical (GPS_RAW_INT)``."""
        return f"{self.horiz_m:.2f} m horizontal, {self.vert_m:.2f} m vertical ({self.source})"


def estimate_accuracy(snap: TelemetrySnapshot) -> EstimateAccuracy:
    """The accuracy ``snap`` reports: the estimator's own, else the GPS's, else :data:`DEFAULT_ACCURACY_M`."""
    est = snap.estimator.value if snap.estimator is not None else None
    gps = snap.gps.value if snap.gps is not None else None
    speed = gps.vel_acc_mps if gps is not None else None
    if est is not None and est.horiz_accuracy_m is not None and est.vert_accuracy_m is not None:
        return EstimateAccuracy(est.horiz_accuracy_m, est.vert_accuracy_m, speed, est.source)
    if gps is not None and gps.h_acc_m is not None and gps.v_acc_m is not None:
        return EstimateAccuracy(gps.h_acc_m, gps.v_acc_m, speed, "GPS_RAW_INT")
    return EstimateAccuracy(DEFAULT_ACCURACY_M, DEFAULT_ACCURACY_M, speed, "default: the vehicle reports no accuracy")


def estimate_problem(snap: TelemetrySnapshot, need_global: bool) -> str:
    """Why ``snap``'s position estimate is not valid yet ('' when it is); see
    :meth:`~mavlink_bridge.telemetry.TelemetrySnapshot.estimate_problem`."""
    return snap.estimate_problem(need_global)


class _VehicleRun(VehicleMachine):
    """A vehicle of this flight: the state machine plus what the coordinator knows of it."""

    def __init__(
        self,
        name: str,
        link: VehicleLink,
        frame: VehicleFrame,
        plan_trajectory: Trajectory,
        *,
        autopilot: Autopilot,
        offboard_mode_name: str,
        send_targets: bool,
        ground_enu_m: np.ndarray,
        accuracy: EstimateAccuracy,
        gate: TelemetryGate,
        confirm_s: float,
        on_transition: Callable[[str, VehicleState, VehicleState, str], None] | None = None,
    ) -> None:
        super().__init__(name, link, frame, plan_trajectory, autopilot=autopilot,
                         offboard_mode_name=offboard_mode_name, on_transition=on_transition)
        self.send_targets = send_targets
        self.ground_enu_m = ground_enu_m
        self.accuracy = accuracy
        self.gate = gate
        #: HEARTBEAT: armed and in the offboard mode, confirmed over two periods.
        self.status_watch = StatusWatch(confirm_s)
        #: SYS_STATUS: battery below half the minimum, confirmed the same way.
        self.battery_watch = StatusWatch(confirm_s)
        #: Clock time of the last mode/arm command: the state is judged only from messages newer than this.
        self.commanded_s = -math.inf
        #: The autopilot holds it (its own HOLD/BRAKE): no setpoints, no replans.
        self.autopilot_hold = False
        #: Another vehicle asked it to replan (why), e.g. a hold in its path.
        self.replan_requested = ""
        self.alarmed = False


class _TimedSink:
    """The streamer's sink for one vehicle: sends, and notes the first new setpoint after a swap.

    A setpoint is *new* when it was sampled (its ``time_boot_ms``, which the
    streamer derives from its deadline on the shared clock) at or after the
    replan's ``t_event``: earlier samples of the spliced reference are the old
    trajectory's.
    """

    def __init__(self, run: _VehicleRun, clock: Clock, executor: MissionExecutor) -> None:
        self._run = run
        self._clock = clock
        self._executor = executor

    def send_message(self, msg: Any) -> None:
        if not self._run.send_targets:
            return  # ArduCopter taking off, or the autopilot holds / lands it: no position target
        self._run.link.send_message(msg)
        p = self._run.pending
        t0 = self._executor._t0
        if p is None or p.sent_s is not None or t0 is None:
            return
        sample_t = getattr(msg, "time_boot_ms", 0) / 1000.0 - t0
        if sample_t >= p.t_event_s - 1e-3:
            p.sent_s = self._clock.now()
            p.done.set()


def _hold_trajectory(t_s: float, pos_enu_m: np.ndarray, yaw_enu_rad: float, horizon_s: float) -> Trajectory:
    """Stay at ``pos_enu_m`` from mission time ``t_s`` on (zero velocity)."""
    return hold_trajectory(t_s, pos_enu_m, yaw_enu_rad, horizon_s)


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
        self.runs: dict[str, _VehicleRun] = {}
        self.replan_records: list[ReplanRecord] = []
        self.landing_reports: dict[str, LandingReport] = {}
        self._records_lock = threading.Lock()
        #: Serialises the fleet check and swap of every replan and hold.
        self.swap_lock = threading.RLock()
        self._streamer: SetpointStreamer | None = None
        self.streaming = False
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._command_pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._listeners: dict[str, Callable[[Any], None]] = {}
        self._t0: float | None = None
        self._compute_clock_s = 0.0
        self._stream_t0 = 0.0
        self._landing_stop = threading.Event()
        self._took_off = False
        self.replanning = ReplanCoordinator(self, attempts=max(1, self.options.replan_attempts))
        self.phase = "connecting"

    # ------------------------------------------------------------------ helpers
    def mission_time(self) -> float:
        """Mission time now [s] (-inf before the start is fixed)."""
        return -math.inf if self._t0 is None else self.clock.now() - self._t0

    def t0_or_now(self) -> float:
        """Clock time of mission time 0, or now before it is fixed."""
        return self._t0 if self._t0 is not None else self.clock.now()

    def _t_for_log(self) -> float:
        t = self.mission_time()
        return t if math.isfinite(t) else 0.0

    def event(self, text: str, level: str = "INFO") -> None:
        """Tell the operator (console), and keep it (log, recording)."""
        t = self._t_for_log()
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

    def _on_transition(self, name: str, old: VehicleState, new: VehicleState, why: str) -> None:
        self.safe_event(f"{name}: {old.value} -> {new.value}" + (f" ({why})" if why else ""))

    def note_compute(self, clock_s: float) -> None:
        """A replan's compute time on the mission clock [s] (smoothed; sets the lead)."""
        self._compute_clock_s = 0.7 * self._compute_clock_s + 0.3 * clock_s

    def _command(self, name: str, what: str, fn: Callable[[], CommandResult], expect: Expectation | None = None) -> bool:
        """Send a command; with ``expect``, a missing or refused ACK is resolved by newer telemetry."""
        r = self.runs.get(name)
        if expect is not None and r is not None:
            res = send_checked(r.link, self.clock, fn, expect, confirm_s=self.options.confirm_s)
            if res.ok and res.note:
                self.safe_event(f"{name}: {what}: {res.note}", "WARN")
            elif not res.ok:
                self.safe_event(f"{name}: {what} refused: {res.error}" + self._texts_hint(r.link), "ERROR")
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

    def replan_lead_s(self) -> float:
        """How far after the deviating sample the next replan starts [clock s]."""
        o = self.options
        lead = max(o.replan_lead_s, 1.5 * self._compute_clock_s + 0.01)
        return min(lead, o.replan_max_lead_s)

    # ------------------------------------------------------------------ pre-flight
    def preflight(self) -> None:
        """Connect every vehicle and check it can fly this plan; PreflightError lists failures."""
        opts = self.options
        failures: list[str] = []
        for name in self.scenario.vehicle_names:
            link = self.links.get(name)
            if link is None:
                failures.append(f"{name}: no link configured")
                continue
            try:
                status = link.wait_heartbeat(opts.heartbeat_timeout_s)
            except HeartbeatTimeout:
                others = link.stats.other_system
                hint = (
                    f" ({others} messages from other MAVLink systems arrived there: is it another vehicle's URL?)"
                    if others else ""
                )
                failures.append(
                    f"{name}: no HEARTBEAT from system {self.scenario.vehicle(name).mavlink.system_id} within "
                    f"{opts.heartbeat_timeout_s:g} s on {link.connection}{hint}"
                )
                continue
            except (LinkError, OSError) as exc:
                failures.append(f"{name}: cannot open {link.connection}: {exc}")
                continue
            estimator_msg = _EKF_STATUS_REPORT if status.autopilot is Autopilot.ARDUPILOT else _ESTIMATOR_STATUS
            for msg_id, hz in ((_LOCAL_POSITION_NED, 30.0), (_ATTITUDE, 20.0), (_EXTENDED_SYS_STATE, 5.0),
                               (_GLOBAL_POSITION_INT, 10.0), (_GPS_RAW_INT, 2.0), (estimator_msg, 2.0)):
                try:
                    link.request_message_interval(msg_id, hz)
                except LinkError:
                    pass  # rates are a wish; the checks below are what matters
            problem = self._wait_estimate(name, link)
            if problem:
                failures.append(
                    f"{name}: no valid position estimate within {opts.position_timeout_s:g} s ({problem})"
                    + self._texts_hint(link)
                )
                continue
            snap = link.telemetry()
            if snap.battery is not None and snap.battery.value.remaining_pct is not None:
                pct = snap.battery.value.remaining_pct
                if 0 <= pct < opts.min_battery_pct:
                    failures.append(f"{name}: battery {pct}% below {opts.min_battery_pct:g}%")
            for mode in (FlightMode.OFFBOARD, FlightMode.HOLD, FlightMode.LAND):
                try:
                    mode_request(status.autopilot, mode)
                except UnsupportedModeError as exc:
                    failures.append(f"{name}: {exc}")
            if status.armed:
                failures.append(f"{name}: already armed; land and disarm it before starting a mission")
            frame, where, why = self._vehicle_frame(name, link)
            start = self.plan.vehicles[name].trajectory.position_enu_m[0]
            horiz = float(np.linalg.norm(where[:2] - start[:2]))
            if why and horiz > opts.home_tolerance_m:
                failures.append(
                    f"{name}: is {horiz:.1f} m from its planned home {tuple(round(float(x), 2) for x in start)} ({why})"
                )
            traj = self.plan.vehicles[name].trajectory
            try:
                offboard = mode_request(status.autopilot, FlightMode.OFFBOARD).name
            except UnsupportedModeError:
                continue  # already listed above
            accuracy = estimate_accuracy(link.telemetry())
            run = _VehicleRun(name, link, frame, traj, autopilot=status.autopilot, offboard_mode_name=offboard,
                              send_targets=status.autopilot is not Autopilot.ARDUPILOT,
                              ground_enu_m=np.asarray(where, dtype=float), accuracy=accuracy,
                              gate=self._gate(name, accuracy),
                              confirm_s=heartbeat_confirm_s(opts.heartbeat_period_s),
                              on_transition=self._on_transition)
            self.runs[name] = run
            self.event(f"{name}: position estimate valid; accuracy {run.accuracy.describe()}")
            self.log.accuracy(name, run.accuracy.horiz_m, run.accuracy.vert_m, run.accuracy.source)
            for warning in self._resolution_warnings(run):
                self.event(f"pre-flight: {name}: {warning}", "WARN")
        if failures:
            raise PreflightError(failures)

    def _wait_estimate(self, name: str, link: VehicleLink) -> str:
        """Wait (at most ``position_timeout_s``) until ``link``'s position estimate is valid; '' or why not.

        Valid: fresh LOCAL_POSITION_NED (and GLOBAL_POSITION_INT when the
        scenario has an origin), a 3-D GPS fix if GPS_RAW_INT comes, and the
        estimator's own flags (EKF_STATUS_REPORT / ESTIMATOR_STATUS) if it
        reports them. A progress line goes out every ``progress_every_s``.
        """
        opts = self.options
        need_global = self.scenario.origin is not None
        t_start = self.clock.now()
        deadline = t_start + opts.position_timeout_s
        next_progress = t_start + opts.progress_every_s
        problem = estimate_problem(link.telemetry(), need_global)
        while problem and self.clock.now() < deadline:
            if self.clock.now() >= next_progress:
                self.event(
                    f"{name}: waiting for a valid position estimate ({problem}); "
                    f"{self.clock.now() - t_start:.0f} of {opts.position_timeout_s:g} s"
                )
                next_progress += opts.progress_every_s
            self.clock.sleep_until(self.clock.now() + 0.1)
            problem = estimate_problem(link.telemetry(), need_global)
            if self.interrupt_pending():
                raise KeyboardInterrupt
        return problem

    @staticmethod
    def _texts_hint(link: VehicleLink, last: int = 3) -> str:
        texts = [t.value.text for t in link.telemetry().status_texts[-last:]]
        return f'; the autopilot said: "{"; ".join(texts)}"' if texts else ""

    def _vehicle_frame(self, name: str, link: VehicleLink) -> tuple[VehicleFrame, np.ndarray, str]:
        """The vehicle's local frame in the scenario, where it is, and how we know.

        With a scenario origin and a global position, the offset of the EKF
        origin comes from GPS (and the home check is real). Otherwise the
        vehicle is assumed to stand on the ground below its planned home.
        """
        snap = link.telemetry()
        assert snap.local_position is not None
        local_enu = ned_to_enu(np.asarray(snap.local_position.value.pos_ned_m))
        origin = self.scenario.origin
        gp = snap.global_position
        if origin is not None and gp is not None and snap.is_fresh("global_position", 2.0):
            here = geodetic_to_enu(gp.value.lat_deg, gp.value.lon_deg, gp.value.alt_msl_m, origin)
            here = np.asarray(here, dtype=float)
            return VehicleFrame(tuple(here - local_enu), origin), here, "from its global position"
        home = np.asarray(self.scenario.vehicle(name).home_enu_m, dtype=float)
        ground = np.array([home[0], home[1], self.scenario.workspace.lo[2]])
        self.event(f"{name}: no global position or scenario origin; assuming it stands below its planned home", "WARN")
        return VehicleFrame(tuple(ground - local_enu), origin), ground, ""

    def _resolution_warnings(self, r: _VehicleRun) -> list[str]:
        """Where the scenario's geometry is finer than ``r``'s estimate can resolve."""
        acc = r.accuracy
        out: list[str] = []
        start = r.plan_trajectory.position_enu_m[0]
        above = float(start[2] - r.ground_enu_m[2])
        if above < 3.0 * acc.vert_m:
            out.append(
                f"the plan starts {above:.2f} m above the ground, within 3 sigma ({3 * acc.vert_m:.2f} m) of the "
                f"height estimate; it takes off to {self._takeoff_point(r)[2] - r.ground_enu_m[2]:.2f} m first"
            )
        margin = self.scenario.safety.robustness_margin
        if margin < acc.position_m:
            out.append(f"the robustness margin {margin:g} m is below the estimate's accuracy ({acc.position_m:.2f} m): "
                       "a requirement met by less than that cannot be verified from telemetry")
        for t in self.scenario.targets:
            if r.name in t.vehicles:
                half = min(t.region.half_size[:2])
                if half < acc.horiz_m:
                    out.append(f"target {t.name}: half its width ({half:.2f} m) is below the horizontal accuracy")
        threshold = self.threshold_m(r)
        eta = self.scenario.replan.threshold_m if self.options.replan_threshold_m is None else self.options.replan_threshold_m
        if threshold > eta:
            out.append(f"replan threshold raised from {eta:g} m to {threshold:.2f} m "
                       f"({self.options.threshold_sigmas:g} x the 3-D accuracy), so noise alone does not replan")
        return out

    def threshold_m(self, r: _VehicleRun) -> float:
        """The deviation [m] that triggers a replan for ``r``: eta, at least ``threshold_sigmas`` x its accuracy."""
        eta = self.options.replan_threshold_m
        eta = self.scenario.replan.threshold_m if eta is None else eta
        return max(eta, self.options.threshold_sigmas * r.accuracy.position_m)

    def _takeoff_point(self, r: _VehicleRun) -> np.ndarray:
        """Straight above where ``r`` stands, ``takeoff_height_m`` up (or the start's height if higher) [m; ENU]."""
        start = r.plan_trajectory.position_enu_m[0]
        ws, margin = self.scenario.workspace, self.scenario.safety.robustness_margin
        top = max(float(start[2]), float(r.ground_enu_m[2]) + self.options.takeoff_height_m)
        top = min(top, ws.hi[2] - margin)
        return np.array([r.ground_enu_m[0], r.ground_enu_m[1], top])

    def warm_up(self) -> None:
        """Solve one replan per vehicle before take-off: warms the solver and measures its time.

        The state is the plan's own a little way in, so the solve is a
        realistic one; its result is thrown away.
        """
        worst = 0.0
        for name, rp in self.replanners.items():
            traj = self.plan.vehicles[name].trajectory
            t = min(traj.t0_s + 0.25 * (traj.t_end_s - traj.t0_s), traj.t_end_s)
            s = traj.sample(t)
            try:
                rp.replan(t, np.asarray(s.position_enu_m) + 0.3, np.asarray(s.velocity_enu_mps))  # cold
                c0 = self.clock.now()
                rp.replan(t, np.asarray(s.position_enu_m) + 0.2, np.asarray(s.velocity_enu_mps))  # warm, timed
            except Exception as exc:  # reported, and the flight goes on without that replanner
                self.event(f"{name}: replanner failed its warm-up ({type(exc).__name__}: {exc}); no replanning for it", "ERROR")
                del self.replanners[name]
                continue
            worst = max(worst, self.clock.now() - c0)
            if self.interrupt_pending():
                raise KeyboardInterrupt
        self._compute_clock_s = worst
        if self.replanners:
            self.event(f"replanners warm: a solve takes {worst:.3f} s of mission clock; replans start {self.replan_lead_s():.2f} s ahead")

    def _gate(self, name: str, accuracy: EstimateAccuracy) -> TelemetryGate:
        v = self.scenario.vehicle(name)
        return TelemetryGate(name, PlausibilityLimits.for_vehicle(
            v.replan_max_acceleration_mps2, v.replan_max_velocity_mps, accuracy.position_m, accuracy.speed_mps))

    # ------------------------------------------------------------------ flight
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
            self.preflight()
        except PreflightError as exc:
            for f in exc.failures:
                self.event(f"pre-flight: {f}", "ERROR")
            return self._finish(FlightEnd.PREFLIGHT_FAILED, f"{len(exc.failures)} pre-flight check(s) failed: " + "; ".join(exc.failures))
        self.event("pre-flight checks passed for " + ", ".join(self.runs))
        if opts.replan and opts.warm_up_replanners and self.replanners:
            self.phase = "warm-up"
            self.warm_up()
        self._start_streaming()
        self.phase = "take-off"
        if not self._take_off():
            self._safe_land("take-off failed")
            return self._finish(FlightEnd.TAKEOFF_FAILED, "take-off failed; every vehicle told to land")
        # Mission time 0 on a streamer tick: every setpoint is sampled at a multiple of its period.
        period = 1.0 / opts.rate_hz
        self._t0 = self._stream_t0 + math.ceil((self.clock.now() + 0.5 - self._stream_t0) / period) * period
        assert self._streamer is not None
        self._streamer.mission_start_s = self._t0
        for r in self.runs.values():
            with r.lock:
                r.commanded_s = max(r.commanded_s, self.clock.now())
            r.transition(VehicleState.MISSION, "mission starts")
        if self.on_mission_start is not None:
            self.on_mission_start(self._t0)
        self.event(f"mission starts: {self.scenario.timing.horizon_s:g} s on one clock for {len(self.runs)} vehicles")
        self.phase = "mission"
        end, why = self._monitor_until(self.scenario.timing.horizon_s + opts.hold_at_end_s)
        if end is FlightEnd.COMPLETED:
            self.phase = "landing"
            self.event("mission complete: landing every vehicle at home")
            self._land_all()
        else:
            self._safe_land(why)
        return self._finish(end, why)

    def _abort(self, end: FlightEnd, why: str) -> FlightOutcome:
        if self.phase in ("connecting", "pre-flight", "warm-up"):
            return self._finish(end, f"{why} before take-off; nothing was armed")
        try:
            self._safe_land(why)
        except KeyboardInterrupt:
            self._landing_stop.set()
            self.safe_event("second Ctrl-C: LAND to every vehicle now; not waiting for touchdown", "WARN")
            try:
                self._command_land_now()
            except KeyboardInterrupt:
                pass
            return self._finish(end, f"{why}; LAND sent to every vehicle, touchdown not awaited")
        return self._finish(end, f"{why}; every vehicle told to land")

    def _start_streaming(self) -> None:
        # SCHED_FIFO when the OS grants it (p99 timing error 1 ms instead of tens
        # of ms on a loaded machine, benchmarks/results/streaming.json); the
        # streamer falls back to normal scheduling with a warning otherwise.
        streamer = SetpointStreamer(self.clock, rate_hz=self.options.rate_hz, realtime_priority=self.options.realtime_priority)
        for name, r in self.runs.items():
            # Relaxed (replan) limits: the vehicle's own envelope. The velocity slack
            # lets a replan brake a vehicle a gust pushed beyond it; NaN, positions
            # outside the workspace and absurd values are still refused.
            limits = setpoint_limits(
                self.scenario, name, allow_replan_limits=True, velocity_tolerance_mps=1.5
            )
            target = StreamTarget(name, _TimedSink(r, self.clock, self), r.frame, limits, r.link.target_system or 1, r.link.target_component)
            # Until the climb is done every vehicle is held at its take-off point
            # (PX4 climbs to it in OFFBOARD; ArduCopter gets nothing until airborne).
            yaw0 = float(r.reference.sample(r.reference.t0_s).yaw_enu_rad)
            takeoff_hold = _hold_trajectory(-1e9, self._takeoff_point(r), yaw0, 0.0)
            streamer.add_vehicle(target, takeoff_hold)
            r.force_reference(takeoff_hold)
            listener = functools.partial(self._on_message, r)
            r.link.add_listener(listener)
            self._listeners[name] = listener
        self._stream_t0 = self.clock.now()
        for r in self.runs.values():
            r.attach(streamer)
        streamer.start(first_deadline_s=self._stream_t0, mission_start_s=self._stream_t0 + 1e9)
        self._streamer = streamer
        self.streaming = True
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(self.runs)), thread_name_prefix="replan")
        self._command_pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(self.runs)),
                                                                   thread_name_prefix="command")

    def _take_off(self) -> bool:
        """Climb to each take-off point, then transit to the plan's start and settle there.

        PX4: setpoints at the take-off point already stream; OFFBOARD, arm: it
        climbs. ArduCopter: GUIDED, arm, NAV_TAKEOFF, and no position target
        until the take-off height is reached (a target received while landed
        replaces the take-off: ``ModeGuided::set_destination_posvelaccel``).
        Once every vehicle is up, the plan's first sample is streamed (the
        transit), and the mission clock starts only when every vehicle is
        settled there.
        """
        opts = self.options
        self.clock.sleep_until(self.clock.now() + opts.prestream_s)  # streaming before OFFBOARD (advice to the sender)
        for name, r in self.runs.items():
            top = self._takeoff_point(r)
            climb = max(float(top[2] - r.ground_enu_m[2]), 0.3)
            r.transition(VehicleState.TAKING_OFF, "take-off")
            self._took_off = True
            # Each command is resolved against the telemetry that follows it: a lost
            # ACK with the vehicle armed / switched (HEARTBEAT newer than the command) is a success.
            offboard = expect_mode(r.link, FlightMode.OFFBOARD)
            if r.autopilot is Autopilot.ARDUPILOT:
                steps: list[tuple[str, Callable[[], CommandResult], Expectation]] = [
                    ("GUIDED", functools.partial(r.link.set_mode, FlightMode.OFFBOARD), offboard),
                    ("arm", r.link.arm, expect_armed(True)),
                    (f"take-off to {climb:.1f} m", functools.partial(r.link.takeoff, climb),
                     expect_landed_state(LandedState.TAKEOFF, LandedState.IN_AIR)),
                ]
            else:
                steps = [
                    ("OFFBOARD", functools.partial(r.link.set_mode, FlightMode.OFFBOARD), offboard),
                    ("arm", r.link.arm, expect_armed(True)),
                ]
            for what, fn, expect in steps:
                # A refusal of the mode or arm command is retried a little later: on a lossy
                # link PX4 denies OFFBOARD until setpoints have come through again. NAV_TAKEOFF
                # is not idempotent and is sent once (the link resolves a lost ACK).
                tries = 1 if what.startswith("take-off") else opts.command_attempts
                for attempt in range(1, tries + 1):
                    if self._command(name, what, fn, expect):
                        break
                    if attempt == tries:
                        return False
                    self.safe_event(f"{name}: {what}: trying again ({attempt + 1} of {tries})", "WARN")
                    self.clock.sleep_until(self.clock.now() + opts.command_retry_s)
                with r.lock:
                    r.commanded_s = self.clock.now()
            self.event(f"{name}: taking off to {climb:.1f} m above the ground")
        if not self._wait_heights():
            return False
        for r in self.runs.values():
            r.force_reference(r.plan_trajectory)  # the plan's first sample until the mission starts: the transit
            with r.lock:
                r.send_targets = True
        return self._wait_settled()

    def _wait_heights(self) -> bool:
        """Every vehicle within a little of its take-off height (bounded by ``takeoff_timeout_s``)."""
        opts = self.options
        deadline = self.clock.now() + opts.takeoff_timeout_s
        low: list[str] = list(self.runs)
        while self.clock.now() < deadline:
            low = []
            for name, r in self.runs.items():
                snap = r.link.telemetry()
                if snap.local_position is None:
                    low.append(name)
                    continue
                pos, _ = snap.local_position.value.to_scenario(r.frame)
                top = self._takeoff_point(r)
                climb = float(top[2] - r.ground_enu_m[2])
                if pos[2] < top[2] - max(0.2, 0.2 * climb, r.accuracy.vert_m):
                    low.append(name)
            self._refresh_console()
            if not low:
                self.event("every vehicle reached its take-off height; transit to the plan's start")
                return True
            self.clock.sleep_until(self.clock.now() + 0.1)
            if self.interrupt_pending():
                raise KeyboardInterrupt
        self.event(f"take-off: {', '.join(low)} below the take-off height after {opts.takeoff_timeout_s:g} s"
                   + "".join(self._texts_hint(self.runs[n].link) for n in low), "ERROR")
        return False

    def start_tolerances(self, r: _VehicleRun) -> tuple[float, float]:
        """(position [m], speed [m/s]) within which ``r`` counts as settled at its start."""
        opts = self.options
        acc = r.accuracy
        # The mean velocity over the settle window averages the noise away; half
        # the reported speed accuracy still allows for its correlated part.
        speed = max(opts.start_speed_tolerance_mps, 0.5 * (acc.speed_mps or 0.0))
        return max(opts.start_tolerance_m, acc.position_m), speed

    def _wait_settled(self) -> bool:
        """Every vehicle settled at its start: the mean position and velocity over the
        last ``settle_window_s`` within :meth:`start_tolerances` (a single noisy
        sample proves nothing either way). Bounded by ``transit_timeout_s``."""
        opts = self.options
        deadline = self.clock.now() + opts.transit_timeout_s
        history: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {n: [] for n in self.runs}
        far: list[str] = list(self.runs)
        detail: dict[str, str] = {}
        while self.clock.now() < deadline:
            far = []
            now = self.clock.now()
            for name, r in self.runs.items():
                snap = r.link.telemetry()
                h = history[name]
                if snap.local_position is not None and snap.is_fresh("local_position", 0.5):
                    pos, vel = snap.local_position.value.to_scenario(r.frame)
                    h.append((snap.local_position.received_s, pos, vel))
                while h and h[0][0] < now - opts.settle_window_s:
                    h.pop(0)
                if len(h) < 3 or h[-1][0] - h[0][0] < 0.6 * opts.settle_window_s:
                    far.append(name)
                    continue
                mean_pos = np.mean([x[1] for x in h], axis=0)
                mean_vel = np.mean([x[2] for x in h], axis=0)
                dist = float(np.linalg.norm(mean_pos - r.reference.position_enu_m[0]))
                speed = float(np.linalg.norm(mean_vel))
                tol_p, tol_v = self.start_tolerances(r)
                detail[name] = f"{dist:.2f} m (tolerance {tol_p:.2f}) at {speed:.2f} m/s (tolerance {tol_v:.2f})"
                if dist > tol_p or speed > tol_v:
                    far.append(name)
            self._refresh_console()
            if not far:
                self.event("every vehicle is settled at its start position: " +
                           "; ".join(f"{n} {d}" for n, d in detail.items()))
                return True
            self.clock.sleep_until(self.clock.now() + 0.1)
            if self.interrupt_pending():
                raise KeyboardInterrupt
        self.event(
            f"take-off: {', '.join(far)} not settled at the start position after {opts.transit_timeout_s:g} s ("
            + "; ".join(f"{n}: {detail.get(n, 'no position')}" for n in far) + ")", "ERROR",
        )
        return False

    # ------------------------------------------------------------------ telemetry (receive threads)
    def _on_message(self, r: _VehicleRun, msg: Any) -> None:
        """Every message of ``r``'s link, on its receive thread."""
        mtype = msg.get_type()
        if mtype == "LOCAL_POSITION_NED":
            self._on_position(r)
        elif mtype == "HEARTBEAT":
            self._on_heartbeat(r, msg)
        elif mtype == "SYS_STATUS":
            rem = int(getattr(msg, "battery_remaining", -1))
            low = 0 <= rem < self.options.min_battery_pct / 2
            r.battery_watch.observe(low, self.clock.now(), f"battery {rem}% (below {self.options.min_battery_pct / 2:g}%)")
        elif mtype == "GLOBAL_POSITION_INT" and self.scenario.origin is not None and r.frame.origin is not None:
            try:
                enu = geodetic_to_enu(msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, self.scenario.origin)
            except (ValueError, OverflowError):
                return
            r.gate.note_global(int(msg.time_boot_ms) / 1000.0, np.asarray(enu, dtype=float))

    def _on_heartbeat(self, r: _VehicleRun, msg: Any) -> None:
        ap = autopilot_from_heartbeat(int(getattr(msg, "autopilot", 0)))
        if ap is None or msg.get_srcComponent() != r.link.target_component:
            return  # a GCS or another component: not the autopilot's state
        now = self.clock.now()
        if now <= r.commanded_s or not r.in_states(VehicleState.MISSION, VehicleState.REPLANNING, VehicleState.HOLDING):
            return  # only messages newer than the last command, and only in flight
        if r.autopilot_hold:
            r.status_watch.reset()
            return
        armed = bool(int(msg.base_mode) & _MAV_MODE_FLAG_SAFETY_ARMED)
        mode = decode_mode(ap, int(msg.custom_mode))
        odd = not (armed and mode == r.offboard_mode_name)
        what = "disarmed" if not armed else f"left {r.offboard_mode_name} (now {mode})"
        r.status_watch.observe(odd, now, what)

    def _on_position(self, r: _VehicleRun) -> None:
        snap = r.link.telemetry()
        lp = snap.local_position
        if lp is None or lp.received_s <= r.last_sample_s:
            return
        r.last_sample_s = lp.received_s
        pos, vel = lp.value.to_scenario(r.frame)
        check = r.gate.check(lp.value.time_boot_ms / 1000.0, pos, vel, received_s=lp.received_s)
        if self._t0 is None:
            return
        t_sample = lp.received_s - self._t0
        st = snap.status.value if snap.status is not None else None
        att = snap.attitude
        yaw = yaw_ned_to_enu(att.value.yaw_ned_rad) if att is not None else math.nan
        try:
            self.log.state(r.name, t_sample, pos, vel, yaw, st.mode_name if st else "", bool(st and st.armed),
                           trusted=check.trusted, why=check.reason)
        except Exception:
            log.exception("logging a state failed")
        r.note_sample(t_sample, pos, vel, check.trusted)
        if not check.trusted:
            if r.gate.untrusted_since == lp.received_s:  # once per untrusted spell
                self.safe_event(f"{r.name}: telemetry sample rejected at t={t_sample:.2f} s ({check.reason}); "
                                "not steering on it", "WARN")
            return
        if self.phase != "mission":
            return
        horizon = self.scenario.timing.horizon_s
        ref = r.reference.sample(max(0.0, t_sample))
        ref_pos = np.asarray(ref.position_enu_m)
        error = float(np.linalg.norm(pos - ref_pos))
        r.note_error(t_sample, error, 0.0 <= t_sample <= horizon)
        if self.recorder is not None:
            try:
                self.recorder.log_state(t_sample, r.name, pos, yaw)
                self.recorder.log_setpoint(t_sample, r.name, ref_pos)
            except Exception:
                log.exception("recording a state failed")
        self._maybe_replan(r, t_sample, lp.received_s, pos, vel)

    def _maybe_replan(self, r: _VehicleRun, t_sample: float, received_s: float, pos: np.ndarray, vel: np.ndarray) -> None:
        opts = self.options
        horizon = self.scenario.timing.horizon_s
        if not (opts.replan and r.name in self.replanners and self._pool is not None) or r.autopilot_hold or r.lost:
            return
        holding = r.in_states(VehicleState.HOLDING)
        retry = holding and r.retry_at_s is not None and t_sample >= r.retry_at_s
        asked = bool(r.replan_requested)
        deviating = r.error_m > self.threshold_m(r) and not holding
        if not (deviating or retry or asked) or not (0.0 <= t_sample < horizon - 1.0):
            return
        if t_sample - r.last_replan_t < opts.replan_cooldown_s and not asked:
            return
        if not r.try_transition(VehicleState.REPLANNING, "deviation" if deviating else ("asked" if asked else "retry"),
                                only_from=[VehicleState.MISSION, VehicleState.HOLDING]):
            return
        with r.lock:
            why, r.replan_requested = r.replan_requested, ""
        job = self._job(r, t_sample, received_s, pos, vel)
        r.note_replan_started(t_sample)
        if asked:
            self.safe_event(f"{r.name}: replanning from t={job.t_event_s:.2f} s because {why}", "WARN")
        elif retry:
            self.safe_event(f"{r.name}: holding since a failed replan; trying again from t={job.t_event_s:.2f} s", "WARN")
        else:
            self.safe_event(
                f"{r.name}: deviation {r.error_m:.2f} m > {self.threshold_m(r):.2f} m at t={t_sample:.2f} s; "
                f"replanning from t={job.t_event_s:.2f} s",
                "WARN",
            )
        try:
            self._pool.submit(self.replanning.run, r, job)
        except RuntimeError:  # the pool is shutting down: the flight is ending
            r.try_transition(VehicleState.MISSION, "flight ending", only_from=[VehicleState.REPLANNING])

    def _job(self, r: _VehicleRun, t_sample: float, received_s: float, pos: np.ndarray, vel: np.ndarray) -> _Job:
        """A replan from the state predicted a lead ahead of the sample at ``t_sample``."""
        dt = self.scenario.timing.dt_s
        period = 1.0 / self.options.rate_hz
        # On a streamer tick: the first new setpoint goes out exactly at t_event.
        t_event = math.ceil((t_sample + self.replan_lead_s()) / period - 1e-9) * period
        k = math.ceil(t_event / dt - 1e-9)
        if 1e-9 < k * dt - t_event < 0.25 * dt:  # no sliver of a first interval for the solver
            t_event = k * dt
        # Predict the state at t_event (constant acceleration, bounded by the
        # relaxed limits): by the time the replan is ready the vehicle is there.
        tau = t_event - t_sample
        amax = np.asarray(self.scenario.vehicle(r.name).replan_max_acceleration_mps2, dtype=float)
        acc = np.clip(r.acc_enu_mps2, -amax, amax)
        return _Job(t_event, pos + vel * tau + 0.5 * acc * tau * tau, vel + acc * tau, received_s)

    def next_job(self, r: VehicleMachine) -> _Job | None:
        """A fresh replan job for ``r`` from its newest trusted sample (a retry after a refused swap)."""
        with r.lock:
            trusted = r.trusted
        if trusted is None or self._t0 is None:
            return None
        t_s, pos, vel = trusted
        t_now = self.mission_time()
        # The sample is old by now: predict from it to a lead past *now*.
        job = self._job(self.runs[r.name], max(t_s, t_now), self._t0 + t_s, pos, vel)
        tau = job.t_event_s - t_s
        amax = np.asarray(self.scenario.vehicle(r.name).replan_max_acceleration_mps2, dtype=float)
        acc = np.clip(r.acc_enu_mps2, -amax, amax)
        return _Job(job.t_event_s, pos + vel * tau + 0.5 * acc * tau * tau, vel + acc * tau, job.received_s)

    def request_replan(self, r: VehicleMachine, why: str) -> None:
        """Ask ``r`` to replan on its next trusted sample (another vehicle holds in its path)."""
        run = self.runs.get(r.name)
        if run is None:
            return
        if not self.options.replan or run.name not in self.replanners:
            self._hold_in_place(run, f"{why}, and it cannot replan")
            return
        with run.lock:
            run.replan_requested = why

    def _hold_in_place(self, r: _VehicleRun, why: str) -> None:
        """``r`` holds (it cannot replan around what blocks it); on a worker when there is one."""
        if self._command_pool is not None:
            try:
                self._command_pool.submit(self.replanning.hold, r, why)
                return
            except RuntimeError:
                pass
        self.replanning.hold(r, why)

    # ------------------------------------------------------------------ monitor (calling thread)
    def _monitor_until(self, t_end: float) -> tuple[FlightEnd, str]:
        opts = self.options
        period = 1.0 / opts.monitor_hz
        deadline = self.clock.now()
        while True:
            deadline += period
            self.clock.sleep_until(deadline)
            t = self.mission_time()
            if self.on_monitor_tick is not None:
                self.on_monitor_tick(t)
            if t > t_end:
                return FlightEnd.COMPLETED, "completed"
            now = self.clock.now()
            for name, r in self.runs.items():
                snap = r.link.telemetry()
                if snap.local_position is None or snap.age_s("local_position") > opts.link_timeout_s:
                    with r.lock:
                        r.lost = True
                    self.safe_event(
                        f"{name}: link lost (no position for {opts.link_timeout_s:g} s); its own failsafe acts "
                        f"(hold, then land); the others are landed from here",
                        "ERROR",
                    )
                    return FlightEnd.LINK_LOST, f"link to {name} lost"
                since = r.gate.untrusted_since
                if since is not None and now - since > opts.untrusted_alarm_s and not r.autopilot_hold:
                    self._telemetry_inconsistent(r, r.gate.last_reason)
                    continue
                low = r.battery_watch.confirmed()
                if low:
                    self.safe_event(f"{name}: {low} mid-mission, confirmed over "
                                    f"{r.battery_watch.confirm_s:g} s of SYS_STATUS", "ERROR")
                    return FlightEnd.CHECK_FAILED, f"{name} {low}"
                if t < 0.0 or r.autopilot_hold:
                    continue
                odd = r.status_watch.confirmed()
                if odd:
                    self.safe_event(f"{name}: {odd} mid-mission (confirmed over {r.status_watch.confirm_s:g} s "
                                    "of HEARTBEATs); the flight cannot go on", "ERROR")
                    return FlightEnd.CHECK_FAILED, f"{name} {odd}"
            self._refresh_console()

    def _telemetry_inconsistent(self, r: _VehicleRun, reason: str) -> None:
        """Alarm; the autopilot holds ``r`` (HOLD/BRAKE), the fleet keeps clear of where it was last trusted."""
        with r.lock:
            r.autopilot_hold = True
            r.alarmed = True
            r.send_targets = False  # never steered towards a telemetry point
        with r.lock:
            trusted = r.trusted
        t_now = self.mission_time()
        where = ""
        if trusted is not None and math.isfinite(t_now):
            point = np.asarray(trusted[1], dtype=float)
            where = " at (" + ", ".join(f"{x:.2f}" for x in point) + ") m, where it was last trusted"
            yaw = float(r.reference.sample(max(0.0, t_now)).yaw_enu_rad)
            hold = _hold_trajectory(t_now, point, yaw, self.scenario.timing.horizon_s)
            with self.swap_lock:
                r.force_reference(hold)  # what the fleet keeps clear of; not streamed (send_targets off)
            with r.lock:
                r.hold_point_enu_m = point
                r.hold_reason = "telemetry inconsistent"
            self.replanning.tell_others(r, hold, t_now)
        try:
            r.transition(VehicleState.HOLDING, f"telemetry inconsistent: {reason}")
        except TransitionError:
            pass
        self.safe_event(f"{r.name}: ALARM telemetry inconsistent ({reason}); the autopilot holds it{where}; "
                        "no setpoint or replan is based on its telemetry", "ERROR")
        mode = FlightMode.HOLD
        if self._command_pool is not None:
            try:
                self._command_pool.submit(self._command, r.name, "HOLD", functools.partial(r.link.set_mode, mode),
                                          expect_mode(r.link, mode))
            except RuntimeError:
                pass

    # ------------------------------------------------------------------ ending
    def _refresh_console(self) -> None:
        if self.console is None:
            return
        try:
            rows = []
            t = self.mission_time()
            for name, r in self.runs.items():
                snap = r.link.telemetry()
                st = snap.status.value if snap.status is not None else None
                bat = snap.battery.value.remaining_pct if snap.battery is not None else None
                task = ""
                if math.isfinite(t):
                    for w in self.plan.vehicles[name].tasks:
                        if w.start_s <= t <= w.end_s:
                            task = w.task
                rows.append(
                    VehicleStatus(
                        name, st.mode_name if st else "?", bool(st and st.armed), snap.age_s("local_position"),
                        r.error_m, task, r.replans, r.last_replan_ms, float(bat) if bat is not None and bat >= 0 else None,
                        r.last_latency_ms,
                    )
                )
            self.console.update(FleetStatus(t if math.isfinite(t) else 0.0, self.scenario.timing.horizon_s, self.phase, rows))
        except KeyboardInterrupt:
            raise
        except Exception:  # the console is a view: it must not stop a landing
            log.exception("console update failed")

    def _hold_all_here(self) -> None:
        t = self._t_for_log()
        with self.swap_lock:
            for r in self.runs.values():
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
                point, _moved = safe_hold_point(self.scenario, here)
                yaw = float(r.reference.sample(max(0.0, t)).yaw_enu_rad)
                r.force_reference(_hold_trajectory(t, point, yaw, t))

    def _enter(self, r: VehicleMachine, state: VehicleState, why: str) -> None:
        try:
            r.transition(state, why)
        except TransitionError:
            pass

    def _safe_land(self, why: str) -> None:
        """Every vehicle with a live link holds where it is, then lands (and the landing is confirmed)."""
        self.phase = "failsafe"
        self.safe_event(f"safe state ({why}): hold, then land", "WARN")
        for r in self.runs.values():
            if r.airborne_state:
                self._enter(r, VehicleState.FAILSAFE, why)
        self._hold_all_here()
        for name, r in self.runs.items():
            if r.lost or not self._took_off:
                continue
            self._command(name, "HOLD", functools.partial(r.link.set_mode, FlightMode.HOLD),
                          expect_mode(r.link, FlightMode.HOLD))
        self.clock.sleep_until(self.clock.now() + self.options.hold_before_land_s)
        self._land_all()

    def _command_land_now(self) -> None:
        """LAND to every vehicle once, no waiting (a second Ctrl-C)."""
        for name, r in self.runs.items():
            if not self._took_off or name in self.landing_reports and self.landing_reports[name].confirmed:
                continue
            self._command(name, "LAND", functools.partial(r.link.set_mode, FlightMode.LAND))

    def _land_all(self) -> None:
        """Land every vehicle that took off and confirm it (one supervisor thread per vehicle)."""
        opts = self.options
        self.phase = "landing"
        for r in self.runs.values():
            if not r.in_states(VehicleState.LANDING, VehicleState.LANDED):
                self._enter(r, VehicleState.LANDING, "landing")
        if not self._took_off:
            return
        self._hold_all_here()  # the streamed hold until LAND is accepted
        policy = LandingPolicy(timeout_s=opts.land_timeout_s, resend_s=opts.land_resend_s,
                               link_timeout_s=opts.link_timeout_s)
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(self.runs)), thread_name_prefix="landing")
        futures = {name: pool.submit(land_vehicle, r, self.clock, policy, self.safe_event, self._landing_stop)
                   for name, r in self.runs.items()}
        pending = dict(futures)
        try:
            while pending:
                for name, fut in list(pending.items()):
                    if not fut.done():
                        continue
                    del pending[name]
                    try:
                        report = fut.result(timeout=0)
                    except Exception as exc:  # noqa: BLE001 - a supervisor bug is an unconfirmed landing, said so
                        report = LandingReport(name, False, None, "", None,
                                               f"landing supervisor failed: {type(exc).__name__}: {exc}")
                    self._landing_done(report)  # as each one ends, not all at the end
                self._refresh_console()
                if pending:
                    self.clock.sleep_until(self.clock.now() + 0.1)
        finally:
            self._landing_stop.set()
            pool.shutdown(wait=False)
        self._stop_streaming()
        bad = [rep for rep in self.landing_reports.values() if not rep.confirmed]
        if not bad:
            self.safe_event("every vehicle landed and disarmed")
        lost = [rep.vehicle for rep in bad if self.runs[rep.vehicle].lost]
        if lost:
            self.safe_event(f"{', '.join(lost)}: link still lost; its own failsafe (hold, then land) is in charge", "ERROR")

    def _landing_done(self, report: LandingReport) -> None:
        self.landing_reports[report.vehicle] = report
        r = self.runs[report.vehicle]
        if report.confirmed:
            self._enter(r, VehicleState.LANDED, "landed and disarmed")
        try:
            self.log.landing(report.vehicle, report.confirmed, report.position_enu_m, report.mode, report.armed,
                             report.detail)
        except Exception:
            log.exception("logging a landing failed")
        self.safe_event(report.describe(), "INFO" if report.confirmed else "ERROR")

    def _stop_streaming(self) -> None:
        """Stop sending setpoints (the streamer object stays: workers may still hold it)."""
        self.streaming = False
        if self._streamer is not None:
            self._streamer.stop()

    def _finish(self, end: FlightEnd, message: str) -> FlightOutcome:
        self._stop_streaming()
        for pool in (self._pool, self._command_pool):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        self._pool = self._command_pool = None
        for name, listener in self._listeners.items():
            try:
                self.runs[name].link.remove_listener(listener)
            except ValueError:
                pass
        self._listeners.clear()
        if self._took_off:
            for name in self.runs:
                if name not in self.landing_reports:
                    self._landing_done(LandingReport(name, False, None, "", None, "landing not awaited"))
        self.phase = end.value
        self._refresh_console()
        with self._records_lock:
            records = tuple(self.replan_records)
        self.safe_event(f"flight ended: {message}", "INFO" if end is FlightEnd.COMPLETED else "WARN")
        return FlightOutcome(
            end, message, records, {n: r.max_error_m for n, r in self.runs.items()},
            {n: tuple(r.errors) for n, r in self.runs.items()}, dict(self.landing_reports),
        )
