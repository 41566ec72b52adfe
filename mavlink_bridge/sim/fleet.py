"""The simulated fleet: every vehicle on its own MAVLink UDP endpoint.

PX4 SITL conventions: vehicle ``i`` (0-based) sends to ``127.0.0.1:base_port+i``
(14540+i, where MAVSDK and our GCS listen with ``udpin``) and to ``gcs_port``
(14550), and answers whoever sent it a valid message in the last few seconds
(peers expire; see ``node.PEER_TIMEOUT_S``). Its own socket is bound to
``local_base_port+i`` (PX4 uses 14580+i) or to an ephemeral port.

The fleet runs on an injected clock. With a :class:`ManualClock` and
:meth:`SimFleet.step` it flies as fast as the CPU allows (for tests with no
external client); with ``start(background=True)`` and a
:class:`MonotonicClock` it runs in real time for MAVSDK, QGroundControl or
our own GCS.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType

import numpy as np

from mavlink_bridge.clock import Clock
from mavlink_bridge.frames import ned_to_enu
from mavlink_bridge.signing import SigningConfig
from mavlink_bridge.sim.autopilot import DEFAULT_EKF_STARTUP_S
from mavlink_bridge.sim.fault_controls import FaultControls, VehicleRef
from mavlink_bridge.sim.faults import FaultState
from mavlink_bridge.sim.node import VehicleNode
from mavlink_bridge.sim.spec import VehicleSpec

log = logging.getLogger(__name__)

DEFAULT_BASE_PORT = 14540
DEFAULT_GCS_PORT = 14550
DEFAULT_LOCAL_BASE_PORT = 14580


class SimError(RuntimeError):
    """The simulator could not start (e.g. a port is taken); the message names it."""


@dataclass(frozen=True)
class FleetPorts:
    """The fleet's UDP layout (PX4 SITL conventions).

    Attributes:
        base_port: vehicle i sends to ``host:base_port+i``.
        gcs_port: every vehicle also sends here; None for no GCS port.
        local_base_port: vehicle i binds ``local_base_port+i``; None for ephemeral ports.
        host: loopback address to use.
    """

    base_port: int = DEFAULT_BASE_PORT
    gcs_port: int | None = DEFAULT_GCS_PORT
    local_base_port: int | None = None
    host: str = "127.0.0.1"

    def remotes(self, index: int) -> list[tuple[str, int]]:
        """Where vehicle ``index`` sends telemetry regardless of traffic."""
        fixed = [(self.host, self.base_port + index)]
        return fixed if self.gcs_port is None else [*fixed, (self.host, self.gcs_port)]

    def bind(self, index: int, name: str) -> socket.socket:
        """Vehicle ``index``'s own non-blocking socket (SimError naming ``name`` and the port if taken)."""
        local = 0 if self.local_base_port is None else self.local_base_port + index
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            sock.bind((self.host, local))
        except OSError as exc:
            sock.close()
            raise SimError(f"vehicle {name!r}: cannot bind UDP {self.host}:{local}: {exc}") from exc
        return sock


@dataclass(frozen=True)
class Endpoint:
    """Where one simulated vehicle lives on the network."""

    name: str
    system_id: int
    local_port: int
    remote_ports: tuple[int, ...]


class SimFleet(FaultControls):
    """An in-process fleet of simulated vehicles speaking MAVLink 2 over UDP.

    Args:
        vehicles: one spec per vehicle (``gcs.sim_vehicles.sim_vehicle_specs`` builds them from a scenario).
        clock: the time source (ManualClock for faster than real time).
        base_port: vehicle i sends to ``host:base_port+i``.
        gcs_port: every vehicle also sends here; None for no GCS port.
        local_base_port: vehicle i binds ``local_base_port+i``; None for ephemeral ports.
        host: loopback address to use.
        seed: seed of every random fault decision.
        physics_dt_s: physics/network tick [s].
        signing: MAVLink 2 signing for every vehicle: frames are signed, and
            incoming frames without a valid signature are dropped (counted ``bad_signature``).
        ekf_startup_s: seconds after each boot until a vehicle's position estimate is
            valid (default :data:`~mavlink_bridge.sim.autopilot.DEFAULT_EKF_STARTUP_S`;
            a real ArduCopter takes 30-40 s).

    Use as a context manager, or call :meth:`start` and :meth:`stop`.
    All public methods are thread-safe.
    """

    def __init__(
        self,
        vehicles: Sequence[VehicleSpec],
        clock: Clock,
        *,
        base_port: int = DEFAULT_BASE_PORT,
        gcs_port: int | None = DEFAULT_GCS_PORT,
        local_base_port: int | None = None,
        host: str = "127.0.0.1",
        seed: int = 0,
        physics_dt_s: float = 0.01,
        signing: SigningConfig | None = None,
        ekf_startup_s: float = DEFAULT_EKF_STARTUP_S,
    ) -> None:
        self.specs = list(vehicles)
        ids = [s.system_id for s in self.specs]
        if len(set(ids)) != len(ids):
            raise SimError(f"duplicate MAVLink system ids {ids}; give each vehicle its own")
        if not physics_dt_s > 0:
            raise SimError(f"physics_dt_s must be positive, got {physics_dt_s}")
        self.clock = clock
        self.ports = FleetPorts(base_port, gcs_port, local_base_port, host)
        self.seed, self.signing, self.physics_dt_s = seed, signing, physics_dt_s
        if not (math.isfinite(ekf_startup_s) and ekf_startup_s >= 0):
            raise SimError(f"ekf_startup_s must be a finite time >= 0 s, got {ekf_startup_s}")
        self.ekf_startup_s = ekf_startup_s
        self.nodes: list[VehicleNode] = []
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._last_tick_s: float | None = None
        self.ticks = 0

    # ----------------------------------------------------------------- lifecycle
    def start(self, background: bool = False) -> SimFleet:
        """Open the sockets and boot every vehicle; with ``background`` run the tick loop in a thread."""
        with self._lock:
            if self.nodes:
                raise SimError("the fleet is already started")
            now = self.clock.now()
            try:
                for i, spec in enumerate(self.specs):
                    sock = self.ports.bind(i, spec.name)
                    faults = FaultState(seed=self.seed * 1000 + spec.system_id)
                    self.nodes.append(VehicleNode(spec, sock, self.ports.remotes(i), faults, now, signing=self.signing,
                                                  ekf_startup_s=self.ekf_startup_s))
            except BaseException:
                self._close_sockets()
                raise
            self._last_tick_s = now
        if background:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sim-fleet", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the tick thread (if any) and close every socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            self._close_sockets()

    def _close_sockets(self) -> None:
        for n in self.nodes:
            n.sock.close()
        self.nodes = []

    def __enter__(self) -> SimFleet:
        if not self.nodes:
            self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()

    def _run(self) -> None:
        deadline = self.clock.now()
        while not self._stop.is_set():
            deadline += self.physics_dt_s
            self.clock.sleep_until(deadline)
            try:
                self.tick()
            except OSError as exc:  # sockets closed under us by stop(): end quietly
                if self._stop.is_set():
                    return
                log.warning("sim fleet: tick failed: %s", exc)

    # ----------------------------------------------------------------- stepping
    def tick(self) -> None:
        """One network + physics step at the clock's current time."""
        with self._lock:
            now = self.clock.now()
            dt = 0.0 if self._last_tick_s is None else now - self._last_tick_s
            self._last_tick_s = now
            for n in self.nodes:
                try:
                    n.poll(now)
                    n.step(now, dt)
                except Exception as exc:  # noqa: BLE001 - one vehicle's fault must not stop the fleet
                    n.counters["step_errors"] += 1
                    if n.counters["step_errors"] == 1:
                        log.error("sim vehicle %s: step failed (%s: %s); the fleet keeps running",
                                  n.spec.name, type(exc).__name__, exc)
            self.ticks += 1

    def step(self, duration_s: float) -> None:
        """Run ticks for ``duration_s`` [s] of clock time (instant on an auto-advancing ManualClock)."""
        if self._thread is not None:
            raise SimError("step() is for manual stepping; this fleet runs in a background thread")
        end = self.clock.now() + duration_s
        t = self.clock.now()
        while t < end - 1e-9:
            t = min(t + self.physics_dt_s, end)
            self.clock.sleep_until(t)
            self.tick()

    # ----------------------------------------------------------------- inspection
    def node(self, vehicle: VehicleRef) -> VehicleNode:
        """The node of a vehicle by index or name."""
        with self._lock:
            if isinstance(vehicle, int):
                return self.nodes[vehicle]
            for n in self.nodes:
                if n.spec.name == vehicle:
                    return n
        raise KeyError(f"no simulated vehicle {vehicle!r}; known: {[s.name for s in self.specs]}")

    def endpoints(self) -> list[Endpoint]:
        """Where every vehicle is on the network."""
        with self._lock:
            return [
                Endpoint(n.spec.name, n.spec.system_id, n.sock.getsockname()[1], tuple(p for _, p in n.remotes))
                for n in self.nodes
            ]

    def position_ned_m(self, vehicle: VehicleRef) -> np.ndarray:
        """True position [m; the vehicle's local NED, origin at its home]: ground truth, not the estimate it reports."""
        with self._lock:
            return self.node(vehicle).body.state.pos_ned_m.copy()

    def velocity_ned_mps(self, vehicle: VehicleRef) -> np.ndarray:
        """Velocity [m/s; NED]."""
        with self._lock:
            return self.node(vehicle).body.state.vel_ned_mps.copy()

    def position_enu_m(self, vehicle: VehicleRef) -> np.ndarray:
        """True position [m; the ENU frame of ``VehicleSpec.home_enu_m``]: ground truth, not the estimate it reports
        (that is this plus :meth:`estimate_error_ned_m` in ENU, while an estimate error acts)."""
        with self._lock:
            n = self.node(vehicle)
            return ned_to_enu(n.body.state.pos_ned_m) + np.asarray(n.spec.home_enu_m)

    def armed(self, vehicle: VehicleRef) -> bool:
        """Whether the vehicle is armed."""
        with self._lock:
            return self.node(vehicle).autopilot.armed

    def mode_name(self, vehicle: VehicleRef) -> str:
        """The vehicle's current flight mode (e.g. ``OFFBOARD``, ``AUTO.LOITER``, ``GUIDED``)."""
        with self._lock:
            return self.node(vehicle).autopilot.mode.name

    def counters(self, vehicle: VehicleRef) -> dict[str, int]:
        """Traffic, garbage, fault and autopilot counters of one vehicle."""
        with self._lock:
            n = self.node(vehicle)
            return {**n.counters, **n.faults.counters, **n.autopilot.counters, **n.mission.counters}

    def set_param(self, vehicle: VehicleRef | None, name: str, value: float) -> None:
        """Set parameter ``name`` as a PARAM_SET would (KeyError naming an unknown one, ValueError a refused value).

        The vehicles' parameters exist once the fleet is started (SimError before: it used to set nothing).
        """
        with self._lock:
            if not self.nodes:
                raise SimError(f"set_param({name!r}): start the fleet first (its vehicles boot with their parameters)")
            for n in self._selected(vehicle):
                if not n.params.set(name, value):
                    raise ValueError(f"{n.spec.name}: {name} = {value!r} is out of range or not finite")
