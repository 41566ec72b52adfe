"""The ground station's flight-mode vocabulary, independent of the firmware.

What each :class:`FlightMode` is on PX4 or ArduCopter (numbers, names, the
HEARTBEAT ``custom_mode`` decoding) is a fact of the firmware and lives in
its profile: :mod:`mavlink_bridge.autopilots` (``profile.mode_request``,
``profile.mode_name``, and the module functions ``mode_request`` /
``decode_mode``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from fleet_types import Autopilot


class FlightMode(enum.Enum):
    """What the ground station asks for, independent of the autopilot.

    OFFBOARD is "follow external setpoints": PX4 OFFBOARD, ArduCopter GUIDED.
    HOLD is PX4 AUTO.LOITER, ArduCopter BRAKE: ArduCopter's LOITER holds
    height by the throttle stick, and with no RC (SITL, a companion-only
    vehicle) the throttle reads low and it descends (seen on real SITL: from
    1.1 m to the ground in 1.2 s). BRAKE holds position and height with no
    pilot input. BRAKE exists on ArduCopter only (what MAVSDK's offboard stop
    asks for); TAKEOFF on PX4 only.
    """

    OFFBOARD = "offboard"
    HOLD = "hold"
    LAND = "land"
    RTL = "rtl"
    MISSION = "mission"
    TAKEOFF = "takeoff"
    POSCTL = "posctl"
    BRAKE = "brake"


@dataclass(frozen=True)
class ModeRequest:
    """The MAV_CMD_DO_SET_MODE parameters for one mode.

    Attributes:
        custom_mode: PX4 main mode or ArduCopter mode number (param2).
        custom_sub_mode: PX4 sub mode (param3), 0 otherwise.
        name: the name the vehicle will report once it is in the mode.
    """

    custom_mode: int
    custom_sub_mode: int
    name: str


class UnsupportedModeError(ValueError):
    """The autopilot has no equivalent of the requested mode."""

    def __init__(self, autopilot: Autopilot, mode: FlightMode) -> None:
        super().__init__(f"{autopilot.value} has no {mode.value!r} mode")
        self.autopilot = autopilot
        self.mode = mode
