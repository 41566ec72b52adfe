"""The simulator agrees with the real firmware (issues 9 and 10): one regression test per behaviour.

Each test names the firmware source or the SITL measurement it follows
(../shared/sitl/README.md, ../shared/MAVLINK_NOTES.md) and fails on the
simulator as it was before.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.clock import ManualClock
from mavlink_bridge.sim.fleet import SimFleet
from mavlink_bridge.sim.radio import PEER_TIMEOUT_S
from planning.scenario import Autopilot
from tests.sim_support import GcsSocket, fleet_specs, free_udp_base, pump
from tests.test_sim_protocol import (
    NAN,
    OFFBOARD,
    POS_YAW_MASK,
    _fleet,
    command,
    last,
    setpoint,
    stream,
    takeoff_px4,
)


@pytest.fixture
def px4() -> Iterator[tuple[SimFleet, GcsSocket]]:
    yield from _fleet(Autopilot.PX4)


@pytest.fixture
def ardupilot() -> Iterator[tuple[SimFleet, GcsSocket]]:
    yield from _fleet(Autopilot.ARDUPILOT)

POS_MASK = POS_YAW_MASK
FRAME_CHECK_TEXT = "Arm: Motors: Check frame class and type"  # ArduCopter 4.7 SITL, measured


def _offboard_at(fleet: SimFleet, gcs: GcsSocket, target: tuple[float, float, float]) -> None:
    takeoff_px4(fleet, gcs)
    setpoint(gcs, *target)
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    stream(fleet, gcs, 4.0, 20.0, target)


def _stream_raw(fleet: SimFleet, gcs: GcsSocket, seconds: float, x: float, y: float, z: float, yaw: float = 0.0) -> None:
    for _ in range(int(seconds * 20)):
        gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_MASK, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0.0))
        pump(fleet, gcs, 0.05)


# --------------------------------------------------------------------------- PX4 setpoints
@pytest.mark.parametrize("bad", [math.inf, -math.inf, NAN])
def test_px4_non_finite_position_field_stops_and_waits(px4, bad: float) -> None:  # type: ignore[no-untyped-def]
    # PX4: a non-finite field is "not controlled"; x without a finite target is invalid input,
    # and the position controller stops where it is (generateFailsafeSetpoint: zero velocity).
    fleet, gcs = px4
    _offboard_at(fleet, gcs, (0.0, 0.0, -3.0))
    before = fleet.position_ned_m(0)
    _stream_raw(fleet, gcs, 3.0, bad, 0.0, -3.0, yaw=math.inf)
    assert math.dist(fleet.position_ned_m(0), before) < 0.3
    assert fleet.mode_name(0) == "OFFBOARD"  # the stream is still alive
    assert fleet.counters(0)["setpoints_invalid"] >= 50
    _stream_raw(fleet, gcs, 4.0, 2.0, 0.0, -3.0)  # a valid setpoint again is flown
    assert math.dist(fleet.position_ned_m(0), (2.0, 0.0, -3.0)) < 0.2


def test_px4_absurd_finite_position_is_flown_at_the_speed_limit(px4) -> None:  # type: ignore[no-untyped-def]
    # 1e30 is finite: PX4's position loop saturates at MPC_XY_VEL_MAX and flies towards it.
    fleet, gcs = px4
    _offboard_at(fleet, gcs, (0.0, 0.0, -3.0))
    _stream_raw(fleet, gcs, 3.0, 1e30, 0.0, -3.0)
    vmax = fleet.node(0).autopilot.limits().max_velocity_mps[0]
    assert fleet.velocity_ned_mps(0)[0] == pytest.approx(vmax, rel=0.1)
    assert all(math.isfinite(v) for v in fleet.position_ned_m(0))


# --------------------------------------------------------------------------- commands
@pytest.mark.parametrize(
    ("cmd", "params"),
    [
        (400, (NAN,)),  # arm with param1 NaN
        (400, (7.0,)),
        (176, (NAN, 6)),  # set mode
        (176, (1, NAN)),
        (224, (NAN,)),  # set mission current
        (511, (NAN, 1e6)),  # set message interval
        (511, (1e30, 1e6)),
        (512, (NAN,)),  # request message
        (246, (NAN,)),  # reboot
        (178, (1, NAN)),  # change speed
    ],
)
def test_every_command_is_acked_and_bad_parameters_are_denied(px4, cmd: int, params: tuple[float, ...]) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    assert command(fleet, gcs, cmd, *params) == mavlink.MAV_RESULT_DENIED
    assert not fleet.armed(0)


# --------------------------------------------------------------------------- mission partner
def test_one_mission_transfer_partner_at_a_time(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    intruder = mavlink.MAVLink(gcs, srcSystem=200, srcComponent=190)
    gcs.send(mavlink.MAVLink_mission_count_message(1, 1, 2, 0))
    req = pump(fleet, gcs, 1.0, lambda m: m.get_type() == "MISSION_REQUEST_INT")
    assert req is not None and req.seq == 0 and req.target_system == 255
    item = (1, 1, 0, mavlink.MAV_FRAME_LOCAL_NED, 16, 0, 1, 0, 0, 0, 0, 0, 0, 5.0, 0)

    def send_as(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> None:
        mav.send(msg)
        for frame in gcs._out:
            gcs.sock.sendto(frame, gcs.vehicle_addr)
        gcs._out.clear()

    # Another system answers the request and starts its own upload: both ignored.
    send_as(intruder, mavlink.MAVLink_mission_item_int_message(*item[:2], 0, *item[3:]))
    send_as(intruder, mavlink.MAVLink_mission_count_message(1, 1, 1, 0))
    pump(fleet, gcs, 0.1)
    assert fleet.counters(0)["other_partner"] == 2
    for seq in (0, 1):
        gcs.send(mavlink.MAVLink_mission_item_int_message(1, 1, seq, *item[3:13], -1.0 - seq, 0))
        pump(fleet, gcs, 0.05)
    ack = last(gcs, "MISSION_ACK")
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED and ack.target_system == 255
    assert [it.z for it in fleet.node(0).mission.items] == [-1.0, -2.0]


# --------------------------------------------------------------------------- telemetry peers
def test_telemetry_peers_expire(px4, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    other.setblocking(False)
    try:
        packer = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        assert gcs.vehicle_addr is not None
        other.sendto(packer.heartbeat_encode(6, 8, 0, 0, 4, 3).pack(packer), gcs.vehicle_addr)
        # Garbage from a third address does not make it a peer.
        other2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        other2.sendto(b"\xfd\x00garbage", gcs.vehicle_addr)
        pump(fleet, gcs, 1.0)
        node = fleet.node(0)
        assert other.getsockname() in node.peers and other2.getsockname() not in node.peers
        other2.close()

        def got() -> int:
            n = 0
            while True:
                try:
                    other.recvfrom(65535)
                except BlockingIOError:
                    return n
                n += 1

        assert got() > 10
        pump(fleet, gcs, PEER_TIMEOUT_S + 1.0)
        got()
        pump(fleet, gcs, 2.0)
        assert got() == 0, "a sender that fell silent still receives telemetry"
        assert other.getsockname() not in node.peers
    finally:
        other.close()


# --------------------------------------------------------------------------- ArduCopter arming
def test_ardupilot_frame_class_unset_refuses_arming_with_the_firmwares_text(ardupilot) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = ardupilot
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"FRAME_CLASS", 0.0, mavlink.MAV_PARAM_TYPE_INT8))
    pump(fleet, gcs, 0.1)
    assert command(fleet, gcs, 176, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_FAILED
    pump(fleet, gcs, 0.1)
    texts = [m.text for m in gcs.received if m.get_type() == "STATUSTEXT"]
    assert FRAME_CHECK_TEXT in texts
    assert not fleet.armed(0)
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"FRAME_CLASS", 1.0, mavlink.MAV_PARAM_TYPE_INT8))
    pump(fleet, gcs, 0.1)
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED


# --------------------------------------------------------------------------- ArduCopter GCS failsafe
def _heartbeats(fleet: SimFleet, gcs: GcsSocket, seconds: float) -> None:
    for _ in range(int(seconds)):
        gcs.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        pump(fleet, gcs, 1.0)


def _guided_airborne(fleet: SimFleet, gcs: GcsSocket) -> None:
    assert command(fleet, gcs, 176, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 22, 0, 0, 0, 0, 0, 0, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    _heartbeats(fleet, gcs, 4)
    assert fleet.position_ned_m(0)[2] < -2.5


def _set(fleet: SimFleet, gcs: GcsSocket, name: str, value: float) -> None:
    gcs.send(mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32))
    pump(fleet, gcs, 0.1)
    assert fleet.node(0).params.get(name) == value


def test_ardupilot_gcs_failsafe_rtl_after_fs_gcs_timeout(ardupilot) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = ardupilot
    _guided_airborne(fleet, gcs)
    pump(fleet, gcs, 3.5)  # silent for 4.5 s < FS_GCS_TIMEOUT (5 s) since the last heartbeat
    assert fleet.mode_name(0) == "GUIDED"
    pump(fleet, gcs, 1.0)
    assert fleet.mode_name(0) == "RTL"
    assert any(m.get_type() == "STATUSTEXT" and m.text.startswith("GCS Failsafe") for m in gcs.received)
    pump(fleet, gcs, 45.0)  # climb to RTL_ALT 10 m, then down at LAND_SPEED 0.5 m/s
    assert not fleet.armed(0) and math.hypot(*fleet.position_ned_m(0)[:2]) < 0.5


def test_ardupilot_gcs_failsafe_land_and_continue_in_auto(ardupilot) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = ardupilot
    _set(fleet, gcs, "FS_GCS_ENABLE", 5)
    _guided_airborne(fleet, gcs)
    pump(fleet, gcs, 6.0)
    assert fleet.mode_name(0) == "LAND"
    pump(fleet, gcs, 15.0)
    assert not fleet.armed(0)


def test_ardupilot_gcs_failsafe_fs_options_continue_in_auto(ardupilot) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = ardupilot
    _set(fleet, gcs, "FS_OPTIONS", 2)
    _guided_airborne(fleet, gcs)
    node = fleet.node(0)
    from mavlink_bridge.mission_wire import WireItem

    f = mavlink.MAV_FRAME_LOCAL_NED
    node.mission.items = (
        WireItem(0, f, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0.0),
        WireItem(1, f, 16, 0, 1, 30.0, 0, 0, 0, 0, 0, -3.0),  # hold 30 s
    )
    assert command(fleet, gcs, 176, 1, 3) == mavlink.MAV_RESULT_ACCEPTED  # AUTO
    pump(fleet, gcs, 10.0)
    assert fleet.mode_name(0) == "AUTO"
    assert any(m.get_type() == "STATUSTEXT" and "Continuing Auto" in m.text for m in gcs.received)
    _set(fleet, gcs, "FS_OPTIONS", 0)


def test_ardupilot_gcs_failsafe_never_armed_gcs_never_seen(ardupilot) -> None:  # type: ignore[no-untyped-def]
    # No GCS heartbeat ever: no failsafe (ArduPilot: "GCS never connected").
    fleet, gcs = ardupilot
    assert command(fleet, gcs, 176, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 22, 0, 0, 0, 0, 0, 0, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    pump(fleet, gcs, 10.0)
    assert fleet.mode_name(0) == "GUIDED" and fleet.counters(0)["gcs_failsafes"] == 0


# --------------------------------------------------------------------------- PX4 GCS link loss (NAV_DLL_ACT)
def _texts(gcs: GcsSocket) -> list[str]:
    return [m.text for m in gcs.received if m.get_type() == "STATUSTEXT"]


def _stream_until(fleet: SimFleet, gcs: GcsSocket, t_end_s: float, target: tuple[float, float, float]) -> None:
    """Offboard setpoints at 20 Hz (a companion computer: no GCS heartbeat) until clock time ``t_end_s``."""
    while fleet.clock.now() < t_end_s:
        setpoint(gcs, *target)
        pump(fleet, gcs, 0.05)


def test_px4_nav_dll_act_defaults_to_disabled_and_a_lost_gcs_changes_nothing(px4) -> None:  # type: ignore[no-untyped-def]
    # PX4's defaults (commander_params.yaml): NAV_DLL_ACT 0, COM_DL_LOSS_T 10 s; the loss is only reported.
    fleet, gcs = px4
    assert fleet.node(0).params.get("NAV_DLL_ACT") == 0 and fleet.node(0).params.get("COM_DL_LOSS_T") == 10
    _heartbeats(fleet, gcs, 2)
    takeoff_px4(fleet, gcs)
    pump(fleet, gcs, 12.0)
    assert fleet.mode_name(0) == "AUTO.LOITER" and fleet.armed(0)
    assert fleet.counters(0)["gcs_failsafes"] == 0
    assert "Connection to ground control station lost" in _texts(gcs)


def test_px4_nav_dll_act_return_needs_a_gcs_to_arm_then_holds_and_returns_when_it_is_lost(px4) -> None:  # type: ignore[no-untyped-def]
    # rcAndDataLinkChecks: with NAV_DLL_ACT > 0 no GCS heartbeat means no arming (SITL: "Preflight Fail:
    # No connection to the GCS", TEMPORARILY_REJECTED). Commander::dataLinkCheck: COM_DL_LOSS_T without a
    # MAV_TYPE_GCS heartbeat loses the link; the failsafe framework holds COM_FAIL_ACT_T, then returns.
    fleet, gcs = px4
    _set(fleet, gcs, "NAV_DLL_ACT", 2)
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert any(t.startswith("Preflight Fail: No connection to the ground contro") for t in _texts(gcs))
    _heartbeats(fleet, gcs, 1)
    last_heartbeat_s = fleet.clock.now() - 1.0
    takeoff_px4(fleet, gcs)
    target = (0.0, 0.0, -3.0)
    setpoint(gcs, *target)
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    _stream_until(fleet, gcs, last_heartbeat_s + 9.5, target)
    assert fleet.mode_name(0) == "OFFBOARD" and fleet.counters(0)["gcs_failsafes"] == 0
    _stream_until(fleet, gcs, last_heartbeat_s + 10.5, target)  # lost after 10 s: hold first
    assert fleet.mode_name(0) == "AUTO.LOITER" and fleet.counters(0)["gcs_failsafes"] == 1
    assert fleet.node(0).autopilot.system_status == mavlink.MAV_STATE_CRITICAL  # sent in HEARTBEAT
    _stream_until(fleet, gcs, last_heartbeat_s + 14.5, target)  # COM_FAIL_ACT_T 5 s of hold
    assert fleet.mode_name(0) == "AUTO.LOITER"
    _stream_until(fleet, gcs, last_heartbeat_s + 15.5, target)
    assert fleet.mode_name(0) == "AUTO.RTL" and fleet.counters(0)["failsafes"] == 0  # not an offboard loss
    _heartbeats(fleet, gcs, 1)  # the link is back: the return goes on (cleared only by a mode change)
    assert "GCS connection regained" in _texts(gcs) and fleet.mode_name(0) == "AUTO.RTL"


def test_px4_nav_dll_act_excepted_modes_then_disarm_at_once(px4) -> None:  # type: ignore[no-untyped-def]
    # COM_DLL_EXCEPT bit 1 spares the auto modes (hold); once the exception goes, the still lost link acts,
    # and NAV_DLL_ACT 6 (disarm) is not delayed by COM_FAIL_ACT_T.
    fleet, gcs = px4
    _set(fleet, gcs, "NAV_DLL_ACT", 6)
    _set(fleet, gcs, "COM_DLL_EXCEPT", 2)
    _heartbeats(fleet, gcs, 1)
    takeoff_px4(fleet, gcs)
    pump(fleet, gcs, 8.0)
    assert fleet.mode_name(0) == "AUTO.LOITER" and fleet.armed(0) and fleet.counters(0)["gcs_failsafes"] == 0
    _set(fleet, gcs, "COM_DLL_EXCEPT", 0)
    pump(fleet, gcs, 0.1)
    assert not fleet.armed(0) and fleet.counters(0)["gcs_failsafes"] == 1


def test_px4_offboard_loss_disarm_action_is_not_delayed(px4) -> None:  # type: ignore[no-untyped-def]
    # FailsafeBase::getSelectedAction: the COM_FAIL_ACT_T hold is skipped for Disarm and Terminate
    # (COM_OBL_RC_ACT 7, 6): the vehicle disarms as soon as COM_OF_LOSS_T has passed.
    fleet, gcs = px4
    fleet.set_param(0, "COM_OBL_RC_ACT", 7)
    takeoff_px4(fleet, gcs)
    target = (0.0, 0.0, -3.0)
    setpoint(gcs, *target)
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    stream(fleet, gcs, 1.0, 20.0, target)
    pump(fleet, gcs, 1.3)  # COM_OF_LOSS_T 1 s, far less than COM_FAIL_ACT_T 5 s
    assert not fleet.armed(0) and fleet.counters(0)["failsafes"] == 1


def test_set_param_refuses_what_a_param_set_would_refuse(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, _ = px4
    with pytest.raises(ValueError, match="NAV_DLL_ACT"):
        fleet.set_param(0, "NAV_DLL_ACT", 9)
    with pytest.raises(KeyError, match="NO_SUCH"):
        fleet.set_param(None, "NO_SUCH", 1)
    assert fleet.node(0).params.get("NAV_DLL_ACT") == 0


# --------------------------------------------------------------------------- accuracy telemetry
def test_accuracy_fields_px4(px4) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = px4
    pump(fleet, gcs, 1.5)
    gps = last(gcs, "GPS_RAW_INT")
    h, v = fleet.node(0).spec.accuracy_m
    assert gps.h_acc == round(h * 1000) and gps.v_acc == round(v * 1000) and gps.fix_type == 3
    est = last(gcs, "ESTIMATOR_STATUS")
    assert est.pos_horiz_accuracy == pytest.approx(h) and est.pos_vert_accuracy == pytest.approx(v)
    assert est.flags & mavlink.EKF_POS_HORIZ_ABS
    assert not any(m.get_type() == "EKF_STATUS_REPORT" for m in gcs.received)


def test_accuracy_fields_ardupilot(ardupilot) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = ardupilot
    pump(fleet, gcs, 1.5)
    assert last(gcs, "GPS_RAW_INT").h_acc > 0
    ekf = last(gcs, "EKF_STATUS_REPORT")
    assert ekf.flags & mavlink.EKF_POS_HORIZ_ABS and ekf.flags & mavlink.EKF_POS_VERT_ABS
    assert not ekf.flags & mavlink.EKF_UNINITIALIZED
    assert not any(m.get_type() == "ESTIMATOR_STATUS" for m in gcs.received)


# --------------------------------------------------------------------------- ArduCopter take-off
def test_ardupilot_position_target_while_landed_replaces_the_takeoff(ardupilot) -> None:  # type: ignore[no-untyped-def]
    # ArduCopter 4.7 SITL: a target right after the accepted NAV_TAKEOFF, while still landed,
    # replaces the take-off; the vehicle stays on the ground and auto-disarms (DISARM_DELAY 10 s).
    fleet, gcs = ardupilot
    assert command(fleet, gcs, 176, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 22, 0, 0, 0, 0, 0, 0, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    stream(fleet, gcs, 4.0, 10.0, (0.0, 0.0, -3.0))
    assert fleet.position_ned_m(0)[2] == 0.0
    assert fleet.counters(0)["takeoffs_replaced"] == 1
    stream(fleet, gcs, 7.0, 10.0, (0.0, 0.0, -3.0))
    assert not fleet.armed(0)


def test_ardupilot_targets_after_reaching_the_takeoff_height_are_flown(ardupilot) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = ardupilot
    assert command(fleet, gcs, 176, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 22, 0, 0, 0, 0, 0, 0, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    pump(fleet, gcs, 4.0)
    stream(fleet, gcs, 4.0, 10.0, (1.0, 0.0, -3.0))
    assert math.dist(fleet.position_ned_m(0), (1.0, 0.0, -3.0)) < 0.2
    assert fleet.counters(0)["takeoffs_replaced"] == 0


# --------------------------------------------------------------------------- ArduCopter LOITER
def test_ardupilot_loiter_without_rc_descends_fast_and_brake_holds(ardupilot) -> None:  # type: ignore[no-untyped-def]
    # SITL: LOITER with no RC took the vehicle from 1.1 m to the ground in 1.2 s.
    fleet, gcs = ardupilot
    _guided_airborne(fleet, gcs)
    assert command(fleet, gcs, 176, 1, 17) == mavlink.MAV_RESULT_ACCEPTED  # BRAKE
    z0 = fleet.position_ned_m(0)[2]
    pump(fleet, gcs, 2.0)
    assert abs(fleet.position_ned_m(0)[2] - z0) < 0.05
    assert command(fleet, gcs, 176, 1, 5) == mavlink.MAV_RESULT_ACCEPTED  # LOITER
    pump(fleet, gcs, 1.0)
    assert fleet.velocity_ned_mps(0)[2] > 1.5  # descending at about PILOT_SPEED_UP 2.5 m/s
    pump(fleet, gcs, 1.5)
    assert fleet.position_ned_m(0)[2] == 0.0


# --------------------------------------------------------------------------- ArduPilot missions
def test_ardupilot_mission_legacy_request_int_reply_cm_altitudes_and_land_param4(ardupilot) -> None:  # type: ignore[no-untyped-def]
    fleet, gcs = ardupilot
    f = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    geo = fleet.node(0).spec.home_geo
    lat, lon = int(round(geo.lat_deg * 1e7)), int(round(geo.lon_deg * 1e7))
    items = [
        (0, 0, 16, 0, 1, 0, 0, 0, 0, lat, lon, 0.0, 0),
        (1, f, 16, 0, 1, 0, 0, 0, NAN, lat + 30, lon, 1.23456, 0),
        (2, f, 21, 0, 1, 0, 0, 0, 0, lat, lon, 0.0, 0),
    ]
    gcs.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), 0))
    kinds = []
    while True:
        m = pump(fleet, gcs, 1.0, lambda m: m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"))
        assert m is not None
        kinds.append(m.get_type())
        if m.get_type() == "MISSION_ACK":
            assert m.type == mavlink.MAV_MISSION_ACCEPTED
            break
        gcs.send(mavlink.MAVLink_mission_item_int_message(1, 1, *items[m.seq]))
    assert kinds == ["MISSION_REQUEST"] * 3 + ["MISSION_ACK"]
    stored = fleet.node(0).mission.items
    assert stored[1].z == pytest.approx(1.23, abs=1e-9) and stored[1].x == lat + 30
    assert stored[2].param4 == 1.0


# --------------------------------------------------------------------------- EKF start-up
@pytest.mark.parametrize("kind", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_no_position_and_no_arming_until_the_estimate_is_ready(kind: Autopilot) -> None:
    base = free_udp_base(1)
    gcs = GcsSocket(base)
    fleet = SimFleet(fleet_specs(1, kind), ManualClock(), base_port=base, gcs_port=None, ekf_startup_s=4.0)
    try:
        with fleet.start():
            assert pump(fleet, gcs, 1.0, lambda m: m.get_type() == "HEARTBEAT") is not None
            pump(fleet, gcs, 1.0)
            seen = {m.get_type() for m in gcs.received}
            assert not seen & {"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"}
            assert last(gcs, "GPS_RAW_INT").fix_type < 3
            if kind is Autopilot.ARDUPILOT:
                assert not last(gcs, "EKF_STATUS_REPORT").flags & mavlink.EKF_POS_HORIZ_ABS
                assert command(fleet, gcs, 176, 1, 4) == mavlink.MAV_RESULT_FAILED  # GUIDED needs a position
                assert command(fleet, gcs, 176, 1, 17) == mavlink.MAV_RESULT_FAILED  # so does BRAKE
                assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED  # STABILIZE does not
                assert command(fleet, gcs, 400, 0) == mavlink.MAV_RESULT_ACCEPTED
            else:
                assert not last(gcs, "ESTIMATOR_STATUS").flags & mavlink.EKF_POS_HORIZ_ABS
                assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                pump(fleet, gcs, 0.1)
                assert any(m.get_type() == "STATUSTEXT" and m.text.startswith("Preflight Fail") for m in gcs.received)
            assert not fleet.armed(0)
            assert pump(fleet, gcs, 4.0, lambda m: m.get_type() == "GLOBAL_POSITION_INT") is not None
            assert fleet.clock.now() >= 4.0
            pump(fleet, gcs, 0.6)
            assert last(gcs, "GPS_RAW_INT").fix_type == 3
            if kind is Autopilot.ARDUPILOT:
                assert command(fleet, gcs, 176, 1, 4) == mavlink.MAV_RESULT_ACCEPTED
            assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()
