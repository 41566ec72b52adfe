"""The parameter service: read one autopilot parameter (PARAM_REQUEST_READ -> PARAM_VALUE)."""

from __future__ import annotations

import queue
import struct
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.autopilots import AutopilotProfile, ParamEncoding
from mavlink_bridge.clock import Clock
from mavlink_bridge.connection import LinkError, MavlinkConnection
from mavlink_bridge.retry import RetryPolicy, exchange, wait_for


class ParamService:
    """Reads parameters of one vehicle.

    Args:
        connection: the link's connection (listeners, addresses, building messages).
        sink: where requests go (the link: ``send_message``).
        clock: the injected clock.
        profile: ``() -> profile or None`` (how integer values are encoded).
    """

    def __init__(self, connection: MavlinkConnection, sink: Any, clock: Clock,
                 profile: Callable[[], AutopilotProfile | None]) -> None:
        self._conn = connection
        self._sink = sink
        self._clock = clock
        self._profile = profile

    def read(self, name: str, timeout_s: float = 3.0, attempts: int = 3) -> float | None:
        """PARAM_REQUEST_READ ``name`` -> its value (float), or None if the vehicle never answers.

        A parameter the firmware does not have gets no PARAM_VALUE at all
        (ArduPilot, PX4), so None also means "no such parameter". Integer
        parameters come back per the profile's encoding (PX4 the int32's bits
        in the float field, ArduPilot a C cast): both are decoded to the number.
        """
        target = self._conn.target_system
        if target is None:
            raise LinkError(f"{self._conn.name}: no target system yet (call wait_heartbeat first)")
        profile = self._profile()
        bytewise = profile is not None and profile.param_encoding is ParamEncoding.BYTEWISE
        got: queue.SimpleQueue[float] = queue.SimpleQueue()

        def on_msg(msg: Any) -> None:
            if msg.get_type() != "PARAM_VALUE":
                return
            pid = msg.param_id.decode("ascii", "replace") if isinstance(msg.param_id, bytes) else str(msg.param_id)
            if pid.rstrip("\x00") == name:
                value = float(msg.param_value)
                if bytewise and int(msg.param_type) != mavlink2.MAV_PARAM_TYPE_REAL32:
                    value = float(struct.unpack("<i", struct.pack("<f", value))[0])
                got.put(value)

        def send(_attempt: int) -> None:
            self._sink.send_message(self._conn.mav.param_request_read_encode(
                target, self._conn.target_component, name.encode("ascii"), -1))

        self._conn.add_listener(on_msg)
        try:
            value, _ = exchange(self._clock, send, lambda until: wait_for(self._clock, got, until),
                                RetryPolicy(timeout_s / attempts, attempts))
            return value
        finally:
            self._conn.remove_listener(on_msg)
