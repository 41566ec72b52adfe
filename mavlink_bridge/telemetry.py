"""A per-vehicle telemetry view: the latest of each message kind and how old it is.

Values are stored as received (NED, vehicle-local); convert with
:class:`~mavlink_bridge.frames.VehicleFrame` where scenario ENU is needed
(:meth:`LocalPosition.to_scenario`). Receive times come from the injected
clock, so staleness is measured on the same time base as the rest of the
ground station.
"""

from __future__ import annotations

import collections
import enum
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as _apm
from pymavlink.dialects.v20 import common as mavlink2

from fleet_types import Autopilot, Vec3
from mavlink_bridge.autopilots import profile_from_heartbeat
from mavlink_bridge.clock import Clock
from mavlink_bridge.commands import CommandResult, CommandSender
from mavlink_bridge.connection import HeartbeatTimeout
from mavlink_bridge.frames import VehicleFrame, ned_to_enu

T = TypeVar("T")


class LandedState(enum.Enum):
    """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)."""

    UNDEFINED = mavlink2.MAV_LANDED_STATE_UNDEFINED
    ON_GROUND = mavlink2.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mavlink2.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mavlink2.MAV_LANDED_STATE_TAKEOFF
    LANDING = mavlink2.MAV_LANDED_STATE_LANDING


@dataclass(frozen=True)
class Stamped(Generic[T]):
    """A value with the clock time it was received [s]."""

    value: T
    received_s: float

    def age_s(self, now_s: float) -> float:
        """How long ago it was received [s]."""
        return now_s - self.received_s


@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED: position [m] and velocity [m/s] in the vehicle's local NED frame."""

    time_boot_ms: int
    pos_ned_m: Vec3
    vel_ned_mps: Vec3

    def to_scenario(self, frame: VehicleFrame) -> tuple[np.ndarray, np.ndarray]:
        """(position [m; scenario ENU], velocity [m/s; ENU])."""
        return frame.local_ned_to_scenario(self.pos_ned_m), ned_to_enu(self.vel_ned_mps)


@dataclass(frozen=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT in SI units.

    Attributes:
        lat_deg / lon_deg: WGS84 [deg].
        alt_msl_m: altitude above mean sea level [m].
        rel_alt_m: altitude above home [m].
        vel_ned_mps: ground velocity [m/s; NED].
        heading_deg: heading [deg, 0..360), or None when unknown (UINT16_MAX).
    """

    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    rel_alt_m: float
    vel_ned_mps: Vec3
    heading_deg: float | None


@dataclass(frozen=True)
class Attitude:
    """ATTITUDE: Euler angles [rad] (yaw in NED, 0 = north) and body rates [rad/s]."""

    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_ned_rad: float
    rates_radps: Vec3


@dataclass(frozen=True)
class HeartbeatStatus:
    """HEARTBEAT decoded: autopilot, armed flag, mode (the vehicle's status as it reports it)."""

    autopilot: Autopilot
    mav_type: int
    armed: bool
    base_mode: int
    custom_mode: int
    mode_name: str
    system_status: int


@dataclass(frozen=True)
class Battery:
    """SYS_STATUS battery: voltage [V], current [A] (None if unknown), remaining [%] (None if unknown)."""

    voltage_v: float
    current_a: float | None
    remaining_pct: int | None


#: Estimator flag bits: ArduPilot's EKF_STATUS_FLAGS (EKF_STATUS_REPORT). PX4's
#: ESTIMATOR_STATUS_FLAGS (ESTIMATOR_STATUS) has the same bits 0-9, all we require.
EKF_ATTITUDE = _apm.EKF_ATTITUDE
EKF_VELOCITY_HORIZ = _apm.EKF_VELOCITY_HORIZ
EKF_VELOCITY_VERT = _apm.EKF_VELOCITY_VERT
EKF_POS_HORIZ_ABS = _apm.EKF_POS_HORIZ_ABS
EKF_POS_VERT_ABS = _apm.EKF_POS_VERT_ABS
EKF_UNINITIALIZED = _apm.EKF_UNINITIALIZED
EKF_GPS_GLITCH = _apm.EKF_GPS_GLITCHING
#: What a position-controlled flight needs of the estimate.
EKF_NEEDED = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_VELOCITY_VERT | EKF_POS_HORIZ_ABS | EKF_POS_VERT_ABS


@dataclass(frozen=True)
class EstimatorHealth:
    """The estimator's own verdict: EKF_STATUS_REPORT (ArduPilot) or ESTIMATOR_STATUS (PX4).

    Attributes:
        flags: the ESTIMATOR_STATUS_FLAGS bit field.
        source: the message it came from.
        horiz_accuracy_m / vert_accuracy_m: 1-sigma position accuracy [m]
            (ESTIMATOR_STATUS only; EKF_STATUS_REPORT's variances are
            normalised test ratios, not metres: None).
    """

    flags: int
    source: str
    horiz_accuracy_m: float | None = None
    vert_accuracy_m: float | None = None

    @property
    def position_valid(self) -> bool:
        """Attitude, velocity and absolute position all valid, no GPS glitch, initialised.

        CONST_POS_MODE is not looked at: PX4 reports every flag bit 0-9 set
        (flags 1023) with a valid GPS-aided estimate.
        """
        bad = EKF_UNINITIALIZED | EKF_GPS_GLITCH
        return (self.flags & EKF_NEEDED) == EKF_NEEDED and not self.flags & bad

    def missing(self) -> str:
        """What is not valid yet, in words (empty when :attr:`position_valid`)."""
        names = {EKF_ATTITUDE: "attitude", EKF_VELOCITY_HORIZ: "horizontal velocity",
                 EKF_VELOCITY_VERT: "vertical velocity", EKF_POS_HORIZ_ABS: "absolute horizontal position",
                 EKF_POS_VERT_ABS: "absolute vertical position"}
        out = [n for bit, n in names.items() if not self.flags & bit]
        out += [n for bit, n in ((EKF_UNINITIALIZED, "uninitialised"), (EKF_GPS_GLITCH, "GPS glitch"))
                if self.flags & bit]
        return ", ".join(out)


@dataclass(frozen=True)
class GpsFix:
    """GPS_RAW_INT: fix type and the receiver's reported 1-sigma accuracy (None when not reported).

    Attributes:
        fix_type: GPS_FIX_TYPE (3 = 3D, 4 DGPS, 5 RTK float, 6 RTK fixed).
        h_acc_m / v_acc_m: position accuracy [m]; vel_acc_mps: speed accuracy [m/s].
    """

    fix_type: int
    h_acc_m: float | None
    v_acc_m: float | None
    vel_acc_mps: float | None


@dataclass(frozen=True)
class StatusText:
    """One STATUSTEXT: MAV_SEVERITY (0 emergency .. 7 debug) and the text."""

    severity: int
    text: str


@dataclass(frozen=True)
class TelemetrySnapshot:
    """A consistent copy of a vehicle's telemetry at clock time ``now_s``.

    Each field is None until that message has been received once.
    """

    now_s: float
    status: Stamped[HeartbeatStatus] | None
    local_position: Stamped[LocalPosition] | None
    global_position: Stamped[GlobalPosition] | None
    attitude: Stamped[Attitude] | None
    battery: Stamped[Battery] | None
    landed_state: Stamped[LandedState] | None
    estimator: Stamped[EstimatorHealth] | None = None
    gps: Stamped[GpsFix] | None = None
    #: The last STATUSTEXTs (oldest first, at most 20), each stamped with its arrival.
    status_texts: tuple[Stamped[StatusText], ...] = ()

    def estimate_problem(self, need_global: bool) -> str:
        """Why the position estimate is not valid yet ('' when it is).

        Valid: fresh LOCAL_POSITION_NED (and GLOBAL_POSITION_INT when
        ``need_global``), a 3-D GPS fix if GPS_RAW_INT comes, and the
        estimator's own flags (EKF_STATUS_REPORT / ESTIMATOR_STATUS) if it
        reports them. A real ArduCopter sends LOCAL_POSITION_NED from the
        moment its EKF origin is set (~20 s after boot) but uses GPS only
        ~20 s later: the flags tell.
        """
        if not self.is_fresh("local_position", 1.0):
            return "no LOCAL_POSITION_NED"
        if need_global and not self.is_fresh("global_position", 2.0):
            return "no GLOBAL_POSITION_INT"
        if self.gps is not None and self.is_fresh("gps", 3.0) and self.gps.value.fix_type < 3:
            return f"GPS fix type {self.gps.value.fix_type} (no 3-D fix)"
        if self.estimator is not None and self.is_fresh("estimator", 3.0) and not self.estimator.value.position_valid:
            return f"{self.estimator.value.source}: {self.estimator.value.missing()} not valid"
        return ""

    def texts_since(self, since_s: float) -> list[str]:
        """STATUSTEXTs received at or after clock time ``since_s`` (oldest first)."""
        return [st.value.text for st in self.status_texts if st.received_s >= since_s]

    def age_s(self, field_name: str) -> float:
        """Age [s] of one field (``math.inf`` if never received)."""
        item = getattr(self, field_name)
        if item is None:
            return math.inf
        assert isinstance(item, Stamped)
        return item.age_s(self.now_s)

    def is_fresh(self, field_name: str, max_age_s: float) -> bool:
        """Whether ``field_name`` was received within the last ``max_age_s`` seconds."""
        return self.age_s(field_name) <= max_age_s


def _heartbeat(m: Any) -> HeartbeatStatus | None:
    profile = profile_from_heartbeat(m.autopilot)
    if profile is None:
        return None
    return HeartbeatStatus(
        autopilot=profile.autopilot,
        mav_type=m.type,
        armed=bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
        base_mode=m.base_mode,
        custom_mode=m.custom_mode,
        mode_name=profile.mode_name(m.custom_mode),
        system_status=m.system_status,
    )


def _local_position(m: Any) -> LocalPosition:
    return LocalPosition(m.time_boot_ms, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))


def _global_position(m: Any) -> GlobalPosition:
    hdg = m.hdg
    return GlobalPosition(
        m.time_boot_ms, m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0, m.relative_alt / 1000.0,
        (m.vx / 100.0, m.vy / 100.0, m.vz / 100.0), None if hdg == 0xFFFF else hdg / 100.0,
    )


def _attitude(m: Any) -> Attitude:
    return Attitude(m.time_boot_ms, m.roll, m.pitch, m.yaw, (m.rollspeed, m.pitchspeed, m.yawspeed))


def _battery(m: Any) -> Battery:
    cur, rem = m.current_battery, m.battery_remaining
    return Battery(m.voltage_battery / 1000.0, None if cur == -1 else cur / 100.0, None if rem == -1 else int(rem))


def _landed_state(m: Any) -> LandedState:
    try:
        return LandedState(m.landed_state)
    except ValueError:
        return LandedState.UNDEFINED


def _estimator_status(m: Any) -> EstimatorHealth:
    return EstimatorHealth(int(m.flags), "ESTIMATOR_STATUS", _finite_or_none(m.pos_horiz_accuracy),
                           _finite_or_none(m.pos_vert_accuracy))


def _ekf_status(m: Any) -> EstimatorHealth:
    return EstimatorHealth(int(m.flags), "EKF_STATUS_REPORT")


def _gps(m: Any) -> GpsFix:
    # h_acc/v_acc [mm] and vel_acc [mm/s] are MAVLink 2 extensions; 0 means "not reported".
    def acc(name: str) -> float | None:
        v = getattr(m, name, 0) or 0
        return v / 1000.0 if v > 0 else None

    return GpsFix(int(m.fix_type), acc("h_acc"), acc("v_acc"), acc("vel_acc"))


def _status_text(m: Any) -> StatusText:
    text = m.text.decode("utf-8", "replace") if isinstance(m.text, bytes) else str(m.text)
    return StatusText(int(m.severity), text.rstrip("\x00"))


#: Message type -> (TelemetrySnapshot field, decoder); a decoder returning None drops the message.
_DECODERS: dict[str, tuple[str, Callable[[Any], Any]]] = {
    "HEARTBEAT": ("status", _heartbeat),
    "LOCAL_POSITION_NED": ("local_position", _local_position),
    "GLOBAL_POSITION_INT": ("global_position", _global_position),
    "ATTITUDE": ("attitude", _attitude),
    "SYS_STATUS": ("battery", _battery),
    "EXTENDED_SYS_STATE": ("landed_state", _landed_state),
    "ESTIMATOR_STATUS": ("estimator", _estimator_status),
    "EKF_STATUS_REPORT": ("estimator", _ekf_status),
    "GPS_RAW_INT": ("gps", _gps),
    "STATUSTEXT": ("status_texts", _status_text),
}
_LATEST_FIELDS = tuple(dict.fromkeys(f for f, _ in _DECODERS.values() if f != "status_texts"))


class TelemetryStore:
    """Thread-safe latest-value store fed by the link's receive thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, Stamped[Any]] = {}
        self._texts: collections.deque[Stamped[StatusText]] = collections.deque(maxlen=20)

    def update(self, msg: Any, now_s: float) -> bool:
        """Record ``msg`` (a pymavlink message) if it is one we track; True if it was."""
        entry = _DECODERS.get(msg.get_type())
        if entry is None:
            return False
        field_name, decode = entry
        value = decode(msg)
        if value is None:
            return False
        with self._lock:
            if field_name == "status_texts":
                self._texts.append(Stamped(value, now_s))
            else:
                self._latest[field_name] = Stamped(value, now_s)
        return True

    def snapshot(self, now_s: float) -> TelemetrySnapshot:
        """A consistent copy of everything at clock time ``now_s``."""
        with self._lock:
            latest = {f: self._latest.get(f) for f in _LATEST_FIELDS}
            return TelemetrySnapshot(now_s, status_texts=tuple(self._texts), **latest)


class TelemetryService:
    """One vehicle's telemetry: the store, the first-HEARTBEAT event, message rates.

    Args:
        clock: the injected clock (receive times, waits).
        target_component: the autopilot component (HEARTBEATs of other components are not the vehicle's status).
        commands: the link's command sender (for message rates).
        connection: the connection string, for messages.
    """

    def __init__(self, clock: Clock, target_component: int, commands: CommandSender, connection: str) -> None:
        self.store = TelemetryStore()
        self._clock = clock
        self._component = target_component
        self._commands = commands
        self._connection = connection
        self._heartbeat_seen = threading.Event()

    def on_message(self, msg: Any) -> None:
        """Record one message from the vehicle (the receive thread calls this first, for every message)."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if msg.get_srcComponent() == self._component and self.store.update(msg, self._clock.now()):
                self._heartbeat_seen.set()
        elif mtype != "COMMAND_ACK":
            self.store.update(msg, self._clock.now())

    def snapshot(self) -> TelemetrySnapshot:
        """Latest telemetry with ages measured now."""
        return self.store.snapshot(self._clock.now())

    def wait_heartbeat(self, timeout_s: float) -> HeartbeatStatus:
        """Block until a vehicle HEARTBEAT arrives; HeartbeatTimeout after ``timeout_s`` [clock s]."""
        deadline = self._clock.now() + timeout_s
        while not self._heartbeat_seen.is_set():
            if self._clock.now() >= deadline:
                raise HeartbeatTimeout(self._connection, timeout_s)
            self._heartbeat_seen.wait(0.01)
        status = self.snapshot().status
        assert status is not None
        return status.value

    def request_message_interval(self, message_id: int, rate_hz: float) -> CommandResult:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0 sets it, 0 disables, < 0 restores the default."""
        if rate_hz > 0:
            interval_us = 1e6 / rate_hz
        elif rate_hz == 0:
            interval_us = -1.0
        else:
            interval_us = 0.0
        return self._commands.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (float(message_id), interval_us))

    def request_message(self, message_id: int) -> CommandResult:
        """MAV_CMD_REQUEST_MESSAGE: ask for one message now (e.g. HOME_POSITION 242)."""
        return self._commands.command_long(mavlink2.MAV_CMD_REQUEST_MESSAGE, (float(message_id),))


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) and v > 0 else None
