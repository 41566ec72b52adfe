"""One MAVLink 2 link per vehicle: a connection and the services built on it (MAVSDK's split).

``VehicleLink(connection, clock=...)`` opens any pymavlink connection string
(``udpin:0.0.0.0:14540``, ``udpout:127.0.0.1:14540``, ``tcp:host:5760``, a
serial device path) and puts together, MAVSDK-style, one transport and one
command sender shared by services:

* :attr:`VehicleLink.mavlink_connection` -- :class:`~mavlink_bridge.connection.MavlinkConnection`:
  transport, explicit dialect, signing, GCS heartbeat, receive thread,
  system-id lock, listeners;
* :attr:`VehicleLink.commands` -- :class:`~mavlink_bridge.commands.CommandSender`:
  COMMAND_LONG with retries and ACK matching on the injected clock;
* :attr:`VehicleLink.telemetry_service` -- :class:`~mavlink_bridge.telemetry.TelemetryService`:
  the latest of each message, the first HEARTBEAT, message rates;
* :attr:`VehicleLink.action` -- :class:`~mavlink_bridge.action.ActionService`:
  arm, modes, take-off, land, return, each the firmware's way (its profile);
* :attr:`VehicleLink.params` -- :class:`~mavlink_bridge.params.ParamService`;
* offboard: a :class:`~mavlink_bridge.setpoints.SetpointStreamer` streams to
  the link (``send_message``); missions: :meth:`VehicleLink.mission_client`.

``VehicleLink`` itself is a thin facade with the API the ground station has
always used. Every message the services send goes out through
:meth:`VehicleLink.send_message`.

Lifecycle::

    link = VehicleLink("udpin:0.0.0.0:14540", clock=MonotonicClock())
    link.start()                       # receive thread + our 1 Hz GCS heartbeat
    status = link.wait_heartbeat(5.0)  # HeartbeatTimeout if nothing comes
    link.arm(); link.set_mode(FlightMode.OFFBOARD)   # CommandResult each
    snap = link.telemetry()            # latest values and their age
    link.close()

Threads: one service thread per link (receive + heartbeat). Sending is
serialised by a lock held only for packing and one non-blocking UDP write,
so a streamer can use the link as its sink.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fleet_types import Autopilot
from mavlink_bridge.action import ActionService
from mavlink_bridge.autopilots import AutopilotProfile, profile_for
from mavlink_bridge.clock import Clock
from mavlink_bridge.commands import (
    CommandError,
    CommandPolicy,
    CommandResult,
    CommandSender,
    CommandStatus,
)
from mavlink_bridge.connection import (
    HeartbeatTimeout,
    LinkClosedError,
    LinkError,
    LinkStats,
    MavlinkConnection,
    MessageListener,
)
from mavlink_bridge.dialects import Dialect
from mavlink_bridge.mission_client import LinkTransport, MissionClient
from mavlink_bridge.modes import FlightMode, UnsupportedModeError
from mavlink_bridge.params import ParamService
from mavlink_bridge.signing import SigningConfig
from mavlink_bridge.telemetry import HeartbeatStatus, TelemetryService, TelemetrySnapshot


class VehicleLink:
    """A MAVLink 2 link to one vehicle over any pymavlink connection string.

    Args:
        connection: pymavlink connection string (udpin:, udpout:, tcp:, serial path).
        clock: time base for heartbeats, ages and command timeouts (must
            advance on its own: MonotonicClock, or a ManualClock driven by
            another thread).
        source_system / source_component: our address (default 255/190, a GCS).
        target_system: the vehicle's system id; None locks onto the first
            autopilot HEARTBEAT seen.
        target_component: the autopilot component (1).
        dialect: COMMON or ARDUPILOTMEGA.
        signing: sign and check every frame (see :mod:`mavlink_bridge.signing`).
        heartbeat_rate_hz: our GCS HEARTBEAT rate (1 Hz; 0 disables).
        command_policy: default retry/timeout policy.
        name: vehicle name used in messages (default: the connection string).
        baud: serial baud rate.
        poll_interval_s: longest real-time wait of the service thread for
            incoming data before it checks the heartbeat deadline [s]; lower
            it only for very fast clocks (waits already scale with a
            MonotonicClock's ``speed``).
    """

    def __init__(
        self,
        connection: str,
        *,
        clock: Clock,
        source_system: int = 255,
        source_component: int = 190,
        target_system: int | None = None,
        target_component: int = 1,
        dialect: Dialect = Dialect.COMMON,
        signing: SigningConfig | None = None,
        heartbeat_rate_hz: float = 1.0,
        command_policy: CommandPolicy | None = None,
        name: str | None = None,
        baud: int = 57600,
        poll_interval_s: float = 0.25,
    ) -> None:
        self.name = name or connection
        self.connection = connection
        self.mavlink_connection = MavlinkConnection(
            connection, clock=clock, source_system=source_system, source_component=source_component,
            target_system=target_system, target_component=target_component, dialect=dialect,
            heartbeat_rate_hz=heartbeat_rate_hz, name=self.name, baud=baud, poll_interval_s=poll_interval_s)
        conn = self.mavlink_connection
        self.commands = CommandSender(
            self, dialect.module(), clock,
            lambda: (conn.target_system, conn.target_component, conn.source_system),
            self.name, command_policy or CommandPolicy(),
            lambda since_s: self.telemetry().texts_since(since_s), lambda: conn.closed)
        self.telemetry_service = TelemetryService(clock, target_component, self.commands, connection)
        self.action = ActionService(self.commands, self.telemetry, clock, lambda: conn.closed, self.name)
        self.params = ParamService(conn, self, clock, self.action.known_profile)
        # Telemetry first, then acks, then the caller's listeners (late-bound: a test may wrap on_ack).
        conn.add_listener(self.telemetry_service.on_message)
        conn.add_listener(lambda msg: self.commands.on_ack(msg) if msg.get_type() == "COMMAND_ACK" else None)
        if signing is not None:
            self.setup_signing(signing)

    # -- identity and lifecycle ------------------------------------------------------------
    @property
    def clock(self) -> Clock:
        """The injected clock every wait of this link uses."""
        return self.mavlink_connection.clock

    @property
    def source_system(self) -> int:
        """Our system id."""
        return self.mavlink_connection.source_system

    @property
    def source_component(self) -> int:
        """Our component id."""
        return self.mavlink_connection.source_component

    @property
    def target_component(self) -> int:
        """The autopilot component."""
        return self.mavlink_connection.target_component

    @property
    def target_system(self) -> int | None:
        """The vehicle's system id (None until the first heartbeat when not configured)."""
        return self.mavlink_connection.target_system

    @property
    def dialect(self) -> Dialect:
        """The MAVLink dialect the link parses and packs with."""
        return self.mavlink_connection.dialect

    @property
    def stats(self) -> LinkStats:
        """Counters: received, bad_data, bad_signature, other_system, heartbeats_sent, sent."""
        return self.mavlink_connection.stats

    @property
    def mav(self) -> Any:
        """The link's pymavlink MAVLink object, for building messages (``link.mav.xxx_encode``)."""
        return self.mavlink_connection.mav

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound (host, port) of a UDP/TCP transport (e.g. after ``udpin:127.0.0.1:0``)."""
        return self.mavlink_connection.local_address

    def backlogged(self) -> bool:
        """Whether received data waits unread (the receive thread is behind the vehicle)."""
        return self.mavlink_connection.backlogged()

    @property
    def peer_address(self) -> tuple[str, int] | None:
        """The vehicle's (host, port) a UDP link talks to; None before a ``udpin`` link locked on."""
        return self.mavlink_connection.peer_address

    @property
    def transport_counters(self) -> dict[str, int]:
        """UDP transport counters (datagrams, ``foreign``, ``unlocked``, ``unsent``); empty for TCP and serial."""
        return self.mavlink_connection.transport_counters

    def start(self) -> VehicleLink:
        """Start the service thread (receive + GCS heartbeat); returns self."""
        self.mavlink_connection.start()
        return self

    def close(self) -> None:
        """Stop the service thread and close the transport."""
        self.mavlink_connection.close()

    def __enter__(self) -> VehicleLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- signing ----------------------------------------------------------------------
    def setup_signing(self, config: SigningConfig) -> None:
        """Sign outgoing frames and drop incoming ones without a valid signature."""
        self.mavlink_connection.setup_signing(config)

    def disable_signing(self) -> None:
        """Stop signing and accept unsigned frames again."""
        self.mavlink_connection.disable_signing()

    @property
    def signing_counters(self) -> dict[str, int]:
        """pymavlink's signing counters: good, bad, accepted-unsigned, rejected."""
        return self.mavlink_connection.signing_counters

    # -- messages and telemetry ------------------------------------------------------------
    def send_message(self, msg: Any) -> None:
        """Pack (sequence, signature) and write ``msg``; UDP writes never block."""
        self.mavlink_connection.send_message(msg)

    def send_heartbeat(self) -> None:
        """Send one GCS HEARTBEAT (the service thread does this at the configured rate)."""
        self.send_message(self.mavlink_connection.heartbeat_message())
        self.mavlink_connection.stats.heartbeats_sent += 1

    def add_listener(self, listener: MessageListener) -> None:
        """Call ``listener(msg)`` from the receive thread for every message from the vehicle."""
        self.mavlink_connection.add_listener(listener)

    def remove_listener(self, listener: MessageListener) -> None:
        """Undo :meth:`add_listener`."""
        self.mavlink_connection.remove_listener(listener)

    def telemetry(self) -> TelemetrySnapshot:
        """Latest telemetry with ages measured now."""
        return self.telemetry_service.snapshot()

    def wait_heartbeat(self, timeout_s: float = 5.0) -> HeartbeatStatus:
        """Start, then block until a vehicle HEARTBEAT arrives; HeartbeatTimeout after ``timeout_s`` [clock s]."""
        self.start()
        return self.telemetry_service.wait_heartbeat(timeout_s)

    @property
    def autopilot(self) -> Autopilot:
        """The autopilot seen in HEARTBEAT (LinkError before the first one)."""
        return self.profile.autopilot

    @property
    def profile(self) -> AutopilotProfile:
        """The vehicle's firmware profile, from its HEARTBEAT (LinkError before the first one)."""
        status = self.telemetry().status
        if status is None:
            raise LinkError(f"{self.name}: autopilot unknown, no HEARTBEAT yet (call wait_heartbeat)")
        return profile_for(status.value.autopilot)

    def request_message_interval(self, message_id: int, rate_hz: float) -> CommandResult:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0 sets it, 0 disables, < 0 restores the default."""
        return self.telemetry_service.request_message_interval(message_id, rate_hz)

    def request_message(self, message_id: int) -> CommandResult:
        """MAV_CMD_REQUEST_MESSAGE: ask for one message now (e.g. HOME_POSITION 242)."""
        return self.telemetry_service.request_message(message_id)

    # -- commands and actions -------------------------------------------------------------
    def command_long(self, command: int, params: Sequence[float] = (), *,
                     policy: CommandPolicy | None = None) -> CommandResult:
        """Send COMMAND_LONG ``command`` with up to 7 params and wait for its ack (see :class:`CommandSender`)."""
        return self.commands.command_long(command, params, policy=policy)

    def arm(self, *, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1."""
        return self.action.arm(force=force)

    def disarm(self, *, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 0 (force: even in the air)."""
        return self.action.disarm(force=force)

    def set_mode(self, mode: FlightMode) -> CommandResult:
        """MAV_CMD_DO_SET_MODE per the firmware's profile (UnsupportedModeError if it has no such mode)."""
        return self.action.set_mode(mode)

    def wait_for_mode(self, mode: FlightMode, timeout_s: float = 3.0) -> bool:
        """Wait until HEARTBEAT reports ``mode`` (the ack only says the vehicle agreed to switch)."""
        return self.action.wait_for_mode(mode, timeout_s)

    def wait_for_armed(self, armed: bool = True, timeout_s: float = 3.0) -> bool:
        """Wait until HEARTBEAT reports the armed flag equal to ``armed``."""
        return self.action.wait_status(lambda st: st.armed == armed, timeout_s)

    def takeoff(self, altitude_m: float) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home (see :meth:`ActionService.takeoff`)."""
        return self.action.takeoff(altitude_m)

    def land(self) -> CommandResult:
        """MAV_CMD_NAV_LAND here."""
        return self.action.land()

    def return_to_launch(self) -> CommandResult:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        return self.action.return_to_launch()

    def read_param(self, name: str, timeout_s: float = 3.0, attempts: int = 3) -> float | None:
        """PARAM_REQUEST_READ ``name`` -> its value, or None if the vehicle never answers (see :class:`ParamService`)."""
        return self.params.read(name, timeout_s, attempts)

    def mission_client(self, **options: Any) -> tuple[MissionClient, LinkTransport]:
        """A mission-protocol client on this link, and its transport (close it, or use it as a context manager).

        ``options`` are :class:`MissionClient`'s (``item_timeout_s``, ...); it runs on this link's clock.
        """
        transport = LinkTransport(self)
        client = MissionClient(transport, self.target_system or 0, self.target_component, clock=self.clock, **options)
        return client, transport


__all__ = [
    "CommandError",
    "CommandPolicy",
    "CommandResult",
    "CommandStatus",
    "Dialect",
    "FlightMode",
    "HeartbeatTimeout",
    "LinkClosedError",
    "LinkError",
    "LinkStats",
    "UnsupportedModeError",
    "VehicleLink",
]
