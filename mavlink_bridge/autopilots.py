"""One profile per autopilot firmware: every PX4-vs-ArduCopter fact in one place.

The link, the telemetry decoder, the mission encoder and (after the simulator
is converted) the simulator's personalities read these profiles instead of
branching on the firmware. A profile is frozen data plus a mode table; a new
firmware is a new profile, not a new ``if`` in many files.

Sources: ArduCopter mode numbers are pymavlink's ``COPTER_MODE`` enum (the
ardupilotmega dialect); PX4's main/sub modes and their HEARTBEAT packing
``custom_mode = (main << 16) | (sub << 24)`` are PX4's
``px4_custom_mode.h`` (pymavlink carries them only in ``mavutil``, which
selects a global dialect when imported, so they are written out here and
checked against it in ``tests/test_autopilots.py``). The rest is from
/work/shared/MAVLINK_NOTES.md and the firmware sources named per field.

Usage::

    profile = profile_for(Autopilot.ARDUPILOT)
    profile.modes.request(FlightMode.HOLD)      # ModeRequest(17, 0, "BRAKE")
    profile.modes.name(393216)                  # PX4 profile: "OFFBOARD"
    profile.mission.home_is_item0               # True on ArduPilot
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from pymavlink.dialects.v20 import ardupilotmega as _apm
from pymavlink.dialects.v20 import common as _mav

from fleet_types import Autopilot
from mavlink_bridge.dialects import Dialect
from mavlink_bridge.modes import FlightMode, ModeRequest, UnsupportedModeError

# ------------------------------------------------------------------ modes


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode for a (main, sub) pair: ``(main << 16) | (sub << 24)``."""
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Px4Modes:
    """PX4 modes: a main mode and, for AUTO, a sub mode (DO_SET_MODE param2 / param3).

    Attributes:
        main_names: main mode number -> name (``px4_custom_mode.h``).
        auto_sub_names: AUTO sub mode number -> name.
        auto_main: the main mode that has sub modes (AUTO = 4).
        requests: what each :class:`FlightMode` is, as (main, sub).
    """

    main_names: Mapping[int, str]
    auto_sub_names: Mapping[int, str]
    auto_main: int
    requests: Mapping[FlightMode, tuple[int, int]]

    def name(self, custom_mode: int) -> str:
        """``MAIN`` or ``AUTO.SUB`` from HEARTBEAT ``custom_mode``; ``UNKNOWN(...)`` otherwise."""
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        main_name = self.main_names.get(main)
        if main_name is None:
            return f"UNKNOWN({main}.{sub})"
        if main == self.auto_main:
            return f"{main_name}.{self.auto_sub_names.get(sub, f'UNKNOWN({sub})')}"
        return main_name

    def request(self, mode: FlightMode, autopilot: Autopilot = Autopilot.PX4) -> ModeRequest:
        """DO_SET_MODE numbers for ``mode`` (UnsupportedModeError when PX4 has none)."""
        if mode not in self.requests:
            raise UnsupportedModeError(autopilot, mode)
        main, sub = self.requests[mode]
        return ModeRequest(main, sub, self.name(px4_custom_mode(main, sub)))

    def custom_mode(self, mode: FlightMode) -> int:
        """The HEARTBEAT ``custom_mode`` a vehicle in ``mode`` reports."""
        main, sub = self.requests[mode]
        return px4_custom_mode(main, sub)


@dataclass(frozen=True)
class NumberedModes:
    """Modes that are one number (ArduCopter): DO_SET_MODE param2 = HEARTBEAT custom_mode.

    Attributes:
        names: mode number -> name.
        requests: what each :class:`FlightMode` is, as a mode number.
    """

    names: Mapping[int, str]
    requests: Mapping[FlightMode, int]

    def name(self, custom_mode: int) -> str:
        """The mode name, or ``UNKNOWN(n)``."""
        return self.names.get(custom_mode, f"UNKNOWN({custom_mode})")

    def request(self, mode: FlightMode, autopilot: Autopilot = Autopilot.ARDUPILOT) -> ModeRequest:
        """DO_SET_MODE numbers for ``mode`` (UnsupportedModeError when the firmware has none)."""
        if mode not in self.requests:
            raise UnsupportedModeError(autopilot, mode)
        number = self.requests[mode]
        return ModeRequest(number, 0, self.names[number])

    def custom_mode(self, mode: FlightMode) -> int:
        """The HEARTBEAT ``custom_mode`` a vehicle in ``mode`` reports."""
        return self.requests[mode]


ModeTable = Px4Modes | NumberedModes

# ------------------------------------------------------------------ procedures and conventions


class AltitudeReference(enum.Enum):
    """What MAV_CMD_NAV_TAKEOFF's param7 (altitude) is measured from."""

    AMSL = "amsl"
    """Above mean sea level (PX4): home AMSL + the climb; NaN = the firmware's default height."""
    HOME = "home"
    """Above home (ArduCopter)."""


class ParamEncoding(enum.Enum):
    """How an integer parameter travels in PARAM_VALUE's float field."""

    BYTEWISE = "bytewise"
    """The int32's bits reinterpreted as the float (PX4)."""
    C_CAST = "c_cast"
    """The number converted to float (ArduPilot)."""


@dataclass(frozen=True)
class TakeoffProcedure:
    """How the firmware leaves the ground under ground-station control.

    Attributes:
        arm_mode: the mode to switch to before arming (PX4 OFFBOARD with
            setpoints streaming; ArduCopter GUIDED).
        nav_takeoff: a MAV_CMD_NAV_TAKEOFF must follow arming (ArduCopter's
            controllers only do ground handling while landed: a position
            target alone does not lift it).
        targets_during_climb: position targets may be streamed while it
            climbs to the safe height (False: none until it is there).
        altitude_reference: NAV_TAKEOFF param7's reference.
        climb_mode_name: the mode it reports while a NAV_TAKEOFF climbs
            (PX4 switches to AUTO.TAKEOFF; ArduCopter stays in GUIDED).
    """

    arm_mode: FlightMode
    nav_takeoff: bool
    targets_during_climb: bool
    altitude_reference: AltitudeReference
    climb_mode_name: str = ""


@dataclass(frozen=True)
class MissionConventions:
    """How the firmware reads and stores an uploaded mission.

    Attributes:
        home_is_item0: sequence 0 is home, overwritten by the vehicle
            (ArduPilot): the encoder prepends one, a read-back skips it.
        legacy_mission_request: it asks for items with the legacy
            MISSION_REQUEST (ArduPilot 4.x) rather than MISSION_REQUEST_INT
            (answered with MISSION_ITEM_INT all the same).
        altitude_resolution_m: altitudes come back rounded to this [m]
            (ArduPilot stores whole centimetres; 0 = float32 as sent).
        hold_resolution_s: waypoint hold (param1) storage step [s]
            (ArduCopter: whole seconds; 0 = float as sent).
        atomic_upload: a rejected upload keeps the previous mission (PX4);
            ArduPilot writes items as they arrive.
        takeoff_at_position: NAV_TAKEOFF uses its lat/lon and param4 yaw
            (PX4); ArduCopter climbs where it stands and ignores them.
        waypoint_yaw: NAV_WAYPOINT param4 sets the heading (PX4); ArduCopter
            ignores it, so a MAV_CMD_CONDITION_YAW precedes a turn.
        acceptance_radius_param: NAV_WAYPOINT param2 is the acceptance
            radius (PX4; ArduCopter uses WPNAV_RADIUS and drops params 2-4).
        land_yaw_param: NAV_LAND param4 is the final yaw (PX4).
        ignored_params: (MAV_CMD, param index 1-4) pairs it does not store
            and returns with its own value (ArduCopter: NAV_LAND param4 = 1).
        start_arm_mode: the mode to arm in before an uploaded mission starts
            (PX4 HOLD: AUTO.LOITER; ArduCopter GUIDED: it refuses to arm in AUTO).
        start_mode_after_arming: the mode to switch to once armed (ArduCopter
            AUTO); None when MISSION_START alone starts it (PX4).
    """

    home_is_item0: bool
    legacy_mission_request: bool
    altitude_resolution_m: float
    hold_resolution_s: float
    atomic_upload: bool
    takeoff_at_position: bool
    waypoint_yaw: bool
    acceptance_radius_param: bool
    land_yaw_param: bool
    ignored_params: frozenset[tuple[int, int]] = frozenset()
    start_arm_mode: FlightMode = FlightMode.HOLD
    start_mode_after_arming: FlightMode | None = None


@dataclass(frozen=True)
class FailsafeParameters:
    """The parameters behind the firmware's link-loss failsafes.

    Attributes:
        setpoint_timeout_param: how long streamed targets stay valid
            (PX4 COM_OF_LOSS_T, default 1 s; ArduCopter GUID_TIMEOUT, ~3 s).
        setpoint_loss_action_param: what it does then (PX4 COM_OBL_RC_ACT; None:
            ArduCopter just stops following velocity/acceleration targets).
        gcs_loss_param: the GCS-heartbeat-loss action; 0 = none, an AUTO
            mission flies on (PX4 NAV_DLL_ACT, ArduCopter FS_GCS_ENABLE).
        gcs_loss_options_param: options that may keep AUTO going anyway
            (ArduCopter FS_OPTIONS), and ``gcs_loss_continue_bit`` the bit.
    """

    setpoint_timeout_param: str
    setpoint_loss_action_param: str | None
    gcs_loss_param: str
    gcs_loss_options_param: str | None = None
    gcs_loss_continue_bit: int = 0

    def mission_flies_alone(self, gcs_loss: float, options: float | None = None) -> bool:
        """Whether an AUTO mission goes on once our heartbeats stop, from the read parameter values."""
        if int(gcs_loss) == 0:
            return True
        return options is not None and bool(int(options) & self.gcs_loss_continue_bit)


@dataclass(frozen=True)
class AutopilotProfile:
    """Every fact of one firmware the ground station relies on.

    Attributes:
        autopilot: which firmware.
        name: for messages (``PX4``, ``ArduCopter``).
        mav_autopilot: HEARTBEAT ``autopilot`` (MAV_AUTOPILOT_*).
        dialect: the MAVLink dialect to parse and pack with.
        modes: its mode numbers and names.
        boot_mode: the mode it reports after boot (None: one that is no FlightMode, ArduCopter STABILIZE).
        unused_command_param: what unused COMMAND_LONG params are sent as
            (PX4 NaN = "current/default", ArduPilot 0; as MAVSDK sends them).
        takeoff: the take-off procedure.
        mission: mission dialect (conventions of storage and meaning).
        failsafe: failsafe parameters.
        param_encoding: how integer parameters come back in PARAM_VALUE.
        estimator_message_id: the message with the estimator's flags
            (EKF_STATUS_REPORT 193 on ArduPilot, ESTIMATOR_STATUS 230 on PX4).
        no_arm_modes: modes in which it refuses to arm.
    """

    autopilot: Autopilot
    name: str
    mav_autopilot: int
    dialect: Dialect
    modes: ModeTable
    boot_mode: FlightMode | None
    unused_command_param: float
    takeoff: TakeoffProcedure
    mission: MissionConventions
    failsafe: FailsafeParameters
    param_encoding: ParamEncoding
    estimator_message_id: int
    no_arm_modes: frozenset[FlightMode] = field(default_factory=frozenset)

    def mode_request(self, mode: FlightMode) -> ModeRequest:
        """DO_SET_MODE numbers for ``mode``; :class:`UnsupportedModeError` if it has none."""
        return self.modes.request(mode, self.autopilot)

    def mode_name(self, custom_mode: int) -> str:
        """Human-readable mode name from HEARTBEAT ``custom_mode`` (``UNKNOWN(...)`` if unknown)."""
        return self.modes.name(custom_mode)

    @property
    def hold_mode(self) -> ModeRequest:
        """The mode that holds position with no pilot and no setpoints (see :class:`FlightMode`)."""
        return self.mode_request(FlightMode.HOLD)

    @property
    def offboard_mode(self) -> ModeRequest:
        """The mode that follows our setpoints (PX4 OFFBOARD, ArduCopter GUIDED)."""
        return self.mode_request(FlightMode.OFFBOARD)


def _frozen(d: Mapping) -> Mapping:  # type: ignore[type-arg]
    return MappingProxyType(dict(d))


PX4 = AutopilotProfile(
    autopilot=Autopilot.PX4,
    name="PX4",
    mav_autopilot=_mav.MAV_AUTOPILOT_PX4,
    dialect=Dialect.COMMON,
    modes=Px4Modes(
        main_names=_frozen({1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                            7: "STABILIZED", 8: "RATTITUDE"}),
        auto_sub_names=_frozen({1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                                8: "FOLLOW_TARGET", 9: "PRECLAND"}),
        auto_main=4,
        requests=_frozen({
            FlightMode.OFFBOARD: (6, 0),
            FlightMode.HOLD: (4, 3),  # AUTO.LOITER
            FlightMode.LAND: (4, 6),
            FlightMode.RTL: (4, 5),
            FlightMode.MISSION: (4, 4),
            FlightMode.TAKEOFF: (4, 2),
            FlightMode.POSCTL: (3, 0),
        }),
    ),
    boot_mode=FlightMode.HOLD,
    unused_command_param=math.nan,
    takeoff=TakeoffProcedure(FlightMode.OFFBOARD, nav_takeoff=False, targets_during_climb=True,
                             altitude_reference=AltitudeReference.AMSL, climb_mode_name="AUTO.TAKEOFF"),
    mission=MissionConventions(
        home_is_item0=False, legacy_mission_request=False, altitude_resolution_m=0.0,
        hold_resolution_s=0.0, atomic_upload=True, takeoff_at_position=True, waypoint_yaw=True,
        acceptance_radius_param=True, land_yaw_param=True,
    ),
    failsafe=FailsafeParameters("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT"),
    param_encoding=ParamEncoding.BYTEWISE,
    estimator_message_id=_mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
    no_arm_modes=frozenset({FlightMode.LAND, FlightMode.RTL}),
)

_COPTER_PREFIX = "COPTER_MODE_"

ARDUCOPTER = AutopilotProfile(
    autopilot=Autopilot.ARDUPILOT,
    name="ArduCopter",
    mav_autopilot=_mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
    dialect=Dialect.ARDUPILOTMEGA,
    modes=NumberedModes(
        names=_frozen({number: entry.name.removeprefix(_COPTER_PREFIX)
                       for number, entry in _apm.enums["COPTER_MODE"].items()
                       if entry.name != "COPTER_MODE_ENUM_END"}),
        requests=_frozen({
            FlightMode.OFFBOARD: _apm.COPTER_MODE_GUIDED,
            # BRAKE, not LOITER: LOITER holds height by the throttle stick and sinks with no RC.
            FlightMode.HOLD: _apm.COPTER_MODE_BRAKE,
            FlightMode.LAND: _apm.COPTER_MODE_LAND,
            FlightMode.RTL: _apm.COPTER_MODE_RTL,
            FlightMode.MISSION: _apm.COPTER_MODE_AUTO,
            FlightMode.POSCTL: _apm.COPTER_MODE_POSHOLD,
            FlightMode.BRAKE: _apm.COPTER_MODE_BRAKE,
        }),
    ),
    boot_mode=None,  # STABILIZE: no FlightMode of ours
    unused_command_param=0.0,
    takeoff=TakeoffProcedure(FlightMode.OFFBOARD, nav_takeoff=True, targets_during_climb=False,
                             altitude_reference=AltitudeReference.HOME, climb_mode_name="GUIDED"),
    mission=MissionConventions(
        home_is_item0=True, legacy_mission_request=True, altitude_resolution_m=0.01,
        hold_resolution_s=1.0, atomic_upload=False, takeoff_at_position=False, waypoint_yaw=False,
        acceptance_radius_param=False, land_yaw_param=False,
        ignored_params=frozenset({(_mav.MAV_CMD_NAV_LAND, 4)}),
        start_arm_mode=FlightMode.OFFBOARD, start_mode_after_arming=FlightMode.MISSION,
    ),
    failsafe=FailsafeParameters("GUID_TIMEOUT", None, "FS_GCS_ENABLE", "FS_OPTIONS", 2),
    param_encoding=ParamEncoding.C_CAST,
    estimator_message_id=_apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    no_arm_modes=frozenset({FlightMode.MISSION, FlightMode.RTL, FlightMode.LAND, FlightMode.BRAKE}),
)

PROFILES: Mapping[Autopilot, AutopilotProfile] = MappingProxyType(
    {Autopilot.PX4: PX4, Autopilot.ARDUPILOT: ARDUCOPTER})
_BY_MAV_AUTOPILOT = {p.mav_autopilot: p for p in PROFILES.values()}


def profile_for(autopilot: Autopilot) -> AutopilotProfile:
    """The profile of ``autopilot``."""
    return PROFILES[autopilot]


def profile_from_heartbeat(mav_autopilot: int) -> AutopilotProfile | None:
    """The profile for HEARTBEAT.autopilot (12 PX4, 3 ArduPilot); None for a GCS or anything else."""
    return _BY_MAV_AUTOPILOT.get(int(mav_autopilot))


def autopilot_from_heartbeat(mav_autopilot: int) -> Autopilot | None:
    """PX4 or ArduPilot from HEARTBEAT.autopilot; None for anything else (GCS, generic)."""
    profile = profile_from_heartbeat(mav_autopilot)
    return None if profile is None else profile.autopilot


def decode_mode(autopilot: Autopilot, custom_mode: int) -> str:
    """Human-readable mode name from HEARTBEAT ``custom_mode`` (PX4 ``OFFBOARD``, ``AUTO.LOITER``; ``GUIDED``)."""
    return PROFILES[autopilot].mode_name(custom_mode)


def mode_request(autopilot: Autopilot, mode: FlightMode) -> ModeRequest:
    """The DO_SET_MODE numbers for ``mode`` on ``autopilot`` (UnsupportedModeError otherwise)."""
    return PROFILES[autopilot].mode_request(mode)


__all__ = [
    "ARDUCOPTER",
    "PROFILES",
    "PX4",
    "AltitudeReference",
    "AutopilotProfile",
    "FailsafeParameters",
    "MissionConventions",
    "ModeTable",
    "NumberedModes",
    "ParamEncoding",
    "Px4Modes",
    "TakeoffProcedure",
    "autopilot_from_heartbeat",
    "decode_mode",
    "mode_request",
    "profile_for",
    "profile_from_heartbeat",
    "px4_custom_mode",
]
