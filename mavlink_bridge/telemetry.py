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
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from fleet_types import Autopilot, Vec3
from mavlink_bridge.autopilots import profile_from_heartbeat
from mavlink_bridge.frames import VehicleFrame, ned_to_enu

T = TypeVar("T")


class LandedState(enum.Enum):
    """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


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
class VehicleStatus:
    """HEARTBEAT decoded: autopilot, armed flag, mode."""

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


#: EKF_STATUS_REPORT / ESTIMATOR_STATUS flag bits (ESTIMATOR_STATUS_FLAGS, same values in both).
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_UNINITIALIZED = 1024
EKF_GPS_GLITCH = 32768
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
    status: Stamped[VehicleStatus] | None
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


class TelemetryStore:
    """Thread-safe latest-value store fed by the link's receive thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._status: Stamped[VehicleStatus] | None = None
        self._local: Stamped[LocalPosition] | None = None
        self._global: Stamped[GlobalPosition] | None = None
        self._attitude: Stamped[Attitude] | None = None
        self._battery: Stamped[Battery] | None = None
        self._landed: Stamped[LandedState] | None = None
        self._estimator: Stamped[EstimatorHealth] | None = None
        self._gps: Stamped[GpsFix] | None = None
        self._texts: collections.deque[Stamped[StatusText]] = collections.deque(maxlen=20)

    def update(self, msg: Any, now_s: float) -> bool:
        """Record ``msg`` (a pymavlink message) if it is one we track; True if it was."""
        m = msg
        mtype = m.get_type()
        if mtype == "HEARTBEAT":
            profile = profile_from_heartbeat(m.autopilot)
            if profile is None:
                return False
            ap = profile.autopilot
            status = VehicleStatus(
                autopilot=ap,
                mav_type=m.type,
                armed=bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
                base_mode=m.base_mode,
                custom_mode=m.custom_mode,
                mode_name=profile.mode_name(m.custom_mode),
                system_status=m.system_status,
            )
            with self._lock:
                self._status = Stamped(status, now_s)
            return True
        if mtype == "LOCAL_POSITION_NED":
            lp = LocalPosition(m.time_boot_ms, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))
            with self._lock:
                self._local = Stamped(lp, now_s)
            return True
        if mtype == "GLOBAL_POSITION_INT":
            hdg = m.hdg
            gp = GlobalPosition(
                m.time_boot_ms,
                m.lat / 1e7,
                m.lon / 1e7,
                m.alt / 1000.0,
                m.relative_alt / 1000.0,
                (m.vx / 100.0, m.vy / 100.0, m.vz / 100.0),
                None if hdg == 0xFFFF else hdg / 100.0,
            )
            with self._lock:
                self._global = Stamped(gp, now_s)
            return True
        if mtype == "ATTITUDE":
            att = Attitude(
                m.time_boot_ms,
                m.roll,
                m.pitch,
                m.yaw,
                (m.rollspeed, m.pitchspeed, m.yawspeed),
            )
            with self._lock:
                self._attitude = Stamped(att, now_s)
            return True
        if mtype == "SYS_STATUS":
            cur = m.current_battery
            rem = m.battery_remaining
            bat = Battery(
                m.voltage_battery / 1000.0,
                None if cur == -1 else cur / 100.0,
                None if rem == -1 else int(rem),
            )
            with self._lock:
                self._battery = Stamped(bat, now_s)
            return True
        if mtype == "EXTENDED_SYS_STATE":
            try:
                landed = LandedState(m.landed_state)
            except ValueError:
                landed = LandedState.UNDEFINED
            with self._lock:
                self._landed = Stamped(landed, now_s)
            return True
        if mtype in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            if mtype == "ESTIMATOR_STATUS":
                est = EstimatorHealth(int(m.flags), mtype, _finite_or_none(m.pos_horiz_accuracy),
                                      _finite_or_none(m.pos_vert_accuracy))
            else:
                est = EstimatorHealth(int(m.flags), mtype)
            with self._lock:
                self._estimator = Stamped(est, now_s)
            return True
        if mtype == "GPS_RAW_INT":
            # h_acc/v_acc [mm] and vel_acc [mm/s] are MAVLink 2 extensions; 0 means "not reported".
            def acc(name: str) -> float | None:
                v = getattr(m, name, 0) or 0
                return v / 1000.0 if v > 0 else None

            fix = GpsFix(int(m.fix_type), acc("h_acc"), acc("v_acc"), acc("vel_acc"))
            with self._lock:
                self._gps = Stamped(fix, now_s)
            return True
        if mtype == "STATUSTEXT":
            text = m.text.decode("utf-8", "replace") if isinstance(m.text, bytes) else str(m.text)
            with self._lock:
                self._texts.append(Stamped(StatusText(int(m.severity), text.rstrip("\x00")), now_s))
            return True
        return False

    def snapshot(self, now_s: float) -> TelemetrySnapshot:
        """A consistent copy of everything at clock time ``now_s``."""
        with self._lock:
            return TelemetrySnapshot(
                now_s, self._status, self._local, self._global, self._attitude, self._battery, self._landed,
                self._estimator, self._gps, tuple(self._texts),
            )


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) and v > 0 else None
