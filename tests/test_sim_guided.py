"""ArduCopter GUIDED SET_POSITION_TARGET_LOCAL_NED semantics on the wire (ManualClock, raw pymavlink).

Like ArduCopter 4.x: position + velocity + acceleration targets are fed
forward (and advanced between messages), each type_mask group counts only
when all three axes are given, and GUID_TIMEOUT zeroes the feedforward while
the position target stays where it had been advanced to.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.clock import ManualClock
from mavlink_bridge.sim.fleet import SimFleet
from planning.scenario import Autopilot
from tests.sim_support import GcsSocket, fleet_specs, free_udp_base, pump

PVA_YAW_MASK = 2048  # position + velocity + acceleration + yaw (what our streamer sends)
POS_YAW_MASK = 2552  # position + yaw
POS_ACC_YAW_MASK = 2048 | 8 | 16 | 32  # velocity ignored: invalid for ArduCopter
ALT_M = 5.0


@pytest.fixture
def guided() -> Iterator[tuple[SimFleet, GcsSocket]]:
    """One ArduCopter, armed in GUIDED and hovering at ALT_M above home."""
    base = free_udp_base(1)
    gcs = GcsSocket(base)
    fleet = SimFleet(fleet_specs(1, Autopilot.ARDUPILOT), ManualClock(), base_port=base, gcs_port=None)
    with fleet.start():
        assert pump(fleet, gcs, 1.1, lambda m: m.get_type() == "HEARTBEAT") is not None
        # Pre-flight as a ground station does it: wait until the estimate is valid (EKF start-up).
        assert pump(fleet, gcs, 10.0, lambda m: m.get_type() == "GLOBAL_POSITION_INT") is not None
        assert _command(fleet, gcs, 176, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
        assert _command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
        assert _command(fleet, gcs, 22, 0, 0, 0, 0, 0, 0, ALT_M) == mavlink.MAV_RESULT_ACCEPTED
        pump(fleet, gcs, 6.0)
        assert fleet.position_ned_m(0)[2] == pytest.approx(-ALT_M, abs=0.2)
        yield fleet, gcs
    gcs.close()


def _command(fleet: SimFleet, gcs: GcsSocket, cmd: int, *params: float) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    gcs.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))
    ack = pump(fleet, gcs, 0.5, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
    assert ack is not None, f"no COMMAND_ACK for {cmd}"
    return int(ack.result)


def _send(gcs: GcsSocket, mask: int, pos: tuple[float, ...], vel: tuple[float, ...], acc: tuple[float, ...]) -> None:
    gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, *pos, *vel, *acc, 0.0, 0.0))


def _circle(t: float, r: float = 3.0, w: float = 0.6) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """A horizontal circle at ALT_M through home [NED m, m/s, m/s^2]; 1.8 m/s, 1.08 m/s^2."""
    c, s = math.cos(w * t), math.sin(w * t)
    return (r * (c - 1.0), r * s, -ALT_M), (-r * w * s, r * w * c, 0.0), (-r * w * w * c, -r * w * w * s, 0.0)


def _track_circle(fleet: SimFleet, gcs: GcsSocket, mask: int, seconds: float = 16.0, rate_hz: float = 20.0) -> float:
    """Stream the circle at ``rate_hz``; the worst distance [m] to the reference after the first 8 s (start-up transient)."""
    worst = 0.0
    period = 1.0 / rate_hz
    ticks = int(round(period / fleet.physics_dt_s))
    for k in range(int(seconds * rate_hz)):
        t0 = k * period
        _send(gcs, mask, *_circle(t0))
        for j in range(1, ticks + 1):
            pump(fleet, gcs, fleet.physics_dt_s)
            if t0 >= 8.0:
                ref, _, _ = _circle(t0 + j * fleet.physics_dt_s)
                worst = max(worst, math.dist(fleet.position_ned_m(0), ref))
    return worst


def test_feedforward_tracks_a_moving_trajectory_several_times_better_than_position_only(guided) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = guided
    position_only = _track_circle(fleet, gcs, POS_YAW_MASK)
    pump(fleet, gcs, 4.0)  # settle at the last target before the second run starts from home
    with_ff = _track_circle(fleet, gcs, PVA_YAW_MASK)
    assert fleet.counters(0)["setpoints_ignored"] == 0
    # Position only lags by about speed / MPC_XY_P (1.9 m); with feedforward what is left is the
    # drag the velocity integrator cannot follow round the circle (about 0.15 m, as PX4 in the sim).
    assert with_ff < 0.25, f"feedforward tracking error {with_ff:.3f} m"
    assert position_only > 1.5
    assert position_only > 4.0 * with_ff, f"position only {position_only:.3f} m vs feedforward {with_ff:.3f} m"


def test_guid_timeout_keeps_the_advanced_position_and_drops_the_feedforward(guided) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = guided
    timeout_s = 3.0  # GUID_TIMEOUT default
    # Accelerate to 1 m/s north along a ramp, then fall silent at (n0, 0, -ALT_M) moving at 1 m/s.
    for k in range(40):
        t = k * 0.05
        _send(gcs, PVA_YAW_MASK, (0.25 * t * t, 0.0, -ALT_M), (0.5 * t, 0.0, 0.0), (0.5, 0.0, 0.0))
        pump(fleet, gcs, 0.05)
    n0 = 1.0
    _send(gcs, PVA_YAW_MASK, (n0, 0.0, -ALT_M), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    # Between messages ArduCopter advances the target: still moving on at 1 m/s after 2 s of silence.
    pump(fleet, gcs, 2.0)
    assert fleet.position_ned_m(0)[0] == pytest.approx(n0 + 2.0, abs=0.15)
    assert fleet.velocity_ned_mps(0)[0] == pytest.approx(1.0, abs=0.1)
    # After GUID_TIMEOUT the velocity target is zeroed: it stops at the position reached at the timeout.
    pump(fleet, gcs, 6.0)
    assert fleet.position_ned_m(0)[0] == pytest.approx(n0 + timeout_s, abs=0.1)
    assert np.linalg.norm(fleet.velocity_ned_mps(0)) < 0.05
    assert fleet.mode_name(0) == "GUIDED"


def test_velocity_target_times_out_and_invalid_mask_stops_the_vehicle(guided) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = guided
    _send(gcs, 2048 | 1 | 2 | 4, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 0.0))  # velocity only, east
    pump(fleet, gcs, 2.5)
    assert fleet.velocity_ned_mps(0)[1] == pytest.approx(1.0, abs=0.1)
    pump(fleet, gcs, 4.0)
    east = fleet.position_ned_m(0)[1]
    assert 2.0 < east < 4.0 and abs(fleet.velocity_ned_mps(0)[1]) < 0.05
    # Position + acceleration without velocity is "not valid so stop": it stays put and is counted.
    ignored = fleet.counters(0)["setpoints_ignored"]
    _send(gcs, POS_ACC_YAW_MASK, (10.0, 10.0, -ALT_M), (0.0, 0.0, 0.0), (1.0, 1.0, 0.0))
    pump(fleet, gcs, 3.0)
    assert fleet.counters(0)["setpoints_ignored"] == ignored + 1
    assert math.dist(fleet.position_ned_m(0), (0.0, east, -ALT_M)) < 0.2
    # A single axis ignored ignores the whole group (ArduCopter reads the mask per group): position only.
    _send(gcs, PVA_YAW_MASK | 8 | 64 | 128 | 256, (2.0, east, -ALT_M), (5.0, 5.0, 0.0), (0.0, 0.0, 0.0))
    pump(fleet, gcs, 8.0)
    assert math.dist(fleet.position_ned_m(0), (2.0, east, -ALT_M)) < 0.1
