"""Helpers shared by the simulator tests: scenarios built in code and free UDP ports."""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.sim_vehicles import sim_vehicle_specs
from mavlink_bridge import ports
from mavlink_bridge.sim.spec import VehicleSpec
from planning.scenario import (
    Autopilot,
    Box,
    MavlinkConfig,
    Origin,
    ReplanConfig,
    Safety,
    Scenario,
    Timing,
    Vehicle,
)


def make_scenario(n: int = 3, autopilot: Autopilot = Autopilot.PX4, origin: Origin | None = None) -> Scenario:
    """``n`` vehicles 4 m apart along east, each with 3 m/s, 3 m/s^2 limits (z: 2 m/s, 2 m/s^2)."""
    vehicles = tuple(
        Vehicle(
            name=f"uav{i + 1}",
            home_enu_m=(4.0 * i, 0.0, 0.0),
            home_radius_m=0.5,
            max_velocity_mps=(3.0, 3.0, 2.0),
            max_acceleration_mps2=(3.0, 3.0, 2.0),
            replan_max_velocity_mps=(4.0, 4.0, 2.5),
            replan_max_acceleration_mps2=(4.0, 4.0, 2.5),
            mavlink=MavlinkConfig(system_id=i + 1, autopilot=autopilot),
        )
        for i in range(n)
    )
    return Scenario(
        name="sim-test",
        timing=Timing(dt_s=0.1, horizon_s=10.0, inspect_time_s=1.0, blade_time_s=1.0),
        workspace=Box("workspace", (-50.0, -50.0, 0.0), (50.0, 50.0, 30.0)),
        vehicles=vehicles,
        safety=Safety(min_separation_m=1.0, robustness_margin=0.1),
        replan=ReplanConfig(threshold_m=1.0),
        origin=origin,
    )


def fleet_specs(n: int = 3, autopilot: Autopilot = Autopilot.PX4, origin: Origin | None = None) -> list[VehicleSpec]:
    """The simulated vehicles of :func:`make_scenario` (as ``gcs fly --sim`` builds them)."""
    return sim_vehicle_specs(make_scenario(n, autopilot, origin))


def free_udp_base(n: int) -> int:
    """A base port such that ``base .. base+n-1`` are free UDP ports on 127.0.0.1."""
    return ports.free_udp_base(n)


class GcsSocket:
    """A raw pymavlink ground station on a bound UDP socket (what `udpin` does)."""

    def __init__(self, port: int, system_id: int = 255, component_id: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self._out: list[bytes] = []
        self.mav = mavlink.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self.vehicle_addr: tuple[str, int] | None = None
        self.received: list[mavlink.MAVLink_message] = []

    def write(self, data: bytes) -> None:
        self._out.append(bytes(data))

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: mavlink.MAVLink_message) -> None:
        assert self.vehicle_addr is not None, "no vehicle heard yet"
        self.mav.send(msg)
        for frame in self._out:
            self.sock.sendto(frame, self.vehicle_addr)
        self._out.clear()

    def send_raw(self, data: bytes) -> None:
        assert self.vehicle_addr is not None
        self.sock.sendto(data, self.vehicle_addr)

    def drain(self) -> list[mavlink.MAVLink_message]:
        """Every message received since the last call."""
        msgs = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            self.vehicle_addr = addr
            for m in self.parser.parse_buffer(data) or []:
                if not isinstance(m, mavlink.MAVLink_bad_data):
                    msgs.append(m)
        self.received.extend(msgs)
        return msgs


def pump(fleet, gcs: GcsSocket, seconds: float, until=None):  # type: ignore[no-untyped-def]
    """Step a ManualClock fleet ``seconds`` [sim s] in 10 ms ticks, draining the GCS socket.

    Returns the first message satisfying ``until`` (or None). Real time is
    given a moment per tick so loopback datagrams arrive.
    """
    steps = int(round(seconds / fleet.physics_dt_s))
    for _ in range(steps):
        fleet.step(fleet.physics_dt_s)
        time.sleep(0)
        for m in gcs.drain():
            if until is not None and until(m):
                return m
    return None
