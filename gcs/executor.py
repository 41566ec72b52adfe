"""Mission execution: fly a fleet plan over MAVLink links, replan on deviation.

Threads and who owns what:

- each :class:`~mavlink_bridge.link.VehicleLink` has its own receive thread;
  a listener on it handles every LOCAL_POSITION_NED as it arrives: it writes
  the sample to the flight log and the recording, measures the error against
  the vehicle's current reference and, when the error exceeds the scenario's
  ``replan.threshold`` (eta), hands a replan to the worker pool (it never
  waits for it);
- one :class:`~mavlink_bridge.setpoints.SetpointStreamer` thread sends every
  vehicle's setpoints on fixed deadlines; it never waits for anything else;
- replans run on a worker pool, one worker per vehicle; a finished replan is
  swapped into the streamer atomically. The new window starts at the state
  the vehicle is predicted to have at ``t_event`` (a little ahead of the
  deviating sample, so that the result is ready before the vehicle gets
  there) and ends exactly on the original plan's state, so the spliced
  reference is continuous in position and velocity where it rejoins;
- the calling thread runs the monitor loop on fixed deadlines: link health,
  mode checks, console, the end of the mission, and every failsafe.

Everything the flight sees is written to the :class:`~gcs.flight_log.FlightLog`
first (flushed per line), so nothing is lost whatever ends the flight.
"""

from __future__ import annotations

import concurrent.futures
import enum
import functools
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from gcs.console import ConsoleView, FleetStatus, VehicleStatus
from gcs.flight_log import FlightLog
from gcs.recording import FlightRecorder
from mavlink_bridge.clock import Clock
from mavlink_bridge.frames import VehicleFrame, geodetic_to_enu, ned_to_enu, yaw_ned_to_enu
from mavlink_bridge.link import (
    CommandResult,
    HeartbeatTimeout,
    LinkError,
    VehicleLink,
)
from mavlink_bridge.modes import FlightMode, UnsupportedModeError, mode_request
from mavlink_bridge.setpoints import SetpointLimits, SetpointStreamer, StreamTarget
from mavlink_bridge.telemetry import LandedState
from planning.plan import Plan
from planning.scenario import Autopilot, Scenario
from planning.trajectory import Trajectory, splice_window
from planning.verdict import ReplanRecord

log = logging.getLogger(__name__)

# MAVLink message ids we ask for at a useful rate.
_LOCAL_POSITION_NED = 32
_ATTITUDE = 30
_EXTENDED_SYS_STATE = 245
_GLOBAL_POSITION_INT = 33


class ReplannerLike(Protocol):
    """What the executor needs of a replanner (:class:`planning.replanner.Replanner`)."""

    def replan(self, t_event_s: float, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray) -> Any:
        """A result with ``status`` (``OK`` when usable), ``trajectory`` (the new window,
        None unless OK), ``message`` and optionally ``solve_time_s``."""
        ...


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
    position_timeout_s: float = 3.0
    prestream_s: float = 1.2
    takeoff_timeout_s: float = 20.0
    start_tolerance_m: float = 0.15
    home_tolerance_m: float = 1.0
    min_battery_pct: float = 20.0
    link_timeout_s: float = 1.5
    #: A vehicle out of its offboard mode (or disarmed) this long mid-mission fails the flight [s].
    mode_grace_s: float = 0.6
    hold_at_end_s: float = 1.0
    hold_before_land_s: float = 1.0
    land_timeout_s: float = 25.0
    replan: bool = True
    #: Least lead of a replan: it starts from the state predicted this far
    #: after the deviating sample [s], rounded up to a streamer tick. The
    #: executor lengthens it to 1.5 times the replanner's recent compute
    #: time (in clock seconds) plus 10 ms.
    replan_lead_s: float = 0.05
    replan_max_lead_s: float = 0.6
    replan_cooldown_s: float = 0.5
    #: Solve a replan once before take-off (warms the solver, measures its time).
    warm_up_replanners: bool = True


@dataclass
class _PendingSwap:
    """A swapped-in replan whose first new setpoint has not been sent yet."""

    t_event_s: float
    received_s: float
    sent_s: float | None = None
    done: threading.Event = field(default_factory=threading.Event)


@dataclass
class _VehicleRun:
    name: str
    link: VehicleLink
    frame: VehicleFrame
    reference: Trajectory
    plan_trajectory: Trajectory
    autopilot: Autopilot = Autopilot.PX4
    offboard_mode_name: str = ""
    replanning: bool = False
    holding: bool = False
    replans: int = 0
    last_replan_t: float = -math.inf
    last_replan_ms: float | None = None
    last_latency_ms: float | None = None
    last_sample_s: float = -math.inf
    error_m: float = math.nan
    max_error_m: float = 0.0
    lost: bool = False
    out_of_mode_since_s: float | None = None
    pending: _PendingSwap | None = None
    #: After a failed replan the vehicle holds; from this mission time on it tries again [s].
    retry_at_s: float | None = None
    #: Previous sample (mission time [s], velocity [m/s; ENU]), for the acceleration estimate.
    prev_vel: tuple[float, np.ndarray] | None = None
    acc_enu_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    errors: list[tuple[float, float]] = field(default_factory=list)


@dataclass(frozen=True)
class FlightOutcome:
    """How the flight ended and what it did.

    ``errors`` holds, per vehicle, every (mission time [s], position error
    against the reference being flown [m]) the monitor saw during the mission.
    """

    end: FlightEnd
    message: str
    replans: tuple[ReplanRecord, ...] = field(default_factory=tuple)
    max_error_m: Mapping[str, float] = field(default_factory=dict)
    errors: Mapping[str, tuple[tuple[float, float], ...]] = field(default_factory=dict)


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
    t = np.array([t_s, max(horizon_s, t_s) + 1.0])
    p = np.tile(pos_enu_m, (2, 1))
    return Trajectory(t, p, np.zeros((2, 3)), np.zeros((2, 3)), np.full(2, yaw_enu_rad))


def _status_text(status: Any) -> str:
    return str(getattr(status, "value", getattr(status, "name", status))).lower()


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
        self._records_lock = threading.Lock()
        self._streamer: SetpointStreamer | None = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._listeners: dict[str, Callable[[Any], None]] = {}
        self._t0: float | None = None
        self._compute_clock_s = 0.0
        self._stream_t0 = 0.0
        self._landing_commanded: set[str] = set()
        self.phase = "connecting"

    # ------------------------------------------------------------------ helpers
    def mission_time(self) -> float:
        """Mission time now [s] (-inf before the start is fixed)."""
        return -math.inf if self._t0 is None else self.clock.now() - self._t0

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

    def _command(self, name: str, what: str, fn: Callable[[], CommandResult]) -> bool:
        try:
            res = fn()
        except (LinkError, UnsupportedModeError, OSError) as exc:
            self.event(f"{name}: {what} failed: {exc}", "ERROR")
            return False
        if not res.ok:
            self.event(f"{name}: {what} refused: {res.status.name.lower()} after {res.attempts} attempt(s)", "ERROR")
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
            for msg_id, hz in ((_LOCAL_POSITION_NED, 30.0), (_ATTITUDE, 20.0), (_EXTENDED_SYS_STATE, 5.0), (_GLOBAL_POSITION_INT, 10.0)):
                try:
                    link.request_message_interval(msg_id, hz)
                except LinkError:
                    pass  # rates are a wish; the checks below are what matters
            deadline = self.clock.now() + opts.position_timeout_s
            snap = link.telemetry()
            while not snap.is_fresh("local_position", 1.0) and self.clock.now() < deadline:
                self.clock.sleep_until(self.clock.now() + 0.05)
                snap = link.telemetry()
            if not snap.is_fresh("local_position", 1.0) or snap.local_position is None:
                failures.append(f"{name}: no position estimate (LOCAL_POSITION_NED) within {opts.position_timeout_s:g} s")
                continue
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
            self.runs[name] = _VehicleRun(name, link, frame, traj, traj, status.autopilot, offboard)
        if failures:
            raise PreflightError(failures)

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

    # ------------------------------------------------------------------ flight
    def run(self) -> FlightOutcome:
        """Pre-flight, take-off, mission, landing. Ctrl-C lands everyone (a second one stops waiting)."""
        try:
            return self._run()
        except KeyboardInterrupt:
            self.event("Ctrl-C: every vehicle holds, then lands (Ctrl-C again: land at once, stop waiting)", "WARN")
            return self._abort(FlightEnd.INTERRUPTED, "interrupted by the operator")
        except Exception as exc:  # a bug of ours must still bring the fleet down safely
            log.exception("flight failed")
            self.event(f"internal error: {type(exc).__name__}: {exc}", "ERROR")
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
            self.event("second Ctrl-C: LAND to every vehicle now; not waiting for touchdown", "WARN")
            try:
                self._command_land(skip_lost=False)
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
            limits = SetpointLimits.for_vehicle(
                self.scenario, name, allow_replan_limits=True, velocity_tolerance_mps=1.5
            )
            target = StreamTarget(name, _TimedSink(r, self.clock, self), r.frame, limits, r.link.target_system or 1, r.link.target_component)
            streamer.add_vehicle(target, r.reference)
            listener = functools.partial(self._on_message, r)
            r.link.add_listener(listener)
            self._listeners[name] = listener
        # Until the mission starts, every vehicle is held at its plan's first sample.
        self._stream_t0 = self.clock.now()
        streamer.start(first_deadline_s=self._stream_t0, mission_start_s=self._stream_t0 + 1e9)
        self._streamer = streamer
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(self.runs)), thread_name_prefix="replan")

    def _take_off(self) -> bool:
        opts = self.options
        self.clock.sleep_until(self.clock.now() + opts.prestream_s)  # PX4: > 2 Hz for 1 s first
        for name, r in self.runs.items():
            start = r.reference.position_enu_m[0]
            if r.autopilot is Autopilot.ARDUPILOT:
                # ArduCopter: GUIDED, arm, NAV_TAKEOFF; position targets are followed once airborne.
                climb = max(float(start[2] - r.frame.offset_enu_m[2]), 0.3)
                steps: list[tuple[str, Callable[[], CommandResult]]] = [
                    ("GUIDED", functools.partial(r.link.set_mode, FlightMode.OFFBOARD)),
                    ("arm", r.link.arm),
                    (f"take-off to {climb:.1f} m", functools.partial(r.link.takeoff, climb)),
                ]
            else:
                # PX4: OFFBOARD with setpoints already streaming, then arm: it climbs to the first setpoint.
                steps = [
                    ("OFFBOARD", functools.partial(r.link.set_mode, FlightMode.OFFBOARD)),
                    ("arm", r.link.arm),
                ]
            for what, fn in steps:
                if not self._command(name, what, fn):
                    return False
        deadline = self.clock.now() + opts.takeoff_timeout_s
        far: list[str] = []
        while self.clock.now() < deadline:
            far = []
            for name, r in self.runs.items():
                snap = r.link.telemetry()
                if snap.local_position is None:
                    far.append(name)
                    continue
                pos, vel = snap.local_position.value.to_scenario(r.frame)
                # At the start position *and* settled there, not passing through it on the climb.
                if np.linalg.norm(pos - r.reference.position_enu_m[0]) > opts.start_tolerance_m or np.linalg.norm(vel) > 0.25:
                    far.append(name)
            self._refresh_console()
            if not far:
                self.event("every vehicle is at its start position")
                return True
            self.clock.sleep_until(self.clock.now() + 0.1)
        self.event(f"take-off: {', '.join(far)} not at the start position after {opts.takeoff_timeout_s:g} s", "ERROR")
        return False

    # ------------------------------------------------------------------ telemetry (receive threads)
    def _on_message(self, r: _VehicleRun, msg: Any) -> None:
        """Every message of ``r``'s link, on its receive thread: log positions, detect deviations."""
        if msg.get_type() != "LOCAL_POSITION_NED" or self._t0 is None:
            return
        snap = r.link.telemetry()
        lp = snap.local_position
        if lp is None or lp.received_s <= r.last_sample_s:
            return
        r.last_sample_s = lp.received_s
        t_sample = lp.received_s - self._t0
        pos, vel = lp.value.to_scenario(r.frame)
        st = snap.status.value if snap.status is not None else None
        att = snap.attitude
        yaw = yaw_ned_to_enu(att.value.yaw_ned_rad) if att is not None else math.nan
        self.log.state(r.name, t_sample, pos, vel, yaw, st.mode_name if st else "", bool(st and st.armed))
        if r.prev_vel is not None and t_sample - r.prev_vel[0] > 1e-3:
            acc = (vel - r.prev_vel[1]) / (t_sample - r.prev_vel[0])
            r.acc_enu_mps2 = 0.5 * r.acc_enu_mps2 + 0.5 * acc  # a little smoothing of a differenced signal
        r.prev_vel = (t_sample, vel)
        if self.phase != "mission":
            return
        horizon = self.scenario.timing.horizon_s
        ref = r.reference.sample(max(0.0, t_sample))
        ref_pos = np.asarray(ref.position_enu_m)
        r.error_m = float(np.linalg.norm(pos - ref_pos))
        if 0.0 <= t_sample <= horizon:
            r.max_error_m = max(r.max_error_m, r.error_m)
            r.errors.append((t_sample, r.error_m))
        if self.recorder is not None:
            try:
                self.recorder.log_state(t_sample, r.name, pos, yaw)
                self.recorder.log_setpoint(t_sample, r.name, ref_pos)
            except Exception:
                log.exception("recording a state failed")
        opts = self.options
        retry = r.holding and r.retry_at_s is not None and t_sample >= r.retry_at_s
        if (
            opts.replan
            and (r.error_m > self.scenario.replan.threshold_m or retry)
            and 0.0 <= t_sample < horizon - 1.0
            and not r.replanning
            and (not r.holding or retry)
            and not r.lost
            and t_sample - r.last_replan_t >= opts.replan_cooldown_s
            and r.name in self.replanners
            and self._pool is not None
        ):
            self._start_replan(r, t_sample, lp.received_s, pos, vel)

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
                    r.lost = True
                    self.event(
                        f"{name}: link lost (no position for {opts.link_timeout_s:g} s); its own failsafe acts "
                        f"(hold, then land); the others are landed from here",
                        "ERROR",
                    )
                    return FlightEnd.LINK_LOST, f"link to {name} lost"
                bat = snap.battery.value.remaining_pct if snap.battery is not None else None
                if bat is not None and 0 <= bat < opts.min_battery_pct / 2:
                    self.event(f"{name}: battery {bat}% mid-mission (below {opts.min_battery_pct / 2:g}%)", "ERROR")
                    return FlightEnd.CHECK_FAILED, f"{name} battery low ({bat}%)"
                st = snap.status.value if snap.status is not None else None
                if st is None or (st.armed and st.mode_name == r.offboard_mode_name) or t < 0.0:
                    r.out_of_mode_since_s = None
                    continue
                if r.out_of_mode_since_s is None:
                    r.out_of_mode_since_s = now
                elif now - r.out_of_mode_since_s > opts.mode_grace_s:
                    what = "disarmed" if not st.armed else f"left {r.offboard_mode_name} (now {st.mode_name})"
                    self.event(f"{name}: {what} mid-mission; the flight cannot go on", "ERROR")
                    return FlightEnd.CHECK_FAILED, f"{name} {what}"
            self._refresh_console()

    # ------------------------------------------------------------------ replanning
    def _start_replan(self, r: _VehicleRun, t_sample: float, received_s: float, pos: np.ndarray, vel: np.ndarray) -> None:
        dt = self.scenario.timing.dt_s
        period = 1.0 / self.options.rate_hz
        # On a streamer tick: the first new setpoint goes out exactly at t_event.
        t_event = math.ceil((t_sample + self.replan_lead_s()) / period - 1e-9) * period
        k = math.ceil(t_event / dt - 1e-9)
        if 1e-9 < k * dt - t_event < 0.25 * dt:  # no sliver of a first interval for the solver
            t_event = k * dt
        # Predict the state at t_event (constant acceleration, bounded by the
        # relaxed limits): by the time the replan is ready the vehicle is
        # there, so the splice is seamless.
        tau = t_event - t_sample
        amax = np.asarray(self.scenario.vehicle(r.name).replan_max_acceleration_mps2, dtype=float)
        acc = np.clip(r.acc_enu_mps2, -amax, amax)
        p_pred = pos + vel * tau + 0.5 * acc * tau * tau
        v_pred = vel + acc * tau
        r.replanning = True
        r.last_replan_t = t_sample
        if r.holding:
            self.event(f"{r.name}: holding since a failed replan; trying again from t={t_event:.2f} s", "WARN")
        else:
            self.event(
                f"{r.name}: deviation {r.error_m:.2f} m > {self.scenario.replan.threshold_m:g} m at t={t_sample:.2f} s; "
                f"replanning from t={t_event:.2f} s",
                "WARN",
            )
        assert self._pool is not None
        others = {n: o.reference for n, o in self.runs.items() if n != r.name}
        try:
            self._pool.submit(self._replan_job, r, t_event, p_pred, v_pred, received_s, others)
        except RuntimeError:  # the pool is shutting down: the flight is ending
            r.replanning = False

    def _solve(self, r: _VehicleRun, t_event: float, pos: np.ndarray, vel: np.ndarray, others: Mapping[str, Trajectory]) -> Any:
        replanner = self.replanners[r.name]
        try:
            return replanner.replan(t_event, pos, vel, others=others)  # type: ignore[call-arg]
        except TypeError as exc:
            if "others" not in str(exc):
                raise
            return replanner.replan(t_event, pos, vel)

    def _replan_job(
        self, r: _VehicleRun, t_event: float, pos: np.ndarray, vel: np.ndarray, received_s: float,
        others: Mapping[str, Trajectory],
    ) -> None:
        try:
            self._replan_once(r, t_event, pos, vel, received_s, others)
        except Exception as exc:  # a bug here must never take the flight (or the worker) down
            log.exception("replan job failed")
            r.holding = True
            self.event(f"{r.name}: replan handling failed ({type(exc).__name__}: {exc}); the vehicle keeps its plan", "ERROR")
        finally:
            r.pending = None
            r.replanning = False

    def _replan_once(
        self, r: _VehicleRun, t_event: float, pos: np.ndarray, vel: np.ndarray, received_s: float,
        others: Mapping[str, Trajectory],
    ) -> None:
        t_start = time.perf_counter()
        c_start = self.clock.now()
        try:
            result = self._solve(r, t_event, pos, vel, others)
            status = _status_text(result.status)
            window: Trajectory | None = result.trajectory if status == "ok" else None
            message = str(getattr(result, "message", ""))
        except Exception as exc:  # a replanner bug must never take the flight down
            log.exception("replanner raised")
            window, status, message = None, "error", f"{type(exc).__name__}: {exc}"
        compute_s = time.perf_counter() - t_start
        self._compute_clock_s = 0.7 * self._compute_clock_s + 0.3 * (self.clock.now() - c_start)
        latency: float | None = None
        if window is not None and self._streamer is not None and self.phase == "mission":
            new_ref = splice_window(r.reference, window, r.plan_trajectory)
            pending = _PendingSwap(t_event, received_s)
            self._streamer.swap_trajectory(r.name, new_ref)
            r.reference = new_ref
            r.pending = pending
            # The latency the operator cares about ends at the first new setpoint on the wire.
            until = max(self.clock.now(), self._t0_or_now() + t_event) + 3.0 / self.options.rate_hz
            while not pending.done.is_set() and self.clock.now() < until and self._streamer is not None:
                pending.done.wait(0.002)
            if pending.sent_s is not None:
                latency = pending.sent_s - received_s
            if self.recorder is not None:
                try:
                    self.recorder.log_replan(t_event, r.name, window)
                except Exception:
                    log.exception("recording a replan failed")
            r.replans += 1
            r.holding = False
            r.retry_at_s = None
            r.last_replan_ms = compute_s * 1000.0
            r.last_latency_ms = None if latency is None else latency * 1000.0
            lat = f", first new setpoint {latency * 1000:.0f} ms after the deviating sample" if latency is not None else ""
            self.event(f"{r.name}: replan accepted (compute {compute_s * 1000:.0f} ms{lat})")
        elif window is not None:
            window = None
            status, message = "discarded", f"ready after the mission phase ended ({self.phase}); {message}"
        else:
            # No safe replan: hold where it is (inside the workspace) and say so;
            # once it has stopped, try again from there.
            snap = r.link.telemetry()
            t_now = self.mission_time()
            if snap.local_position is not None and self._streamer is not None and self._t0 is not None and self.phase == "mission":
                here, _ = snap.local_position.value.to_scenario(r.frame)
                ws, margin = self.scenario.workspace, self.scenario.safety.robustness_margin
                here = np.clip(here, np.asarray(ws.lo) + margin, np.asarray(ws.hi) - margin)
                yaw = float(r.reference.sample(max(0.0, t_now)).yaw_enu_rad)
                hold = _hold_trajectory(t_now, here, yaw, self.scenario.timing.horizon_s)
                self._streamer.swap_trajectory(r.name, hold)
                r.reference = hold
            r.holding = True
            r.retry_at_s = t_now + 2.0 * self.options.replan_cooldown_s
            self.event(f"{r.name}: no safe replan ({status}: {message}); the vehicle holds where it is", "ERROR")
        record = ReplanRecord(r.name, t_event, status, compute_s, latency, message)
        with self._records_lock:
            self.replan_records.append(record)
        self.log.replan(record, window)

    def _t0_or_now(self) -> float:
        return self._t0 if self._t0 is not None else self.clock.now()

    # ------------------------------------------------------------------ ending
    def _refresh_console(self) -> None:
        if self.console is None:
            return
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

    def _hold_all_here(self) -> None:
        if self._streamer is None:
            return
        t = self._t_for_log()
        for name, r in self.runs.items():
            snap = r.link.telemetry()
            if snap.local_position is None:
                continue
            here, _ = snap.local_position.value.to_scenario(r.frame)
            yaw = float(r.reference.sample(max(0.0, t)).yaw_enu_rad)
            try:
                self._streamer.swap_trajectory(name, _hold_trajectory(t, here, yaw, t))
            except KeyError:
                pass
            r.reference = _hold_trajectory(t, here, yaw, t)
            r.holding = True

    def _safe_land(self, why: str) -> None:
        """Every vehicle with a live link holds where it is, then lands."""
        self.phase = "failsafe"
        self.event(f"safe state ({why}): hold, then land", "WARN")
        self._hold_all_here()
        for name, r in self.runs.items():
            if r.lost:
                continue
            self._command(name, "HOLD", functools.partial(r.link.set_mode, FlightMode.HOLD))
        self.clock.sleep_until(self.clock.now() + self.options.hold_before_land_s)
        self._land_all(skip_lost=True)

    def _command_land(self, skip_lost: bool) -> None:
        for name, r in self.runs.items():
            if (skip_lost and r.lost) or name in self._landing_commanded:
                continue
            if self._command(name, "LAND", functools.partial(r.link.set_mode, FlightMode.LAND)) or self._command(
                name, "NAV_LAND", r.link.land
            ):
                self._landing_commanded.add(name)

    def _land_all(self, skip_lost: bool = False) -> None:
        opts = self.options
        self.phase = "landing"
        self._command_land(skip_lost)
        if self._streamer is not None:
            self._streamer.stop()
            self._streamer = None
        deadline = self.clock.now() + opts.land_timeout_s
        pending = set(self.runs)
        while pending and self.clock.now() < deadline:
            for name in list(pending):
                r = self.runs[name]
                snap = r.link.telemetry()
                fresh = snap.local_position is not None and snap.age_s("local_position") <= opts.link_timeout_s
                if r.lost and fresh and name not in self._landing_commanded:
                    r.lost = False
                    self.event(f"{name}: link back; commanding it to land")
                    self._command_land(skip_lost=True)
                if snap.status is not None and not snap.status.value.armed and fresh:
                    pending.discard(name)
                    continue
                ls = snap.landed_state
                if fresh and ls is not None and ls.value is LandedState.ON_GROUND and name in self._landing_commanded:
                    self._command(name, "disarm", r.link.disarm)
                    pending.discard(name)
            self._refresh_console()
            self.clock.sleep_until(self.clock.now() + 0.1)
        lost = sorted(n for n in pending if self.runs[n].lost)
        stuck = sorted(n for n in pending if not self.runs[n].lost)
        if lost:
            self.event(f"{', '.join(lost)}: link still lost; its own failsafe (hold, then land) is in charge", "ERROR")
        if stuck:
            self.event(f"{', '.join(stuck)}: not landed after {opts.land_timeout_s:g} s", "ERROR")
        if not pending:
            self.event("every vehicle landed and disarmed")

    def _finish(self, end: FlightEnd, message: str) -> FlightOutcome:
        if self._streamer is not None:
            self._streamer.stop()
            self._streamer = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        for name, listener in self._listeners.items():
            try:
                self.runs[name].link.remove_listener(listener)
            except ValueError:
                pass
        self._listeners.clear()
        self.phase = end.value
        self._refresh_console()
        with self._records_lock:
            records = tuple(self.replan_records)
        self.event(f"flight ended: {message}", "INFO" if end is FlightEnd.COMPLETED else "WARN")
        return FlightOutcome(
            end, message, records, {n: r.max_error_m for n, r in self.runs.items()},
            {n: tuple(r.errors) for n, r in self.runs.items()},
        )
