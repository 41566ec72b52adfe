"""Predicate functions and the region / distance formulas built from them.

Each predicate function is a frozen dataclass (structural equality, readable
repr) computing mu over a window of samples with whatever backend it is given,
so the same predicate is evaluated in numpy and built in CasADi. Signals are
named (T, 3) position matrices [m; ENU].

Robustness values are Euclidean distances [m] (section 4.1): inside a box it is
the distance to the nearest face, between two vehicles the distance minus the
threshold.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from planning.geometry import segment_distance
from planning.stl.formula import And, Formula, Matrix, Not, Predicate

_AXES = "xyz"


@dataclass(frozen=True)
class AxisBound:
    """mu = x_j - bound (lower bound) or bound - x_j (upper bound) [m]."""

    signal: str
    axis: int
    bound: float
    upper: bool

    def __call__(self, signals: Mapping[str, Matrix], ops: Any) -> Matrix:
        c = ops.component(signals[self.signal], self.axis)
        return self.bound - c if self.upper else c - self.bound

    def negated(self) -> AxisBound:
        """-mu as a predicate function of the same kind."""
        return AxisBound(self.signal, self.axis, self.bound, not self.upper)


@dataclass(frozen=True)
class Affine:
    """mu = coeffs . x + offset."""

    signal: str
    coeffs: tuple[float, ...]
    offset: float

    def __call__(self, signals: Mapping[str, Matrix], ops: Any) -> Matrix:
        return ops.dot_rows(signals[self.signal], self.coeffs) + self.offset


@dataclass(frozen=True)
class DistanceAtLeast:
    """mu = ||x_a - x_b|| - gamma [m]."""

    a: str
    b: str
    gamma: float

    def __call__(self, signals: Mapping[str, Matrix], ops: Any) -> Matrix:
        return ops.norm_rows(signals[self.a] - signals[self.b]) - self.gamma


@dataclass(frozen=True)
class SegmentDistance:
    """mu = dist(x, segment p0-p1) - bound (``at_least``) or bound - dist [m].

    The distance is to the closest point of the segment (orthogonal projection
    clamped to its ends).
    """

    signal: str
    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    bound: float
    at_least: bool

    def __post_init__(self) -> None:
        if sum((b - a) ** 2 for a, b in zip(self.p0, self.p1, strict=True)) == 0.0:
            raise ValueError(f"segment {self.p0} - {self.p1} has zero length")

    def __call__(self, signals: Mapping[str, Matrix], ops: Any) -> Matrix:
        dist = segment_distance(signals[self.signal], self.p0, self.p1, ops)
        return dist - self.bound if self.at_least else self.bound - dist


def inside_box(signal: str, lo: Sequence[float], hi: Sequence[float], *, name: str | None = None) -> Formula:
    """lo < x < hi on every axis: the conjunction of six face predicates (3a, 3c, 3e).

    Exact robustness: distance to the nearest face (negative outside).
    """
    preds: list[Formula] = []
    for j in range(3):
        preds.append(Predicate(AxisBound(signal, j, float(lo[j]), False), f"{signal}.{_AXES[j]} >= {lo[j]:g}"))
        preds.append(Predicate(AxisBound(signal, j, float(hi[j]), True), f"{signal}.{_AXES[j]} <= {hi[j]:g}"))
    return And(tuple(preds), name=name)


def outside_box(signal: str, lo: Sequence[float], hi: Sequence[float], *, name: str | None = None) -> Formula:
    """not inside the box (3b): exact robustness max over faces of the distance beyond the face."""
    return Not(inside_box(signal, lo, hi), name=name)


def separated(a: str, b: str, gamma_m: float, *, name: str | None = None) -> Formula:
    """||x_a - x_b|| >= gamma (3d)."""
    return Predicate(DistanceAtLeast(a, b, float(gamma_m)), f"|{a} - {b}| >= {gamma_m:g}", name=name)


def segment_distance_band(
    signal: str,
    p0: Sequence[float],
    p1: Sequence[float],
    distance_m: float,
    margin_m: float,
    *,
    name: str | None = None,
) -> Formula:
    """dist(x, segment) in (distance - margin, distance + margin) (second part of 3f)."""
    q0 = (float(p0[0]), float(p0[1]), float(p0[2]))
    q1 = (float(p1[0]), float(p1[1]), float(p1[2]))
    lo, hi = distance_m - margin_m, distance_m + margin_m
    return And(
        (
            Predicate(SegmentDistance(signal, q0, q1, lo, True), f"dist({signal}, blade) >= {lo:g}"),
            Predicate(SegmentDistance(signal, q0, q1, hi, False), f"dist({signal}, blade) <= {hi:g}"),
        ),
        name=name,
    )
