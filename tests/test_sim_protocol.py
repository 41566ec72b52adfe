"""The simulator on the wire, driven by raw pymavlink over loopback on a ManualClock.

Each test flies faster than real time: the fleet only moves when stepped, and a
raw pymavlink "GCS" socket bound to the vehicle's remote port talks to it.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.clock import ManualClock
from mavlink_bridge.sim.fleet import SimFleet
from planning.scenario import Autopilot
from tests.sim_support import GcsSocket, fleet_specs, free_udp_base, pump

NAN = math.nan
POS_YAW_MASK = 2552  # position + yaw, as MAVSDK sends


@pytest.fixture
def px4() -> Iterator[tuple[SimFleet, GcsSocket]]:
    yield from _fleet(Autopilot.PX4)


@pytest.fixture
def ardupilot() -> Iterator[tuple[SimFleet, GcsSocket]]:
    yield from _fleet(Autopilot.ARDUPILOT)


def _fleet(kind: Autopilot) -> Iterator[tuple[SimFleet, GcsSocket]]:
    base = free_udp_base(1)
    gcs = GcsSocket(base)
    fleet = SimFleet(fleet_specs(1, kind), ManualClock(), base_port=base, gcs_port=None)
    with fleet.start():
        assert pump(fleet, gcs, 1.1, lambda m: m.get_type() == "HEARTBEAT") is not None
        # Pre-flight as a ground station does it: wait until the estimate is valid (EKF start-up).
        assert pump(fleet, gcs, 10.0, lambda m: m.get_type() == "GLOBAL_POSITION_INT") is not None
        yield fleet, gcs
    gcs.close()


def command(fleet: SimFleet, gcs: GcsSocket, cmd: int, *params: float) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    gcs.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))
    ack = pump(fleet, gcs, 0.5, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
    assert ack is not None, f"no COMMAND_ACK for {cmd}"
    return int(ack.result)


def setpoint(gcs: GcsSocket, n: float, e: float, d: float, mask: int = POS_YAW_MASK) -> None:
    gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, n, e, d, 0, 0, 0, 0, 0, 0, 0.0, 0.0))


def stream(fleet: SimFleet, gcs: GcsSocket, seconds: float, rate_hz: float, target: tuple[float, float, float]) -> None:
    for _ in range(int(round(seconds * rate_hz))):
        setpoint(gcs, *target)
        pump(fleet, gcs, 1.0 / rate_hz)


def last(gcs: GcsSocket, kind: str) -> mavlink.MAVLink_message:
    return next(m for m in reversed(gcs.received) if m.get_type() == kind)


OFFBOARD = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)


def takeoff_px4(fleet: SimFleet, gcs: GcsSocket) -> None:
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 22, NAN, NAN, NAN, NAN, NAN, NAN, NAN) == mavlink.MAV_RESULT_ACCEPTED
    pump(fleet, gcs, 4.0)
    assert fleet.position_ned_m(0)[2] < -2.0


def test_px4_offboard_accepted_once_a_setpoint_arrived_within_com_of_loss_t(px4) -> None:  # type: ignore[no-untyped-def]
    # Real PX4 (offboardCheck.cpp): one setpoint younger than COM_OF_LOSS_T is enough; there
    # is no "streamed for a whole second" rule (that was the old simulator, issue 9).
    fleet, gcs = px4
    takeoff_px4(fleet, gcs)
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_DENIED  # no setpoint ever
    setpoint(gcs, 0.0, 0.0, -3.0)
    pump(fleet, gcs, 1.2)  # older than COM_OF_LOSS_T (1 s)
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_DENIED
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 3.0, mavlink.MAV_PARAM_TYPE_REAL32))
    pump(fleet, gcs, 0.1)
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED  # 1.3-1.8 s old < 3 s
    assert command(fleet, gcs, 176, 1, 4, 3) == mavlink.MAV_RESULT_ACCEPTED  # back to hold
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    pump(fleet, gcs, 0.1)
    setpoint(gcs, 0.0, 0.0, -3.0)  # MAVSDK's set_position_ned, then at once start()
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    stream(fleet, gcs, 5.0, 20.0, (2.0, 1.0, -3.0))
    assert fleet.mode_name(0) == "OFFBOARD"
    hb = last(gcs, "HEARTBEAT")
    assert hb.custom_mode == 393216 and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert math.dist(fleet.position_ned_m(0), (2.0, 1.0, -3.0)) < 0.1


def test_px4_setpoint_loss_holds_after_com_of_loss_t_then_lands(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_FAIL_ACT_T", 2.0, mavlink.MAV_PARAM_TYPE_REAL32))
    pump(fleet, gcs, 0.1)
    takeoff_px4(fleet, gcs)
    stream(fleet, gcs, 1.2, 20.0, (0.0, 0.0, -3.0))
    setpoint(gcs, 0.0, 0.0, -3.0)
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    t_last = fleet.clock.now()
    # Stop streaming; the mode must stay OFFBOARD for COM_OF_LOSS_T (1 s), then hold.
    pump(fleet, gcs, 0.9)
    assert fleet.mode_name(0) == "OFFBOARD"
    pump(fleet, gcs, 0.3)
    assert fleet.mode_name(0) == "AUTO.LOITER"
    assert 1.0 <= fleet.clock.now() - t_last <= 1.3
    assert last(gcs, "HEARTBEAT").custom_mode in (393216, 50593792)
    # After COM_FAIL_ACT_T (2 s) in hold, COM_OBL_RC_ACT = 4 lands it.
    pump(fleet, gcs, 2.2)
    assert fleet.mode_name(0) == "AUTO.LAND"
    pump(fleet, gcs, 8.0)
    assert fleet.position_ned_m(0)[2] == 0.0
    assert not fleet.armed(0)
    assert fleet.counters(0)["failsafes"] == 1


def test_ardupilot_guided_ignores_setpoints_until_armed_takeoff(ardupilot) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = ardupilot
    assert last(gcs, "HEARTBEAT").autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert command(fleet, gcs, 176, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
    assert fleet.mode_name(0) == "GUIDED"
    assert command(fleet, gcs, 22, 0, 0, 0, 0, 0, 0, 3.0) == mavlink.MAV_RESULT_DENIED  # disarmed
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
    stream(fleet, gcs, 2.0, 10.0, (2.0, 0.0, -4.0))
    assert fleet.position_ned_m(0)[2] == 0.0  # ignored on the ground
    assert fleet.counters(0)["setpoints_ignored"] >= 19
    assert command(fleet, gcs, 22, 0, 0, 0, 0, 0, 0, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    pump(fleet, gcs, 4.0)
    assert fleet.position_ned_m(0)[2] == pytest.approx(-3.0, abs=0.3)
    stream(fleet, gcs, 5.0, 10.0, (2.0, 0.0, -4.0))
    assert math.dist(fleet.position_ned_m(0), (2.0, 0.0, -4.0)) < 0.15
    assert command(fleet, gcs, 176, 1, 9) == mavlink.MAV_RESULT_ACCEPTED  # LAND
    pump(fleet, gcs, 12.0)
    assert not fleet.armed(0)


def _upload(fleet: SimFleet, gcs: GcsSocket, items: list[tuple]) -> mavlink.MAVLink_message:
    gcs.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), 0))
    while True:
        m = pump(fleet, gcs, 1.0, lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK"))
        assert m is not None, "vehicle stopped requesting items"
        if m.get_type() == "MISSION_ACK":
            return m
        gcs.send(mavlink.MAVLink_mission_item_int_message(1, 1, *items[m.seq]))


def _download(fleet: SimFleet, gcs: GcsSocket) -> list[mavlink.MAVLink_message]:
    gcs.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    count = pump(fleet, gcs, 1.0, lambda m: m.get_type() == "MISSION_COUNT")
    assert count is not None
    out = []
    for seq in range(count.count):
        gcs.send(mavlink.MAVLink_mission_request_int_message(1, 1, seq, 0))
        item = pump(fleet, gcs, 1.0, lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s)
        assert item is not None
        out.append(item)
    gcs.send(mavlink.MAVLink_mission_ack_message(1, 1, 0, 0))
    return out


def _mission(fleet: SimFleet) -> list[tuple]:
    geo = fleet.node(0).spec.home_geo
    def ll(n: float, e: float) -> tuple[int, int]:
        lat, lon, _ = geo.ned_to_geodetic((n, e, 0.0))
        return int(round(lat * 1e7)), int(round(lon * 1e7))
    f = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    return [
        (0, f, 22, 1, 1, 0, 0, 0, NAN, *ll(0, 0), 3.0, 0),
        (1, 2, 178, 0, 1, 1, 2.0, -1, 0, 0, 0, 0.0, 0),  # speed 2 m/s
        (2, f, 16, 0, 1, 1.0, 0.5, 0, NAN, *ll(6, 0), 3.0, 0),  # hold 1 s
        (3, f, 16, 0, 1, 0.0, 0.5, 0, NAN, *ll(6, 5), 4.0, 0),
        (4, f, 21, 0, 1, 0, 0, 0, NAN, *ll(6, 5), 0.0, 0),
    ]


def test_mission_round_trip_and_auto_execution(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    items = _mission(fleet)
    ack = _upload(fleet, gcs, items)
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    back = _download(fleet, gcs)
    for sent, got in zip(items, back, strict=True):
        fields = (got.seq, got.frame, got.command, got.autocontinue, got.param1, got.param2, got.param3,
                  got.param4, got.x, got.y, got.z, got.mission_type)
        want = sent[:3] + sent[4:]
        assert all((a == b) or (math.isnan(a) and math.isnan(b)) for a, b in zip(fields, want, strict=True))
    # Fly it in AUTO.MISSION.
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 176, 1, 4, 4) == mavlink.MAV_RESULT_ACCEPTED
    reached = []
    for _ in range(60):
        pump(fleet, gcs, 0.5)
        reached = [m.seq for m in gcs.received if m.get_type() == "MISSION_ITEM_REACHED"]
        if 4 in reached:
            break
    assert reached == [0, 1, 2, 3, 4]
    assert math.dist(fleet.position_ned_m(0), (6.0, 5.0, 0.0)) < 0.6
    # Clear.
    gcs.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 0))
    assert pump(fleet, gcs, 0.5, lambda m: m.get_type() == "MISSION_ACK") is not None
    assert fleet.node(0).mission.items == ()


def test_mission_upload_out_of_sequence_and_timeout(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    items = _mission(fleet)
    gcs.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), 0))
    req = pump(fleet, gcs, 0.5, lambda m: m.get_type() == "MISSION_REQUEST_INT")
    assert req is not None and req.seq == 0
    gcs.send(mavlink.MAVLink_mission_item_int_message(1, 1, *items[2]))  # wrong item
    req = pump(fleet, gcs, 0.5, lambda m: m.get_type() == "MISSION_REQUEST_INT")
    assert req is not None and req.seq == 0
    # Go silent: the vehicle re-requests and finally cancels, keeping the (empty) old mission.
    ack = pump(fleet, gcs, 3.0, lambda m: m.get_type() == "MISSION_ACK")
    assert ack is not None and ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert fleet.node(0).mission.items == ()
    assert fleet.counters(0)["out_of_sequence"] == 1


def test_params_list_read_set_bytewise_int(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    gcs.send(mavlink.MAVLink_param_request_list_message(1, 1))
    pump(fleet, gcs, 0.3)
    values = {m.param_id: m for m in gcs.received if m.get_type() == "PARAM_VALUE"}
    assert "COM_OF_LOSS_T" in values and values["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert len(values) == values["COM_OF_LOSS_T"].param_count
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.5, mavlink.MAV_PARAM_TYPE_REAL32))
    echo = pump(fleet, gcs, 0.3, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T")
    assert echo is not None and echo.param_value == pytest.approx(2.5)
    assert fleet.node(0).params.get("COM_OF_LOSS_T") == 2.5
    # Out of range: refused, the echo carries the value in force.
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 99.0, mavlink.MAV_PARAM_TYPE_REAL32))
    echo = pump(fleet, gcs, 0.3, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T")
    assert echo is not None and echo.param_value == pytest.approx(2.5)
    # PX4 int parameters travel bytewise.
    gcs.send(mavlink.MAVLink_param_request_read_message(1, 1, b"COM_OBL_RC_ACT", -1))
    m = pump(fleet, gcs, 0.3, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OBL_RC_ACT")
    assert m is not None and m.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 4
    # Lowering MPC_XY_VEL_MAX lowers the speed the vehicle flies at.
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    pump(fleet, gcs, 0.1)
    assert fleet.node(0).autopilot.limits().max_velocity_mps[:2] == (1.0, 1.0)


def test_garbage_is_dropped_and_counted_without_crashing(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    rng = __import__("random").Random(7)
    for _ in range(200):
        gcs.send_raw(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
    # A valid frame with a corrupted CRC, and a truncated one.
    hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mavlink.MAVLink(None, 255, 190))
    bad = bytearray(hb)
    bad[-1] ^= 0xFF
    for _ in range(5):
        gcs.send_raw(bytes(bad))
        gcs.send_raw(hb[:-4])
    # A command for another system.
    gcs.send(mavlink.MAVLink_command_long_message(42, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    pump(fleet, gcs, 0.5)
    c = fleet.counters(0)
    assert c["bad_crc"] >= 5
    assert c["truncated"] >= 5
    assert c["bad_data"] + c["bad_crc"] + c["truncated"] >= 50
    assert c["other_system"] == 1
    assert not fleet.armed(0)
    # Still alive and correct.
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED


def test_request_message_and_set_message_interval(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    assert command(fleet, gcs, 512, 148) == mavlink.MAV_RESULT_ACCEPTED
    av = pump(fleet, gcs, 0.3, lambda m: m.get_type() == "AUTOPILOT_VERSION") or last(gcs, "AUTOPILOT_VERSION")
    for cap in ("MAVLINK2", "MISSION_INT", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "PARAM_FLOAT"):
        assert av.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{cap}")
    assert command(fleet, gcs, 512, 242) == mavlink.MAV_RESULT_ACCEPTED
    assert any(m.get_type() == "HOME_POSITION" for m in gcs.received)
    assert command(fleet, gcs, 512, 9999) == mavlink.MAV_RESULT_DENIED
    assert command(fleet, gcs, 511, 30, 100_000) == mavlink.MAV_RESULT_ACCEPTED  # ATTITUDE at 10 Hz
    gcs.received.clear()
    pump(fleet, gcs, 2.0)
    n_att = sum(m.get_type() == "ATTITUDE" for m in gcs.received)
    n_lpos = sum(m.get_type() == "LOCAL_POSITION_NED" for m in gcs.received)
    assert 19 <= n_att <= 21
    assert 39 <= n_lpos <= 41
    assert command(fleet, gcs, 3333) == mavlink.MAV_RESULT_UNSUPPORTED


def _fault_run(seed: int) -> tuple[dict[str, int], list[float]]:
    base = free_udp_base(1)
    gcs = GcsSocket(base)
    fleet = SimFleet(fleet_specs(1), ManualClock(), base_port=base, gcs_port=None, seed=seed)
    with fleet.start():
        fleet.step(fleet.ekf_startup_s + 0.1)  # the estimate is valid: arming is allowed
        fleet.set_packet_loss(0, outgoing=0.3)
        fleet.gust(0, (2.0, -1.0, 0.0), duration_s=0.5, start_in_s=1.0)
        fleet.blackout(0, duration_s=0.5, start_in_s=2.0)
        fleet.node(0).autopilot.arm(True, False, fleet.clock.now())
        fleet.node(0).autopilot.takeoff(math.nan, fleet.clock.now())
        fleet.step(4.0)
        c = fleet.counters(0)
        pos = list(fleet.position_ned_m(0))
    gcs.close()
    return c, pos


def test_faults_are_deterministic_for_a_seed() -> None:
    c1, p1 = _fault_run(5)
    c2, p2 = _fault_run(5)
    c3, _ = _fault_run(6)
    assert c1["lost_out"] == c2["lost_out"] and p1 == p2
    assert c1["lost_out"] != c3["lost_out"]
    assert c1["blackout_out"] > 0
    assert 0.2 < c1["lost_out"] / (c1["messages_out"] - c1["blackout_out"]) < 0.4
    assert abs(p1[1]) > 0.01  # the gust pushed it sideways


def test_reboot_goes_silent_then_boots_disarmed(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    takeoff_px4(fleet, gcs)
    fleet.reboot(0, duration_s=1.0)
    gcs.received.clear()
    pump(fleet, gcs, 0.9)
    assert not gcs.received
    hb = pump(fleet, gcs, 1.0, lambda m: m.get_type() == "HEARTBEAT")
    assert hb is not None and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert fleet.counters(0)["reboots"] == 1


def test_stepping_on_a_manual_clock_never_waits_on_real_time(monkeypatch: pytest.MonkeyPatch) -> None:
    """Why a fleet on a ManualClock runs faster than real time: stepping reads no real clock and never
    sleeps or blocks, so its speed is the machine's alone. (How fast: benchmarks/bench_sim.py's
    real-time factor. Timed here as "5 simulated s in under 5 wall s", it took 4.2 s niced at load 4.)"""
    fleet = SimFleet(fleet_specs(3), ManualClock(), base_port=free_udp_base(3), gcs_port=None)
    real_time: list[str] = []

    def forbidden(name: str, orig: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            real_time.append(name)
            return orig(*args, **kwargs)
        return call

    with fleet.start():
        ticks = fleet.ticks
        with monkeypatch.context() as mp:
            for name in ("sleep", "monotonic", "monotonic_ns", "perf_counter", "perf_counter_ns", "time", "time_ns"):
                mp.setattr(time, name, forbidden(f"time.{name}", getattr(time, name)))
            for cls in (threading.Condition, threading.Event):
                mp.setattr(cls, "wait", forbidden(f"{cls.__name__}.wait", cls.wait))
            fleet.step(5.0)
    assert real_time == []
    assert fleet.clock.now() == pytest.approx(5.0)
    assert fleet.ticks - ticks == round(5.0 / fleet.physics_dt_s)  # every tick ran, none waited


def test_rtl_climbs_returns_home_and_lands(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"RTL_RETURN_ALT", 4.0, mavlink.MAV_PARAM_TYPE_REAL32))
    takeoff_px4(fleet, gcs)
    stream(fleet, gcs, 1.2, 20.0, (0.0, 0.0, -3.0))
    setpoint(gcs, 5.0, 3.0, -3.0)
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    stream(fleet, gcs, 5.0, 20.0, (5.0, 3.0, -3.0))
    assert command(fleet, gcs, 20) == mavlink.MAV_RESULT_ACCEPTED
    lowest_d = 0.0
    for _ in range(40):
        pump(fleet, gcs, 0.5)
        lowest_d = min(lowest_d, fleet.position_ned_m(0)[2])
        if not fleet.armed(0):
            break
    assert lowest_d < -3.8  # climbed to RTL_RETURN_ALT first
    assert math.dist(fleet.position_ned_m(0), (0.0, 0.0, 0.0)) < 0.5
    assert not fleet.armed(0)
