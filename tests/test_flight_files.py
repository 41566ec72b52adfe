"""Flight log, recording and console: nothing recorded is lost, files read back."""

from __future__ import annotations

import datetime
import io
import json
import time
from pathlib import Path

import numpy as np
import pytest

from gcs.console import ConsoleView, FleetStatus, VehicleStatus
from gcs.flight_log import FlightLog, MissionClock, ReplanRecord, read_flight_log
from gcs.postflight import FlightFiles, splice
from gcs.recording import FlightRecorder, recorded_entities
from planning.scenario import (
    Box,
    MavlinkConfig,
    ReplanConfig,
    Safety,
    Scenario,
    Target,
    Timing,
    Vehicle,
)
from planning.trajectory import Trajectory


def _scenario() -> Scenario:
    veh = Vehicle("uav1", (1.0, 1.0, 0.5), 0.5, (1.0,) * 3, (1.0,) * 3, (2.0,) * 3, (5.0,) * 3, MavlinkConfig(1))
    return Scenario(
        name="unit",
        timing=Timing(0.1, 2.0, 0.5, 0.5),
        workspace=Box("workspace", (0.0, 0.0, 0.0), (4.0, 4.0, 3.0)),
        vehicles=(veh,),
        safety=Safety(1.0, 0.1),
        replan=ReplanConfig(1.0),
        obstacles=(Box("pole", (2.0, 2.0, 0.0), (2.5, 2.5, 3.0)),),
        targets=(Target("T1", Box("T1", (1.0, 2.5, 0.5), (1.5, 3.0, 1.0)), None, ("uav1",)),),
    )


def _line(t0: float, t1: float, n: int, x0: float) -> Trajectory:
    t = np.linspace(t0, t1, n)
    p = np.column_stack([x0 + 0.1 * (t - t0), np.ones(n), np.full(n, 0.5)])
    v = np.tile([0.1, 0.0, 0.0], (n, 1))
    return Trajectory(t, p, v, np.zeros((n, 3)), np.zeros(n))


def test_flight_log_round_trip_survives_a_truncated_last_line(tmp_path: Path) -> None:
    path = tmp_path / "f.jsonl"
    log = FlightLog(path, {"scenario": "s.yaml", "plan": "p.json"})
    for k in range(10):
        log.state("uav1", 0.1 * k, [0.1 * k, 1.0, 0.5], [1.0, 0.0, 0.0], 0.0, "OFFBOARD", True)
    log.state("uav1", 1.0, [float("nan"), 1.0, 0.5], [0.0, 0.0, 0.0], 0.0)  # a NaN sample is not lost as a crash
    log.replan(ReplanRecord("uav1", 0.5, "ok", 0.04, 0.07), _line(0.5, 1.0, 6, 0.05))
    log.event(0.5, "deviation 1.2 m > 1.0 m", "WARN")
    log.close(1.0, "completed")
    # Simulate a process killed mid-write after the end line.
    with path.open("a") as fh:
        fh.write('{"type": "state", "vehic')
    data = read_flight_log(path)
    assert data.header["plan"] == "p.json"
    assert len(data.tracks["uav1"].t_s) == 10
    assert data.replans[0].latency_s == pytest.approx(0.07)
    assert len(data.windows["uav1"]) == 1
    assert data.events[0][2].startswith("deviation")
    assert data.end_reason == "completed"
    assert data.skipped_lines == 1
    # Every line but the torn one is valid JSON (the log never writes NaN).
    lines = path.read_text().splitlines()
    for line in lines[:-1]:
        json.loads(line)


def test_clock_line_places_mission_time_on_the_system_clocks(tmp_path: Path) -> None:
    """Mission time 0 fixed 1.5 clock s ahead on a clock running 3x: 0.5 real s ahead of now."""
    before_mono, before_wall = time.monotonic(), time.time()
    mc = MissionClock.locate(t0_clock_s=11.5, clock_now_s=10.0, speed=3.0)
    after_mono, after_wall = time.monotonic(), time.time()
    assert before_mono + 0.5 <= mc.t0_monotonic_s <= after_mono + 0.5
    t0_utc = datetime.datetime.fromisoformat(mc.t0_utc).timestamp()
    assert before_wall + 0.5 - 1e-6 <= t0_utc <= after_wall + 0.5 + 1e-6
    path = tmp_path / "f.jsonl"
    log = FlightLog(path, {"scenario": "s.yaml", "plan": "p.json"})
    log.clock(mc)
    log.close(1.0, "completed")
    back = read_flight_log(path).clock
    assert back is not None and back.speed == 3.0 and back.t0_utc == mc.t0_utc
    assert back.t0_monotonic_s == pytest.approx(mc.t0_monotonic_s, abs=1e-6)
    # 6 mission seconds are 2 real seconds after mission time 0, and back.
    assert back.monotonic_s(6.0) == pytest.approx(mc.t0_monotonic_s + 2.0, abs=1e-6)
    assert back.mission_time_s(np.array([back.monotonic_s(6.0)])) == pytest.approx([6.0])
    # A log without the line (older flights) reads back without a clock; a broken line is skipped.
    old = tmp_path / "old.jsonl"
    FlightLog(old, {}).close(0.0, "completed")
    assert read_flight_log(old).clock is None
    with old.open("a") as fh:
        fh.write(json.dumps({"type": "clock", "mission_t0_monotonic_s": 5.0, "mission_t0_utc": "x", "speed": 0}) + "\n")
    bad = read_flight_log(old)
    assert bad.clock is None and bad.skipped_lines == 1
    with pytest.raises(ValueError, match="speed"):
        MissionClock.locate(1.0, 0.0, speed=0.0)


def test_splice_replaces_only_the_window() -> None:
    base = _line(0.0, 2.0, 21, 0.0)
    window = _line(0.5, 1.0, 6, 3.0)
    out = splice(base, window)
    assert len(out.t_s) == 21
    assert out.sample(0.7).position_enu_m[0] == pytest.approx(3.0 + 0.1 * 0.2)
    assert out.sample(1.5).position_enu_m[0] == pytest.approx(0.15)


def test_flight_files_share_a_stem(tmp_path: Path) -> None:
    f = FlightFiles.for_path(tmp_path / "wt.flight.rrd")
    assert f.log == tmp_path / "wt.flight.jsonl"
    assert FlightFiles.for_path(tmp_path / "wt.flight.verdict.json").recording == tmp_path / "wt.flight.rrd"


def test_recording_contains_the_logged_entities(tmp_path: Path) -> None:
    sc = _scenario()
    rec = FlightRecorder(tmp_path / "f.rrd", sc)
    rec.log_plan({"uav1": _line(0.0, 2.0, 21, 0.0)})
    rec.log_state(0.1, "uav1", np.array([1.0, 1.0, 0.5]), 0.3)
    rec.log_setpoint(0.1, "uav1", np.array([1.0, 1.0, 0.5]))
    rec.log_replan(0.5, "uav1", _line(0.5, 1.0, 6, 0.05))
    rec.log_event(0.5, "replan uav1")
    rec.log_robustness(0.5, {"target:T1": 0.2})
    rec.close()
    entities = recorded_entities(tmp_path / "f.rrd")
    for e in (
        "scenario/workspace", "scenario/obstacles", "scenario/targets", "plan/uav1",
        "vehicles/uav1/position", "vehicles/uav1/heading", "setpoints/uav1", "replan/uav1/0",
        "events", "robustness/target/T1",
    ):
        assert e in entities, e


def test_console_writes_plain_lines_off_a_terminal() -> None:
    out = io.StringIO()
    with ConsoleView(out) as view:
        view.update(FleetStatus(1.0, 13.0, "flying", [VehicleStatus("uav1", "OFFBOARD", True, 0.05, 0.3, "target:T1", 0, None)]))
        view.event(1.0, "replan uav1 accepted", "INFO")
    text = out.getvalue()
    assert "replan uav1 accepted" in text
    assert "\x1b[" not in text  # no terminal control codes in a log file
