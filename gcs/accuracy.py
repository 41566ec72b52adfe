"""What a vehicle's position estimate can resolve: the 1-sigma accuracy it reports, and whether it is valid.

The accuracy sets a flight's start tolerance, its least replan threshold and
the verdict's resolution (docs/flying.md, "Estimate accuracy").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mavlink_bridge.telemetry import TelemetrySnapshot

#: Position accuracy [m, 1 sigma] assumed when a vehicle reports none
#: (no ESTIMATOR_STATUS accuracy, no GPS_RAW_INT h_acc/v_acc). Our in-process
#: simulator reports none; its estimate is the true state.
DEFAULT_ACCURACY_M = 0.05


@dataclass(frozen=True)
class EstimateAccuracy:
    """The 1-sigma accuracy a vehicle reports for its position estimate.

    Attributes:
        horiz_m / vert_m: position accuracy [m].
        speed_mps: speed accuracy [m/s] (None when not reported).
        source: which message said so (``ESTIMATOR_STATUS``, ``GPS_RAW_INT``, ``default``).
    """

    horiz_m: float
    vert_m: float
    speed_mps: float | None
    source: str

    @property
    def position_m(self) -> float:
        """3-D position accuracy [m] (root sum of squares)."""
        return math.hypot(self.horiz_m, self.vert_m)

    def describe(self) -> str:
        """e.g. ``0.30 m horizontal, 0.30 m vertical (GPS_RAW_INT)``."""
        return f"{self.horiz_m:.2f} m horizontal, {self.vert_m:.2f} m vertical ({self.source})"


def estimate_accuracy(snap: TelemetrySnapshot) -> EstimateAccuracy:
    """The accuracy ``snap`` reports: the estimator's own, else the GPS's, else :data:`DEFAULT_ACCURACY_M`."""
    est = snap.estimator.value if snap.estimator is not None else None
    gps = snap.gps.value if snap.gps is not None else None
    speed = gps.vel_acc_mps if gps is not None else None
    if est is not None and est.horiz_accuracy_m is not None and est.vert_accuracy_m is not None:
        return EstimateAccuracy(est.horiz_accuracy_m, est.vert_accuracy_m, speed, est.source)
    if gps is not None and gps.h_acc_m is not None and gps.v_acc_m is not None:
        return EstimateAccuracy(gps.h_acc_m, gps.v_acc_m, speed, "GPS_RAW_INT")
    return EstimateAccuracy(DEFAULT_ACCURACY_M, DEFAULT_ACCURACY_M, speed, "default: the vehicle reports no accuracy")


def estimate_problem(snap: TelemetrySnapshot, need_global: bool) -> str:
    """Why ``snap``'s position estimate is not valid yet ('' when it is); see
    :meth:`~mavlink_bridge.telemetry.TelemetrySnapshot.estimate_problem`."""
    return snap.estimate_problem(need_global)


__all__ = ["DEFAULT_ACCURACY_M", "EstimateAccuracy", "estimate_accuracy", "estimate_problem"]
