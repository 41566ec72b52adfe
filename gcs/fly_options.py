"""What a flight is told and what it says back: its options, how it ended, and its outcome.

:class:`FlyOptions` holds every tunable of ``gcs fly`` (times in clock seconds,
distances in metres); :class:`FlightEnd` and :class:`FlightOutcome` are what
:meth:`gcs.executor.MissionExecutor.run` returns.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field

from gcs.failsafe import LandingReport
from gcs.flight_log import ReplanRecord


class FlightEnd(enum.Enum):
    """Why a flight ended."""

    COMPLETED = "completed"
    INTERRUPTED = "interrupted by the operator"
    LINK_LOST = "link lost"
    CHECK_FAILED = "in-flight check failed"
    PREFLIGHT_FAILED = "pre-flight checks failed"
    TAKEOFF_FAILED = "take-off failed"
    ERROR = "internal error"



@dataclass(frozen=True)
class FlyOptions:
    """Tunables of a flight (times in clock seconds, distances in metres)."""

    #: SCHED_FIFO priority of the setpoint thread (None: normal scheduling).
    realtime_priority: int | None = 10
    rate_hz: float = 20.0
    monitor_hz: float = 20.0
    heartbeat_timeout_s: float = 5.0
    #: How long pre-flight waits for a valid position estimate [s]. A real
    #: ArduCopter's EKF uses GPS about 30-40 s after start, PX4 SIH's in a few s.
    position_timeout_s: float = 60.0
    #: Period of the "waiting for a position estimate" progress line [s].
    progress_every_s: float = 5.0
    #: Once valid, how long pre-flight waits at most for the estimate's reported
    #: accuracy to settle [s]: to reach the scenario's robustness margin, or to
    #: stop improving (less than 10 % better over ``accuracy_stable_s``). PX4
    #: SIH reports 1.8 m horizontal just after its EKF turns valid, 0.3-0.5 m
    #: some seconds later; the flight keeps the accuracy pre-flight measured.
    accuracy_timeout_s: float = 30.0
    accuracy_stable_s: float = 5.0
    prestream_s: float = 1.2
    #: Climb to at least this height above the ground before anything else [m]:
    #: well above estimator noise (SIH GPS height noise is 0.5 m, 1 sigma), so
    #: the autopilot's land detector lets go. Clipped to the workspace.
    takeoff_height_m: float = 1.5
    #: Bound on the climb to the take-off height [s].
    takeoff_timeout_s: float = 20.0
    #: Bound on the transit from the take-off point to the plan's start and settling there [s].
    transit_timeout_s: float = 30.0
    #: Least start tolerance [m]; the used one is the larger of this and the
    #: vehicle's reported 1-sigma position accuracy (3-D).
    start_tolerance_m: float = 0.15
    #: Least speed tolerance at the start [m/s] (the larger of this and the reported speed accuracy).
    start_speed_tolerance_mps: float = 0.25
    #: Settled at the start = the mean position and velocity over this window are within tolerance [s].
    settle_window_s: float = 1.0
    #: The deviation that triggers a replan is at least this many times the
    #: reported 1-sigma position accuracy (3-D), so noise alone does not replan.
    threshold_sigmas: float = 1.0
    #: Replaces the scenario's ``replan.threshold`` (eta) [m] when set.
    replan_threshold_m: float | None = None
    home_tolerance_m: float = 1.0
    min_battery_pct: float = 20.0
    link_timeout_s: float = 1.5
    #: The vehicles' HEARTBEAT period [s] (MAVLink: 1 Hz). An odd HEARTBEAT or
    #: SYS_STATUS (disarmed, out of the offboard mode, battery low) fails the
    #: flight only when confirmed over two of these periods.
    heartbeat_period_s: float = 1.0
    #: Untrusted telemetry for this long raises "telemetry inconsistent" and the autopilot holds the vehicle [s].
    untrusted_alarm_s: float = 0.3
    #: After a command, how long a lost ACK may be resolved by the telemetry that follows [s].
    confirm_s: float = 2.5
    #: Take-off mode and arm commands refused are tried this many times in all, this far apart [s].
    command_attempts: int = 3
    command_retry_s: float = 0.5
    hold_at_end_s: float = 1.0
    hold_before_land_s: float = 1.0
    #: Bound on confirming every landing (landed and disarmed) [s]. PX4 SIH's land
    #: detector disarmed 10-23 s after LAND was accepted from 3 m (its estimated
    #: climb rate must stay below LNDMC_Z_VEL_MAX while the estimate drifts), once
    #: over 25 s: 45 s leaves room without waiting forever.
    land_timeout_s: float = 45.0
    #: Re-send LAND this often while a vehicle is not in its land mode [s].
    land_resend_s: float = 2.0
    replan: bool = True
    #: Least lead of a replan: it starts from the state predicted this far
    #: after the deviating sample [s], rounded up to a streamer tick. The
    #: executor lengthens it to 1.5 times the replanner's recent compute
    #: time (in clock seconds) plus 10 ms.
    replan_lead_s: float = 0.05
    replan_max_lead_s: float = 0.6
    replan_cooldown_s: float = 0.5
    #: Solves per replan (a late window or a fleet conflict at swap time is retried) before holding.
    replan_attempts: int = 3
    #: Solve a replan once before take-off (warms the solver, measures its time).
    warm_up_replanners: bool = True


@dataclass(frozen=True)
class FlightOutcome:
    """How the flight ended and what it did.

    ``errors`` holds, per vehicle, every (mission time [s], position error
    against the reference being flown [m]) the monitor saw during the mission.
    ``landing`` holds, per vehicle that took off, how its landing ended.
    """

    end: FlightEnd
    message: str
    replans: tuple[ReplanRecord, ...] = field(default_factory=tuple)
    max_error_m: Mapping[str, float] = field(default_factory=dict)
    errors: Mapping[str, tuple[tuple[float, float], ...]] = field(default_factory=dict)
    landing: Mapping[str, LandingReport] = field(default_factory=dict)

    def unconfirmed_landings(self) -> list[LandingReport]:
        """Vehicles that took off and are not confirmed landed and disarmed."""
        return [rep for rep in self.landing.values() if not rep.confirmed]



__all__ = ["FlightEnd", "FlightOutcome", "FlyOptions"]
