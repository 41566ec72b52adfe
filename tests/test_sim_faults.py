"""Fault options and fault injection: range checks, one-line refusals, a simulator that survives them.

Regression tests for issue 10 (6): ``--impulse uav1:1:1e9,0,0`` and ``1e300``
gusts killed the simulator thread with a traceback (struct.error /
OverflowError packing telemetry), ``--wind -2,0,0`` was refused as
"expected one argument", and parked vehicles slid in wind.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.cli import build_parser, main
from gcs.commands import fly
from mavlink_bridge.clock import ManualClock
from mavlink_bridge.sim.fleet import SimFleet
from mavlink_bridge.sim.vehicle import MAX_SPEED_MPS, Limits, PointMass
from tests.cli_support import (  # single_plan: the fixture in tests/conftest.py
    SINGLE,
    one_error,
)
from tests.sim_support import GcsSocket, fleet_specs, free_udp_base, pump


@pytest.mark.parametrize(
    ("option", "value", "named"),
    [
        ("--impulse", "uav1:1:1e9,0,0", "--impulse"),
        ("--impulse", "uav1:1:1e300,0,0", "--impulse"),
        ("--gust", "uav1:1:1e9,0,0:0.5", "--gust"),
        ("--gust", "uav1:1:1e300,0,0:0.5", "--gust"),
        ("--gust", "uav1:1:3,0,0:1e300", "--gust"),
        ("--gust", "uav1:1:inf,0,0:0.5", "--gust"),
        ("--gust", "uav1:nan:3,0,0:0.5", "--gust"),
        ("--wind", "1e9,0,0", "--wind"),
        ("--wind", "nan,0,0", "--wind"),
        ("--blackout", "uav1:1:1e300", "--blackout"),
        ("--blackout", "uav1:1:0", "--blackout"),
        ("--blackout", "uav1:-1:2", "--blackout"),
        ("--packet-loss", "uav1:1.5,0", "--packet-loss"),
    ],
)
def test_absurd_fault_options_are_refused_in_one_line(
    option: str, value: str, named: str, single_plan: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["fly", str(SINGLE), str(single_plan), "--sim", option, value]) == 2
    assert named in one_error(capsys)


def test_wind_with_a_leading_minus_is_a_value_not_an_option(single_plan: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Both spellings parse to the same wind; `--wind -2,0,0` used to be "expected one argument".
    parser = build_parser()
    for argv in (["--wind", "-2,0,0"], ["--wind=-2,0,0"], ["--wind", "-.5,1,0"]):
        args = parser.parse_args(["fly", "s.yaml", "p.json", "--sim", *fly.prepare_argv(argv)])
        assert fly.parse_wind(args.wind)[0] < 0
    # End to end: the wind is accepted, so the one error left is the bad gust's.
    assert main(["fly", str(SINGLE), str(single_plan), "--sim", "--wind", "-2,0,0", "--gust", "uav1:1:1e9,0,0:0.5"]) == 2
    assert "--gust" in one_error(capsys)


def test_prepare_argv_leaves_other_arguments_alone() -> None:
    argv = ["--rate", "-3", "--speed", "2", "--wind", "1,2,3", "--no-replan"]
    assert fly.prepare_argv(argv) == argv
    assert fly.prepare_argv(["--wind", "-1,0,0", "--gust", "uav1:1:-2,0,0:1"]) == ["--wind=-1,0,0", "--gust", "uav1:1:-2,0,0:1"]


@settings(max_examples=60, deadline=None)
@given(
    vec=st.tuples(*[st.floats(allow_nan=True, allow_infinity=True, width=64)] * 3),
    t=st.floats(allow_nan=True, allow_infinity=True),
    dur=st.floats(allow_nan=True, allow_infinity=True),
)
def test_parse_faults_accepts_only_bounded_finite_faults(
    vec: tuple[float, float, float], t: float, dur: float
) -> None:
    from gcs.scenario_file import load_scenario

    scenario = load_scenario(SINGLE)
    text = ",".join(repr(v) for v in vec)
    args = argparse.Namespace(gust=[f"uav1:{t!r}:{text}:{dur!r}"], impulse=[f"uav1:{t!r}:{text}"], blackout=[], packet_loss=[])
    try:
        faults = fly.parse_faults(args, scenario)
    except ValueError as exc:
        assert str(exc).startswith(("--gust", "--impulse")) and "\n" not in str(exc)
        return
    gust, impulse = faults
    assert math.hypot(*gust.vector) <= fly.MAX_GUST_MPS2 and math.hypot(*impulse.vector) <= fly.MAX_IMPULSE_MPS
    assert 0 <= gust.t_s < scenario.timing.horizon_s and 0 < gust.duration_s <= fly.MAX_FAULT_DURATION_S


def test_absurd_impulse_and_gust_do_not_stop_the_simulator() -> None:
    # Through the library API (which the CLI bounds): the fleet keeps ticking and sending.
    base = free_udp_base(1)
    gcs = GcsSocket(base)
    fleet = SimFleet(fleet_specs(1), ManualClock(), base_port=base, gcs_port=None)
    with fleet.start():
        pump(fleet, gcs, 0.5)
        fleet.velocity_impulse(0, (1e9, 0.0, 0.0))
        fleet.gust(0, (1e300, -1e300, 0.0), 1.0)
        pump(fleet, gcs, 2.0)
        gcs.received.clear()
        pump(fleet, gcs, 1.0)
        assert any(m.get_type() == "LOCAL_POSITION_NED" for m in gcs.received)
        assert np.all(np.isfinite(fleet.position_ned_m(0)))
        assert np.all(np.abs(fleet.velocity_ned_mps(0)) <= MAX_SPEED_MPS)
        assert fleet.counters(0)["step_errors"] == 0
        with pytest.raises(ValueError, match="velocity impulse"):
            fleet.velocity_impulse(0, (math.inf, 0.0, 0.0))
        with pytest.raises(ValueError, match="gust duration"):
            fleet.gust(0, (1.0, 0.0, 0.0), math.nan)
        with pytest.raises(ValueError, match="wind"):
            fleet.set_wind(0, (math.nan, 0.0, 0.0))
    gcs.close()


@pytest.mark.parametrize("armed", [False, True])
def test_parked_vehicle_does_not_slide_in_wind(armed: bool) -> None:
    body = PointMass(Limits())
    body.wind_ned_mps = np.array([10.0, -6.0, 0.0])
    for _ in range(1000):  # 10 s
        body.step(0.01, None, armed=armed)
    assert float(np.linalg.norm(body.state.pos_ned_m)) < 1e-9


def test_storm_beyond_static_friction_still_pushes_a_parked_vehicle() -> None:
    body = PointMass(Limits())
    body.wind_ned_mps = np.array([60.0, 0.0, 0.0])  # drag 9 m/s^2 > 0.6 g
    for _ in range(100):
        body.step(0.01, None, armed=False)
    assert body.state.pos_ned_m[0] > 1e-4
