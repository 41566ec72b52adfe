"""One simulated vehicle: its radio, autopilot, mission and parameter servers, physics and telemetry.

The node boots and reboots the vehicle, hands what its
:class:`~mavlink_bridge.sim.radio.Radio` receives to whoever handles it
(commands, setpoints, missions, parameters), runs the physics step with the
faults acting on it, and sends what the autopilot, the mission server and
the telemetry schedule have to say. It is driven by
:class:`~mavlink_bridge.sim.fleet.SimFleet` from one thread, so it holds no
lock itself.
"""

from __future__ import annotations

import socket
from typing import Any, TypeAlias

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fleet_types import Autopilot
from mavlink_bridge.signing import SigningConfig
from mavlink_bridge.sim.arducopter import ArduCopterAutopilot
from mavlink_bridge.sim.autopilot import DEFAULT_EKF_STARTUP_S, AutopilotLogic
from mavlink_bridge.sim.commands import Commands, command_params
from mavlink_bridge.sim.faults import FaultState
from mavlink_bridge.sim.mission import MissionServer
from mavlink_bridge.sim.px4 import Px4Autopilot
from mavlink_bridge.sim.radio import Address, Radio
from mavlink_bridge.sim.spec import VehicleSpec
from mavlink_bridge.sim.targets import global_target, local_target
from mavlink_bridge.sim.telemetry import Telemetry
from mavlink_bridge.sim.vehicle import PointMass

# pymavlink messages carry their fields as dynamic attributes.
Message: TypeAlias = Any

PERSONALITIES: dict[Autopilot, type[AutopilotLogic]] = {
    Autopilot.PX4: Px4Autopilot,
    Autopilot.ARDUPILOT: ArduCopterAutopilot,
}
"""The personality that simulates each firmware."""

_DEFAULT_REBOOT_S = 2.0


class VehicleNode:
    """One simulated vehicle: physics, autopilot and its MAVLink endpoint.

    Args:
        spec: the vehicle.
        sock: a bound, non-blocking UDP socket of its own.
        remotes: where telemetry goes regardless of traffic (e.g. 14540+i, 14550).
        faults: its fault state.
        now_s: clock time at construction (boot time).
        signing: sign every frame and drop incoming frames without a valid signature.
        ekf_startup_s: seconds after each boot until the position estimate is valid.
    """

    def __init__(
        self, spec: VehicleSpec, sock: socket.socket, remotes: list[Address], faults: FaultState, now_s: float,
        signing: SigningConfig | None = None,
        ekf_startup_s: float = DEFAULT_EKF_STARTUP_S,
    ) -> None:
        self.spec = spec
        self.faults = faults
        self.counters: dict[str, int] = {
            "datagrams_in": 0, "messages_in": 0, "messages_out": 0, "bad_crc": 0, "bad_data": 0,
            "truncated": 0, "other_system": 0, "other_component": 0, "unhandled": 0, "reboots": 0,
            "step_errors": 0, "peers_expired": 0, "bad_signature": 0,
        }
        self.radio = Radio(sock, remotes, faults, self.counters, spec.system_id, spec.component_id, signing)
        self.body = PointMass(spec.limits)
        personality = PERSONALITIES[spec.autopilot]
        self.mission = MissionServer(personality.FACTS.profile.mission)
        self.autopilot = personality(self.mission, self.body, spec.home_geo, spec.limits, spec.system_id,
                                     ekf_startup_s=ekf_startup_s, airframe=spec.airframe)
        self.params = self.autopilot.params
        self.telemetry = Telemetry(spec, self.body, self.autopilot, self.mission)
        self.commands = Commands(self.autopilot, self.mission, self.telemetry)
        self._boot(now_s)

    @property
    def sock(self) -> socket.socket:
        """The vehicle's own UDP socket."""
        return self.radio.sock

    @property
    def remotes(self) -> list[Address]:
        """Where telemetry goes regardless of traffic."""
        return self.radio.remotes

    @property
    def peers(self) -> dict[Address, float]:
        """Senders that get telemetry too, and when they were last heard [clock s]."""
        return self.radio.peers

    # ----------------------------------------------------------------- lifecycle
    def _boot(self, now_s: float) -> None:
        self.radio.boot()
        self.telemetry.boot(now_s)
        self.autopilot.reset(now_s)
        self.offline_until_s: float | None = None

    def reboot(self, now_s: float, duration_s: float) -> None:
        """Go silent for ``duration_s`` [s], then boot again on the ground below."""
        self.counters["reboots"] += 1
        p = self.body.state.pos_ned_m
        self.body.reset((float(p[0]), float(p[1]), 0.0), self.body.state.yaw_ned_rad)
        self.autopilot.reset(now_s)
        self.offline_until_s = now_s + duration_s
        self.radio.drop_queued()

    @property
    def online(self) -> bool:
        """Whether the autopilot is running (not in the middle of a reboot)."""
        return self.offline_until_s is None

    def time_boot_ms(self, now_s: float) -> int:
        """Milliseconds since (re)boot on the fleet clock."""
        return self.telemetry.time_boot_ms(now_s)

    # ----------------------------------------------------------------- receive
    def poll(self, now_s: float) -> None:
        """Read every pending datagram, apply incoming faults, handle what is due."""
        for msg in self.radio.receive(now_s, self.online):
            if not self.online:
                break  # a reboot command was just accepted
            try:
                self._dispatch(msg, now_s)
            except Exception:  # noqa: BLE001 - a malformed field must not crash the fleet
                self.counters["bad_data"] += 1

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
        ap = self.autopilot
        if kind == "HEARTBEAT":
            ap.on_heartbeat(msg.get_srcSystem(), msg.type, now_s)
        elif kind == "MISSION_ACK":
            return
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, now_s)
        elif kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            sp = local_target(msg) if kind == "SET_POSITION_TARGET_LOCAL_NED" else global_target(msg, self.spec.home_geo)
            if sp is None:
                ap.counters["setpoints_ignored"] += 1  # a frame it does not take
            else:
                ap.on_setpoint(sp, now_s)
        elif kind.startswith("PARAM_"):
            self._send_all(self.params.handle(msg), now_s)
        elif kind.startswith("MISSION_"):
            self._send_all(self.mission.handle(msg, now_s), now_s)
        elif kind == "SET_MODE":
            mode = ap.FACTS.mode_by_custom(int(msg.custom_mode))
            if mode is not None:
                ap.set_mode(mode, now_s)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                self.send(mavlink.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1), now_s)
        elif kind == "PING":
            if msg.target_system == 0:
                self.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                       msg.get_srcComponent()), now_s)
        else:
            self.counters["unhandled"] += 1

    def _command(self, msg: Message, now_s: float) -> None:
        cmd = int(msg.command)
        after: list[Message] = []
        result = self.commands.run(cmd, command_params(msg), now_s, after)
        self.send(
            mavlink.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), now_s
        )
        self._send_all(after, now_s)
        if cmd == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and result == mavlink.MAV_RESULT_ACCEPTED:
            self.radio.flush(now_s)
            self.reboot(now_s, self.faults.reboot_duration_s or _DEFAULT_REBOOT_S)

    # ----------------------------------------------------------------- send
    def send(self, msg: Message, now_s: float) -> None:
        """Send ``msg`` (through outgoing faults) to every destination, unless rebooting."""
        if self.online:
            self.radio.send(msg, now_s)

    def _send_all(self, msgs: list[Message], now_s: float) -> None:
        for m in msgs:
            self.send(m, now_s)

    def flush(self, now_s: float) -> None:
        """Send delayed packets whose time has come."""
        self.radio.flush(now_s)

    def produce(self, msg_id: int, now_s: float) -> Message | None:
        """The telemetry message ``msg_id`` describing the current state, or None if not simulated."""
        return self.telemetry.produce(msg_id, now_s)

    # ----------------------------------------------------------------- step
    def step(self, now_s: float, dt_s: float) -> None:
        """Advance physics and autopilot by ``dt_s`` [s], then send what is due."""
        f = self.faults
        # The estimate's error runs on with the physics, through a reboot too (it is the GPS's).
        self.body.estimate_error_ned_m = f.advance_estimate_error(now_s, dt_s)
        self.telemetry.accuracy_m = f.reported_accuracy_m(now_s) or self.spec.accuracy_m
        if self.offline_until_s is not None:
            if now_s < self.offline_until_s:
                self.body.step(dt_s, None, armed=False)
                return
            self._boot(now_s)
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
        self.body.gains = ap.gains()
        self.body.airframe = ap.airframe()
        self.body.step(dt_s, sp, ap.armed)
        if ap.armed:
            self.telemetry.drain_battery(dt_s)
        self._send_all(ap.outbox, now_s)
        ap.outbox.clear()
        self._send_all(self.mission.tick(now_s), now_s)
        self.radio.expire_peers(now_s)
        self._send_all(self.telemetry.due(now_s), now_s)
        self.radio.flush(now_s)
