"""Trajectories (scenario ENU) to timed MAVLink position-target streams (NED).

Three layers, each testable on its own:

1. **Pure conversion and encoding** -- :func:`local_setpoint`,
   :func:`global_setpoint`, :func:`encode_local_ned`, :func:`encode_global_int`
   turn one :class:`SetpointSample` (``planning.trajectory.SetpointSample``
   is one; the bridge does not import the planner) into a MAVLink
   message object (no socket, no clock). Packing the message (sequence
   number, signing) is the sink's job.
2. **Validation** -- :class:`SetpointLimits` refuses a sample before it
   reaches the wire (non-finite, outside the workspace, beyond the vehicle's
   velocity/acceleration limits, each with a tolerance).
3. **Streaming** -- :class:`SetpointStreamer` sends every registered
   vehicle's setpoint on fixed deadlines ``t0 + k / rate`` from one thread.

Protocol contract (PX4): OFFBOARD is accepted once a setpoint arrived less
than ``COM_OF_LOSS_T`` (default 1 s) ago; setpoints must keep streaming above
2 Hz (a longer loss triggers the failsafe). ArduCopter GUIDED
needs an armed take-off first and times velocity/acceleration targets out
after ``GUID_TIMEOUT`` (about 3 s). Start the streamer, then switch modes.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink2

from fleet_types import Vec3
from mavlink_bridge.clock import Clock
from mavlink_bridge.frames import VehicleFrame, enu_to_ned_vec3, yaw_enu_to_ned


class SetpointSample(Protocol):
    """One state to send (``planning.trajectory.SetpointSample`` is one)."""

    @property
    def t_s(self) -> float:
        """Mission time [s]."""
        ...

    @property
    def position_enu_m(self) -> Vec3:
        """Position [m; scenario ENU]."""
        ...

    @property
    def velocity_enu_mps(self) -> Vec3:
        """Velocity [m/s; scenario ENU] (feedforward)."""
        ...

    @property
    def acceleration_enu_mps2(self) -> Vec3:
        """Acceleration [m/s^2; scenario ENU] (feedforward)."""
        ...

    @property
    def yaw_enu_rad(self) -> float:
        """Heading [rad; ENU, 0 = east, CCW]."""
        ...


class SampledTrajectory(Protocol):
    """What the streamer samples (``planning.trajectory.Trajectory`` is one)."""

    def sample(self, t_s: float) -> SetpointSample:
        """The state at mission time ``t_s`` [s]."""
        ...


class Bounds(Protocol):
    """An axis-aligned box [m; scenario ENU] (``planning.scenario.Box`` is one)."""

    @property
    def lo(self) -> Vec3:
        """Lower corner [m; ENU]."""
        ...

    @property
    def hi(self) -> Vec3:
        """Upper corner [m; ENU]."""
        ...

log = logging.getLogger(__name__)

#: type_mask bits mean "ignore": only YAW_RATE (2048) is ignored, FORCE (512)
#: is off, so position, velocity, acceleration and yaw are all used.
TYPE_MASK_POS_VEL_ACC_YAW = mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
MAV_FRAME_LOCAL_NED = mavlink2.MAV_FRAME_LOCAL_NED
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT

MAX_RATE_HZ = 200.0


class SetpointVariant(enum.Enum):
    """Which position-target message a stream sends."""

    LOCAL_NED = "local_ned"
    GLOBAL_INT = "global_int"


@dataclass(frozen=True)
class LocalSetpointNed:
    """One setpoint in a vehicle's local NED frame.

    Attributes:
        time_boot_ms: sender timestamp [ms since the GCS clock's epoch].
        pos_ned_m: position [m; vehicle-local NED].
        vel_ned_mps: velocity feedforward [m/s; NED].
        acc_ned_mps2: acceleration feedforward [m/s^2; NED].
        yaw_ned_rad: heading [rad; NED, 0 = north, clockwise].
    """

    time_boot_ms: int
    pos_ned_m: Vec3
    vel_ned_mps: Vec3
    acc_ned_mps2: Vec3
    yaw_ned_rad: float


@dataclass(frozen=True)
class GlobalSetpoint:
    """One setpoint in WGS84 with altitude relative to the vehicle's home.

    Attributes:
        time_boot_ms: sender timestamp [ms].
        lat_e7: latitude [deg * 1e7].
        lon_e7: longitude [deg * 1e7].
        rel_alt_m: altitude above the vehicle's local origin [m, up].
        vel_ned_mps / acc_ned_mps2 / yaw_ned_rad: as in :class:`LocalSetpointNed`.
    """

    time_boot_ms: int
    lat_e7: int
    lon_e7: int
    rel_alt_m: float
    vel_ned_mps: Vec3
    acc_ned_mps2: Vec3
    yaw_ned_rad: float


def local_setpoint(sample: SetpointSample, frame: VehicleFrame, time_boot_ms: int) -> LocalSetpointNed:
    """A trajectory sample [scenario ENU] as a setpoint in the vehicle's local NED frame."""
    return LocalSetpointNed(
        time_boot_ms=time_boot_ms,
        pos_ned_m=frame.scenario_to_local_ned_vec3(sample.position_enu_m),
        vel_ned_mps=enu_to_ned_vec3(sample.velocity_enu_mps),
        acc_ned_mps2=enu_to_ned_vec3(sample.acceleration_enu_mps2),
        yaw_ned_rad=yaw_enu_to_ned(sample.yaw_enu_rad),
    )


def global_setpoint(sample: SetpointSample, frame: VehicleFrame, time_boot_ms: int) -> GlobalSetpoint:
    """A trajectory sample [scenario ENU] as a WGS84 setpoint (frame needs an origin)."""
    lat, lon, rel_alt = frame.scenario_to_global_relative(sample.position_enu_m)
    return GlobalSetpoint(
        time_boot_ms=time_boot_ms,
        lat_e7=int(round(lat * 1e7)),
        lon_e7=int(round(lon * 1e7)),
        rel_alt_m=rel_alt,
        vel_ned_mps=enu_to_ned_vec3(sample.velocity_enu_mps),
        acc_ned_mps2=enu_to_ned_vec3(sample.acceleration_enu_mps2),
        yaw_ned_rad=yaw_enu_to_ned(sample.yaw_enu_rad),
    )


def encode_local_ned(
    sp: LocalSetpointNed, target_system: int, target_component: int = 1
) -> mavlink2.MAVLink_set_position_target_local_ned_message:
    """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED, type_mask 2048) for ``sp``."""
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        sp.time_boot_ms & 0xFFFFFFFF,
        target_system,
        target_component,
        MAV_FRAME_LOCAL_NED,
        TYPE_MASK_POS_VEL_ACC_YAW,
        *sp.pos_ned_m,
        *sp.vel_ned_mps,
        *sp.acc_ned_mps2,
        sp.yaw_ned_rad,
        0.0,
    )


def encode_global_int(
    sp: GlobalSetpoint, target_system: int, target_component: int = 1
) -> mavlink2.MAVLink_set_position_target_global_int_message:
    """SET_POSITION_TARGET_GLOBAL_INT (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, type_mask 2048)."""
    return mavlink2.MAVLink_set_position_target_global_int_message(
        sp.time_boot_ms & 0xFFFFFFFF,
        target_system,
        target_component,
        MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        TYPE_MASK_POS_VEL_ACC_YAW,
        sp.lat_e7,
        sp.lon_e7,
        sp.rel_alt_m,
        *sp.vel_ned_mps,
        *sp.acc_ned_mps2,
        sp.yaw_ned_rad,
        0.0,
    )


class RefusalReason(enum.Enum):
    """Why a sample was kept off the wire."""

    NOT_FINITE = "not_finite"
    OUTSIDE_WORKSPACE = "outside_workspace"
    VELOCITY_LIMIT = "velocity_limit"
    ACCELERATION_LIMIT = "acceleration_limit"


@dataclass(frozen=True)
class Refusal:
    """A refused sample: the reason and a human-readable detail."""

    reason: RefusalReason
    detail: str


@dataclass(frozen=True)
class SetpointLimits:
    """What a vehicle's setpoints must satisfy before they are sent.

    Attributes:
        workspace: allowed positions [m; scenario ENU].
        max_velocity_mps: |v| bound per ENU axis [m/s].
        max_acceleration_mps2: |a| bound per ENU axis [m/s^2].
        workspace_tolerance_m: how far outside the workspace is still sent [m].
        velocity_tolerance_mps: slack on the velocity bound [m/s].
        acceleration_tolerance_mps2: slack on the acceleration bound [m/s^2].
    """

    workspace: Bounds
    max_velocity_mps: Vec3
    max_acceleration_mps2: Vec3
    workspace_tolerance_m: float = 0.25
    velocity_tolerance_mps: float = 0.1
    acceleration_tolerance_mps2: float = 0.25

    def check(self, sample: SetpointSample) -> Refusal | None:
        """The refusal for ``sample``, or None when it may be sent."""
        values = (*sample.position_enu_m, *sample.velocity_enu_mps, *sample.acceleration_enu_mps2, sample.yaw_enu_rad)
        if not all(math.isfinite(x) for x in values):
            return Refusal(RefusalReason.NOT_FINITE, f"non-finite value in sample at t={sample.t_s:.3f} s")
        tol = self.workspace_tolerance_m
        for j, axis in enumerate("xyz"):
            p = sample.position_enu_m[j]
            if not self.workspace.lo[j] - tol <= p <= self.workspace.hi[j] + tol:
                return Refusal(
                    RefusalReason.OUTSIDE_WORKSPACE,
                    f"{axis}={p:.3f} m outside workspace [{self.workspace.lo[j]}, {self.workspace.hi[j]}] "
                    f"at t={sample.t_s:.3f} s",
                )
        for j, axis in enumerate("xyz"):
            v = sample.velocity_enu_mps[j]
            if abs(v) > self.max_velocity_mps[j] + self.velocity_tolerance_mps:
                return Refusal(
                    RefusalReason.VELOCITY_LIMIT,
                    f"v{axis}={v:.3f} m/s beyond limit {self.max_velocity_mps[j]} at t={sample.t_s:.3f} s",
                )
        for j, axis in enumerate("xyz"):
            a = sample.acceleration_enu_mps2[j]
            if abs(a) > self.max_acceleration_mps2[j] + self.acceleration_tolerance_mps2:
                return Refusal(
                    RefusalReason.ACCELERATION_LIMIT,
                    f"a{axis}={a:.3f} m/s^2 beyond limit {self.max_acceleration_mps2[j]} at t={sample.t_s:.3f} s",
                )
        return None


class MessageSink(Protocol):
    """Where a stream's messages go: packs (sequence, signing) and writes without blocking."""

    def send_message(self, msg: mavlink2.MAVLink_message) -> None:
        """Pack and send ``msg``; may raise OSError."""
        ...


class RecordingSink:
    """An in-memory sink: packs every message as a MAVLink 2 frame and keeps the bytes."""

    def __init__(self, src_system: int = 255, src_component: int = 190) -> None:
        self.packets: list[bytes] = []
        self._mav = mavlink2.MAVLink(self, srcSystem=src_system, srcComponent=src_component)

    def write(self, buf: bytes) -> None:
        """File-like hook used by pymavlink's packer."""
        self.packets.append(bytes(buf))

    def send_message(self, msg: mavlink2.MAVLink_message) -> None:
        self._mav.send(msg)

    def decoded(self) -> list[mavlink2.MAVLink_message]:
        """Decode every recorded frame with an independent parser."""
        parser = mavlink2.MAVLink(None)
        out: list[mavlink2.MAVLink_message] = []
        for p in self.packets:
            out.extend(parser.parse_buffer(p) or [])
        return out


@dataclass
class StreamStats:
    """Counters of one vehicle's stream (mutated only by the streaming thread)."""

    sent: int = 0
    refused: int = 0
    held: int = 0
    send_errors: int = 0
    skipped_ticks: int = 0
    refusals: collections.Counter[RefusalReason] = field(default_factory=collections.Counter)
    last_refusal: Refusal | None = None


@dataclass(frozen=True)
class StreamTarget:
    """How one vehicle's stream is addressed and checked.

    Attributes:
        name: vehicle name (as in the scenario).
        sink: where its messages go (a :class:`~mavlink_bridge.link.VehicleLink`).
        frame: its local NED frame (EKF origin) and geodetic origin.
        limits: what its setpoints must satisfy.
        target_system / target_component: MAVLink address of the autopilot.
        lead_s: the setpoint sent at mission time t is the trajectory's sample at
            t + lead_s [s] (the vehicle's response lag; 0 = on time). The message's
            ``time_boot_ms`` stays the tick's own time.
    """

    name: str
    sink: MessageSink
    frame: VehicleFrame
    limits: SetpointLimits
    target_system: int
    target_component: int = 1
    lead_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lead_s) and self.lead_s >= 0.0):
            raise ValueError(f"vehicle {self.name}: setpoint lead must be finite and >= 0 s, got {self.lead_s}")


@dataclass
class _Prepared:
    stream: _VehicleStream
    trajectory: SampledTrajectory
    msg: mavlink2.MAVLink_message | None


class _VehicleStream:
    """One vehicle's stream: its trajectory, last valid setpoint, counters and log streaks."""

    def __init__(self, target: StreamTarget, trajectory: SampledTrajectory) -> None:
        self.target = target
        self.trajectory = trajectory  # replaced atomically by swap_trajectory
        self.last_valid: LocalSetpointNed | GlobalSetpoint | None = None
        self.stats = StreamStats()
        self.refusing = False
        self.send_failing = False

    def prepare(self, mission_t_s: float, time_boot_ms: int, variant: SetpointVariant) -> _Prepared:
        """Sample, validate and encode the setpoint for one tick (a hold of the last valid one if refused)."""
        traj = self.trajectory
        target = self.target
        sample = traj.sample(mission_t_s + target.lead_s)
        refusal = target.limits.check(sample)
        sp: LocalSetpointNed | GlobalSetpoint | None = None
        if refusal is None:
            try:
                if variant is SetpointVariant.LOCAL_NED:
                    sp = local_setpoint(sample, target.frame, time_boot_ms)
                else:
                    sp = global_setpoint(sample, target.frame, time_boot_ms)
            except (ValueError, OverflowError) as exc:
                refusal = Refusal(RefusalReason.NOT_FINITE, f"conversion failed: {exc}")
        if refusal is not None:
            self._refuse(refusal)
            if self.last_valid is None:
                return _Prepared(self, traj, None)
            self.stats.held += 1
            sp = hold_setpoint(self.last_valid, time_boot_ms)
        else:
            if self.refusing:
                log.info("vehicle %s: setpoints valid again at t=%.3f s", target.name, sample.t_s)
            self.refusing = False
            self.last_valid = sp
        assert sp is not None
        if isinstance(sp, LocalSetpointNed):
            msg: mavlink2.MAVLink_message = encode_local_ned(sp, target.target_system, target.target_component)
        else:
            msg = encode_global_int(sp, target.target_system, target.target_component)
        return _Prepared(self, traj, msg)

    def _refuse(self, refusal: Refusal) -> None:
        stats = self.stats
        stats.refused += 1
        stats.refusals[refusal.reason] += 1
        stats.last_refusal = refusal
        level = logging.DEBUG if self.refusing else logging.WARNING
        log.log(level, "vehicle %s: setpoint refused (%s): %s; holding last valid setpoint",
                self.target.name, refusal.reason.value, refusal.detail)
        self.refusing = True

    def send(self, msg: mavlink2.MAVLink_message) -> bool:
        """Write ``msg`` to the sink; False (counted, logged once per streak) if the sink raised."""
        try:
            self.target.sink.send_message(msg)
        except Exception as exc:  # one vehicle's failing sink must not stop the others' streams
            self.stats.send_errors += 1
            level = logging.DEBUG if self.send_failing else logging.WARNING
            log.log(level, "vehicle %s: setpoint send failed: %s: %s", self.target.name, type(exc).__name__, exc)
            self.send_failing = True
            return False
        self.send_failing = False
        self.stats.sent += 1
        return True


class SetpointStreamer:
    """Streams setpoints of one or many vehicles on fixed deadlines from one thread.

    Deadlines are ``t0 + k / rate_hz`` on the injected clock (no drift). Each
    tick's messages are sampled, validated and encoded *before* the deadline;
    at the deadline they are only packed and written (non-blocking UDP), so
    the timing error is the write time, not the sampling time. If the loop
    falls more than a period behind, the missed ticks are skipped (counted in
    ``skipped_ticks``), never sent in a burst.

    A refused sample is logged (WARNING at the start of a refusal streak,
    DEBUG afterwards), counted, and the vehicle's last valid setpoint is sent
    again as a stationary hold (same position and yaw, zero velocity and
    acceleration feedforward; see :func:`hold_setpoint`) with the new
    timestamp; with no valid setpoint yet nothing is sent.

    Args:
        clock: time source; mission time is ``clock.now() - mission_start_s``.
        rate_hz: stream rate (default 20 Hz; PX4 needs > 2 Hz).
        variant: LOCAL_NED or GLOBAL_INT messages.
        boot_time_s: clock time that ``time_boot_ms`` counts from.
        record_lateness: keep (send time - deadline) [s] of every message in
            :attr:`lateness_s` (bounded to the last 1e6), for benchmarks.
        realtime_priority: if set (1-99), the background thread asks Linux
            for SCHED_FIFO at this priority, so other processes on a loaded
            machine cannot delay its deadlines; refused (no permission,
            not Linux) -> a logged warning and normal scheduling.
            :attr:`realtime_active` says which one it got.
    """

    def __init__(
        self,
        clock: Clock,
        *,
        rate_hz: float = 20.0,
        variant: SetpointVariant = SetpointVariant.LOCAL_NED,
        boot_time_s: float = 0.0,
        record_lateness: bool = False,
        realtime_priority: int | None = None,
    ) -> None:
        if not 0.0 < rate_hz <= MAX_RATE_HZ:
            raise ValueError(f"rate_hz must be in (0, {MAX_RATE_HZ}], got {rate_hz}")
        self._clock = clock
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz
        self.variant = variant
        self.boot_time_s = boot_time_s
        self.realtime_priority = realtime_priority
        self.realtime_active = False
        self._lock = threading.Lock()
        self._streams: dict[str, _VehicleStream] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0: float | None = None
        self.mission_start_s = 0.0
        self.ticks = 0
        self.skipped_ticks = 0
        #: The furthest the stream fell behind its deadlines after a tick [s, clock].
        self.max_behind_s = 0.0
        self.lateness_s: collections.deque[float] | None = (
            collections.deque(maxlen=1_000_000) if record_lateness else None
        )

    # -- configuration ----------------------------------------------------------------
    def add_vehicle(self, target: StreamTarget, trajectory: SampledTrajectory) -> None:
        """Start streaming ``trajectory`` for ``target`` (from the next tick)."""
        if self.variant is SetpointVariant.GLOBAL_INT and target.frame.origin is None:
            raise ValueError(f"vehicle {target.name!r}: GLOBAL_INT streaming needs a frame with an origin")
        with self._lock:
            if target.name in self._streams:
                raise ValueError(f"vehicle {target.name!r} is already streaming")
            self._streams[target.name] = _VehicleStream(target, trajectory)

    def remove_vehicle(self, name: str) -> None:
        """Stop streaming ``name`` (KeyError naming it if unknown)."""
        with self._lock:
            if name not in self._streams:
                raise KeyError(f"no stream for vehicle {name!r}")
            del self._streams[name]

    def swap_trajectory(self, name: str, trajectory: SampledTrajectory) -> None:
        """Replace ``name``'s trajectory atomically; the next tick samples the new one.

        The caller (the replanner) guarantees continuity with the old one at
        the switch time; both are in mission time.
        """
        with self._lock:
            stream = self._streams.get(name)
        if stream is None:
            raise KeyError(f"no stream for vehicle {name!r}")
        stream.trajectory = trajectory

    def stats(self) -> Mapping[str, StreamStats]:
        """Per-vehicle counters (live objects; read-only for callers)."""
        with self._lock:
            return {n: s.stats for n, s in self._streams.items()}

    # -- running ----------------------------------------------------------------------
    def start(self, *, first_deadline_s: float | None = None, mission_start_s: float | None = None) -> None:
        """Run the loop in a background thread until :meth:`stop`.

        Args:
            first_deadline_s: clock time of tick 0 (default: now).
            mission_start_s: clock time of mission time 0 (default: the first deadline).
        """
        if self._thread is not None:
            raise RuntimeError("streamer already started")
        self._begin(first_deadline_s, mission_start_s)
        self._stop.clear()
        self._thread = threading.Thread(target=self._thread_main, name="setpoint-streamer", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the background loop (waits at most ``timeout_s`` real seconds)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def run_for(
        self, duration_s: float, *, first_deadline_s: float | None = None, mission_start_s: float | None = None
    ) -> None:
        """Run in the calling thread over the deadlines in ``[t0, t0 + duration_s)``.

        With a :class:`~mavlink_bridge.clock.ManualClock` this is
        deterministic: ``round(rate_hz * duration_s)`` ticks.
        """
        self._begin(first_deadline_s, mission_start_s)
        self._stop.clear()
        self._loop(self._t0_checked() + duration_s - 0.5 * self.period_s)

    def _thread_main(self) -> None:
        if self.realtime_priority is not None:
            self._enter_realtime(self.realtime_priority)
        self._loop(None)

    def _enter_realtime(self, priority: int) -> None:
        setter = getattr(os, "sched_setscheduler", None)
        if setter is None:
            log.warning("realtime streaming unavailable on this platform; using normal scheduling")
            return
        try:
            setter(0, os.SCHED_FIFO, os.sched_param(priority))  # 0 = this thread on Linux
        except (OSError, ValueError) as exc:
            log.warning("realtime priority %d refused (%s); using normal scheduling", priority, exc)
            return
        self.realtime_active = True

    def _t0_checked(self) -> float:
        assert self._t0 is not None
        return self._t0

    def _begin(self, first_deadline_s: float | None, mission_start_s: float | None) -> None:
        t0 = self._clock.now() if first_deadline_s is None else first_deadline_s
        self._t0 = t0
        self.mission_start_s = t0 if mission_start_s is None else mission_start_s
        self.ticks = 0

    def _loop(self, last_deadline_s: float | None) -> None:
        t0, period = self._t0_checked(), self.period_s
        k = 0
        while not self._stop.is_set():
            deadline = t0 + k * period
            if last_deadline_s is not None and deadline > last_deadline_s:
                break
            prepared = self._prepare(deadline)
            self._clock.sleep_until(deadline)
            if self._stop.is_set():
                break
            self._fire(prepared, deadline)
            self.ticks += 1
            k += 1
            behind = self._clock.now() - (t0 + k * period)
            if behind > self.max_behind_s:
                self.max_behind_s = behind
            if behind > period:
                skip = int(behind // period)
                k += skip
                self.skipped_ticks += skip
                for p in prepared:
                    p.stream.stats.skipped_ticks += skip

    def _time_boot_ms(self, deadline_s: float) -> int:
        return int(round((deadline_s - self.boot_time_s) * 1000.0))

    def _prepare(self, deadline_s: float) -> list[_Prepared]:
        with self._lock:
            streams = tuple(self._streams.values())
        return [self._prepare_one(s, deadline_s) for s in streams]

    def _prepare_one(self, stream: _VehicleStream, deadline_s: float) -> _Prepared:
        return stream.prepare(deadline_s - self.mission_start_s, self._time_boot_ms(deadline_s), self.variant)

    def _fire(self, prepared: list[_Prepared], deadline_s: float) -> None:
        for p in prepared:
            if p.stream.trajectory is not p.trajectory:
                p = self._prepare_one(p.stream, deadline_s)  # swapped since prepared
            if p.msg is not None and p.stream.send(p.msg) and self.lateness_s is not None:
                self.lateness_s.append(self._clock.now() - deadline_s)


_ZERO: Vec3 = (0.0, 0.0, 0.0)


def hold_setpoint(sp: LocalSetpointNed | GlobalSetpoint, time_boot_ms: int) -> LocalSetpointNed | GlobalSetpoint:
    """``sp`` as a stationary hold: same position and yaw, zero velocity and acceleration."""
    if isinstance(sp, LocalSetpointNed):
        return LocalSetpointNed(time_boot_ms, sp.pos_ned_m, _ZERO, _ZERO, sp.yaw_ned_rad)
    return GlobalSetpoint(time_boot_ms, sp.lat_e7, sp.lon_e7, sp.rel_alt_m, _ZERO, _ZERO, sp.yaw_ned_rad)
