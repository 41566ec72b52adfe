"""A UDP transport for one vehicle: it hears and talks to that vehicle's address only.

pymavlink's ``udpin:`` replies to whoever sent the last datagram, and both
``udpin:`` and ``udpout:`` hand every sender's frames to the parser: one
datagram from anyone on the host (or the network, for ``0.0.0.0``) becomes
telemetry and redirects our commands. :class:`UdpTransport` keeps one peer:

* ``udpout:HOST:PORT`` - the peer is HOST:PORT from the start; datagrams
  from any other address are dropped unread.
* ``udpin:HOST:PORT`` (and pymavlink's alias ``udp:``) - binds HOST:PORT and
  locks onto the address of the first datagram that carries a frame the
  link accepts as its vehicle (``accept_peer``, e.g. an autopilot HEARTBEAT of
  the configured system id, validly signed when signing is on). Until then
  nothing is sent and nothing else is delivered; afterwards every other
  address is dropped unread. The lock holds for the transport's life: a
  vehicle whose address changes needs a new link.

Dropped datagrams are counted in :attr:`UdpTransport.counters`; before the
lock, frames that fail to parse (bad CRC, bad signature) are still passed on
as BAD_DATA so the link can say why no vehicle was heard. The object
offers the part of the pymavlink ``mavfile`` interface that
:class:`~mavlink_bridge.link.VehicleLink` uses: ``mav``, ``write``,
``recv_msg``, ``fd``, ``select``, ``port`` (the socket) and ``close``.
"""

from __future__ import annotations

import select
import socket
from collections import deque
from collections.abc import Callable
from typing import Any

Address = tuple[str, int]

_MAX_DATAGRAM = 65535

UDP_SCHEMES = ("udpin:", "udpout:", "udp:")
"""Connection-string prefixes :func:`open_udp` handles (``udpbcast:`` stays with pymavlink)."""


class TransportError(ValueError):
    """The connection string is not a usable UDP address; the message names it."""


def _host_port(connection: str, rest: str) -> Address:
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise TransportError(f"{connection}: expected HOST:PORT after the scheme")
    try:
        number = int(port)
    except ValueError:
        raise TransportError(f"{connection}: port {port!r} is not a number") from None
    if not 0 <= number <= 65535:
        raise TransportError(f"{connection}: port {number} is not in 0..65535")
    return host, number


class UdpTransport:
    """One vehicle's UDP endpoint (see the module docstring).

    Args:
        connection: ``udpin:HOST:PORT``, ``udp:HOST:PORT`` or ``udpout:HOST:PORT``.
        accept_peer: for ``udpin``, whether a parsed message proves its sender is
            the vehicle (the first such sender becomes the peer); default: any
            HEARTBEAT.
    """

    def __init__(self, connection: str, accept_peer: Callable[[Any], bool] | None = None) -> None:
        self.connection = connection
        scheme, _, rest = connection.partition(":")
        address = _host_port(connection, rest)
        self.accept_peer: Callable[[Any], bool] = accept_peer or (lambda m: m.get_type() == "HEARTBEAT")
        self.mav: Any = None
        """The pymavlink ``MAVLink`` object that packs into :meth:`write` and parses the peer's frames."""
        self.counters = {"datagrams": 0, "foreign": 0, "unlocked": 0, "unsent": 0}
        self.port = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if scheme == "udpout":
                self.peer: Address | None = (socket.gethostbyname(address[0]), address[1])
                # Loopback peers are answered from a loopback-only port: nobody off the host can reach it.
                self.port.bind(("127.0.0.1" if self.peer[0].startswith("127.") else "0.0.0.0", 0))
            else:
                self.peer = None
                self.port.bind(address)
        except OSError as exc:
            self.port.close()
            raise TransportError(f"{connection}: cannot open: {exc.strerror or exc}") from None
        self.port.setblocking(False)
        self.fd = self.port.fileno()
        self._ready: deque[Any] = deque()
        self.mav_header_len = 8  # pymavlink's initial expected_length (HEADER_LEN_V1 + 2)

    # -- sending ------------------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Send one packed frame to the peer (dropped, counted, while no peer is locked)."""
        if self.peer is None:
            self.counters["unsent"] += 1
            return
        try:
            self.port.sendto(data, self.peer)
        except OSError:
            pass  # nobody listening (ICMP refused) or buffer full: UDP loses it

    # -- receiving ----------------------------------------------------------------
    def select(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s] for a datagram."""
        readable, _, _ = select.select([self.fd], [], [], timeout_s)
        return bool(readable)

    def recv_msg(self) -> Any:
        """The next message from the peer (BAD_DATA included), or None when nothing is pending."""
        while not self._ready:
            try:
                data, addr = self.port.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return None
            except ConnectionRefusedError:
                continue  # ICMP for an earlier send: not data
            self.counters["datagrams"] += 1
            if self.peer is not None and addr != self.peer:
                self.counters["foreign"] += 1
                continue
            msgs = self._parse(data)
            if self.peer is None:
                if any(m.get_type() != "BAD_DATA" and self.accept_peer(m) for m in msgs):
                    self.peer = addr
                else:
                    self.counters["unlocked"] += 1
                    # Only the parse failures go on (the link counts bad signatures: "is the key right?").
                    msgs = [m for m in msgs if m.get_type() == "BAD_DATA"]
            self._ready.extend(msgs)
        return self._ready.popleft()

    def _parse(self, data: bytes) -> list[Any]:
        """Every frame of one datagram; a partial frame left over is discarded, not kept for the next one."""
        try:
            msgs = list(self.mav.parse_buffer(data) or [])
        except Exception:  # noqa: BLE001 - a malformed datagram is garbage, never a crash
            msgs = []
        if self.mav.buf_len() > 0:
            # A datagram carries whole frames: leftovers (truncated or foreign garbage) must not
            # swallow the start of the next datagram. pymavlink has no public reset for this.
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            self.mav.expected_length = self.mav_header_len
            self.mav.have_prefix_error = False
        return msgs

    def close(self) -> None:
        """Close the socket."""
        self.port.close()


def open_udp(connection: str, accept_peer: Callable[[Any], bool] | None = None) -> UdpTransport:
    """A :class:`UdpTransport` for a ``udpin:``/``udp:``/``udpout:`` connection string."""
    if not connection.startswith(UDP_SCHEMES):
        raise TransportError(f"{connection}: not a UDP connection string ({', '.join(UDP_SCHEMES)})")
    return UdpTransport(connection, accept_peer)
