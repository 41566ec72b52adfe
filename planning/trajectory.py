"""Timed trajectories of one vehicle, as knot samples in ENU.

A trajectory holds knot samples at strictly increasing times: a plan's are
the uniform grid ``t_k = t0 + k*dt``; a reference spliced from a plan and
replanned windows, or a flown track, may be spaced unevenly. Between knots it is
evaluated with cubic Hermite interpolation on position and velocity, which
reproduces the planner's double-integrator model (acceleration held constant
over each step, so position is quadratic and velocity linear) exactly, and is
continuous in position and velocity for any knot data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleet_types import wrap_angle


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The maximal runs of True samples of a 1-D boolean array, as inclusive (first, last) indices."""
    m = np.asarray(mask, dtype=bool).astype(np.int8)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], m, [0]])))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _frozen(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=float, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class TrajectorySample:
    """One evaluated state of a trajectory.

    Attributes:
        t_s: mission time [s].
        position_enu_m: position [m; scenario ENU].
        velocity_enu_mps: velocity [m/s; scenario ENU].
        acceleration_enu_mps2: acceleration [m/s^2; scenario ENU].
        yaw_enu_rad: heading [rad; ENU, 0 = east, counter-clockwise positive].
    """

    t_s: float
    position_enu_m: tuple[float, float, float]
    velocity_enu_mps: tuple[float, float, float]
    acceleration_enu_mps2: tuple[float, float, float]
    yaw_enu_rad: float


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Knot samples of one vehicle's trajectory (arrays are read-only copies).

    Attributes:
        t_s: (N+1,) mission times [s], strictly increasing (uniform in plans).
        position_enu_m: (N+1, 3) positions [m; ENU].
        velocity_enu_mps: (N+1, 3) velocities [m/s; ENU].
        acceleration_enu_mps2: (N+1, 3) accelerations [m/s^2; ENU]; entry k is
            held over [t_k, t_k+1) in the planner's model.
        yaw_enu_rad: (N+1,) headings [rad; ENU].
    """

    t_s: np.ndarray
    position_enu_m: np.ndarray
    velocity_enu_mps: np.ndarray
    acceleration_enu_mps2: np.ndarray
    yaw_enu_rad: np.ndarray

    def __post_init__(self) -> None:
        t = _frozen(self.t_s)
        n = t.shape[0]
        if t.ndim != 1 or n < 2:
            raise ValueError("trajectory needs at least two time samples")
        if np.any(np.diff(t) <= 0):
            raise ValueError("trajectory times must be strictly increasing")
        object.__setattr__(self, "t_s", t)
        for name in ("position_enu_m", "velocity_enu_mps", "acceleration_enu_mps2"):
            arr = _frozen(getattr(self, name))
            if arr.shape != (n, 3):
                raise ValueError(f"{name} must have shape ({n}, 3), got {arr.shape}")
            object.__setattr__(self, name, arr)
        yaw = _frozen(self.yaw_enu_rad)
        if yaw.shape != (n,):
            raise ValueError(f"yaw_enu_rad must have shape ({n},), got {yaw.shape}")
        object.__setattr__(self, "yaw_enu_rad", yaw)

    @property
    def t0_s(self) -> float:
        """First sample time [s]."""
        return float(self.t_s[0])

    @property
    def t_end_s(self) -> float:
        """Last sample time [s]."""
        return float(self.t_s[-1])

    @property
    def dt_s(self) -> float:
        """Mean sample spacing [s]: the grid step of a plan's uniform samples, only a mean otherwise."""
        return float((self.t_s[-1] - self.t_s[0]) / (self.t_s.shape[0] - 1))

    def sample(self, t_s: float) -> TrajectorySample:
        """Evaluate the trajectory at mission time ``t_s`` [s].

        Before the first knot the first position and velocity are held with
        zero acceleration (a vehicle waiting for the mission to start must not
        be pushed by the first interval's acceleration feedforward); after the
        last knot the vehicle holds the last position at rest.
        """
        t = self.t_s
        if t_s < t[0]:
            return TrajectorySample(
                float(t_s), _vec(self.position_enu_m[0]), _vec(self.velocity_enu_mps[0]),
                (0.0, 0.0, 0.0), float(self.yaw_enu_rad[0]),
            )
        if t_s == t[0]:
            k, tau, h = 0, 0.0, float(t[1] - t[0])
        elif t_s >= t[-1]:
            p = self.position_enu_m[-1]
            return TrajectorySample(
                float(t_s), _vec(p), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), float(self.yaw_enu_rad[-1])
            )
        else:
            k = int(np.searchsorted(t, t_s, side="right") - 1)
            h = float(t[k + 1] - t[k])
            tau = float(t_s - t[k])
        p0, p1 = self.position_enu_m[k], self.position_enu_m[k + 1]
        v0, v1 = self.velocity_enu_mps[k], self.velocity_enu_mps[k + 1]
        s = tau / h
        # Cubic Hermite basis on [0, 1] and its first two derivatives.
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
        e00, e10, e01, e11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
        pos = h00 * p0 + h10 * h * v0 + h01 * p1 + h11 * h * v1
        vel = (d00 * p0 + d10 * h * v0 + d01 * p1 + d11 * h * v1) / h
        acc = (e00 * p0 + e10 * h * v0 + e01 * p1 + e11 * h * v1) / (h * h)
        y0, y1 = float(self.yaw_enu_rad[k]), float(self.yaw_enu_rad[k + 1])
        yaw = wrap_angle(y0 + s * wrap_angle(y1 - y0))
        return TrajectorySample(float(t_s), _vec(pos), _vec(vel), _vec(acc), yaw)

    def window(self, t_start_s: float, t_end_s: float) -> Trajectory:
        """The knots with ``t_start_s <= t <= t_end_s`` as a new trajectory."""
        mask = (self.t_s >= t_start_s - 1e-9) & (self.t_s <= t_end_s + 1e-9)
        return Trajectory(
            self.t_s[mask],
            self.position_enu_m[mask],
            self.velocity_enu_mps[mask],
            self.acceleration_enu_mps2[mask],
            self.yaw_enu_rad[mask],
        )


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


#: How long before a replan window's start the spliced reference still follows the old one [s].
_EDGE_S = 1e-6


def splice_window(current: Trajectory, window: Trajectory, plan: Trajectory) -> Trajectory:
    """What a vehicle flies after a replan: ``current`` before ``window``, the window, then ``plan``.

    A replan window rejoins the *original* plan (not an earlier replan that
    may still run past the new window's end), so the part after it is the
    plan's; before it, the reference in force until then.
    """
    before = current.t_s < window.t0_s - 1e-9
    after = plan.t_s > window.t_end_s + 1e-9
    t = [current.t_s[before]]
    p = [current.position_enu_m[before]]
    v = [current.velocity_enu_mps[before]]
    a = [current.acceleration_enu_mps2[before]]
    y = [current.yaw_enu_rad[before]]
    edge = window.t0_s - 2 * _EDGE_S
    if np.any(before) and current.t_s[before][-1] < edge - _EDGE_S:
        # The old reference right up to the switch, then the window's start
        # state from just before it: the step to where the vehicle is happens
        # inside (t0 - 2 EDGE, t0 - EDGE), not spread over a sampling interval
        # as a fake fast move, and a setpoint sampled a float rounding before
        # t0 is already the window's.
        # The knot just before t0 lies on the window's own motion (p0 - v0 EDGE): a
        # setpoint sampled a float rounding before t0 (deadline minus mission start on
        # a large clock) then reads the window's state, not a 1e6 m/s^2 Hermite spike.
        s = current.sample(edge)
        t.append(np.array([edge, window.t0_s - _EDGE_S]))
        p.append(np.array([s.position_enu_m, window.position_enu_m[0] - window.velocity_enu_mps[0] * _EDGE_S]))
        v.append(np.array([s.velocity_enu_mps, window.velocity_enu_mps[0]]))
        a.append(np.array([s.acceleration_enu_mps2, window.acceleration_enu_mps2[0]]))
        y.append(np.array([s.yaw_enu_rad, window.yaw_enu_rad[0]]))
    return Trajectory(
        np.concatenate(t + [window.t_s, plan.t_s[after]]),
        np.concatenate(p + [window.position_enu_m, plan.position_enu_m[after]]),
        np.concatenate(v + [window.velocity_enu_mps, plan.velocity_enu_mps[after]]),
        np.concatenate(a + [window.acceleration_enu_mps2, plan.acceleration_enu_mps2[after]]),
        np.concatenate(y + [window.yaw_enu_rad, plan.yaw_enu_rad[after]]),
    )


def splice(base: Trajectory, window: Trajectory) -> Trajectory:
    """``base`` with the samples inside ``window``'s time span replaced by ``window``'s."""
    t = base.t_s
    before = t < window.t0_s - 1e-9
    after = t > window.t_end_s + 1e-9
    return Trajectory(
        np.concatenate([t[before], window.t_s, t[after]]),
        np.concatenate([base.position_enu_m[before], window.position_enu_m, base.position_enu_m[after]]),
        np.concatenate([base.velocity_enu_mps[before], window.velocity_enu_mps, base.velocity_enu_mps[after]]),
        np.concatenate([base.acceleration_enu_mps2[before], window.acceleration_enu_mps2, base.acceleration_enu_mps2[after]]),
        np.concatenate([base.yaw_enu_rad[before], window.yaw_enu_rad, base.yaw_enu_rad[after]]),
    )
