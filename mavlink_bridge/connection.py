"""The transport half of a vehicle link: one MAVLink 2 connection, its heartbeat and receive thread.

:class:`MavlinkConnection` opens any pymavlink connection string, parses and
packs with an explicitly imported dialect (no global dialect, no wire
protocol "auto-switching"), signs when asked, sends our GCS HEARTBEAT at its
rate, locks onto one vehicle's system id and hands every message from that
vehicle to its listeners, in registration order, on its service thread. It
knows nothing of commands, telemetry or firmwares: those are services built
on it (:mod:`mavlink_bridge.commands`, :mod:`mavlink_bridge.telemetry`,
:mod:`mavlink_bridge.action`), put together by
:class:`mavlink_bridge.link.VehicleLink`.

UDP uses our own one-peer transport (:mod:`mavlink_bridge.transport`); TCP
and serial links use pymavlink's ``mavutil``, imported when the first such
link opens (it sets ``MAVLINK_DIALECT``, which is removed again).
"""

from __future__ import annotations

import logging
import math
import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.autopilots import profile_from_heartbeat
from mavlink_bridge.clock import Clock
from mavlink_bridge.dialects import Dialect
from mavlink_bridge.signing import SigningConfig, apply_signing, clear_signing
from mavlink_bridge.transport import UDP_SCHEMES, UdpTransport, open_udp

log = logging.getLogger("mavlink_bridge.link")

MessageListener = Callable[[Any], None]


class LinkError(Exception):
    """A link failed: cannot open, closed, misuse. The message names the connection."""


class LinkClosedError(LinkError, ConnectionError):
    """The link was closed; also an OSError, so senders that handle socket errors handle this."""


class HeartbeatTimeout(LinkError):
    """No vehicle HEARTBEAT arrived within the timeout."""

    def __init__(self, connection: str, timeout_s: float) -> None:
        super().__init__(
            f"{connection}: no vehicle HEARTBEAT within {timeout_s:g} s "
            "(is the vehicle sending to this address, and the signing key right?)"
        )
        self.connection = connection
        self.timeout_s = timeout_s


@dataclass
class LinkStats:
    """Counters of one link (updated by its service thread)."""

    received: int = 0
    bad_data: int = 0
    bad_signature: int = 0
    other_system: int = 0
    heartbeats_sent: int = 0
    sent: int = 0


def _open_transport(connection: str, source_system: int, source_component: int, baud: int) -> Any:
    if connection.startswith(UDP_SCHEMES):
        # Our own UDP transport: one peer address, never whoever sent the last datagram.
        try:
            return open_udp(connection)
        except (OSError, ValueError) as exc:
            raise LinkError(str(exc)) from None
    # mavutil selects a global dialect and sets MAVLINK_DIALECT when first
    # imported; import it only here and leave the environment as we found it.
    had_env = "MAVLINK_DIALECT" in os.environ
    from pymavlink import mavutil

    if not had_env:
        os.environ.pop("MAVLINK_DIALECT", None)
    try:
        return mavutil.mavlink_connection(
            connection,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            autoreconnect=connection.startswith("tcp:"),
        )
    except (OSError, ValueError) as exc:
        raise LinkError(f"{connection}: cannot open: {exc}") from None


def is_autopilot_heartbeat(msg: Any, component: int) -> bool:
    """Whether ``msg`` is a HEARTBEAT of a known autopilot firmware from ``component``."""
    return bool(msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == component
                and profile_from_heartbeat(msg.autopilot) is not None)


class MavlinkConnection:
    """One MAVLink 2 connection to one vehicle (see the module docstring).

    Args:
        connection: pymavlink connection string (udpin:, udpout:, tcp:, serial path).
        clock: time base for the heartbeat deadline (must advance on its own).
        source_system / source_component: our address (a GCS: 255/190).
        target_system: the vehicle's system id; None locks onto the first
            autopilot HEARTBEAT seen from ``target_component``.
        target_component: the autopilot component.
        dialect: the MAVLink dialect to parse and pack with.
        heartbeat_rate_hz: our GCS HEARTBEAT rate (0 disables).
        name: used in messages.
        baud: serial baud rate.
        poll_interval_s: longest real-time wait of the service thread for
            incoming data before it checks the heartbeat deadline [s].
    """

    def __init__(self, connection: str, *, clock: Clock, source_system: int, source_component: int,
                 target_system: int | None, target_component: int, dialect: Dialect,
                 heartbeat_rate_hz: float, name: str, baud: int, poll_interval_s: float) -> None:
        self.connection = connection
        self.name = name
        self.clock = clock
        self.source_system = source_system
        self.source_component = source_component
        self.target_component = target_component
        self.target_system = target_system
        self.dialect = dialect
        self._mod = dialect.module()
        self._poll_s = poll_interval_s
        self._clock_speed = float(getattr(clock, "speed", 1.0)) or 1.0
        self._hb_period = 1.0 / heartbeat_rate_hz if heartbeat_rate_hz > 0 else math.inf
        self._conn = _open_transport(connection, source_system, source_component, baud)
        mav = self._mod.MAVLink(self._conn, srcSystem=source_system, srcComponent=source_component)
        mav.robust_parsing = True
        self._conn.mav = mav
        self._conn.WIRE_PROTOCOL_VERSION = "2.0"
        self._conn.first_byte = False  # no pymavlink auto-switching of the wire protocol
        if isinstance(self._conn, UdpTransport):
            self._conn.accept_peer = self._is_vehicle_heartbeat
        self.mav = mav
        self._send_lock = threading.Lock()
        self._listeners: list[MessageListener] = []
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self._thread: threading.Thread | None = None
        self.closed = False
        self.stats = LinkStats()

    # -- lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        """Start the service thread (receive + GCS heartbeat)."""
        if self.closed:
            raise LinkError(f"{self.name}: link is closed")
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._service, name=f"mavlink-{self.name}", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop the service thread and close the transport."""
        self._stop.set()
        if self.closed:
            return
        os.write(self._wake_w, b"x")
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
            self._thread = None
        self.closed = True
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)
        try:
            self._conn.close()
        except OSError:
            pass

    # -- signing and counters ------------------------------------------------------------
    def setup_signing(self, config: SigningConfig) -> None:
        """Sign outgoing frames and drop incoming ones without a valid signature."""
        with self._send_lock:
            apply_signing(self.mav, config)

    def disable_signing(self) -> None:
        """Stop signing and accept unsigned frames again."""
        with self._send_lock:
            clear_signing(self.mav)

    @property
    def signing_counters(self) -> dict[str, int]:
        """pymavlink's signing counters: good, bad, accepted-unsigned, rejected."""
        s = self.mav.signing
        return {"good": s.goodsig_count, "bad": s.badsig_count, "unsigned": s.unsigned_count, "rejected": s.reject_count}

    @property
    def transport_counters(self) -> dict[str, int]:
        """UDP transport counters (datagrams, ``foreign``, ``unlocked``, ``unsent``); empty for TCP and serial."""
        return dict(getattr(self._conn, "counters", {}))

    def backlogged(self) -> bool:
        """Whether data waits unread in the transport (the receive thread is behind); never blocks.

        False for transports without a file descriptor to ask."""
        fd = getattr(self._conn, "fd", None)
        if fd is None or self._stop.is_set():
            return False
        try:
            readable, _, _ = select.select([fd], [], [], 0.0)
        except (OSError, ValueError):  # closed meanwhile
            return False
        return bool(readable)

    @property
    def peer_address(self) -> tuple[str, int] | None:
        """The vehicle's (host, port) a UDP link talks to; None before a ``udpin`` link locked on."""
        return getattr(self._conn, "peer", None)

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound (host, port) of a UDP/TCP transport (e.g. after ``udpin:127.0.0.1:0``)."""
        sock = getattr(self._conn, "port", None)
        if sock is None or not hasattr(sock, "getsockname"):
            return None
        try:
            host, port = sock.getsockname()[:2]
        except OSError:
            return None
        return str(host), int(port)

    # -- messages ------------------------------------------------------------------------
    def add_listener(self, listener: MessageListener) -> None:
        """Call ``listener(msg)`` from the receive thread for every message from the vehicle."""
        self._listeners.append(listener)

    def remove_listener(self, listener: MessageListener) -> None:
        """Undo :meth:`add_listener`."""
        self._listeners.remove(listener)

    def send_message(self, msg: Any) -> None:
        """Pack (sequence, signature) and write ``msg``; UDP writes never block."""
        if self.closed:
            raise LinkClosedError(f"{self.name}: link is closed")
        with self._send_lock:
            self.mav.send(msg)
            self.stats.sent += 1

    def heartbeat_message(self) -> Any:
        """Our GCS HEARTBEAT (MAV_TYPE_GCS, no autopilot, active)."""
        return self._mod.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3)

    def dispatch(self, msg: Any) -> None:
        """Process one received message: count, lock onto / filter by system, hand it to the listeners.

        The service thread calls this for every parsed frame (tests hand it forged ones).
        """
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")).lower():
                self.stats.bad_signature += 1
            else:
                self.stats.bad_data += 1
            return
        src = msg.get_srcSystem()
        if self.target_system is None:
            if not is_autopilot_heartbeat(msg, self.target_component):
                self.stats.other_system += 1
                return
            self.target_system = src
            log.info("%s: locked onto system %d", self.name, src)
        if src != self.target_system:
            self.stats.other_system += 1
            return
        self.stats.received += 1
        for listener in tuple(self._listeners):
            try:
                listener(msg)
            except Exception:  # a listener's bug must not kill the link
                log.exception("%s: message listener failed on %s", self.name, mtype)

    def _is_vehicle_heartbeat(self, msg: Any) -> bool:
        """Whether ``msg`` proves its sender is this link's vehicle (locks a ``udpin`` transport's peer)."""
        return is_autopilot_heartbeat(msg, self.target_component) and (
            self.target_system is None or msg.get_srcSystem() == self.target_system)

    # -- service thread ---------------------------------------------------------------
    def _service(self) -> None:
        next_hb = self.clock.now()
        while not self._stop.is_set():
            now = self.clock.now()
            if now >= next_hb:
                try:
                    self.send_message(self.heartbeat_message())
                    self.stats.heartbeats_sent += 1
                except (OSError, LinkError) as exc:
                    log.debug("%s: heartbeat send failed: %s", self.name, exc)
                next_hb += self._hb_period
                if next_hb <= now:  # fell behind (suspended process): resynchronise
                    next_hb = now + self._hb_period
            # Clock seconds to real seconds (MonotonicClock may run faster than real time).
            wait_s = min(self._poll_s, max(0.0, next_hb - now) / self._clock_speed)
            try:
                self._wait_readable(wait_s)
                # Drain what is pending, but never past the heartbeat deadline: a busy
                # link (fast clock, many vehicles) must not starve our GCS heartbeat.
                while not self._stop.is_set() and self.clock.now() < next_hb:
                    msg = self._conn.recv_msg()
                    if msg is None:
                        break
                    self.dispatch(msg)
            except (OSError, ValueError) as exc:
                if self._stop.is_set():
                    return
                log.warning("%s: receive failed: %s", self.name, exc)
                time.sleep(self._poll_s)

    def _wait_readable(self, timeout_s: float) -> None:
        # Wait on the transport and on our wake-up pipe, so close() interrupts at once
        # and an idle link costs one wake-up per heartbeat, not one per poll.
        fd = getattr(self._conn, "fd", None)
        if fd is None:
            self._conn.select(timeout_s)
            return
        select.select([fd, self._wake_r], [], [], timeout_s)
