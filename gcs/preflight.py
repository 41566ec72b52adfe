"""Pre-flight: connect every vehicle and check that it can fly this plan, before anything is armed.

For each vehicle: a HEARTBEAT from the right system, the telemetry rates
asked for, a valid position estimate (waited for, with progress lines), the
battery, the modes the flight needs, disarmed, near its planned home (when
the scenario has an origin and the vehicle a global position), and the
accuracy it reports (which sets the start tolerance, the least replan
threshold and the verdict's resolution). Every failure is listed
(:class:`PreflightError`); a vehicle that passes becomes a
:class:`~gcs.vehicle_run.VehicleRun` of the flight.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from gcs.accuracy import EstimateAccuracy, estimate_accuracy, estimate_problem
from gcs.failsafe import heartbeat_confirm_s
from gcs.plausibility import PlausibilityLimits, TelemetryGate
from gcs.vehicle_run import VehicleRun
from mavlink_bridge.autopilots import mode_request, profile_for
from mavlink_bridge.frames import VehicleFrame, geodetic_to_enu, ned_to_enu
from mavlink_bridge.link import HeartbeatTimeout, LinkError, VehicleLink
from mavlink_bridge.modes import FlightMode, UnsupportedModeError
from mavlink_bridge.telemetry import HeartbeatStatus
from planning.geometry import box_contains

#: A reported 3-D accuracy [m] this small resolves any multirotor mission's geometry: no waiting for better.
_ACCURATE_ENOUGH_M = 0.1

if TYPE_CHECKING:
    from gcs.executor import MissionExecutor

# MAVLink message ids we ask for at a useful rate.
_LOCAL_POSITION_NED = 32
_ATTITUDE = 30
_EXTENDED_SYS_STATE = 245
_GLOBAL_POSITION_INT = 33
_GPS_RAW_INT = 24


class PreflightError(Exception):
    """Pre-flight checks failed; ``failures`` lists each one (vehicle: what)."""

    def __init__(self, failures: list[str]) -> None:
        self.failures = failures
        super().__init__("; ".join(failures))


def texts_hint(link: VehicleLink, last: int = 3) -> str:
    """The autopilot's last STATUSTEXTs as a hint for an error line ('' when it said nothing)."""
    texts = [t.value.text for t in link.telemetry().status_texts[-last:]]
    return f'; the autopilot said: "{"; ".join(texts)}"' if texts else ""


class Preflight:
    """The pre-flight checks of one flight (see the module docstring); fills ``fleet.runs``."""

    def __init__(self, fleet: MissionExecutor) -> None:
        self.fleet = fleet

    def run(self) -> None:
        """Connect every vehicle and check it can fly this plan; PreflightError lists failures."""
        f = self.fleet
        failures: list[str] = []
        for name in f.scenario.vehicle_names:
            link = f.links.get(name)
            if link is None:
                failures.append(f"{name}: no link configured")
                continue
            status = self._connect(name, link, failures)
            if status is None:
                continue
            problem = self._wait_estimate(name, link)
            if problem:
                failures.append(f"{name}: no valid position estimate within {f.options.position_timeout_s:g} s "
                                f"({problem})" + texts_hint(link))
                continue
            self._settle_accuracy(name, link)
            run = self._check(name, link, status, failures)
            if run is None:
                continue
            f.runs[name] = run
            f.event(f"{name}: position estimate valid; accuracy {run.accuracy.describe()}")
            f.log.accuracy(name, run.accuracy.horiz_m, run.accuracy.vert_m, run.accuracy.source)
            for warning in self.resolution_warnings(run):
                f.event(f"pre-flight: {name}: {warning}", "WARN")
        if failures:
            raise PreflightError(failures)

    def _connect(self, name: str, link: VehicleLink, failures: list[str]) -> HeartbeatStatus | None:
        """The vehicle's first HEARTBEAT (None, with the failure listed, if none came); asks for telemetry rates."""
        f = self.fleet
        timeout = f.options.heartbeat_timeout_s
        try:
            status = link.wait_heartbeat(timeout)
        except HeartbeatTimeout:
            others = link.stats.other_system
            hint = (f" ({others} messages from other MAVLink systems arrived there: is it another vehicle's URL?)"
                    if others else "")
            failures.append(f"{name}: no HEARTBEAT from system {f.scenario.vehicle(name).mavlink.system_id} within "
                            f"{timeout:g} s on {link.connection}{hint}")
            return None
        except (LinkError, OSError) as exc:
            failures.append(f"{name}: cannot open {link.connection}: {exc}")
            return None
        estimator_msg = profile_for(status.autopilot).estimator_message_id
        for msg_id, hz in ((_LOCAL_POSITION_NED, 30.0), (_ATTITUDE, 20.0), (_EXTENDED_SYS_STATE, 5.0),
                           (_GLOBAL_POSITION_INT, 10.0), (_GPS_RAW_INT, 2.0), (estimator_msg, 2.0)):
            try:
                link.request_message_interval(msg_id, hz)
            except LinkError:
                pass  # rates are a wish; the checks below are what matters
        return status

    def _check(self, name: str, link: VehicleLink, status: HeartbeatStatus, failures: list[str]) -> VehicleRun | None:
        """Battery, modes, disarmed, home; the vehicle's run when it can fly (failures listed otherwise)."""
        f = self.fleet
        opts = f.options
        snap = link.telemetry()
        if snap.battery is not None and snap.battery.value.remaining_pct is not None:
            pct = snap.battery.value.remaining_pct
            if 0 <= pct < opts.min_battery_pct:
                failures.append(f"{name}: battery {pct}% below {opts.min_battery_pct:g}%")
        for mode in (FlightMode.OFFBOARD, FlightMode.HOLD, FlightMode.LAND):
            try:
                mode_request(status.autopilot, mode)
            except UnsupportedModeError as exc:
                failures.append(f"{name}: {exc}")
        if status.armed:
            failures.append(f"{name}: already armed; land and disarm it before starting a mission")
        frame, where, why = self._vehicle_frame(name, link)
        traj = f.plan.vehicles[name].trajectory
        start = traj.position_enu_m[0]
        horiz = float(np.linalg.norm(where[:2] - start[:2]))
        region = f.scenario.vehicle(name).home_region
        in_home_xy = box_contains((where[0], where[1], region.center[2]), region.lo, region.hi)
        # Within its home region it climbs and transits to the start inside that region (a previous
        # landing a metre off, PX4 SIH's estimate drift): only a vehicle outside both is elsewhere.
        if why and horiz > opts.home_tolerance_m and not in_home_xy:
            failures.append(
                f"{name}: is {horiz:.1f} m from its planned home {tuple(round(float(x), 2) for x in start)}, "
                f"outside its home region ({why})"
            )
        try:
            offboard = mode_request(status.autopilot, FlightMode.OFFBOARD).name
        except UnsupportedModeError:
            return None  # already listed above
        accuracy = estimate_accuracy(link.telemetry())
        return VehicleRun(name, link, frame, traj, autopilot=status.autopilot, offboard_mode_name=offboard,
                          send_targets=profile_for(status.autopilot).takeoff.targets_during_climb,
                          ground_enu_m=np.asarray(where, dtype=float), accuracy=accuracy,
                          gate=self.gate(name, accuracy), confirm_s=heartbeat_confirm_s(opts.heartbeat_period_s),
                          on_transition=f.on_transition)

    def _poll(self, timeout_s: float, step_s: float, done: Callable[[], bool], progress: Callable[[float], str]) -> bool:
        """Ask ``done()`` every ``step_s`` [clock s] until it is true (True) or ``timeout_s`` has passed
        (False); the event ``progress(elapsed_s)`` every ``progress_every_s``; Ctrl-C honoured."""
        f = self.fleet
        clock = f.clock
        t_start = clock.now()
        next_progress = t_start + f.options.progress_every_s
        while not done():
            now = clock.now()
            if now - t_start >= timeout_s:
                return False
            if now >= next_progress:
                f.event(progress(now - t_start))
                next_progress += f.options.progress_every_s
            clock.sleep_until(now + step_s)
            if f.interrupt_pending():
                raise KeyboardInterrupt
        return True

    def _wait_estimate(self, name: str, link: VehicleLink) -> str:
        """Wait (at most ``position_timeout_s``) until ``link``'s position estimate is valid; '' or why not.

        Valid: fresh LOCAL_POSITION_NED (and GLOBAL_POSITION_INT when the
        scenario has an origin), a 3-D GPS fix if GPS_RAW_INT comes, and the
        estimator's own flags (EKF_STATUS_REPORT / ESTIMATOR_STATUS) if it
        reports them. A progress line goes out every ``progress_every_s``.
        """
        f = self.fleet
        timeout = f.options.position_timeout_s
        need_global = f.scenario.origin is not None
        problem = [""]

        def valid() -> bool:
            problem[0] = estimate_problem(link.telemetry(), need_global)
            return not problem[0]

        self._poll(timeout, 0.1, valid, lambda elapsed: f"{name}: waiting for a valid position estimate "
                   f"({problem[0]}); {elapsed:.0f} of {timeout:g} s")
        return problem[0]

    def _settle_accuracy(self, name: str, link: VehicleLink) -> None:
        """Wait (at most ``accuracy_timeout_s``) until ``link``'s reported 3-D accuracy is within the
        scenario's robustness margin or has stopped improving (under 10 % better than
        ``accuracy_stable_s`` ago); a progress line every ``progress_every_s``, a warning at the bound.
        A vehicle that reports no accuracy (our simulator) is not waited for."""
        f = self.fleet
        opts, clock = f.options, f.clock
        goal = max(f.scenario.safety.robustness_margin, _ACCURATE_ENOUGH_M)
        history: list[tuple[float, float]] = []
        last = [estimate_accuracy(link.telemetry())]

        def settled() -> bool:
            acc = last[0] = estimate_accuracy(link.telemetry())
            now = clock.now()
            history.append((now, acc.position_m))
            if acc.source.startswith("default") or acc.position_m <= goal:
                return True
            before = [a for t, a in history if t <= now - opts.accuracy_stable_s]
            return bool(before) and acc.position_m >= 0.9 * before[-1]

        if not self._poll(opts.accuracy_timeout_s, 0.2, settled, lambda elapsed: (
                f"{name}: waiting for the estimate's accuracy to settle ({last[0].position_m:.2f} m 3-D, "
                f"the mission's margin {goal:g} m); {elapsed:.0f} of {opts.accuracy_timeout_s:g} s")):
            f.event(f"{name}: the estimate's accuracy ({last[0].describe()}) did not settle within "
                    f"{opts.accuracy_timeout_s:g} s; flying with it", "WARN")

    def _vehicle_frame(self, name: str, link: VehicleLink) -> tuple[VehicleFrame, np.ndarray, str]:
        """The vehicle's local frame in the scenario, where it is, and how we know.

        With a scenario origin and a global position, the offset of the EKF
        origin comes from GPS (and the home check is real). Otherwise the
        vehicle is assumed to stand on the ground below its planned home.
        """
        sc = self.fleet.scenario
        snap = link.telemetry()
        assert snap.local_position is not None
        local_enu = ned_to_enu(np.asarray(snap.local_position.value.pos_ned_m))
        origin = sc.origin
        gp = snap.global_position
        if origin is not None and gp is not None and snap.is_fresh("global_position", 2.0):
            here = geodetic_to_enu(gp.value.lat_deg, gp.value.lon_deg, gp.value.alt_msl_m, origin)
            here = np.asarray(here, dtype=float)
            return VehicleFrame(tuple(here - local_enu), origin), here, "from its global position"
        home = np.asarray(sc.vehicle(name).home_enu_m, dtype=float)
        ground = np.array([home[0], home[1], sc.workspace.lo[2]])
        self.fleet.event(f"{name}: no global position or scenario origin; assuming it stands below its planned home",
                         "WARN")
        return VehicleFrame(tuple(ground - local_enu), origin), ground, ""

    def resolution_warnings(self, r: VehicleRun) -> list[str]:
        """Where the scenario's geometry is finer than ``r``'s estimate can resolve."""
        f = self.fleet
        sc, acc = f.scenario, r.accuracy
        out: list[str] = []
        start = r.plan_trajectory.position_enu_m[0]
        above = float(start[2] - r.ground_enu_m[2])
        if above < 3.0 * acc.vert_m:
            top = f.takeoff.takeoff_point(r)[2] - r.ground_enu_m[2]
            out.append(f"the plan starts {above:.2f} m above the ground, within 3 sigma ({3 * acc.vert_m:.2f} m) of "
                       f"the height estimate; it takes off to {top:.2f} m first")
        margin = sc.safety.robustness_margin
        if margin < acc.position_m:
            out.append(f"the robustness margin {margin:g} m is below the estimate's accuracy ({acc.position_m:.2f} m): "
                       "a requirement met by less than that cannot be verified from telemetry")
        for t in sc.targets:
            if r.name in t.vehicles:
                half = min(t.region.half_size[:2])
                if half < acc.horiz_m:
                    out.append(f"target {t.name}: half its width ({half:.2f} m) is below the horizontal accuracy")
        threshold = f.trigger.threshold_m(r)
        eta = sc.replan.threshold_m if f.options.replan_threshold_m is None else f.options.replan_threshold_m
        if threshold > eta:
            out.append(f"replan threshold raised from {eta:g} m to {threshold:.2f} m "
                       f"({f.options.threshold_sigmas:g} x the 3-D accuracy), so noise alone does not replan")
        return out

    def gate(self, name: str, accuracy: EstimateAccuracy) -> TelemetryGate:
        """The telemetry gate of ``name``: bounds from its relaxed limits and its accuracy."""
        v = self.fleet.scenario.vehicle(name)
        return TelemetryGate(name, PlausibilityLimits.for_vehicle(
            v.replan_max_acceleration_mps2, v.replan_max_velocity_mps, accuracy.position_m, accuracy.speed_mps))


__all__ = ["Preflight", "PreflightError", "texts_hint"]
