"""A multirotor as a point mass with a PX4-like cascaded position controller.

Everything here is in the vehicle-local NED frame (x north, y east, z down
[m]) whose origin is the vehicle's home on the ground: ``z = 0`` is ground
level and the vehicle cannot go below it.

The controller follows PX4's ``mc_pos_control`` structure: a P loop on
position gives a velocity command (plus the setpoint's velocity as
feedforward), saturated per axis at the velocity limits; a PI loop on velocity
gives an acceleration command (plus the setpoint's acceleration as
feedforward), saturated per axis at the acceleration limits. The airframe
reaches the commanded acceleration through a first-order lag (motor and
attitude dynamics) and feels linear drag against the air, so steady wind and
gusts push it off track and the integrator must work against them. Gravity is
compensated by thrust and is not modelled, except that a disarmed vehicle in
the air falls.

The controller acts on the autopilot's position *estimate*: the truth plus
``PointMass.estimate_error_ned_m`` (zero unless the fault model sets it), so
with an estimate error the true vehicle settles at setpoint - error, as a real
autopilot does. On the ground the vertical part of the error is not applied
(:attr:`PointMass.estimated_pos_ned_m`).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fleet_types import wrap_angle

GRAVITY_MPS2 = 9.80665
_MAX_SUBSTEP_S = 0.01
_GROUND_M = -1e-3
"""Below this local z [m; down] the vehicle is off the ground (:attr:`State.on_ground`)."""


def _estimate(pos: Sequence[float], error: Sequence[float]) -> list[float]:
    """The estimated position [m; NED]: ``pos`` (the truth) plus ``error``, but no height error on
    the ground (the land detector knows the vehicle stands there)."""
    return [pos[0] + error[0], pos[1] + error[1], pos[2] + (error[2] if pos[2] < _GROUND_M else 0.0)]

MAX_SPEED_MPS = 100.0
"""Physical bound on each velocity component [m/s]: no multirotor goes faster, so
an absurd impulse or gust saturates here instead of overflowing the telemetry."""

MAX_EXTERNAL_ACC_MPS2 = 100.0
"""Physical bound on each component of an external (gust) acceleration [m/s^2]."""

STATIC_FRICTION_MPS2 = 0.6 * GRAVITY_MPS2
"""Horizontal acceleration [m/s^2] that static friction (coefficient 0.6) holds on
the ground: a parked vehicle does not slide in wind below about 20 m/s."""


@dataclass(frozen=True)
class Limits:
    """Per-axis bounds of the controller [NED axes].

    Attributes:
        max_velocity_mps: |v| bound for north, east, down [m/s].
        max_acceleration_mps2: |a| bound for north, east, down [m/s^2].
        max_yaw_rate_rps: yaw rate bound [rad/s].
    """

    max_velocity_mps: tuple[float, float, float] = (5.0, 5.0, 3.0)
    max_acceleration_mps2: tuple[float, float, float] = (4.0, 4.0, 3.0)
    max_yaw_rate_rps: float = math.radians(60.0)

    def __post_init__(self) -> None:
        for name in ("max_velocity_mps", "max_acceleration_mps2"):
            vals = getattr(self, name)
            if len(vals) != 3 or not all(v > 0 and math.isfinite(v) for v in vals):
                raise ValueError(f"Limits.{name} must be three positive numbers, got {vals!r}")

    @classmethod
    def from_enu(
        cls, max_velocity_enu_mps: tuple[float, float, float], max_acceleration_enu_mps2: tuple[float, float, float]
    ) -> Limits:
        """Limits given per ENU axis (x east, y north, z up), as a scenario vehicle states them."""
        v = max_velocity_enu_mps
        a = max_acceleration_enu_mps2
        return cls((v[1], v[0], v[2]), (a[1], a[0], a[2]))

    def capped(self, speed_xy_mps: float, speed_z_mps: float, acc_xy_mps2: float, acc_z_mps2: float) -> Limits:
        """These limits lowered to horizontal/vertical caps [m/s, m/s^2] (never below 1 mm/s, 1 mm/s^2)."""
        caps_v = (speed_xy_mps, speed_xy_mps, speed_z_mps)
        caps_a = (acc_xy_mps2, acc_xy_mps2, acc_z_mps2)
        v, a = self.max_velocity_mps, self.max_acceleration_mps2
        return Limits(
            (max(1e-3, min(v[0], caps_v[0])), max(1e-3, min(v[1], caps_v[1])), max(1e-3, min(v[2], caps_v[2]))),
            (max(1e-3, min(a[0], caps_a[0])), max(1e-3, min(a[1], caps_a[1])), max(1e-3, min(a[2], caps_a[2]))),
            self.max_yaw_rate_rps,
        )


@dataclass(frozen=True)
class Gains:
    """Controller gains, PX4's defaults (the PX4 personality reads them from its parameters).

    Attributes:
        pos_xy, pos_z: position P gains, ``MPC_XY_P``, ``MPC_Z_P`` [(m/s)/m].
        vel_p_xy, vel_p_z: velocity P gains, ``MPC_XY_VEL_P_ACC``, ``MPC_Z_VEL_P_ACC`` [(m/s^2)/(m/s)].
        vel_i_xy, vel_i_z: velocity I gains, ``MPC_XY_VEL_I_ACC``, ``MPC_Z_VEL_I_ACC`` [(m/s^2)/m].
        yaw_p: heading P gain, ``MC_YAW_P`` [(rad/s)/rad].
    """

    pos_xy: float = 0.95
    pos_z: float = 1.0
    vel_p_xy: float = 1.8
    vel_i_xy: float = 0.4
    vel_p_z: float = 4.0
    vel_i_z: float = 2.0
    yaw_p: float = 2.8


class AirframeModel(enum.Enum):
    """Which airframe a simulated vehicle flies.

    DEFAULT: our point mass with light drag (``Airframe()``: 0.15/s), either firmware.
    SIH: PX4's simulator-in-hardware quadrotor (``10040_sihsim_quadx``), PX4 only: linear
    drag ``SIH_KDV / SIH_MASS`` (1 N/(m/s) on 1 kg by default: 1/s), which PX4's
    position controller does not know, so it follows a moving setpoint late.
    """

    DEFAULT = "default"
    SIH = "sih"


@dataclass(frozen=True)
class Airframe:
    """Physical constants of the point mass.

    Attributes:
        accel_lag_s: time constant of reaching a commanded acceleration [s].
        drag_per_s: linear drag coefficient against the air [1/s] (SIH: ``SIH_KDV / SIH_MASS``).
    """

    accel_lag_s: float = 0.05
    drag_per_s: float = 0.15

    def __post_init__(self) -> None:
        if not (self.accel_lag_s > 0 and math.isfinite(self.accel_lag_s)):
            raise ValueError(f"Airframe.accel_lag_s must be a positive number of seconds, got {self.accel_lag_s!r}")
        if not (self.drag_per_s >= 0 and math.isfinite(self.drag_per_s)):
            raise ValueError(f"Airframe.drag_per_s must be a non-negative number per second, got {self.drag_per_s!r}")


@dataclass(frozen=True)
class Setpoint:
    """One control target [vehicle-local NED]; any part may be absent.

    Attributes:
        pos_ned_m: position target [m], or None for velocity control.
        vel_ned_mps: velocity target/feedforward [m/s], or None.
        acc_ned_mps2: acceleration feedforward [m/s^2], or None.
        yaw_ned_rad: heading target [rad; 0 north, clockwise], or None to keep it.
        max_speed_xy_mps: cap on the horizontal speed command [m/s] (cruise
            speed of autopilot-generated targets), or None.

    A NaN component of a vector leaves that axis uncontrolled by that vector
    (MAVLink type masks are per axis).
    """

    pos_ned_m: tuple[float, float, float] | None = None
    vel_ned_mps: tuple[float, float, float] | None = None
    acc_ned_mps2: tuple[float, float, float] | None = None
    yaw_ned_rad: float | None = None
    max_speed_xy_mps: float | None = None


@dataclass
class State:
    """Mutable physical state [vehicle-local NED]."""

    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel_ned_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acc_ned_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_ned_rad: float = 0.0
    yaw_rate_rps: float = 0.0

    @property
    def on_ground(self) -> bool:
        """Whether the vehicle touches the ground (z = 0 is ground level)."""
        return bool(self.pos_ned_m[2] >= _GROUND_M)

    @property
    def attitude_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) [rad] of a multirotor producing the current acceleration."""
        a = self.acc_ned_mps2
        c, s = math.cos(self.yaw_ned_rad), math.sin(self.yaw_ned_rad)
        a_fwd = a[0] * c + a[1] * s
        a_right = -a[0] * s + a[1] * c
        pitch = math.atan2(-a_fwd, GRAVITY_MPS2)
        roll = math.atan2(a_right, GRAVITY_MPS2)
        return roll, pitch, self.yaw_ned_rad


class PointMass:
    """A multirotor: the state, the cascaded controller and the plant.

    Args:
        limits: controller saturation per NED axis.
        gains: controller gains.
        airframe: lag and drag.

    The autopilot may replace ``limits``, ``gains`` and ``airframe`` between steps (from its
    parameters); the integrator and the state carry over.
    """

    def __init__(self, limits: Limits, gains: Gains | None = None, airframe: Airframe | None = None) -> None:
        self.limits = limits
        self.gains = gains or Gains()
        self.airframe = airframe or Airframe()
        self.state = State()
        self._vel_integral = np.zeros(3)
        self.wind_ned_mps = np.zeros(3)
        """Steady wind [m/s; NED]: the air moves at this velocity."""
        self.external_acc_ned_mps2 = np.zeros(3)
        """Extra acceleration from a gust force [m/s^2; NED], set by the fault model."""
        self.estimate_error_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
        """The position estimate minus the truth [m; NED], set by the fault model."""

    @property
    def estimated_pos_ned_m(self) -> np.ndarray:
        """The position the autopilot believes, flies on and reports [m; vehicle-local NED].

        The truth plus :attr:`estimate_error_ned_m`, except that on the ground (z = 0) the
        height is the truth's: the land detector knows the vehicle stands on the ground, so
        a landed vehicle never climbs because its height estimate wandered (PX4 idles the
        motors of a landed vehicle until a take-off is asked for; ArduCopter likewise).
        """
        p = self.state.pos_ned_m
        e = self.estimate_error_ned_m
        if not any(e):
            return p  # the truth itself (read only), as before there was an estimate error
        return np.array(_estimate(p.tolist(), e))

    def reset(self, pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw_ned_rad: float = 0.0) -> None:
        """Put the vehicle at rest at ``pos_ned_m`` [m; NED]."""
        self.state = State(pos_ned_m=np.array(pos_ned_m, dtype=float), yaw_ned_rad=yaw_ned_rad)
        self._vel_integral = np.zeros(3)

    def apply_velocity_impulse(self, dv_ned_mps: tuple[float, float, float]) -> None:
        """Add ``dv_ned_mps`` [m/s; NED] to the velocity at once (a sharp gust)."""
        self.state.vel_ned_mps = self.state.vel_ned_mps + np.asarray(dv_ned_mps, dtype=float)

    def velocity_command(self, sp: Setpoint) -> np.ndarray:
        """The velocity the position loop asks for [m/s; NED], saturated per axis."""
        return np.array(self._velocity_command(sp, self.estimated_pos_ned_m.tolist()))

    def _velocity_command(self, sp: Setpoint, pos: list[float]) -> list[float]:
        # Scalar arithmetic: numpy's per-call overhead dominates on 3-vectors.
        g = self.gains
        v_cmd = [0.0, 0.0, 0.0]
        if sp.pos_ned_m is not None:
            kp = (g.pos_xy, g.pos_xy, g.pos_z)
            for i in range(3):
                err = sp.pos_ned_m[i] - pos[i]
                if err == err:  # not NaN: this axis is position-controlled
                    v_cmd[i] = kp[i] * err
        if sp.vel_ned_mps is not None:
            for i in range(3):
                ff = sp.vel_ned_mps[i]
                if ff == ff:
                    v_cmd[i] += ff
        cap = sp.max_speed_xy_mps
        if cap is not None and cap > 0:
            speed = math.hypot(v_cmd[0], v_cmd[1])
            if speed > cap:
                v_cmd[0] *= cap / speed
                v_cmd[1] *= cap / speed
        vmax = self.limits.max_velocity_mps
        return [max(-vmax[i], min(vmax[i], v_cmd[i])) for i in range(3)]

    def step(self, dt_s: float, sp: Setpoint | None, armed: bool) -> None:
        """Advance the state by ``dt_s`` [s] tracking ``sp`` (None: motors idle)."""
        if dt_s <= 0:
            return
        n = max(1, int(math.ceil(dt_s / _MAX_SUBSTEP_S - 1e-9)))
        h = dt_s / n
        st = self.state
        pos, vel, acc = st.pos_ned_m.tolist(), st.vel_ned_mps.tolist(), st.acc_ned_mps2.tolist()
        integ = self._vel_integral.tolist()
        err = self.estimate_error_ned_m
        error = list(err) if any(err) else None
        for _ in range(n):
            self._substep(h, sp, armed, pos, vel, acc, integ, error)
        st.pos_ned_m = np.array(pos)
        st.vel_ned_mps = np.array(vel)
        st.acc_ned_mps2 = np.array(acc)
        self._vel_integral = np.array(integ)

    def _substep(
        self, h: float, sp: Setpoint | None, armed: bool,
        pos: list[float], vel: list[float], acc: list[float], integ: list[float], error: list[float] | None = None,
    ) -> None:
        if armed and sp is not None:
            # The controller acts on the estimate (see estimated_pos_ned_m: no height error on the ground).
            a_cmd = self._control(h, sp, pos if error is None else _estimate(pos, error), vel, integ)
        else:
            a_cmd = self._idle(integ)
        self._plant(h, armed, a_cmd, pos, vel, acc, integ)

    def _idle(self, integ: list[float]) -> list[float]:
        """Motors idle: no command, the integrator and the yaw rate reset."""
        integ[0] = integ[1] = integ[2] = 0.0
        self.state.yaw_rate_rps = 0.0
        return [0.0, 0.0, 0.0]

    def _control(self, h: float, sp: Setpoint, pos: list[float], vel: list[float], integ: list[float]) -> list[float]:
        """The PI velocity loop on the position loop's command: the commanded acceleration [m/s^2; NED].

        Also sets the yaw rate towards the setpoint's heading.
        """
        st = self.state
        g = self.gains
        amax = self.limits.max_acceleration_mps2
        a_cmd = [0.0, 0.0, 0.0]
        v_cmd = self._velocity_command(sp, pos)
        kp = (g.vel_p_xy, g.vel_p_xy, g.vel_p_z)
        ki = (g.vel_i_xy, g.vel_i_xy, g.vel_i_z)
        ff = sp.acc_ned_mps2
        for i in range(3):
            err = v_cmd[i] - vel[i]
            a_raw = kp[i] * err + integ[i]
            if ff is not None and ff[i] == ff[i]:
                a_raw += ff[i]
            a_cmd[i] = max(-amax[i], min(amax[i], a_raw))
            # Anti-windup: integrate only on axes that are not saturated.
            if abs(a_raw) < amax[i]:
                integ[i] = max(-amax[i], min(amax[i], integ[i] + ki[i] * err * h))
        if sp.yaw_ned_rad is not None and math.isfinite(sp.yaw_ned_rad):
            yaw_err = wrap_angle(sp.yaw_ned_rad - st.yaw_ned_rad)
            rmax = self.limits.max_yaw_rate_rps
            st.yaw_rate_rps = max(-rmax, min(rmax, g.yaw_p * yaw_err))
        else:
            st.yaw_rate_rps = 0.0
        return a_cmd

    def _plant(
        self, h: float, armed: bool, a_cmd: list[float],
        pos: list[float], vel: list[float], acc: list[float], integ: list[float],
    ) -> None:
        """The airframe: lagged acceleration, drag against the air, gusts, gravity when disarmed, the ground."""
        st = self.state
        alpha = min(1.0, h / self.airframe.accel_lag_s)
        drag = self.airframe.drag_per_s
        wind = self.wind_ned_mps
        ext = self.external_acc_ned_mps2
        total = [0.0, 0.0, 0.0]
        for i in range(3):
            acc[i] += alpha * (a_cmd[i] - acc[i])
            ext_i = float(ext[i])
            if not -MAX_EXTERNAL_ACC_MPS2 <= ext_i <= MAX_EXTERNAL_ACC_MPS2:
                ext_i = math.copysign(MAX_EXTERNAL_ACC_MPS2, ext_i)
            total[i] = acc[i] - drag * (vel[i] - float(wind[i])) + ext_i
        if not armed and pos[2] < _GROUND_M:
            total[2] += GRAVITY_MPS2  # a disarmed vehicle in the air falls
        if pos[2] >= 0.0 and vel[2] >= 0.0 and vel[0] == 0.0 and vel[1] == 0.0 \
                and total[0] * total[0] + total[1] * total[1] <= STATIC_FRICTION_MPS2 * STATIC_FRICTION_MPS2:
            # Static friction: standing on the ground, a horizontal push below mu*g moves nothing.
            total[0] = total[1] = 0.0
        # Drag is integrated implicitly (backward Euler): stable for any drag, however strong
        # (a PARAM_SET of SIH_KDV has no upper bound); for 0.15/s it differs from explicit by 0.15 %.
        damp = 1.0 / (1.0 + drag * h)
        for i in range(3):
            v = vel[i] + total[i] * h * damp
            if not -MAX_SPEED_MPS <= v <= MAX_SPEED_MPS:
                v = math.copysign(MAX_SPEED_MPS, v)
            vel[i] = v
            pos[i] += v * h
        st.yaw_ned_rad = wrap_angle(st.yaw_ned_rad + st.yaw_rate_rps * h)
        if pos[2] >= 0.0:
            # Ground contact: no sinking, and friction holds the vehicle still.
            pos[2] = 0.0
            if vel[2] >= 0.0:
                vel[0] = vel[1] = vel[2] = 0.0
                acc[0] = acc[1] = 0.0
                acc[2] = min(acc[2], 0.0)
                integ[0] = integ[1] = 0.0
                integ[2] = min(integ[2], 0.0)
