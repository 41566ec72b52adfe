"""A tiny fake autopilot on loopback UDP for link tests (pymavlink, MAVLink 2).

It heartbeats fast, answers COMMAND_LONG according to a per-command script,
and records everything it receives. Not the simulator (that is
``mavlink_bridge.sim``); just enough protocol to test the GCS link.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

# A command script entry: given (attempt confirmation number), return a list of
# MAV_RESULT values to send as acks (empty = drop, no ack).
Script = Callable[[int], list[int]]


def accept(_confirmation: int) -> list[int]:
    return [mavlink2.MAV_RESULT_ACCEPTED]


class FakeVehicle:
    """A fake vehicle bound to an ephemeral loopback port.

    Args:
        autopilot: HEARTBEAT.autopilot (12 PX4, 3 ArduPilot).
        system_id: our system id.
        gcs_address: where to send (for a GCS ``udpin`` link); None = reply
            to whoever sent to us last (for a GCS ``udpout`` link).
        custom_mode: initial HEARTBEAT custom_mode.
        signing_key: sign outgoing frames with this key.
    """

    def __init__(
        self,
        *,
        autopilot: int = mavlink2.MAV_AUTOPILOT_PX4,
        system_id: int = 1,
        gcs_address: tuple[str, int] | None = None,
        custom_mode: int = 0,
        heartbeat_period_s: float = 0.05,
        signing_key: bytes | None = None,
        link_id: int = 0,
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.address = self.sock.getsockname()
        self.autopilot = autopilot
        self.custom_mode = custom_mode
        self.base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self.gcs_address = gcs_address
        self.heartbeat_period_s = heartbeat_period_s
        self.mav = mavlink2.MAVLink(self, srcSystem=system_id, srcComponent=1)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            # ...and drop incoming frames that are not signed with the same key.
            self.parser.signing.secret_key = signing_key
            self.parser.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
            self.parser.signing.timestamp = self.mav.signing.timestamp
        self.scripts: dict[int, Script] = {}
        self.received: list[Any] = []
        self.rejected = 0
        self.commands: list[Any] = []
        self.extra_periodic: list[Callable[[], Any]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    # pymavlink packer hook
    def write(self, buf: bytes) -> None:
        if self.gcs_address is not None:
            self.sock.sendto(buf, self.gcs_address)

    def send(self, msg: Any) -> None:
        with self._lock:
            self.mav.send(msg)

    def start(self) -> FakeVehicle:
        if not self._thread.is_alive() and not self._stop.is_set():
            self._thread.start()
        return self

    def stop(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def __enter__(self) -> FakeVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def heartbeat(self) -> Any:
        return self.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_QUADROTOR, self.autopilot, self.base_mode, self.custom_mode, mavlink2.MAV_STATE_STANDBY
        )

    def _run(self) -> None:
        next_hb = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb and self.gcs_address is not None:
                self.send(self.heartbeat())
                for make in self.extra_periodic:
                    self.send(make())
                next_hb += self.heartbeat_period_s
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                continue
            except OSError:
                return
            if self.gcs_address is None:
                self.gcs_address = addr
            try:
                msgs = self.parser.parse_buffer(data) or []
            except mavlink2.MAVError:
                self.rejected += 1
                continue
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    self.rejected += 1
                else:
                    self._on(msg)

    def _on(self, msg: Any) -> None:
        self.received.append(msg)
        if msg.get_type() != "COMMAND_LONG":
            return
        self.commands.append(msg)
        script = self.scripts.get(msg.command, accept)
        for result in script(msg.confirmation):
            if msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and result == mavlink2.MAV_RESULT_ACCEPTED:
                armed = msg.param1 == 1.0
                flag = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
                self.base_mode = (self.base_mode | flag) if armed else (self.base_mode & ~flag)
            if msg.command == mavlink2.MAV_CMD_DO_SET_MODE and result == mavlink2.MAV_RESULT_ACCEPTED:
                if self.autopilot == mavlink2.MAV_AUTOPILOT_PX4:
                    self.custom_mode = (int(msg.param2) << 16) | (int(msg.param3) << 24)
                else:
                    self.custom_mode = int(msg.param2)
            self.send(
                self.mav.command_ack_encode(
                    msg.command, result, 50 if result == mavlink2.MAV_RESULT_IN_PROGRESS else 0, 0,
                    msg.get_srcSystem(), msg.get_srcComponent(),
                )
            )
