"""Vehicle side of the MAVLink mission protocol (mission type MISSION only).

Upload: MISSION_COUNT -> we request each item with MISSION_REQUEST_INT (or
legacy MISSION_REQUEST if the client spoke legacy) -> MISSION_ITEM_INT ->
MISSION_ACK(ACCEPTED). Items are taken strictly in order; an out-of-sequence
item is dropped and the expected one re-requested. A request unanswered for
``item_timeout_s`` is repeated up to ``max_retries`` times, after which the
upload is cancelled and the previous mission kept (uploads are atomic, as in
PX4). Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then one item per
request. MISSION_CLEAR_ALL clears; MISSION_SET_CURRENT moves the current item.

The firmware's conventions come from its profile
(:class:`~mavlink_bridge.autopilots.MissionConventions`; ArduCopter 4.7 SITL
measured): with ``legacy_mission_request`` it asks for every item with the
legacy MISSION_REQUEST whatever the client speaks, and accepts
MISSION_ITEM_INT (or MISSION_ITEM) in reply; altitudes are stored at
``altitude_resolution_m`` (ArduPilot: ``Location.alt`` is an int32 [cm]); an
``ignored_params`` entry comes back as the firmware's own value (NAV_LAND
param4: 1). Uploads are atomic on both (ArduPilot's are not: see
docs/simulator.md).

One transfer partner at a time (PX4 ``mavlink_mission.cpp``: "IGN MISSION_COUNT:
Busy"): while a (system, component) uploads, mission messages from anyone
else are ignored (counted ``other_partner``) until the upload ends, is
cancelled, or times out.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.autopilots import MissionConventions
from mavlink_bridge.mission_wire import WireItem as MissionItem

# pymavlink messages carry their fields as dynamic attributes.
Message: TypeAlias = Any

IGNORED_PARAM_VALUE = 1.0
"""What a firmware returns for an item parameter it does not store (ArduCopter 4.7 SITL, NAV_LAND param4)."""


@dataclass
class _Upload:
    count: int
    items: list[MissionItem]
    peer: tuple[int, int]
    legacy: bool
    last_request_s: float
    retries: int = 0


class MissionServer:
    """The stored mission of one vehicle and its transfer state machine.

    Args:
        item_timeout_s: how long to wait for a requested item before asking again [s].
        max_retries: re-requests of one item before the upload is cancelled.
        on_change: called after the stored mission was replaced or cleared.
        conventions: the firmware's requests and storage (see the module docstring).
    """

    def __init__(
        self,
        conventions: MissionConventions,
        item_timeout_s: float = 0.25,
        max_retries: int = 5,
        on_change: Callable[[], None] | None = None,
    ) -> None:
        self.conventions = conventions
        self.items: tuple[MissionItem, ...] = ()
        self.current_seq = 0
        self.item_timeout_s = item_timeout_s
        self.max_retries = max_retries
        self.on_change = on_change
        self._upload: _Upload | None = None
        self.counters = {"uploads": 0, "downloads": 0, "cancelled": 0, "out_of_sequence": 0, "other_partner": 0}

    @property
    def uploading(self) -> bool:
        """Whether an upload is in progress."""
        return self._upload is not None

    def _replace(self, items: tuple[MissionItem, ...]) -> None:
        self.items = items
        self.current_seq = 0
        if self.on_change is not None:
            self.on_change()

    def current_message(self) -> Message:
        """MISSION_CURRENT for the current item."""
        return mavlink.MAVLink_mission_current_message(self.current_seq, len(self.items))

    def _request(self, up: _Upload, seq: int) -> Message:
        if up.legacy:
            return mavlink.MAVLink_mission_request_message(up.peer[0], up.peer[1], seq, mavlink.MAV_MISSION_TYPE_MISSION)
        return mavlink.MAVLink_mission_request_int_message(up.peer[0], up.peer[1], seq, mavlink.MAV_MISSION_TYPE_MISSION)

    @staticmethod
    def _ack(peer: tuple[int, int], result: int, mission_type: int = 0) -> Message:
        return mavlink.MAVLink_mission_ack_message(peer[0], peer[1], result, mission_type)

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        """React to one mission-protocol message; returns the replies."""
        kind = msg.get_type()
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", 0)
        if self._upload is not None and peer != self._upload.peer and kind != "MISSION_ACK":
            self.counters["other_partner"] += 1
            return []
        if kind in ("MISSION_COUNT", "MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL") and mission_type != 0:
            # Geofence and rally points are not simulated.
            if kind == "MISSION_REQUEST_LIST":
                return [mavlink.MAVLink_mission_count_message(peer[0], peer[1], 0, mission_type)]
            return [self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        if kind == "MISSION_COUNT":
            if msg.count == 0:
                self._upload = None
                self._replace(())
                return [self._ack(peer, mavlink.MAV_MISSION_ACCEPTED)]
            legacy = self.conventions.legacy_mission_request
            self._upload = _Upload(int(msg.count), [], peer, legacy=legacy, last_request_s=now_s)
            return [self._request(self._upload, 0)]
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._item(msg, kind == "MISSION_ITEM", now_s) if mission_type == 0 else []
        if kind == "MISSION_REQUEST_LIST":
            self.counters["downloads"] += 1
            return [mavlink.MAVLink_mission_count_message(peer[0], peer[1], len(self.items), 0)]
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if mission_type != 0:
                return []
            if not 0 <= msg.seq < len(self.items):
                return [self._ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)]
            item = replace(self.items[msg.seq], current=int(msg.seq == self.current_seq))
            if kind == "MISSION_REQUEST":
                return [item.to_legacy_message(*peer)]
            return [item.to_int_message(*peer)]
        if kind == "MISSION_CLEAR_ALL":
            self._upload = None
            self._replace(())
            return [self._ack(peer, mavlink.MAV_MISSION_ACCEPTED)]
        if kind == "MISSION_SET_CURRENT":
            if self.set_current(int(msg.seq)):
                return [self.current_message()]
            return [self._ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)]
        return []

    def _item(self, msg: Message, legacy: bool, now_s: float) -> list[Message]:
        """One uploaded item: stored if it is the one asked for (else asked again); the ACK after the last."""
        up = self._upload
        if up is None:
            return []
        up.legacy = self.conventions.legacy_mission_request or legacy
        expected = len(up.items)
        if msg.seq != expected:
            self.counters["out_of_sequence"] += 1
            up.last_request_s = now_s
            return [self._request(up, expected)]
        up.items.append(self._stored(MissionItem.from_message(msg)))
        up.retries = 0
        up.last_request_s = now_s
        if len(up.items) < up.count:
            return [self._request(up, len(up.items))]
        self._upload = None
        self.counters["uploads"] += 1
        self._replace(tuple(up.items))
        return [self._ack(up.peer, mavlink.MAV_MISSION_ACCEPTED)]

    def _stored(self, item: MissionItem) -> MissionItem:
        """The item as the firmware keeps it (ArduPilot: altitude in whole cm, NAV_LAND param4 1)."""
        c = self.conventions
        if c.altitude_resolution_m > 0 and math.isfinite(item.z):
            steps_per_m = round(1.0 / c.altitude_resolution_m)
            item = replace(item, z=round(item.z * steps_per_m) / steps_per_m)
        ignored = {index for command, index in c.ignored_params if command == item.command}
        if not ignored:
            return item
        p = [IGNORED_PARAM_VALUE if i in ignored else v
             for i, v in enumerate((item.param1, item.param2, item.param3, item.param4), start=1)]
        return replace(item, param1=p[0], param2=p[1], param3=p[2], param4=p[3])

    def set_current(self, seq: int) -> bool:
        """Make ``seq`` the current item; False if there is no such item."""
        if not 0 <= seq < len(self.items):
            return False
        self.current_seq = seq
        return True

    def tick(self, now_s: float) -> list[Message]:
        """Repeat an unanswered request, or cancel the upload after too many."""
        up = self._upload
        if up is None or now_s - up.last_request_s < self.item_timeout_s:
            return []
        if up.retries >= self.max_retries:
            self._upload = None
            self.counters["cancelled"] += 1
            return [self._ack(up.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED)]
        up.retries += 1
        up.last_request_s = now_s
        return [self._request(up, len(up.items))]
