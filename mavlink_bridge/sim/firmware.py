"""The simulated firmwares' modes: numbers and roles from the autopilot profiles, behaviour from the simulator.

Every fact a ground station sees on the wire (mode numbers and names, which
mode holds, lands, returns, flies missions or follows setpoints, where
arming is refused, the parameter encoding, the estimator report) is read
from :mod:`mavlink_bridge.autopilots`; this module only adds what the
simulator needs to fly a mode: its :class:`Behaviour`, and whether it needs
a position estimate. What each firmware *does* lives in its personality
(:mod:`mavlink_bridge.sim.px4`, :mod:`mavlink_bridge.sim.arducopter`).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

from mavlink_bridge.autopilots import (
    ARDUCOPTER,
    PX4,
    AutopilotProfile,
    NumberedModes,
    px4_custom_mode,
)
from mavlink_bridge.modes import FlightMode, UnsupportedModeError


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
        can_arm: whether arming is accepted in it.
        needs_position: whether it (and arming in it) needs a valid position estimate.
    """

    name: str
    custom_mode: int
    behaviour: Behaviour
    can_arm: bool = True
    needs_position: bool = True


def custom_mode_of(profile: AutopilotProfile, name: str) -> int:
    """HEARTBEAT ``custom_mode`` of the mode the profile calls ``name`` (KeyError naming it otherwise)."""
    table = profile.modes
    if isinstance(table, NumberedModes):
        candidates = list(table.names)
    else:
        candidates = [px4_custom_mode(main) for main in table.main_names if main != table.auto_main]
        candidates += [px4_custom_mode(table.auto_main, sub) for sub in table.auto_sub_names]
    numbers = [c for c in candidates if table.name(c) == name]
    if len(numbers) != 1:
        raise KeyError(f"{profile.name} has no mode {name!r}")
    return numbers[0]


@dataclass(frozen=True)
class FirmwareFacts:
    """The modes of one simulated firmware, with the profile they come from.

    Attributes:
        profile: the firmware's facts.
        modes: every mode the simulator flies.
        roles: the mode that plays each role.
    """

    profile: AutopilotProfile
    modes: tuple[Mode, ...]
    roles: Mapping[Role, Mode]

    def mode(self, name: str) -> Mode:
        """The mode called ``name`` (KeyError naming it otherwise)."""
        found = [m for m in self.modes if m.name == name]
        if not found:
            raise KeyError(f"{self.profile.name} has no mode {name!r}")
        return found[0]

    @property
    def mission_start_seq(self) -> int:
        """The first mission item AUTO flies (ArduPilot: 1, item 0 is home)."""
        return 1 if self.profile.mission.home_is_item0 else 0

    def role(self, role: Role) -> Mode:
        """The mode that plays ``role``."""
        return self.roles[role]

    def mode_by_custom(self, custom_mode: int) -> Mode | None:
        """The mode whose HEARTBEAT ``custom_mode`` this is, if any."""
        for m in self.modes:
            if m.custom_mode == custom_mode:
                return m
        return None


_ROLE_MODES = {Role.HOLD: FlightMode.HOLD, Role.LAND: FlightMode.LAND, Role.RTL: FlightMode.RTL,
               Role.MISSION: FlightMode.MISSION, Role.OFFBOARD: FlightMode.OFFBOARD}


def firmware_facts(
    profile: AutopilotProfile, behaviours: Mapping[str, Behaviour], position_free: frozenset[str],
    boot_mode: str | None = None,
) -> FirmwareFacts:
    """The simulator's modes of ``profile``.

    Args:
        profile: numbers, names, roles and no-arm modes come from here.
        behaviours: the modes the simulator flies, by the profile's names, and how.
        position_free: the ones that (and arming in them) need no position estimate.
        boot_mode: the mode after boot when the profile names none (ArduCopter STABILIZE).
    """
    no_arm = {profile.mode_request(m).name for m in profile.no_arm_modes}
    modes = tuple(Mode(name, custom_mode_of(profile, name), b, can_arm=name not in no_arm,
                       needs_position=name not in position_free) for name, b in behaviours.items())
    by_name = {m.name: m for m in modes}
    names = {role: profile.mode_request(flight_mode).name for role, flight_mode in _ROLE_MODES.items()}
    try:
        names[Role.TAKEOFF] = profile.mode_request(FlightMode.TAKEOFF).name
    except UnsupportedModeError:  # ArduCopter takes off in the mode it arms in (GUIDED)
        names[Role.TAKEOFF] = profile.mode_request(profile.takeoff.arm_mode).name
    names[Role.BOOT] = profile.mode_request(profile.boot_mode).name if profile.boot_mode else str(boot_mode)
    return FirmwareFacts(profile, modes, {role: by_name[name] for role, name in names.items()})


_B = Behaviour

PX4_FACTS = firmware_facts(PX4, {
    "MANUAL": _B.HOLD, "ALTCTL": _B.HOLD, "POSCTL": _B.HOLD, "AUTO.READY": _B.HOLD,
    "AUTO.TAKEOFF": _B.TAKEOFF, "AUTO.LOITER": _B.HOLD, "AUTO.MISSION": _B.MISSION, "AUTO.RTL": _B.RTL,
    "AUTO.LAND": _B.LAND, "ACRO": _B.HOLD, "OFFBOARD": _B.OFFBOARD, "STABILIZED": _B.HOLD,
}, position_free=frozenset({"MANUAL", "ALTCTL", "ACRO", "STABILIZED"}))
"""PX4 multicopter modes; the manual ones hold here (no RC)."""

ARDUCOPTER_FACTS = firmware_facts(ARDUCOPTER, {
    "STABILIZE": _B.PILOT, "ACRO": _B.PILOT, "ALT_HOLD": _B.PILOT, "AUTO": _B.MISSION, "GUIDED": _B.OFFBOARD,
    "LOITER": _B.PILOT, "RTL": _B.RTL, "LAND": _B.LAND, "POSHOLD": _B.PILOT, "BRAKE": _B.HOLD,
}, position_free=frozenset({"STABILIZE", "ACRO", "ALT_HOLD", "LOITER", "POSHOLD", "LAND"}), boot_mode="STABILIZE")
"""ArduCopter modes; the pilot modes take the climb rate from the throttle stick."""
