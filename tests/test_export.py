"""gcs export: QGC .plan and QGC WPL 110 files, read back with MAVSDK's own importers."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from gcs.cli import main
from gcs.missions import fleet_missions
from mavlink_bridge.mission_client import compare_items
from mavlink_bridge.mission_items import MissionItem
from planning.scenario import Autopilot
from tests.mission_fixtures import inspection_plan, scenario, write_inputs


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def mission_raw() -> Iterator[Any]:
    """MAVSDK MissionRaw on a System discovered from a second (autopilot) Mavsdk instance."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission_raw import MissionRaw

    port = _free_port()
    gcs = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    veh = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    try:
        gcs.add_any_connection(f"udpin://127.0.0.1:{port}")
        veh.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = gcs.first_autopilot(5.0)
        assert system is not None, "MAVSDK found no system"
        yield MissionRaw(system)
    finally:
        veh.destroy()
        gcs.destroy()


def _as_items(imported: Any) -> list[MissionItem]:
    return [MissionItem(i.command, i.frame, i.param1, i.param2, i.param3, i.param4,
                        i.x * 1e-7, i.y * 1e-7, i.z, bool(i.autocontinue)) for i in imported.mission_items]


def test_export_files_read_back_by_mavsdk(tmp_path: Path, mission_raw: Any) -> None:
    s_path, p_path = write_inputs(tmp_path)
    out = tmp_path / "out"
    assert main(["export", s_path, p_path, "--format", "plan", "--format", "waypoints", "-o", str(out)]) == 0
    sc = scenario()
    missions = fleet_missions(sc, inspection_plan(sc))
    for name, m in missions.items():
        doc = json.loads((out / f"{name}.plan").read_text())
        assert doc["fileType"] == "Plan" and doc["mission"]["version"] == 2
        assert doc["mission"]["plannedHomePosition"] == pytest.approx(list(m.home))
        assert doc["mission"]["firmwareType"] == (12 if m.autopilot is Autopilot.PX4 else 3)
        body = list(m.items[1:] if m.autopilot is Autopilot.ARDUPILOT else m.items)
        qgc = _as_items(mission_raw.import_qgroundcontrol_mission(str(out / f"{name}.plan")))
        assert compare_items(body, qgc) == []
        text = (out / f"{name}.waypoints").read_text()
        assert text.splitlines()[0] == "QGC WPL 110"
        mp = _as_items(mission_raw.import_mission_planner_mission(str(out / f"{name}.waypoints")))
        # Mission Planner files carry home as line 0; MAVSDK keeps it as item 0.
        assert mp[0].lat_deg == pytest.approx(m.home[0], abs=1e-7) and mp[0].alt_m == pytest.approx(m.home[2])
        assert compare_items(body, mp[1:]) == []


def test_export_bad_input_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    s_path, p_path = write_inputs(tmp_path)
    Path(p_path).write_text("{not json")
    assert main(["export", s_path, p_path, "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("gcs export:") and "\n" not in err
    assert main(["export", str(tmp_path / "missing.yaml"), p_path, "-o", str(tmp_path / "o")]) == 2
    assert main(["export", s_path, p_path, "--tolerance", "0", "-o", str(tmp_path / "o")]) == 2
