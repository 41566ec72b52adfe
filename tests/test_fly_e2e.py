"""End-to-end flights on the in-process simulator: the executor, the replanner, the verdict.

Each flight runs on a MonotonicClock a few times faster than real time on
the small bundled scenarios. Assertions are about what was flown (telemetry
in the flight log and the simulator's own state), not about the plan.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.console import FleetStatus
from gcs.executor import FlightEnd, FlyOptions
from gcs.flight_log import FlightData, read_flight_log
from gcs.postflight import (
    FlightFiles,
    spliced_reference,
)
from gcs.recording import recorded_entities
from planning.scenario import Autopilot
from tests.fly_support import (
    ROOT,
    Flown,
    Mission,
    fly,
    fly_on_time,
    fly_replanning_on_time,
    mission,
)
from tests.sim_support import free_udp_base

GCS = str(ROOT / ".venv" / "bin" / "gcs")
#: Position error bound [m] of an undisturbed PX4 vehicle against its plan, at every sample.
PX4_TRACKING_BOUND_M = 0.35
#: The simulator's ground in the scenario frame (a vehicle boots below its home, on z = 0).
GROUND_Z_M = 0.0


@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> Mission:
    return mission("single_drone", tmp_path_factory.mktemp("single"))


@pytest.fixture(scope="module")
def two(tmp_path_factory: pytest.TempPathFactory) -> Mission:
    return mission("two_drones", tmp_path_factory.mktemp("two"))


def _errors_from_log(data: FlightData, reference: Mapping[str, Any], horizon_s: float) -> dict[str, np.ndarray]:
    """Position error [m] at every logged sample in [0, horizon], recomputed from the flight log."""
    out = {}
    for name, tr in data.tracks.items():
        keep = (tr.t_s >= 0.0) & (tr.t_s <= horizon_s)
        ref = np.array([reference[name].sample(float(t)).position_enu_m for t in tr.t_s[keep]])
        out[name] = np.linalg.norm(tr.position_enu_m[keep] - ref, axis=1)
    return out


def _stale_setpoint_slack_m(f: Flown, m: Mission) -> float:
    """How far a stale setpoint can put the vehicle off [m]: the plan's top speed times how long the
    in-process harness fell behind its clock in this flight (:attr:`Timekeeping.stale_s`: the
    simulator's and the streamer's longest stalls; zero on a machine that keeps up)."""
    top = max(float(np.max(np.linalg.norm(vp.trajectory.velocity_enu_mps, axis=1))) for vp in m.plan.vehicles.values())
    return top * f.timekeeping(m.scenario.timing.horizon_s).stale_s


# ---------------------------------------------------------------------------- (a)
def test_undisturbed_flight_satisfies_the_formula_and_tracks_within_bound(tmp_path: Path, single: Mission) -> None:
    f = fly_on_time(tmp_path, single)
    sc = single.scenario
    assert f.outcome.end is FlightEnd.COMPLETED, f.outcome.message
    verdict = f.post.verdict
    assert verdict.satisfied, verdict.violated()
    assert all(v > 0 for v in verdict.requirements.values())
    assert not f.outcome.replans
    track = f.data.tracks["uav1"]
    in_mission = track.t_s[(track.t_s >= 0) & (track.t_s <= sc.timing.horizon_s)]
    # Every telemetry sample was logged, stamped when the vehicle measured it: no hole in the track
    # longer than a few samples (or than the simulator stalled, sending nothing).
    assert len(in_mission) >= 10 * sc.timing.horizon_s
    assert np.max(np.diff(in_mission)) < 0.25 + f.timekeeping(sc.timing.horizon_s).sim_stall_s
    # Each logged sample keeps the vehicle's own time and when it was read: the flight log's measure of
    # how far reading fell behind agrees with the harness's own (every datagram, timed at the socket).
    assert len(f.data.timing["uav1"]) >= len(track.t_s) - 1
    assert f.data.clock_lag_s("uav1", 0.0, sc.timing.horizon_s) <= f.timekeeping(sc.timing.horizon_s).reception_lag_s + 0.01
    errors = _errors_from_log(f.data, single.plan.trajectories(), sc.timing.horizon_s)["uav1"]
    bound = PX4_TRACKING_BOUND_M + _stale_setpoint_slack_m(f, single)
    assert errors.max() < bound, f"worst error {errors.max():.3f} m (bound {bound:.3f} m)"
    monitored = np.array([e for _, e in f.outcome.errors["uav1"]])
    assert len(monitored) >= len(errors) - 2 and monitored.max() < bound
    assert f.armed_at_end == {"uav1": False}
    assert f.data.end_reason == "completed"
    # The recording holds the scenario, the plan, the flight and each requirement's robustness over time.
    entities = recorded_entities(f.files.recording)
    for e in ("scenario/workspace", "plan/uav1", "vehicles/uav1/position", "setpoints/uav1", "events",
              "robustness/workspace/uav1", "robustness/target/T1", "robustness/home/uav1"):
        assert e in entities, f"{e} missing from {sorted(entities)}"


def test_ardupilot_with_packet_loss_flies_the_plan(tmp_path: Path, single: Mission) -> None:
    # GUIDED + NAV_TAKEOFF instead of OFFBOARD, and a fifth of the packets lost both ways.
    f = fly_on_time(tmp_path, single, autopilot=Autopilot.ARDUPILOT, packet_loss={"uav1": (0.2, 0.2)})
    assert f.outcome.end is FlightEnd.COMPLETED, f.outcome.message
    assert "GUIDED" in f.modes["uav1"] and "LAND" in f.modes["uav1"]
    assert f.post.verdict.satisfied, f.post.verdict.violated()
    assert f.counters["uav1"]["lost_in"] > 0 and f.counters["uav1"]["lost_out"] > 0
    # GUIDED feeds velocity and acceleration forward like ArduCopter 4.x: worst 0.03-0.06 m measured.
    errors = _errors_from_log(f.data, single.plan.trajectories(), single.scenario.timing.horizon_s)["uav1"]
    bound = 0.15 + _stale_setpoint_slack_m(f, single)
    assert errors.max() < bound, f"worst error {errors.max():.3f} m (bound {bound:.3f} m)"
    assert f.armed_at_end == {"uav1": False}


# ---------------------------------------------------------------------------- (b)
def test_gust_replans_only_the_gusted_vehicle_and_the_flight_still_satisfies(tmp_path: Path, two: Mission) -> None:
    sc, plan = two.scenario, two.plan
    # South-west, away from the pillar, just after uav1's first task (the MILP picks which one).
    first = min(plan.vehicles["uav1"].tasks, key=lambda w: w.start_s)
    # At twice real time the replan's lead (1.5 x its compute time on the mission clock) stays short;
    # a solve too slow for its lead or its deadline (a starved machine) is flown again slower.
    f = fly_replanning_on_time(tmp_path, two, gusts=[("uav1", first.end_s + 0.2, (-3.0, -3.0, 0.0), 0.6)], speed=2.0)
    speed = f.speed
    assert f.outcome.end is FlightEnd.COMPLETED, f.outcome.message
    replans = f.data.replans
    assert replans, "the gust should have pushed uav1 beyond eta"
    assert {r.vehicle for r in replans} == {"uav1"}
    # A window that was ready only after it had started (a loaded machine) is discarded and
    # retried from the newest state, never spliced in late; nothing else may fail.
    late = [r for r in replans if r.status != "ok"]
    assert all(r.status == "discarded" and r.message.startswith("late:") for r in late), [r.message for r in late]
    replans = tuple(r for r in replans if r.status == "ok")
    assert replans, [r.message for r in late]
    verdict = f.post.verdict
    assert verdict.satisfied, verdict.violated()
    # The splice: the window starts at the flown state at t_event, ends on the plan's state.
    track = f.data.tracks["uav1"]
    ref = plan.vehicles["uav1"].trajectory
    late_m = _stale_setpoint_slack_m(f, two)
    late_mps = float(np.linalg.norm(sc.vehicle("uav1").replan_max_acceleration_mps2)) * f.timekeeping(
        sc.timing.horizon_s).stale_s
    for r, window in zip(replans, f.data.windows["uav1"], strict=True):
        assert window.t0_s == pytest.approx(r.t_event_s, abs=1e-6)
        flown_p = np.array([np.interp(r.t_event_s, track.t_s, track.position_enu_m[:, i]) for i in range(3)])
        flown_v = np.array([np.interp(r.t_event_s, track.t_s, track.velocity_enu_mps[:, i]) for i in range(3)])
        # The window starts at the state predicted for t_event; the vehicle got there (as far as a
        # harness that fell behind its clock let it: the plan's top speed and the relaxed
        # acceleration times how long it flew a stale setpoint).
        assert np.linalg.norm(window.position_enu_m[0] - flown_p) < 0.15 + late_m, (window.position_enu_m[0], flown_p)
        assert np.linalg.norm(window.velocity_enu_mps[0] - flown_v) < 0.4 + late_mps, (window.velocity_enu_mps[0], flown_v)
        end = ref.sample(window.t_end_s)
        assert np.allclose(window.position_enu_m[-1], end.position_enu_m, atol=1e-3)
        assert np.allclose(window.velocity_enu_mps[-1], end.velocity_enu_mps, atol=1e-3)
        # Within the window, the velocity never jumps between knots beyond the relaxed acceleration.
        acc = np.abs(np.diff(window.velocity_enu_mps, axis=0)) / np.diff(window.t_s)[:, None]
        assert np.all(acc <= np.asarray(sc.vehicle("uav1").replan_max_acceleration_mps2) + 0.05)
        assert r.compute_s > 0 and r.latency_s is not None
    # Latency runs from the crossing sample to the first setpoint *sampled from the window*:
    # never shorter than the lead from the crossing to t_event, never much longer than a tick after
    # t_event once the replan was ready.
    crossings = [re.search(r"at t=([0-9.]+) s; replanning from t=([0-9.]+) s", t) for _, _, t in f.data.events]
    found = [(float(c.group(1)), float(c.group(2))) for c in crossings if c]
    assert 1 <= len(found) <= len(replans) + len(late)  # one crossing, then perhaps a late try and its retry
    timed = [(c, r) for c in found for r in replans if abs(c[1] - r.t_event_s) < 0.01]  # retries start elsewhere
    for (t_cross, t_event), r in timed:
        assert t_event == pytest.approx(r.t_event_s, abs=0.01)
        assert r.latency_s is not None
        assert r.latency_s >= t_event - t_cross - 0.02
        assert r.latency_s <= max(t_event - t_cross, speed * r.compute_s) + 0.15
    # After the last replan the vehicle is back on its (spliced) reference.
    errs = _errors_from_log(f.data, spliced_reference(plan, f.data), sc.timing.horizon_s)["uav1"]
    tail = track.t_s[(track.t_s >= 0) & (track.t_s <= sc.timing.horizon_s)] > replans[-1].t_event_s + 1.0
    assert errs[tail].max() < sc.replan.threshold_m
    assert "replan/uav1/0" in recorded_entities(f.files.recording)


class _BrokenReplanner:
    """A replanner with a bug: it raises on every call after the warm-up."""

    def __init__(self) -> None:
        self.calls = 0

    def replan(self, t_event_s: float, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, **_fleet: Any) -> Any:
        self.calls += 1
        if self.calls > 2:  # the two warm-up solves pass
            raise ZeroDivisionError("replanner bug")
        from planning.replanner import ReplanResult, ReplanStatus

        return ReplanResult(ReplanStatus.INFEASIBLE, "uav1", t_event_s, float("nan"), None, None, 0.0, 0)


def test_a_replanner_exception_does_not_crash_the_flight(tmp_path: Path, single: Mission) -> None:
    broken = _BrokenReplanner()
    m = dataclasses.replace(single, replanners={"uav1": broken})  # type: ignore[dict-item]
    first = min(single.plan.vehicles["uav1"].tasks, key=lambda w: w.start_s)
    # The gust pushes the vehicle about 1 m off its reference: well past a 0.6 m threshold however
    # loaded the machine (against the scenario's 1 m it was 0.99-1.03 m, a coin toss).
    f = fly(tmp_path, m, gusts=[("uav1", first.end_s + 0.1, (-4.0, 4.0, 0.0), 0.6)],
            options=FlyOptions(replan_threshold_m=0.6))
    assert broken.calls > 2, "the gust should have triggered a replan"
    assert f.outcome.end is FlightEnd.COMPLETED, f.outcome.message
    assert f.data.replans and f.data.replans[0].status == "error"
    assert "ZeroDivisionError: replanner bug" in f.data.replans[0].message
    texts = [t for _, _, t in f.data.events]
    assert any("uav1: no safe replan (error: ZeroDivisionError" in t and "holds" in t for t in texts), texts
    assert f.armed_at_end == {"uav1": False}
    assert f.data.end_reason == "completed"


# ---------------------------------------------------------------------------- (c)
def test_blackout_lets_the_vehicles_own_failsafe_act_and_lands_the_others(tmp_path: Path, two: Mission) -> None:
    opts = FlyOptions(land_timeout_s=12.0, hold_before_land_s=0.5)
    f = fly(tmp_path, two, blackouts=[("uav1", 2.0, 60.0)], options=opts, wait_disarmed_s=12.0)
    assert f.outcome.end is FlightEnd.LINK_LOST
    assert "uav1" in f.outcome.message
    # uav1, cut off, held (AUTO.LOITER) on its own, then landed and disarmed on its own.
    modes = f.modes["uav1"]
    assert "OFFBOARD" in modes and "AUTO.LOITER" in modes[modes.index("OFFBOARD"):], modes
    assert "AUTO.LAND" in modes[modes.index("AUTO.LOITER"):], modes
    assert f.counters["uav1"]["failsafes"] >= 1
    # uav2 was told to hold and land by the ground station and is on the ground, disarmed.
    assert f.armed_at_end == {"uav1": False, "uav2": False}
    assert f.counters["uav2"]["failsafes"] == 0
    assert f.final_z["uav2"] < GROUND_Z_M + 0.1
    texts = [t for _, _, t in f.data.events]
    assert any("uav1: link lost" in t and "own failsafe" in t for t in texts), texts
    assert f.data.end_reason and "link to uav1 lost" in f.data.end_reason
    assert f.post.verdict.flight_end == f.data.end_reason and not f.post.verdict.satisfied


# ---------------------------------------------------------------------------- (d)
class _CtrlCConsole:
    """A console that raises KeyboardInterrupt when the landing phase first refreshes it (a second Ctrl-C)."""

    def __init__(self) -> None:
        self.fired = False
        self.events: list[str] = []

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        self.events.append(text)

    def update(self, status: FleetStatus) -> None:
        if status.phase == "landing" and not self.fired:
            self.fired = True
            raise KeyboardInterrupt


def test_ctrl_c_mid_flight_lands_everyone_and_a_second_one_stops_waiting(tmp_path: Path, single: Mission) -> None:
    def interrupt(t: float) -> None:
        if t > 2.0:
            raise KeyboardInterrupt

    console = _CtrlCConsole()
    f = fly(tmp_path, single, on_tick=interrupt, console=console, wait_disarmed_s=15.0)
    assert f.outcome.end is FlightEnd.INTERRUPTED
    assert console.fired
    assert "touchdown not awaited" in f.outcome.message
    # LAND went out before the second Ctrl-C: the simulator lands and disarms by itself.
    assert "AUTO.LAND" in f.modes["uav1"]
    assert f.armed_at_end == {"uav1": False}
    assert f.data.end_reason is not None and "interrupted" in f.data.end_reason
    assert f.data.skipped_lines == 0
    assert any("second Ctrl-C" in t for _, _, t in f.data.events)


def test_sigint_to_gcs_fly_lands_and_keeps_the_log_and_verdict(tmp_path: Path, single: Mission) -> None:
    rrd = tmp_path / "out" / "sd.flight.rrd"
    proc = subprocess.Popen(
        [GCS, "fly", str(single.scenario_path), str(single.plan_path), "--sim", "--speed", "3", "--record", str(rrd)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "COLUMNS": "120"},
    )
    files = FlightFiles.for_path(rrd)
    try:
        deadline = time.monotonic() + 60
        started = False
        while time.monotonic() < deadline and proc.poll() is None:
            if files.log.exists() and '"mission starts' in files.log.read_text():
                started = True
                break
            time.sleep(0.1)
        assert started, "the flight never started"
        time.sleep(0.5)  # ~1.5 s of mission time
        t_sigint = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=60)
        t_exit = time.monotonic()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    data = read_flight_log(files.log)
    assert data.skipped_lines == 0
    assert data.end_reason is not None and data.end_reason.startswith("interrupted by the operator")
    texts = [t for _, _, t in data.events]
    assert any(t.startswith("Ctrl-C") for t in texts) and "every vehicle landed and disarmed" in texts
    # The clock line puts mission time on this process's monotonic clock (3 mission s per real s).
    assert data.clock is not None and data.clock.speed == 3.0
    t_ctrl_c = next(t for t, _, text in data.events if text.startswith("Ctrl-C"))
    assert t_sigint <= data.clock.monotonic_s(t_ctrl_c) <= t_sigint + 1.5
    assert data.clock.monotonic_s(float(data.tracks["uav1"].t_s[-1])) <= t_exit
    # The landing line quotes the messages that proved it, all newer than the landing command.
    landing = next(json.loads(line) for line in files.log.read_text().splitlines() if '"landing"' in line)
    assert landing["confirmed"] and "HEARTBEAT" in landing["detail"] and "ON_GROUND" in landing["detail"], landing
    track = data.tracks["uav1"]
    assert track.position_enu_m[-1, 2] < GROUND_Z_M + 0.1
    doc = (files.stem.with_name(files.stem.name + ".verdict.json")).read_text()
    assert '"flight_end": "interrupted by the operator' in doc
    assert "Flight ended: interrupted by the operator" in files.stem.with_name(files.stem.name + ".verdict.md").read_text()


# ---------------------------------------------------------------------------- (e)
def _gcs(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([GCS, "fly", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def bad_inputs(single: Mission, tmp_path_factory: pytest.TempPathFactory) -> Iterator[list[list[str]]]:
    tmp = tmp_path_factory.mktemp("bad")
    broken = tmp / "broken.yaml"
    broken.write_text("name: x\ntiming: {dt: 0.1\n")
    sc, pl = str(single.scenario_path), str(single.plan_path)
    yield [
        [str(tmp / "missing.yaml"), pl, "--sim"],
        [str(broken), pl, "--sim"],
        [sc, str(tmp / "missing.plan.json"), "--sim"],
        [str(ROOT / "scenarios" / "two_drones.yaml"), pl, "--sim"],  # plan of another scenario
        [sc, pl],  # neither --sim nor --connect
        [sc, pl, "--sim", "--speed", "0"],
        [sc, pl, "--sim", "--gust", "uav9:1:1,0,0:1"],
        [sc, pl, "--sim", "--gust", "uav1:1:1,0:1"],
        [sc, pl, "--sim", "--packet-loss", "uav1:2,0"],
        [sc, pl, "--connect", "uav1=udpin:127.0.0.1:1", "--gust", "uav1:1:1,0,0:1"],
        [sc, pl, "--connect", "nobody=udpin:127.0.0.1:1"],
        [sc, pl, "--sim", "--rate", "1"],
    ]


def test_bad_input_gives_one_line_and_exit_2(bad_inputs: list[list[str]], capsys: pytest.CaptureFixture[str]) -> None:
    from gcs.cli import main

    for args in bad_inputs:
        code = main(["fly", *args])
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2, (args, err)
        assert len(lines) == 1 and lines[0].startswith("gcs fly: "), (args, err)
    # And through the console script, as the operator meets it.
    res = _gcs(*bad_inputs[0])
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr


# ---------------------------------------------------------------------------- (f)
def test_preflight_refuses_a_vehicle_away_from_its_planned_home(tmp_path: Path, two: Mission) -> None:
    sc = two.scenario
    assert sc.origin is not None  # positions come from GPS, so the home check is real
    moved = dataclasses.replace(
        sc, vehicles=tuple(
            dataclasses.replace(v, home_enu_m=(v.home_enu_m[0] + 2.5, v.home_enu_m[1], v.home_enu_m[2])) if v.name == "uav2" else v
            for v in sc.vehicles
        ),
    )
    f = fly(tmp_path, two, sim_scenario=moved, options=FlyOptions(warm_up_replanners=False))
    assert f.outcome.end is FlightEnd.PREFLIGHT_FAILED
    assert "uav2: is 2.5 m from its planned home" in f.outcome.message
    assert "uav1" not in f.outcome.message
    assert f.armed_at_end == {"uav1": False, "uav2": False}
    assert f.modes["uav2"] == [f.modes["uav2"][0]]  # nothing was commanded
    errors = [t for _, lvl, t in f.data.events if lvl == "ERROR"]
    assert errors == ["pre-flight: uav2: is 2.5 m from its planned home (4.5, 4.5, 0.5), outside its home region "
                      "(from its global position)"]


def test_a_vehicle_inside_its_home_region_but_off_home_takes_off_and_flies(tmp_path: Path, two: Mission) -> None:
    """A previous landing 1.2 m off home (PX4 SIH's estimate drift did that) is inside a 1.5 m home
    region: pre-flight lets it fly (it climbs and transits to the start inside that region)."""
    sc = two.scenario
    wide = dataclasses.replace(sc, vehicles=tuple(
        dataclasses.replace(v, home_radius_m=1.5) if v.name == "uav2" else v for v in sc.vehicles))
    moved = dataclasses.replace(sc, vehicles=tuple(
        dataclasses.replace(v, home_enu_m=(v.home_enu_m[0] + 1.2, v.home_enu_m[1], v.home_enu_m[2]))
        if v.name == "uav2" else v for v in sc.vehicles))
    f = fly(tmp_path, dataclasses.replace(two, scenario=wide), sim_scenario=moved, replan=False,
            options=FlyOptions(warm_up_replanners=False))
    assert f.outcome.end is FlightEnd.COMPLETED, f.outcome.message
    assert not [t for _, lvl, t in f.data.events if lvl == "ERROR"]


def test_preflight_refuses_a_link_where_nothing_answers(single: Mission, tmp_path: Path) -> None:
    port = free_udp_base(1)
    res = _gcs(str(single.scenario_path), str(single.plan_path), "--no-replan",
               "--connect", f"uav1=udpin:127.0.0.1:{port}", "--record", str(tmp_path / "x.flight.rrd"))
    assert res.returncode == 1, res.stderr
    assert f"uav1: no HEARTBEAT from system 1 within 5 s on udpin:127.0.0.1:{port}" in res.stderr
    assert "another vehicle" not in res.stderr  # nothing at all answered there
    assert "refusing to fly" in res.stderr and "Traceback" not in res.stderr


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
