"""The upload flow against autopilot SITL (marker ``sitl``) and, always, our simulator.

Real SITL: set ``PX4_SITL_BIN`` (the ``px4`` binary of an SIH build) or
``ARDUPILOT_SITL_BIN`` (``arducopter``); the launch scripts in sitl_configs/
start one instance and ``gcs upload --manifest`` flies the fixture scenario's
mission upload. Without them these tests are skipped with that reason.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest

from gcs.cli import main
from gcs.sitl_manifest import load_manifest, manifest_document, write_manifest
from mavlink_bridge.clock import MonotonicClock
from mavlink_bridge.mission_client import WireItem
from mavlink_bridge.ports import free_udp_base
from mavlink_bridge.sim.fleet import SimFleet
from planning.mission_items import fleet_missions
from planning.scenario import Autopilot
from tests.mission_fixtures import inspection_plan, scenario, write_inputs

REPO = Path(__file__).parents[1]


def _free_base_port(n: int) -> int:
    return free_udp_base(n)


@pytest.mark.parametrize("autopilot", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_upload_and_start_against_simulator(tmp_path: Path, autopilot: Autopilot,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    sc = scenario(autopilots=(autopilot, autopilot))
    s_path, p_path = write_inputs(tmp_path, sc)
    base = _free_base_port(2)
    fleet = SimFleet(sc, MonotonicClock(), base_port=base, gcs_port=None)
    fleet.start(background=True)
    try:
        # `gcs upload --start` does not wait for the estimate (the simulator, like a real
        # vehicle, refuses GUIDED/AUTO before its EKF start-up is over): start after it.
        time.sleep(fleet.ekf_startup_s + 0.2)
        code = main(["upload", s_path, p_path, "--connect", f"uav1=udpin:127.0.0.1:{base}",
                     "--connect", f"uav2=udpin:127.0.0.1:{base + 1}", "--start"])
        out = capsys.readouterr()
        assert code == 0, out.err
        missions = fleet_missions(sc, inspection_plan(sc))
        for name, m in missions.items():
            stored = fleet.node(name).mission.items
            assert len(stored) == len(m.items)
            first = 1 if autopilot is Autopilot.ARDUPILOT else 0
            for seq in range(first, len(stored)):
                want = WireItem.from_item(seq, m.items[seq])
                assert (stored[seq].command, stored[seq].x, stored[seq].y) == (want.command, want.x, want.y)
            assert f"{name} ({autopilot.value}): {len(m.items)} items" in out.out
            assert "mission start ACCEPTED" in out.out
        time.sleep(1.5)
        for name in missions:
            assert fleet.armed(name)
            assert "MISSION" in fleet.mode_name(name).upper() or fleet.mode_name(name) == "AUTO"
            assert fleet.position_enu_m(name)[2] > sc.vehicle(name).home_enu_m[2] - 0.9  # climbing
    finally:
        fleet.stop()


def test_upload_unreachable_vehicle_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    s_path, p_path = write_inputs(tmp_path)
    base = _free_base_port(2)
    code = main(["upload", s_path, p_path, "--connect", f"uav1=udpin:127.0.0.1:{base}",
                 "--connect", f"uav2=udpin:127.0.0.1:{base + 1}", "--timeout", "0.5"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all(line.startswith("gcs upload: uav") for line in err)
    assert main(["upload", s_path, p_path, "--connect", "nobody=udpin:0.0.0.0:1"]) == 2


def test_manifest_round_trip(tmp_path: Path) -> None:
    sc = scenario()
    path = write_manifest(manifest_document(sc), tmp_path / "m.yaml")
    vehicles = load_manifest(path, sc)
    assert vehicles["uav1"].connect == "udpin:0.0.0.0:14540" and vehicles["uav1"].instance == 0
    assert vehicles["uav2"].connect == "tcp:127.0.0.1:5760" and vehicles["uav2"].system_id == 2
    assert vehicles["uav1"].home_lat_deg == pytest.approx(sc.origin.lat_deg, abs=1e-6)  # type: ignore[union-attr]
    for name in ("two_drones", "wind_turbine"):
        assert load_manifest(REPO / "sitl_configs" / "manifests" / f"{name}.fleet.yaml")


def _sitl(env_var: str, script: str, autopilot: Autopilot, tmp_path: Path) -> None:
    binary = os.environ.get(env_var)
    if not binary or not Path(binary).exists():
        pytest.skip(f"{env_var} does not name a SITL binary")
    sc = scenario(autopilots=(autopilot,))
    s_path, p_path = write_inputs(tmp_path, sc)
    manifest = write_manifest(manifest_document(sc), tmp_path / "fleet.yaml")
    proc = subprocess.Popen(["bash", str(REPO / "sitl_configs" / script), "1", str(manifest)],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        code = 2
        while time.monotonic() < deadline and code != 0:
            code = main(["upload", s_path, p_path, "--manifest", str(manifest), "--timeout", "10"])
        assert code == 0
    finally:
        os.killpg(proc.pid, 15)
        proc.wait(20)


@pytest.mark.sitl
def test_upload_px4_sih(tmp_path: Path) -> None:
    _sitl("PX4_SITL_BIN", "launch_px4_sih.sh", Autopilot.PX4, tmp_path)


@pytest.mark.sitl
def test_upload_ardupilot(tmp_path: Path) -> None:
    _sitl("ARDUPILOT_SITL_BIN", "launch_ardupilot.sh", Autopilot.ARDUPILOT, tmp_path)
