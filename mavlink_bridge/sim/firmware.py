"""Firmware facts of the simulated autopilots: which firmware, its modes and their roles.

Facts only (numbers and names a ground station sees on the wire); what each
firmware *does* lives in its personality (:mod:`mavlink_bridge.sim.px4`,
:mod:`mavlink_bridge.sim.arducopter`). PX4 packs a mode as
``custom_mode = (main << 16) | (sub << 24)``; ArduCopter uses the plain mode
number (``mavutil.mode_mapping_acm``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.sim.params import ParamEncoding


class Firmware(enum.Enum):
    """Which autopilot a simulated vehicle runs (the value is what ``gcs sim`` prints)."""

    PX4 = "px4"
    ARDUCOPTER = "ardupilot"


class Behaviour(enum.Enum):
    """What the vehicle does in a mode."""

    HOLD = "hold"
    PILOT = "pilot"
    """Pilot-controlled altitude with no RC: the throttle stick is low, it descends."""
    TAKEOFF = "takeoff"
    LAND = "land"
    RTL = "rtl"
    OFFBOARD = "offboard"
    MISSION = "mission"


class Role(enum.Enum):
    """The part a mode plays for the autopilot logic (a firmware has one mode per role)."""

    BOOT = "boot"
    HOLD = "hold"
    TAKEOFF = "takeoff"
    LAND = "land"
    RTL = "rtl"
    MISSION = "mission"
    OFFBOARD = "offboard"


@dataclass(frozen=True)
class Mode:
    """One flight mode.

    Attributes:
        name: the firmware's name (``AUTO.LOITER``, ``GUIDED``).
        custom_mode: HEARTBEAT ``custom_mode``.
        behaviour: what the vehicle does in it.
        roles: the roles it plays.
        can_arm: whether arming is accepted in it.
        needs_position: whether it (and arming in it) needs a valid position estimate.
    """

    name: str
    custom_mode: int
    behaviour: Behaviour
    roles: frozenset[Role] = frozenset()
    can_arm: bool = True
    needs_position: bool = True


@dataclass(frozen=True)
class FirmwareFacts:
    """The modes and wire identity of one firmware.

    Attributes:
        firmware: which one.
        mav_autopilot: HEARTBEAT ``autopilot`` (MAV_AUTOPILOT_*).
        modes: every mode it knows, each role played by exactly one.
        encoding: how integer parameters travel in PARAM_VALUE.
    """

    firmware: Firmware
    mav_autopilot: int
    modes: tuple[Mode, ...]
    encoding: ParamEncoding

    def __post_init__(self) -> None:
        for role in Role:
            if sum(role in m.roles for m in self.modes) != 1:
                raise ValueError(f"{self.firmware.value}: exactly one mode must play {role.value}")

    def mode(self, name: str) -> Mode:
        """The mode called ``name`` (KeyError naming it otherwise)."""
        for m in self.modes:
            if m.name == name:
                return m
        raise KeyError(f"{self.firmware.value} has no mode {name!r}")

    def role(self, role: Role) -> Mode:
        """The mode that plays ``role``."""
        return next(m for m in self.modes if role in m.roles)

    def mode_by_custom(self, custom_mode: int) -> Mode | None:
        """The mode whose HEARTBEAT ``custom_mode`` this is, if any."""
        for m in self.modes:
            if m.custom_mode == custom_mode:
                return m
        return None


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT ``custom_mode`` of a (main, sub) mode pair."""
    return (main << 16) | (sub << 24)


_R = Role
_B = Behaviour

PX4_FACTS = FirmwareFacts(Firmware.PX4, mavlink.MAV_AUTOPILOT_PX4, (
    Mode("MANUAL", px4_custom_mode(1), _B.HOLD, needs_position=False),
    Mode("ALTCTL", px4_custom_mode(2), _B.HOLD, needs_position=False),
    Mode("POSCTL", px4_custom_mode(3), _B.HOLD),
    Mode("AUTO.READY", px4_custom_mode(4, 1), _B.HOLD),
    Mode("AUTO.TAKEOFF", px4_custom_mode(4, 2), _B.TAKEOFF, frozenset({_R.TAKEOFF})),
    Mode("AUTO.LOITER", px4_custom_mode(4, 3), _B.HOLD, frozenset({_R.BOOT, _R.HOLD})),
    Mode("AUTO.MISSION", px4_custom_mode(4, 4), _B.MISSION, frozenset({_R.MISSION})),
    Mode("AUTO.RTL", px4_custom_mode(4, 5), _B.RTL, frozenset({_R.RTL}), can_arm=False),
    Mode("AUTO.LAND", px4_custom_mode(4, 6), _B.LAND, frozenset({_R.LAND}), can_arm=False),
    Mode("ACRO", px4_custom_mode(5), _B.HOLD, needs_position=False),
    Mode("OFFBOARD", px4_custom_mode(6), _B.OFFBOARD, frozenset({_R.OFFBOARD})),
    Mode("STABILIZED", px4_custom_mode(7), _B.HOLD, needs_position=False),
), ParamEncoding.BYTEWISE)
"""PX4 multicopter modes (``px4_custom_mode.h``)."""

ARDUCOPTER_FACTS = FirmwareFacts(Firmware.ARDUCOPTER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, (
    Mode("STABILIZE", 0, _B.PILOT, frozenset({_R.BOOT}), needs_position=False),
    Mode("ACRO", 1, _B.PILOT, needs_position=False),
    Mode("ALT_HOLD", 2, _B.PILOT, needs_position=False),
    Mode("AUTO", 3, _B.MISSION, frozenset({_R.MISSION}), can_arm=False),
    Mode("GUIDED", 4, _B.OFFBOARD, frozenset({_R.TAKEOFF, _R.OFFBOARD})),
    Mode("LOITER", 5, _B.PILOT, needs_position=False),
    Mode("RTL", 6, _B.RTL, frozenset({_R.RTL}), can_arm=False),
    Mode("LAND", 9, _B.LAND, frozenset({_R.LAND}), can_arm=False, needs_position=False),
    Mode("POSHOLD", 16, _B.PILOT, needs_position=False),
    Mode("BRAKE", 17, _B.HOLD, frozenset({_R.HOLD}), can_arm=False),
), ParamEncoding.C_CAST)
"""ArduCopter modes (``ArduCopter/mode.h``); the pilot modes take the climb rate from the throttle stick."""
