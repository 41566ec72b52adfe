"""The setpoint stream and the mission clock: one streamer for the fleet, from take-off to the end of the landing.

One :class:`~mavlink_bridge.setpoints.SetpointStreamer` thread sends every
vehicle's setpoints on fixed deadlines (SCHED_FIFO when the OS grants it:
p99 timing error 1 ms instead of tens of ms on a loaded machine,
benchmarks/results/streaming.json); it never waits for anything else. A vehicle
with a ``mavlink.setpoint_lead`` is sent its reference that far ahead of
mission time (its controller's lag; docs/flying.md). Until
the climb is done every vehicle is held at its take-off point (PX4 climbs to
it in OFFBOARD; ArduCopter gets nothing until airborne). Mission time 0 is
put on a streamer tick, so every setpoint is sampled at a multiple of its
period. Each vehicle's sink notes the first *new* setpoint after a replan's
swap (the operator's latency figure ends there).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from gcs.replanning import hold_trajectory
from gcs.setpoint_limits import setpoint_limits
from gcs.vehicle_run import VehicleRun
from mavlink_bridge.clock import Clock
from mavlink_bridge.setpoints import SetpointStreamer, StreamTarget

if TYPE_CHECKING:
    from gcs.executor import MissionExecutor


class TimedSink:
    """The streamer's sink for one vehicle: sends, and notes the first new setpoint after a swap.

    A setpoint is *new* when it was sampled (its ``time_boot_ms``, which the
    streamer derives from its deadline on the shared clock) at or after the
    replan's ``t_event``: earlier samples of the spliced reference are the old
    trajectory's. A vehicle streamed ``lead_s`` ahead is sent the sample of
    mission time tick + ``lead_s``. ``t0`` gives the clock time of mission time 0
    (None before).
    """

    def __init__(self, run: VehicleRun, clock: Clock, t0: Callable[[], float | None], lead_s: float = 0.0) -> None:
        self._run = run
        self._clock = clock
        self._t0 = t0
        self._lead_s = lead_s

    def send_message(self, msg: Any) -> None:
        if not self._run.send_targets:
            return  # ArduCopter taking off, or the autopilot holds / lands it: no position target
        self._run.link.send_message(msg)
        p = self._run.pending
        t0 = self._t0()
        if p is None or p.sent_s is not None or t0 is None:
            return
        sample_t = getattr(msg, "time_boot_ms", 0) / 1000.0 - t0 + self._lead_s
        if sample_t >= p.t_event_s - 1e-3:
            p.sent_s = self._clock.now()
            p.done.set()


class FleetStream:
    """The fleet's setpoint stream (see the module docstring); ``streaming`` while setpoints go out."""

    def __init__(self, fleet: MissionExecutor) -> None:
        self.fleet = fleet
        self.streamer: SetpointStreamer | None = None
        self.streaming = False
        self._t0_s = 0.0

    def start(self) -> None:
        """Every vehicle held at its take-off point, streamed from now on."""
        f = self.fleet
        streamer = SetpointStreamer(f.clock, rate_hz=f.options.rate_hz, realtime_priority=f.options.realtime_priority)
        for name, r in f.runs.items():
            # Relaxed (replan) limits: the vehicle's own envelope. The velocity slack
            # lets a replan brake a vehicle a gust pushed beyond it; NaN, positions
            # outside the workspace and absurd values are still refused.
            limits = setpoint_limits(f.scenario, name, allow_replan_limits=True, velocity_tolerance_mps=1.5)
            lead_s = f.scenario.vehicle(name).mavlink.setpoint_lead_s
            sink = TimedSink(r, f.clock, lambda: f.t0, lead_s)
            target = StreamTarget(name, sink, r.frame, limits, r.link.target_system or 1, r.link.target_component,
                                  lead_s=lead_s)
            yaw0 = float(r.reference.sample(r.reference.t0_s).yaw_enu_rad)
            takeoff_hold = hold_trajectory(-1e9, f.takeoff.takeoff_point(r), yaw0, 0.0)
            streamer.add_vehicle(target, takeoff_hold)
            r.force_reference(takeoff_hold)
        self._t0_s = f.clock.now()
        for r in f.runs.values():
            r.attach(streamer)
        streamer.start(first_deadline_s=self._t0_s, mission_start_s=self._t0_s + 1e9)
        self.streamer = streamer
        self.streaming = True

    def start_mission_clock(self, lead_s: float = 0.5) -> float:
        """Mission time 0 on the first streamer tick at least ``lead_s`` from now; its clock time [s]."""
        assert self.streamer is not None
        clock = self.fleet.clock
        period = 1.0 / self.fleet.options.rate_hz
        t0 = self._t0_s + math.ceil((clock.now() + lead_s - self._t0_s) / period) * period
        self.streamer.mission_start_s = t0
        return t0

    def stop(self) -> None:
        """Stop sending setpoints (the streamer object stays: workers may still hold it)."""
        self.streaming = False
        if self.streamer is not None:
            self.streamer.stop()


__all__ = ["FleetStream", "TimedSink"]
