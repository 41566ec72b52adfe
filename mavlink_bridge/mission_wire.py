"""One mission item exactly as the mission protocol carries it.

Shared by both ends of the protocol we implement: the ground station's
client (:mod:`mavlink_bridge.mission_client`) and the simulator's vehicle
side (:mod:`mavlink_bridge.sim.mission`), so that both encode and decode a
MISSION_ITEM_INT / legacy MISSION_ITEM the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.mission_items import MissionItem

MISSION_TYPE_MISSION = mavlink2.MAV_MISSION_TYPE_MISSION
#: The integer-coordinate global frames and their float counterparts (legacy MISSION_ITEM).
INT_TO_FLOAT_FRAME = {
    mavlink2.MAV_FRAME_GLOBAL_INT: mavlink2.MAV_FRAME_GLOBAL,
    mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT,
}
FLOAT_TO_INT_FRAME = {v: k for k, v in INT_TO_FLOAT_FRAME.items()}
GLOBAL_INT_FRAMES = frozenset(INT_TO_FLOAT_FRAME)
GLOBAL_FLOAT_FRAMES = frozenset(FLOAT_TO_INT_FRAME)


@dataclass(frozen=True)
class WireItem:
    """A MISSION_ITEM_INT's fields.

    ``x``/``y`` are latitude/longitude [deg * 1e7] in global frames (local
    metres * 1e4 in local frames), ``z`` the altitude [m] in ``frame``.
    """

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float

    @classmethod
    def from_item(cls, seq: int, item: MissionItem, current: bool = False) -> WireItem:
        """Encode a planned item: lat/lon [deg] -> int32 * 1e7, params and z -> float32."""
        f32 = np.float32
        return cls(seq, int(item.frame), int(item.command), int(current), int(item.autocontinue),
                   float(f32(item.param1)), float(f32(item.param2)), float(f32(item.param3)),
                   float(f32(item.param4)), int(round(item.lat_deg * 1e7)),
                   int(round(item.lon_deg * 1e7)), float(f32(item.alt_m)))

    def to_item(self) -> MissionItem:
        """Decode back to degrees (global frames); local frames keep their scaled x/y."""
        scale = self.coordinate_scale
        return MissionItem(self.command, self.frame, self.param1, self.param2, self.param3,
                           self.param4, self.x * scale, self.y * scale, self.z, bool(self.autocontinue))

    @classmethod
    def from_message(cls, msg: Any) -> WireItem:
        """From MISSION_ITEM_INT, or legacy MISSION_ITEM (float degrees, float frames)."""
        if msg.get_type() == "MISSION_ITEM":
            frame = int(msg.frame)
            scale = 1e7 if frame in GLOBAL_FLOAT_FRAMES else 1e4
            return cls(int(msg.seq), FLOAT_TO_INT_FRAME.get(frame, frame), int(msg.command),
                       int(msg.current), int(msg.autocontinue), float(msg.param1), float(msg.param2),
                       float(msg.param3), float(msg.param4), int(round(msg.x * scale)),
                       int(round(msg.y * scale)), float(msg.z))
        return cls(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current),
                   int(msg.autocontinue), float(msg.param1), float(msg.param2), float(msg.param3),
                   float(msg.param4), int(msg.x), int(msg.y), float(msg.z))

    @property
    def coordinate_scale(self) -> float:
        """Wire units to degrees (global frames) or metres (local frames)."""
        return 1e-7 if self.frame in GLOBAL_INT_FRAMES | GLOBAL_FLOAT_FRAMES else 1e-4

    def to_int_message(self, target_system: int, target_component: int) -> Any:
        """As MISSION_ITEM_INT addressed to ``target_system``."""
        return mavlink2.MAVLink_mission_item_int_message(
            target_system, target_component, self.seq, self.frame, self.command, self.current,
            self.autocontinue, self.param1, self.param2, self.param3, self.param4, self.x, self.y,
            self.z, MISSION_TYPE_MISSION,
        )

    def to_legacy_message(self, target_system: int, target_component: int) -> Any:
        """As legacy MISSION_ITEM (float coordinates, float frame) for MISSION_REQUEST."""
        scale = self.coordinate_scale
        return mavlink2.MAVLink_mission_item_message(
            target_system, target_component, self.seq, INT_TO_FLOAT_FRAME.get(self.frame, self.frame),
            self.command, self.current, self.autocontinue, self.param1, self.param2, self.param3,
            self.param4, self.x * scale, self.y * scale, self.z, MISSION_TYPE_MISSION,
        )
