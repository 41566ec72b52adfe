"""One vehicle's flight state machine: every shared per-vehicle record behind one lock.

Three kinds of thread touch a vehicle during a flight: its link's receive
thread (telemetry, deviation checks), the replan workers (a new reference)
and the coordinator's monitor loop (failsafes, landing). Each writes only
through :class:`VehicleMachine`, whose methods take its lock; the reference
the streamer flies changes only in :meth:`VehicleMachine.set_reference`,
which checks, under that lock, that the vehicle is in a state that may take
the new reference and that the new window has not started yet, and does the
swap and its bookkeeping (the pending first-setpoint measurement) as one step.

States (:class:`VehicleState`) and the transitions allowed between them::

    PREFLIGHT -> TAKING_OFF -> MISSION <-> REPLANNING
                                  |  ^         |
                                  v  |         v
                               HOLDING <-------+
    any airborne state -> FAILSAFE -> LANDING -> LANDED
    any airborne state -> LANDING

Every transition is reported through the ``on_transition`` callback (the
coordinator writes it to the flight log and the console).
"""

from __future__ import annotations

import enum
import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from mavlink_bridge.frames import VehicleFrame
from mavlink_bridge.link import VehicleLink
from planning.scenario import Autopilot
from planning.trajectory import Trajectory


class VehicleState(enum.Enum):
    """Where one vehicle is in its flight."""

    PREFLIGHT = "preflight"
    TAKING_OFF = "taking off"
    MISSION = "mission"
    REPLANNING = "replanning"
    HOLDING = "holding"
    FAILSAFE = "failsafe"
    LANDING = "landing"
    LANDED = "landed"


_AIRBORNE = frozenset({VehicleState.TAKING_OFF, VehicleState.MISSION, VehicleState.REPLANNING, VehicleState.HOLDING})

#: Allowed transitions (from -> to). Anything else raises :class:`TransitionError`.
TRANSITIONS: dict[VehicleState, frozenset[VehicleState]] = {
    VehicleState.PREFLIGHT: frozenset({VehicleState.TAKING_OFF, VehicleState.FAILSAFE, VehicleState.LANDING}),
    VehicleState.TAKING_OFF: frozenset({VehicleState.MISSION, VehicleState.HOLDING, VehicleState.FAILSAFE,
                                        VehicleState.LANDING}),
    VehicleState.MISSION: frozenset({VehicleState.REPLANNING, VehicleState.HOLDING, VehicleState.FAILSAFE,
                                     VehicleState.LANDING}),
    VehicleState.REPLANNING: frozenset({VehicleState.MISSION, VehicleState.HOLDING, VehicleState.FAILSAFE,
                                        VehicleState.LANDING}),
    VehicleState.HOLDING: frozenset({VehicleState.REPLANNING, VehicleState.MISSION, VehicleState.FAILSAFE,
                                     VehicleState.LANDING}),
    VehicleState.FAILSAFE: frozenset({VehicleState.LANDING}),
    VehicleState.LANDING: frozenset({VehicleState.LANDED}),
    VehicleState.LANDED: frozenset(),
}


class TransitionError(RuntimeError):
    """A transition the state machine does not allow; the message names the vehicle and both states."""


class SwapRefused(Exception):
    """:meth:`VehicleMachine.set_reference` refused a new reference; ``reason`` says why."""

    def __init__(self, vehicle: str, reason: str) -> None:
        super().__init__(f"{vehicle}: new reference refused: {reason}")
        self.vehicle = vehicle
        self.reason = reason


class ReferenceSink(Protocol):
    """Where the reference goes (a :class:`~mavlink_bridge.setpoints.SetpointStreamer`)."""

    def swap_trajectory(self, name: str, trajectory: Trajectory) -> None:
        """Replace ``name``'s trajectory atomically."""
        ...


@dataclass
class PendingSwap:
    """A swapped-in replan whose first new setpoint has not been sent yet (clock seconds)."""

    t_event_s: float
    #: When the vehicle measured the sample that triggered the replan.
    measured_s: float
    sent_s: float | None = None
    done: threading.Event = field(default_factory=threading.Event)


TransitionHook = Callable[[str, VehicleState, VehicleState, str], None]


class VehicleMachine:
    """One vehicle of a flight: its state, reference and per-vehicle records, under one lock.

    Args:
        name: scenario vehicle name.
        link: its MAVLink link.
        frame: its local NED frame in the scenario.
        plan_trajectory: the planned trajectory [m; scenario ENU, mission time].
        autopilot, offboard_mode_name: firmware, and the name of its offboard mode in HEARTBEAT.
        on_transition: called with (vehicle, old, new, why) after every transition,
            outside the lock; its exceptions are swallowed (a logging error
            must not change the flight).

    Fields written by several threads are only written inside ``with
    machine.lock`` (the methods below do it); plain reads of a float or a
    reference are atomic in CPython and may be done without it.
    """

    def __init__(
        self,
        name: str,
        link: VehicleLink,
        frame: VehicleFrame,
        plan_trajectory: Trajectory,
        *,
        autopilot: Autopilot = Autopilot.PX4,
        offboard_mode_name: str = "",
        on_transition: TransitionHook | None = None,
    ) -> None:
        self.name = name
        self.link = link
        self.frame = frame
        self.plan_trajectory = plan_trajectory
        self.autopilot = autopilot
        self.offboard_mode_name = offboard_mode_name
        self.lock = threading.RLock()
        self._state = VehicleState.PREFLIGHT
        self._reference = plan_trajectory
        self._sink: ReferenceSink | None = None
        self._on_transition = on_transition
        self.history: list[tuple[VehicleState, VehicleState, str]] = []
        #: Whether the streamer's setpoints reach the vehicle (ArduCopter: not until airborne;
        #: nobody once the autopilot holds or lands it).
        self.send_targets = True
        self.ground_enu_m = np.zeros(3)
        # Replanning bookkeeping.
        self.replans = 0
        self.last_replan_t = -math.inf
        self.last_replan_ms: float | None = None
        self.last_latency_ms: float | None = None
        self.retry_at_s: float | None = None
        self.pending: PendingSwap | None = None
        # Telemetry bookkeeping (receive thread).
        self.last_sample_s = -math.inf
        self.error_m = math.nan
        self.max_error_m = 0.0
        self.errors: list[tuple[float, float]] = []
        self.prev_vel: tuple[float, np.ndarray] | None = None
        self.acc_enu_mps2 = np.zeros(3)
        #: Last trusted (mission time [s], position [m; ENU], velocity [m/s; ENU]).
        self.trusted: tuple[float, np.ndarray, np.ndarray] | None = None
        # Failsafe bookkeeping.
        self.lost = False
        self.hold_reason = ""
        #: Where it holds [m; ENU] while HOLDING (None: the autopilot holds it).
        self.hold_point_enu_m: np.ndarray | None = None

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> VehicleState:
        """The current state."""
        return self._state

    @property
    def reference(self) -> Trajectory:
        """The reference being streamed [m; ENU, mission time]."""
        return self._reference

    def attach(self, sink: ReferenceSink) -> None:
        """Set where references go (once the streamer exists); never detached while workers run."""
        with self.lock:
            self._sink = sink

    def transition(self, new: VehicleState, why: str) -> bool:
        """Move to ``new`` (TransitionError if not allowed); False when already there."""
        with self.lock:
            old = self._state
            if old is new:
                return False
            if new not in TRANSITIONS[old]:
                raise TransitionError(f"{self.name}: no transition from {old.value} to {new.value} ({why})")
            self._state = new
            self.history.append((old, new, why))
        if self._on_transition is not None:
            try:
                self._on_transition(self.name, old, new, why)
            except Exception:  # noqa: BLE001 - a report must not change the flight
                pass
        return True

    def try_transition(self, new: VehicleState, why: str, *, only_from: Iterable[VehicleState]) -> bool:
        """Move to ``new`` only if the current state is in ``only_from`` (checked under the lock)."""
        with self.lock:
            if self._state not in set(only_from):
                return False
            return self.transition(new, why)

    def in_states(self, *states: VehicleState) -> bool:
        """Whether the current state is one of ``states``."""
        return self._state in states

    @property
    def airborne_state(self) -> bool:
        """TAKING_OFF, MISSION, REPLANNING or HOLDING (not yet in a failsafe or landing)."""
        return self._state in _AIRBORNE

    # ------------------------------------------------------------------ the reference
    def set_reference(
        self,
        trajectory: Trajectory,
        *,
        allowed: Iterable[VehicleState],
        mission_now_s: float,
        window_start_s: float | None = None,
        pending: PendingSwap | None = None,
        then: VehicleState | None = None,
        why: str = "",
        check: Callable[[], str] | None = None,
    ) -> None:
        """Swap in a new reference, checked and done under the lock.

        Args:
            trajectory: the new full reference (mission time).
            allowed: states in which the swap may happen.
            mission_now_s: mission time now [s].
            window_start_s: where the new part starts [s, mission time]; a
                window that already started (before ``mission_now_s``) is
                refused: splicing it would jump the setpoint.
            pending: the first-setpoint measurement, set before the swap so
                the streamer's first new setpoint is always measured.
            then: the state to move to once swapped.
            check: a last check run under the lock (e.g. against the fleet);
                a non-empty string refuses the swap with that reason.

        Raises:
            SwapRefused: naming why (state, late window, failed check, no streamer).
        """
        with self.lock:
            if self._state not in set(allowed):
                raise SwapRefused(self.name, f"the vehicle is {self._state.value}")
            if window_start_s is not None and window_start_s < mission_now_s - 1e-9:
                raise SwapRefused(
                    self.name,
                    f"late: the window starts at t={window_start_s:.2f} s, already past (now t={mission_now_s:.2f} s)",
                )
            if self._sink is None:
                raise SwapRefused(self.name, "no setpoint stream")
            if check is not None:
                problem = check()
                if problem:
                    raise SwapRefused(self.name, problem)
            self.pending = pending
            self._sink.swap_trajectory(self.name, trajectory)
            self._reference = trajectory
            if then is not None and then is not self._state:
                self.transition(then, why)

    def force_reference(self, trajectory: Trajectory) -> None:
        """Swap in ``trajectory`` whatever the state (failsafe holds); no check."""
        with self.lock:
            self._reference = trajectory
            if self._sink is not None:
                try:
                    self._sink.swap_trajectory(self.name, trajectory)
                except KeyError:
                    pass

    # ------------------------------------------------------------------ records
    def note_sample(self, t_s: float, pos: np.ndarray, vel: np.ndarray, trusted: bool) -> None:
        """A telemetry sample at mission time ``t_s``: acceleration estimate, last trusted state."""
        with self.lock:
            if trusted:
                if self.prev_vel is not None and t_s - self.prev_vel[0] > 1e-3:
                    acc = (vel - self.prev_vel[1]) / (t_s - self.prev_vel[0])
                    self.acc_enu_mps2 = 0.5 * self.acc_enu_mps2 + 0.5 * acc
                self.prev_vel = (t_s, vel)
                self.trusted = (t_s, pos, vel)

    def note_error(self, t_s: float, error_m: float, in_mission: bool) -> None:
        """The position error against the reference at mission time ``t_s`` [m]."""
        with self.lock:
            self.error_m = error_m
            if in_mission:
                self.max_error_m = max(self.max_error_m, error_m)
                self.errors.append((t_s, error_m))

    def note_replan_started(self, t_sample_s: float) -> None:
        """A replan was handed to a worker (cooldown from ``t_sample_s``)."""
        with self.lock:
            self.last_replan_t = t_sample_s

    def note_replan_done(self, accepted: bool, compute_ms: float, latency_ms: float | None, retry_at_s: float | None,
                         pending: PendingSwap | None = None) -> None:
        """A replan finished: counters, when to try again if it failed, and its own
        first-setpoint measurement cleared (never a later replan's)."""
        with self.lock:
            if accepted:
                self.replans += 1
                self.last_replan_ms = compute_ms
                self.last_latency_ms = latency_ms
            self.retry_at_s = retry_at_s
            if pending is not None and self.pending is pending:
                self.pending = None


__all__ = [
    "PendingSwap",
    "ReferenceSink",
    "SwapRefused",
    "TRANSITIONS",
    "TransitionError",
    "VehicleMachine",
    "VehicleState",
]
