"""ArduCopter 4.x GUIDED: what a SET_POSITION_TARGET_* becomes, and how targets age.

ArduCopter reads the type_mask per group (a group with any ignore bit set is
ignored): position only (fly there and hold), velocity (+ acceleration),
acceleration only, or position + velocity (+ acceleration) -- the
trajectory-following case, where the position and velocity targets are
advanced with the velocity and acceleration between messages, as ArduCopter
integrates them every loop, and both are fed forward. Position +
acceleration without velocity is invalid. Velocity and acceleration targets
time out after ``GUID_TIMEOUT``.
"""

from __future__ import annotations

import math

from mavlink_bridge.sim.vehicle import Setpoint

Vec3 = tuple[float, float, float]


def _whole(vec: Vec3 | None) -> Vec3 | None:
    """A target vector if all three axes are given (ArduCopter ignores a group with any ignore bit)."""
    if vec is None or any(math.isnan(x) for x in vec):
        return None
    return vec


def guided_target(sp: Setpoint, vel_now_ned_mps: Vec3) -> Setpoint | None:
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


def is_position_only(sp: Setpoint | None) -> bool:
    """Whether a GUIDED target has no velocity or acceleration to follow (or there is none)."""
    return sp is None or sp.vel_ned_mps is None and sp.acc_ned_mps2 is None


def advanced(sp: Setpoint, age_s: float) -> Setpoint:
    """A GUIDED velocity/position target ``age_s`` [s] after it arrived.

    ArduCopter integrates its guided targets every loop: the velocity with
    the acceleration, the position (if any) with both.
    """
    dt = max(0.0, age_s)
    acc = sp.acc_ned_mps2 or (0.0, 0.0, 0.0)
    vel0 = sp.vel_ned_mps or (0.0, 0.0, 0.0)
    vel = (vel0[0] + acc[0] * dt, vel0[1] + acc[1] * dt, vel0[2] + acc[2] * dt)
    pos = None
    if sp.pos_ned_m is not None:
        p = sp.pos_ned_m
        pos = tuple(p[i] + (vel0[i] + 0.5 * acc[i] * dt) * dt for i in range(3))
    return Setpoint(pos_ned_m=pos, vel_ned_mps=vel, acc_ned_mps2=sp.acc_ned_mps2,  # type: ignore[arg-type]
                    yaw_ned_rad=sp.yaw_ned_rad)
