"""One simulated vehicle on the wire: a UDP socket speaking MAVLink 2.

The node owns the vehicle's socket, parses what arrives (dropping and
counting garbage), dispatches messages to the autopilot, mission and
parameter servers, runs the physics step and sends telemetry on schedule. It
is driven by :class:`~mavlink_bridge.sim.fleet.SimFleet` from one thread, so
it holds no lock itself.
"""

from __future__ import annotations

import heapq
import math
import socket
from typing import Any, TypeAlias

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fleet_types import Autopilot
from mavlink_bridge.autopilots import ParamEncoding
from mavlink_bridge.signing import SigningConfig, apply_signing
from mavlink_bridge.sim.arducopter import ArduCopterAutopilot
from mavlink_bridge.sim.autopilot import DEFAULT_EKF_STARTUP_S, FORCE_ARM_MAGIC, AutopilotLogic
from mavlink_bridge.sim.faults import FaultState
from mavlink_bridge.sim.firmware import Behaviour
from mavlink_bridge.sim.mission import MissionServer
from mavlink_bridge.sim.px4 import Px4Autopilot
from mavlink_bridge.sim.spec import VehicleSpec
from mavlink_bridge.sim.vehicle import PointMass, Setpoint

# pymavlink messages carry their fields as dynamic attributes.
Message: TypeAlias = Any
Address = tuple[str, int]

_MAX_DATAGRAM = 65535

PEER_TIMEOUT_S = 5.0
"""A sender is sent telemetry for this long [s] after its last valid message (then forgotten)."""
MAX_PEERS = 8
"""At most this many senders get telemetry at once; the one heard longest ago makes room."""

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

PERSONALITIES: dict[Autopilot, type[AutopilotLogic]] = {
    Autopilot.PX4: Px4Autopilot,
    Autopilot.ARDUPILOT: ArduCopterAutopilot,
}
"""The personality that simulates each firmware."""


class _Outbox:
    """File-like sink for pymavlink's ``send``: collects packed frames."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


def _new_parser() -> mavlink.MAVLink:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return parser


def _setpoint_from_mask(
    type_mask: int,
    pos: tuple[float, float, float],
    vel: tuple[float, float, float],
    acc: tuple[float, float, float],
    yaw: float,
) -> Setpoint:
    """Turn a POSITION_TARGET_TYPEMASK (bits mean *ignore*) into a Setpoint.

    A non-finite field (NaN, +-inf) counts as not given, as PX4's receiver and
    position controller treat it (``PX4_ISFINITE``).
    """

    def pick(values: tuple[float, float, float], bits: tuple[int, int, int]) -> tuple[float, float, float] | None:
        if all(type_mask & b for b in bits):
            return None
        out = tuple(math.nan if type_mask & b or not math.isfinite(v) else float(v) for v, b in zip(values, bits, strict=True))
        return None if all(math.isnan(x) for x in out) else out  # type: ignore[return-value]

    p = pick(pos, (1, 2, 4))
    v = pick(vel, (8, 16, 32))
    a = None if type_mask & 512 else pick(acc, (64, 128, 256))
    y = None if type_mask & 1024 or not math.isfinite(yaw) else float(yaw)
    return Setpoint(pos_ned_m=p, vel_ned_mps=v, acc_ned_mps2=a, yaw_ned_rad=y)


class VehicleNode:
    """One simulated vehicle: physics, autopilot and its MAVLink endpoint.

    Args:
        spec: the vehicle.
        sock: a bound, non-blocking UDP socket of its own.
        remotes: where telemetry goes regardless of traffic (e.g. 14540+i, 14550).
        signing: sign every frame and drop incoming frames without a valid signature.
        ekf_startup_s: seconds after each boot until the position estimate is valid.
        accuracy_m: horizontal and vertical position accuracy it reports [m, 1 sigma].
        faults: its fault state.
        now_s: clock time at construction (boot time).
    """

    def __init__(
        self, spec: VehicleSpec, sock: socket.socket, remotes: list[Address], faults: FaultState, now_s: float,
        signing: SigningConfig | None = None,
        ekf_startup_s: float = DEFAULT_EKF_STARTUP_S,
    ) -> None:
        self.spec = spec
        self.sock = sock
        self.remotes = list(remotes)
        self.signing = signing
        self.peers: dict[Address, float] = {}
        """Senders of valid messages and when they were last heard [clock s]; telemetry goes to them too."""
        self._dests: list[Address] = list(self.remotes)
        self._expired_at_s = now_s
        self.faults = faults
        self.body = PointMass(spec.limits)
        personality = PERSONALITIES[spec.autopilot]
        self.mission = MissionServer(personality.FACTS.profile.mission)
        self.autopilot = personality(self.mission, self.body, spec.home_geo, spec.limits, spec.system_id,
                                     ekf_startup_s=ekf_startup_s)
        self.params = self.autopilot.params
        self.counters: dict[str, int] = {
            "datagrams_in": 0, "messages_in": 0, "messages_out": 0, "bad_crc": 0, "bad_data": 0,
            "truncated": 0, "other_system": 0, "other_component": 0, "unhandled": 0, "reboots": 0,
            "step_errors": 0, "peers_expired": 0, "bad_signature": 0,
        }
        self._parsers: dict[Address, mavlink.MAVLink] = {}
        self._in_queue: list[tuple[float, int, bytes, Address]] = []
        self._out_queue: list[tuple[float, int, bytes]] = []
        self._queue_seq = 0
        self._boot(now_s)

    # ----------------------------------------------------------------- lifecycle
    def _boot(self, now_s: float) -> None:
        self.boot_s = now_s
        self._outbox = _Outbox()
        self.mav = mavlink.MAVLink(self._outbox, srcSystem=self.spec.system_id, srcComponent=self.spec.component_id)
        if self.signing is not None:
            apply_signing(self.mav, self.signing)
        self._parsers.clear()
        self.intervals_s = dict(DEFAULT_INTERVALS_S)
        self._next_due = {mid: now_s for mid, iv in self.intervals_s.items() if iv > 0}
        self.autopilot.reset(now_s)
        self.offline_until_s: float | None = None
        self.battery_pct = 100.0

    def reboot(self, now_s: float, duration_s: float) -> None:
        """Go silent for ``duration_s`` [s], then boot again on the ground below."""
        self.counters["reboots"] += 1
        p = self.body.state.pos_ned_m
        self.body.reset((float(p[0]), float(p[1]), 0.0), self.body.state.yaw_ned_rad)
        self.autopilot.reset(now_s)
        self.offline_until_s = now_s + duration_s
        self._in_queue.clear()
        self._out_queue.clear()

    @property
    def online(self) -> bool:
        """Whether the autopilot is running (not in the middle of a reboot)."""
        return self.offline_until_s is None

    def time_boot_ms(self, now_s: float) -> int:
        """Milliseconds since (re)boot on the fleet clock."""
        return int(max(0.0, now_s - self.boot_s) * 1000) & 0xFFFFFFFF

    # ----------------------------------------------------------------- receive
    def poll(self, now_s: float) -> None:
        """Read every pending datagram, apply incoming faults, handle what is due."""
        while True:
            try:
                data, addr = self.sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self.counters["datagrams_in"] += 1
            if not self.online or self.faults.drop_incoming(now_s):
                continue
            release = now_s + self.faults.latency_s
            self._queue_seq += 1
            heapq.heappush(self._in_queue, (release, self._queue_seq, data, addr))
        while self._in_queue and self._in_queue[0][0] <= now_s:
            _, _, data, addr = heapq.heappop(self._in_queue)
            self._receive(data, addr, now_s)

    def _new_parser(self) -> mavlink.MAVLink:
        parser = _new_parser()
        if self.signing is not None:
            apply_signing(parser, self.signing)
        return parser

    def _receive(self, data: bytes, addr: Address, now_s: float) -> None:
        parser = self._parsers.get(addr)
        if parser is None:
            if len(self._parsers) >= 4 * MAX_PEERS:
                self._parsers.clear()  # garbage from many addresses: forget their partial state
            parser = self._parsers[addr] = self._new_parser()
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - garbage must never take the vehicle down
            self.counters["bad_data"] += 1
            self._parsers[addr] = self._new_parser()
            return
        if parser.buf_len() > 0:
            # A datagram carries whole frames; leftovers are a truncated frame.
            self.counters["truncated"] += 1
            self._parsers[addr] = self._new_parser()
        for msg in msgs:
            if isinstance(msg, mavlink.MAVLink_bad_data):
                reason = str(getattr(msg, "reason", "")).lower()
                key = "bad_signature" if "signature" in reason else "bad_crc" if "crc" in reason else "bad_data"
                self.counters[key] += 1
                continue
            self.counters["messages_in"] += 1
            self._heard(addr, now_s)
            try:
                self._dispatch(msg, now_s)
            except Exception:  # noqa: BLE001 - a malformed field must not crash the fleet
                self.counters["bad_data"] += 1

    def _heard(self, addr: Address, now_s: float) -> None:
        """``addr`` sent a valid message: it gets telemetry for the next :data:`PEER_TIMEOUT_S`."""
        if addr in self.remotes:
            return
        if addr not in self.peers:
            if len(self.peers) >= MAX_PEERS:
                oldest = min(self.peers, key=self.peers.__getitem__)
                del self.peers[oldest]
                self.counters["peers_expired"] += 1
            self.peers[addr] = now_s
            self._dests = [*self.remotes, *self.peers]
        else:
            self.peers[addr] = now_s

    def _expire_peers(self, now_s: float) -> None:
        stale = [a for a, t in self.peers.items() if now_s - t > PEER_TIMEOUT_S]
        for addr in stale:
            del self.peers[addr]
            self._parsers.pop(addr, None)
            self.counters["peers_expired"] += 1
        if stale:
            self._dests = [*self.remotes, *self.peers]

    def _addressed_to_us(self, msg: Message) -> bool:
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.spec.system_id):
            self.counters["other_system"] += 1
            return False
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, self.spec.component_id):
            self.counters["other_component"] += 1
            return False
        return True

    def _dispatch(self, msg: Message, now_s: float) -> None:
        if not self._addressed_to_us(msg):
            return
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.autopilot.on_heartbeat(msg.get_srcSystem(), msg.type, now_s)
            return
        if kind == "MISSION_ACK":
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, now_s)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
                self.autopilot.counters["setpoints_ignored"] += 1
                return
            sp = _setpoint_from_mask(
                msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw
            )
            self.autopilot.on_setpoint(sp, now_s)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            self._global_setpoint(msg, now_s)
        elif kind.startswith("PARAM_"):
            for reply in self.params.handle(msg):
                self.send(reply, now_s)
        elif kind.startswith("MISSION_"):
            for reply in self.mission.handle(msg, now_s):
                self.send(reply, now_s)
        elif kind == "SET_MODE":
            mode = self.autopilot.FACTS.mode_by_custom(int(msg.custom_mode))
            if mode is not None:
                self.autopilot.set_mode(mode, now_s)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                self.send(mavlink.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1), now_s)
        elif kind == "PING":
            if msg.target_system == 0:
                self.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()), now_s)
        else:
            self.counters["unhandled"] += 1

    def _global_setpoint(self, msg: Message, now_s: float) -> None:
        geo = self.spec.home_geo
        if msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT:
            alt_amsl = msg.alt
        elif msg.coordinate_frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            alt_amsl = geo.alt_amsl_m + msg.alt
        else:
            self.autopilot.counters["setpoints_ignored"] += 1
            return
        pos = geo.geodetic_to_ned(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt_amsl)
        sp = _setpoint_from_mask(msg.type_mask, pos, (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw)
        self.autopilot.on_setpoint(sp, now_s)

    # ----------------------------------------------------------------- commands
    def _command(self, msg: Message, now_s: float) -> None:
        if msg.get_type() == "COMMAND_INT":
            global_frame = msg.frame in (
                mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL,
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            )
            scale = 1e-7 if global_frame else 1.0
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * scale, msg.y * scale, msg.z)
        else:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        cmd = int(msg.command)
        after: list[Message] = []
        try:
            result = self._run_command(cmd, p, now_s, after)
        except (ValueError, OverflowError):  # e.g. int(NaN): a bad parameter is refused, never unanswered
            after.clear()
            result = mavlink.MAV_RESULT_DENIED
        self.send(
            mavlink.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), now_s
        )
        for m in after:
            self.send(m, now_s)
        if cmd == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and result == mavlink.MAV_RESULT_ACCEPTED:
            self.flush(now_s)
            self.reboot(now_s, self.faults.reboot_duration_s or 2.0)

    def _run_command(self, cmd: int, p: tuple[float, ...], now_s: float, after: list[Message]) -> int:
        ap = self.autopilot
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return mavlink.MAV_RESULT_DENIED
            return ap.arm(p[0] == 1, int(p[1]) == FORCE_ARM_MAGIC if math.isfinite(p[1]) else False, now_s)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return mavlink.MAV_RESULT_DENIED
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_UNSUPPORTED
            mode = ap.mode_from_set_mode(p[1], p[2])
            if mode is None:
                return mavlink.MAV_RESULT_UNSUPPORTED
            return ap.set_mode(mode, now_s)
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            return ap.takeoff(p[6], now_s)
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return ap.land(now_s)
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.rtl(now_s)
        if cmd == mavlink.MAV_CMD_MISSION_START:
            return ap.start_mission(now_s)
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            return ap.change_speed(p[1])
        if cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            return mavlink.MAV_RESULT_ACCEPTED if self.mission.set_current(int(p[0])) else mavlink.MAV_RESULT_DENIED
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(int(p[0]), p[1], now_s)
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            m = self.produce(int(p[0]), now_s) if math.isfinite(p[0]) else None
            if m is None:
                return mavlink.MAV_RESULT_DENIED
            after.append(m)
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            after.append(self._autopilot_version())
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            if not ap.estimate_valid(now_s):
                return mavlink.MAV_RESULT_DENIED  # no home before the estimate
            after.append(self._home_position(now_s))
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if int(p[0]) != 1 or ap.armed:
                return mavlink.MAV_RESULT_DENIED
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _set_interval(self, msg_id: int, interval_us: float, now_s: float) -> int:
        if msg_id not in DEFAULT_INTERVALS_S or not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_DENIED
        if interval_us == 0:
            iv = DEFAULT_INTERVALS_S[msg_id]
        elif interval_us < 0:
            iv = 0.0
        else:
            iv = max(interval_us * 1e-6, 0.002)
        self.intervals_s[msg_id] = iv
        if iv > 0:
            self._next_due[msg_id] = now_s
        else:
            self._next_due.pop(msg_id, None)
        return mavlink.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------- send
    def send(self, msg: Message, now_s: float) -> None:
        """Pack ``msg`` with our ids and send it (through outgoing faults) to every destination."""
        if not self.online:
            return
        self.mav.send(msg)
        frames = self._outbox.frames
        self._outbox.frames = []
        for frame in frames:
            self.counters["messages_out"] += 1
            if self.faults.drop_outgoing(now_s):
                continue
            if self.faults.latency_s > 0:
                self._queue_seq += 1
                heapq.heappush(self._out_queue, (now_s + self.faults.latency_s, self._queue_seq, frame))
            else:
                self._sendto_all(frame)

    def _sendto_all(self, frame: bytes) -> None:
        for addr in self._dests:
            try:
                self.sock.sendto(frame, addr)
            except OSError:
                pass  # nobody listening there (ICMP refused) or buffer full: UDP loses it

    def flush(self, now_s: float) -> None:
        """Send delayed packets whose time has come."""
        while self._out_queue and self._out_queue[0][0] <= now_s:
            _, _, frame = heapq.heappop(self._out_queue)
            self._sendto_all(frame)

    # ----------------------------------------------------------------- step
    def step(self, now_s: float, dt_s: float) -> None:
        """Advance physics and autopilot by ``dt_s`` [s], then send what is due."""
        if self.offline_until_s is not None:
            if now_s < self.offline_until_s:
                self.body.step(dt_s, None, armed=False)
                return
            self._boot(now_s)
        f = self.faults
        self.body.wind_ned_mps = np.asarray(f.wind_ned_mps, dtype=float)
        self.body.external_acc_ned_mps2 = f.external_acc(now_s)
        for dv in f.due_impulses(now_s):
            self.body.apply_velocity_impulse(dv)
        if f.reboot_at_s is not None and now_s >= f.reboot_at_s:
            f.reboot_at_s = None
            self.reboot(now_s, f.reboot_duration_s)
            return
        ap = self.autopilot
        sp = ap.step(now_s)
        self.body.limits = ap.limits()
        self.body.step(dt_s, sp, ap.armed)
        if ap.armed:
            self.battery_pct = max(0.0, self.battery_pct - 0.05 * dt_s)
        for m in ap.outbox:
            self.send(m, now_s)
        ap.outbox.clear()
        for m in self.mission.tick(now_s):
            self.send(m, now_s)
        if self.peers and now_s - self._expired_at_s >= 0.5:
            self._expired_at_s = now_s
            self._expire_peers(now_s)
        self._telemetry(now_s)
        self.flush(now_s)

    def _telemetry(self, now_s: float) -> None:
        for mid, due in list(self._next_due.items()):
            if now_s + 1e-9 < due:
                continue
            iv = self.intervals_s[mid]
            # Fixed deadlines; if we fell far behind, restart from now rather than bursting.
            nxt = due + iv
            self._next_due[mid] = nxt if nxt > now_s else now_s + iv
            m = self.produce(mid, now_s)
            if m is not None:
                self.send(m, now_s)

    # ----------------------------------------------------------------- telemetry messages
    def produce(self, msg_id: int, now_s: float) -> Message | None:
        """The message ``msg_id`` describing the current state, or None if not simulated."""
        st = self.body.state
        ap = self.autopilot
        t_ms = self.time_boot_ms(now_s)
        estimate = ap.estimate_valid(now_s)
        if not estimate and msg_id in _NEEDS_ESTIMATE:
            return None
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            if ap.mode.behaviour not in (Behaviour.HOLD, Behaviour.PILOT):
                base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
            if ap.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            return mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, ap.FACTS.profile.mav_autopilot, base, ap.mode.custom_mode, ap.system_status, 3
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = st.pos_ned_m, st.vel_ned_mps
            return mavlink.MAVLink_local_position_ned_message(t_ms, p[0], p[1], p[2], v[0], v[1], v[2])
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch, yaw = st.attitude_rad
            return mavlink.MAVLink_attitude_message(t_ms, roll, pitch, yaw, 0.0, 0.0, st.yaw_rate_rps)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            roll, pitch, yaw = st.attitude_rad
            q = _quaternion(roll, pitch, yaw)
            return mavlink.MAVLink_attitude_quaternion_message(t_ms, q[0], q[1], q[2], q[3], 0.0, 0.0, st.yaw_rate_rps)
        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self.spec.home_geo.ned_to_geodetic((st.pos_ned_m[0], st.pos_ned_m[1], st.pos_ned_m[2]))
            v = st.vel_ned_mps
            hdg = int(round(math.degrees(st.yaw_ned_rad) * 100)) % 36000
            return mavlink.MAVLink_global_position_int_message(
                t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                int(round(-st.pos_ned_m[2] * 1000)), int(round(v[0] * 100)), int(round(v[1] * 100)),
                int(round(v[2] * 100)), hdg,
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self.spec.home_geo.ned_to_geodetic((st.pos_ned_m[0], st.pos_ned_m[1], st.pos_ned_m[2]))
            v = st.vel_ned_mps
            gs = math.hypot(v[0], v[1])
            cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100)) % 36000 if gs > 0.1 else 65535
            h_acc, v_acc = self.spec.accuracy_m
            if not estimate:  # still acquiring: no fix, accuracy unknown (99.999 m)
                return mavlink.MAVLink_gps_raw_int_message(
                    int(now_s * 1e6), mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 65535, 3,
                    0, 99999, 99999, 99999, 0, 0,
                )
            return mavlink.MAVLink_gps_raw_int_message(
                int(now_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)), int(round(lon * 1e7)),
                int(round(alt * 1000)), 80, 120, int(round(gs * 100)), cog, 14,
                int(round(alt * 1000)), int(round(h_acc * 1000)), int(round(v_acc * 1000)), 100, 0, 0,
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            if ap.FACTS.profile.estimator_message_id != msg_id:
                return None
            # Variances are ArduPilot's normalised innovation test ratios (< 0.5 good, > 1 failing).
            flags = _EKF_GOOD_FLAGS if estimate else _EKF_STARTING_FLAGS
            return mavlink.MAVLink_ekf_status_report_message(flags, 0.02, 0.02, 0.02, 0.02, 0.0, 0.0)
        if msg_id == mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS:
            if ap.FACTS.profile.estimator_message_id != msg_id:
                return None
            h_acc, v_acc = self.spec.accuracy_m if estimate else (99.999, 99.999)
            return mavlink.MAVLink_estimator_status_message(
                int(now_s * 1e6), _EKF_GOOD_FLAGS if estimate else _EKF_STARTING_FLAGS,
                0.02, 0.02, 0.02, 0.02, 0.0, 0.0, h_acc, v_acc,
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            healthy = _SENSORS if estimate else _SENSORS & ~(mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
            return mavlink.MAVLink_sys_status_message(
                _SENSORS, _SENSORS, healthy, 250 if ap.armed else 50, 15800, 1200 if ap.armed else 50,
                int(self.battery_pct), 0, 0, 0, 0, 0, 0,
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            cells = [4000] * 4 + [65535] * 6
            return mavlink.MAVLink_battery_status_message(
                0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500, cells,
                1200 if ap.armed else 50, -1, -1, int(self.battery_pct),
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, ap.landed_state)
        if msg_id == mavlink.MAVLINK_MSG_ID_VFR_HUD:
            v = st.vel_ned_mps
            gs = math.hypot(v[0], v[1])
            hdg = int(round(math.degrees(st.yaw_ned_rad))) % 360
            return mavlink.MAVLink_vfr_hud_message(gs, gs, hdg, 50 if ap.armed else 0, -st.pos_ned_m[2], -v[2])
        if msg_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self.mission.current_message()
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return self._home_position(now_s)
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        return None

    def _home_position(self, now_s: float) -> Message:
        g = self.spec.home_geo
        return mavlink.MAVLink_home_position_message(
            int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)), int(round(g.alt_amsl_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(now_s * 1e6),
        )

    def _autopilot_version(self) -> Message:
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
