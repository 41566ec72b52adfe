"""The action service: arm, disarm, modes, take-off, land, return -- the firmware's way, from its profile.

Every firmware difference comes from the vehicle's
:class:`~mavlink_bridge.autopilots.AutopilotProfile` (known from its first
HEARTBEAT): mode numbers, the take-off altitude reference, what unused
command parameters are sent as.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.autopilots import AltitudeReference, AutopilotProfile, profile_for
from mavlink_bridge.clock import Clock
from mavlink_bridge.commands import CommandResult, CommandSender, CommandStatus
from mavlink_bridge.connection import LinkError
from mavlink_bridge.modes import FlightMode
from mavlink_bridge.telemetry import HeartbeatStatus, LandedState, TelemetrySnapshot

log = logging.getLogger("mavlink_bridge.link")

#: param2 of ARM_DISARM that forces arming/disarming (skips pre-arm checks).
FORCE_ARM_MAGIC = 21196.0


class ActionService:
    """Arm, modes, take-off, land and return for one vehicle.

    Args:
        commands: the link's command sender.
        telemetry: ``() -> TelemetrySnapshot`` (now).
        clock: the injected clock (waits).
        is_closed: whether the link closed.
        name: the vehicle, for messages.
    """

    def __init__(self, commands: CommandSender, telemetry: Callable[[], TelemetrySnapshot], clock: Clock,
                 is_closed: Callable[[], bool], name: str) -> None:
        self._commands = commands
        self._telemetry = telemetry
        self._clock = clock
        self._is_closed = is_closed
        self.name = name

    def known_profile(self) -> AutopilotProfile | None:
        """The vehicle's firmware profile, None before its first HEARTBEAT."""
        st = self._telemetry().status
        return None if st is None else profile_for(st.value.autopilot)

    def _profile(self, doing: str) -> AutopilotProfile:
        profile = self.known_profile()
        if profile is None:
            raise LinkError(f"{self.name}: cannot {doing} before the first HEARTBEAT")
        return profile

    def arm(self, *, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1."""
        return self._commands.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                                           (1.0, FORCE_ARM_MAGIC if force else 0.0))

    def disarm(self, *, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 0 (force: even in the air)."""
        return self._commands.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                                           (0.0, FORCE_ARM_MAGIC if force else 0.0))

    def set_mode(self, mode: FlightMode) -> CommandResult:
        """MAV_CMD_DO_SET_MODE with the custom-mode flag (+ armed flag when armed, like MAVSDK).

        param2/param3 are the profile's numbers (PX4 main/sub, ArduCopter the
        mode number). Raises UnsupportedModeError if the autopilot has no such
        mode, LinkError before the first heartbeat.
        """
        req = self._profile("set a mode").mode_request(mode)
        st = self._telemetry().status
        armed = st is not None and st.value.armed
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return self._commands.command_long(mavlink2.MAV_CMD_DO_SET_MODE,
                                           (float(base), float(req.custom_mode), float(req.custom_sub_mode)))

    def wait_for_mode(self, mode: FlightMode, timeout_s: float) -> bool:
        """Wait until HEARTBEAT reports ``mode`` (the ack only says the vehicle agreed to switch)."""
        profile = self.known_profile()
        if profile is None:
            raise LinkError(f"{self.name}: no HEARTBEAT yet")
        wanted = profile.mode_request(mode).name
        return self.wait_status(lambda st: st.mode_name == wanted, timeout_s)

    def wait_status(self, pred: Callable[[HeartbeatStatus], bool], timeout_s: float) -> bool:
        """Wait until the latest HEARTBEAT satisfies ``pred`` (False after ``timeout_s`` [clock s])."""
        deadline = self._clock.now() + timeout_s
        while True:
            st = self._telemetry().status
            if st is not None and pred(st.value):
                return True
            if self._clock.now() >= deadline or self._is_closed():
                return False
            time.sleep(0.005)

    def takeoff(self, altitude_m: float) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home.

        param7 per the profile's take-off altitude reference: above home
        (ArduCopter; arm in GUIDED first) or AMSL (PX4: home AMSL from
        GLOBAL_POSITION_INT + altitude, NaN = MIS_TAKEOFF_ALT without a global
        position). A refusal after a retry is checked against the telemetry
        (:meth:`_believe_takeoff_refusal`).
        """
        profile = self._profile("take off")
        u = profile.unused_command_param
        alt = altitude_m
        if profile.takeoff.altitude_reference is AltitudeReference.AMSL:
            gp = self._telemetry().global_position
            alt = math.nan if gp is None else gp.value.alt_msl_m - gp.value.rel_alt_m + altitude_m
        res = self._commands.command_long(mavlink2.MAV_CMD_NAV_TAKEOFF, (u, 0.0, 0.0, u, u, u, alt))
        if res.ok or res.attempts < 2:
            return res
        return self._believe_takeoff_refusal(res)

    def _believe_takeoff_refusal(self, res: CommandResult, wait_s: float = 1.5) -> CommandResult:
        """A take-off refused *after a retry*, checked against the telemetry.

        NAV_TAKEOFF is not idempotent: ArduCopter refuses a second one once it
        has left the ground, so when the first ACK is lost the retry comes back
        DENIED although the vehicle is climbing. If it is taking off (landed
        state TAKEOFF/IN_AIR, or 0.1 m up) within ``wait_s``, the result is ACCEPTED.
        """
        deadline = self._clock.now() + wait_s
        while self._clock.now() < deadline:
            snap = self._telemetry()
            ls = snap.landed_state.value if snap.landed_state is not None else None
            lp = snap.local_position
            if ls in (LandedState.TAKEOFF, LandedState.IN_AIR) or (lp is not None and lp.value.pos_ned_m[2] < -0.1):
                log.warning("%s: take-off ACK lost and the retry refused, but the vehicle is climbing", self.name)
                return dataclasses.replace(res, status=CommandStatus.ACCEPTED)
            self._clock.sleep_until(self._clock.now() + 0.05)
        return res

    def land(self) -> CommandResult:
        """MAV_CMD_NAV_LAND here (unused position/yaw params per the profile: PX4 NaN = current)."""
        profile = self.known_profile()
        u = 0.0 if profile is None else profile.unused_command_param
        return self._commands.command_long(mavlink2.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, u, u, u, u))

    def return_to_launch(self) -> CommandResult:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        return self._commands.command_long(mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH)
