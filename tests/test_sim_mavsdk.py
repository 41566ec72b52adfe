"""Interoperability: MAVSDK's own C++ core (the ``mavsdk`` 4.x package) flies our simulator.

A three-vehicle PX4 fleet runs in real time on loopback. One MAVSDK instance
listens with ``udpin`` on each vehicle's port and must discover all three,
read positions matching the simulator's state, arm, take off, fly offboard
position setpoints, stop offboard, land, and round-trip a mission. A
two-vehicle ArduPilot fleet must be discovered too, report matching
positions, fly GUIDED (takeoff, offboard position, BRAKE, land) and round-trip
a mission whose item 0 is home.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from mavlink_bridge.clock import MonotonicClock
from mavlink_bridge.sim.fleet import SimFleet
from planning.scenario import Autopilot
from tests.sim_support import fleet_specs, free_udp_base

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem  # noqa: E402
from mavsdk.plugins.offboard import PositionNedYaw  # noqa: E402

N_VEHICLES = 3
TOTAL_TIMEOUT_S = 75.0


async def _discover(mav: Mavsdk, n: int, timeout_s: float) -> dict[int, object]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        systems = await mav.get_systems()
        by_id = {}
        for s in systems:
            if await s.is_connected() and await s.has_autopilot():
                by_id[await s.get_system_id()] = s
        if len(by_id) >= n:
            return by_id
        await asyncio.sleep(0.1)
    raise AssertionError(f"MAVSDK discovered only {len(by_id)} of {n} vehicles in {timeout_s} s")


async def _wait_for(predicate, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if await predicate():
            return
        await asyncio.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


async def _has_position(telemetry: TelemetryAsync) -> bool:
    pos = await telemetry.position()
    return math.isfinite(pos.latitude_deg)


async def _fly_one(fleet: SimFleet, index: int, system: object) -> None:
    action = ActionAsync(system)
    offboard = OffboardAsync(system)
    telemetry = TelemetryAsync(system)

    # Positions MAVSDK reports match the simulator's state.
    # Like a ground station: wait until the estimate is valid (the simulated EKF start-up).
    await _wait_for(lambda: _has_position(telemetry), 15.0, f"vehicle {index} position estimate")
    await asyncio.sleep(0.5)
    pos = await telemetry.position()
    node = fleet.node(index)
    lat, lon, alt = node.spec.home_geo.ned_to_geodetic(tuple(fleet.position_ned_m(index)))
    assert abs(pos.latitude_deg - lat) < 2e-7 and abs(pos.longitude_deg - lon) < 2e-7
    assert abs(pos.absolute_altitude_m - alt) < 0.05
    assert abs(pos.relative_altitude_m) < 0.05

    await action.arm()
    await _wait_for(telemetry.armed, 3.0, f"vehicle {index} armed")
    await action.takeoff()
    await _wait_for(lambda: _above(fleet, index, 2.0), 10.0, f"vehicle {index} to climb above 2 m")
    assert await telemetry.in_air()

    # Offboard, MAVSDK's canonical sequence: one set_position_ned, then at once start(). Real PX4
    # accepts it (a setpoint within COM_OF_LOSS_T, offboardCheck.cpp); the old simulator DENIED it.
    target = PositionNedYaw(3.0, -2.0, -4.0, 90.0)
    await offboard.set_position_ned(target)
    await offboard.start()
    await _wait_for(offboard.is_active, 3.0, f"vehicle {index} offboard active")
    assert fleet.mode_name(index) == "OFFBOARD"

    async def at_target() -> bool:
        p = fleet.position_ned_m(index)
        return math.dist(p, (3.0, -2.0, -4.0)) < 0.25

    await _wait_for(at_target, 12.0, f"vehicle {index} to reach the offboard setpoint")
    pv = await telemetry.position_velocity_ned()
    assert math.dist((pv.position.north_m, pv.position.east_m, pv.position.down_m), (3.0, -2.0, -4.0)) < 0.35
    await offboard.stop()
    assert fleet.mode_name(index) == "AUTO.LOITER"

    await action.land()

    async def disarmed() -> bool:
        return not await telemetry.armed()

    await _wait_for(disarmed, 15.0, f"vehicle {index} to land and disarm")
    assert fleet.position_ned_m(index)[2] == pytest.approx(0.0, abs=1e-6)


async def _above(fleet: SimFleet, index: int, alt_m: float) -> bool:
    return bool(-fleet.position_ned_m(index)[2] > alt_m)


async def _mission_round_trip(fleet: SimFleet, index: int, system: object) -> None:
    mission = MissionRawAsync(system)
    geo = fleet.node(index).spec.home_geo
    items = []
    for seq, (cmd, north, east, alt, p1) in enumerate(
        [(22, 0.0, 0.0, 5.0, 0.0), (16, 10.0, 0.0, 5.0, 2.0), (16, 10.0, 10.0, 6.0, 0.0), (21, 0.0, 0.0, 0.0, 0.0)]
    ):
        lat, lon, _ = geo.ned_to_geodetic((north, east, 0.0))
        items.append(
            MissionItem(seq, 6, cmd, int(seq == 0), 1, p1, 0.0, 0.0, math.nan if cmd == 16 else 0.0,
                        int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0)
        )
    await mission.upload_mission(items)
    stored = fleet.node(index).mission.items
    assert len(stored) == len(items)
    back = await mission.download_mission()

    def key(it: MissionItem) -> tuple:
        nan_safe = tuple("nan" if isinstance(v, float) and math.isnan(v) else v
                         for v in (it.param1, it.param2, it.param3, it.param4, it.z))
        return (it.seq, it.frame, it.command, it.autocontinue, it.x, it.y, it.mission_type) + nan_safe

    assert [key(b) for b in back] == [key(i) for i in items]


async def _scenario(fleet: SimFleet, ports: list[int]) -> None:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mav:
        for port in ports:
            await mav.add_any_connection(f"udpin://0.0.0.0:{port}")
        systems = await _discover(mav, N_VEHICLES, 10.0)
        assert sorted(systems) == [1, 2, 3]
        await asyncio.gather(*(_fly_one(fleet, i, systems[i + 1]) for i in range(N_VEHICLES)))
        await asyncio.gather(*(_mission_round_trip(fleet, i, systems[i + 1]) for i in range(N_VEHICLES)))


@pytest.mark.timeout(120)
def test_mavsdk_discovers_flies_and_round_trips_missions() -> None:
    base = free_udp_base(N_VEHICLES)
    ports = [base + i for i in range(N_VEHICLES)]
    fleet = SimFleet(fleet_specs(N_VEHICLES), MonotonicClock(), base_port=base, gcs_port=None)
    with fleet.start(background=True):
        asyncio.run(asyncio.wait_for(_scenario(fleet, ports), TOTAL_TIMEOUT_S))
        for i in range(N_VEHICLES):
            c = fleet.counters(i)
            assert c["bad_crc"] == 0 and c["bad_data"] == 0, c


# ---------------------------------------------------------------------------- ArduPilot personality
N_ARDUPILOT = 2
ARDUPILOT_TIMEOUT_S = 30.0


async def _ardupilot_one(fleet: SimFleet, index: int, system: object) -> None:
    telemetry = TelemetryAsync(system)
    mission = MissionRawAsync(system)
    node = fleet.node(index)
    assert node.spec.autopilot is Autopilot.ARDUPILOT

    # MAVSDK's position (GLOBAL_POSITION_INT) and local position (LOCAL_POSITION_NED) match the sim.
    # Like a ground station: wait until the estimate is valid (the simulated EKF start-up).
    await _wait_for(lambda: _has_position(telemetry), 15.0, f"vehicle {index} position estimate")
    await asyncio.sleep(0.5)
    pos = await telemetry.position()
    geo = node.spec.home_geo
    lat, lon, alt = geo.ned_to_geodetic(tuple(fleet.position_ned_m(index)))
    assert abs(pos.latitude_deg - lat) < 2e-7 and abs(pos.longitude_deg - lon) < 2e-7
    assert abs(pos.absolute_altitude_m - alt) < 0.05
    assert abs(pos.relative_altitude_m) < 0.05
    pv = await telemetry.position_velocity_ned()
    p = fleet.position_ned_m(index)
    assert math.dist((pv.position.north_m, pv.position.east_m, pv.position.down_m), tuple(p)) < 0.01

    # GUIDED flight the way MAVSDK does it for ArduPilot: arm, takeoff (GUIDED + NAV_TAKEOFF),
    # offboard position targets (GUIDED), stop (BRAKE), land.
    action = ActionAsync(system)
    offboard = OffboardAsync(system)
    await action.arm()
    await _wait_for(telemetry.armed, 3.0, f"vehicle {index} armed")
    await action.takeoff()
    assert fleet.mode_name(index) == "GUIDED"
    await _wait_for(lambda: _above(fleet, index, 1.7), 8.0, f"vehicle {index} to climb to the takeoff altitude")
    target = (2.0, -1.0, -3.0)
    await offboard.set_position_ned(PositionNedYaw(*target, 0.0))
    await offboard.start()
    for _ in range(20):  # keep streaming well inside GUID_TIMEOUT
        await offboard.set_position_ned(PositionNedYaw(*target, 0.0))
        await asyncio.sleep(0.2)
        if math.dist(fleet.position_ned_m(index), target) < 0.25:
            break
    assert math.dist(fleet.position_ned_m(index), target) < 0.25
    await offboard.stop()
    assert fleet.mode_name(index) == "BRAKE"
    await action.land()

    async def disarmed() -> bool:
        return not await telemetry.armed()

    await _wait_for(disarmed, 12.0, f"vehicle {index} to land and disarm")
    assert fleet.counters(index)["setpoints_ignored"] == 0

    # ArduPilot mission: item 0 is home (absolute altitude), the plan starts at item 1.
    home_lat, home_lon, home_alt = geo.ned_to_geodetic((0.0, 0.0, 0.0))
    rows = [(0, 16, 0.0, 0.0, home_alt), (3, 22, 0.0, 0.0, 5.0), (3, 16, 8.0, 0.0, 5.0),
            (3, 16, 8.0, 6.0, 6.0), (3, 21, 0.0, 0.0, 0.0)]
    items = []
    for seq, (frame, cmd, north, east, z) in enumerate(rows):
        lat_i, lon_i, _ = geo.ned_to_geodetic((north, east, 0.0))
        if seq == 0:
            lat_i, lon_i = home_lat, home_lon
        items.append(MissionItem(seq, frame, cmd, int(seq == 0), 1, 1.0 if cmd == 16 and seq else 0.0, 0.0, 0.0, 0.0,
                                 int(round(lat_i * 1e7)), int(round(lon_i * 1e7)), z, 0))
    await mission.upload_mission(items)
    assert len(node.mission.items) == len(items)
    back = await mission.download_mission()

    def key(it: MissionItem) -> tuple:
        return (it.seq, it.frame, it.command, it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                it.x, it.y, round(it.z, 3), it.mission_type)

    # As ArduCopter stores them: altitudes in whole centimetres, NAV_LAND param4 returned as 1.
    def stored(it: MissionItem) -> tuple:
        k = key(it)
        return (*k[:7], 1.0 if it.command == 21 else k[7], *k[8:10], round(round(it.z * 100) / 100, 3), k[11])

    assert [key(b) for b in back] == [stored(i) for i in items]


async def _ardupilot_scenario(fleet: SimFleet, ports: list[int]) -> None:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mav:
        for port in ports:
            await mav.add_any_connection(f"udpin://0.0.0.0:{port}")
        systems = await _discover(mav, len(ports), 10.0)
        assert sorted(systems) == list(range(1, len(ports) + 1))
        await asyncio.gather(*(_ardupilot_one(fleet, i, systems[i + 1]) for i in range(len(ports))))


@pytest.mark.timeout(60)
def test_mavsdk_accepts_the_ardupilot_personality() -> None:
    base = free_udp_base(N_ARDUPILOT)
    ports = [base + i for i in range(N_ARDUPILOT)]
    fleet = SimFleet(fleet_specs(N_ARDUPILOT, Autopilot.ARDUPILOT), MonotonicClock(), base_port=base, gcs_port=None)
    with fleet.start(background=True):
        asyncio.run(asyncio.wait_for(_ardupilot_scenario(fleet, ports), ARDUPILOT_TIMEOUT_S))
        for i in range(N_ARDUPILOT):
            c = fleet.counters(i)
            assert c["bad_crc"] == 0 and c["bad_data"] == 0, c
            assert c["uploads"] == 1 and c["downloads"] == 1, c
