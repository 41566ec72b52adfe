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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

GRAVITY_MPS2 = 9.80665
_MAX_SUBSTEP_S = 0.01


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
        """Limits given per ENU axis (x east, y north, z up), as in :class:`planning.scenario.Vehicle`."""
        v = max_velocity_enu_mps
        a = max_acceleration_enu_mps2
        return cls((v[1], v[0], v[2]), (a[1], a[0], a[2]))


@dataclass(frozen=True)
class Gains:
    """Controller gains (PX4 defaults: MPC_XY_P, MPC_Z_P, MPC_*_VEL_P/I_ACC)."""

    pos_xy: float = 0.95
    pos_z: float = 1.0
    vel_p_xy: float = 1.8
    vel_i_xy: float = 0.4
    vel_p_z: float = 4.0
    vel_i_z: float = 2.0
    yaw_p: float = 2.8


@dataclass(frozen=True)
class Airframe:
    """Physical constants of the point mass.

    Attributes:
        accel_lag_s: time constant of reaching a commanded acceleration [s].
        drag_per_s: linear drag coefficient against the air [1/s].
    """

    accel_lag_s: float = 0.05
    drag_per_s: float = 0.15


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
        return bool(self.pos_ned_m[2] >= -1e-3)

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


def _wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


class PointMass:
    """A multirotor: the state, the cascaded controller and the plant.

    Args:
        limits: controller saturation per NED axis.
        gains: controller gains.
        airframe: lag and drag.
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

    def reset(self, pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw_ned_rad: float = 0.0) -> None:
        """Put the vehicle at rest at ``pos_ned_m`` [m; NED]."""
        self.state = State(pos_ned_m=np.array(pos_ned_m, dtype=float), yaw_ned_rad=yaw_ned_rad)
        self._vel_integral = np.zeros(3)

    def apply_velocity_impulse(self, dv_ned_mps: tuple[float, float, float]) -> None:
        """Add ``dv_ned_mps`` [m/s; NED] to the velocity at once (a sharp gust)."""
        self.state.vel_ned_mps = self.state.vel_ned_mps + np.asarray(dv_ned_mps, dtype=float)

    def velocity_command(self, sp: Setpoint) -> np.ndarray:
        """The velocity the position loop asks for [m/s; NED], saturated per axis."""
        g = self.gains
        v_cmd = np.zeros(3)
        if sp.pos_ned_m is not None:
            err = np.asarray(sp.pos_ned_m, dtype=float) - self.state.pos_ned_m
            v_cmd = np.nan_to_num(err * np.array([g.pos_xy, g.pos_xy, g.pos_z]), nan=0.0)
        if sp.vel_ned_mps is not None:
            v_cmd = v_cmd + np.nan_to_num(np.asarray(sp.vel_ned_mps, dtype=float), nan=0.0)
        if sp.max_speed_xy_mps is not None:
            speed = math.hypot(v_cmd[0], v_cmd[1])
            if speed > sp.max_speed_xy_mps > 0:
                v_cmd[:2] *= sp.max_speed_xy_mps / speed
        vmax = np.asarray(self.limits.max_velocity_mps)
        return np.clip(v_cmd, -vmax, vmax)

    def step(self, dt_s: float, sp: Setpoint | None, armed: bool) -> None:
        """Advance the state by ``dt_s`` [s] tracking ``sp`` (None: motors idle)."""
        if dt_s <= 0:
            return
        n = max(1, int(math.ceil(dt_s / _MAX_SUBSTEP_S - 1e-9)))
        h = dt_s / n
        for _ in range(n):
            self._substep(h, sp, armed)

    def _substep(self, h: float, sp: Setpoint | None, armed: bool) -> None:
        st = self.state
        g = self.gains
        amax = np.asarray(self.limits.max_acceleration_mps2)
        if armed and sp is not None:
            v_cmd = self.velocity_command(sp)
            err = v_cmd - st.vel_ned_mps
            kp = np.array([g.vel_p_xy, g.vel_p_xy, g.vel_p_z])
            ki = np.array([g.vel_i_xy, g.vel_i_xy, g.vel_i_z])
            a_raw = kp * err + self._vel_integral
            if sp.acc_ned_mps2 is not None:
                a_raw = a_raw + np.nan_to_num(np.asarray(sp.acc_ned_mps2, dtype=float), nan=0.0)
            a_cmd = np.clip(a_raw, -amax, amax)
            # Anti-windup: integrate only on axes that are not saturated.
            free = np.abs(a_raw) < amax
            self._vel_integral = self._vel_integral + np.where(free, ki * err * h, 0.0)
            self._vel_integral = np.clip(self._vel_integral, -amax, amax)
            if sp.yaw_ned_rad is not None and math.isfinite(sp.yaw_ned_rad):
                yaw_err = _wrap_pi(sp.yaw_ned_rad - st.yaw_ned_rad)
                rmax = self.limits.max_yaw_rate_rps
                st.yaw_rate_rps = max(-rmax, min(rmax, g.yaw_p * yaw_err))
            else:
                st.yaw_rate_rps = 0.0
        else:
            a_cmd = np.zeros(3)
            self._vel_integral = np.zeros(3)
            st.yaw_rate_rps = 0.0
        # The airframe reaches the commanded acceleration with a lag.
        alpha = min(1.0, h / self.airframe.accel_lag_s)
        st.acc_ned_mps2 = st.acc_ned_mps2 + alpha * (a_cmd - st.acc_ned_mps2)
        total = st.acc_ned_mps2 - self.airframe.drag_per_s * (st.vel_ned_mps - self.wind_ned_mps)
        total = total + self.external_acc_ned_mps2
        if not armed and not st.on_ground:
            total = total + np.array([0.0, 0.0, GRAVITY_MPS2])
        st.vel_ned_mps = st.vel_ned_mps + total * h
        st.pos_ned_m = st.pos_ned_m + st.vel_ned_mps * h
        st.yaw_ned_rad = _wrap_pi(st.yaw_ned_rad + st.yaw_rate_rps * h)
        if st.pos_ned_m[2] >= 0.0:
            # Ground contact: no sinking, and friction holds the vehicle still.
            st.pos_ned_m[2] = 0.0
            if st.vel_ned_mps[2] >= 0.0:
                st.vel_ned_mps = np.zeros(3)
                st.acc_ned_mps2[2] = min(st.acc_ned_mps2[2], 0.0)
                st.acc_ned_mps2[:2] = 0.0
                self._vel_integral[:2] = 0.0
                self._vel_integral[2] = min(self._vel_integral[2], 0.0)
