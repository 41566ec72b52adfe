"""Mission execution: fly a fleet plan over MAVLink links, replan on deviation.

Threads and who owns what:

- each :class:`~mavlink_bridge.link.VehicleLink` has its own receive thread
  (telemetry, command acks);
- one :class:`~mavlink_bridge.setpoints.SetpointStreamer` thread sends every
  vehicle's setpoints on fixed deadlines; it never waits for anything else;
- replans run on a worker pool; a finished replan is swapped into the
  streamer atomically (the spliced trajectory is continuous in position and
  velocity because it starts from the vehicle's predicted state at a future
  plan sample and rejoins the plan exactly);
- the calling thread runs the monitor loop at ``monitor_hz`` on fixed
  deadlines: it reads telemetry, writes the flight log, the recording and
  the console, and decides on replans and failsafes.

Everything the flight sees is written to the :class:`~gcs.flight_log.FlightLog`
first (flushed per line), so nothing is lost whatever ends the flight.
"""

from __future__ import annotations

import concurrent.futures
import enum
import functools
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from gcs.console import ConsoleView, FleetStatus, VehicleStatus
from gcs.flight_log import FlightLog
from gcs.postflight import splice
from gcs.recording import FlightRecorder
from mavlink_bridge.clock import Clock
from mavlink_bridge.frames import VehicleFrame, geodetic_to_enu, ned_to_enu
from mavlink_bridge.link import CommandResult, HeartbeatTimeout, LinkError, VehicleLink
from mavlink_bridge.modes import FlightMode, UnsupportedModeError, mode_request
from mavlink_bridge.setpoints import SetpointLimits, SetpointStreamer, StreamTarget
from mavlink_bridge.telemetry import LandedState
from planning.plan import Plan
from planning.scenario import Autopilot, Scenario
from planning.trajectory import Trajectory
from planning.verdict import ReplanRecord

# MAVLink message ids we ask for at a useful rate.
_LOCAL_POSITION_NED = 32
_ATTITUDE = 30
_EXTENDED_SYS_STATE = 245
_GLOBAL_POSITION_INT = 33


class ReplannerLike(Protocol):
    """What the executor needs of a replanner (see :mod:`planning.replanner`)."""

    def replan(self, t_event_s: float, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray) -> Any:
        """A result with ``status`` (OK when usable), ``trajectory`` (the window) and ``message``."""
        ...


class FlightEnd(enum.Enum):
    """Why a flight ended."""

    COMPLETED = "completed"
    INTERRUPTED = "interrupted by the operator"
    LINK_LOST = "link lost"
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
    hold_at_end_s: float = 1.0
    land_timeout_s: float = 25.0
    replan: bool = True
    #: A replan starts from the state predicted this far ahead, so that its
    #: result is ready before the vehicle gets there [s].
    replan_lead_s: float = 0.15
    replan_cooldown_s: float = 0.5


@dataclass
class _VehicleRun:
    name: str
    link: VehicleLink
    frame: VehicleFrame
    reference: Trajectory
    autopilot: Autopilot = Autopilot.PX4
    replanning: bool = False
    holding: bool = False
    replans: int = 0
    last_replan_t: float = -math.inf
    last_replan_ms: float | None = None
    last_sample_s: float = -math.inf
    error_m: float = math.nan
    max_error_m: float = 0.0
    lost: bool = False
    swap_at_s: float | None = None
    first_send_after_swap_s: float | None = None


@dataclass(frozen=True)
class FlightOutcome:
    """How the flight ended and what it did."""

    end: FlightEnd
    message: str
    replans: tuple[ReplanRecord, ...] = field(default_factory=tuple)
    max_error_m: Mapping[str, float] = field(default_factory=dict)


class _TimedSink:
    """Wraps a link as the streamer's sink, noting the first send after a swap."""

    def __init__(self, run: _VehicleRun, clock: Clock) -> None:
        self._run = run
        self._clock = clock

    def send_message(self, msg: object) -> None:
        self._run.link.send_message(msg)
        r = self._run
        if r.swap_at_s is not None and r.first_send_after_swap_s is None:
            r.first_send_after_swap_s = self._clock.now()


def _hold_trajectory(t_s: float, pos_enu_m: np.ndarray, yaw_enu_rad: float, horizon_s: float) -> Trajectory:
    """Stay at ``pos_enu_m`` from mission time ``t_s`` on (zero velocity)."""
    t = np.array([t_s, max(horizon_s, t_s) + 1.0])
    p = np.tile(pos_enu_m, (2, 1))
    return Trajectory(t, p, np.zeros((2, 3)), np.zeros((2, 3)), np.full(2, yaw_enu_rad))


class MissionExecutor:
    """Flies ``plan`` with one link per vehicle; see the module docstring.

    Args:
        scenario, plan: what to fly (ENU, mission time).
        links: vehicle name -> link (not yet started is fine).
        clock: the shared clock (also the links' and the simulator's).
        log: the flight log (the flight's source of truth).
        recorder: optional rerun recording.
        console: optional operator console.
        replanners: vehicle name -> a replanner factory result; built before
            take-off so no build time lands in the flight.
        on_mission_start: called with the clock time of mission time 0 (the
            simulator's fault schedule hooks in here).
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
        self.runs: dict[str, _VehicleRun] = {}
        self.replan_records: list[ReplanRecord] = []
        self._records_lock = threading.Lock()
        self._streamer: SetpointStreamer | None = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._t0: float | None = None
        self.phase = "connecting"

    # ------------------------------------------------------------------ helpers
    def mission_time(self) -> float:
        """Mission time now [s] (negative before the start)."""
        return -math.inf if self._t0 is None else self.clock.now() - self._t0

    def _t_for_log(self) -> float:
        t = self.mission_time()
        return t if math.isfinite(t) else 0.0

    def event(self, text: str, level: str = "INFO") -> None:
        """Tell the operator (console), and keep it (log, recording)."""
        t = self._t_for_log()
        self.log.event(t, text, level)
        if self.recorder is not None:
            self.recorder.log_event(t, text, level)
        if self.console is not None:
            self.console.event(t, text, level)

    def _command(self, name: str, what: str, fn: Callable[[], CommandResult]) -> bool:
        try:
            res = fn()
        except (LinkError, UnsupportedModeError) as exc:
            self.event(f"{name}: {what} failed: {exc}", "ERROR")
            return False
        if not res.ok:
            self.event(f"{name}: {what} refused: {res.status.name.lower()} after {res.attempts} attempt(s)", "ERROR")
            return False
        return True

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
                failures.append(f"{name}: no HEARTBEAT within {opts.heartbeat_timeout_s:g} s on {link.connection}")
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
            self.runs[name] = _VehicleRun(name, link, frame, self.plan.vehicles[name].trajectory, status.autopilot)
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

    # ------------------------------------------------------------------ flight
    def run(self) -> FlightOutcome:
        """Pre-flight, take-off, mission, landing. Ctrl-C lands everyone."""
        opts = self.options
        try:
            self.phase = "pre-flight"
            try:
                self.preflight()
            except PreflightError as exc:
                for f in exc.failures:
                    self.event(f"pre-flight: {f}", "ERROR")
                return self._finish(FlightEnd.PREFLIGHT_FAILED, f"{len(exc.failures)} pre-flight check(s) failed")
            self.event("pre-flight checks passed for " + ", ".join(self.runs))
            self._start_streaming()
            self.phase = "take-off"
            if not self._take_off():
                self._safe_land("take-off failed")
                return self._finish(FlightEnd.TAKEOFF_FAILED, "take-off failed; every vehicle told to land")
            self._t0 = self.clock.now() + 0.5
            assert self._streamer is not None
            self._streamer.mission_start_s = self._t0
            if self.on_mission_start is not None:
                self.on_mission_start(self._t0)
            self.event(f"mission started: {self.scenario.timing.horizon_s:g} s on one clock for {len(self.runs)} vehicles")
            self.phase = "mission"
            end, why = self._monitor_until(self.scenario.timing.horizon_s + opts.hold_at_end_s)
            if end is FlightEnd.COMPLETED:
                self.phase = "landing"
                self.event("mission complete: landing every vehicle at home")
                self._land_all()
            else:
                self._safe_land(why)
            return self._finish(end, why)
        except KeyboardInterrupt:
            self.event("Ctrl-C: every vehicle holds, then lands", "WARN")
            self._safe_land("interrupted by the operator")
            return self._finish(FlightEnd.INTERRUPTED, "interrupted by the operator; every vehicle landed")

    def _start_streaming(self) -> None:
        streamer = SetpointStreamer(self.clock, rate_hz=self.options.rate_hz)
        for name, r in self.runs.items():
            limits = SetpointLimits.for_vehicle(self.scenario, name, allow_replan_limits=True)
            target = StreamTarget(name, _TimedSink(r, self.clock), r.frame, limits, r.link.target_system or 1, r.link.target_component)
            streamer.add_vehicle(target, r.reference)
        # Until the mission starts, every vehicle is held at its plan's first sample.
        streamer.start(mission_start_s=self.clock.now() + 1e9)
        self._streamer = streamer
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(self.runs)), thread_name_prefix="replan")

    def _take_off(self) -> bool:
        opts = self.options
        self.clock.sleep_until(self.clock.now() + opts.prestream_s)  # PX4: > 2 Hz for 1 s first
        ok = True
        for name, r in self.runs.items():
            start = r.reference.position_enu_m[0]
            if r.autopilot is Autopilot.ARDUPILOT:
                # ArduCopter: GUIDED, arm, NAV_TAKEOFF; position targets are followed once airborne.
                climb = float(start[2] - r.frame.offset_enu_m[2])
                ok = ok and self._command(name, "GUIDED", functools.partial(r.link.set_mode, FlightMode.OFFBOARD))
                ok = ok and self._command(name, "arm", r.link.arm)
                ok = ok and self._command(name, f"take-off to {climb:.1f} m", functools.partial(r.link.takeoff, max(climb, 0.3)))
            else:
                # PX4: OFFBOARD with setpoints already streaming, then arm: it climbs to the first setpoint.
                ok = ok and self._command(name, "OFFBOARD", functools.partial(r.link.set_mode, FlightMode.OFFBOARD))
                ok = ok and self._command(name, "arm", r.link.arm)
            if not ok:
                return False
        deadline = self.clock.now() + opts.takeoff_timeout_s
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

    def _monitor_until(self, t_end: float) -> tuple[FlightEnd, str]:
        opts = self.options
        period = 1.0 / opts.monitor_hz
        assert self._t0 is not None
        deadline = self.clock.now()
        horizon = self.scenario.timing.horizon_s
        eta = self.scenario.replan.threshold_m
        while True:
            deadline += period
            self.clock.sleep_until(deadline)
            t = self.mission_time()
            if t > t_end:
                return FlightEnd.COMPLETED, "completed"
            for name, r in self.runs.items():
                snap = r.link.telemetry()
                lp = snap.local_position
                if lp is None or snap.age_s("local_position") > opts.link_timeout_s:
                    if not r.lost:
                        r.lost = True
                        self.event(f"{name}: link lost (no position for {opts.link_timeout_s:g} s); its own failsafe acts", "ERROR")
                        return FlightEnd.LINK_LOST, f"link to {name} lost"
                    continue
                if lp.received_s <= r.last_sample_s:
                    continue
                r.last_sample_s = lp.received_s
                t_sample = lp.received_s - self._t0
                pos, vel = lp.value.to_scenario(r.frame)
                status = snap.status.value if snap.status is not None else None
                att = snap.attitude
                yaw = (math.pi / 2 - att.value.yaw_ned_rad) if att is not None else math.nan
                yaw = (yaw + math.pi) % (2 * math.pi) - math.pi if math.isfinite(yaw) else yaw
                self.log.state(name, t_sample, pos, vel, yaw, status.mode_name if status else "", bool(status and status.armed))
                ref = r.reference.sample(max(0.0, t_sample))
                r.error_m = float(np.linalg.norm(pos - np.asarray(ref.position_enu_m)))
                r.max_error_m = max(r.max_error_m, r.error_m) if 0.0 <= t_sample <= horizon else r.max_error_m
                if self.recorder is not None:
                    self.recorder.log_state(t_sample, name, pos, yaw)
                    self.recorder.log_setpoint(t_sample, name, np.asarray(ref.position_enu_m))
                if (
                    opts.replan
                    and r.error_m > eta
                    and 0.0 <= t_sample < horizon - 1.0
                    and not r.replanning
                    and not r.holding
                    and t_sample - r.last_replan_t >= opts.replan_cooldown_s
                    and name in self.replanners
                ):
                    self._start_replan(r, t_sample, lp.received_s, pos, vel)
            self._refresh_console()

    # ------------------------------------------------------------------ replanning
    def _start_replan(self, r: _VehicleRun, t_sample: float, received_s: float, pos: np.ndarray, vel: np.ndarray) -> None:
        dt = self.scenario.timing.dt_s
        t_event = math.ceil((t_sample + self.options.replan_lead_s) / dt - 1e-9) * dt
        # Predict the state at t_event with the vehicle's current velocity: by the
        # time the replan is ready the vehicle is there, so the splice is seamless.
        p_pred = pos + vel * (t_event - t_sample)
        r.replanning = True
        r.last_replan_t = t_sample
        self.event(
            f"{r.name}: deviation {r.error_m:.2f} m > {self.scenario.replan.threshold_m:g} m at t={t_sample:.2f} s; replanning from t={t_event:.2f} s",
            "WARN",
        )
        assert self._pool is not None
        self._pool.submit(self._replan_job, r, t_event, p_pred, vel.copy(), received_s)

    def _replan_job(self, r: _VehicleRun, t_event: float, pos: np.ndarray, vel: np.ndarray, received_s: float) -> None:
        replanner = self.replanners[r.name]
        t_start = time.perf_counter()
        try:
            result = replanner.replan(t_event, pos, vel)
            status = str(getattr(result.status, "name", result.status)).lower()
            ok = status == "ok"
            message = str(getattr(result, "message", ""))
        except Exception as exc:  # a replanner bug must never take the flight down
            result, ok, status, message = None, False, "error", f"{type(exc).__name__}: {exc}"
        compute_s = time.perf_counter() - t_start
        latency: float | None = None
        window: Trajectory | None = None
        if ok and result is not None:
            window = result.trajectory
            assert self._streamer is not None
            new_ref = splice(r.reference, window)
            r.first_send_after_swap_s = None
            r.swap_at_s = self.clock.now()
            self._streamer.swap_trajectory(r.name, new_ref)
            r.reference = new_ref
            # The latency the operator cares about ends at the first new setpoint on the wire.
            wait_until = self.clock.now() + 2.0 / self.options.rate_hz + 0.05
            while r.first_send_after_swap_s is None and self.clock.now() < wait_until:
                self.clock.sleep_until(self.clock.now() + 0.002)
            if r.first_send_after_swap_s is not None:
                latency = r.first_send_after_swap_s - received_s
            r.swap_at_s = None
            if self.recorder is not None:
                self.recorder.log_replan(t_event, r.name, window)
            r.replans += 1
            r.last_replan_ms = compute_s * 1000.0
            lat = f", first new setpoint {latency * 1000:.0f} ms after the deviating sample" if latency is not None else ""
            self.event(f"{r.name}: replan accepted in {compute_s * 1000:.0f} ms{lat}")
        else:
            # No safe replan: hold where it is and say so.
            snap = r.link.telemetry()
            if snap.local_position is not None and self._streamer is not None and self._t0 is not None:
                here, _ = snap.local_position.value.to_scenario(r.frame)
                hold = _hold_trajectory(self.mission_time(), here, float(r.reference.yaw_enu_rad[-1]), self.scenario.timing.horizon_s)
                self._streamer.swap_trajectory(r.name, hold)
                r.reference = hold
            r.holding = True
            self.event(f"{r.name}: no safe replan ({status}: {message}); the vehicle holds", "ERROR")
        record = ReplanRecord(r.name, t_event, status, compute_s, latency, message)
        with self._records_lock:
            self.replan_records.append(record)
        self.log.replan(record, window)
        r.replanning = False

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
            try:
                self._streamer.swap_trajectory(name, _hold_trajectory(t, here, float(r.reference.yaw_enu_rad[0]), t))
            except KeyError:
                pass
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
        self.clock.sleep_until(self.clock.now() + 1.0)
        self._land_all(skip_lost=True)

    def _land_all(self, skip_lost: bool = False) -> None:
        opts = self.options
        for name, r in self.runs.items():
            if skip_lost and r.lost:
                continue
            if not self._command(name, "LAND", functools.partial(r.link.set_mode, FlightMode.LAND)):
                self._command(name, "NAV_LAND", r.link.land)
        if self._streamer is not None:
            self._streamer.stop()
            self._streamer = None
        deadline = self.clock.now() + opts.land_timeout_s
        pending = {n for n, r in self.runs.items() if not (skip_lost and r.lost)}
        while pending and self.clock.now() < deadline:
            for name in list(pending):
                r = self.runs[name]
                snap = r.link.telemetry()
                if snap.status is not None and not snap.status.value.armed:
                    pending.discard(name)
                    continue
                ls = snap.landed_state
                if ls is not None and ls.value is LandedState.ON_GROUND:
                    self._command(name, "disarm", r.link.disarm)
                    pending.discard(name)
                self._log_state_now(r)
            self._refresh_console()
            self.clock.sleep_until(self.clock.now() + 0.1)
        if pending:
            self.event(f"{', '.join(sorted(pending))}: not landed after {opts.land_timeout_s:g} s", "ERROR")
        else:
            self.event("every vehicle landed")

    def _log_state_now(self, r: _VehicleRun) -> None:
        snap = r.link.telemetry()
        lp = snap.local_position
        if lp is None or self._t0 is None or lp.received_s <= r.last_sample_s:
            return
        r.last_sample_s = lp.received_s
        pos, vel = lp.value.to_scenario(r.frame)
        st = snap.status.value if snap.status is not None else None
        self.log.state(r.name, lp.received_s - self._t0, pos, vel, math.nan, st.mode_name if st else "", bool(st and st.armed))

    def _finish(self, end: FlightEnd, message: str) -> FlightOutcome:
        if self._streamer is not None:
            self._streamer.stop()
            self._streamer = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self.phase = end.value
        self._refresh_console()
        with self._records_lock:
            records = tuple(self.replan_records)
        return FlightOutcome(end, message, records, {n: r.max_error_m for n, r in self.runs.items()})
