"""A per-vehicle telemetry view: the latest of each message kind and how old it is.

Values are stored as received (NED, vehicle-local); convert with
:class:`~mavlink_bridge.frames.VehicleFrame` where scenario ENU is needed
(:meth:`LocalPosition.to_scenario`). Receive times come from the injected
clock, so staleness is measured on the same time base as the rest of the
ground station.
"""

from __future__ import annotations

import enum
import math
import threading
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np

from mavlink_bridge.frames import VehicleFrame, ned_to_enu
from mavlink_bridge.modes import decode_mode
from planning.scenario import Autopilot, Vec3

T = TypeVar("T")

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_SAFETY_ARMED = 128


def autopilot_from_heartbeat(autopilot_field: int) -> Autopilot | None:
    """PX4 (12) or ArduPilot (3) from HEARTBEAT.autopilot; None for anything else (GCS, generic)."""
    if autopilot_field == MAV_AUTOPILOT_PX4:
        return Autopilot.PX4
    if autopilot_field == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return Autopilot.ARDUPILOT
    return None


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
    """Thread-safe latest-value store fed by the link's receive thread.

    Args:
        autopilot_hint: how to decode custom_mode before the first HEARTBEAT
            tells us (PX4 unless known otherwise).
    """

    def __init__(self, autopilot_hint: Autopilot = Autopilot.PX4) -> None:
        self._lock = threading.Lock()
        self._autopilot = autopilot_hint
        self._status: Stamped[VehicleStatus] | None = None
        self._local: Stamped[LocalPosition] | None = None
        self._global: Stamped[GlobalPosition] | None = None
        self._attitude: Stamped[Attitude] | None = None
        self._battery: Stamped[Battery] | None = None
        self._landed: Stamped[LandedState] | None = None

    def update(self, msg: Any, now_s: float) -> bool:
        """Record ``msg`` (a pymavlink message) if it is one we track; True if it was."""
        m = msg
        mtype = m.get_type()
        if mtype == "HEARTBEAT":
            ap = autopilot_from_heartbeat(m.autopilot)
            if ap is None:
                return False
            status = VehicleStatus(
                autopilot=ap,
                mav_type=m.type,
                armed=bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
                base_mode=m.base_mode,
                custom_mode=m.custom_mode,
                mode_name=decode_mode(ap, m.custom_mode),
                system_status=m.system_status,
            )
            with self._lock:
                self._autopilot = ap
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
        return False

    def snapshot(self, now_s: float) -> TelemetrySnapshot:
        """A consistent copy of everything at clock time ``now_s``."""
        with self._lock:
            return TelemetrySnapshot(
                now_s, self._status, self._local, self._global, self._attitude, self._battery, self._landed
            )
