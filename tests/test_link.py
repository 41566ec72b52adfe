"""VehicleLink against a tiny fake autopilot on loopback UDP."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.autopilots import decode_mode, mode_request, px4_custom_mode
from mavlink_bridge.clock import ManualClock, MonotonicClock
from mavlink_bridge.frames import VehicleFrame
from mavlink_bridge.link import (
    CommandError,
    CommandPolicy,
    CommandStatus,
    HeartbeatTimeout,
    LinkError,
    VehicleLink,
)
from mavlink_bridge.modes import FlightMode, UnsupportedModeError
from mavlink_bridge.setpoints import SetpointLimits, SetpointStreamer, StreamTarget
from mavlink_bridge.telemetry import LandedState
from planning.scenario import Autopilot, Box
from planning.trajectory import Trajectory
from tests.mavlink_fake import FakeVehicle

PX4 = mavlink2.MAV_AUTOPILOT_PX4
ARDUPILOT = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
FAST = CommandPolicy(retry_interval_s=0.05, attempts=4, in_progress_timeout_s=1.0)


def wait_until(pred: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


@pytest.fixture
def gcs() -> Iterator[VehicleLink]:
    link = VehicleLink("udpin:127.0.0.1:0", clock=MonotonicClock(), command_policy=FAST, name="uav1")
    yield link
    link.close()


def fake_for(link: VehicleLink, **kw: object) -> FakeVehicle:
    return FakeVehicle(gcs_address=link.local_address, **kw).start()  # type: ignore[arg-type]


# -- modes -------------------------------------------------------------------------------


def test_mode_numbers() -> None:
    assert px4_custom_mode(6) == 393216
    assert px4_custom_mode(4, 3) == 50593792
    assert decode_mode(Autopilot.PX4, 393216) == "OFFBOARD"
    assert decode_mode(Autopilot.PX4, 50593792) == "AUTO.LOITER"
    assert decode_mode(Autopilot.PX4, px4_custom_mode(4, 6)) == "AUTO.LAND"
    assert decode_mode(Autopilot.ARDUPILOT, 4) == "GUIDED"
    assert decode_mode(Autopilot.ARDUPILOT, 999) == "UNKNOWN(999)"
    r = mode_request(Autopilot.PX4, FlightMode.RTL)
    assert (r.custom_mode, r.custom_sub_mode, r.name) == (4, 5, "AUTO.RTL")
    assert mode_request(Autopilot.ARDUPILOT, FlightMode.OFFBOARD).name == "GUIDED"
    assert mode_request(Autopilot.ARDUPILOT, FlightMode.LAND).custom_mode == 9
    assert mode_request(Autopilot.ARDUPILOT, FlightMode.RTL).custom_mode == 6
    with pytest.raises(UnsupportedModeError, match="px4 has no 'brake'"):
        mode_request(Autopilot.PX4, FlightMode.BRAKE)


# -- heartbeat ---------------------------------------------------------------------------


def test_px4_detected_from_heartbeat(gcs: VehicleLink) -> None:
    with fake_for(gcs, autopilot=PX4, system_id=3, custom_mode=50593792):
        status = gcs.wait_heartbeat(2.0)
    assert status.autopilot is Autopilot.PX4 and gcs.autopilot is Autopilot.PX4
    assert status.mode_name == "AUTO.LOITER" and not status.armed
    assert gcs.target_system == 3
    # The facade keeps its old attributes (gcs/ reads them) and names its firmware's profile.
    assert gcs.connection == "udpin:127.0.0.1:0" and gcs.name == "uav1"
    assert gcs.profile.name == "PX4" and gcs.profile.mode_name(status.custom_mode) == status.mode_name
    assert gcs.mavlink_connection.target_system == 3 and gcs.clock is gcs.mavlink_connection.clock


def test_ardupilot_detected_over_udpout() -> None:
    # GCS sends first (its heartbeat); the fake vehicle replies to the sender.
    with FakeVehicle(autopilot=ARDUPILOT, custom_mode=4) as fv:
        link = VehicleLink(f"udpout:127.0.0.1:{fv.address[1]}", clock=MonotonicClock(), command_policy=FAST)
        try:
            status = link.wait_heartbeat(2.0)
            assert status.autopilot is Autopilot.ARDUPILOT and status.mode_name == "GUIDED"
            res = link.set_mode(FlightMode.LAND)
            assert res.ok
            cmd = fv.commands[-1]
            assert (cmd.command, cmd.param1, cmd.param2) == (mavlink2.MAV_CMD_DO_SET_MODE, 1.0, 9.0)
            assert wait_until(lambda: link.telemetry().status.value.mode_name == "LAND")  # type: ignore[union-attr]
        finally:
            link.close()


def test_heartbeat_timeout_is_typed(gcs: VehicleLink) -> None:
    with pytest.raises(HeartbeatTimeout, match=r"udpin:127\.0\.0\.1:0.*0\.3 s") as info:
        gcs.wait_heartbeat(0.3)
    assert info.value.timeout_s == 0.3
    with pytest.raises(LinkError, match="no HEARTBEAT"):
        _ = gcs.autopilot
    with pytest.raises(LinkError, match="no target system"):
        gcs.arm()


def test_heartbeat_timeout_falls_due_on_the_clock() -> None:
    # The timeout counts clock seconds, whatever real time does: this clock moves only when told, in
    # 10 ms steps (timed in real seconds, "0.3 s within 0.25-1.5 s" measured the machine's load too).
    clock = ManualClock(auto_advance=False)
    link = VehicleLink("udpin:127.0.0.1:0", clock=clock).start()
    started: list[float] = []
    raised_at: list[tuple[float, BaseException]] = []

    def wait() -> None:
        started.append(clock.now())
        try:
            link.wait_heartbeat(0.3)
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            raised_at.append((clock.now(), exc))

    waiter = threading.Thread(target=wait, daemon=True)
    try:
        waiter.start()
        assert wait_until(lambda: bool(started))
        while waiter.is_alive() and clock.now() < 10.0:
            clock.advance(0.01)
            waiter.join(0.02)
    finally:
        link.close()
    assert len(raised_at) == 1 and isinstance(raised_at[0][1], HeartbeatTimeout), raised_at
    waited_s = raised_at[0][0] - started[0]
    # Never before 0.3 s of clock; after it by as many 10 ms steps as the waiter took to read its
    # deadline once it had started (a few, unless the waiter did not run for ~50 of our steps).
    assert 0.3 - 1e-9 <= waited_s < 0.8, waited_s


def test_gcs_heartbeat_at_1hz_on_the_clock() -> None:
    # 1 Hz on the injected clock, whatever real time does: this clock moves only when told
    # (on a fast real-time clock a loaded machine decided how many heartbeats went out).
    clock = ManualClock(auto_advance=False)
    link = VehicleLink("udpin:127.0.0.1:0", clock=clock)
    try:
        with fake_for(link) as fv:

            def heartbeats() -> list[mavlink2.MAVLink_message]:
                return [m for m in fv.received if m.get_type() == "HEARTBEAT"]

            def count_is(k: int) -> Callable[[], bool]:
                return lambda: len(heartbeats()) == k

            link.start()
            assert wait_until(lambda: link.peer_address is not None)  # locked onto the vehicle
            clock.advance(1.0)
            assert wait_until(lambda: len(heartbeats()) >= 1)
            for _ in range(4):
                n = len(heartbeats())
                clock.advance(0.6)
                time.sleep(0.05)  # room for a premature heartbeat to arrive
                assert len(heartbeats()) == n, "a heartbeat before a second of clock had passed"
                clock.advance(0.4)
                assert wait_until(count_is(n + 1))
            time.sleep(0.05)
            hbs = heartbeats()
    finally:
        link.close()
    assert len(hbs) == n + 1
    assert all(m.type == mavlink2.MAV_TYPE_GCS and m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID for m in hbs)
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (255, 190) for m in hbs)


def test_other_systems_and_garbage_ignored() -> None:
    link = VehicleLink("udpin:127.0.0.1:0", clock=MonotonicClock(), target_system=1, command_policy=FAST)
    try:
        with fake_for(link, system_id=2, custom_mode=px4_custom_mode(3)), fake_for(link, system_id=1, custom_mode=px4_custom_mode(6)):
            junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            assert link.local_address is not None
            for n in (1, 7, 40, 300):
                junk.sendto(bytes(range(256))[:n] * 2, link.local_address)
            junk.sendto(b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00" + b"\x00" * 11, link.local_address)  # bad CRC
            junk.close()
            status = link.wait_heartbeat(2.0)
            # Another system's and the junk sender's datagrams never reach the parser: the link
            # talks to the first address that proved to be system 1 (mavlink_bridge/transport.py).
            assert wait_until(lambda: link.transport_counters["unlocked"] + link.transport_counters["foreign"] >= 6)
            assert status.mode_name == "OFFBOARD"
            time.sleep(0.2)
            assert link.telemetry().status.value.mode_name == "OFFBOARD"  # type: ignore[union-attr]
            assert link.arm().ok
    finally:
        link.close()


# -- commands ----------------------------------------------------------------------------


def test_arm_and_offboard_px4(gcs: VehicleLink) -> None:
    with fake_for(gcs, autopilot=PX4) as fv:
        gcs.wait_heartbeat(2.0)
        assert gcs.arm().ok
        assert wait_until(lambda: gcs.telemetry().status.value.armed)  # type: ignore[union-attr]
        res = gcs.set_mode(FlightMode.OFFBOARD)
        assert res.status is CommandStatus.ACCEPTED and res.attempts == 1
        cmd = fv.commands[-1]
        # MAVSDK sends base mode 129 (custom | armed) when armed; main mode 6.
        assert (cmd.command, cmd.param1, cmd.param2, cmd.param3) == (176, 129.0, 6.0, 0.0)
        assert gcs.wait_for_mode(FlightMode.OFFBOARD, 2.0) and gcs.wait_for_armed(True, 2.0)
        assert not gcs.wait_for_mode(FlightMode.LAND, 0.1)  # not what the vehicle reports
        assert gcs.set_mode(FlightMode.HOLD).ok
        assert (fv.commands[-1].param2, fv.commands[-1].param3) == (4.0, 3.0)
        assert gcs.disarm().ok and fv.commands[-1].param1 == 0.0


def test_retry_increments_confirmation(gcs: VehicleLink) -> None:
    with fake_for(gcs) as fv:
        fv.scripts[400] = lambda conf: [] if conf < 2 else [mavlink2.MAV_RESULT_ACCEPTED]
        gcs.wait_heartbeat(2.0)
        res = gcs.arm()
    assert res.status is CommandStatus.ACCEPTED and res.attempts == 3
    assert [c.confirmation for c in fv.commands if c.command == 400] == [0, 1, 2]
    assert 0.09 < res.elapsed_s < 1.0


def test_timeout_after_all_attempts(gcs: VehicleLink) -> None:
    with fake_for(gcs) as fv:
        fv.scripts[400] = lambda conf: []
        gcs.wait_heartbeat(2.0)
        res = gcs.arm()
    assert res.status is CommandStatus.TIMEOUT and res.attempts == 4 and not res.ok
    assert [c.confirmation for c in fv.commands if c.command == 400] == [0, 1, 2, 3]
    assert res.elapsed_s == pytest.approx(0.2, abs=0.1)
    with pytest.raises(CommandError, match="command 400 TIMEOUT after 4 attempt"):
        res.raise_for_status()


def test_denied_unsupported_and_in_progress(gcs: VehicleLink) -> None:
    with fake_for(gcs) as fv:
        fv.scripts[400] = lambda conf: [mavlink2.MAV_RESULT_DENIED]
        fv.scripts[21] = lambda conf: [mavlink2.MAV_RESULT_UNSUPPORTED]
        fv.scripts[22] = lambda conf: [mavlink2.MAV_RESULT_IN_PROGRESS, mavlink2.MAV_RESULT_ACCEPTED]
        gcs.wait_heartbeat(2.0)
        denied = gcs.arm()
        assert denied.status is CommandStatus.DENIED and denied.attempts == 1
        with pytest.raises(CommandError, match="uav1: command 400 DENIED"):
            denied.raise_for_status()
        assert gcs.land().status is CommandStatus.UNSUPPORTED
        took = gcs.takeoff(5.0)
        assert took.status is CommandStatus.ACCEPTED and took.progress == 50 and took.attempts == 1


def test_takeoff_params_per_autopilot(gcs: VehicleLink) -> None:
    with fake_for(gcs, autopilot=PX4) as fv:
        fv.extra_periodic.append(
            lambda: fv.mav.global_position_int_encode(0, 473977420, 85455940, 490_000, 2_000, 0, 0, 0, 0)
        )
        gcs.wait_heartbeat(2.0)
        assert wait_until(lambda: gcs.telemetry().global_position is not None)
        assert gcs.takeoff(10.0).ok
        cmd = fv.commands[-1]
        assert cmd.command == 22 and cmd.param7 == pytest.approx(498.0)  # home AMSL 488 + 10
        assert math.isnan(cmd.param4) and math.isnan(cmd.param5)
    link = VehicleLink("udpin:127.0.0.1:0", clock=MonotonicClock(), command_policy=FAST)
    try:
        with fake_for(link, autopilot=ARDUPILOT) as fv:
            link.wait_heartbeat(2.0)
            assert link.takeoff(2.0).ok
            cmd = fv.commands[-1]
            assert (cmd.command, cmd.param5, cmd.param7) == (22, 0.0, 2.0)
            with pytest.raises(UnsupportedModeError):
                link.set_mode(FlightMode.TAKEOFF)
    finally:
        link.close()


def test_message_interval_request(gcs: VehicleLink) -> None:
    with fake_for(gcs) as fv:
        gcs.wait_heartbeat(2.0)
        assert gcs.request_message_interval(245, 2.0).ok
        assert gcs.request_message_interval(33, 0.0).ok
        assert gcs.request_message(242).ok
    c1, c2, c3 = fv.commands[-3:]
    assert (c1.command, c1.param1, c1.param2) == (511, 245.0, 500_000.0)
    assert (c2.param1, c2.param2) == (33.0, -1.0)
    assert (c3.command, c3.param1) == (512, 242.0)


# -- telemetry ---------------------------------------------------------------------------


def test_telemetry_view_and_staleness() -> None:
    clock = ManualClock(start_s=100.0, auto_advance=False)  # ages on the injected clock
    link = VehicleLink("udpin:127.0.0.1:0", clock=clock, heartbeat_rate_hz=0.0)
    try:
        fv = FakeVehicle(gcs_address=link.local_address, custom_mode=px4_custom_mode(6))
        fv.base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        fv.extra_periodic += [
            lambda: fv.mav.local_position_ned_encode(10, 1.0, 2.0, -3.0, 0.1, 0.2, -0.3),
            lambda: fv.mav.global_position_int_encode(10, 473977420, 85455940, 491_000, 3_000, 10, 20, -30, 9000),
            lambda: fv.mav.attitude_encode(10, 0.01, -0.02, 1.5, 0.0, 0.0, 0.1),
            lambda: fv.mav.sys_status_encode(0, 0, 0, 0, 15_800, 1_250, 76, 0, 0, 0, 0, 0, 0),
            lambda: fv.mav.extended_sys_state_encode(0, mavlink2.MAV_LANDED_STATE_IN_AIR),
        ]
        fv.start()
        link.start()
        assert wait_until(lambda: link.telemetry().landed_state is not None and link.telemetry().battery is not None)
        fv.stop()
        s = link.telemetry()
        assert s.status is not None and s.status.value.armed and s.status.value.mode_name == "OFFBOARD"
        assert s.local_position is not None and s.local_position.value.pos_ned_m == (1.0, 2.0, -3.0)
        pos_enu, vel_enu = s.local_position.value.to_scenario(VehicleFrame((10.0, 0.0, 0.0)))
        np.testing.assert_allclose(pos_enu, [12.0, 1.0, 3.0])
        np.testing.assert_allclose(vel_enu, [0.2, 0.1, 0.3], atol=1e-6)
        g = s.global_position
        assert g is not None and g.value.lat_deg == pytest.approx(47.397742) and g.value.rel_alt_m == 3.0
        assert g.value.vel_ned_mps == (0.1, 0.2, -0.3) and g.value.heading_deg == 90.0
        assert s.attitude is not None and s.attitude.value.yaw_ned_rad == pytest.approx(1.5)
        assert s.battery is not None and s.battery.value.voltage_v == pytest.approx(15.8)
        assert s.battery.value.current_a == pytest.approx(12.5) and s.battery.value.remaining_pct == 76
        assert s.landed_state is not None and s.landed_state.value is LandedState.IN_AIR
        assert s.age_s("local_position") == 0.0
        clock.advance(2.5)
        later = link.telemetry()
        assert later.age_s("local_position") == pytest.approx(2.5)
        assert not later.is_fresh("attitude", 1.0) and later.is_fresh("attitude", 3.0)
    finally:
        link.close()


def test_never_received_is_infinitely_stale(gcs: VehicleLink) -> None:
    s = gcs.telemetry()
    assert s.local_position is None and s.age_s("local_position") == math.inf
    assert not s.is_fresh("status", 10.0)


# -- streaming through a link ------------------------------------------------------------


def test_streamer_sends_through_link(gcs: VehicleLink) -> None:
    with fake_for(gcs, system_id=4) as fv:
        gcs.wait_heartbeat(2.0)
        t = np.arange(0.0, 2.01, 0.1)
        p = np.stack([t, np.zeros_like(t), np.full_like(t, 2.0)], axis=1)
        traj = Trajectory(t, p, np.tile([1.0, 0.0, 0.0], (t.size, 1)), np.zeros_like(p), np.zeros_like(t))
        limits = SetpointLimits(Box("ws", (-10.0, -10.0, 0.0), (10.0, 10.0, 10.0)), (2.0, 2.0, 1.0), (1.0, 1.0, 1.0))
        clock = MonotonicClock()
        streamer = SetpointStreamer(clock, rate_hz=50.0)
        assert gcs.target_system is not None
        streamer.add_vehicle(StreamTarget("uav1", gcs, VehicleFrame((0.0, 0.0, 0.0)), limits, gcs.target_system), traj)
        t_start = clock.now()
        streamer.start()
        time.sleep(0.5)
        streamer.stop()
        ran_s = clock.now() - t_start
        assert wait_until(lambda: len([m for m in fv.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"])
                          >= streamer.ticks, 1.0)
        got = [m for m in fv.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    # One setpoint per 20 ms deadline while it ran; a deadline it was too late for (a loaded
    # machine) is skipped and counted, never sent late or in a burst.
    assert len(got) == streamer.ticks
    assert ran_s * 50 - 3 <= streamer.ticks + streamer.skipped_ticks <= ran_s * 50 + 1
    assert all(m.target_system == 4 and m.type_mask == 2048 and m.coordinate_frame == 1 for m in got)
    assert all(m.z == pytest.approx(-2.0) and m.vy == pytest.approx(1.0) for m in got)
    gaps = np.diff([m.time_boot_ms for m in got])
    assert all(g > 0 and g % 20 == 0 for g in gaps.tolist()), gaps
    assert int(np.sum(gaps // 20 - 1)) <= streamer.skipped_ticks


def test_no_global_side_effects_at_import_or_open() -> None:
    import subprocess
    import sys

    code = (
        "import os, sys\n"
        "import mavlink_bridge.link, mavlink_bridge.setpoints, mavlink_bridge.frames, mavlink_bridge.signing\n"
        "assert 'pymavlink.mavutil' not in sys.modules, 'mavutil imported at import time'\n"
        "assert 'MAVLINK_DIALECT' not in os.environ and 'MAVLINK20' not in os.environ\n"
        "from mavlink_bridge.clock import MonotonicClock\n"
        "link = mavlink_bridge.link.VehicleLink('udpin:127.0.0.1:0', clock=MonotonicClock())\n"
        "link.close()\n"
        "assert 'MAVLINK_DIALECT' not in os.environ and 'MAVLINK20' not in os.environ, dict(os.environ)\n"
        "print('clean')\n"
    )
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith("MAVLINK")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "clean"


def test_tcp_connection_and_ardupilotmega_dialect() -> None:
    """A tcp: connection string to a fake ArduPilot TCP server (like SITL's SERIAL0 on 5760)."""
    import threading

    from mavlink_bridge.link import Dialect

    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    commands: list[object] = []
    stop = threading.Event()

    def serve() -> None:
        conn, _ = server.accept()
        conn.settimeout(0.02)

        class W:
            def write(self, b: bytes) -> None:
                conn.sendall(b)

        mav = mavlink2.MAVLink(W(), srcSystem=1, srcComponent=1)
        parser = mavlink2.MAVLink(None)
        next_hb = 0.0
        while not stop.is_set():
            if time.monotonic() >= next_hb:
                mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, 1, 4, mavlink2.MAV_STATE_STANDBY)
                next_hb = time.monotonic() + 0.05
            try:
                data = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_LONG":
                    commands.append(m)
                    mav.command_ack_send(m.command, mavlink2.MAV_RESULT_ACCEPTED, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        conn.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    link = VehicleLink(f"tcp:127.0.0.1:{port}", clock=MonotonicClock(), dialect=Dialect.ARDUPILOTMEGA, command_policy=FAST)
    try:
        status = link.wait_heartbeat(3.0)
        assert status.autopilot is Autopilot.ARDUPILOT and status.mode_name == "GUIDED"
        assert link.arm().ok
        assert len(commands) == 1
    finally:
        link.close()
        stop.set()
        t.join(2.0)
        server.close()
