"""The product's flows against real autopilot SITL (marker ``sitl``) and, always, the upload
flow against our simulator.

Real SITL (``make sitl``): ``ARDUPILOT_SITL_BIN`` (``arducopter``) and
``PX4_SITL_BIN`` (``px4`` of a SIH build), defaulting to ``../shared/sitl/``;
skipped with where to get a build when missing. The launch scripts in
sitl_configs/ start the instances (free ones, in temporary work dirs) and
every flow runs the real CLI: ``gcs fly`` on 1 and 2 vehicles (take-off,
streaming, replans forced by a low threshold, landing, verdict SATISFIED,
tracking error bounds), ``gcs upload --start`` flying to completion with the
ground station gone, Ctrl-C mid-mission, and link loss (the ground station
killed mid-mission).

PX4 flights are also judged from SIH's ground truth (HIL_STATE_QUATERNION,
received here on ``time.monotonic()``), laid on mission time with the flight
log's ``clock`` line (mission time 0 on the same system-wide clock): no
offset is guessed.
"""

from __future__ import annotations

import json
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
from gcs.sim_vehicles import sim_vehicle_specs
from gcs.sitl_manifest import load_manifest, manifest_document, write_manifest
from mavlink_bridge.clock import MonotonicClock
from mavlink_bridge.frames import geodetic_to_enu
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
    fly_rig,
    forced_replans,
    run_gcs,
    sitl_rig,
    true_tracking_error,
    truth_track,
    wait_for_line,
)

REPO = Path(__file__).parents[1]


def _free_base_port(n: int) -> int:
    return free_udp_base(n)


@pytest.mark.parametrize("autopilot", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_upload_and_start_against_simulator(tmp_path: Path, autopilot: Autopilot,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Verified upload, a common start, and (the GCS failsafe would end the mission: PX4
    NAV_DLL_ACT 2, ArduCopter FS_GCS_ENABLE 1) the ground station stays connected until
    every vehicle has landed, and says so."""
    sc = scenario(autopilots=(autopilot, autopilot))
    s_path, p_path = write_inputs(tmp_path, sc)
    base = _free_base_port(2)
    fleet = SimFleet(sim_vehicle_specs(sc), MonotonicClock(), base_port=base, gcs_port=None)
    fleet.start(background=True)
    if autopilot is Autopilot.PX4:
        fleet.set_param(None, "NAV_DLL_ACT", 2)  # PX4's default 0 would let it fly on alone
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


def _assert_latencies(ok: list[dict[str, Any]]) -> None:
    """Sample -> first new setpoint: a median under 0.6 s (it includes the deliberate lead, at most
    0.6 s), each under 1.5 s (a late window's retry starts up to 1.2 s ahead). A replan superseded
    (by another vehicle's hold in its path) before its window began sent nothing: no latency, but
    at most one may lack it."""
    measured = [r["latency_s"] for r in ok if r["latency_s"] is not None]
    assert measured and len(measured) >= len(ok) - 1, ok
    assert float(np.median(measured)) < 0.6 and max(measured) < 1.5, ok


def _estimate_bound_m(kind: str) -> float:
    """Largest tracking error [m] by the estimate in a flight with forced replans. ArduCopter SITL
    tracks within 0.15 m. PX4 SIH: replans hold the estimate near the 0.6-0.7 m threshold, but a replan
    swapped in late (the machine loaded) is retried up to 3 times and then the vehicle holds about
    a second before replanning again, at up to 1.5 m/s along the plan: 1.27 m was seen."""
    return 1.0 if kind == "ardupilot" else 1.6


def _truth_bound_m(rig: Rig, log: Path) -> float:
    """How far [m] the true position may stray from the reference flown: the estimate's own bound
    plus 3 x the estimate's reported 3-D accuracy (1 sigma)."""
    accuracy = read_flight_log(log).accuracy_m
    assert accuracy, f"{log}: no accuracy line"
    return _estimate_bound_m(rig.kind) + 3.0 * max(accuracy.values())


#: How far [s] from the clock line the estimate may fit the truth best (a grid of 0.05 s). In the
#: 8 vehicle-flights of one CI run the best fit lay -0.25..+0.10 s away; with the clock line moved
#: 1 s it lay 0.75-1.00 s away.
_CLOCK_FIT_TOLERANCE_S = 0.4


def _clock_fit(est_t_s: Any, est_enu_m: Any, truth_t_s: Any, truth_enu_m: Any) -> tuple[float, float]:
    """(horizontal median [m] of estimate minus truth at the same mission time, the time shift [s]
    of the truth in -1..1 s that makes that median smallest)."""
    def median_at(shift_s: float) -> float:
        xy = np.column_stack([np.interp(est_t_s + shift_s, truth_t_s, truth_enu_m[:, i]) for i in range(2)])
        return float(np.median(np.linalg.norm(est_enu_m[:, :2] - xy, axis=1)))

    fits = {float(s): median_at(float(s)) for s in np.round(np.arange(-1.0, 1.0001, 0.05), 2)}
    return fits[0.0], min(fits, key=fits.__getitem__)


def _horizontal_accuracy_m(log: Path, name: str) -> float:
    """The flight's reported horizontal position accuracy (1 sigma) [m] of ``name``: its log's accuracy line."""
    for line in log.read_text().splitlines():
        rec = json.loads(line)
        if rec.get("type") == "accuracy" and rec.get("vehicle") == name:
            return float(rec["horiz_m"])
    raise AssertionError(f"{log}: no accuracy line for {name}")


def _check_truth(rig: Rig, log: Path, verdict: dict[str, Any], bound_m: float) -> dict[str, dict[str, float]]:
    """Judge a PX4 flight from SIH's ground truth: the true track against the reference
    flown, every requirement on the true tracks against what ``verdict`` (the flight's own,
    from the estimate) claims, safety outright, and where each vehicle truly ended and landed.

    Returns per vehicle the true tracking error's median and max [m] over the mission, the
    horizontal median distance between the estimate and the truth [m], the time shift [s] of the
    truth that fits the estimate best (a cross-check of the clock line: a wrong mission time 0
    would move the best fit away from 0) and how
    far from home it truly landed; also written beside the log as ``*.truth.json``."""
    data = read_flight_log(log)
    reference = spliced_reference(read_plan(rig.plan_path), data)
    horizon = rig.scenario.timing.horizon_s
    tracks: dict[str, FlownTrack] = {}
    figures: dict[str, dict[str, float]] = {}
    for name in rig.scenario.vehicle_names:
        t, p, _ = truth_track(rig, name, data)
        keep = (t >= -1.0) & (t <= horizon + 1.0)
        t, p = t[keep], p[keep]
        inside = (t >= 0) & (t <= horizon)
        assert inside.sum() > 10 * horizon, f"{name}: {inside.sum()} truth samples in the {horizon:g} s mission"
        err = true_tracking_error(t, p, reference[name], horizon)
        assert err[inside].max() < bound_m, f"{name}: true tracking error {err[inside].max():.2f} m"
        est = data.tracks[name]
        e_in = (est.t_s >= 0) & (est.t_s <= horizon)
        est_vs_truth, best_shift_s = _clock_fit(est.t_s[e_in], est.position_enu_m[e_in], t, p)
        # The clock line, checked by the time shift of the truth that fits the estimate best: -0.25 to
        # +0.10 s in one CI run's flights; with the clock line moved 1 s, 0.75 to 1.0 s. Horizontally:
        # EKF2's height estimate carries a slow bias that is the estimator's, not the clock's (0.62 m
        # below the truth over a whole 24 s flight in a CI run, 2.2 x its vertical sigma 0.28 m; the
        # verdict check below bounds it). The horizontal median itself (0.09-0.36 m against a
        # reported 0.29-0.39 m there; 0.56-1.47 m with the clock line 1 s off) must stay within
        # 2 sigma: the estimate follows the vehicle at all.
        sigma_h = _horizontal_accuracy_m(log, name)
        assert est_vs_truth < 2.0 * sigma_h, (f"{name}: estimate a horizontal median {est_vs_truth:.2f} m from the "
                                              f"truth, over 2 x its {sigma_h:.2f} m accuracy")
        assert abs(best_shift_s) <= _CLOCK_FIT_TOLERANCE_S, (
            f"{name}: the estimate fits the truth best {best_shift_s:+.2f} s away from the clock line")
        figures[name] = {"true_error_median_m": float(np.median(err[inside])), "true_error_max_m": float(err[inside].max()),
                         "estimate_vs_truth_median_m": est_vs_truth, "estimate_vs_truth_best_shift_s": best_shift_s}
        vel = np.gradient(p, t, axis=0)
        tracks[name] = FlownTrack(name, t, p, vel, np.zeros(len(t)))
    # The verdict's claim, checked against the truth. It says each requirement's robustness on the
    # estimated tracks and the estimate's accuracy (1 sigma); box robustness moves at most as far as
    # the position does, so by truth every requirement must hold within 3 sigma of what the verdict
    # says, and the safety ones (large margins here) must hold outright. Not "every requirement > 0
    # by truth": SIH's GPS error is a correlated (Markov) process and EKF2's height estimate
    # wandered up to 1.1 m from the truth in 24 s flights (3.5 x its reported vertical sigma),
    # enough to leave a box the estimate was 0.7 m inside.
    by_truth = flight_verdict(rig.scenario, tracks, reference)
    sigma = max(data.accuracy_m.values())
    claimed = verdict["requirements"]
    off = {k: (round(v, 3), claimed[k]) for k, v in by_truth.requirements.items() if v <= claimed[k] - 3.0 * sigma}
    assert not off, f"by SIH ground truth, more than 3 x {sigma:.2f} m below the verdict (truth, verdict): {off}"
    unsafe = {k: v for k, v in by_truth.requirements.items() if k.split(":")[0] in ("separation", "workspace", "obstacle")
              and v <= 0}
    assert not unsafe, f"by SIH ground truth: {unsafe}"
    requirements = {k: {"truth": round(v, 3), "verdict": claimed[k]} for k, v in by_truth.requirements.items()}
    for name, tr in tracks.items():
        v = rig.scenario.vehicle(name)
        lo, hi = np.asarray(v.home_region.lo[:2]), np.asarray(v.home_region.hi[:2])
        end_xy = np.array([np.interp(horizon, tr.t_s, tr.position_enu_m[:, i]) for i in range(2)])
        assert np.all(end_xy > lo) and np.all(end_xy < hi), f"{name}: truly at {end_xy} at the end, home box {lo}..{hi}"
        t_all, p_all, _ = truth_track(rig, name, data)  # on to the landing (the log's last sample)
        landed_xy = np.array([np.interp(data.tracks[name].t_s[-1], t_all, p_all[:, i]) for i in range(2)])
        assert np.all(landed_xy > lo) and np.all(landed_xy < hi), f"{name}: truly landed at {landed_xy}, home box {lo}..{hi}"
        figures[name]["true_landing_from_home_m"] = float(np.linalg.norm(landed_xy - np.asarray(v.home_enu_m[:2])))
    if len(tracks) > 1:
        names = list(tracks)
        grid = np.arange(0.0, horizon, 0.05)
        pos = {n: np.column_stack([np.interp(grid, tracks[n].t_s, tracks[n].position_enu_m[:, i]) for i in range(3)])
               for n in names}
        sep = min(float(np.linalg.norm(pos[a] - pos[b], axis=1).min()) for i, a in enumerate(names) for b in names[i + 1:])
        assert sep > rig.scenario.safety.min_separation_m, f"true separation {sep:.2f} m"
        figures["_fleet"] = {"true_min_separation_m": sep}
    (log.parent / f"{log.stem}.truth.json").write_text(json.dumps({**figures, "_requirements": requirements}, indent=1) + "\n")
    return figures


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


@pytest.fixture(scope="class")
def rig(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    """The SITL instances and plan of the requesting class (its ``kind`` and ``vehicles``),
    shared by its tests in order."""
    kind, n = request.cls.kind, request.cls.vehicles
    with sitl_rig(kind, n, tmp_path_factory.mktemp(f"sitl_{kind}_{n}")) as r:
        yield r


class _OneVehicle:
    """1 vehicle: parameters read back, a flight with replans, Ctrl-C mid-mission."""

    kind = ""
    vehicles = 1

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
        code, verdict, log, out = fly_rig(rig, "fly1", *forced_replans(rig.kind, len(rig.instances)))
        assert code == 0, out[-3000:]
        assert verdict["status"] == "SATISFIED", out[-3000:]
        assert "every vehicle reached its take-off height" in out
        assert max(verdict["max_tracking_error_m"].values()) < _estimate_bound_m(rig.kind)
        ok = [r for r in verdict["replans"] if r["status"] == "ok"]
        assert ok, f"a {FORCING_THRESHOLD_M[rig.kind, len(rig.instances)]} m threshold must replan on a real vehicle"
        _assert_latencies(ok)
        if rig.kind == "px4":
            _check_truth(rig, log, verdict, _truth_bound_m(rig, log))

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
            t, p, v = truth_track(rig, name, read_flight_log(rig.work / "ctrlc.flight.jsonl"))
            after = t > t_land
            assert (-v[after, 2]).max() < 1.2, f"true descent {(-v[after, 2]).max():.2f} m/s"
            held = (t >= t_c) & (t <= t_land + 1.0)
            k = int(np.searchsorted(t, t_c))
            assert np.linalg.norm(p[held, :2] - p[k, :2], axis=1).max() < 1.5, "truly held in place"


class _TwoVehicles:
    """2 vehicles: a flight with replans, an uploaded mission flown without the ground station, link loss."""

    kind = ""
    vehicles = 2

    def test_fly_two_replans_and_is_satisfied(self, rig: Rig) -> None:
        """Two vehicles streamed on one clock, replans forced by the low threshold, separation kept."""
        code, verdict, log, out = fly_rig(rig, "fly2", *forced_replans(rig.kind, len(rig.instances)))
        assert code == 0, out[-3000:]
        assert verdict["status"] == "SATISFIED", out[-3000:]
        assert max(verdict["max_tracking_error_m"].values()) < _estimate_bound_m(rig.kind)
        ok = [r for r in verdict["replans"] if r["status"] == "ok"]
        assert ok, f"a {FORCING_THRESHOLD_M[rig.kind, len(rig.instances)]} m threshold must replan on a real vehicle"
        _assert_latencies(ok)
        assert verdict["min_separation"]["distance_m"] > rig.scenario.safety.min_separation_m
        if rig.kind == "px4":
            _check_truth(rig, log, verdict, _truth_bound_m(rig, log))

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
            # Never abandoned for RTL. PX4 may switch to AUTO.RTL for a moment as the mission starts
            # and return to AUTO.MISSION (seen 2 of 6 runs): with RC input off and NAV_DLL_ACT 0 it
            # returns home when the mission counts as finished and no GCS link is registered
            # (commander/failsafe/failsafe.cpp, checkStateAndMode), and the finished flag of the
            # mission before is still set for an instant.
            rtl = [i for i, m in enumerate(modes) if "RTL" in m]
            resumed = bool(rtl) and rig.kind == "px4" and rtl[-1] + 1 < len(modes) and "MISSION" in modes[rtl[-1] + 1]
            assert not rtl or resumed, f"{name} fell back to RTL: {modes}"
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
