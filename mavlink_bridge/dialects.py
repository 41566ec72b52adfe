"""Which generated MAVLink 2 message set (pymavlink "dialect") a link parses and packs.

Imported explicitly, never selected globally (pymavlink's ``mavutil`` does
that on import; see :mod:`mavlink_bridge.link`). Not to be confused with an
autopilot's mission conventions, which are facts of its firmware
(:class:`mavlink_bridge.autopilots.MissionConventions`).
"""

from __future__ import annotations

import enum
import importlib
from types import ModuleType


class Dialect(enum.Enum):
    """Which generated MAVLink 2 dialect module parses and packs."""

    COMMON = "common"
    ARDUPILOTMEGA = "ardupilotmega"

    def module(self) -> ModuleType:
        """The ``pymavlink.dialects.v20`` module of this dialect."""
        return importlib.import_module(f"pymavlink.dialects.v20.{self.value}")
