"""The interface of a firmware personality: what the shared autopilot logic asks each firmware.

:class:`~mavlink_bridge.sim.autopilot.AutopilotLogic` writes modes, arming,
take-off, hold, land, return, missions and auto-disarm once, and calls these
hooks where the firmwares differ; a personality
(:class:`~mavlink_bridge.sim.px4.Px4Autopilot`,
:class:`~mavlink_bridge.sim.arducopter.ArduCopterAutopilot`) answers them:

* its facts (modes, parameter encoding, mission conventions) and parameters;
* offboard / guided setpoints: which are accepted and what is flown;
* the take-off procedure, arming checks and refusal texts;
* link-loss failsafes (PX4 offboard loss and ``NAV_DLL_ACT``, ArduCopter's GCS failsafe);
* the navigation parameters (cruise and landing speed, return height, acceptance radius);
* the controller gains and the airframe's physics its parameters set (PX4: ``MPC_*`` gains,
  SIH's ``SIH_KDV`` / ``SIH_MASS``).

A hook with a body here is optional (its default is what a firmware without
that rule does).
"""

from __future__ import annotations

import abc
import math
from typing import ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.sim.firmware import Behaviour, FirmwareFacts, Mode
from mavlink_bridge.sim.navigator import NavParams
from mavlink_bridge.sim.params import ParamSpec
from mavlink_bridge.sim.vehicle import Airframe, AirframeModel, Gains, Limits, Setpoint


class Personality(abc.ABC):
    """What one firmware decides; every method is called by the shared autopilot logic."""

    FACTS: ClassVar[FirmwareFacts]
    """The firmware's modes, and its profile (every wire fact: ids, encoding, mission conventions)."""

    @classmethod
    @abc.abstractmethod
    def param_specs(cls, limits: Limits, system_id: int, airframe: AirframeModel) -> list[ParamSpec]:
        """The firmware's parameters, speed/acceleration defaults from the airframe's ``limits``
        (and the ``airframe``'s own, if it has any)."""

    @abc.abstractmethod
    def on_setpoint(self, sp: Setpoint, now_s: float) -> None:
        """A SET_POSITION_TARGET_* arrived (already converted to local NED)."""

    @abc.abstractmethod
    def _param_caps(self) -> tuple[float, float, float, float]:
        """Caps from parameters: horizontal and vertical speed [m/s], horizontal and vertical acceleration [m/s^2]."""

    @abc.abstractmethod
    def _offboard_sp(self, now_s: float) -> Setpoint | None:
        """What OFFBOARD (PX4) / GUIDED (ArduCopter) flies now."""

    @abc.abstractmethod
    def _begin_takeoff(self, alt_param_m: float, now_s: float) -> float:
        """Start a take-off from NAV_TAKEOFF's param7 (NaN from a mode change); returns the height [m]."""

    @abc.abstractmethod
    def _no_position_refusal(self) -> int:
        """MAV_RESULT_* (and STATUSTEXT) of arming without a position estimate."""

    @abc.abstractmethod
    def _disarm_delay_s(self) -> float:
        """How long [s] the vehicle may stay landed and armed before it disarms itself (<= 0: never)."""

    @abc.abstractmethod
    def nav_params(self) -> NavParams:
        """The navigation parameters in force (cruise and landing speed, return height, acceptance radius)."""

    def _param_gains(self) -> Gains:
        """The controller gains its parameters set (default: PX4's stock gains, no parameters)."""
        return Gains()

    def _param_airframe(self, model: AirframeModel) -> Airframe:
        """The physics of ``model`` as its parameters set (default: our point mass)."""
        return Airframe()

    def _reset_firmware(self, now_s: float) -> None:
        """Boot state of the personality's own bookkeeping."""
        return None

    def _watch_links(self, now_s: float) -> None:
        """Link watchdogs that run armed or not (GCS heartbeats)."""
        return None

    def _check_failsafes(self, now_s: float) -> None:
        """Failsafes and timeouts of an armed vehicle, before the setpoint is chosen."""
        return None

    def _mode_refusal(self, mode: Mode, now_s: float) -> int | None:
        """MAV_RESULT_* refusing a mode change the firmware would not make, else None."""
        return None

    def _mode_refusal_without_position(self, mode: Mode) -> int:
        """MAV_RESULT_* (and STATUSTEXT) of a mode change that needs the missing position estimate."""
        return mavlink.MAV_RESULT_DENIED

    def _arm_refusal(self, force: bool, now_s: float) -> int | None:
        """MAV_RESULT_* of a firmware-specific arming check that fails, else None."""
        return None

    def _takeoff_refusal(self, alt_param_m: float) -> int | None:
        """MAV_RESULT_* refusing NAV_TAKEOFF from an armed vehicle, else None."""
        return None

    def _holds_on_entry(self, mode: Mode) -> bool:
        """Whether entering ``mode`` makes the current position the target."""
        return mode.behaviour in (Behaviour.HOLD, Behaviour.PILOT, Behaviour.RTL)

    def _on_arm(self) -> None:
        """The vehicle was just armed."""
        return None

    def _on_disarm(self) -> None:
        """The vehicle was just disarmed."""
        return None

    def on_heartbeat(self, system_id: int, mav_type: int, now_s: float) -> None:
        """A HEARTBEAT from ``system_id`` of MAV_TYPE ``mav_type`` arrived."""
        return None

    def mode_from_set_mode(self, custom: float, sub: float) -> Mode | None:
        """The mode DO_SET_MODE param2 (and param3) ask for, if the firmware has it."""
        if not math.isfinite(custom):
            return None
        return self.FACTS.mode_by_custom(int(custom))
