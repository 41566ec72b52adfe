"""What a simulated vehicle reports: every telemetry message, on its schedule.

Default rates (SET_MESSAGE_INTERVAL changes them) follow PX4's onboard link,
trimmed. Before the position estimate is valid there is no
LOCAL_POSITION_NED, GLOBAL_POSITION_INT or HOME_POSITION, GPS_RAW_INT has no
fix and the estimator flags lack absolute position. Every position reported
is the autopilot's estimate (``PointMass.estimated_pos_ned_m``: the truth, plus
the estimate-error fault's error while it acts); velocities are the true ones.
The reported accuracy is :attr:`Telemetry.accuracy_m`: the spec's, or the
estimate error's sigmas while it acts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.autopilots import ParamEncoding
from mavlink_bridge.sim.autopilot import AutopilotLogic
from mavlink_bridge.sim.firmware import Behaviour
from mavlink_bridge.sim.mission import MissionServer
from mavlink_bridge.sim.spec import VehicleSpec
from mavlink_bridge.sim.vehicle import PointMass

# pymavlink messages carry their fields as dynamic attributes.
Message: TypeAlias = Any

# Default telemetry intervals [s] (PX4's onboard-link rates, trimmed).
DEFAULT_INTERVALS_S: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.05,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.05,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.5,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 0.5,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 0.25,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 0.5,
    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: 0.0,
}

_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)


_EKF_GOOD_FLAGS = (
    mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT | mavlink.EKF_POS_HORIZ_REL
    | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS | mavlink.EKF_PRED_POS_HORIZ_REL | mavlink.EKF_PRED_POS_HORIZ_ABS
)
"""EKF_STATUS_REPORT / ESTIMATOR_STATUS flags of a healthy estimate with GPS (the bit values are shared)."""

_EKF_STARTING_FLAGS = mavlink.EKF_ATTITUDE | mavlink.EKF_CONST_POS_MODE
"""Flags while the estimator waits for GPS: attitude only, constant-position mode."""

_NEEDS_ESTIMATE = frozenset({
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION,
})
"""Messages a vehicle does not send before its position estimate is valid."""

_MIN_INTERVAL_S = 0.002
_BATTERY_DRAIN_PCT_PER_S = 0.05
_UNKNOWN_ACCURACY_M = 99.999


Builder: TypeAlias = Callable[["Telemetry", float, bool], Any]
_BUILDERS: dict[int, Builder] = {}
"""Message id -> the Telemetry method that builds it (arguments: clock time [s], estimate valid)."""


def _reports(msg_id: int) -> Callable[[Builder], Builder]:
    """Register the decorated method as the builder of message ``msg_id``."""
    def register(builder: Builder) -> Builder:
        _BUILDERS[msg_id] = builder
        return builder
    return register


class Telemetry:
    """The messages one vehicle sends, built from its state, and when each is due.

    Args:
        spec: the vehicle (ids, home, reported accuracy).
        body: its point mass (state read only).
        autopilot: its autopilot logic (mode, armed, estimate).
        mission: its mission store (MISSION_CURRENT).
    """

    def __init__(self, spec: VehicleSpec, body: PointMass, autopilot: AutopilotLogic, mission: MissionServer) -> None:
        self.spec = spec
        self.body = body
        self.autopilot = autopilot
        self.mission = mission
        self.accuracy_m: tuple[float, float] = spec.accuracy_m
        """(horizontal, vertical) 1-sigma position accuracy reported [m]; the node sets it each step."""
        self.boot(0.0)

    def boot(self, now_s: float) -> None:
        """Boot state: default intervals, everything due now, a full battery."""
        self.boot_s = now_s
        self.intervals_s = dict(DEFAULT_INTERVALS_S)
        self._next_due = {mid: now_s for mid, iv in self.intervals_s.items() if iv > 0}
        self.battery_pct = 100.0

    def time_boot_ms(self, now_s: float) -> int:
        """Milliseconds since (re)boot on the fleet clock."""
        return int(max(0.0, now_s - self.boot_s) * 1000) & 0xFFFFFFFF

    def drain_battery(self, dt_s: float) -> None:
        """An armed vehicle uses its battery."""
        self.battery_pct = max(0.0, self.battery_pct - _BATTERY_DRAIN_PCT_PER_S * dt_s)

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: 0 default, < 0 off, else the interval [us]; MAV_RESULT_*."""
        if msg_id not in DEFAULT_INTERVALS_S or not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_DENIED
        if interval_us == 0:
            iv = DEFAULT_INTERVALS_S[msg_id]
        elif interval_us < 0:
            iv = 0.0
        else:
            iv = max(interval_us * 1e-6, _MIN_INTERVAL_S)
        self.intervals_s[msg_id] = iv
        if iv > 0:
            self._next_due[msg_id] = now_s
        else:
            self._next_due.pop(msg_id, None)
        return mavlink.MAV_RESULT_ACCEPTED

    def due(self, now_s: float) -> list[Message]:
        """The messages whose time has come, on fixed deadlines (far behind: restart from now, no burst)."""
        out = []
        for mid, due in list(self._next_due.items()):
            if now_s + 1e-9 < due:
                continue
            iv = self.intervals_s[mid]
            nxt = due + iv
            self._next_due[mid] = nxt if nxt > now_s else now_s + iv
            m = self.produce(mid, now_s)
            if m is not None:
                out.append(m)
        return out

    def produce(self, msg_id: int, now_s: float) -> Message | None:
        """The message ``msg_id`` describing the current state, or None if not simulated (or not yet)."""
        estimate = self.autopilot.estimate_valid(now_s)
        if not estimate and msg_id in _NEEDS_ESTIMATE:
            return None
        builder = _BUILDERS.get(msg_id)
        return builder(self, now_s, estimate) if builder is not None else None

    # ----------------------------------------------------------------- the messages
    @_reports(mavlink.MAVLINK_MSG_ID_HEARTBEAT)
    def _heartbeat(self, now_s: float, estimate: bool) -> Message:
        ap = self.autopilot
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if ap.mode.behaviour not in (Behaviour.HOLD, Behaviour.PILOT):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        if ap.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, ap.FACTS.profile.mav_autopilot, base, ap.mode.custom_mode, ap.system_status, 3
        )

    @_reports(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    def _local_position(self, now_s: float, estimate: bool) -> Message:
        p, v = self.body.estimated_pos_ned_m, self.body.state.vel_ned_mps
        return mavlink.MAVLink_local_position_ned_message(self.time_boot_ms(now_s), p[0], p[1], p[2], v[0], v[1], v[2])

    @_reports(mavlink.MAVLINK_MSG_ID_ATTITUDE)
    def _attitude(self, now_s: float, estimate: bool) -> Message:
        st = self.body.state
        roll, pitch, yaw = st.attitude_rad
        return mavlink.MAVLink_attitude_message(self.time_boot_ms(now_s), roll, pitch, yaw, 0.0, 0.0, st.yaw_rate_rps)

    @_reports(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
    def _attitude_quaternion(self, now_s: float, estimate: bool) -> Message:
        st = self.body.state
        q = _quaternion(*st.attitude_rad)
        return mavlink.MAVLink_attitude_quaternion_message(
            self.time_boot_ms(now_s), q[0], q[1], q[2], q[3], 0.0, 0.0, st.yaw_rate_rps)

    def _geodetic(self) -> tuple[float, float, float]:
        p = self.body.estimated_pos_ned_m
        return self.spec.home_geo.ned_to_geodetic((p[0], p[1], p[2]))

    @_reports(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    def _global_position(self, now_s: float, estimate: bool) -> Message:
        st = self.body.state
        lat, lon, alt = self._geodetic()
        v = st.vel_ned_mps
        hdg = int(round(math.degrees(st.yaw_ned_rad) * 100)) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self.time_boot_ms(now_s), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round(-self.body.estimated_pos_ned_m[2] * 1000)), int(round(v[0] * 100)), int(round(v[1] * 100)),
            int(round(v[2] * 100)), hdg,
        )

    @_reports(mavlink.MAVLINK_MSG_ID_GPS_RAW_INT)
    def _gps_raw(self, now_s: float, estimate: bool) -> Message:
        if not estimate:  # still acquiring: no fix, accuracy unknown (99.999 m)
            return mavlink.MAVLink_gps_raw_int_message(
                int(now_s * 1e6), mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 65535, 3,
                0, 99999, 99999, 99999, 0, 0,
            )
        lat, lon, alt = self._geodetic()
        v = self.body.state.vel_ned_mps
        gs = math.hypot(v[0], v[1])
        cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100)) % 36000 if gs > 0.1 else 65535
        h_acc, v_acc = self.accuracy_m
        return mavlink.MAVLink_gps_raw_int_message(
            int(now_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), 80, 120, int(round(gs * 100)), cog, 14,
            int(round(alt * 1000)), int(round(h_acc * 1000)), int(round(v_acc * 1000)), 100, 0, 0,
        )

    def _sends_estimator(self, msg_id: int) -> bool:
        """Whether ``msg_id`` is the firmware's estimator report (its profile's); the other one is not sent."""
        return self.autopilot.FACTS.profile.estimator_message_id == msg_id

    @_reports(mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
    def _ekf_status_report(self, now_s: float, estimate: bool) -> Message | None:
        if not self._sends_estimator(mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT):
            return None
        # Variances are ArduPilot's normalised innovation test ratios (< 0.5 good, > 1 failing).
        flags = _EKF_GOOD_FLAGS if estimate else _EKF_STARTING_FLAGS
        return mavlink.MAVLink_ekf_status_report_message(flags, 0.02, 0.02, 0.02, 0.02, 0.0, 0.0)

    @_reports(mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS)
    def _estimator_status(self, now_s: float, estimate: bool) -> Message | None:
        if not self._sends_estimator(mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS):
            return None
        flags = _EKF_GOOD_FLAGS if estimate else _EKF_STARTING_FLAGS
        h_acc, v_acc = self.accuracy_m if estimate else (_UNKNOWN_ACCURACY_M, _UNKNOWN_ACCURACY_M)
        return mavlink.MAVLink_estimator_status_message(
            int(now_s * 1e6), flags, 0.02, 0.02, 0.02, 0.02, 0.0, 0.0, h_acc, v_acc,
        )

    @_reports(mavlink.MAVLINK_MSG_ID_SYS_STATUS)
    def _sys_status(self, now_s: float, estimate: bool) -> Message:
        armed = self.autopilot.armed
        no_position = mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
        healthy = _SENSORS if estimate else _SENSORS & ~no_position
        return mavlink.MAVLink_sys_status_message(
            _SENSORS, _SENSORS, healthy, 250 if armed else 50, 15800, 1200 if armed else 50,
            int(self.battery_pct), 0, 0, 0, 0, 0, 0,
        )

    @_reports(mavlink.MAVLINK_MSG_ID_BATTERY_STATUS)
    def _battery(self, now_s: float, estimate: bool) -> Message:
        cells = [4000] * 4 + [65535] * 6
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500, cells,
            1200 if self.autopilot.armed else 50, -1, -1, int(self.battery_pct),
        )

    @_reports(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
    def _extended_sys_state(self, now_s: float, estimate: bool) -> Message:
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, self.autopilot.landed_state)

    @_reports(mavlink.MAVLINK_MSG_ID_VFR_HUD)
    def _vfr_hud(self, now_s: float, estimate: bool) -> Message:
        st = self.body.state
        v = st.vel_ned_mps
        gs = math.hypot(v[0], v[1])
        hdg = int(round(math.degrees(st.yaw_ned_rad))) % 360
        throttle = 50 if self.autopilot.armed else 0
        return mavlink.MAVLink_vfr_hud_message(gs, gs, hdg, throttle, -self.body.estimated_pos_ned_m[2], -v[2])

    @_reports(mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)
    def _mission_current(self, now_s: float, estimate: bool) -> Message:
        return self.mission.current_message()

    @_reports(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    def _home(self, now_s: float, estimate: bool) -> Message:
        return self.home_position(now_s)

    @_reports(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    def _version(self, now_s: float, estimate: bool) -> Message:
        return self.autopilot_version()

    def home_position(self, now_s: float) -> Message:
        """HOME_POSITION: the local origin."""
        g = self.spec.home_geo
        return mavlink.MAVLink_home_position_message(
            int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)), int(round(g.alt_amsl_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(now_s * 1e6),
        )

    def autopilot_version(self) -> Message:
        """AUTOPILOT_VERSION: capabilities (with the firmware's parameter encoding), version 1.15.0."""
        caps = _CAPABILITIES | (
            mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if self.autopilot.FACTS.profile.param_encoding is ParamEncoding.BYTEWISE
            else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        # Version 1.15.0 (FIRMWARE_VERSION_TYPE_OFFICIAL = 255 in the low byte).
        sw = (1 << 24) | (15 << 16) | (0 << 8) | 255
        uid = 0x5157_0000_0000_0000 | self.spec.system_id
        return mavlink.MAVLink_autopilot_version_message(
            caps, sw, sw, 0, 1, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011, uid, [0] * 18,
        )


def _quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
