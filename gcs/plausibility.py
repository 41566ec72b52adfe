"""Telemetry plausibility: which position samples the ground station may steer on.

A LOCAL_POSITION_NED sample is *trusted* when it is finite, does not jump
further than the vehicle could have moved since the last trusted sample (its
velocity then, plus what any acceleration the airframe or a gust can give
it, plus the estimate's noise), its velocity changed no faster than that
acceleration allows, and it agrees with the latest GLOBAL_POSITION_INT (when
the scenario has an origin). After a rejected sample the vehicle stays
untrusted until its samples have been consistent with each other (and with
the global position) for ``recover_s``: a forged stream interleaved with the
real one keeps jumping, so it never earns trust, and the last trusted state
stays the basis of every decision.

Nothing here steers anything: :class:`TelemetryGate` only says *trusted or
not, and why*. The coordinator raises the "telemetry inconsistent" alarm and
has the autopilot hold a vehicle whose telemetry stays untrusted.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlausibilityLimits:
    """What one vehicle's telemetry must satisfy.

    Attributes:
        max_accel_mps2: the largest acceleration it can have, gusts included [m/s^2].
        max_speed_mps: the largest speed it can have [m/s].
        noise_m: position noise allowed between two samples [m] (a few sigma of the estimate).
        speed_noise_mps: velocity noise allowed [m/s].
        global_tolerance_m: largest local-vs-global position disagreement [m].
        recover_s: consistent samples needed for this long before trusting again [s].
        stall_s: how much longer than their arrival spacing two samples may be apart by
            the vehicle's own timestamps [s]: the receive thread may stall and then read a
            burst of queued samples, but a sample cannot claim more time than that.
    """

    max_accel_mps2: float = 30.0
    max_speed_mps: float = 15.0
    noise_m: float = 0.15
    speed_noise_mps: float = 0.5
    global_tolerance_m: float = 1.0
    recover_s: float = 1.0
    stall_s: float = 0.25

    @classmethod
    def for_vehicle(cls, replan_max_acceleration_mps2: tuple[float, float, float],
                    replan_max_velocity_mps: tuple[float, float, float], accuracy_m: float,
                    speed_accuracy_mps: float | None = None) -> PlausibilityLimits:
        """Generous bounds from the vehicle's relaxed limits and its reported 1-sigma accuracy [m]."""
        amax = float(np.linalg.norm(replan_max_acceleration_mps2))
        vmax = float(np.linalg.norm(replan_max_velocity_mps))
        return cls(
            max_accel_mps2=3.0 * amax + 10.0,  # a gust beyond the airframe's authority still counts as real
            max_speed_mps=3.0 * vmax + 5.0,
            noise_m=max(0.15, 4.0 * accuracy_m),
            speed_noise_mps=max(0.5, 4.0 * (speed_accuracy_mps or 0.0)),
            global_tolerance_m=max(1.0, 6.0 * accuracy_m),
        )


@dataclass(frozen=True)
class SampleCheck:
    """The gate's word on one sample: ``reason`` is '' when trusted."""

    trusted: bool
    reason: str = ""


_OK = SampleCheck(True)


class TelemetryGate:
    """Per-vehicle plausibility state (thread-safe: fed by the link's receive thread).

    Each sample carries two times: the vehicle's own (``time_boot_ms``), which
    spaces samples as they were measured, and its arrival on the ground
    station's clock. The spacing used is the vehicle's, capped at the arrival
    spacing plus ``stall_s`` (a burst read after a stall of the receive thread
    is not a jump; a forged timestamp cannot buy time). Positions [m] and
    velocities [m/s] in scenario ENU.
    """

    def __init__(self, vehicle: str, limits: PlausibilityLimits) -> None:
        self.vehicle = vehicle
        self.limits = limits
        self._lock = threading.Lock()
        #: (vehicle time [s], arrival [s], position, velocity).
        self._trusted: tuple[float, float, np.ndarray, np.ndarray] | None = None
        self._prev: tuple[float, float, np.ndarray, np.ndarray] | None = None
        self._global: tuple[float, np.ndarray] | None = None
        #: Since when the samples are consistent again while untrusted (None: trusted, or still jumping).
        self._consistent_since: float | None = None
        self._untrusted_since: float | None = None
        self.rejected = 0
        self.last_reason = ""

    @property
    def untrusted_since(self) -> float | None:
        """Arrival time of the first sample of the current untrusted spell (None while trusted)."""
        return self._untrusted_since

    @property
    def last_trusted(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        """(vehicle time [s], position [m], velocity [m/s]) of the last trusted sample."""
        if self._trusted is None:
            return None
        t, _recv, p, v = self._trusted
        return t, p, v

    def note_global(self, t_s: float, pos_enu_m: np.ndarray) -> None:
        """A GLOBAL_POSITION_INT converted to scenario ENU [m], at vehicle time ``t_s`` (its time_boot_ms)."""
        p = np.asarray(pos_enu_m, dtype=float)
        if np.all(np.isfinite(p)):
            with self._lock:
                self._global = (t_s, p)

    def check(self, t_s: float, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray,
              received_s: float | None = None) -> SampleCheck:
        """Judge one LOCAL_POSITION_NED sample (already in scenario ENU).

        Args:
            t_s: the vehicle's time of the sample [s] (time_boot_ms / 1000).
            received_s: when it arrived [s, ground-station clock]; ``t_s`` when not given.
        """
        pos = np.asarray(pos_enu_m, dtype=float)
        vel = np.asarray(vel_enu_mps, dtype=float)
        recv = t_s if received_s is None else received_s
        with self._lock:
            verdict = self._judge(t_s, recv, pos, vel)
            if verdict.trusted:
                self._trusted = (t_s, recv, pos, vel)
                self._untrusted_since = None
            else:
                self.rejected += 1
                self.last_reason = verdict.reason
                if self._untrusted_since is None:
                    self._untrusted_since = recv
            if np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)):
                self._prev = (t_s, recv, pos, vel)
            return verdict

    # ------------------------------------------------------------------ internals
    def _judge(self, t: float, recv: float, pos: np.ndarray, vel: np.ndarray) -> SampleCheck:
        lim = self.limits
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and math.isfinite(t)):
            self._consistent_since = None
            return SampleCheck(False, "non-finite position or velocity")
        speed = float(np.linalg.norm(vel))
        if speed > lim.max_speed_mps:
            self._consistent_since = None
            return SampleCheck(False, f"speed {speed:.1f} m/s above the possible {lim.max_speed_mps:.1f} m/s")
        global_problem = self._global_problem(t, pos, vel)
        if self._untrusted_since is None and self._trusted is not None:
            why = _jump(self._trusted, t, recv, pos, vel, lim) or global_problem
            if why:
                self._consistent_since = None
                return SampleCheck(False, why)
            return _OK
        if self._trusted is None:  # the first sample: only the global cross-check
            if global_problem:
                return SampleCheck(False, global_problem)
            return _OK
        # Untrusted: consistent with the previous sample and the global position for recover_s?
        why = (_jump(self._prev, t, recv, pos, vel, lim) if self._prev is not None else "") or global_problem
        if why:
            self._consistent_since = None
            return SampleCheck(False, why)
        if self._consistent_since is None:
            self._consistent_since = recv
        if recv - self._consistent_since < lim.recover_s:
            return SampleCheck(False, f"recovering: consistent for {recv - self._consistent_since:.2f} of "
                                      f"{lim.recover_s:g} s")
        self._consistent_since = None
        return _OK

    def _global_problem(self, t: float, pos: np.ndarray, vel: np.ndarray) -> str:
        g = self._global
        if g is None or abs(t - g[0]) > 0.5:
            return ""
        expected = g[1] + vel * (t - g[0])
        d = float(np.linalg.norm(pos - expected))
        if d > self.limits.global_tolerance_m:
            return f"local position {d:.2f} m from GLOBAL_POSITION_INT (tolerance {self.limits.global_tolerance_m:.2f} m)"
        return ""


def _jump(ref: tuple[float, float, np.ndarray, np.ndarray], t: float, recv: float, pos: np.ndarray,
          vel: np.ndarray, lim: PlausibilityLimits) -> str:
    """Why (pos, vel) at vehicle time ``t``, arrived at ``recv``, cannot follow ``ref`` ('' when it can)."""
    t0, r0, p0, v0 = ref
    dt = min(max(t - t0, 0.0), max(recv - r0, 0.0) + lim.stall_s)
    predicted = p0 + 0.5 * (v0 + vel) * dt  # trapezoid: position agrees with the velocities reported
    allowed = lim.noise_m + 0.5 * lim.max_accel_mps2 * dt * dt
    d = float(np.linalg.norm(pos - predicted))
    if d > allowed:
        return f"position jumped {d:.2f} m in {dt:.2f} s (at most {allowed:.2f} m possible)"
    dv = float(np.linalg.norm(vel - v0))
    allowed_v = lim.speed_noise_mps + lim.max_accel_mps2 * dt
    if dv > allowed_v:
        return f"velocity jumped {dv:.2f} m/s in {dt:.2f} s (at most {allowed_v:.2f} m/s possible)"
    return ""


__all__ = ["PlausibilityLimits", "SampleCheck", "TelemetryGate"]
