"""COMMAND_LONG / COMMAND_INT on a simulated vehicle: every command gets exactly one COMMAND_ACK.

A bad parameter (NaN, a param1 of ARM_DISARM other than 0 or 1, a value that
is no integer where one is needed) is DENIED, never unanswered; a command
the vehicle does not know is UNSUPPORTED. Answered: 400 arm/disarm, 176 set
mode, 22 take-off, 21 land, 20 RTL, 300 mission start, 178 change speed, 224
set mission current, 511 SET_MESSAGE_INTERVAL, 512 REQUEST_MESSAGE, 520
autopilot capabilities, 410 home position, 246 reboot.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.sim.autopilot import FORCE_ARM_MAGIC, AutopilotLogic
from mavlink_bridge.sim.mission import MissionServer
from mavlink_bridge.sim.telemetry import Telemetry

# pymavlink messages carry their fields as dynamic attributes.
Message: TypeAlias = Any
Params: TypeAlias = tuple[float, float, float, float, float, float, float]

_GLOBAL_FRAMES = (
    mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
)


def command_params(msg: Message) -> Params:
    """The seven parameters of a COMMAND_LONG, or of a COMMAND_INT (x/y as degrees in global frames)."""
    if msg.get_type() == "COMMAND_INT":
        scale = 1e-7 if msg.frame in _GLOBAL_FRAMES else 1.0
        return (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * scale, msg.y * scale, msg.z)
    return (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)


Handler: TypeAlias = Callable[[Params, float, list[Message]], int]


class Commands:
    """Runs one vehicle's commands.

    Args:
        autopilot: what flies.
        mission: the mission store (DO_SET_MISSION_CURRENT).
        telemetry: its reports (intervals, requested messages).
    """

    def __init__(self, autopilot: AutopilotLogic, mission: MissionServer, telemetry: Telemetry) -> None:
        self.autopilot = autopilot
        self.mission = mission
        self.telemetry = telemetry
        ap = autopilot
        self._handlers: dict[int, Handler] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._arm,
            mavlink.MAV_CMD_DO_SET_MODE: self._set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: lambda p, now_s, after: ap.takeoff(p[6], now_s),
            mavlink.MAV_CMD_NAV_LAND: lambda p, now_s, after: ap.land(now_s),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p, now_s, after: ap.rtl(now_s),
            mavlink.MAV_CMD_MISSION_START: lambda p, now_s, after: ap.start_mission(now_s),
            mavlink.MAV_CMD_DO_CHANGE_SPEED: lambda p, now_s, after: ap.change_speed(p[1]),
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self._set_mission_current,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: lambda p, now_s, after: telemetry.set_interval(int(p[0]), p[1], now_s),
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._capabilities,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._home_position,
            mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: self._reboot,
        }

    def run(self, cmd: int, p: Params, now_s: float, after: list[Message]) -> int:
        """MAV_RESULT_* of command ``cmd``; messages to send after the ACK are appended to ``after``."""
        handler = self._handlers.get(cmd)
        if handler is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        try:
            return handler(p, now_s, after)
        except (ValueError, OverflowError):  # e.g. int(NaN): a bad parameter is refused, never unanswered
            after.clear()
            return mavlink.MAV_RESULT_DENIED

    def _arm(self, p: Params, now_s: float, after: list[Message]) -> int:
        if p[0] not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED
        force = int(p[1]) == FORCE_ARM_MAGIC if math.isfinite(p[1]) else False
        return self.autopilot.arm(p[0] == 1, force, now_s)

    def _set_mode(self, p: Params, now_s: float, after: list[Message]) -> int:
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return mavlink.MAV_RESULT_DENIED
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        mode = self.autopilot.mode_from_set_mode(p[1], p[2])
        if mode is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return self.autopilot.set_mode(mode, now_s)

    def _set_mission_current(self, p: Params, now_s: float, after: list[Message]) -> int:
        return mavlink.MAV_RESULT_ACCEPTED if self.mission.set_current(int(p[0])) else mavlink.MAV_RESULT_DENIED

    def _request_message(self, p: Params, now_s: float, after: list[Message]) -> int:
        m = self.telemetry.produce(int(p[0]), now_s) if math.isfinite(p[0]) else None
        if m is None:
            return mavlink.MAV_RESULT_DENIED
        after.append(m)
        return mavlink.MAV_RESULT_ACCEPTED

    def _capabilities(self, p: Params, now_s: float, after: list[Message]) -> int:
        after.append(self.telemetry.autopilot_version())
        return mavlink.MAV_RESULT_ACCEPTED

    def _home_position(self, p: Params, now_s: float, after: list[Message]) -> int:
        if not self.autopilot.estimate_valid(now_s):
            return mavlink.MAV_RESULT_DENIED  # no home before the estimate
        after.append(self.telemetry.home_position(now_s))
        return mavlink.MAV_RESULT_ACCEPTED

    def _reboot(self, p: Params, now_s: float, after: list[Message]) -> int:
        """Accepted on the ground with param1 1; the node reboots once the ACK is out."""
        if int(p[0]) != 1 or self.autopilot.armed:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED
