"""The take-off sequence: climb straight up to a safe height, then transit to the plan's start and settle.

PX4: setpoints at the take-off point already stream; OFFBOARD, arm: it
climbs. ArduCopter: GUIDED, arm, NAV_TAKEOFF, and no position target until
the take-off height is reached (a target received while landed replaces the
take-off: ``ModeGuided::set_destination_posvelaccel``). Once every vehicle
is up, the plan's first sample is streamed (the transit), and the mission
clock starts only when every vehicle is settled there: the mean position
and velocity over ``settle_window_s`` within the start tolerances (a single
noisy sample proves nothing either way).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from gcs.commanding import Expectation, expect_armed, expect_landed_state, expect_mode
from gcs.preflight import texts_hint
from gcs.vehicle_run import VehicleRun
from gcs.vehicle_state import VehicleState
from mavlink_bridge.autopilots import profile_for
from mavlink_bridge.link import CommandResult
from mavlink_bridge.telemetry import LandedState

if TYPE_CHECKING:
    from gcs.executor import MissionExecutor

_Step = tuple[str, Callable[[], CommandResult], Expectation]


class TakeoffSequence:
    """Take-off of the whole fleet (see the module docstring)."""

    def __init__(self, fleet: MissionExecutor) -> None:
        self.fleet = fleet

    def takeoff_point(self, r: VehicleRun) -> np.ndarray:
        """Straight above where ``r`` stands, ``takeoff_height_m`` up (or the start's height if higher) [m; ENU]."""
        sc = self.fleet.scenario
        start = r.plan_trajectory.position_enu_m[0]
        ws, margin = sc.workspace, sc.safety.robustness_margin
        top = max(float(start[2]), float(r.ground_enu_m[2]) + self.fleet.options.takeoff_height_m)
        top = min(top, ws.hi[2] - margin)
        return np.array([r.ground_enu_m[0], r.ground_enu_m[1], top])

    def run(self) -> bool:
        """Climb to each take-off point, then transit to the plan's start and settle there; False if it failed."""
        f = self.fleet
        f.clock.sleep_until(f.clock.now() + f.options.prestream_s)  # streaming before OFFBOARD (advice to the sender)
        for name, r in f.runs.items():
            climb = max(float(self.takeoff_point(r)[2] - r.ground_enu_m[2]), 0.3)
            r.transition(VehicleState.TAKING_OFF, "take-off")
            f.took_off = True
            if not self._command_steps(name, r, climb):
                return False
            f.event(f"{name}: taking off to {climb:.1f} m above the ground")
        if not self._wait_heights():
            return False
        for r in f.runs.values():
            r.force_reference(r.plan_trajectory)  # the plan's first sample until the mission starts: the transit
            with r.lock:
                r.send_targets = True
        return self._wait_settled()

    def _steps(self, r: VehicleRun, climb: float) -> list[_Step]:
        """The take-off commands of ``r``, each with the telemetry that proves it took effect."""
        # A lost ACK with the vehicle armed / switched (HEARTBEAT newer than the command) is a success.
        procedure = profile_for(r.autopilot).takeoff
        steps: list[_Step] = [
            (r.offboard_mode_name, functools.partial(r.link.set_mode, procedure.arm_mode),
             expect_mode(r.link, procedure.arm_mode)),
            ("arm", r.link.arm, expect_armed(True)),
        ]
        if procedure.nav_takeoff:  # ArduCopter: a position target alone does not lift it
            steps.append((f"take-off to {climb:.1f} m", functools.partial(r.link.takeoff, climb),
                          expect_landed_state(LandedState.TAKEOFF, LandedState.IN_AIR)))
        return steps

    def _command_steps(self, name: str, r: VehicleRun, climb: float) -> bool:
        """Send ``r``'s take-off commands in order; False when one is refused every time."""
        f = self.fleet
        opts = f.options
        for what, fn, expect in self._steps(r, climb):
            # A refusal of the mode or arm command is retried a little later: on a lossy
            # link PX4 denies OFFBOARD until setpoints have come through again. NAV_TAKEOFF
            # is not idempotent and is sent once (the link resolves a lost ACK).
            tries = 1 if what.startswith("take-off") else opts.command_attempts
            for attempt in range(1, tries + 1):
                if f.command(name, what, fn, expect):
                    break
                if attempt == tries:
                    return False
                f.safe_event(f"{name}: {what}: trying again ({attempt + 1} of {tries})", "WARN")
                f.clock.sleep_until(f.clock.now() + opts.command_retry_s)
            with r.lock:
                r.commanded_s = f.clock.now()
        return True

    def _wait_heights(self) -> bool:
        """Every vehicle within a little of its take-off height (bounded by ``takeoff_timeout_s``)."""
        f = self.fleet
        opts = f.options
        deadline = f.clock.now() + opts.takeoff_timeout_s
        low: list[str] = list(f.runs)
        while f.clock.now() < deadline:
            low = []
            for name, r in f.runs.items():
                snap = r.link.telemetry()
                if snap.local_position is None:
                    low.append(name)
                    continue
                pos, _ = snap.local_position.value.to_scenario(r.frame)
                top = self.takeoff_point(r)
                climb = float(top[2] - r.ground_enu_m[2])
                if pos[2] < top[2] - max(0.2, 0.2 * climb, r.accuracy.vert_m):
                    low.append(name)
            f.monitor.refresh_console()
            if not low:
                f.event("every vehicle reached its take-off height; transit to the plan's start")
                return True
            f.clock.sleep_until(f.clock.now() + 0.1)
            if f.interrupt_pending():
                raise KeyboardInterrupt
        f.event(f"take-off: {', '.join(low)} below the take-off height after {opts.takeoff_timeout_s:g} s"
                + "".join(texts_hint(f.runs[n].link) for n in low), "ERROR")
        return False

    def start_tolerances(self, r: VehicleRun) -> tuple[float, float]:
        """(position [m], speed [m/s]) within which ``r`` counts as settled at its start."""
        opts = self.fleet.options
        acc = r.accuracy
        # The reported speed accuracy (1 sigma), not less: the velocity error is correlated
        # over longer than the settle window (PX4 SIH reports 0.4 m/s; a hovering vehicle's
        # mean estimated speed over 1 s was 0.14-0.32 m/s, above half of it).
        speed = max(opts.start_speed_tolerance_mps, acc.speed_mps or 0.0)
        return max(opts.start_tolerance_m, acc.position_m), speed

    def _wait_settled(self) -> bool:
        """Every vehicle settled at its start (bounded by ``transit_timeout_s``)."""
        f = self.fleet
        opts = f.options
        deadline = f.clock.now() + opts.transit_timeout_s
        history: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {n: [] for n in f.runs}
        far: list[str] = list(f.runs)
        detail: dict[str, str] = {}
        while f.clock.now() < deadline:
            now = f.clock.now()
            far = [name for name, r in f.runs.items() if not self._settled(r, history[name], now, detail)]
            f.monitor.refresh_console()
            if not far:
                f.event("every vehicle is settled at its start position: " +
                        "; ".join(f"{n} {d}" for n, d in detail.items()))
                return True
            f.clock.sleep_until(f.clock.now() + 0.1)
            if f.interrupt_pending():
                raise KeyboardInterrupt
        f.event(f"take-off: {', '.join(far)} not settled at the start position after {opts.transit_timeout_s:g} s ("
                + "; ".join(f"{n}: {detail.get(n, 'no position')}" for n in far) + ")", "ERROR")
        return False

    def _settled(self, r: VehicleRun, h: list[tuple[float, np.ndarray, np.ndarray]], now: float,
                 detail: dict[str, str]) -> bool:
        """Whether ``r``'s mean position and velocity over the settle window (``h``, updated here) are
        within its start tolerances; ``detail`` gets how far it is."""
        window = self.fleet.options.settle_window_s
        snap = r.link.telemetry()
        if snap.local_position is not None and snap.is_fresh("local_position", 0.5):
            pos, vel = snap.local_position.value.to_scenario(r.frame)
            h.append((snap.local_position.received_s, pos, vel))
        while h and h[0][0] < now - window:
            h.pop(0)
        if len(h) < 3 or h[-1][0] - h[0][0] < 0.6 * window:
            return False
        dist = float(np.linalg.norm(np.mean([x[1] for x in h], axis=0) - r.reference.position_enu_m[0]))
        speed = float(np.linalg.norm(np.mean([x[2] for x in h], axis=0)))
        tol_p, tol_v = self.start_tolerances(r)
        detail[r.name] = f"{dist:.2f} m (tolerance {tol_p:.2f}) at {speed:.2f} m/s (tolerance {tol_v:.2f})"
        return dist <= tol_p and speed <= tol_v


__all__ = ["TakeoffSequence"]
