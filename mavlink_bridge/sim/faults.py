"""Fault injection for one simulated vehicle, deterministic for a given seed.

Every random decision (which packet is lost) draws from one
``random.Random`` seeded from the fleet seed and the vehicle's system id, so
the same traffic under the same seed loses the same packets. The position
estimate's error draws from a second generator seeded from the same seed
(:attr:`FaultState.estimate_rng`), so its sequence does not depend on how many
packets were judged. Times are on the fleet clock [s].
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Gust:
    """A force gust: an extra acceleration for an interval.

    Attributes:
        start_s: clock time it begins [s].
        duration_s: how long it lasts [s].
        acc_ned_mps2: acceleration it imposes [m/s^2; NED].
    """

    start_s: float
    duration_s: float
    acc_ned_mps2: tuple[float, float, float]

    def active(self, now_s: float) -> bool:
        """Whether the gust acts at ``now_s``."""
        return self.start_s <= now_s < self.start_s + self.duration_s


@dataclass(frozen=True)
class Blackout:
    """No packets in either direction during [start_s, start_s + duration_s)."""

    start_s: float
    duration_s: float

    def active(self, now_s: float) -> bool:
        """Whether the link is dark at ``now_s``."""
        return self.start_s <= now_s < self.start_s + self.duration_s


@dataclass(frozen=True)
class EstimateError:
    """The position estimate's error: a first-order Gauss-Markov process per NED axis.

    Each axis ``x`` follows ``dx = -x / tau dt + sigma sqrt(2 / tau) dW``: stationary
    standard deviation ``sigma``, autocorrelation ``exp(-|lag| / tau)``. It starts at
    ``start_s`` with a stationary draw and is advanced exactly over each physics
    step (``x <- phi x + sigma sqrt(1 - phi^2) n``, ``phi = exp(-dt / tau)``), so its
    statistics do not depend on the step.

    Attributes:
        sigma_h_m: stationary standard deviation on north and east [m].
        sigma_v_m: stationary standard deviation on down [m].
        tau_s: correlation time [s] (> 0).
        start_s: clock time it begins [s].
    """

    sigma_h_m: float
    sigma_v_m: float
    tau_s: float
    start_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("sigma_h_m", "sigma_v_m", "start_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"estimate error {name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.tau_s) and self.tau_s > 0):
            raise ValueError(f"estimate error tau_s must be a finite time > 0 s, got {self.tau_s!r}")

    @property
    def sigmas_ned_m(self) -> tuple[float, float, float]:
        """Stationary standard deviation per axis [m; N, E, D]."""
        return (self.sigma_h_m, self.sigma_h_m, self.sigma_v_m)


@dataclass
class FaultState:
    """The faults acting on one vehicle (mutated under the fleet lock).

    Attributes:
        seed: the seed of :attr:`rng`.
        loss_in: probability that a packet to the vehicle is lost [0, 1].
        loss_out: probability that a packet from the vehicle is lost [0, 1].
        latency_s: delay added to every packet in both directions [s].
        wind_ned_mps: steady wind [m/s; NED].
        estimate_error: the position estimate's error model, or None (the estimate is the truth).
        estimate_error_ned_m: its current value: estimate minus truth [m; NED] (zero while off).
    """

    seed: int
    loss_in: float = 0.0
    loss_out: float = 0.0
    latency_s: float = 0.0
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gusts: list[Gust] = field(default_factory=list)
    impulses: list[tuple[float, tuple[float, float, float]]] = field(default_factory=list)
    blackouts: list[Blackout] = field(default_factory=list)
    reboot_at_s: float | None = None
    reboot_duration_s: float = 0.0
    estimate_error: EstimateError | None = None
    estimate_error_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    counters: dict[str, int] = field(default_factory=lambda: {"lost_in": 0, "lost_out": 0, "blackout_in": 0, "blackout_out": 0})

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)
        self.estimate_rng = random.Random(f"estimate-error:{self.seed}")
        self._estimate_started = False

    def set_estimate_error(self, model: EstimateError | None) -> None:
        """Switch the estimate error to ``model`` (None: off, the error back to zero); it starts afresh."""
        self.estimate_error = model
        self._estimate_started = False
        self.estimate_error_ned_m = (0.0, 0.0, 0.0)

    def advance_estimate_error(self, now_s: float, dt_s: float) -> tuple[float, float, float]:
        """The estimate's error [m; NED] at ``now_s``, advanced over the physics step ``dt_s`` [s].

        Zero (and no draw) while off or before its start; a stationary draw at the first
        step after the start; then the exact Gauss-Markov transition over ``dt_s``.
        """
        m = self.estimate_error
        if m is None or now_s < m.start_s:
            return self.estimate_error_ned_m
        g = self.estimate_rng.gauss
        sig = m.sigmas_ned_m
        if not self._estimate_started:
            self._estimate_started = True
            self.estimate_error_ned_m = (sig[0] * g(0.0, 1.0), sig[1] * g(0.0, 1.0), sig[2] * g(0.0, 1.0))
        elif dt_s > 0:
            phi = math.exp(-dt_s / m.tau_s)
            k = math.sqrt(max(0.0, 1.0 - phi * phi))
            x = self.estimate_error_ned_m
            self.estimate_error_ned_m = (phi * x[0] + k * sig[0] * g(0.0, 1.0), phi * x[1] + k * sig[1] * g(0.0, 1.0),
                                         phi * x[2] + k * sig[2] * g(0.0, 1.0))
        return self.estimate_error_ned_m

    def reported_accuracy_m(self, now_s: float) -> tuple[float, float] | None:
        """The (horizontal, vertical) 1-sigma accuracy [m] the estimate error says, or None while it is off."""
        m = self.estimate_error
        if m is None or now_s < m.start_s:
            return None
        return (m.sigma_h_m, m.sigma_v_m)

    def blacked_out(self, now_s: float) -> bool:
        """Whether a blackout is active."""
        return any(b.active(now_s) for b in self.blackouts)

    def drop_incoming(self, now_s: float) -> bool:
        """Decide whether a packet to the vehicle is lost (counted)."""
        return self._drop(now_s, self.loss_in, "in")

    def drop_outgoing(self, now_s: float) -> bool:
        """Decide whether a packet from the vehicle is lost (counted)."""
        return self._drop(now_s, self.loss_out, "out")

    def _drop(self, now_s: float, loss: float, direction: str) -> bool:
        """A blackout drops every packet; else one is lost with probability ``loss`` (one draw, only if > 0)."""
        if self.blacked_out(now_s):
            self.counters[f"blackout_{direction}"] += 1
            return True
        if loss > 0 and self.rng.random() < loss:
            self.counters[f"lost_{direction}"] += 1
            return True
        return False

    def external_acc(self, now_s: float) -> np.ndarray:
        """Sum of the active gust accelerations [m/s^2; NED]; forgets finished gusts."""
        self.gusts = [g for g in self.gusts if now_s < g.start_s + g.duration_s]
        acc = np.zeros(3)
        for g in self.gusts:
            if g.active(now_s):
                acc += np.asarray(g.acc_ned_mps2)
        return acc

    def due_impulses(self, now_s: float) -> list[tuple[float, float, float]]:
        """Velocity impulses [m/s; NED] whose time has come (each returned once)."""
        due = [dv for t, dv in self.impulses if t <= now_s]
        self.impulses = [(t, dv) for t, dv in self.impulses if t > now_s]
        return due
