"""Mission protocol client against a fake vehicle (pymavlink loopback) and MAVSDK's MissionRawServer."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav

from gcs.missions import fleet_missions
from mavlink_bridge.mission_client import (
    ARDUPILOT_STORAGE,
    PX4_STORAGE,
    MissionClient,
    MissionMismatch,
    MissionRejected,
    MissionTimeout,
    compare_items,
    connect,
)
from mavlink_bridge.mission_items import MissionItem
from tests.mission_fixtures import inspection_plan, scenario

SYSID = 7


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class FakeVehicle(threading.Thread):
    """Vehicle side of the mission protocol, with configurable misbehaviour.

    Args:
        legacy: request items with MISSION_REQUEST (old firmware).
        reject_at: answer the item with this seq with an error ACK ``reject_result``.
        ignore_first: drop this many incoming MISSION_COUNT/ITEM messages (forces resends).
        silent: never answer anything except heartbeats.
        no_space_first: answer the first this many MISSION_COUNTs with NO_SPACE (ArduPilot just after boot).
        ardupilot_storage: store like ArduCopter 4.x: altitudes in whole centimetres,
            NAV_LAND param4 as 1, item 0 replaced by the vehicle's own home.
    """

    def __init__(self, port: int, *, legacy: bool = False, reject_at: int | None = None,
                 reject_result: int = mav.MAV_MISSION_INVALID_PARAM4, ignore_first: int = 0,
                 silent: bool = False, no_space_first: int = 0, ardupilot_storage: bool = False) -> None:
        super().__init__(daemon=True)
        self.conn = connect(f"udpout:127.0.0.1:{port}", source_system=SYSID, source_component=1)
        self.legacy, self.reject_at, self.reject_result = legacy, reject_at, reject_result
        self.ignore_left, self.silent = ignore_first, silent
        self.no_space_left, self.ardupilot_storage = no_space_first, ardupilot_storage
        self.mission: list[Any] = []
        self.pending: list[Any] | None = None
        self.expected = 0
        self.requests_seen: list[str] = []
        self._halt = threading.Event()

    def stop(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.conn.close()

    def _req(self, peer: tuple[int, int], seq: int) -> None:
        if self.legacy:
            self.conn.mav.send(mav.MAVLink_mission_request_message(peer[0], peer[1], seq, 0))
        else:
            self.conn.mav.send(mav.MAVLink_mission_request_int_message(peer[0], peer[1], seq, 0))

    @staticmethod
    def _stored(m: Any) -> Any:
        """What AP_Mission keeps of an item: centimetre altitude, NAV_LAND p4 = 1, its own home as item 0."""
        x, y = (m.x + 12345, m.y - 6789) if m.seq == 0 else (m.x, m.y)
        p4 = 1.0 if m.command == mav.MAV_CMD_NAV_LAND else m.param4
        return mav.MAVLink_mission_item_int_message(
            m.target_system, m.target_component, m.seq, m.frame, m.command, m.current, m.autocontinue,
            m.param1, m.param2, m.param3, p4, x, y, round(m.z * 100) / 100, 0)

    def run(self) -> None:
        next_hb = 0.0
        while not self._halt.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.conn.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0)
                next_hb = now + 0.1
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is None or self.silent:
                continue
            kind = msg.get_type()
            peer = (msg.get_srcSystem(), msg.get_srcComponent())
            if kind in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM") and self.ignore_left > 0:
                self.ignore_left -= 1
                continue
            if kind == "MISSION_COUNT" and self.no_space_left > 0:
                self.no_space_left -= 1
                self.conn.mav.send(mav.MAVLink_mission_ack_message(peer[0], peer[1], mav.MAV_MISSION_NO_SPACE, 0))
                continue
            if kind == "MISSION_COUNT":
                self.pending, self.expected = [], int(msg.count)
                self._req(peer, 0)
            elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.pending is not None:
                self.requests_seen.append(kind)
                if msg.seq != len(self.pending):
                    self._req(peer, len(self.pending))
                    continue
                if msg.seq == self.reject_at:
                    self.pending = None
                    self.conn.mav.send(mav.MAVLink_mission_ack_message(peer[0], peer[1], self.reject_result, 0))
                    continue
                self.pending.append(self._stored(msg) if self.ardupilot_storage else msg)
                if len(self.pending) < self.expected:
                    self._req(peer, len(self.pending))
                else:
                    self.mission, self.pending = self.pending, None
                    self.conn.mav.send(mav.MAVLink_mission_ack_message(peer[0], peer[1], mav.MAV_MISSION_ACCEPTED, 0))
            elif kind == "MISSION_REQUEST_LIST":
                self.conn.mav.send(mav.MAVLink_mission_count_message(peer[0], peer[1], len(self.mission), 0))
            elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                m = self.mission[msg.seq]
                if m.get_type() == "MISSION_ITEM":
                    x, y = int(round(m.x * 1e7)), int(round(m.y * 1e7))
                    frame = {3: 6, 0: 5}.get(m.frame, m.frame)
                else:
                    x, y, frame = m.x, m.y, m.frame
                self.conn.mav.send(mav.MAVLink_mission_item_int_message(
                    peer[0], peer[1], m.seq, frame, m.command, m.current, m.autocontinue,
                    m.param1, m.param2, m.param3, m.param4, x, y, m.z, 0))


@pytest.fixture
def items() -> tuple[MissionItem, ...]:
    sc = scenario()
    return fleet_missions(sc, inspection_plan(sc))["uav2"].items  # ArduPilot dialect: 10 items


def _pair(**kw: Any) -> Iterator[tuple[MissionClient, FakeVehicle]]:
    port = _free_port()
    gcs = connect(f"udpin:127.0.0.1:{port}")
    veh = FakeVehicle(port, **kw)
    veh.start()
    assert gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
    try:
        yield MissionClient(gcs, SYSID, 1, item_timeout_s=0.3, overall_timeout_s=8.0), veh
    finally:
        veh.stop()
        gcs.close()


@pytest.fixture
def normal() -> Iterator[tuple[MissionClient, FakeVehicle]]:
    yield from _pair()


def test_upload_download_roundtrip(normal: tuple[MissionClient, FakeVehicle],
                                   items: tuple[MissionItem, ...]) -> None:
    client, veh = normal
    report, back = client.upload_and_verify(items)
    assert report.count == len(items) == len(veh.mission) and report.legacy_requests == 0
    assert set(veh.requests_seen) == {"MISSION_ITEM_INT"}
    # Bytes on the wire: lat/lon as int32 deg*1e7.
    wp = next(i for i, it in enumerate(items) if it.note.startswith("dwell"))
    assert veh.mission[wp].x == round(items[wp].lat_deg * 1e7)
    assert veh.mission[wp].frame == mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    assert compare_items(items, back) == []


def test_legacy_mission_request_gets_mission_item_int(items: tuple[MissionItem, ...]) -> None:
    """ArduPilot asks with legacy MISSION_REQUEST: answered with MISSION_ITEM_INT, positions exact."""
    for client, veh in _pair(legacy=True):
        report, back = client.upload_and_verify(items)
        assert report.legacy_requests == len(items)
        assert set(veh.requests_seen) == {"MISSION_ITEM_INT"}
        for seq, it in enumerate(items):
            if it.lat_deg:
                assert veh.mission[seq].x == round(it.lat_deg * 1e7), seq
        assert compare_items(items, back) == []


def test_transient_no_space_is_retried(items: tuple[MissionItem, ...]) -> None:
    for client, veh in _pair(no_space_first=2):
        report = client.upload(items, no_space_wait_s=0.05)
        assert report.no_space_retries == 2 and len(veh.mission) == len(items)
    for client, _veh in _pair(no_space_first=5):
        with pytest.raises(MissionRejected) as exc:
            client.upload(items, no_space_retries=2, no_space_wait_s=0.05)
        assert exc.value.result == mav.MAV_MISSION_NO_SPACE


def test_ardupilot_storage_conventions(items: tuple[MissionItem, ...]) -> None:
    """Centimetre altitudes, NAV_LAND param4 = 1 and item 0 = home verify under ArduPilot's conventions only."""
    from dataclasses import replace

    assert any(abs(it.alt_m * 100 - round(it.alt_m * 100)) > 1e-3 for it in items)  # not whole cm already
    for client, _veh in _pair(ardupilot_storage=True):
        client.upload(items)
        back = client.download()
        assert compare_items(items, back, storage=ARDUPILOT_STORAGE) == []
        diffs = compare_items(items, back, storage=PX4_STORAGE)
        assert any("altitude" in d for d in diffs) and any("param4" in d for d in diffs)
        assert any(d.startswith("item 0") for d in diffs)
        # A real difference is still one: 2 cm of altitude, a waypoint moved.
        wp = next(i for i, it in enumerate(items) if it.note.startswith("dwell"))
        off = list(back)
        off[wp] = replace(off[wp], alt_m=off[wp].alt_m + 0.02)
        assert [d.split(":")[0] for d in compare_items(items, off, storage=ARDUPILOT_STORAGE)] == [f"item {wp}"]


def test_error_ack_names_item_and_result_and_old_mission_kept(items: tuple[MissionItem, ...]) -> None:
    for client, veh in _pair(reject_at=3):
        client.upload(items[:2])
        old = list(veh.mission)
        with pytest.raises(MissionRejected) as exc:
            client.upload(items)
        err = exc.value
        assert err.seq == 3 and err.result == mav.MAV_MISSION_INVALID_PARAM4
        assert "MAV_MISSION_INVALID_PARAM4" in str(err) and "item 3" in str(err)
        assert veh.mission == old  # not cleared
        assert len(client.download()) == 2


def test_lost_messages_are_resent(items: tuple[MissionItem, ...]) -> None:
    for client, _veh in _pair(ignore_first=2):
        report = client.upload(items)
        assert report.resends == 2


def test_silent_vehicle_times_out_after_retries(items: tuple[MissionItem, ...]) -> None:
    for client, _veh in _pair(silent=True):
        client.max_retries = 2
        t0 = time.monotonic()
        with pytest.raises(MissionTimeout) as exc:
            client.upload(items)
        assert "MISSION_REQUEST_INT" in str(exc.value) and exc.value.seq is None
        assert 0.8 < time.monotonic() - t0 < 3.0  # 3 sends x 0.3 s


def test_compare_detects_differences(items: tuple[MissionItem, ...]) -> None:
    from dataclasses import replace

    changed = list(items)
    changed[3] = replace(changed[3], lat_deg=changed[3].lat_deg + 3e-7)
    changed[4] = replace(changed[4], param2=changed[4].param2 + 0.01)
    diffs = compare_items(items, changed)
    assert [d.split(":")[0] for d in diffs] == ["item 3", "item 4"]
    # Sub-resolution noise is not a difference; ArduPilot's float frame 3 equals 6.
    same = list(items)
    same[3] = replace(same[3], lat_deg=same[3].lat_deg + 1e-9, frame=3)
    assert compare_items(items, same) == []
    assert compare_items(items, items[:-1])[0].startswith("count")
    err = MissionMismatch(7, diffs)
    assert err.seq == 3


def test_against_mavsdk_mission_raw_server(items: tuple[MissionItem, ...]) -> None:
    """MAVSDK's own vehicle-side mission implementation accepts our upload and serves it back."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission_raw_server import MissionRawServer, MissionRawServerResult

    port = _free_port()
    gcs = connect(f"udpin:127.0.0.1:{port}")
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    try:
        sdk.add_any_connection(f"udpout://127.0.0.1:{port}")
        server = MissionRawServer(sdk.server_component())
        received: list[Any] = []
        server.subscribe_incoming_mission(lambda r, plan, _ud: received.append((r, plan)))
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None
        client = MissionClient(gcs, hb.get_srcSystem(), hb.get_srcComponent(),
                               item_timeout_s=0.5, overall_timeout_s=8.0)
        report, back = client.upload_and_verify(items)
        assert report.count == len(items)
        deadline = time.monotonic() + 3
        while not received and time.monotonic() < deadline:
            time.sleep(0.02)
        result, plan = received[0]
        assert result == MissionRawServerResult.SUCCESS
        got = plan.mission_items
        assert [g.command for g in got] == [int(i.command) for i in items]
        assert [g.x for g in got] == [round(i.lat_deg * 1e7) for i in items]
        assert compare_items(items, back) == []
        client.set_current(2)
        client.clear()
    finally:
        sdk.destroy()
        gcs.close()


def test_timeouts_run_on_the_injected_clock(items: tuple[MissionItem, ...]) -> None:
    """One retry engine on the injected clock: a clock 20x faster makes 3 sends of 1 s take ~0.15 s."""
    from mavlink_bridge.clock import MonotonicClock

    for client, _veh in _pair(silent=True):
        client.max_retries, client.item_timeout_s = 2, 1.0
        client.clock = MonotonicClock(speed=20.0)
        t0 = time.monotonic()
        with pytest.raises(MissionTimeout, match="after 3 sends"):
            client.upload(items)
        # 3 x 1.0 clock s take 0.15 s at 20x; on a real clock they would take the whole 3 s, which
        # only a machine stalled for nearly all of them could reach with the injected clock.
        assert time.monotonic() - t0 < 3 * client.item_timeout_s


def test_mission_client_of_a_running_link(items: tuple[MissionItem, ...]) -> None:
    """``VehicleLink.mission_client()``: the mission service on the link's receive thread and clock."""
    from mavlink_bridge.clock import MonotonicClock
    from mavlink_bridge.link import VehicleLink

    port = _free_port()
    link = VehicleLink(f"udpin:127.0.0.1:{port}", clock=MonotonicClock(), target_system=SYSID)
    veh = FakeVehicle(port)
    veh.start()
    try:
        link.wait_heartbeat(5.0)
        client, transport = link.mission_client(item_timeout_s=0.3, overall_timeout_s=8.0)
        with transport:
            assert client.clock is link.clock
            client.upload(items)
            assert compare_items(items, client.download()) == []
    finally:
        veh.stop()
        link.close()
