"""The autopilot logic both simulated firmwares share.

:class:`AutopilotLogic` decides, every physics step, which
:class:`~mavlink_bridge.sim.vehicle.Setpoint` the vehicle's controller
tracks: modes, arming, take-off, hold, land, return, AUTO missions and
auto-disarm are written once here, and where the firmwares differ it asks
the :class:`~mavlink_bridge.sim.personality.Personality` hooks that each
firmware answers (:class:`~mavlink_bridge.sim.px4.Px4Autopilot`,
:class:`~mavlink_bridge.sim.arducopter.ArduCopterAutopilot`).

Common rules: arming is refused in the air, in a mode that cannot arm, in a
mission mode without a mission, and before the estimate is valid in a mode
that needs a position (for ``ekf_startup_s`` after boot: a real ArduCopter
takes 30-40 s, PX4 SIH a few s); disarming in the air needs the force magic;
both firmwares disarm by themselves after landing and after arming without
taking off.
"""
from __future__ import annotations

import math
from typing import Any, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.sim.firmware import Behaviour, Mode, Role
from mavlink_bridge.sim.geo import HomeGeo
from mavlink_bridge.sim.mission import MissionItem, MissionServer
from mavlink_bridge.sim.mission_run import MissionRunner
from mavlink_bridge.sim.navigator import Navigator, Target
from mavlink_bridge.sim.params import ParamStore
from mavlink_bridge.sim.personality import Personality
from mavlink_bridge.sim.vehicle import Airframe, AirframeModel, Gains, Limits, PointMass, Setpoint

# pymavlink messages carry their fields as dynamic attributes.
Message: TypeAlias = Any

FORCE_ARM_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in flight."""

DEFAULT_EKF_STARTUP_S = 3.0
"""Seconds after boot until the simulated estimate is valid: shorter than a real ArduCopter's
30-40 s so tests and demos stay quick; ``SimFleet(ekf_startup_s=35)`` for the real delay."""

_MIN_TAKEOFF_M = 0.5
_WANTS_UP_MPS = 0.05


def statustext(text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> Message:
    """A STATUSTEXT (at most 50 characters, as on the wire)."""
    return mavlink.MAVLink_statustext_message(severity, text.encode("ascii")[:50])


class AutopilotLogic(Personality):
    """Flight logic of one vehicle: modes, arming, commands, failsafes, missions.

    Args:
        mission: the vehicle's mission store.
        body: the point mass it flies.
        geo: WGS84 position of the local origin.
        physical_limits: the airframe's own limits (parameters can only lower them).
        system_id: its MAVLink system id (a parameter).
        ekf_startup_s: seconds after (re)boot until the position estimate is valid.
        airframe: the physics it flies (its parameters, if it has any, are the firmware's).
    """

    def __init__(
        self, mission: MissionServer, body: PointMass, geo: HomeGeo, physical_limits: Limits,
        system_id: int, ekf_startup_s: float = DEFAULT_EKF_STARTUP_S,
        airframe: AirframeModel = AirframeModel.DEFAULT,
    ) -> None:
        self.airframe_model = airframe
        self.params = ParamStore(self.param_specs(physical_limits, system_id, airframe),
                                 self.FACTS.profile.param_encoding)
        self.ekf_startup_s = ekf_startup_s
        self.mission = mission
        self.body = body
        self.geo = geo
        self.physical_limits = physical_limits
        self.outbox: list[Message] = []
        """Messages the logic wants sent (MISSION_ITEM_REACHED, STATUSTEXT); drained by the node."""
        self.counters = {"setpoints": 0, "setpoints_ignored": 0, "setpoints_invalid": 0, "failsafes": 0,
                         "gcs_failsafes": 0, "takeoffs_replaced": 0}
        self.nav = Navigator(body, self.nav_params)
        self.runner = MissionRunner(mission, self.nav, geo, self)
        self._derived: tuple[int, Limits, Gains, Airframe] | None = None
        """What the parameters set, at the store's version (recomputed after a PARAM_SET)."""
        mission.on_change = self.runner.restart
        self.reset(0.0)

    def mission_finished(self) -> None:
        """The last mission item is done: hold there (in the mission mode)."""
        self.nav.hold_here()

    def return_to_launch(self, now_s: float) -> None:
        """A mission's NAV_RETURN_TO_LAUNCH: the RTL mode."""
        self._enter(self.FACTS.role(Role.RTL), now_s)

    def _pilot_sp(self) -> Setpoint:
        """What a pilot mode flies with no RC."""
        return self.nav.hold_sp()

    # ----------------------------------------------------------------- state
    def reset(self, now_s: float) -> None:
        """Boot state: disarmed, boot mode, no setpoints (used at start and on reboot)."""
        self.armed = False
        self.mode = self.FACTS.role(Role.BOOT)
        self.failsafe_since_s: float | None = None
        """When a failsafe started holding the vehicle (HEARTBEAT CRITICAL); a command clears it."""
        self._last_sp: Setpoint | None = None
        self._last_sp_s = -math.inf
        self.nav.reset()
        self.runner.restart()
        self._estimate_at_s = now_s + self.ekf_startup_s
        self._landed_since_s: float | None = now_s
        self._has_flown = False
        self.landed = True
        self._reset_firmware(now_s)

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
        if b is Behaviour.TAKEOFF and self.nav.climbing_to_takeoff():
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if b is Behaviour.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _p(self, name: str) -> float:
        return self.params.get(name)

    def _from_params(self) -> tuple[int, Limits, Gains, Airframe]:
        d = self._derived
        if d is None or d[0] != self.params.version:
            d = (self.params.version, self.physical_limits.capped(*self._param_caps()), self._param_gains(),
                 self._param_airframe(self.airframe_model))
            self._derived = d
        return d

    def limits(self) -> Limits:
        """The controller limits in force: the airframe's, capped by parameters."""
        return self._from_params()[1]

    def gains(self) -> Gains:
        """The controller gains in force (PX4: its ``MPC_*`` parameters)."""
        return self._from_params()[2]

    def airframe(self) -> Airframe:
        """The airframe's physics in force (SIH: drag ``SIH_KDV / SIH_MASS``)."""
        return self._from_params()[3]

    def _mission_items(self) -> tuple[MissionItem, ...]:
        return self.mission.items[self.FACTS.mission_start_seq:]

    # ----------------------------------------------------------------- modes
    def _enter(self, mode: Mode, now_s: float) -> None:
        previous = self.mode
        self.mode = mode
        self.runner.item_since_s = None
        if self._holds_on_entry(mode) and (previous is not mode or self.nav.target is None):
            self.nav.hold_here()
        if mode.behaviour is Behaviour.RTL:
            self.nav.start_rtl()
        if mode.behaviour is Behaviour.MISSION:
            self.runner.finished = False
            if self.mission.current_seq < self.FACTS.mission_start_seq:
                self.mission.set_current(self.FACTS.mission_start_seq)

    def set_mode(self, mode: Mode, now_s: float) -> int:
        """A mode change requested by a ground station; returns MAV_RESULT_*."""
        b = mode.behaviour
        if not self.estimate_valid(now_s) and mode.needs_position:
            return self._mode_refusal_without_position(mode)
        refusal = self._mode_refusal(mode, now_s)
        if refusal is not None:
            return refusal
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

    # ----------------------------------------------------------------- setpoints
    def setpoint_stream_ok(self, now_s: float, timeout_s: float) -> bool:
        """Whether an offboard setpoint arrived at most ``timeout_s`` [s] ago."""
        return now_s - self._last_sp_s <= timeout_s

    def _keep_setpoint(self, sp: Setpoint | None, now_s: float) -> None:
        self._last_sp = sp
        self._last_sp_s = now_s

    # ----------------------------------------------------------------- commands
    def arm(self, arm: bool, force: bool, now_s: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM; returns MAV_RESULT_*."""
        if not arm:
            if not self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if not self.landed and not force:
                return mavlink.MAV_RESULT_DENIED
            self._disarm()
            return mavlink.MAV_RESULT_ACCEPTED
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        refusal = self._arm_refusal(force, now_s)
        if refusal is not None:
            return refusal
        if not self.estimate_valid(now_s) and self.mode.needs_position and not force:
            return self._no_position_refusal()
        if not self.mode.can_arm and not force:
            return mavlink.MAV_RESULT_DENIED
        if self.mode.behaviour is Behaviour.MISSION and not self._mission_items():
            return mavlink.MAV_RESULT_DENIED
        if not self.body.state.on_ground and not force:
            return mavlink.MAV_RESULT_DENIED
        self.armed = True
        self._landed_since_s = now_s
        self._has_flown = False
        self._on_arm()
        self.nav.hold_here()
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self.failsafe_since_s = None
        self._on_disarm()

    def takeoff(self, alt_param_m: float, now_s: float) -> int:
        """MAV_CMD_NAV_TAKEOFF (param7: PX4 AMSL altitude or NaN; ArduPilot relative altitude)."""
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED
        refusal = self._takeoff_refusal(alt_param_m)
        if refusal is not None:
            return refusal
        self.failsafe_since_s = None
        self._start_takeoff(alt_param_m, now_s)
        return mavlink.MAV_RESULT_ACCEPTED

    def _start_takeoff(self, alt_param_m: float, now_s: float) -> None:
        n, e, _ = self.nav.pos()
        height_m = self._begin_takeoff(alt_param_m, now_s)
        self.nav.target = Target((n, e, -max(height_m, _MIN_TAKEOFF_M)), self.body.state.yaw_ned_rad)

    def land(self, now_s: float) -> int:
        """MAV_CMD_NAV_LAND."""
        self.failsafe_since_s = None
        self._enter(self.FACTS.role(Role.LAND), now_s)
        return mavlink.MAV_RESULT_ACCEPTED

    def rtl(self, now_s: float) -> int:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        self.failsafe_since_s = None
        self._enter(self.FACTS.role(Role.RTL), now_s)
        return mavlink.MAV_RESULT_ACCEPTED

    def start_mission(self, now_s: float) -> int:
        """MAV_CMD_MISSION_START."""
        return self.set_mode(self.FACTS.role(Role.MISSION), now_s)

    def change_speed(self, speed_mps: float) -> int:
        """MAV_CMD_DO_CHANGE_SPEED (param2 [m/s]; -1 keeps it)."""
        if speed_mps > 0 and math.isfinite(speed_mps):
            self.nav.cruise_override_mps = speed_mps
        elif speed_mps != -1:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------- step
    def step(self, now_s: float) -> Setpoint | None:
        """Apply failsafes and auto-disarm; return what the controller should track."""
        self._watch_links(now_s)
        if not self.armed:
            self.landed = self.body.state.on_ground
            return None
        self._check_failsafes(now_s)
        sp = self._behaviour_setpoint(now_s)
        wants_up = sp is not None and self.body.velocity_command(sp)[2] < -_WANTS_UP_MPS
        self.landed = self.body.state.on_ground and not wants_up
        if not self.landed:
            self._has_flown = True
            self._landed_since_s = None
        elif self._landed_since_s is None:
            self._landed_since_s = now_s
        delay = self._disarm_delay_s()
        if self._landed_since_s is not None and delay > 0 and now_s - self._landed_since_s >= delay:
            self._disarm()
        return sp if self.armed else None

    def _behaviour_setpoint(self, now_s: float) -> Setpoint | None:
        b = self.mode.behaviour
        nav = self.nav
        if b is Behaviour.OFFBOARD:
            return self._offboard_sp(now_s)
        if b is Behaviour.PILOT:
            return self._pilot_sp()
        if b is Behaviour.HOLD:
            on_ground = nav.landed_hold_sp() if self.landed else None
            return on_ground if on_ground is not None else nav.hold_sp()
        if b is Behaviour.TAKEOFF:
            if nav.takeoff_reached():
                self.mode = self.FACTS.role(Role.HOLD)
            return nav.hold_sp()
        if b is Behaviour.LAND:
            return nav.land_sp()
        if b is Behaviour.RTL:
            return nav.rtl_sp()
        return self.runner.setpoint(now_s)
