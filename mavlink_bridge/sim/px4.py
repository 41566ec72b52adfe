"""The PX4 personality: OFFBOARD rules, AUTO take-off, PX4's failsafes and parameters.

* OFFBOARD is accepted as soon as a setpoint arrived less than
  ``COM_OF_LOSS_T`` ago (``HealthAndArmingChecks/checks/offboardCheck.cpp``):
  MAVSDK's ``set_position_ned`` then at once ``offboard.start()`` works.
  If setpoints then stop for longer than ``COM_OF_LOSS_T`` it fails safe: it
  holds (AUTO.LOITER) for ``COM_FAIL_ACT_T`` seconds and then takes the
  ``COM_OBL_RC_ACT`` action (default here 4, land).
* Non-finite setpoint fields are "not controlled" (``mavlink_receiver``); a
  setpoint that leaves an axis with no finite target, or gives only one of
  x/y, is invalid and PX4's position controller stops and waits
  (``PositionControl::_inputValid``, ``generateFailsafeSetpoint``): zero
  velocity where it is.
* NAV_TAKEOFF param7 is an AMSL altitude (NaN: ``MIS_TAKEOFF_ALT``); the
  vehicle climbs in AUTO.TAKEOFF and holds (AUTO.LOITER) when there.
* Auto-disarm: ``COM_DISARM_LAND`` after landing, ``COM_DISARM_PRFLT`` if it never flew.
* The position controller's gains are its parameters (``MPC_XY_P``, ``MPC_Z_P``,
  ``MPC_XY_VEL_P_ACC``, ``MPC_XY_VEL_I_ACC``, ``MPC_Z_VEL_P_ACC``, ``MPC_Z_VEL_I_ACC``,
  ``MC_YAW_P``; PX4's defaults and ranges), so ``sitl_configs/px4_sih.params`` means the
  same here as on SIH. With the SIH airframe it also has ``SIH_KDV`` and ``SIH_MASS``
  and flies with SIH's drag ``SIH_KDV / SIH_MASS`` [1/s].
"""

from __future__ import annotations

import enum
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.autopilots import Px4Modes, px4_custom_mode
from mavlink_bridge.modes import FlightMode
from mavlink_bridge.sim.autopilot import AutopilotLogic, statustext
from mavlink_bridge.sim.firmware import PX4_FACTS, Behaviour, Mode, Role
from mavlink_bridge.sim.navigator import NavParams
from mavlink_bridge.sim.params import ParamSpec
from mavlink_bridge.sim.vehicle import Airframe, AirframeModel, Gains, Limits, Setpoint

NO_POSITION_TEXT = "Preflight Fail: No valid global position estimate"
NO_GCS_TEXT = "Preflight Fail: No connection to the ground control station"
"""PX4's text; STATUSTEXT carries its first 50 characters."""

DLL_EXCEPT_MISSION = 1 << 0
DLL_EXCEPT_AUTO_MODES = 1 << 1
DLL_EXCEPT_OFFBOARD = 1 << 2


class FailsafeAction(enum.IntEnum):
    """A failsafe reaction, in PX4's order of severity (``FailsafeBase::Action``: the worse one wins)."""

    HOLD = 1
    RTL = 2
    LAND = 3
    DISARM = 4


_OFFBOARD_LOSS_ACTIONS = {3: FailsafeAction.RTL, 4: FailsafeAction.LAND, 6: FailsafeAction.DISARM,
                          7: FailsafeAction.DISARM}
"""COM_OBL_RC_ACT: 3 return, 4 land, 6 terminate, 7 disarm; 0-2 (position, altitude, manual: no RC) and 5 hold."""

_GAIN_PARAMS: tuple[tuple[str, str, float, float], ...] = (
    ("MPC_XY_P", "pos_xy", 0.0, 2.0),
    ("MPC_Z_P", "pos_z", 0.1, 1.5),
    ("MPC_XY_VEL_P_ACC", "vel_p_xy", 1.2, 5.0),
    ("MPC_XY_VEL_I_ACC", "vel_i_xy", 0.0, 60.0),
    ("MPC_Z_VEL_P_ACC", "vel_p_z", 2.0, 15.0),
    ("MPC_Z_VEL_I_ACC", "vel_i_z", 0.2, 3.0),
    ("MC_YAW_P", "yaw_p", 0.0, 5.0),
)
"""(parameter, ``Gains`` field, min, max): PX4's ranges (``etc/extras/parameters.json`` of the SITL
build); the defaults are ``Gains()``'s, PX4's own."""

SIH_MIN_MASS_KG = 0.01
"""Lowest ``SIH_MASS`` [kg] the simulator takes: PX4 states 0 as its minimum, but drag per mass
needs a mass (the SIH airframe's default is 1 kg)."""

_DLL_ACTIONS = {1: FailsafeAction.HOLD, 2: FailsafeAction.RTL, 3: FailsafeAction.LAND, 5: FailsafeAction.DISARM,
                6: FailsafeAction.DISARM}
"""NAV_DLL_ACT (``gcs_connection_loss_failsafe_mode``): 0 disabled (PX4's default), 1 hold, 2 return,
3 land, 5 terminate (motors off: simulated as a disarm), 6 disarm; 7 (hold, no failsafe) does nothing."""



def _valid(sp: Setpoint) -> bool:
    """PX4 ``PositionControl::_inputValid``: every axis has a finite target; x and y positions come in pairs."""
    def finite(vec: tuple[float, float, float] | None, i: int) -> bool:
        return vec is not None and math.isfinite(vec[i])

    if not all(finite(sp.pos_ned_m, i) or finite(sp.vel_ned_mps, i) or finite(sp.acc_ned_mps2, i) for i in range(3)):
        return False
    return finite(sp.pos_ned_m, 0) == finite(sp.pos_ned_m, 1)


class Px4Autopilot(AutopilotLogic):
    """PX4 (multicopter, main after 1.16) as a ground station sees it."""

    FACTS = PX4_FACTS

    @classmethod
    def param_specs(cls, limits: Limits, system_id: int, airframe: AirframeModel) -> list[ParamSpec]:
        """PX4's parameters; the MPC_* speed/acceleration caps default to the airframe's ``limits``,
        the controller gains to PX4's; the SIH airframe adds SIH_KDV [N/(m/s)] and SIH_MASS [kg]."""
        stock = Gains()
        gains = [ParamSpec(name, getattr(stock, field), lo=lo, hi=hi) for name, field, lo, hi in _GAIN_PARAMS]
        sih = [ParamSpec("SIH_KDV", 1.0, lo=0.0), ParamSpec("SIH_MASS", 1.0, lo=SIH_MIN_MASS_KG)] \
            if airframe is AirframeModel.SIH else []
        return cls._core_params(limits, system_id) + gains + sih

    @staticmethod
    def _core_params(limits: Limits, system_id: int) -> list[ParamSpec]:
        vxy = max(limits.max_velocity_mps[:2])
        vz = limits.max_velocity_mps[2]
        axy = max(limits.max_acceleration_mps2[:2])
        az = limits.max_acceleration_mps2[2]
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
            ParamSpec("NAV_DLL_ACT", 0, is_int=True, lo=0, hi=7),
            ParamSpec("COM_DL_LOSS_T", 10, is_int=True, lo=5, hi=300),
            ParamSpec("COM_DLL_EXCEPT", 0, is_int=True, lo=0, hi=31),
        ]

    def mode_from_set_mode(self, custom: float, sub: float) -> Mode | None:
        """DO_SET_MODE param2/param3 are PX4's main and sub mode (AUTO without a sub mode: hold)."""
        if not math.isfinite(custom):
            return None
        main = int(custom)
        sub_i = int(sub) if math.isfinite(sub) else 0
        table = self.FACTS.profile.modes
        assert isinstance(table, Px4Modes)
        hold_main, hold_sub = table.requests[FlightMode.HOLD]
        if main == hold_main and sub_i == 0:
            sub_i = hold_sub
        return self.FACTS.mode_by_custom(px4_custom_mode(main, sub_i))

    # ----------------------------------------------------------------- navigation parameters
    def _param_caps(self) -> tuple[float, float, float, float]:
        vz = min(self._p("MPC_Z_VEL_MAX_UP"), self._p("MPC_Z_VEL_MAX_DN"))
        return self._p("MPC_XY_VEL_MAX"), vz, self._p("MPC_ACC_HOR_MAX"), self._p("MPC_ACC_UP_MAX")

    def nav_params(self) -> NavParams:
        """MPC_XY_CRUISE, MPC_LAND_SPEED, RTL_RETURN_ALT, NAV_ACC_RAD (all SI already)."""
        p = self._p
        return NavParams(p("MPC_XY_CRUISE"), p("MPC_LAND_SPEED"), p("RTL_RETURN_ALT"), p("NAV_ACC_RAD"))

    def _param_gains(self) -> Gains:
        """The MPC_* position-controller gains and MC_YAW_P."""
        return Gains(**{field: self._p(name) for name, field, _, _ in _GAIN_PARAMS})

    def _param_airframe(self, model: AirframeModel) -> Airframe:
        """SIH: linear drag SIH_KDV / SIH_MASS [1/s] (``sih.cpp``: drag force -KDV * v); else ours."""
        if model is AirframeModel.SIH:
            return Airframe(drag_per_s=self._p("SIH_KDV") / self._p("SIH_MASS"))
        return Airframe()

    # ----------------------------------------------------------------- modes, setpoints, take-off
    def _mode_refusal(self, mode: Mode, now_s: float) -> int | None:
        if mode.behaviour is Behaviour.OFFBOARD and not self.setpoint_stream_ok(now_s, self._p("COM_OF_LOSS_T")):
            return mavlink.MAV_RESULT_DENIED
        return None

    def on_setpoint(self, sp: Setpoint, now_s: float) -> None:
        """Kept for OFFBOARD; an invalid one becomes "stop and wait" (zero velocity, counted)."""
        self.counters["setpoints"] += 1
        if not _valid(sp):
            self.counters["setpoints_invalid"] += 1
            sp = Setpoint(vel_ned_mps=(0.0, 0.0, 0.0), yaw_ned_rad=sp.yaw_ned_rad)
        self._keep_setpoint(sp, now_s)

    def _offboard_sp(self, now_s: float) -> Setpoint | None:
        return self._last_sp

    def _begin_takeoff(self, alt_param_m: float, now_s: float) -> float:
        self.mode = self.FACTS.role(Role.TAKEOFF)
        if math.isfinite(alt_param_m):
            return alt_param_m - self.geo.alt_amsl_m
        return self._p("MIS_TAKEOFF_ALT")

    def _no_position_refusal(self) -> int:
        self.outbox.append(statustext(NO_POSITION_TEXT, mavlink.MAV_SEVERITY_CRITICAL))
        return mavlink.MAV_RESULT_TEMPORARILY_REJECTED

    def _on_disarm(self) -> None:
        if self.mode.behaviour in (Behaviour.LAND, Behaviour.TAKEOFF):
            self.mode = self.FACTS.role(Role.HOLD)

    def mission_finished(self) -> None:
        """The last mission item is done: PX4 switches to hold."""
        self._enter(self.FACTS.role(Role.HOLD), 0.0)

    def _disarm_delay_s(self) -> float:
        return self._p("COM_DISARM_LAND") if self._has_flown else self._p("COM_DISARM_PRFLT")

    # ----------------------------------------------------------------- failsafes
    def _reset_firmware(self, now_s: float) -> None:
        self._pending_action: FailsafeAction | None = None
        self._gcs_heard_s: float | None = None
        self._gcs_lost = True
        """PX4 boots with ``gcs_connection_lost`` set: no GCS heartbeat yet."""
        self._dll_failsafe_done = False

    def _check_failsafes(self, now_s: float) -> None:
        if self.mode.behaviour is Behaviour.OFFBOARD and not self.setpoint_stream_ok(now_s, self._p("COM_OF_LOSS_T")):
            self.counters["failsafes"] += 1
            action = _OFFBOARD_LOSS_ACTIONS.get(int(self._p("COM_OBL_RC_ACT")), FailsafeAction.HOLD)
            self._start_failsafe(action, "Failsafe: offboard signal lost, holding", now_s)
        since = self.failsafe_since_s
        if since is None or self._pending_action is None:
            self._pending_action = None  # none started, or a command took over
        elif self.mode is self.FACTS.role(Role.HOLD) and now_s - since >= self._p("COM_FAIL_ACT_T"):
            self._take_action(self._pending_action, now_s)

    def _start_failsafe(self, action: FailsafeAction, text: str, now_s: float) -> None:
        """Hold for COM_FAIL_ACT_T, then ``action`` (the worse one if a failsafe is already pending).

        As PX4's failsafe framework: the hold-then-act delay, and disarm / terminate at once.
        """
        self.outbox.append(statustext(text))
        if action is FailsafeAction.DISARM:
            self._take_action(action, now_s)
            return
        if self._pending_action is None or self.failsafe_since_s is None:
            self._enter(self.FACTS.role(Role.HOLD), now_s)
            self.failsafe_since_s = now_s
            self._pending_action = action
        else:
            self._pending_action = max(self._pending_action, action)

    def _take_action(self, action: FailsafeAction, now_s: float) -> None:
        self.failsafe_since_s = None
        self._pending_action = None
        if action is FailsafeAction.RTL:
            self._enter(self.FACTS.role(Role.RTL), now_s)
        elif action is FailsafeAction.LAND:
            self._enter(self.FACTS.role(Role.LAND), now_s)
        elif action is FailsafeAction.DISARM:
            self._disarm()
        self.outbox.append(statustext(f"Failsafe activated: {action.name.lower()}"))

    # ----------------------------------------------------------------- GCS connection (NAV_DLL_ACT)
    def on_heartbeat(self, system_id: int, mav_type: int, now_s: float) -> None:
        """A HEARTBEAT of MAV_TYPE_GCS from anyone is the GCS link (``Commander::dataLinkCheck``)."""
        if mav_type != mavlink.MAV_TYPE_GCS:
            return
        if self._gcs_lost:
            self._gcs_lost = False
            self._dll_failsafe_done = False
            if self._gcs_heard_s is not None:
                self.outbox.append(statustext("GCS connection regained", mavlink.MAV_SEVERITY_INFO))
        self._gcs_heard_s = now_s

    def _watch_links(self, now_s: float) -> None:
        """After COM_DL_LOSS_T [s] without a GCS heartbeat the link is lost; armed, NAV_DLL_ACT acts."""
        heard = self._gcs_heard_s
        if not self._gcs_lost and heard is not None and now_s - heard > self._p("COM_DL_LOSS_T"):
            self._gcs_lost = True
            self.outbox.append(statustext("Connection to ground control station lost"))
        action = _DLL_ACTIONS.get(int(self._p("NAV_DLL_ACT")))
        if not self._gcs_lost or self._dll_failsafe_done or action is None or not self.armed:
            return
        if self._dll_loss_ignored():
            return
        self._dll_failsafe_done = True
        self.counters["gcs_failsafes"] += 1
        self._start_failsafe(action, "Failsafe: no connection to the GCS", now_s)

    def _dll_loss_ignored(self) -> bool:
        """``Failsafe::checkStateAndMode``: never while landing; COM_DLL_EXCEPT excepts mission, auto modes, offboard."""
        b = self.mode.behaviour
        if b is Behaviour.LAND:
            return True
        except_mask = int(self._p("COM_DLL_EXCEPT"))
        if b is Behaviour.MISSION:
            return bool(except_mask & DLL_EXCEPT_MISSION)
        if b is Behaviour.OFFBOARD:
            return bool(except_mask & DLL_EXCEPT_OFFBOARD)
        if self.mode.name.startswith("AUTO."):
            return bool(except_mask & DLL_EXCEPT_AUTO_MODES)
        return False

    def _arm_refusal(self, force: bool, now_s: float) -> int | None:
        """``rcAndDataLinkChecks``: with NAV_DLL_ACT > 0 arming needs a GCS link."""
        if self._gcs_lost and int(self._p("NAV_DLL_ACT")) > 0 and not force:
            self.outbox.append(statustext(NO_GCS_TEXT, mavlink.MAV_SEVERITY_CRITICAL))
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        return None
