"""Vehicle-side parameter protocol: PARAM_REQUEST_LIST / _READ / PARAM_SET -> PARAM_VALUE.

Integer parameters travel in the float ``param_value`` field. PX4 copies the
int32 bytes into the float (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``);
ArduPilot converts the number (``..._PARAM_ENCODE_C_CAST``). Both are
implemented because MAVSDK decodes according to the autopilot it sees.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.autopilots import ParamEncoding

_NAME_LEN = 16


@dataclass(frozen=True)
class ParamSpec:
    """A parameter with its default and valid range.

    Attributes:
        name: at most 16 characters (MAVLink's ``param_id``).
        default: the value after boot.
        is_int: an INT32 parameter (else REAL32).
        lo, hi: accepted range; a PARAM_SET outside it is refused.
    """

    name: str
    default: float
    is_int: bool = False
    lo: float = -math.inf
    hi: float = math.inf

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= _NAME_LEN:
            raise ValueError(f"parameter name {self.name!r} must have 1-16 characters")
        if not self.lo <= self.default <= self.hi:
            raise ValueError(f"parameter {self.name}: default {self.default} outside [{self.lo}, {self.hi}]")

    @property
    def mav_type(self) -> int:
        """The MAV_PARAM_TYPE on the wire."""
        return mavlink.MAV_PARAM_TYPE_INT32 if self.is_int else mavlink.MAV_PARAM_TYPE_REAL32


def _decode_id(param_id: str | bytes) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return param_id.split("\x00", 1)[0]


class ParamStore:
    """The parameters of one vehicle and the messages that serve them.

    Thread-compatibility: called only from the simulator thread; use
    :meth:`get`/:meth:`set` from elsewhere only while holding the fleet lock.
    """

    def __init__(self, specs: Iterable[ParamSpec], encoding: ParamEncoding) -> None:
        self._specs = {s.name: s for s in specs}
        self._order = list(self._specs)
        self._values = {s.name: float(s.default) for s in self._specs.values()}
        self.encoding = encoding
        self.version = 0
        """Incremented by every successful set, so readers can cache derived values."""

    def names(self) -> list[str]:
        """Parameter names in index order."""
        return list(self._order)

    def get(self, name: str) -> float:
        """Current value of ``name`` (KeyError naming it otherwise)."""
        try:
            return self._values[name]
        except KeyError:
            raise KeyError(f"no parameter {name!r}") from None

    def set(self, name: str, value: float) -> bool:
        """Set ``name``; False (and unchanged) if out of range or not finite."""
        spec = self._specs.get(name)
        if spec is None:
            raise KeyError(f"no parameter {name!r}")
        if not math.isfinite(value) or not spec.lo <= value <= spec.hi:
            return False
        self._values[name] = float(round(value)) if spec.is_int else float(value)
        self.version += 1
        return True

    def _wire_value(self, spec: ParamSpec) -> float:
        value = self._values[spec.name]
        if spec.is_int and self.encoding is ParamEncoding.BYTEWISE:
            return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
        return value

    def _from_wire(self, spec: ParamSpec, wire: float, wire_type: int) -> float:
        if spec.is_int and self.encoding is ParamEncoding.BYTEWISE and wire_type in (
            mavlink.MAV_PARAM_TYPE_INT32,
            mavlink.MAV_PARAM_TYPE_UINT32,
            mavlink.MAV_PARAM_TYPE_INT16,
            mavlink.MAV_PARAM_TYPE_UINT16,
            mavlink.MAV_PARAM_TYPE_INT8,
            mavlink.MAV_PARAM_TYPE_UINT8,
        ):
            return float(struct.unpack("<i", struct.pack("<f", wire))[0])
        return float(wire)

    def value_message(self, name: str) -> mavlink.MAVLink_param_value_message:
        """PARAM_VALUE for ``name``."""
        spec = self._specs[name]
        return mavlink.MAVLink_param_value_message(
            spec.name.encode("ascii"), self._wire_value(spec), spec.mav_type, len(self._order), self._order.index(name)
        )

    def handle(self, msg: mavlink.MAVLink_message) -> list[mavlink.MAVLink_message]:
        """Answer one PARAM_* message; unknown names get no answer (as PX4 does)."""
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            return [self.value_message(n) for n in self._order]
        if kind == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                if msg.param_index < len(self._order):
                    return [self.value_message(self._order[msg.param_index])]
                return []
            name = _decode_id(msg.param_id)
            return [self.value_message(name)] if name in self._specs else []
        if kind == "PARAM_SET":
            name = _decode_id(msg.param_id)
            spec = self._specs.get(name)
            if spec is None:
                return []
            self.set(name, self._from_wire(spec, msg.param_value, msg.param_type))
            # The echo carries the value in force, so a refused set is visible.
            return [self.value_message(name)]
        return []
