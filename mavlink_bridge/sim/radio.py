"""A simulated vehicle's MAVLink endpoint: its UDP socket, framing, signing, peers and link faults.

Incoming datagrams go through the link faults (loss, latency, blackout),
then a parser per sender (garbage is dropped and counted, a datagram ending
in a partial frame resets that sender's parser). Whoever sent a valid (and,
with signing, validly signed) message gets telemetry for
:data:`PEER_TIMEOUT_S`, at most :data:`MAX_PEERS` at once; the fixed remotes
(14540+i, 14550) always do. Outgoing frames are packed with the vehicle's
ids (and signed) and go through the outgoing faults.
"""

from __future__ import annotations

import heapq
import socket
from typing import Any, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.signing import SigningConfig, apply_signing
from mavlink_bridge.sim.faults import FaultState

# pymavlink messages carry their fields as dynamic attributes.
Message: TypeAlias = Any
Address = tuple[str, int]

_MAX_DATAGRAM = 65535

PEER_TIMEOUT_S = 5.0
"""A sender is sent telemetry for this long [s] after its last valid message (then forgotten)."""
MAX_PEERS = 8
"""At most this many senders get telemetry at once; the one heard longest ago makes room."""
_EXPIRE_EVERY_S = 0.5


class _Outbox:
    """File-like sink for pymavlink's ``send``: collects packed frames."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


class Radio:
    """The vehicle's side of the link.

    Args:
        sock: a bound, non-blocking UDP socket of its own.
        remotes: where telemetry goes regardless of traffic.
        faults: the vehicle's link faults.
        counters: the vehicle's traffic counters (updated here).
        system_id, component_id: the ids frames are packed with.
        signing: sign every frame and drop incoming frames without a valid signature.
    """

    def __init__(
        self, sock: socket.socket, remotes: list[Address], faults: FaultState, counters: dict[str, int],
        system_id: int, component_id: int, signing: SigningConfig | None = None,
    ) -> None:
        self.sock = sock
        self.remotes = list(remotes)
        self.faults = faults
        self.counters = counters
        self.signing = signing
        self._ids = (system_id, component_id)
        self.peers: dict[Address, float] = {}
        """Senders of valid messages and when they were last heard [clock s]; telemetry goes to them too."""
        self._dests: list[Address] = list(self.remotes)
        self._expired_at_s = -float("inf")
        self._parsers: dict[Address, mavlink.MAVLink] = {}
        self._in_queue: list[tuple[float, int, bytes, Address]] = []
        self._out_queue: list[tuple[float, int, bytes]] = []
        self._queue_seq = 0
        self.boot()

    def boot(self) -> None:
        """A fresh packer (sequence numbers from 0, signing anew) and no partial frames."""
        self._outbox = _Outbox()
        self.mav = mavlink.MAVLink(self._outbox, srcSystem=self._ids[0], srcComponent=self._ids[1])
        if self.signing is not None:
            apply_signing(self.mav, self.signing)
        self._parsers.clear()

    def drop_queued(self) -> None:
        """Forget packets still delayed by latency (the vehicle went silent)."""
        self._in_queue.clear()
        self._out_queue.clear()

    # ----------------------------------------------------------------- receive
    def receive(self, now_s: float, online: bool) -> list[Message]:
        """Every valid message due now: reads the socket, applies incoming faults and latency."""
        while True:
            try:
                data, addr = self.sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self.counters["datagrams_in"] += 1
            if not online or self.faults.drop_incoming(now_s):
                continue
            self._queue_seq += 1
            heapq.heappush(self._in_queue, (now_s + self.faults.latency_s, self._queue_seq, data, addr))
        msgs: list[Message] = []
        while self._in_queue and self._in_queue[0][0] <= now_s:
            _, _, data, addr = heapq.heappop(self._in_queue)
            msgs.extend(self._parse(data, addr, now_s))
        return msgs

    def _new_parser(self) -> mavlink.MAVLink:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        if self.signing is not None:
            apply_signing(parser, self.signing)
        return parser

    def _parse(self, data: bytes, addr: Address, now_s: float) -> list[Message]:
        parser = self._parsers.get(addr)
        if parser is None:
            if len(self._parsers) >= 4 * MAX_PEERS:
                self._parsers.clear()  # garbage from many addresses: forget their partial state
            parser = self._parsers[addr] = self._new_parser()
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - garbage must never take the vehicle down
            self.counters["bad_data"] += 1
            self._parsers[addr] = self._new_parser()
            return []
        if parser.buf_len() > 0:
            # A datagram carries whole frames; leftovers are a truncated frame.
            self.counters["truncated"] += 1
            self._parsers[addr] = self._new_parser()
        valid = []
        for msg in msgs:
            if isinstance(msg, mavlink.MAVLink_bad_data):
                reason = str(getattr(msg, "reason", "")).lower()
                key = "bad_signature" if "signature" in reason else "bad_crc" if "crc" in reason else "bad_data"
                self.counters[key] += 1
                continue
            self.counters["messages_in"] += 1
            self._heard(addr, now_s)
            valid.append(msg)
        return valid

    def _heard(self, addr: Address, now_s: float) -> None:
        """``addr`` sent a valid message: it gets telemetry for the next :data:`PEER_TIMEOUT_S`."""
        if addr in self.remotes:
            return
        if addr not in self.peers:
            if len(self.peers) >= MAX_PEERS:
                oldest = min(self.peers, key=self.peers.__getitem__)
                del self.peers[oldest]
                self.counters["peers_expired"] += 1
            self.peers[addr] = now_s
            self._dests = [*self.remotes, *self.peers]
        else:
            self.peers[addr] = now_s

    def expire_peers(self, now_s: float) -> None:
        """Forget senders silent for more than :data:`PEER_TIMEOUT_S` (checked every 0.5 s)."""
        if not self.peers or now_s - self._expired_at_s < _EXPIRE_EVERY_S:
            return
        self._expired_at_s = now_s
        stale = [a for a, t in self.peers.items() if now_s - t > PEER_TIMEOUT_S]
        for addr in stale:
            del self.peers[addr]
            self._parsers.pop(addr, None)
            self.counters["peers_expired"] += 1
        if stale:
            self._dests = [*self.remotes, *self.peers]

    # ----------------------------------------------------------------- send
    def send(self, msg: Message, now_s: float) -> None:
        """Pack ``msg`` with our ids and send it (through outgoing faults) to every destination."""
        self.mav.send(msg)
        frames = self._outbox.frames
        self._outbox.frames = []
        for frame in frames:
            self.counters["messages_out"] += 1
            if self.faults.drop_outgoing(now_s):
                continue
            if self.faults.latency_s > 0:
                self._queue_seq += 1
                heapq.heappush(self._out_queue, (now_s + self.faults.latency_s, self._queue_seq, frame))
            else:
                self._sendto_all(frame)

    def _sendto_all(self, frame: bytes) -> None:
        for addr in self._dests:
            try:
                self.sock.sendto(frame, addr)
            except OSError:
                pass  # nobody listening there (ICMP refused) or buffer full: UDP loses it

    def flush(self, now_s: float) -> None:
        """Send delayed packets whose time has come."""
        while self._out_queue and self._out_queue[0][0] <= now_s:
            _, _, frame = heapq.heappop(self._out_queue)
            self._sendto_all(frame)
