"""Fault injection for one simulated vehicle, deterministic for a given seed.

Every random decision (which packet is lost) draws from one
``random.Random`` seeded from the fleet seed and the vehicle's system id, so
the same traffic under the same seed loses the same packets. Times are on the
fleet clock [s].
"""

from __future__ import annotations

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


@dataclass
class FaultState:
    """The faults acting on one vehicle (mutated under the fleet lock).

    Attributes:
        seed: the seed of :attr:`rng`.
        loss_in: probability that a packet to the vehicle is lost [0, 1].
        loss_out: probability that a packet from the vehicle is lost [0, 1].
        latency_s: delay added to every packet in both directions [s].
        wind_ned_mps: steady wind [m/s; NED].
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
    counters: dict[str, int] = field(default_factory=lambda: {"lost_in": 0, "lost_out": 0, "blackout_in": 0, "blackout_out": 0})

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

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
