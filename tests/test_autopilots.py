"""Each firmware's profile against pymavlink's own tables and the firmware's encoding.

The profiles (mavlink_bridge/autopilots.py) hold every PX4-vs-ArduCopter fact
the link, the mission encoder and the simulator read; a wrong number here
would make every one of them wrong the same way, so each fact is checked
against an independent source: pymavlink's ``mavutil`` mode tables (imported
here only: it selects a global dialect on import), the MAVLink enums, and
the values MAVSDK was seen sending (MAVLINK_NOTES.md).
"""

from __future__ import annotations

import math
import os

import pytest
from pymavlink.dialects.v20 import ardupilotmega, common

from fleet_types import Autopilot
from mavlink_bridge.autopilots import (
    ARDUCOPTER,
    PROFILES,
    PX4,
    AltitudeReference,
    ParamEncoding,
    Px4Modes,
    autopilot_from_heartbeat,
    decode_mode,
    mode_request,
    profile_for,
    px4_custom_mode,
)
from mavlink_bridge.dialects import Dialect
from mavlink_bridge.modes import FlightMode, UnsupportedModeError


@pytest.fixture(scope="module")
def mavutil():  # type: ignore[no-untyped-def]
    had = "MAVLINK_DIALECT" in os.environ
    from pymavlink import mavutil as mu

    if not had:
        os.environ.pop("MAVLINK_DIALECT", None)
    return mu


def test_every_firmware_has_one_profile() -> None:
    assert set(PROFILES) == set(Autopilot)
    for ap, profile in PROFILES.items():
        assert profile.autopilot is ap and profile_for(ap) is profile


def test_heartbeat_autopilot_numbers_are_mavlinks() -> None:
    assert PX4.mav_autopilot == common.MAV_AUTOPILOT_PX4 == 12
    assert ARDUCOPTER.mav_autopilot == common.MAV_AUTOPILOT_ARDUPILOTMEGA == 3
    assert autopilot_from_heartbeat(12) is Autopilot.PX4
    assert autopilot_from_heartbeat(3) is Autopilot.ARDUPILOT
    assert autopilot_from_heartbeat(common.MAV_AUTOPILOT_INVALID) is None  # a GCS
    assert autopilot_from_heartbeat(common.MAV_AUTOPILOT_GENERIC) is None


#: What each of our modes means on each firmware, by the firmware's own mode name (mavutil's).
ARDUCOPTER_MEANING = {FlightMode.OFFBOARD: "GUIDED", FlightMode.HOLD: "BRAKE", FlightMode.LAND: "LAND",
                      FlightMode.RTL: "RTL", FlightMode.MISSION: "AUTO", FlightMode.POSCTL: "POSHOLD",
                      FlightMode.BRAKE: "BRAKE"}
PX4_MEANING = {FlightMode.OFFBOARD: "OFFBOARD", FlightMode.HOLD: "LOITER", FlightMode.LAND: "LAND",
               FlightMode.RTL: "RTL", FlightMode.MISSION: "MISSION", FlightMode.TAKEOFF: "TAKEOFF",
               FlightMode.POSCTL: "POSCTL"}


def test_arducopter_modes_match_mavutil(mavutil) -> None:  # type: ignore[no-untyped-def]
    acm = mavutil.mode_mapping_acm
    for number, name in ARDUCOPTER.modes.names.items():  # type: ignore[union-attr]
        assert acm[number] == name, number
    by_name = {name: number for number, name in acm.items()}
    for mode in FlightMode:
        if mode not in ARDUCOPTER_MEANING:
            with pytest.raises(UnsupportedModeError):
                ARDUCOPTER.mode_request(mode)
            continue
        req = ARDUCOPTER.mode_request(mode)
        assert (req.custom_mode, req.custom_sub_mode, req.name) == (
            by_name[ARDUCOPTER_MEANING[mode]], 0, ARDUCOPTER_MEANING[mode]), mode
    assert ARDUCOPTER.mode_request(FlightMode.OFFBOARD).name == "GUIDED"
    assert ARDUCOPTER.mode_request(FlightMode.LAND).custom_mode == 9
    assert ARDUCOPTER.mode_request(FlightMode.RTL).custom_mode == 6
    assert ARDUCOPTER.mode_request(FlightMode.MISSION).name == "AUTO"


def test_px4_modes_match_mavutil_encoding(mavutil) -> None:  # type: ignore[no-untyped-def]
    # mavutil.px4_map: name -> (base_mode, main, sub); interpret_px4_mode decodes custom_mode.
    for mode in FlightMode:
        if mode not in PX4_MEANING:
            with pytest.raises(UnsupportedModeError):
                PX4.mode_request(mode)
            continue
        req = PX4.mode_request(mode)
        _, main, sub = mavutil.px4_map[PX4_MEANING[mode]]
        assert (req.custom_mode, req.custom_sub_mode) == (main, sub), mode
        custom = px4_custom_mode(main, sub)
        assert mavutil.interpret_px4_mode(mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom) == PX4_MEANING[mode]
        assert PX4.mode_name(custom) == req.name
    assert px4_custom_mode(mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD) == 393216
    assert px4_custom_mode(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER) == 50593792
    assert decode_mode(Autopilot.PX4, 393216) == "OFFBOARD"
    assert decode_mode(Autopilot.PX4, 50593792) == "AUTO.LOITER"
    assert decode_mode(Autopilot.PX4, px4_custom_mode(99)).startswith("UNKNOWN")


def test_hold_modes_hold_without_a_pilot() -> None:
    # ArduCopter's LOITER sinks with no RC throttle: hold is BRAKE. PX4: AUTO.LOITER.
    assert ARDUCOPTER.hold_mode.name == "BRAKE" and ARDUCOPTER.hold_mode.custom_mode == ardupilotmega.COPTER_MODE_BRAKE
    assert PX4.hold_mode.name == "AUTO.LOITER"
    assert PX4.offboard_mode.name == "OFFBOARD" and ARDUCOPTER.offboard_mode.name == "GUIDED"


def test_modes_a_firmware_lacks_are_refused_by_name() -> None:
    with pytest.raises(UnsupportedModeError, match="px4 has no 'brake'"):
        mode_request(Autopilot.PX4, FlightMode.BRAKE)
    with pytest.raises(UnsupportedModeError, match="ardupilot has no 'takeoff'"):
        mode_request(Autopilot.ARDUPILOT, FlightMode.TAKEOFF)


def test_takeoff_procedures() -> None:
    # ArduCopter: GUIDED, arm, NAV_TAKEOFF (param7 above home), no targets until up.
    assert ARDUCOPTER.takeoff.nav_takeoff and not ARDUCOPTER.takeoff.targets_during_climb
    assert ARDUCOPTER.takeoff.altitude_reference is AltitudeReference.HOME
    # PX4: OFFBOARD with setpoints streaming; NAV_TAKEOFF param7 would be AMSL.
    assert not PX4.takeoff.nav_takeoff and PX4.takeoff.targets_during_climb
    assert PX4.takeoff.altitude_reference is AltitudeReference.AMSL
    assert math.isnan(PX4.unused_command_param) and ARDUCOPTER.unused_command_param == 0.0


def test_boot_climb_and_no_arm_modes_are_modes_the_firmware_has() -> None:
    for profile in PROFILES.values():
        modes = profile.modes
        if isinstance(modes, Px4Modes):
            known = {n for k, n in modes.main_names.items() if k != modes.auto_main}
            known |= {f"AUTO.{n}" for n in modes.auto_sub_names.values()}
        else:
            known = set(modes.names.values())
        assert profile.takeoff.climb_mode_name in known
        assert {profile.mode_request(m).name for m in profile.no_arm_modes} <= known
    assert PX4.boot_mode is FlightMode.HOLD and ARDUCOPTER.boot_mode is None  # ArduCopter boots in STABILIZE
    assert {ARDUCOPTER.mode_request(m).name for m in ARDUCOPTER.no_arm_modes} == {"AUTO", "RTL", "LAND", "BRAKE"}
    assert {PX4.mode_request(m).name for m in PX4.no_arm_modes} == {"AUTO.LAND", "AUTO.RTL"}
    assert PX4.takeoff.climb_mode_name == PX4.mode_request(FlightMode.TAKEOFF).name
    assert ARDUCOPTER.takeoff.climb_mode_name == ARDUCOPTER.offboard_mode.name


def test_mission_conventions() -> None:
    assert ARDUCOPTER.mission.home_is_item0 and not PX4.mission.home_is_item0
    assert ARDUCOPTER.mission.legacy_mission_request and not PX4.mission.legacy_mission_request
    assert ARDUCOPTER.mission.altitude_resolution_m == 0.01 and PX4.mission.altitude_resolution_m == 0.0
    assert PX4.mission.atomic_upload and not ARDUCOPTER.mission.atomic_upload
    assert (common.MAV_CMD_NAV_LAND, 4) in ARDUCOPTER.mission.ignored_params
    assert ARDUCOPTER.mission.hold_resolution_s == 1.0


def test_dialects_params_estimators_failsafes() -> None:
    assert PX4.dialect is Dialect.COMMON and ARDUCOPTER.dialect is Dialect.ARDUPILOTMEGA
    assert PX4.param_encoding is ParamEncoding.BYTEWISE and ARDUCOPTER.param_encoding is ParamEncoding.C_CAST
    assert ARDUCOPTER.estimator_message_id == ardupilotmega.MAVLINK_MSG_ID_EKF_STATUS_REPORT == 193
    assert PX4.estimator_message_id == common.MAVLINK_MSG_ID_ESTIMATOR_STATUS == 230
    assert PX4.failsafe.setpoint_timeout_param == "COM_OF_LOSS_T"
    assert PX4.failsafe.mission_flies_alone(0) and not PX4.failsafe.mission_flies_alone(2)
    fs = ARDUCOPTER.failsafe
    assert (fs.gcs_loss_param, fs.gcs_loss_options_param) == ("FS_GCS_ENABLE", "FS_OPTIONS")
    assert fs.mission_flies_alone(1, 2) and not fs.mission_flies_alone(1, 1) and fs.mission_flies_alone(0, 0)
