"""Telemetry intake: every message of a vehicle's link, on that link's receive thread.

- LOCAL_POSITION_NED: judged by the vehicle's
  :class:`~gcs.plausibility.TelemetryGate`, stamped with the time the vehicle
  measured it (:class:`~gcs.sample_clock.SampleClock`: its time_boot_ms on
  the ground station's clock, so a sample read late from a backlog is not
  compared with a later reference), written to the flight log (marked
  when untrusted), and, when trusted and in the mission, measured against
  the vehicle's reference at that time; the error may trigger a replan
  (:class:`~gcs.replan_trigger.ReplanTrigger`), which never blocks this thread.
- HEARTBEAT: armed and in the offboard mode, or not, into the vehicle's
  status watch (confirmed over two periods before it counts), only for
  messages newer than the last mode/arm command and only in flight.
- SYS_STATUS: a battery below half the minimum, into the battery watch.
- GLOBAL_POSITION_INT: the gate's cross-check of the local position.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from gcs.vehicle_run import VehicleRun
from gcs.vehicle_state import VehicleState
from mavlink_bridge.autopilots import autopilot_from_heartbeat, decode_mode
from mavlink_bridge.frames import geodetic_to_enu, yaw_ned_to_enu

if TYPE_CHECKING:
    from gcs.executor import MissionExecutor

log = logging.getLogger(__name__)

_MAV_MODE_FLAG_SAFETY_ARMED = 128


class TelemetryIntake:
    """What the flight does with each message of each link (see the module docstring)."""

    def __init__(self, fleet: MissionExecutor) -> None:
        self.fleet = fleet

    def on_message(self, r: VehicleRun, msg: Any) -> None:
        """Every message of ``r``'s link, on its receive thread."""
        f = self.fleet
        mtype = msg.get_type()
        if mtype == "LOCAL_POSITION_NED":
            self._on_position(r)
        elif mtype == "HEARTBEAT":
            self._on_heartbeat(r, msg)
        elif mtype == "SYS_STATUS":
            rem = int(getattr(msg, "battery_remaining", -1))
            least = f.options.min_battery_pct / 2
            r.battery_watch.observe(0 <= rem < least, f.clock.now(), f"battery {rem}% (below {least:g}%)")
        elif mtype == "GLOBAL_POSITION_INT" and f.scenario.origin is not None and r.frame.origin is not None:
            try:
                enu = geodetic_to_enu(msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, f.scenario.origin)
            except (ValueError, OverflowError):
                return
            r.gate.note_global(int(msg.time_boot_ms) / 1000.0, np.asarray(enu, dtype=float))

    def _on_heartbeat(self, r: VehicleRun, msg: Any) -> None:
        ap = autopilot_from_heartbeat(int(getattr(msg, "autopilot", 0)))
        if ap is None or msg.get_srcComponent() != r.link.target_component:
            return  # a GCS or another component: not the autopilot's state
        now = self.fleet.clock.now()
        if now <= r.commanded_s or not r.in_states(VehicleState.MISSION, VehicleState.REPLANNING, VehicleState.HOLDING):
            return  # only messages newer than the last command, and only in flight
        if r.autopilot_hold:
            r.status_watch.reset()
            return
        armed = bool(int(msg.base_mode) & _MAV_MODE_FLAG_SAFETY_ARMED)
        mode = decode_mode(ap, int(msg.custom_mode))
        odd = not (armed and mode == r.offboard_mode_name)
        what = "disarmed" if not armed else f"left {r.offboard_mode_name} (now {mode})"
        r.status_watch.observe(odd, now, what)

    def _on_position(self, r: VehicleRun) -> None:
        f = self.fleet
        snap = r.link.telemetry()
        lp = snap.local_position
        if lp is None or lp.received_s <= r.last_sample_s:
            return
        r.last_sample_s = lp.received_s
        pos, vel = lp.value.to_scenario(r.frame)
        vehicle_s = lp.value.time_boot_ms / 1000.0
        check = r.gate.check(vehicle_s, pos, vel, received_s=lp.received_s)
        measured_s = r.sample_clock.stamp(vehicle_s, lp.received_s, learn=check.trusted)
        if f.t0 is None:
            return
        t_sample = measured_s - f.t0  # when the vehicle measured it, not when it was read
        st = snap.status.value if snap.status is not None else None
        yaw = yaw_ned_to_enu(snap.attitude.value.yaw_ned_rad) if snap.attitude is not None else math.nan
        try:
            f.log.state(r.name, t_sample, pos, vel, yaw, st.mode_name if st else "", bool(st and st.armed),
                        trusted=check.trusted, why=check.reason, vehicle_t_s=vehicle_s, read_t_s=lp.received_s - f.t0)
        except Exception:
            log.exception("logging a state failed")
        r.note_sample(t_sample, pos, vel, check.trusted)
        if not check.trusted:
            if r.gate.untrusted_since == lp.received_s:  # once per untrusted spell
                f.safe_event(f"{r.name}: telemetry sample rejected at t={t_sample:.2f} s ({check.reason}); "
                             "not steering on it", "WARN")
            return
        if f.phase != "mission":
            return
        ref_pos = np.asarray(r.reference.sample(max(0.0, t_sample)).position_enu_m)
        error = float(np.linalg.norm(pos - ref_pos))
        r.note_error(t_sample, error, 0.0 <= t_sample <= f.scenario.timing.horizon_s)
        if f.recorder is not None:
            try:
                f.recorder.log_state(t_sample, r.name, pos, yaw)
                f.recorder.log_setpoint(t_sample, r.name, ref_pos)
            except Exception:
                log.exception("recording a state failed")
        f.trigger.maybe_replan(r, t_sample, lp.received_s, pos, vel)


__all__ = ["TelemetryIntake"]
