"""Mission files other ground stations open: QGroundControl ``.plan`` and ``QGC WPL 110``.

Building the documents is pure; the export command writes them.

* ``.plan`` (QGroundControl's JSON plan, mission version 2): ``mission.items``
  are ``SimpleItem``s with ``command``, ``frame``, 7 ``params`` (params 1-4,
  latitude [deg], longitude [deg], altitude [m]; NaN as null), ``autoContinue``
  and ``doJumpId``; home is ``plannedHomePosition`` (never an item, for either
  firmware: QGroundControl inserts it itself when uploading to ArduPilot).
  Positions use the float frames (GLOBAL_RELATIVE_ALT = 3), as QGroundControl
  writes them.
* ``QGC WPL 110`` (Mission Planner / MAVProxy text): line 0 is home (absolute
  altitude), then one tab-separated line per item:
  ``INDEX CURRENT FRAME COMMAND P1 P2 P3 P4 LAT LON ALT AUTOCONTINUE``.
"""

from __future__ import annotations

import math
from typing import Any

from gcs.missions import VehicleMission, fleet_missions
from mavlink_bridge.mission_items import EncodingOptions, MissionEnd, MissionItem
from mavlink_bridge.mission_wire import INT_TO_FLOAT_FRAME as _INT_TO_FLOAT_FRAME
from planning.mission_path import PathOptions
from planning.plan import Plan
from planning.plan_checks import consistency_errors
from planning.scenario import Scenario

MAV_TYPE_QUADROTOR = 2


def missions_for(
    scenario: Scenario, plan: Plan, *, tolerance_m: float, end: MissionEnd, plan_name: str, scenario_name: str
) -> dict[str, VehicleMission]:
    """Every vehicle's mission for ``plan``; ValueError when the plan is another scenario's.

    A mission may end before the horizon, so only other vehicles or another
    ``dt`` count as a mismatch (named with both file names).
    """
    mismatch = [e for e in consistency_errors(scenario, plan) if e.startswith(("vehicles:", "dt:"))]
    if mismatch:
        raise ValueError(f"{plan_name} does not match {scenario_name}: {mismatch[0]}")
    return fleet_missions(scenario, plan, path=PathOptions(tolerance_m=tolerance_m), encoding=EncodingOptions(end=end))


def _num(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def _body_items(mission: VehicleMission) -> tuple[MissionItem, ...]:
    """The items after home (ArduPilot's seq 0 is home, which files keep apart)."""
    return mission.items[1:] if mission.profile.mission.home_is_item0 else mission.items


def qgc_plan_document(mission: VehicleMission, *, cruise_speed_mps: float = 5.0,
                      hover_speed_mps: float = 2.0) -> dict[str, Any]:
    """A QGroundControl plan document (``fileType: Plan``) for one vehicle."""
    items = []
    for k, it in enumerate(_body_items(mission), start=1):
        frame = _INT_TO_FLOAT_FRAME.get(it.frame, it.frame)
        items.append({
            "type": "SimpleItem",
            "autoContinue": bool(it.autocontinue),
            "command": int(it.command),
            "doJumpId": k,
            "frame": int(frame),
            "params": [_num(it.param1), _num(it.param2), _num(it.param3), _num(it.param4),
                       it.lat_deg, it.lon_deg, it.alt_m],
            **({"AMSLAltAboveTerrain": None, "Altitude": it.alt_m, "AltitudeMode": 1}
               if frame == 3 else {}),
        })
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "stl-fleet-gcs",
        "mission": {
            "version": 2,
            "firmwareType": mission.profile.mav_autopilot,
            "vehicleType": MAV_TYPE_QUADROTOR,
            "globalPlanAltitudeMode": 1,
            "cruiseSpeed": cruise_speed_mps,
            "hoverSpeed": hover_speed_mps,
            "plannedHomePosition": list(mission.home),
            "items": items,
        },
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
    }


def _fmt(x: float) -> str:
    return "nan" if math.isnan(x) else f"{x:.8f}"


def wpl_text(mission: VehicleMission) -> str:
    """The mission as ``QGC WPL 110`` text (line 0 = home, absolute altitude)."""
    lat, lon, alt = mission.home
    lines = ["QGC WPL 110", "\t".join(["0", "1", "0", "16", *["0.00000000"] * 4,
                                        _fmt(lat), _fmt(lon), _fmt(alt), "1"])]
    for k, it in enumerate(_body_items(mission), start=1):
        frame = _INT_TO_FLOAT_FRAME.get(it.frame, it.frame)
        lines.append("\t".join([str(k), "0", str(frame), str(int(it.command)),
                                *(_fmt(p) for p in it.params), _fmt(it.lat_deg),
                                _fmt(it.lon_deg), _fmt(it.alt_m), str(int(it.autocontinue))]))
    return "\n".join(lines) + "\n"
