"""The simulator's firmware facts are the autopilot profiles' (one home for every PX4-vs-ArduCopter fact)."""

from __future__ import annotations

import pytest

from fleet_types import Autopilot
from mavlink_bridge.autopilots import PROFILES
from mavlink_bridge.modes import FlightMode
from mavlink_bridge.sim.firmware import (
    ARDUCOPTER_FACTS,
    PX4_FACTS,
    Behaviour,
    FirmwareFacts,
    Role,
    firmware_facts,
)
from mavlink_bridge.sim.node import PERSONALITIES

FACTS = {Autopilot.PX4: PX4_FACTS, Autopilot.ARDUPILOT: ARDUCOPTER_FACTS}


def test_every_autopilot_has_a_personality_reading_its_profile() -> None:
    assert set(PERSONALITIES) == set(Autopilot) == set(PROFILES)
    for autopilot, personality in PERSONALITIES.items():
        assert personality.FACTS is FACTS[autopilot] and personality.FACTS.profile is PROFILES[autopilot]


@pytest.mark.parametrize("autopilot", list(Autopilot), ids=lambda a: a.value)
def test_mode_numbers_and_roles_are_the_profiles(autopilot: Autopilot) -> None:
    facts: FirmwareFacts = FACTS[autopilot]
    profile = facts.profile
    for mode in facts.modes:
        assert profile.mode_name(mode.custom_mode) == mode.name  # the profile decodes what the sim reports
    roles = {Role.HOLD: FlightMode.HOLD, Role.LAND: FlightMode.LAND, Role.RTL: FlightMode.RTL,
             Role.MISSION: FlightMode.MISSION, Role.OFFBOARD: FlightMode.OFFBOARD}
    for role, flight_mode in roles.items():
        assert facts.role(role).name == profile.mode_request(flight_mode).name
    no_arm = {profile.mode_request(m).name for m in profile.no_arm_modes}
    assert {m.name for m in facts.modes if not m.can_arm} == no_arm
    assert facts.mission_start_seq == (1 if profile.mission.home_is_item0 else 0)


def test_the_hold_of_each_firmware_holds() -> None:
    # ArduCopter's LOITER sinks with no RC: the hold role must be BRAKE, as the profile says.
    assert ARDUCOPTER_FACTS.role(Role.HOLD).name == "BRAKE" and ARDUCOPTER_FACTS.role(Role.HOLD).behaviour is Behaviour.HOLD
    assert PX4_FACTS.role(Role.HOLD).name == "AUTO.LOITER"


def test_a_mode_the_profile_does_not_know_is_refused_by_name() -> None:
    with pytest.raises(KeyError, match="SPORT_PLUS"):
        firmware_facts(PROFILES[Autopilot.ARDUPILOT], {"SPORT_PLUS": Behaviour.HOLD}, frozenset())
