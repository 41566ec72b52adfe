"""Autopilot personalities (PX4, ArduCopter): modes, arming, commands, failsafes, AUTO missions.

The :class:`AutopilotLogic` decides, every physics step, which
:class:`~mavlink_bridge.sim.vehicle.Setpoint` the vehicle's controller tracks.
The rules that matter to a ground station follow the real firmware:

* PX4 enters OFFBOARD as soon as a setpoint arrived less than
  ``COM_OF_LOSS_T`` ago (``HealthAndArmingChecks/checks/offboardCheck.cpp``):
  MAVSDK's ``set_position_ned`` then at once ``offboard.start()`` is accepted.
  If setpoints then stop for longer than ``COM_OF_LOSS_T`` it fails safe: it
  holds (AUTO.LOITER) for ``COM_FAIL_ACT_T`` seconds and then takes the
  ``COM_OBL_RC_ACT`` action (default here 4, land). Non-finite setpoint fields
  are "not controlled" (``mavlink_receiver``); a setpoint that leaves an axis
  with no finite target, or gives only one of x/y, is invalid and PX4's
  position controller stops and waits (``PositionControl::_inputValid``,
  ``generateFailsafeSetpoint``): zero velocity where it is.
* ArduCopter in GUIDED ignores position targets until it is armed and has
  taken off with ``MAV_CMD_NAV_TAKEOFF``; the motors spool up for
  ``TAKEOFF_SPOOL_S`` before it leaves the ground, and a target that arrives
  while it is still landed *replaces* the take-off
  (``ModeGuided::set_destination_posvelaccel``): the position controller only
  idles the motors on the ground and the vehicle auto-disarms after
  ``DISARM_DELAY`` (measured on ArduCopter 4.7 SITL). Like ArduCopter 4.x it reads the
  type_mask per group (a group with any ignore bit set is ignored): position
  only, velocity (+ acceleration), acceleration only, or position + velocity
  (+ acceleration) -- the trajectory-following case, where the position and
  velocity targets are advanced with the velocity and acceleration between
  messages and both are fed forward. Position + acceleration without velocity
  is invalid and stops the vehicle where it is. Velocity and acceleration
  targets time out after ``GUID_TIMEOUT``: a velocity target then stops the
  vehicle where it is, a position + velocity target keeps the position it had
  been advanced to and drops the feedforward.
* ArduCopter's GCS failsafe (``failsafe_gcs_check``/``failsafe_gcs_on_event``
  in ``ArduCopter/events.cpp``): once a heartbeat from ``MAV_GCS_SYSID`` was
  seen, ``FS_GCS_TIMEOUT`` seconds without one trigger ``FS_GCS_ENABLE``'s
  action (1, 2, 3, 4, 6: RTL; 5: LAND; 7: BRAKE) unless landed (disarm),
  landing with ``FS_OPTIONS`` bit 3, in AUTO with bit 1, or in a pilot mode
  with bit 4.
* ArduCopter refuses to arm with ``FRAME_CLASS`` 0 (COMMAND_ACK FAILED,
  STATUSTEXT "Arm: Motors: Check frame class and type").
* ArduCopter's pilot modes (STABILIZE, ACRO, ALT_HOLD, LOITER, POSHOLD) take
  the climb rate from the throttle stick; there is no RC, so the stick is low
  and an airborne vehicle descends at ``PILOT_SPEED_DN`` (0: ``PILOT_SPEED_UP``,
  2.5 m/s) to the ground (SITL: "Hit ground at 2.01 m/s"). BRAKE holds.
* The estimate is not valid for ``ekf_startup_s`` after boot (real ArduCopter:
  30-40 s, PX4 SIH: a few s): no LOCAL_POSITION_NED / GLOBAL_POSITION_INT /
  HOME_POSITION, estimator flags without absolute position, GPS without a
  fix; arming in a mode that needs a position is refused (ArduCopter FAILED
  "Arm: Need Position Estimate", PX4 TEMPORARILY_REJECTED "Preflight Fail:
  ..."), and so are GUIDED / OFFBOARD / AUTO.
* Both disarm by themselves after landing, and after arming without taking off.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.sim.geo import HomeGeo
from mavlink_bridge.sim.mission import MissionItem, MissionServer
from mavlink_bridge.sim.params import ParamEncoding, ParamSpec, ParamStore
from mavlink_bridge.sim.vehicle import Limits, PointMass, Setpoint
from planning.scenario import Autopilot

# pymavlink messages carry their fields as dynamic attributes.
Message: TypeAlias = Any

FORCE_ARM_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in flight."""

_REACHED_ALT_M = 0.3
_GROUND_ALT_M = 0.05


TAKEOFF_SPOOL_S = 0.5
"""ArduCopter: motor spool-up after NAV_TAKEOFF before the climb (MOT_SPOOL_TIME default) [s]."""

DEFAULT_EKF_STARTUP_S = 3.0
"""Seconds after boot until the simulated estimate is valid: shorter than a real ArduCopter's
30-40 s so tests and demos stay quick; ``SimFleet(ekf_startup_s=35)`` for the real delay."""

NEED_POSITION_TEXT = "Arm: Need Position Estimate"
PX4_NO_POSITION_TEXT = "Preflight Fail: No valid global position estimate"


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


@dataclass(frozen=True)
class Mode:
    """One flight mode: its name, HEARTBEAT ``custom_mode`` and behaviour."""

    name: str
    custom_mode: int
    behaviour: Behaviour


def _px4_mode(name: str, main: int, sub: int, behaviour: Behaviour) -> Mode:
    return Mode(name, (main << 16) | (sub << 24), behaviour)


_PX4_MODES = (
    _px4_mode("MANUAL", 1, 0, Behaviour.HOLD),
    _px4_mode("ALTCTL", 2, 0, Behaviour.HOLD),
    _px4_mode("POSCTL", 3, 0, Behaviour.HOLD),
    _px4_mode("AUTO.READY", 4, 1, Behaviour.HOLD),
    _px4_mode("AUTO.TAKEOFF", 4, 2, Behaviour.TAKEOFF),
    _px4_mode("AUTO.LOITER", 4, 3, Behaviour.HOLD),
    _px4_mode("AUTO.MISSION", 4, 4, Behaviour.MISSION),
    _px4_mode("AUTO.RTL", 4, 5, Behaviour.RTL),
    _px4_mode("AUTO.LAND", 4, 6, Behaviour.LAND),
    _px4_mode("ACRO", 5, 0, Behaviour.HOLD),
    _px4_mode("OFFBOARD", 6, 0, Behaviour.OFFBOARD),
    _px4_mode("STABILIZED", 7, 0, Behaviour.HOLD),
)

_ARDUCOPTER_PILOT_MODES = frozenset({"STABILIZE", "ACRO", "ALT_HOLD", "LOITER", "POSHOLD"})
"""ArduCopter modes flown by the pilot's sticks (``!flightmode->is_autopilot()``)."""

FS_OPTIONS_GCS_CONTINUE_IF_AUTO = 1 << 1
FS_OPTIONS_CONTINUE_IF_LANDING = 1 << 3
FS_OPTIONS_GCS_CONTINUE_IF_PILOT_CONTROL = 1 << 4

FRAME_CHECK_TEXT = "Arm: Motors: Check frame class and type"

_ARDUCOPTER_MODES = (
    Mode("STABILIZE", 0, Behaviour.PILOT),
    Mode("ACRO", 1, Behaviour.PILOT),
    Mode("ALT_HOLD", 2, Behaviour.PILOT),
    Mode("AUTO", 3, Behaviour.MISSION),
    Mode("GUIDED", 4, Behaviour.OFFBOARD),
    Mode("LOITER", 5, Behaviour.PILOT),
    Mode("RTL", 6, Behaviour.RTL),
    Mode("LAND", 9, Behaviour.LAND),
    Mode("POSHOLD", 16, Behaviour.PILOT),
    Mode("BRAKE", 17, Behaviour.HOLD),
)


@dataclass(frozen=True)
class Personality:
    """What differs between the firmwares, as data.

    Attributes:
        kind: which firmware.
        mav_autopilot: HEARTBEAT ``autopilot`` (MAV_AUTOPILOT_*).
        modes: every mode it knows.
        boot_mode, hold_mode, takeoff_mode, land_mode, rtl_mode, mission_mode,
            offboard_mode: names of the modes with those roles.
        no_arm_modes: modes in which arming is refused.
        encoding: integer parameter encoding.
    """

    kind: Autopilot
    mav_autopilot: int
    modes: tuple[Mode, ...]
    boot_mode: str
    hold_mode: str
    takeoff_mode: str
    land_mode: str
    rtl_mode: str
    mission_mode: str
    offboard_mode: str
    no_arm_modes: frozenset[str]
    encoding: ParamEncoding

    def mode(self, name: str) -> Mode:
        """The mode called ``name``."""
        for m in self.modes:
            if m.name == name:
                return m
        raise KeyError(f"{self.kind.value} has no mode {name!r}")

    def mode_by_custom(self, custom_mode: int) -> Mode | None:
        """The mode whose HEARTBEAT ``custom_mode`` this is, if any."""
        for m in self.modes:
            if m.custom_mode == custom_mode:
                return m
        return None

    def mode_from_set_mode(self, main_or_custom: float, sub: float) -> Mode | None:
        """Decode DO_SET_MODE param2/param3 (PX4 main/sub; ArduPilot custom mode number)."""
        if not (math.isfinite(main_or_custom)):
            return None
        if self.kind is Autopilot.PX4:
            main = int(main_or_custom)
            sub_i = int(sub) if math.isfinite(sub) else 0
            if main == 4 and sub_i == 0:
                sub_i = 3  # AUTO without a sub mode means hold
            return self.mode_by_custom((main << 16) | (sub_i << 24))
        return self.mode_by_custom(int(main_or_custom))


PX4 = Personality(
    kind=Autopilot.PX4,
    mav_autopilot=mavlink.MAV_AUTOPILOT_PX4,
    modes=_PX4_MODES,
    boot_mode="AUTO.LOITER",
    hold_mode="AUTO.LOITER",
    takeoff_mode="AUTO.TAKEOFF",
    land_mode="AUTO.LAND",
    rtl_mode="AUTO.RTL",
    mission_mode="AUTO.MISSION",
    offboard_mode="OFFBOARD",
    no_arm_modes=frozenset({"AUTO.LAND", "AUTO.RTL"}),
    encoding=ParamEncoding.BYTEWISE,
)

ARDUPILOT = Personality(
    kind=Autopilot.ARDUPILOT,
    mav_autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes=_ARDUCOPTER_MODES,
    boot_mode="STABILIZE",
    hold_mode="BRAKE",
    takeoff_mode="GUIDED",
    land_mode="LAND",
    rtl_mode="RTL",
    mission_mode="AUTO",
    offboard_mode="GUIDED",
    no_arm_modes=frozenset({"AUTO", "RTL", "LAND", "BRAKE"}),
    encoding=ParamEncoding.C_CAST,
)


def personality(kind: Autopilot) -> Personality:
    """The personality of firmware ``kind``."""
    return PX4 if kind is Autopilot.PX4 else ARDUPILOT


def param_specs(kind: Autopilot, limits: Limits, system_id: int) -> list[ParamSpec]:
    """The simulated parameters of ``kind``, defaults derived from the vehicle's ``limits``.

    Speed/acceleration parameters cap the physical ``limits`` (they default to
    them, so they change nothing until lowered).
    """
    vxy = max(limits.max_velocity_mps[:2])
    vz = limits.max_velocity_mps[2]
    axy = max(limits.max_acceleration_mps2[:2])
    az = limits.max_acceleration_mps2[2]
    if kind is Autopilot.PX4:
        return [
            ParamSpec("MAV_SYS_ID", system_id, is_int=True, lo=1, hi=255),
            ParamSpec("COM_OF_LOSS_T", 1.0, lo=0.0, hi=60.0),
            ParamSpec("COM_OBL_RC_ACT", 4, is_int=True, lo=0, hi=7),
            ParamSpec("COM_FAIL_ACT_T", 5.0, lo=0.0, hi=25.0),
            ParamSpec("COM_DISARM_LAND", 2.0, lo=-1.0, hi=20.0),
            ParamSpec("COM_DISARM_PRFLT", 10.0, lo=-1.0, hi=20.0),
            ParamSpec("MIS_TAKEOFF_ALT", 2.5, lo=0.0, hi=100.0),
            ParamSpec("MPC_XY_VEL_MAX", vxy, lo=0.0, hi=20.0),
            ParamSpec("MPC_XY_CRUISE", min(5.0, vxy), lo=0.0, hi=20.0),
            ParamSpec("MPC_Z_VEL_MAX_UP", vz, lo=0.5, hi=8.0),
            ParamSpec("MPC_Z_VEL_MAX_DN", vz, lo=0.5, hi=4.0),
            ParamSpec("MPC_ACC_HOR_MAX", axy, lo=min(2.0, axy), hi=15.0),
            ParamSpec("MPC_ACC_UP_MAX", az, lo=min(1.0, az), hi=15.0),
            ParamSpec("MPC_LAND_SPEED", min(0.7, vz), lo=0.6, hi=4.0),
            ParamSpec("NAV_ACC_RAD", 2.0, lo=0.05, hi=200.0),
            ParamSpec("RTL_RETURN_ALT", 10.0, lo=0.0, hi=150.0),
        ]
    return [
        ParamSpec("SYSID_THISMAV", system_id, is_int=True, lo=1, hi=255),
        ParamSpec("MAV_GCS_SYSID", 255, is_int=True, lo=1, hi=255),
        # The project's SITL parameters (sitl_configs/ardupilot_copter.parm): a configured
        # quad X with the GCS failsafe on (the firmware's own defaults are 0 for all three).
        ParamSpec("FRAME_CLASS", 1, is_int=True, lo=0, hi=17),
        ParamSpec("FRAME_TYPE", 1, is_int=True, lo=0, hi=19),
        ParamSpec("FS_GCS_ENABLE", 1, is_int=True, lo=0, hi=7),
        ParamSpec("FS_GCS_TIMEOUT", 5.0, lo=2.0, hi=120.0),
        ParamSpec("FS_OPTIONS", 0, is_int=True, lo=0, hi=63),
        ParamSpec("GUID_TIMEOUT", 3.0, lo=0.1, hi=5.0),
        ParamSpec("DISARM_DELAY", 10, is_int=True, lo=0, hi=127),
        ParamSpec("WPNAV_SPEED", round(min(5.0, vxy) * 100), lo=20, hi=2000),
        ParamSpec("WPNAV_SPEED_UP", round(vz * 100), lo=10, hi=1000),
        ParamSpec("WPNAV_SPEED_DN", round(vz * 100), lo=10, hi=500),
        ParamSpec("WPNAV_ACCEL", round(axy * 100), lo=50, hi=1500),
        ParamSpec("WPNAV_RADIUS", 200, lo=5, hi=1000),
        ParamSpec("LAND_SPEED", round(min(0.5, vz) * 100), lo=30, hi=200),
        ParamSpec("RTL_ALT", 1000, is_int=True, lo=200, hi=300000),
        ParamSpec("PILOT_TKOFF_ALT", 0, lo=0, hi=1000),
        ParamSpec("PILOT_SPEED_UP", 250, lo=50, hi=500),
        ParamSpec("PILOT_SPEED_DN", 0, lo=0, hi=500),
    ]


@dataclass(frozen=True)
class _Target:
    """The internal autopilot target of HOLD/TAKEOFF/RTL/MISSION [m; NED]."""

    pos_ned_m: tuple[float, float, float]
    yaw_ned_rad: float | None = None


def _whole(vec: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
    """A target vector if all three axes are given (ArduCopter ignores a group with any ignore bit)."""
    if vec is None or any(math.isnan(x) for x in vec):
        return None
    return vec


def _guided_target(sp: Setpoint, vel_now_ned_mps: tuple[float, float, float]) -> Setpoint | None:
    """The target ArduCopter 4.x GUIDED makes of a SET_POSITION_TARGET_* (None: invalid, stop).

    Position only; velocity (+ acceleration, zero if ignored); acceleration
    only (the velocity target starts from ``vel_now_ned_mps`` [m/s; NED]);
    position + velocity (+ acceleration, zero if ignored). Anything else
    (position + acceleration without velocity, nothing) is invalid.
    """
    pos, vel, acc = _whole(sp.pos_ned_m), _whole(sp.vel_ned_mps), _whole(sp.acc_ned_mps2)
    yaw = sp.yaw_ned_rad
    if pos is not None and vel is None and acc is None:
        return Setpoint(pos_ned_m=pos, yaw_ned_rad=yaw)
    if vel is not None:
        return Setpoint(pos_ned_m=pos, vel_ned_mps=vel, acc_ned_mps2=acc or (0.0, 0.0, 0.0), yaw_ned_rad=yaw)
    if pos is None and acc is not None:
        return Setpoint(vel_ned_mps=vel_now_ned_mps, acc_ned_mps2=acc, yaw_ned_rad=yaw)
    return None


class AutopilotLogic:
    """Flight logic of one vehicle: modes, arming, commands, failsafes, missions.

    Args:
        pers: the firmware personality.
        params: the vehicle's parameters (read every step, so a PARAM_SET acts at once).
        mission: the vehicle's mission store.
        body: the point mass it flies.
        geo: WGS84 position of the local origin.
        physical_limits: the airframe's own limits (parameters can only lower them).
        ekf_startup_s: seconds after (re)boot until the position estimate is valid.
    """

    def __init__(
        self,
        pers: Personality,
        params: ParamStore,
        mission: MissionServer,
        body: PointMass,
        geo: HomeGeo,
        physical_limits: Limits,
        ekf_startup_s: float = DEFAULT_EKF_STARTUP_S,
    ) -> None:
        self.pers = pers
        self.ekf_startup_s = ekf_startup_s
        self.params = params
        self.mission = mission
        self.body = body
        self.geo = geo
        self.physical_limits = physical_limits
        self.outbox: list[Message] = []
        """Messages the logic wants sent (MISSION_ITEM_REACHED, STATUSTEXT); drained by the node."""
        self.counters = {"setpoints": 0, "setpoints_ignored": 0, "setpoints_invalid": 0, "failsafes": 0,
                         "gcs_failsafes": 0, "takeoffs_replaced": 0}
        mission.on_change = self._mission_changed
        self.reset(0.0)

    # ----------------------------------------------------------------- state
    def reset(self, now_s: float) -> None:
        """Boot state: disarmed, boot mode, no setpoints (used at start and on reboot)."""
        self.armed = False
        self.mode = self.pers.mode(self.pers.boot_mode)
        self.failsafe_since_s: float | None = None
        self._gcs_seen_s: float | None = None
        self._gcs_failsafe = False
        self._last_sp: Setpoint | None = None
        self._last_sp_s = -math.inf
        self._target: _Target | None = None
        self._guided_airborne = False
        self._guided_takeoff_s = -math.inf
        self._guided_grounded = False
        self._estimate_at_s = now_s + self.ekf_startup_s
        self._landed_since_s: float | None = now_s
        self._has_flown = False
        self._armed_at_s = now_s
        self._cruise_mps: float | None = None
        self._mission_phase_s: float | None = None
        self._mission_done = False
        self._rtl_phase = "climb"
        self._rtl_alt_d = 0.0
        self.landed = True

    def estimate_valid(self, now_s: float) -> bool:
        """Whether the position estimate is valid (``ekf_startup_s`` after boot)."""
        return now_s >= self._estimate_at_s

    @property
    def system_status(self) -> int:
        """HEARTBEAT ``system_status`` (MAV_STATE_*)."""
        if self.failsafe_since_s is not None:
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY

    @property
    def landed_state(self) -> int:
        """EXTENDED_SYS_STATE ``landed_state`` (MAV_LANDED_STATE_*)."""
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        b = self.mode.behaviour
        if b is Behaviour.TAKEOFF and self._target is not None:
            if self.body.state.pos_ned_m[2] > self._target.pos_ned_m[2] + _REACHED_ALT_M:
                return mavlink.MAV_LANDED_STATE_TAKEOFF
        if b is Behaviour.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _p(self, name: str) -> float:
        return self.params.get(name)

    def limits(self) -> Limits:
        """The controller limits in force: the airframe's, capped by parameters."""
        cached = getattr(self, "_limits_cache", None)
        if cached is not None and cached[0] == self.params.version:
            return cached[1]
        limits = self._compute_limits()
        self._limits_cache = (self.params.version, limits)
        return limits

    def _compute_limits(self) -> Limits:
        v = list(self.physical_limits.max_velocity_mps)
        a = list(self.physical_limits.max_acceleration_mps2)
        if self.pers.kind is Autopilot.PX4:
            vxy, vz = self._p("MPC_XY_VEL_MAX"), min(self._p("MPC_Z_VEL_MAX_UP"), self._p("MPC_Z_VEL_MAX_DN"))
            axy, az = self._p("MPC_ACC_HOR_MAX"), self._p("MPC_ACC_UP_MAX")
        else:
            vxy = 1e9
            vz = min(self._p("WPNAV_SPEED_UP"), self._p("WPNAV_SPEED_DN")) / 100.0
            axy, az = self._p("WPNAV_ACCEL") / 100.0, 1e9
        caps_v = (vxy, vxy, vz)
        caps_a = (axy, axy, az)
        return Limits(
            tuple(max(1e-3, min(v[i], caps_v[i])) for i in range(3)),  # type: ignore[arg-type]
            tuple(max(1e-3, min(a[i], caps_a[i])) for i in range(3)),  # type: ignore[arg-type]
            self.physical_limits.max_yaw_rate_rps,
        )

    def _cruise_speed(self) -> float:
        if self._cruise_mps is not None:
            return self._cruise_mps
        if self.pers.kind is Autopilot.PX4:
            return self._p("MPC_XY_CRUISE")
        return self._p("WPNAV_SPEED") / 100.0

    def _land_speed(self) -> float:
        if self.pers.kind is Autopilot.PX4:
            return self._p("MPC_LAND_SPEED")
        return self._p("LAND_SPEED") / 100.0

    def _pos(self) -> tuple[float, float, float]:
        p = self.body.state.pos_ned_m
        return float(p[0]), float(p[1]), float(p[2])

    def _hold_here(self) -> None:
        self._target = _Target(self._pos(), self.body.state.yaw_ned_rad)

    # ----------------------------------------------------------------- modes
    def _enter(self, mode: Mode, now_s: float) -> None:
        previous = self.mode
        self.mode = mode
        self._mission_phase_s = None
        if mode.behaviour in (Behaviour.HOLD, Behaviour.PILOT, Behaviour.RTL) or (
            mode.behaviour is Behaviour.OFFBOARD and self.pers.kind is Autopilot.ARDUPILOT
        ):
            if previous is not mode or self._target is None:
                self._hold_here()
        if mode.behaviour is Behaviour.RTL:
            self._rtl_phase = "climb"
        if mode.behaviour is Behaviour.MISSION:
            self._mission_done = False
            if self.pers.kind is Autopilot.ARDUPILOT and self.mission.current_seq == 0:
                self.mission.set_current(1)  # ArduPilot's item 0 is home

    def set_mode(self, mode: Mode, now_s: float) -> int:
        """A mode change requested by a ground station; returns MAV_RESULT_*."""
        b = mode.behaviour
        if not self.estimate_valid(now_s) and self._needs_position(mode):
            if self.pers.kind is Autopilot.ARDUPILOT:
                self.outbox.append(_statustext(f"Mode change to {mode.name} failed: requires position"))
                return mavlink.MAV_RESULT_FAILED
            return mavlink.MAV_RESULT_DENIED
        if b is Behaviour.OFFBOARD and self.pers.kind is Autopilot.PX4 and not self.setpoint_stream_ok(now_s):
            return mavlink.MAV_RESULT_DENIED
        if b is Behaviour.MISSION and not self._mission_items():
            return mavlink.MAV_RESULT_DENIED
        if b is Behaviour.TAKEOFF and not self.armed:
            return mavlink.MAV_RESULT_DENIED
        self.failsafe_since_s = None
        if b is Behaviour.TAKEOFF:
            self._start_takeoff(math.nan, now_s)
            return mavlink.MAV_RESULT_ACCEPTED
        self._enter(mode, now_s)
        return mavlink.MAV_RESULT_ACCEPTED

    def _needs_position(self, mode: Mode) -> bool:
        """Whether ``mode`` needs a position estimate (PX4 manual modes and ArduCopter pilot ones do not)."""
        if self.pers.kind is Autopilot.PX4:
            return mode.name not in ("MANUAL", "ALTCTL", "ACRO", "STABILIZED")
        return mode.behaviour is not Behaviour.PILOT and mode.name != "LAND"

    def _mission_items(self) -> tuple[MissionItem, ...]:
        items = self.mission.items
        if self.pers.kind is Autopilot.ARDUPILOT:
            return items[1:]
        return items

    def _mission_changed(self) -> None:
        self._mission_phase_s = None
        self._mission_done = False

    # ----------------------------------------------------------------- setpoints
    def setpoint_stream_ok(self, now_s: float) -> bool:
        """Whether an offboard setpoint arrived less than ``COM_OF_LOSS_T`` ago (PX4's offboard check)."""
        return now_s - self._last_sp_s <= self._p("COM_OF_LOSS_T")

    def on_setpoint(self, sp: Setpoint, now_s: float) -> None:
        """A SET_POSITION_TARGET_* arrived (already converted to local NED)."""
        self.counters["setpoints"] += 1
        if self.pers.kind is Autopilot.PX4 and not _px4_valid(sp):
            # PX4's position controller: invalid input -> "Failsafe: stop and wait" (zero velocity).
            self.counters["setpoints_invalid"] += 1
            sp = Setpoint(vel_ned_mps=(0.0, 0.0, 0.0), yaw_ned_rad=sp.yaw_ned_rad)
        if self.pers.kind is Autopilot.ARDUPILOT:
            if self.mode.behaviour is not Behaviour.OFFBOARD or not (self.armed and self._guided_airborne):
                self.counters["setpoints_ignored"] += 1
                return
            if self._guided_grounded or self.landed:
                # The take-off is replaced by this target; landed, ArduCopter only idles the motors.
                if not self._guided_grounded:
                    self.counters["takeoffs_replaced"] += 1
                self._guided_grounded = True
                self.counters["setpoints_ignored"] += 1
                return
            v = self.body.state.vel_ned_mps
            guided = _guided_target(sp, (float(v[0]), float(v[1]), float(v[2])))
            if guided is None:
                # ArduCopter: "input is not valid so stop" (GUIDED re-initialised where it is).
                self.counters["setpoints_ignored"] += 1
                self._last_sp = None
                self._hold_here()
                return
            sp = guided
            if sp.pos_ned_m is not None:
                self._target = _Target(sp.pos_ned_m, sp.yaw_ned_rad)
        self._last_sp = sp
        self._last_sp_s = now_s

    # ----------------------------------------------------------------- commands
    def arm(self, arm: bool, force: bool, now_s: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM; returns MAV_RESULT_*."""
        if arm:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if self.pers.kind is Autopilot.ARDUPILOT and int(self._p("FRAME_CLASS")) == 0 and not force:
                self.outbox.append(_statustext(FRAME_CHECK_TEXT, mavlink.MAV_SEVERITY_CRITICAL))
                return mavlink.MAV_RESULT_FAILED
            if not self.estimate_valid(now_s) and self._needs_position(self.mode) and not force:
                if self.pers.kind is Autopilot.ARDUPILOT:
                    self.outbox.append(_statustext(NEED_POSITION_TEXT, mavlink.MAV_SEVERITY_CRITICAL))
                    return mavlink.MAV_RESULT_FAILED
                self.outbox.append(_statustext(PX4_NO_POSITION_TEXT, mavlink.MAV_SEVERITY_CRITICAL))
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if self.mode.name in self.pers.no_arm_modes and not force:
                return mavlink.MAV_RESULT_DENIED
            if self.pers.kind is Autopilot.PX4 and self.mode.behaviour is Behaviour.MISSION and not self._mission_items():
                return mavlink.MAV_RESULT_DENIED
            if not self.body.state.on_ground and not force:
                return mavlink.MAV_RESULT_DENIED
            self.armed = True
            self._armed_at_s = now_s
            self._landed_since_s = now_s
            self._has_flown = False
            self._guided_airborne = False
            self._guided_grounded = False
            self._hold_here()
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.landed and not force:
            return mavlink.MAV_RESULT_DENIED
        self._disarm()
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self._guided_airborne = False
        self.failsafe_since_s = None
        if self.pers.kind is Autopilot.PX4 and self.mode.behaviour in (Behaviour.LAND, Behaviour.TAKEOFF):
            self.mode = self.pers.mode(self.pers.hold_mode)

    def takeoff(self, alt_param_m: float, now_s: float) -> int:
        """MAV_CMD_NAV_TAKEOFF (param7: PX4 AMSL altitude or NaN; ArduPilot relative altitude)."""
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED
        if self.pers.kind is Autopilot.ARDUPILOT:
            if self.mode.behaviour is not Behaviour.OFFBOARD or not self.landed:
                return mavlink.MAV_RESULT_DENIED
            if not math.isfinite(alt_param_m) or alt_param_m <= 0:
                return mavlink.MAV_RESULT_DENIED
        self.failsafe_since_s = None
        self._start_takeoff(alt_param_m, now_s)
        return mavlink.MAV_RESULT_ACCEPTED

    def _start_takeoff(self, alt_param_m: float, now_s: float) -> None:
        n, e, _ = self._pos()
        yaw = self.body.state.yaw_ned_rad
        if self.pers.kind is Autopilot.PX4:
            if math.isfinite(alt_param_m):
                rel = alt_param_m - self.geo.alt_amsl_m
            else:
                rel = self._p("MIS_TAKEOFF_ALT")
            self.mode = self.pers.mode(self.pers.takeoff_mode)
        else:
            rel = alt_param_m
            self._guided_airborne = True
            self._guided_grounded = False
            self._guided_takeoff_s = now_s
        self._target = _Target((n, e, -max(rel, 0.5)), yaw)

    def land(self, now_s: float) -> int:
        """MAV_CMD_NAV_LAND."""
        self.failsafe_since_s = None
        self._enter(self.pers.mode(self.pers.land_mode), now_s)
        return mavlink.MAV_RESULT_ACCEPTED

    def rtl(self, now_s: float) -> int:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        self.failsafe_since_s = None
        self._enter(self.pers.mode(self.pers.rtl_mode), now_s)
        return mavlink.MAV_RESULT_ACCEPTED

    def start_mission(self, now_s: float) -> int:
        """MAV_CMD_MISSION_START."""
        return self.set_mode(self.pers.mode(self.pers.mission_mode), now_s)

    def change_speed(self, speed_mps: float) -> int:
        """MAV_CMD_DO_CHANGE_SPEED (param2 [m/s]; -1 keeps it)."""
        if speed_mps > 0 and math.isfinite(speed_mps):
            self._cruise_mps = speed_mps
        elif speed_mps != -1:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------- step
    def step(self, now_s: float) -> Setpoint | None:
        """Apply failsafes and auto-disarm; return what the controller should track."""
        if self.pers.kind is Autopilot.ARDUPILOT:
            self._check_gcs_failsafe(now_s)
        if not self.armed:
            self.landed = self.body.state.on_ground
            return None
        self._check_offboard_loss(now_s)
        sp = self._behaviour_setpoint(now_s)
        wants_up = sp is not None and self.body.velocity_command(sp)[2] < -0.05
        self.landed = self.body.state.on_ground and not wants_up
        if not self.landed:
            self._has_flown = True
            self._landed_since_s = None
        elif self._landed_since_s is None:
            self._landed_since_s = now_s
        self._auto_disarm(now_s)
        return sp if self.armed else None

    def _auto_disarm(self, now_s: float) -> None:
        if self._landed_since_s is None:
            return
        landed_for = now_s - self._landed_since_s
        if self.pers.kind is Autopilot.PX4:
            delay = self._p("COM_DISARM_LAND") if self._has_flown else self._p("COM_DISARM_PRFLT")
        else:
            delay = 1.0 if self.mode.behaviour is Behaviour.LAND and self._has_flown else self._p("DISARM_DELAY")
        if delay > 0 and landed_for >= delay:
            self._disarm()

    def _check_offboard_loss(self, now_s: float) -> None:
        if self.pers.kind is Autopilot.PX4:
            if self.mode.behaviour is Behaviour.OFFBOARD and now_s - self._last_sp_s > self._p("COM_OF_LOSS_T"):
                self.counters["failsafes"] += 1
                self._enter(self.pers.mode(self.pers.hold_mode), now_s)
                self.failsafe_since_s = now_s
                self.outbox.append(_statustext("Failsafe: offboard signal lost, holding"))
            if self.failsafe_since_s is not None and self.mode.name == self.pers.hold_mode:
                if now_s - self.failsafe_since_s >= self._p("COM_FAIL_ACT_T"):
                    self._failsafe_action(now_s)
        elif self.mode.behaviour is Behaviour.OFFBOARD and self._last_sp is not None:
            sp = self._last_sp
            timeout = self._p("GUID_TIMEOUT")
            if sp.vel_ned_mps is None and sp.acc_ned_mps2 is None or now_s - self._last_sp_s <= timeout:
                return
            if sp.pos_ned_m is None:
                # Velocity/acceleration target timed out: stop and hold here.
                self._last_sp = None
                self._hold_here()
            else:
                # Position + velocity target: the velocity and acceleration are zeroed and the
                # position target stays where it had been advanced to.
                held = self._advanced(sp, timeout)
                self._last_sp = Setpoint(pos_ned_m=held.pos_ned_m, yaw_ned_rad=sp.yaw_ned_rad)
                self._last_sp_s = now_s
                self._target = _Target(held.pos_ned_m, sp.yaw_ned_rad)  # type: ignore[arg-type]

    def on_heartbeat(self, system_id: int, now_s: float) -> None:
        """A HEARTBEAT from ``system_id`` arrived (ArduCopter's GCS failsafe watches ``MAV_GCS_SYSID``)."""
        if self.pers.kind is Autopilot.ARDUPILOT and system_id == int(self._p("MAV_GCS_SYSID")):
            self._gcs_seen_s = now_s

    def _check_gcs_failsafe(self, now_s: float) -> None:
        action = int(self._p("FS_GCS_ENABLE"))
        if action == 0 or self._gcs_seen_s is None:
            return
        lost = now_s - self._gcs_seen_s > self._p("FS_GCS_TIMEOUT")
        if not lost:
            if self._gcs_failsafe:
                self._gcs_failsafe = False
                self.outbox.append(_statustext("GCS Failsafe Cleared"))
            return
        if self._gcs_failsafe:
            return
        self._gcs_failsafe = True
        self.counters["gcs_failsafes"] += 1
        options = int(self._p("FS_OPTIONS"))
        name = self.mode.name
        if not self.armed:
            self.outbox.append(_statustext("GCS Failsafe"))
            return
        if self.landed:
            self._disarm()
            self.outbox.append(_statustext("GCS Failsafe - Disarming"))
            return
        if self.mode.behaviour is Behaviour.LAND and options & FS_OPTIONS_CONTINUE_IF_LANDING:
            self.outbox.append(_statustext("GCS Failsafe - Continuing Landing"))
            return
        if name == self.pers.mission_mode and options & FS_OPTIONS_GCS_CONTINUE_IF_AUTO:
            self.outbox.append(_statustext("GCS Failsafe - Continuing Auto Mode"))
            return
        if name in _ARDUCOPTER_PILOT_MODES and options & FS_OPTIONS_GCS_CONTINUE_IF_PILOT_CONTROL:
            self.outbox.append(_statustext("GCS Failsafe - Continuing Pilot Control"))
            return
        self.outbox.append(_statustext("GCS Failsafe"))
        if action == 5:
            target = self.pers.land_mode
        elif action == 7:
            target = "BRAKE"
        else:  # 1, 2 (old "continue mission", now RTL), 3/4 (SmartRTL: not simulated -> RTL), 6
            target = self.pers.rtl_mode
        self._enter(self.pers.mode(target), now_s)

    def _failsafe_action(self, now_s: float) -> None:
        action = int(self._p("COM_OBL_RC_ACT"))
        self.failsafe_since_s = None
        if action == 3:
            self._enter(self.pers.mode(self.pers.rtl_mode), now_s)
        elif action == 4:
            self._enter(self.pers.mode(self.pers.land_mode), now_s)
        elif action in (6, 7):
            self._disarm()
        self.outbox.append(_statustext(f"Failsafe action {action} after offboard loss"))

    def _behaviour_setpoint(self, now_s: float) -> Setpoint | None:
        b = self.mode.behaviour
        if b is Behaviour.OFFBOARD:
            if self.pers.kind is Autopilot.PX4:
                return self._last_sp
            spooling = now_s - self._guided_takeoff_s < TAKEOFF_SPOOL_S
            if not self._guided_airborne or self._guided_grounded or (spooling and self.landed):
                return Setpoint(pos_ned_m=self._pos()[:2] + (0.0,)) if self.landed else self._hold_sp()
            sp = self._last_sp
            if sp is None or sp.vel_ned_mps is None and sp.acc_ned_mps2 is None:
                return self._hold_sp()  # position target (or none): fly there and hold
            return self._advanced(sp, now_s - self._last_sp_s)
        if b is Behaviour.PILOT:
            return self._pilot_sp()
        if b is Behaviour.HOLD:
            if self.landed and self._target is not None and self._target.pos_ned_m[2] >= -_GROUND_ALT_M:
                return Setpoint(pos_ned_m=self._target.pos_ned_m)
            return self._hold_sp()
        if b is Behaviour.TAKEOFF:
            if self._target is not None and abs(self.body.state.pos_ned_m[2] - self._target.pos_ned_m[2]) < _REACHED_ALT_M:
                self.mode = self.pers.mode(self.pers.hold_mode)
            return self._hold_sp()
        if b is Behaviour.LAND:
            return self._land_sp()
        if b is Behaviour.RTL:
            return self._rtl_sp()
        return self._mission_sp(now_s)

    @staticmethod
    def _advanced(sp: Setpoint, age_s: float) -> Setpoint:
        """An ArduCopter GUIDED velocity/position target ``age_s`` [s] after it arrived.

        ArduCopter integrates its guided targets every loop: the velocity with
        the acceleration, the position (if any) with both.
        """
        dt = max(0.0, age_s)
        acc = sp.acc_ned_mps2 or (0.0, 0.0, 0.0)
        vel0 = sp.vel_ned_mps or (0.0, 0.0, 0.0)
        vel = tuple(vel0[i] + acc[i] * dt for i in range(3))
        pos = None
        if sp.pos_ned_m is not None:
            pos = tuple(sp.pos_ned_m[i] + (vel0[i] + 0.5 * acc[i] * dt) * dt for i in range(3))
        return Setpoint(pos_ned_m=pos, vel_ned_mps=vel, acc_ned_mps2=sp.acc_ned_mps2,  # type: ignore[arg-type]
                        yaw_ned_rad=sp.yaw_ned_rad)

    def _hold_sp(self) -> Setpoint:
        if self._target is None:
            self._hold_here()
        assert self._target is not None
        return Setpoint(pos_ned_m=self._target.pos_ned_m, yaw_ned_rad=self._target.yaw_ned_rad,
                        max_speed_xy_mps=self._cruise_speed())

    def _pilot_sp(self) -> Setpoint:
        """ArduCopter pilot mode with no RC: horizontal position held, descending at the pilot rate."""
        if self._target is None:
            self._hold_here()
        assert self._target is not None
        down = self._p("PILOT_SPEED_DN") or self._p("PILOT_SPEED_UP")
        n, e, _ = self._target.pos_ned_m
        return Setpoint(pos_ned_m=(n, e, math.nan), vel_ned_mps=(0.0, 0.0, down / 100.0),
                        yaw_ned_rad=self._target.yaw_ned_rad)

    def _land_sp(self, north_east: tuple[float, float] | None = None) -> Setpoint:
        if north_east is None:
            if self._target is None:
                self._hold_here()
            assert self._target is not None
            north_east = (self._target.pos_ned_m[0], self._target.pos_ned_m[1])
        return Setpoint(
            pos_ned_m=(north_east[0], north_east[1], math.nan),
            vel_ned_mps=(0.0, 0.0, self._land_speed()),
            yaw_ned_rad=self._target.yaw_ned_rad if self._target else None,
        )

    def _rtl_sp(self) -> Setpoint:
        if self.pers.kind is Autopilot.PX4:
            rtl_alt = self._p("RTL_RETURN_ALT")
        else:
            rtl_alt = self._p("RTL_ALT") / 100.0
        n, e, d = self._pos()
        phase = self._rtl_phase
        if phase == "climb":
            cruise_d = min(d, -rtl_alt)
            if abs(d - cruise_d) < _REACHED_ALT_M:
                self._rtl_phase = phase = "return"
            else:
                return Setpoint(pos_ned_m=(self._target.pos_ned_m[0], self._target.pos_ned_m[1], cruise_d)
                                if self._target else (n, e, cruise_d))
            self._rtl_alt_d = cruise_d
        if phase == "return":
            alt_d = self._rtl_alt_d
            if math.hypot(n, e) < 0.3:
                self._rtl_phase = "land"
            else:
                return Setpoint(pos_ned_m=(0.0, 0.0, alt_d), max_speed_xy_mps=self._cruise_speed())
        return self._land_sp((0.0, 0.0))

    # ----------------------------------------------------------------- missions
    def _item_ned(self, item: MissionItem) -> tuple[float, float, float]:
        n, e, d = self._pos()
        if item.frame in (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL):
            if item.x == 0 and item.y == 0:
                return n, e, -(item.z - self.geo.alt_amsl_m)
            return self.geo.geodetic_to_ned(item.x * 1e-7, item.y * 1e-7, item.z)
        if item.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                          mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT):
            if item.x == 0 and item.y == 0:
                return n, e, -item.z
            n2, e2, _ = self.geo.geodetic_to_ned(item.x * 1e-7, item.y * 1e-7, self.geo.alt_amsl_m)
            return n2, e2, -item.z
        if item.frame == mavlink.MAV_FRAME_LOCAL_NED:
            return item.x * 1e-4, item.y * 1e-4, item.z
        return n, e, d

    def _advance_mission(self, item: MissionItem) -> None:
        self.outbox.append(mavlink.MAVLink_mission_item_reached_message(item.seq))
        self._mission_phase_s = None
        if not self.mission.set_current(item.seq + 1):
            self._mission_done = True
            if self.pers.kind is Autopilot.PX4:
                self._enter(self.pers.mode(self.pers.hold_mode), 0.0)
            else:
                self._hold_here()
        self.outbox.append(self.mission.current_message())

    def _mission_sp(self, now_s: float) -> Setpoint | None:
        items = self.mission.items
        seq = self.mission.current_seq
        if self._mission_done or not 0 <= seq < len(items):
            return self._hold_sp()
        item = items[seq]
        cmd = item.command
        pos = np.asarray(self.body.state.pos_ned_m)
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            n, e, _ = self._pos()
            if self._target is None or self._mission_phase_s is None:
                self._target = _Target((n, e, -max(self._item_ned(item)[2] * -1, 0.5)), self.body.state.yaw_ned_rad)
                self._mission_phase_s = now_s
            if abs(pos[2] - self._target.pos_ned_m[2]) < _REACHED_ALT_M:
                self._advance_mission(item)
            return self._hold_sp()
        if cmd in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME):
            goal = self._item_ned(item)
            yaw = math.radians(item.param4) if math.isfinite(item.param4) and cmd == mavlink.MAV_CMD_NAV_WAYPOINT else None
            self._target = _Target(goal, yaw if yaw is not None else (self._target.yaw_ned_rad if self._target else None))
            radius = self._acceptance_radius(item)
            hold_s = item.param1 if math.isfinite(item.param1) and item.param1 > 0 else 0.0
            if self._mission_phase_s is None:
                if float(np.linalg.norm(pos - np.asarray(goal))) < radius:
                    self._mission_phase_s = now_s
            if self._mission_phase_s is not None and now_s - self._mission_phase_s >= hold_s:
                self._advance_mission(item)
            return self._hold_sp()
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            self.change_speed(item.param2)
            self._advance_mission(item)
            return self._hold_sp()
        if cmd == mavlink.MAV_CMD_CONDITION_YAW:
            base = self.body.state.yaw_ned_rad if item.param4 == 1 else 0.0
            sign = -1.0 if item.param3 == -1 else 1.0
            yaw = base + sign * math.radians(item.param1)
            if self._target is None:
                self._hold_here()
            assert self._target is not None
            if self._mission_phase_s is None:
                self._target = _Target(self._target.pos_ned_m, yaw)
                self._mission_phase_s = now_s
            err = (self.body.state.yaw_ned_rad - self._target.yaw_ned_rad + math.pi) % (2 * math.pi) - math.pi  # type: ignore[operator]
            if abs(err) < math.radians(3.0):
                self._advance_mission(item)
            return self._hold_sp()
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            goal = self._item_ned(item)
            if self._mission_phase_s is None:
                self._target = _Target((goal[0], goal[1], float(pos[2])), self._target.yaw_ned_rad if self._target else None)
                if math.hypot(pos[0] - goal[0], pos[1] - goal[1]) < 0.5:
                    self._mission_phase_s = now_s
                return self._hold_sp()
            if self.landed:
                self._advance_mission(item)
                return None
            return self._land_sp((goal[0], goal[1]))
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._advance_mission(item)
            self._enter(self.pers.mode(self.pers.rtl_mode), now_s)
            return self._rtl_sp()
        # Unsupported items are skipped, as PX4 does with items it cannot fly.
        self._advance_mission(item)
        return self._hold_sp()

    def _acceptance_radius(self, item: MissionItem) -> float:
        if math.isfinite(item.param2) and item.param2 > 0:
            return item.param2
        if self.pers.kind is Autopilot.PX4:
            return self._p("NAV_ACC_RAD")
        return self._p("WPNAV_RADIUS") / 100.0


def _px4_valid(sp: Setpoint) -> bool:
    """PX4 ``PositionControl::_inputValid``: every axis has a finite target; x and y positions come in pairs."""
    def finite(vec: tuple[float, float, float] | None, i: int) -> bool:
        return vec is not None and math.isfinite(vec[i])

    if not all(finite(sp.pos_ned_m, i) or finite(sp.vel_ned_mps, i) or finite(sp.acc_ned_mps2, i) for i in range(3)):
        return False
    return finite(sp.pos_ned_m, 0) == finite(sp.pos_ned_m, 1)


def _statustext(text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> Message:
    return mavlink.MAVLink_statustext_message(severity, text.encode("ascii")[:50])
