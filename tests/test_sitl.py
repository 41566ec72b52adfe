"""The product's flows against real autopilot SITL (marker ``sitl``) and, always, the upload
flow against our simulator.

Real SITL (``make sitl``): ``ARDUPILOT_SITL_BIN`` (``arducopter``) and
``PX4_SITL_BIN`` (``px4`` of a SIH build), defaulting to ``../shared/sitl/``;
skipped with where to get a build when missing. The launch scripts in
sitl_configs/ start the instances (free ones, in temporary work dirs) and
every flow runs the real CLI: ``gcs fly`` on 1 and 2 vehicles (take-off,
streaming, replans forced by a low threshold, landing, verdict SATISFIED,
tracking error bounds; PX4 also judged from SIH's ground truth), ``gcs upload
--start`` flying to completion with the ground station gone, Ctrl-C
mid-mission, and link loss (the ground station killed mid-mission).
"""

from __future__ import annotations

import math
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from gcs.cli import main
from gcs.flight_log import read_flight_log
from gcs.missions import fleet_missions
from gcs.plan_file import read_plan
from gcs.postflight import spliced_reference
from gcs.scenario_file import load_scenario
from gcs.sitl_manifest import load_manifest, manifest_document, write_manifest
from mavlink_bridge.clock import MonotonicClock
from mavlink_bridge.frames import geodetic_to_enu, ned_to_enu
from mavlink_bridge.link import Dialect as LinkDialect
from mavlink_bridge.link import VehicleLink
from mavlink_bridge.mission_client import WireItem
from mavlink_bridge.ports import free_udp_base
from mavlink_bridge.sim.fleet import SimFleet
from planning.scenario import Autopilot
from planning.verdict import FlownTrack, flight_verdict
from tests.mission_fixtures import inspection_plan, scenario, write_inputs
from tests.sitl_support import (
    FORCING_THRESHOLD_M,
    GCS,
    Rig,
    align_truth,
    fly_rig,
    forced_replans,
    run_gcs,
    sitl_rig,
    wait_for_line,
)

REPO = Path(__file__).parents[1]


def _free_base_port(n: int) -> int:
    return free_udp_base(n)


@pytest.mark.parametrize("autopilot", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_upload_and_start_against_simulator(tmp_path: Path, autopilot: Autopilot,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Verified upload, a common start, and (the simulator has no GCS-failsafe parameters to
    read) the ground station stays connected until every vehicle has landed, and says so."""
    sc = scenario(autopilots=(autopilot, autopilot))
    s_path, p_path = write_inputs(tmp_path, sc)
    base = _free_base_port(2)
    fleet = SimFleet(sc, MonotonicClock(), base_port=base, gcs_port=None)
    fleet.start(background=True)
    result: list[int] = []
    cli = threading.Thread(target=lambda: result.append(main([
        "upload", s_path, p_path, "--connect", f"uav1=udpin:127.0.0.1:{base}",
        "--connect", f"uav2=udpin:127.0.0.1:{base + 1}", "--start"])), daemon=True)
    try:
        # `gcs upload --start` does not wait for the estimate (the simulator, like a real
        # vehicle, refuses GUIDED/AUTO before its EKF start-up is over): start after it.
        time.sleep(fleet.ekf_startup_s + 0.2)
        cli.start()
        missions = fleet_missions(sc, inspection_plan(sc))
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not all(
                fleet.armed(n) and "AUTO" in fleet.mode_name(n) and "LOITER" not in fleet.mode_name(n) for n in missions):
            time.sleep(0.05)
        time.sleep(1.5)
        for name in missions:
            assert fleet.armed(name)
            assert "MISSION" in fleet.mode_name(name).upper() or fleet.mode_name(name) == "AUTO"
            assert fleet.position_enu_m(name)[2] > sc.vehicle(name).home_enu_m[2] - 0.9  # climbing
        cli.join(90.0)
        assert not cli.is_alive() and result == [0]
        out = capsys.readouterr()
        for name, m in missions.items():
            stored = fleet.node(name).mission.items
            assert len(stored) == len(m.items)
            first = 1 if autopilot is Autopilot.ARDUPILOT else 0
            for seq in range(first, len(stored)):
                want = WireItem.from_item(seq, m.items[seq])
                assert (stored[seq].command, stored[seq].x, stored[seq].y) == (want.command, want.x, want.y)
            assert f"{name} ({autopilot.value}): {len(m.items)} items" in out.out
            assert not fleet.armed(name), out.out + out.err
        assert out.out.count("mission start ACCEPTED") == 2
        assert "staying connected until every vehicle has landed" in out.out
        assert "every vehicle landed and disarmed" in out.out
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
        committed = REPO / "sitl_configs" / "manifests" / f"{name}.fleet.yaml"
        assert load_manifest(committed)
        # The committed manifest is what a fresh export of the bundled scenario writes (no stale home).
        fresh = manifest_document(load_scenario(REPO / "scenarios" / f"{name}.yaml"))
        assert yaml.safe_load(committed.read_text())["vehicles"] == fresh["vehicles"], name


# ----------------------------------------------------------------------------- real SITL
# Everything below flies real ArduCopter / PX4 SIH binaries (marker ``sitl``,
# skipped without them; see tests/sitl_support.py). One rig (the instances
# plus a scenario planned for them) per firmware and fleet size, shared by the
# tests of its class in order: each flow ends with the vehicles landed.


def _truth_track(rig: Rig, name: str, log: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mission time [s], true position [m; scenario ENU], true velocity [m/s; ENU]) of ``name``
    over the flight in ``log``."""
    data = read_flight_log(log)
    est = data.tracks[name]
    samples = list(rig.truth[name].samples)  # a snapshot: the receiver thread keeps appending
    assert len(samples) > 100, "no SIH ground truth received"
    origin = rig.scenario.origin
    assert origin is not None
    tt = np.array([s.t_s for s in samples])
    pt = np.array([geodetic_to_enu(s.lat_deg, s.lon_deg, s.alt_m, origin) for s in samples])
    off = align_truth(tt, pt, est.t_s, est.position_enu_m)
    vel = np.array([ned_to_enu(np.asarray(s.vel_ned_mps)) for s in samples])
    return tt - off, pt, vel


def _check_truth(rig: Rig, log: Path, bound_m: float) -> dict[str, float]:
    """Judge a PX4 flight from SIH's ground truth: the true track against the reference
    flown, and the whole formula on the true tracks. Returns each vehicle's median
    true tracking error [m]."""
    data = read_flight_log(log)
    reference = spliced_reference(read_plan(rig.plan_path), data)
    horizon = rig.scenario.timing.horizon_s
    tracks: dict[str, FlownTrack] = {}
    medians: dict[str, float] = {}
    for name in rig.scenario.vehicle_names:
        t, p, _ = _truth_track(rig, name, log)
        keep = (t >= -1.0) & (t <= horizon + 1.0)
        t, p = t[keep], p[keep]
        ref = np.array([reference[name].sample(float(x)).position_enu_m for x in np.clip(t, 0.0, horizon)])
        err = np.linalg.norm(p - ref, axis=1)
        inside = (t >= 0) & (t <= horizon)
        assert err[inside].max() < bound_m, f"{name}: true tracking error {err[inside].max():.2f} m"
        medians[name] = float(np.median(err[inside]))
        vel = np.gradient(p, t, axis=0)
        tracks[name] = FlownTrack(name, t, p, vel, np.zeros(len(t)))
    by_truth = flight_verdict(rig.scenario, tracks, reference)
    assert by_truth.exact > 0, f"by SIH ground truth: {by_truth.violated()}"
    assert all(tc.vehicle is not None for tc in by_truth.tasks), by_truth.tasks
    return medians


def _watch(rig: Rig, until: Any, timeout_s: float) -> dict[str, list[tuple[float, Any]]]:
    """Our own silent links (no heartbeat) to every vehicle: telemetry until ``until(snapshots)`` or the timeout."""
    links = {n: VehicleLink(url, clock=MonotonicClock(), heartbeat_rate_hz=0.0, name=n,
                            target_system=rig.scenario.vehicle(n).mavlink.system_id,
                            dialect=LinkDialect.ARDUPILOTMEGA if rig.kind == "ardupilot" else LinkDialect.COMMON).start()
             for n, url in rig.connect.items()}
    seen: dict[str, list[tuple[float, Any]]] = {n: [] for n in links}
    try:
        for link in links.values():
            link.wait_heartbeat(15.0)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            snaps = {n: link.telemetry() for n, link in links.items()}
            for n, s in snaps.items():
                seen[n].append((time.monotonic(), s))
            if until(snaps):
                break
            time.sleep(0.2)
    finally:
        for link in links.values():
            link.close()
    return seen


def _disarmed(snaps: dict[str, Any]) -> bool:
    return all(s.status is not None and not s.status.value.armed and s.is_fresh("status", 3.0) for s in snaps.values())


def _modes(seen: list[tuple[float, Any]]) -> list[str]:
    out: list[str] = []
    for _, s in seen:
        if s.status is not None and (not out or out[-1] != s.status.value.mode_name):
            out.append(s.status.value.mode_name)
    return out


def _params_file(kind: str) -> list[tuple[str, float]]:
    name = "px4_sih.params" if kind == "px4" else "ardupilot_copter.parm"
    out = []
    for line in (REPO / "sitl_configs" / name).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            key, value = line.split()[:2]
            out.append((key, float(value)))
    return out


class _OneVehicle:
    """1 vehicle: parameters read back, a flight with replans, Ctrl-C mid-mission."""

    kind = ""

    @pytest.fixture(scope="class")
    def rig(self, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
        with sitl_rig(self.kind, 1, tmp_path_factory.mktemp(f"sitl_{self.kind}_1")) as r:
            yield r

    def test_parameters_read_back(self, rig: Rig) -> None:
        """Every name and value of the shipped parameter file exists in the built firmware."""
        (name, url), = rig.connect.items()
        link = VehicleLink(url, clock=MonotonicClock(), name=name,
                           target_system=rig.scenario.vehicle(name).mavlink.system_id).start()
        try:
            link.wait_heartbeat(15.0)
            wrong = []
            for key, value in _params_file(rig.kind):
                got = link.read_param(key, timeout_s=4.0)
                if got is None or not math.isclose(got, value, rel_tol=1e-5, abs_tol=1e-5):
                    wrong.append(f"{key}: file {value:g}, firmware {got}")
            assert not wrong, wrong
        finally:
            link.close()

    def test_fly_replans_and_is_satisfied(self, rig: Rig) -> None:
        code, verdict, log, out = fly_rig(rig, "fly1", *forced_replans(rig.kind))
        assert code == 0, out[-3000:]
        assert verdict["status"] == "SATISFIED", out[-3000:]
        assert "every vehicle reached its take-off height" in out
        assert max(verdict["max_tracking_error_m"].values()) < 1.0
        ok = [r for r in verdict["replans"] if r["status"] == "ok"]
        assert ok, f"a {FORCING_THRESHOLD_M[rig.kind]} m threshold must replan on a real vehicle"
        # Sample -> first new setpoint includes the deliberate lead (at most replan_max_lead_s 0.6 s).
        assert all(r["latency_s"] is not None and r["latency_s"] < 1.0 for r in ok), ok
        if rig.kind == "px4":
            _check_truth(rig, log, bound_m=1.5)

    def test_ctrl_c_holds_lands_gently_and_disarms(self, rig: Rig) -> None:
        record = rig.work / "ctrlc.flight.rrd"
        out_path = rig.work / "ctrlc.out"
        with out_path.open("w") as fh:
            proc = subprocess.Popen([*GCS, "fly", str(rig.scenario_path), str(rig.plan_path), *rig.connect_args,
                                     "--no-record", "--record", str(record), "--no-replan"],
                                    cwd=REPO, stdout=fh, stderr=subprocess.STDOUT)
        try:
            assert wait_for_line(out_path, "mission starts", proc, 150.0), out_path.read_text()[-2000:]
            time.sleep(6.0)  # mid-transit to the first target
            proc.send_signal(signal.SIGINT)
            code = proc.wait(90)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        out = out_path.read_text()
        assert code == 130, out[-2000:]
        assert "every vehicle landed and disarmed" in out, out[-2000:]
        data = read_flight_log(rig.work / "ctrlc.flight.jsonl")
        t_c = next(t for t, _lvl, text in data.events if text.startswith("Ctrl-C"))
        t_land = next(t for t, _lvl, text in data.events if text.startswith("safe state"))
        (name,) = rig.scenario.vehicle_names
        tr = data.tracks[name]
        at = int(np.searchsorted(tr.t_s, t_c))
        p0 = tr.position_enu_m[at]
        hold = (tr.t_s >= t_c) & (tr.t_s <= t_land + 1.0)
        drift = np.linalg.norm(tr.position_enu_m[hold, :2] - p0[:2], axis=1)
        assert drift.max() < 1.5, f"held in place: drifted {drift.max():.2f} m"
        assert tr.position_enu_m[hold, 2].min() > p0[2] - 0.4, "held its height until LAND"
        assert (-tr.velocity_enu_mps[tr.t_s > t_land, 2]).max() < 1.2, "descended gently"
        if rig.kind == "px4":
            t, p, v = _truth_track(rig, name, rig.work / "ctrlc.flight.jsonl")
            after = t > t_land
            assert (-v[after, 2]).max() < 1.2, f"true descent {(-v[after, 2]).max():.2f} m/s"
            held = (t >= t_c) & (t <= t_land + 1.0)
            k = int(np.searchsorted(t, t_c))
            assert np.linalg.norm(p[held, :2] - p[k, :2], axis=1).max() < 1.5, "truly held in place"


class _TwoVehicles:
    """2 vehicles: a flight, an uploaded mission flown without the ground station, link loss."""

    kind = ""

    @pytest.fixture(scope="class")
    def rig(self, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
        with sitl_rig(self.kind, 2, tmp_path_factory.mktemp(f"sitl_{self.kind}_2")) as r:
            yield r

    def test_fly_two_is_satisfied(self, rig: Rig) -> None:
        """Two vehicles streamed on one clock, no replanning.

        Replanning is covered on one vehicle (forced); here it is off because on a loaded
        shared machine (4 helpers, 2 cores, 2 SITL instances) IPOPT hits its wall-time
        limit, the vehicle holds, and the flight is lost for reasons of the machine."""
        code, verdict, log, out = fly_rig(rig, "fly2", "--no-replan")
        assert code == 0, out[-3000:]
        assert verdict["status"] == "SATISFIED", out[-3000:]
        # Without replans a lag is never corrected: ArduCopter SITL tracks within ~0.15 m; PX4 SIH
        # (0.3 m 1-sigma estimate noise) measured 0.9-2.3 m on the loaded 2-core machine.
        bound = 1.0 if rig.kind == "ardupilot" else 2.5
        assert max(verdict["max_tracking_error_m"].values()) < bound
        assert verdict["min_separation"]["distance_m"] > rig.scenario.safety.min_separation_m
        if rig.kind == "px4":
            _check_truth(rig, log, bound_m=3.0)

    def test_upload_start_flies_without_the_ground_station(self, rig: Rig) -> None:
        res = run_gcs(["upload", str(rig.scenario_path), str(rig.plan_path), *rig.connect_args, "--start"],
                      rig.work / "upload.out", 200.0)
        assert res.returncode == 0, res.stdout[-3000:]
        assert res.stdout.count("uploaded and verified") == 2
        assert "flies its mission on its own" in res.stdout, res.stdout[-2000:]
        seen = _watch(rig, _disarmed, timeout_s=150.0)
        for name, samples in seen.items():
            modes = _modes(samples)
            assert any("AUTO" in m for m in modes), modes
            assert not any("RTL" in m for m in modes), f"{name} fell back to RTL: {modes}"
            last = samples[-1][1]
            assert last.status is not None and not last.status.value.armed, f"{name} still armed: {modes}"
            gp = last.global_position.value
            assert rig.scenario.origin is not None
            here = geodetic_to_enu(gp.lat_deg, gp.lon_deg, gp.alt_msl_m, rig.scenario.origin)
            home = rig.scenario.vehicle(name).home_enu_m
            assert math.dist(here[:2], home[:2]) < 1.5, f"{name} landed {math.dist(here[:2], home[:2]):.2f} m from home"

    def test_link_loss_lands_every_vehicle_on_its_own(self, rig: Rig) -> None:
        """The ground station dies mid-mission (SIGKILL: no goodbye): each autopilot's own failsafe lands it."""
        out_path = rig.work / "linkloss.out"
        with out_path.open("w") as fh:
            proc = subprocess.Popen([*GCS, "fly", str(rig.scenario_path), str(rig.plan_path), *rig.connect_args,
                                     "--no-record", "--record", str(rig.work / "linkloss.flight.rrd"), "--no-replan"],
                                    cwd=REPO, stdout=fh, stderr=subprocess.STDOUT)
        try:
            assert wait_for_line(out_path, "mission starts", proc, 150.0), out_path.read_text()[-2000:]
            time.sleep(5.0)
        finally:
            proc.kill()
            proc.wait(10)
        seen = _watch(rig, _disarmed, timeout_s=90.0)
        for name, samples in seen.items():
            modes = _modes(samples)
            assert any("LAND" in m for m in modes), f"{name}: {modes}"
            last = samples[-1][1]
            assert last.status is not None and not last.status.value.armed, f"{name} still armed: {modes}"


@pytest.mark.sitl
class TestArduCopterOne(_OneVehicle):
    kind = "ardupilot"


@pytest.mark.sitl
class TestPx4One(_OneVehicle):
    kind = "px4"


@pytest.mark.sitl
class TestArduCopterTwo(_TwoVehicles):
    kind = "ardupilot"


@pytest.mark.sitl
class TestPx4Two(_TwoVehicles):
    kind = "px4"
