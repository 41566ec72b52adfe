"""Flight modes: HEARTBEAT ``custom_mode`` decoding and the numbers to request a mode.

PX4 packs its mode as ``custom_mode = (main << 16) | (sub << 24)`` (sub modes
only for AUTO); ArduCopter uses a plain mode number. The generic
:class:`FlightMode` names what the ground station wants; :func:`mode_request`
turns it into the autopilot's (main, sub) or mode number.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from planning.scenario import Autopilot

PX4_MAIN_MODES: dict[int, str] = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
}
PX4_AUTO_SUB_MODES: dict[int, str] = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
}
ARDUCOPTER_MODES: dict[int, str] = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode for a (main, sub) pair."""
    return (main << 16) | (sub << 24)


def decode_mode(autopilot: Autopilot, custom_mode: int) -> str:
    """Human-readable mode name from HEARTBEAT ``custom_mode``.

    PX4 names are ``MAIN`` or ``AUTO.SUB`` (``OFFBOARD``, ``AUTO.LOITER``);
    unknown numbers come back as ``UNKNOWN(...)`` rather than failing.
    """
    if autopilot is Autopilot.PX4:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main)
        if name is None:
            return f"UNKNOWN({main}.{sub})"
        if main == 4:
            return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, f'UNKNOWN({sub})')}"
        return name
    return ARDUCOPTER_MODES.get(custom_mode, f"UNKNOWN({custom_mode})")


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


_PX4: dict[FlightMode, tuple[int, int]] = {
    FlightMode.OFFBOARD: (6, 0),
    FlightMode.HOLD: (4, 3),
    FlightMode.LAND: (4, 6),
    FlightMode.RTL: (4, 5),
    FlightMode.MISSION: (4, 4),
    FlightMode.TAKEOFF: (4, 2),
    FlightMode.POSCTL: (3, 0),
}
_ARDUCOPTER: dict[FlightMode, int] = {
    FlightMode.OFFBOARD: 4,
    FlightMode.HOLD: 17,  # BRAKE, not LOITER (5): see FlightMode
    FlightMode.LAND: 9,
    FlightMode.RTL: 6,
    FlightMode.MISSION: 3,
    FlightMode.POSCTL: 16,
    FlightMode.BRAKE: 17,
}


class UnsupportedModeError(ValueError):
    """The autopilot has no equivalent of the requested mode."""

    def __init__(self, autopilot: Autopilot, mode: FlightMode) -> None:
        super().__init__(f"{autopilot.value} has no {mode.value!r} mode")
        self.autopilot = autopilot
        self.mode = mode


def mode_request(autopilot: Autopilot, mode: FlightMode) -> ModeRequest:
    """The DO_SET_MODE numbers for ``mode`` on ``autopilot`` (UnsupportedModeError otherwise)."""
    if autopilot is Autopilot.PX4:
        if mode not in _PX4:
            raise UnsupportedModeError(autopilot, mode)
        main, sub = _PX4[mode]
        return ModeRequest(main, sub, decode_mode(autopilot, px4_custom_mode(main, sub)))
    if mode not in _ARDUCOPTER:
        raise UnsupportedModeError(autopilot, mode)
    num = _ARDUCOPTER[mode]
    return ModeRequest(num, 0, ARDUCOPTER_MODES[num])
