"""Fault injection into a running simulated fleet: gusts, impulses, wind, packet loss, latency, blackouts, reboots,
and an error in the position estimate.

Every call is thread-safe (under the fleet lock), takes a vehicle by index
or name (None: every vehicle) and checks its numbers: vectors and times must
be finite (ValueError naming the argument). Times are on the fleet clock
[s]; vectors in local NED unless the name says ENU. Random decisions are
deterministic for the fleet seed (:class:`~mavlink_bridge.sim.faults.FaultState`).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence

import numpy as np

from mavlink_bridge.clock import Clock
from mavlink_bridge.frames import enu_to_ned
from mavlink_bridge.sim.faults import Blackout, EstimateError, Gust
from mavlink_bridge.sim.node import VehicleNode

VehicleRef = int | str
"""A vehicle by index (0-based, spec order) or name."""


def _finite_vec3(values: Sequence[float], what: str) -> tuple[float, float, float]:
    """Three finite floats, or ValueError naming ``what``."""
    vec = tuple(float(x) for x in values)
    if len(vec) != 3 or not all(math.isfinite(x) for x in vec):
        raise ValueError(f"{what} must be three finite numbers, got {tuple(values)!r}")
    return (vec[0], vec[1], vec[2])


def _finite_time(value: float, what: str) -> float:
    """A finite, non-negative time [s], or ValueError naming ``what``."""
    v = float(value)
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{what} must be a finite time >= 0 s, got {value!r}")
    return v


class FaultControls:
    """The fault-injection half of :class:`~mavlink_bridge.sim.fleet.SimFleet` (which provides the state below)."""

    _lock: threading.RLock
    clock: Clock
    nodes: list[VehicleNode]

    def _selected(self, vehicle: VehicleRef | None) -> list[VehicleNode]:
        """The nodes a call addresses: ``vehicle`` (index or name), or every one for None."""
        return list(self.nodes) if vehicle is None else [self.node(vehicle)]

    def node(self, vehicle: VehicleRef) -> VehicleNode:
        """The node of a vehicle by index or name (the fleet's)."""
        raise NotImplementedError

    def gust(
        self, vehicle: VehicleRef | None, acc_ned_mps2: Sequence[float], duration_s: float, start_in_s: float = 0.0
    ) -> None:
        """A force gust: extra acceleration [m/s^2; NED] for ``duration_s`` [s], ``start_in_s`` from now."""
        acc = _finite_vec3(acc_ned_mps2, "gust acceleration")
        duration_s = _finite_time(duration_s, "gust duration")
        start_in_s = _finite_time(start_in_s, "gust start")
        with self._lock:
            t0 = self.clock.now() + start_in_s
            for n in self._selected(vehicle):
                n.faults.gusts.append(Gust(t0, duration_s, acc))

    def velocity_impulse(self, vehicle: VehicleRef | None, dv_ned_mps: Sequence[float], start_in_s: float = 0.0) -> None:
        """A sharp gust: add ``dv_ned_mps`` [m/s; NED] to the velocity at once (or ``start_in_s`` from now)."""
        dv = _finite_vec3(dv_ned_mps, "velocity impulse")
        start_in_s = _finite_time(start_in_s, "impulse start")
        with self._lock:
            t0 = self.clock.now() + start_in_s
            for n in self._selected(vehicle):
                n.faults.impulses.append((t0, dv))

    def set_wind(self, vehicle: VehicleRef | None, wind_ned_mps: Sequence[float]) -> None:
        """Steady wind [m/s; NED] (the air's velocity)."""
        w = _finite_vec3(wind_ned_mps, "wind")
        with self._lock:
            for n in self._selected(vehicle):
                n.faults.wind_ned_mps = w

    def set_wind_enu(self, vehicle: VehicleRef | None, wind_enu_mps: Sequence[float]) -> None:
        """Steady wind [m/s; ENU]."""
        self.set_wind(vehicle, tuple(enu_to_ned(np.asarray(wind_enu_mps, dtype=float))))

    def set_packet_loss(self, vehicle: VehicleRef | None, incoming: float = 0.0, outgoing: float = 0.0) -> None:
        """Probability [0, 1] of losing each packet to (``incoming``) and from (``outgoing``) the vehicle."""
        if not (0.0 <= incoming <= 1.0 and 0.0 <= outgoing <= 1.0):
            raise ValueError(f"packet loss must be in [0, 1], got incoming={incoming}, outgoing={outgoing}")
        with self._lock:
            for n in self._selected(vehicle):
                n.faults.loss_in = incoming
                n.faults.loss_out = outgoing

    def set_latency(self, vehicle: VehicleRef | None, latency_s: float) -> None:
        """Delay [s] added to every packet in both directions."""
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"latency must be >= 0, got {latency_s}")
        with self._lock:
            for n in self._selected(vehicle):
                n.faults.latency_s = latency_s

    def blackout(self, vehicle: VehicleRef | None, duration_s: float, start_in_s: float = 0.0) -> None:
        """No packets either way for ``duration_s`` [s], starting ``start_in_s`` from now."""
        duration_s = _finite_time(duration_s, "blackout duration")
        start_in_s = _finite_time(start_in_s, "blackout start")
        with self._lock:
            t0 = self.clock.now() + start_in_s
            for n in self._selected(vehicle):
                n.faults.blackouts.append(Blackout(t0, duration_s))

    def reboot(self, vehicle: VehicleRef | None, duration_s: float = 2.0, start_in_s: float = 0.0) -> None:
        """Reboot the autopilot: silent for ``duration_s`` [s], then disarmed on the ground below."""
        with self._lock:
            for n in self._selected(vehicle):
                n.faults.reboot_at_s = self.clock.now() + start_in_s
                n.faults.reboot_duration_s = duration_s

    def estimate_error(
        self, vehicle: VehicleRef | None, sigma_h_m: float, sigma_v_m: float, tau_s: float, start_in_s: float = 0.0
    ) -> None:
        """An error in the position estimate, ``start_in_s`` [s] from now: a Gauss-Markov process per NED axis.

        Stationary 1-sigma ``sigma_h_m`` [m] on north and east, ``sigma_v_m`` [m] on down,
        correlation time ``tau_s`` [s] (:class:`~mavlink_bridge.sim.faults.EstimateError`).
        While it acts, the vehicle reports truth + error in every position and flies on it
        (the true vehicle settles at setpoint - error), and reports these sigmas as its
        accuracy; the truth stays :meth:`~mavlink_bridge.sim.fleet.SimFleet.position_enu_m`.
        Calling it again replaces the error (it restarts with a fresh draw).
        """
        start_in_s = _finite_time(start_in_s, "estimate error start")
        with self._lock:
            # EstimateError refuses bad sigmas and tau_s, naming the argument.
            model = EstimateError(float(sigma_h_m), float(sigma_v_m), float(tau_s), self.clock.now() + start_in_s)
            for n in self._selected(vehicle):
                n.faults.set_estimate_error(model)

    def clear_estimate_error(self, vehicle: VehicleRef | None) -> None:
        """The estimate is the truth again (the spec's accuracy is reported again)."""
        with self._lock:
            for n in self._selected(vehicle):
                n.faults.set_estimate_error(None)

    def estimate_error_ned_m(self, vehicle: VehicleRef) -> np.ndarray:
        """The vehicle's current estimate error: reported minus true position [m; NED] (zero while off)."""
        with self._lock:
            return np.asarray(self.node(vehicle).faults.estimate_error_ned_m, dtype=float)
