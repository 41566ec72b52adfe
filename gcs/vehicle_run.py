"""A vehicle of one flight: its state machine plus what the fleet coordinator knows of it.

:class:`VehicleRun` is a :class:`~gcs.vehicle_state.VehicleMachine` (state,
reference, per-vehicle records under one lock) with the flight's view of the
vehicle added: its estimate's accuracy, its telemetry gate, the watches that
confirm an odd HEARTBEAT or SYS_STATUS, and whether the autopilot holds it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gcs.accuracy import EstimateAccuracy
from gcs.failsafe import StatusWatch
from gcs.plausibility import TelemetryGate
from gcs.sample_clock import SampleClock
from gcs.vehicle_state import VehicleMachine
from mavlink_bridge.frames import VehicleFrame
from mavlink_bridge.link import VehicleLink
from planning.trajectory import Trajectory


class VehicleRun(VehicleMachine):
    """A vehicle of this flight (see the module docstring).

    Args:
        name, link, frame, plan_trajectory: as :class:`~gcs.vehicle_state.VehicleMachine`.
        accuracy: what its estimate reports (1 sigma).
        gate: judges each of its position samples.
        (Its samples are stamped by :attr:`sample_clock`: the vehicle's own time on the ground
        station's clock, back-dated by at most the gate's ``stall_s``.)
        confirm_s: an odd HEARTBEAT / SYS_STATUS counts once confirmed over this long [clock s].
        send_targets: whether setpoints reach it from the start (ArduCopter: not until airborne).
        ground_enu_m: where it stands [m; scenario ENU].
        machine: the state machine's keywords (``autopilot``, ``offboard_mode_name``, ``on_transition``).
    """

    def __init__(self, name: str, link: VehicleLink, frame: VehicleFrame, plan_trajectory: Trajectory, *,
                 accuracy: EstimateAccuracy, gate: TelemetryGate, confirm_s: float, send_targets: bool = True,
                 ground_enu_m: np.ndarray | None = None, **machine: Any) -> None:
        super().__init__(name, link, frame, plan_trajectory, **machine)
        self.send_targets = send_targets
        self.ground_enu_m = np.zeros(3) if ground_enu_m is None else ground_enu_m
        self.accuracy = accuracy
        self.gate = gate
        #: When the vehicle measured each sample, on the ground station's clock (receive thread).
        self.sample_clock = SampleClock(max_backdate_s=gate.limits.stall_s)
        #: HEARTBEAT: armed and in the offboard mode, confirmed over two periods.
        self.status_watch = StatusWatch(confirm_s)
        #: SYS_STATUS: battery below half the minimum, confirmed the same way.
        self.battery_watch = StatusWatch(confirm_s)
        #: Clock time of the last mode/arm command: the state is judged only from messages newer than this.
        self.commanded_s = -math.inf
        #: The autopilot holds it (its own HOLD/BRAKE): no setpoints, no replans.
        self.autopilot_hold = False
        #: Another vehicle asked it to replan (why), e.g. a hold in its path.
        self.replan_requested = ""
        self.alarmed = False


__all__ = ["VehicleRun"]
