"""A link talks to its vehicle's address only (issue 10, transport).

With pymavlink's ``udpin`` the link replied to whoever sent the last datagram
and parsed every sender's frames: one datagram from any local process (or
any host, for ``0.0.0.0``) redirected the GCS heartbeat and commands, and a
forged LOCAL_POSITION_NED became telemetry.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs.cli import main
from mavlink_bridge.clock import ManualClock, MonotonicClock
from mavlink_bridge.link import CommandPolicy, VehicleLink
from mavlink_bridge.signing import SigningConfig, apply_signing
from mavlink_bridge.sim.fleet import SimFleet
from mavlink_bridge.transport import TransportError, UdpTransport
from tests.mavlink_fake import FakeVehicle
from tests.sim_support import GcsSocket, fleet_specs, free_udp_base, pump

FAST = CommandPolicy(retry_interval_s=0.05, attempts=4, in_progress_timeout_s=1.0)
ROOT = Path(__file__).resolve().parents[1]
SINGLE = ROOT / "scenarios" / "single_drone.yaml"
KEY = bytes(range(32))


class Forger:
    """A process on the same host that sends system 1's frames from its own port."""

    def __init__(self, system_id: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=1)

    def send(self, msg: mavlink2.MAVLink_message, to: tuple[str, int]) -> None:
        self.sock.sendto(msg.pack(self.mav), to)

    def heard(self) -> int:
        n = 0
        while True:
            try:
                self.sock.recvfrom(65535)
            except BlockingIOError:
                return n
            n += 1

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def forger() -> Iterator[Forger]:
    f = Forger()
    yield f
    f.close()


def _wait(pred, timeout_s: float = 2.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


def test_udpin_locks_onto_the_vehicle_and_ignores_a_forger(forger: Forger) -> None:
    link = VehicleLink("udpin:127.0.0.1:0", clock=MonotonicClock(), target_system=1, command_policy=FAST)
    try:
        assert link.local_address is not None
        # Before the vehicle: a forged heartbeat of another system does not capture the link.
        other = Forger(system_id=9)
        other.send(mavlink2.MAVLink_heartbeat_message(2, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4, 3), link.local_address)
        with FakeVehicle(gcs_address=link.local_address, system_id=1) as fv:
            link.wait_heartbeat(2.0)
            assert link.peer_address == fv.address
            # The forger speaks as system 1: a far position and a heartbeat of its own.
            for _ in range(20):
                forger.send(mavlink2.MAVLink_local_position_ned_message(0, 500.0, 500.0, -50.0, 0, 0, 0), link.local_address)
                forger.send(mavlink2.MAVLink_heartbeat_message(2, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4, 3), link.local_address)
                time.sleep(0.01)
            assert _wait(lambda: link.transport_counters["foreign"] >= 40)
            assert link.arm().ok  # the command still reaches the vehicle
            lp = link.telemetry().local_position
            assert lp is None or abs(lp.value.pos_ned_m[0]) < 100.0
            time.sleep(1.2)  # at least one GCS heartbeat after the forgery
            assert forger.heard() == 0 and other.heard() == 0, "the link sent to a forger"
            assert any(m.get_type() == "HEARTBEAT" for m in fv.received)
        other.close()
    finally:
        link.close()


def test_udpout_hears_only_its_destination(forger: Forger) -> None:
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    t = UdpTransport(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}")
    try:
        t.mav = mavlink2.MAVLink(t, srcSystem=255, srcComponent=190)
        t.mav.robust_parsing = True
        t.write(b"hello")
        data, ours = vehicle.recvfrom(100)
        assert data == b"hello"
        hb = mavlink2.MAVLink_heartbeat_message(2, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)
        forger.send(hb, ours)
        vehicle.sendto(hb.pack(mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)), ours)
        assert t.select(1.0)
        msgs = []
        end = time.monotonic() + 1.0
        while time.monotonic() < end and not msgs:
            m = t.recv_msg()
            if m is not None:
                msgs.append(m)
        assert [m.get_srcSystem() for m in msgs] == [1]
        assert _wait(lambda: t.recv_msg() is None and t.counters["foreign"] == 1)
    finally:
        t.close()
        vehicle.close()


@pytest.mark.parametrize("bad", ["udpin:127.0.0.1", "udpin:127.0.0.1:x", "udpout:127.0.0.1:70000"])
def test_bad_udp_urls_are_named(bad: str) -> None:
    with pytest.raises(TransportError, match=bad.split(":")[0]):
        UdpTransport(bad)


# --------------------------------------------------------------------------- signing end to end
def test_signing_sim_drops_unsigned_frames_and_talks_to_a_signed_link() -> None:
    base = free_udp_base(1)
    signing = SigningConfig(KEY, link_id=1)
    fleet = SimFleet(fleet_specs(1), MonotonicClock(), base_port=base, gcs_port=None, signing=signing)
    fleet.start(background=True)
    link = VehicleLink(f"udpin:127.0.0.1:{base}", clock=MonotonicClock(), target_system=1, signing=signing,
                       command_policy=CommandPolicy(retry_interval_s=0.2))
    try:
        link.wait_heartbeat(3.0)
        assert link.signing_counters["good"] > 0 and link.stats.bad_signature == 0
        assert link.peer_address is not None
        assert _wait(lambda: link.telemetry().global_position is not None, 6.0)  # the estimate is valid
        # An unsigned ground station on the vehicle's port: its arm command is dropped unread.
        rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rogue.bind(("127.0.0.1", 0))
        arm = mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        rogue.sendto(arm.pack(mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)), link.peer_address)
        rogue.close()
        assert _wait(lambda: fleet.counters(0)["bad_signature"] >= 1)
        assert not fleet.armed(0)
        assert link.arm().ok and fleet.armed(0)  # the signed one is obeyed
        assert link.disarm().ok
    finally:
        link.close()
        fleet.stop()


def test_a_signing_sim_signs_every_frame() -> None:
    base = free_udp_base(1)
    gcs = GcsSocket(base)
    fleet = SimFleet(fleet_specs(1), ManualClock(), base_port=base, gcs_port=None, signing=SigningConfig(KEY))
    apply_signing(gcs.parser, SigningConfig(bytes(32)))  # the wrong key: nothing verifies
    with fleet.start():
        pump(fleet, gcs, 1.5)
        assert gcs.received == []
        apply_signing(gcs.parser, SigningConfig(KEY))
        pump(fleet, gcs, 1.5)
        assert len(gcs.received) > 20 and all(m.get_signed() for m in gcs.received)
    gcs.close()


def test_gcs_fly_sim_with_signing_key_flies(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Was "refusing to fly: ... no vehicle HEARTBEAT" (the simulator did not sign).
    key = tmp_path / "key.hex"
    key.write_text(KEY.hex())
    plan = tmp_path / "single.plan.json"
    assert main(["plan", str(SINGLE), "-o", str(plan), "-q"]) == 0
    code = main(["fly", str(SINGLE), str(plan), "--sim", "--speed", "4", "--signing-key", str(key),
                 "--no-record", "--no-replan"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "SATISFIED" in err


def test_a_flood_of_telemetry_does_not_starve_the_gcs_heartbeat() -> None:
    # At 4x speed the in-process flight's heartbeats had gaps of 3 s (clock) because the receive
    # loop drained the socket until it was empty; ArduCopter's GCS failsafe (5 s) then fired.
    link = VehicleLink("udpin:127.0.0.1:0", clock=MonotonicClock(speed=4.0), target_system=1)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.setblocking(False)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        assert link.local_address is not None
        link.start()
        vehicle.sendto(mavlink2.MAVLink_heartbeat_message(2, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4, 3).pack(mav),
                       link.local_address)
        link.wait_heartbeat(2.0)
        frame = mavlink2.MAVLink_local_position_ned_message(0, 1.0, 2.0, -3.0, 0, 0, 0).pack(mav)
        heartbeats = 0
        end = time.monotonic() + 2.0  # 8 s on the link's clock: 8 heartbeats due
        while time.monotonic() < end:
            for _ in range(50):
                vehicle.sendto(frame, link.local_address)
            while True:
                try:
                    data, _ = vehicle.recvfrom(65535)
                except BlockingIOError:
                    break
                heartbeats += data.count(b"\xfd\x09") and 1
        assert heartbeats >= 6, f"only {heartbeats} GCS heartbeats in 8 s of clock under a flood"
    finally:
        link.close()
        vehicle.close()
