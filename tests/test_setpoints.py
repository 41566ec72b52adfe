"""Setpoint encoding, validation and fixed-deadline streaming (no sockets)."""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from gcs.setpoint_limits import setpoint_limits
from mavlink_bridge.clock import ManualClock
from mavlink_bridge.frames import VehicleFrame, enu_to_geodetic
from mavlink_bridge.setpoints import (
    TYPE_MASK_POS_VEL_ACC_YAW,
    RecordingSink,
    RefusalReason,
    SetpointStreamer,
    SetpointVariant,
    StreamTarget,
    encode_local_ned,
    local_setpoint,
)
from planning.scenario import (
    Box,
    MavlinkConfig,
    Origin,
    ReplanConfig,
    Safety,
    Scenario,
    Timing,
    Vehicle,
)
from planning.trajectory import Trajectory, TrajectorySample

ORIGIN = Origin(47.397742, 8.545594, 488.0)
WORKSPACE = Box("workspace", (-50.0, -50.0, 0.0), (50.0, 50.0, 30.0))


def _vehicle(name: str, home: tuple[float, float, float], sysid: int) -> Vehicle:
    return Vehicle(
        name=name,
        home_enu_m=home,
        home_radius_m=1.0,
        max_velocity_mps=(2.0, 2.0, 1.0),
        max_acceleration_mps2=(1.0, 1.0, 1.0),
        replan_max_velocity_mps=(3.0, 3.0, 1.5),
        replan_max_acceleration_mps2=(2.0, 2.0, 1.5),
        mavlink=MavlinkConfig(system_id=sysid),
    )


SCENARIO = Scenario(
    name="test",
    timing=Timing(dt_s=0.1, horizon_s=10.0, inspect_time_s=1.0, blade_time_s=1.0),
    workspace=WORKSPACE,
    vehicles=(_vehicle("uav1", (0.0, 0.0, 0.0), 1), _vehicle("uav2", (10.0, 5.0, 0.0), 2), _vehicle("uav3", (-10.0, 0.0, 0.0), 3)),
    safety=Safety(min_separation_m=1.0, robustness_margin=0.1),
    replan=ReplanConfig(threshold_m=1.0),
    origin=ORIGIN,
)


def line_trajectory(start: tuple[float, float, float], vel: tuple[float, float, float], horizon_s: float = 10.0, dt: float = 0.1) -> Trajectory:
    """Constant-velocity straight line (exact under Hermite interpolation)."""
    t = np.arange(0.0, horizon_s + dt / 2, dt)
    p = np.asarray(start) + np.outer(t, vel)
    v = np.tile(vel, (t.size, 1))
    return Trajectory(t, p, v, np.zeros_like(p), np.full(t.size, 0.3))


def target(name: str, sink: RecordingSink, *, relaxed: bool = False) -> StreamTarget:
    veh = SCENARIO.vehicle(name)
    return StreamTarget(
        name,
        sink,
        VehicleFrame.at_home(veh, ORIGIN),
        setpoint_limits(SCENARIO, name, allow_replan_limits=relaxed),
        veh.mavlink.system_id,
    )


def test_type_mask_enables_pos_vel_acc_yaw() -> None:
    # ignore bits: only YAW_RATE; not X..AZ (1..256), not FORCE (512), not YAW (1024).
    assert TYPE_MASK_POS_VEL_ACC_YAW == 2048
    assert TYPE_MASK_POS_VEL_ACC_YAW & (1 | 2 | 4 | 8 | 16 | 32 | 64 | 128 | 256 | 512 | 1024) == 0


def test_bytes_on_wire_decode_to_ned_values() -> None:
    frame = VehicleFrame((10.0, 5.0, 0.0))
    sample = TrajectorySample(1.0, (12.0, 8.0, 4.0), (0.5, -1.0, 0.25), (0.1, 0.2, -0.3), 0.0)
    sink = RecordingSink()
    sink.send_message(encode_local_ned(local_setpoint(sample, frame, 1234), target_system=7, target_component=1))
    (msg,) = sink.decoded()
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert sink.packets[0][0] == 0xFD  # MAVLink 2 frame
    assert msg.time_boot_ms == 1234 and msg.target_system == 7 and msg.target_component == 1
    assert msg.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED == 1
    assert msg.type_mask == 2048
    # Relative to the vehicle's origin (10, 5, 0) ENU: 2 east, 3 north, 4 up.
    np.testing.assert_allclose([msg.x, msg.y, msg.z], [3.0, 2.0, -4.0], atol=1e-6)
    np.testing.assert_allclose([msg.vx, msg.vy, msg.vz], [-1.0, 0.5, -0.25], atol=1e-6)
    np.testing.assert_allclose([msg.afx, msg.afy, msg.afz], [0.2, 0.1, 0.3], atol=1e-6)
    assert math.degrees(msg.yaw) == pytest.approx(90.0, abs=1e-4)  # facing east


@settings(max_examples=50, deadline=None)
@given(
    st.tuples(*[st.floats(-40, 40)] * 3),
    st.tuples(*[st.floats(-3, 3)] * 3),
    st.floats(-math.pi, math.pi - 1e-6),
)
def test_encode_decode_round_trip(p: tuple[float, float, float], v: tuple[float, float, float], yaw: float) -> None:
    frame = VehicleFrame((1.0, -2.0, 0.5))
    sample = TrajectorySample(0.0, p, v, (0.0, 0.0, 0.0), yaw)
    sink = RecordingSink()
    sink.send_message(encode_local_ned(local_setpoint(sample, frame, 0), 1))
    (msg,) = sink.decoded()
    back = frame.local_ned_to_scenario([msg.x, msg.y, msg.z])
    np.testing.assert_allclose(back, p, atol=1e-4 * (1 + max(abs(x) for x in p)))
    np.testing.assert_allclose([msg.vy, msg.vx, -msg.vz], v, atol=1e-5)
    assert math.cos(math.pi / 2 - msg.yaw - yaw) == pytest.approx(1.0, abs=1e-6)


def test_global_int_variant() -> None:
    clock = ManualClock()
    sink = RecordingSink()
    streamer = SetpointStreamer(clock, rate_hz=10.0, variant=SetpointVariant.GLOBAL_INT)
    traj = line_trajectory((10.0, 5.0, 3.0), (0.0, 0.0, 0.0))
    streamer.add_vehicle(target("uav2", sink), traj)
    streamer.run_for(0.3)
    msgs = sink.decoded()
    assert len(msgs) == 3
    m = msgs[0]
    assert m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
    assert m.coordinate_frame == mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT == 6
    assert m.type_mask == 2048
    lat, lon, _ = enu_to_geodetic([10.0, 5.0, 3.0], ORIGIN)
    assert m.lat_int == round(float(lat) * 1e7) and m.lon_int == round(float(lon) * 1e7)
    assert m.alt == pytest.approx(3.0, abs=1e-3)  # 3 m above uav2's home (z=0)


def test_fixed_deadlines_exact_count_and_timestamps() -> None:
    clock = ManualClock(start_s=5.0)
    sinks = {n: RecordingSink() for n in SCENARIO.vehicle_names}
    streamer = SetpointStreamer(clock, rate_hz=50.0, boot_time_s=5.0)
    for n in SCENARIO.vehicle_names:
        streamer.add_vehicle(target(n, sinks[n]), line_trajectory(SCENARIO.vehicle(n).home_enu_m, (0.5, 0.0, 0.2)))
    streamer.run_for(2.0)
    for n, sink in sinks.items():
        msgs = sink.decoded()
        assert len(msgs) == 100, n
        assert [m.time_boot_ms for m in msgs] == [20 * k for k in range(100)]
        assert all(m.target_system == SCENARIO.vehicle(n).mavlink.system_id for m in msgs)
    assert clock.now() == pytest.approx(5.0 + 99 * 0.02)
    assert all(s.refused == 0 and s.sent == 100 for s in streamer.stats().values())


def test_lead_sends_the_sample_ahead_of_mission_time_on_the_ticks_own_timestamp() -> None:
    """A vehicle with a 0.6 s response lag is sent, at mission time t, the plan's sample at t + 0.6 s."""
    clock = ManualClock()
    sinks = {"on_time": RecordingSink(), "lead": RecordingSink()}
    streamer = SetpointStreamer(clock, rate_hz=10.0)
    traj = line_trajectory((0.0, 0.0, 2.0), (1.0, 0.5, 0.0))
    base = target("uav1", sinks["on_time"])
    streamer.add_vehicle(base, traj)
    streamer.add_vehicle(StreamTarget("uav1b", sinks["lead"], base.frame, base.limits, 9, lead_s=0.6), traj)
    streamer.run_for(1.0)
    on_time, lead = sinks["on_time"].decoded(), sinks["lead"].decoded()
    assert [m.time_boot_ms for m in lead] == [m.time_boot_ms for m in on_time]
    for a, b in zip(on_time, lead, strict=True):
        t = a.time_boot_ms / 1000.0
        # NED x is north = ENU y (0.5 m/s); NED y is east = ENU x (1 m/s).
        assert (a.x, a.y) == pytest.approx((0.5 * t, 1.0 * t), abs=1e-5)
        assert (b.x, b.y) == pytest.approx((0.5 * (t + 0.6), 1.0 * (t + 0.6)), abs=1e-5)
    with pytest.raises(ValueError, match="setpoint lead"):
        StreamTarget("x", RecordingSink(), base.frame, base.limits, 1, lead_s=-0.1)


def test_samples_follow_trajectory_between_knots() -> None:
    clock = ManualClock()
    sink = RecordingSink()
    # Accelerating along x: p = 0.5*a*t^2, knots every 0.5 s; stream at 20 Hz samples between knots.
    t = np.arange(0.0, 4.01, 0.5)
    a = 0.8
    p = np.stack([0.5 * a * t**2, np.zeros_like(t), np.full_like(t, 2.0)], axis=1)
    v = np.stack([a * t, np.zeros_like(t), np.zeros_like(t)], axis=1)
    acc = np.tile([a, 0.0, 0.0], (t.size, 1))
    traj = Trajectory(t, p, v, acc, np.zeros_like(t))
    streamer = SetpointStreamer(clock, rate_hz=20.0)
    streamer.add_vehicle(target("uav1", sink), traj)
    streamer.run_for(2.0)
    msgs = sink.decoded()
    assert len(msgs) == 40
    for k, m in enumerate(msgs):
        tk = k / 20.0
        assert m.y == pytest.approx(0.5 * a * tk**2, abs=1e-4)  # NED y = east
        assert m.vy == pytest.approx(a * tk, abs=1e-4)
        assert m.afy == pytest.approx(a, abs=1e-4)
        assert m.z == pytest.approx(-2.0, abs=1e-5)


def test_nan_refused_logged_and_last_valid_held(caplog: pytest.LogCaptureFixture) -> None:
    clock = ManualClock()
    sink = RecordingSink()
    t = np.arange(0.0, 2.01, 0.1)
    p = np.stack([0.5 * t, np.zeros_like(t), np.full_like(t, 3.0)], axis=1)
    p[10:, 0] = np.nan  # from t = 1.0 s on the position is NaN
    v = np.tile([0.5, 0.0, 0.0], (t.size, 1))
    traj = Trajectory(t, p, v, np.zeros_like(p), np.zeros_like(t))
    streamer = SetpointStreamer(clock, rate_hz=10.0)
    streamer.add_vehicle(target("uav1", sink), traj)
    with caplog.at_level(logging.DEBUG, logger="mavlink_bridge.setpoints"):
        streamer.run_for(1.5)
    msgs = sink.decoded()
    assert len(msgs) == 15  # held setpoints still stream (PX4 must not lose OFFBOARD)
    assert all(math.isfinite(m.x) and math.isfinite(m.y) for m in msgs)
    stats = streamer.stats()["uav1"]
    # t = 0.9 .. 1.4 sample NaN knots (0.9 interpolates towards the NaN knot at 1.0).
    assert stats.refused == stats.refusals[RefusalReason.NOT_FINITE] == 6
    assert stats.held == 6
    held = msgs[9:]
    assert all(m.y == pytest.approx(0.4, abs=1e-5) for m in held)  # last valid: t = 0.8
    assert all(m.vx == 0.0 and m.vy == 0.0 and m.afy == 0.0 for m in held)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "uav1" in warnings[0].getMessage() and "not_finite" in warnings[0].getMessage()


def test_first_sample_invalid_sends_nothing() -> None:
    clock = ManualClock()
    sink = RecordingSink()
    streamer = SetpointStreamer(clock, rate_hz=10.0)
    streamer.add_vehicle(target("uav1", sink), line_trajectory((0.0, 0.0, 100.0), (0.0, 0.0, 0.0)))
    streamer.run_for(0.5)
    assert sink.packets == []
    s = streamer.stats()["uav1"]
    assert s.refused == 5 and s.refusals[RefusalReason.OUTSIDE_WORKSPACE] == 5 and s.sent == 0


def test_limits_with_tolerance_and_relaxed_replan_limits() -> None:
    strict = setpoint_limits(SCENARIO, "uav1")
    relaxed = setpoint_limits(SCENARIO, "uav1", allow_replan_limits=True)

    def s(p: tuple[float, float, float], v: tuple[float, float, float] = (0, 0, 0), a: tuple[float, float, float] = (0, 0, 0)) -> TrajectorySample:
        return TrajectorySample(0.0, p, v, a, 0.0)

    assert strict.check(s((50.1, 0.0, 5.0))) is None  # within the 0.25 m tolerance
    r = strict.check(s((50.5, 0.0, 5.0)))
    assert r is not None and r.reason is RefusalReason.OUTSIDE_WORKSPACE and "x=" in r.detail
    assert strict.check(s((0, 0, 5), v=(2.05, 0, 0))) is None
    r = strict.check(s((0, 0, 5), v=(2.5, 0, 0)))
    assert r is not None and r.reason is RefusalReason.VELOCITY_LIMIT
    assert relaxed.check(s((0, 0, 5), v=(2.5, 0, 0))) is None
    r = strict.check(s((0, 0, 5), a=(0, 0, -1.5)))
    assert r is not None and r.reason is RefusalReason.ACCELERATION_LIMIT and "az" in r.detail
    assert relaxed.check(s((0, 0, 5), a=(0, 0, -1.5))) is None
    r = strict.check(s((0, 0, 5), v=(math.inf, 0, 0)))
    assert r is not None and r.reason is RefusalReason.NOT_FINITE


def test_swap_trajectory_mid_stream() -> None:
    clock = ManualClock()
    sink = RecordingSink()
    streamer = SetpointStreamer(clock, rate_hz=10.0)
    old = line_trajectory((0.0, 0.0, 2.0), (0.0, 0.0, 0.0))
    new = line_trajectory((0.0, 0.0, 2.0), (0.0, 0.0, 0.0))
    new = Trajectory(new.t_s, new.position_enu_m + [0.0, 0.0, 1.0], new.velocity_enu_mps, new.acceleration_enu_mps2, new.yaw_enu_rad)

    class SwapOnFifth(RecordingSink):
        def send_message(self, msg: mavlink2.MAVLink_message) -> None:
            super().send_message(msg)
            if len(self.packets) == 5:
                streamer.swap_trajectory("uav1", new)

    sink = SwapOnFifth()
    streamer.add_vehicle(target("uav1", sink), old)
    streamer.run_for(1.0)
    zs = [m.z for m in sink.decoded()]
    assert zs == pytest.approx([-2.0] * 5 + [-3.0] * 5)
    with pytest.raises(KeyError, match="uav9"):
        streamer.swap_trajectory("uav9", new)


def test_stall_skips_missed_ticks_without_burst() -> None:
    clock = ManualClock()

    class StallingSink(RecordingSink):
        def send_message(self, msg: mavlink2.MAVLink_message) -> None:
            super().send_message(msg)
            if len(self.packets) == 10:
                clock.advance(0.07)  # the writer stalled for 3.5 periods

    sink = StallingSink()
    streamer = SetpointStreamer(clock, rate_hz=50.0)
    streamer.add_vehicle(target("uav1", sink), line_trajectory((0.0, 0.0, 2.0), (0.1, 0.0, 0.0)))
    streamer.run_for(1.0)
    stamps = [m.time_boot_ms for m in sink.decoded()]
    assert all(s % 20 == 0 for s in stamps)  # every message sits on a deadline
    gaps = np.diff(stamps)
    # Stalled after the 0.18 s tick until 0.25 s: 0.20 and 0.22 are skipped,
    # 0.24 (less than a period late) is sent, then the grid resumes; no burst.
    assert sorted(set(gaps.tolist())) == [20, 60]
    assert streamer.skipped_ticks == 2 and len(stamps) == 48


def test_background_thread_on_driven_clock() -> None:
    clock = ManualClock(auto_advance=False)
    sink = RecordingSink()
    streamer = SetpointStreamer(clock, rate_hz=20.0)
    streamer.add_vehicle(target("uav1", sink), line_trajectory((0.0, 0.0, 2.0), (0.0, 0.0, 0.0)))
    streamer.start(first_deadline_s=0.0)
    give_up = time.monotonic() + 5.0
    while len(sink.packets) < 10 and time.monotonic() < give_up:
        n = len(sink.packets)
        clock.advance(0.001)  # a driver stepping time in 1 ms increments
        while len(sink.packets) == n and clock.now() >= 0.05 * n - 1e-9 and time.monotonic() < give_up:
            time.sleep(0.0005)  # wait for the tick that is due before stepping on
    threading.Timer(0.05, clock.advance, args=(1.0,)).start()  # wakes the sleeping loop
    streamer.stop()
    stamps = [m.time_boot_ms for m in sink.decoded()]
    assert stamps == [50 * k for k in range(10)]


def test_rate_bounds_and_duplicate_vehicle() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        SetpointStreamer(ManualClock(), rate_hz=0.0)
    s = SetpointStreamer(ManualClock())
    assert s.rate_hz == 20.0
    tr = line_trajectory((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    s.add_vehicle(target("uav1", RecordingSink()), tr)
    with pytest.raises(ValueError, match="uav1"):
        s.add_vehicle(target("uav1", RecordingSink()), tr)
    g = SetpointStreamer(ManualClock(), variant=SetpointVariant.GLOBAL_INT)
    no_origin = StreamTarget("x", RecordingSink(), VehicleFrame((0.0, 0.0, 0.0)), setpoint_limits(SCENARIO, "uav1"), 1)
    with pytest.raises(ValueError, match="origin"):
        g.add_vehicle(no_origin, tr)


def test_refused_realtime_priority_falls_back_with_warning(caplog: pytest.LogCaptureFixture) -> None:
    clock = ManualClock(auto_advance=False)
    sink = RecordingSink()
    streamer = SetpointStreamer(clock, rate_hz=20.0, realtime_priority=1000)  # out of range: refused
    streamer.add_vehicle(target("uav1", sink), line_trajectory((0.0, 0.0, 2.0), (0.0, 0.0, 0.0)))
    with caplog.at_level(logging.WARNING, logger="mavlink_bridge.setpoints"):
        streamer.start(first_deadline_s=0.0)
        assert wait_for(lambda: len(sink.packets) == 1)
        threading.Timer(0.05, clock.advance, args=(0.01,)).start()
        streamer.stop()
    assert not streamer.realtime_active
    assert any("realtime priority 1000 refused" in r.getMessage() for r in caplog.records)


def wait_for(pred: object, timeout_s: float = 2.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():  # type: ignore[operator]
            return True
        time.sleep(0.002)
    return False


def test_failing_sink_does_not_stop_other_vehicles(caplog: pytest.LogCaptureFixture) -> None:
    class BrokenSink(RecordingSink):
        def send_message(self, msg: mavlink2.MAVLink_message) -> None:
            raise ConnectionError("link is closed")

    clock = ManualClock()
    good = RecordingSink()
    streamer = SetpointStreamer(clock, rate_hz=10.0)
    streamer.add_vehicle(target("uav1", BrokenSink()), line_trajectory((0.0, 0.0, 2.0), (0.0, 0.0, 0.0)))
    streamer.add_vehicle(target("uav2", good), line_trajectory((10.0, 5.0, 2.0), (0.0, 0.0, 0.0)))
    with caplog.at_level(logging.WARNING, logger="mavlink_bridge.setpoints"):
        streamer.run_for(1.0)
    assert len(good.packets) == 10
    stats = streamer.stats()
    assert stats["uav1"].send_errors == 10 and stats["uav1"].sent == 0
    assert len([r for r in caplog.records if "uav1" in r.getMessage()]) == 1  # no log flood
