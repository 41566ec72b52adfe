"""The ArduCopter personality: GUIDED rules, take-off, pilot modes, the GCS failsafe, parameters.

* GUIDED ignores position targets until the vehicle is armed and has taken
  off with ``MAV_CMD_NAV_TAKEOFF``; the motors spool up for
  ``TAKEOFF_SPOOL_S`` before it leaves the ground, and a target that arrives
  while it is still landed *replaces* the take-off
  (``ModeGuided::set_destination_posvelaccel``): the position controller only
  idles the motors on the ground and the vehicle auto-disarms after
  ``DISARM_DELAY`` (measured on ArduCopter 4.7 SITL). Targets follow
  :mod:`mavlink_bridge.sim.guided`; after ``GUID_TIMEOUT`` a velocity target
  stops the vehicle where it is, a position + velocity target keeps the
  position it had been advanced to and drops the feedforward.
* The GCS failsafe (``failsafe_gcs_check``/``failsafe_gcs_on_event`` in
  ``ArduCopter/events.cpp``): once a heartbeat from ``MAV_GCS_SYSID`` was
  seen, ``FS_GCS_TIMEOUT`` seconds without one trigger ``FS_GCS_ENABLE``'s
  action (1, 2, 3, 4, 6: RTL; 5: LAND; 7: BRAKE) unless landed (disarm),
  landing with ``FS_OPTIONS`` bit 3, in AUTO with bit 1, or in a pilot mode
  with bit 4.
* Arming is refused with ``FRAME_CLASS`` 0 (COMMAND_ACK FAILED, STATUSTEXT
  "Arm: Motors: Check frame class and type").
* The pilot modes (STABILIZE, ACRO, ALT_HOLD, LOITER, POSHOLD) take the climb
  rate from the throttle stick; there is no RC, so the stick is low and an
  airborne vehicle descends at ``PILOT_SPEED_DN`` (0: ``PILOT_SPEED_UP``,
  2.5 m/s) to the ground (SITL: "Hit ground at 2.01 m/s"). BRAKE holds.
* Item 0 of a mission is home; AUTO starts at item 1.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.sim.autopilot import AutopilotLogic, statustext
from mavlink_bridge.sim.firmware import ARDUCOPTER_FACTS, Behaviour, Mode, Role
from mavlink_bridge.sim.guided import advanced, guided_target, is_position_only
from mavlink_bridge.sim.navigator import NavParams, Target
from mavlink_bridge.sim.params import ParamSpec
from mavlink_bridge.sim.vehicle import AirframeModel, Limits, Setpoint

TAKEOFF_SPOOL_S = 0.5
"""Motor spool-up after NAV_TAKEOFF before the climb (MOT_SPOOL_TIME default) [s]."""

NEED_POSITION_TEXT = "Arm: Need Position Estimate"
FRAME_CHECK_TEXT = "Arm: Motors: Check frame class and type"

FS_OPTIONS_GCS_CONTINUE_IF_AUTO = 1 << 1
FS_OPTIONS_CONTINUE_IF_LANDING = 1 << 3
FS_OPTIONS_GCS_CONTINUE_IF_PILOT_CONTROL = 1 << 4

_FS_GCS_LAND = 5
_FS_GCS_BRAKE = 7
_LAND_DISARM_S = 1.0
"""ArduCopter disarms this soon [s] after a LAND touchdown."""
_NO_CAP = 1e9


class ArduCopterAutopilot(AutopilotLogic):
    """ArduCopter 4.7 (a configured quad X) as a ground station sees it."""

    FACTS = ARDUCOPTER_FACTS

    @classmethod
    def param_specs(cls, limits: Limits, system_id: int, airframe: AirframeModel) -> list[ParamSpec]:
        """ArduCopter's parameters; the WPNAV_* speed/acceleration caps default to the airframe's ``limits``.

        As the project's SITL parameters (sitl_configs/ardupilot_copter.parm): a configured
        quad X with the GCS failsafe on (the firmware's own defaults are 0 for all three).
        """
        vxy = max(limits.max_velocity_mps[:2])
        vz = limits.max_velocity_mps[2]
        axy = max(limits.max_acceleration_mps2[:2])
        return [
            ParamSpec("SYSID_THISMAV", system_id, is_int=True, lo=1, hi=255),
            ParamSpec("MAV_GCS_SYSID", 255, is_int=True, lo=1, hi=255),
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

    def _reset_firmware(self, now_s: float) -> None:
        self._gcs_seen_s: float | None = None
        self._gcs_failsafe = False
        self._guided_airborne = False
        self._guided_takeoff_s = -math.inf
        self._guided_grounded = False

    # ----------------------------------------------------------------- navigation parameters [cm, cm/s]
    def _param_caps(self) -> tuple[float, float, float, float]:
        vz = min(self._p("WPNAV_SPEED_UP"), self._p("WPNAV_SPEED_DN")) / 100.0
        return _NO_CAP, vz, self._p("WPNAV_ACCEL") / 100.0, _NO_CAP

    def nav_params(self) -> NavParams:
        """WPNAV_SPEED, LAND_SPEED, RTL_ALT, WPNAV_RADIUS (ArduPilot's cm and cm/s, in m and m/s)."""
        p = self._p
        return NavParams(p("WPNAV_SPEED") / 100.0, p("LAND_SPEED") / 100.0, p("RTL_ALT") / 100.0,
                         p("WPNAV_RADIUS") / 100.0)

    # ----------------------------------------------------------------- modes and arming
    def _holds_on_entry(self, mode: Mode) -> bool:
        return mode.behaviour is Behaviour.OFFBOARD or super()._holds_on_entry(mode)

    def _mode_refusal_without_position(self, mode: Mode) -> int:
        self.outbox.append(statustext(f"Mode change to {mode.name} failed: requires position"))
        return mavlink.MAV_RESULT_FAILED

    def _arm_refusal(self, force: bool, now_s: float) -> int | None:
        if int(self._p("FRAME_CLASS")) == 0 and not force:
            self.outbox.append(statustext(FRAME_CHECK_TEXT, mavlink.MAV_SEVERITY_CRITICAL))
            return mavlink.MAV_RESULT_FAILED
        return None

    def _no_position_refusal(self) -> int:
        self.outbox.append(statustext(NEED_POSITION_TEXT, mavlink.MAV_SEVERITY_CRITICAL))
        return mavlink.MAV_RESULT_FAILED

    def _on_arm(self) -> None:
        self._guided_airborne = False
        self._guided_grounded = False

    def _on_disarm(self) -> None:
        self._guided_airborne = False

    def _disarm_delay_s(self) -> float:
        if self.mode.behaviour is Behaviour.LAND and self._has_flown:
            return _LAND_DISARM_S
        return self._p("DISARM_DELAY")

    def _pilot_sp(self) -> Setpoint:
        down_cm_s = self._p("PILOT_SPEED_DN") or self._p("PILOT_SPEED_UP")
        return self.nav.pilot_sp(down_cm_s / 100.0)

    # ----------------------------------------------------------------- take-off and GUIDED
    def _takeoff_refusal(self, alt_param_m: float) -> int | None:
        if self.mode.behaviour is not Behaviour.OFFBOARD or not self.landed:
            return mavlink.MAV_RESULT_DENIED
        if not math.isfinite(alt_param_m) or alt_param_m <= 0:
            return mavlink.MAV_RESULT_DENIED
        return None

    def _begin_takeoff(self, alt_param_m: float, now_s: float) -> float:
        self._guided_airborne = True
        self._guided_grounded = False
        self._guided_takeoff_s = now_s
        return alt_param_m

    def on_setpoint(self, sp: Setpoint, now_s: float) -> None:
        """Followed in GUIDED once the take-off is under way; one while landed replaces the take-off."""
        self.counters["setpoints"] += 1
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
        guided = guided_target(sp, (float(v[0]), float(v[1]), float(v[2])))
        if guided is None:
            # ArduCopter: "input is not valid so stop" (GUIDED re-initialised where it is).
            self.counters["setpoints_ignored"] += 1
            self._last_sp = None
            self.nav.hold_here()
            return
        if guided.pos_ned_m is not None:
            self.nav.target = Target(guided.pos_ned_m, guided.yaw_ned_rad)
        self._keep_setpoint(guided, now_s)

    def _offboard_sp(self, now_s: float) -> Setpoint | None:
        spooling = now_s - self._guided_takeoff_s < TAKEOFF_SPOOL_S
        if not self._guided_airborne or self._guided_grounded or (spooling and self.landed):
            if self.landed:
                n, e, _ = self.nav.pos()
                return Setpoint(pos_ned_m=(n, e, 0.0))
            return self.nav.hold_sp()
        sp = self._last_sp
        if sp is None or is_position_only(sp):
            return self.nav.hold_sp()  # position target (or none): fly there and hold
        return advanced(sp, now_s - self._last_sp_s)

    def _check_failsafes(self, now_s: float) -> None:
        """GUID_TIMEOUT: a velocity target stops here; a position + velocity target keeps its advanced position."""
        sp = self._last_sp
        if self.mode.behaviour is not Behaviour.OFFBOARD or sp is None or is_position_only(sp):
            return
        timeout = self._p("GUID_TIMEOUT")
        if self.setpoint_stream_ok(now_s, timeout):
            return
        if sp.pos_ned_m is None:
            self._last_sp = None
            self.nav.hold_here()
            return
        held = advanced(sp, timeout)
        assert held.pos_ned_m is not None
        self._keep_setpoint(Setpoint(pos_ned_m=held.pos_ned_m, yaw_ned_rad=sp.yaw_ned_rad), now_s)
        self.nav.target = Target(held.pos_ned_m, sp.yaw_ned_rad)

    # ----------------------------------------------------------------- GCS failsafe
    def on_heartbeat(self, system_id: int, mav_type: int, now_s: float) -> None:
        """The GCS failsafe watches heartbeats from ``MAV_GCS_SYSID``, whatever their type."""
        if system_id == int(self._p("MAV_GCS_SYSID")):
            self._gcs_seen_s = now_s

    def _watch_links(self, now_s: float) -> None:
        action = int(self._p("FS_GCS_ENABLE"))
        if action == 0 or self._gcs_seen_s is None:
            return
        if now_s - self._gcs_seen_s <= self._p("FS_GCS_TIMEOUT"):
            if self._gcs_failsafe:
                self._gcs_failsafe = False
                self.outbox.append(statustext("GCS Failsafe Cleared"))
            return
        if self._gcs_failsafe:
            return
        self._gcs_failsafe = True
        self.counters["gcs_failsafes"] += 1
        continuing = self._gcs_failsafe_continues()
        if continuing is not None:
            self.outbox.append(statustext(continuing))
            return
        if self.landed:
            self._disarm()
            self.outbox.append(statustext("GCS Failsafe - Disarming"))
            return
        self.outbox.append(statustext("GCS Failsafe"))
        if action == _FS_GCS_LAND:
            target = self.FACTS.role(Role.LAND)
        elif action == _FS_GCS_BRAKE:
            target = self.FACTS.role(Role.HOLD)
        else:  # 1, 2 (old "continue mission", now RTL), 3/4 (SmartRTL: not simulated -> RTL), 6
            target = self.FACTS.role(Role.RTL)
        self._enter(target, now_s)

    def _gcs_failsafe_continues(self) -> str | None:
        """The STATUSTEXT of a GCS failsafe that changes nothing (disarmed, or FS_OPTIONS says go on), else None."""
        if not self.armed:
            return "GCS Failsafe"
        if self.landed:
            return None
        options = int(self._p("FS_OPTIONS"))
        if self.mode.behaviour is Behaviour.LAND and options & FS_OPTIONS_CONTINUE_IF_LANDING:
            return "GCS Failsafe - Continuing Landing"
        if self.mode.behaviour is Behaviour.MISSION and options & FS_OPTIONS_GCS_CONTINUE_IF_AUTO:
            return "GCS Failsafe - Continuing Auto Mode"
        if self.mode.behaviour is Behaviour.PILOT and options & FS_OPTIONS_GCS_CONTINUE_IF_PILOT_CONTROL:
            return "GCS Failsafe - Continuing Pilot Control"
        return None
